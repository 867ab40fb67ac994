
import numpy as np
import pytest
import torch

from box_room import ROOM, BoxRoom
from nerf_scene import perturb, room_packet
from nerfslam.config.registry import lookup
from nerfslam.geometry.bounds import bounds_from_views, pad_bounds
from nerfslam.mapping.nerf.mapper import NeRFMapper, NeRFMapperConfig

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = dict(
    num_levels=6, log2_table_size=13, base_resolution=8, max_resolution=96, rays_per_batch=512,
    samples_per_ray=32, render_chunk=500,
)


@pytest.fixture(scope="module")
def room():
    return BoxRoom(frames=8, width=32, height=24)


def _mapper(room, **kw):
    return NeRFMapper(NeRFMapperConfig(**{**TINY, **kw}), seed=0, bounds=ROOM)


def test_registered_as_nerf():
    assert lookup("mapper", "nerf").component_cls is NeRFMapper


@pytest.mark.parametrize("sampler", ["stratified", "occupancy"])
def test_training_reduces_the_loss_and_renders(room, sampler):
    mapper = _mapper(room, sampler=sampler, depth_loss="raw", occupancy_warmup=16, occupancy_update_every=8,
                     occupancy_step=0.06, occupancy_resolution=32, occupancy_max_samples=96)
    mapper.add_packet(room_packet(room, range(0, 8, 2)))
    losses = [mapper.step()["loss"] for _ in range(60)]
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5])
    render = mapper.render(torch.from_numpy(room.poses[2]).float(), room.intrinsics)
    assert render.rgb.shape == (24, 32, 3) and render.depth.shape == (24, 32)
    assert ((render.rgb >= 0) & (render.rgb <= 1)).all()
    # After a short run the depth is already roughly right (the walls are 1-3.5 m away).
    error = (render.depth - torch.from_numpy(room.depth(2))).abs()
    assert torch.nanmedian(error) < 0.5
    # Skipping the colour of samples lighter than min_sample_weight changes a pixel by at most
    # samples x min_sample_weight.
    mapper.config.min_sample_weight = 0.0
    exact = mapper.render(torch.from_numpy(room.poses[2]).float(), room.intrinsics)
    assert (exact.rgb - render.rgb).abs().max() <= 32 * 1e-4 + 1e-5
    torch.testing.assert_close(exact.depth, render.depth, equal_nan=True)


def test_depth_is_nan_where_nothing_is_hit(room):
    mapper = _mapper(room)
    mapper.add_packet(room_packet(room, [0]))
    mapper.build_field()
    # Density e^-20 everywhere: an empty scene, nothing to terminate on.
    with torch.no_grad():
        mapper.field.density_mlp[-1].bias.fill_(-20.0)
    render = mapper.render(torch.from_numpy(room.poses[0]).float(), room.intrinsics)
    assert torch.isnan(render.depth).all() and (render.rgb < 1e-6).all()


def test_resent_keyframes_overwrite_and_corrections_follow_the_prior(room):
    mapper = _mapper(room, refine_poses=True, lr_pose=1e-2)
    mapper.add_packet(room_packet(room, [0, 1]))
    for _ in range(3):
        mapper.step()
    twists = mapper.poses.twists.detach().clone()
    assert twists.abs().sum() > 0  # gradients reached the pose corrections
    # Re-send keyframe 1 with a new image and a moved prior, keyframe 0 unchanged, and add keyframe 2.
    moved = perturb(torch.from_numpy(room.poses[[1]]).float(), 0.01, 0.02)
    resent = room_packet(room, [0, 1, 2], poses=torch.cat([torch.from_numpy(room.poses[[0]]).float(), moved, torch.from_numpy(room.poses[[2]]).float()]))
    resent.images[1] = 0.25
    mapper.add_packet(resent)
    ids, poses = mapper.keyframe_poses()
    assert ids.tolist() == [0, 1, 2] and len(mapper.keyframes) == 3
    assert (mapper.keyframes.images[1] == 0.25).all()
    torch.testing.assert_close(mapper.keyframes.poses[1], moved[0])
    # Keyframe 0 keeps its correction, keyframe 1's is reset with its moved prior, keyframe 2 starts at 0.
    torch.testing.assert_close(mapper.poses.twists[0].detach(), twists[0])
    assert mapper.poses.twists[1:].abs().sum() == 0
    torch.testing.assert_close(poses[1], moved[0])
    mapper.step()
    assert mapper.poses.twists[2].abs().sum() > 0


