# transforms.json of NeRF / instant-ngp / Cube-Diorama (nerfslam.data.formats.transforms.TransformsConfig);
# OpenGL poses converted to OpenCV; depth_path frames scaled by integer_depth_scale.
name: transforms
path: ""                # the transforms.json or its folder
fps: 30.0
start: 0
stop: -1
stride: 1
width: 0
height: 0
depth_scale: 0.0        # metres per depth PNG unit without integer_depth_scale (0 = millimetres)
frame_order: auto       # file (as listed), name (by file_path), auto (whichever makes the shorter camera path)
