"""Launchers: every one calls :func:`nerfslam.engine.run.run` for each run, and reports which failed.

- ``local``: each run in a fresh process (``jobs`` at a time), so that a crash, a leak or a
  segfault in one run cannot take its siblings down and each run's peak memory is its own;
  ``jobs=0`` runs in this process instead (for debuggers).
- ``submitit``: one job per run through submitit (SLURM, or its local executor).
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import signal
import sys
import time
from pathlib import Path

from nerfslam.config.sweep import RunSpec
from nerfslam.engine.run import run

LAUNCHERS = ("local", "submitit")


@dataclasses.dataclass
class Outcome:
    run_id: str
    ok: bool
    message: str = ""


def _die_with_parent() -> None:
    """Linux: a run process is killed when the sweep process dies, so a killed sweep leaves no orphan
    run still writing into a folder that the resumed sweep is about to redo."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _child(spec: RunSpec, run_dir: Path, index: int, count: int) -> None:
    _die_with_parent()
    try:
        run(spec, run_dir, index, count)
    except BaseException:
        sys.exit(1)


def _outcome(spec: RunSpec, run_dir: Path, exitcode: int | None) -> Outcome:
    if (run_dir / "results.json").is_file() and exitcode == 0:
        return Outcome(spec.run_id, True)
    error = run_dir / "error.txt"
    if error.is_file():
        last = error.read_text().strip().splitlines()[-1:] or [""]
        return Outcome(spec.run_id, False, f"{last[0]} (see {error})")
    message = f"run process died with exit code {exitcode}"
    run_dir.mkdir(parents=True, exist_ok=True)
    error.write_text(message + "\n")
    return Outcome(spec.run_id, False, message)


def launch_local(runs: list[tuple[RunSpec, Path]], jobs: int = 1) -> list[Outcome]:
    """Run each ``(spec, run_dir)``; ``jobs`` processes at a time (0: in this process)."""
    count = len(runs)
    if jobs == 0:
        outcomes = []
        for index, (spec, run_dir) in enumerate(runs):
            try:
                run(spec, run_dir, index, count)
                outcomes.append(Outcome(spec.run_id, True))
            except Exception:
                outcomes.append(_outcome(spec, run_dir, 1))
        return outcomes
    context = multiprocessing.get_context("spawn")
    pending = list(enumerate(runs))
    active: list[tuple[multiprocessing.Process, RunSpec, Path]] = []
    done: dict[str, Outcome] = {}
    while pending or active:
        while pending and len(active) < jobs:
            index, (spec, run_dir) = pending.pop(0)
            process = context.Process(target=_child, args=(spec, run_dir, index, count), name=spec.run_id)
            process.start()
            active.append((process, spec, run_dir))
        for item in list(active):
            process, spec, run_dir = item
            if not process.is_alive():
                process.join()
                done[spec.run_id] = _outcome(spec, run_dir, process.exitcode)
                active.remove(item)
        time.sleep(0.05)
    return [done[spec.run_id] for spec, _ in runs]


def _submitit_task(spec: RunSpec, run_dir: Path, index: int, count: int) -> str:
    run(spec, run_dir, index, count)
    return spec.run_id


def launch_submitit(runs: list[tuple[RunSpec, Path]], folder: Path, cluster: str | None = None,
                    slurm: dict | None = None) -> list[Outcome]:
    """One submitit job per run; ``cluster`` ``None`` lets submitit pick (SLURM when available),
    ``"local"`` uses its local executor.  ``slurm`` holds executor parameters
    (e.g. ``{"timeout_min": 60, "slurm_partition": "gpu", "gpus_per_node": 1}``)."""
    import submitit

    executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
    executor.update_parameters(**(slurm or {}))
    jobs = [executor.submit(_submitit_task, spec, run_dir, i, len(runs)) for i, (spec, run_dir) in enumerate(runs)]
    outcomes = []
    for job, (spec, run_dir) in zip(jobs, runs):
        try:
            job.result()
            outcomes.append(Outcome(spec.run_id, True))
        except Exception:  # submitit re-raises the run's error; error.txt holds the traceback
            outcomes.append(_outcome(spec, run_dir, 1))
    return outcomes
