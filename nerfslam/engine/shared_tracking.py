"""One tracking for several mappers: the runs of a sweep that track the same frames the same way.

An offline run's tracker never sees the mapper.  What reaches the mapper and the results (a packet
per keyframe, then the trajectory after ``finish()``) depends only on the frames, the tracker, its
covariance estimator, the seed, the device, the thread count and the code.  A sweep over mappers
(Table 1's four per scene, the depth ablation's three losses) would track each sequence once per
mapper; instead the first run of such a group records what its tracker returned
(:class:`RecordingTracker`) and the others replay it (:class:`ReplayedTracker`): the same packets, in
the same order, to the bit.

- **Who shares** (:func:`group_of`): runs in ``trainer.mode: offline``, grouped by their ``dataset``, ``tracker``, ``covariance``, ``seed``,
  ``device``, ``threads`` and ``plugins``.  A recording also holds what the config does not say
  (:func:`fingerprint`): the package's source, the library versions, the threads the run really had,
  and the names, sizes and times of the sequence's files.  A recording that does not match is not
  replayed: the run tracks, and its recording replaces the old one.
- **Timing**: a replayed run reports its own time (the replay takes a fraction of a second); its
  ``results.json`` names the run that tracked and that run's time inside the tracker
  (``tracking_replayed_from``).
- **Disk**: a recording of the dense BA tracker on 200 frames at 320x240 holds ~0.3 GB (every packet
  re-sends the window's depths).  The sweep runs a group's members one after the other (:func:`grouped`) and
  deletes a recording once its group has no unfinished run (:func:`prune`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import scipy
import torch

import nerfslam
from nerfslam.atomic import atomic_write
from nerfslam.config.schema import RunConfig
from nerfslam.config.sweep import RunSpec, config_dict
from nerfslam.data.sequence import Sequence
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame, KeyframePacket, Tracker

log = logging.getLogger("nerfslam")

RECORDING = "recording.json"
"""The file that makes a recording folder complete (written last, before the folder is renamed in)."""

_SHARED_KEYS = ("dataset", "tracker", "covariance", "seed", "device", "threads", "plugins")


def group_of(cfg: RunConfig) -> str | None:
    """The hash that runs sharing one tracking have in common; None for a run that cannot share."""
    if cfg.trainer.mode != "offline":  # (real-time replay, which drops frames by timing, is never offline)
        return None
    data = config_dict(cfg)
    shared = {key: data[key] for key in _SHARED_KEYS}
    return hashlib.sha256(json.dumps(shared, sort_keys=True, default=str).encode()).hexdigest()[:16]


def grouped(runs: list[RunSpec]) -> list[RunSpec]:
    """``runs`` reordered so that each group's members follow its first one (otherwise in order)."""
    order: dict[str | None, list[RunSpec]] = {}
    for spec in runs:
        order.setdefault(group_of(spec.config) or spec.run_id, []).append(spec)
    return [spec for members in order.values() for spec in members]


def sharing(runs: Iterable[RunSpec], recordings: Path) -> set[str]:
    """The groups of ``runs`` worth a recording under ``recordings``: those of at least two of them,
    and those with a recording there already, which even one run left of the group replays (a sweep
    run one run at a time, as reproduce_paper.py does, reaches a group's last member alone)."""
    seen: dict[str, int] = {}
    for spec in runs:
        group = group_of(spec.config)
        if group is not None:
            seen[group] = seen.get(group, 0) + 1
    recorded = {path.name for path in recordings.iterdir()} if recordings.is_dir() else set()
    return {group for group, count in seen.items() if count >= 2 or group in recorded}


def prune(folder: Path, needed: set[str]) -> None:
    """Delete the recordings under ``folder`` (and unfinished attempts) whose group is not ``needed``;
    the folder itself once empty.  Only while no run records into it (the sweep holds its lock)."""
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        if path.name not in needed:
            shutil.rmtree(path, ignore_errors=True)
    if not any(folder.iterdir()):
        folder.rmdir()


