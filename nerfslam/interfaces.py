"""The contracts between the parts of a run, in the order data flows through them.

A dataset yields :class:`Frame` s; a :class:`Tracker` turns them into :class:`KeyframePacket` s (the
only channel from tracker to mapper); a :class:`Mapper` takes the packets and renders :class:`Render`
s, which the evaluation compares with ground truth.  ``docs/architecture.md`` draws the whole flow.

One invalid-pixel rule holds for every depth measurement that crosses a contract (a frame's
ground-truth depth, a packet's depths): a pixel is valid where its depth is finite and > 0
(:func:`valid_depth`), and an invalid pixel holds depth 0; where a variance goes with the depth, it
is inf at the invalid pixels and finite and > 0 at the valid ones.  A render is not a measurement:
where its ray hits nothing its depth is NaN (a hole), which :func:`valid_depth` also rejects.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from nerfslam.atomic import atomic_write
from nerfslam.geometry.camera import Intrinsics

if TYPE_CHECKING:
    import trimesh


def valid_depth(depth: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """The invalid-pixel rule: bool mask, True where ``depth`` (any shape) is finite and > 0."""
    if isinstance(depth, torch.Tensor):
        return torch.isfinite(depth) & (depth > 0)
    return np.isfinite(depth) & (depth > 0)


@dataclasses.dataclass
class Frame:
    """One image of a sequence.

    Attributes:
        index: position in the (selected) sequence, 0-based; also the keyframe id.
        timestamp: seconds (the format's own clock; index / fps when it has none).
        rgb: ``(H, W, 3)`` float32 in [0, 1].
        depth: ``(H, W)`` float32 ground-truth z-depth in metres (0 = invalid), or None.
        c2w: ``(4, 4)`` float64 ground-truth camera-to-world, OpenCV axes, or None.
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
        depths: ``(K, H, W)`` z-depth in map units, 0 at invalid pixels (the module's rule), or None
            when the tracker gives no depth.
        depth_variances: ``(K, H, W)`` variance of ``depths`` (map units squared), inf exactly where
            the depth is invalid; None exactly when ``depths`` is.
        intrinsics: of ``images`` (and of ``depths``).
        frame_index: the sequence index of the frame that made the packet.

    Raises:
        ValueError: on construction, a shape that does not match, or depths and variances that break
            the invalid-pixel rule (the message names the packet's frame and the first keyframe).
    """

    frame_ids: torch.Tensor
    poses: torch.Tensor
    pose_covariances: torch.Tensor
    images: torch.Tensor
    depths: torch.Tensor | None
    depth_variances: torch.Tensor | None
    intrinsics: Intrinsics
    frame_index: int = 0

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
        if self.depths is not None:
            self._check_invalid_pixels()

    def _check_invalid_pixels(self) -> None:
        valid = valid_depth(self.depths)
        variance = self.depth_variances
        broken = ~(valid | (self.depths == 0)) | torch.where(
            valid, ~(torch.isfinite(variance) & (variance > 0)), variance != torch.inf)
        if bool(broken.any()):
            first = int(broken.flatten(1).any(1).nonzero()[0])
            raise ValueError(
                f"KeyframePacket of frame {self.frame_index}: {int(broken.sum())} pixels break the invalid-pixel rule "
                f"(first in keyframe {int(self.frame_ids[first])}): a depth is finite and > 0 with a finite, "
                "positive variance, or 0 with variance inf (nerfslam.interfaces)")

    def __len__(self) -> int:
        return int(self.frame_ids.shape[0])

    def to_npz(self, path: Path) -> None:
        """Write the packet to ``path`` (compressed ``.npz``, images as float16), atomically."""
        none = np.zeros(0, np.float32)
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer, frame_ids=self.frame_ids.numpy(), poses=self.poses.numpy(),
            pose_covariances=self.pose_covariances.numpy(), images=self.images.numpy().astype(np.float16),
            depths=self.depths.numpy() if self.depths is not None else none,
            depth_variances=self.depth_variances.numpy() if self.depth_variances is not None else none,
            intrinsics=np.array([self.intrinsics.fx, self.intrinsics.fy, self.intrinsics.cx, self.intrinsics.cy,
                                 self.intrinsics.width, self.intrinsics.height]),
            frame_index=np.array(self.frame_index),
        )
        atomic_write(Path(path), buffer.getvalue())

    @classmethod
    def from_npz(cls, path: Path) -> "KeyframePacket":
        """Read a packet written by :meth:`to_npz`.

        Files written before ``pose_covariances`` and ``frame_index`` were saved read back with NaN
        covariances and the newest keyframe's index; their invalid pixels' variance 0 becomes inf.

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: an array is missing, or the packet is malformed (naming ``path``).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not found")
        with np.load(path) as data:
            missing = {"frame_ids", "poses", "images", "depths", "depth_variances", "intrinsics"} - set(data.files)
            if missing:
                raise ValueError(f"{path}: missing array(s) {', '.join(sorted(missing))}")
            arrays = {name: data[name] for name in data.files}
        fx, fy, cx, cy, width, height = arrays["intrinsics"].tolist()
        ids = torch.from_numpy(arrays["frame_ids"].astype(np.int64))
        depths, variances = arrays["depths"].astype(np.float32), arrays["depth_variances"].astype(np.float32)
        if depths.size:
            variances = np.where(depths == 0, np.inf, variances).astype(np.float32)
        covariances = arrays.get("pose_covariances", np.full((len(ids), 6, 6), np.nan, np.float32))
        try:
            return cls(
                frame_ids=ids, poses=torch.from_numpy(arrays["poses"].astype(np.float32)),
                pose_covariances=torch.from_numpy(covariances.astype(np.float32)),
                images=torch.from_numpy(arrays["images"].astype(np.float32)),
                depths=torch.from_numpy(depths) if depths.size else None,
                depth_variances=torch.from_numpy(variances) if depths.size else None,
                intrinsics=Intrinsics(fx, fy, cx, cy, int(width), int(height)),
                frame_index=int(arrays["frame_index"]) if "frame_index" in arrays else int(ids.max()),
            )
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from error


class Tracker(Protocol):
    """Consumes frames in order; emits a :class:`KeyframePacket` on every new keyframe.

    Built by ``registry.build("tracker", config, intrinsics=..., ground_truth=..., covariance=...,
    seed=..., device=...)``.  ``ground_truth`` (a :class:`nerfslam.data.sequence.GroundTruth`) is
    given only to a tracker that declares ``uses_ground_truth``; any other gets None.
    """

    map_frame_is_world: bool
    """Its poses are in the world frame, in metres (an oracle): the mapper may take the scene's
    ground-truth bounds.  Otherwise the map frame is the tracker's own and the mapper finds its bounds
    from the packets."""
    uses_ground_truth: bool
    """It reads the sequence's ground truth (an oracle for controlled ablations)."""

    def track(self, frame: Frame) -> KeyframePacket | None:
        """Process one frame (rgb and intrinsics only); a packet when it made a new keyframe."""

    def finish(self) -> KeyframePacket | None:
        """Called after the last frame: a final packet (e.g. after a last global BA), or None."""

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The tracker's current estimate of every keyframe: ``(frame_ids (K,), poses (K, 4, 4))``."""


@dataclasses.dataclass
class Render:
    """A rendered view: ``rgb (H, W, 3)`` in [0, 1] and z-``depth (H, W)`` in map units (NaN where
    nothing was hit)."""

    rgb: torch.Tensor
    depth: torch.Tensor


class Mapper(Protocol):
    """Receives packets, does one unit of work per :meth:`step`, renders views.

    Built by ``registry.build("mapper", config, seed=..., device=..., bounds=...)``; ``bounds`` is the
    scene's ``(2, 3)`` box when the tracker's map frame is the world's, else None.
    """

    def add_packet(self, packet: KeyframePacket) -> None:
        """Take the packet's keyframes; re-sent keyframes overwrite the older estimate."""

    def step(self) -> dict[str, float]:
        """One unit of work (an optimisation iteration, one fused frame); scalars to log."""

    def render(self, c2w: torch.Tensor, intrinsics: Intrinsics) -> Render:
        """Render colour and depth from camera-to-world ``c2w (4, 4)`` in the map frame."""

    def keyframe_poses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current (possibly refined) keyframes: ``(frame_ids (K,), poses (K, 4, 4))``."""

    def mesh(self, resolution: int) -> trimesh.Trimesh:
        """The map's surface in the map frame as a vertex-coloured mesh; ``resolution``: voxels
        along the scene box's longest side, where the mapper's mesh has no resolution of its own."""

    def save(self, run_dir: Path) -> None:
        """Write the mapper's artefacts (mesh, checkpoint) into ``run_dir``."""
