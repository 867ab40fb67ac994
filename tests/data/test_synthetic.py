"""The synthetic benchmark: deterministic, exact, safe to generate concurrently and after crashes."""

from __future__ import annotations

import logging
import multiprocessing
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nerfslam.config.registry import build
from nerfslam.data.synthetic import generate as generate_module
from nerfslam.data.synthetic.dataset import SyntheticConfig, ensure_scene, scene_folder
from nerfslam.data.synthetic.generate import camera_intrinsics, generate_scene
from nerfslam.data.synthetic.render import SceneRenderer
from nerfslam.data.synthetic.scenes import SCENES, build_scene
from nerfslam.data.synthetic.textures import TextureAtlas
from nerfslam.data.synthetic.trajectory import handheld_trajectory


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_generation_is_byte_identical(tiny_scene, tiny_params, tmp_path):
    again = generate_scene(tmp_path / "again", **tiny_params)
    first, second = _files(tiny_scene), _files(again)
    assert sorted(first) == sorted(second)
    assert len([f for f in first if f.startswith("results/frame")]) == tiny_params["frames"]
    assert {"traj.txt", "cam_params.json", "mesh.ply", "scene.json"} <= set(first)
    assert all(first[name] == second[name] for name in first)


def test_another_seed_gives_another_scene(tiny_scene, tiny_params, tmp_path):
    other = generate_scene(tmp_path / "other", **{**tiny_params, "seed": 1})
    assert _files(other)["traj.txt"] != _files(tiny_scene)["traj.txt"]


def test_at_least_eight_scenes_all_keep_the_camera_clear():
    assert len(SCENES) >= 8 and "diorama" in SCENES
    K = camera_intrinsics(32, 24)
    rooms = set()
    for name in SCENES:
        scene = build_scene(name, seed=0, frames=200)
        rooms.add(tuple(scene.room.round(3)))
        renderer = SceneRenderer(scene, K, supersample=1)
        for k in (0, 100, 199):
            _, depth = renderer.render(scene.trajectory[k])
            assert depth.min() > 0.3, f"{name} frame {k}: a surface {depth.min():.2f} m from the camera"
        assert len(scene.rotation) > 8, f"{name}: only {len(scene.rotation)} primitives"
    assert len(rooms) == len(SCENES)


def test_render_depth_matches_reference_ray_casting():
    """Depth is z-depth of the first hit, against trimesh's numpy ray-triangle intersection."""
    scene = build_scene("diorama", seed=0, frames=30)
    K = camera_intrinsics(40, 30)
    c2w = scene.trajectory[20]
    _, depth = SceneRenderer(scene, K, supersample=1).render(c2w)
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, [K.width, K.height], size=(60, 2))
    cam = np.stack([(pixels[:, 0] - K.cx) / K.fx, (pixels[:, 1] - K.cy) / K.fy, np.ones(len(pixels))], 1)
    dirs = cam @ c2w[:3, :3].T
    reference = trimesh.ray.ray_triangle.RayMeshIntersector(scene.mesh)
    locations, index_ray, _ = reference.intersects_location(np.tile(c2w[:3, 3], (len(dirs), 1)), dirs,
                                                            multiple_hits=False)
    expected = np.full(len(dirs), np.nan)
    expected[index_ray] = (locations - c2w[:3, 3]) @ c2w[:3, 2]
    assert np.isfinite(expected).all()
    np.testing.assert_allclose(depth[pixels[:, 1], pixels[:, 0]], expected, rtol=1e-5, atol=1e-5)


def test_texture_lookup_reads_texels_and_mirrors():
    rng = np.random.default_rng(0)
    image = rng.random((16, 8, 3), dtype=np.float32)
    atlas = TextureAtlas.build([np.zeros((4, 4, 3), np.float32), image])
    j, i = np.mgrid[0:16, 0:8]
    u, v = i.ravel() + 0.5, j.ravel() + 0.5
    one = np.ones(u.size, dtype=np.int64)
    np.testing.assert_allclose(atlas.sample(one, u, v, np.zeros(u.size)), image[j.ravel(), i.ravel()], atol=1e-6)
    # Mirrored repeat: the texel left of column 0 is column 0, the one past the last is the last.
    mirrored = atlas.sample(one, u * 0 - 0.5, v, np.zeros(u.size))
    np.testing.assert_allclose(mirrored, image[j.ravel(), 0], atol=1e-6)
    # Level 1 averages 2x2 blocks; at its texel centres the lookup returns those averages.
    level1 = image.reshape(8, 2, 4, 2, 3).mean(axis=(1, 3))
    jj, ii = np.mgrid[0:8, 0:4]
    got = atlas.sample(one[: jj.size], 2 * ii.ravel() + 1.0, 2 * jj.ravel() + 1.0, np.ones(jj.size))
    np.testing.assert_allclose(got, level1[jj.ravel(), ii.ravel()], atol=1e-6)


