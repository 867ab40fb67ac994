import torch

from nerfslam.mapping.nerf.occupancy import OccupancyGrid, PackedSamples, terminate_early
from nerfslam.mapping.nerf.sampling import depth_guided_samples, ray_box_intersection, stratified_samples

BOX = torch.tensor([[-1.0, -2.0, 0.5], [1.0, 2.0, 3.0]])


def _inside(points, box=BOX, eps=1e-5):
    return ((points >= box[0] - eps) & (points <= box[1] + eps)).all(-1)


def test_box_intersection_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    origins = torch.randn(300, 3, generator=g) * 2
    directions = torch.randn(300, 3, generator=g)
    directions[:20, 0] = 0.0  # axis-parallel rays
    near, far = ray_box_intersection(origins, directions, BOX)
    t = torch.linspace(0, 20, 20001)
    points = origins[:, None] + t[None, :, None] * directions[:, None]
    inside = _inside(points, eps=0)
    hit = inside.any(1)
    # Grazing rays may differ by a sliver; rays leaving after t = 20 are beyond the brute-force range.
    assert (hit ^ (far > near)).sum() <= 2
    hit &= (far > near + 1e-3) & (far < 19.9)
    assert hit.sum() > 30
    first = torch.where(inside, t, torch.inf).amin(1)
    last = torch.where(inside, t, -torch.inf).amax(1)
    torch.testing.assert_close(near[hit], first[hit], atol=2e-3, rtol=0)
    torch.testing.assert_close(far[hit], last[hit], atol=2e-3, rtol=0)


def test_camera_inside_starts_at_near_min():
    near, far = ray_box_intersection(torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[0.0, 0.0, 1.0]]), BOX, near_min=0.1)
    assert abs(near.item() - 0.1) < 1e-6 and abs(far.item() - 2.0) < 1e-6


def test_stratified_samples_one_per_bin():
    near, far = torch.tensor([0.5, 1.0]), torch.tensor([2.5, 1.0])
    t, deltas = stratified_samples(near, far, 8, jitter=True, generator=torch.Generator().manual_seed(0))
    edges = near[:, None] + torch.arange(9) * ((far - near) / 8)[:, None]
    assert ((t >= edges[:, :-1]) & (t <= edges[:, 1:])).all()
    torch.testing.assert_close(deltas.sum(-1), far - near)
    t_mid, _ = stratified_samples(near, far, 8, jitter=False)
    torch.testing.assert_close(t_mid, 0.5 * (edges[:, 1:] + edges[:, :-1]))


def test_depth_guided_concentrates_and_tiles():
    near, far = torch.full((3,), 0.1), torch.full((3,), 5.0)
    depth = torch.tensor([2.0, 0.0, 4.0])
    std = torch.tensor([0.05, 0.05, 0.1])
    t, deltas = depth_guided_samples(near, far, depth, std, 32, 0.5, 3.0, jitter=True, generator=torch.Generator().manual_seed(0))
    assert (t[:, 1:] >= t[:, :-1]).all()
    torch.testing.assert_close(deltas.sum(-1), far - near)
    close = ((t - depth[:, None]).abs() <= 3 * std[:, None] + 1e-6).sum(-1)
    assert close[0] >= 16 and close[2] >= 16
    # The ray without depth samples [near, far] only, evenly: at most two samples per 1/16 of it.
    bins = ((t[1] - 0.1) / (4.9 / 16)).long()
    assert torch.bincount(bins, minlength=16).max() <= 2


def test_occupancy_grid_learns_a_blob_and_marches_only_through_it():
    box = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    grid = OccupancyGrid(box, resolution=16, step_size=0.01, update_every=4, warmup_steps=8)

    def density(points):  # a dense ball of radius 0.15 at (0.5, 0.5, 0.7)
        return torch.where((points - torch.tensor([0.5, 0.5, 0.7])).norm(dim=-1) < 0.15, 50.0, 0.0)

    assert not grid.update(3, density)
    assert not grid.ready(7) and grid.ready(8)
    for step in range(0, 40, 4):
        assert grid.update(step, density)
    assert 0 < grid.occupied.sum() < 0.05 * 16**3
    origins = torch.tensor([[0.5, 0.5, 0.01], [0.1, 0.1, 0.01]])
    directions = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    near, far = ray_box_intersection(origins, directions, box)
    samples = grid.march(origins, directions, near, far, max_samples=200, jitter=False)
    assert (samples.ray_indices == 0).all()  # the second ray misses the ball
    assert ((samples.t > 0.5) & (samples.t < 0.9)).all() and samples.t.numel() > 10
    assert (samples.t[1:] > samples.t[:-1]).all()
    torch.testing.assert_close(samples.deltas, torch.full_like(samples.deltas, 0.01))


def test_terminate_early_drops_samples_behind_opaque_matter():
    t = torch.arange(100) * 0.01
    samples = PackedSamples(torch.zeros(100, dtype=torch.int64), t, torch.full((100,), 0.01), 1)
    kept = terminate_early(samples, lambda s: torch.where(s.t > 0.295, 100.0, 0.0), min_transmittance=1e-4)
    # Transmittance e^{-n} behind n opaque samples of optical depth 1: e^-9 > 1e-4 > e^-10, so the 30
    # empty samples and the opaque ones at 0.30 .. 0.39 stay.
    torch.testing.assert_close(kept.t, t[:40])
