"""How good are the tracker's depths and their predicted uncertainty?

Collects the latest depth and variance the tracker sent for each keyframe, then compares them with
ground truth after the one global Sim(3) scale (monocular trackers work in their own units):

- ``depth_error_cm``: mean and median absolute depth error over pixels valid in both;
- ``depth_uncertainty.spearman``: rank correlation of the predicted sigma with the absolute error
  (does the tracker know where it is wrong?), and the mean error of the pixels below and above the
  median sigma.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import spearmanr

from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.tracking.packet import KeyframePacket

MAX_PIXELS = 200_000
"""Pixels drawn (evenly) for the rank correlation: plenty for its precision, cheap to rank."""


class TrackerDepthCollector(Callback):
    """Keeps the newest depth and variance of every keyframe from the packets (``(H, W)`` each)."""

    def __init__(self) -> None:
        self.depths: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None:
        if packet.depths is None:
            return
        for k, index in enumerate(packet.frame_ids.tolist()):
            self.depths[index] = (packet.depths[k].numpy().copy(), packet.depth_variances[k].numpy().copy())


def tracker_depth_metrics(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float) -> dict:
    """Depth error and uncertainty calibration of the tracker's keyframe depths.

    Args:
        depths: frame index -> (depth ``(H, W)`` in map units, variance ``(H, W)`` in map units^2).
        ground_truth: the sequence's ground truth (``depth(i) -> (H, W)`` metres).
        scale: map units -> metres (the Sim(3) scale of the trajectory alignment).

    Returns:
        ``{"depth_error_cm": {"mean", "median"}, "depth_uncertainty": {"spearman", "error_below_median_sigma_cm",
        "error_above_median_sigma_cm", "pixels"}}``, or ``{}`` when no pixel can be compared.
    """
    errors, sigmas = [], []
    for index, (depth, variance) in sorted(depths.items()):
        gt = ground_truth.depth(index)
        if gt is None or gt.shape != depth.shape:
            continue
        valid = np.isfinite(depth) & (depth > 0) & np.isfinite(variance) & (variance > 0) & np.isfinite(gt) & (gt > 0)
        errors.append(np.abs(depth[valid] * scale - gt[valid]))
        sigmas.append(np.sqrt(variance[valid]) * scale)
    if not errors or not sum(len(e) for e in errors):
        return {}
    error, sigma = np.concatenate(errors), np.concatenate(sigmas)
    step = max(1, len(error) // MAX_PIXELS)
    # A constant sigma (e.g. covariance 'none') ranks nothing: no correlation to report.
    rho = float(spearmanr(sigma[::step], error[::step]).statistic) if np.ptp(sigma) > 0 else None
    below = sigma <= np.median(sigma)
    return {
        "depth_error_cm": {"mean": float(error.mean() * 100), "median": float(np.median(error) * 100)},
        "depth_uncertainty": {
            "spearman": rho,
            "error_below_median_sigma_cm": float(error[below].mean() * 100),
            "error_above_median_sigma_cm": float(error[~below].mean() * 100) if (~below).any() else None,
            "pixels": int(len(error)),
        },
    }
