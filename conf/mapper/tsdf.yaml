# TSDF-Fusion (nerfslam.mapping.fusion.tsdf.TSDFConfig): uniform weights, one keyframe fused per step,
# marching cubes to mesh.ply, evaluation renders by ray casting the mesh.
name: tsdf
voxels: 256               # along the longest side of the scene bounds
truncation_voxels: 10.0   # must exceed the depth noise (see TSDFConfig)
weight_dropoff: true      # observations behind a surface count less the deeper they lie (voxblox)
bounds_padding: 0.1       # when no bounds are given: grow the first keyframes' depth bounds by this fraction
