"""How good are the tracker's depths and their predicted uncertainty?

Collects the latest depth and variance the tracker sent for each keyframe, then compares them with
ground truth after the one global Sim(3) scale (monocular trackers work in their own units):

- ``depth_error_cm``: mean and median absolute depth error over pixels valid in both;
- ``depth_uncertainty.spearman``: rank correlation of the predicted sigma with the absolute error
  (does the tracker know where it is wrong?), and the mean error of the pixels below and above the
  median sigma.

:func:`uncertainty_deciles` goes further for ``experiments/depth_calibration.py``: error against
predicted sigma per tenth of the pixels, and the mean error under the weights ``1 / variance`` the
weighted depth loss gives them (worse than the plain mean error means the weighting hurts).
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


def _errors_and_sigmas(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Absolute depth error and predicted sigma ``(P,)`` each, in metres, over the pixels valid in
    both the tracker's depth and the ground truth (arguments as :func:`tracker_depth_metrics`)."""
    errors, sigmas = [np.zeros(0)], [np.zeros(0)]
    for index, (depth, variance) in sorted(depths.items()):
        gt = ground_truth.depth(index)
        if gt is None or gt.shape != depth.shape:
            continue
        valid = np.isfinite(depth) & (depth > 0) & np.isfinite(variance) & (variance > 0) & np.isfinite(gt) & (gt > 0)
        errors.append(np.abs(depth[valid] * scale - gt[valid]))
        sigmas.append(np.sqrt(variance[valid]) * scale)
    return np.concatenate(errors), np.concatenate(sigmas)


def uncertainty_deciles(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float,
                        variance_floor: float = 0.0) -> dict:
    """Calibration of the predicted depth sigma, per tenth of the pixels sorted by it.

    Args:
        depths, ground_truth, scale: as :func:`tracker_depth_metrics`.
        variance_floor: the weighted loss's floor on the variance, map units squared
            (``mapper.depth_variance_floor``).

    Returns:
        ``{"pixels", "mean_error_cm", "weighted_mean_error_cm", "deciles": [{"sigma_cm", "rms_error_cm",
        "mean_error_cm", "weight_share"}, ...]}``: ``sigma_cm`` is the root mean variance of the tenth,
        ``weight_share`` its part of the total weight ``1 / max(variance, variance_floor)``, and
        ``weighted_mean_error_cm`` the error averaged with those weights; ``{}`` without pixels.
    """
    error, sigma = _errors_and_sigmas(depths, ground_truth, scale)
    if len(error) < 10:
        return {}
    weight = 1.0 / np.maximum((sigma / scale) ** 2, variance_floor)
    order = np.argsort(sigma, kind="stable")
    deciles = []
    for part in np.array_split(order, 10):
        deciles.append({
            "sigma_cm": float(np.sqrt(np.mean(sigma[part] ** 2)) * 100),
            "rms_error_cm": float(np.sqrt(np.mean(error[part] ** 2)) * 100),
            "mean_error_cm": float(error[part].mean() * 100),
            "weight_share": float(weight[part].sum() / weight.sum()),
        })
    return {
        "pixels": int(len(error)),
        "mean_error_cm": float(error.mean() * 100),
        "weighted_mean_error_cm": float((weight * error).sum() / weight.sum() * 100),
        "deciles": deciles,
    }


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
    error, sigma = _errors_and_sigmas(depths, ground_truth, scale)
    if not len(error):
        return {}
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
