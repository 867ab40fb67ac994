"""``nerfslam-exp show RUN_DIR``: a run's mesh with its keyframe cameras and trajectories, as a
self-contained interactive HTML page and a PNG from a fixed viewpoint.

The page is plain WebGL 2 (``viewer.html`` beside this file, ~200 lines, no library): pyvista's own
HTML export needs trame-pyvista and trame-vtk and writes a page of several MB of vtk.js, for what a
few shaders and an orbit camera do.  The PNG is rendered off-screen by pyvista, from the viewpoint
the page opens with: behind and above the scene, along the cameras' mean viewing direction, with
their mean up direction up (so no dataset's axis convention is assumed).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
from pathlib import Path

import numpy as np
import torch
import trimesh

from nerfslam.atomic import atomic_write
from nerfslam.geometry.align import Sim3
from nerfslam.mesh.export import MESH_FILE, export_run, saved_keyframes
from nerfslam.viz.camera_lines import frustum_segments, image_corners, polyline_segments

HTML_FILE = "view.html"
PNG_FILE = "view.png"
TEMPLATE = Path(__file__).with_name("viewer.html")
KEYFRAME_COLOR = (0.95, 0.55, 0.1)
ESTIMATE_COLOR = (0.85, 0.1, 0.1)
GROUND_TRUTH_COLOR = (0.1, 0.6, 0.2)
ELEVATION = 0.6
"""Radians above the horizon of the fixed viewpoint (the page's starting one)."""
DISTANCE = 2.2
"""Distance of the viewpoint from the scene's centre, in scene radii."""
FRUSTUM_SIZE = 0.035
"""Depth of the drawn camera frusta, in scene radii."""


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def viewpoint(mesh: trimesh.Trimesh, c2w: np.ndarray) -> dict:
    """The fixed viewpoint: the scene's centre and radius (of the mesh, or of the cameras when it
    is empty), the cameras' mean up (``-y`` in OpenCV axes) and horizontal forward (``+z``)
    directions, and the eye's elevation (radians) and distance (in radii)."""
    points = np.asarray(mesh.vertices) if len(mesh.vertices) else c2w[:, :3, 3]
    lo, hi = np.percentile(points, [1, 99], axis=0)
    up = -c2w[:, :3, 1].mean(axis=0)
    up /= np.linalg.norm(up)
    forward = c2w[:, :3, 2].mean(axis=0)
    forward -= forward @ up * up
    forward = forward / np.linalg.norm(forward) if np.linalg.norm(forward) > 1e-9 else np.cross(up, [1.0, 0, 0])
    return {"center": ((lo + hi) / 2).tolist(), "radius": float(np.linalg.norm(hi - lo) / 2) or 1.0,
            "up": up.tolist(), "forward": forward.tolist(), "elevation": ELEVATION, "distance": DISTANCE}


def eye_position(view: dict) -> np.ndarray:
    """The fixed viewpoint (where the page starts)."""
    up, forward = np.asarray(view["up"]), np.asarray(view["forward"])
    e = view["elevation"]
    return np.asarray(view["center"]) + view["distance"] * view["radius"] * (np.cos(e) * -forward + np.sin(e) * up)


def write_html(path: Path, mesh: trimesh.Trimesh, lines: list[tuple[str, tuple, np.ndarray]], view: dict,
               title: str, subtitle: str) -> Path:
    """The interactive page: ``mesh`` and ``lines`` (``(name, rgb, segment endpoints (2M, 3))``)."""
    colors = (np.asarray(mesh.visual.vertex_colors)[:, :3] if len(mesh.vertices) else np.empty((0, 3))).astype(np.uint8)
    data = {
        "title": title, "subtitle": subtitle, **view,
        "mesh": {"positions": _b64(np.asarray(mesh.vertices, dtype=np.float32)), "colors": _b64(colors),
                 "indices": _b64(np.asarray(mesh.faces, dtype=np.uint32))},
        "lines": [{"name": name, "color": list(rgb), "points": np.round(points, 5).reshape(-1).tolist()}
                  for name, rgb, points in lines],
    }
    # "</" cannot end the JSON's script element early once escaped.
    payload = json.dumps(data).replace("</", "<\\/")
    page = TEMPLATE.read_text().replace("__TITLE__", html.escape(title)).replace("__DATA__", payload)
    atomic_write(path, page)
    return path


def render_image(mesh: trimesh.Trimesh, lines: list[tuple[str, tuple, np.ndarray]], view: dict,
                 window_size: tuple[int, int] = (1280, 960)) -> np.ndarray:
    """The scene from the fixed viewpoint, rendered off-screen by pyvista: ``(H, W, 3)`` uint8 RGB."""
    import pyvista as pv

    plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    try:
        plotter.set_background("#f4f4f4")
        if len(mesh.faces):
            surface = pv.PolyData(np.asarray(mesh.vertices), np.hstack([np.full((len(mesh.faces), 1), 3),
                                                                          np.asarray(mesh.faces)]).ravel())
            surface.point_data["rgb"] = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8)
            plotter.add_mesh(surface, scalars="rgb", rgb=True, smooth_shading=True)
        for _, rgb, points in lines:
            if len(points):
                plotter.add_lines(np.asarray(points, dtype=np.float32), color=rgb, width=2)
        plotter.camera.position = eye_position(view).tolist()
        plotter.camera.focal_point = view["center"]
        plotter.camera.up = view["up"]
        plotter.camera.view_angle = 50.0
        return np.asarray(plotter.screenshot(return_img=True))[..., :3]
    finally:
        plotter.close()


