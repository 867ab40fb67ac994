"""Similarity transforms and Umeyama trajectory alignment.

A :class:`Sim3` maps points ``p -> s R p + t``. :func:`umeyama` finds the one that best maps a set of
points onto another in the least-squares sense (Umeyama 1991), the alignment evo applies with
``-as`` (``with_scale=True``) or ``-a`` (``with_scale=False``). Everything is computed in float64: the
alignment feeds ATE numbers reported to the millimetre.
"""

from __future__ import annotations

import dataclasses

import torch

# Relative size of the second singular value below which a point set counts as collinear.
_RANK_TOL = 1e-9


# eq=False: the fields are tensors, for which == is elementwise.
@dataclasses.dataclass(frozen=True, eq=False)
class Sim3:
    """Similarity transform ``p -> scale * rotation @ p + translation``.

    Attributes:
        scale: positive scale factor ``s``.
        rotation: ``(3, 3)`` float64 rotation matrix ``R`` (det +1).
        translation: ``(3,)`` float64 translation ``t``.
    """

    scale: float
    rotation: torch.Tensor
    translation: torch.Tensor

    @classmethod
    def identity(cls, device: torch.device | str = "cpu") -> Sim3:
        """The transform that leaves every point where it is."""
        return cls(1.0, torch.eye(3, dtype=torch.float64, device=device),
                   torch.zeros(3, dtype=torch.float64, device=device))

    @classmethod
    def from_matrix(cls, m: torch.Tensor) -> Sim3:
        """The transform of a homogeneous ``(4, 4)`` matrix ``[[s R, t], [0, 1]]`` (:meth:`matrix`'s inverse)."""
        m = m.to(torch.float64)
        scale = float(torch.linalg.det(m[:3, :3]) ** (1.0 / 3.0))
        if not scale > 0:
            raise ValueError(f"Sim3.from_matrix: the linear part has determinant <= 0 (scale {scale})")
        return cls(scale, m[:3, :3] / scale, m[:3, 3].clone())

    def matrix(self) -> torch.Tensor:
        """Homogeneous ``(4, 4)`` float64 matrix ``[[s R, t], [0, 1]]``."""
        m = torch.eye(4, dtype=torch.float64, device=self.rotation.device)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply_points(self, points: torch.Tensor) -> torch.Tensor:
        """Transform ``points (..., 3)``; returns ``(..., 3)`` in the dtype and device of ``points``."""
        R = self.rotation.to(points.device)
        t = self.translation.to(points.device)
        out = self.scale * points.to(torch.float64) @ R.T + t
        return out.to(points.dtype)

    def apply_poses(self, c2w: torch.Tensor) -> torch.Tensor:
        """Move camera-to-world poses ``c2w (N, 4, 4)`` into the target frame; returns ``(N, 4, 4)``.

        The camera centre is transformed as a point (``s R c + t``) and the orientation is rotated
        (``R R_c``); the scale is not put into the rotation block, so the result is again a rigid pose.
        A camera moved this way sees the scene scaled by ``s``: z-depths measured in the source frame
        must be multiplied by ``s`` to be compared in the target frame.
        """
        if c2w.shape[-2:] != (4, 4):
            raise ValueError(f"apply_poses expects poses of shape (N, 4, 4), got {tuple(c2w.shape)}")
        R = self.rotation.to(c2w.device)
        poses = c2w.to(torch.float64).clone()
        poses[..., :3, :3] = R @ poses[..., :3, :3]
        poses[..., :3, 3] = self.apply_points(poses[..., :3, 3])
        return poses.to(c2w.dtype)

    def inverse(self) -> Sim3:
        """The transform ``q -> (1/s) R^T (q - t)`` that undoes this one."""
        R_inv = self.rotation.T.contiguous()
        return Sim3(1.0 / self.scale, R_inv, -(R_inv @ self.translation) / self.scale)


def _check_spread(points: torch.Tensor, name: str) -> None:
    """Raise if ``points (N, 3)`` (float64) lie on a line or coincide: the rotation is then undetermined."""
    sv = torch.linalg.svdvals(points - points.mean(dim=0))
    if sv[0] <= 0 or sv[1] <= _RANK_TOL * sv[0]:
        raise ValueError(
            f"umeyama: the {name} points are collinear or coincide, so the rotation about their line "
            f"is not determined (singular values of the centred points: {sv.tolist()})"
        )


