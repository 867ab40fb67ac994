# TSDF-Fusion vs sigma-Fusion (Rosinol et al., WACV 2023) on the oracle tracker's noisy depth:
# the fusion half of the paper's Table 1, on three synthetic scenes.  Depth variance weights
# (1/sigma^2) should lower the Depth L1 on every scene.
inherit_from: base.yaml
name: table_fusion
description: TSDF-Fusion vs sigma-Fusion on noisy oracle depth (Table 1 layout)
dataset: {name: synthetic, frames: 200, width: 320, height: 240}
tracker: {name: oracle, poses: gt, depth: noisy}
mapper: {name: tsdf, voxels: 256}
trainer: {max_steps: 1000, max_time_s: 0, mode: offline, eval_every_s: 0, eval_every_steps: 0}
eval: {held_out_stride: 10, max_views: 10}
log: {tensorboard: false, save_keyframes: true}   # what Fig. 1 needs
sweep:
  variants:
    TSDF-Fusion: {mapper.name: tsdf, mapper.voxels: 256}
    sigma-Fusion: {mapper.name: sigma_fusion, mapper.voxels: 256}
  grid:
    dataset.scene: [diorama, office, lounge]
