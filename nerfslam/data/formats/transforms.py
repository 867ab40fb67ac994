"""transforms.json (NeRF, instant-ngp, Cube-Diorama): reader (``dataset.name: transforms``) and writer.

The file holds the camera (``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``, or ``camera_angle_x`` /
``camera_angle_y``) and ``frames``, each with a ``file_path`` (relative to the file; ``.png`` added
when it has no suffix, as in the NeRF synthetic scenes), a ``transform_matrix`` (camera-to-world in
OpenGL axes: x right, y up, z backward; converted here to OpenCV axes) and an optional
``depth_path`` (nerfstudio: ``depth_file_path``; 16-bit PNG of metres / ``integer_depth_scale``, or a
``.npy`` of metres).  A distorted camera (nerfstudio's and COLMAP's ``camera_model`` ``OPENCV`` or
``FULL_OPENCV`` with ``k1``-``k6``, ``p1``, ``p2``, or ``OPENCV_FISHEYE`` with ``k1``-``k4``, which
instant-ngp's colmap2nerf marks ``is_fisheye`` instead) is undistorted as the frames are read
(:mod:`nerfslam.data.undistort`).  instant-ngp's ``scale`` and ``offset`` only fit its unit cube and
are ignored.

A tracker needs the frames in capture order, and a transforms.json need not list them so: COLMAP
exports them in registration order, which a sorting step after it (colmap2nerf's, nerfstudio's
data parsers') puts back by name.  ``dataset.frame_order`` says which order the sequence takes (see
:func:`capture_order`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import Image

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import register
from nerfslam.data.checks import check_rigid
from nerfslam.data.errors import DataError
from nerfslam.data.images import write_depth, write_rgb
from nerfslam.data.sequence import DatasetConfig, FrameFiles, Sequence
from nerfslam.data.undistort import Distortion
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplying a camera-to-world pose flips its camera y and z axes (an involution)."""
_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
"""In OpenCV's order of the radial-tangential coefficients."""
_CAMERA_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "camera_model",
                "is_fisheye", *_DISTORTION_KEYS)
_RADTAN_MODELS = ("OPENCV", "FULL_OPENCV", "PINHOLE", "SIMPLE_PINHOLE")
"""camera_model values read as the radial-tangential model (the pinhole ones have no coefficients)."""
FRAME_ORDERS = ("auto", "file", "name")
"""Values of ``dataset.frame_order`` (see :func:`capture_order`)."""

log = logging.getLogger(__name__)


