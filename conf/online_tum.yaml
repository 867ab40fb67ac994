# conf/online.yaml on the shared TUM teddy clip (100 frames at 30 Hz, resized to 320x240), plus the
# clip replayed in real time at 30 Hz and at 15 Hz (every second frame), dropping the frames the
# tracker cannot take in time.  From the repository root, with the shared data beside it:
#   nerfslam-exp conf/online_tum.yaml --jobs 1
inherit_from: slam.yaml
name: online_tum
description: Offline, concurrent and real-time concurrent runs on TUM fr3 teddy (dense BA + NeRF, weighted depth)
dataset: {name: tum, path: ../shared/data/tum_fr3_teddy, width: 320, height: 240}
sweep:
  variants:
    offline: {trainer.mode: offline, mapper.bounds_padding: 0.05}   # the box from every keyframe, as in the offline tables
    concurrent: {trainer.mode: concurrent}
    real time 30 Hz: {trainer.realtime: true, trainer.realtime_policy: drop}
    real time 15 Hz: {trainer.realtime: true, trainer.realtime_policy: drop, dataset.stride: 2}
