"""Maps as meshes: visibility culling, export in the world frame, and a 3D view."""
