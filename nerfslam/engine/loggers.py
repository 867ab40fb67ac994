"""Callbacks that record a run: metrics.csv, TensorBoard, and a terminal progress bar."""

from __future__ import annotations

import csv
import importlib.util
import logging
import math
import sys
from typing import Any

from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.tracking.packet import KeyframePacket

log = logging.getLogger(__name__)

CSV_COLUMNS = (
    "Iter", "Dt", "PSNR", "L1", "SSIM", "HeldOut_PSNR", "HeldOut_L1", "HeldOut_SSIM",
    "ATE_cm", "Keyframes", "Frames", "Loss",
)
"""``Iter,Dt,PSNR,L1`` first (the names of NeRF-SLAM's convergence CSVs; train-view PSNR [dB] and
Depth L1 [cm], Dt the mapping seconds excluding evaluation), then the rest."""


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
        "ATE_cm": metrics.get("ate_rmse_cm", ""),
        "Keyframes": state.keyframes,
        "Frames": state.frames_tracked,
        "Loss": state.last_stats.get("loss", ""),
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
        for protocol in ("train_views", "held_out"):
            for key, value in (metrics.get(protocol) or {}).items():
                if isinstance(value, float) and math.isfinite(value):
                    self._writer.add_scalar(f"{protocol}/{key}", value, state.step)
        self._writer.flush()

    def on_run_end(self, state: RunState) -> None:
        self._writer.close()

    def on_exception(self, state: RunState, error: BaseException) -> None:
        self._writer.close()


class ProgressBar(Callback):
    """``run i/N``, tracked frames, mapper step and the latest PSNR / L1, on a terminal only."""

    def __init__(self, total_steps: int):
        self.total_steps = total_steps
        self._bar = None

    @staticmethod
    def wanted() -> bool:
        return sys.stderr.isatty()

    def on_run_start(self, state: RunState) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=self.total_steps, desc=f"run {state.run_index + 1}/{state.run_count} {state.label}",
                         unit="step", dynamic_ncols=True, leave=True)

    def _postfix(self, state: RunState) -> dict[str, str]:
        post = {"frames": f"{state.frames_tracked}/{state.frame_count}", "kf": str(state.keyframes)}
        train = state.last_metrics.get("train_views") or {}
        if train.get("psnr") is not None:
            post["PSNR"] = f"{train['psnr']:.2f}"
        if train.get("depth_l1_cm") is not None:
            post["L1"] = f"{train['depth_l1_cm']:.1f}cm"
        return post

    def on_step_end(self, state: RunState, stats: dict[str, float]) -> None:
        self._bar.n = min(state.step, self.total_steps)
        self._bar.set_postfix(self._postfix(state), refresh=False)
        self._bar.update(0)

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None:
        self._bar.set_postfix(self._postfix(state))

    def on_run_end(self, state: RunState) -> None:
        self._bar.close()

    def on_exception(self, state: RunState, error: BaseException) -> None:
        if self._bar is not None:
            self._bar.close()


class TextLog(Callback):
    """Milestones in ``log.txt`` (through the ``logging`` module, which run() points at the file)."""

    def on_run_start(self, state: RunState) -> None:
        log.info("run %s (%s) started: %d frames", state.run_id, state.label, state.frame_count)

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None:
        log.debug("keyframe %d at frame %d (window of %d)", state.keyframes, int(packet.frame_ids[-1]), len(packet))

    def on_evaluate(self, state: RunState, metrics: dict[str, Any]) -> None:
        row = csv_row(state, metrics)
        log.info("eval at step %d (%.1f s mapping): PSNR %s dB, L1 %s cm, held-out PSNR %s dB",
                 state.step, state.mapping_s, _fmt(row["PSNR"]), _fmt(row["L1"]), _fmt(row["HeldOut_PSNR"]))

    def on_run_end(self, state: RunState) -> None:
        log.info("run finished: %d steps, %.1f s mapping, %.1f s tracking", state.step, state.mapping_s, state.tracking_s)


def _fmt(value: Any) -> str:
    return f"{value:.2f}" if isinstance(value, float) else "-"