def _code_digest() -> str:
    digest = hashlib.sha256()
    root = Path(nerfslam.__file__).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def fingerprint(cfg: RunConfig, sequence: Sequence, ignore: Path | None = None) -> str:
    """What a recording must match beyond the group: the package source, library versions, the
    threads this process runs with, the frame count and intrinsics, and every file under the
    sequence's ``source`` folder, or under the folder of its ``source`` file (a transforms.json's
    images lie beside it): name, size, modification time.  A dataset without a ``source`` is known
    by its config alone.  Files under ``ignore`` are left out (the experiment's own output, should it
    lie in the dataset's folder)."""
    source = getattr(sequence, "source", None)
    root = None if source is None else Path(source) if Path(source).is_dir() else Path(source).parent
    files = [] if root is None else sorted(root.rglob("*"))
    ignore = None if ignore is None else ignore.resolve()
    stats = [(str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files
             if p.is_file() and not (ignore is not None and p.resolve().is_relative_to(ignore))]
    items = {"group": group_of(cfg), "code": _code_digest(), "torch": torch.__version__, "numpy": np.__version__,
             "opencv": cv2.__version__, "scipy": scipy.__version__, "threads": [torch.get_num_threads(), cv2.getNumThreads()],
             "frames": len(sequence), "intrinsics": str(sequence.intrinsics), "files": stats}
    return hashlib.sha256(json.dumps(items, sort_keys=True).encode()).hexdigest()[:16]


def _recorded_key(recording: Path) -> str | None:
    """The key of the complete recording in folder ``recording``, None if there is none."""
    path = recording / RECORDING
    return json.loads(path.read_text()).get("key") if path.is_file() else None


def _save_packet(packet: KeyframePacket, path: Path, image_names: list[str] | None) -> None:
    """``packet`` to ``path``; its images by the names of their files (see ``RecordingTracker``), or
    inline where ``image_names`` is None."""
    fields = {name: getattr(packet, name) for name in ("frame_ids", "poses", "pose_covariances", "depths", "depth_variances")}
    k = packet.intrinsics
    torch.save({**fields, "images": packet.images if image_names is None else image_names,
                "frame_index": packet.frame_index, "intrinsics": [k.fx, k.fy, k.cx, k.cy, k.width, k.height]}, path)


def _load_packet(path: Path) -> KeyframePacket:
    data = torch.load(path, weights_only=True)
    fx, fy, cx, cy, width, height = data.pop("intrinsics")
    if isinstance(data["images"], list):
        data["images"] = torch.stack([torch.load(path.with_name(name), weights_only=True) for name in data["images"]])
    return KeyframePacket(**data, intrinsics=Intrinsics(fx, fy, cx, cy, int(width), int(height)))


class RecordingTracker:
    """``tracker``, recording each call's packet into ``folder/<group>``, which appears complete or not
    at all: the recording is written beside it and renamed in after ``finish()``.  Each keyframe's
    image is written once (the packets re-send the window's images; their depths change), unless
    the tracker re-sends a keyframe with another image."""

    def __init__(self, tracker: Tracker, folder: Path, group: str, key: str, run_id: str):
        self.tracker, self.key, self.run_id = tracker, key, run_id
        self.map_frame_is_world, self.uses_ground_truth = tracker.map_frame_is_world, tracker.uses_ground_truth
        self.final = folder / group
        self.staging = folder / f".{group}.{os.getpid()}"
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir(parents=True)
        self.calls: list[list] = []  # [frame index (None: finish), packet file or None]
        self.seconds = 0.0
        self.image_digests: dict[int, bytes] = {}  # frame id -> digest of the image written for it

    def _image_names(self, packet: KeyframePacket) -> list[str] | None:
        """The files of the packet's images, writing those not written yet; None when a keyframe
        comes with another image than before (the packet then keeps its images)."""
        names = []
        for frame_id, image in zip(packet.frame_ids.tolist(), packet.images):
            digest = hashlib.blake2b(image.numpy().tobytes()).digest()
            name = f"image_{frame_id:06d}.pt"
            if frame_id not in self.image_digests:
                self.image_digests[frame_id] = digest
                torch.save(image.clone(), self.staging / name)
            elif self.image_digests[frame_id] != digest:
                return None
            names.append(name)
        return names

    def _record(self, frame_index: int | None, call) -> KeyframePacket | None:
        start = time.perf_counter()
        packet = call()
        self.seconds += time.perf_counter() - start
        name = None
        if packet is not None:
            name = f"packet_{len(self.calls):05d}.pt"
            _save_packet(packet, self.staging / name, self._image_names(packet))
        self.calls.append([frame_index, name])
        return packet

    def track(self, frame: Frame) -> KeyframePacket | None:
        return self._record(frame.index, lambda: self.tracker.track(frame))

    def finish(self) -> KeyframePacket | None:
        packet = self._record(None, self.tracker.finish)
        ids, poses = self.tracker.trajectory()
        torch.save({"frame_ids": ids, "poses": poses}, self.staging / "trajectory.pt")
        atomic_write(self.staging / RECORDING, json.dumps(
            {"key": self.key, "run_id": self.run_id, "tracking_s": self.seconds, "calls": self.calls}))
        if _recorded_key(self.final) == self.key:  # a sibling tracking at the same time was first; a
            shutil.rmtree(self.staging)              # run may be replaying it already: keep it
            return packet
        old = self.final.with_name(self.staging.name + ".old")
        if self.final.exists():  # a recording for other code or data
            self.final.rename(old)
        try:
            self.staging.rename(self.final)
        except OSError:  # a sibling renamed its own (the same) recording in since
            shutil.rmtree(self.staging, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
        return packet

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.tracker.trajectory()


class ReplayedTracker:
    """The tracker of a recording (``folder`` holding ``recording.json``): each call returns what the
    recorded tracker returned at that call; the frames must come in the recorded order."""

    def __init__(self, folder: Path, like: Tracker):
        self.folder = folder
        self.map_frame_is_world, self.uses_ground_truth = like.map_frame_is_world, like.uses_ground_truth
        self.recording = json.loads((folder / RECORDING).read_text())
        self._calls = iter(self.recording["calls"])
        self._trajectory: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def source(self) -> dict:
        """The run that tracked and its time inside the tracker (for ``results.json``)."""
        return {"run_id": self.recording["run_id"], "tracking_s": self.recording["tracking_s"], "folder": str(self.folder)}

    def _replay(self, frame_index: int | None) -> KeyframePacket | None:
        recorded, name = next(self._calls, (-1, None))
        if recorded != frame_index:
            what = "the end" if frame_index is None else f"frame {frame_index}"
            raise RuntimeError(f"{self.folder}: the recording's next call is {recorded!r}, the run's is {what} "
                               "(delete the folder to track afresh)")
        return None if name is None else _load_packet(self.folder / name)

    def track(self, frame: Frame) -> KeyframePacket | None:
        return self._replay(frame.index)

    def finish(self) -> KeyframePacket | None:
        packet = self._replay(None)
        data = torch.load(self.folder / "trajectory.pt", weights_only=True)
        self._trajectory = data["frame_ids"], data["poses"]
        return packet

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._trajectory is None:
            raise RuntimeError(f"{self.folder}: a replayed tracker has a trajectory only after finish()")
        return self._trajectory


def shared_tracker(cfg: RunConfig, sequence: Sequence, tracker: Tracker, folder: Path | None, run_id: str
                   ) -> Tracker:
    """The tracker a run uses: ``tracker`` itself without a ``folder`` (or when the run cannot share),
    else the replay of a matching recording in ``folder``, else ``tracker`` recording into it.
    ``folder`` is the experiment's ``tracking/``: its parent is the experiment's output."""
    group = group_of(cfg)
    if folder is None or group is None:
        return tracker
    key = fingerprint(cfg, sequence, ignore=folder.parent)
    if _recorded_key(folder / group) == key:
        replay = ReplayedTracker(folder / group, like=tracker)
        log.info("tracking replayed from run %s (%s)", replay.source["run_id"], replay.folder)
        return replay
    log.info("recording the tracker's output into %s for the runs that share it", folder / group)
    return RecordingTracker(tracker, folder, group, key, run_id)
