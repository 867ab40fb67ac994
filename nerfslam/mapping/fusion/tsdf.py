"""TSDF-Fusion and sigma-Fusion mappers (``mapper.name: tsdf`` and ``sigma_fusion``).

TSDF-Fusion (Curless and Levoy 1996) averages the truncated signed distances of all depth maps with
uniform weights.  sigma-Fusion (Rosinol, Leonard and Carlone, "Probabilistic volumetric fusion for
dense monocular SLAM", WACV 2023, cited by the paper as Rosinol22wacv) weights each depth by its
uncertainty, so that the noisy depths a monocular tracker gives in textureless or distant regions
count for less.  Both integrate projectively into a dense grid (see :mod:`.grid`: free space in
front of surfaces is carved, and observations behind a surface lose weight with depth), mesh it with
marching cubes and render the mesh by ray casting.

Re-sent keyframes: the mapper keeps the latest estimate of every keyframe.  When a keyframe that is
already fused arrives with different values, it goes back to the queue, and the step that takes it
first de-integrates the values fused before (the same weighted sums, subtracted), then integrates the
new ones; so once the queue is empty the grid holds exactly the latest estimate of every keyframe
(up to float32 rounding).  A keyframe re-sent unchanged costs nothing.
"""

from __future__ import annotations

import collections
import dataclasses
import io
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh

from nerfslam.atomic import atomic_write
from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import ComponentConfig, register
from nerfslam.geometry.bounds import bounds_from_views, pad_bounds
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import KeyframePacket, Render, valid_depth
from nerfslam.mapping.fusion.grid import TSDFVolume
from nerfslam.mapping.fusion.meshing import extract_mesh
from nerfslam.mapping.fusion.raycast import MeshRenderer


@dataclasses.dataclass
class TSDFConfig(ComponentConfig):
    """TSDF-Fusion: every valid depth pixel counts the same."""

    name: str = "tsdf"
    """Registered name."""
    voxels: int = 256
    """Grid resolution along the longest side of the scene bounds."""
    truncation_voxels: float = 10.0
    """Truncation distance of the signed distance, in voxels.  It must exceed the depth noise: with
    monocular depth at 256 voxels over a room (2 cm voxels) 4 voxels leaves the noisier surfaces full
    of holes; 10 (20 cm) keeps them whole and, with exact depth, stays well within a voxel."""
    weight_dropoff: bool = True
    """Observations more than a voxel behind the measured surface count linearly less, down to 0 at
    one truncation behind (as voxblox does), so that the far side of a surface does not grow into
    space that other views see as free."""
    bounds_padding: float = 0.1
    """When no scene bounds are given, the box of the first keyframes' depths and cameras
    (:func:`nerfslam.geometry.bounds.bounds_from_views`) is grown by this fraction of its extent on
    each side."""

    def __post_init__(self) -> None:
        if not (isinstance(self.voxels, int) and self.voxels >= 8):
            raise ConfigError(f"mapper.voxels: must be an integer of at least 8, got {self.voxels!r}")
        if not self.truncation_voxels >= 2:
            raise ConfigError(f"mapper.truncation_voxels: must be at least 2 voxels, got {self.truncation_voxels!r}")
        if not self.bounds_padding >= 0:
            raise ConfigError(f"mapper.bounds_padding: must be non-negative, got {self.bounds_padding!r}")


