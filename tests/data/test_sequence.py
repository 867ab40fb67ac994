"""Selection, resizing, what a tracker may see, and the scene bounds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from nerfslam.config.registry import build, names
from nerfslam.data.formats.replica import ReplicaConfig
from nerfslam.data.formats.transforms import TransformsConfig, write_transforms
from nerfslam.data.sequence import Sequence


def replica(path, **kw):
    return build("dataset", ReplicaConfig(name="replica", path=str(path), **kw))


def test_registered_formats():
    assert {"replica", "tum", "transforms", "synthetic"} <= set(names("dataset"))


def test_selection_start_stop_stride(tiny_scene):
    full = replica(tiny_scene)
    part = replica(tiny_scene, start=1, stop=7, stride=2)
    assert isinstance(part, Sequence) and len(part) == 3
    assert part.native_indices.tolist() == [1, 3, 5]
    for i, frame in enumerate(part):
        assert frame.index == i
        np.testing.assert_array_equal(frame.rgb, full[1 + 2 * i].rgb)
        np.testing.assert_array_equal(frame.c2w, full.ground_truth.poses[1 + 2 * i])
        assert frame.timestamp == pytest.approx((1 + 2 * i) / 30)
    np.testing.assert_array_equal(part.ground_truth.depth(2), full.ground_truth.depth(5))
    np.testing.assert_allclose(part.timestamps, [1 / 30, 3 / 30, 5 / 30])
    np.testing.assert_array_equal(part[-1].rgb, part[2].rgb)
    with pytest.raises(IndexError):
        part[3]


def test_observations_hold_no_ground_truth(tiny_scene):
    sequence = replica(tiny_scene)
    observations = list(sequence.observations())
    assert len(observations) == len(sequence)
    assert all(o.depth is None and o.c2w is None for o in observations)
    np.testing.assert_array_equal(observations[3].rgb, sequence[3].rgb)


def test_frames_are_well_formed(tiny_scene):
    frame = replica(tiny_scene)[0]
    assert frame.rgb.shape == (48, 64, 3) and frame.rgb.dtype == np.float32
    assert 0 <= frame.rgb.min() and frame.rgb.max() <= 1 and frame.rgb.std() > 0.05
    assert frame.depth.shape == (48, 64) and frame.depth.dtype == np.float32 and frame.depth.min() > 0.3
    assert frame.c2w.dtype == np.float64


def test_resize_keeps_aspect_and_scales_intrinsics(tiny_scene):
    full = replica(tiny_scene)
    half = replica(tiny_scene, height=24)
    assert (half.intrinsics.width, half.intrinsics.height) == (32, 24)
    assert half.intrinsics == full.intrinsics.scaled(32, 24)
    frame = half[2]
    assert frame.rgb.shape == (24, 32, 3) and frame.depth.shape == (24, 32)
    np.testing.assert_allclose(frame.rgb, full[2].rgb.reshape(24, 2, 32, 2, 3).mean(axis=(1, 3)), atol=1e-6)


def test_bounds_from_mesh_depth_and_cameras(tiny_scene, tmp_path):
    sequence = replica(tiny_scene)
    mesh_bounds = trimesh.load(tiny_scene / "mesh.ply", force="mesh").bounds
    np.testing.assert_allclose(sequence.ground_truth.bounds(), mesh_bounds)
    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    from_depth = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf"))).ground_truth.bounds()
    # What 8 frames see lies inside the room, and spans a good part of it.
    assert (from_depth[0] >= mesh_bounds[0] - 0.01).all() and (from_depth[1] <= mesh_bounds[1] + 0.01).all()
    assert (np.diff(from_depth, axis=0) > 0.3 * np.diff(mesh_bounds, axis=0)).all()
    meta = json.loads((tmp_path / "nerf" / "transforms.json").read_text())
    for entry in meta["frames"]:
        del entry["depth_path"]
    (tmp_path / "nerf" / "transforms.json").write_text(json.dumps(meta))
    no_depth = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf")))
    assert no_depth.ground_truth.depth(0) is None and no_depth[0].depth is None
    centres = source.ground_truth.poses[:, :3, 3]
    np.testing.assert_allclose(no_depth.ground_truth.bounds(), [centres.min(0) - 1, centres.max(0) + 1])
