"""Shared fixtures: one tiny generated scene (64x48, 8 frames) for every data test."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from nerfslam.data.backproject import backproject_depth
from nerfslam.data.synthetic.generate import generate_scene
from nerfslam.geometry.camera import Intrinsics

TINY = {"scene": "diorama", "seed": 0, "frames": 8, "width": 64, "height": 48}


@pytest.fixture(scope="session")
def tiny_params() -> dict:
    """What :func:`tiny_scene` was generated from."""
    return dict(TINY)


@pytest.fixture(scope="session")
def residuals():
    """:func:`reprojection_residuals`, for the tests."""
    return reprojection_residuals


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A generated scene in the Replica layout (read-only: copy it before changing it)."""
    return generate_scene(tmp_path_factory.mktemp("synthetic") / "diorama", **TINY)


@pytest.fixture
def scene_copy(tiny_scene, tmp_path) -> Path:
    """A private copy of :func:`tiny_scene` that a test may damage."""
    return Path(shutil.copytree(tiny_scene, tmp_path / "diorama"))


def reprojection_residuals(depth_i: np.ndarray, depth_j: np.ndarray, intrinsics: Intrinsics,
                           c2w_i: np.ndarray, c2w_j: np.ndarray) -> np.ndarray:
    """``|z_ij - depth_j|`` (metres) for the valid pixels of ``depth_i (H, W)`` that land inside frame j.

    ``z_ij`` is the point's depth in camera j; ``depth_j`` is read there by bilinear interpolation of
    inverse depth (exact on planes), only where its four neighbours are valid and within 5 % of each
    other (not across a depth edge).
    """
    points, _ = backproject_depth(depth_i, intrinsics, c2w_i)
    w2c = np.linalg.inv(c2w_j)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    cam = cam[cam[:, 2] > 1e-6]
    z = cam[:, 2]
    u = intrinsics.fx * cam[:, 0] / z + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / z + intrinsics.cy
    inside = (u >= 0) & (u <= intrinsics.width - 1) & (v >= 0) & (v <= intrinsics.height - 1)
    u, v, z = u[inside], v[inside], z[inside]
    u0 = np.minimum(np.floor(u).astype(int), intrinsics.width - 2)
    v0 = np.minimum(np.floor(v).astype(int), intrinsics.height - 2)
    du, dv = u - u0, v - v0
    corners = np.stack([depth_j[v0, u0], depth_j[v0, u0 + 1], depth_j[v0 + 1, u0], depth_j[v0 + 1, u0 + 1]], 1)
    ok = (np.isfinite(corners) & (corners > 0)).all(1)
    ok[ok] &= corners[ok].max(1) < 1.05 * corners[ok].min(1)
    inverse = 1 / corners[ok]
    weights = np.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv], 1)[ok]
    return np.abs(z[ok] - 1 / (inverse * weights).sum(1))
