# The paper's Table 1 on the synthetic benchmark: TSDF-Fusion, sigma-Fusion and ours (NeRF with
# covariance-weighted depth), plus the no-depth NeRF, all from the dense BA tracker's poses, depths
# and covariances, on 8 scenes; both evaluation protocols.  About an hour on a 2-core CPU:
#   nerfslam-exp conf/table_synthetic.yaml --jobs 1
inherit_from: base.yaml
name: table_synthetic
description: Depth L1 and PSNR per scene from the dense BA tracker (paper Table 1)
dataset: {name: synthetic, frames: 200, width: 320, height: 240}
tracker: {name: dense_ba}
covariance: {name: marginal}
mapper: {name: nerf, depth_loss: weighted, refine_poses: true}
trainer: {max_steps: 100000, max_time_s: 120, mode: offline, eval_every_s: 60, eval_every_steps: 0}
eval: {held_out_stride: 5, max_views: 8, schedule_views: 2}
log: {tensorboard: false, save_keyframes: true, snapshot_times_s: [60]}   # what Fig. 1 and 5 need
sweep:
  variants:
    TSDF-Fusion: {mapper.name: tsdf, mapper.voxels: 256}
    sigma-Fusion: {mapper.name: sigma_fusion, mapper.voxels: 256}
    NeRF (no depth): {mapper.depth_loss: none}
    ours: {mapper.depth_loss: weighted}
  grid:
    dataset.scene: [diorama, office, lounge, studio, library, kitchen, gallery, attic]
