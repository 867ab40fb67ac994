"""Callbacks that record a run: metrics.csv, TensorBoard, and a live progress line on a terminal."""

from __future__ import annotations

import csv
import importlib.util
import logging
import math
import os
import sys
import time
from typing import Any, TextIO

from nerfslam.config.schema import PROTOCOLS, TrainerConfig
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.interfaces import KeyframePacket

log = logging.getLogger(__name__)

CSV_COLUMNS = (
    "Iter", "Dt", "PSNR", "L1", "SSIM", "HeldOut_PSNR", "HeldOut_L1", "HeldOut_SSIM",
    "Novel_PSNR", "Novel_L1", "Novel_SSIM", "ATE_cm", "Keyframes", "Frames", "Loss", "Wall", "EvalError",
)
"""``Iter,Dt,PSNR,L1`` first (the names of NeRF-SLAM's convergence CSVs; train-view PSNR [dB] and
Depth L1 [cm], Dt the mapping seconds excluding evaluation), then the rest; ``Frames`` the frames
tracked by then and ``Wall`` the seconds since the run started (a concurrent run maps while it
tracks)."""


def _value(metrics: dict[str, Any], protocol: str, key: str) -> Any:
    value = (metrics.get(protocol) or {}).get(key)
    return "" if value is None else value


def csv_row(state: RunState, metrics: dict[str, Any]) -> dict[str, Any]:
    return {
        "Iter": state.step,
        "Dt": round(state.mapping_s, 4),
        "PSNR": _value(metrics, "train_views", "psnr"),
        "L1": _value(metrics, "train_views", "depth_l1_cm"),
        "SSIM": _value(metrics, "train_views", "ssim"),
        "HeldOut_PSNR": _value(metrics, "held_out", "psnr"),
        "HeldOut_L1": _value(metrics, "held_out", "depth_l1_cm"),
        "HeldOut_SSIM": _value(metrics, "held_out", "ssim"),
        "Novel_PSNR": _value(metrics, "novel_views", "psnr"),
        "Novel_L1": _value(metrics, "novel_views", "depth_l1_cm"),
        "Novel_SSIM": _value(metrics, "novel_views", "ssim"),
        "ATE_cm": metrics.get("ate_rmse_cm", ""),
        "Keyframes": state.keyframes,
        "Frames": state.frames_tracked,
        "Loss": state.last_stats.get("loss", ""),
        "Wall": round(time.perf_counter() - state.started_s, 2) if state.started_s else "",
        "EvalError": metrics.get("evaluation_error", ""),
    }


