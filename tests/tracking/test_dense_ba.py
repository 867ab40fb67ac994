"""Dense BA: Schur solve vs dense solve, convergence with exact flow, and the tracker end to end."""

import collections
import dataclasses

import numpy as np
import pytest
import torch

from nerfslam.config.registry import build, lookup
from nerfslam.geometry.lie import se3_exp
from nerfslam.tracking.ba_problem import BAOptions, Edges, Gauge, bundle_adjust, linearize, median_residual
from synthetic_ba import BUILT_FOR, dense_hessian, make_problem, planes_sequence


pytestmark = pytest.mark.usefixtures("one_thread")


def test_schur_solve_equals_dense_solve():
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=4, noise_px=0.5, seed=1)
    fixed = torch.tensor([True, False, False, False])
    system, _ = linearize(poses, inv_depth, rays, edges, intr, Gauge.first_fixed(poses, fixed), BAOptions())
    H, g = dense_hessian(system)
    dx = torch.linalg.solve(H, g)
    dx_pose, dx_depth = system.solve()
    d = system.C.shape[0]
    assert torch.allclose(dx_pose.flatten(), dx[:d], rtol=1e-8, atol=1e-10)
    assert torch.allclose(dx_depth.flatten(), dx[d:], rtol=1e-8, atol=1e-10)
    # Damped: the same as the dense solve of the damped system.
    lam, eta = 0.1, 0.5
    H_damped = H.clone()
    H_damped[:d, :d] += torch.diag(lam * H.diagonal()[:d] + lam * 1e-4)
    H_damped[d:, d:] += eta * torch.eye(H.shape[0] - d, dtype=H.dtype)
    dx = torch.linalg.solve(H_damped, g)
    dx_pose, dx_depth = system.solve(pose_damping=lam, depth_damping=eta)
    assert torch.allclose(torch.cat([dx_pose.flatten(), dx_depth.flatten()]), dx, rtol=1e-8, atol=1e-10)


def test_gradient_is_minus_cost_derivative():
    """``g`` is the negative gradient of the cost along each pose twist (finite differences)."""
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3, noise_px=0.5, seed=2)
    fixed = torch.tensor([True, False, False])
    gauge = Gauge(fixed, None, 0.0)
    options = BAOptions(huber_px=100.0)
    system, _ = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
    eps = 1e-6

    def cost_at(step: torch.Tensor) -> float:
        moved = poses.clone()
        moved[1] = se3_exp(step) @ poses[1]
        return linearize(moved, inv_depth, rays, edges, intr, gauge, options)[1]

    for k in range(6):
        step = torch.zeros(6, dtype=torch.float64)
        step[k] = eps
        derivative = (cost_at(step) - cost_at(-step)) / (2 * eps)
        assert derivative == pytest.approx(-float(system.g_pose[k]), rel=1e-5, abs=1e-8)


def twisted(poses: torch.Tensor, index: int, r: int, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``poses`` with pose ``index`` moved by ``+eps`` and by ``-eps`` along left twist component ``r``."""
    step = torch.zeros(6, dtype=torch.float64)
    step[r] = eps
    plus, minus = poses.clone(), poses.clone()
    plus[index] = se3_exp(step) @ poses[index]
    minus[index] = se3_exp(-step) @ poses[index]
    return plus, minus


def test_depth_jacobian_blocks_match_finite_differences_of_the_cost():
    """g_depth is minus the cost's derivative in each inverse depth; at zero residual (exact flow)
    the Gauss-Newton P and E are the cost's exact second derivatives: d2/drho2 and d2/(drho dxi)."""
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3, noise_px=0.0, seed=5)
    fixed = torch.tensor([True, False, False])
    gauge = Gauge(fixed, None, 0.0)
    options = BAOptions(huber_px=1e6, depth_prior=0.0)
    noisy = make_problem(keyframes=3, noise_px=0.5, seed=5)[3]
    system, _ = linearize(poses, inv_depth, rays, noisy, intr, gauge, options)
    exact, _ = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
    eps = 1e-5
    informed = torch.nonzero(exact.p > 1e-3)
    picks = informed[torch.randperm(len(informed), generator=torch.Generator().manual_seed(0))[:6]]

    def cost(depths, targets, moved=poses):
        return linearize(moved, depths, rays, targets, intr, gauge, options)[1]

    def nudged(a, k, delta):
        depths = inv_depth.clone()
        depths[a, k] += delta
        return depths

    for a, k in picks.tolist():
        first = (cost(nudged(a, k, eps), noisy) - cost(nudged(a, k, -eps), noisy)) / (2 * eps)
        assert first == pytest.approx(-float(system.g_depth[a, k]), rel=1e-5, abs=1e-8)
        second = (cost(nudged(a, k, eps), edges) - 2 * cost(inv_depth, edges) + cost(nudged(a, k, -eps), edges)) / eps**2
        assert second == pytest.approx(float(exact.p[a, k]), rel=1e-3)
        # E: the derivative of -g_depth[a, k] along each twist of each free pose, at zero residual
        for q, pose_index in enumerate((1, 2)):
            match = (exact.block_depth == a) & (exact.block_pose == q)
            block = exact.blocks[match][0, k] if match.any() else torch.zeros(6, dtype=torch.float64)
            for r in range(6):
                plus, minus = twisted(poses, pose_index, r, eps)
                g_plus = linearize(plus, inv_depth, rays, edges, intr, gauge, options)[0].g_depth[a, k]
                g_minus = linearize(minus, inv_depth, rays, edges, intr, gauge, options)[0].g_depth[a, k]
                assert float(-(g_plus - g_minus) / (2 * eps)) == pytest.approx(float(block[r]), rel=1e-3, abs=1e-6)


