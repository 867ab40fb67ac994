import numpy as np
import pytest
import torch
from scipy.special import sph_harm_y

from nerfslam.mapping.nerf.encoding import spherical_harmonics


def _real_sh_reference(directions: np.ndarray, degree: int) -> np.ndarray:
    """Real harmonics from scipy's complex ones (the definition in the docstring)."""
    x, y, z = directions.T
    theta, phi = np.arccos(np.clip(z, -1, 1)), np.arctan2(y, x)
    out = []
    for l in range(degree):
        for m in range(-l, l + 1):
            value = sph_harm_y(l, abs(m), theta, phi)
            out.append(np.sqrt(2) * value.real if m > 0 else np.sqrt(2) * value.imag if m < 0 else value.real)
    return np.stack(out, -1)


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_matches_closed_form(degree):
    directions = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    directions = torch.cat([directions, torch.eye(3, dtype=torch.float64), -torch.eye(3, dtype=torch.float64)])
    got = spherical_harmonics(directions, degree)
    assert got.shape == (56, degree**2)
    np.testing.assert_allclose(got.numpy(), _real_sh_reference(directions.numpy(), degree), atol=1e-12)


def test_known_directions():
    up = spherical_harmonics(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))[0]
    # On the pole only m = 0 survives: Y_l^0 = sqrt((2l + 1) / (4 pi)).
    expected = np.zeros(16)
    for l in range(4):
        expected[l * l + l] = np.sqrt((2 * l + 1) / (4 * np.pi))
    np.testing.assert_allclose(up.numpy(), expected, atol=1e-12)


def test_orthonormal_on_the_sphere():
    directions = torch.nn.functional.normalize(torch.randn(200000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)), dim=-1)
    y = spherical_harmonics(directions)
    gram = 4 * np.pi * (y.T @ y / y.shape[0]).numpy()
    np.testing.assert_allclose(gram, np.eye(16), atol=0.03)


def test_rejects_unknown_degree():
    with pytest.raises(ValueError, match="degree"):
        spherical_harmonics(torch.zeros(1, 3), degree=5)
