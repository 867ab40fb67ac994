"""How good are the tracker's depths and their predicted uncertainty?

Takes the latest depth and variance the tracker sent for each keyframe (:func:`keyframe_depths` of
each packet, newer ones replacing older), then compares them with ground truth after the one global
Sim(3) scale (monocular trackers work in their own units):

- ``depth_error_cm``: mean and median absolute depth error over pixels valid in both, and
  ``coverage``, the share of the pixels with ground truth that have a valid depth (the errors are
  over these only: a tracker that sends fewer depths is judged on fewer pixels);
- ``depth_uncertainty.spearman``: rank correlation of the predicted sigma with the absolute error
  (does the tracker know where it is wrong?), and the mean error of the pixels below and above the
  median sigma;
- ``depth_uncertainty.within_1sigma``: the share of pixels whose error is at most one predicted
  sigma (0.68 for calibrated Gaussian errors; near 1 when the sigmas are too large, near 0 when
  too small).

:func:`uncertainty_deciles` goes further for ``experiments/depth_calibration.py``: error against
predicted sigma per tenth of the pixels, and the mean error under the weights ``1 / variance`` the
weighted depth loss gives them (above the plain mean error, the weights favour the worse pixels);
so does :func:`keyframe_scale_drift`, each keyframe's own scale against the map's.
"""

from __future__ import annotations

import numpy as np

from nerfslam.interfaces import KeyframePacket, valid_depth

MAX_PIXELS = 200_000
"""Pixels drawn (evenly) for the rank correlation: plenty for its precision, cheap to rank."""


