"""Image, depth and trajectory metrics: PSNR, SSIM, Depth L1 (cm), ATE RMSE.

All functions take torch tensors on any device and return Python floats. Images are float in [0, 1];
depths are metric z-depths where 0 or NaN marks an invalid pixel (the project's convention).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F

from nerfslam.geometry.align import Sim3, umeyama

# Wang et al. (2004) constants for a data range of 1.
_SSIM_C1 = 0.01**2
_SSIM_C2 = 0.03**2


def _check_same_shape(pred: torch.Tensor, target: torch.Tensor, name: str) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"{name}: pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")


def _check_images(pred: torch.Tensor, target: torch.Tensor, name: str) -> None:
    """Same shape and finite values: a NaN colour is a renderer bug, not a bad score."""
    _check_same_shape(pred, target, name)
    for label, image in (("pred", pred), ("target", target)):
        if not torch.isfinite(image).all():
            raise ValueError(f"{name}: {label} image contains NaN or infinite values")


def psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1] (peak value 1).

    Args:
        pred: ``(H, W, 3)`` rendered image.
        target: ``(H, W, 3)`` reference image.
        mask: optional ``(H, W)`` bool; the mean squared error is taken over these pixels only.

    Returns:
        ``-10 log10(MSE)``; ``inf`` when the images are identical on the evaluated pixels.
    """
    _check_same_shape(pred, target, "psnr")
    diff = (pred.to(torch.float64) - target.to(device=pred.device, dtype=torch.float64)).pow(2)
    if mask is not None:
        if mask.shape != pred.shape[:2]:
            raise ValueError(f"psnr: mask shape {tuple(mask.shape)} does not match image size {tuple(pred.shape[:2])}")
        mask = mask.to(device=pred.device, dtype=torch.bool)
        if not mask.any():
            raise ValueError("psnr: the mask selects no pixels")
        diff = diff[mask]
    if not torch.isfinite(diff).all():
        raise ValueError("psnr: pred or target image contains NaN or infinite values on the evaluated pixels")
    mse = float(diff.mean())
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


SSIM_MIN_SIDE = 11
"""SSIM's Gaussian window (11 pixels, sigma 1.5, as Wang et al. 2004): no smaller image has an SSIM."""


