"""Small problems with known geometry for the tracking tests: a BA-shaped problem with exact flow
targets, and a short rendered sequence in front of textured planes."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.geometry.lie import se3_exp
from nerfslam.interfaces import Frame
from nerfslam.tracking.ba_problem import Edges, project
from nerfslam.tracking.flow import FlowConfig

BUILT_FOR = {"init_estimator": "ransac", "flow": FlowConfig(finest_scale=-1), "ba_min_width": 40}
"""The dense BA tracker settings some toy sequences here were built for (the defaults before the
LMedS start, full-resolution flow and the 80-wide floor of the BA grid: their 160x120 frames had a
40x30 grid): tests that depend on where their keyframes land use them."""


def make_problem(keyframes: int = 4, width: int = 16, height: int = 12, noise_px: float = 0.0, seed: int = 0):
    """Poses moving sideways with small rotations, random inverse depths, and edges between
    keyframes at most 2 apart whose targets are the exact projections (plus ``noise_px`` noise);
    a fifth of the targets have weight 0.

    Returns:
        ``poses (K, 4, 4)``, ``inv_depth (K, n)``, ``rays (n, 3)``, ``edges``, ``intrinsics``.
    """
    gen = torch.Generator().manual_seed(seed)
    dt = torch.float64
    intr = Intrinsics(1.2 * width, 1.2 * width, width / 2 - 0.5, height / 2 - 0.5, width, height)
    rays = intr.rays(dtype=dt).reshape(-1, 3)
    n = rays.shape[0]
    poses = torch.eye(4, dtype=dt).repeat(keyframes, 1, 1)
    for k in range(1, keyframes):
        rot = 0.05 * torch.randn(3, generator=gen, dtype=dt)
        poses[k] = se3_exp(torch.cat([rot, torch.tensor([0.2 * k, 0.03 * k, 0.05], dtype=dt)]))
    inv_depth = 1.0 / (2.0 + torch.rand(keyframes, n, generator=gen, dtype=dt))
    pairs = [(i, j) for i in range(keyframes) for j in range(keyframes) if i != j and abs(i - j) <= 2]
    ii = torch.tensor([i for i, _ in pairs])
    jj = torch.tensor([j for _, j in pairs])
    weights = 0.2 + torch.rand(len(pairs), n, generator=gen, dtype=dt)
    weights[torch.rand(len(pairs), n, generator=gen) < 0.2] = 0.0  # unmatched pixels, as flow has
    blank = Edges(ii, jj, torch.zeros(len(pairs), n, 2, dtype=dt), weights)
    uv = project(poses, inv_depth, rays, blank, intr)
    targets = uv + noise_px * torch.randn(uv.shape, generator=gen, dtype=dt)
    return poses, inv_depth, rays, Edges(ii, jj, targets, weights), intr


def dense_hessian(system) -> tuple[torch.Tensor, torch.Tensor]:
    """The full ``H (6N + M, 6N + M)`` and ``g`` of an :class:`ArrowSystem`, written out densely."""
    C, E, p, g = system.dense()
    H = torch.cat([torch.cat([C, E], 1), torch.cat([E.T, torch.diag(p)], 1)], 0)
    return H, g


# Planar rectangles (origin, axis a, axis b); a point is origin + s a + t b with s, t in [0, 1].
_PLANES = [
    ((-4.0, -3.0, 4.0), (8.0, 0.0, 0.0), (0.0, 6.0, 0.0)),  # back wall
    ((-4.0, 1.2, 0.0), (8.0, 0.0, 0.0), (0.0, 0.0, 4.0)),  # floor
    ((-2.5, -3.0, 0.0), (0.0, 0.0, 4.0), (0.0, 6.0, 0.0)),  # left wall
    ((-0.9, -0.4, 2.4), (1.0, 0.0, 0.0), (0.0, 1.6, 0.0)),  # box front
    ((0.1, -0.4, 2.4), (0.0, 0.0, 0.8), (0.0, 1.6, 0.0)),  # box side
]


def _noise_texture(seed: int, size: int = 256) -> np.ndarray:
    """Band-limited, non-periodic grey texture ``(size, size)`` float32 in [0, 1] (octaves of noise)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size), np.float32)
    for octave in (4, 8, 16, 32):
        coarse = rng.random((size * octave // 64, size * octave // 64)).astype(np.float32)
        out += cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC) / octave**0.5
    out -= out.min()
    return out / out.max()


def render_planes(c2w: np.ndarray, intr: Intrinsics, textures: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Exact ray casting of :data:`_PLANES`: ``rgb (H, W, 3)`` float32 and z-depth ``(H, W)``."""
    rays = intr.rays(dtype=torch.float64).numpy().reshape(-1, 3)
    dirs, origin = rays @ c2w[:3, :3].T, c2w[:3, 3]
    best_t = np.full(len(rays), np.inf)
    colour = np.zeros(len(rays), np.float32)
    for (o, a, b), tex in zip(_PLANES, textures):
        o, a, b = map(np.asarray, (o, a, b))
        normal = np.cross(a, b)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((o - origin) @ normal) / (dirs @ normal)
        hit = origin + t[:, None] * dirs - o
        s, r = hit @ a / (a @ a), hit @ b / (b @ b)
        ok = (t > 0) & (t < best_t) & (s >= 0) & (s <= 1) & (r >= 0) & (r <= 1)
        size = tex.shape[0] - 1
        # 25 texels per metre along each axis.
        u = (s * np.linalg.norm(a) * 25.0) % size
        v = (r * np.linalg.norm(b) * 25.0) % size
        shape = (intr.height, intr.width)  # remap's maps must be under 32767 on a side
        sampled = cv2.remap(tex, u.astype(np.float32).reshape(shape), v.astype(np.float32).reshape(shape),
                            cv2.INTER_LINEAR).reshape(-1)
        colour = np.where(ok, sampled, colour)
        best_t = np.where(ok, t, best_t)
    depth = (best_t * rays[:, 2]).reshape(intr.height, intr.width)
    rgb = np.repeat(colour.reshape(intr.height, intr.width, 1), 3, axis=2)
    return rgb * np.array([1.0, 0.9, 0.8], np.float32), depth.astype(np.float32)


def planes_frames(poses: list[np.ndarray], width: int = 160, height: int = 120) -> tuple[Intrinsics, list[Frame]]:
    """Frames (with ground truth) seen from camera-to-world ``poses`` in front of the textured planes."""
    intr = Intrinsics(0.8 * width, 0.8 * width, width / 2 - 0.5, height / 2 - 0.5, width, height)
    textures = [_noise_texture(seed) for seed in range(len(_PLANES))]
    out = []
    for k, c2w in enumerate(poses):
        rgb, depth = render_planes(c2w, intr, textures)
        out.append(Frame(k, k / 30.0, rgb, depth, c2w, intr))
    return intr, out


def camera(rotation_vector, position) -> np.ndarray:
    """Camera-to-world ``(4, 4)`` from a rotation vector (radians) and a position (metres)."""
    c2w = np.eye(4)
    c2w[:3, :3] = cv2.Rodrigues(np.asarray(rotation_vector, dtype=np.float64))[0]
    c2w[:3, 3] = position
    return c2w


def planes_sequence(frames: int = 30, width: int = 160, height: int = 120) -> tuple[Intrinsics, list[Frame]]:
    """A camera sliding 1.2 m sideways with a gentle yaw in front of textured planes (ground truth
    included in the frames)."""
    poses = []
    for k in range(frames):
        s = k / max(frames - 1, 1)
        poses.append(camera([0.03 * np.sin(3 * s), 0.15 * np.sin(2 * np.pi * s), 0.0],
                            [-0.6 + 1.2 * s, -0.1 * np.sin(2 * np.pi * s), 0.3 * s]))
    return planes_frames(poses, width, height)
