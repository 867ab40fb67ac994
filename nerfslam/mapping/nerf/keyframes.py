"""The keyframes a NeRF mapper trains on, as the packets last described them, and the random pixel
batches drawn from them."""

from __future__ import annotations

import dataclasses

import torch

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import KeyframePacket


@dataclasses.dataclass
class PixelBatch:
    """Pixels drawn uniformly from all keyframes.

    Attributes:
        keyframe: ``(R,)`` int64 slot of each pixel's keyframe.
        directions: ``(R, 3)`` camera-frame ray directions with unit z.
        rgb: ``(R, 3)`` target colour.
        depth: ``(R,)`` the tracker's z-depth (NaN where it gave none).
        variance: ``(R,)`` its variance (NaN where it gave none).
    """

    keyframe: torch.Tensor
    directions: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    variance: torch.Tensor


class KeyframeStore:
    """Images, depths, depth variances and prior poses of every keyframe received, one slot per frame
    id, on ``device``.  A keyframe re-sent in a later packet overwrites its slot."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.intrinsics: Intrinsics | None = None
        self.slots: dict[int, int] = {}
        self._ids = torch.zeros(0, dtype=torch.int64)
        self._poses = torch.zeros(0, 4, 4, device=self.device)
        self._images = self._depths = self._variances = None

    def __len__(self) -> int:
        return len(self.slots)

    # The storage grows by doubling (a tracker adds one keyframe per packet); these are the used slots.
    @property
    def frame_ids(self) -> torch.Tensor:
        """``(K,)`` int64 frame id of each slot."""
        return self._ids[: len(self)]

    @property
    def poses(self) -> torch.Tensor:
        """``(K, 4, 4)`` prior camera-to-world poses (a view: writes go to the store)."""
        return self._poses[: len(self)]

    @property
    def images(self) -> torch.Tensor:
        """``(K, H, W, 3)`` colour."""
        return self._images[: len(self)]

    @property
    def depths(self) -> torch.Tensor:
        """``(K, H, W)`` z-depth, NaN where the packet had none."""
        return self._depths[: len(self)]

    @property
    def variances(self) -> torch.Tensor:
        """``(K, H, W)`` depth variance, NaN where the packet had none."""
        return self._variances[: len(self)]

    def _reserve(self, count: int) -> None:
        """Make room for ``count`` slots in total."""
        capacity = self._ids.shape[0]
        if count <= capacity:
            return
        grow = max(count, 2 * capacity) - capacity

        def extend(t: torch.Tensor) -> torch.Tensor:
            return torch.cat([t, t.new_zeros(grow, *t.shape[1:])])

        self._ids, self._poses = extend(self._ids), extend(self._poses)
        self._images, self._depths, self._variances = extend(self._images), extend(self._depths), extend(self._variances)

    def add(self, packet: KeyframePacket) -> tuple[torch.Tensor, torch.Tensor]:
        """Store the packet's keyframes.

        Returns:
            ``new (J,)``: slots that were created, and ``moved (L,)``: slots of re-sent keyframes whose
            prior pose changed.
        """
        if self.intrinsics is None:
            self.intrinsics = packet.intrinsics
            h, w = packet.intrinsics.height, packet.intrinsics.width
            self._images = torch.zeros(0, h, w, 3, device=self.device)
            self._depths = torch.zeros(0, h, w, device=self.device)
            self._variances = torch.zeros(0, h, w, device=self.device)
        elif packet.intrinsics != self.intrinsics:
            raise ValueError(
                f"KeyframePacket of frames {packet.frame_ids.tolist()}: intrinsics {packet.intrinsics} differ from "
                f"the earlier keyframes' {self.intrinsics}; the NeRF mapper supports one camera"
            )
        ids = [int(i) for i in packet.frame_ids]
        fresh = [i for i in ids if i not in self.slots]
        if fresh:
            start = len(self.slots)
            self._reserve(start + len(fresh))
            self._ids[start : start + len(fresh)] = torch.tensor(fresh, dtype=torch.int64)
            self.slots.update({frame_id: start + j for j, frame_id in enumerate(fresh)})
        slots = torch.tensor([self.slots[i] for i in ids], dtype=torch.int64, device=self.device)
        new_mask = torch.tensor([i in fresh for i in ids], device=self.device)
        poses = packet.poses.to(self.device, torch.float32)
        moved = slots[~new_mask & ((self.poses[slots] - poses).abs().amax(dim=(1, 2)) > 1e-7)]
        self._poses[slots] = poses
        self._images[slots] = packet.images.to(self.device, torch.float32)
        if packet.depths is None:
            self._depths[slots] = torch.nan
            self._variances[slots] = torch.nan
        else:
            self._depths[slots] = packet.depths.to(self.device, torch.float32)
            self._variances[slots] = packet.depth_variances.to(self.device, torch.float32)
        return slots[new_mask], moved

    def restore_poses(self, frame_ids: torch.Tensor, poses: torch.Tensor, intrinsics: Intrinsics | None = None) -> None:
        """Hold the keyframes ``frame_ids (K,)`` with prior ``poses (K, 4, 4)``, seen with
        ``intrinsics``, and no images (a map loaded from a checkpoint: it renders and reports its
        keyframe poses, it does not train)."""
        self.intrinsics = intrinsics
        self.slots = {int(i): k for k, i in enumerate(frame_ids)}
        self._ids = frame_ids.to(torch.int64).clone()
        self._poses = poses.to(self.device, torch.float32).clone()

    def sample(self, count: int, generator: torch.Generator | None = None) -> PixelBatch:
        """``count`` pixels drawn uniformly (with replacement) over all pixels of all keyframes."""
        k, (h, w) = len(self), self._depths.shape[1:]
        flat = torch.randint(k * h * w, (count,), device=self.device, generator=generator)
        keyframe, pixel = flat // (h * w), flat % (h * w)
        v, u = pixel // w, pixel % w
        return PixelBatch(
            keyframe=keyframe,
            directions=self.intrinsics.unproject(u.float(), v.float()),
            rgb=self._images[keyframe, v, u],
            depth=self._depths[keyframe, v, u],
            variance=self._variances[keyframe, v, u],
        )
