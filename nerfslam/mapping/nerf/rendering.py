"""Volume rendering along rays (paper Eq. 5-6): weights, colour, expected termination depth, opacity
and depth variance, for padded ``(R, S)`` samples and for packed (variable-length) samples.

Distances ``t`` are in the units of the ray direction; the mapper uses directions with unit camera z,
so ``t`` is z-depth.
"""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass
class RayRender:
    """What volume rendering gives per ray.

    Attributes:
        rgb: ``(R, 3)`` composited colour ``sum_i w_i c_i`` (over black).
        depth: ``(R,)`` expected termination distance ``sum_i w_i t_i`` (Eq. 5, not renormalised).
        opacity: ``(R,)`` accumulated weight ``sum_i w_i = 1 - T_final`` in [0, 1].
        depth_variance: ``(R,)`` ``sum_i w_i (t_i - depth)^2``, the spread of termination along the ray.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    depth_variance: torch.Tensor


def render_weights(sigmas: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Weights ``w_i = T_i (1 - exp(-sigma_i delta_i))`` with ``T_i = exp(-sum_{j<i} sigma_j delta_j)``
    (Eq. 6) of padded samples ``sigmas, deltas (R, S)``: ``(R, S)``.  Padding samples need delta 0."""
    optical = sigmas * deltas
    # Exclusive cumulative sum: the optical depth in front of each sample.
    in_front = torch.cumsum(optical, dim=-1) - optical
    return torch.exp(-in_front) * -torch.expm1(-optical)


def transmittance_packed(
    sigmas: torch.Tensor, deltas: torch.Tensor, ray_indices: torch.Tensor, num_rays: int
) -> torch.Tensor:
    """Transmittance ``T_i`` in front of each packed sample (Eq. 6): ``sigmas, deltas, ray_indices
    (M,)``, ``ray_indices`` sorted (samples of a ray contiguous and in order along it) -> ``(M,)``."""
    optical = sigmas * deltas
    # A global cumulative sum minus its value at each ray's start; float64 keeps the difference of two
    # large sums exact enough over ~10^6 samples.
    before = torch.cumsum(optical.double(), dim=0) - optical.double()
    if before.numel() == 0:
        return optical
    start = _ray_starts(ray_indices, num_rays).clamp_max(before.shape[0] - 1)
    in_front = before - before[start][ray_indices]
    return torch.exp(-in_front.to(optical.dtype))


def render_weights_packed(
    sigmas: torch.Tensor, deltas: torch.Tensor, ray_indices: torch.Tensor, num_rays: int
) -> torch.Tensor:
    """Weights ``w_i = T_i (1 - exp(-sigma_i delta_i))`` of packed samples (see
    :func:`transmittance_packed`): ``(M,)``."""
    return transmittance_packed(sigmas, deltas, ray_indices, num_rays) * -torch.expm1(-sigmas * deltas)


def _ray_starts(ray_indices: torch.Tensor, num_rays: int) -> torch.Tensor:
    """Index of the first packed sample of every ray ``(num_rays,)`` (sorted ``ray_indices (M,)``;
    rays without samples get the index where they would start)."""
    counts = torch.bincount(ray_indices, minlength=num_rays)
    return torch.cumsum(counts, 0) - counts


def composite(weights: torch.Tensor, rgbs: torch.Tensor, t: torch.Tensor) -> RayRender:
    """Render padded samples: ``weights, t (R, S)`` (``t`` the sample distances), ``rgbs (R, S, 3)``."""
    opacity = weights.sum(-1)
    depth = (weights * t).sum(-1)
    rgb = (weights[..., None] * rgbs).sum(-2)
    variance = (weights * (t - depth[:, None]) ** 2).sum(-1)
    return RayRender(rgb=rgb, depth=depth, opacity=opacity, depth_variance=variance)


def composite_packed(
    weights: torch.Tensor, rgbs: torch.Tensor, t: torch.Tensor, ray_indices: torch.Tensor, num_rays: int
) -> RayRender:
    """Render packed samples: ``weights, t, ray_indices (M,)``, ``rgbs (M, 3)``; rays without
    samples render black with zero opacity and depth."""

    def per_ray(values: torch.Tensor) -> torch.Tensor:
        out = values.new_zeros((num_rays, *values.shape[1:]))
        return out.index_add(0, ray_indices, values)

    opacity = per_ray(weights)
    depth = per_ray(weights * t)
    rgb = per_ray(weights[:, None] * rgbs)
    variance = per_ray(weights * (t - depth[ray_indices]) ** 2)
    return RayRender(rgb=rgb, depth=depth, opacity=opacity, depth_variance=variance)
