"""Marginal covariances of the dense BA problem (paper Eq. 2), and the ``covariance`` component.

With the arrow Hessian ``H = [[C, E], [E^T, P]]`` (``P`` diagonal) and the Cholesky factor of its
Schur complement ``H_T = C - E P^-1 E^T = L L^T``, block inversion of ``H`` gives

    Sigma_T = H_T^-1 = L^-T L^-1
    Sigma_d = P^-1 + P^-1 E^T Sigma_T E P^-1,   of which only the diagonal is needed:
    var_d_k = 1/p_k + (1/p_k)^2 e_k^T Sigma_T e_k     (e_k: column k of E)

These are exactly the pose block and the depth diagonal of ``H^-1`` (the official implementation
multiplies by ``L^-1`` where ``L^-T`` is needed; tests check ours against ``torch.linalg.inv(H)``).

Gauge: the poses held fixed by the BA (the first of the window) are not in the system; their
covariance is zero.  The monocular scale is pinned by a prior inside ``C``, so ``H`` is invertible.

Depth variance: to first order ``z = 1 / rho`` gives ``var_z = var_rho / rho^4``.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import torch

from nerfslam.config.registry import ComponentConfig, register
from nerfslam.tracking.ba_solver import ArrowSystem, cholesky_with_jitter


def marginal_covariances(C: torch.Tensor, E: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 2 on a densely written arrow Hessian (the reference form).

    Args:
        C: ``(6N, 6N)`` pose block of the Hessian.
        E: ``(6N, M)`` pose-depth block.
        p: ``(M,)`` diagonal of the depth block (all positive).

    Returns:
        ``Sigma_T (6N, 6N)``, the pose marginal covariance, and ``var_d (M,)``, the marginal variance
        of each inverse depth.
    """
    if C.shape[0] != C.shape[1] or E.shape[0] != C.shape[0] or E.shape[1] != p.shape[0]:
        raise ValueError(f"marginal_covariances: shapes C {tuple(C.shape)}, E {tuple(E.shape)}, p {tuple(p.shape)} disagree")
    inv_p = 1.0 / p
    L = cholesky_with_jitter(C - (E * inv_p) @ E.T)
    L_inv = torch.linalg.solve_triangular(L, torch.eye(L.shape[0], dtype=L.dtype, device=L.device), upper=False)
    sigma_T = L_inv.T @ L_inv
    var_d = inv_p + inv_p**2 * ((sigma_T @ E) * E).sum(0)
    return sigma_T, var_d


def pose_covariance(system: ArrowSystem) -> tuple[torch.Tensor, torch.Tensor]:
    """``Sigma_T = L^-T L^-1`` from the structured system: ``(Sigma_T (6N, 6N), L (6N, 6N))``."""
    H_T, _ = system.schur()
    L = cholesky_with_jitter(H_T)
    L_inv = torch.linalg.solve_triangular(L, torch.eye(L.shape[0], dtype=L.dtype, device=L.device), upper=False)
    return L_inv.T @ L_inv, L


def structured_marginal_covariances(system: ArrowSystem) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 2 without forming ``E``: the fast path the tracker uses.

    A pixel of keyframe ``a`` has a column of ``E`` made of the blocks ``E_ab`` of the poses ``b`` its
    edges touch, so ``e_k^T Sigma_T e_k = sum_{b, c} E_ab[k]^T Sigma_T[b, c] E_ac[k]``, computed per
    keyframe over its ``m`` blocks as one ``(6m, 6m) @ (6m, n)`` product.

    Args:
        system: the linearised BA system.

    Returns:
        ``Sigma_T (6N, 6N)`` and ``var_d (K, n)``, equal to :func:`marginal_covariances` on
        ``system.dense()``.
    """
    inv_p = 1.0 / system.p
    var_d = inv_p.clone()
    if system.num_poses == 0:
        return system.C.new_zeros(0, 0), var_d
    sigma_T, _ = pose_covariance(system)
    for a, idx in system.depth_groups():
        flat = system.blocks[idx].permute(0, 2, 1).reshape(-1, system.p.shape[1])  # (6m, n)
        rows = (system.block_pose[idx][:, None] * 6 + torch.arange(6, device=flat.device)).flatten()
        sub = sigma_T[rows[:, None], rows[None, :]]
        var_d[a] = var_d[a] + inv_p[a] ** 2 * ((sub @ flat) * flat).sum(0)
    return sigma_T, var_d


def pose_blocks(sigma_T: torch.Tensor) -> torch.Tensor:
    """Per-pose ``6 x 6`` diagonal blocks of ``sigma_T (6N, 6N)``: ``(N, 6, 6)``."""
    n = sigma_T.shape[0] // 6
    return sigma_T.view(n, 6, n, 6).diagonal(dim1=0, dim2=2).permute(2, 0, 1)


@dataclasses.dataclass
class Marginals:
    """What a covariance component returns for a window of ``K`` keyframes, ``N`` of them free.

    Attributes:
        pose_covariances: ``(N, 6, 6)`` per free pose, tangent order (rotation, translation).
        depth_variances: ``(K, n)`` variance of the z-depth ``1 / rho`` at BA resolution.
    """

    pose_covariances: torch.Tensor
    depth_variances: torch.Tensor


class CovarianceEstimator(Protocol):
    """Turns the tracker's linearised BA system into pose covariances and depth variances."""

    def __call__(self, system: ArrowSystem, inverse_depth: torch.Tensor) -> Marginals:
        """``system`` linearised at ``inverse_depth (K, n)``."""


