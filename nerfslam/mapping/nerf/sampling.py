"""Where to evaluate the field along rays: the rays' intersection with the scene box, stratified
samples, depth-guided samples and, in :mod:`nerfslam.mapping.nerf.occupancy`, an occupancy grid.

Samples are intervals along a ray: ``t`` the distance of the evaluated point, ``deltas`` the length of
the interval it stands for (what Eq. 6 multiplies the density by).  Padded samples are ``(R, S)``.
"""

from __future__ import annotations

import torch


def ray_box_intersection(
    origins: torch.Tensor, directions: torch.Tensor, bounds: torch.Tensor, near_min: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through the axis-aligned box ``bounds (2, 3)`` (min, max).

    Args:
        origins, directions: ``(R, 3)``; directions need not be unit.
        near_min: entry distances are at least this (cameras inside the box start here).

    Returns:
        ``near, far (R,)``; a ray that misses the box gets ``far == near`` (no extent to sample).
    """
    # Division by +-0 gives +-inf, which the min/max below handle like the slab method expects.
    inv = 1.0 / directions
    t0 = (bounds[0] - origins) * inv
    t1 = (bounds[1] - origins) * inv
    near = torch.minimum(t0, t1).nan_to_num(nan=-torch.inf).amax(-1).clamp_min(near_min)
    far = torch.maximum(t0, t1).nan_to_num(nan=torch.inf).amin(-1)
    return near, torch.maximum(far, near)


def stratified_samples(
    near: torch.Tensor, far: torch.Tensor, num_samples: int, jitter: bool, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``num_samples`` equal bins between ``near`` and ``far (R,)``, one sample in each: uniformly at
    random inside it when ``jitter`` (training), at its centre otherwise.

    Returns:
        ``t, deltas (R, S)``: sample distances and bin lengths.
    """
    fractions = torch.arange(num_samples, device=near.device, dtype=near.dtype)
    if jitter:
        fractions = fractions + torch.rand(
            near.shape[0], num_samples, device=near.device, dtype=near.dtype, generator=generator
        )
    else:
        fractions = (fractions + 0.5).expand(near.shape[0], num_samples)
    width = (far - near)[:, None] / num_samples
    return near[:, None] + fractions * width, width.expand(-1, num_samples)


def depth_guided_samples(
    near: torch.Tensor,
    far: torch.Tensor,
    depth: torch.Tensor,
    depth_std: torch.Tensor,
    num_samples: int,
    guided_fraction: float,
    std_range: float,
    jitter: bool,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stratified samples over ``[near, far]`` plus a ``guided_fraction`` of them stratified over
    ``depth +- std_range * depth_std``, merged in order along the ray.  Rays whose ``depth`` is invalid
    (0 or not finite) sample only ``[near, far]``.

    Args:
        near, far, depth, depth_std: ``(R,)``.

    Returns:
        ``t, deltas (R, S)``: each sample's interval runs between the midpoints to its neighbours (and
        to ``near``/``far`` at the ends), so the intervals tile ``[near, far]``.
    """
    num_guided = int(round(guided_fraction * num_samples))
    if not 0 <= num_guided <= num_samples:
        raise ValueError(f"mapper.guided_fraction must be in [0, 1], got {guided_fraction}")
    t_uniform, _ = stratified_samples(near, far, num_samples - num_guided, jitter, generator)
    valid = torch.isfinite(depth) & (depth > 0)
    half = std_range * torch.nan_to_num(depth_std, nan=0.0)
    lo = torch.where(valid, torch.clamp(depth - half, near, far), near)
    hi = torch.where(valid, torch.clamp(depth + half, near, far), far)
    t_guided, _ = stratified_samples(lo, hi, num_guided, jitter, generator)
    t = torch.sort(torch.cat([t_uniform, t_guided], dim=-1), dim=-1).values
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    edges = torch.cat([near[:, None], mid, far[:, None]], dim=-1)
    return t, edges[:, 1:] - edges[:, :-1]
