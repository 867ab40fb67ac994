"""The Replica layout of iMAP and NICE-SLAM: reader (``dataset.name: replica``) and writer.

A scene folder holds ``results/frame%06d.jpg`` (or ``.png``), ``results/depth%06d.png`` (uint16,
metres x ``scale``), ``traj.txt`` (one row-major 4x4 camera-to-world per line, OpenCV axes), and
``cam_params.json`` (``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``), looked up in the
scene folder, then its parent.  Without one, the intrinsics must be given (``dataset.fx, fy, cx, cy``,
``image_width``, ``image_height``, ``depth_scale``) or ``dataset.camera: replica_default`` chosen (iMAP's
Replica renders): a silent default would be wrong for any other camera.  The ground-truth mesh is
``mesh.ply`` in the scene folder or ``<scene>_mesh.ply`` beside it (NICE-SLAM's naming).  A
``novel/`` sub-folder in the same layout, when present, holds views off the camera path
(``ground_truth.novel_views``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import register
from nerfslam.data.checks import check_rigid
from nerfslam.data.errors import DataError
from nerfslam.data.images import write_depth, write_rgb
from nerfslam.data.sequence import FrameFiles, PinholeDatasetConfig, Sequence
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame

log = logging.getLogger(__name__)

REPLICA_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}
"""The camera of iMAP's Replica renders (``dataset.camera: replica_default``)."""
_FRAME = re.compile(r"frame(\d+)\.(jpg|png)$")
NOVEL_FOLDER = "novel"
"""Sub-folder of views off the camera path, itself in the Replica layout (written by the synthetic
benchmark; for evaluation only: trackers and mappers never see it)."""


@dataclasses.dataclass
class ReplicaConfig(PinholeDatasetConfig):
    """A scene folder in the Replica layout."""

    camera: Literal["cam_params", "replica_default"] = "cam_params"
    """Where the intrinsics come from when no explicit fx, fy, cx, cy are given: ``cam_params.json``
    (an error when there is none) or iMAP's Replica camera (1200x680, f = 600, depth / 6553.5)."""
    image_width: int = REPLICA_CAMERA["w"]
    """Width of the files (with explicit intrinsics)."""
    image_height: int = REPLICA_CAMERA["h"]
    """Height of the files (with explicit intrinsics)."""
    depth_scale: float = REPLICA_CAMERA["scale"]
    """Depth PNG units per metre.  A cam_params.json's ``camera.scale`` stands where this is left at
    Replica's 6553.5; another value here applies where the file has none, and one that disagrees
    with the file's is an error."""

    fps: float = 30.0
    """Frame rate the renders stand for (the layout has no timestamps): timestamp = index / fps."""
    root: str = ""
    """Folder holding several scene folders (NICE-SLAM's ``Datasets/Replica``); with ``scene``, the
    sequence is ``root/scene`` and ``path`` is not used (so a sweep can grid over scenes)."""
    scene: str = ""
    """Scene folder under ``root``, e.g. ``room0``."""

    def scene_folder(self) -> Path:
        """The scene folder this config names: ``root/scene`` when ``root`` is set, else ``path``."""
        if self.root:
            if not self.scene:
                raise DataError(f"dataset.root is {self.root!r} but dataset.scene is empty; name a scene folder, e.g. room0")
            return Path(self.root).expanduser() / self.scene
        return Path(self.path).expanduser()


@register("dataset", "replica", ReplicaConfig)
class ReplicaDataset(Sequence):
    """A Replica-layout scene folder as a :class:`Sequence`."""

    def __init__(self, config: ReplicaConfig, **_: object) -> None:
        root = config.scene_folder()
        if not root.is_dir() or not (config.path or config.root):
            key = "dataset.root / dataset.scene" if config.root else "dataset.path"
            raise DataError(f"{root}: dataset folder not found ({key})")
        intrinsics, scale, scale_from = replica_camera(config, root)
        rgb, depth = _list_frames(root)
        poses = read_replica_trajectory(root / "traj.txt")
        if len(poses) != len(rgb):
            raise DataError(f"{root / 'traj.txt'}: {len(poses)} poses for {len(rgb)} frames in {root / 'results'}")
        mesh = next((p for p in (root / "mesh.ply", root.parent / f"{root.name}_mesh.ply") if p.is_file()), None)
        files = FrameFiles(rgb, depth, np.arange(len(rgb)) / config.fps, poses, scale, scale_from)
        novel = None
        if (root / NOVEL_FOLDER / "traj.txt").is_file():  # all of them, at the sequence's resolution
            novel = ReplicaDataset(dataclasses.replace(config, path=str(root / NOVEL_FOLDER), root="", scene="",
                                                       start=0, stop=-1, stride=1))
        super().__init__(config, name=root.name, source=root, files=files, intrinsics=intrinsics,
                         fps=config.fps, mesh_path=mesh, novel_views=novel, distortion=config.distortion_or(None))


