"""Which parts of a mesh a set of cameras saw: frustum and depth test, as NICE-SLAM culls its meshes.

A vertex is seen by a camera when it projects inside the image in front of the camera and is not
behind the first surface of the mesh itself along its pixel's ray (ray cast, so no depth maps are
needed and any mesh can be culled against any cameras).  A face is kept when some camera saw each
of its three vertices.
"""

from __future__ import annotations

import numpy as np
import trimesh

from nerfslam.geometry.camera import Intrinsics
from nerfslam.mapping.fusion.raycast import MeshRenderer

DEPTH_TOLERANCE = 0.05
"""A vertex up to this fraction of its depth behind the first hit still counts as seen: the hit is
taken at the nearest pixel centre, which on a slanted surface lies a little in front or behind."""
CULL_WIDTH = 160
"""Images are ray cast at this width at most (the intrinsics scaled down): the test needs the
first surface per direction, not every pixel."""


def seen_vertices(mesh: trimesh.Trimesh, c2w: np.ndarray, intrinsics: Intrinsics,
                  tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
    """``(V,)`` bool: which of ``mesh``'s vertices a camera of ``c2w (K, 4, 4)`` (same frame as the
    mesh, OpenCV axes) with ``intrinsics`` saw (see the module docstring)."""
    if intrinsics.width > CULL_WIDTH:
        height = max(1, round(intrinsics.height * CULL_WIDTH / intrinsics.width))
        intrinsics = intrinsics.scaled(CULL_WIDTH, height)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    seen = np.zeros(len(vertices), dtype=bool)
    if len(mesh.faces) == 0:
        return seen
    renderer = MeshRenderer(mesh)
    for pose in np.asarray(c2w, dtype=np.float64):
        if not np.isfinite(pose).all():
            continue
        first_hit = renderer.render(pose, intrinsics).depth.numpy()
        cam = (vertices - pose[:3, 3]) @ pose[:3, :3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(intrinsics.fx * cam[:, 0] / z + intrinsics.cx)
            v = np.round(intrinsics.fy * cam[:, 1] / z + intrinsics.cy)
        inside = (z > 0) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
        idx = np.flatnonzero(inside)
        hit = first_hit[v[idx].astype(int), u[idx].astype(int)]
        # No hit at the pixel centre (the vertex lies on a silhouette): nothing is in front of it.
        seen[idx[~(z[idx] > hit * (1.0 + tolerance))]] = True
    return seen


def cull_unseen(mesh: trimesh.Trimesh, c2w: np.ndarray, intrinsics: Intrinsics,
                tolerance: float = DEPTH_TOLERANCE) -> trimesh.Trimesh:
    """``mesh`` without the faces no camera saw (see the module docstring); vertex colours kept."""
    if len(mesh.faces) == 0:
        return mesh
    kept = np.flatnonzero(seen_vertices(mesh, c2w, intrinsics, tolerance)[mesh.faces].all(axis=1))
    return mesh.submesh([kept], append=True) if len(kept) else trimesh.Trimesh()
