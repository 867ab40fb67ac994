"""What the figures read from a run folder: the tracker's last window (``keyframes.npz``), the
snapshot renders (``renders/*.npz``), the run's label and config, and its dataset for ground truth.

A missing artefact raises :class:`FileNotFoundError` naming the file and the ``log.*`` setting that
makes a run write it.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from nerfslam.config.load import load_yaml
from nerfslam.config.registry import build, lookup
from nerfslam.config.validate import build_dataclass
from nerfslam.data.sequence import Sequence
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import KeyframePacket


@dataclasses.dataclass
class KeyframeWindow:
    """The tracker's last packet as saved in ``keyframes.npz``: ``K`` keyframes of ``H x W`` pixels.

    Attributes:
        frame_ids: ``(K,)`` int64 sequence index of each keyframe.
        poses: ``(K, 4, 4)`` float64 camera-to-world in the tracker's map frame, OpenCV axes.
        images: ``(K, H, W, 3)`` float32 RGB in [0, 1].
        depths: ``(K, H, W)`` float32 z-depth in map units (0 invalid), or None (no tracker depth).
        depth_variances: ``(K, H, W)`` float32 variance of ``depths`` (map units squared; inf where
            invalid), or None.
        intrinsics: of ``images``.
        path: the file read.
    """

    frame_ids: np.ndarray
    poses: np.ndarray
    images: np.ndarray
    depths: np.ndarray | None
    depth_variances: np.ndarray | None
    intrinsics: Intrinsics
    path: Path

    def index_of(self, frame_id: int) -> int:
        """Position in the window of keyframe ``frame_id``."""
        hits = np.flatnonzero(self.frame_ids == frame_id)
        if hits.size == 0:
            raise ValueError(f"{self.path}: frame {frame_id} is not a keyframe of the saved window "
                             f"(keyframes {self.frame_ids.tolist()})")
        return int(hits[0])

    def require_depth(self) -> None:
        """Raise when the tracker gave no depth (the uncertainty figures need it)."""
        if self.depths is None or self.depth_variances is None:
            raise ValueError(f"{self.path}: the tracker's window has no depths or depth variances "
                             "(a tracker with depth: none); this figure needs a run with tracker depth")


@dataclasses.dataclass
class Snapshot:
    """One render of ``renders/<tag>_frame<i>.npz``.

    Attributes:
        rgb: ``(H, W, 3)`` float32 in [0, 1].
        depth: ``(H, W)`` float32 z-depth in metres, NaN where nothing was hit.
        frame: the sequence index of the rendered view.
        path: the file read.
    """

    rgb: np.ndarray
    depth: np.ndarray
    frame: int
    path: Path


def read_keyframes(run_dir: Path) -> KeyframeWindow:
    """Read ``run_dir/keyframes.npz`` (written with ``log.save_keyframes: true``)."""
    path = Path(run_dir) / "keyframes.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; the run must be made with log.save_keyframes: true")
    packet = KeyframePacket.from_npz(path)
    return KeyframeWindow(
        frame_ids=packet.frame_ids.numpy(), poses=packet.poses.double().numpy(), images=packet.images.numpy(),
        depths=packet.depths.numpy() if packet.depths is not None else None,
        depth_variances=packet.depth_variances.numpy() if packet.depth_variances is not None else None,
        intrinsics=packet.intrinsics, path=path,
    )


def snapshot_tag(time_s: float | None) -> str:
    """File-name tag of the renders at mapping time ``time_s`` (``t00060s``), or ``final`` for None."""
    return "final" if time_s is None else f"t{time_s:05.0f}s"


def read_snapshot(run_dir: Path, time_s: float | None = None, frame: int | None = None) -> Snapshot:
    """The render of ``frame`` (default: the lowest-numbered one there) at mapping time ``time_s``
    (None: at the end of the run), as written with ``log.snapshot_times_s`` / ``log.snapshot_frames``."""
    folder = Path(run_dir) / "renders"
    tag = snapshot_tag(time_s)
    if frame is not None:
        path = folder / f"{tag}_frame{frame:05d}.npz"
    else:
        found = sorted(folder.glob(f"{tag}_frame[0-9]*.npz"))
        path = found[0] if found else folder / f"{tag}_frame<i>.npz"
    if not path.is_file():
        when = "at the end of the run" if time_s is None else f"after {time_s:g} s of mapping"
        raise FileNotFoundError(
            f"{path}: not found; a render {when} needs a run made with "
            + ("log.snapshot_frames or log.snapshot_times_s set" if time_s is None else
               f"log.snapshot_times_s containing {time_s:g} (and a mapping budget that reaches it)"))
    with np.load(path) as data:
        return Snapshot(data["rgb"].astype(np.float32), data["depth"].astype(np.float32),
                        int(re.search(r"frame(\d+)", path.name).group(1)), path)


def read_keyframe_render(run_dir: Path, frame_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The mapper's render of keyframe ``frame_id`` from its refined pose: ``rgb (H, W, 3)`` float32
    and ``depth (H, W)`` in map units (NaN where nothing was hit)."""
    path = Path(run_dir) / "renders" / f"final_keyframe{frame_id:05d}.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; a run made with log.save_keyframes: true renders the "
                                "newest keyframe of its last packet only")
    with np.load(path) as data:
        return data["rgb"].astype(np.float32), data["depth"].astype(np.float32)


def read_results(run_dir: Path) -> dict:
    """``run_dir/results.json`` (written when the run finished)."""
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; the run has not finished")
    return json.loads(path.read_text())


def run_label(run_dir: Path) -> str:
    """The run's sweep label (its ``variant`` in results.json)."""
    return str(read_results(run_dir).get("variant") or Path(run_dir).name)


def read_run_config(run_dir: Path) -> dict:
    """The fully resolved config the run was made with (``run_dir/config.yaml``), as a plain dict.

    Not validated as a whole: the figures read only the dataset and the tracker's name, so results
    made before a component gained or lost an option still load.
    """
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; is {run_dir} a run folder?")
    config = load_yaml(path.read_text())
    for group in ("dataset", "tracker"):
        if not isinstance(config, dict) or not isinstance(config.get(group), dict) or "name" not in config[group]:
            raise ValueError(f"{path}: no {group} with a name")
    return config


def open_sequence(run_dir: Path) -> Sequence:
    """The run's dataset, rebuilt from its config (a synthetic scene is regenerated if not cached)."""
    node = read_run_config(run_dir)["dataset"]
    config = build_dataclass(lookup("dataset", node["name"]).config_cls, node, "dataset.",
                             {f"dataset.{key}": str(Path(run_dir) / "config.yaml") for key in node})
    return build("dataset", config)


def map_unit(run_dir: Path) -> str:
    """Unit of the tracker's depths: ``m`` when its map frame is the world frame (oracles), else
    ``map units`` (a monocular tracker's arbitrary scale)."""
    tracker = lookup("tracker", read_run_config(run_dir)["tracker"]["name"]).component_cls
    return "m" if tracker.map_frame_is_world else "map units"
