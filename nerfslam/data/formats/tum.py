"""TUM RGB-D: reader (``dataset.name: tum``), and writers for sequences and trajectory files.

A sequence folder holds ``rgb.txt`` and ``depth.txt`` (``timestamp path`` lines), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, camera-to-world, OpenCV axes; without it, as for a clip
recorded without motion capture, the poses are unknown and the evaluation leaves out ATE, held-out
views and depth metrics) and the images they list; depth
PNGs hold metres x 5000, 0 = invalid.  RGB and depth are paired by ``associations.txt``
(``rgb_ts rgb_path depth_ts depth_path``, as TUM's associate.py writes it) when present, else by
nearest timestamp within ``associate_tolerance``.  Poses are interpolated (slerp) between the
ground-truth samples around each RGB timestamp.  The fr1 and fr2 images are distorted: with their
presets, the published coefficients are taken out of every frame (depth too, which is registered to
the colour camera), as monocular SLAM systems given TUM's calibration do; fr3's images are
undistorted already.

Trajectory files written by :func:`write_tum_trajectory` are what evo's ``file_interface`` reads.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from nerfslam.atomic import atomic_write
from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import register
from nerfslam.data.checks import check_increasing, check_rigid
from nerfslam.data.errors import DataError
from nerfslam.data.images import write_depth, write_rgb
from nerfslam.data.sequence import FrameFiles, PinholeDatasetConfig, Sequence
from nerfslam.data.undistort import Distortion
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame

log = logging.getLogger(__name__)

TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
    "ros": (525.0, 525.0, 319.5, 239.5),
}
"""fx, fy, cx, cy of the TUM cameras (640x480), and the ROS default calibration."""
TUM_DISTORTION = {
    "fr1": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    "fr2": (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
}
"""OpenCV's k1, k2, p1, p2, k3 of the fr1 and fr2 colour cameras, as TUM publishes them."""
TUM_DEPTH_SCALE = 5000.0
"""Depth PNG units per metre."""
QUATERNION_TOLERANCE = 1e-3
"""How far from unit length a stored quaternion may be (files round to 4 decimals)."""