def test_pose_corrections_stay_zero_without_refinement(room):
    mapper = _mapper(room)
    mapper.add_packet(room_packet(room, [0, 1]))
    mapper.step()
    assert mapper.poses.twists.abs().sum() == 0
    torch.testing.assert_close(mapper.keyframe_poses()[1], torch.from_numpy(room.poses[[0, 1]]).float())


def test_bounds_from_views_enclose_the_scene(room):
    packet = room_packet(room, [0, 3, 7])
    bounds = bounds_from_views(packet.poses, packet.depths, packet.intrinsics)
    assert bounds.shape == (2, 3)
    # The room is 4 x 2 x 4; seen from inside, the box reaches close to its walls.
    centres = packet.poses[:, :3, 3].numpy()
    assert (bounds[0] <= centres.min(0)).all() and (bounds[1] >= centres.max(0)).all()
    assert (bounds[0] > ROOM[0] - 1.0).all() and (bounds[1] < ROOM[1] + 1.0).all()
    assert (bounds[1] - bounds[0]).min() > 1.4
    # The mapper's box covers every keyframe received before its first step, not the first packet's.
    mapper = NeRFMapper(NeRFMapperConfig(**TINY, bounds_padding=0.1), seed=0, bounds=None)
    mapper.add_packet(room_packet(room, [0]))
    mapper.add_packet(room_packet(room, [3, 7]))
    assert mapper.field is None
    mapper.step()
    np.testing.assert_allclose(mapper.bounds, bounds + [-0.1 * (bounds[1] - bounds[0]), 0.1 * (bounds[1] - bounds[0])])
    first_only = bounds_from_views(packet.poses[:1], packet.depths[:1], packet.intrinsics)
    assert np.abs(first_only - bounds).max() > 0.1
    # Given bounds are padded the same way.
    np.testing.assert_allclose(pad_bounds(ROOM, 0.05), [[-2.2, -1.1, -2.2], [2.2, 1.1, 2.2]])
    given = NeRFMapper(NeRFMapperConfig(**TINY), seed=0, bounds=ROOM)
    np.testing.assert_allclose(given.field.bounds.numpy(), pad_bounds(ROOM, 0.05), rtol=1e-6)


def test_bad_configs_and_missing_inputs_raise(room):
    mapper = _mapper(room)
    with pytest.raises(RuntimeError, match="no keyframes"):
        mapper.step()
    with pytest.raises(ValueError, match="mapper.sampler"):
        NeRFMapperConfig(sampler="grid")
    with pytest.raises(ValueError, match="mapper.rays_per_batch"):
        NeRFMapperConfig(rays_per_batch=0)
    nodepth = room_packet(room, [0])
    nodepth.depths = nodepth.depth_variances = None
    with pytest.raises(ValueError, match="carries no depths"):
        mapper.add_packet(nodepth)
    blind = _mapper(room, depth_loss="none")
    blind.add_packet(nodepth)
    assert blind.step()["loss_depth"] == 0


def test_save_writes_a_loadable_checkpoint(room, tmp_path):
    mapper = _mapper(room, refine_poses=True)
    mapper.add_packet(room_packet(room, [0, 1]))
    mapper.step()
    mapper.save(tmp_path)
    checkpoint = torch.load(tmp_path / "nerf_mapper.ckpt", weights_only=False)
    assert checkpoint["frame_ids"].tolist() == [0, 1] and checkpoint["pose_twists"].shape == (2, 6)
    table = mapper.field.grid.table
    torch.testing.assert_close(checkpoint["field"]["grid.table"].float(), table.detach(), atol=1e-3, rtol=1e-3)
    assert not list(tmp_path.glob("*.tmp"))
    # The loaded map meshes as the live one does: same poses, intrinsics, box and field.
    loaded = NeRFMapper.load(tmp_path)
    assert loaded.keyframes.intrinsics == mapper.keyframes.intrinsics
    live_mesh, loaded_mesh = mapper.mesh(32), loaded.mesh(32)
    assert len(live_mesh.faces) > 0
    np.testing.assert_allclose(loaded_mesh.vertices, live_mesh.vertices, atol=0.05)