def _depth_variance(var_rho: torch.Tensor, inverse_depth: torch.Tensor) -> torch.Tensor:
    return var_rho / inverse_depth.clamp_min(1e-6) ** 4


@dataclasses.dataclass
class MarginalConfig(ComponentConfig):
    """Eq. 2 in full: pose covariances and depth variances including the pose uncertainty term."""

    name: str = "marginal"
    """Registered name."""


@register("covariance", "marginal", MarginalConfig)
class MarginalCovariance:
    """Pose covariances ``Sigma_T`` and depth variances ``1/p + (1/p)^2 e^T Sigma_T e`` (Eq. 2)."""

    def __init__(self, config: MarginalConfig, **_: object) -> None:
        self.config = config

    def __call__(self, system: ArrowSystem, inverse_depth: torch.Tensor) -> Marginals:
        sigma_T, var_rho = structured_marginal_covariances(system)
        return Marginals(pose_blocks(sigma_T), _depth_variance(var_rho, inverse_depth))


@dataclasses.dataclass
class DepthBlockConfig(ComponentConfig):
    """Depth variances from ``P^-1`` alone (ignoring pose uncertainty); poses still get ``Sigma_T``."""

    name: str = "depth_block"
    """Registered name."""


@register("covariance", "depth_block", DepthBlockConfig)
class DepthBlockCovariance:
    """Depth variance ``1/p`` per pixel: cheaper than Eq. 2 and an ablation of what the pose term of
    ``Sigma_d`` adds.  Pose covariances are the same ``Sigma_T`` as ``marginal``."""

    def __init__(self, config: DepthBlockConfig, **_: object) -> None:
        self.config = config

    def __call__(self, system: ArrowSystem, inverse_depth: torch.Tensor) -> Marginals:
        if system.num_poses == 0:
            poses = system.C.new_zeros(0, 6, 6)
        else:
            poses = pose_blocks(pose_covariance(system)[0])
        return Marginals(poses, _depth_variance(1.0 / system.p, inverse_depth))


@dataclasses.dataclass
class NoCovarianceConfig(ComponentConfig):
    """Unit variances: every depth and every pose coordinate weighted alike."""

    name: str = "none"
    """Registered name."""


@register("covariance", "none", NoCovarianceConfig)
class NoCovariance:
    """Identity pose covariances and unit depth variance (map units squared)."""

    def __init__(self, config: NoCovarianceConfig, **_: object) -> None:
        self.config = config

    def __call__(self, system: ArrowSystem, inverse_depth: torch.Tensor) -> Marginals:
        eye = torch.eye(6, dtype=system.C.dtype, device=system.C.device)
        return Marginals(eye.expand(system.num_poses, 6, 6).clone(), torch.ones_like(inverse_depth))


def upsample_depth(
    depth: torch.Tensor, variance: torch.Tensor, height: int, width: int, valid: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth maps and their variances from BA resolution to image resolution.

    Both are resampled bilinearly on the corner-aligned pixel grid of
    :meth:`nerfslam.geometry.camera.Intrinsics.scaled`, over valid pixels only (normalised
    interpolation: the bilinear weights of invalid neighbours are dropped and the rest renormalised).
    The depth of a full-resolution pixel is ``z = sum_i w_i z_i`` over its low-resolution
    neighbours; its variance is that of the mixture of their distributions,
    ``sum_i w_i sigma_i^2 + sum_i w_i (z_i - z)^2``:

    - the first term bounds the variance of ``z`` itself whatever the neighbours' correlation
      (``(sum_i w_i sigma_i)^2 <= sum_i w_i sigma_i^2``), and is exact where they agree;
    - the second is the spread of the neighbours: where they straddle a depth edge, the surface under
      the pixel is as likely any of theirs as the blend, and the variance says so (on a smooth
      surface it is negligible).

    Args:
        depth: ``(K, h, w)`` z-depth.
        variance: ``(K, h, w)`` its variance.
        height: output rows ``H``.
        width: output columns ``W``.
        valid: ``(K, h, w)`` bool, or None for all valid.

    Returns:
        ``depth (K, H, W)`` and ``variance (K, H, W)``; pixels whose valid bilinear weight is below
        one half are invalid: depth 0 and variance inf (:mod:`nerfslam.interfaces`).
    """
    mask = torch.ones_like(depth) if valid is None else valid.to(depth.dtype)
    z = depth * mask
    # float64: the spread is a difference of two near-equal sums of squared depths.
    # (an invalid pixel's variance may be inf: masked by selection, since inf * 0 is NaN)
    stacked = torch.stack([z, torch.where(mask > 0, variance, 0.0), z * depth, mask], dim=1).double()
    up = torch.nn.functional.interpolate(stacked, size=(height, width), mode="bilinear", align_corners=False)
    weight = up[:, 3]
    keep = weight >= 0.5
    safe = torch.where(keep, weight, torch.ones_like(weight))
    mean = up[:, 0] / safe
    spread = (up[:, 2] / safe - mean**2).clamp_min(0.0)  # sum_i w_i z_i^2 - z^2 = sum_i w_i (z_i - z)^2
    return torch.where(keep, mean, 0.0).to(depth.dtype), torch.where(keep, up[:, 1] / safe + spread, torch.inf).to(variance.dtype)