def umeyama(
    src: torch.Tensor, dst: torch.Tensor, with_scale: bool = True
) -> tuple[float, torch.Tensor, torch.Tensor]:
    """Least-squares similarity (or rigid) transform from ``src`` to ``dst`` (Umeyama 1991).

    Minimises ``sum_i ||dst_i - (s R src_i + t)||^2`` over rotations ``R``, translations ``t`` and,
    when ``with_scale``, the scale ``s`` (otherwise ``s = 1``).

    Args:
        src: ``(N, 3)`` points to move, e.g. estimated camera centres.
        dst: ``(N, 3)`` corresponding target points, e.g. ground-truth camera centres.
        with_scale: fit the scale (Sim(3)); False fits a rigid SE(3) transform.

    Returns:
        ``(s, R (3, 3), t (3,))`` with ``R`` and ``t`` float64 on the device of ``src``.

    Raises:
        ValueError: shapes differ or are not ``(N, 3)``, ``N < 3``, non-finite values, or either point
            set is collinear (the rotation would not be unique).
    """
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(
            f"umeyama expects src and dst of the same shape (N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}"
        )
    if src.shape[0] < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {src.shape[0]}")
    src = src.to(torch.float64)
    dst = dst.to(device=src.device, dtype=torch.float64)
    if not (torch.isfinite(src).all() and torch.isfinite(dst).all()):
        raise ValueError("umeyama: src or dst contains NaN or infinite values")
    _check_spread(src, "source")
    _check_spread(dst, "target")

    mu_src, mu_dst = src.mean(dim=0), dst.mean(dim=0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    cov = dst_c.T @ src_c / src.shape[0]
    U, D, Vh = torch.linalg.svd(cov)
    # Reflection guard: flip the weakest axis when U V^T would be a reflection.
    S = torch.ones(3, dtype=torch.float64, device=src.device)
    if torch.linalg.det(U) * torch.linalg.det(Vh) < 0:
        S[2] = -1.0
    R = U @ torch.diag(S) @ Vh
    s = float((D * S).sum() / src_c.pow(2).sum(dim=1).mean()) if with_scale else 1.0
    t = mu_dst - s * (R @ mu_src)
    return s, R, t


def align_poses(src_c2w: torch.Tensor, dst_c2w: torch.Tensor) -> Sim3:
    """Similarity transform that moves camera poses ``src_c2w (N, 4, 4)`` onto ``dst_c2w (N, 4, 4)``,
    orientations included (to render a ground-truth view from an estimated map, say).

    The rotation is the chordal mean of ``R_dst_i R_src_i^T`` (the SVD projection of their sum onto
    SO(3)); scale and translation then minimise the camera-centre error with that rotation fixed
    (scale 1 when the source centres coincide).  :func:`umeyama` on the centres alone leaves the
    rotation about a near-straight trajectory poorly determined: a degree of it costs a held-out render
    several pixels of misregistration, though the ATE hardly moves.

    Returns:
        the :class:`Sim3` (float64, on the device of ``src_c2w``).
    """
    if src_c2w.shape != dst_c2w.shape or src_c2w.ndim != 3 or src_c2w.shape[1:] != (4, 4) or len(src_c2w) == 0:
        raise ValueError(f"align_poses expects two (N, 4, 4) pose stacks with N >= 1, got {tuple(src_c2w.shape)} "
                         f"and {tuple(dst_c2w.shape)}")
    src = src_c2w.to(torch.float64)
    dst = dst_c2w.to(device=src.device, dtype=torch.float64)
    if not (torch.isfinite(src).all() and torch.isfinite(dst).all()):
        raise ValueError("align_poses: the poses contain NaN or infinite values")
    U, _, Vh = torch.linalg.svd((dst[:, :3, :3] @ src[:, :3, :3].transpose(1, 2)).sum(dim=0))
    S = torch.ones(3, dtype=torch.float64, device=src.device)
    S[2] = torch.sign(torch.linalg.det(U @ Vh))
    R = U @ torch.diag(S) @ Vh
    src_c, dst_c = src[:, :3, 3], dst[:, :3, 3]
    mu_src, mu_dst = src_c.mean(dim=0), dst_c.mean(dim=0)
    rotated = (src_c - mu_src) @ R.T
    spread = float(rotated.pow(2).sum())
    s = float((rotated * (dst_c - mu_dst)).sum() / spread) if spread > 1e-18 else 1.0
    if s <= 0:
        raise ValueError("align_poses: the camera centres are mirrored under the orientations' rotation (scale <= 0)")
    return Sim3(s, R, mu_dst - s * (R @ mu_src))
