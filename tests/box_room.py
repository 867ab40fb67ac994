"""A tiny analytic scene for tracker and mapper tests: a box room with a box standing in it.

Rendered exactly by ray-box intersection in numpy (no mesh, no data files), with textured walls and
box and a textureless floor and ceiling, seen by a camera circling the box and looking at it.
Provides the ground-truth duck type the oracle tracker reads (``poses``, ``depth(i)``, ``bounds()``,
``mesh_path``) and the frames a sequence would give.
"""

from __future__ import annotations

import numpy as np

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame

ROOM = np.array([[-2.0, -1.0, -2.0], [2.0, 1.0, 2.0]])
"""Room interior (min, max corner); y points down, the floor is y = 1."""
BOX = np.array([[-0.4, 0.2, -0.4], [0.4, 1.0, 0.4]])
"""A box standing on the floor in the middle of the room."""


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world ``(4, 4)`` at ``eye`` looking at ``target``, OpenCV axes, world y down."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


def _texture(points: np.ndarray, face: np.ndarray) -> np.ndarray:
    """RGB ``(N, 3)`` of surface ``points (N, 3)`` on ``face (N,)`` (room faces 0-5 as axis * 2 + side,
    box faces 6-11)."""
    axis = face % 6 // 2
    a = np.take_along_axis(points, ((axis + 1) % 3)[:, None], 1)[:, 0]
    b = np.take_along_axis(points, ((axis + 2) % 3)[:, None], 1)[:, 0]
    waves = 0.5 + 0.2 * np.sin(2 * np.pi * a / 0.45) * np.sin(2 * np.pi * b / 0.35) + 0.1 * np.sin(2 * np.pi * (a + b) / 0.13)
    wall = np.stack([waves, 0.8 * waves + 0.1, 0.6 * waves + 0.2], axis=-1)
    checker = ((np.floor(a / 0.1) + np.floor(b / 0.1)) % 2)[:, None] * np.array([0.6, 0.3, 0.1]) + 0.2
    flat = np.array([0.55, 0.5, 0.45])
    is_flat = (face < 6) & (axis == 1)
    return np.where(is_flat[:, None], flat, np.where((face >= 6)[:, None], checker, wall))


def render(pose: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb (H, W, 3) float32, depth (H, W) float32)`` seen from camera-to-world ``pose``."""
    v, u = np.meshgrid(np.arange(intrinsics.height), np.arange(intrinsics.width), indexing="ij")
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones(u.shape)], -1)
    d = rays.reshape(-1, 3) @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        exits = np.where(d > 0, (ROOM[1] - o) / d, (ROOM[0] - o) / d)
        b_lo, b_hi = (BOX[0] - o) / d, (BOX[1] - o) / d
    exits = np.where(d == 0, np.inf, exits)
    near, far = np.minimum(b_lo, b_hi), np.maximum(b_lo, b_hi)
    room_axis, box_axis = exits.argmin(axis=1), near.argmax(axis=1)
    t, t_in, t_out = exits.min(axis=1), near.max(axis=1), far.min(axis=1)
    hits_box = (t_in <= t_out) & (t_in > 0) & (t_in < t)
    along = lambda axis: np.take_along_axis(d, axis[:, None], 1)[:, 0]  # noqa: E731
    face = np.where(hits_box, 6 + box_axis * 2 + (along(box_axis) < 0), room_axis * 2 + (along(room_axis) > 0))
    t = np.where(hits_box, t_in, t)
    rgb = _texture(o + t[:, None] * d, face)
    shape = (intrinsics.height, intrinsics.width)
    return rgb.reshape(*shape, 3).astype(np.float32), t.reshape(shape).astype(np.float32)


class BoxRoom:
    """Ground truth of a camera circling the box: ``frames`` views over ``arc`` radians.

    Attributes:
        poses: ``(N, 4, 4)`` float64 camera-to-world.
        intrinsics: of the rendered images.
        mesh_path: None (the scene is analytic).
    """

    def __init__(self, frames: int = 60, width: int = 64, height: int = 48, arc: float = 1.2, radius: float = 1.4) -> None:
        f = 0.8 * width
        self.intrinsics = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)
        angles = np.linspace(0.0, arc, frames)
        self.poses = np.stack(
            [
                look_at(
                    np.array([radius * np.cos(a), -0.1 + 0.1 * np.sin(2 * a), radius * np.sin(a)]),
                    np.array([0.3 * np.sin(3 * a), 0.4, 0.0]),
                )
                for a in angles
            ]
        )
        self._views = [render(p, self.intrinsics) for p in self.poses]
        self.mesh_path = None

    def __len__(self) -> int:
        return len(self.poses)

    def depth(self, i: int) -> np.ndarray:
        return self._views[i][1]

    def rgb(self, i: int) -> np.ndarray:
        return self._views[i][0]

    def bounds(self) -> np.ndarray:
        return ROOM.copy()

    def frame(self, i: int) -> Frame:
        return Frame(i, i / 30.0, self.rgb(i), self.depth(i), self.poses[i], self.intrinsics)

    def frames(self) -> list[Frame]:
        return [self.frame(i) for i in range(len(self))]
