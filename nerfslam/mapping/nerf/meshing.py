"""A radiance field's surface as a vertex-coloured mesh: its keyframe renders fused into a TSDF.

Each keyframe is rendered from its (refined) pose at :data:`PIXELS_PER_VOXEL` pixels across per voxel
of the volume's longest side (at most its own width); the rendered
depths and colours are fused into a TSDF over the field's box (TSDF-Fusion's own volume, every pixel
weighted alike) and meshed by marching cubes.

Why not marching cubes on the density: a field trained through volume rendering is a soft shell.
On diorama with ground-truth poses and depth (rendered Depth L1 1.1 cm) the density rises over
~15 cm in front of each surface and peaks behind it, by a different amount per surface, so no one
density level is the surface: levels 4 / 10 / 20 / 40 per metre gave mesh accuracy 5.6 / 4.6 / 9.4 /
13.4 cm and completion ratios 56 / 94 / 56 / 9 %.  The rendered depth is where each ray's
transmittance falls, which is what the evaluation scores; fusing it gives the mesh the renders' accuracy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import trimesh

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Render
from nerfslam.mapping.fusion.grid import TSDFVolume
from nerfslam.mapping.fusion.meshing import extract_mesh

PIXELS_PER_VOXEL = 0.625
"""Render width per voxel along the volume's longest side (intrinsics scaled): 160 pixels at 256
voxels, where a pixel covers about one voxel of a room at the usual depths and rendering stays a
few seconds; a coarser volume needs proportionally fewer pixels."""
TRUNCATION_VOXELS = 4.0
"""TSDF truncation: the renders are exact copies of one surface, so a few voxels suffice."""


def mesh_views(keyframes: int, stride: int) -> list[int]:
    """Indices of the keyframes whose renders are fused: every ``stride``-th of ``keyframes``, from
    the first, and the last, so that both ends of the path are seen."""
    views = list(range(0, keyframes, stride))
    return views + [keyframes - 1] if keyframes and views[-1] != keyframes - 1 else views


def fused_renders_mesh(render: Callable[[torch.Tensor, Intrinsics], Render], c2w: torch.Tensor,
                       intrinsics: Intrinsics, bounds: np.ndarray, resolution: int) -> trimesh.Trimesh:
    """Fuse ``render``'s depth and colour from each of ``c2w (K, 4, 4)`` (seen with ``intrinsics``,
    scaled down to :data:`PIXELS_PER_VOXEL` times ``resolution``) into a TSDF of ``resolution`` voxels
    along the longest side of ``bounds (2, 3)``, and mesh it (RGBA vertex colours, the frame of ``c2w``)."""
    width = max(1, round(PIXELS_PER_VOXEL * resolution))
    if intrinsics.width > width:
        intrinsics = intrinsics.scaled(width, max(1, round(intrinsics.height * width / intrinsics.width)))
    volume = TSDFVolume(bounds, resolution, TRUNCATION_VOXELS, weight_dropoff=True)
    ones = torch.ones(intrinsics.height, intrinsics.width)
    for pose in c2w:
        view = render(pose, intrinsics)
        volume.integrate(view.depth.nan_to_num(0.0), ones, view.rgb, pose.float().cpu(), intrinsics)
    return extract_mesh(volume)
