"""experiments/view_weighting.py: the equal-weight and inverse-variance averages of a surface point's views."""

import experiment_script
import numpy as np
import pytest

from nerfslam.geometry.camera import Intrinsics


@pytest.fixture(scope="module")
def view_weighting():
    return experiment_script.load("view_weighting")


def test_views_of_equal_variance_average_alike_and_spread_nothing_within_points(view_weighting):
    rng = np.random.default_rng(0)
    errors = rng.normal(0.0, 0.05, (500, 6))
    variances = np.repeat(rng.uniform(1e-4, 1e-2, (500, 1)), 6, axis=1)  # differs between points only
    result = view_weighting.combine_views(errors, variances)
    assert result["weighted_over_equal"] == pytest.approx(1.0, abs=1e-12)
    assert result["log_variance_within_share"] == pytest.approx(0.0, abs=1e-12)
    assert result["equal_weights_cm"] == pytest.approx(100 * np.abs(errors.mean(1)).mean())


def test_independent_views_of_known_sigmas_gain_what_inverse_variance_weighting_promises(view_weighting):
    rng = np.random.default_rng(1)
    sigmas = np.array([0.01, 0.01, 0.03, 0.05])
    errors = rng.normal(0.0, 1.0, (200_000, 4)) * sigmas
    result = view_weighting.combine_views(errors, np.broadcast_to(sigmas**2, errors.shape))
    # |N(0, s^2)| has mean s sqrt(2 / pi): s = sqrt(sum sigma^2) / n for the plain mean and
    # 1 / sqrt(sum 1 / sigma^2) for the inverse-variance one.
    expected = (1.0 / np.sqrt(np.sum(sigmas**-2.0))) / (np.sqrt(np.sum(sigmas**2)) / len(sigmas))
    assert result["weighted_over_equal"] == pytest.approx(expected, rel=0.01)
    assert result["weighted_over_equal"] < 0.8
    assert result["log_variance_within_share"] == pytest.approx(1.0)  # every point has the same four variances


def test_points_with_too_few_views_are_left_out_and_none_left_is_an_error(view_weighting):
    errors = np.array([[0.01, np.nan, np.nan], [0.02, 0.04, np.nan]])
    variances = np.where(np.isfinite(errors), 1e-4, np.nan)
    result = view_weighting.combine_views(errors, variances)
    assert result["points"] == 1 and result["views_per_point"] == 2
    assert result["equal_weights_cm"] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="3 views"):
        view_weighting.combine_views(errors, variances, min_views=3)


def test_a_wall_seen_by_two_cameras_gives_each_point_both_trackers_errors(view_weighting):
    """Two cameras 0.4 m apart face a wall at z = 2 m; camera b's tracker reads 3 cm long (variance 4x
    a's, which reads 1 cm long), and a box 1 m in front of b hides b's left third from it."""
    intrinsics = Intrinsics(fx=40.0, fy=40.0, cx=19.5, cy=14.5, width=40, height=30)
    wall = np.full((30, 40), 2.0)
    pose_b = np.eye(4)
    pose_b[0, 3] = 0.4
    hidden = wall.copy()
    hidden[:, :13] = 1.0
    a = view_weighting.KeyframeView(wall + 0.01, np.full_like(wall, 1e-4), wall, np.eye(4))
    b = view_weighting.KeyframeView(hidden + 0.03, np.full_like(wall, 4e-4), hidden, pose_b)
    errors, variances = view_weighting.surface_views([a, b], intrinsics, stride=1)
    assert errors.shape == (2 * 30 * 40, 2)
    from_a = errors[: 30 * 40].reshape(30, 40, 2)
    assert np.allclose(from_a[..., 0], 0.01)
    # a's pixel u sees the wall point that b sees 8 px to its left (40 * 0.4 / 2): b sees a's columns
    # 8 + 13 = 21 on, its own left third (hidden behind the box) and the columns off its image not.
    assert np.isnan(from_a[:, :21, 1]).all() and np.allclose(from_a[:, 21:, 1], 0.03)
    result = view_weighting.combine_views(errors, variances)
    assert result["equal_weights_cm"] == pytest.approx(2.0)
    assert result["inverse_variance_cm"] == pytest.approx(100 * (0.01 / 1e-4 + 0.03 / 4e-4) / (1 / 1e-4 + 1 / 4e-4))
