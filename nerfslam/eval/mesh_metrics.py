"""Mesh accuracy, completion and completion ratio of a reconstruction against a ground-truth mesh.

As NICE-SLAM and iMAP report them on Replica, with one difference: the distances are from points
sampled on one mesh to the *surface* of the other, not to points sampled on it.  Point-to-point
distances are biased by the sampling: with 100 000 points on a 100 m^2 room the nearest sample of a
perfect reconstruction is ~1 cm away, half the accuracy one wants to resolve.  Point-to-surface
distances are exact, so a mesh scores 0 against itself.

- **accuracy**: mean distance from :data:`SAMPLES` points on the reconstruction to the ground truth (cm);
- **completion**: mean distance from :data:`SAMPLES` points on the ground truth to the reconstruction (cm);
- **completion ratio**: the percentage of those ground-truth points within :data:`RATIO_THRESHOLD_M`.

Points are sampled uniformly by area with a fixed seed.  Both meshes must be in metres, in one frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import igl
import numpy as np
import trimesh

from nerfslam.geometry.camera import Intrinsics

if TYPE_CHECKING:
    from nerfslam.data.sequence import GroundTruth

SAMPLES = 100_000
"""Points sampled on each mesh."""
RATIO_THRESHOLD_M = 0.05
"""A ground-truth point counts as completed when the reconstruction is within this distance."""
MAX_EDGE_M = 0.05
"""The ground truth is subdivided (the surface unchanged) until no edge is longer, so that the
visibility culling of :func:`seen_ground_truth` is fine-grained."""
SEED = 0
"""Seed of the surface sampling."""


def subdivided(mesh: trimesh.Trimesh, max_edge: float = MAX_EDGE_M) -> trimesh.Trimesh:
    """``mesh`` with its faces split until no edge is longer than ``max_edge`` (same surface; vertex
    colours are dropped)."""
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=30)
    return trimesh.Trimesh(vertices, faces, process=False)


def surface_distances(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Distance ``(N,)`` from each of ``points (N, 3)`` to the nearest point of ``mesh``'s surface
    (exact: libigl's AABB tree over the faces, so a point far from every face costs a few box tests,
    not a search through every face near its distance)."""
    if len(mesh.faces) == 0:
        raise ValueError("surface_distances: the mesh has no faces")
    squared, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64),
                                                    np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                                                    np.ascontiguousarray(mesh.faces, dtype=np.int64))
    return np.sqrt(squared)


def sample_surface(mesh: trimesh.Trimesh, count: int = SAMPLES, seed: int = SEED) -> np.ndarray:
    """``(count, 3)`` points uniform by area on ``mesh``."""
    if len(mesh.faces) == 0:
        raise ValueError("sample_surface: the mesh has no faces")
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float64)


def mesh_metrics(reconstruction: trimesh.Trimesh, ground_truth: trimesh.Trimesh, samples: int = SAMPLES,
                 threshold_m: float = RATIO_THRESHOLD_M) -> dict[str, float]:
    """``{"accuracy_cm", "completion_cm", "completion_ratio"}`` (the last in %, 0-100) of
    ``reconstruction`` against ``ground_truth`` (both in metres, same frame, see the module docstring).
    An empty reconstruction has no accuracy (NaN), infinite completion and a ratio of 0."""
    gt_points = sample_surface(ground_truth, samples)
    if len(reconstruction.faces) == 0:
        return {"accuracy_cm": float("nan"), "completion_cm": float("inf"), "completion_ratio": 0.0}
    accuracy = surface_distances(sample_surface(reconstruction, samples), ground_truth)
    completion = surface_distances(gt_points, reconstruction)
    return {"accuracy_cm": 100.0 * float(accuracy.mean()), "completion_cm": 100.0 * float(completion.mean()),
            "completion_ratio": 100.0 * float((completion < threshold_m).mean())}


def seen_ground_truth(mesh_path: Path, c2w: np.ndarray, intrinsics: Intrinsics) -> trimesh.Trimesh:
    """The ground-truth mesh at ``mesh_path``, :func:`subdivided` and culled to what cameras at the
    ground-truth keyframe poses ``c2w (K, 4, 4)`` saw (:func:`nerfslam.mesh.visibility.cull_unseen`):
    an unseen room corner does not count against completion."""
    from nerfslam.mesh.visibility import cull_unseen

    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    known = np.isfinite(c2w).all(axis=(1, 2))
    if not known.any():
        raise ValueError(f"{mesh_path}: no keyframe has a ground-truth pose to cull the mesh with")
    return cull_unseen(subdivided(mesh), c2w[known], intrinsics)


def score_mesh(reconstruction: trimesh.Trimesh, ground_truth: GroundTruth, frame_ids: np.ndarray) -> dict[str, float] | None:
    """:func:`mesh_metrics` of a world-frame ``reconstruction`` against the ground truth's mesh as
    the keyframes ``frame_ids (K,)`` saw it; None when the dataset ships no mesh."""
    if ground_truth.mesh_path is None:
        return None
    seen = seen_ground_truth(ground_truth.mesh_path, ground_truth.poses[np.asarray(frame_ids)], ground_truth.intrinsics)
    return mesh_metrics(reconstruction, seen)
