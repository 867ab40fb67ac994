# Dense monocular BA tracker (nerfslam.tracking.dense_ba.DenseBAConfig): DIS flow between keyframes,
# dense BA over inverse depth at 1/ba_downsample resolution, marginal covariances from the
# `covariance` component.
name: dense_ba
ba_downsample: 4        # BA grid = image / 4, the image counted at most 2x the flow image (80x60 at 320x240, 160x90 at 1200x680)
ba_min_width: 80        # ... but at least 80 wide (the image's width if narrower): 80x60 at 160x120; flow thresholds are in BA px
window: 8               # keyframes in the optimised window
fixed_keyframes: 4      # poses of the window's oldest 4 held fixed in its BA (they carry the scale on)
neighbors: 2            # flow edges (both ways) from each new keyframe to its predecessors
seeded_neighbors: 0     # ... and to this many before those, DIS seeded by the poses' and depths' prediction
fill_smoothness: 0.0    # edge-aware fill of the depths the flow left weak (weight / median information; 0: off; 1 lowered the
                        # mean depth error on all ten benchmark scenes, not on the TUM clip: DenseBAConfig.fill_smoothness)
global_ba: true         # at the end, one BA over every keyframe, with loop edges between keyframes a window apart or more
global_ba_max_gb: 0.0   # ... when it fits this many GiB (0: half the memory available then); else the window's BA ends
loop_edges: 2           # ... to at most 2 earlier keyframes per keyframe
loop_min_overlap: 0.5   # ... that see at least half of its pixels
keyframe_flow_px: 2.5   # new keyframe when the mean flow from the last one exceeds this (BA pixels)
iterations: 4           # most LM iterations per new keyframe
motion_iterations: 3    # most motion-only LM iterations initialising a new keyframe's pose
init_iterations: 10     # LM iterations of the two-view start
final_iterations: 8     # LM iterations of the last BA at the end of the sequence
init_min_parallax_deg: 1.0
init_max_flow_px: 12.0  # still not started this far from the first keyframe: restart from here
init_min_consistent: 0.5   # ... or when less than half of the flow passes the forward-backward check
lost_min_consistent: 0.5   # once tracking: a keyframe candidate with less than half passing is lost (not added)
lost_max_residual_px: 0.0   # > 0: also lost where motion-only BA leaves the flow unexplained beyond this (px), and re-localise
init_estimator: lmeds   # essential matrix by RANSAC (0.5 px inliers) or lmeds (no threshold)
init_top_fraction: 0.3  # essential matrix from the 30 % most confident flow vectors
init_subsets: 4         # ... checked on 4 disjoint random subsets of them:
init_max_disagreement_deg: 30.0   # each subset's translation within 30 deg of the whole's, or wait
flow_noise_px: 0.25     # std of a confidence-1 flow vector (BA px): weights = confidence / 0.25^2
ba:
  huber_px: 0.25        # Huber threshold, BA pixels (= flow_noise_px: one sigma of a confident vector)
  depth_prior: 0.01     # weak prior on each inverse depth (caps unobserved variance at 100)
  scale_prior: 1.0e+6   # weight pinning the monocular scale
  lm_lambda: 1.0e-4
  min_inverse_depth: 1.0e-3
  max_inverse_depth: 100.0
  tolerance: 1.0e-3     # stop once a step gains less than 0.1 % of the cost
flow:
  preset: medium        # DIS preset: ultrafast, fast, medium
  finest_scale: 0       # -1 keeps the preset's
  max_width: 320        # flow computed on images at most this wide
  fb_sigma_px: 0.5
  texture_tau: 0.12
