"""The contracts: the packet's invalid-pixel rule is checked when a packet is made, and a packet
survives its npz file."""

import numpy as np
import pytest
import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import KeyframePacket, valid_depth

INTR = Intrinsics(40.0, 40.0, 15.5, 11.5, 32, 24)


def packet(depths, variances, frame_index=7):
    k = depths.shape[0]
    return KeyframePacket(
        frame_ids=torch.arange(3, 3 + k), poses=torch.eye(4).repeat(k, 1, 1),
        pose_covariances=torch.eye(6).repeat(k, 1, 1) * 1e-4, images=torch.rand(k, 24, 32, 3),
        depths=depths, depth_variances=variances, intrinsics=INTR, frame_index=frame_index)


def good_depths(k=2):
    depths = torch.rand(k, 24, 32) + 0.5
    variances = torch.rand(k, 24, 32) * 0.01 + 1e-4
    depths[:, :3] = 0.0  # invalid rows: depth 0, variance inf
    variances[:, :3] = torch.inf
    return depths, variances


def test_valid_depth_is_finite_and_positive_for_numpy_and_torch():
    values = [0.0, -1.0, np.nan, np.inf, 1e-6, 3.0]
    expected = [False, False, False, False, True, True]
    assert valid_depth(np.array(values)).tolist() == expected
    assert valid_depth(torch.tensor(values)).tolist() == expected


@pytest.mark.parametrize("breakage", ["nan depth", "negative depth", "inf depth", "finite variance at an invalid pixel",
                                      "zero variance at a valid pixel", "inf variance at a valid pixel"])
def test_a_packet_that_breaks_the_invalid_pixel_rule_is_refused(breakage):
    depths, variances = good_depths()
    packet(depths, variances)  # the rule holds: accepted
    row, col = 10, 4
    if breakage == "nan depth":
        depths[1, row, col] = torch.nan
    elif breakage == "negative depth":
        depths[1, row, col] = -1.0
    elif breakage == "inf depth":
        depths[1, row, col] = torch.inf
    elif breakage == "finite variance at an invalid pixel":
        variances[1, 0, col] = 0.0
    elif breakage == "zero variance at a valid pixel":
        variances[1, row, col] = 0.0
    else:
        variances[1, row, col] = torch.inf
    with pytest.raises(ValueError, match=r"frame 7: 1 pixels break the invalid-pixel rule \(first in keyframe 4\)"):
        packet(depths, variances)


def test_a_packet_reads_back_from_its_npz_file(tmp_path):
    depths, variances = good_depths(3)
    sent = packet(depths, variances, frame_index=9)
    sent.to_npz(tmp_path / "keyframes.npz")
    back = KeyframePacket.from_npz(tmp_path / "keyframes.npz")
    assert back.frame_index == 9 and back.intrinsics == INTR
    for name in ("frame_ids", "poses", "pose_covariances", "depths", "depth_variances"):
        torch.testing.assert_close(getattr(back, name), getattr(sent, name), rtol=0, atol=0)
    torch.testing.assert_close(back.images, sent.images, rtol=0, atol=1e-3)  # stored as float16
    no_depth = packet(depths, variances)
    no_depth.depths = no_depth.depth_variances = None
    no_depth.to_npz(tmp_path / "no_depth.npz")
    assert KeyframePacket.from_npz(tmp_path / "no_depth.npz").depths is None


def test_an_older_npz_file_reads_back_under_the_rule(tmp_path):
    """Files written before the rule: no covariances or frame index, variance 0 at invalid pixels."""
    depths, variances = good_depths()
    variances[:, :3] = 0.0
    np.savez_compressed(tmp_path / "old.npz", frame_ids=np.array([3, 4]), poses=np.eye(4, dtype=np.float32)[None].repeat(2, 0),
                        images=np.zeros((2, 24, 32, 3), np.float16), depths=depths.numpy(),
                        depth_variances=variances.numpy(), intrinsics=np.array([40.0, 40.0, 15.5, 11.5, 32, 24]))
    back = KeyframePacket.from_npz(tmp_path / "old.npz")
    assert back.frame_index == 4 and torch.isnan(back.pose_covariances).all()
    assert torch.isinf(back.depth_variances[:, :3]).all()
    torch.testing.assert_close(back.depth_variances[:, 3:], variances[:, 3:], rtol=0, atol=0)
    with pytest.raises(FileNotFoundError, match="missing.npz: not found"):
        KeyframePacket.from_npz(tmp_path / "missing.npz")
