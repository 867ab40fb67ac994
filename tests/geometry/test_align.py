"""Umeyama alignment and Sim(3) transforms, checked against evo and against known transforms."""

import numpy as np
import pytest
import torch
from evo.core import geometry as evo_geometry

from nerfslam.geometry.align import Sim3, align_poses, umeyama
from nerfslam.geometry.lie import se3_exp, so3_exp


def _random_sim3(gen: torch.Generator, scale: float) -> Sim3:
    R = so3_exp(torch.randn(3, generator=gen, dtype=torch.float64) * 1.5)
    t = torch.randn(3, generator=gen, dtype=torch.float64) * 3
    return Sim3(scale, R, t)


def test_recovers_known_sim3():
    gen = torch.Generator().manual_seed(0)
    truth = _random_sim3(gen, 2.7)
    src = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    s, R, t = umeyama(src, truth.apply_points(src), with_scale=True)
    assert s == pytest.approx(2.7, rel=1e-12)
    torch.testing.assert_close(R, truth.rotation, atol=1e-12, rtol=0)
    torch.testing.assert_close(t, truth.translation, atol=1e-12, rtol=0)


@pytest.mark.parametrize("with_scale", [True, False])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_matches_evo_on_noisy_points(with_scale, seed):
    gen = torch.Generator().manual_seed(seed)
    truth = _random_sim3(gen, 0.4)
    src = torch.randn(25, 3, generator=gen, dtype=torch.float64) * 2
    dst = truth.apply_points(src) + 0.05 * torch.randn(25, 3, generator=gen, dtype=torch.float64)
    s, R, t = umeyama(src, dst, with_scale=with_scale)
    R_evo, t_evo, s_evo = evo_geometry.umeyama_alignment(src.numpy().T, dst.numpy().T, with_scale)
    assert s == pytest.approx(s_evo, rel=1e-10)
    np.testing.assert_allclose(R.numpy(), R_evo, atol=1e-10)
    np.testing.assert_allclose(t.numpy(), t_evo, atol=1e-10)
    if not with_scale:
        assert s == 1.0


def test_mirrored_target_still_gives_a_rotation():
    gen = torch.Generator().manual_seed(4)
    src = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    s, R, t = umeyama(src, dst)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)
    R_evo, t_evo, s_evo = evo_geometry.umeyama_alignment(src.numpy().T, dst.numpy().T, True)
    np.testing.assert_allclose(R.numpy(), R_evo, atol=1e-10)
    assert s == pytest.approx(s_evo, rel=1e-10)


def test_float32_input_and_residual_is_least_squares():
    gen = torch.Generator().manual_seed(5)
    src = torch.randn(20, 3, generator=gen)
    dst = torch.randn(20, 3, generator=gen)
    s, R, t = umeyama(src, dst)
    assert R.dtype == torch.float64
    best = Sim3(s, R, t)
    cost = (best.apply_points(src.double()) - dst.double()).pow(2).sum()
    # Any perturbation of the optimum increases the cost.
    for k in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[k] = 1e-3
        T = se3_exp(xi)
        other = Sim3(s * 1.0001, T[:3, :3] @ R, t + T[:3, 3])
        assert (other.apply_points(src.double()) - dst.double()).pow(2).sum() > cost


@pytest.mark.parametrize(
    "src, dst, message",
    [
        (torch.zeros(2, 3), torch.zeros(2, 3), "at least 3"),
        (torch.zeros(4, 2), torch.zeros(4, 2), "shape"),
        (torch.arange(12.0).reshape(4, 3), torch.randn(4, 3), "source points are collinear"),
        (torch.randn(4, 3), torch.ones(4, 3), "target points are collinear"),
        (torch.full((5, 3), float("nan")), torch.randn(5, 3), "NaN"),
    ],
)
def test_degenerate_input_is_an_error(src, dst, message):
    with pytest.raises(ValueError, match=message):
        umeyama(src, dst)


