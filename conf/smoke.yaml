# A quick end-to-end check of an install: a small synthetic scene, ground-truth poses with noisy
# depth from the oracle tracker, fused by TSDF-Fusion and sigma-Fusion at low resolution.
# Finishes in well under a minute on a 2-core laptop CPU; the tests run it too.
inherit_from: base.yaml
name: smoke
description: Install check - TSDF-Fusion vs sigma-Fusion on a small synthetic scene
dataset: {name: synthetic, scene: diorama, frames: 40, width: 160, height: 120, supersample: 2}
tracker: {name: oracle, poses: gt, depth: noisy}
mapper: {name: tsdf, voxels: 96, truncation_voxels: 4}
trainer: {max_steps: 200, max_time_s: 0, mode: offline, eval_every_s: 0, eval_every_steps: 0}
eval: {held_out_stride: 4, max_views: 6}
log: {tensorboard: false}
sweep:
  variants:
    TSDF-Fusion: {mapper.name: tsdf, mapper.voxels: 96, mapper.truncation_voxels: 4}
    sigma-Fusion: {mapper.name: sigma_fusion, mapper.voxels: 96, mapper.truncation_voxels: 4}
