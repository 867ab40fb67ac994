"""Line segments that draw cameras and trajectories in a 3D view (pyvista's ``add_lines`` and the
WebGL page of :mod:`nerfslam.mesh.view` both take segment endpoints in pairs)."""

from __future__ import annotations

import numpy as np

from nerfslam.geometry.camera import Intrinsics


def image_corners(intrinsics: Intrinsics, depth: float) -> np.ndarray:
    """``(4, 3)`` camera-frame points of the image corners at z-``depth``."""
    w, h = intrinsics.width, intrinsics.height
    return intrinsics.unproject(np.array([0.0, w, w, 0.0]), np.array([0.0, 0.0, h, h])) * depth


def frustum_segments(c2w: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """``(K * 16, 3)`` endpoints of 8 segments per camera of ``c2w (K, 4, 4)``: apex to each of the
    camera-frame ``corners (4, 3)``, and the rectangle through them."""
    segments = []
    for pose in np.asarray(c2w, dtype=np.float64):
        world = corners @ pose[:3, :3].T + pose[:3, 3]
        for i in range(4):
            segments += [pose[:3, 3], world[i], world[i], world[(i + 1) % 4]]
    return np.asarray(segments, dtype=np.float64).reshape(-1, 3)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """``(2 (N - 1), 3)`` endpoints of the segments joining consecutive finite ``points (N, 3)``."""
    points = points[np.isfinite(points).all(axis=1)]
    return np.repeat(points, 2, axis=0)[1:-1] if len(points) > 1 else np.empty((0, 3))
