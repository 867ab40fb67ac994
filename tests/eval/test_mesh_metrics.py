"""Mesh accuracy, completion and completion ratio: exact point-to-surface distances checked against
brute force, and the metrics against analytic values on spheres."""

import numpy as np
import pytest
import trimesh

from nerfslam.eval.mesh_metrics import mesh_metrics, subdivided, surface_distances


def _brute_force_distances(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``(N,)`` distance from each point to its nearest triangle, trying every triangle (trimesh)."""
    pairs_p = np.repeat(points, len(triangles), axis=0)
    pairs_t = np.tile(triangles, (len(points), 1, 1))
    gaps = np.linalg.norm(trimesh.triangles.closest_point(pairs_t, pairs_p) - pairs_p, axis=1)
    return gaps.reshape(len(points), len(triangles)).min(axis=1)


def test_surface_distances_equal_brute_force_over_every_face():
    """For points near the surface and far from it, and faces of zero area among them."""
    rng = np.random.default_rng(1)
    box = subdivided(trimesh.creation.box(extents=(1.0, 0.6, 0.3)), max_edge=0.2)
    triangles = np.concatenate([box.triangles, rng.normal(size=(40, 3, 3))])
    triangles[-20:, 2] = triangles[-20:, 1]  # zero-area: two corners coincide
    triangles[-40:-20, 2] = 0.5 * (triangles[-40:-20, 0] + triangles[-40:-20, 1])  # zero-area: collinear
    mesh = trimesh.Trimesh(triangles.reshape(-1, 3), np.arange(3 * len(triangles)).reshape(-1, 3), process=False)
    points = np.concatenate([box.sample(300, seed=2) + rng.normal(scale=0.02, size=(300, 3)),
                             rng.uniform(-4, 4, size=(200, 3))])
    np.testing.assert_allclose(surface_distances(points, mesh), _brute_force_distances(points, triangles), atol=1e-12)


@pytest.fixture(scope="module")
def sphere():
    """A unit sphere of 128 x 128 latitude-longitude quads whose equator is a ring of vertices, so that
    its upper half is a submesh (trimesh's uv_sphere has no ring there); the poles' triangles have
    zero area."""
    rings, sectors = 128, 128
    theta, phi = np.meshgrid(np.linspace(0, np.pi, rings + 1), np.linspace(0, 2 * np.pi, sectors, endpoint=False),
                             indexing="ij")
    vertices = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(rings), np.arange(sectors), indexing="ij")
    a, b = i * sectors + j, i * sectors + (j + 1) % sectors
    c, d = a + sectors, b + sectors
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices, faces, process=False)


def test_a_mesh_against_itself_is_perfect(sphere):
    scores = mesh_metrics(sphere, sphere, samples=20000)
    assert scores["accuracy_cm"] < 1e-9 and scores["completion_cm"] < 1e-9
    assert scores["completion_ratio"] == 100.0


def test_a_sphere_moved_by_one_centimetre(sphere):
    """A point on a unit sphere is |d cos(theta)| from the sphere moved by d along z (first order):
    both means are d / 2, and every point is within 5 cm."""
    moved = sphere.copy()
    moved.apply_translation([0.0, 0.0, 0.01])
    scores = mesh_metrics(moved, sphere, samples=50000)
    assert scores["accuracy_cm"] == pytest.approx(0.5, abs=0.01)
    assert scores["completion_cm"] == pytest.approx(0.5, abs=0.01)
    assert scores["completion_ratio"] == 100.0


def test_half_a_sphere_is_accurate_and_half_complete(sphere):
    """The upper half lies on the sphere (accuracy 0); a lower-half point at polar angle theta is
    sqrt(2 - 2 sin(theta)) from the equator, the half's nearest point: completion and ratio are the
    integrals of that over the sphere."""
    half = sphere.submesh([np.flatnonzero(sphere.triangles_center[:, 2] > 0)], append=True)
    theta = np.linspace(np.pi / 2, np.pi, 200001)
    area = np.sin(theta)
    gap = np.sqrt(2 - 2 * np.sin(theta))
    completion_cm = 100 * 0.5 * np.sum(gap * area) / np.sum(area)
    ratio = 50 + 50 * np.sum(area * (gap < 0.05)) / np.sum(area)
    scores = mesh_metrics(half, sphere, samples=100000)
    assert scores["accuracy_cm"] < 1e-6
    assert scores["completion_cm"] == pytest.approx(completion_cm, rel=0.01)
    assert scores["completion_ratio"] == pytest.approx(ratio, abs=0.5)


def test_an_empty_reconstruction_completes_nothing(sphere):
    scores = mesh_metrics(trimesh.Trimesh(), sphere, samples=1000)
    assert np.isnan(scores["accuracy_cm"]) and scores["completion_cm"] == np.inf and scores["completion_ratio"] == 0
