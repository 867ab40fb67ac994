# Offline against concurrent tracking and mapping (the paper's system, Sec. 3.3): the pipeline of
# conf/slam.yaml, the same tracker and the same 120 s of mapping after the last frame, on two
# synthetic scenes.  Concurrent results depend on the machine's timing (see
# nerfslam/engine/trainer.py).  conf/online_tum.yaml does the same on the shared TUM clip.
#   nerfslam-exp conf/online.yaml --jobs 1
inherit_from: slam.yaml
name: online
description: Offline against concurrent tracking and mapping (dense BA + NeRF, weighted depth)
sweep:
  variants:
    offline: {trainer.mode: offline, mapper.bounds_padding: 0.05}   # the box from every keyframe, as in the offline tables
    concurrent: {trainer.mode: concurrent}
  grid:
    dataset.scene: [diorama, office]
