"""TSDF-Fusion and sigma-Fusion: integration against a dense reference, geometry of an analytic
scene, re-sent keyframes, weighting, meshing and rendering."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from box_room import BoxRoom
from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import build, lookup
from nerfslam.interfaces import KeyframePacket
from nerfslam.mapping.fusion.grid import TSDFVolume
from nerfslam.mapping.fusion.meshing import extract_mesh
from nerfslam.mapping.fusion.raycast import MeshRenderer
from nerfslam.mapping.fusion.tsdf import SigmaFusionConfig, SigmaFusionMapper, TSDFConfig, TSDFMapper
from nerfslam.tracking.oracle import OracleTracker, OracleTrackerConfig

GRID = {"voxels": 64, "truncation_voxels": 4.0}
"""A 64^3 grid over the 4 m room: 6 cm voxels, a 25 cm truncation (the defaults give 2 cm and 20 cm
at 256 voxels over a room)."""


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def room() -> BoxRoom:
    return BoxRoom(frames=120)


def _packets(room: BoxRoom, depth: str, seed: int = 0) -> list[KeyframePacket]:
    # Full-resolution keyframing: the tiny room's short path then gives enough keyframes to cover it.
    tracker = OracleTracker(OracleTrackerConfig(poses="gt", depth=depth, flow_downsample=1.0), ground_truth=room, seed=seed)
    return [p for p in (tracker.track(f.observation()) for f in room.frames()) if p is not None]


def _fuse(mapper, packets):
    for packet in packets:
        mapper.add_packet(packet)
        mapper.step()
    while mapper.step()["pending_keyframes"] > 0:
        pass
    return mapper


def _depth_errors(mapper, room: BoxRoom, views) -> tuple[np.ndarray, float]:
    """Absolute rendered depth errors at the hit pixels of ``views``, and the fraction hit."""
    errors, hit = [], []
    for i in views:
        depth = mapper.render(torch.from_numpy(room.poses[i]), room.intrinsics).depth.numpy()
        ok = np.isfinite(depth)
        errors.append(np.abs(depth - room.depth(i))[ok])
        hit.append(ok.mean())
    return np.concatenate(errors), float(np.mean(hit))


@pytest.fixture(scope="module")
def gt_packets(room):
    return _packets(room, "gt")


@pytest.fixture(scope="module")
def gt_tsdf(room, gt_packets):
    return _fuse(TSDFMapper(TSDFConfig(**GRID), bounds=room.bounds()), gt_packets)


def test_registered_names():
    assert lookup("mapper", "tsdf").component_cls is TSDFMapper
    assert lookup("mapper", "sigma_fusion").component_cls is SigmaFusionMapper
    assert isinstance(build("mapper", SigmaFusionConfig(voxels=16)), SigmaFusionMapper)


def _reference_integration(volume: TSDFVolume, depth, weight, rgb, c2w, intrinsics):
    """Every voxel of the grid projected, one by one in numpy: the dense reference (no culling)."""
    tsdf = np.ones(volume.shape)
    weights = np.zeros(volume.shape)
    color = np.zeros((*volume.shape, 3))
    w2c = np.linalg.inv(c2w)
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in volume.shape], indexing="ij"), -1).reshape(-1, 3)
    cam = (volume.origin + grid * volume.voxel_size) @ w2c[:3, :3].T + w2c[:3, 3]
    for (i, j, k), (x, y, z) in zip(grid, cam):
        if z <= 1e-6:
            continue
        u, v = round(intrinsics.fx * x / z + intrinsics.cx), round(intrinsics.fy * y / z + intrinsics.cy)
        if not (0 <= u < intrinsics.width and 0 <= v < intrinsics.height) or weight[v, u] <= 0:
            continue
        sdf = depth[v, u] - z
        if sdf < -volume.truncation:
            continue
        tsdf[i, j, k] = min(sdf / volume.truncation, 1.0)
        dropoff = (volume.truncation + sdf) / (volume.truncation - volume.voxel_size) if sdf < -volume.voxel_size else 1.0
        weights[i, j, k] = weight[v, u] * dropoff
        color[i, j, k] = rgb[v, u]
    return tsdf, weights, color


@pytest.mark.parametrize("kernel", ["numba", "torch"])
def test_block_culled_integration_equals_the_dense_reference(kernel):
    room = BoxRoom(frames=2, width=24, height=18)
    volume = TSDFVolume(room.bounds(), voxels=20, truncation_voxels=3.0, chunk_voxels=4096, kernel=kernel)
    weight = np.random.default_rng(0).uniform(0.5, 2.0, room.depth(1).shape).astype(np.float32)
    volume.integrate(torch.from_numpy(room.depth(1)), torch.from_numpy(weight), torch.from_numpy(room.rgb(1)),
                     torch.from_numpy(room.poses[1]), room.intrinsics)
    tsdf, weights, color = volume.volumes()
    ref_tsdf, ref_weights, ref_color = _reference_integration(volume, room.depth(1), weight, room.rgb(1), room.poses[1], room.intrinsics)
    assert (ref_weights > 0).sum() > 1000
    # The float32 drop-off (truncation + sdf) cancels near -truncation: an absolute error of a few
    # float32 ulps of the truncation (here ~1e-6 on weights up to 2) is rounding, not a wrong voxel.
    np.testing.assert_allclose(weights, ref_weights, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tsdf[ref_weights > 0], ref_tsdf[ref_weights > 0], atol=1e-5)
    np.testing.assert_allclose(color[ref_weights > 0], ref_color[ref_weights > 0], atol=1e-6)


def test_tsdf_of_ground_truth_depth_reproduces_the_scene(room, gt_tsdf):
    voxel = gt_tsdf.volume.voxel_size
    errors, hit = _depth_errors(gt_tsdf, room, range(3, len(room), 10))  # mostly frames that are not keyframes
    assert hit > 0.97
    assert np.median(errors) < 0.25 * voxel and errors.mean() < voxel
    render = gt_tsdf.render(torch.from_numpy(room.poses[50]), room.intrinsics)
    ok = torch.isfinite(render.depth)
    assert (render.rgb[ok] - torch.from_numpy(room.rgb(50))[ok]).abs().mean() < 0.08


def test_sigma_fusion_beats_tsdf_on_noisy_depth(room):
    packets = _packets(room, "noisy")
    tsdf = _fuse(TSDFMapper(TSDFConfig(**GRID), bounds=room.bounds()), packets)
    sigma = _fuse(SigmaFusionMapper(SigmaFusionConfig(**GRID), bounds=room.bounds()), packets)
    views = range(3, len(room), 10)
    tsdf_errors, tsdf_hit = _depth_errors(tsdf, room, views)
    sigma_errors, sigma_hit = _depth_errors(sigma, room, views)
    assert sigma_errors.mean() < 0.85 * tsdf_errors.mean()
    assert np.median(sigma_errors) < np.median(tsdf_errors)
    assert sigma_hit >= tsdf_hit - 0.005


def test_pixel_weights_follow_the_weighting():
    depth = torch.tensor([[1.0, 2.0, 0.0, 1.0, 1.0]])
    variance = torch.tensor([[0.04, 0.25, 0.01, float("inf"), 0.0]])
    inverse_variance = SigmaFusionMapper(SigmaFusionConfig(voxels=16)).pixel_weights(depth, variance)
    assert torch.allclose(inverse_variance, torch.tensor([[25.0, 4.0, 0.0, 0.0, 0.0]]))
    inverse_sigma = SigmaFusionMapper(SigmaFusionConfig(voxels=16, weighting="inverse_sigma")).pixel_weights(depth, variance)
    assert torch.allclose(inverse_sigma, torch.tensor([[5.0, 2.0, 0.0, 0.0, 0.0]]))
    capped = SigmaFusionMapper(SigmaFusionConfig(voxels=16, max_sigma=0.3)).pixel_weights(depth, variance)
    assert torch.allclose(capped, torch.tensor([[25.0, 0.0, 0.0, 0.0, 0.0]]))
    uniform = TSDFMapper(TSDFConfig(voxels=16)).pixel_weights(depth, variance)
    assert torch.equal(uniform, torch.tensor([[1.0, 1.0, 0.0, 1.0, 1.0]]))


def _shifted(packet: KeyframePacket, offset: float) -> KeyframePacket:
    poses = packet.poses.clone()
    poses[:, 0, 3] += offset
    return dataclasses.replace(packet, poses=poses)


def test_re_sent_keyframes_replace_what_was_fused(room, gt_packets, gt_tsdf):
    wrong = [_shifted(p, 0.3) for p in gt_packets[:4]]
    mapper = TSDFMapper(TSDFConfig(**GRID), bounds=room.bounds())
    _fuse(mapper, wrong)
    assert mapper.step()["pending_keyframes"] == 0
    mapper.add_packet(wrong[-1])  # unchanged: nothing to do
    assert mapper.step()["reintegrated"] == 0.0
    _fuse(mapper, gt_packets)  # the first keyframes come back with their true poses
    ids, poses = mapper.keyframe_poses()
    assert torch.equal(poses, torch.stack([gt_tsdf._latest[i].pose for i in ids.tolist()]))
    tsdf, weight, color = mapper.volume.volumes()
    ref_tsdf, ref_weight, ref_color = gt_tsdf.volume.volumes()
    np.testing.assert_allclose(weight, ref_weight, atol=1e-4)
    seen = ref_weight > 0.5
    np.testing.assert_allclose(tsdf[seen], ref_tsdf[seen], atol=1e-4)
    np.testing.assert_allclose(color[seen], ref_color[seen], atol=1e-4)


def test_unobserved_voxels_make_no_surface():
    volume = TSDFVolume(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), voxels=16)
    tsdf = volume.tsdf.reshape(volume.shape)
    weight = volume.weight.reshape(volume.shape)
    tsdf[:10] = -0.5  # observed and behind a surface; next to never-observed voxels (tsdf 1)
    weight[:10] = 1.0
    assert len(extract_mesh(volume).faces) == 0
    tsdf[:5] = 0.5  # a real zero crossing between x = 4 and 5
    mesh = extract_mesh(volume)
    assert len(mesh.faces) > 0
    x = (mesh.vertices[:, 0] - volume.origin[0]) / volume.voxel_size
    np.testing.assert_allclose(x, 4.5, atol=1e-5)


def test_embree_and_trimesh_ray_casting_agree(room, gt_tsdf):
    pytest.importorskip("embreex")
    mesh = gt_tsdf.mesh()
    pose = torch.from_numpy(room.poses[33])
    small = room.intrinsics.scaled(24, 18)  # trimesh's own intersector is slow
    fast = MeshRenderer(mesh, backend="embree").render(pose, small)
    slow = MeshRenderer(mesh, backend="trimesh").render(pose, small)
    both = torch.isfinite(fast.depth) & torch.isfinite(slow.depth)
    assert both.float().mean() > 0.95 and (torch.isfinite(fast.depth) == torch.isfinite(slow.depth)).float().mean() > 0.99
    assert torch.allclose(fast.depth[both], slow.depth[both], atol=1e-4)
    assert (fast.rgb[both] - slow.rgb[both]).abs().max() < 1e-3


def test_save_writes_a_coloured_mesh_and_empty_maps_render_nothing(tmp_path, room, gt_tsdf):
    gt_tsdf.save(tmp_path)
    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert len(mesh.faces) == len(gt_tsdf.mesh().faces) > 1000
    assert mesh.visual.vertex_colors[:, :3].std() > 10
    empty = TSDFMapper(TSDFConfig(voxels=16))
    assert empty.step()["fused_keyframes"] == 0
    render = empty.render(torch.eye(4), room.intrinsics)
    assert render.depth.shape == (48, 64) and torch.isnan(render.depth).all()


def test_bounds_from_the_depths_when_none_are_given(room, gt_packets):
    mapper = TSDFMapper(TSDFConfig(voxels=32, bounds_padding=0.1))
    mapper.add_packet(gt_packets[0])
    mapper.step()
    volume = mapper.volume
    far_corner = volume.origin + volume.voxel_size * (np.array(volume.shape) - 1)
    frame = gt_packets[0].frame_ids[0].item()
    rays = room.intrinsics.rays(dtype=torch.float64).reshape(-1, 3).numpy() * room.depth(frame).reshape(-1, 1)
    points = rays @ room.poses[frame][:3, :3].T + room.poses[frame][:3, 3]
    inside = np.all((points >= volume.origin) & (points <= far_corner), axis=1)
    assert inside.mean() > 0.99
    assert (far_corner - volume.origin).max() < 1.5 * (points.max(0) - points.min(0)).max() + 4 * volume.truncation


@pytest.mark.parametrize(
    "config_cls, values, message",
    [
        (TSDFConfig, {"voxels": 4}, "mapper.voxels"),
        (TSDFConfig, {"truncation_voxels": 1.5}, "mapper.truncation_voxels"),
        (SigmaFusionConfig, {"weighting": "inverse_depth"}, "mapper.weighting"),
        (SigmaFusionConfig, {"max_sigma": -0.1}, "mapper.max_sigma"),
        (SigmaFusionConfig, {"voxels": 4}, "mapper.voxels"),  # the base class's checks too
    ],
)
def test_bad_config_values_are_named_when_the_config_is_made(config_cls, values, message):
    with pytest.raises(ConfigError, match=message):
        config_cls(**values)


def test_packets_without_depth_are_refused(room):
    tracker = OracleTracker(OracleTrackerConfig(depth="none"), ground_truth=room)
    packet = tracker.track(room.frame(0).observation())
    with pytest.raises(ValueError, match="no depth maps.*depth: none"):
        TSDFMapper(TSDFConfig(voxels=16)).add_packet(packet)
