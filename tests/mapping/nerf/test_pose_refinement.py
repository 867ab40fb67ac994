import pytest
import torch

from box_room import BoxRoom
from nerf_scene import perturb
from nerfslam.geometry.lie import se3_exp, se3_inverse, se3_log
from nerfslam.mapping.nerf.pose_refinement import PoseCorrections
from nerfslam.mapping.nerf.rendering import composite, render_weights
from nerfslam.mapping.nerf.sampling import ray_box_intersection, stratified_samples

pytestmark = pytest.mark.usefixtures("one_thread")

ROOM = torch.tensor([[-2.0, -1.0, -2.0], [2.0, 1.0, 2.0]])


def _analytic_room(points):
    """A differentiable room: opaque beyond its walls (soft over ~1 cm), smoothly textured."""
    outside = ((points - ROOM.mean(0)).abs() - (ROOM[1] - ROOM[0]) / 2).amax(-1)
    sigma = 2000 * torch.sigmoid(outside / 0.01)
    x, y, z = points.unbind(-1)
    rgb = torch.stack([0.5 + 0.4 * torch.sin(3 * x + 2 * y), 0.5 + 0.4 * torch.sin(2.5 * z - 3 * y), 0.5 + 0.4 * torch.cos(2 * x + 3 * z)], -1)
    return sigma, rgb


def _render(poses, keyframe, dirs_cam):
    pose = poses[keyframe]
    origins, dirs = pose[:, :3, 3], (pose[:, :3, :3] @ dirs_cam[..., None])[..., 0]
    with torch.no_grad():
        near, far = ray_box_intersection(origins, dirs, ROOM * 1.05, 0.05)
        t, deltas = stratified_samples(near, far, 128, jitter=False)
    sigma, rgb = _analytic_room(origins[:, None] + t[..., None] * dirs[:, None])
    return composite(render_weights(sigma, deltas), rgb, t)


def _pose_error(a, b):
    xi = se3_log(a @ se3_inverse(b))
    return xi[:, :3].norm(dim=-1).mean().item(), xi[:, 3:].norm(dim=-1).mean().item()


def test_refinement_recovers_a_small_perturbation():
    room = BoxRoom(frames=4, width=32, height=24)
    truth = torch.from_numpy(room.poses).float()
    noisy = perturb(truth, rotation=0.03, translation=0.05, seed=1)
    corrections = PoseCorrections()
    optimizer = torch.optim.Adam([corrections.twists], lr=1e-3)
    corrections.grow(4, optimizer)
    g = torch.Generator().manual_seed(0)
    rot0, trans0 = _pose_error(corrections(noisy), truth)
    for _ in range(120):
        keyframe = torch.randint(4, (512,), generator=g)
        u, v = torch.randint(32, (512,), generator=g), torch.randint(24, (512,), generator=g)
        dirs = room.intrinsics.unproject(u.float(), v.float())
        with torch.no_grad():
            target = _render(truth, keyframe, dirs)
        out = _render(corrections(noisy), keyframe, dirs)
        loss = ((out.rgb - target.rgb) ** 2).mean() + ((out.depth - target.depth) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    rot, trans = _pose_error(corrections(noisy).detach(), truth)
    assert rot < 0.3 * rot0 and trans < 0.3 * trans0, (rot0, rot, trans0, trans)


def test_corrections_are_left_multiplied_twists():
    corrections = PoseCorrections()
    corrections.grow(2)
    with torch.no_grad():
        corrections.twists.copy_(torch.tensor([[0.1, 0.0, 0.0, 0.0, 0.2, 0.0], [0.0] * 6]))
    priors = perturb(torch.eye(4).repeat(2, 1, 1), 0.5, 1.0)
    refined = corrections(priors)
    torch.testing.assert_close(refined[0], se3_exp(corrections.twists[0].detach()) @ priors[0])
    torch.testing.assert_close(refined[1], priors[1])


def test_grow_and_reset_keep_adam_state_consistent():
    corrections = PoseCorrections()
    optimizer = torch.optim.Adam([corrections.twists], lr=0.1)
    corrections.grow(2, optimizer)
    corrections(torch.eye(4).repeat(2, 1, 1))[:, 0, 3].sum().backward()
    optimizer.step()
    moved = corrections.twists.detach().clone()
    corrections.grow(1, optimizer)
    assert len(corrections) == 3 and optimizer.param_groups[0]["params"][0] is corrections.twists
    state = optimizer.state[corrections.twists]
    assert state["exp_avg"].shape == (3, 6) and state["exp_avg"][2].abs().sum() == 0
    torch.testing.assert_close(corrections.twists[:2].detach(), moved)
    corrections.reset(torch.tensor([0]), optimizer)
    assert corrections.twists[0].abs().sum() == 0 and state["exp_avg"][0].abs().sum() == 0
    assert corrections.twists[1].abs().sum() > 0
    # The optimiser still steps the grown parameter.
    corrections(torch.eye(4).repeat(3, 1, 1))[:, 0, 3].sum().backward()
    optimizer.step()
    assert corrections.twists[2].abs().sum() > 0