def test_trajectory_is_smooth_and_turns():
    rng = np.random.default_rng(0)
    poses = handheld_trajectory(np.array([5.0, 5.0, 2.8]), 200, 30.0, rng)
    steps = np.linalg.inv(poses[:-1]) @ poses[1:]
    assert np.linalg.norm(steps[:, :3, 3], axis=1).max() < 0.05
    angles = np.degrees(np.arccos(np.clip((np.trace(steps[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angles.max() < 3.0
    yaw = np.unwrap(np.arctan2(poses[:, 1, 2], poses[:, 0, 2]))
    assert np.ptp(np.degrees(yaw)) > 60  # it pans, not only translates
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (200, 1, 1)),
                               atol=1e-9)


def test_crash_mid_generation_leaves_nothing(tmp_path, tiny_params, monkeypatch):
    calls = []

    def failing_render(self, c2w):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("simulated crash")
        return original(self, c2w)

    original = SceneRenderer.render
    monkeypatch.setattr(generate_module.SceneRenderer, "render", failing_render)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate_scene(tmp_path / "scene", **tiny_params)
    assert list(tmp_path.iterdir()) == []


def _ensure(config: SyntheticConfig) -> str:
    return str(ensure_scene(config))


def test_concurrent_generation_gives_one_complete_scene(tmp_path):
    config = SyntheticConfig(name="synthetic", cache_dir=str(tmp_path), frames=3, width=32, height=24)
    with multiprocessing.get_context("fork").Pool(2) as pool:
        folders = pool.map(_ensure, [config, config])
    assert folders[0] == folders[1] == str(scene_folder(config))
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == [Path(folders[0]).name]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    assert len(build("dataset", config)) == 3


def test_dataset_generates_once_then_reads_through_replica(tmp_path, caplog):
    config = SyntheticConfig(name="synthetic", cache_dir=str(tmp_path), frames=4, width=32, height=24, stride=2)
    with caplog.at_level(logging.INFO):
        first = build("dataset", config)
    assert "generating into" in caplog.text and str(tmp_path) in caplog.text
    stamp = (scene_folder(config) / "traj.txt").stat().st_mtime_ns
    caplog.clear()
    with caplog.at_level(logging.INFO):
        second = build("dataset", config)
    assert "using" in caplog.text
    assert (scene_folder(config) / "traj.txt").stat().st_mtime_ns == stamp
    assert first.name == second.name == "diorama" and len(second) == 2
    assert second.ground_truth.mesh_path == scene_folder(config) / "mesh.ply"
    np.testing.assert_array_equal(first[1].rgb, second[1].rgb)


def test_cache_folder_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("NERFSLAM_CACHE", str(tmp_path / "env-cache"))
    folder = scene_folder(SyntheticConfig(name="synthetic"))
    assert folder.parent == tmp_path / "env-cache"


def test_novel_views_lie_off_the_path_see_only_clear_surfaces_and_load_as_ground_truth(tiny_scene):
    from nerfslam.data.formats.replica import ReplicaConfig
    from nerfslam.data.synthetic.generate import NOVEL_MIN_DEPTH_M, NOVEL_OFFSET_M, NOVEL_TURN_DEG, NOVEL_VIEWS
    from nerfslam.config.registry import build

    sequence = build("dataset", ReplicaConfig(name="replica", path=str(tiny_scene)))
    novel = sequence.ground_truth.novel_views
    assert novel is not None and len(novel) == NOVEL_VIEWS and novel.intrinsics == sequence.intrinsics
    path = sequence.ground_truth.poses
    for v in range(len(novel)):
        frame = novel[v]
        assert (frame.depth > NOVEL_MIN_DEPTH_M).all() and frame.rgb.shape == (*frame.depth.shape, 3)
        # some path pose is within the drawn offset and turn of it: the one it was drawn from
        offsets = np.linalg.norm(path[:, :3, 3] - frame.c2w[:3, 3], axis=1)
        turns = np.degrees(np.arccos(np.clip((np.trace(path[:, :3, :3].transpose(0, 2, 1) @ frame.c2w[:3, :3],
                                                       axis1=1, axis2=2) - 1) / 2, -1, 1)))
        drawn = (offsets >= NOVEL_OFFSET_M[0] - 1e-6) & (offsets <= NOVEL_OFFSET_M[1] + 1e-6) & \
                (turns >= NOVEL_TURN_DEG[0] - 1e-3) & (turns <= NOVEL_TURN_DEG[1] + 1e-3)
        assert drawn.any(), v
    # a tracker reading the sequence never meets them: frames are the path's only
    assert len(sequence) == len(path)
