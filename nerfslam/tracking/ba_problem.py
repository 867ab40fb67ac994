"""Dense bundle adjustment over inverse-depth maps: residuals, Jacobians, and the LM loop.

Keyframe ``i`` has a camera-to-world pose ``T_i = [R_i | t_i]`` and an inverse-depth map ``rho_i``
at BA resolution.  Pixel ``x`` of ``i`` with ray ``f = K^-1 x`` is the homogeneous point
``(f, rho)`` of camera ``i``; in camera ``j`` it is ``q = R_j^T (R_i f + rho (t_i - t_j))`` up to
scale, and projects to ``pi(q) = (fx q_x / q_z + cx, fy q_y / q_z + cy)``.  An edge ``(i, j)``
holds, per pixel of ``i``, a flow target in ``j`` and a confidence; the residual is
``target - pi(q)``.

Poses are perturbed on the left, ``T <- exp(xi) T`` (world-frame twists, as the packet's pose
covariances), so with ``p_w = R_i f + rho t_i``::

    dq/dxi_i = R_j^T [-[p_w]_x, rho I],   dq/dxi_j = -dq/dxi_i,   dq/drho = R_j^T (t_i - t_j)

Gauge: poses marked fixed are left out of the system, and the monocular scale is pinned by a stiff
prior on the distance between the first fixed pose and a free pose (the farthest established one).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.geometry.lie import se3_exp
from nerfslam.tracking.ba_solver import ArrowSystem, cholesky_with_jitter


@dataclasses.dataclass
class Edges:
    """Flow constraints between keyframes of a window, ``n`` BA pixels per keyframe.

    Attributes:
        ii: ``(E,)`` int64 window index of the source keyframe (whose depths are observed).
        jj: ``(E,)`` int64 window index of the target keyframe.
        targets: ``(E, n, 2)`` pixel coordinates ``(u, v)`` in ``jj`` where each source pixel lands.
        weights: ``(E, n)`` confidence of each target, ``>= 0``.
    """

    ii: torch.Tensor
    jj: torch.Tensor
    targets: torch.Tensor
    weights: torch.Tensor

    def __len__(self) -> int:
        return int(self.ii.shape[0])

    def __getitem__(self, rows: slice) -> "Edges":
        """The edges ``rows`` (views, no copies)."""
        return Edges(self.ii[rows], self.jj[rows], self.targets[rows], self.weights[rows])


@dataclasses.dataclass
class BAOptions:
    """Robust kernel, priors and damping of :func:`bundle_adjust`."""

    huber_px: float = 0.25
    """Huber threshold on the residual norm, BA pixels: the dense tracker's ``flow_noise_px``, one
    assumed sigma of a confident flow vector.  DIS's confident vectors are a few hundredths of a BA
    pixel off; at 1 px, mismatched vectors of a few tenths still counted fully, and they bias the
    window's scale (ATE 1.06-2.9x higher on the ten benchmark scenes, measured)."""
    depth_prior: float = 1e-2
    """Weight of a weak zero-residual prior on each inverse depth (DROID-SLAM's ``eta``): bounds the
    variance of unobserved pixels at ``1 / depth_prior``."""
    scale_prior: float = 1e6
    """Weight of the prior pinning the monocular scale (distance between two window poses)."""
    lm_lambda: float = 1e-4
    """Initial Levenberg-Marquardt damping of the pose block (relative to its diagonal)."""
    min_inverse_depth: float = 1e-3
    """Inverse depths are clamped to ``[min_inverse_depth, max_inverse_depth]`` (map units^-1)."""
    max_inverse_depth: float = 1e2
    """Upper clamp of inverse depth."""
    tolerance: float = 1e-3
    """LM stops once an accepted step lowers the cost by less than this fraction."""


