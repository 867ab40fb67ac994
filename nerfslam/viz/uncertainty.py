"""The tracker's depth uncertainty: thresholded point clouds of its window, and how well its
predicted sigma matches the actual depth error (calibration)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from nerfslam.data.backproject import backproject_depth
from nerfslam.data.images import resize_depth
from nerfslam.interfaces import valid_depth
from nerfslam.viz.run_files import KeyframeWindow, map_unit, open_sequence, read_keyframes, read_results

GAUSSIAN_ONE_SIGMA = 0.6827
"""Fraction of a Gaussian's mass within one standard deviation: what a calibrated sigma gives."""


def depth_sigma(window: KeyframeWindow) -> np.ndarray:
    """Predicted depth standard deviation ``(K, H, W)`` in map units, NaN where the depth is invalid."""
    window.require_depth()
    valid = valid_depth(window.depths)  # where a packet's depth is valid its variance is finite
    return np.where(valid, np.sqrt(np.maximum(window.depth_variances, 0.0)), np.nan).astype(np.float32)


def window_points(window: KeyframeWindow, max_sigma: float | None = None, stride: int = 1
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every keyframe's depth into the map frame.

    Args:
        window: the tracker's window, with depths.
        max_sigma: keep pixels whose predicted sigma is at most this (map units); None keeps all.
        stride: keep every ``stride``-th pixel along each image axis.

    Returns:
        ``points (M, 3)`` float64 map coordinates and their ``colours (M, 3)`` float32 in [0, 1].
    """
    sigma = depth_sigma(window)
    points, colours = [], []
    for depth, s, image, pose in zip(window.depths, sigma, window.images, window.poses):
        keep = np.isfinite(s) if max_sigma is None else np.isfinite(s) & (s <= max_sigma)
        sub = np.zeros_like(keep)
        sub[::stride, ::stride] = True
        xyz, valid = backproject_depth(np.where(keep & sub, depth, 0.0), window.intrinsics, pose)
        points.append(xyz)
        colours.append(image[valid])
    return np.concatenate(points), np.concatenate(colours).astype(np.float32)


@dataclasses.dataclass
class DepthErrors:
    """Per-pixel predicted sigma and actual error of the tracker's last window, in metres.

    Attributes:
        sigma: ``(N,)`` predicted standard deviation.
        error: ``(N,)`` signed error, estimate minus ground truth.
        scale: factor applied to map units to get metres (1 for a tracker mapping in world units).
    """

    sigma: np.ndarray
    error: np.ndarray
    scale: float


def depth_errors(run_dir: Path) -> DepthErrors:
    """Compare the saved window's depths with the dataset's ground-truth depth.

    The dataset is rebuilt from the run's config.  A tracker with its own map scale is brought to
    metres by the evaluation's Sim(3) scale (``metrics.sim3_scale`` in results.json); without one
    (no keyframe had a ground-truth pose, or the run ended before its evaluation) its depths have no
    metric scale to compare, and this raises ValueError.
    """
    window = read_keyframes(run_dir)
    sigma = depth_sigma(window)
    scale = 1.0
    if map_unit(run_dir) != "m":
        scale = read_results(run_dir).get("metrics", {}).get("sim3_scale")
        if scale is None:
            raise ValueError(f"{run_dir}: its tracker maps in its own units and results.json has no metrics.sim3_scale "
                             "(no keyframe with a ground-truth pose, or no evaluation): its depths cannot be put in metres")
        scale = float(scale)
    ground_truth = open_sequence(run_dir).ground_truth
    all_sigma, all_error = [], []
    for k, frame_id in enumerate(window.frame_ids.tolist()):
        gt = ground_truth.depth(frame_id)
        if gt is None:
            continue
        gt = resize_depth(gt, window.intrinsics.width, window.intrinsics.height)
        ok = np.isfinite(sigma[k]) & np.isfinite(gt) & (gt > 0)
        all_sigma.append(scale * sigma[k][ok])
        all_error.append(scale * window.depths[k][ok] - gt[ok])
    if not all_sigma or not sum(len(s) for s in all_sigma):
        raise ValueError(f"{run_dir}: no keyframe pixel has both a tracker depth and a ground-truth depth")
    return DepthErrors(np.concatenate(all_sigma), np.concatenate(all_error), scale)
