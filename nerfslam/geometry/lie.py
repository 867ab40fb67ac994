"""SO(3) / SE(3) exponential and logarithm maps, batched, in torch.

Tangent vectors are ``xi = (omega, v)``: rotation first, then translation, matching the pose
covariance layout of :class:`nerfslam.interfaces.KeyframePacket`.  Perturbations are applied on
the left: ``T = se3_exp(xi) @ T_hat``.
"""

from __future__ import annotations

import torch

_EPS = 1e-8


def skew(w: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices of ``w (..., 3)``: ``(..., 3, 3)`` with ``skew(w) @ x == w x x``."""
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], dim=-1
    ).reshape(*w.shape[:-1], 3, 3)


def _sin_coefficients(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``sin(t)/t``, ``(1-cos t)/t^2``, ``(t - sin t)/t^3`` with Taylor series near 0 (``theta (...)``)."""
    t2 = theta * theta
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - t2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(safe)) / (safe * safe))
    c = torch.where(small, 1.0 / 6 - t2 / 120, (safe - torch.sin(safe)) / (safe * safe * safe))
    return a, b, c


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of axis-angle vectors ``w (..., 3)`` (Rodrigues)."""
    theta = w.norm(dim=-1)
    a, b, _ = _sin_coefficients(theta)
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors ``(..., 3)`` of rotation matrices ``R (..., 3, 3)``; valid up to angle pi."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    theta = torch.acos(cos)
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    a, _, _ = _sin_coefficients(theta)
    log = vee / (2 * a[..., None])
    # Near pi, sin(theta) -> 0 and the antisymmetric part vanishes: read the axis from R + I instead.
    near_pi = theta > 3.1
    if near_pi.any():
        B = (R[near_pi] + torch.eye(3, dtype=R.dtype, device=R.device)) / 2
        col = B.diagonal(dim1=-2, dim2=-1).argmax(-1)
        axis = B[torch.arange(B.shape[0]), :, col]
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
        sign = torch.sign((axis * vee[near_pi]).sum(-1))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        log[near_pi] = axis * (theta[near_pi] * sign)[..., None]
    return log


def so3_left_jacobian(w: torch.Tensor) -> torch.Tensor:
    """Left Jacobian ``J(w) (..., 3, 3)`` of SO(3), so that ``se3_exp`` translation is ``J v``."""
    theta = w.norm(dim=-1)
    _, b, c = _sin_coefficients(theta)
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + b[..., None, None] * W + c[..., None, None] * (W @ W)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Homogeneous transforms ``(..., 4, 4)`` of twists ``xi (..., 6) = (omega, v)``."""
    w, v = xi[..., :3], xi[..., 3:]
    T = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = so3_exp(w)
    T[..., :3, 3] = (so3_left_jacobian(w) @ v[..., None])[..., 0]
    T[..., 3, 3] = 1
    return T


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Twists ``(..., 6) = (omega, v)`` of homogeneous transforms ``T (..., 4, 4)``."""
    w = so3_log(T[..., :3, :3])
    v = torch.linalg.solve(so3_left_jacobian(w), T[..., :3, 3:])[..., 0]
    return torch.cat([w, v], dim=-1)


def se3_inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``T (..., 4, 4)`` without a general matrix inverse."""
    R_t = T[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1
    return out