@dataclasses.dataclass
class Projection:
    """Every source pixel of every edge projected into the edge's target keyframe, component-major
    (``(E, 3, n)`` rather than ``(E, n, 3)``: the Jacobians are written per component, and each
    component is then one contiguous ``(E, n)`` plane)."""

    q: torch.Tensor
    """``(E, 3, n)`` homogeneous point in the target camera, ``R_j^T (R_i f + rho (t_i - t_j))``
    (the point in camera ``j`` times ``rho``)."""
    dq_drho: torch.Tensor
    """``(E, 3)`` ``R_j^T (t_i - t_j)``, the derivative of ``q`` in ``rho``."""
    rho: torch.Tensor
    """``(E, n)`` inverse depth of the source pixel."""
    inv_z: torch.Tensor
    """``(E, n)`` ``1 / q_z`` where ``valid``, 1 elsewhere."""
    uv: torch.Tensor
    """``(E, 2, n)`` projected pixel coordinates (meaningless where not ``valid``)."""
    valid: torch.Tensor
    """``(E, n)`` bool, the point lies in front of the target camera."""


EDGE_PIXELS_PER_CHUNK = 2**23
"""Edges times BA pixels that :func:`linearize` and :func:`total_cost` treat at once: their per-pixel
terms take ~220 bytes per edge and pixel while they are computed, so the end's BA over a long
clip's every keyframe goes through its edges in chunks (on diorama, in chunks of 54 edges: 386 MB
above the level before it, against 744 MB in one).  A window (32 edges of 19200 pixels at
640x480) and the end's BA of the benchmark's 200-frame sequences are one chunk."""


