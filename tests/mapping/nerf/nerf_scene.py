"""Keyframe packets of the analytic box room (``tests/box_room.py``) for the NeRF mapper tests."""

from __future__ import annotations

import numpy as np
import torch

from box_room import BoxRoom
from nerfslam.geometry.lie import so3_exp
from nerfslam.interfaces import KeyframePacket


def room_packet(room: BoxRoom, indices, depth_variance: float = 1e-4, poses: torch.Tensor | None = None) -> KeyframePacket:
    """Packet of the room's views ``indices`` with exact images and depths, a constant depth variance,
    and the ground-truth poses unless ``poses (K, 4, 4)`` are given."""
    indices = list(indices)
    depths = torch.from_numpy(np.stack([room.depth(i) for i in indices]))
    k = len(indices)
    return KeyframePacket(
        frame_ids=torch.tensor(indices, dtype=torch.int64),
        poses=torch.from_numpy(room.poses[indices]).float() if poses is None else poses.float(),
        pose_covariances=torch.eye(6).repeat(k, 1, 1) * 1e-6,
        images=torch.from_numpy(np.stack([room.rgb(i) for i in indices])),
        depths=depths,
        depth_variances=torch.full_like(depths, depth_variance),
        intrinsics=room.intrinsics,
    )


def perturb(poses: torch.Tensor, rotation: float, translation: float, seed: int = 0) -> torch.Tensor:
    """``poses (K, 4, 4)`` left-multiplied by rotations of ``rotation`` rad and translations of
    ``translation`` (fixed norms, random axes)."""
    g = torch.Generator().manual_seed(seed)
    k = poses.shape[0]
    delta = torch.eye(4).repeat(k, 1, 1)
    delta[:, :3, :3] = so3_exp(torch.nn.functional.normalize(torch.randn(k, 3, generator=g), dim=-1) * rotation)
    delta[:, :3, 3] = torch.nn.functional.normalize(torch.randn(k, 3, generator=g), dim=-1) * translation
    return delta @ poses
