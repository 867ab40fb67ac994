import numpy as np
import pytest

from nerfslam.tracking.depth_fill import fill_inverse_depth


def _dense_fill(rho, variance, grey, smoothness):
    """The weighted least squares and the mixture variance of the module docstring, written out with
    dense matrices: A = diag(c) + lambda L_w, x = A^-1 c rho, M = A^-1 diag(c)."""
    h, w = rho.shape
    info = np.where(np.isfinite(variance), 1.0 / variance, 0.0).ravel()
    g = grey.ravel()
    pairs = [(i * w + j, i * w + j + 1) for i in range(h) for j in range(w - 1)]
    pairs += [(i * w + j, (i + 1) * w + j) for i in range(h - 1) for j in range(w)]
    contrast = np.median([abs(g[a] - g[b]) for a, b in pairs])
    lam = smoothness * np.median(info[info > 0])
    A = np.diag(info)
    for a, b in pairs:
        weight = lam * np.exp(-min((g[a] - g[b]) ** 2 / (2 * contrast**2), 20.0))
        A[a, a] += weight
        A[b, b] += weight
        A[a, b] -= weight
        A[b, a] -= weight
    M = np.linalg.solve(A, np.diag(info))
    r = np.where(info > 0, rho.ravel(), 0.0)
    x = M @ r
    var_sources = np.where(info > 0, variance.ravel(), 0.0)
    mixture = M @ var_sources + (M * (r[None, :] - x[:, None]) ** 2).sum(1)
    return x.reshape(h, w), mixture.reshape(h, w)


def _random_case(seed, h=6, w=7):
    rng = np.random.default_rng(seed)
    rho = rng.uniform(0.2, 2.0, (h, w))
    variance = rng.uniform(1e-3, 1.0, (h, w))
    variance[rng.random((h, w)) < 0.3] = np.inf  # unmeasured
    return rho, variance, rng.random((h, w))


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("smoothness", [0.3, 10.0])
def test_fill_is_the_weighted_least_squares_and_its_mixture_variance(seed, smoothness):
    rho, variance, grey = _random_case(seed)
    x, var = fill_inverse_depth(rho, variance, grey, smoothness)
    x_ref, var_ref = _dense_fill(rho, variance, grey, smoothness)
    np.testing.assert_allclose(x, x_ref, rtol=1e-8)
    np.testing.assert_allclose(var, var_ref, rtol=1e-7)
    # an average of the measurements: within their range
    measured = rho[np.isfinite(variance)]
    assert measured.min() - 1e-12 <= x.min() and x.max() <= measured.max() + 1e-12


def test_fill_stops_at_image_edges():
    """Two planes meeting where the image changes colour, each measured at a few pixels: the fill
    gives each side its own plane's value, not a blend."""
    h, w = 20, 30
    grey = np.where(np.arange(w)[None, :] < 15, 0.2, 0.8) * np.ones((h, 1))
    grey += np.random.default_rng(0).normal(0, 0.01, (h, w))  # sensor noise sets the contrast scale
    rho = np.where(np.arange(w)[None, :] < 15, 1.0, 0.5) * np.ones((h, 1))
    variance = np.full((h, w), np.inf)
    variance[::6, 3] = variance[::6, 26] = 1e-4
    x, var = fill_inverse_depth(rho, variance, grey, smoothness=10.0)
    np.testing.assert_allclose(x, rho, atol=0.02)
    assert np.isfinite(var).all()


def test_a_pixel_between_measurements_that_disagree_gets_their_spread():
    """A row of a uniform image measured only at its ends, inverse depths 1 and 2: the fill between
    them is the linear interpolation, a mixture of the ends with weights (1 - p, p), whose variance
    is the ends' variance plus the mixture's spread p (1 - p) (2 - 1)^2."""
    w = 21
    rho = np.ones((1, w))
    rho[0, -1] = 2.0
    variance = np.full((1, w), np.inf)
    variance[0, [0, -1]] = 1e-2
    x, var = fill_inverse_depth(rho, variance, np.zeros((1, w)), smoothness=1e-3)
    p = np.linspace(0.0, 1.0, w)
    np.testing.assert_allclose(x[0], 1.0 + p, atol=1e-4)
    np.testing.assert_allclose(var[0], 1e-2 + p * (1 - p), atol=1e-4)


def test_a_step_of_one_grey_level_is_no_edge():
    """The contrast scale is at least one 8-bit level: on an image flat but for a one-level step
    (a wall in shadow, quantised), the step's weight is exp(-1/2) of the others', not a barrier.
    The fill of a row measured at its ends is then a chain of conductances, each end tied to its
    measurement by its information c: the value at a pixel is the ends' mix by the resistance
    between them, 1/c at each end plus 1 / (lambda w) per link."""
    w = 20
    grey = np.where(np.arange(w) < 10, 0.0, 1.0 / 255.0)[None, :]
    rho = np.where(np.arange(w) < 10, 1.0, 2.0)[None, :]
    variance = np.full((1, w), np.inf)
    variance[0, [0, -1]] = 1e-2
    x, _ = fill_inverse_depth(rho, variance, grey, smoothness=1e-3)
    c, lam = 1e2, 1e-3 * 1e2
    link = np.full(w - 1, 1.0 / lam)
    link[9] /= np.exp(-0.5)  # the step between pixels 9 and 10
    resistance_to = 1.0 / c + np.r_[0.0, np.cumsum(link)]  # from the first measurement to each pixel
    expected = 1.0 + resistance_to / (resistance_to[-1] + 1.0 / c)
    np.testing.assert_allclose(x[0], expected, rtol=1e-9)


def test_smoothness_must_be_positive():
    rho, variance, grey = _random_case(4)
    with pytest.raises(ValueError, match="smoothness must be positive"):
        fill_inverse_depth(rho, variance, grey, smoothness=0.0)


def test_well_measured_pixels_keep_their_values_and_the_fill_follows_the_scale():
    rho, variance, grey = _random_case(2)
    measured = np.isfinite(variance)
    x, var = fill_inverse_depth(rho, variance, grey, smoothness=1e-6)
    np.testing.assert_allclose(x[measured], rho[measured], rtol=1e-4)
    np.testing.assert_allclose(var[measured], variance[measured], rtol=1e-3)
    # inverse depths 3x (a map 3x smaller) and variances 9x: the same fill, 3x and 9x
    x1, var1 = fill_inverse_depth(rho, variance, grey, smoothness=5.0)
    x3, var3 = fill_inverse_depth(3 * rho, 9 * variance, grey, smoothness=5.0)
    np.testing.assert_allclose(x3, 3 * x1, rtol=1e-9)
    np.testing.assert_allclose(var3, 9 * var1, rtol=1e-7)


def test_nothing_measured_stays_unmeasured():
    rho, _, grey = _random_case(3)
    x, var = fill_inverse_depth(rho, np.full(rho.shape, np.inf), grey, smoothness=1.0)
    np.testing.assert_array_equal(x, rho)
    assert np.isinf(var).all()
