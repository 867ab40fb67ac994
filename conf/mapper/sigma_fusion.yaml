# sigma-Fusion (Rosinol et al., WACV 2023; nerfslam.mapping.fusion.tsdf.SigmaFusionConfig): TSDF-Fusion
# with per-pixel weights from the tracker's depth variance.
name: sigma_fusion
voxels: 256
truncation_voxels: 10.0   # must exceed the depth noise (see TSDFConfig)
weight_dropoff: true
bounds_padding: 0.1
weighting: inverse_variance   # inverse_variance (1/var) | inverse_sigma (1/sigma, as the official code)
max_sigma: null               # drop depths whose std exceeds this (map units); null = keep all
