# The paper's Table 1 on a user's Replica copy (iMAP / NICE-SLAM layout): TSDF-Fusion, sigma-Fusion,
# the no-depth NeRF and ours, all from the dense BA tracker, on the 8 scenes of the paper; both
# evaluation protocols.  Replica is not bundled (it cannot be downloaded here); point it at yours:
#   nerfslam-exp conf/table_replica.yaml dataset.root=/data/Datasets/Replica --jobs 1
# Frames are resized to 320x240 (the intrinsics follow); the first 400 frames of each scene.
inherit_from: table_synthetic.yaml
name: table_replica
description: Depth L1 and PSNR per Replica scene from the dense BA tracker (paper Table 1)
dataset: {name: replica, root: "", stop: 400, width: 320, height: 240}
sweep:
  grid:
    dataset.scene: [room0, room1, room2, office0, office1, office2, office3, office4]
