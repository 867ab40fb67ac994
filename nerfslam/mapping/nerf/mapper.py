"""The NeRF mapper (paper Sec. 3.2): a hash-grid radiance field trained on every keyframe received,
with the depth loss of Eq. 4 and optional joint refinement of the keyframe poses.

Re-sent keyframes overwrite their images, depths, variances and prior pose.  A learned pose
correction is kept while the prior it corrects stays the same (the oracle tracker re-sends identical
poses with every packet) and reset to zero when the tracker moves the prior: the tracker's newer
estimate then supersedes a correction that was learned relative to a pose that no longer exists.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import trimesh

from nerfslam import hardware
from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import ComponentConfig, register
from nerfslam.geometry.bounds import bounds_from_views, pad_bounds
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import KeyframePacket, Render
from nerfslam.mapping.nerf.encoding import SH_COEFFICIENTS
from nerfslam.mapping.nerf.field import RadianceField
from nerfslam.mapping.nerf.keyframes import KeyframeStore
from nerfslam.mapping.nerf.losses import DEPTH_LOSSES, depth_loss, rgb_loss
from nerfslam.mapping.nerf.meshing import fused_renders_mesh, mesh_views
from nerfslam.mapping.nerf.mlp import row_bucket
from nerfslam.mapping.nerf.occupancy import OccupancyGrid, PackedSamples, cell_indices, density_snapshot, terminate_early
from nerfslam.mapping.nerf.pose_refinement import PoseCorrections
from nerfslam.mapping.nerf.rendering import (
    RayRender,
    composite,
    composite_packed,
    render_weights,
    render_weights_packed,
)
from nerfslam.mapping.nerf.sampling import depth_guided_samples, ray_box_intersection, stratified_samples
from nerfslam.memory import keep_freed_memory

SAMPLERS = ("stratified", "occupancy")
"""Values of ``mapper.sampler``."""


log = logging.getLogger(__name__)

@dataclasses.dataclass
class NeRFMapperConfig(ComponentConfig):
    """The NeRF mapper: field, sampling, losses and optimisation."""

    name: str = "nerf"
    """Registered name."""
    rays_per_batch: int = 4096
    """Rays per optimisation step, drawn uniformly over all keyframe pixels."""
    samples_per_ray: int = 48
    """Stratified samples per ray (``sampler: stratified``)."""
    sampler: Literal["stratified", "occupancy"] = "stratified"
    """``stratified`` (``samples_per_ray`` per ray within the scene box) or ``occupancy`` (fixed-step
    ray marching through an Instant-NGP occupancy grid, packed samples, early termination; stratified
    during the grid's warm-up, while it still counts every cell occupied)."""
    depth_guided: bool = False
    """Training rays with a tracker depth put ``guided_fraction`` of their stratified samples around it."""
    guided_fraction: float = 0.5
    """Share of the samples placed around the tracker depth when ``depth_guided``."""
    guided_std_range: float = 3.0
    """Guided samples span the tracker depth +- this many standard deviations."""
    guided_min_std: float = 0.02
    """Lower bound (map units) on the standard deviation that sets the guided span."""
    depth_loss: Literal["none", "raw", "weighted"] = "weighted"
    """``none``, ``raw`` (unit variance) or ``weighted`` (Mahalanobis with the tracker's variance)."""
    depth_weight: float = 1.0
    """lambda_D of Eq. 3."""
    depth_variance_floor: float = 1e-4
    """Smallest depth variance (map units squared) the ``weighted`` loss divides by."""
    depth_weights_normalized: bool = True
    """``weighted``: rescale the weights ``1 / var`` to mean 1 over the batch, so that the term has the
    scale of ``raw`` under ``depth_weight`` (see :mod:`nerfslam.mapping.nerf.losses`); false is the
    literal mean Mahalanobis distance, which outweighs the colour term ~1e3-fold."""
    refine_poses: bool = False
    """Optimise a per-keyframe SE(3) correction jointly with the field."""
    lr_pose: float = 1e-3
    """Adam learning rate of the pose corrections (radians / map units per step)."""
    lr_grid: float = 1e-2
    """Adam learning rate of the hash table."""
    lr_mlp: float = 1e-2
    """Adam learning rate of the MLPs."""
    mlp_weight_decay: float = 1e-6
    """L2 weight decay of the MLPs (Instant-NGP's)."""
    num_levels: int = 16
    """Hash-grid levels."""
    features_per_level: int = 2
    """Features per hash-grid level."""
    log2_table_size: int = 19
    """log2 of the hash table size per level."""
    base_resolution: int = 16
    """Coarsest grid resolution over the scene box."""
    max_resolution: int = 2048
    """Finest grid resolution over the scene box."""
    hashgrid_implementation: str = "auto"
    """Hash-grid kernel (see :class:`nerfslam.mapping.nerf.hashgrid.HashGrid`)."""
    hidden_dim: int = 64
    """Width of the density and colour MLPs."""
    density_layers: int = 1
    """Hidden layers of the density MLP."""
    color_layers: int = 2
    """Hidden layers of the colour MLP."""
    geo_feature_dim: int = 15
    """Geometric features passed from the density to the colour MLP."""
    sh_degree: int = 4
    """Spherical-harmonics degree of the view-direction encoding (degree**2 coefficients)."""
    mlp_precision: Literal["auto", "bfloat16", "float32"] = "auto"
    """The dtype the MLPs compute in: ``bfloat16`` (parameters stay float32), ``float32``, or ``auto``:
    bfloat16 only where the device has native bf16 units, float32 elsewhere (see
    :mod:`nerfslam.hardware`; emulated bf16 is ~12x slower)."""
    min_sample_weight: float = 1e-4
    """Samples whose rendering weight is below this skip the colour MLP (their colour counts as 0,
    changing a pixel by at most samples x this); 0 evaluates every sample's colour."""
    near: float = 0.05
    """Samples start at least this far (z, map units) in front of the camera."""
    bounds_padding: float = 0.05
    """The scene box (given, or derived from the keyframes at the first step) is padded by this
    fraction of its extent on each side, so that surfaces on its faces lie inside the field.  When
    mapping starts after the first keyframes only (``trainer.mode`` interleaved or concurrent), a larger value
    leaves room for what later keyframes see."""
    occupancy_resolution: int = 64
    """Occupancy-grid cells along each axis."""
    occupancy_step: float = 0.01
    """Ray-marching step (map units) of the occupancy sampler."""
    occupancy_max_samples: int = 1024
    """Most marching steps per ray."""
    occupancy_update_every: int = 16
    """Occupancy-grid update interval (steps)."""
    occupancy_warmup: int = 256
    """Steps during which every cell is refreshed and counted occupied."""
    occupancy_alpha_threshold: float = 0.01
    """A cell is occupied when its opacity over one marching step exceeds this."""
    min_transmittance: float = 1e-4
    """Early termination: marching samples behind a transmittance below this are dropped."""
    render_chunk: int = 4096
    """Rays per chunk when rendering whole images."""
    render_skip_alpha: float = 1e-3
    """Whole-image renders (evaluation, not training) skip the samples in cells of a
    ``render_grid_resolution^3`` snapshot of the field whose density gives less than this opacity over
    one stratified sample interval (box diagonal / ``samples_per_ray``, so the same in any map units);
    0 evaluates every sample.  The snapshot is taken once per mapper iteration."""
    render_grid_resolution: int = 64
    """Cells per axis of that snapshot."""
    min_opacity: float = 0.05
    """Rendered depth is NaN where the accumulated opacity is below this."""
    mesh_view_stride: int = 3
    """:meth:`NeRFMapper.mesh` fuses the renders of every this-many-th keyframe (and the last): the
    keyframes are spaced by image motion, so a stride keeps the views' overlap whatever the scene's
    size, and the renders are copies of one field, so a surface needs one view, not its every
    keyframe (see :func:`~nerfslam.mapping.nerf.meshing.mesh_views`)."""

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"mapper.sampler: expected one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.depth_loss not in DEPTH_LOSSES:
            raise ConfigError(f"mapper.depth_loss: expected one of {', '.join(DEPTH_LOSSES)}, got {self.depth_loss!r}")
        # The field's sizes too, so that a bad one fails as the config loads, not at the first step after tracking.
        for key in ("rays_per_batch", "samples_per_ray", "render_chunk", "occupancy_resolution", "occupancy_max_samples",
                    "mesh_view_stride", "num_levels", "features_per_level", "hidden_dim", "base_resolution"):
            if getattr(self, key) <= 0:
                raise ConfigError(f"mapper.{key} must be positive, got {getattr(self, key)}")
        for key in ("density_layers", "color_layers", "geo_feature_dim"):
            if getattr(self, key) < 0:
                raise ConfigError(f"mapper.{key} must be >= 0, got {getattr(self, key)}")
        if self.base_resolution > self.max_resolution:
            raise ConfigError(f"mapper.base_resolution ({self.base_resolution}) must not exceed mapper.max_resolution "
                              f"({self.max_resolution})")
        if not 1 <= self.log2_table_size <= 32:
            raise ConfigError(f"mapper.log2_table_size must lie in [1, 32], got {self.log2_table_size}")
        if self.sh_degree not in SH_COEFFICIENTS:
            raise ConfigError(f"mapper.sh_degree: expected one of {', '.join(map(str, SH_COEFFICIENTS))}, got {self.sh_degree}")
        if not 0.0 <= self.guided_fraction <= 1.0:
            raise ConfigError(f"mapper.guided_fraction must be in [0, 1], got {self.guided_fraction}")


@register("mapper", "nerf", NeRFMapperConfig)
class NeRFMapper:
    """Hash-grid NeRF trained on all keyframes received (see the module docstring).

    Args:
        config: the mapper's settings.
        seed: seeds the field's initialisation and the ray sampling.
        device: where the field and keyframes live.
        bounds: ``(2, 3)`` world min and max corners of the scene, or None to derive them from all
            keyframes received before the first step (:func:`nerfslam.geometry.bounds.bounds_from_views`; a monocular
            tracker's map frame is its own, so ground-truth bounds do not apply); padded by
            ``bounds_padding`` either way.
    """

    def __init__(self, config: NeRFMapperConfig, seed: int = 0, device: torch.device | str | None = None, bounds=None, **_):
        self.config = config
        self.device = torch.device(device or "cpu")
        self.mlp_precision = hardware.mlp_precision(config.mlp_precision, self.device)
        """The precision the MLPs compute in: ``config.mlp_precision`` with ``auto`` resolved."""
        if self.device.type == "cpu":
            keep_freed_memory()  # each step would otherwise fault its ~100 MB of activations in anew
        self.seed = int(seed)
        self.generator = torch.Generator(self.device).manual_seed(self.seed)
        self.keyframes = KeyframeStore(self.device)
        self.poses = PoseCorrections(self.device)
        self.pose_optimizer = torch.optim.Adam([self.poses.twists], lr=config.lr_pose)
        self.field: RadianceField | None = None
        self.occupancy: OccupancyGrid | None = None
        self.iteration = 0
        self.skipped_steps = 0
        self._render_grid: tuple[int, torch.Tensor | None] | None = None  # (iteration, occupied cells or None: all)
        self._bounds = None if bounds is None else pad_bounds(bounds, config.bounds_padding)
        if self._bounds is not None:
            self._build_field(self._bounds)

    # -- construction -------------------------------------------------------------------------------
    def _build_field(self, bounds: np.ndarray) -> None:
        c = self.config
        bounds_t = torch.as_tensor(bounds, dtype=torch.float32, device=self.device)
        with torch.random.fork_rng(devices=[] if self.device.type == "cpu" else [self.device]):
            torch.manual_seed(self.seed)
            self.field = RadianceField(
                bounds_t, c.num_levels, c.features_per_level, c.log2_table_size, c.base_resolution,
                c.max_resolution, c.hashgrid_implementation, c.hidden_dim, c.density_layers, c.color_layers,
                c.geo_feature_dim, c.sh_degree, self.mlp_precision,
            ).to(self.device)
        mlp = self.field.mlp_parameters()
        mlp_ids = {id(p) for p in mlp}
        grid = [p for p in self.field.parameters() if id(p) not in mlp_ids]
        groups = [
            {"params": grid, "lr": c.lr_grid, "weight_decay": 0.0},
            {"params": mlp, "lr": c.lr_mlp, "weight_decay": c.mlp_weight_decay},
        ]
        self.optimizer = _adam(groups)
        if c.sampler == "occupancy":
            self.occupancy = OccupancyGrid(
                bounds_t, c.occupancy_resolution, c.occupancy_step, c.occupancy_alpha_threshold,
                update_every=c.occupancy_update_every, warmup_steps=c.occupancy_warmup,
            ).to(self.device)

    def build_field(self) -> None:
        """Create the field over the box the keyframes received so far span, unless it exists.

        Called by the first :meth:`step` (or render): the box then covers every keyframe tracked
        before mapping began, not only the first packet's view of the scene, which for a camera
        that turns can miss half the room."""
        if self.field is not None:
            return
        if len(self.keyframes) == 0:
            raise RuntimeError("NeRFMapper: no keyframes yet; add a packet first")
        box = bounds_from_views(self.keyframes.poses, self.keyframes.depths, self.keyframes.intrinsics)
        self._bounds = pad_bounds(box, self.config.bounds_padding)
        log.info("NeRF mapper: scene box %s from %d keyframes", np.round(self._bounds, 3).tolist(), len(self.keyframes))
        self._build_field(self._bounds)

    @property
    def bounds(self) -> np.ndarray | None:
        """The (padded) scene box ``(2, 3)`` the field covers (None until known)."""
        return self._bounds

    # -- Mapper protocol ----------------------------------------------------------------------------
    def add_packet(self, packet: KeyframePacket) -> None:
        """Take the packet's keyframes (re-sent ones overwrite; see the module docstring)."""
        if packet.depths is None and self.config.depth_loss != "none":
            raise ValueError(
                f"mapper.depth_loss is {self.config.depth_loss!r} but the packet of frames {packet.frame_ids.tolist()} "
                "carries no depths; use depth_loss: none or a tracker that gives depth"
            )
        new, moved = self.keyframes.add(packet)
        if len(new):
            self.poses.grow(len(new), self.pose_optimizer)
        if len(moved):
            self.poses.reset(moved, self.pose_optimizer)

    def step(self) -> dict[str, float]:
        """One Adam iteration on ``rays_per_batch`` random keyframe pixels; the losses and sample count."""
        if len(self.keyframes) == 0:
            raise RuntimeError("NeRFMapper.step: no keyframes yet; add a packet first")
        self.build_field()
        c = self.config
        batch = self.keyframes.sample(c.rays_per_batch, self.generator)
        poses = self._refined_poses(grad=c.refine_poses)[batch.keyframe]
        origins = poses[:, :3, 3]
        directions = (poses[:, :3, :3] @ batch.directions[:, :, None])[..., 0]
        depth_std = batch.variance.clamp_min(0).sqrt().nan_to_num(nan=0.0).clamp_min(c.guided_min_std)
        guide = (batch.depth, depth_std) if c.depth_guided else None
        out, samples_per_ray = self._render_rays(origins, directions, train=True, guide=guide)
        loss_rgb = rgb_loss(out.rgb, batch.rgb)
        # A tracker depth beyond where its ray leaves the scene box is one the field cannot render
        # (an outlier of a monocular tracker can be metres off); it is treated as invalid.
        _, far = ray_box_intersection(origins.detach(), directions.detach(), self.field.bounds, c.near)
        target_depth = torch.where(batch.depth <= far, batch.depth, torch.zeros_like(batch.depth))
        loss_depth = depth_loss(
            out.depth, target_depth, batch.variance, c.depth_loss, c.depth_variance_floor, c.depth_weights_normalized
        )
        loss = loss_rgb + c.depth_weight * loss_depth
        self.optimizer.zero_grad(set_to_none=True)
        self.pose_optimizer.zero_grad(set_to_none=True)
        if not math.isfinite(loss.item()):
            # One bad batch (e.g. an overflow under bfloat16 with a huge raw depth error) must not
            # write NaN into every parameter: skip the update, as AMP's gradient scaler does, and say so.
            self.skipped_steps += 1
            log.warning("NeRF mapper: non-finite loss at iteration %d; update skipped (%d so far)",
                        self.iteration, self.skipped_steps)
            return {"loss": float("nan"), "skipped_steps": float(self.skipped_steps)}
        loss.backward()
        self.optimizer.step()
        if c.refine_poses:
            self.pose_optimizer.step()
        self.iteration += 1
        if self.occupancy is not None:
            self.occupancy.update(self.iteration, self.field.density, self.generator)
        return {
            "loss": loss.item(),
            "loss_rgb": loss_rgb.item(),
            "loss_depth": loss_depth.item(),
            "psnr_batch": -10.0 * math.log10(max(loss_rgb.item(), 1e-10)),
            "samples_per_ray": samples_per_ray,
        }

    @torch.no_grad()
    def render(self, c2w: torch.Tensor, intrinsics: Intrinsics) -> Render:
        """Colour and z-depth of the whole image of ``intrinsics`` from ``c2w (4, 4)``, in chunks of
        ``render_chunk`` rays; depth is the expected termination depth given that the ray terminates
        (``sum w t / opacity``), NaN where the opacity is below ``min_opacity``.  CPU tensors."""
        self.build_field()
        c2w = torch.as_tensor(c2w, dtype=torch.float32, device=self.device)
        dirs_cam = intrinsics.rays(self.device).reshape(-1, 3)
        directions = dirs_cam @ c2w[:3, :3].T
        rgb, depth = [], []
        for dirs in directions.split(self.config.render_chunk):
            out, _ = self._render_rays(c2w[:3, 3].expand_as(dirs), dirs, train=False)
            rgb.append(out.rgb.clamp(0, 1))
            z = out.depth / out.opacity.clamp_min(1e-10)
            depth.append(torch.where(out.opacity >= self.config.min_opacity, z, torch.nan))
        h, w = intrinsics.height, intrinsics.width
        return Render(rgb=torch.cat(rgb).reshape(h, w, 3).cpu(), depth=torch.cat(depth).reshape(h, w).cpu())

    def keyframe_poses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(frame_ids (K,), poses (K, 4, 4))``: the keyframes' priors with their learned corrections."""
        with torch.no_grad():
            return self.keyframes.frame_ids.clone(), self._refined_poses(grad=False).cpu()

    def mesh(self, resolution: int = 256) -> trimesh.Trimesh:
        """The field's surface in the map frame, vertex-coloured: the renders of every
        ``mesh_view_stride``-th keyframe from its refined pose fused into a TSDF of ``resolution``
        voxels along the box's longest side (see :mod:`nerfslam.mapping.nerf.meshing`)."""
        self.build_field()
        if self.keyframes.intrinsics is None:
            raise ValueError("NeRFMapper.mesh: the keyframes' intrinsics are unknown (a checkpoint written "
                             "before they were saved); rerun to get a map that can be meshed")
        _, poses = self.keyframe_poses()
        views = mesh_views(len(poses), self.config.mesh_view_stride)
        return fused_renders_mesh(self.render, poses[views], self.keyframes.intrinsics, self._bounds, resolution)

    def save(self, run_dir: Path) -> None:
        """Write ``nerf_mapper.ckpt`` into ``run_dir``: config, bounds, field state (hash table and MLP
        weights in float16, which halves the ~60 MB table of the default grid), occupancy grid, frame
        ids, prior poses, their intrinsics and pose corrections."""
        self.build_field()
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        field = {k: (v.half() if k != "bounds" else v).cpu() for k, v in self.field.state_dict().items()}
        checkpoint = {
            "config": dataclasses.asdict(self.config),
            "bounds": self._bounds,
            "iteration": self.iteration,
            "field": field,
            "occupancy": None if self.occupancy is None else {k: v.cpu() for k, v in self.occupancy.state_dict().items()},
            "frame_ids": self.keyframes.frame_ids.clone(),
            "prior_poses": self.keyframes.poses.cpu(),
            "intrinsics": None if self.keyframes.intrinsics is None else dataclasses.asdict(self.keyframes.intrinsics),
            "pose_twists": self.poses.twists.detach().cpu(),
        }
        tmp = run_dir / "nerf_mapper.ckpt.tmp"
        torch.save(checkpoint, tmp)
        tmp.replace(run_dir / "nerf_mapper.ckpt")

    @classmethod
    def load(cls, path: Path, device: torch.device | str | None = None) -> "NeRFMapper":
        """The map a :meth:`save` wrote (``nerf_mapper.ckpt``, or the run folder holding it), ready to
        render and to report its keyframe poses; it holds no keyframe images, so it does not train."""
        path = Path(path)
        path = path / "nerf_mapper.ckpt" if path.is_dir() else path
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
        mapper = cls(NeRFMapperConfig(**checkpoint["config"]), device=device)
        mapper._bounds = np.asarray(checkpoint["bounds"])
        mapper._build_field(mapper._bounds)
        mapper.field.load_state_dict({k: v.float() for k, v in checkpoint["field"].items()})
        if mapper.occupancy is not None and checkpoint["occupancy"] is not None:
            mapper.occupancy.load_state_dict(checkpoint["occupancy"])
        mapper.iteration = checkpoint["iteration"]
        mapper.keyframes.restore_poses(checkpoint["frame_ids"], checkpoint["prior_poses"],
                                       None if checkpoint.get("intrinsics") is None else Intrinsics(**checkpoint["intrinsics"]))
        mapper.poses.grow(len(checkpoint["frame_ids"]))
        with torch.no_grad():
            mapper.poses.twists.copy_(checkpoint["pose_twists"].to(mapper.device))
        return mapper

    # -- internals ----------------------------------------------------------------------------------
    def _refined_poses(self, grad: bool) -> torch.Tensor:
        """Keyframe poses ``(K, 4, 4)`` with their corrections (differentiable when ``grad``)."""
        priors = self.keyframes.poses
        if not grad:
            with torch.no_grad():
                return self.poses(priors)
        return self.poses(priors)

    def _render_rays(
        self, origins: torch.Tensor, directions: torch.Tensor, train: bool, guide=None
    ) -> tuple[RayRender, float]:
        """Render rays ``origins, directions (R, 3)`` (directions with unit camera z, so distances are
        z-depths); ``guide = (depth, std) (R,)`` places samples around the tracker depth.  Also returns
        the mean number of samples per ray."""
        c = self.config
        with torch.no_grad():
            near, far = ray_box_intersection(origins.detach(), directions.detach(), self.field.bounds, c.near)
        jitter = train
        if self.occupancy is not None and self.occupancy.ready(self.iteration):
            samples = self.occupancy.march(
                origins.detach(), directions.detach(), near, far, c.occupancy_max_samples, jitter, self.generator
            )
            samples = terminate_early(samples, lambda s: self._sample_density(s, origins, directions), c.min_transmittance)
            rays = samples.ray_indices
            points = origins[rays] + samples.t[:, None] * directions[rays]
            sigmas, geo = self.field.density_and_features(points)
            weights = render_weights_packed(sigmas, samples.deltas, rays, samples.num_rays)
            rgbs = self._colours(geo, directions, weights, rays)
            out = composite_packed(weights, rgbs, samples.t, rays, samples.num_rays)
            return out, samples.t.numel() / max(samples.num_rays, 1)
        with torch.no_grad():
            if guide is not None:
                t, deltas = depth_guided_samples(
                    near, far, guide[0], guide[1], c.samples_per_ray, c.guided_fraction, c.guided_std_range,
                    jitter, self.generator,
                )
            else:
                t, deltas = stratified_samples(near, far, c.samples_per_ray, jitter, self.generator)
        num_rays, num_samples = t.shape
        points = origins[:, None, :] + t[..., None] * directions[:, None, :]
        sigmas, geo = self._density_and_features(points.reshape(-1, 3), skip_empty=not train)
        weights = render_weights(sigmas.view(num_rays, num_samples), deltas)
        rays = torch.arange(num_rays, device=self.device).repeat_interleave(num_samples)
        rgbs = self._colours(geo, directions, weights.reshape(-1), rays)
        return composite(weights, rgbs.view(num_rays, num_samples, 3), t), float(num_samples)

    def _density_and_features(self, points: torch.Tensor, skip_empty: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """The field's density ``(N,)`` and features ``(N, G)`` at ``points (N, 3)``; with
        ``skip_empty`` and ``render_skip_alpha`` set, density 0 and features 0 in the cells the render
        snapshot finds empty, without evaluating the field there, when that leaves fewer rows for the
        MLPs (:func:`bucketed_rows`) than all of them: a foggy map's chunk, with a few empty samples
        at most, is evaluated whole (compacting it made renders 8-17 % slower)."""
        c = self.config
        if not skip_empty or c.render_skip_alpha <= 0:
            return self.field.density_and_features(points)
        if self._render_grid is None or self._render_grid[0] != self.iteration:
            interval = float((self.field.bounds[1] - self.field.bounds[0]).norm()) / c.samples_per_ray
            threshold = -math.log1p(-c.render_skip_alpha) / interval  # 1 - exp(-sigma * interval) = alpha
            occupied = density_snapshot(self.field.density, self.field.bounds, c.render_grid_resolution, threshold,
                                        seed=self.seed)
            # A map dense everywhere (no depth supervision, or a box the keyframes fill) has nothing to
            # skip: the lookups would only cost (+19 % on a dense BA map's final evaluation).
            self._render_grid = (self.iteration, None if bool(occupied.all()) else occupied)
        if self._render_grid[1] is None:
            return self.field.density_and_features(points)
        occupied = self._render_grid[1][cell_indices(points, self.field.bounds, c.render_grid_resolution)]
        if row_bucket(int(occupied.sum())) >= points.shape[0]:  # the MLPs would get every row: compacting only costs
            return self.field.density_and_features(points)
        keep, rows = bucketed_rows(occupied)
        sigma, geo = self.field.density_and_features(points[rows])
        sigmas = sigma.new_zeros(points.shape[0]).index_copy_(0, keep, sigma[: keep.numel()])
        return sigmas, geo.new_zeros(points.shape[0], geo.shape[1]).index_copy_(0, keep, geo[: keep.numel()])

    def _colours(self, geo: torch.Tensor, directions: torch.Tensor, weights: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """Colour ``(N, 3)`` of the samples with geometric features ``geo (N, G)``, rendering
        ``weights (N,)``, on ``rays (N,)`` with ``directions (R, 3)``; those weighing less than
        ``min_sample_weight`` get 0 without running the colour MLP."""
        view = torch.nn.functional.normalize(directions, dim=-1)
        active, rows = bucketed_rows(weights.detach() >= self.config.min_sample_weight)
        colours = self.field.colour(take_rows(geo, rows), view, rays[rows])[: active.numel()]
        return colours.new_zeros(geo.shape[0], 3).index_copy(0, active, colours)

    def _sample_density(self, samples: PackedSamples, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Densities ``(M,)`` of packed samples (no gradients)."""
        with torch.no_grad():
            rays = samples.ray_indices
            return self.field.density(origins[rays].detach() + samples.t[:, None] * directions[rays].detach())


class _TakeRows(torch.autograd.Function):
    """``x[index]`` for distinct row indices, whose backward copies the gradient rows back
    (``index_copy``); plain indexing must allow repeated indices and accumulates (``index_put``),
    ~2x slower on the CPU for the mapper's ``(N, 15)`` features."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.rows = x.shape[0]
        return x.index_select(0, index)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        (index,) = ctx.saved_tensors
        return grad.new_zeros((ctx.rows, *grad.shape[1:])).index_copy_(0, index, grad), None


def bucketed_rows(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows where ``mask (N,)`` holds, ``(M,)``, and those rows followed by as many others as
    make their count a :func:`~nerfslam.mapping.nerf.mlp.row_bucket` (at most ``N``): what to feed the
    MLPs, whose outputs past the first ``M`` are dropped.  Every new row count costs oneDNN a cached
    primitive, and hundreds of them grew a run by gigabytes."""
    active = torch.nonzero(mask)[:, 0]
    padding = min(row_bucket(active.numel()), mask.numel()) - active.numel()
    return active, (torch.cat([active, torch.nonzero(~mask)[:padding, 0]]) if padding > 0 else active)


def take_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows ``x[index]`` ``(M, ...)`` of ``x (N, ...)`` at distinct ``index (M,)`` (see :class:`_TakeRows`)."""
    return _TakeRows.apply(x, index)


def _adam(groups: list[dict]) -> torch.optim.Adam:
    """Adam with Instant-NGP's betas and epsilon, fused where this torch build supports it."""
    try:
        return torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15)
