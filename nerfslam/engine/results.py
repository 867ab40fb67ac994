"""What a run leaves behind once its loop ends: the tracker's metrics, the mapper's artefacts, the
trajectory and ``results.json`` (written last, atomically), by one callback.

The tracker's depths reach the metrics the way they reach the mapper: through the packets.
"""

from __future__ import annotations

import json
import resource
import platform
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

import nerfslam
from nerfslam import hardware
from nerfslam.atomic import atomic_write
from nerfslam.config.sweep import RunSpec
from nerfslam.engine.assembly import Components
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.engine.shared_tracking import ReplayedTracker
from nerfslam.engine.trainer import timing
from nerfslam.eval.tracker_depth import keyframe_depths, tracker_depth_metrics
from nerfslam.interfaces import KeyframePacket
from nerfslam.mesh.export import MESH_FILE, finish_run_mesh


class RunResults(Callback):
    """Writes the run's results when the loop ends (the last callback of a run).

    ``results.json`` holds the final evaluation's metrics with the tracker's own (its trajectory's
    ATE and its depths' errors, before any refinement by the mapper) and, where the dataset has a
    mesh, the map's mesh metrics; the budgets spent, the timing, memory, versions and hardware.
    Status ``partial`` marks a run whose final evaluation failed.
    """

    def __init__(self, spec: RunSpec, components: Components):
        self.spec, self.parts = spec, components
        self.depths: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def on_keyframe(self, state: RunState, packet: KeyframePacket) -> None:
        self.depths.update(keyframe_depths(packet))

    def on_run_end(self, state: RunState) -> None:
        cfg, parts, run_dir = self.spec.config, self.parts, state.run_dir
        metrics = dict(state.final_metrics)
        tracker_sim3, tracker_alignment = parts.evaluator.alignment(*parts.tracker.trajectory())
        metrics["tracker_ate_rmse_cm"] = tracker_alignment["ate_rmse_cm"]
        if "alignment_error" in tracker_alignment:
            metrics["tracker_alignment_error"] = tracker_alignment["alignment_error"]
        if tracker_alignment["sim3_scale"] is not None:  # None: no ground-truth pose, so no metric scale
            metrics.update(tracker_depth_metrics(self.depths, parts.sequence.ground_truth, tracker_sim3.scale))
        if cfg.log.save_mapper:
            parts.mapper.save(run_dir)
        score_mesh = cfg.eval.mesh_metrics and parts.sequence.ground_truth.mesh_path is not None
        if cfg.log.save_mesh or score_mesh:
            metrics.update(finish_run_mesh(parts.mapper, parts.evaluator, cfg.eval.mesh_resolution,
                                           run_dir / MESH_FILE if cfg.log.save_mesh else None, score_mesh))
        write_trajectory(run_dir / "trajectory.txt", parts.sequence.timestamps, *parts.mapper.keyframe_poses())
        spec = self.spec
        results = {
            "run_id": spec.run_id, "variant": spec.label, "sweep_index": spec.sweep_index, "grid": spec.grid,
            "scene": parts.sequence.name, "experiment": cfg.name, "config_hash": spec.config_hash,
            "mode": cfg.trainer.mode, "status": "ok" if state.final_evaluation_error is None else "partial",
            "metrics": metrics,
            "steps": state.step, "keyframes": state.keyframes, "frames": state.frames_tracked,
            "timing": timing(state, time.perf_counter() - state.started_s),
            "peak_rss_mb": peak_rss_mb(), "device": str(parts.device), "versions": versions(),
            "hardware": hardware.describe(parts.device, getattr(parts.mapper, "mlp_precision", None)),
        }
        if isinstance(parts.tracker, ReplayedTracker):
            results["tracking_replayed_from"] = parts.tracker.source
        if state.final_evaluation_error is not None:
            results["error"] = metrics["evaluation_error"]
        atomic_write(run_dir / "results.json", json.dumps(jsonable(results), indent=2))


def write_trajectory(path: Path, timestamps: np.ndarray, frame_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """The keyframe trajectory in TUM format (evo reads it): ``timestamps (N,)`` seconds of the
    sequence's frames, keyframes ``frame_ids (K,)`` with ``poses (K, 4, 4)``."""
    from nerfslam.data.formats.tum import write_tum_trajectory

    write_tum_trajectory(path, np.asarray(timestamps)[frame_ids.numpy()], poses.double().numpy())


def versions() -> dict[str, str]:
    import skimage

    return {
        "nerfslam": nerfslam.__version__, "python": sys.version.split()[0], "torch": torch.__version__,
        "numpy": np.__version__, "opencv": cv2.__version__, "scikit-image": skimage.__version__,
        "platform": platform.platform(), "cuda": torch.version.cuda or "none",
    }


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes on macOS, KiB on Linux


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars as Python numbers and non-finite floats as None (JSON null)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