def test_pose_block_is_the_cost_hessian_at_zero_residual():
    """At zero residual (exact flow) the Gauss-Newton C is the cost's exact second derivative in the
    free poses' twists: column ``6 q + r`` is minus the derivative of ``g_pose`` along twist ``r`` of
    free pose ``q`` (central differences), off-diagonal pose pairs included."""
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3, noise_px=0.0, seed=6)
    gauge = Gauge(torch.tensor([True, False, False]), None, 0.0)
    options = BAOptions(huber_px=1e6, depth_prior=0.0)
    system, _ = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
    eps = 1e-6
    for q, pose_index in enumerate((1, 2)):
        for r in range(6):
            plus, minus = twisted(poses, pose_index, r, eps)
            g_plus = linearize(plus, inv_depth, rays, edges, intr, gauge, options)[0].g_pose
            g_minus = linearize(minus, inv_depth, rays, edges, intr, gauge, options)[0].g_pose
            column = -(g_plus - g_minus) / (2 * eps)
            assert torch.allclose(column, system.C[:, 6 * q + r], rtol=1e-4, atol=1e-6 * float(system.C.abs().max()))


@pytest.mark.parametrize("noise_px", [0.3, 1.0])
def test_variance_factor_recovers_the_flow_noise_the_weights_did_not_assume(noise_px):
    """Targets with noise of variance ``noise_px^2 / weight`` (the weights right up to a level the BA
    does not know): after the BA, the factor estimates ``noise_px^2``; it must count the depths
    and poses the residuals fitted (about a third of the components here), or it comes out low."""
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=4, seed=2)
    gen = torch.Generator().manual_seed(1)
    sigma = noise_px / edges.weights.clamp_min(1e-12).sqrt()
    noisy = Edges(edges.ii, edges.jj, edges.targets + sigma[..., None] * torch.randn(edges.targets.shape, generator=gen, dtype=torch.float64),
                  edges.weights)
    fixed = torch.tensor([True, False, False, False])
    gauge = Gauge(fixed, (0, 3), float((poses[3, :3, 3] - poses[0, :3, 3]).norm()))
    options = BAOptions(huber_px=1e6, depth_prior=1e-8)
    result = bundle_adjust(poses, inv_depth, rays, noisy, intr, gauge, options, iterations=20)
    factor = result.system.variance_factor  # linearised at the result
    assert factor == pytest.approx(noise_px**2, rel=0.12)


def test_bundle_adjustment_recovers_poses_and_depths():
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=4, seed=3)
    gen = torch.Generator().manual_seed(0)
    start = poses.clone()
    for k in range(1, 4):
        start[k] = se3_exp(0.02 * torch.randn(6, generator=gen, dtype=torch.float64)) @ poses[k]
    start_depth = inv_depth * (1 + 0.1 * torch.randn(inv_depth.shape, generator=gen, dtype=torch.float64))
    fixed = torch.tensor([True, False, False, False])
    # Gauge: the true first pose and the true distance to the last pin what a monocular BA cannot see.
    gauge = Gauge(fixed, (0, 3), float((poses[3, :3, 3] - poses[0, :3, 3]).norm()))
    result = bundle_adjust(start, start_depth, rays, edges, intr, gauge, BAOptions(), iterations=10)
    assert result.costs[-1] < 1e-10 * result.costs[0]
    assert torch.allclose(result.poses, poses, atol=1e-6)
    observed = result.system.p > BAOptions().depth_prior  # pixels with a non-zero-weight target
    assert float(observed.float().mean()) > 0.9
    assert torch.allclose(result.inv_depth[observed], inv_depth[observed], atol=1e-6)
    # An unobserved pixel is held by the prior alone: it keeps its start value.
    assert torch.equal(result.inv_depth[~observed], start_depth[~observed])


