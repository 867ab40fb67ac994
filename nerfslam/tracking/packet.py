"""The keyframe packet: the only channel from a tracker to a mapper."""

from __future__ import annotations

import dataclasses

import torch

from nerfslam.geometry.camera import Intrinsics


@dataclasses.dataclass
class KeyframePacket:
    """The tracker's current estimate of its whole active window (at most 8 keyframes), sent on every
    new keyframe.  A keyframe re-sent in a later packet overwrites the mapper's older estimate.

    All tensors are float32 on the CPU; ``K`` keyframes of ``H x W`` pixels.

    Attributes:
        frame_ids: ``(K,)`` int64, index in the sequence of each keyframe (its identity).
        poses: ``(K, 4, 4)`` camera-to-world, OpenCV axes, in the tracker's map frame.
        pose_covariances: ``(K, 6, 6)`` marginal covariance of each pose, tangent order
            (rotation, translation), left-perturbation ``T = exp(xi) T_hat``.
        images: ``(K, H, W, 3)`` RGB in [0, 1].
        depths: ``(K, H, W)`` z-depth in map units, or None when the tracker gives no depth;
            0 or NaN marks invalid pixels.
        depth_variances: ``(K, H, W)`` variance of ``depths`` (map units squared), or None.
        intrinsics: of ``images`` (and of ``depths``).
        timestamp: the sequence index of the frame that made the packet.
    """

    frame_ids: torch.Tensor
    poses: torch.Tensor
    pose_covariances: torch.Tensor
    images: torch.Tensor
    depths: torch.Tensor | None
    depth_variances: torch.Tensor | None
    intrinsics: Intrinsics
    timestamp: int = 0

    def __post_init__(self) -> None:
        k = self.frame_ids.shape[0]
        h, w = self.intrinsics.height, self.intrinsics.width
        expect = {
            "poses": (self.poses, (k, 4, 4)),
            "pose_covariances": (self.pose_covariances, (k, 6, 6)),
            "images": (self.images, (k, h, w, 3)),
            "depths": (self.depths, (k, h, w)),
            "depth_variances": (self.depth_variances, (k, h, w)),
        }
        for field, (value, shape) in expect.items():
            if value is not None and tuple(value.shape) != shape:
                raise ValueError(f"KeyframePacket.{field} has shape {tuple(value.shape)}, expected {shape}")
        if (self.depths is None) != (self.depth_variances is None):
            raise ValueError("KeyframePacket: depths and depth_variances must both be given or both be None")

    def __len__(self) -> int:
        return int(self.frame_ids.shape[0])