def _gaussian_kernel(sigma: float, radius: int, device: torch.device) -> torch.Tensor:
    """Normalised 1-D Gaussian ``(2 radius + 1,)`` in float64."""
    x = torch.arange(-radius, radius + 1, dtype=torch.float64, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def ssim(
    pred: torch.Tensor, target: torch.Tensor, sample_covariance: bool = False
) -> float:
    """Mean structural similarity with an 11x11 Gaussian window (sigma 1.5), data range 1.

    Follows Wang et al. (2004): local means, variances and covariance are Gaussian-weighted; the SSIM
    map is averaged over the pixels whose window lies fully inside the image, then over channels.
    This equals ``skimage.metrics.structural_similarity(pred, target, gaussian_weights=True,
    sigma=1.5, use_sample_covariance=sample_covariance, data_range=1, channel_axis=-1)``. The default
    (no N/(N-1) correction) is the original definition used by NeRF evaluations; pass
    ``sample_covariance=True`` for skimage's default correction.

    Args:
        pred: ``(H, W, C)`` image in [0, 1], ``H, W >= 11``.
        target: ``(H, W, C)`` reference image.
        sample_covariance: scale (co)variances by ``N / (N - 1)`` with ``N = 121`` window pixels.

    Returns:
        Mean SSIM, at most 1.
    """
    _check_images(pred, target, "ssim")
    if pred.ndim != 3:
        raise ValueError(f"ssim expects images of shape (H, W, C), got {tuple(pred.shape)}")
    radius, sigma = SSIM_MIN_SIDE // 2, 1.5
    if min(pred.shape[:2]) < SSIM_MIN_SIDE:
        raise ValueError(f"ssim needs images of at least {SSIM_MIN_SIDE}x{SSIM_MIN_SIDE} pixels, got {tuple(pred.shape[:2])}")
    x = pred.to(torch.float64).permute(2, 0, 1).contiguous()  # (C, H, W)
    y = target.to(device=pred.device, dtype=torch.float64).permute(2, 0, 1).contiguous()
    # All five local statistics in one separable Gaussian blur over the 'valid' region (windows that
    # fit inside the image): (1, 5C, H, W) -> (5, C, H - 10, W - 10).
    stack = torch.cat([x, y, x * x, y * y, x * y])[None]
    k = _gaussian_kernel(sigma, radius, x.device)
    groups = stack.shape[1]
    blurred = F.conv2d(F.conv2d(stack, k.view(1, 1, -1, 1).repeat(groups, 1, 1, 1), groups=groups),
                       k.view(1, 1, 1, -1).repeat(groups, 1, 1, 1), groups=groups)
    mu_x, mu_y, xx, yy, xy = blurred[0].chunk(5)
    correction = 121 / 120 if sample_covariance else 1.0
    var_x = correction * (xx - mu_x * mu_x)
    var_y = correction * (yy - mu_y * mu_y)
    cov_xy = correction * (xy - mu_x * mu_y)
    ssim_map = ((2 * mu_x * mu_y + _SSIM_C1) * (2 * cov_xy + _SSIM_C2)) / (
        (mu_x * mu_x + mu_y * mu_y + _SSIM_C1) * (var_x + var_y + _SSIM_C2)
    )
    return float(ssim_map.mean())


def depth_errors(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Depth L1 two ways, so that neither hides the other (README, "Evaluation protocols").

    A target pixel is valid when finite and > 0; a prediction is a hole where it is NaN, inf or <= 0
    (nothing rendered).

    Args:
        pred: ``(H, W)`` predicted z-depth in metres.
        target: ``(H, W)`` ground-truth z-depth in metres.

    Returns:
        ``depth_l1_cm``: mean absolute error over the valid-target pixels, a hole charged the error
        of predicting 0 (its target depth), so holes are penalised instead of dropped;
        ``depth_l1_covered_cm``: the mean over the valid-target pixels the prediction covers (None
        when it covers none); ``depth_coverage``: the fraction of valid-target pixels covered.

    Raises:
        ValueError: shapes differ or the target has no valid pixel.
    """
    _check_same_shape(pred, target, "depth_l1_cm")
    pred = pred.to(torch.float64)
    target = target.to(device=pred.device, dtype=torch.float64)
    valid_target = torch.isfinite(target) & (target > 0)
    if not valid_target.any():
        raise ValueError("depth_l1_cm: the target depth has no valid pixel (finite and > 0)")
    valid_pred = (torch.isfinite(pred) & (pred > 0))[valid_target]
    abs_err = (pred[valid_target] - target[valid_target]).abs()
    err = torch.where(valid_pred, abs_err, target[valid_target])
    covered = abs_err[valid_pred]
    return {
        "depth_l1_cm": float(err.mean()) * 100.0,
        "depth_l1_covered_cm": float(covered.mean()) * 100.0 if covered.numel() else None,
        "depth_coverage": float(valid_pred.to(torch.float64).mean()),
    }


def depth_l1_cm(
    pred: torch.Tensor, target: torch.Tensor, return_coverage: bool = False
) -> float | tuple[float, float]:
    """:func:`depth_errors`' ``depth_l1_cm`` (holes charged their target depth), and with
    ``return_coverage`` also its ``depth_coverage``."""
    errors = depth_errors(pred, target)
    if return_coverage:
        return errors["depth_l1_cm"], errors["depth_coverage"]
    return errors["depth_l1_cm"]


def ate_rmse(
    est_positions: torch.Tensor,
    gt_positions: torch.Tensor,
    align: Literal["sim3", "se3", "none"] = "sim3",
) -> tuple[float, Sim3]:
    """Absolute trajectory error: RMSE of camera-centre distances after alignment (evo's APE).

    Args:
        est_positions: ``(N, 3)`` estimated camera centres.
        gt_positions: ``(N, 3)`` ground-truth camera centres of the same frames.
        align: ``"sim3"`` Umeyama with scale (evo ``-as``, the monocular protocol), ``"se3"`` rigid
            (evo ``-a``), ``"none"`` compare as given.

    Returns:
        ``(rmse_m, alignment)``: RMSE in the ground-truth units (metres) and the :class:`Sim3` that
        maps estimated positions into the ground-truth frame.
    """
    _check_same_shape(est_positions, gt_positions, "ate_rmse")
    if align == "none":
        alignment = Sim3.identity(est_positions.device)
    elif align in ("sim3", "se3"):
        alignment = Sim3(*umeyama(est_positions, gt_positions, with_scale=align == "sim3"))
    else:
        raise ValueError(f"ate_rmse: align must be 'sim3', 'se3' or 'none', got {align!r}")
    aligned = alignment.apply_points(est_positions.to(torch.float64))
    gt = gt_positions.to(device=aligned.device, dtype=torch.float64)
    rmse = float((aligned - gt).pow(2).sum(dim=1).mean().sqrt())
    return rmse, alignment


def trajectory_length(positions: torch.Tensor) -> float:
    """Path length of ``positions (N, 3)``: the sum of distances between consecutive points."""
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"trajectory_length expects (N, 3) positions, got {tuple(positions.shape)}")
    return float((positions[1:] - positions[:-1]).to(torch.float64).norm(dim=1).sum())