class CSVLogger(Callback):
    """Appends one row per evaluation to ``metrics.csv``, flushed at once so a crash loses nothing."""

    def on_run_start(self, state: RunState) -> None:
        self._file = open(state.run_dir / "metrics.csv", "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=CSV_COLUMNS)
        self._writer.writeheader()
        self._file.flush()

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None:
        self._writer.writerow(csv_row(state, metrics))
        self._file.flush()

    def on_run_end(self, state: RunState) -> None:
        self._file.close()

    def on_exception(self, state: RunState, error: BaseException) -> None:
        self._file.close()


class TensorBoardLogger(Callback):
    """Step statistics and evaluation metrics as TensorBoard scalars (when tensorboard is installed)."""

    @staticmethod
    def available() -> bool:
        return importlib.util.find_spec("tensorboard") is not None

    def on_run_start(self, state: RunState) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(log_dir=str(state.run_dir / "tensorboard"))

    def on_step_end(self, state: RunState, stats: dict[str, float]) -> None:
        for key, value in stats.items():
            self._writer.add_scalar(f"train/{key}", value, state.step)

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None:
        for protocol in PROTOCOLS:
            for key, value in (metrics.get(protocol) or {}).items():
                if isinstance(value, float) and math.isfinite(value):
                    self._writer.add_scalar(f"{protocol}/{key}", value, state.step)
        self._writer.flush()

    def on_run_end(self, state: RunState) -> None:
        self._writer.close()

    def on_exception(self, state: RunState, error: BaseException) -> None:
        self._writer.close()


class ProgressLine(Callback):
    """One live line per run on a terminal: frames tracked, mapper steps, the last PSNR and Depth L1,
    and an estimate of the time left.

    Quiet where nobody watches: when ``stream`` is not a terminal, or under CI (the ``CI`` environment
    variable).  The estimate is tracking left at the tracking rate so far, plus mapping left under the
    budgets (``max_time_s``, ``max_steps`` at the step rate so far); evaluation time is not in it.
    """

    def __init__(self, config: TrainerConfig, label: str, run_index: int = 0, run_count: int = 1,
                 stream: TextIO | None = None, interval_s: float = 0.25):
        self.config = config
        self.prefix = f"run {run_index + 1}/{run_count} {label}"
        self.stream = stream or sys.stderr
        self.interval_s = interval_s
        self._last_draw = -math.inf

    @staticmethod
    def wanted(stream: TextIO | None = None) -> bool:
        return (stream or sys.stderr).isatty() and not os.environ.get("CI")

    def status(self, text: str) -> None:
        """Show ``text`` after the run's name (e.g. what is being prepared)."""
        self._write(f"{self.prefix}: {text}")

    def eta_s(self, state: RunState) -> float | None:
        """Seconds left, or None before there is a rate to extrapolate."""
        cfg = self.config
        if not state.tracking_done and state.frames_tracked == 0:
            return None
        tracking = 0.0
        if not state.tracking_done:
            tracking = (state.frame_count - state.frames_tracked) * state.tracking_s / state.frames_tracked
        if cfg.mode == "concurrent":  # mapping beside the tracker, then max_time_s after it
            after = state.mapping_s - state.mapping_s_at_tracking_end if state.tracking_done else 0.0
            return tracking + max(0.0, cfg.max_time_s - after)
        mapping = [max(0.0, cfg.max_time_s - state.mapping_s)] if cfg.max_time_s > 0 else []
        if state.step > 0:
            mapping.append(max(0, cfg.max_steps - state.step) * state.mapping_s / state.step)
        if not mapping:
            return None
        return tracking + min(mapping)

    def line(self, state: RunState) -> str:
        parts = [f"frames {state.frames_tracked}/{state.frame_count}", f"steps {state.step}"]
        train = state.last_metrics.get("train_views") or {}
        if train.get("psnr") is not None:
            parts.append(f"PSNR {train['psnr']:.2f} dB")
        if train.get("depth_l1_cm") is not None:
            parts.append(f"L1 {train['depth_l1_cm']:.1f} cm")
        eta = self.eta_s(state)
        parts.append("ETA " + ("?" if eta is None else f"{int(eta) // 60}m{int(eta) % 60:02d}s"))
        return f"{self.prefix}: " + "  ".join(parts)

    def _draw(self, state: RunState, force: bool = False) -> None:
        now = time.perf_counter()
        if force or now - self._last_draw >= self.interval_s:
            self._last_draw = now
            self._write(self.line(state))

    def _write(self, text: str) -> None:
        self.stream.write(f"\r{text}\x1b[K")  # back to the line start, clear what the last line left
        self.stream.flush()

    def on_run_start(self, state: RunState) -> None:
        self._draw(state, force=True)

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None:
        self._draw(state)

    def on_step_end(self, state: RunState, stats: dict[str, float]) -> None:
        self._draw(state)

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None:
        self._draw(state, force=True)

    def on_run_end(self, state: RunState) -> None:
        self._draw(state, force=True)
        self.stream.write("\n")

    def on_exception(self, state: RunState, error: BaseException) -> None:
        self.stream.write("\n")


class TextLog(Callback):
    """Milestones in ``log.txt`` (through the ``logging`` module, which run() points at the file)."""

    def on_run_start(self, state: RunState) -> None:
        log.info("run %s (%s) started: %d frames", state.run_id, state.label, state.frame_count)

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None:
        log.debug("keyframe %d at frame %d (window of %d)", state.keyframes, int(packet.frame_ids[-1]), len(packet))

    def on_tracking_end(self, state: RunState) -> None:
        log.info("tracking done: %d frames in %.1f s of wall time (%.1f frames/s; %.1f s in the tracker), "
                 "%d keyframes, %d mapper steps so far, %d frames dropped", state.frames_tracked,
                 state.tracking_wall_s, state.frames_tracked / max(state.tracking_wall_s, 1e-9), state.tracking_s,
                 state.keyframes, state.step, state.frames_dropped)

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None:
        row = csv_row(state, metrics)
        log.info("eval at step %d (%.1f s mapping): PSNR %s dB, L1 %s cm, held-out PSNR %s dB",
                 state.step, state.mapping_s, _fmt(row["PSNR"]), _fmt(row["L1"]), _fmt(row["HeldOut_PSNR"]))

    def on_run_end(self, state: RunState) -> None:
        log.info("run finished: %d steps, %.1f s mapping, %.1f s tracking", state.step, state.mapping_s, state.tracking_s)


def _fmt(value: Any) -> str:
    return f"{value:.2f}" if isinstance(value, float) else "-"
