# Generated synthetic benchmark (nerfslam.data.synthetic.dataset.SyntheticConfig): rendered on first
# use into the cache ($NERFSLAM_CACHE or ~/.cache/nerfslam/synthetic), then read as Replica layout.
name: synthetic
scene: diorama          # diorama office lounge studio library kitchen gallery attic workshop bedroom
seed: 0
frames: 200             # 30 fps
width: 320
height: 240
supersample: 4          # rays per side of an edge pixel
cache_dir: ""           # "" = $NERFSLAM_CACHE or ~/.cache/nerfslam/synthetic
start: 0
stop: -1
stride: 1
path: ""                # "" = a folder under cache_dir named after the scene
fps: 30.0