def test_motion_only_keeps_depths():
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3, seed=4)
    start = poses.clone()
    start[2] = se3_exp(torch.tensor([0.01, -0.02, 0.0, 0.03, 0.0, -0.02], dtype=torch.float64)) @ poses[2]
    fixed = torch.tensor([True, True, False])
    result = bundle_adjust(start, inv_depth, rays, edges, intr, Gauge(fixed, None, 0.0), BAOptions(), 6, poses_only=True)
    assert torch.equal(result.inv_depth, inv_depth)
    assert torch.allclose(result.poses, poses, atol=1e-6)


@pytest.mark.parametrize("moved_share, expected_px", [(0.0, 0.0), (0.3, 0.0), (0.7, 1.5), (1.0, 1.5)])
def test_median_residual_is_the_confidence_weighted_median_of_the_flow_errors(moved_share, expected_px):
    """Exact targets, then a share of the observed weight (whole edges, so the shares are exact)
    moved 1.5 px: the weighted median is 0 until that share passes half, 1.5 px after."""
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3, seed=1)
    assert median_residual(poses, inv_depth, rays, edges, intr) == pytest.approx(0.0, abs=1e-9)
    weights = edges.weights.clone()
    weights[:] = weights[0:1]  # every edge observes the same pixels with the same weights
    moved = round(moved_share * len(weights))
    targets = edges.targets.clone()
    targets[:moved, :, 0] += 1.5
    value = median_residual(poses, inv_depth, rays, Edges(edges.ii, edges.jj, targets, weights), intr)
    assert value == pytest.approx(expected_px, abs=1e-6)


