"""Renders of chosen views during a run, and the tracker's last packet: what the figures show."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerfslam.data.images import write_rgb
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.eval.protocols import Evaluator
from nerfslam.interfaces import KeyframePacket, Mapper


class Snapshots(Callback):
    """Renders ``frames`` from their ground-truth poses at each mapping time of ``times_s`` and at
    the end, as ``renders/<tag>_frame<i>.png`` (colour) and ``.npz`` (``rgb``, ``depth`` in metres),
    with ``tag`` ``t060s`` or ``final``; with ``save_keyframes``, writes the tracker's last packet as
    ``keyframes.npz`` (:meth:`nerfslam.interfaces.KeyframePacket.to_npz`) and renders its newest
    keyframe, the one Fig. 1 shows, from the mapper's (refined) pose as ``renders/final_keyframe<i>.npz``.
    Only that one: rendering the whole window (a dense BA tracker's last packet holds every keyframe)
    cost a 320x240 run ~54 full-image renders; without them ``conf/ablation_depth.yaml`` took 724 s
    instead of 1118 s on a 2-core EPYC.

    Rendering happens between mapper steps, so it does not count as mapping time.
    """

    def __init__(self, mapper: Mapper, evaluator: Evaluator, frames: list[int], times_s: list[float],
                 save_keyframes: bool):
        self.mapper, self.evaluator = mapper, evaluator
        self.frames = frames or ([len(evaluator.sequence) // 2] if times_s else [])
        for index in self.frames:
            if not 0 <= index < len(evaluator.sequence):
                raise ValueError(f"log.snapshot_frames: frame {index} is outside the sequence of {len(evaluator.sequence)}")
        self.pending = sorted(times_s)
        self.save_keyframes = save_keyframes
        self.packet: KeyframePacket | None = None

    def _render(self, run_dir: Path, tag: str) -> None:
        folder = run_dir / "renders"
        folder.mkdir(exist_ok=True)
        for index in self.frames:
            rgb, depth = self.evaluator.render_frame(self.mapper, index)
            write_rgb(folder / f"{tag}_frame{index:05d}.png", rgb)
            np.savez_compressed(folder / f"{tag}_frame{index:05d}.npz", rgb=rgb.astype(np.float16), depth=depth)

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None:
        self.packet = packet

    def on_step_end(self, state: RunState, stats: dict[str, float]) -> None:
        while self.pending and state.mapping_s >= self.pending[0]:
            self._render(state.run_dir, f"t{self.pending.pop(0):05.0f}s")

    def on_run_end(self, state: RunState) -> None:
        if self.frames:
            self._render(state.run_dir, "final")
        if self.save_keyframes and self.packet is not None:
            p = self.packet
            p.to_npz(state.run_dir / "keyframes.npz")
            (state.run_dir / "renders").mkdir(exist_ok=True)
            ids, poses = self.mapper.keyframe_poses()
            newest = int(p.frame_ids[-1])
            render = self.mapper.render(poses[ids.tolist().index(newest)], p.intrinsics)
            np.savez_compressed(state.run_dir / "renders" / f"final_keyframe{newest:05d}.npz",
                                rgb=render.rgb.clamp(0, 1).cpu().numpy().astype(np.float16),
                                depth=render.depth.cpu().numpy())
