"""The run loop: frames -> tracker -> packets -> mapper steps, evaluation on a schedule, budgets.

Tracking and mapping interleave as in the real-time system (``frames_per_step`` frames, then one
mapper step), or the whole sequence is tracked first (``frames_per_step: 0``).  The run never stops
before the last frame is tracked; after that it stops at the first budget spent (``max_steps`` or
``max_time_s`` of mapping time).  Evaluation time is excluded from the mapping time.

A scheduled evaluation that fails (a render, an alignment) is logged and recorded
(``evaluation_error`` in its metrics, a column of metrics.csv); the run goes on.  A failed final
evaluation ends the run with its metrics holding ``evaluation_error`` and the traceback in
``RunState.final_evaluation_error``, so that the run can still write what it has.
"""

from __future__ import annotations

import logging
import time
import traceback
from typing import TYPE_CHECKING, Any, Iterator

from nerfslam.config.schema import TrainerConfig
from nerfslam.data.types import Frame
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.eval.protocols import Evaluator
from nerfslam.mapping.base import Mapper
from nerfslam.tracking.base import Tracker
from nerfslam.tracking.packet import KeyframePacket

if TYPE_CHECKING:
    from nerfslam.data.sequence import Sequence

log = logging.getLogger(__name__)


class Trainer:
    """Drives one run.

    Args:
        config: budgets, interleaving and evaluation schedule.
        callbacks: called at every hook, in order.
    """

    def __init__(self, config: TrainerConfig, callbacks: list[Callback]):
        self.config = config
        self.callbacks = callbacks

    def _call(self, hook: str, *args: Any) -> None:
        for callback in self.callbacks:
            getattr(callback, hook)(*args)

    def fit(self, state: RunState, sequence: Sequence, tracker: Tracker, mapper: Mapper, evaluator: Evaluator) -> dict:
        """Run to the end; returns the final evaluation's metrics."""
        cfg = self.config
        state.frame_count = len(sequence)
        frames: Iterator[Frame] = iter(sequence.observations())
        next_eval_s = cfg.eval_every_s or float("inf")
        self._call("on_run_start", state)
        try:
            while True:
                if not state.tracking_done:
                    self._track(state, frames, tracker, mapper, cfg.frames_per_step or len(sequence))
                if state.keyframes == 0:
                    if state.tracking_done:
                        raise RuntimeError(f"the tracker made no keyframe from {state.frame_count} frames")
                    continue
                if state.tracking_done and self._budget_spent(state):
                    break
                start = time.perf_counter()
                stats = mapper.step()
                state.mapping_s += time.perf_counter() - start
                state.step += 1
                state.last_stats = stats
                self._call("on_step_end", state, stats)
                due_steps = cfg.eval_every_steps and state.step % cfg.eval_every_steps == 0
                if due_steps or state.mapping_s >= next_eval_s:
                    self._evaluate(state, mapper, evaluator, final=False)
                    while next_eval_s <= state.mapping_s:
                        next_eval_s += cfg.eval_every_s
            metrics = self._evaluate(state, mapper, evaluator, final=True)
        except BaseException as error:
            self._call("on_exception", state, error)
            raise
        self._call("on_run_end", state)
        return metrics

    def _budget_spent(self, state: RunState) -> bool:
        cfg = self.config
        return state.step >= cfg.max_steps or (cfg.max_time_s > 0 and state.mapping_s >= cfg.max_time_s)

    def _track(self, state: RunState, frames: Iterator[Frame], tracker: Tracker, mapper: Mapper, count: int) -> None:
        for _ in range(count):
            start = time.perf_counter()
            frame = next(frames, None)
            packet = tracker.track(frame) if frame is not None else tracker.finish()
            state.tracking_s += time.perf_counter() - start
            if frame is not None:
                state.frames_tracked += 1
            if packet is not None:
                self._deliver(state, mapper, packet)
            if frame is None:
                state.tracking_done = True
                return

    def _deliver(self, state: RunState, mapper: Mapper, packet: KeyframePacket) -> None:
        mapper.add_packet(packet)
        state.packets += 1
        state.keyframe_ids.update(packet.frame_ids.tolist())
        state.keyframes = len(state.keyframe_ids)
        self._call("on_keyframe", state, packet)

    def _evaluate(self, state: RunState, mapper: Mapper, evaluator: Evaluator, final: bool) -> dict:
        try:
            metrics = evaluator.evaluate(mapper, final=final)
            state.last_metrics = metrics
        except Exception as error:  # recorded, not fatal: see the module docstring
            which = "final" if final else "scheduled"
            metrics = {"evaluation_error": f"{which} evaluation at step {state.step}: {type(error).__name__}: {error}"}
            log.warning("%s", metrics["evaluation_error"])
            if final:
                state.final_evaluation_error = traceback.format_exc()
        self._call("on_evaluate", state, metrics)
        return metrics
