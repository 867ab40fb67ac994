"""Marginal covariances (Eq. 2) against the dense inverse of the full BA Hessian."""

import pytest
import torch

from nerfslam.config.registry import build, lookup
from nerfslam.tracking.ba_problem import BAOptions, Gauge, linearize
from nerfslam.tracking.ba_solver import ArrowSystem
from nerfslam.tracking.covariance import (
    Marginals,
    marginal_covariances,
    pose_blocks,
    structured_marginal_covariances,
    upsample_depth,
)
from synthetic_ba import dense_hessian, make_problem


pytestmark = pytest.mark.usefixtures("one_thread")


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def random_arrow_system(poses: int, keyframes: int, pixels: int, seed: int) -> ArrowSystem:
    """BA-shaped random system: SPD, each keyframe's pixels coupled to itself and two other poses."""
    gen = torch.Generator().manual_seed(seed)
    dt = torch.float64
    A = torch.randn(6 * poses, 6 * poses, generator=gen, dtype=dt)
    block_depth, block_pose = [], []
    for a in range(keyframes):
        for q in sorted({a % poses, (a + 1) % poses, (a + 3) % poses}):
            block_depth.append(a)
            block_pose.append(q)
    blocks = torch.randn(len(block_depth), pixels, 6, generator=gen, dtype=dt)
    system = ArrowSystem(
        C=torch.zeros(6 * poses, 6 * poses, dtype=dt),
        p=0.5 + torch.rand(keyframes, pixels, generator=gen, dtype=dt),
        g_pose=torch.randn(6 * poses, generator=gen, dtype=dt),
        g_depth=torch.randn(keyframes, pixels, generator=gen, dtype=dt),
        block_depth=torch.tensor(block_depth),
        block_pose=torch.tensor(block_pose),
        blocks=blocks,
    )
    # C = E P^-1 E^T + A A^T + I makes the Schur complement A A^T + I: SPD, as a BA Hessian is.
    _, E, p, _ = system.dense()
    system.C = (E / p) @ E.T + A @ A.T + torch.eye(6 * poses, dtype=dt)
    return system


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dense_form_equals_inverse_hessian_on_random_systems(seed):
    system = random_arrow_system(poses=4, keyframes=5, pixels=30, seed=seed)
    H, _ = dense_hessian(system)
    H_inv = torch.linalg.inv(H)
    C, E, p, _ = system.dense()
    sigma_T, var_d = marginal_covariances(C, E, p)
    d = C.shape[0]
    assert _rel(sigma_T, H_inv[:d, :d]) < 1e-6
    assert float(((var_d - H_inv.diagonal()[d:]) / H_inv.diagonal()[d:]).abs().max()) < 1e-6


def test_structured_equals_dense_on_random_systems():
    system = random_arrow_system(poses=5, keyframes=6, pixels=25, seed=3)
    sigma_dense, var_dense = marginal_covariances(*system.dense()[:3])
    sigma, var = structured_marginal_covariances(system)
    assert _rel(sigma, sigma_dense) < 1e-9
    assert _rel(var.flatten(), var_dense) < 1e-9


def test_transposed_factor_is_not_the_marginal():
    """The official code's ``L^-1 L^-T`` differs from ``H_T^-1``: the check above can tell them apart."""
    system = random_arrow_system(poses=3, keyframes=3, pixels=10, seed=4)
    H_T, _ = system.schur()
    L = torch.linalg.cholesky(H_T)
    L_inv = torch.linalg.inv(L)
    assert _rel(L_inv @ L_inv.T, torch.linalg.inv(H_T)) > 1e-3
    assert _rel(structured_marginal_covariances(system)[0], torch.linalg.inv(H_T)) < 1e-9


def test_real_linearisation_matches_inverse_hessian():
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=4, noise_px=0.3)
    fixed = torch.tensor([True, False, False, False])
    system, _ = linearize(poses, inv_depth, rays, edges, intr, Gauge.first_fixed(poses, fixed), BAOptions(scale_prior=1e3))
    H, _ = dense_hessian(system)
    H_inv = torch.linalg.inv(H)
    d = system.C.shape[0]
    sigma, var = structured_marginal_covariances(system)
    assert _rel(sigma, H_inv[:d, :d]) < 1e-6
    assert float(((var.flatten() - H_inv.diagonal()[d:]) / H_inv.diagonal()[d:]).abs().max()) < 1e-6
    # Pose uncertainty only ever adds to the depth variance.
    assert bool((var >= 1.0 / system.p).all())