@dataclasses.dataclass
class TUMConfig(PinholeDatasetConfig):
    """A TUM RGB-D sequence folder."""

    camera: Literal["auto", "fr1", "fr2", "fr3", "ros"] = "auto"
    """Intrinsics preset when no explicit fx, fy, cx, cy are given; ``auto`` reads fr1/fr2/fr3 from
    the folder name (freiburg1, fr1, ...)."""
    associate_tolerance: float = 0.02
    """Largest rgb-to-depth time difference (s) when pairing without associations.txt."""
    pose_tolerance: float = 0.02
    """Largest time (s) from an RGB frame to the ground-truth samples its pose comes from."""
    missing_pose: Literal["skip", "error"] = "skip"
    """Frames without ground truth within pose_tolerance: leave them out (with a warning saying
    how many) or raise an error naming the first."""
    fps: float = 30.0
    """Nominal frame rate."""
    depth_scale: float = TUM_DEPTH_SCALE
    """Depth PNG units per metre: TUM's own 5000; 1000 for the millimetre PNGs that many RealSense
    and Kinect recorders write in TUM's layout."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.depth_scale > 0:
            raise ConfigError(f"dataset.depth_scale must be positive (PNG units per metre), got {self.depth_scale}")


@register("dataset", "tum", TUMConfig)
class TUMDataset(Sequence):
    """A TUM RGB-D sequence folder as a :class:`Sequence`."""

    def __init__(self, config: TUMConfig, **_: object) -> None:
        root = Path(config.path).expanduser()
        if not config.path or not root.is_dir():
            raise DataError(f"{root}: dataset folder not found (dataset.path)")
        intrinsics, distortion = tum_camera(config, root)
        rgb_ts, rgb, depth = _associate(root, config.associate_tolerance)
        if (root / "groundtruth.txt").is_file():
            gt_ts, gt_poses = read_tum_trajectory(root / "groundtruth.txt")
            poses = interpolate_poses(gt_ts, gt_poses, rgb_ts, config.pose_tolerance)
            missing = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
            if missing.size == len(rgb):  # another clock, or another sequence's file
                span = f"run {gt_ts[0]:.3f}-{gt_ts[-1]:.3f} s" if len(gt_ts) else "are none"
                raise DataError(f"{root / 'groundtruth.txt'}: no frame has a ground-truth pose within "
                                f"{config.pose_tolerance} s (dataset.pose_tolerance): its stamps {span}, the "
                                f"frames' {rgb_ts[0]:.3f}-{rgb_ts[-1]:.3f} s")
        else:
            log.warning("%s: no groundtruth.txt: the frames have no ground-truth poses, so ATE, held-out views "
                        "and depth metrics (which need the map's scale) are left out", root)
            poses, missing = np.full((len(rgb), 4, 4), np.nan), np.zeros(0, dtype=np.int64)
        if missing.size:
            if config.missing_pose == "error":
                k = int(missing[0])
                raise DataError(
                    f"{root / 'groundtruth.txt'}: frame {k} ({rgb[k].name}, t={rgb_ts[k]:.6f}) has no ground-truth "
                    f"pose within {config.pose_tolerance} s ({missing.size} such frames)"
                )
            log.warning("%s: skipping %d of %d frames with no ground-truth pose within %g s", root, missing.size,
                        len(rgb), config.pose_tolerance)
            keep = np.setdiff1d(np.arange(len(rgb)), missing)
            rgb, depth, rgb_ts, poses = [rgb[k] for k in keep], [depth[k] for k in keep], rgb_ts[keep], poses[keep]
        files = FrameFiles(rgb, depth, rgb_ts, poses, config.depth_scale, "dataset.depth_scale (PNG units per metre)")
        name = root.name.removeprefix("rgbd_dataset_")
        super().__init__(config, name=name, source=root, files=files, intrinsics=intrinsics, fps=config.fps,
                         distortion=distortion)


def tum_camera(config: TUMConfig, root: Path) -> tuple[Intrinsics, Distortion | None]:
    """The files' intrinsics and lens distortion: the explicit intrinsics when given (distortion only
    from ``dataset.distortion``), else the preset's (``auto``: from the folder name)."""
    explicit = config.explicit_intrinsics()
    if explicit is not None:
        return explicit, config.distortion_or(None)
    camera = config.camera
    if camera == "auto":
        match = re.search(r"(?:freiburg|fr)([123])", root.name.lower())
        if match is None:
            raise ConfigError(
                f"dataset.camera: cannot tell the TUM camera from the folder name {root.name!r}; set "
                f"dataset.camera to fr1, fr2, fr3 or ros, or give dataset.fx, fy, cx, cy"
            )
        camera = f"fr{match.group(1)}"
    own = Distortion("radtan", TUM_DISTORTION[camera]) if camera in TUM_DISTORTION else None
    return Intrinsics(*TUM_CAMERAS[camera], 640, 480), config.distortion_or(own)


def _read_list(path: Path, columns: int) -> tuple[np.ndarray, list[list[str]]]:
    """Timestamps ``(N,)`` (first column) and the rows of a TUM list file, comments skipped; rows must
    have ``columns`` fields and strictly increasing timestamps."""
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    stamps, rows = [], []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != columns:
            raise DataError(f"{path}: line {line_no}: {len(fields)} fields, expected {columns}")
        try:
            stamps.append(float(fields[0]))
        except ValueError as err:
            raise DataError(f"{path}: line {line_no}: bad timestamp {fields[0]!r}") from err
        rows.append(fields)
    if not rows:
        raise DataError(f"{path}: no frames")
    stamps = np.array(stamps)
    check_increasing(stamps, path, what="entry")
    return stamps, rows


