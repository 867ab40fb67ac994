"""Frames and sequences: what a dataset gives the engine."""

from __future__ import annotations

import dataclasses

import numpy as np

from nerfslam.geometry.camera import Intrinsics


@dataclasses.dataclass
class Frame:
    """One image of a sequence.

    Attributes:
        index: position in the (selected) sequence, 0-based; also the keyframe id.
        timestamp: seconds (the format's own clock; index / fps when it has none).
        rgb: ``(H, W, 3)`` float32 in [0, 1].
        depth: ``(H, W)`` float32 z-depth in metres (0 = invalid), or None.
        c2w: ``(4, 4)`` float64 camera-to-world, OpenCV axes, or None.
        intrinsics: of ``rgb``.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray | None
    c2w: np.ndarray | None
    intrinsics: Intrinsics

    def observation(self) -> "Frame":
        """The frame as a tracker may see it: image, time and intrinsics, no ground truth."""
        return dataclasses.replace(self, depth=None, c2w=None)
