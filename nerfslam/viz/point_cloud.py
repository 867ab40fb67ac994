"""Headless pyvista renderings of coloured point clouds with the cameras that saw them."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def render_point_cloud(points: np.ndarray, colours: np.ndarray, path: Path, cameras: np.ndarray | None = None,
                       window_size: tuple[int, int] = (960, 720), point_size: float = 2.0) -> Path:
    """Render ``points (M, 3)`` with ``colours (M, 3)`` in [0, 1] off screen into the PNG ``path``.

    ``cameras (K, 4, 4)`` camera-to-world poses (OpenCV axes), drawn as small red frusta with the
    trajectory through their centres.  The view looks at the cloud from above and behind the first camera.
    """
    import pyvista as pv

    plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    plotter.set_background("white")
    cloud = pv.PolyData(np.asarray(points, dtype=np.float32))
    cloud["rgb"] = (np.clip(colours, 0, 1) * 255).astype(np.uint8)
    plotter.add_points(cloud, scalars="rgb", rgb=True, point_size=point_size)
    if cameras is not None and len(cameras):
        scale = 0.05 * float(np.ptp(points, axis=0).max()) if len(points) else 0.1
        corners = np.array([[-1, -0.75, 1.2], [1, -0.75, 1.2], [1, 0.75, 1.2], [-1, 0.75, 1.2]]) * scale
        for pose in cameras:
            tips = corners @ pose[:3, :3].T + pose[:3, 3]
            lines = [np.stack([pose[:3, 3], tip]) for tip in tips] + [np.stack([tips[k], tips[(k + 1) % 4]]) for k in range(4)]
            for segment in lines:
                plotter.add_lines(segment, color="red", width=2)
        if len(cameras) > 1:
            plotter.add_lines(np.repeat(cameras[:, :3, 3], 2, axis=0)[1:-1], color="black", width=2)
    plotter.view_isometric()
    plotter.camera.up = (0.0, 0.0, 1.0) if cameras is None else tuple(-np.mean(cameras[:, :3, 1], axis=0))
    plotter.reset_camera()
    path = Path(path)
    plotter.screenshot(str(path))
    plotter.close()
    return path