@dataclasses.dataclass
class TransformsConfig(DatasetConfig):
    """A transforms.json file, or the folder holding one."""

    fps: float = 30.0
    """Frame rate the frames stand for (the format has no timestamps): timestamp = index / fps."""
    depth_scale: float = 0.0
    """Metres per depth PNG unit when the file has no ``integer_depth_scale`` (0 = millimetres)."""
    frame_order: str = "auto"
    """``file`` (as listed), ``name`` (by ``file_path``, numbers by value: ``frame_2`` before
    ``frame_10``) or ``auto``: the one of the two whose camera centres make the shorter path (see
    :func:`capture_order`)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.frame_order not in FRAME_ORDERS:
            raise ConfigError(f"dataset.frame_order: must be one of {', '.join(FRAME_ORDERS)}, got {self.frame_order!r}")


@register("dataset", "transforms", TransformsConfig)
class TransformsDataset(Sequence):
    """A transforms.json as a :class:`Sequence`, frames in ``frame_order``."""

    def __init__(self, config: TransformsConfig, **_: object) -> None:
        path = Path(config.path).expanduser()
        if path.is_dir():
            path = path / "transforms.json"
        if not config.path or not path.is_file():
            raise DataError(f"{path}: transforms.json not found (dataset.path)")
        try:
            meta = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DataError(f"{path}: not valid JSON ({err})") from err
        frames = meta.get("frames")
        if not isinstance(frames, list) or not frames:
            raise DataError(f"{path}: no frames (the 'frames' list is missing or empty)")
        if not all(isinstance(entry, dict) for entry in frames):
            raise DataError(f"{path}: 'frames' must be a list of objects")
        # The camera is the file's, or (nerfstudio style) the first frame's; all frames must share it.
        camera = {**{k: frames[0][k] for k in _CAMERA_KEYS if k in frames[0]},
                  **{k: meta[k] for k in _CAMERA_KEYS if k in meta}}
        rgb, depth, poses = [], [], []
        for n, entry in enumerate(frames):
            if "file_path" not in entry or "transform_matrix" not in entry:
                raise DataError(f"{path}: frame {n}: needs 'file_path' and 'transform_matrix'")
            for key in _CAMERA_KEYS:
                if key in entry and entry[key] != camera[key]:
                    raise DataError(f"{path}: frame {n}: its own {key} differs from the camera's; one camera "
                                    f"for all frames is supported")
            rgb.append(_image_path(path.parent, entry["file_path"]))
            depth_key = next((key for key in ("depth_path", "depth_file_path") if key in entry), None)
            depth.append(None if depth_key is None else path.parent / entry[depth_key])
            try:
                pose = np.array(entry["transform_matrix"], dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise DataError(f"{path}: frame {n}: transform_matrix is not a 4x4 matrix of numbers") from err
            if pose.shape == (3, 4):
                pose = np.vstack([pose, [0.0, 0.0, 0.0, 1.0]])
            check_rigid(pose, path, f"frame {n}")
            poses.append(pose @ OPENGL_TO_OPENCV)
        order = capture_order([entry["file_path"] for entry in frames], np.stack(poses), config.frame_order, path)
        rgb, depth, poses = [rgb[i] for i in order], [depth[i] for i in order], [poses[i] for i in order]
        intrinsics = _intrinsics(camera, path, rgb[0])
        if "integer_depth_scale" in meta:
            metres_per_unit = float(meta["integer_depth_scale"])
            scale_from = f"{path} integer_depth_scale (metres per PNG unit)"
        else:
            metres_per_unit = config.depth_scale or 0.001
            scale_from = f"dataset.depth_scale = {config.depth_scale:g} (metres per PNG unit; 0: millimetres)"
        if not metres_per_unit > 0:
            raise DataError(f"{path}: integer_depth_scale must be positive, got {metres_per_unit}")
        files = FrameFiles(rgb, depth if any(d is not None for d in depth) else None,
                           np.arange(len(rgb)) / config.fps, np.stack(poses), 1.0 / metres_per_unit, scale_from)
        name = path.parent.name if path.name == "transforms.json" else path.stem
        super().__init__(config, name=name, source=path, files=files, intrinsics=intrinsics, fps=config.fps,
                         distortion=_distortion(camera, path))


def _natural_key(name: str) -> list:
    """Sort key of ``name`` that compares its numbers by value: digit runs (``frame_2`` before
    ``frame_10``) and decimals (``0.25`` before ``0.5``, a timestamp's fraction)."""
    key = []
    for part in re.split(r"(\d+(?:\.\d+)?)", name):
        whole, _, fraction = part.partition(".")
        # Fraction digits compare as strings: "25" < "5" as 0.25 < 0.5.
        key.append((0, int(whole), fraction, part) if whole.isdigit() else (1, 0, "", part))
    return key


def path_length(poses: np.ndarray) -> float:
    """Length of the path through the camera centres of ``poses (N, 4, 4)`` in the given order (m)."""
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def capture_order(names: list[str], poses: np.ndarray, mode: str, path: Path) -> list[int]:
    """The order ``(N,)`` in which to take the frames ``names`` (their ``file_path``) with camera-to-world
    ``poses (N, 4, 4)``: ``file`` as listed, ``name`` sorted by name (digit runs by value), ``auto``
    the shorter of the two paths through the camera centres (:func:`path_length`).  A video's
    neighbouring frames are close; an order that is not the capture order jumps back and forth, and
    its path is many times longer (the tracker would lose track at every jump).  ``path`` names the
    file in the log line that reports a reordering."""
    listed = list(range(len(names)))
    by_name = sorted(listed, key=lambda i: _natural_key(names[i]))
    if mode == "file" or by_name == listed:
        return listed
    if mode == "name":
        return by_name
    listed_m, by_name_m = path_length(poses), path_length(poses[by_name])
    if by_name_m < listed_m:
        log.info("%s: frames taken in file-name order, not as listed: their camera path is %.2f m against "
                 "%.2f m (dataset.frame_order: file keeps the listed order)", path, by_name_m, listed_m)
        return by_name
    log.info("%s: frames taken as listed, not in file-name order: their camera path is %.2f m against %.2f m "
             "(dataset.frame_order: name sorts them)", path, listed_m, by_name_m)
    return listed


def _image_path(folder: Path, file_path: str) -> Path:
    """The image a frame's ``file_path`` names: the file as written or, where that is not a file,
    with ``.png`` added (instant-ngp's scenes list ``./train/r_0``; a timestamp name such as
    ``rgb/1341841873.405959`` has a dot but no extension)."""
    path = folder / file_path
    png = path.with_name(path.name + ".png")
    return png if not path.is_file() and png.is_file() else path


def _intrinsics(meta: dict, path: Path, first_image: Path) -> Intrinsics:
    """Intrinsics from the camera keys; size from ``w``/``h`` or else the first image."""
    if "w" in meta and "h" in meta:
        width, height = int(meta["w"]), int(meta["h"])
    else:
        if not first_image.is_file():
            raise DataError(f"{first_image}: frame 0: file not found (needed for the image size: no w, h in {path})")
        with Image.open(first_image) as image:
            width, height = image.size
    try:
        if "fl_x" in meta:
            fx = float(meta["fl_x"])
        elif "camera_angle_x" in meta:
            fx = 0.5 * width / math.tan(0.5 * float(meta["camera_angle_x"]))
        else:
            raise DataError(f"{path}: no focal length (fl_x or camera_angle_x)")
        if "fl_y" in meta:
            fy = float(meta["fl_y"])
        elif "camera_angle_y" in meta:
            fy = 0.5 * height / math.tan(0.5 * float(meta["camera_angle_y"]))
        else:
            fy = fx
        cx, cy = float(meta.get("cx", width / 2)), float(meta.get("cy", height / 2))
        return Intrinsics(fx, fy, cx, cy, width, height)
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: bad camera parameters ({err})") from err


def _distortion(meta: dict, path: Path) -> Distortion:
    """The lens model of the camera keys (see the module docstring); missing coefficients are zero
    (a radial-tangential model without any is nothing to undo, which :class:`Sequence` skips)."""
    model = str(meta.get("camera_model", "OPENCV_FISHEYE" if meta.get("is_fisheye") else "OPENCV")).upper()
    try:
        if model == "OPENCV_FISHEYE":
            return Distortion("fisheye", tuple(float(meta.get(key, 0.0)) for key in ("k1", "k2", "k3", "k4")))
        if model not in _RADTAN_MODELS:
            raise DataError(f"{path}: camera_model {meta['camera_model']!r} is not supported; undistort the images "
                            f"to a pinhole camera first, or use one of {', '.join(_RADTAN_MODELS)}, OPENCV_FISHEYE")
        coefficients = [float(meta.get(key, 0.0)) for key in _DISTORTION_KEYS]
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: bad distortion coefficients ({err})") from err
    return Distortion("radtan", tuple(coefficients if any(coefficients[5:]) else coefficients[:5]))


def write_transforms(folder: Path, frames: Iterable[Frame], intrinsics: Intrinsics, *,
                     integer_depth_scale: float = 1.0 / 6553.5) -> int:
    """Write ``frames`` into ``folder`` as ``transforms.json`` with ``images/`` and ``depths/`` (when the
    frames have depth; 16-bit PNGs of metres / ``integer_depth_scale``).  Poses must be known; they
    are stored in OpenGL axes.  Returns the frame count."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    entries = []
    for n, frame in enumerate(frames):
        if frame.c2w is None:
            raise ValueError(f"frame {n}: transforms.json needs a pose for every frame")
        entry = {"file_path": f"images/frame_{n:05d}.png",
                 "transform_matrix": (np.asarray(frame.c2w) @ OPENGL_TO_OPENCV).tolist()}
        write_rgb(folder / entry["file_path"], frame.rgb)
        if frame.depth is not None:
            (folder / "depths").mkdir(exist_ok=True)
            entry["depth_path"] = f"depths/frame_{n:05d}.png"
            write_depth(folder / entry["depth_path"], frame.depth, 1.0 / integer_depth_scale)
        entries.append(entry)
    meta = {"fl_x": intrinsics.fx, "fl_y": intrinsics.fy, "cx": intrinsics.cx, "cy": intrinsics.cy,
            "w": intrinsics.width, "h": intrinsics.height, "integer_depth_scale": integer_depth_scale,
            "frames": entries}
    (folder / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    return len(entries)
