name: table_synthetic
description: Depth L1 and PSNR per scene from the dense BA tracker (paper Table 1)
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
  ba_min_width: 80
  window: 8
  fixed_keyframes: 4
  neighbors: 2
  seeded_neighbors: 0
  fill_smoothness: 0.0
  global_ba: true
  global_ba_max_gb: 0.0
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
  lost_max_residual_px: 0.0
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
  name: tsdf
  voxels: 256
  truncation_voxels: 10.0
  weight_dropoff: true
  bounds_padding: 0.1
trainer:
  mode: offline
  max_steps: 100000
  max_time_s: 120.0
  frames_per_step: 1
  realtime: false
  realtime_policy: queue
  eval_every_steps: 0
  eval_every_s: 60.0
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
  - 60.0
  save_keyframes: true
  save_mapper: true
  save_mesh: false
