"""What the engine expects of a tracker."""

from __future__ import annotations

from typing import Protocol

import torch

from nerfslam.data.types import Frame
from nerfslam.tracking.packet import KeyframePacket


class Tracker(Protocol):
    """Consumes frames in order; emits a :class:`KeyframePacket` on every new keyframe.

    Built by ``registry.build("tracker", config, intrinsics=..., ground_truth=..., covariance=...,
    seed=..., device=...)``; ``ground_truth`` (a :class:`nerfslam.data.sequence.GroundTruth`) is for
    oracle trackers only: a real tracker must not read it.
    """

    def track(self, frame: Frame) -> KeyframePacket | None:
        """Process one frame (rgb and intrinsics only); a packet when it made a new keyframe."""

    def finish(self) -> KeyframePacket | None:
        """Called after the last frame: a final packet (e.g. after a last global BA), or None."""

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The tracker's current estimate of every keyframe: ``(frame_ids (K,), poses (K, 4, 4))``."""
