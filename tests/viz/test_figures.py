"""The paper's figures from a tiny finished sweep: files written, valid images, no blank panel,
values that match their inputs, and errors that name a missing input."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from figure_sweep import SNAPSHOT_TIME_S, tiny_sweep
from nerfslam.eval.tracker_depth import calibration_bins
from nerfslam.geometry.camera import Intrinsics
from nerfslam.viz.figures import (
    depth_calibration_figure, depth_weighting_figure, overview_figure, read_calibration_table, render_grid_figure,
)
from nerfslam.viz.point_cloud import point_cloud_image
from nerfslam.viz.run_files import KeyframeWindow, read_keyframes, read_snapshot
from nerfslam.viz.uncertainty import GAUSSIAN_ONE_SIGMA, depth_errors, depth_sigma, window_points


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    sweep = tiny_sweep(tmp_path_factory.getbasetemp() / "figure_sweep")
    return sweep / "runs" / "tsdf-fusion", sweep / "runs" / "sigma-fusion"


def read_png(path):
    with Image.open(path) as image:
        assert image.format == "PNG"
        return np.asarray(image.convert("RGB"), dtype=np.float64)


def assert_no_blank_cell(image, rows, columns):
    """Every cell of a rows x columns grid over the image has content (a blank panel is uniform)."""
    h, w = image.shape[0] // rows, image.shape[1] // columns
    for r in range(rows):
        for c in range(columns):
            cell = image[r * h:(r + 1) * h, c * w:(c + 1) * w]
            assert cell.std() > 8.0, f"cell ({r}, {c}) of the figure looks blank (std {cell.std():.1f})"


def test_overview_figure(runs, tmp_path):
    written = overview_figure(runs[1], tmp_path / "fig1")
    assert written == [tmp_path / "fig1.png"]
    image = read_png(written[0])
    assert image.shape[1] > 2 * image.shape[0]  # four panels side by side
    assert_no_blank_cell(image, 1, 4)


def test_render_grid_figure(runs, tmp_path):
    written = render_grid_figure([runs[0], ("sigma", runs[1])], tmp_path / "fig5", time_s=SNAPSHOT_TIME_S)
    image = read_png(written[0])
    assert_no_blank_cell(image, 2, 3)  # ground truth + two runs, colour above depth


def test_depth_weighting_figure(runs, tmp_path):
    written = depth_weighting_figure(runs[0], runs[1], tmp_path / "fig6", time_s=None)
    assert_no_blank_cell(read_png(written[0]), 2, 3)


def test_calibration_figure_and_table_round_trip(runs, tmp_path):
    written = depth_calibration_figure([("weighted", runs[1])], tmp_path / "calibration", bins=6)
    assert [p.name for p in written] == ["calibration.png", "calibration.svg", "calibration.csv"]
    assert read_png(written[0]).std() > 8.0
    assert written[1].read_text().lstrip().startswith("<?xml")
    errors = depth_errors(runs[1])
    expected = calibration_bins(errors.sigma, errors.error, 6)
    table = read_calibration_table(written[2])
    assert list(table) == ["weighted"]
    for key, values in expected.items():
        np.testing.assert_allclose(table["weighted"][key], values, rtol=1e-5)


def test_depth_errors_compare_the_right_frames(runs):
    errors = depth_errors(runs[1])
    window = read_keyframes(runs[1])
    assert errors.scale == 1.0  # the oracle maps in world metres
    assert errors.sigma.size == np.isfinite(depth_sigma(window)).sum()
    # The oracle's noisy depth is close to ground truth at most pixels; a frame mix-up would not be.
    assert np.median(np.abs(errors.error)) < 0.1
    within = np.mean(np.abs(errors.error) <= errors.sigma)
    assert 0.4 < within < 0.95


def test_calibration_bins_tell_calibrated_from_overconfident():
    rng = np.random.default_rng(0)
    sigma = np.exp(rng.uniform(np.log(0.01), np.log(1.0), 200_000))
    honest = calibration_bins(sigma, rng.normal(0.0, sigma), bins=8)
    overconfident = calibration_bins(sigma, rng.normal(0.0, 2.0 * sigma), bins=8)
    assert honest["count"].sum() == sigma.size and len(honest["count"]) == 8
    np.testing.assert_allclose(honest["error_rms"] / honest["sigma_rms"], 1.0, atol=0.03)
    np.testing.assert_allclose(honest["within_one_sigma"], GAUSSIAN_ONE_SIGMA, atol=0.02)
    np.testing.assert_allclose(overconfident["error_rms"] / overconfident["sigma_rms"], 2.0, atol=0.06)
    assert (overconfident["within_one_sigma"] < 0.45).all()
    assert np.all(np.diff(honest["sigma_rms"]) > 0)  # bins ordered by predicted sigma


def test_window_points_back_project_and_threshold():
    intrinsics = Intrinsics(40.0, 40.0, 15.5, 11.5, 32, 24)
    depth = np.full((2, 24, 32), 2.0, np.float32)
    depth[0, :, :4] = 0.0  # invalid pixels give no point
    variance = np.full_like(depth, 0.25)
    variance[1, 12:] = 4.0  # sigma 2 > threshold 1
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, :3, 3] = [1.0, 0.0, 0.0]
    window = KeyframeWindow(np.array([0, 5]), poses, np.zeros((2, 24, 32, 3), np.float32), depth, variance,
                            intrinsics, Path("window.npz"))
    points, colours = window_points(window)
    assert len(points) == (depth > 0).sum() and colours.shape == points.shape
    np.testing.assert_allclose(points[:, 2], 2.0)
    kept, _ = window_points(window, max_sigma=1.0)
    assert len(kept) == 24 * 28 + 12 * 32
    assert kept[:, 0].max() <= points[:, 0].max() and np.isclose(kept[-1, 0] - 1.0, (31 - 15.5) / 40 * 2.0)
    strided, _ = window_points(window, stride=2)
    assert len(strided) == 12 * 14 + 12 * 16


def test_missing_inputs_name_the_file(runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs[1], run)
    with pytest.raises(FileNotFoundError, match=r"t00060s_frame.*log.snapshot_times_s containing 60"):
        render_grid_figure([run], tmp_path / "fig5", time_s=60)
    (run / "keyframes.npz").unlink()
    with pytest.raises(FileNotFoundError, match=r"keyframes.npz: not found.*log.save_keyframes: true"):
        overview_figure(run, tmp_path / "fig1")
    with pytest.raises(FileNotFoundError, match="keyframes.npz"):
        depth_weighting_figure(runs[0], run, tmp_path / "fig6")
    for render in (run / "renders").glob("final_frame*"):
        render.unlink()
    with pytest.raises(FileNotFoundError, match="final_frame<i>.npz: not found"):
        read_snapshot(run, None)
    assert not list(tmp_path.glob("fig*.png"))


def test_window_without_depth_is_refused(runs, tmp_path):
    window = read_keyframes(runs[1])
    window.depths = window.depth_variances = None
    with pytest.raises(ValueError, match="no depths"):
        window_points(window)


def test_depth_errors_bring_map_units_to_metres(runs, tmp_path, monkeypatch):
    """A tracker mapping at half scale, with the evaluation's Sim(3) scale 2, gives the same errors."""
    run = tmp_path / "run"
    shutil.copytree(runs[1], run)
    with np.load(run / "keyframes.npz") as data:
        arrays = dict(data)
    arrays["depths"] = arrays["depths"] / 2
    arrays["depth_variances"] = arrays["depth_variances"] / 4
    arrays["poses"][:, :3, 3] /= 2
    np.savez(run / "keyframes.npz", **arrays)
    results = json.loads((run / "results.json").read_text())
    results["metrics"]["sim3_scale"] = 2.0
    (run / "results.json").write_text(json.dumps(results))
    monkeypatch.setattr("nerfslam.viz.uncertainty.map_unit", lambda _: "map units")
    reference, scaled = depth_errors(runs[1]), depth_errors(run)
    assert scaled.scale == 2.0
    np.testing.assert_allclose(scaled.sigma, reference.sigma, rtol=1e-5)
    np.testing.assert_allclose(scaled.error, reference.error, atol=1e-5)


def test_depth_errors_refuse_a_map_without_metric_scale(runs, tmp_path, monkeypatch):
    """A run in map units whose evaluation found no Sim(3) scale (no ground-truth pose) is refused,
    not plotted as if its map units were metres."""
    run = tmp_path / "run"
    shutil.copytree(runs[1], run)
    results = json.loads((run / "results.json").read_text())
    results["metrics"]["sim3_scale"] = None
    (run / "results.json").write_text(json.dumps(results))
    monkeypatch.setattr("nerfslam.viz.uncertainty.map_unit", lambda _: "map units")
    with pytest.raises(ValueError, match=r"run: .*no metrics.sim3_scale"):
        depth_errors(run)


def test_behind_cameras_view_needs_cameras():
    with pytest.raises(ValueError, match="needs camera poses"):
        point_cloud_image(np.zeros((3, 3)), np.zeros((3, 3)), view="behind_cameras")
