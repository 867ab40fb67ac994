"""Validation of what a dataset file holds: rigid poses, increasing timestamps, usable depth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerfslam.data.errors import DataError

RIGID_TOLERANCE = 1e-4
"""Largest deviation of ``R^T R`` from the identity accepted as rigid (files store rounded values)."""


def check_rigid(pose: np.ndarray, file: Path, where: str) -> None:
    """Raise :class:`DataError` unless ``pose (4, 4)`` is a finite rigid transform.

    ``where`` names the row or frame in ``file`` (e.g. ``"line 3"``, ``"frame 12"``).
    """
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise DataError(f"{file}: {where}: pose is not a finite 4x4 matrix")
    R = pose[:3, :3]
    deviation = np.abs(R.T @ R - np.eye(3)).max()
    if deviation > RIGID_TOLERANCE or np.linalg.det(R) < 0:
        raise DataError(
            f"{file}: {where}: pose is not a rigid transform (|R^T R - I| = {deviation:.2g}, "
            f"det R = {np.linalg.det(R):.4g})"
        )
    if np.abs(pose[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOLERANCE:
        raise DataError(f"{file}: {where}: pose's last row is {pose[3].tolist()}, expected [0, 0, 0, 1]")


def check_increasing(timestamps: np.ndarray, file: Path, what: str = "line") -> None:
    """Raise :class:`DataError` at the first timestamp of ``timestamps (N,)`` that is not later than
    the one before it (unsorted or duplicate); ``what`` is how ``file`` counts its rows."""
    steps = np.diff(timestamps)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        k = int(bad[0])
        kind = "duplicate" if steps[k] == 0 else "unsorted"
        raise DataError(
            f"{file}: {what} {k + 1}: {kind} timestamp {float(timestamps[k + 1])!r} after {float(timestamps[k])!r}"
        )


def check_depth(depth: np.ndarray, file: Path, frame: int) -> None:
    """Raise :class:`DataError` when ``depth (H, W)`` holds non-finite or negative values."""
    finite = np.isfinite(depth)
    if not finite.all():
        raise DataError(f"{file}: frame {frame}: {int((~finite).sum())} non-finite depth values")
    if (depth < 0).any():
        raise DataError(f"{file}: frame {frame}: {int((depth < 0).sum())} negative depth values")