# ---------------------------------------------------------------------------------- the tracker
class _Forbidden:
    """Ground truth a real tracker must not touch: any attribute access fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"the dense BA tracker read ground_truth.{name}")


@pytest.fixture(scope="module")
def short_sequence():
    """30 frames at 320x240 of a camera sliding in front of textured planes (an 80 x 60 BA grid: on
    40 x 30 the two-view start's subsets are too small to agree, and it waits for frame 17)."""
    return planes_sequence(frames=30, width=320, height=240)


@pytest.fixture(scope="module")
def tracked(short_sequence):
    intrinsics, frames = short_sequence
    entry = lookup("tracker", "dense_ba")
    config = entry.config_cls(window=4)
    tracker = build("tracker", config, intrinsics=intrinsics, ground_truth=_Forbidden(), covariance=None, seed=0, device="cpu")
    packets = [p for p in (tracker.track(f.observation()) for f in frames) if p is not None]
    return tracker, packets, tracker.finish()


def test_tracker_packets_are_finite_and_shaped(short_sequence, tracked):
    intrinsics, frames = short_sequence
    tracker, packets, final = tracked
    assert len(packets) >= 3 and final is not None
    # The window packets hold 2..window keyframes; the last (global BA, the default) holds every one.
    assert torch.equal(final.frame_ids, torch.unique(torch.cat([p.frame_ids for p in packets])))
    for packet in packets + [final]:
        k = len(packet)
        assert 2 <= k <= 4 or packet is final
        assert packet.images.shape == (k, intrinsics.height, intrinsics.width, 3)
        assert packet.depths.shape == packet.depth_variances.shape == (k, intrinsics.height, intrinsics.width)
        for tensor in (packet.poses, packet.pose_covariances, packet.depths, packet.depth_variances):
            assert tensor.dtype == torch.float32 and bool(torch.isfinite(tensor).all())
        valid = packet.depths > 0  # 0 marks depths the BA did not measure
        assert float(valid.float().mean()) > 0.9
        assert bool((packet.depth_variances[valid] > 0).all())
        # Gauge: the oldest keyframes of the window are fixed (all but two, at most fixed_keyframes);
        # the others have SPD covariances.
        fixed = max(1, min(tracker.config.fixed_keyframes, k - 2))
        assert torch.equal(packet.pose_covariances[:fixed], torch.zeros(fixed, 6, 6))
        cov = packet.pose_covariances[fixed:].double()
        assert torch.allclose(cov, cov.transpose(1, 2), rtol=1e-4, atol=1e-12)
        assert bool((torch.linalg.eigvalsh(cov) > 0).all())
        assert bool((packet.frame_ids[1:] > packet.frame_ids[:-1]).all())
        assert torch.equal(packet.images[-1], torch.from_numpy(frames[int(packet.frame_ids[-1])].rgb))
    assert [p.frame_index for p in packets] == sorted({int(p.frame_ids[-1]) for p in packets})


def test_fixed_keyframes_keep_their_poses_from_the_packet_before(tracked):
    """A pose the BA holds fixed is the one the previous packet sent for that keyframe, bit for bit;
    the free ones move."""
    tracker, packets, _ = tracked
    moved = 0
    for before, after in zip(packets, packets[1:]):
        fixed = max(1, min(tracker.config.fixed_keyframes, len(after) - 2))
        previous = {int(i): pose for i, pose in zip(before.frame_ids, before.poses)}
        for k, index in enumerate(after.frame_ids.tolist()):
            if k < fixed:
                assert torch.equal(after.poses[k], previous[index])
            elif index in previous:
                moved += int(not torch.equal(after.poses[k], previous[index]))
    assert moved > 0


def test_tracker_follows_the_camera(short_sequence, tracked):
    """Keyframe positions match ground truth after Sim(3) alignment to 2 % of the path."""
    from nerfslam.eval.metrics import ate_rmse, trajectory_length

    _, frames = short_sequence
    tracker, packets, _ = tracked
    ids, poses = tracker.trajectory()
    assert len(ids) > 4 and int(ids[0]) == 0  # keyframes that left the window stay in the trajectory
    gt = torch.from_numpy(np.stack([frames[int(i)].c2w[:3, 3] for i in ids]))
    rmse, _ = ate_rmse(poses[:, :3, 3], gt)
    assert rmse < 0.02 * trajectory_length(gt)


def test_a_still_camera_ends_without_a_start_and_says_why(short_sequence, caplog):
    """The same image over and over never moves the flow: no keyframe, and finish() logs the
    frame count and the largest flow seen against keyframe_flow_px."""
    intrinsics, frames = short_sequence
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(), intrinsics=intrinsics)
    still = frames[0].observation()
    assert all(tracker.track(still) is None for _ in range(6))
    with caplog.at_level("WARNING", logger="nerfslam.tracking.dense_ba"):
        assert tracker.finish() is None
    assert "no start in 6 frames" in caplog.text and "largest mean flow from the first frame was 0.00 px" in caplog.text


def test_a_clip_too_slow_for_a_keyframe_reports_its_largest_flow(short_sequence, caplog):
    """Below keyframe_flow_px every frame is dropped, and the log gives the largest of their mean
    flows from the first frame: how far the clip was from a keyframe."""
    intrinsics, frames = short_sequence
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(keyframe_flow_px=1e3), intrinsics=intrinsics)
    observations = [f.observation() for f in frames[:6]]
    assert all(tracker.track(o) is None for o in observations)
    first = tracker.flow.prepare(observations[0].rgb)
    flows = [np.linalg.norm(tracker.flow.forward(first, tracker.flow.prepare(o.rgb)), axis=-1).mean() for o in observations[1:]]
    with caplog.at_level("WARNING", logger="nerfslam.tracking.dense_ba"):
        tracker.finish()
    assert max(flows) > 1.0 and f"was {max(flows):.2f} px" in caplog.text


def test_tracker_rejects_other_intrinsics(short_sequence):
    intrinsics, frames = short_sequence
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(), intrinsics=intrinsics.scaled(80, 60))
    with pytest.raises(ValueError, match="frame 0"):
        tracker.track(frames[0].observation())


def test_yaml_config_is_the_defaults():
    """conf/tracker/dense_ba.yaml documents the defaults: it must validate to the dataclass defaults."""
    from pathlib import Path

    from nerfslam.config.load import read_tree
    from nerfslam.config.validate import build_dataclass

    path = Path(__file__).parents[2] / "conf" / "tracker" / "dense_ba.yaml"
    data, origins = read_tree(path)
    config_cls = lookup("tracker", "dense_ba").config_cls
    assert build_dataclass(config_cls, data, "tracker.", origins) == config_cls()


