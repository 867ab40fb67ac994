# Hash-grid NeRF mapper (nerfslam.mapping.nerf.mapper.NeRFMapperConfig): Instant-NGP field trained on
# every keyframe with L_rgb + depth_weight * L_D (paper Eq. 3-7), optional joint pose refinement.
name: nerf
rays_per_batch: 4096
samples_per_ray: 48
sampler: stratified         # stratified | occupancy (Instant-NGP occupancy grid, packed samples)
depth_guided: false         # put guided_fraction of the samples around the tracker depth
guided_fraction: 0.5
guided_std_range: 3.0
guided_min_std: 0.02
depth_loss: weighted        # none | raw (unit variance) | weighted (Mahalanobis, tracker variance)
depth_weight: 1.0           # lambda_D
depth_variance_floor: 1.0e-4  # map units^2 (m^2 with metric poses): no pixel weighs more than one known to 1 unit/100
depth_weights_normalized: true  # weighted: weights 1/var rescaled to mean 1 (the scale of raw)
refine_poses: false
lr_pose: 1.0e-3
lr_grid: 1.0e-2
lr_mlp: 1.0e-2
mlp_weight_decay: 1.0e-6
num_levels: 16
features_per_level: 2
log2_table_size: 19
base_resolution: 16
max_resolution: 2048
hashgrid_implementation: auto   # auto | fused | plain
hidden_dim: 64
density_layers: 1
color_layers: 2
geo_feature_dim: 15
sh_degree: 4
mlp_precision: auto         # auto (bfloat16 on native bf16 units, else float32) | bfloat16 | float32
near: 0.05
bounds_padding: 0.05
occupancy_resolution: 64
occupancy_step: 0.01
occupancy_max_samples: 1024
occupancy_update_every: 16
occupancy_warmup: 256
occupancy_alpha_threshold: 0.01
min_transmittance: 1.0e-4
min_sample_weight: 1.0e-4    # lighter samples skip the colour MLP
render_chunk: 4096
render_skip_alpha: 1.0e-3     # renders skip cells of a density snapshot below this opacity per sample (0 = off)
render_grid_resolution: 64
min_opacity: 0.05
mesh_view_stride: 3         # the mesh fuses the renders of every this-many-th keyframe (and the last)
