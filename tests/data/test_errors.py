"""Each bad input gets an error that names the file and the frame (or a counted skip)."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import build
from nerfslam.data.errors import DataError
from nerfslam.data.formats.replica import ReplicaConfig
from nerfslam.data.formats.transforms import TransformsConfig, write_transforms
from nerfslam.data.formats.tum import TUMConfig, write_tum


def replica(path, **kw):
    return build("dataset", ReplicaConfig(name="replica", path=str(path), **kw))


def tum(path, **kw):
    return build("dataset", TUMConfig(name="tum", path=str(path), fx=38.4, fy=38.4, cx=31.5, cy=23.5,
                                      image_width=64, image_height=48, **kw))


@pytest.fixture
def tum_copy(tiny_scene, tmp_path):
    write_tum(tmp_path / "tum", replica(tiny_scene))
    return tmp_path / "tum"


@pytest.fixture
def transforms_copy(tiny_scene, tmp_path):
    source = replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    return tmp_path / "nerf"


def test_missing_folder(tmp_path):
    with pytest.raises(DataError, match="nowhere: dataset folder not found"):
        replica(tmp_path / "nowhere")
    with pytest.raises(DataError, match="nowhere: dataset folder not found"):
        tum(tmp_path / "nowhere")
    with pytest.raises(DataError, match=r"nowhere: transforms.json not found"):
        build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nowhere")))


def test_missing_files(scene_copy, tum_copy):
    """(A TUM folder without groundtruth.txt is a clip without ground truth, not an error: see
    test_tum_without_groundtruth_reads_every_frame_with_unknown_poses.)"""
    (scene_copy / "results" / "depth000004.png").unlink()
    with pytest.raises(DataError, match=r"depth000004.png: frame 4: depth file not found"):
        replica(scene_copy)
    (tum_copy / "associations.txt").unlink()
    (tum_copy / "rgb.txt").unlink()
    with pytest.raises(DataError, match=r"rgb.txt"):
        tum(tum_copy)


def test_missing_image_is_named_when_read(scene_copy):
    (scene_copy / "results" / "frame000002.png").rename(scene_copy / "results" / "frame000002.jpg")
    sequence = replica(scene_copy)  # .jpg and .png both count as frames
    (scene_copy / "results" / "frame000002.jpg").unlink()
    with pytest.raises(DataError, match=r"frame000002.jpg: frame 2: file not found"):
        sequence[2]


def test_missing_trajectory(scene_copy):
    (scene_copy / "traj.txt").unlink()
    with pytest.raises(DataError, match=r"traj.txt: trajectory file not found"):
        replica(scene_copy)


def test_no_frames(scene_copy, tum_copy, transforms_copy):
    for path in (scene_copy / "results").iterdir():
        path.unlink()
    with pytest.raises(DataError, match=r"results: no frames"):
        replica(scene_copy)
    (tum_copy / "associations.txt").write_text("# nothing\n")
    with pytest.raises(DataError, match=r"associations.txt: no frames"):
        tum(tum_copy)
    meta = json.loads((transforms_copy / "transforms.json").read_text())
    (transforms_copy / "transforms.json").write_text(json.dumps({**meta, "frames": []}))
    with pytest.raises(DataError, match=r"transforms.json: no frames"):
        build("dataset", TransformsConfig(name="transforms", path=str(transforms_copy)))


def test_empty_selection(tiny_scene):
    with pytest.raises(DataError, match=r"no frames selected \(start=20"):
        replica(tiny_scene, start=20)
    with pytest.raises(ConfigError, match="dataset.stride"):
        replica(tiny_scene, stride=0)


def test_truncated_image(scene_copy):
    path = scene_copy / "results" / "frame000003.png"
    path.write_bytes(path.read_bytes()[:200])
    sequence = replica(scene_copy)
    sequence[2]  # the other frames still load
    with pytest.raises(DataError, match=r"frame000003.png: frame 3: unreadable or truncated image"):
        sequence[3]


def test_novel_views_of_another_camera_are_refused(scene_copy):
    params = scene_copy / "novel" / "cam_params.json"
    camera = json.loads(params.read_text())
    camera["camera"]["fx"] *= 2
    params.write_text(json.dumps(camera))
    with pytest.raises(DataError, match=r"novel: novel views are Intrinsics\(fx=76.8"):
        replica(scene_copy)


def test_rgb_and_depth_of_different_sizes(scene_copy):
    from PIL import Image

    depth = scene_copy / "results" / "depth000001.png"
    Image.open(depth).resize((32, 24)).save(depth)
    with pytest.raises(DataError, match=r"depth000001.png: frame 1: depth is 32x24 but rgb .*frame000001.png is 64x48"):
        replica(scene_copy)[1]


def test_image_of_another_size_than_the_intrinsics(scene_copy):
    for params in (scene_copy / "cam_params.json", scene_copy / "novel" / "cam_params.json"):
        camera = json.loads(params.read_text())
        camera["camera"]["w"] = 80
        params.write_text(json.dumps(camera))
    with pytest.raises(DataError, match=r"frame000000.png: frame 0: image is 64x48, but the sequence's intrinsics are for 80x48"):
        replica(scene_copy)[0]


def test_non_finite_and_negative_depths(transforms_copy):
    meta = json.loads((transforms_copy / "transforms.json").read_text())
    bad = np.ones((48, 64), np.float32)
    bad[3, 4] = np.inf
    np.save(transforms_copy / "depths" / "bad0.npy", bad)
    bad[3, 4] = -1.0
    np.save(transforms_copy / "depths" / "bad1.npy", bad)
    meta["frames"][0]["depth_path"] = "depths/bad0.npy"
    meta["frames"][1]["depth_path"] = "depths/bad1.npy"
    (transforms_copy / "transforms.json").write_text(json.dumps(meta))
    sequence = build("dataset", TransformsConfig(name="transforms", path=str(transforms_copy)))
    with pytest.raises(DataError, match=r"bad0.npy: frame 0: 1 non-finite depth values"):
        sequence[0]
    with pytest.raises(DataError, match=r"bad1.npy: frame 1: 1 negative depth values"):
        sequence[1]


def test_pose_that_is_not_rigid(scene_copy, tum_copy, transforms_copy):
    rows = (scene_copy / "traj.txt").read_text().splitlines()
    values = np.array(rows[5].split(), float).reshape(4, 4)
    values[:3, :3] *= 1.1
    rows[5] = " ".join(map(str, values.ravel()))
    (scene_copy / "traj.txt").write_text("\n".join(rows) + "\n")
    with pytest.raises(DataError, match=r"traj.txt: line 6 \(frame 5\): pose is not a rigid transform"):
        replica(scene_copy)

    lines = (tum_copy / "groundtruth.txt").read_text().splitlines()
    fields = lines[3].split()
    fields[-1] = str(float(fields[-1]) + 0.5)
    lines[3] = " ".join(fields)
    (tum_copy / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt: entry 2 \(t=.*\): pose is not a rigid transform"):
        tum(tum_copy)

    meta = json.loads((transforms_copy / "transforms.json").read_text())
    meta["frames"][4]["transform_matrix"][0][0] = 3.0
    (transforms_copy / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=r"transforms.json: frame 4: pose is not a rigid transform"):
        build("dataset", TransformsConfig(name="transforms", path=str(transforms_copy)))


@pytest.mark.parametrize("kind", ["unsorted", "duplicate"])
def test_unsorted_or_duplicate_timestamps(tum_copy, kind):
    (tum_copy / "associations.txt").unlink()
    lines = (tum_copy / "rgb.txt").read_text().splitlines()
    if kind == "unsorted":
        lines[4], lines[5] = lines[5], lines[4]
    else:
        lines[5] = lines[4]
    (tum_copy / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"rgb.txt: entry 3: {kind} timestamp"):
        tum(tum_copy)


def test_frame_without_ground_truth_is_skipped_or_an_error(tum_copy, caplog):
    lines = (tum_copy / "groundtruth.txt").read_text().splitlines()
    del lines[3:6]  # frames 2, 3, 4 lose their poses (timestamps 1/15 s apart)
    (tum_copy / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING):
        sequence = tum(tum_copy)
    assert len(sequence) == 5
    assert "skipping 3 of 8 frames with no ground-truth pose" in caplog.text
    with pytest.raises(DataError, match=r"groundtruth.txt: frame 2 \(.*png, t=0.066667\) has no ground-truth pose"):
        tum(tum_copy, missing_pose="error")


def test_tum_rgb_without_depth_is_skipped_with_a_count(tum_copy, caplog):
    (tum_copy / "associations.txt").unlink()
    lines = (tum_copy / "depth.txt").read_text().splitlines()
    del lines[4]
    (tum_copy / "depth.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING):
        sequence = tum(tum_copy)
    assert len(sequence) == 7 and "skipping 1 of 8 rgb frames with no depth image" in caplog.text


def test_tum_camera_must_be_known(tum_copy, tmp_path):
    with pytest.raises(ConfigError, match="cannot tell the TUM camera from the folder name 'tum'"):
        build("dataset", TUMConfig(name="tum", path=str(tum_copy)))
    named = shutil.copytree(tum_copy, tmp_path / "rgbd_dataset_freiburg2_desk")
    sequence = build("dataset", TUMConfig(name="tum", path=str(named), distortion=[]))
    assert sequence.native_intrinsics.fx == 520.9 and sequence.name == "freiburg2_desk"
    # fr2 is distorted: by default its frames come undistorted, onto a pinhole camera of their size.
    undistorted = build("dataset", TUMConfig(name="tum", path=str(named))).native_intrinsics
    assert undistorted.fx != 520.9 and abs(undistorted.fx / 520.9 - 1) < 0.1 and undistorted.width == 640


def test_replica_root_and_scene_name_the_scene_folder(tiny_scene):
    sequence = build("dataset", ReplicaConfig(name="replica", root=str(tiny_scene.parent), scene=tiny_scene.name))
    assert sequence.name == tiny_scene.name and len(sequence) == len(replica(tiny_scene))
    with pytest.raises(DataError, match=r"room9: dataset folder not found \(dataset.root / dataset.scene\)"):
        build("dataset", ReplicaConfig(name="replica", root=str(tiny_scene.parent), scene="room9"))
    with pytest.raises(DataError, match="dataset.scene is empty"):
        build("dataset", ReplicaConfig(name="replica", root=str(tiny_scene.parent)))


# --- depth units -----------------------------------------------------------------------------------

def test_millimetre_tum_depth_reads_in_metres_with_its_scale_and_the_log_names_the_scale(tiny_scene, tmp_path, caplog):
    source = replica(tiny_scene)
    write_tum(tmp_path / "tum", source, depth_scale=1000.0)  # as many RealSense / Kinect recorders write
    with caplog.at_level(logging.INFO):
        sequence = tum(tmp_path / "tum", depth_scale=1000.0)
    assert np.abs(sequence.ground_truth.depth(0) - source.ground_truth.depth(0)).max() < 1e-3
    assert "1000 PNG units per metre, from dataset.depth_scale" in caplog.text
    assert np.allclose(tum(tmp_path / "tum").ground_truth.depth(0), sequence.ground_truth.depth(0) / 5, atol=1e-3)
    with pytest.raises(ConfigError, match="dataset.depth_scale must be positive"):
        TUMConfig(name="tum", path=str(tmp_path / "tum"), depth_scale=0.0)


def test_an_inverted_transforms_depth_scale_stops_the_run_naming_the_key(transforms_copy):
    meta = json.loads((transforms_copy / "transforms.json").read_text())
    del meta["integer_depth_scale"]  # so that dataset.depth_scale applies
    (transforms_copy / "transforms.json").write_text(json.dumps(meta))
    config = dict(name="transforms", path=str(transforms_copy))
    # 5000 PNG units per metre, TUM's way of saying it, where the key means metres per unit
    with pytest.raises(DataError, match=r"frame 0: median depth .* m with 0.0002 PNG units per metre, from "
                                        r"dataset.depth_scale = 5000 \(metres per PNG unit; 0: millimetres\): the depth scale is wrong"):
        build("dataset", TransformsConfig(**config, depth_scale=5000.0))
    assert build("dataset", TransformsConfig(**config, depth_scale=1.0 / 6553.5)).ground_truth.depth(0).max() > 0


def test_replica_depth_scale_applies_where_cam_params_has_none_and_a_disagreeing_one_is_an_error(scene_copy):
    params = scene_copy / "cam_params.json"
    camera = json.loads(params.read_text())
    expected = replica(scene_copy).ground_truth.depth(0)
    assert camera["camera"]["scale"] == 6553.5
    with pytest.raises(DataError, match=r"cam_params.json: camera.scale is 6553.5 but dataset.depth_scale is 1000"):
        replica(scene_copy, depth_scale=1000.0)
    del camera["camera"]["scale"]
    for path in (params, scene_copy / "novel" / "cam_params.json"):  # the novel views' own copy too
        path.write_text(json.dumps(camera))
    assert np.allclose(replica(scene_copy, depth_scale=1000.0).ground_truth.depth(0), expected * 6.5535, atol=1e-3)
    assert np.allclose(replica(scene_copy).ground_truth.depth(0), expected)  # Replica's own scale, said in the log


def test_ground_truth_on_another_clock_is_an_error_naming_both_spans(tum_copy):
    rows = [line.split() for line in (tum_copy / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    shifted = [" ".join([f"{float(row[0]) + 1000:.6f}", *row[1:]]) for row in rows]
    (tum_copy / "groundtruth.txt").write_text("\n".join(shifted) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt: no frame has a ground-truth pose within 0.02 s "
                                        r"\(dataset.pose_tolerance\): its stamps run 10\d\d\.\d+-.* s, the frames' 0\.000-"):
        tum(tum_copy)


def test_an_associations_file_left_from_before_rgb_txt_was_edited_is_used_with_a_warning(tum_copy, caplog):
    rgb = (tum_copy / "rgb.txt").read_text().splitlines()
    (tum_copy / "rgb.txt").write_text("\n".join(line for line in rgb if line.startswith("#")) + "\n"
                                      + "\n".join([line for line in rgb if not line.startswith("#")][3:]) + "\n")
    with caplog.at_level(logging.INFO):
        sequence = tum(tum_copy)
    assert "not in rgb.txt" in caplog.text and "3 of them" in caplog.text and "associations.txt is used" in caplog.text
    assert len(sequence) == len([line for line in rgb if not line.startswith("#")])  # as associations.txt lists them
