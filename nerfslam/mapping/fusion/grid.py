"""A dense TSDF voxel grid with colour, integrated (and de-integrated) one depth map at a time.

Storage is dense; the work per depth map is restricted to the 8^3-voxel blocks that intersect the
camera frustum up to the farthest valid depth plus the truncation, found by projecting block
bounding spheres first.  Every voxel of those blocks is then projected into the image at once
(projective TSDF, nearest pixel), so free space in front of surfaces is carved as in KinectFusion.
On the CPU a fused numba kernel does the per-voxel work; the tensor formulation serves other devices
(and is the reference the kernel is tested against).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.mapping.fusion.integrate_numba import BLOCK, integrate_blocks


class TSDFVolume:
    """Truncated signed distances, weights and colours on a regular grid.

    Voxel ``(i, j, k)`` has its centre at ``origin + voxel_size * (i, j, k)``; ``voxels`` voxels span
    the longest side of ``bounds``, and the grid reaches a truncation distance beyond them.  Unobserved voxels have
    weight 0 (and tsdf 1).  The tsdf is the projective distance to the surface divided by the
    truncation, clipped to [-1, 1]; voxels more than one truncation behind a surface are not updated.

    Args:
        bounds: ``(2, 3)`` min and max corner the grid must cover (world units).
        voxels: voxels along the longest side of ``bounds``.
        truncation_voxels: truncation distance in voxels.
        device: where the grid lives.
        weight_dropoff: let observations behind a surface count less the deeper they lie, so that
            a surface's far side does not grow into the space other views see as free.
        chunk_voxels: voxels projected per chunk by the tensor path (bounds its temporary memory).
        kernel: ``numba`` (the fused CPU kernel), ``torch`` (tensor operations, any device) or
            ``auto`` (numba on the CPU, torch elsewhere).
    """

    def __init__(
        self,
        bounds: np.ndarray,
        voxels: int = 256,
        truncation_voxels: float = 10.0,
        device: torch.device | str = "cpu",
        weight_dropoff: bool = True,
        chunk_voxels: int = 1 << 21,
        kernel: str = "auto",
    ) -> None:
        bounds = np.asarray(bounds, dtype=np.float64)
        if bounds.shape != (2, 3) or not np.isfinite(bounds).all() or not (bounds[1] > bounds[0]).all():
            raise ValueError(f"TSDF bounds must be a finite (2, 3) min/max corner pair with max > min, got {bounds.tolist()}")
        if voxels < 2:
            raise ValueError(f"TSDF grid needs at least 2 voxels along the longest side, got {voxels}")
        if truncation_voxels < 2:
            raise ValueError(f"TSDF truncation must span at least 2 voxels, got {truncation_voxels}")
        extent = bounds[1] - bounds[0]
        self.voxel_size = float(extent.max() / (voxels - 1))
        self.truncation = float(truncation_voxels * self.voxel_size)
        # A margin of one truncation (and a voxel) around the bounds, so that a surface lying on them
        # still has voxels on both sides of its zero crossing.
        margin = math.ceil(truncation_voxels) + 1
        cells = np.ceil(extent / self.voxel_size - 1e-6).astype(int) + 1 + 2 * margin
        self.blocks = tuple(int(b) for b in np.ceil(cells / BLOCK))
        self.shape = tuple(b * BLOCK for b in self.blocks)
        """Voxels per axis: the bounds, the margins, padded up to whole blocks."""
        self.origin = bounds[0] - margin * self.voxel_size
        self.device = torch.device(device)
        if kernel not in ("auto", "numba", "torch"):
            raise ValueError(f"TSDF kernel must be auto, numba or torch, got {kernel!r}")
        if kernel == "numba" and self.device.type != "cpu":
            raise ValueError(f"the numba TSDF kernel runs on the CPU only, and the grid is on {self.device}")
        self.kernel = ("numba" if self.device.type == "cpu" else "torch") if kernel == "auto" else kernel
        self.weight_dropoff = weight_dropoff
        self.chunk_voxels = int(chunk_voxels)
        n = int(np.prod(self.shape))
        self.tsdf = torch.ones(n, device=self.device)
        self.weight = torch.zeros(n, device=self.device)
        self.color = torch.zeros(n, 3, device=self.device)
        grid = torch.meshgrid(*(torch.arange(b, device=self.device) for b in self.blocks), indexing="ij")
        self._block_ijk = torch.stack(grid, dim=-1).reshape(-1, 3)
        offsets = torch.meshgrid(*(torch.arange(BLOCK, device=self.device),) * 3, indexing="ij")
        self._offsets = torch.stack(offsets, dim=-1).reshape(-1, 3)
        self._strides = torch.tensor([self.shape[1] * self.shape[2], self.shape[2], 1], device=self.device)

    def integrate(
        self,
        depth: torch.Tensor,
        weight: torch.Tensor,
        rgb: torch.Tensor,
        c2w: torch.Tensor,
        intrinsics: Intrinsics,
        sign: float = 1.0,
    ) -> int:
        """Fuse one depth map (``sign=+1``) or remove one fused before with the same values (``-1``).

        Args:
            depth: ``(H, W)`` z-depth; 0 or NaN invalid.
            weight: ``(H, W)`` per-pixel weight; pixels of weight 0 are skipped.
            rgb: ``(H, W, 3)`` in [0, 1].
            c2w: ``(4, 4)`` camera-to-world.
            intrinsics: of ``depth``.
            sign: +1 to integrate, -1 to de-integrate.

        Returns:
            The number of voxels updated.
        """
        h, w = intrinsics.height, intrinsics.width
        if depth.shape != (h, w) or weight.shape != (h, w) or rgb.shape != (h, w, 3):
            raise ValueError(
                f"TSDF integrate: depth {tuple(depth.shape)}, weight {tuple(weight.shape)} and rgb {tuple(rgb.shape)} "
                f"must match the intrinsics' {h}x{w} image"
            )
        dev = self.device
        depth = torch.nan_to_num(depth.to(dev, torch.float32), nan=0.0)
        weight = torch.where(depth > 0, weight.to(dev, torch.float32), torch.zeros((), device=dev))
        if not bool((weight > 0).any()):
            return 0
        rgb = rgb.to(dev, torch.float32).reshape(-1, 3)
        w2c = torch.linalg.inv(c2w.to(torch.float64)).to(dev)
        # Grid indices map to camera coordinates linearly: x_cam = A @ ijk + b.
        A = (w2c[:3, :3] * self.voxel_size).float()
        b = (w2c[:3, :3] @ torch.as_tensor(self.origin, dtype=torch.float64, device=dev) + w2c[:3, 3]).float()
        blocks = self._visible_blocks(A, b, float(depth.max()), intrinsics)
        flat_depth, flat_weight = depth.reshape(-1), weight.reshape(-1)
        if self.kernel == "numba":
            camera = np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])
            return integrate_blocks(
                blocks.numpy(), A.numpy(), b.numpy(), camera, w, h, flat_depth.numpy(), flat_weight.numpy(),
                rgb.numpy(), self.truncation, self.voxel_size, self.weight_dropoff, float(sign),
                self._strides.numpy(), self.tsdf.numpy(), self.weight.numpy(), self.color.numpy(),
            )
        per_chunk = max(1, self.chunk_voxels // BLOCK**3)
        updated = 0
        for start in range(0, len(blocks), per_chunk):
            ijk = (blocks[start : start + per_chunk, None, :] * BLOCK + self._offsets).reshape(-1, 3)
            cam = ijk.float() @ A.T + b
            z = cam[:, 2]
            in_front = z > 1e-6
            safe_z = torch.where(in_front, z, torch.ones_like(z))
            u = torch.round(intrinsics.fx * cam[:, 0] / safe_z + intrinsics.cx)
            v = torch.round(intrinsics.fy * cam[:, 1] / safe_z + intrinsics.cy)
            inside = in_front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            pixel = (v.clamp(0, h - 1) * w + u.clamp(0, w - 1)).long()
            obs_weight = torch.where(inside, flat_weight[pixel], torch.zeros_like(z))
            sdf = flat_depth[pixel] - z
            keep = (obs_weight > 0) & (sdf >= -self.truncation)
            if not bool(keep.any()):
                continue
            index = (ijk[keep] * self._strides).sum(-1)
            sdf = sdf[keep]
            obs_tsdf = (sdf / self.truncation).clamp(max=1.0)
            obs_weight = obs_weight[keep]
            if self.weight_dropoff:
                obs_weight = obs_weight * self._dropoff(sdf)
            self._update(index, obs_tsdf, sign * obs_weight, rgb[pixel[keep]])
            updated += int(index.numel())
        return updated

    def _dropoff(self, sdf: torch.Tensor) -> torch.Tensor:
        """Weight factor ``(M,)`` for signed distances ``sdf (M,)``: 1 up to one voxel behind the
        surface, then falling linearly to 0 at one truncation behind (as voxblox does)."""
        behind = (self.truncation + sdf) / (self.truncation - self.voxel_size)
        return torch.where(sdf < -self.voxel_size, behind.clamp(0.0, 1.0), torch.ones_like(sdf))

    def _visible_blocks(self, A: torch.Tensor, b: torch.Tensor, max_depth: float, intrinsics: Intrinsics) -> torch.Tensor:
        """Block indices ``(M, 3)`` whose bounding sphere meets the frustum up to ``max_depth`` plus
        the truncation."""
        centre = (self._block_ijk.float() * BLOCK + (BLOCK - 1) / 2) @ A.T + b
        radius = math.sqrt(3) * BLOCK * self.voxel_size / 2
        z = centre[:, 2]
        near = (z + radius > 0) & (z - radius < max_depth + self.truncation)
        # A sphere at depth z > r projects within f r / (z - r) pixels of its centre's projection.
        ahead = z > radius
        safe = torch.where(ahead, z, torch.ones_like(z))
        margin_u = intrinsics.fx * radius / torch.where(ahead, z - radius, torch.ones_like(z))
        margin_v = intrinsics.fy * radius / torch.where(ahead, z - radius, torch.ones_like(z))
        u = intrinsics.fx * centre[:, 0] / safe + intrinsics.cx
        v = intrinsics.fy * centre[:, 1] / safe + intrinsics.cy
        on_image = (u > -margin_u) & (u < intrinsics.width - 1 + margin_u) & (v > -margin_v) & (v < intrinsics.height - 1 + margin_v)
        return self._block_ijk[near & (~ahead | on_image)]

    def _update(self, index: torch.Tensor, obs_tsdf: torch.Tensor, obs_weight: torch.Tensor, obs_rgb: torch.Tensor) -> None:
        """Weighted running means at voxels ``index (M,)`` (unique); negative weights remove."""
        old_w = self.weight[index]
        new_w = old_w + obs_weight
        # A voxel whose weight returns to (about) zero is unobserved again.
        alive = new_w > 1e-6 * obs_weight.abs().clamp_min(1e-12)
        safe_w = torch.where(alive, new_w, torch.ones_like(new_w))
        tsdf = (self.tsdf[index] * old_w + obs_tsdf * obs_weight) / safe_w
        color = (self.color[index] * old_w[:, None] + obs_rgb * obs_weight[:, None]) / safe_w[:, None]
        self.tsdf[index] = torch.where(alive, tsdf.clamp(-1.0, 1.0), torch.ones_like(tsdf))
        self.weight[index] = torch.where(alive, new_w, torch.zeros_like(new_w))
        self.color[index] = torch.where(alive[:, None], color.clamp(0.0, 1.0), torch.zeros_like(color))

    def volumes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tsdf (X, Y, Z), weight (X, Y, Z), color (X, Y, Z, 3))`` as numpy float32 arrays."""
        return (
            self.tsdf.reshape(self.shape).cpu().numpy(),
            self.weight.reshape(self.shape).cpu().numpy(),
            self.color.reshape(*self.shape, 3).cpu().numpy(),
        )
