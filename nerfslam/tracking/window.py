"""The tracker's active window of keyframes, and the packet that carries it to the mapper."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import KeyframePacket


@dataclasses.dataclass
class WindowKeyframe:
    """A tracker's current estimate of one keyframe (CPU float32 tensors, ``H x W`` pixels).

    Attributes:
        frame_id: index of the frame in the sequence.
        pose: ``(4, 4)`` camera-to-world.
        pose_covariance: ``(6, 6)`` in (rotation, translation) order, left perturbation.
        image: ``(H, W, 3)`` RGB in [0, 1].
        depth: ``(H, W)`` z-depth (0 = invalid) or None.
        depth_variance: ``(H, W)`` or None (given exactly when ``depth`` is).
    """

    frame_id: int
    pose: torch.Tensor
    pose_covariance: torch.Tensor
    image: torch.Tensor
    depth: torch.Tensor | None = None
    depth_variance: torch.Tensor | None = None


class ActiveWindow:
    """The most recent ``size`` keyframes, oldest first (the paper's sliding window holds 8)."""

    def __init__(self, size: int = 8) -> None:
        if size < 1:
            raise ValueError(f"active window size must be at least 1, got {size}")
        self.size = size
        self._keyframes: list[WindowKeyframe] = []

    def add(self, keyframe: WindowKeyframe) -> WindowKeyframe | None:
        """Append ``keyframe``; the keyframe that fell out of the window, if any."""
        if self._keyframes and keyframe.frame_id <= self._keyframes[-1].frame_id:
            raise ValueError(
                f"keyframe {keyframe.frame_id} is not newer than the window's last keyframe {self._keyframes[-1].frame_id}"
            )
        self._keyframes.append(keyframe)
        return self._keyframes.pop(0) if len(self._keyframes) > self.size else None

    def __len__(self) -> int:
        return len(self._keyframes)

    def __iter__(self) -> Iterator[WindowKeyframe]:
        return iter(self._keyframes)

    def packet(self, intrinsics: Intrinsics, frame_index: int) -> KeyframePacket:
        """The whole window as a :class:`KeyframePacket` (depths None when the keyframes have none)."""
        if not self._keyframes:
            raise ValueError("an empty active window has no packet")
        frames = self._keyframes
        has_depth = [kf.depth is not None for kf in frames]
        if any(has_depth) and not all(has_depth):
            raise ValueError("active window mixes keyframes with and without depth")
        depths = variances = None
        if all(has_depth):
            depths = torch.stack([kf.depth for kf in frames]).float()
            variances = torch.stack([kf.depth_variance for kf in frames]).float()
        return KeyframePacket(
            frame_ids=torch.tensor([kf.frame_id for kf in frames], dtype=torch.int64),
            poses=torch.stack([kf.pose for kf in frames]).float(),
            pose_covariances=torch.stack([kf.pose_covariance for kf in frames]).float(),
            images=torch.stack([kf.image for kf in frames]).float(),
            depths=depths,
            depth_variances=variances,
            intrinsics=intrinsics,
            frame_index=frame_index,
        )
