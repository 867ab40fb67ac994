"""The scene box: from posed depth maps, and grown by a margin.  The one bounds policy of the
project: the NeRF and fusion mappers (when no box is given) and the ground truth (without a mesh) all
find their box with :func:`bounds_from_views` and grow it with :func:`pad_bounds`."""

from __future__ import annotations

import math

import numpy as np
import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import valid_depth

TRIM = 0.005
"""Quantile trimmed at each end of the back-projected points, so that stray depths (outliers, far
walls seen through a window) do not inflate the box."""
POINTS_PER_VIEW = 4096
"""About this many pixels of each view are back-projected: plenty for the quantiles."""


def bounds_from_views(poses: torch.Tensor, depths: torch.Tensor | None, intrinsics: Intrinsics) -> np.ndarray:
    """Box ``(2, 3)`` (min corner, max corner) enclosing the camera centres of ``poses (K, 4, 4)``
    (camera-to-world) and the :data:`TRIM` / ``1 - TRIM`` quantiles of the back-projected valid pixels
    of ``depths (K, H, W)`` (z-depth; None: the cameras only), in the poses' frame and units.

    Raises:
        ValueError: no valid depth and fewer than two cameras: nothing spans a box.
    """
    centres = poses[:, :3, 3].double()
    points = [centres]
    if depths is not None:
        step = max(1, int(math.sqrt(intrinsics.width * intrinsics.height / POINTS_PER_VIEW)))
        rays = intrinsics.rays(dtype=torch.float64, device=poses.device)[::step, ::step]
        # Subsample before the float64 copy: a mapper's store holds every view at full resolution.
        for pose, depth in zip(poses.double(), depths[:, ::step, ::step].double()):
            valid = valid_depth(depth)
            cam = rays[valid] * depth[valid][:, None]
            points.append(cam @ pose[:3, :3].T + pose[:3, 3])
    if sum(len(p) for p in points[1:]) == 0 and len(centres) < 2:
        raise ValueError("scene bounds: the views have neither valid depth nor two cameras to span a box")
    cloud = torch.cat(points)
    lo = torch.minimum(torch.quantile(cloud, TRIM, dim=0), centres.amin(0))
    hi = torch.maximum(torch.quantile(cloud, 1 - TRIM, dim=0), centres.amax(0))
    return torch.stack([lo, hi]).cpu().numpy()


def pad_bounds(bounds: np.ndarray, padding: float) -> np.ndarray:
    """``bounds (2, 3)`` grown by ``padding`` times their extent on each side (per axis; an axis of
    no extent counts as 1 mm)."""
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (2, 3) or not np.all(bounds[1] >= bounds[0]):
        raise ValueError(f"scene bounds must be (2, 3) min and max corners, got {bounds.tolist()}")
    pad = padding * np.maximum(bounds[1] - bounds[0], 1e-3)
    return np.stack([bounds[0] - pad, bounds[1] + pad])