def edge_chunks(num_edges: int, pixels: int) -> list[slice]:
    """Consecutive slices of ``num_edges`` edges of ``pixels`` BA pixels each, of at most
    :data:`EDGE_PIXELS_PER_CHUNK` edge pixels (at least one edge) each."""
    step = max(1, EDGE_PIXELS_PER_CHUNK // max(pixels, 1))
    return [slice(start, min(start + step, num_edges)) for start in range(0, max(num_edges, 1), step)]


def project_edges(poses: torch.Tensor, inv_depth: torch.Tensor, rays: torch.Tensor, edges: Edges, intr: Intrinsics) -> Projection:
    """Project every source pixel of ``edges`` (poses ``(K, 4, 4)`` camera-to-world, ``inv_depth
    (K, n)``, ``rays (n, 3)`` of the BA grid with intrinsics ``intr``), in ``inv_depth``'s dtype."""
    poses = poses.to(inv_depth.dtype)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    Rj_T = R[edges.jj].transpose(1, 2)
    baseline = (Rj_T @ (t[edges.ii] - t[edges.jj])[:, :, None])[:, :, 0]  # (E, 3): R_j^T (t_i - t_j)
    rho = inv_depth[edges.ii]
    q = (Rj_T @ R[edges.ii]) @ rays.T + rho[:, None, :] * baseline[:, :, None]
    x, y, z = q.unbind(1)
    valid = z > 1e-2 * rho
    inv_z = 1.0 / torch.where(valid, z, torch.ones_like(z))
    uv = torch.stack([intr.fx * x * inv_z + intr.cx, intr.fy * y * inv_z + intr.cy], dim=1)
    return Projection(q, baseline, rho, inv_z, uv, valid)


def project(poses: torch.Tensor, inv_depth: torch.Tensor, rays: torch.Tensor, edges: Edges, intr: Intrinsics) -> torch.Tensor:
    """Where every source pixel of ``edges`` projects: ``(E, n, 2)`` (e.g. to make exact flow targets)."""
    return project_edges(poses, inv_depth, rays, edges, intr).uv.transpose(1, 2)


def median_residual(poses: torch.Tensor, inv_depth: torch.Tensor, rays: torch.Tensor, edges: Edges,
                    intr: Intrinsics) -> float:
    """The confidence-weighted median of the flow residual norms ``|target - uv|`` of ``edges``
    (arguments as :func:`project_edges`), BA pixels: how well the poses and depths explain the flow
    (0 when nothing is observed)."""
    proj = project_edges(poses, inv_depth, rays, edges, intr)
    residual, _, _ = _residuals(edges, proj, huber=math.inf)
    norm = residual.norm(dim=1).flatten()
    weight = (edges.weights.to(norm.dtype) * proj.valid).flatten()
    if not bool((weight > 0).any()):
        return 0.0
    order = norm.argsort()
    cumulative = weight[order].cumsum(0)
    return float(norm[order][int(torch.searchsorted(cumulative, 0.5 * cumulative[-1]))])


def _residuals(edges: Edges, proj: Projection, huber: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flow residuals ``target - uv`` ``(E, 2, n)`` (0 where a target has no weight), their IRLS
    weights ``(E, n)`` (confidence times Huber; 0 behind the camera) and robust costs ``(E, n)``."""
    observed = edges.weights > 0
    residual = (edges.targets.to(proj.uv.dtype).transpose(1, 2) - proj.uv).masked_fill_(~observed[:, None, :], 0.0)
    norm = residual.norm(dim=1)
    inlier = norm <= huber
    huber_w = torch.where(inlier, torch.ones_like(norm), huber / norm.clamp_min(1e-12))
    cost = torch.where(inlier, 0.5 * norm**2, huber * (norm - 0.5 * huber))
    conf = edges.weights.to(norm.dtype) * proj.valid
    return residual, conf * huber_w, conf * cost


@dataclasses.dataclass(frozen=True)
class Gauge:
    """Which window poses the BA holds fixed, and the scale prior.

    Attributes:
        fixed: ``(K,)`` bool, poses left out of the system.
        scale_pair: ``(a, b)`` window indices whose distance is pinned, or None.
        scale_distance: the distance the prior holds them at.
    """

    fixed: torch.Tensor
    scale_pair: tuple[int, int] | None
    scale_distance: float

    def __post_init__(self) -> None:
        if self.scale_pair is not None and not (bool(self.fixed[self.scale_pair[0]]) and not bool(self.fixed[self.scale_pair[1]])):
            raise ValueError(f"Gauge: the scale prior needs a fixed first and a free second pose, got pair {self.scale_pair}")

    @staticmethod
    def first_fixed(poses: torch.Tensor, fixed: torch.Tensor, established: torch.Tensor | None = None) -> "Gauge":
        """Pin the scale between the first fixed pose and the farthest free pose among
        ``established (K,)`` (default: all), at their current distance; no scale prior when two or
        more poses are fixed (``poses (K, 4, 4)``, ``fixed (K,)`` bool)."""
        anchor = int(torch.nonzero(fixed)[0])
        if int(fixed.sum()) > 1 or bool(fixed.all()):
            return Gauge(fixed, None, 0.0)
        candidates = ~fixed if established is None else ~fixed & established
        if not bool(candidates.any()):
            candidates = ~fixed
        dist = (poses[:, :3, 3] - poses[anchor, :3, 3]).norm(dim=-1)
        dist = torch.where(candidates, dist, torch.full_like(dist, -1.0))
        far = int(dist.argmax())
        return Gauge(fixed, (anchor, far), float(dist[far]))


def free_index(fixed: torch.Tensor) -> torch.Tensor:
    """``(K,)`` position of each pose among the free ones, ``-1`` for fixed poses."""
    idx = torch.cumsum(~fixed, 0) - 1
    return torch.where(fixed, torch.full_like(idx, -1), idx)


def _scaled_rows(scale: torch.Tensor, rows: list[torch.Tensor | None]) -> torch.Tensor:
    """``(E, len(rows), n)``: each ``(E, n)`` row times ``scale (E, n)``, written in place (no stacked
    copy); None is a zero row."""
    out = torch.empty(scale.shape[0], len(rows), scale.shape[1], dtype=scale.dtype, device=scale.device)
    for k, row in enumerate(rows):
        if row is None:
            out[:, k].zero_()
        else:
            torch.mul(scale, row, out=out[:, k])
    return out


def linearize(
    poses: torch.Tensor,
    inv_depth: torch.Tensor,
    rays: torch.Tensor,
    edges: Edges,
    intr: Intrinsics,
    gauge: Gauge,
    options: BAOptions,
) -> tuple[ArrowSystem, float]:
    """Gauss-Newton normal equations at the current estimate, and the robust cost there.

    Args:
        poses: ``(K, 4, 4)`` camera-to-world.
        inv_depth: ``(K, n)``.
        rays: ``(n, 3)``.
        edges: the flow constraints.
        intr: intrinsics of the BA grid.
        gauge: fixed poses and scale prior.
        options: robust kernel and priors.

    Returns:
        The :class:`ArrowSystem` over the free poses and all depths, and the cost.  The system
        carries the a-posteriori variance factor of the flow, ``sum w r^2 / (m - u)``: the robustly
        weighted squared residuals over the redundancy, with ``m`` residual components (two per
        observation in front of its camera) and ``u`` the unknowns they determine (the depths they
        inform and the free poses); 1 when ``m <= u``.  The weights assume a flow noise
        (``flow_noise_px`` at confidence 1); the factor says how much larger (> 1) or smaller than
        that the residuals came out, and covariances multiplied by it describe the noise the flow
        actually had.
    """
    K, n = inv_depth.shape
    num_edges = len(edges)
    device, dtype = inv_depth.device, inv_depth.dtype
    acc = torch.float64  # the system is accumulated in float64 whatever the per-pixel precision
    free = free_index(gauge.fixed.to(device))
    N = int((free >= 0).sum())
    fi, fj = free[edges.ii], free[edges.jj]
    # E blocks: depth of i with pose i (+E_edge) and with pose j (-E_edge), merged per (depth, pose).
    depth_kf, pose_kf = edges.ii.repeat(2), torch.cat([fi, fj])
    keep = pose_kf >= 0
    keys, inverse = torch.unique(depth_kf[keep] * max(N, 1) + pose_kf[keep], return_inverse=True)
    # Edges of a fixed pose add into one spare block, dropped after: no gathered copies of E_edge.
    block_of = torch.full((2 * num_edges,), keys.numel(), dtype=torch.int64, device=device)
    block_of[keep] = inverse
    blocks = torch.zeros(keys.numel() + 1, 6, n, dtype=dtype, device=device)
    p = torch.zeros(K, n, dtype=dtype, device=device)
    g_depth = torch.zeros(K, n, dtype=dtype, device=device)
    C4 = torch.zeros(N, N, 6, 6, dtype=acc, device=device)
    g_pose = torch.zeros(N, 6, dtype=acc, device=device)
    observed, weighted_squares, total_cost = 0, 0.0, 0.0
    for chunk in edge_chunks(num_edges, n):
        part = edges[chunk]
        proj = project_edges(poses, inv_depth, rays, part, intr)
        residual, w, cost = _residuals(part, proj, options.huber_px)

        # Jacobians in the target camera's frame, one (E, n) plane per component. The rows of dpi/dq are
        # e_u = fx/z (1, 0, -x/z) and e_v = fy/z (0, 1, -y/z); with P = R_j^T p_w = q + rho R_j^T t_j, a
        # row's Jacobian in the world twist of pose i is B (P x e, rho e) with B = diag(R_j, R_j), and in
        # the inverse depth e . dq/drho.
        Rj = poses[part.jj, :3, :3].to(dtype)
        x, y, _ = proj.q.unbind(1)
        rho, inv_z = proj.rho, proj.inv_z
        xz, yz = x * inv_z, y * inv_z
        a_u, a_v = intr.fx * inv_z, intr.fy * inv_z
        Px, Py, Pz = (proj.q + rho[:, None, :] * (Rj.transpose(1, 2) @ poses[part.jj, :3, 3:].to(dtype))).unbind(1)
        J_u = _scaled_rows(a_u, [-Py * xz, Pz + Px * xz, -Py, rho, None, -rho * xz])  # (E, 6, n)
        J_v = _scaled_rows(a_v, [-(Pz + Py * yz), Px * yz, Px, None, rho, -rho * yz])
        b = proj.dq_drho
        Jd_u = a_u * (b[:, 0, None] - xz * b[:, 2, None])  # (E, n)
        Jd_v = a_v * (b[:, 1, None] - yz * b[:, 2, None])
        r_u, r_v = residual.unbind(1)

        B = torch.zeros(len(part), 6, 6, dtype=acc, device=device)
        B[:, :3, :3] = B[:, 3:, 3:] = Rj.to(acc)
        wJ_u, wJ_v = J_u * w[:, None, :], J_v * w[:, None, :]
        H_edge = B @ (wJ_u @ J_u.transpose(1, 2) + wJ_v @ J_v.transpose(1, 2)).to(acc) @ B.transpose(1, 2)  # (E, 6, 6)
        g_edge = B @ (wJ_u @ r_u[:, :, None] + wJ_v @ r_v[:, :, None]).to(acc)  # (E, 6, 1)
        wJd_u, wJd_v = w * Jd_u, w * Jd_v
        E_edge = B.to(dtype) @ (J_u * wJd_u[:, None, :] + J_v * wJd_v[:, None, :])  # (E, 6, n)

        p.index_add_(0, part.ii, wJd_u * Jd_u + wJd_v * Jd_v)
        g_depth.index_add_(0, part.ii, wJd_u * r_u + wJd_v * r_v)
        observed += int((proj.valid & (part.weights > 0)).sum())
        squared = r_u.to(acc).square_().add_(r_v.to(acc).square_())  # float64 from the two planes, no (E, 2, n) copies
        weighted_squares += float(squared.mul_(w.to(acc)).sum())
        total_cost += float(cost.sum())
        ci, cj = fi[chunk], fj[chunk]
        for a, b, sign in ((ci, ci, 1.0), (cj, cj, 1.0), (ci, cj, -1.0), (cj, ci, -1.0)):
            keep = (a >= 0) & (b >= 0)
            C4.index_put_((a[keep], b[keep]), sign * H_edge[keep], accumulate=True)
        for a, sign in ((ci, 1.0), (cj, -1.0)):
            keep = a >= 0
            g_pose.index_add_(0, a[keep], sign * g_edge[keep, :, 0])
        blocks.index_add_(0, block_of[chunk], E_edge)
        blocks.index_add_(0, block_of[num_edges:][chunk], E_edge, alpha=-1.0)

    informed = int((p > 0).sum())
    p = options.depth_prior + p.to(acc)
    g_depth = g_depth.to(acc)
    redundancy = 2 * observed - informed - 6 * N
    factor = weighted_squares / redundancy if redundancy > 0 else 1.0
    blocks = torch.empty(keys.numel(), n, 6, dtype=acc, device=device).copy_(blocks[:-1].transpose(1, 2))  # one copy

    C = C4.permute(0, 2, 1, 3).reshape(6 * N, 6 * N)
    g_pose = g_pose.flatten()
    if gauge.scale_pair is not None:
        a, b = gauge.scale_pair
        r_s, J_s = _scale_residual(poses, a, b, gauge.scale_distance)
        fb = int(free[b])
        sl = slice(6 * fb, 6 * fb + 6)
        C[sl, sl] += options.scale_prior * torch.outer(J_s, J_s)
        g_pose[sl] -= options.scale_prior * J_s * r_s
        total_cost += 0.5 * options.scale_prior * float(r_s) ** 2
    system = ArrowSystem(C, p, g_pose, g_depth, keys // max(N, 1), keys % max(N, 1), blocks, factor)
    return system, total_cost


def _scale_residual(poses: torch.Tensor, a: int, b: int, distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``r = |t_b - t_a| - distance`` and its Jacobian ``(6,)`` in the left twist of pose ``b``
    (``t_b <- t_b + omega x t_b + v``)."""
    diff = poses[b, :3, 3] - poses[a, :3, 3]
    norm = diff.norm().clamp_min(1e-12)
    u = diff / norm
    return norm - distance, torch.cat([torch.cross(poses[b, :3, 3], u, dim=0), u])


def total_cost(
    poses: torch.Tensor, inv_depth: torch.Tensor, rays: torch.Tensor, edges: Edges, intr: Intrinsics, gauge: Gauge, options: BAOptions
) -> float:
    """The robust cost :func:`linearize` minimises, without the Jacobians."""
    value = 0.0
    for chunk in edge_chunks(len(edges), inv_depth.shape[1]):
        part = edges[chunk]
        value += float(_residuals(part, project_edges(poses, inv_depth, rays, part, intr), options.huber_px)[2].sum())
    if gauge.scale_pair is not None:
        r_s, _ = _scale_residual(poses, *gauge.scale_pair, gauge.scale_distance)
        value += 0.5 * options.scale_prior * float(r_s) ** 2
    return value


def retract(poses: torch.Tensor, inv_depth: torch.Tensor, fixed: torch.Tensor, dx_pose: torch.Tensor,
            dx_depth: torch.Tensor | None, options: BAOptions) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a step: ``T_i <- exp(dx_i) T_i`` for free poses, ``rho <- clamp(rho + dx)`` (each keeps
    its dtype)."""
    new_poses = poses.clone()
    free = torch.nonzero(~fixed).flatten()
    new_poses[free] = se3_exp(dx_pose.to(poses.dtype)) @ poses[free]
    new_depth = inv_depth if dx_depth is None else (inv_depth + dx_depth.to(inv_depth.dtype)).clamp(options.min_inverse_depth, options.max_inverse_depth)
    return new_poses, new_depth


@dataclasses.dataclass
class BAResult:
    """State after :func:`bundle_adjust`, and the system linearised there (for the covariances)."""

    poses: torch.Tensor
    """``(K, 4, 4)``."""
    inv_depth: torch.Tensor
    """``(K, n)``."""
    system: ArrowSystem
    """Linearised at the returned state."""
    costs: list[float]
    """Cost before the first and after every accepted iteration."""


def bundle_adjust(
    poses: torch.Tensor,
    inv_depth: torch.Tensor,
    rays: torch.Tensor,
    edges: Edges,
    intr: Intrinsics,
    gauge: Gauge,
    options: BAOptions,
    iterations: int,
    poses_only: bool = False,
) -> BAResult:
    """Levenberg-Marquardt on the window: each step solves the damped Schur complement by Cholesky
    and back-substitutes the depths; a step that raises the cost is rejected and the damping grows;
    it stops after ``iterations`` steps or once a step gains less than ``options.tolerance``.

    Args:
        poses: ``(K, 4, 4)`` camera-to-world initial estimate.
        inv_depth: ``(K, n)`` initial inverse depths.
        rays: ``(n, 3)`` rays of the BA grid.
        edges: flow constraints.
        intr: BA-grid intrinsics.
        gauge: fixed poses and scale prior.
        options: kernel, priors, damping.
        iterations: most LM iterations.
        poses_only: keep the depths fixed (motion-only BA, used to initialise a new keyframe).
    """
    lam = options.lm_lambda
    fixed = gauge.fixed.to(poses.device)
    system, cost = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
    costs = [cost]
    for _ in range(iterations):
        if poses_only:
            C = system.C + torch.diag(lam * system.C.diagonal() + lam * 1e-4)
            dx_pose = torch.cholesky_solve(system.g_pose[:, None], cholesky_with_jitter(C))[:, 0].view(-1, 6)
            dx_depth = None
        else:
            dx_pose, dx_depth = system.solve(pose_damping=lam)
        new_poses, new_depth = retract(poses, inv_depth, fixed, dx_pose, dx_depth, options)
        new_cost = total_cost(new_poses, new_depth, rays, edges, intr, gauge, options)
        if new_cost <= cost:
            converged = cost - new_cost < options.tolerance * cost
            poses, inv_depth = new_poses, new_depth
            lam = max(lam / 3.0, 1e-7)
            system, cost = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
            costs.append(cost)
            if converged:
                break
        else:
            lam *= 4.0
    return BAResult(poses, inv_depth, system, costs)
