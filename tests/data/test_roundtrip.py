"""Writers then readers give back the same frames, poses and intrinsics; evo reads our trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nerfslam.config.registry import build
from nerfslam.data.errors import DataError
from nerfslam.data.formats.replica import REPLICA_CAMERA, ReplicaConfig, write_replica
from nerfslam.data.formats.transforms import TransformsConfig, write_transforms
from nerfslam.data.formats.tum import TUMConfig, read_tum_trajectory, write_tum, write_tum_trajectory


def replica(path, **kw):
    return build("dataset", ReplicaConfig(name="replica", path=str(path), **kw))


def assert_same_frames(a, b, depth_atol=0.0, pose_atol=0.0, time_atol=0.0):
    assert len(a) == len(b) and a.intrinsics == b.intrinsics
    for fa, fb in zip(a, b):
        assert fa.index == fb.index
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_allclose(fa.depth, fb.depth, rtol=0, atol=depth_atol)
        np.testing.assert_allclose(fa.c2w, fb.c2w, rtol=0, atol=pose_atol)
        assert abs(fa.timestamp - fb.timestamp) <= time_atol


def test_replica_round_trip(tiny_scene, tmp_path):
    source = replica(tiny_scene)
    write_replica(tmp_path / "copy", source, source.intrinsics)
    assert_same_frames(source, replica(tmp_path / "copy"))


def test_tum_round_trip(tiny_scene, tmp_path):
    source = replica(tiny_scene)
    write_tum(tmp_path / "tum", source)
    K = source.intrinsics
    back = build("dataset", TUMConfig(name="tum", path=str(tmp_path / "tum"), fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy,
                                      image_width=K.width, image_height=K.height))
    # Depth requantised from 1/6553.5 m to 1/5000 m steps; poses through 9-decimal quaternions.
    assert_same_frames(source, back, depth_atol=0.5 / 5000 + 1e-6, pose_atol=1e-7, time_atol=1e-6)
    (tmp_path / "tum" / "associations.txt").unlink()  # pairing by timestamps gives the same frames
    again = build("dataset", TUMConfig(name="tum", path=str(tmp_path / "tum"), fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy,
                                       image_width=K.width, image_height=K.height))
    assert_same_frames(back, again)


def test_transforms_round_trip(tiny_scene, tmp_path):
    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    back = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf" / "transforms.json")))
    assert_same_frames(source, back, depth_atol=1e-6, pose_atol=1e-12)


def test_transforms_opengl_axes_and_camera_angle(tiny_scene, tmp_path):
    """transform_matrix is OpenGL (camera looks down -z); camera_angle_x gives the focal length."""
    import json

    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    meta = json.loads((tmp_path / "nerf" / "transforms.json").read_text())
    stored = np.array(meta["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(stored[:3, 2], -source.ground_truth.poses[0][:3, 2])  # backward = -forward
    for key in ("fl_x", "fl_y", "w", "h"):
        del meta[key]
    meta["camera_angle_x"] = 2 * np.arctan(32 / source.intrinsics.fx)
    (tmp_path / "nerf" / "transforms.json").write_text(json.dumps(meta))
    back = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf")))
    assert back.intrinsics.width == 64 and back.intrinsics.fy == pytest.approx(source.intrinsics.fx)


def test_replica_without_cam_params_needs_intrinsics_or_the_replica_default(scene_copy):
    native = replica(scene_copy).native_intrinsics
    (scene_copy / "cam_params.json").unlink()
    with pytest.raises(DataError, match=r"no cam_params.json.*dataset.camera=replica_default"):
        replica(scene_copy)
    sequence = build("dataset", ReplicaConfig(name="replica", path=str(scene_copy), camera="replica_default"))
    assert (sequence.native_intrinsics.width, sequence.native_intrinsics.fx) == (REPLICA_CAMERA["w"], 600.0)
    with pytest.raises(DataError, match="intrinsics are for 1200x680"):
        sequence[0]
    given = build("dataset", ReplicaConfig(name="replica", path=str(scene_copy), fx=native.fx, fy=native.fy,
                                           cx=native.cx, cy=native.cy, image_width=native.width,
                                           image_height=native.height))
    assert given.native_intrinsics == native and given[0].rgb.shape[:2] == (native.height, native.width)


def test_tum_trajectory_round_trip_and_evo(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(5, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(5, 3))
    stamps = 1341841873.4 + np.arange(5) / 30
    path = tmp_path / "traj.tum"
    write_tum_trajectory(path, stamps, poses)
    back_stamps, back = read_tum_trajectory(path)
    np.testing.assert_allclose(back_stamps, stamps, atol=1e-6, rtol=0)
    np.testing.assert_allclose(back, poses, atol=1e-8)
    file_interface = pytest.importorskip("evo.tools.file_interface")
    trajectory = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(trajectory.positions_xyz, poses[:, :3, 3], atol=1e-8)
    np.testing.assert_allclose(np.stack(trajectory.poses_se3), poses, atol=1e-8)


def test_trajectory_writer_rejects_unknown_poses(tmp_path):
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1] = np.nan
    with pytest.raises(DataError, match="pose 1: pose is not a finite 4x4 matrix"):
        write_tum_trajectory(tmp_path / "t.txt", np.array([0.0, 1.0]), poses)
    assert not (tmp_path / "t.txt").exists()


def _reorder(folder, order, names=None):
    """Rewrite ``folder``'s transforms.json with its frames listed in ``order``, each renamed to
    ``names[k]`` (its image file renamed too) when names are given."""
    import json

    meta = json.loads((folder / "transforms.json").read_text())
    frames = [meta["frames"][i] for i in order]
    for frame, name in zip(frames, names or []):
        new = f"images/{name}.png"
        (folder / frame["file_path"]).rename(folder / new)
        frame["file_path"] = new
        del frame["depth_path"]
    meta["frames"] = frames
    (folder / "transforms.json").write_text(json.dumps(meta))


def test_transforms_listed_out_of_capture_order_are_taken_by_name(tiny_scene, tmp_path, caplog):
    """A transforms.json listing its frames in another order than their names' (COLMAP's registration
    order) is read in name order, where the camera path is short; frame_order: file keeps the list."""
    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    shuffled = np.random.default_rng(0).permutation(len(source)).tolist()
    _reorder(tmp_path / "nerf", shuffled)
    with caplog.at_level("INFO", logger="nerfslam.data.formats.transforms"):
        back = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf")))
    assert_same_frames(source, back, depth_atol=1e-6, pose_atol=1e-12)
    assert "file-name order, not as listed" in caplog.text
    listed = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf"), frame_order="file"))
    np.testing.assert_allclose(listed.ground_truth.poses, source.ground_truth.poses[shuffled], atol=1e-12)


def test_transforms_whose_names_are_not_in_capture_order_keep_the_listed_order(tiny_scene, tmp_path):
    """Frames listed in capture order under names that sort otherwise (e.g. hashes) stay as listed,
    and frame_order: name sorts them anyway."""
    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    names = [f"view_{k:03d}" for k in np.random.default_rng(1).permutation(len(source))]
    _reorder(tmp_path / "nerf", list(range(len(source))), names)
    back = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf")))
    np.testing.assert_allclose(back.ground_truth.poses, source.ground_truth.poses, atol=1e-12)
    by_name = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf"), frame_order="name"))
    np.testing.assert_allclose(by_name.ground_truth.poses, source.ground_truth.poses[np.argsort(names)], atol=1e-12)


def test_transforms_file_paths_without_extension_get_png_even_with_a_dot(tiny_scene, tmp_path):
    """instant-ngp lists ``./train/r_0`` for ``r_0.png``; a timestamp name such as
    ``1341841873.405959`` has a dot that is not an extension, and is found the same way."""
    import json

    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    names = [f"{1341841873 + k}.{405959 + k}" for k in range(len(source))]
    _reorder(tmp_path / "nerf", list(range(len(source))), names)
    meta = json.loads((tmp_path / "nerf" / "transforms.json").read_text())
    for frame in meta["frames"]:
        frame["file_path"] = frame["file_path"].removesuffix(".png")
    (tmp_path / "nerf" / "transforms.json").write_text(json.dumps(meta))
    back = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf")))
    np.testing.assert_allclose(back.ground_truth.poses, source.ground_truth.poses, atol=1e-12)
    np.testing.assert_array_equal(back[len(source) - 1].rgb, source[len(source) - 1].rgb)


def test_transforms_frame_order_must_be_known():
    from nerfslam.config.errors import ConfigError

    with pytest.raises(ConfigError, match="dataset.frame_order"):
        TransformsConfig(name="transforms", frame_order="time")


def test_name_order_compares_frame_numbers_by_value(tmp_path):
    from nerfslam.data.formats.transforms import capture_order

    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 0, 3] = [10.0, 1.0, 2.0]  # frame 10, frame 1, frame 2 on a line
    assert capture_order(["f10.png", "f1.png", "f2.png"], poses, "auto", tmp_path) == [1, 2, 0]
    # Decimals by value too: a timestamp's fraction of another length (0.5 s after 0.25 s).
    stamps = ["rgb/0.5.png", "rgb/0.25.png", "rgb/1.0.png", "rgb/0.75.png"]
    assert capture_order(stamps, np.repeat(np.eye(4)[None], 4, axis=0), "name", tmp_path) == [1, 0, 3, 2]


def test_tum_without_groundtruth_reads_every_frame_with_unknown_poses(tiny_scene, tmp_path, caplog):
    """A clip recorded without ground truth (no groundtruth.txt) is read whole, its poses unknown (NaN),
    and the log says what that leaves out."""
    source = replica(tiny_scene)
    write_tum(tmp_path / "tum", source)
    (tmp_path / "tum" / "groundtruth.txt").unlink()
    K = source.intrinsics
    with caplog.at_level("WARNING", logger="nerfslam.data.formats.tum"):
        back = build("dataset", TUMConfig(name="tum", path=str(tmp_path / "tum"), fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy,
                                          image_width=K.width, image_height=K.height))
    assert len(back) == len(source) and np.isnan(back.ground_truth.poses).all()
    np.testing.assert_array_equal(back[3].rgb, source[3].rgb)
    assert "no groundtruth.txt" in caplog.text