def keyframe_depths(packet: KeyframePacket) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Frame index -> (depth ``(H, W)``, variance ``(H, W)``), copies, of each keyframe of ``packet``;
    empty when the packet carries no depth."""
    if packet.depths is None:
        return {}
    return {index: (packet.depths[k].numpy().copy(), packet.depth_variances[k].numpy().copy())
            for k, index in enumerate(packet.frame_ids.tolist())}


def _keyframe_pixels(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float):
    """Per keyframe that has ground truth of its size: its depth, the ground truth and the predicted
    sigma ``(P,)`` each, in metres, over the pixels valid in both, and the count of pixels with
    ground truth (arguments as :func:`tracker_depth_metrics`)."""
    for index, (depth, variance) in sorted(depths.items()):
        gt = ground_truth.depth(index)
        if gt is None or gt.shape != depth.shape:
            continue
        valid = valid_depth(depth) & valid_depth(gt)  # a packet's valid depth has a finite, positive variance
        yield depth[valid] * scale, gt[valid], np.sqrt(variance[valid]) * scale, int(valid_depth(gt).sum())


def _errors_and_sigmas(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """Absolute depth error and predicted sigma ``(P,)`` each, in metres, over the pixels valid in
    both the tracker's depth and the ground truth, and the count of pixels with ground truth
    (arguments as :func:`tracker_depth_metrics`)."""
    errors, sigmas = [np.zeros(0)], [np.zeros(0)]
    with_truth = 0
    for depth, gt, sigma, count in _keyframe_pixels(depths, ground_truth, scale):
        errors.append(np.abs(depth - gt))
        sigmas.append(sigma)
        with_truth += count
    return np.concatenate(errors), np.concatenate(sigmas), with_truth


def keyframe_scale_drift(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float) -> dict:
    """How far each keyframe's depth scale strays from the one scale of the trajectory's alignment: a
    diagnostic that uses the ground truth per keyframe (``experiments/depth_calibration.py``), not a
    metric of the tracker.

    A keyframe's ratio is the median of ground truth over its depth on its better-measured half
    (sigma at most the keyframe's median; the rest is mostly the BA's prior).  A monocular map's scale
    drifts along the trajectory; where the predicted sigmas leave that out, the best-measured pixels
    are off by the drift times their depth, far beyond their sigma.  ``within_1sigma_rescaled`` is
    ``within_1sigma`` again with each keyframe's depth times its own ratio: the gap to the plain one
    is what the drift costs the calibration.

    Returns:
        ``{"keyframes", "ratio_std", "ratio_min", "ratio_max", "within_1sigma_rescaled"}`` (arguments
        as :func:`tracker_depth_metrics`), or ``{}`` when no keyframe can be compared.
    """
    ratios, within, pixels = [], 0, 0
    for depth, gt, sigma, _ in _keyframe_pixels(depths, ground_truth, scale):
        if not depth.size:
            continue
        better = sigma <= np.median(sigma)
        ratio = float(np.median(gt[better] / depth[better]))
        ratios.append(ratio)
        within += int(np.sum(np.abs(depth * ratio - gt) <= sigma * ratio))
        pixels += depth.size
    if not ratios:
        return {}
    return {"keyframes": len(ratios), "ratio_std": float(np.std(ratios)), "ratio_min": min(ratios),
            "ratio_max": max(ratios), "within_1sigma_rescaled": within / pixels}


def equal_count_bins(values: np.ndarray, bins: int) -> np.ndarray:
    """Bin index ``(N,)`` of each of ``values (N,)`` among ``bins`` bins of equal count (quantiles of
    the values), 0 the lowest; equal quantiles merge, so there may be fewer bins."""
    edges = np.unique(np.quantile(values, np.linspace(0, 1, bins + 1)))
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, max(len(edges) - 2, 0))


def calibration_bins(sigma: np.ndarray, error: np.ndarray, bins: int = 10, weights: np.ndarray | None = None
                     ) -> dict[str, np.ndarray]:
    """Errors grouped by predicted sigma into ``bins`` bins of equal count (quantiles of sigma).

    Args:
        sigma: ``(N,)`` predicted standard deviations (> 0).
        error: ``(N,)`` signed errors, same units.
        weights: ``(N,)`` optional per-pixel weights (e.g. a loss's ``1 / variance``).

    Returns:
        ``(B,)`` arrays (``B <= bins``; equal quantiles merge): ``count``, ``sigma_rms`` (the RMS the
        predictions claim), ``error_rms``, ``error_median_abs`` and ``within_one_sigma`` (fraction with
        ``|error| <= sigma``: 0.6827 when calibrated and Gaussian); with ``weights``, also
        ``weight_share``, each bin's part of their sum.
    """
    sigma, error = np.asarray(sigma, np.float64), np.asarray(error, np.float64)
    if sigma.shape != error.shape or sigma.ndim != 1 or sigma.size == 0:
        raise ValueError(f"calibration_bins: sigma {sigma.shape} and error {error.shape} must be equal, non-empty 1-D")
    keys = ["count", "sigma_rms", "error_rms", "error_median_abs", "within_one_sigma"]
    if weights is not None:
        weights = np.asarray(weights, np.float64)
        if weights.shape != sigma.shape:
            raise ValueError(f"calibration_bins: weights {weights.shape} must match sigma {sigma.shape}")
        keys.append("weight_share")
    which = equal_count_bins(sigma, bins)
    rows: dict[str, list[float]] = {k: [] for k in keys}
    for b in range(which.max() + 1):
        s, e = sigma[which == b], error[which == b]
        if s.size == 0:
            continue
        rows["count"].append(s.size)
        rows["sigma_rms"].append(float(np.sqrt(np.mean(s**2))))
        rows["error_rms"].append(float(np.sqrt(np.mean(e**2))))
        rows["error_median_abs"].append(float(np.median(np.abs(e))))
        rows["within_one_sigma"].append(float(np.mean(np.abs(e) <= s)))
        if weights is not None:
            rows["weight_share"].append(float(weights[which == b].sum() / weights.sum()))
    return {k: np.asarray(v) for k, v in rows.items()}


def errors_by_depth(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float, bins: int = 4) -> list[dict]:
    """The tracker's depth error per ``bins`` groups of equal pixel count, from the nearest ground
    truth to the farthest: where in depth the error lies, and its sign (``median_ratio < 1``: too
    near, as a low-texture background whose flow DIS fills in from nearer surfaces comes out,
    whatever its sigma says; ``experiments/flow_bias.py`` measures that flow).

    Args:
        depths, ground_truth, scale: as :func:`tracker_depth_metrics`.

    Returns:
        One dict per group, nearest first: ``gt_m`` ``[low, high]`` (its ground-truth depths, metres),
        ``share`` of the pixels, ``median_error_cm`` (absolute), ``median_ratio`` (tracker depth over
        ground truth) and ``median_sigma_cm``; ``[]`` when no pixel can be compared.
    """
    parts = list(_keyframe_pixels(depths, ground_truth, scale))
    if not parts or not sum(len(gt) for _, gt, _, _ in parts):
        return []
    depth, gt, sigma = (np.concatenate(column) for column in list(zip(*parts))[:3])
    which = equal_count_bins(gt, bins)
    groups = []
    for b in range(which.max() + 1):
        inside = which == b
        if inside.any():
            groups.append({"gt_m": [float(gt[inside].min()), float(gt[inside].max())], "share": float(inside.mean()),
                           "median_error_cm": float(np.median(np.abs(depth[inside] - gt[inside])) * 100),
                           "median_ratio": float(np.median(depth[inside] / gt[inside])),
                           "median_sigma_cm": float(np.median(sigma[inside]) * 100)})
    return groups


def uncertainty_deciles(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float,
                        variance_floor: float = 0.0) -> dict:
    """Calibration of the predicted depth sigma per tenth of the pixels sorted by it, and what the
    weighted depth loss makes of it.

    Args:
        depths, ground_truth, scale: as :func:`tracker_depth_metrics`.
        variance_floor: the weighted loss's floor on the variance, map units squared
            (``mapper.depth_variance_floor``).

    Returns:
        ``{"pixels", "mean_error_cm", "weighted_mean_error_cm", "deciles"}``: the mean absolute error
        plain and under the loss's weights ``1 / max(variance, variance_floor)``, and
        :func:`calibration_bins` of the errors with those weights (metres; lists); ``{}`` with fewer
        than 10 pixels.
    """
    error, sigma, _ = _errors_and_sigmas(depths, ground_truth, scale)
    if len(error) < 10:
        return {}
    weight = 1.0 / np.maximum((sigma / scale) ** 2, variance_floor)
    return {
        "pixels": int(len(error)),
        "mean_error_cm": float(error.mean() * 100),
        "weighted_mean_error_cm": float((weight * error).sum() / weight.sum() * 100),
        "deciles": {k: v.tolist() for k, v in calibration_bins(sigma, error, 10, weight).items()},
    }


def tracker_depth_metrics(depths: dict[int, tuple[np.ndarray, np.ndarray]], ground_truth, scale: float) -> dict:
    """Depth error and uncertainty calibration of the tracker's keyframe depths.

    Args:
        depths: frame index -> (depth ``(H, W)`` in map units, variance ``(H, W)`` in map units^2).
        ground_truth: the sequence's ground truth (``depth(i) -> (H, W)`` metres).
        scale: map units -> metres (the Sim(3) scale of the trajectory alignment).

    Returns:
        ``{"depth_error_cm": {"mean", "median", "coverage"}, "depth_uncertainty": {"spearman", "within_1sigma",
        "error_below_median_sigma_cm", "error_above_median_sigma_cm", "pixels"}}``, or ``{}`` when no
        pixel can be compared.
    """
    error, sigma, with_truth = _errors_and_sigmas(depths, ground_truth, scale)
    if not len(error):
        return {}
    step = max(1, len(error) // MAX_PIXELS)
    from scipy.stats import spearmanr  # here, not at the top: scipy.stats adds 0.75 s to every run's start-up

    # A constant sigma (e.g. covariance 'none') ranks nothing: no correlation to report.
    rho = float(spearmanr(sigma[::step], error[::step]).statistic) if np.ptp(sigma) > 0 else None
    below = sigma <= np.median(sigma)
    return {
        "depth_error_cm": {"mean": float(error.mean() * 100), "median": float(np.median(error) * 100),
                           "coverage": len(error) / with_truth},
        "depth_uncertainty": {
            "spearman": rho,
            "within_1sigma": float(np.mean(error <= sigma)),
            "error_below_median_sigma_cm": float(error[below].mean() * 100),
            "error_above_median_sigma_cm": float(error[~below].mean() * 100) if (~below).any() else None,
            "pixels": int(len(error)),
        },
    }
