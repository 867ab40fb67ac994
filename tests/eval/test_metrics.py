"""PSNR / SSIM against scikit-image, depth L1 by hand, ATE against evo's APE."""

import math

import numpy as np
import pytest
import torch
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PoseTrajectory3D
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from nerfslam.eval.metrics import ate_rmse, depth_errors, depth_l1_cm, psnr, ssim, trajectory_length
from nerfslam.geometry.align import Sim3
from nerfslam.geometry.lie import se3_exp, so3_exp


def _image_pair(seed: int, h: int = 31, w: int = 44) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth image with edges and a noisy copy of it, both ``(h, w, 3)`` in [0, 1]."""
    gen = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    base = torch.stack([xx, yy, (xx > 0.5).float() * 0.8], dim=-1)
    noisy = (base + 0.1 * torch.randn(h, w, 3, generator=gen)).clamp(0, 1)
    return noisy, base


def test_psnr_matches_skimage_and_known_value():
    pred, target = _image_pair(0)
    expected = peak_signal_noise_ratio(target.numpy().astype(np.float64), pred.numpy().astype(np.float64), data_range=1)
    assert psnr(pred, target) == pytest.approx(expected, abs=1e-9)
    assert psnr(torch.full((4, 4, 3), 0.1), torch.zeros(4, 4, 3)) == pytest.approx(20.0, abs=1e-5)
    assert psnr(target, target) == math.inf


def test_psnr_mask_restricts_the_pixels():
    target = torch.zeros(6, 8, 3)
    pred = target.clone()
    pred[:, 4:] = 0.1  # errors only in the right half
    left = torch.zeros(6, 8, dtype=torch.bool)
    left[:, :4] = True
    assert psnr(pred, target, mask=left) == math.inf
    assert psnr(pred, target, mask=~left) == pytest.approx(20.0, abs=1e-5)
    assert psnr(pred, target) == pytest.approx(20.0 + 10 * math.log10(2), abs=1e-5)
    with pytest.raises(ValueError, match="no pixels"):
        psnr(pred, target, mask=torch.zeros(6, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask shape"):
        psnr(pred, target, mask=left[:, :3])


@pytest.mark.parametrize("sample_covariance", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_matches_skimage(seed, sample_covariance):
    pred, target = _image_pair(seed)
    expected = structural_similarity(
        pred.numpy().astype(np.float64), target.numpy().astype(np.float64), gaussian_weights=True,
        sigma=1.5, use_sample_covariance=sample_covariance, data_range=1.0, channel_axis=-1,
    )
    assert ssim(pred, target, sample_covariance=sample_covariance) == pytest.approx(expected, abs=1e-7)
    assert expected < 0.9  # the pair is different enough for the comparison to mean something


def test_ssim_of_identical_images_is_one_and_bad_images_are_rejected():
    pred, target = _image_pair(2)
    assert ssim(pred, pred) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="11x11"):
        ssim(torch.zeros(10, 20, 3), torch.zeros(10, 20, 3))
    pred[3, 4, 1] = float("nan")
    with pytest.raises(ValueError, match="pred image contains NaN"):
        ssim(pred, target)
    with pytest.raises(ValueError, match="contains NaN"):
        psnr(pred, target)
    elsewhere = torch.ones(pred.shape[:2], dtype=torch.bool)
    elsewhere[3, 4] = False
    assert math.isfinite(psnr(pred, target, mask=elsewhere))


def test_depth_l1_counts_holes_with_the_target_depth():
    nan = float("nan")
    target = torch.tensor([[1.0, 2.0, 3.0], [0.0, nan, 4.0]])
    pred = torch.tensor([[1.1, nan, 2.5], [5.0, 1.0, 0.0]])
    # Valid targets: 1, 2, 3, 4. Errors: 0.1, hole -> 2, 0.5, hole (0) -> 4.
    l1, coverage = depth_l1_cm(pred, target, return_coverage=True)
    assert l1 == pytest.approx((0.1 + 2 + 0.5 + 4) / 4 * 100, rel=1e-6)
    assert coverage == pytest.approx(0.5)
    assert depth_l1_cm(target.nan_to_num(0.0), target) == 0.0
    # Over the covered pixels only (targets 1 and 3): errors 0.1 and 0.5.
    errors = depth_errors(pred, target)
    assert errors["depth_l1_covered_cm"] == pytest.approx((0.1 + 0.5) / 2 * 100, rel=1e-6)
    assert errors["depth_l1_cm"] == pytest.approx(l1) and errors["depth_coverage"] == coverage
    assert depth_errors(torch.full_like(target, nan), target)["depth_l1_covered_cm"] is None
    with pytest.raises(ValueError, match="no valid pixel"):
        depth_l1_cm(pred, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="shapes differ"):
        depth_l1_cm(pred, target[:1])


def _random_trajectory(seed: int, n: int = 30) -> torch.Tensor:
    """Smooth random camera-to-world poses ``(n, 4, 4)`` in float64."""
    gen = torch.Generator().manual_seed(seed)
    steps = torch.randn(n, 6, generator=gen, dtype=torch.float64) * torch.tensor([0.05] * 3 + [0.2] * 3, dtype=torch.float64)
    poses = [torch.eye(4, dtype=torch.float64)]
    for xi in steps[1:]:
        poses.append(poses[-1] @ se3_exp(xi))
    return torch.stack(poses)


def _evo_ape(est: torch.Tensor, gt: torch.Tensor, correct_scale: bool) -> float:
    stamps = np.arange(est.shape[0], dtype=np.float64)
    traj_ref = PoseTrajectory3D(poses_se3=list(gt.numpy()), timestamps=stamps)
    traj_est = PoseTrajectory3D(poses_se3=list(est.numpy()), timestamps=stamps)
    traj_est.align(traj_ref, correct_scale=correct_scale)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    return ape.get_statistic(evo_metrics.StatisticsType.rmse)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ate_matches_evo(seed):
    gt = _random_trajectory(seed)
    gen = torch.Generator().manual_seed(100 + seed)
    # An estimate in another frame and scale, with drift-like noise.
    frame = Sim3(0.35, so3_exp(torch.randn(3, generator=gen, dtype=torch.float64)), torch.randn(3, generator=gen, dtype=torch.float64))
    est = frame.apply_poses(gt)
    est[:, :3, 3] += 0.02 * torch.randn(gt.shape[0], 3, generator=gen, dtype=torch.float64).cumsum(0)

    rmse_sim3, alignment = ate_rmse(est[:, :3, 3], gt[:, :3, 3], align="sim3")
    assert rmse_sim3 == pytest.approx(_evo_ape(est, gt, correct_scale=True), rel=1e-9)
    assert alignment.scale == pytest.approx(1 / 0.35, rel=0.1)
    rmse_se3, _ = ate_rmse(est[:, :3, 3], gt[:, :3, 3], align="se3")
    assert rmse_se3 == pytest.approx(_evo_ape(est, gt, correct_scale=False), rel=1e-9)
    assert rmse_se3 > rmse_sim3  # the wrong scale cannot be undone rigidly


def test_ate_of_a_similar_trajectory_is_zero_and_none_compares_directly():
    gt = _random_trajectory(3)[:, :3, 3]
    frame = Sim3(2.0, so3_exp(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    est = frame.apply_points(gt)
    rmse, alignment = ate_rmse(est, gt)
    assert rmse == pytest.approx(0.0, abs=1e-10)
    torch.testing.assert_close(alignment.apply_points(est), gt)
    offset = torch.tensor([0.03, 0.0, 0.04], dtype=torch.float64)
    assert ate_rmse(gt + offset, gt, align="none")[0] == pytest.approx(0.05, rel=1e-12)
    with pytest.raises(ValueError, match="align must be"):
        ate_rmse(est, gt, align="sim2")


def test_trajectory_length():
    square = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]])
    assert trajectory_length(square) == pytest.approx(4.0)
    assert trajectory_length(square[:1]) == 0.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    pred, target = _image_pair(4)
    cuda = torch.device("cuda")
    assert psnr(pred.to(cuda), target.to(cuda)) == pytest.approx(psnr(pred, target), abs=1e-9)
    assert ssim(pred.to(cuda), target.to(cuda)) == pytest.approx(ssim(pred, target), abs=1e-9)
    depth = target[..., 0] + 0.5
    assert depth_l1_cm(pred[..., 0].to(cuda), depth.to(cuda)) == pytest.approx(depth_l1_cm(pred[..., 0], depth), abs=1e-9)
    gt = _random_trajectory(5)[:, :3, 3]
    est = gt * 1.7 + 0.01 * torch.randn(gt.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    rmse_gpu, alignment = ate_rmse(est.to(cuda), gt.to(cuda))
    assert rmse_gpu == pytest.approx(ate_rmse(est, gt)[0], rel=1e-9)
    assert alignment.rotation.device.type == "cuda"
