"""An Instant-NGP-style occupancy grid: a coarse voxel grid over the scene box holding an exponential
moving average of the field's density, refreshed on a schedule, used to skip empty space when marching
rays with a fixed step, with early termination once the transmittance is spent.  Its samples are packed
(variable length per ray): see :func:`nerfslam.mapping.nerf.rendering.composite_packed`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch
from torch import nn

from nerfslam.mapping.nerf.rendering import transmittance_packed


@dataclasses.dataclass
class PackedSamples:
    """Variable-length samples of ``num_rays`` rays, those of a ray contiguous and in order.

    Attributes:
        ray_indices: ``(M,)`` int64, the ray each sample belongs to (sorted).
        t: ``(M,)`` sample distances along the ray.
        deltas: ``(M,)`` interval lengths.
        num_rays: number of rays ``R``.
    """

    ray_indices: torch.Tensor
    t: torch.Tensor
    deltas: torch.Tensor
    num_rays: int

    def select(self, keep: torch.Tensor) -> "PackedSamples":
        """The samples where ``keep (M,)`` is true (order kept)."""
        return PackedSamples(self.ray_indices[keep], self.t[keep], self.deltas[keep], self.num_rays)


def cell_indices(points: torch.Tensor, bounds: torch.Tensor, resolution: int) -> torch.Tensor:
    """Flat indices ``(N,)`` (x-major) of the cells of a ``resolution^3`` grid over ``bounds (2, 3)``
    that hold world ``points (N, 3)`` (clamped into the grid)."""
    unit = (points - bounds[0]) / (bounds[1] - bounds[0])
    ijk = (unit * resolution).long().clamp(0, resolution - 1)
    return (ijk[:, 0] * resolution + ijk[:, 1]) * resolution + ijk[:, 2]


def densities_in_cells(density_fn: Callable[[torch.Tensor], torch.Tensor], cells: torch.Tensor, bounds: torch.Tensor,
                       resolution: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Densities ``(C,)`` (float32) at one random point in each of the flat ``cells (C,)`` of a
    ``resolution^3`` grid over ``bounds (2, 3)``, evaluated in chunks."""
    r = resolution
    ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], dim=-1).float()
    jitter = torch.rand(ijk.shape, device=cells.device, generator=generator)
    points = bounds[0] + (ijk + jitter) / r * (bounds[1] - bounds[0])
    return torch.cat([density_fn(chunk).float() for chunk in points.split(65536)])


@torch.no_grad()
def density_snapshot(density_fn: Callable[[torch.Tensor], torch.Tensor], bounds: torch.Tensor, resolution: int,
                     threshold: float, points_per_cell: int = 4, seed: int = 0) -> torch.Tensor:
    """Which cells of a ``resolution^3`` grid over ``bounds`` may hold density above ``threshold``:
    ``(resolution^3,)`` bool, from the largest density of ``points_per_cell`` random points per cell,
    widened by one cell on every side (a surface between the points of a cell shows in its
    neighbours' points).  ``density_fn`` maps world points ``(N, 3)`` to densities ``(N,)``."""
    r = resolution
    cells = torch.arange(r**3, device=bounds.device)
    generator = torch.Generator(bounds.device).manual_seed(seed)
    largest = torch.stack([densities_in_cells(density_fn, cells, bounds, r, generator)
                           for _ in range(points_per_cell)]).amax(dim=0)
    occupied = (largest > threshold).float().view(1, 1, r, r, r)
    return torch.nn.functional.max_pool3d(occupied, 3, stride=1, padding=1).view(-1) > 0


