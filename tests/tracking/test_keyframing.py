"""Induced optical flow, keyframe decisions and the active window."""

import math

import numpy as np
import pytest
import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.geometry.lie import se3_exp
from nerfslam.tracking.keyframing import KeyframeSelector, induced_flow, mean_flow_magnitude
from nerfslam.tracking.window import ActiveWindow, WindowKeyframe

INTR = Intrinsics(40.0, 42.0, 15.5, 11.0, 32, 24)


def _reference_flow(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Pixel by pixel: back-project with K^-1, transform, project with K."""
    h, w = depth.shape
    flow = np.zeros((h, w, 2))
    for v in range(h):
        for u in range(w):
            p = depth[v, u] * np.linalg.solve(K, [u, v, 1.0])
            q = K @ (T[:3, :3] @ p + T[:3, 3])
            flow[v, u] = q[:2] / q[2] - [u, v]
    return flow


def test_flow_of_sideways_translation_is_focal_times_baseline_over_depth():
    depth = torch.full((24, 32), 2.0)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = 0.1
    flow, valid = induced_flow(depth, INTR, T)
    assert valid.all()
    assert torch.allclose(flow[..., 0], torch.full((24, 32), 40.0 * 0.1 / 2.0, dtype=torch.float64))
    assert torch.allclose(flow[..., 1], torch.zeros(24, 32, dtype=torch.float64))
    assert mean_flow_magnitude(flow, valid) == pytest.approx(2.0)


def test_flow_matches_pixelwise_projection_and_rotation_flow_ignores_depth():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (24, 32))
    T = se3_exp(torch.tensor([0.03, -0.05, 0.02, 0.1, -0.05, 0.08], dtype=torch.float64))
    flow, valid = induced_flow(torch.from_numpy(depth), INTR, T)
    assert valid.all()
    np.testing.assert_allclose(flow.numpy(), _reference_flow(depth, INTR.K, T.numpy()), atol=1e-9)
    rotation = se3_exp(torch.tensor([0.02, 0.04, -0.01, 0.0, 0.0, 0.0], dtype=torch.float64))
    near, _ = induced_flow(torch.full((24, 32), 0.5), INTR, rotation)
    far, _ = induced_flow(torch.full((24, 32), 7.0), INTR, rotation)
    assert torch.allclose(near, far, atol=1e-9)


def test_invalid_depth_and_points_behind_the_target_do_not_count():
    depth = torch.full((24, 32), 1.0)
    depth[:, :10] = 0.0
    depth[:, 10:12] = float("nan")
    flow, valid = induced_flow(depth, INTR, torch.eye(4))
    assert int(valid.sum()) == 24 * 20
    behind = torch.eye(4, dtype=torch.float64)
    behind[2, 3] = -2.0  # the target camera is 2 m in front of every point
    flow, valid = induced_flow(torch.full((24, 32), 1.0), INTR, behind)
    assert not valid.any()
    assert mean_flow_magnitude(flow, valid) == math.inf


def test_selector_takes_first_frame_then_frames_beyond_the_threshold():
    selector = KeyframeSelector(2.5)
    assert not selector.needs_flow()
    assert selector.decide(0, None)
    assert selector.needs_flow()
    assert not selector.decide(1, 2.5)  # strictly above the threshold
    assert selector.last_keyframe == 0
    assert selector.decide(2, 2.6)
    assert selector.last_keyframe == 2
    with pytest.raises(ValueError, match="frame 3"):
        selector.decide(3, None)
    with pytest.raises(ValueError, match="positive"):
        KeyframeSelector(0.0)


def _keyframe(i: int, depth: bool = True) -> WindowKeyframe:
    return WindowKeyframe(
        frame_id=i,
        pose=torch.eye(4),
        pose_covariance=torch.eye(6) * i,
        image=torch.full((24, 32, 3), i / 10),
        depth=torch.full((24, 32), float(i)) if depth else None,
        depth_variance=torch.ones(24, 32) if depth else None,
    )


def test_window_keeps_the_last_keyframes_and_packs_them_in_order():
    window = ActiveWindow(3)
    evicted = [window.add(_keyframe(i)) for i in range(5)]
    assert [e.frame_id if e else None for e in evicted] == [None, None, None, 0, 1]
    packet = window.packet(INTR, frame_index=4)
    assert packet.frame_ids.tolist() == [2, 3, 4]
    assert packet.depths.shape == (3, 24, 32) and packet.images.dtype == torch.float32
    assert packet.depths[:, 0, 0].tolist() == [2.0, 3.0, 4.0]
    assert torch.equal(packet.pose_covariances[1], torch.eye(6) * 3)
    no_depth = ActiveWindow(2)
    no_depth.add(_keyframe(0, depth=False))
    assert no_depth.packet(INTR, 0).depths is None
    with pytest.raises(ValueError, match="not newer"):
        window.add(_keyframe(4))
    with pytest.raises(ValueError, match="mixes"):
        no_depth.add(_keyframe(1))
        no_depth.packet(INTR, 1)
    with pytest.raises(ValueError, match="at least 1"):
        ActiveWindow(0)
