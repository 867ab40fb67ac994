"""Multiresolution hash encoding (Instant-NGP, Mueller et al. 2022) of points in the unit cube.

Level ``l`` has ``R_l = floor(base * b**l)`` cells per axis, ``b`` chosen so that the last level has
``max_resolution``.  Its ``(R_l + 1)**3`` vertices index their own table rows densely while they fit
the table size ``T = 2**log2_table_size``; finer levels hash vertex ``(x, y, z)`` to row
``(x * 1 XOR y * 2654435761 XOR z * 805459861) mod T``.  A point's feature at a level is the trilinear
interpolation of its cell's 8 vertex rows; the levels' features are concatenated.

Two implementations compute the same function:

- ``plain``: the straightforward PyTorch formulation; the reference, and the path on devices the fused
  kernel does not serve (CUDA) and for other dtypes.
- ``fused``: the CPU kernel of :mod:`nerfslam.mapping.nerf.hashgrid_fused` (hash, gather and weight in
  one pass; recomputing, atomic-free backward), float32 and float64 tables; from a float32 table it
  also writes bfloat16 features directly (what the field's MLPs read: no cast of the features or of
  their gradient, and half the memory for the level passes to stride through).

Gradients flow to the table and, on both paths, to the points (d features / d points, used when ray
samples depend on refined poses); a coordinate outside [0, 1] is clamped and gets zero gradient.
"""

from __future__ import annotations

import itertools
import math
import warnings

import torch
from torch import nn

from nerfslam.mapping.nerf import hashgrid_fused

PRIMES = (1, 2654435761, 805459861)
"""Spatial-hash primes for x, y, z."""

IMPLEMENTATIONS = ("auto", "plain", "fused")
"""``auto``: fused on CPU when its kernel builds and the dtype is float32/float64, else plain."""

INIT_SCALE = 1e-4
"""Table entries start uniform in [-INIT_SCALE, INIT_SCALE]."""

# Vertex offsets of a cell's 8 corners; bit 0 is +x, bit 1 +y, bit 2 +z (as in the kernel).
_CORNER_BITS = torch.tensor([[c & 1, (c >> 1) & 1, c >> 2] for c in range(8)], dtype=torch.int64)


def level_resolutions(num_levels: int, base_resolution: int, max_resolution: int) -> tuple[int, ...]:
    """Cells per axis of each level: geometric growth from ``base_resolution`` to ``max_resolution``."""
    if num_levels == 1:
        return (base_resolution,)
    growth = math.exp((math.log(max_resolution) - math.log(base_resolution)) / (num_levels - 1))
    # The epsilon keeps floor() from dropping the last level to max_resolution - 1 by rounding.
    return tuple(int(math.floor(base_resolution * growth**level + 1e-6)) for level in range(num_levels))


