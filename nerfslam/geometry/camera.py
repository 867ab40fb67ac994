"""Pinhole intrinsics of an image, and the pixel rays they define."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

Array = np.ndarray | torch.Tensor


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (pixels) of a ``width`` x ``height`` image; pixel centres at integer + 0.5
    are *not* assumed: pixel (u, v) projects to ``u = fx * x / z + cx`` with u the column index."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise ValueError(f"invalid intrinsics {self}: focal lengths and size must be positive")

    @property
    def K(self) -> np.ndarray:
        """Calibration matrix ``(3, 3)`` float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The intrinsics of the same camera resampled to ``width`` x ``height`` (corner-aligned
        pixel grid: a pixel edge at 0 stays at 0)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )

    def subsampled(self, stride: int) -> "Intrinsics":
        """The camera of every ``stride``-th pixel of this image in each direction, from pixel
        ``stride // 2``: its pixel ``(u, v)`` is exactly this image's ``(stride * u + stride // 2,
        stride * v + stride // 2)``, so a render with it equals those pixels of the full render (and
        ``image[stride // 2::stride, stride // 2::stride]`` is its ground truth)."""
        first = stride // 2
        return Intrinsics(self.fx / stride, self.fy / stride, (self.cx - first) / stride, (self.cy - first) / stride,
                          len(range(first, self.width, stride)), len(range(first, self.height, stride)))

    def unproject(self, u: Array, v: Array, z: Array | None = None) -> Array:
        """Camera-frame points ``(..., 3)`` of pixel columns ``u`` and rows ``v`` (same shape, numpy or
        torch, in their dtype) at z-depth ``z`` (same shape; None: 1, the ray direction with unit z).
        The one unprojection of the project: every pixel-to-ray and depth-to-point goes through it."""
        x, y = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        if isinstance(x, torch.Tensor):
            rays = torch.stack([x, y, torch.ones_like(x)], dim=-1)
        else:
            rays = np.stack([x, y, np.ones_like(x)], axis=-1)
        return rays if z is None else rays * z[..., None]

    def rays(self, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Camera-frame ray directions with unit z, one per pixel: ``(H, W, 3)``."""
        v, u = torch.meshgrid(
            torch.arange(self.height, device=device, dtype=dtype),
            torch.arange(self.width, device=device, dtype=dtype),
            indexing="ij",
        )
        return self.unproject(u, v)
