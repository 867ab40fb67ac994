"""experiments/lens_distortion.py: a pinhole TUM folder re-imaged through a lens, and read back."""

import experiment_script
import numpy as np
import pytest

from nerfslam.config.registry import build
from nerfslam.data.formats.tum import TUMConfig, write_tum
from nerfslam.data.undistort import Distortion, Undistortion
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame

PINHOLE = Intrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
LENS = Intrinsics(140.0, 139.0, 80.5, 61.0, 160, 120)
DISTORTION = Distortion("radtan", (0.25, -0.4, 0.002, -0.001, 0.3))


@pytest.fixture(scope="module")
def lens_distortion():
    return experiment_script.load("lens_distortion")  # (it imports depth_calibration)


def view(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """A smooth pattern and a slanted wall's z-depth (0.1 x + z = 2) as ``intrinsics`` sees them."""
    v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width].astype(np.float64)
    x, y = (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy
    rgb = np.stack([0.5 + 0.4 * np.sin(6 * x), 0.5 + 0.4 * np.cos(5 * y), 0.5 + 0.3 * np.sin(4 * (x - y))], -1)
    return rgb.astype(np.float32), (2.0 / (0.1 * x + 1.0)).astype(np.float32)


def test_a_reimaged_folder_read_with_its_lens_is_the_pinhole_view(lens_distortion, tmp_path):
    rgb, depth = view(PINHOLE)
    frames = [Frame(i, i / 30.0, rgb, depth, np.eye(4), PINHOLE) for i in range(2)]
    write_tum(tmp_path / "pinhole", frames)
    lens_distortion.reimage_through_lens(tmp_path / "pinhole", tmp_path / "lens", PINHOLE, LENS, DISTORTION)
    explicit = dict(fx=LENS.fx, fy=LENS.fy, cx=LENS.cx, cy=LENS.cy, image_width=LENS.width, image_height=LENS.height)
    undistorted = build("dataset", TUMConfig(name="tum", path=str(tmp_path / "lens"), **explicit,
                                             distortion=list(DISTORTION.coefficients)))
    as_pinhole = build("dataset", TUMConfig(name="tum", path=str(tmp_path / "lens"), **explicit))
    camera = Undistortion(LENS, DISTORTION).intrinsics
    assert undistorted.intrinsics == camera and as_pinhole.intrinsics == LENS
    expected_rgb, expected_depth = view(camera)
    inner = (slice(3, -3), slice(3, -3))  # (the lens sees a little past the pinhole image: black there)
    error = np.abs(undistorted[1].rgb - expected_rgb)[inner]
    unmodelled = np.abs(as_pinhole[1].rgb - view(LENS)[0])[inner]
    assert error.mean() < 0.02 and unmodelled.mean() > 4 * error.mean()
    depth_error = np.abs(undistorted.ground_truth.depth(1) / expected_depth - 1)[inner]
    assert np.median(depth_error) < 0.005
