"""The arrow-shaped normal equations of dense bundle adjustment, solved through the Schur complement.

Dense BA linearises into ``H dx = g`` with

    H = [[C,   E],        dx = (dx_T, dx_d),  poses first (6 per free pose), then inverse depths
         [E^T, P]]

where ``P`` is diagonal (one inverse depth per pixel) and ``E`` is block-sparse: the column of a pixel
of keyframe ``a`` is non-zero only in the 6 rows of ``a`` itself and of the keyframes its edges point
to.  :class:`ArrowSystem` stores ``E`` as those ``(pixels, 6)`` blocks, never densely; eliminating
the depths gives the reduced camera system ``H_T = C - E P^-1 E^T`` (paper Sec. 3.1), which is small
(``6N x 6N``) and solved by Cholesky, after which the depths follow by back-substitution.
"""

from __future__ import annotations

import dataclasses
import logging

import torch

log = logging.getLogger(__name__)


@dataclasses.dataclass
class ArrowSystem:
    """Normal equations ``H dx = g`` of dense BA in arrow form, ``E`` kept as blocks.

    ``N`` free poses (gauge-fixed poses are not part of the system), ``K`` keyframes with ``n`` depth
    pixels each (``M = K n`` depths, keyframe-major), ``B`` non-zero ``6 x n`` blocks of ``E``.

    Attributes:
        C: ``(6N, 6N)`` pose-pose block of ``H``.
        p: ``(K, n)`` diagonal of the depth block ``P``.
        g_pose: ``(6N,)`` pose part of the right-hand side.
        g_depth: ``(K, n)`` depth part of the right-hand side.
        block_depth: ``(B,)`` int64, keyframe whose depths block ``b`` couples.
        block_pose: ``(B,)`` int64, free pose (``0..N-1``) whose rows block ``b`` fills.
        blocks: ``(B, n, 6)``; ``E[6 q + r, a n + k] = blocks[b, k, r]`` for ``q = block_pose[b]``,
            ``a = block_depth[b]``.  Each ``(block_depth, block_pose)`` pair occurs at most once.
        variance_factor: the a-posteriori variance factor of the residuals at the linearisation
            point (see :func:`nerfslam.tracking.ba_problem.linearize`); 1 when unknown.
    """

    C: torch.Tensor
    p: torch.Tensor
    g_pose: torch.Tensor
    g_depth: torch.Tensor
    block_depth: torch.Tensor
    block_pose: torch.Tensor
    blocks: torch.Tensor
    variance_factor: float = 1.0

    def __post_init__(self) -> None:
        pairs = self.block_depth * max(self.num_poses, 1) + self.block_pose
        if pairs.numel() != torch.unique(pairs).numel():
            raise ValueError("ArrowSystem: a (block_depth, block_pose) pair occurs more than once")

    @property
    def num_poses(self) -> int:
        return self.C.shape[0] // 6

    def depth_groups(self) -> list[tuple[int, torch.Tensor]]:
        """For each keyframe with blocks: ``(keyframe, block indices (m,))``."""
        groups = []
        for a in torch.unique(self.block_depth).tolist():
            groups.append((a, torch.nonzero(self.block_depth == a).flatten()))
        return groups

    def _scatter_pose_blocks(self, target: torch.Tensor, poses: torch.Tensor, gram: torch.Tensor) -> None:
        """Add ``gram (6m, 6m)`` into ``target (6N, 6N)`` at the rows/columns of ``poses (m,)``."""
        idx = (poses[:, None] * 6 + torch.arange(6, device=poses.device)).flatten()
        target.index_put_((idx[:, None], idx[None, :]), gram, accumulate=True)

    def schur(self, p: torch.Tensor | None = None, C: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reduced camera system ``H_T = C - E P^-1 E^T`` and ``g_T = g_pose - E P^-1 g_depth``.

        Args:
            p: ``(K, n)`` depth diagonal to use instead of ``self.p`` (e.g. damped).
            C: ``(6N, 6N)`` pose block to use instead of ``self.C`` (e.g. damped).

        Returns:
            ``H_T (6N, 6N)`` and ``g_T (6N,)``.
        """
        p = self.p if p is None else p
        H_T = (self.C if C is None else C).clone()
        g_T = self.g_pose.clone()
        inv_p = 1.0 / p
        for a, idx in self.depth_groups():
            Ba = self.blocks[idx]  # (m, n, 6)
            m = Ba.shape[0]
            flat = Ba.permute(0, 2, 1).reshape(6 * m, -1)  # (6m, n)
            self._scatter_pose_blocks(H_T, self.block_pose[idx], -(flat * inv_p[a]) @ flat.T)
            g_T.index_add_(
                0,
                (self.block_pose[idx][:, None] * 6 + torch.arange(6, device=flat.device)).flatten(),
                -(flat @ (inv_p[a] * self.g_depth[a])),
            )
        return H_T, g_T

    def apply_E_transpose(self, x_pose: torch.Tensor) -> torch.Tensor:
        """``E^T x`` for a pose vector ``x_pose (6N,)``: ``(K, n)``."""
        out = torch.zeros_like(self.g_depth)
        per_block = torch.einsum("bkr,br->bk", self.blocks, x_pose.view(-1, 6)[self.block_pose])
        out.index_add_(0, self.block_depth, per_block)
        return out

    def solve(self, pose_damping: float = 0.0, depth_damping: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Levenberg-Marquardt step: poses from the Cholesky factor of the damped Schur complement,
        then depths by back-substitution ``dx_d = P^-1 (g_depth - E^T dx_T)``.

        Args:
            pose_damping: ``lambda``; ``C`` gets ``lambda * diag(C)`` plus ``lambda * 1e-4`` added.
            depth_damping: added to every entry of ``p``.

        Returns:
            ``dx_pose (N, 6)`` and ``dx_depth (K, n)``.
        """
        p = self.p + depth_damping
        C = self.C
        if pose_damping > 0:
            C = C + torch.diag(pose_damping * C.diagonal() + pose_damping * 1e-4)
        if self.num_poses == 0:
            return torch.zeros(0, 6, dtype=p.dtype, device=p.device), self.g_depth / p
        H_T, g_T = self.schur(p=p, C=C)
        L = cholesky_with_jitter(H_T)
        dx_pose = torch.cholesky_solve(g_T[:, None], L)[:, 0]
        dx_depth = (self.g_depth - self.apply_E_transpose(dx_pose)) / p
        return dx_pose.view(-1, 6), dx_depth

    def scaled(self, factor: float) -> "ArrowSystem":
        """The same system with the information divided by ``factor`` (a variance factor: every
        covariance derived from it grows by ``factor``)."""
        return dataclasses.replace(self, C=self.C / factor, p=self.p / factor, g_pose=self.g_pose / factor,
                                   g_depth=self.g_depth / factor, blocks=self.blocks / factor,
                                   variance_factor=self.variance_factor / factor)

    def dense(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The system written out densely, for verification against dense linear algebra only (the
        tracker never calls this): ``C (6N, 6N)``, ``E (6N, M)``, ``p (M,)``, ``g (6N + M,)``."""
        K, n = self.p.shape
        E = torch.zeros(self.C.shape[0], K * n, dtype=self.C.dtype, device=self.C.device)
        for b in range(self.blocks.shape[0]):
            q, a = int(self.block_pose[b]), int(self.block_depth[b])
            E[6 * q : 6 * q + 6, a * n : (a + 1) * n] += self.blocks[b].T
        return self.C, E, self.p.flatten(), torch.cat([self.g_pose, self.g_depth.flatten()])


def cholesky_with_jitter(H: torch.Tensor, attempts: int = 6) -> torch.Tensor:
    """Lower Cholesky factor of the SPD ``H (D, D)``; when rounding makes it indefinite, retries with a
    growing multiple of the mean diagonal added (``1e-10``, ``1e-8``, ...), and raises after that."""
    L, info = torch.linalg.cholesky_ex(H)
    if int(info) == 0:
        return L
    scale = H.diagonal().abs().mean().clamp_min(1e-30)
    eye = torch.eye(H.shape[0], dtype=H.dtype, device=H.device)
    for k in range(attempts):
        jitter = float(scale) * 10.0 ** (-10 + 2 * k)
        L, info = torch.linalg.cholesky_ex(H + eye * jitter)
        if int(info) == 0:
            # Said, since it shifts the marginals (Eq. 2) by up to this much of the mean diagonal.
            log.warning("Schur complement not positive definite: Cholesky with jitter %.1e (%.0e of the mean "
                        "diagonal) added", jitter, 10.0 ** (-10 + 2 * k))
            return L
    raise RuntimeError(f"Schur complement is not positive definite (cholesky failed at column {int(info)})")
