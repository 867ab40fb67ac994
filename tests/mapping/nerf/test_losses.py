import math

import pytest
import torch

from nerfslam.mapping.nerf.losses import depth_loss, rgb_loss, valid_depth


def test_rgb_loss_is_mse():
    a, b = torch.zeros(4, 3), torch.full((4, 3), 0.5)
    assert math.isclose(rgb_loss(a, b).item(), 0.25)


def test_invalid_depths_are_masked():
    rendered = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    target = torch.tensor([1.5, 0.0, float("nan"), 4.0, 5.0, 7.0])
    variance = torch.tensor([1.0, 1.0, 1.0, float("nan"), 0.0, 1.0])
    assert valid_depth(target, variance).tolist() == [True, False, False, False, False, True]
    # Only pixels 0 and 5 count: errors 0.25 and 1.
    assert math.isclose(depth_loss(rendered, target, variance, "raw").item(), (0.25 + 1.0) / 2)
    assert math.isclose(depth_loss(rendered, target, None, "raw").item(), (0.25 + 0 + 0 + 1.0) / 4)


def test_weighted_with_variance_v_is_raw_over_v():
    g = torch.Generator().manual_seed(0)
    rendered, target = torch.rand(100, generator=g) + 1, torch.rand(100, generator=g) + 1
    for v in (0.01, 0.5, 3.0):
        variance = torch.full((100,), v)
        raw = depth_loss(rendered, target, variance, "raw")
        weighted = depth_loss(rendered, target, variance, "weighted", variance_floor=1e-6, normalize=False)
        torch.testing.assert_close(weighted, raw / v)
        # Normalised weights have mean 1: a constant variance gives the raw loss.
        torch.testing.assert_close(depth_loss(rendered, target, variance, "weighted", variance_floor=1e-6), raw)


def test_weighted_is_mahalanobis_per_pixel_with_floor():
    rendered = torch.tensor([1.0, 1.0, 1.0])
    target = torch.tensor([2.0, 3.0, 1.5])
    variance = torch.tensor([0.5, 2.0, 1e-8])
    got = depth_loss(rendered, target, variance, "weighted", variance_floor=0.25, normalize=False)
    assert math.isclose(got.item(), (1 / 0.5 + 4 / 2.0 + 0.25 / 0.25) / 3, rel_tol=1e-6)
    normalized = depth_loss(rendered, target, variance, "weighted", variance_floor=0.25)
    assert math.isclose(normalized.item(), (1 / 0.5 + 4 / 2.0 + 0.25 / 0.25) / (2 + 0.5 + 4), rel_tol=1e-6)


def test_none_and_all_invalid_give_zero_with_gradient_path():
    rendered = torch.ones(3, requires_grad=True)
    assert depth_loss(rendered, torch.full((3,), 2.0), torch.ones(3), "none").item() == 0
    empty = depth_loss(rendered, torch.zeros(3), torch.ones(3), "weighted")
    assert empty.item() == 0


def test_bad_modes_raise():
    with pytest.raises(ValueError, match="mapper.depth_loss"):
        depth_loss(torch.ones(2), torch.ones(2), torch.ones(2), "huber")
    with pytest.raises(ValueError, match="variances"):
        depth_loss(torch.ones(2), torch.ones(2), None, "weighted")