@dataclasses.dataclass
class SigmaFusionConfig(TSDFConfig):
    """sigma-Fusion: depth pixels weighted by their uncertainty."""

    name: str = "sigma_fusion"
    """Registered name."""
    weighting: Literal["inverse_variance", "inverse_sigma"] = "inverse_variance"
    """Per-pixel weight: ``inverse_variance`` (1 / var, the maximum-likelihood fusion of Gaussian
    depths) or ``inverse_sigma`` (1 / sigma, as the official implementation weighted)."""
    max_sigma: float | None = None
    """Depth pixels whose standard deviation exceeds this (map units) are not fused; None = all."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.weighting not in ("inverse_variance", "inverse_sigma"):
            raise ConfigError(f"mapper.weighting: must be inverse_variance or inverse_sigma, got {self.weighting!r}")
        if self.max_sigma is not None and not self.max_sigma > 0:
            raise ConfigError(f"mapper.max_sigma: must be positive or null, got {self.max_sigma!r}")


@dataclasses.dataclass
class _FusedKeyframe:
    """The latest estimate of one keyframe, as the packet gave it (CPU tensors)."""

    pose: torch.Tensor
    image: torch.Tensor
    depth: torch.Tensor
    variance: torch.Tensor
    intrinsics: Intrinsics

    def same_as(self, other: "_FusedKeyframe") -> bool:
        return (
            self.intrinsics == other.intrinsics
            and torch.equal(self.pose, other.pose)
            and torch.equal(self.depth, other.depth)
            and torch.equal(self.variance, other.variance)
            and torch.equal(self.image, other.image)
        )


@register("mapper", "tsdf", TSDFConfig)
class TSDFMapper:
    """Fuses keyframe depth maps into a TSDF voxel grid, one keyframe per :meth:`step`.

    The grid covers ``bounds`` when given, else the back-projected depths of the keyframes received
    before the first step (grown by ``bounds_padding``; later geometry outside is not mapped).
    Colours are fused with the same weights as the distances.  The mesh (marching cubes) is
    extracted when rendering or saving needs it and the grid changed since.

    Args:
        config: the mapper config.
        bounds: ``(2, 3)`` min and max corner of the scene in map units, or None.
        device: where the grid lives.
    """

    def __init__(self, config: TSDFConfig, bounds: Any = None, device: torch.device | str = "cpu", **_: Any) -> None:
        self.config = config
        self.device = torch.device(device)
        self._bounds = None if bounds is None else np.asarray(bounds, dtype=np.float64)
        self._volume: TSDFVolume | None = None
        self._latest: dict[int, _FusedKeyframe] = {}
        self._fused: dict[int, _FusedKeyframe] = {}
        self._pending: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._version = 0
        self._renderer: tuple[int, MeshRenderer] | None = None

    # -- what a subclass changes --------------------------------------------------------------------

    def pixel_weights(self, depth: torch.Tensor, variance: torch.Tensor) -> torch.Tensor:
        """Integration weight per pixel ``(H, W)`` of ``depth (H, W)`` with ``variance (H, W)``:
        uniform, 1 on valid depths."""
        return (torch.nan_to_num(depth, nan=0.0) > 0).float()

    # -- Mapper protocol ----------------------------------------------------------------------------

    def add_packet(self, packet: KeyframePacket) -> None:
        """Keep the latest estimate of each of the packet's keyframes; queue new and changed ones."""
        if packet.depths is None:
            raise ValueError(
                f"mapper.name={self.config.name}: the packet of frame {packet.frame_index} has no depth maps, and fusion needs "
                "them (is the tracker configured with depth: none?)"
            )
        for k, frame_id in enumerate(packet.frame_ids.tolist()):
            keyframe = _FusedKeyframe(
                pose=packet.poses[k].clone(),
                image=packet.images[k].clone(),
                depth=packet.depths[k].clone(),
                variance=packet.depth_variances[k].clone(),
                intrinsics=packet.intrinsics,
            )
            known = self._latest.get(frame_id)
            if known is not None and known.same_as(keyframe):
                continue
            self._latest[frame_id] = keyframe
            fused = self._fused.get(frame_id)
            if fused is not None and fused.same_as(keyframe):
                self._pending.pop(frame_id, None)  # back to what is fused already
            else:
                self._pending.setdefault(frame_id, None)

    def step(self) -> dict[str, float]:
        """Integrate the oldest queued keyframe (de-integrating its previous estimate first)."""
        reintegrated = 0.0
        if self._pending:
            if self._volume is None:
                self._volume = TSDFVolume(
                    self._grid_bounds(), self.config.voxels, self.config.truncation_voxels, self.device, self.config.weight_dropoff
                )
            frame_id, _ = self._pending.popitem(last=False)
            keyframe = self._latest[frame_id]
            previous = self._fused.get(frame_id)
            if previous is not None:
                self._integrate(previous, sign=-1.0)
                reintegrated = 1.0
            self._integrate(keyframe, sign=1.0)
            self._fused[frame_id] = keyframe
            self._version += 1
        return {"fused_keyframes": float(len(self._fused)), "pending_keyframes": float(len(self._pending)), "reintegrated": reintegrated}

    def render(self, c2w: torch.Tensor, intrinsics: Intrinsics) -> Render:
        """Ray cast the current mesh from camera-to-world ``c2w (4, 4)``: ``rgb (H, W, 3)``,
        z-``depth (H, W)`` (NaN where nothing is hit)."""
        return self._current_renderer().render(c2w, intrinsics)

    def keyframe_poses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Latest estimate of every keyframe received: ``(frame_ids (K,), poses (K, 4, 4))``."""
        ids = sorted(self._latest)
        poses = torch.stack([self._latest[i].pose for i in ids]) if ids else torch.zeros(0, 4, 4)
        return torch.tensor(ids, dtype=torch.int64), poses

    def save(self, run_dir: Path) -> None:
        """Write the mesh as ``mesh.ply`` (binary, vertex colours) into ``run_dir``."""
        buffer = io.BytesIO()
        self.mesh().export(buffer, file_type="ply")
        atomic_write(Path(run_dir) / "mesh.ply", buffer.getvalue())

    # -- the rest -----------------------------------------------------------------------------------

    def mesh(self, resolution: int | None = None) -> trimesh.Trimesh:
        """The fused surface (empty before anything was fused); at the grid's own resolution
        (``mapper.voxels``), whatever ``resolution`` asks."""
        return self._current_renderer().mesh

    def _current_renderer(self) -> MeshRenderer:
        """A renderer of the mesh of the grid as it is now (re-meshed only after the grid changed)."""
        if self._renderer is None or self._renderer[0] != self._version:
            mesh = extract_mesh(self._volume) if self._volume is not None else trimesh.Trimesh()
            self._renderer = (self._version, MeshRenderer(mesh))
        return self._renderer[1]

    @property
    def volume(self) -> TSDFVolume | None:
        """The voxel grid (None before the first step that had something to fuse)."""
        return self._volume

    def _integrate(self, keyframe: _FusedKeyframe, sign: float) -> None:
        weights = self.pixel_weights(keyframe.depth, keyframe.variance)
        self._volume.integrate(keyframe.depth, weights, keyframe.image, keyframe.pose, keyframe.intrinsics, sign=sign)

    def _grid_bounds(self) -> np.ndarray:
        if self._bounds is not None:
            return self._bounds
        keyframes = list(self._latest.values())
        depths = torch.stack([keyframe.depth for keyframe in keyframes])
        if not bool(valid_depth(depths).any()):
            raise ValueError(f"mapper.name={self.config.name}: no valid depth in the keyframes received, cannot find the scene bounds")
        box = bounds_from_views(torch.stack([keyframe.pose for keyframe in keyframes]), depths, keyframes[0].intrinsics)
        return pad_bounds(box, self.config.bounds_padding)


@register("mapper", "sigma_fusion", SigmaFusionConfig)
class SigmaFusionMapper(TSDFMapper):
    """sigma-Fusion: TSDF-Fusion with per-pixel weights from the tracker's depth variance.

    ``weighting: inverse_variance`` weights by ``1 / var`` (each voxel's distance is then the
    maximum-likelihood fusion of Gaussian depth measurements, and its accumulated weight is the
    inverse of that estimate's variance); ``inverse_sigma`` weights by ``1 / sigma`` as the official
    implementation did.  With ``max_sigma``, pixels with ``sqrt(var) > max_sigma`` are dropped.
    Pixels with a non-finite or non-positive variance are not fused.
    """

    def __init__(self, config: SigmaFusionConfig, **context: Any) -> None:
        super().__init__(config, **context)

    def pixel_weights(self, depth: torch.Tensor, variance: torch.Tensor) -> torch.Tensor:
        """``1 / var`` or ``1 / sigma`` per pixel ``(H, W)``; 0 where not fused."""
        variance = variance.double()
        usable = (torch.nan_to_num(depth, nan=0.0) > 0) & torch.isfinite(variance) & (variance > 0)
        if self.config.max_sigma is not None:
            usable &= variance <= self.config.max_sigma**2
        safe = torch.where(usable, variance, torch.ones_like(variance))
        weights = 1.0 / safe if self.config.weighting == "inverse_variance" else safe.rsqrt()
        return torch.where(usable, weights, torch.zeros_like(weights)).float()
