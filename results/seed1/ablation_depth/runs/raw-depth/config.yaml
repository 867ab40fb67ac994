name: ablation_depth
description: NeRF mapping without depth, with raw depth and with covariance-weighted
  depth from dense BA (paper Fig. 7)
seed: 1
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
  scene: diorama
  seed: 0
  frames: 200
  supersample: 4
  cache_dir: ''
  fps: 30.0
tracker:
  name: dense_ba
  ba_downsample: 4
  window: 8
  fixed_keyframes: 4
  neighbors: 2
  seeded_neighbors: 0
  fill_smoothness: 0.0
  global_ba: true
  loop_edges: 2
  loop_min_overlap: 0.5
  keyframe_flow_px: 2.5
  iterations: 4
  motion_iterations: 3
  init_iterations: 10
  final_iterations: 8
  init_min_parallax_deg: 1.0
  init_max_flow_px: 12.0
  init_min_consistent: 0.5
  lost_min_consistent: 0.5
  init_estimator: lmeds
  init_top_fraction: 0.3
  init_subsets: 4
  init_max_disagreement_deg: 30.0
  flow_noise_px: 0.25
  ba:
    huber_px: 0.25
    depth_prior: 0.01
    scale_prior: 1000000.0
    lm_lambda: 0.0001
    min_inverse_depth: 0.001
    max_inverse_depth: 100.0
    tolerance: 0.001
  flow:
    preset: medium
    finest_scale: 0
    max_width: 320
    fb_sigma_px: 0.5
    texture_tau: 0.12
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
  depth_loss: raw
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
  mlp_precision: auto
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
  render_skip_alpha: 0.001
  render_grid_resolution: 64
  min_opacity: 0.05
  mesh_view_stride: 3
trainer:
  mode: offline
  max_steps: 100000
  max_time_s: 120.0
  frames_per_step: 1
  realtime: false
  realtime_policy: queue
  eval_every_steps: 0
  eval_every_s: 20.0
  progress: true
eval:
  protocols:
  - train_views
  - held_out
  - novel_views
  width: 0
  height: 0
  held_out_stride: 5
  max_views: 8
  schedule_views: 2
  schedule_pixel_stride: 3
  mesh_metrics: true
  mesh_resolution: 256
log:
  tensorboard: false
  snapshot_frames: []
  snapshot_times_s:
  - 120.0
  save_keyframes: true
  save_mapper: true
  save_mesh: false
