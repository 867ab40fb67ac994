"""The oracle tracker: keyframing from ground-truth flow, packets, pose and depth noise models."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy import stats

from box_room import BoxRoom
from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import build, lookup
from nerfslam.geometry.lie import se3_log
from nerfslam.tracking.oracle import DepthNoise, OracleTracker, OracleTrackerConfig, PoseNoise


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def room() -> BoxRoom:
    return BoxRoom(frames=80)


def _run(room: BoxRoom, run_seed: int = 0, **config) -> tuple[OracleTracker, list]:
    tracker = build("tracker", OracleTrackerConfig(**config), ground_truth=room, seed=run_seed)
    packets = [(f.index, tracker.track(f.observation())) for f in room.frames()]
    return tracker, [(i, p) for i, p in packets if p is not None]


def _mean_flow(room: BoxRoom, source: int, target: int) -> float:
    """Mean flow from ``source`` into ``target`` by explicit back-projection (numpy reference)."""
    K = room.intrinsics.K
    h, w = room.depth(source).shape
    v, u = np.mgrid[0:h, 0:w]
    pixels = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).astype(float)
    points = (pixels @ np.linalg.inv(K).T) * room.depth(source).reshape(-1, 1)
    T = np.linalg.inv(room.poses[target]) @ room.poses[source]
    projected = (points @ T[:3, :3].T + T[:3, 3]) @ K.T
    return float(np.linalg.norm(projected[:, :2] / projected[:, 2:] - pixels[:, :2], axis=1).mean())


def test_registered_under_oracle():
    assert lookup("tracker", "oracle").component_cls is OracleTracker


def test_keyframes_follow_the_flow_threshold(room):
    _, packets = _run(room, flow_downsample=1.0)
    keyframes = [i for i, _ in packets]
    assert keyframes[0] == 0 and len(keyframes) > 8
    last = 0
    for i in range(1, len(room)):
        flow = _mean_flow(room, i, last)
        assert (i in keyframes) == (flow > 2.5), (i, last, flow)
        last = i if i in keyframes else last
    _, fewer = _run(room, flow_threshold_px=6.0, flow_downsample=1.0)
    assert len(keyframes) > len(fewer) > 1
    # flow measured at half resolution is half as large: the same keyframes as twice the threshold
    _, half_resolution = _run(room, flow_threshold_px=3.0, flow_downsample=2.0)
    assert [i for i, _ in half_resolution] == [i for i, _ in fewer]


def test_packets_hold_the_whole_window(room):
    tracker, packets = _run(room, window=4, depth="none")
    keyframes = [i for i, _ in packets]
    for n, (i, packet) in enumerate(packets):
        assert packet.frame_ids.tolist() == keyframes[max(0, n - 3) : n + 1]
        assert packet.frame_index == i and len(packet) == min(n + 1, 4)
        assert packet.poses.shape == (len(packet), 4, 4) and packet.poses.dtype == torch.float32
        assert packet.images.shape == (len(packet), 48, 64, 3)
        assert packet.depths is None and packet.depth_variances is None
        assert torch.equal(packet.images[-1], torch.from_numpy(room.rgb(i)))
    ids, poses = tracker.trajectory()
    assert ids.tolist() == keyframes and poses.shape == (len(keyframes), 4, 4)
    assert tracker.finish() is None


def test_ground_truth_poses_and_depth_are_exact(room):
    tracker, packets = _run(room, poses="gt", depth="gt", gt_depth_std_m=0.002)
    _, packet = packets[-1]
    for k, i in enumerate(packet.frame_ids.tolist()):
        assert torch.allclose(packet.poses[k].double(), torch.from_numpy(room.poses[i]), atol=1e-6)
        assert torch.equal(packet.depths[k], torch.from_numpy(room.depth(i)))
    assert torch.allclose(packet.depth_variances, torch.full_like(packet.depth_variances, 0.002**2))
    assert not packet.pose_covariances.any()


def test_noisy_pose_covariance_matches_the_drawn_noise():
    noise = PoseNoise(math.radians(2.0), 0.05)
    rng = np.random.default_rng(1)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, -2.0, 0.5]
    xis = []
    for _ in range(2000):
        noisy, xi = noise.perturb(pose, rng)
        recovered = se3_log(torch.from_numpy(noisy @ np.linalg.inv(pose))).numpy()  # left perturbation
        np.testing.assert_allclose(recovered, xi, atol=1e-9)
        xis.append(xi)
    empirical = np.cov(np.array(xis).T)
    reported = noise.covariance
    np.testing.assert_allclose(np.diag(empirical), np.diag(reported), rtol=0.1)
    off = empirical - np.diag(np.diag(empirical))
    assert np.abs(off).max() < 0.1 * np.diag(reported).min() ** 0.5 * np.diag(reported).max() ** 0.5


def test_oracle_reports_the_covariance_of_its_pose_noise(room):
    _, packets = _run(room, poses="noisy", rotation_noise_deg=1.0, translation_noise_m=0.03, depth="none")
    _, packet = packets[-1]
    expected = torch.diag(torch.tensor([math.radians(1.0) ** 2] * 3 + [0.03**2] * 3))
    assert torch.allclose(packet.pose_covariances, expected.expand(len(packet), 6, 6).float())
    xi = se3_log(packet.poses.double() @ torch.linalg.inv(torch.from_numpy(room.poses[packet.frame_ids.numpy()])))
    assert 0 < xi[:, :3].abs().max() < 5 * math.radians(1.0) and 0 < xi[:, 3:].abs().max() < 5 * 0.03


def _noisy_keyframes(room, **config):
    noise = DepthNoise(OracleTrackerConfig(**config))
    draws = [noise.sample(room.depth(i), room.rgb(i), np.random.default_rng(i)) for i in range(0, len(room), 4)]
    truth = np.stack([room.depth(i) for i in range(0, len(room), 4)])
    return draws, truth


def test_exact_error_variance_reflects_the_drawn_error(room):
    draws, truth = _noisy_keyframes(room, variance="exact_error")
    error = np.stack([d.depth for d in draws]) - truth
    variance = np.stack([d.variance for d in draws])
    outlier = np.stack([d.outlier for d in draws])
    flagged = np.stack([d.flagged for d in draws])
    inlier = ~outlier & np.isfinite(variance)
    z = error[inlier] / np.sqrt(variance[inlier])
    assert abs(z.std() - 1.0) < 0.1 and abs(z.mean()) < 0.1
    rho, _ = stats.spearmanr(np.abs(error[inlier]), variance[inlier])
    assert rho > 0.3
    assert 0.04 < outlier.mean() < 0.06
    assert 0.6 < flagged.sum() / outlier.sum() < 0.8
    assert np.allclose(variance[flagged], np.stack([d.sigma for d in draws])[flagged] ** 2 + error[flagged] ** 2, rtol=1e-4)
    unflagged = outlier & ~flagged
    assert np.allclose(variance[unflagged], np.stack([d.sigma for d in draws])[unflagged] ** 2, rtol=1e-4)
    assert np.all(np.abs(error[outlier]) >= 0.2 * truth[outlier] - 1e-4)


def test_model_variance_does_not_depend_on_the_drawn_noise_and_matches_the_error_on_average(room):
    from nerfslam.tracking.oracle import outlier_relative_error_moment

    noise = DepthNoise(OracleTrackerConfig(variance="model"))
    depth, image = room.depth(4), room.rgb(4)
    a, b = (noise.sample(depth, image, np.random.default_rng(seed)) for seed in (1, 2))
    both = np.isfinite(a.variance) & np.isfinite(b.variance)
    assert both.mean() > 0.9 and not np.array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.variance[both], b.variance[both])
    # The model's variance is the expected squared error: over many draws, per pixel class, the mean
    # squared error of every valid pixel (outliers included) matches the mean reported variance.
    draws, truth = _noisy_keyframes(room, variance="model")
    error2 = (np.stack([d.depth for d in draws]) - truth) ** 2
    variance = np.stack([d.variance for d in draws])
    valid = np.isfinite(variance)
    assert error2[valid].mean() == pytest.approx(variance[valid].mean(), rel=0.15)
    assert outlier_relative_error_moment(2.0) == pytest.approx(0.27, abs=0.005)  # Monte Carlo: 0.2701


def test_depth_noise_grows_with_depth_textureless_regions_and_edges():
    noise = DepthNoise(OracleTrackerConfig(texture_gain=2.0, edge_gain=3.0))
    textured = np.random.default_rng(0).uniform(0, 1, (40, 40, 3))
    flat = np.full((40, 40, 3), 0.5)
    near, far = np.full((40, 40), 1.0), np.full((40, 40), 3.0)
    c = noise.config
    assert noise.sigma(far, textured)[20, 20] / noise.sigma(near, textured)[20, 20] == pytest.approx(
        (c.depth_noise_floor_m + 9 * c.depth_noise_quadratic) / (c.depth_noise_floor_m + c.depth_noise_quadratic), rel=1e-3
    )
    assert noise.sigma(near, flat)[20, 20] / noise.sigma(near, textured)[20, 20] == pytest.approx(3.0, rel=0.05)
    step = near.copy()
    step[:, 20:] = 2.0
    edges = noise.near_edges(step)
    assert edges[:, 17:23].all() and not edges[:, :17].any() and not edges[:, 23:].any()
    assert noise.sigma(step, textured)[5, 19] / noise.sigma(near, textured)[5, 19] == pytest.approx(4.0, rel=1e-6)


def test_noise_is_deterministic_by_seed():
    room = BoxRoom(frames=30)
    config = dict(poses="noisy", depth="noisy")
    _, first = _run(room, run_seed=3, **config)
    _, again = _run(room, run_seed=3, **config)
    _, other = _run(room, run_seed=4, **config)
    _, pinned = _run(room, run_seed=4, seed=3, **config)  # the config's seed wins over the run's
    for (_, a), (_, b), (_, c), (_, d) in zip(first, again, other, pinned):
        for field in ("poses", "depths", "depth_variances"):
            assert torch.equal(getattr(a, field), getattr(b, field))
            assert torch.equal(getattr(a, field), getattr(d, field))
    assert not torch.equal(first[-1][1].depths, other[-1][1].depths)
    assert not torch.equal(first[-1][1].poses, other[-1][1].poses)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("poses", "estimated", "tracker.poses"),
        ("depth", "raw", "tracker.depth"),
        ("window", 0, "tracker.window"),
        ("outlier_fraction", 1.5, "tracker.outlier_fraction"),
        ("rotation_noise_deg", -1.0, "tracker.rotation_noise_deg"),
        ("flow_threshold_px", 0.0, "tracker.flow_threshold_px"),
        ("outlier_max_ratio", 1.1, "tracker.outlier_max_ratio"),
        ("seed", -2, "tracker.seed"),
    ],
)
def test_bad_config_values_are_named(room, key, value, message):
    with pytest.raises(ConfigError, match=message):
        OracleTracker(dataclasses.replace(OracleTrackerConfig(), **{key: value}), ground_truth=room)


def test_missing_ground_truth_is_reported(room):
    with pytest.raises(ConfigError, match="ground truth"):
        OracleTracker(OracleTrackerConfig())

    class NoDepth:
        poses = room.poses

        def depth(self, i):
            return None

    tracker = OracleTracker(OracleTrackerConfig(depth="gt"), ground_truth=NoDepth())
    with pytest.raises(ValueError, match="frame 0.*ground-truth depth"):
        tracker.track(room.frame(0).observation())
    tracker = OracleTracker(OracleTrackerConfig(depth="none"), ground_truth=NoDepth())
    assert tracker.track(room.frame(0).observation()) is not None
    with pytest.raises(ValueError, match="frame 1: keyframing needs ground-truth depth"):
        tracker.track(room.frame(1).observation())
    short = OracleTracker(OracleTrackerConfig(), ground_truth=BoxRoom(frames=2))
    with pytest.raises(ValueError, match="frame 5 has no ground-truth pose"):
        short.track(room.frame(5).observation())