def test_inverse_and_matrix():
    gen = torch.Generator().manual_seed(6)
    sim = _random_sim3(gen, 3.2)
    pts = torch.randn(10, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(sim.inverse().apply_points(sim.apply_points(pts)), pts)
    homogeneous = torch.cat([pts, torch.ones(10, 1, dtype=torch.float64)], dim=1)
    torch.testing.assert_close((homogeneous @ sim.matrix().T)[:, :3], sim.apply_points(pts))
    torch.testing.assert_close(Sim3.identity().apply_points(pts), pts)


def test_apply_poses_keeps_rigid_poses_and_scales_depth():
    gen = torch.Generator().manual_seed(7)
    sim = _random_sim3(gen, 0.6)
    c2w = se3_exp(torch.randn(5, 6, generator=gen, dtype=torch.float64))
    moved = sim.apply_poses(c2w)
    torch.testing.assert_close(moved[:, :3, 3], sim.apply_points(c2w[:, :3, 3]))
    eye = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    torch.testing.assert_close(moved[:, :3, :3].transpose(1, 2) @ moved[:, :3, :3], eye)
    torch.testing.assert_close(moved[:, 3], c2w[:, 3])
    # A world point seen from the moved camera is the original camera-frame point scaled by s.
    world = torch.randn(3, generator=gen, dtype=torch.float64)
    cam = torch.linalg.solve(c2w, torch.cat([world, torch.ones(1, dtype=torch.float64)]))[:, :3]
    cam_moved = torch.linalg.solve(moved, torch.cat([sim.apply_points(world), torch.ones(1, dtype=torch.float64)]))[:, :3]
    torch.testing.assert_close(cam_moved, 0.6 * cam)
    assert sim.apply_poses(c2w.float()).dtype == torch.float32
    with pytest.raises(ValueError, match="4, 4"):
        sim.apply_poses(torch.zeros(3, 3, 4))


def _random_poses(gen: torch.Generator, count: int, spread: torch.Tensor) -> torch.Tensor:
    """``(count, 4, 4)`` camera-to-world poses, random orientations, centres ``randn * spread (3,)``."""
    poses = torch.eye(4, dtype=torch.float64).repeat(count, 1, 1)
    poses[:, :3, :3] = so3_exp(torch.randn(count, 3, generator=gen, dtype=torch.float64))
    poses[:, :3, 3] = torch.randn(count, 3, generator=gen, dtype=torch.float64) * spread
    return poses


def test_align_poses_recovers_a_known_sim3_even_on_a_straight_trajectory():
    gen = torch.Generator().manual_seed(4)
    truth = _random_sim3(gen, 1.7)
    # Centres nearly on a line: the rotation about it is all but free for Umeyama on the centres.
    src = _random_poses(gen, 12, torch.tensor([1.0, 1e-4, 1e-4], dtype=torch.float64))
    dst = truth.apply_poses(src)
    found = align_poses(src, dst)
    assert found.scale == pytest.approx(1.7, rel=1e-10)
    torch.testing.assert_close(found.rotation, truth.rotation, atol=1e-10, rtol=0)
    torch.testing.assert_close(found.translation, truth.translation, atol=1e-10, rtol=0)
    # Noisy orientations: the rotation is their mean, close to the truth; one pose: scale 1.
    noisy = dst.clone()
    noisy[:, :3, :3] = so3_exp(torch.randn(12, 3, generator=gen, dtype=torch.float64) * 0.01) @ dst[:, :3, :3]
    angle = torch.arccos(((align_poses(src, noisy).rotation.T @ truth.rotation).trace() - 1) / 2)
    assert angle < 0.01
    single = align_poses(src[:1], dst[:1])
    assert single.scale == 1.0
    torch.testing.assert_close(single.apply_poses(src[:1]), dst[:1], atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="align_poses expects"):
        align_poses(src[:, :3], dst[:, :3])


def test_a_sim3_survives_its_matrix():
    rotation = so3_exp(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
    sim3 = Sim3(0.37, rotation, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    back = Sim3.from_matrix(sim3.matrix())
    assert back.scale == pytest.approx(0.37, rel=1e-12)
    torch.testing.assert_close(back.rotation, rotation)
    torch.testing.assert_close(back.translation, sim3.translation)
    with pytest.raises(ValueError, match="determinant"):
        Sim3.from_matrix(torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=torch.float64)))