def test_keyframe_store_keeps_every_keyframe_of_sliding_windows():
    from nerfslam.mapping.nerf.keyframes import KeyframeStore

    room = BoxRoom(frames=12, width=16, height=12)
    store = KeyframeStore()
    for k in range(12):  # windows of 4 keyframes, one new per packet, as a tracker sends them
        store.add(room_packet(room, range(max(0, k - 3), k + 1)))
    assert len(store) == 12 and store.frame_ids.tolist() == list(range(12))
    for i in (0, 5, 11):
        torch.testing.assert_close(store.images[i], torch.from_numpy(room.rgb(i)))
        torch.testing.assert_close(store.poses[i], torch.from_numpy(room.poses[i]).float())
    batch = store.sample(4000, torch.Generator().manual_seed(0))
    assert set(batch.keyframe.tolist()) == set(range(12))
    # Each sampled pixel carries its own keyframe's colour and depth.
    k, d = batch.keyframe[0].item(), batch.depth[0].item()
    assert d in torch.from_numpy(room.depth(k))


def test_a_non_finite_loss_skips_the_update_instead_of_poisoning_the_field(room, monkeypatch):
    import nerfslam.mapping.nerf.mapper as mapper_module

    mapper = _mapper(room)
    mapper.add_packet(room_packet(room, [0, 1]))
    mapper.build_field()
    before = [p.detach().clone() for p in mapper.field.parameters()]
    monkeypatch.setattr(mapper_module, "rgb_loss", lambda pred, target: torch.tensor(float("nan")))
    stats = mapper.step()
    assert stats["skipped_steps"] == 1.0 and mapper.iteration == 0
    assert all(torch.equal(a, b) for a, b in zip(before, mapper.field.parameters()))


def test_bucketed_colour_rows_change_neither_the_loss_nor_the_gradients(room, monkeypatch):
    """The colour MLP runs on a padded row count (oneDNN caches a primitive per shape); the padded
    rows' colours are dropped, so a step must equal the unpadded one."""
    import nerfslam.mapping.nerf.mapper as mapper_module

    def one_step(bucket):
        monkeypatch.setattr(mapper_module, "row_bucket", bucket)
        mapper = _mapper(room, mlp_precision="float32", depth_loss="raw", min_sample_weight=0.02)
        mapper.add_packet(room_packet(room, range(0, 8, 2)))
        for _ in range(3):
            mapper.step()  # trained a little, so that some samples weigh less than min_sample_weight
        mapper.optimizer.step = lambda: None  # keep the gradients of the next step, not its update
        stats = mapper.step()
        return stats["loss"], [p.grad.clone() for p in mapper.field.parameters()]

    padded_rows = []
    loss, grads = one_step(lambda n: padded_rows.append(n) or n + 97)
    exact_loss, exact_grads = one_step(lambda n: n)
    assert any(n + 97 <= 32 * 512 for n in padded_rows)  # some steps really ran padded rows
    assert loss == pytest.approx(exact_loss, rel=1e-6)
    for grad, exact in zip(grads, exact_grads):
        torch.testing.assert_close(grad, exact, rtol=1e-5, atol=1e-7)


def test_row_bucket_rounds_up_to_a_few_sizes_per_octave():
    from nerfslam.mapping.nerf.mlp import ROW_BUCKETS_PER_OCTAVE, row_bucket

    sizes = [row_bucket(n) for n in range(1, 200_000, 7)]
    assert all(n <= b <= max(n + 256, n * (1 + 1 / ROW_BUCKETS_PER_OCTAVE))
               for n, b in zip(range(1, 200_000, 7), sizes))
    assert len(set(sizes)) < 16 * 10 + 16  # ~16 per octave over ~10 octaves, not one per count


def test_renders_skip_empty_cells_and_change_the_image_by_less_than_their_opacity(room):
    mapper = _mapper(room, depth_loss="raw")
    mapper.add_packet(room_packet(room, range(0, 8, 2)))
    for _ in range(60):
        mapper.step()
    pose = torch.from_numpy(room.poses[3]).float()
    mapper.config.render_skip_alpha = 0.0
    exact = mapper.render(pose, room.intrinsics)
    mapper.config.render_skip_alpha = 1e-3
    mapper.render(pose, room.intrinsics)  # takes the density snapshot of this iteration
    evaluated = []
    density_and_features = mapper.field.density_and_features
    mapper.field.density_and_features = lambda points: evaluated.append(len(points)) or density_and_features(points)
    skipping = mapper.render(pose, room.intrinsics)
    all_samples = room.intrinsics.width * room.intrinsics.height * TINY["samples_per_ray"]
    assert sum(evaluated) < 0.8 * all_samples  # the walls' room is mostly empty after 60 steps
    # each skipped sample had an opacity below 1e-3: a pixel moves by less than samples x 1e-3
    assert (skipping.rgb - exact.rgb).abs().max() < TINY["samples_per_ray"] * 1e-3
    assert (skipping.rgb - exact.rgb).abs().mean() < 1e-3
    assert torch.nanmedian((skipping.depth - exact.depth).abs()) < 1e-3


