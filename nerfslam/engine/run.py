"""``run(spec, run_dir)``: one run of tracker -> covariances -> mapper, and everything it writes.

The run folder holds ``config.yaml`` (fully resolved), ``log.txt``, ``metrics.csv``, the mapper's
artefacts, with ``log.save_mesh`` the map's mesh (``mesh_world.ply``), ``trajectory.txt``
(keyframes, TUM format) and, written last and atomically, ``results.json``; a failed run leaves ``error.txt`` with the traceback instead.  Every attempt is
built in a staging folder and swapped in only when it ends (:mod:`nerfslam.engine.run_folder`), so a
failed or killed rerun never costs the run that had finished before it.
"""

from __future__ import annotations

import json
import logging
import platform
import random
import resource
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from omegaconf import OmegaConf

import nerfslam
from nerfslam import hardware
from nerfslam.atomic import atomic_write
from nerfslam.config.registry import build
from nerfslam.config.sweep import RunSpec, config_dict
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.engine import run_folder
from nerfslam.engine.loggers import CSVLogger, ProgressLine, TensorBoardLogger, TextLog
from nerfslam.engine.snapshots import Snapshots
from nerfslam.engine.trainer import Trainer, timing
from nerfslam.eval.protocols import Evaluator
from nerfslam.eval.tracker_depth import TrackerDepthCollector, tracker_depth_metrics
from nerfslam.mesh.export import MESH_FILE, finish_run_mesh

log = logging.getLogger("nerfslam")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def set_threads(threads: int) -> None:
    """Threads per compute thread of the run, for torch's intra-op pool (the hash-grid kernel follows
    it) and OpenCV's (the tracker's flow); 0 leaves both at their defaults.  A concurrent run's
    tracker and mapper each run their operations on this many threads (one each by default, so that
    each has a core of its own on two), and the mapper gets them all back once tracking is done
    (:class:`ThreadsBackAfterTracking`)."""
    if threads > 0:
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


class ThreadsBackAfterTracking(Callback):
    """Concurrent mode: once the tracker is done, the mapper's operations run on ``threads`` again."""

    def __init__(self, threads: int):
        self.threads = threads

    def on_tracking_end(self, state: RunState) -> None:
        torch.set_num_threads(self.threads)


def resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device: cuda was asked for but torch sees no CUDA device")
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def versions() -> dict[str, str]:
    import skimage

    return {
        "nerfslam": nerfslam.__version__, "python": sys.version.split()[0], "torch": torch.__version__,
        "numpy": np.__version__, "opencv": cv2.__version__, "scikit-image": skimage.__version__,
        "platform": platform.platform(), "cuda": torch.version.cuda or "none",
    }


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _attach_log(run_dir: Path) -> logging.Handler:
    handler = logging.FileHandler(run_dir / "log.txt")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    return handler


