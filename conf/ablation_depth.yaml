# Paper Fig. 7: does the depth loss help, and does weighting it by the depth covariance help more?
# The paper's setting: poses, depths and depth variances estimated by the dense BA tracker (marginal
# covariances, Eq. 2); the NeRF mapper trains on every keyframe for 120 s of mapping time, evaluated
# every 20 s.  The variants differ only in mapper.depth_loss (depth-guided sampling stays off).
# The same sweep on ground-truth poses with the oracle's noisy depth: conf/ablation_depth_oracle.yaml.
inherit_from: base.yaml
name: ablation_depth
description: NeRF mapping without depth, with raw depth and with covariance-weighted depth from dense BA (paper Fig. 7)
dataset: {name: synthetic, scene: diorama, frames: 200, width: 320, height: 240}
tracker: {name: dense_ba}
covariance: {name: marginal}
mapper: {name: nerf, depth_guided: false, refine_poses: false}
trainer: {max_steps: 100000, max_time_s: 120, mode: offline, eval_every_s: 20, eval_every_steps: 0}
eval: {held_out_stride: 5, max_views: 8, schedule_views: 2}
log: {tensorboard: false, save_keyframes: true, snapshot_times_s: [120]}   # Fig. 6
sweep:
  variants:
    no depth: {mapper.depth_loss: none}
    raw depth: {mapper.depth_loss: raw}
    weighted depth: {mapper.depth_loss: weighted}