def test_a_render_with_too_few_empty_samples_to_save_a_row_bucket_evaluates_every_sample(room):
    from nerfslam.mapping.nerf.occupancy import cell_indices

    mapper = _mapper(room, depth_loss="raw")
    mapper.add_packet(room_packet(room, range(0, 8, 2)))
    mapper.step()
    pose = torch.from_numpy(room.poses[3]).float()
    mapper.config.render_skip_alpha = 0.0
    evaluated = []
    density_and_features = mapper.field.density_and_features
    mapper.field.density_and_features = lambda points: evaluated.append(points) or density_and_features(points)
    exact = mapper.render(pose, room.intrinsics)
    # A snapshot in which only the cell of one sample of the first chunk is empty (a foggy map).
    resolution = mapper.config.render_grid_resolution
    cells = cell_indices(evaluated[0], mapper.field.bounds, resolution)
    hit, counts = cells.unique(return_counts=True)
    occupied = torch.ones(resolution**3, dtype=torch.bool)
    occupied[hit[counts.argmin()]] = False
    assert counts.min() < len(cells) / 256  # fewer empty samples than a row bucket's granularity
    mapper.config.render_skip_alpha = 1e-3
    mapper._render_grid = (mapper.iteration, occupied)
    evaluated.clear()
    whole = mapper.render(pose, room.intrinsics)
    # Every sample evaluated, in its own order (compacting would put the empty cell's rows last and
    # give them density 0).
    assert sum(len(points) for points in evaluated) == room.intrinsics.width * room.intrinsics.height * TINY["samples_per_ray"]
    assert torch.equal(cell_indices(evaluated[0], mapper.field.bounds, resolution), cells)
    assert torch.equal(whole.rgb, exact.rgb) and torch.equal(whole.depth.nan_to_num(), exact.depth.nan_to_num())


def test_bucketed_rows_are_the_mask_then_distinct_padding_to_a_bucket():
    from nerfslam.mapping.nerf.mapper import bucketed_rows
    from nerfslam.mapping.nerf.mlp import row_bucket

    mask = torch.rand(10_000, generator=torch.Generator().manual_seed(0)) < 0.37
    active, rows = bucketed_rows(mask)
    assert torch.equal(active, torch.nonzero(mask)[:, 0])
    assert torch.equal(rows[: active.numel()], active) and rows.numel() == row_bucket(active.numel())
    assert rows.unique().numel() == rows.numel() and not mask[rows[active.numel():]].any()
    full = torch.ones(300, dtype=torch.bool)
    assert bucketed_rows(full)[1].numel() == 300  # never more rows than there are


@pytest.mark.parametrize("stride, views", [(1, [0, 1, 2, 3, 4, 5, 6]), (3, [0, 3, 6]), (4, [0, 4, 6]), (9, [0, 6])])
def test_the_mesh_fuses_every_stride_th_keyframe_and_the_last(room, stride, views):
    mapper = _mapper(room, mesh_view_stride=stride)
    mapper.add_packet(room_packet(room, range(7)))
    mapper.step()
    rendered = []
    render = mapper.render
    mapper.render = lambda c2w, intrinsics: rendered.append(c2w) or render(c2w, intrinsics)
    mapper.mesh(16)
    _, poses = mapper.keyframe_poses()
    assert len(rendered) == len(views)
    for c2w, view in zip(rendered, views):
        torch.testing.assert_close(c2w, poses[view])
    with pytest.raises(ValueError, match="mapper.mesh_view_stride"):
        NeRFMapperConfig(mesh_view_stride=0)


@pytest.mark.parametrize("override, key", [("mapper.sh_degree=0", "mapper.sh_degree"), ("mapper.sh_degree=6", "mapper.sh_degree"),
                                           ("mapper.hidden_dim=0", "mapper.hidden_dim"), ("mapper.num_levels=0", "mapper.num_levels"),
                                           ("mapper.base_resolution=4096", "mapper.base_resolution"),
                                           ("mapper.color_layers=-1", "mapper.color_layers")])
def test_a_bad_field_setting_fails_as_the_config_loads(override, key):
    """Not at the mapper's first step, after the whole sequence was tracked (sh_degree 0 was a
    KeyError there, hidden_dim 0 a oneDNN error)."""
    from pathlib import Path

    from nerfslam.config import ConfigError, load_experiment

    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_experiment(Path(__file__).resolve().parents[3] / "conf" / "slam.yaml", [override])
