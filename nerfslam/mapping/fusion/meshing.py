"""Marching cubes of a TSDF volume into a trimesh mesh with vertex colours."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import marching_cubes

from nerfslam.mapping.fusion.grid import TSDFVolume


def observed_cubes(weight: np.ndarray) -> np.ndarray:
    """Cubes whose 8 corner voxels all have positive weight: ``(X-1, Y-1, Z-1)`` bool for a
    ``weight (X, Y, Z)`` volume; cube ``(i, j, k)`` spans voxels ``i..i+1, j..j+1, k..k+1``."""
    seen = weight > 0
    cubes = seen[:-1, :-1, :-1].copy()
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                cubes &= seen[di : di + seen.shape[0] - 1, dj : dj + seen.shape[1] - 1, dk : dk + seen.shape[2] - 1]
    return cubes


def extract_mesh(volume: TSDFVolume) -> trimesh.Trimesh:
    """The zero level set of ``volume`` as a mesh in world coordinates, with RGBA ``uint8`` vertex
    colours interpolated trilinearly from the voxel colours.

    Only cubes whose eight corners were all observed contribute: the boundary between observed and
    never-observed voxels is not a surface.  An empty mesh when there is no surface.
    """
    tsdf, weight, color = volume.volumes()
    cubes = observed_cubes(weight)
    try:
        verts, faces, _, _ = marching_cubes(tsdf, level=0.0, allow_degenerate=False)
    except (RuntimeError, ValueError):  # the level is crossed nowhere
        return trimesh.Trimesh()
    # Each triangle lies within one cube: the floor of its centroid in voxel coordinates.
    cube = np.minimum(np.floor(verts[faces].mean(axis=1)).astype(int), np.array(cubes.shape) - 1)
    faces = faces[cubes[cube[:, 0], cube[:, 1], cube[:, 2]]]
    if len(faces) == 0:
        return trimesh.Trimesh()
    rgb = np.stack([ndimage.map_coordinates(color[..., c], verts.T, order=1, mode="nearest") for c in range(3)], axis=-1)
    rgba = np.concatenate([np.clip(rgb * 255 + 0.5, 0, 255), np.full((len(verts), 1), 255.0)], axis=1).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices=volume.origin + verts * volume.voxel_size, faces=faces, vertex_colors=rgba, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh
