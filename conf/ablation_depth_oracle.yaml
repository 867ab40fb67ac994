# Paper Fig. 7: does the depth loss help, and does weighting it by the tracker's depth variance help
# more?  Ground-truth poses from the oracle tracker with its noisy depth and per-pixel variances
# (heteroscedastic noise plus gross outliers, some of them flagged by a large variance); the NeRF
# mapper trains on every keyframe for 120 s of mapping time, evaluated every 20 s.  The three variants
# differ only in mapper.depth_loss (depth-guided sampling stays off).  Expected ordering: weighted
# depth has the Depth L1 of raw depth or better at a PSNR at least as high; no depth an L1 >= 1.5x
# worse.  conf/ablation_depth.yaml runs the same sweep on the dense BA tracker's estimates.
inherit_from: base.yaml
name: ablation_depth_oracle
description: NeRF mapping without depth, with raw depth and with covariance-weighted depth (paper Fig. 7)
dataset: {name: synthetic, scene: diorama, frames: 200, width: 320, height: 240}
tracker: {name: oracle, poses: gt, depth: noisy}
mapper: {name: nerf, depth_guided: false, refine_poses: false}
trainer: {max_steps: 100000, max_time_s: 120, mode: offline, eval_every_s: 20, eval_every_steps: 0}
eval: {held_out_stride: 5, max_views: 8, schedule_views: 2}
log: {tensorboard: false, save_keyframes: true, snapshot_times_s: [120]}   # Fig. 6
sweep:
  variants:
    no depth: {mapper.depth_loss: none}
    raw depth: {mapper.depth_loss: raw}
    weighted depth: {mapper.depth_loss: weighted}