def test_tracker_waits_without_motion(short_sequence):
    """A camera that does not move makes no keyframe beyond the first and no packet."""
    intrinsics, frames = short_sequence
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(), intrinsics=intrinsics)
    still = frames[0].observation()
    assert all(tracker.track(dataclasses.replace(still, index=i)) is None for i in range(4))
    assert tracker.finish() is None
    ids, poses = tracker.trajectory()
    assert ids.shape == (0,) and poses.shape == (0, 4, 4)


def test_tracker_is_deterministic(short_sequence):
    """Same frames, same seed: the same trajectory, bit for bit."""
    intrinsics, frames = short_sequence
    config = lookup("tracker", "dense_ba").config_cls()
    runs = []
    for _ in range(2):
        tracker = build("tracker", config, intrinsics=intrinsics, seed=3)
        for frame in frames[:12]:
            tracker.track(frame.observation())
        runs.append(tracker.trajectory())
    assert len(runs[0][0]) >= 2
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


def test_flow_information_is_the_bundle_adjustment_depth_information():
    """The two-view start's test of which triangulated depths the flow measures uses the same
    information ``w |d pi / d rho|^2`` the BA's depth block holds for that edge."""
    from nerfslam.geometry.lie import se3_inverse
    from nerfslam.tracking.ba_problem import Edges

    poses, inv_depth, rays, edges, intr = make_problem(keyframes=2, seed=4)
    one_edge = edges.ii == 0
    edges = Edges(edges.ii[one_edge], edges.jj[one_edge], edges.targets[one_edge], edges.weights[one_edge])
    options = BAOptions()
    system, _ = linearize(poses, inv_depth, rays, edges, intr, Gauge.first_fixed(poses, torch.tensor([True, False])), options)
    config = lookup("tracker", "dense_ba").config_cls(ba_downsample=1)
    tracker = build("tracker", config, intrinsics=intr)
    world_to_b = se3_inverse(poses[1]).numpy()
    conf = (edges.weights[0] * config.flow_noise_px**2).numpy().reshape(intr.height, intr.width)
    info = tracker._flow_information(conf, inv_depth[0].numpy().reshape(intr.height, intr.width), world_to_b[:3, :3], world_to_b[:3, 3])
    assert np.allclose(info.reshape(-1), (system.p[0] - options.depth_prior).numpy(), rtol=1e-5, atol=1e-9)
    assert (info.reshape(-1)[edges.weights[0].numpy() == 0] == 0).all() and info.max() > 1.0


def test_predicted_flow_is_the_projection_of_the_depths():
    """The flow a seeded edge starts from is where the source's pixels land in the target at their
    inverse depths and the current poses (the exact targets of :func:`make_problem`)."""
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3, seed=5)
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(ba_downsample=1), intrinsics=intr)
    tracker.poses, tracker.inv_depth = poses, inv_depth.float()
    grid = torch.from_numpy(tracker._grid.reshape(-1, 2)).double()
    for source, target in ((0, 2), (2, 1)):
        edge = int(((edges.ii == source) & (edges.jj == target)).nonzero())
        predicted = torch.from_numpy(tracker._predicted_flow(source, target).reshape(-1, 2)).double()
        torch.testing.assert_close(predicted, edges.targets[edge] - grid, rtol=0, atol=1e-4)


@pytest.mark.parametrize("neighbors, seeded", [(1, 1), (1, 2), (2, 1)])
def test_window_keyframes_are_linked_to_neighbors_and_seeded_neighbors(short_sequence, neighbors, seeded):
    """Every window keyframe has edges, both ways, to exactly its ``neighbors + seeded_neighbors``
    predecessors in the window (fewer at the window's start), and no others in the window (the
    global BA keeps those to keyframes that left it)."""
    intrinsics, frames = short_sequence
    config = lookup("tracker", "dense_ba").config_cls(window=5, neighbors=neighbors, seeded_neighbors=seeded)
    tracker = build("tracker", config, intrinsics=intrinsics, seed=0)
    for frame in frames:
        tracker.track(frame.observation())
    ids = [kf.frame_id for kf in tracker.keyframes]
    assert len(ids) == 5
    expected = {(ids[a], ids[b]) for b in range(5) for a in range(max(0, b - neighbors - seeded), b)}
    in_window = {(a, b) for a, b in tracker.edges if a in ids and b in ids}
    assert in_window == expected | {(b, a) for a, b in expected}


