"""A map as a mesh in the world frame: fusing renders, the Sim(3), the export and show commands on a
finished run, and the 3D view in a real headless browser."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch
import trimesh

from box_room import BOX, ROOM, BoxRoom, render
from figure_sweep import tiny_sweep
from nerfslam.cli import main
from nerfslam.eval.mesh_metrics import mesh_metrics, subdivided
from nerfslam.geometry.align import Sim3
from nerfslam.interfaces import Render
from nerfslam.mapping.nerf.meshing import fused_renders_mesh
from nerfslam.mesh.export import world_mesh
from nerfslam.mesh.visibility import cull_unseen
from nerfslam.viz.run_files import open_sequence


def box_room_mesh() -> trimesh.Trimesh:
    room = trimesh.creation.box(bounds=ROOM)
    room.invert()  # seen from inside
    return trimesh.util.concatenate([room, trimesh.creation.box(bounds=BOX)])


def test_fused_renders_reproduce_the_rendered_surface():
    """What NeRFMapper.mesh does, with exact renders of the box room: the mesh is within a fraction
    of a voxel of the room, and completes what the cameras saw."""
    room = BoxRoom(frames=24, width=64, height=48)
    poses = torch.as_tensor(room.poses)

    def exact(c2w, intrinsics):
        rgb, depth = render(c2w.double().numpy(), intrinsics)
        return Render(torch.from_numpy(rgb), torch.from_numpy(depth).masked_fill(torch.from_numpy(depth) <= 0, torch.nan))

    resolution = 96
    fused = fused_renders_mesh(exact, poses, room.intrinsics, ROOM + [[-0.05] * 3, [0.05] * 3], resolution)
    voxel_cm = 100 * (ROOM[1] - ROOM[0]).max() / resolution
    seen = cull_unseen(subdivided(box_room_mesh()), room.poses, room.intrinsics)
    scores = mesh_metrics(fused, seen, samples=20000)
    assert scores["accuracy_cm"] < 0.5 * voxel_cm
    assert scores["completion_ratio"] > 95.0


def test_world_mesh_undoes_the_map_frame():
    """A map frame that is the world scaled by 0.5, turned and moved: the exported mesh is back on
    the world mesh, in metres."""
    world = box_room_mesh()
    room = BoxRoom(frames=12, width=32, height=24)
    rotation = torch.as_tensor(trimesh.transformations.rotation_matrix(0.7, [0.3, 1.0, 0.2])[:3, :3])
    to_world = Sim3(2.0, rotation, torch.tensor([0.5, -1.0, 3.0], dtype=torch.float64))
    to_map = to_world.inverse()
    map_mesh = world.copy()
    map_mesh.vertices = to_map.apply_points(torch.as_tensor(world.vertices)).numpy()
    exported = world_mesh(map_mesh, to_map.apply_poses(torch.as_tensor(room.poses)), room.intrinsics, to_world)
    assert exported.frame == "world" and exported.units == "m" and len(exported.mesh.faces) > 0
    np.testing.assert_allclose(exported.keyframe_c2w, room.poses, atol=1e-9)
    assert mesh_metrics(exported.mesh, world, samples=5000)["accuracy_cm"] < 1e-6


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    return tiny_sweep(tmp_path_factory.getbasetemp() / "figure_sweep")


def test_a_run_scores_and_saves_its_mesh(sweep):
    run = sweep / "runs" / "sigma-fusion"
    results = json.loads((run / "results.json").read_text())
    mesh = results["metrics"]["mesh"]
    assert set(mesh) == {"accuracy_cm", "completion_cm", "completion_ratio"}
    assert 0 < mesh["accuracy_cm"] < 50 and 0 < mesh["completion_ratio"] <= 100
    info = json.loads((run / "mesh_world.json").read_text())
    assert info["frame"] == "world" and info["units"] == "m" and info["faces"] > 0


def test_export_command_writes_the_mesh_and_its_frame(sweep, tmp_path, capsys):
    run = sweep / "runs" / "tsdf-fusion"
    out = tmp_path / "map.ply"
    assert main(["export", str(run), "--out", str(out)]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["frame"] == "world" and info["faces"] <= info["faces_before_culling"]
    mesh = trimesh.load(out, process=False)
    assert len(mesh.faces) == info["faces"] and mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    room = open_sequence(run).ground_truth.bounds()  # in the world frame, in metres
    middle = np.median(mesh.vertices, axis=0)
    assert (middle > room[0]).all() and (middle < room[1]).all()


def test_export_errors_name_the_folder(sweep, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["export", str(tmp_path)])
    assert exit_.value.code == 2 and "no config.yaml" in capsys.readouterr().err
    bare = tmp_path / "bare"
    shutil.copytree(sweep / "runs" / "tsdf-fusion", bare, ignore=shutil.ignore_patterns("mesh*.ply"))
    assert main(["export", str(bare)]) == 2
    assert "log.save_mapper" in capsys.readouterr().err


@pytest.mark.parametrize("command, out, message", [
    ("export", "a_folder", "is a folder; give the file to write"),
    ("export", "missing/mesh.ply", "missing does not exist"),
    ("show", "a_file/view", "a_file is a file, not a folder"),
])
def test_an_unusable_out_is_refused_before_any_work_naming_it(sweep, tmp_path, capsys, command, out, message):
    (tmp_path / "a_folder").mkdir()
    (tmp_path / "a_file").write_text("")
    with pytest.raises(SystemExit) as exit_:
        main([command, str(sweep / "runs" / "tsdf-fusion"), "--out", str(tmp_path / out)])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not list(tmp_path.glob("**/*.tmp"))


def _png_has_content(image: np.ndarray) -> bool:
    """Not one flat colour: a good share of the pixels differ from the background (the corner's)."""
    differs = np.abs(image.astype(int) - image[0, 0].astype(int)).sum(axis=-1) > 30
    return differs.mean() > 0.05


def test_show_writes_a_page_and_a_picture(sweep, tmp_path):
    run = sweep / "runs" / "sigma-fusion"
    assert main(["show", str(run), "--out", str(tmp_path)]) == 0
    page = (tmp_path / "view.html").read_text()
    assert "<script" in page and "http" not in page.split("<script")[1]  # fetches nothing
    assert _png_has_content(cv2.imread(str(tmp_path / "view.png")))


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (.ci/run installs Debian's chromium)")
def test_the_page_draws_in_a_headless_browser_without_errors(sweep, tmp_path):
    sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright
    run = sweep / "runs" / "sigma-fusion"
    main(["show", str(run), "--out", str(tmp_path)])
    messages = []
    with sync_playwright() as p:
        # Software WebGL (SwiftShader), and none of Chromium's background connections on a closed network.
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run"])
        try:
            page = browser.new_page(viewport={"width": 640, "height": 480})
            page.on("console", lambda m: messages.append(f"{m.type}: {m.text}") if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda e: messages.append(f"page error: {e}"))
            page.goto((tmp_path / "view.html").as_uri())
            ready = page.wait_for_function("window.viewerReady", timeout=60_000).json_value()
            shot = page.screenshot()
        finally:
            browser.close()
    assert messages == []
    faces = json.loads((run / "mesh_world.json").read_text())["faces"]
    assert ready["triangles"] == faces and "keyframe cameras" in ready["lines"]
    image = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_COLOR)
    assert _png_has_content(image[120:, :])  # below the legend