def write_png(path: Path, image: np.ndarray) -> Path:
    """``image (H, W, 3)`` uint8 RGB as a PNG, atomically."""
    import cv2

    ok, encoded = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write(path, encoded.tobytes())
    return path


@dataclasses.dataclass
class RunScene:
    """What the view of a run shows.

    Attributes:
        mesh: the run's mesh (``mesh_world.ply``).
        lines: ``(name, rgb, segment endpoints (2M, 3))`` of the keyframe cameras and trajectories.
        view: the fixed viewpoint (:func:`viewpoint`).
        title: the run's label and scene.
        subtitle: triangles, frame, units and keyframes.
    """

    mesh: trimesh.Trimesh
    lines: list[tuple[str, tuple, np.ndarray]]
    view: dict
    title: str
    subtitle: str


def run_scene(run_dir: Path, resolution: int | None = None) -> RunScene:
    """The scene of a finished run, from its ``mesh_world.ply`` (exported first when missing, or
    when ``resolution`` asks for another), in the mesh's frame."""
    from nerfslam.viz.run_files import open_sequence, run_label

    run_dir = Path(run_dir)
    mesh_path = run_dir / MESH_FILE
    if not mesh_path.is_file() or resolution is not None:
        mesh_path = export_run(run_dir, **({} if resolution is None else {"resolution": resolution}))
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    info = json.loads(mesh_path.with_suffix(".json").read_text())
    sequence = open_sequence(run_dir)
    _, poses = saved_keyframes(run_dir, np.asarray(sequence.timestamps))
    ground_truth = []
    if info["map_to_world_sim3"] is not None:
        poses = Sim3.from_matrix(torch.as_tensor(info["map_to_world_sim3"])).apply_poses(torch.as_tensor(poses)).numpy()
        ground_truth.append(("ground-truth trajectory", GROUND_TRUTH_COLOR,
                             polyline_segments(sequence.ground_truth.poses[:, :3, 3])))
    view = viewpoint(mesh, poses)
    lines = [("keyframe cameras", KEYFRAME_COLOR, frustum_segments(poses, image_corners(sequence.intrinsics, FRUSTUM_SIZE * view["radius"]))),
             ("estimated keyframe trajectory", ESTIMATE_COLOR, polyline_segments(poses[:, :3, 3])), *ground_truth]
    subtitle = f"{len(mesh.faces):,} triangles, {info['frame']} frame, {info['units']}; {len(poses)} keyframes"
    return RunScene(mesh, lines, view, f"{run_label(run_dir)} ({sequence.name})", subtitle)


def show_run(run_dir: Path, out_dir: Path | None = None, resolution: int | None = None) -> tuple[Path, Path]:
    """Write ``view.html`` and ``view.png`` of a finished run (:func:`run_scene`) into ``out_dir``
    (default: the run's folder); returns both paths."""
    out_dir = Path(out_dir) if out_dir is not None else Path(run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene = run_scene(run_dir, resolution)
    return (write_html(out_dir / HTML_FILE, scene.mesh, scene.lines, scene.view, scene.title, scene.subtitle),
            write_png(out_dir / PNG_FILE, render_image(scene.mesh, scene.lines, scene.view)))
