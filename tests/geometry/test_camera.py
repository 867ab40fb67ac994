"""The one unprojection: Intrinsics.unproject inverts the pinhole projection, for numpy and torch."""

import numpy as np
import pytest
import torch

from nerfslam.geometry.camera import Intrinsics

INTR = Intrinsics(fx=300.0, fy=280.0, cx=159.5, cy=121.0, width=320, height=240)


def test_unprojected_points_project_back_to_their_pixels_and_depths():
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 320, 100), rng.uniform(0, 240, 100)
    z = rng.uniform(0.1, 10.0, 100)
    points = INTR.unproject(u, v, z)
    projected = points @ INTR.K.T
    np.testing.assert_allclose(projected[:, 2], z, rtol=1e-12)
    np.testing.assert_allclose(projected[:, 0] / projected[:, 2], u, rtol=1e-12)
    np.testing.assert_allclose(projected[:, 1] / projected[:, 2], v, rtol=1e-12)
    rays = INTR.unproject(torch.from_numpy(u), torch.from_numpy(v))
    assert rays.dtype == torch.float64 and rays.shape == (100, 3)
    np.testing.assert_array_equal(rays[:, 2].numpy(), 1.0)
    np.testing.assert_allclose(rays.numpy() * z[:, None], points, rtol=1e-12)


def test_rays_are_the_unprojection_of_the_pixel_grid():
    rays = INTR.rays(dtype=torch.float64)
    assert rays.shape == (240, 320, 3)
    # pixel (u, v) = (column, row); the principal point's ray is the optical axis
    np.testing.assert_allclose(rays[121, 159].numpy(), [-0.5 / 300.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rays[0, 0].numpy(), [-159.5 / 300.0, -121.0 / 280.0, 1.0], rtol=1e-15)


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_a_subsampled_camera_sees_exactly_every_stride_th_pixel(stride):
    full = Intrinsics(200.0, 190.0, 160.3, 119.7, 321, 239)
    sub = full.subsampled(stride)
    first = stride // 2
    torch.testing.assert_close(sub.rays(dtype=torch.float64), full.rays(dtype=torch.float64)[first::stride, first::stride])