def test_unmeasured_pixels_start_at_the_median_depth(short_sequence):
    """An untextured band gives DIS flow but no confidence: its triangulated depths are no
    measurement, so the first keyframe's inverse depths there start (and stay) at the median, 1."""
    intrinsics, frames = short_sequence
    band = intrinsics.height // 4
    blank = []
    for frame in frames:
        rgb = frame.rgb.copy()
        rgb[:band] = 0.5
        blank.append(dataclasses.replace(frame.observation(), rgb=rgb))
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(), intrinsics=intrinsics)
    for frame in blank:
        if tracker.track(frame) is not None:
            break
    h, w = tracker.ba_intrinsics.height, tracker.ba_intrinsics.width
    rho = tracker.inv_depth[0].view(h, w)
    inner = rho[1 : band // tracker.config.ba_downsample - 2, 2:-2]  # clear of the texture's blur
    assert inner.numel() > 20
    assert torch.allclose(inner, torch.ones_like(inner), atol=1e-3)


@pytest.mark.parametrize("override", ["tracker.window=1", "tracker.init_subsets=-1", "tracker.init_min_consistent=1.5",
                                      "tracker.fixed_keyframes=0", "tracker.fill_smoothness=-1",
                                      "tracker.loop_min_overlap=0", "tracker.loop_edges=-1",
                                      "tracker.lost_max_residual_px=-1", "tracker.global_ba_max_gb=-1"])
def test_bad_tracker_settings_fail_when_the_config_loads(override):
    """Before any run starts (so --dry-run catches them), naming the key."""
    from pathlib import Path

    from nerfslam.config.errors import ConfigError
    from nerfslam.config.sweep import load_experiment

    with pytest.raises(ConfigError, match=override.split("=")[0].replace(".", r"\.")):
        load_experiment(Path(__file__).parents[2] / "conf" / "slam.yaml", [override])


def test_known_poses_give_metric_depths_on_those_poses(short_sequence):
    """The diagnostic mode: handed the ground-truth poses, the tracker keeps them (no start, no
    motion-only BA, every pose fixed) and its depths come out in metres, without any scale."""
    intrinsics, frames = short_sequence
    truth = np.stack([f.c2w for f in frames])
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(window=4), intrinsics=intrinsics, seed=0,
                    known_poses=truth)
    packets = [p for p in (tracker.track(f.observation()) for f in frames) if p is not None] + [tracker.finish()]
    assert len(packets) > 5 and int(packets[0].frame_ids[1]) == 1  # no wait for a two-view start
    for packet in packets:
        assert torch.allclose(packet.poses.double(), torch.from_numpy(truth[packet.frame_ids.numpy()]), atol=1e-6)
        assert torch.equal(packet.pose_covariances, torch.zeros_like(packet.pose_covariances))
    for depth, index in zip(packets[-1].depths.numpy(), packets[-1].frame_ids.tolist()):
        valid = depth > 0
        relative = np.abs(depth[valid] - frames[index].depth[valid]) / frames[index].depth[valid]
        assert valid.mean() > 0.9 and np.median(relative) < 0.02 and relative.mean() < 0.05
    # frames 1, 2 and 3 all become keyframes: the fourth finds no pose to take
    short = build("tracker", lookup("tracker", "dense_ba").config_cls(window=4), intrinsics=intrinsics, known_poses=truth[:3])
    with pytest.raises(ValueError, match="frame 3: known_poses has no pose"):
        for frame in frames[:4]:
            short.track(frame.observation())


def test_fill_converts_depths_to_inverse_depths_and_back(short_sequence):
    """The tracker's fill step on a hand-made window: a row of a flat keyframe measured at its ends,
    z = 1 and 2 with depth variance 1e-2, and a weak smoothness.  The unmeasured middle pixel gets
    the mean of the ends' inverse depths, 0.75, so z = 1/0.75, and the depth variance var(rho) / rho^4
    of the inverse depths' mixture: 0.5 (1e-2 / 1) + 0.5 (1e-2 / 16) + 0.25^2.  The ends keep theirs."""
    import types

    intrinsics, _ = short_sequence
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(fill_smoothness=1e-6), intrinsics=intrinsics)
    tracker.keyframes = [types.SimpleNamespace(image=torch.full((8, 72, 3), 0.5), grey=None)]
    depth = torch.ones(1, 1, 9)
    depth[0, 0, 4:] = 2.0
    variance = torch.full((1, 1, 9), torch.inf)
    variance[0, 0, [0, 8]] = 1e-2
    z, var = tracker._filled(depth, variance)
    assert z.dtype == var.dtype == torch.float32 and z.shape == var.shape == (1, 1, 9)
    mixture = 0.5 * 1e-2 + 0.5 * 1e-2 / 16 + 0.25**2
    torch.testing.assert_close(z[0, 0, [0, 4, 8]], torch.tensor([1.0, 1 / 0.75, 2.0]), rtol=1e-4, atol=0)
    torch.testing.assert_close(var[0, 0, [0, 4, 8]], torch.tensor([1e-2, mixture / 0.75**4, 1e-2]), rtol=1e-3, atol=0)


