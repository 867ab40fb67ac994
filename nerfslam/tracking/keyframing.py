"""Keyframe selection by mean optical flow, and the flow a depth map and a relative pose induce.

The paper adds a keyframe as soon as the mean optical flow between the last keyframe and the current
frame exceeds 2.5 pixels.  A real tracker measures that flow; an oracle computes it from ground-truth
geometry with :func:`induced_flow`.
"""

from __future__ import annotations

import math

import torch

from nerfslam.geometry.camera import Intrinsics


def induced_flow(depth: torch.Tensor, intrinsics: Intrinsics, target_from_source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The optical flow from a source view to a target view that the source's depth induces.

    Each source pixel ``(u, v)`` is back-projected with its depth, moved into the target camera by
    ``target_from_source`` and projected again; the flow is the pixel displacement.

    Args:
        depth: ``(H, W)`` z-depth of the source view; 0 or NaN marks invalid pixels.
        intrinsics: of both views.
        target_from_source: ``(4, 4)`` rigid transform taking source-camera points into the target
            camera (``inv(c2w_target) @ c2w_source``).

    Returns:
        ``flow (H, W, 2)`` in pixels (du, dv), and ``valid (H, W)`` bool: the depth is valid and the
        point lies in front of the target camera (flow elsewhere is 0).
    """
    depth = depth.to(torch.float64)
    rays = intrinsics.rays(device=depth.device, dtype=torch.float64)
    T = target_from_source.to(device=depth.device, dtype=torch.float64)
    points = rays * torch.nan_to_num(depth, nan=0.0)[..., None]
    moved = points @ T[:3, :3].T + T[:3, 3]
    z = moved[..., 2]
    valid = torch.isfinite(depth) & (depth > 0) & (z > 1e-6)
    safe_z = torch.where(valid, z, torch.ones_like(z))
    u = intrinsics.fx * moved[..., 0] / safe_z + intrinsics.cx
    v = intrinsics.fy * moved[..., 1] / safe_z + intrinsics.cy
    v0, u0 = torch.meshgrid(
        torch.arange(intrinsics.height, device=depth.device, dtype=torch.float64),
        torch.arange(intrinsics.width, device=depth.device, dtype=torch.float64),
        indexing="ij",
    )
    flow = torch.stack([u - u0, v - v0], dim=-1) * valid[..., None]
    return flow, valid


def mean_flow_magnitude(flow: torch.Tensor, valid: torch.Tensor) -> float:
    """Mean length in pixels of ``flow (H, W, 2)`` over ``valid (H, W)``; infinite when no pixel is
    valid (no overlap left: the view has moved on)."""
    count = int(valid.sum())
    if count == 0:
        return math.inf
    return float(flow.norm(dim=-1)[valid].sum()) / count


class KeyframeSelector:
    """Decides which frames become keyframes: the first frame, then every frame whose mean optical
    flow from the last keyframe exceeds ``threshold_px``."""

    def __init__(self, threshold_px: float = 2.5) -> None:
        if not threshold_px > 0:
            raise ValueError(f"keyframe flow threshold must be positive, got {threshold_px}")
        self.threshold_px = float(threshold_px)
        self.last_keyframe: int | None = None
        """Frame index of the last accepted keyframe (None before the first frame)."""

    def needs_flow(self) -> bool:
        """Whether a decision needs the flow from the last keyframe (false for the first frame)."""
        return self.last_keyframe is not None

    def decide(self, frame_index: int, mean_flow_px: float | None) -> bool:
        """Whether frame ``frame_index`` is a keyframe, given its mean flow from the last keyframe
        (ignored, and may be None, for the first frame); a keyframe becomes the new reference."""
        if self.last_keyframe is None:
            is_keyframe = True
        elif mean_flow_px is None:
            raise ValueError(f"frame {frame_index}: a keyframe decision needs the mean flow from keyframe {self.last_keyframe}")
        else:
            is_keyframe = mean_flow_px > self.threshold_px
        if is_keyframe:
            self.last_keyframe = frame_index
        return is_keyframe
