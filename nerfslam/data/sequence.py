"""A sequence of frames read lazily from a dataset's files, with its ground truth kept apart.

Every dataset format parses its index (``traj.txt``, ``rgb.txt``, ``transforms.json``...) into
:class:`FrameFiles` and hands it to :class:`Sequence`, which selects frames (start/stop/stride),
undistorts them where the format's camera is distorted (:mod:`nerfslam.data.undistort`), resizes them
(intrinsics scaled to match) and loads one frame at a time, so sequences of thousands
of frames cost nothing until read.  What a tracker may see comes from :meth:`Sequence.observations`;
poses, depth and the scene mesh from :attr:`Sequence.ground_truth`.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import ComponentConfig
from nerfslam.data.errors import DataError
from nerfslam.data.images import read_depth, read_rgb, resize_depth, resize_rgb
from nerfslam.data.undistort import RADTAN_LENGTHS, Distortion, Undistortion
from nerfslam.geometry.bounds import bounds_from_views
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame, valid_depth

log = logging.getLogger(__name__)

BOUNDS_FRAMES = 8
"""Frames back-projected to estimate the scene bounds when there is no mesh."""
CAMERA_BOUNDS_PADDING = 1.0
"""Metres added around the camera positions when they are all the bounds can come from."""


@dataclasses.dataclass
class DatasetConfig(ComponentConfig):
    """What every dataset format takes: where it is, which frames, at what resolution."""

    path: str = ""
    """Folder (or index file) of the sequence."""
    start: int = 0
    """First frame to use (index in the source sequence)."""
    stop: int = -1
    """Frame to stop before (-1 = the end)."""
    stride: int = 1
    """Use every stride-th frame."""
    width: int = 0
    """Resize frames to this width (0 = native; with only one of width/height set, the other keeps
    the aspect ratio). Intrinsics are scaled to match."""
    height: int = 0
    """Resize frames to this height (0 = native)."""

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"dataset.stride: must be at least 1, got {self.stride}")
        if self.start < 0 or self.width < 0 or self.height < 0:
            raise ConfigError("dataset.start, dataset.width and dataset.height must not be negative")


@dataclasses.dataclass
class PinholeDatasetConfig(DatasetConfig):
    """A format whose intrinsics the user may give explicitly, in place of what the format supplies."""

    fx: float = 0.0
    """Explicit intrinsics (pixels, of the files) replacing the format's own; give all of fx, fy, cx,
    cy (0 = not given)."""
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    image_width: int = 640
    """Width of the files (with explicit intrinsics)."""
    image_height: int = 480
    """Height of the files (with explicit intrinsics)."""
    distortion: list[float] | None = None
    """Lens distortion of the files as OpenCV's ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``, taken out of every
    frame (:mod:`nerfslam.data.undistort`); None: the format's own (TUM: the published coefficients
    of fr1 and fr2 with their presets, none for fr3, ``ros`` and explicit intrinsics); ``[]``: none,
    the files are used as they are."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.explicit_intrinsics()  # all four or none, checked when the config is made
        if self.distortion and len(self.distortion) not in RADTAN_LENGTHS:
            counts = " or ".join(map(str, RADTAN_LENGTHS))
            raise ConfigError(f"dataset.distortion: give k1 k2 p1 p2 [k3 [k4 k5 k6]] ({counts} numbers), or [] for "
                              f"none; got {len(self.distortion)}")

    def distortion_or(self, own: Distortion | None) -> Distortion | None:
        """The distortion to take out: the config's where it gives one (``[]``: none), else ``own``,
        the format's."""
        if self.distortion is None:
            return own
        return Distortion("radtan", tuple(self.distortion)) if self.distortion else None

    def explicit_intrinsics(self) -> Intrinsics | None:
        """The intrinsics given in the config, or None when none are.

        Raises:
            ConfigError: only some of fx, fy, cx, cy are given.
        """
        explicit = (self.fx, self.fy, self.cx, self.cy)
        if not any(explicit):
            return None
        if not all(explicit):
            raise ConfigError("dataset.fx, fy, cx, cy: give all four explicit intrinsics, or none")
        return Intrinsics(*explicit, self.image_width, self.image_height)


