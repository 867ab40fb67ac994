"""Lightning-style hooks the run loop calls; loggers and the progress line are callbacks."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from nerfslam.interfaces import KeyframePacket


@dataclasses.dataclass
class RunState:
    """What the loop knows at any moment; passed to every hook."""

    run_dir: Path
    run_id: str
    label: str
    run_index: int = 0
    """Position of this run in the sweep (for 'run i/N' displays)."""
    run_count: int = 1
    step: int = 0
    """Mapper steps taken."""
    mapping_s: float = 0.0
    """Seconds spent in mapper steps (evaluation excluded)."""
    mode: str = "interleaved"
    """``trainer.mode`` of the run."""
    started_s: float = 0.0
    """``time.perf_counter`` at the run's start."""
    tracking_s: float = 0.0
    """Seconds inside the tracker."""
    tracking_started_s: float | None = None
    """When the first frame arrived (``time.perf_counter`` seconds)."""
    tracking_wall_s: float = 0.0
    """First frame's arrival to the tracker's finish (set when tracking is done)."""
    frames_tracked: int = 0
    frames_dropped: int = 0
    """Frames a real-time replay skipped (``trainer.realtime_policy: drop``)."""
    frame_count: int = 0
    keyframes: int = 0
    keyframe_ids: set[int] = dataclasses.field(default_factory=set)
    packets: int = 0
    tracking_done: bool = False
    steps_at_tracking_end: int = 0
    mapping_s_at_tracking_end: float = 0.0
    keyframe_latencies_s: list[float] = dataclasses.field(default_factory=list)
    """Per keyframe: its frame's arrival to the end of the first mapper step that used it."""
    last_stats: dict[str, float] = dataclasses.field(default_factory=dict)
    last_metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The last evaluation that succeeded."""
    final_metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The final evaluation's metrics (``evaluation_error`` where it failed); set before ``on_run_end``."""
    final_evaluation_error: str | None = None
    """Traceback of a final evaluation that failed (the run then ends partial)."""


class Callback:
    """Base class: override the hooks you need; each receives the :class:`RunState`."""

    def on_run_start(self, state: RunState) -> None: ...

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None: ...

    def on_tracking_end(self, state: RunState) -> None:
        """After the tracker's ``finish()`` was received (the timing fields of ``state`` are set)."""

    def on_step_end(self, state: RunState, stats: dict[str, float]) -> None: ...

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None: ...

    def on_run_end(self, state: RunState) -> None: ...

    def on_exception(self, state: RunState, error: BaseException) -> None: ...
