# The full pipeline, once: dense monocular BA tracker (DIS flow, Schur-complement BA, marginal
# covariances) feeding the NeRF mapper with covariance-weighted depth.  Point it at your data:
#   nerfslam-exp conf/slam.yaml dataset=tum dataset.path=/data/rgbd_dataset_freiburg3_teddy
inherit_from: base.yaml
name: slam
description: Dense BA tracker + NeRF mapper with weighted depth (the paper's pipeline)
dataset: {name: synthetic, scene: diorama, frames: 200, width: 320, height: 240}
tracker: {name: dense_ba}
covariance: {name: marginal}
# Tracking and mapping run at the same time (trainer.mode: concurrent, one core each): the mapper
# starts with the first keyframes, so the field's box, derived from the two keyframes received by
# then, is padded by its whole extent per side for what later keyframes see (a camera that turns
# round sees what lay behind it; with half the extent, later keyframes' surfaces fell outside the
# box on diorama and office, see results/README).  After the last frame the mapper trains for
# max_time_s more seconds.  Replay a recording at its own rate with trainer.realtime=true
# (trainer.realtime_policy: queue or drop).
mapper: {name: nerf, depth_loss: weighted, refine_poses: true, bounds_padding: 1.0}
trainer: {mode: concurrent, max_steps: 100000, max_time_s: 120, eval_every_s: 40, eval_every_steps: 0}
eval: {held_out_stride: 5, max_views: 8, schedule_views: 2}
log: {tensorboard: true}