def _associate(root: Path, tolerance: float) -> tuple[np.ndarray, list[Path], list[Path]]:
    """Paired RGB timestamps ``(N,)``, RGB paths and depth paths: from associations.txt when there
    is one (saying so, and warning where it disagrees with rgb.txt or pairs beyond ``tolerance``:
    a file left from before rgb.txt was edited), else rgb.txt and depth.txt paired within ``tolerance``."""
    associations = root / "associations.txt"
    if associations.is_file():
        stamps, rows = _read_list(associations, 4)
        log.info("%s: frames paired as associations.txt lists them (%d pairs)", root, len(rows))
        try:
            far = sum(abs(float(r[2]) - float(r[0])) > tolerance for r in rows)
        except ValueError as err:
            raise DataError(f"{associations}: a depth timestamp is not a number ({err})") from None
        if far:
            log.warning("%s: %d of %d pairs are more than %g s apart (dataset.associate_tolerance); used as listed",
                        associations, far, len(rows), tolerance)
        try:
            listed = {r[1] for r in _read_list(root / "rgb.txt", 2)[1]} if (root / "rgb.txt").is_file() else None
        except DataError as err:  # associations.txt is what is read; a broken rgb.txt only loses the check
            log.warning("%s (not used: associations.txt pairs the frames)", err)
            listed = None
        if listed is not None:
            unlisted = sum(r[1] not in listed for r in rows)
            if unlisted:
                log.warning("%s pairs %d frames, %d of them not in rgb.txt (which lists %d): associations.txt is "
                            "used; delete it to pair rgb.txt and depth.txt instead", associations, len(rows),
                            unlisted, len(listed))
        return stamps, [root / r[1] for r in rows], [root / r[3] for r in rows]
    rgb_ts, rgb_rows = _read_list(root / "rgb.txt", 2)
    depth_ts, depth_rows = _read_list(root / "depth.txt", 2)
    # Greedy one-to-one pairing by increasing time difference, as TUM's associate.py does.
    nearest = np.clip(np.searchsorted(depth_ts, rgb_ts), 1, len(depth_ts) - 1)
    candidates = []
    for i, j in enumerate(nearest):
        for k in {j - 1, j} if len(depth_ts) > 1 else {0}:
            gap = abs(rgb_ts[i] - depth_ts[k])
            if gap < tolerance:
                candidates.append((gap, i, k))
    pairs, used_rgb, used_depth = {}, set(), set()
    for _, i, k in sorted(candidates):
        if i not in used_rgb and k not in used_depth:
            pairs[i] = k
            used_rgb.add(i)
            used_depth.add(k)
    if not pairs:
        raise DataError(f"{root / 'rgb.txt'}: no frame has a depth image within {tolerance} s in depth.txt")
    if len(pairs) < len(rgb_ts):
        log.warning("%s: skipping %d of %d rgb frames with no depth image within %g s", root,
                    len(rgb_ts) - len(pairs), len(rgb_ts), tolerance)
    order = sorted(pairs)
    return rgb_ts[order], [root / rgb_rows[i][1] for i in order], [root / depth_rows[pairs[i]][1] for i in order]


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray, tolerance: float) -> np.ndarray:
    """Poses ``(M, 4, 4)`` at times ``query (M,)`` from samples ``poses (N, 4, 4)`` at ``stamps (N,)``:
    slerp and linear between the two samples around a query when they are at most ``2 * tolerance``
    apart, else the nearest sample if within ``tolerance``, else NaN."""
    out = np.full((len(query), 4, 4), np.nan)
    after = np.searchsorted(stamps, query)
    for m, (t, j) in enumerate(zip(query, after)):
        if 0 < j < len(stamps) and stamps[j] - stamps[j - 1] <= 2 * tolerance:
            a, b = j - 1, j
            w = (t - stamps[a]) / (stamps[b] - stamps[a])
            rotation = Slerp([0.0, 1.0], Rotation.from_matrix(poses[[a, b], :3, :3]))([w]).as_matrix()[0]
            out[m] = np.eye(4)
            out[m, :3, :3] = rotation
            out[m, :3, 3] = (1 - w) * poses[a, :3, 3] + w * poses[b, :3, 3]
            continue
        near = [k for k in (j - 1, j) if 0 <= k < len(stamps)]
        k = min(near, key=lambda k: abs(stamps[k] - t))
        if abs(stamps[k] - t) <= tolerance:
            out[m] = poses[k]
    return out


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps ``(N,)`` and camera-to-world poses ``(N, 4, 4)`` of a TUM trajectory file."""
    stamps, rows = _read_list(Path(path), 8)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for n, row in enumerate(rows):
        where = f"entry {n} (t={row[0]})"
        try:
            values = np.array([float(v) for v in row[1:]])
        except ValueError as err:
            raise DataError(f"{path}: {where}: not numbers ({err})") from err
        norm = np.linalg.norm(values[3:])
        if not np.isfinite(values).all() or abs(norm - 1) > QUATERNION_TOLERANCE:
            raise DataError(f"{path}: {where}: pose is not a rigid transform (quaternion norm {norm:.6g})")
        poses[n, :3, :3] = Rotation.from_quat(values[3:]).as_matrix()
        poses[n, :3, 3] = values[:3]
    return stamps, poses


def write_tum_trajectory(path: Path, timestamps: np.ndarray, c2w: np.ndarray) -> None:
    """Write ``c2w (N, 4, 4)`` camera-to-world poses at ``timestamps (N,)`` seconds as a TUM trajectory
    file (``timestamp tx ty tz qx qy qz qw``), atomically; evo reads it with ``file_interface``."""
    path = Path(path)
    timestamps, c2w = np.asarray(timestamps, dtype=np.float64), np.asarray(c2w, dtype=np.float64)
    if c2w.shape != (len(timestamps), 4, 4):
        raise ValueError(f"{path}: poses have shape {c2w.shape}, expected ({len(timestamps)}, 4, 4)")
    check_increasing(timestamps, path, what="pose")
    for n, pose in enumerate(c2w):
        check_rigid(pose, path, f"pose {n}")
    quats = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1  # one sign for each rotation, so equal poses give equal files
    lines = ["# timestamp tx ty tz qx qy qz qw\n"]
    lines += [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*p[:3, 3], *q)) + "\n" for t, p, q in zip(timestamps, c2w, quats)]
    atomic_write(path, "".join(lines))


def write_tum(folder: Path, frames: Iterable[Frame], *, depth_scale: float = TUM_DEPTH_SCALE) -> int:
    """Write ``frames`` (each with depth and pose) into ``folder`` as a TUM RGB-D sequence: ``rgb/``,
    ``depth/``, ``rgb.txt``, ``depth.txt``, ``associations.txt``, ``groundtruth.txt``.  Intrinsics are
    not part of the format (pass them to the reader as fx, fy, cx, cy).  Returns the frame count."""
    folder = Path(folder)
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    stamps, poses, names = [], [], []
    for n, frame in enumerate(frames):
        if frame.depth is None or frame.c2w is None:
            raise ValueError(f"frame {n}: the TUM writer needs depth and a pose for every frame")
        name = f"{frame.timestamp:.6f}.png"
        write_rgb(folder / "rgb" / name, frame.rgb)
        write_depth(folder / "depth" / name, frame.depth, depth_scale)
        stamps.append(frame.timestamp)
        poses.append(frame.c2w)
        names.append(name)
    for kind in ("rgb", "depth"):
        (folder / f"{kind}.txt").write_text(f"# {kind}\n# timestamp filename\n" + "".join(
            f"{t:.6f} {kind}/{name}\n" for t, name in zip(stamps, names)))
    (folder / "associations.txt").write_text("".join(
        f"{t:.6f} rgb/{name} {t:.6f} depth/{name}\n" for t, name in zip(stamps, names)))
    write_tum_trajectory(folder / "groundtruth.txt", np.array(stamps), np.stack(poses))
    return len(stamps)
