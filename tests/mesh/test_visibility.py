"""Culling to what cameras saw: the frustum and the depth test, on a wall with an occluder in front."""

import numpy as np
import trimesh

from nerfslam.eval.mesh_metrics import subdivided
from nerfslam.geometry.camera import Intrinsics
from nerfslam.mesh.visibility import cull_unseen


def square(centre_z: float, half: float) -> trimesh.Trimesh:
    """A square facing -z at depth ``centre_z``, centred on the z axis."""
    vertices = np.array([[-half, -half, centre_z], [half, -half, centre_z], [half, half, centre_z], [-half, half, centre_z]])
    return trimesh.Trimesh(vertices, [[0, 2, 1], [0, 3, 2]], process=False)


def test_faces_outside_the_frustum_behind_an_occluder_or_behind_the_camera_are_dropped():
    # A camera at the origin looking down +z with a 90 degree field of view (|x|, |y| < z seen).
    intrinsics = Intrinsics(40.0, 40.0, 39.5, 39.5, 80, 80)
    wall, occluder, behind = square(4.0, 8.0), square(2.0, 0.5), square(-2.0, 1.0)
    mesh = subdivided(trimesh.util.concatenate([wall, occluder, behind]), max_edge=0.1)
    kept = cull_unseen(mesh, np.eye(4)[None], intrinsics)
    centres = kept.triangles_center
    x, y, z = np.abs(centres[:, 0]), np.abs(centres[:, 1]), centres[:, 2]
    on_wall = np.isclose(z, 4.0)
    assert np.isclose(z, 2.0).sum() == np.isclose(mesh.triangles_center[:, 2], 2.0).sum()  # the occluder, whole
    assert not (z < 0).any()  # behind the camera
    assert (np.maximum(x, y)[on_wall] < 4.0 + 0.1).all()  # the wall within the frustum only
    # In the occluder's shadow (|x|, |y| < 1 at depth 4) nothing of the wall was seen...
    assert not (on_wall & (np.maximum(x, y) < 1.0 - 0.1)).any()
    # ... and around it, inside the frustum, the wall was.
    wall_centres = mesh.triangles_center[np.isclose(mesh.triangles_center[:, 2], 4.0)]
    ring = np.maximum(np.abs(wall_centres[:, 0]), np.abs(wall_centres[:, 1]))
    assert on_wall.sum() >= 0.95 * ((ring > 1.1) & (ring < 3.9)).sum()


def test_a_camera_without_a_pose_sees_nothing():
    mesh = subdivided(square(2.0, 0.5), max_edge=0.1)
    kept = cull_unseen(mesh, np.full((1, 4, 4), np.nan), Intrinsics(40.0, 40.0, 39.5, 39.5, 80, 80))
    assert len(kept.faces) == 0
