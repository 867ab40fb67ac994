# TUM RGB-D sequence folder (nerfslam.data.formats.tum.TUMConfig): rgb.txt, depth.txt,
# groundtruth.txt (+ associations.txt when present); depth / depth_scale (TUM: 5000).
name: tum
path: ""                # e.g. data/rgbd_dataset_freiburg3_teddy
camera: auto            # auto (from the folder name), fr1, fr2, fr3, ros
associate_tolerance: 0.02
pose_tolerance: 0.02
missing_pose: skip      # skip (with a warning) or error
start: 0
stop: -1
stride: 1
width: 0
height: 0
fx: 0.0                 # explicit intrinsics of the files (pixels), all four or none, replace the camera preset
fy: 0.0
cx: 0.0
cy: 0.0
image_width: 640        # size of the files, with explicit intrinsics
image_height: 480
distortion: null        # lens k1 k2 p1 p2 [k3 [k4 k5 k6]] (OpenCV) taken out of every frame; null: the camera
                        # preset's (fr1, fr2: TUM's published ones; fr3, ros: none); []: none
fps: 30.0
depth_scale: 5000.0     # depth PNG units per metre: TUM's 5000; 1000 for millimetre PNGs