@pytest.mark.parametrize("min_overlap", [0.5, 1.0])
def test_global_ba_sends_every_keyframe_with_loop_edges_a_window_apart(short_sequence, min_overlap):
    """With global_ba the window packets are those without it, bit for bit, and the last packet holds
    every keyframe, with the poses the trajectory reports.  The edges finish() adds go from each
    keyframe to at most loop_edges keyframes at least a window before it, each of which sees at
    least min_overlap of its pixels (at 1.0 none does on this sliding camera); with them the
    trajectory is closer to the truth than the window BA's (with the half-resolution flow and RANSAC
    start this sequence was built for: with full-resolution flow the window BA's ATE on it is
    already 0.25 cm, and the global BA's is within 3 % of it)."""
    from nerfslam.eval.metrics import ate_rmse, trajectory_length

    intrinsics, frames = short_sequence
    gt = lambda ids: torch.from_numpy(np.stack([frames[int(i)].c2w[:3, 3] for i in ids]))
    runs = {}
    for global_ba in (False, True):
        config = lookup("tracker", "dense_ba").config_cls(window=4, global_ba=global_ba, loop_edges=1, loop_min_overlap=min_overlap,
                                                          **BUILT_FOR)
        tracker = build("tracker", config, intrinsics=intrinsics, seed=0)
        windowed = [p for p in (tracker.track(f.observation()) for f in frames) if p is not None]
        edges_before = set(tracker.edges)
        final = tracker.finish()
        ids, poses = tracker.trajectory()
        runs[global_ba] = (tracker, windowed, edges_before, final, ids, ate_rmse(poses[:, :3, 3], gt(ids))[0])
    window_run, global_run = runs[False], runs[True]
    for a, b in zip(window_run[1], global_run[1], strict=True):
        assert torch.equal(a.poses, b.poses) and torch.equal(a.depths, b.depths)
    tracker, windowed, edges_before, final, ids, ate = global_run
    assert torch.equal(final.frame_ids, ids) and len(ids) > 2 * tracker.config.window
    assert torch.equal(ids, window_run[4]) and max(len(p) for p in windowed) == tracker.config.window
    index = {int(i): k for k, i in enumerate(ids)}
    loops = [(index[a], index[b]) for a, b in set(tracker.edges) - edges_before if index[a] < index[b]]
    assert len(set(tracker.edges) - edges_before) == 2 * len(loops)  # both ways
    assert all(b - a >= tracker.config.window for a, b in loops)
    assert max(collections.Counter(b for _, b in loops).values(), default=0) <= tracker.config.loop_edges
    assert ate < 0.02 * trajectory_length(gt(ids))
    if min_overlap == 1.0:
        assert not loops
        return
    assert loops and ate < 0.9 * window_run[5]
    h, w = tracker.ba_intrinsics.height, tracker.ba_intrinsics.width
    for a, b in loops:
        proj = tracker._projection(b, [a])
        u, v = proj.uv[0]
        inside = proj.valid[0] & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
        # (chosen before the global BA moved the poses; after it, still most of the pixels)
        assert float(inside.float().mean()) > 0.4


@pytest.mark.parametrize("size, grid", [((320, 240), (80, 60)), ((640, 480), (160, 120)), ((1200, 680), (160, 90)),
                                        ((2400, 1360), (160, 90)), ((160, 120), (80, 60)),
                                        ((100, 75), (100, 75))])
def test_the_ba_grid_stops_growing_at_half_the_flow_resolution(size, grid):
    """The BA grid is a quarter of the image, but the image counts at most twice the flow's size
    (320 wide at most): past 640 wide, a sharper camera costs the BA nothing more.  Below 320 wide
    the factor gives way so that the grid stays 80 wide (ba_min_width), the grid the flow
    thresholds in BA pixels were set on, or the image's own width."""
    from nerfslam.geometry.camera import Intrinsics
    from nerfslam.tracking.dense_ba import DenseBAConfig, DenseBATracker

    width, height = size
    tracker = DenseBATracker(DenseBAConfig(), Intrinsics(0.9 * width, 0.9 * width, width / 2, height / 2, width, height))
    assert (tracker.ba_intrinsics.width, tracker.ba_intrinsics.height) == grid
    assert tracker.rays.shape == (grid[0] * grid[1], 3)