@dataclasses.dataclass
class FrameFiles:
    """A format's index of its source sequence, before selection: ``M`` frames.

    Attributes:
        rgb: ``M`` colour image paths.
        depth: ``M`` depth map paths (an entry None where a frame has none), or None for no depth.
        timestamps: ``(M,)`` seconds.
        poses: ``(M, 4, 4)`` camera-to-world, OpenCV axes; NaN where unknown.
        depth_scale: depth PNG units per metre.
        depth_scale_from: what set ``depth_scale``, for messages (the key or file that the user
            would change).
    """

    rgb: list[Path]
    depth: list[Path | None] | None
    timestamps: np.ndarray
    poses: np.ndarray
    depth_scale: float = 1000.0
    depth_scale_from: str = "the format's default"


PLAUSIBLE_MEDIAN_DEPTH_M = (0.01, 1000.0)
"""A frame's median valid depth outside this range (metres) is taken for a wrong depth scale: no
RGB-D camera or renderer gives a median nearer than 1 cm or farther than 1 km, while a unit mistaken
(millimetres for metres, a scale inverted) moves it by 10^3 or more."""


class GroundTruth:
    """What the evaluator and oracle trackers may read and a real tracker must not.

    Attributes:
        poses: ``(N, 4, 4)`` float64 camera-to-world of the selected frames, OpenCV axes; NaN where
            unknown.
        mesh_path: the scene's ground-truth mesh, or None.
        intrinsics: of :meth:`depth`.
        novel_views: views off the camera path (frames with depth and pose, at the same resolution),
            or None when the dataset has none (the synthetic benchmark's ``novel/`` folder).
    """

    def __init__(
        self,
        poses: np.ndarray,
        depth: Callable[[int], np.ndarray | None],
        intrinsics: Intrinsics,
        mesh_path: Path | None = None,
        novel_views: Sequence | None = None,
    ) -> None:
        self.poses = poses
        self._depth = depth
        self.intrinsics = intrinsics
        self.mesh_path = mesh_path
        self.novel_views = novel_views
        self._bounds: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.poses)

    def depth(self, i: int) -> np.ndarray | None:
        """Ground-truth z-depth of selected frame ``i``: ``(H, W)`` float32 metres (0 = invalid) at the
        sequence's resolution, or None when the dataset has none for it."""
        return self._depth(i)

    def bounds(self) -> np.ndarray:
        """The scene's ``(2, 3)`` (min corner, max corner) in world metres.

        From the mesh when there is one; else from the depth and cameras of :data:`BOUNDS_FRAMES`
        frames (:func:`nerfslam.geometry.bounds.bounds_from_views`); else from the camera positions
        padded by :data:`CAMERA_BOUNDS_PADDING`.
        """
        if self._bounds is None:
            self._bounds = self._compute_bounds()
        return self._bounds.copy()

    def _compute_bounds(self) -> np.ndarray:
        if self.mesh_path is not None:
            import trimesh

            return np.asarray(trimesh.load(self.mesh_path, force="mesh").bounds, dtype=np.float64)
        known = np.flatnonzero(np.isfinite(self.poses).all(axis=(1, 2)))
        if known.size == 0:
            raise DataError("ground truth has no known pose: the scene bounds cannot be estimated")
        chosen = known[np.unique(np.linspace(0, known.size - 1, BOUNDS_FRAMES).round().astype(int))]
        views = [(i, depth) for i in chosen if (depth := self.depth(int(i))) is not None]
        if not any(valid_depth(depth).any() for _, depth in views):
            centres = self.poses[known, :3, 3]
            return np.stack([centres.min(0) - CAMERA_BOUNDS_PADDING, centres.max(0) + CAMERA_BOUNDS_PADDING])
        return bounds_from_views(torch.from_numpy(self.poses[[i for i, _ in views]]),
                                 torch.from_numpy(np.stack([depth for _, depth in views])), self.intrinsics)


