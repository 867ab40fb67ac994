# Replica layout of iMAP / NICE-SLAM (nerfslam.data.formats.replica.ReplicaConfig):
# results/frame%06d.jpg|png, results/depth%06d.png, traj.txt, cam_params.json (scene folder or parent).
name: replica
path: ""                # the scene folder, e.g. data/Replica/room0 (set dataset.path=...)
fps: 30.0
start: 0
stop: -1
stride: 1
width: 0                # 0 = native (1200x680 for Replica); intrinsics scale with the resize
height: 0
camera: cam_params      # no cam_params.json: give fx, fy, cx, cy (+ image_width, image_height, depth_scale) or use replica_default
root: ""                # or: a folder of scene folders (NICE-SLAM's Datasets/Replica) ...
scene: ""               # ... and the scene under it (room0, office0, ...); then path is not used
fx: 0.0                 # explicit intrinsics of the files (pixels), all four or none, replace cam_params.json
fy: 0.0
cx: 0.0
cy: 0.0
image_width: 1200        # size of the files, with explicit intrinsics
image_height: 680
distortion: null        # lens k1 k2 p1 p2 [k3 [k4 k5 k6]] (OpenCV) taken out of every frame; null or []: none
depth_scale: 6553.5      # depth PNG units per metre where cam_params.json has no camera.scale (or with explicit intrinsics)
