# Defaults every experiment inherits (experiments name this file in inherit_from).
# Component groups pick a registered component by name; each component's own keys and defaults
# are documented in its config dataclass and in conf/<group>/<name>.yaml.
seed: 0
device: auto
dataset:
  name: synthetic
  scene: diorama
tracker:
  name: oracle
covariance:
  name: marginal
mapper:
  name: nerf
trainer:
  max_steps: 1000
  max_time_s: 120
  mode: interleaved        # offline | interleaved | concurrent (see nerfslam/engine/trainer.py)
  frames_per_step: 1
  eval_every_s: 10
eval:
  protocols: [train_views, held_out, novel_views]   # novel_views where the dataset has them (synthetic)
  held_out_stride: 5
  schedule_views: 4
  schedule_pixel_stride: 3  # the evaluations during the run score every this-many-th pixel (the final one all)
  mesh_metrics: true        # mesh the map at the end and score it against the dataset's mesh, when it has one
  mesh_resolution: 256