def test_components_registered_and_shaped():
    poses, inv_depth, rays, edges, intr = make_problem(keyframes=3)
    fixed = torch.tensor([True, False, False])
    system, _ = linearize(poses, inv_depth, rays, edges, intr, Gauge.first_fixed(poses, fixed), BAOptions())
    out = {}
    for name in ("marginal", "depth_block", "none"):
        component = build("covariance", lookup("covariance", name).config_cls(), seed=0, device="cpu")
        out[name] = component(system, inv_depth)
        assert isinstance(out[name], Marginals)
        assert out[name].pose_covariances.shape == (2, 6, 6)
        assert out[name].depth_variances.shape == inv_depth.shape
    sigma, var_rho = structured_marginal_covariances(system)
    assert torch.allclose(out["marginal"].depth_variances, var_rho / inv_depth**4)
    assert torch.allclose(out["marginal"].pose_covariances, pose_blocks(sigma))
    assert torch.allclose(out["depth_block"].depth_variances, 1.0 / (system.p * inv_depth**4))
    assert torch.allclose(out["depth_block"].pose_covariances, out["marginal"].pose_covariances)
    # Pose uncertainty adds variance to every observed pixel, none to an unobserved one.
    observed = system.p > BAOptions().depth_prior
    block, full = out["depth_block"].depth_variances, out["marginal"].depth_variances
    assert bool((block[observed] < full[observed]).all())
    assert torch.allclose(block[~observed], full[~observed])
    assert torch.equal(out["none"].depth_variances, torch.ones_like(inv_depth))


def test_upsample_depth_preserves_constant_blocks_and_bounds_variance():
    depth = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    variance = torch.tensor([[[0.1, 0.4], [0.9, 1.6]]])
    up_depth, up_var = upsample_depth(depth, variance, 8, 8)
    assert up_depth.shape == (1, 8, 8)
    # A constant field stays constant; corners keep their low-resolution pixel's values.
    c_depth, c_var = upsample_depth(torch.full((1, 3, 3), 2.0), torch.full((1, 3, 3), 0.5), 12, 12)
    assert torch.allclose(c_var, torch.full_like(c_var, 0.5)) and torch.allclose(c_depth, torch.full_like(c_depth, 2.0))
    assert float(up_var[0, 0, 0]) == pytest.approx(0.1) and float(up_depth[0, -1, -1]) == pytest.approx(4.0)
    # Interpolated variance >= variance of the interpolated depth under perfect correlation.
    sigma_up, _ = upsample_depth(variance.sqrt(), variance, 8, 8)
    assert bool((up_var >= sigma_up**2 - 1e-7).all())


def test_upsampled_variance_is_the_mixture_of_the_neighbours():
    """Output pixel 1 of a 1 x 2 -> 1 x 4 upsampling sits a quarter of the way from input pixel 0 to 1
    (weights 0.75, 0.25): its variance is the mixture's, ``0.75 v0 + 0.25 v1 + 0.75 * 0.25 (z0 - z1)^2``,
    so a pixel straddling a depth edge is as uncertain as the edge is high."""
    depth, variance = torch.tensor([[[1.0, 3.0]]]), torch.tensor([[[0.1, 0.3]]])
    up_depth, up_var = upsample_depth(depth, variance, 1, 4)
    assert float(up_depth[0, 0, 1]) == pytest.approx(0.75 * 1.0 + 0.25 * 3.0)
    assert float(up_var[0, 0, 1]) == pytest.approx(0.75 * 0.1 + 0.25 * 0.3 + 0.75 * 0.25 * 4.0)
    assert float(up_var[0, 0, 0]) == pytest.approx(0.1)  # on a low-resolution pixel: its own variance


@pytest.mark.parametrize("invalid_variance", [1e6, float("inf")])
def test_upsample_depth_skips_invalid_pixels(invalid_variance):
    depth = torch.tensor([[[1.0, 2.0], [3.0, 1000.0]]])
    variance = torch.tensor([[[0.1, 0.2], [0.3, invalid_variance]]])
    valid = torch.tensor([[[True, True], [True, False]]])
    up_depth, up_var = upsample_depth(depth, variance, 4, 4, valid=valid)
    assert float(up_depth[0, -1, -1]) == 0.0 and float(up_var[0, -1, -1]) == float("inf")  # invalid: depth 0, variance inf
    kept = up_depth > 0
    # Every kept value mixes the three valid ones only: the depth a convex combination, the variance
    # at most their largest plus the largest squared difference of their depths.
    assert bool((up_depth[kept] >= 1.0).all() and (up_depth[kept] <= 3.0).all())
    assert bool((up_var[kept] >= 0.1 - 1e-7).all() and (up_var[kept] <= 0.3 + 4.0 + 1e-7).all())
    assert int(kept.sum()) == 12  # the invalid pixel's 2x2 block is dropped


@pytest.mark.parametrize("name", ["marginal", "depth_block", "none"])
def test_yaml_configs_select_their_component(name):
    from pathlib import Path

    from nerfslam.config.load import read_tree
    from nerfslam.config.validate import build_dataclass

    data, origins = read_tree(Path(__file__).parents[2] / "conf" / "covariance" / f"{name}.yaml")
    entry = lookup("covariance", data["name"])
    assert entry.name == name
    assert build_dataclass(entry.config_cls, data, "covariance.", origins) == entry.config_cls()
