"""Depth maps to world points."""

from __future__ import annotations

import numpy as np

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import valid_depth


def backproject_depth(depth: np.ndarray, intrinsics: Intrinsics, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of the valid pixels of a z-depth map.

    Args:
        depth: ``(H, W)`` z-depth in metres; 0 or NaN marks an invalid pixel.
        intrinsics: of ``depth``.
        c2w: ``(4, 4)`` camera-to-world, OpenCV axes.

    Returns:
        points: ``(M, 3)`` float64 world coordinates, in row-major pixel order.
        valid: ``(H, W)`` bool, the pixels the points come from.
    """
    valid = valid_depth(depth)
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    cam = intrinsics.unproject(u, v, z)
    return cam @ c2w[:3, :3].T + c2w[:3, 3], valid