def test_the_ba_grid_floor_is_a_setting():
    from nerfslam.geometry.camera import Intrinsics
    from nerfslam.tracking.dense_ba import DenseBAConfig, DenseBATracker

    tracker = DenseBATracker(DenseBAConfig(ba_min_width=40), Intrinsics(144.0, 144.0, 80.0, 60.0, 160, 120))
    assert (tracker.ba_intrinsics.width, tracker.ba_intrinsics.height) == (40, 30)


def test_a_global_ba_beyond_its_memory_budget_ends_with_the_window_ba(short_sequence, caplog):
    """An end BA that would not fit global_ba_max_gb is not attempted: the sequence ends as with
    global_ba off, bit for bit, and the log says why; a budget it fits runs it over every keyframe."""
    from nerfslam.tracking.dense_ba import END_BYTES_PER_EDGE_PIXEL

    intrinsics, frames = short_sequence
    finals = {}
    for name, overrides in (("off", dict(global_ba=False)), ("over budget", dict(global_ba_max_gb=1e-6)),
                            ("within budget", dict(global_ba_max_gb=1.0))):
        config = lookup("tracker", "dense_ba").config_cls(window=4, **overrides)
        tracker = build("tracker", config, intrinsics=intrinsics, seed=0)
        for frame in frames:
            tracker.track(frame.observation())
        with caplog.at_level("WARNING", logger="nerfslam.tracking.dense_ba"):
            caplog.clear()
            finals[name] = (tracker.finish(), tracker.trajectory(), caplog.text)
    (off, off_trajectory, _), (skipped, skipped_trajectory, log_text) = finals["off"], finals["over budget"]
    assert torch.equal(off.poses, skipped.poses) and torch.equal(off.depths, skipped.depths)
    assert all(torch.equal(a, b) for a, b in zip(off_trajectory, skipped_trajectory))
    assert "no BA over all" in log_text and "tracker.global_ba_max_gb" in log_text
    within, (ids, _), log_text = finals["within budget"]
    assert "no BA over all" not in log_text and torch.equal(within.frame_ids, ids) and len(ids) > 4
    assert END_BYTES_PER_EDGE_PIXEL * len(tracker.edges) * tracker.rays.shape[0] < 2**30


def test_the_system_built_in_chunks_of_edges_is_the_system_built_at_once(monkeypatch):
    """linearize and total_cost go through a long clip's edges in chunks: the same normal equations,
    variance factor and cost, to float rounding, with one edge per chunk as with all at once."""
    from nerfslam.tracking import ba_problem

    poses, inv_depth, rays, edges, intr = make_problem(keyframes=4, seed=3)
    inv_depth = inv_depth * (1.0 + 0.05 * torch.randn(inv_depth.shape, generator=torch.Generator().manual_seed(0)))
    gauge = Gauge.first_fixed(poses, torch.tensor([True, False, False, False]))
    options = BAOptions()
    whole, whole_cost = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
    whole_total = ba_problem.total_cost(poses, inv_depth, rays, edges, intr, gauge, options)
    monkeypatch.setattr(ba_problem, "EDGE_PIXELS_PER_CHUNK", 1)
    assert len(ba_problem.edge_chunks(len(edges), inv_depth.shape[1])) == len(edges) > 1
    chunked, chunked_cost = linearize(poses, inv_depth, rays, edges, intr, gauge, options)
    for name in ("C", "p", "g_pose", "g_depth", "block_depth", "block_pose", "blocks"):
        torch.testing.assert_close(getattr(chunked, name), getattr(whole, name), rtol=1e-6, atol=1e-9, msg=name)
    assert chunked.variance_factor == pytest.approx(whole.variance_factor, rel=1e-9)
    assert chunked_cost == pytest.approx(whole_cost, rel=1e-9)
    assert ba_problem.total_cost(poses, inv_depth, rays, edges, intr, gauge, options) == pytest.approx(whole_total, rel=1e-9)
    assert whole_cost > 0 and whole.g_depth.abs().max() > 0  # off the solution: the right-hand side is compared too
