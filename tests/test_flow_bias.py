"""experiments/flow_bias.py: the parallax error of a flow against the one the ground truth predicts."""

import experiment_script
import numpy as np
import pytest

from nerfslam.geometry.camera import Intrinsics

@pytest.fixture(scope="module")
def flow_bias():
    return experiment_script.load("flow_bias")


def _predicted_flow(depth, intrinsics, b_from_a):
    """The flow of ``depth`` written out point by point: unproject, move, project."""
    h, w = depth.shape
    flow = np.zeros((h, w, 2))
    for v in range(h):
        for u in range(w):
            x = np.array([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, 1.0]) * depth[v, u]
            q = b_from_a[:3, :3] @ x + b_from_a[:3, 3]
            flow[v, u] = [intrinsics.fx * q[0] / q[2] + intrinsics.cx - u, intrinsics.fy * q[1] / q[2] + intrinsics.cy - v]
    return flow


def test_a_flow_of_nearer_surfaces_reads_as_positive_parallax_error_and_its_depth_ratio(flow_bias):
    intrinsics = Intrinsics(fx=30.0, fy=30.0, cx=19.5, cy=14.5, width=40, height=30)
    depth = np.repeat(np.linspace(1.0, 4.0, 40)[None, :], 30, axis=0)
    b_from_a = np.eye(4)
    b_from_a[:3, 3] = [-0.1, 0.0, 0.0]  # a sideways step: the target moves linearly with inverse depth
    angle = np.radians(3.0)
    b_from_a[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    exact, parallax = flow_bias.parallax_errors(_predicted_flow(depth, intrinsics, b_from_a), depth, intrinsics, b_from_a)
    assert np.abs(exact).max() < 1e-6
    assert np.all(parallax > 0)
    # the far half's flow is that of surfaces at half their depth: more parallax, depth ratio 0.5
    far = depth > 2.5
    biased = np.where(far[..., None], _predicted_flow(depth / 2, intrinsics, b_from_a), _predicted_flow(depth, intrinsics, b_from_a))
    error, parallax = flow_bias.parallax_errors(biased, depth, intrinsics, b_from_a)
    assert np.all(error[far] > 0) and np.abs(error[~far]).max() < 1e-6
    confidence = np.where(far, 0.1, 0.9) + 0.01 * np.random.default_rng(0).random(depth.shape)
    groups = flow_bias.grouped(error.ravel(), parallax.ravel(), depth.ravel(), confidence.ravel())
    assert [g["depth_m"][0] for g in groups] == sorted(g["depth_m"][0] for g in groups)
    assert sum(g["share"] for g in groups) == pytest.approx(1.0)
    for g in groups:
        if g["depth_m"][0] > 2.5:
            assert g["confidence"] == "at or below median"
            assert g["implied_depth_ratio"] == pytest.approx(0.5, abs=0.05) and g["positive_share"] == 1.0
        elif g["depth_m"][1] < 2.5:
            assert g["implied_depth_ratio"] == pytest.approx(1.0, abs=1e-6)
