"""Point clouds, meshes and depth/uncertainty images."""