class HashGrid(nn.Module):
    """Maps ``points (N, 3)`` in [0, 1]^3 to ``features (N, num_levels * features_per_level)``.

    Features are level-major: ``features[:, l * F:(l + 1) * F]`` belong to level ``l``.  Points outside
    the unit cube are clamped to it.  The only state is the parameter ``table (rows, F)``, levels
    stacked (coarse dense levels hold ``(R + 1)**3`` rows, hashed ones ``2**log2_table_size``).

    Args:
        num_levels: resolution levels L.
        features_per_level: features F per level.
        log2_table_size: log2 of the rows of each hashed level.
        base_resolution: cells per axis of the coarsest level.
        max_resolution: cells per axis of the finest level.
        implementation: one of :data:`IMPLEMENTATIONS`.  ``fused`` raises if its kernel cannot be built
            or the table is not a float32/float64 CPU tensor; ``auto`` then warns once and uses plain.
        device: where the table lives.
        dtype: the table's dtype (default: torch's default float dtype).
    """

    def __init__(
        self,
        num_levels: int = 16,
        features_per_level: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        max_resolution: int = 2048,
        implementation: str = "auto",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if implementation not in IMPLEMENTATIONS:
            raise ValueError(f"HashGrid implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
        if num_levels < 1 or features_per_level < 1:
            raise ValueError(f"HashGrid needs num_levels >= 1 and features_per_level >= 1, got "
                             f"{num_levels} and {features_per_level}")
        if not 1 <= log2_table_size <= 32:
            raise ValueError(f"HashGrid log2_table_size must lie in [1, 32], got {log2_table_size}")
        if not 1 <= base_resolution <= max_resolution:
            raise ValueError(f"HashGrid needs 1 <= base_resolution <= max_resolution, got {base_resolution} "
                             f"and {max_resolution}")
        self.num_levels = num_levels
        self.features_per_level = features_per_level
        self.log2_table_size = log2_table_size
        self.implementation = implementation
        self.resolutions = level_resolutions(num_levels, base_resolution, max_resolution)
        hashed_rows = 2**log2_table_size
        self.dense_levels = tuple((r + 1) ** 3 <= hashed_rows for r in self.resolutions)
        self.level_rows = tuple((r + 1) ** 3 if d else hashed_rows for r, d in zip(self.resolutions, self.dense_levels))
        self.level_offsets = tuple(itertools.accumulate(self.level_rows, initial=0))
        self._layout = hashgrid_fused.LevelLayout.of(self.resolutions, self.level_offsets, self.dense_levels)
        self.table = nn.Parameter(torch.empty(self.level_offsets[-1], features_per_level, device=device, dtype=dtype))
        nn.init.uniform_(self.table, -INIT_SCALE, INIT_SCALE)
        self._warned = False
        if implementation == "fused" and hashgrid_fused.load_kernel() is None:
            raise RuntimeError(f"HashGrid implementation='fused': kernel unavailable: {hashgrid_fused.kernel_error()}")

    @property
    def output_dim(self) -> int:
        """Features per point, ``num_levels * features_per_level``."""
        return self.num_levels * self.features_per_level

    @property
    def fused_active(self) -> bool:
        """Whether :meth:`forward` runs the fused kernel for the table's current device and dtype."""
        return (self.implementation != "plain" and self._kernel_serves_table()
                and hashgrid_fused.load_kernel() is not None)

    def _kernel_serves_table(self) -> bool:
        return self.table.device.type == "cpu" and self.table.dtype in hashgrid_fused.KERNEL_DTYPES

    def forward(self, points: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
        """``points (N, 3)`` -> ``features (N, num_levels * features_per_level)`` in ``dtype`` (default
        the table's; the fused kernel writes bfloat16 from a float32 table itself)."""
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"HashGrid expects points of shape (N, 3), got {tuple(points.shape)}")
        if not points.is_floating_point():
            raise ValueError(f"HashGrid expects floating-point points, got {points.dtype}")
        # Positions need at least float32: a bfloat16 x * 2048 would be off by several cells.
        points = points.to(device=self.table.device, dtype=torch.promote_types(self.table.dtype, torch.float32))
        dtype = dtype or self.table.dtype
        if self.fused_active:
            kernel_dtype = dtype if (self.table.dtype, dtype) in hashgrid_fused.KERNEL_SUFFIXES else None
            features = hashgrid_fused.FusedHashEncoding.apply(points.contiguous(), self.table.contiguous(),
                                                              self._layout, kernel_dtype)
            return features.to(dtype)
        if self.implementation == "fused":
            raise RuntimeError(f"HashGrid implementation='fused' serves float32/float64 CPU tables, got a "
                               f"{self.table.dtype} table on {self.table.device}; use 'auto' or 'plain'")
        if self.implementation == "auto" and self._kernel_serves_table() and not self._warned:
            warnings.warn(f"HashGrid: fused CPU kernel unavailable ({hashgrid_fused.kernel_error()}); "
                          "using the plain PyTorch path, which is several times slower", RuntimeWarning,
                          stacklevel=2)
            self._warned = True
        return self._plain(points).to(dtype)

    def _plain(self, points: torch.Tensor) -> torch.Tensor:
        """The reference formulation: per level, all 8 corner rows and weights as ``(N, 8)`` tensors."""
        points = points.clamp(0.0, 1.0)
        bits = _CORNER_BITS.to(points.device)
        hashed_mask = 2**self.log2_table_size - 1
        features = []
        for level, res in enumerate(self.resolutions):
            scaled = points * res
            # nan_to_num keeps NaN points in bounds (their features stay NaN through the fractions).
            cell = torch.nan_to_num(scaled.detach(), nan=0.0).floor().clamp(max=res - 1)
            frac = scaled - cell  # (N, 3); its gradient w.r.t. the points is res
            vertex = cell.long()[:, None, :] + bits  # (N, 8, 3)
            if self.dense_levels[level]:
                rows = vertex[..., 0] + vertex[..., 1] * (res + 1) + vertex[..., 2] * (res + 1) ** 2
            else:
                rows = (vertex[..., 0] * PRIMES[0]) ^ (vertex[..., 1] * PRIMES[1]) ^ (vertex[..., 2] * PRIMES[2])
                rows = rows & hashed_mask
            weights = torch.where(bits.bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(-1)  # (N, 8)
            corners = self.table[rows + self.level_offsets[level]]  # (N, 8, F)
            features.append((weights[..., None] * corners).sum(1))
        return torch.cat(features, dim=1).to(self.table.dtype)

    def extra_repr(self) -> str:
        return (f"levels={self.num_levels}, features_per_level={self.features_per_level}, "
                f"table=2^{self.log2_table_size}, resolutions={self.resolutions[0]}..{self.resolutions[-1]}, "
                f"dense_levels={sum(self.dense_levels)}, implementation={self.implementation!r}")
