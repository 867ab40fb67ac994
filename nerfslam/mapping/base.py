"""What the engine expects of a mapper."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Protocol

import torch
import trimesh

from nerfslam.geometry.camera import Intrinsics
from nerfslam.tracking.packet import KeyframePacket


@dataclasses.dataclass
class Render:
    """A rendered view: ``rgb (H, W, 3)`` in [0, 1] and z-``depth (H, W)`` in map units (NaN where
    nothing was hit)."""

    rgb: torch.Tensor
    depth: torch.Tensor


class Mapper(Protocol):
    """Receives packets, does one unit of work per :meth:`step`, renders views.

    Built by ``registry.build("mapper", config, seed=..., device=...)``.
    """

    def add_packet(self, packet: KeyframePacket) -> None:
        """Take the packet's keyframes; re-sent keyframes overwrite the older estimate."""

    def step(self) -> dict[str, float]:
        """One unit of work (an optimisation iteration, one fused frame); scalars to log."""

    def render(self, c2w: torch.Tensor, intrinsics: Intrinsics) -> Render:
        """Render colour and depth from camera-to-world ``c2w (4, 4)`` in the map frame."""

    def keyframe_poses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current (possibly refined) keyframes: ``(frame_ids (K,), poses (K, 4, 4))``."""

    def mesh(self, resolution: int) -> trimesh.Trimesh:
        """The map's surface in the map frame as a vertex-coloured mesh; ``resolution``: voxels
        along the scene box's longest side, where the mapper's mesh has no resolution of its own."""

    def save(self, run_dir: Path) -> None:
        """Write the mapper's artefacts (mesh, checkpoint) into ``run_dir``."""
