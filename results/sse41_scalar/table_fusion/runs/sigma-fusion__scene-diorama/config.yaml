name: table_fusion
description: TSDF-Fusion vs sigma-Fusion on noisy oracle depth (Table 1 layout)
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
  scene: diorama
  seed: 0
  frames: 200
  supersample: 4
  cache_dir: ''
  fps: 30.0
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
  variance: model
  flow_threshold_px: 2.5
  flow_downsample: 4.0
  window: 8
  seed: null
covariance:
  name: marginal
mapper:
  name: sigma_fusion
  voxels: 256
  truncation_voxels: 10.0
  weight_dropoff: true
  bounds_padding: 0.1
  weighting: inverse_variance
  max_sigma: null
trainer:
  mode: offline
  max_steps: 1000
  max_time_s: 0.0
  frames_per_step: 1
  realtime: false
  realtime_policy: queue
  eval_every_steps: 0
  eval_every_s: 0.0
  progress: true
eval:
  protocols:
  - train_views
  - held_out
  - novel_views
  width: 0
  height: 0
  held_out_stride: 10
  max_views: 10
  schedule_views: 4
  schedule_pixel_stride: 3
  mesh_metrics: true
  mesh_resolution: 256
log:
  tensorboard: false
  snapshot_frames: []
  snapshot_times_s: []
  save_keyframes: true
  save_mapper: true
  save_mesh: false
