"""The run loop: frames -> tracker -> packets -> mapper steps, evaluation on a schedule, budgets.

Three modes (``trainer.mode``):

- ``offline``: the whole sequence is tracked, then the mapper trains.  Every committed reference
  result is of this mode.
- ``interleaved``: ``frames_per_step`` frames, then one mapper step, in one thread; the tracker waits
  while the mapper steps.
- ``concurrent``: the paper's system.  The tracker runs in a thread of its own
  (:class:`nerfslam.engine.tracking_feed.ThreadFeed`) and never waits for the mapper; the mapper
  trains on what has arrived and applies newer packets between its steps.  Its results depend on
  the machine's timing (how many steps fall between two keyframes); the tracker's own output does not.

Offline and interleaved runs never stop before the last frame is tracked; after that they stop at
the first budget spent (``max_steps`` or ``max_time_s`` of mapping).  A concurrent run maps during
tracking, then for ``max_time_s`` of mapping after the last frame (0 = stop with the tracker), and
takes ``max_steps`` steps at most in all.  Evaluation runs in the mapper's thread between steps, and
its time is excluded from the mapping time.

A scheduled evaluation that fails (a render, an alignment) is logged and recorded
(``evaluation_error`` in its metrics, a column of metrics.csv); the run goes on.  A failed final
evaluation ends the run with its metrics holding ``evaluation_error`` and the traceback in
``RunState.final_evaluation_error``, so that the run can still write what it has.  A tracker or
mapper that raises ends the run with a :class:`TrackerError` or :class:`MapperError` that names the
frame or the step.
"""

from __future__ import annotations

import logging
import time
import traceback
from typing import TYPE_CHECKING, Any

import numpy as np

from nerfslam.config.schema import TrainerConfig
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.engine.frame_stream import FrameStream
from nerfslam.engine.tracking_feed import SyncFeed, ThreadFeed, Tracked, TrackerError, tracking_events
from nerfslam.eval.protocols import Evaluator
from nerfslam.interfaces import KeyframePacket, Tracker, Mapper

if TYPE_CHECKING:
    from nerfslam.data.sequence import Sequence

__all__ = ["MapperError", "Trainer", "TrackerError", "timing"]

log = logging.getLogger(__name__)


