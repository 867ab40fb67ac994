"""The mapping loss (paper Eq. 3, 4, 7): ``L = L_rgb + lambda_D * L_D``.

``L_D`` is the squared error of the rendered depth against the tracker's depth, either with unit
variance (``raw``) or as a Mahalanobis distance with the tracker's per-pixel variance (``weighted``).
The variance is floored (``variance_floor``, map units squared) so that a pixel the tracker is
over-confident about (variance ~0, e.g. noise-free ground-truth depth) cannot dominate the batch: with
the default floor of 1e-4 m^2 a pixel weighs at most as much as one whose depth is known to 1 cm.

``normalize`` divides the Mahalanobis sum by the sum of the weights ``1 / var`` instead of the pixel
count, i.e. the weights are rescaled to mean 1 over the batch's valid pixels.  Then ``weighted`` has
the scale of ``raw`` (they coincide for a constant variance) and the two differ only in how they
weigh pixels against each other.  Without it, ``1 / var ~ 1e3 - 1e4 m^-2`` makes the depth term
outweigh the colour term by that factor at ``lambda_D = 1``: on the synthetic room (noisy oracle
depth, 300 steps) train PSNR fell to 18.6 dB against 31.5 dB without depth.
"""

from __future__ import annotations

import torch

DEPTH_LOSSES = ("none", "raw", "weighted")
"""Values of ``mapper.depth_loss``."""


def rgb_loss(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared colour error (Eq. 7) of ``rgb, target (R, 3)``: a scalar."""
    return torch.mean((rgb - target) ** 2)


def valid_depth(depth: torch.Tensor, variance: torch.Tensor | None) -> torch.Tensor:
    """Pixels whose depth supervises: finite, positive depth and (when given) a finite, positive
    variance.  ``depth, variance (R,)`` -> bool ``(R,)``."""
    valid = torch.isfinite(depth) & (depth > 0)
    if variance is not None:
        valid &= torch.isfinite(variance) & (variance > 0)
    return valid


def depth_loss(
    rendered: torch.Tensor,
    target: torch.Tensor,
    variance: torch.Tensor | None,
    mode: str,
    variance_floor: float = 1e-4,
    normalize: bool = True,
) -> torch.Tensor:
    """Depth term ``L_D`` (Eq. 4): the mean over valid pixels of ``(D - D*)^2`` (``raw``) or of
    ``(D - D*)^2 / max(var, variance_floor)`` (``weighted``; divided by the mean of
    ``1 / max(var, variance_floor)`` when ``normalize``); 0 for ``none`` or when no pixel is valid.

    Args:
        rendered: ``(R,)`` rendered depth ``D*``.
        target: ``(R,)`` the tracker's depth ``D`` (0 or NaN invalid).
        variance: ``(R,)`` its variance (0, NaN or inf invalid), or None (only for ``none``/``raw``;
            ``raw`` then masks by depth alone).
        mode: one of :data:`DEPTH_LOSSES`.
        variance_floor: lower bound on the variance used by ``weighted``.
        normalize: rescale the ``weighted`` weights to mean 1 (see the module docstring).
    """
    if mode not in DEPTH_LOSSES:
        raise ValueError(f"mapper.depth_loss: unknown depth loss {mode!r}; expected one of {', '.join(DEPTH_LOSSES)}")
    if mode == "none":
        return rendered.new_zeros(())
    if mode == "weighted" and variance is None:
        raise ValueError("mapper.depth_loss: 'weighted' needs depth variances, and the packets carry none")
    valid = valid_depth(target, variance)
    if not bool(valid.any()):
        return rendered.new_zeros(())
    error = (rendered[valid] - target[valid]) ** 2
    if mode == "raw":
        return error.mean()
    weights = 1.0 / variance[valid].clamp_min(variance_floor)
    return (weights * error).sum() / (weights.sum() if normalize else error.numel())
