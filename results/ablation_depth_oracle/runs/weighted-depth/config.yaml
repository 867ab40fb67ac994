name: ablation_depth_oracle
description: NeRF mapping without depth, with raw depth and with covariance-weighted
  depth (paper Fig. 7)
seed: 0
device: auto
threads: 0
plugins: []
dataset:
  name: synthetic
  path: ''
  start: 0
  stop: -1
  stride: 1
  width: 320
  height: 240
  fps: 30.0
  root: ''
  scene: diorama
  seed: 0
  frames: 200
  supersample: 4
  cache_dir: ''
tracker:
  name: oracle
  poses: gt
  rotation_noise_deg: 1.0
  translation_noise_m: 0.02
  depth: noisy
  gt_depth_std_m: 0.001
  depth_noise_floor_m: 0.005
  depth_noise_quadratic: 0.005
  texture_gain: 2.0
  texture_gradient: 0.02
  texture_window_px: 2.0
  edge_gain: 3.0
  edge_width_px: 2
  edge_jump: 0.1
  noise_correlation_px: 2.0
  outlier_fraction: 0.05
  outlier_max_ratio: 2.0
  outlier_flagged_fraction: 0.7
  flow_threshold_px: 2.5
  flow_downsample: 4.0
  window: 8
  seed: null
covariance:
  name: marginal
mapper:
  name: nerf
  rays_per_batch: 4096
  samples_per_ray: 48
  sampler: stratified
  depth_guided: false
  guided_fraction: 0.5
  guided_std_range: 3.0
  guided_min_std: 0.02
  depth_loss: weighted
  depth_weight: 1.0
  depth_variance_floor: 0.0001
  depth_weights_normalized: true
  refine_poses: false
  lr_pose: 0.001
  lr_grid: 0.01
  lr_mlp: 0.01
  mlp_weight_decay: 1.0e-06
  num_levels: 16
  features_per_level: 2
  log2_table_size: 19
  base_resolution: 16
  max_resolution: 2048
  hashgrid_implementation: auto
  hidden_dim: 64
  density_layers: 1
  color_layers: 2
  geo_feature_dim: 15
  sh_degree: 4
  mlp_precision: bfloat16
  min_sample_weight: 0.0001
  near: 0.05
  bounds_padding: 0.05
  occupancy_resolution: 64
  occupancy_step: 0.01
  occupancy_max_samples: 1024
  occupancy_update_every: 16
  occupancy_warmup: 256
  occupancy_alpha_threshold: 0.01
  min_transmittance: 0.0001
  render_chunk: 4096
  min_opacity: 0.05
trainer:
  max_steps: 100000
  max_time_s: 120.0
  frames_per_step: 0
  eval_every_steps: 0
  eval_every_s: 20.0
  progress: true
eval:
  protocols:
  - train_views
  - held_out
  width: 0
  height: 0
  held_out_stride: 5
  max_views: 8
  schedule_views: 2
log:
  tensorboard: false
  snapshot_frames: []
  snapshot_times_s:
  - 120.0
  save_keyframes: true
  save_mapper: true
