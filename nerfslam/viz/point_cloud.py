"""Headless pyvista renderings of coloured point clouds with the cameras that saw them."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from nerfslam.atomic import atomic_write
from nerfslam.viz.camera_lines import frustum_segments, polyline_segments


def point_cloud_image(points: np.ndarray, colours: np.ndarray, cameras: np.ndarray | None = None,
                      window_size: tuple[int, int] = (960, 720), point_size: float = 2.0,
                      view: Literal["isometric", "behind_cameras"] = "isometric",
                      focus: np.ndarray | None = None) -> np.ndarray:
    """Render ``points (M, 3)`` with ``colours (M, 3)`` in [0, 1] off screen: ``(H, W, 3)`` uint8.

    ``cameras (K, 4, 4)`` camera-to-world poses (OpenCV axes) are drawn as small red frusta with the
    trajectory through their centres.  ``view``: ``isometric`` looks at the cloud from above and
    behind the first camera; ``behind_cameras`` looks along the cameras' mean viewing direction from
    behind and above them (needs ``cameras``).  The view is framed on ``focus (N, 3)`` points
    (default ``points``), so two clouds rendered with the same ``focus`` share one viewpoint.
    """
    import pyvista as pv

    if view == "behind_cameras" and (cameras is None or not len(cameras)):
        raise ValueError("point_cloud_image: view='behind_cameras' needs camera poses")
    focus = np.asarray(points if focus is None else focus, dtype=np.float64)
    plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    try:
        plotter.set_background("white")
        cloud = pv.PolyData(np.asarray(points, dtype=np.float32))
        cloud["rgb"] = (np.clip(colours, 0, 1) * 255).astype(np.uint8)
        plotter.add_points(cloud, scalars="rgb", rgb=True, point_size=point_size)
        if cameras is not None and len(cameras):
            scale = 0.05 * float(np.ptp(focus, axis=0).max()) if len(focus) else 0.1
            corners = np.array([[-1, -0.75, 1.2], [1, -0.75, 1.2], [1, 0.75, 1.2], [-1, 0.75, 1.2]]) * scale
            plotter.add_lines(frustum_segments(cameras, corners), color="red", width=2)
            if len(cameras) > 1:
                plotter.add_lines(polyline_segments(cameras[:, :3, 3]), color="black", width=2)
        bounds = None
        if len(focus):
            lo, hi = focus.min(axis=0), focus.max(axis=0)
            bounds = [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]
        if view == "behind_cameras":
            forward = np.mean(cameras[:, :3, 2], axis=0)
            up = -np.mean(cameras[:, :3, 1], axis=0)
            centre = focus.mean(axis=0) if len(focus) else cameras[:, :3, 3].mean(axis=0)
            # Back along the viewing direction, tilted up by atan(0.5); reset_camera sets the distance.
            position = centre - forward / np.linalg.norm(forward) + 0.5 * up / np.linalg.norm(up)
            plotter.camera_position = [tuple(position), tuple(centre), tuple(up)]
        else:
            plotter.view_isometric()
            plotter.camera.up = (0.0, 0.0, 1.0) if cameras is None else tuple(-np.mean(cameras[:, :3, 1], axis=0))
        plotter.reset_camera(bounds=bounds)
        return np.asarray(plotter.screenshot(None, return_img=True))[..., :3]
    finally:
        plotter.close()


def render_point_cloud(points: np.ndarray, colours: np.ndarray, path: Path, cameras: np.ndarray | None = None,
                       window_size: tuple[int, int] = (960, 720), point_size: float = 2.0) -> Path:
    """Render ``points (M, 3)`` with ``colours (M, 3)`` in [0, 1] (see :func:`point_cloud_image`,
    isometric view) into the PNG ``path``, written atomically; returns ``path``."""
    image = point_cloud_image(points, colours, cameras, window_size, point_size)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="png")
    return atomic_write(Path(path), buffer.getvalue())
