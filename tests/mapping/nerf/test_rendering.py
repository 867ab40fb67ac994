import math

import torch

from nerfslam.mapping.nerf.rendering import composite, composite_packed, render_weights, render_weights_packed, transmittance_packed


def test_weights_sum_to_opacity_at_most_one():
    g = torch.Generator().manual_seed(0)
    sigmas = torch.rand(64, 32, generator=g) * 5
    deltas = torch.rand(64, 32, generator=g) * 0.1
    weights = render_weights(sigmas, deltas)
    out = composite(weights, torch.rand(64, 32, 3, generator=g), torch.cumsum(deltas, -1))
    assert (weights >= 0).all()
    assert (out.opacity <= 1 + 1e-6).all()
    # Opacity is 1 - T_final = 1 - exp(-sum sigma delta).
    torch.testing.assert_close(out.opacity, 1 - torch.exp(-(sigmas * deltas).sum(-1)))


def test_step_density_puts_depth_on_the_surface():
    t = torch.linspace(0.0, 4.0, 81)[None]  # samples every 5 cm
    surface = 2.35
    sigmas = torch.where(t >= surface - 1e-6, 1e4, 0.0)
    deltas = torch.full_like(t, 0.05)
    colour = torch.zeros(1, 81, 3)
    colour[0, t[0] >= surface - 1e-6] = torch.tensor([0.2, 0.4, 0.6])
    out = composite(render_weights(sigmas, deltas), colour, t)
    assert math.isclose(out.depth.item(), surface, abs_tol=1e-4)
    assert math.isclose(out.opacity.item(), 1.0, abs_tol=1e-6)
    assert out.depth_variance.item() < 1e-6
    torch.testing.assert_close(out.rgb[0], torch.tensor([0.2, 0.4, 0.6]))


def test_constant_density_matches_closed_form():
    sigma, length, n = 0.7, 3.0, 3000
    deltas = torch.full((1, n), length / n)
    t = (torch.arange(n) + 0.5)[None] * length / n
    out = composite(render_weights(torch.full((1, n), sigma), deltas), torch.ones(1, n, 3), t)
    # Expected termination distance of an exponential truncated at L (unnormalised): (1 - e^-sL (1 + sL)) / s.
    expected = (1 - math.exp(-sigma * length) * (1 + sigma * length)) / sigma
    assert math.isclose(out.depth.item(), expected, rel_tol=1e-3)
    assert math.isclose(out.opacity.item(), 1 - math.exp(-sigma * length), rel_tol=1e-5)


def test_packed_equals_padded():
    g = torch.Generator().manual_seed(1)
    counts = torch.tensor([3, 0, 7, 1, 5])
    rays = torch.repeat_interleave(torch.arange(5), counts)
    m = int(counts.sum())
    sigmas, deltas = torch.rand(m, generator=g) * 10, torch.rand(m, generator=g) * 0.2
    rgbs, t = torch.rand(m, 3, generator=g), torch.rand(m, generator=g)
    packed = composite_packed(render_weights_packed(sigmas, deltas, rays, 5), rgbs, t, rays, 5)
    # Reference: pad to (5, 7) with zero-length samples.
    pad_s, pad_d, pad_t, pad_c = (torch.zeros(5, 7) for _ in range(4))
    pad_c = torch.zeros(5, 7, 3)
    slot = torch.cat([torch.arange(c) for c in counts])
    pad_s[rays, slot], pad_d[rays, slot], pad_t[rays, slot], pad_c[rays, slot] = sigmas, deltas, t, rgbs
    padded = composite(render_weights(pad_s, pad_d), pad_c, pad_t)
    for name in ("rgb", "depth", "opacity", "depth_variance"):
        torch.testing.assert_close(getattr(packed, name), getattr(padded, name))
    assert packed.opacity[1] == 0
    transmittance = transmittance_packed(sigmas, deltas, rays, 5)
    assert transmittance[0] == 1 and transmittance[3] == 1  # first samples of rays 0 and 2


def test_weights_are_differentiable():
    sigmas = torch.rand(4, 8, dtype=torch.float64, requires_grad=True)
    deltas = torch.rand(4, 8, dtype=torch.float64) * 0.3
    assert torch.autograd.gradcheck(lambda s: render_weights(s, deltas), (sigmas,))