class Sequence:
    """Frames of one scene, selected and resized as the config says, loaded on access.

    Attributes:
        name: the scene's name.
        source: the folder or file the sequence was read from.
        intrinsics: of the frames as returned (after undistortion and resizing).
        native_intrinsics: of the files, or where they are distorted of the pinhole camera they are
            undistorted onto (the files' size).
        fps: frame rate of the source sequence.
        native_indices: ``(N,)`` index in the source sequence of each selected frame.
        ground_truth: poses, depth and mesh; not for trackers.
    """

    def __init__(
        self,
        config: DatasetConfig,
        *,
        name: str,
        source: Path,
        files: FrameFiles,
        intrinsics: Intrinsics,
        fps: float,
        mesh_path: Path | None = None,
        novel_views: Sequence | None = None,
        distortion: Distortion | None = None,
    ) -> None:
        """``intrinsics`` are those of the files; ``distortion`` their lens's, if any."""
        if not files.rgb:
            raise DataError(f"{source}: no frames")
        stop = None if config.stop == -1 else config.stop
        self.native_indices = np.arange(len(files.rgb))[config.start : stop : config.stride]
        if self.native_indices.size == 0:
            raise DataError(
                f"{source}: no frames selected (start={config.start}, stop={config.stop}, "
                f"stride={config.stride} of {len(files.rgb)} frames)"
            )
        self.name = name
        self.source = source
        self.fps = fps
        self._files = files
        undistorted = distortion is not None and not distortion.is_identity
        self._undistortion = Undistortion(intrinsics, distortion) if undistorted else None
        self.native_intrinsics = intrinsics if self._undistortion is None else self._undistortion.intrinsics
        if self._undistortion is not None:
            log.info("%s: frames undistorted (%s %s) from %s onto %s", source, distortion.model,
                     list(distortion.coefficients), intrinsics, self.native_intrinsics)
        native = self.native_intrinsics
        self.intrinsics = native.scaled(*_target_size(native, config.width, config.height))
        if novel_views is not None and novel_views.intrinsics != self.intrinsics:
            raise DataError(f"{novel_views.source}: novel views are {novel_views.intrinsics}, the sequence "
                            f"{self.intrinsics}")
        self.ground_truth = GroundTruth(
            files.poses[self.native_indices].astype(np.float64), self._depth, self.intrinsics, mesh_path, novel_views
        )
        self._check_depth_scale()

    def _check_depth_scale(self) -> None:
        """Read the first selected frame's depth, log its median and the scale that made it, and
        raise :class:`DataError` naming that scale's key when the median is implausible (see
        :data:`PLAUSIBLE_MEDIAN_DEPTH_M`): a wrong unit must not run to a table of kilometres."""
        files = self._files
        if files.depth is None:
            return
        first = next((int(k) for k in self.native_indices if files.depth[k] is not None), None)
        if first is None:
            return
        try:
            depth = read_depth(files.depth[first], files.depth_scale, first)
        except DataError:  # a broken file: reading that frame reports it, naming it
            return
        valid = depth[depth > 0]
        if valid.size == 0:
            return
        median = float(np.median(valid))
        npy = files.depth[first].suffix == ".npy"  # metres as floats: no scale applies
        scale = "metres (.npy files)" if npy else f"{files.depth_scale:g} PNG units per metre, from {files.depth_scale_from}"
        low, high = PLAUSIBLE_MEDIAN_DEPTH_M
        if not low <= median <= high:
            fix = "the files are not in metres" if npy else "the depth scale is wrong"
            raise DataError(f"{files.depth[first]}: frame {first}: median depth {median:.4g} m with {scale}: {fix} "
                            f"(a median outside {low:g}-{high:g} m)")
        log.info("%s: depth read at %s (frame %d: median %.2f m)", self.source, scale, first, median)

    def __len__(self) -> int:
        return int(self.native_indices.size)

    @property
    def timestamps(self) -> np.ndarray:
        """``(N,)`` seconds of the selected frames (what TUM trajectory files of estimates need)."""
        return self._files.timestamps[self.native_indices].astype(np.float64)

    def __getitem__(self, i: int) -> Frame:
        """Selected frame ``i`` with its depth and pose (ground truth included)."""
        return self._frame(self._index(i), with_ground_truth=True)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._frame(i, with_ground_truth=True)

    def observation(self, i: int) -> Frame:
        """Selected frame ``i`` as a tracker may see it: image, time and intrinsics only."""
        return self._frame(self._index(i), with_ground_truth=False)

    def observations(self) -> Iterator[Frame]:
        """The frames as a tracker may see them, in order."""
        for i in range(len(self)):
            yield self.observation(i)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames, {self.intrinsics.width}x{self.intrinsics.height})"

    def _index(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        return i % n

    def _frame(self, i: int, with_ground_truth: bool) -> Frame:
        k = int(self.native_indices[i])
        rgb = read_rgb(self._files.rgb[k], k)
        self._check_size(rgb, self._files.rgb[k], k)
        if self._undistortion is not None:
            rgb = self._undistortion.rgb(rgb)
        depth = None
        if with_ground_truth:
            depth = self._native_depth(k, like=rgb)
            depth = None if depth is None else resize_depth(depth, self.intrinsics.width, self.intrinsics.height)
        return Frame(
            index=i,
            timestamp=float(self._files.timestamps[k]),
            rgb=resize_rgb(rgb, self.intrinsics.width, self.intrinsics.height),
            depth=depth,
            c2w=self.ground_truth.poses[i].copy() if with_ground_truth else None,
            intrinsics=self.intrinsics,
        )

    def _native_depth(self, k: int, like: np.ndarray | None = None) -> np.ndarray | None:
        """Depth of source frame ``k`` at native size; ``like`` is its rgb, whose size it must have."""
        if self._files.depth is None or self._files.depth[k] is None:
            return None
        path = self._files.depth[k]
        depth = read_depth(path, self._files.depth_scale, k)
        if like is not None and depth.shape != like.shape[:2]:
            raise DataError(
                f"{path}: frame {k}: depth is {depth.shape[1]}x{depth.shape[0]} but rgb "
                f"{self._files.rgb[k]} is {like.shape[1]}x{like.shape[0]}"
            )
        self._check_size(depth, path, k)
        return depth if self._undistortion is None else self._undistortion.depth(depth)

    def _depth(self, i: int) -> np.ndarray | None:
        depth = self._native_depth(int(self.native_indices[self._index(i)]))
        return None if depth is None else resize_depth(depth, self.intrinsics.width, self.intrinsics.height)

    def _check_size(self, image: np.ndarray, path: Path, k: int) -> None:
        expected = (self.native_intrinsics.height, self.native_intrinsics.width)
        if image.shape[:2] != expected:
            raise DataError(
                f"{path}: frame {k}: image is {image.shape[1]}x{image.shape[0]}, but the sequence's "
                f"intrinsics are for {expected[1]}x{expected[0]} (with explicit dataset.fx, fy, cx, cy, give the "
                f"files' size as dataset.image_width and dataset.image_height)"
            )


def _target_size(native: Intrinsics, width: int, height: int) -> tuple[int, int]:
    """``(width, height)`` to resize to: native where both are 0, aspect kept where one is 0."""
    if width == 0 and height == 0:
        return native.width, native.height
    if width == 0:
        width = max(1, round(native.width * height / native.height))
    if height == 0:
        height = max(1, round(native.height * width / native.width))
    return width, height