class MapperError(RuntimeError):
    """The mapper raised in a step; the message names the step, the cause is the mapper's own error."""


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
        concurrent = cfg.mode == "concurrent"
        state.frame_count = len(sequence)
        events = tracking_events(FrameStream(sequence, cfg.realtime, cfg.realtime_policy), tracker)
        per_pump = len(sequence) + 1 if cfg.mode == "offline" else cfg.frames_per_step
        self._arrivals: dict[int, float] = {}
        self._waiting: list[float] = []  # arrival times of keyframes no mapper step has used yet
        next_eval_s = cfg.eval_every_s or float("inf")
        self._call("on_run_start", state)
        feed = ThreadFeed(events) if concurrent else SyncFeed(events, per_pump)
        try:
            while True:
                capped = concurrent and state.step >= cfg.max_steps
                if not state.tracking_done:
                    for event in feed.pump(wait=state.keyframes == 0 or capped):
                        self._receive(state, mapper, event)
                if state.keyframes == 0:
                    if state.tracking_done:
                        raise RuntimeError(f"the tracker made no keyframe from {state.frame_count} frames "
                                           "(a still camera, too short a clip, or too little motion: see the tracker's log)")
                    continue
                if state.tracking_done and self._budget_spent(state):
                    break
                if capped:
                    continue
                self._step(state, mapper)
                due_steps = cfg.eval_every_steps and state.step % cfg.eval_every_steps == 0
                if due_steps or state.mapping_s >= next_eval_s:
                    self._evaluate(state, mapper, evaluator, final=False)
                    while next_eval_s <= state.mapping_s:
                        next_eval_s += cfg.eval_every_s
            metrics = self._evaluate(state, mapper, evaluator, final=True)
            state.final_metrics = metrics
        except BaseException as error:
            self._call("on_exception", state, error)
            raise
        finally:
            feed.close()
        self._call("on_run_end", state)
        return metrics

    def _budget_spent(self, state: RunState) -> bool:
        """Only asked once the last frame is tracked."""
        cfg = self.config
        if state.step >= cfg.max_steps:
            return True
        if cfg.mode == "concurrent":
            return state.mapping_s - state.mapping_s_at_tracking_end >= cfg.max_time_s
        return cfg.max_time_s > 0 and state.mapping_s >= cfg.max_time_s

    def _step(self, state: RunState, mapper: Mapper) -> None:
        start = time.perf_counter()
        try:
            stats = mapper.step()
        except Exception as error:
            raise MapperError(f"the mapper failed at step {state.step + 1}: {type(error).__name__}: {error}") from error
        end = time.perf_counter()
        state.mapping_s += end - start
        state.step += 1
        state.last_stats = stats
        state.keyframe_latencies_s.extend(end - arrival for arrival in self._waiting)
        self._waiting.clear()
        self._call("on_step_end", state, stats)

    def _receive(self, state: RunState, mapper: Mapper, event: Tracked) -> None:
        state.tracking_s += event.seconds
        state.frames_dropped = event.dropped
        if state.tracking_started_s is None:
            state.tracking_started_s = event.arrival_s
        if event.frame_index is not None:
            state.frames_tracked += 1
            self._arrivals[event.frame_index] = event.arrival_s
        if event.packet is not None:
            self._deliver(state, mapper, event.packet)
        if event.frame_index is None:
            state.tracking_done = True
            state.tracking_wall_s = event.done_s - state.tracking_started_s
            state.steps_at_tracking_end = state.step
            state.mapping_s_at_tracking_end = state.mapping_s
            self._call("on_tracking_end", state)

    def _deliver(self, state: RunState, mapper: Mapper, packet: KeyframePacket) -> None:
        mapper.add_packet(packet)
        state.packets += 1
        ids = packet.frame_ids.tolist()
        self._waiting.extend(self._arrivals[i] for i in ids if i not in state.keyframe_ids and i in self._arrivals)
        state.keyframe_ids.update(ids)
        state.keyframes = len(state.keyframe_ids)
        self._call("on_keyframe", state, packet)

    def _evaluate(self, state: RunState, mapper: Mapper, evaluator: Evaluator, final: bool) -> dict:
        try:
            metrics = evaluator.evaluate(mapper, final=final, map_state=(state.step, state.packets))
            state.last_metrics = metrics
        except Exception as error:  # recorded, not fatal: see the module docstring
            which = "final" if final else "scheduled"
            metrics = {"evaluation_error": f"{which} evaluation at step {state.step}: {type(error).__name__}: {error}"}
            log.warning("%s", metrics["evaluation_error"])
            if final:
                state.final_evaluation_error = traceback.format_exc()
        self._call("on_evaluate", state, metrics)
        return metrics


def timing(state: RunState, wall_s: float) -> dict[str, Any]:
    """The run's ``results.json`` timing block.

    ``tracking_fps`` is frames over the tracking wall time (first frame's arrival to the tracker's
    finish, whatever ran beside it); step rates are per second of mapping time, evaluation excluded;
    a keyframe's latency runs from its frame's arrival to the end of the first mapper step that
    used it.
    """
    def rate(steps: int, seconds: float) -> float | None:
        return steps / seconds if seconds > 0 else None

    latencies = np.asarray(state.keyframe_latencies_s)
    return {
        "tracking_s": state.tracking_s, "mapping_s": state.mapping_s, "wall_s": wall_s,
        "tracking_wall_s": state.tracking_wall_s,
        "mapping_after_tracking_s": state.mapping_s - state.mapping_s_at_tracking_end,
        "tracking_fps": rate(state.frames_tracked, state.tracking_wall_s),
        "mapping_steps_per_s": {
            "during_tracking": rate(state.steps_at_tracking_end, state.mapping_s_at_tracking_end),
            "after_tracking": rate(state.step - state.steps_at_tracking_end,
                                   state.mapping_s - state.mapping_s_at_tracking_end),
        },
        "keyframe_latency_s": {"median": float(np.median(latencies)) if latencies.size else None,
                               "max": float(latencies.max()) if latencies.size else None},
        "frames_dropped": state.frames_dropped,
    }