class OccupancyGrid(nn.Module):
    """Which cells of a ``resolution^3`` grid over ``bounds`` may hold matter.

    Args:
        bounds: ``(2, 3)`` world min and max corners.
        resolution: cells along each axis.
        step_size: marching step in world units; a cell is occupied when its density's opacity over
            one step, ``1 - exp(-sigma * step_size)``, exceeds ``alpha_threshold`` (or when its density
            exceeds the grid's mean, whichever is lower, so that a still-faint field keeps its best cells).
        decay: EMA factor applied to the stored density at each update (``max(decay * old, new)``).
        update_every: update interval in optimisation steps.
        warmup_steps: before this many steps every cell is refreshed and all cells count as occupied.
    """

    def __init__(
        self,
        bounds: torch.Tensor,
        resolution: int = 64,
        step_size: float = 0.01,
        alpha_threshold: float = 0.01,
        decay: float = 0.95,
        update_every: int = 16,
        warmup_steps: int = 256,
    ) -> None:
        super().__init__()
        self.register_buffer("bounds", bounds.float().clone())
        self.register_buffer("density", torch.zeros(resolution, resolution, resolution))
        self.register_buffer("occupied", torch.ones(resolution, resolution, resolution, dtype=torch.bool))
        self.resolution = resolution
        self.step_size = step_size
        self.density_threshold = -torch.log1p(torch.tensor(-alpha_threshold)).item() / step_size
        self.decay = decay
        self.update_every = update_every
        self.warmup_steps = warmup_steps

    def _cells(self, points: torch.Tensor) -> torch.Tensor:
        """Flat cell indices ``(N,)`` of world ``points (N, 3)`` (clamped into the grid)."""
        return cell_indices(points, self.bounds, self.resolution)

    @torch.no_grad()
    def update(self, step: int, density_fn: Callable[[torch.Tensor], torch.Tensor], generator=None) -> bool:
        """Refresh the grid at ``step`` if the schedule says so; ``density_fn`` maps world points
        ``(N, 3)`` to densities ``(N,)``.  During warm-up every cell is refreshed, afterwards a random
        quarter of all cells plus a quarter of the occupied ones.  Returns whether it updated."""
        if step % self.update_every:
            return False
        n = self.resolution**3
        device = self.density.device
        if step < self.warmup_steps:
            cells = torch.arange(n, device=device)
        else:
            occupied = torch.nonzero(self.occupied.flatten())[:, 0]
            random = torch.randint(n, (n // 4,), device=device, generator=generator)
            pick = torch.randint(max(occupied.numel(), 1), (occupied.numel() // 4,), device=device, generator=generator)
            cells = torch.cat([random, occupied[pick]])
        new = densities_in_cells(density_fn, cells, self.bounds, self.resolution, generator)
        flat = self.density.view(-1)
        flat[cells] = torch.maximum(flat[cells] * self.decay, new)
        if step < self.warmup_steps:
            self.occupied.fill_(True)
        else:
            threshold = min(self.density.mean().item(), self.density_threshold)
            self.occupied.copy_(self.density > threshold)
        return True

    def ready(self, step: int) -> bool:
        """Whether the grid has left its warm-up at ``step`` (before, every cell counts as occupied and
        marching would sample all of space: callers sample stratified instead)."""
        return step >= self.warmup_steps

    @torch.no_grad()
    def march(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        near: torch.Tensor,
        far: torch.Tensor,
        max_samples: int,
        jitter: bool,
        generator: torch.Generator | None = None,
    ) -> PackedSamples:
        """Fixed-step samples along rays that fall in occupied cells.

        Coarse to fine: rays are first cut into segments about one cell long, a segment is kept when
        the cell at its start, middle or end is occupied, and only kept segments are filled with
        ``step_size`` steps, each of which must itself lie in an occupied cell.

        Args:
            origins, directions: ``(R, 3)``; ``step_size`` is in world units, so the step in ``t`` is
                ``step_size / |direction|``.
            near, far: ``(R,)`` the ray's extent inside the box.
            max_samples: most steps taken per ray (the march stops there even before ``far``).
            jitter: offset each ray's steps by a random fraction of a step (training).
        """
        num_rays = origins.shape[0]
        device, dtype = origins.device, origins.dtype
        cell = ((self.bounds[1] - self.bounds[0]) / self.resolution).min().item()
        per_segment = max(1, round(cell / self.step_size))
        step = self.step_size / directions.norm(dim=-1)
        segment = step * per_segment
        offset = torch.rand(num_rays, device=device, generator=generator, dtype=dtype) if jitter else torch.full_like(near, 0.5)
        starts = near[:, None] + torch.arange(-(-max_samples // per_segment), device=device, dtype=dtype) * segment[:, None]
        occupied = self.occupied.view(-1)

        def occupied_at(t: torch.Tensor) -> torch.Tensor:
            t = torch.minimum(t, far[:, None])
            points = origins[:, None, :] + t[..., None] * directions[:, None, :]
            return occupied[self._cells(points.reshape(-1, 3))].view(t.shape)

        keep = (starts < far[:, None]) & (
            occupied_at(starts) | occupied_at(starts + 0.5 * segment[:, None]) | occupied_at(starts + segment[:, None])
        )
        ray_idx, seg_idx = torch.nonzero(keep, as_tuple=True)
        fine = torch.arange(per_segment, device=device, dtype=dtype)
        t = starts[ray_idx, seg_idx][:, None] + (fine + offset[ray_idx][:, None]) * step[ray_idx][:, None]
        ray_idx = ray_idx[:, None].expand_as(t).reshape(-1)
        t = t.reshape(-1)
        points = origins[ray_idx] + t[:, None] * directions[ray_idx]
        inside = (t < far[ray_idx]) & occupied[self._cells(points)]
        return PackedSamples(ray_idx[inside], t[inside], step[ray_idx[inside]], num_rays)


@torch.no_grad()
def terminate_early(
    samples: PackedSamples, sigma_fn: Callable[[PackedSamples], torch.Tensor], min_transmittance: float
) -> PackedSamples:
    """Drop the samples behind which a ray's transmittance has fallen below ``min_transmittance``:
    ``sigma_fn`` gives the densities ``(M,)`` of the packed samples (evaluated without gradients)."""
    if samples.t.numel() == 0:
        return samples
    sigmas = sigma_fn(samples).float()
    transmittance = transmittance_packed(sigmas, samples.deltas, samples.ray_indices, samples.num_rays)
    return samples.select(transmittance >= min_transmittance)
