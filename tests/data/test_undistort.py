"""Undistortion: frames of a distorted camera come out as the pinhole camera the sequence reports."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from nerfslam.config.registry import build
from nerfslam.data.errors import DataError
from nerfslam.data.formats.transforms import TransformsConfig, write_transforms
from nerfslam.data.formats.tum import TUM_DISTORTION, TUMConfig, write_tum
from nerfslam.data.images import read_rgb
from nerfslam.data.undistort import Distortion, Undistortion
from nerfslam.geometry.camera import Intrinsics

CAMERA = Intrinsics(260.0, 258.0, 161.0, 118.0, 320, 240)


def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth colour pattern of the normalised image coordinates (a view of a far wall)."""
    return np.stack([0.5 + 0.4 * np.sin(9 * x), 0.5 + 0.4 * np.cos(7 * y), 0.5 + 0.4 * np.sin(5 * (x + y))], -1).astype(np.float32)


def wall_depth(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """z-depth of the plane 0.2 x + 0.1 y + z = 2 on the ray through ``(x, y, 1)``."""
    return (2.0 / (0.2 * x + 0.1 * y + 1.0)).astype(np.float32)


def file_images(distortion: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """What the distorted camera's files hold: each pixel shows its own ray's colour and depth."""
    v, u = np.mgrid[0:CAMERA.height, 0:CAMERA.width].astype(np.float64)
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    D = np.asarray(distortion.coefficients)
    rays = (cv2.fisheye.undistortPoints(pixels, CAMERA.K, D) if distortion.model == "fisheye"
            else cv2.undistortPoints(pixels, CAMERA.K, D)).reshape(CAMERA.height, CAMERA.width, 2)
    return pattern(rays[..., 0], rays[..., 1]), wall_depth(rays[..., 0], rays[..., 1])


def pinhole_rays(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width].astype(np.float64)
    return (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy


@pytest.mark.parametrize("distortion", [Distortion("radtan", TUM_DISTORTION["fr1"]),
                                        Distortion("radtan", (-0.3, 0.1, 0.001, -0.002, 0.0, 0.01, 0.0, 0.002)),
                                        Distortion("fisheye", (0.05, -0.01, 0.002, 0.0))])
def test_undistorted_frames_are_the_pinhole_camera_reported(distortion):
    rgb_file, depth_file = file_images(distortion)
    undistortion = Undistortion(CAMERA, distortion)
    x, y = pinhole_rays(undistortion.intrinsics)
    inner = (slice(2, -2), slice(2, -2))  # (the outermost pixels interpolate against the replicated border)
    error = np.abs(undistortion.rgb(rgb_file) - pattern(x, y))[inner]
    assert error.mean() < 0.01 and np.quantile(error, 0.99) < 0.05
    ignored = np.abs(rgb_file - pattern(*pinhole_rays(CAMERA)))[inner]  # the files taken as pinhole
    assert ignored.mean() > 5 * error.mean()
    depth = undistortion.depth(depth_file)
    assert np.isin(depth, depth_file).all()  # nearest source pixels, never a blend
    relative = np.abs(depth / wall_depth(x, y) - 1)[inner]
    assert np.quantile(relative, 0.99) < 0.01
    assert (depth > 0).all()  # every output pixel sees the source image: no border


def test_a_zero_radtan_model_is_nothing_to_undo_but_a_zero_fisheye_is():
    assert Distortion("radtan", (0.0, 0.0, 0.0, 0.0)).is_identity
    assert not Distortion("fisheye", (0.0, 0.0, 0.0, 0.0)).is_identity
    with pytest.raises(ValueError, match="radtan model takes 4 or 5 or 8"):
        Distortion("radtan", (0.1, 0.0, 0.0))


def tum_folder(tiny_scene, tmp_path, name):
    from nerfslam.data.formats.replica import ReplicaConfig
    write_tum(tmp_path / name, build("dataset", ReplicaConfig(name="replica", path=str(tiny_scene))))
    return tmp_path / name


def test_tum_fr1_frames_are_undistorted_unless_told_not_to(tiny_scene, tmp_path):
    folder = tum_folder(tiny_scene, tmp_path, "rgbd_dataset_freiburg1_tiny")
    small = dict(fx=38.4, fy=38.4, cx=31.5, cy=23.5, image_width=64, image_height=48)
    given = [0.2, -0.1, 0.0, 0.0, 0.0]
    sequence = build("dataset", TUMConfig(name="tum", path=str(folder), **small, distortion=given))
    raw = build("dataset", TUMConfig(name="tum", path=str(folder), **small))  # explicit intrinsics: none
    expected = Undistortion(raw.native_intrinsics, Distortion("radtan", tuple(given)))
    assert sequence.native_intrinsics == expected.intrinsics == sequence.intrinsics
    assert raw.native_intrinsics == Intrinsics(38.4, 38.4, 31.5, 23.5, 64, 48)
    source = read_rgb(raw._files.rgb[3], 3)
    np.testing.assert_array_equal(raw[3].rgb, source)
    np.testing.assert_array_equal(sequence[3].rgb, expected.rgb(source))
    np.testing.assert_array_equal(sequence.ground_truth.depth(3), expected.depth(raw.ground_truth.depth(3)))
    with pytest.raises(Exception, match=r"dataset.distortion: give k1 k2 p1 p2"):
        TUMConfig(name="tum", path=str(folder), distortion=[0.1, 0.2])


def test_transforms_json_distortion_keys(tiny_scene, tmp_path):
    from nerfslam.data.formats.replica import ReplicaConfig
    source = build("dataset", ReplicaConfig(name="replica", path=str(tiny_scene)))
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    path = tmp_path / "nerf" / "transforms.json"
    meta = json.loads(path.read_text())
    for frame in meta["frames"]:  # nerfstudio's name for the depth key
        frame["depth_file_path"] = frame.pop("depth_path")

    def read(**camera):
        path.write_text(json.dumps({**meta, **camera}))
        return build("dataset", TransformsConfig(name="transforms", path=str(path)))

    plain = read()
    assert plain.native_intrinsics == source.intrinsics and plain.ground_truth.depth(0) is not None
    opencv = read(camera_model="OPENCV", k1=-0.2, k2=0.05, p1=0.001, p2=0.0)
    expected = Undistortion(source.intrinsics, Distortion("radtan", (-0.2, 0.05, 0.001, 0.0, 0.0)))
    assert opencv.native_intrinsics == expected.intrinsics
    np.testing.assert_array_equal(opencv[2].rgb, expected.rgb(plain[2].rgb))
    fisheye = read(camera_model="OPENCV_FISHEYE", k1=0.01)
    assert fisheye.native_intrinsics == Undistortion(source.intrinsics, Distortion("fisheye", (0.01, 0, 0, 0))).intrinsics
    assert read(is_fisheye=True, k1=0.01).native_intrinsics == fisheye.native_intrinsics  # instant-ngp's flag
    with pytest.raises(DataError, match=r"transforms.json: camera_model 'EQUIRECTANGULAR' is not supported"):
        read(camera_model="EQUIRECTANGULAR")
