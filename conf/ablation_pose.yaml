# Paper Fig. 5: what depth supervision and pose accuracy do to the map.  The oracle tracker gives
# ground-truth or noisy keyframe poses (1 deg / 2 cm per axis) and exact depth or none; with noisy
# poses the NeRF mapper refines them jointly with the field (mapper.refine_poses), so the keyframe
# ATE after mapping should be below the tracker's.  `ours` is the full pipeline: the dense BA
# tracker's poses, depths and covariances with weighted depth and pose refinement.  Each run maps
# for 120 s.
inherit_from: base.yaml
name: ablation_pose
description: Ground-truth vs noisy poses, with and without ground-truth depth (paper Fig. 5)
dataset: {name: synthetic, scene: diorama, frames: 200, width: 320, height: 240}
tracker: {name: oracle, poses: gt, depth: gt}
mapper: {name: nerf, depth_loss: weighted, depth_guided: false, refine_poses: false}
trainer: {max_steps: 100000, max_time_s: 120, mode: offline, eval_every_s: 20, eval_every_steps: 0}
eval: {held_out_stride: 5, max_views: 8, schedule_views: 2}
log: {tensorboard: false, snapshot_times_s: [60]}   # Fig. 5: the renders after 60 s
sweep:
  variants:
    gt pose + gt depth: {tracker.poses: gt, tracker.depth: gt}
    gt pose + no depth: {tracker.poses: gt, tracker.depth: none, mapper.depth_loss: none}
    noisy pose + no depth: {tracker.poses: noisy, tracker.depth: none, mapper.depth_loss: none, mapper.refine_poses: true}
    noisy pose + gt depth: {tracker.poses: noisy, tracker.depth: gt, mapper.refine_poses: true}
    ours: {tracker.name: dense_ba, covariance.name: marginal, mapper.refine_poses: true}
