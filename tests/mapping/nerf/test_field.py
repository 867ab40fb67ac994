import pytest
import torch

from nerfslam.mapping.nerf.encoding import spherical_harmonics
from nerfslam.mapping.nerf.field import RadianceField, truncated_exp

BOUNDS = torch.tensor([[-2.0, -1.0, 0.0], [2.0, 1.0, 4.0]])
SMALL = dict(num_levels=4, features_per_level=2, log2_table_size=12, base_resolution=4, max_resolution=32)


def _field(**kw):
    torch.manual_seed(0)
    return RadianceField(BOUNDS, **SMALL, **kw)


def test_shapes_and_ranges():
    field = _field()
    points = torch.rand(60, 3) * (BOUNDS[1] - BOUNDS[0]) + BOUNDS[0]
    dirs = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    sigma, rgb = field(points, dirs)  # 3 samples per ray, ray-major
    assert sigma.shape == (60,) and rgb.shape == (60, 3)
    assert (sigma > 0).all() and ((rgb >= 0) & (rgb <= 1)).all()
    torch.testing.assert_close(field.density(points), sigma)


def test_colour_reads_each_samples_ray_direction():
    field = _field(mlp_precision="float32")
    points = torch.rand(40, 3) * (BOUNDS[1] - BOUNDS[0]) + BOUNDS[0]
    dirs = torch.nn.functional.normalize(torch.randn(8, 3), dim=-1)
    rays = torch.randint(8, (40,), generator=torch.Generator().manual_seed(3)).sort().values
    _, rgb = field(points, dirs, rays)
    # Reference: each sample's own direction, concatenated with its features, through torch's layers.
    _, geo = field.density_and_features(points)
    x = torch.cat([spherical_harmonics(dirs[rays]), geo], -1)
    torch.testing.assert_close(rgb, torch.sigmoid(torch.nn.Sequential.forward(field.color_mlp, x)))
    # The ray-major form is the same as explicit indices.
    _, rgb_major = field(points, dirs, torch.arange(8).repeat_interleave(5))
    _, rgb_none = field(points, dirs)
    torch.testing.assert_close(rgb_major, rgb_none)


def test_bfloat16_mlps_stay_close_to_float32():
    exact, fast = _field(mlp_precision="float32"), _field(mlp_precision="bfloat16")
    points = torch.rand(64, 3) * (BOUNDS[1] - BOUNDS[0]) + BOUNDS[0]
    dirs = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    for a, b in zip(exact(points, dirs), fast(points, dirs)):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(a, b, atol=2e-2, rtol=2e-2)


def test_bounds_map_to_the_unit_cube():
    field = _field()
    torch.testing.assert_close(field.to_unit_cube(BOUNDS), torch.tensor([[0.0, 0, 0], [1, 1, 1]]))
    torch.testing.assert_close(field.to_unit_cube(BOUNDS.mean(0, keepdim=True)), torch.full((1, 3), 0.5))
    assert (field.to_unit_cube(torch.tensor([[9.0, -9, 2]])) == torch.tensor([[1.0, 0, 0.5]])).all()


def test_gradients_reach_table_mlps_and_points():
    field = _field()
    points = (torch.rand(30, 3) * (BOUNDS[1] - BOUNDS[0]) + BOUNDS[0]).requires_grad_()
    sigma, rgb = field(points, torch.nn.functional.normalize(torch.randn(30, 3), dim=-1))
    (sigma.sum() + rgb.sum()).backward()
    assert field.grid.table.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in field.mlp_parameters() if p.ndim == 2)
    assert points.grad.abs().sum() > 0


def test_colour_carries_no_gradient_to_directions():
    field = _field()
    dirs = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1).requires_grad_()
    _, geo = field.density_and_features(torch.rand(8, 3))
    field.colour(geo, dirs).sum().backward()
    assert dirs.grad is None and field.color_mlp[0].weight.grad.abs().sum() > 0


def test_truncated_exp_clamps_the_gradient():
    x = torch.tensor([0.0, 20.0], requires_grad=True)
    y = truncated_exp(x)
    y.sum().backward()
    torch.testing.assert_close(y.detach(), torch.exp(x.detach()))
    torch.testing.assert_close(x.grad, torch.exp(torch.tensor([0.0, 15.0])))


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="bounds"):
        RadianceField(torch.tensor([[0.0, 0, 0], [0, 1, 1]]), **SMALL)
    with pytest.raises(ValueError, match="mlp_precision"):
        RadianceField(BOUNDS, **SMALL, mlp_precision="int8")
    with pytest.raises(ValueError, match="split evenly"):
        _field()(torch.zeros(5, 3), torch.zeros(2, 3))