def replica_camera(config: ReplicaConfig, root: Path) -> tuple[Intrinsics, float, str]:
    """Intrinsics, depth scale (PNG units per metre) and what set the scale: explicit intrinsics
    from the config, else Replica's own camera when ``camera: replica_default``, else
    ``cam_params.json`` in ``root`` or its parent (its ``camera.scale``, see ``dataset.depth_scale``).

    Raises:
        DataError: no explicit intrinsics, ``camera: cam_params`` and no cam_params.json; a
            ``camera.scale`` that disagrees with a ``dataset.depth_scale`` set to another value.
    """
    if not config.depth_scale > 0:
        raise ConfigError(f"dataset.depth_scale must be positive (PNG units per metre), got {config.depth_scale}")
    explicit = config.explicit_intrinsics()
    if explicit is not None:
        return explicit, config.depth_scale, "dataset.depth_scale"
    if config.camera == "replica_default":
        camera = REPLICA_CAMERA
        return (Intrinsics(camera["fx"], camera["fy"], camera["cx"], camera["cy"], camera["w"], camera["h"]),
                config.depth_scale, "dataset.depth_scale")
    for path in (root / "cam_params.json", root.parent / "cam_params.json"):
        if path.is_file():
            log.info("%s: camera from %s", root, path)
            intrinsics, scale = read_cam_params(path)
            if scale is None:
                return intrinsics, config.depth_scale, f"dataset.depth_scale ({path} has no camera.scale)"
            if config.depth_scale not in (scale, REPLICA_CAMERA["scale"]):
                raise DataError(f"{path}: camera.scale is {scale:g} but dataset.depth_scale is {config.depth_scale:g} "
                                f"(PNG units per metre); leave dataset.depth_scale unset or correct the file")
            return intrinsics, scale, f"{path} camera.scale"
    raise DataError(f"{root}: no cam_params.json here or in {root.parent}; give the intrinsics (dataset.fx, fy, "
                    f"cx, cy, image_width, image_height, depth_scale) or set dataset.camera=replica_default for "
                    f"iMAP's Replica camera")


def read_cam_params(path: Path) -> tuple[Intrinsics, float | None]:
    """Intrinsics and depth scale (None where the file has no ``camera.scale``) from the
    ``cam_params.json`` at ``path``."""
    try:
        camera = json.loads(path.read_text())["camera"]
        values = {key: float(camera[key]) for key in ("w", "h", "fx", "fy", "cx", "cy")}
        scale = float(camera["scale"]) if "scale" in camera else None
        intrinsics = Intrinsics(values["fx"], values["fy"], values["cx"], values["cy"], int(values["w"]), int(values["h"]))
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err})") from err
    except KeyError as err:
        raise DataError(f"{path}: missing key camera.{err.args[0]}") from err
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: bad camera parameters ({err})") from err
    if scale is not None and not scale > 0:
        raise DataError(f"{path}: camera.scale must be positive, got {scale}")
    return intrinsics, scale


def _list_frames(root: Path) -> tuple[list[Path], list[Path]]:
    results = root / "results"
    if not results.is_dir():
        raise DataError(f"{results}: folder not found (Replica layout: results/frame%06d.jpg, depth%06d.png)")
    found = sorted((int(m.group(1)), p) for p in results.iterdir() if (m := _FRAME.match(p.name)))
    if not found:
        raise DataError(f"{results}: no frames (expected frame%06d.jpg or frame%06d.png)")
    numbers = [n for n, _ in found]
    if numbers != list(range(len(found))):
        missing = sorted(set(range(max(numbers) + 1)) - set(numbers))
        what = f"frame {missing[0]} is missing" if missing else "a frame number appears twice (.jpg and .png?)"
        raise DataError(f"{results}: frames must be numbered 0..{len(found) - 1}: {what}")
    depth = [results / f"depth{n:06d}.png" for n in numbers]
    for n, path in enumerate(depth):
        if not path.is_file():
            raise DataError(f"{path}: frame {n}: depth file not found")
    return [p for _, p in found], depth


def read_replica_trajectory(path: Path) -> np.ndarray:
    """Camera-to-world poses ``(N, 4, 4)`` from a ``traj.txt`` (16 numbers per line, row-major)."""
    if not path.is_file():
        raise DataError(f"{path}: trajectory file not found")
    poses = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = np.array([float(v) for v in line.split()])
        except ValueError as err:
            raise DataError(f"{path}: line {line_no} (frame {len(poses)}): not numbers ({err})") from err
        if values.size != 16:
            raise DataError(f"{path}: line {line_no} (frame {len(poses)}): {values.size} values, expected 16")
        pose = values.reshape(4, 4)
        check_rigid(pose, path, f"line {line_no} (frame {len(poses)})")
        poses.append(pose)
    if not poses:
        raise DataError(f"{path}: no poses")
    return np.stack(poses)


def write_replica(
    folder: Path, frames: Iterable[Frame], intrinsics: Intrinsics, *, depth_scale: float = REPLICA_CAMERA["scale"]
) -> int:
    """Write ``frames`` (each with depth and pose) into ``folder`` in the Replica layout, with
    ``cam_params.json``; returns the number of frames.  Wrap in
    :func:`nerfslam.atomic.atomic_directory` for an all-or-nothing write."""
    folder = Path(folder)
    (folder / "results").mkdir(parents=True, exist_ok=True)
    rows = []
    for n, frame in enumerate(frames):
        if frame.depth is None or frame.c2w is None:
            raise ValueError(f"frame {n}: the Replica layout needs depth and a pose for every frame")
        if frame.rgb.shape[:2] != (intrinsics.height, intrinsics.width):
            raise ValueError(f"frame {n}: rgb is {frame.rgb.shape[1]}x{frame.rgb.shape[0]}, intrinsics "
                             f"are for {intrinsics.width}x{intrinsics.height}")
        write_rgb(folder / "results" / f"frame{n:06d}.png", frame.rgb)
        write_depth(folder / "results" / f"depth{n:06d}.png", frame.depth, depth_scale)
        rows.append(" ".join(repr(float(v)) for v in np.asarray(frame.c2w, dtype=np.float64).reshape(-1)))
    (folder / "traj.txt").write_text("".join(row + "\n" for row in rows))
    camera = {"w": intrinsics.width, "h": intrinsics.height, "fx": intrinsics.fx, "fy": intrinsics.fy,
              "cx": intrinsics.cx, "cy": intrinsics.cy, "scale": depth_scale}
    (folder / "cam_params.json").write_text(json.dumps({"camera": camera}, indent=2) + "\n")
    return len(rows)
