"""``run(spec, run_dir)``: one run of tracker -> covariances -> mapper, in its own folder.

The components come from :mod:`nerfslam.engine.assembly`, the loop is
:class:`nerfslam.engine.trainer.Trainer`, and callbacks write everything: ``log.txt``,
``metrics.csv`` (:mod:`nerfslam.engine.loggers`), the snapshots, and last the mapper's artefacts,
with ``log.save_mesh`` the map's mesh (``mesh_world.ply``), ``trajectory.txt`` (keyframes, TUM
format) and, atomically, ``results.json`` (:class:`nerfslam.engine.results.RunResults`).  The run
writes ``config.yaml`` (fully resolved) first; a failed run leaves ``error.txt`` with the traceback
instead of results.  Every attempt is built in a staging folder and swapped in only when it ends (:mod:`nerfslam.engine.run_folder`), so a
failed or killed rerun never costs the run that had finished before it.
"""

from __future__ import annotations

import logging
import random
import sys
import time
import traceback
from pathlib import Path

import cv2
import numpy as np
import torch
from omegaconf import OmegaConf

from nerfslam.atomic import atomic_write
from nerfslam.config.sweep import RunSpec, config_dict
from nerfslam.engine import run_folder
from nerfslam.engine.assembly import assemble, resolve_device
from nerfslam.engine.callbacks import Callback, RunState
from nerfslam.engine.loggers import CSVLogger, ProgressLine, TensorBoardLogger, TextLog
from nerfslam.engine.results import RunResults
from nerfslam.engine.shared_tracking import shared_tracker
from nerfslam.engine.snapshots import Snapshots
from nerfslam.engine.trainer import Trainer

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


class _OneLine(logging.Formatter):
    """A record's message alone, its traceback left to log.txt and error.txt."""

    def format(self, record: logging.LogRecord) -> str:
        record = logging.makeLogRecord({**record.__dict__, "exc_info": None, "exc_text": None, "stack_info": None})
        return super().format(record)


def _attach_logs(run_dir: Path, run_id: str) -> list[logging.Handler]:
    """The run's log.txt (everything), and its warnings and errors on stderr too, one line each, so
    that a frame skipped or a fallback taken is seen where the sweep runs (over a live progress
    line, cleared first), not only in log.txt."""
    file = logging.FileHandler(run_dir / "log.txt")
    file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.WARNING)
    clear = "\r\x1b[K" if sys.stderr.isatty() else ""
    console.setFormatter(_OneLine(f"{clear}run {run_id}: %(levelname)s %(message)s"))
    for handler in (file, console):
        log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    return [file, console]


def run(spec: RunSpec, run_dir: Path, run_index: int = 0, run_count: int = 1,
        extra_callbacks: list[Callback] = (), shared_tracking: Path | None = None) -> Path:
    """Execute one run and swap it in as ``run_dir`` when it finishes; returns ``run_dir``.

    With ``shared_tracking`` (a folder its sweep gives to runs that can share their tracking, see
    :mod:`nerfslam.engine.shared_tracking`) the run replays a matching recording there, or records one.

    Raises whatever the run raised, after writing ``error.txt`` into the failed attempt's folder (see
    :func:`nerfslam.engine.run_folder.keep_failure`).  An interrupted run (Ctrl-C) leaves its staging
    folder unfinished, for the next attempt to start over.
    """
    final_dir = Path(run_dir)
    run_dir = run_folder.begin(final_dir)
    handlers = _attach_logs(run_dir, spec.run_id)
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

        parts = assemble(cfg, device)
        parts.tracker = shared_tracker(cfg, parts.sequence, parts.tracker, shared_tracking, spec.run_id)
        callbacks: list[Callback] = [TextLog(), CSVLogger()]
        if concurrent:
            callbacks.append(ThreadsBackAfterTracking(cfg.threads or threads_before[0]))
        if cfg.log.tensorboard and TensorBoardLogger.available():
            callbacks.append(TensorBoardLogger())
        elif cfg.log.tensorboard:
            log.warning("log.tensorboard: tensorboard is not installed (pip install 'nerfslam[tensorboard]'); "
                        "this run writes no TensorBoard scalars, metrics.csv has them")
        if progress is not None:
            callbacks.append(progress)
        if cfg.log.snapshot_frames or cfg.log.snapshot_times_s or cfg.log.save_keyframes:
            callbacks.append(Snapshots(parts.mapper, parts.evaluator, cfg.log.snapshot_frames, cfg.log.snapshot_times_s,
                                       cfg.log.save_keyframes))
        callbacks.extend(extra_callbacks)
        callbacks.append(RunResults(spec, parts))  # last: it writes results.json once the others are done
        state = RunState(run_dir=run_dir, run_id=spec.run_id, label=spec.label, run_index=run_index,
                         run_count=run_count, mode=cfg.trainer.mode, started_s=wall_start)
        Trainer(cfg.trainer, callbacks).fit(state, parts.sequence, parts.tracker, parts.mapper, parts.evaluator)
        if state.final_evaluation_error is not None:
            # Everything else is written; a partial run still counts as failed (and does not
            # replace a finished one).
            # (the evaluation's own traceback first: error.txt's last line is the summary).
            raise RuntimeError(f"the final evaluation failed:\n{state.final_evaluation_error}\n"
                               f"{state.final_metrics['evaluation_error']}; results.json written with status partial")
        log.info("results written to %s", final_dir / "results.json")
        kept = run_folder.replaced_by(final_dir, spec.config_hash)
        if kept is not None:
            log.warning("run %s: the finished run it replaces (other settings) moves to %s", spec.run_id, kept)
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
        for handler in handlers:
            log.removeHandler(handler)
            handler.close()
        if failed:
            run_folder.keep_failure(final_dir, run_dir)
    run_folder.commit(final_dir, run_dir)
    return final_dir