def run(spec: RunSpec, run_dir: Path, run_index: int = 0, run_count: int = 1,
        extra_callbacks: list[Callback] = ()) -> Path:
    """Execute one run and swap it in as ``run_dir`` when it finishes; returns ``run_dir``.

    Raises whatever the run raised, after writing ``error.txt`` into the failed attempt's folder (see
    :func:`nerfslam.engine.run_folder.keep_failure`).  An interrupted run (Ctrl-C) leaves its staging
    folder unfinished, for the next attempt to start over.
    """
    final_dir = Path(run_dir)
    run_dir = run_folder.begin(final_dir)
    handler = _attach_log(run_dir)
    wall_start = time.perf_counter()
    threads_before = torch.get_num_threads(), cv2.getNumThreads()  # restored at the end, for the next run in this process
    failed = False
    try:
        cfg = spec.config
        atomic_write(run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.create(config_dict(cfg))))
        seed_everything(cfg.seed)
        concurrent = cfg.trainer.mode == "concurrent"
        set_threads(cfg.threads or (1 if concurrent else 0))
        device = resolve_device(cfg.device)
        log.info("run %s on %s, config hash %s", spec.run_id, device, spec.config_hash)
        progress = (ProgressLine(cfg.trainer, spec.label, run_index, run_count)
                    if cfg.trainer.progress and ProgressLine.wanted() else None)
        if progress is not None:
            progress.status(f"loading {cfg.dataset.name} data (a synthetic scene is generated on first use)")

        sequence = build("dataset", cfg.dataset)
        covariance = build("covariance", cfg.covariance)
        tracker = build("tracker", cfg.tracker, intrinsics=sequence.intrinsics, ground_truth=sequence.ground_truth,
                        covariance=covariance, seed=cfg.seed, device=device)
        # Ground-truth bounds only where the tracker's map frame is the world frame (oracles);
        # otherwise the mapper finds its bounds from the packets.
        bounds = sequence.ground_truth.bounds() if getattr(tracker, "map_frame_is_world", False) else None
        mapper = build("mapper", cfg.mapper, seed=cfg.seed, device=device, bounds=bounds)
        evaluator = Evaluator(sequence, cfg.eval, device)

        depth_collector = TrackerDepthCollector()
        callbacks: list[Callback] = [TextLog(), CSVLogger(), depth_collector]
        if concurrent:
            callbacks.append(ThreadsBackAfterTracking(cfg.threads or threads_before[0]))
        if cfg.log.tensorboard and TensorBoardLogger.available():
            callbacks.append(TensorBoardLogger())
        if progress is not None:
            callbacks.append(progress)
        if cfg.log.snapshot_frames or cfg.log.snapshot_times_s or cfg.log.save_keyframes:
            callbacks.append(Snapshots(mapper, evaluator, cfg.log.snapshot_frames, cfg.log.snapshot_times_s,
                                       cfg.log.save_keyframes))
        callbacks.extend(extra_callbacks)
        state = RunState(run_dir=run_dir, run_id=spec.run_id, label=spec.label, run_index=run_index,
                         run_count=run_count, mode=cfg.trainer.mode, started_s=wall_start)
        metrics = Trainer(cfg.trainer, callbacks).fit(state, sequence, tracker, mapper, evaluator)

        # The tracker's own trajectory and depths, before any refinement by the mapper.
        tracker_sim3, tracker_alignment = evaluator.alignment(*tracker.trajectory())
        metrics["tracker_ate_rmse_cm"] = tracker_alignment["ate_rmse_cm"]
        if "alignment_error" in tracker_alignment:
            metrics["tracker_alignment_error"] = tracker_alignment["alignment_error"]
        metrics.update(tracker_depth_metrics(depth_collector.depths, sequence.ground_truth, tracker_sim3.scale))
        if cfg.log.save_mapper:
            mapper.save(run_dir)
        score_mesh = cfg.eval.mesh_metrics and sequence.ground_truth.mesh_path is not None
        if cfg.log.save_mesh or score_mesh:
            metrics.update(finish_run_mesh(mapper, evaluator, cfg.eval.mesh_resolution,
                                           run_dir / MESH_FILE if cfg.log.save_mesh else None, score_mesh))
        _write_trajectory(run_dir / "trajectory.txt", sequence, *mapper.keyframe_poses())
        results = {
            "run_id": spec.run_id, "variant": spec.label, "sweep_index": spec.sweep_index, "grid": spec.grid,
            "scene": sequence.name, "experiment": cfg.name, "config_hash": spec.config_hash, "mode": cfg.trainer.mode,
            "status": "ok" if state.final_evaluation_error is None else "partial",
            "metrics": metrics,
            "steps": state.step, "keyframes": state.keyframes, "frames": state.frames_tracked,
            "timing": timing(state, time.perf_counter() - wall_start),
            "peak_rss_mb": peak_rss_mb(), "device": str(device), "versions": versions(),
            "hardware": hardware.describe(device, getattr(mapper, "mlp_precision", None)),
        }
        if state.final_evaluation_error is not None:
            results["error"] = metrics["evaluation_error"]
        atomic_write(run_dir / "results.json", json.dumps(_jsonable(results), indent=2))
        if state.final_evaluation_error is not None:
            # Everything else is written; a partial run still counts as failed (and does not
            # replace a finished one).
            # (the evaluation's own traceback first: error.txt's last line is the summary).
            raise RuntimeError(f"the final evaluation failed:\n{state.final_evaluation_error}\n"
                               f"{metrics['evaluation_error']}; results.json written with status partial")
        log.info("results written to %s", final_dir / "results.json")
    except KeyboardInterrupt:
        log.warning("run %s interrupted", spec.run_id)
        raise
    except BaseException:
        failed = True
        atomic_write(run_dir / "error.txt", traceback.format_exc())
        log.exception("run %s failed", spec.run_id)
        raise
    finally:
        torch.set_num_threads(threads_before[0])
        cv2.setNumThreads(threads_before[1])
        log.removeHandler(handler)
        handler.close()
        if failed:
            run_folder.keep_failure(final_dir, run_dir)
    run_folder.commit(final_dir, run_dir)
    return final_dir


def _write_trajectory(path: Path, sequence: Any, frame_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """The keyframe trajectory in TUM format (evo reads it), timestamps from the sequence."""
    from nerfslam.data.formats.tum import write_tum_trajectory

    stamps = np.asarray(sequence.timestamps)[frame_ids.numpy()]
    write_tum_trajectory(path, stamps, poses.double().numpy())


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
