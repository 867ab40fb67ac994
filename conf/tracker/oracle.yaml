# Oracle tracker (nerfslam.tracking.oracle.OracleTrackerConfig): keyframes, poses and depths from
# ground truth, optionally perturbed; keyframes by ground-truth flow. Noise model: OracleTracker docstring.
name: oracle
poses: gt                     # gt | noisy (left perturbation per keyframe, covariance reported)
rotation_noise_deg: 1.0       # std per rotation component (poses: noisy)
translation_noise_m: 0.02     # std per translation component (poses: noisy)
depth: gt                     # none | gt | noisy
gt_depth_std_m: 0.001         # std reported for exact depth
depth_noise_floor_m: 0.005    # inlier std = (floor + quadratic * z^2) * texture and edge factors
depth_noise_quadratic: 0.005  # 1/m
texture_gain: 2.0             # textureless regions: std x (1 + gain)
texture_gradient: 0.02        # gradient magnitude (intensity/px) where the textureless factor is 1/e
texture_window_px: 2.0
edge_gain: 3.0                # near depth discontinuities: std x (1 + gain)
edge_width_px: 2
edge_jump: 0.1                # relative depth jump between neighbours counted as a discontinuity
noise_correlation_px: 2.0     # spatial correlation of the inlier noise
outlier_fraction: 0.05
outlier_max_ratio: 2.0        # outlier depth = z * r or z / r, r in [1.25, this]
outlier_flagged_fraction: 0.7 # variance exact_error: outliers whose variance includes their error
variance: model               # model (the noise model's variance, blind to the draw) | exact_error (an upper bound)
flow_threshold_px: 2.5        # new keyframe when the mean flow from the last one exceeds this (px at 1/flow_downsample)
flow_downsample: 4.0          # flow measured on a 1/4-resolution grid, as the dense BA tracker does
window: 8                     # keyframes per packet
seed: null                    # null = the run's seed
