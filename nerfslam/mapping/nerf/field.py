"""The radiance field: a multiresolution hash grid over the scene box feeding a small density MLP
(density by truncated exponential, plus geometric features) and a colour MLP that also reads the view
direction through spherical harmonics, as in Instant-NGP (64-wide MLPs).

The MLPs compute in bfloat16 where the hardware has native bf16 units (the mapper's
``mlp_precision: auto``, :mod:`nerfslam.hardware`; :class:`~nerfslam.mapping.nerf.mlp.ReluMLP`): on the
2-core AVX-512/AMX development CPU that halved their time against float32; elsewhere float32.  torch.compile saved a further ~15 % of a
mapper step's CPU time there, but a cold compile took 20-100 s, more than a 120 s mapping budget can
repay, so the MLPs run eagerly.
"""

from __future__ import annotations

import torch
from torch import nn

from nerfslam.mapping.nerf.encoding import SH_COEFFICIENTS, spherical_harmonics
from nerfslam.mapping.nerf.hashgrid import HashGrid
from nerfslam.mapping.nerf.mlp import ReluMLP

MLP_PRECISIONS = {"float32": torch.float32, "bfloat16": torch.bfloat16}
"""Values of ``mapper.mlp_precision``: the dtype the MLPs compute in."""


class _TruncatedExp(torch.autograd.Function):
    """``exp(x)`` whose gradient is that of ``exp(min(x, 15))`` (Instant-NGP's density activation:
    the exponential's range with a bounded gradient)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(max=15))


def truncated_exp(x: torch.Tensor) -> torch.Tensor:
    """Density activation, elementwise on ``x (...)``: see :class:`_TruncatedExp`."""
    return _TruncatedExp.apply(x)


class RadianceField(nn.Module):
    """Density and colour at world points.

    The colour MLP reads ``[SH(direction), geometric features]``.  The view direction's encoding is
    computed once per ray and copied to its samples without a gradient: a pose correction learns from
    where its samples lie, not from view-dependent colour, and the copy then needs no backward pass
    (a gathered term that does, e.g. the first layer's per-ray share ``W_sh @ SH``, costs an
    accumulating scatter of every sample's gradient: ~10 % of a mapper step on the 2-core CPU).
    Density and colour are separate calls so that a renderer can skip the colour of samples that
    carry no weight.

    Args:
        bounds: ``(2, 3)`` world min and max corners; mapped onto the hash grid's unit cube.
        num_levels, features_per_level, log2_table_size, base_resolution, max_resolution,
            hashgrid_implementation: of the :class:`~nerfslam.mapping.nerf.hashgrid.HashGrid`.
        hidden_dim: width of both MLPs.
        density_layers, color_layers: hidden layers of the density and colour MLPs.
        geo_feature_dim: geometric features passed from the density to the colour MLP.
        sh_degree: spherical-harmonics degree of the view-direction encoding.
        mlp_precision: a key of :data:`MLP_PRECISIONS`.
    """

    def __init__(
        self,
        bounds: torch.Tensor,
        num_levels: int = 16,
        features_per_level: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        max_resolution: int = 2048,
        hashgrid_implementation: str = "auto",
        hidden_dim: int = 64,
        density_layers: int = 1,
        color_layers: int = 2,
        geo_feature_dim: int = 15,
        sh_degree: int = 4,
        mlp_precision: str = "float32",
    ) -> None:
        super().__init__()
        if mlp_precision not in MLP_PRECISIONS:
            raise ValueError(f"mapper.mlp_precision: expected one of {', '.join(MLP_PRECISIONS)}, got {mlp_precision!r}")
        if color_layers < 1:
            raise ValueError(f"mapper.color_layers must be at least 1, got {color_layers}")
        bounds = torch.as_tensor(bounds, dtype=torch.float32)
        if bounds.shape != (2, 3) or not bool((bounds[1] > bounds[0]).all()):
            raise ValueError(f"RadianceField: bounds must be (2, 3) with max > min, got {bounds.tolist()}")
        self.register_buffer("bounds", bounds.clone())
        self.grid = HashGrid(
            num_levels, features_per_level, log2_table_size, base_resolution, max_resolution,
            implementation=hashgrid_implementation,
        )
        self.sh_degree = sh_degree
        dtype = MLP_PRECISIONS[mlp_precision]
        self.density_mlp = ReluMLP(num_levels * features_per_level, hidden_dim, density_layers, 1 + geo_feature_dim, dtype)
        self.color_mlp = ReluMLP(SH_COEFFICIENTS[sh_degree] + geo_feature_dim, hidden_dim, color_layers, 3, dtype)

    def mlp_parameters(self) -> list[nn.Parameter]:
        """Parameters of the MLPs (the rest are the hash table's)."""
        return [*self.density_mlp.parameters(), *self.color_mlp.parameters()]

    def to_unit_cube(self, points: torch.Tensor) -> torch.Tensor:
        """World ``points (N, 3)`` mapped to the grid's [0, 1]^3 (clamped at the faces)."""
        return ((points - self.bounds[0]) / (self.bounds[1] - self.bounds[0])).clamp(0.0, 1.0)

    def density_and_features(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density ``(N,)`` (float32) and geometric features ``(N, geo_feature_dim)`` (the MLP dtype)
        at world ``points (N, 3)``."""
        out = self.density_mlp(self.grid(self.to_unit_cube(points), dtype=self.density_mlp.dtype))
        return truncated_exp(out[:, 0].float()), out[:, 1:]

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """Density ``(N,)`` at world ``points (N, 3)``."""
        return self.density_and_features(points)[0]

    def colour(self, geo: torch.Tensor, directions: torch.Tensor, ray_indices: torch.Tensor | None = None) -> torch.Tensor:
        """Colour ``(N, 3)`` in [0, 1] of samples with geometric features ``geo (N, G)`` on rays with
        unit ``directions (R, 3)``: sample ``n`` lies on ray ``ray_indices[n]`` (``(N,)``) or, when
        None, samples are ray-major with ``N / R`` per ray.  No gradient flows to ``directions``
        (see the class docstring)."""
        if ray_indices is None:
            rays = directions.shape[0]
            if geo.shape[0] % max(rays, 1):
                raise ValueError(f"RadianceField: {geo.shape[0]} samples do not split evenly over {rays} rays")
            ray_indices = torch.arange(rays, device=geo.device).repeat_interleave(geo.shape[0] // max(rays, 1))
        with torch.no_grad():
            sh = spherical_harmonics(directions, self.sh_degree).index_select(0, ray_indices)
        return torch.sigmoid(self.color_mlp(torch.cat([sh.to(geo.dtype), geo], dim=-1)).float())

    def forward(
        self, points: torch.Tensor, directions: torch.Tensor, ray_indices: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Density ``(N,)`` and colour ``(N, 3)`` at world ``points (N, 3)`` on rays with unit
        ``directions (R, 3)`` (``ray_indices`` as in :meth:`colour`)."""
        sigma, geo = self.density_and_features(points)
        return sigma, self.colour(geo, directions, ray_indices)
