"""Launchers: every one calls :func:`nerfslam.engine.run.run` for each run, and reports which failed.

- ``local``: each run in a fresh process (``jobs`` at a time, each on its :func:`share_of_cores`),
  so that a crash, a leak or a segfault in one run cannot take its siblings down and each run's peak
  memory is its own; ``jobs=0`` runs in this process instead (for debuggers).  On Linux the processes
  are forks of a fork server that imported what a run needs once (:func:`run_processes`).
- ``submitit``: one job per run through submitit (SLURM, or its local executor).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from pathlib import Path

import torch

from nerfslam.atomic import atomic_write
from nerfslam.config.registry import BUILTIN_MODULES
from nerfslam.config.sweep import RunSpec
from nerfslam.engine import run_folder
from nerfslam.engine.run import run, set_threads

LAUNCHERS = ("local", "submitit")
INTERRUPTED = 130
"""Exit code of a run process stopped by Ctrl-C: its attempt is left for the next sweep to redo."""


@dataclasses.dataclass
class Outcome:
    run_id: str
    ok: bool
    message: str = ""


def die_with_launcher() -> None:
    """In a process that multiprocessing started: kill this process as soon as the one that launched
    it dies, however that one dies.  A killed sweep then leaves no orphan run still writing into a
    folder that the resumed sweep is about to redo (and a killed benchmark no child still loading
    the machine).  The kernel's parent-death signal cannot do it for a fork server's child: its
    parent is the server, which lives on as long as any child does (each child holds the server's
    alive pipe, as the launcher did); so a thread waits on multiprocessing's sentinel of the
    launching process, which closes when that process exits."""
    launcher = multiprocessing.parent_process()
    if launcher is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([launcher.sentinel])
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="die-with-launcher", daemon=True).start()


def available_cores() -> int:
    """The cores runs share: torch's default intra-op thread count (the cores it found)."""
    return torch.get_num_threads()


def share_of_cores(jobs: int) -> int:
    """Threads of each of ``jobs`` runs at once (for :func:`~nerfslam.engine.run.set_threads`): the
    :func:`available_cores` shared out, at least one each, so that parallel runs do not oversubscribe
    them; 0 (the defaults) for a run alone.  A run whose config sets ``threads`` keeps its own."""
    return max(1, available_cores() // jobs) if jobs > 1 else 0


def run_processes() -> multiprocessing.context.BaseContext:
    """Where run processes come from.  Linux: a fork server (started by the first launch, alive as
    long as this process) that imported this module, every built-in component, the mesh metrics and
    ``torch._dynamo`` (which torch.optim imports on a process's first optimizer) once, so that a run
    starts in milliseconds instead of the ~7 s these imports take in a fresh interpreter (2 cores).
    The server runs no computation, so its forks are as clean as spawned processes.  Elsewhere
    spawned interpreters: macOS's system libraries are unsafe to fork, Windows cannot."""
    if not sys.platform.startswith("linux"):
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__, "nerfslam.eval.mesh_metrics", "torch._dynamo", *BUILTIN_MODULES])
    return context


def _child(spec: RunSpec, run_dir: Path, index: int, count: int, threads: int, cwd: str,
           environ: dict[str, str], shared_tracking: Path | None) -> None:
    die_with_launcher()
    # A fork server's child starts in the folder and environment the server started with (those of
    # this process's first launch): take the launching process's current ones, as a spawned process
    # would (relative dataset paths, a forced SIMD path).
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(environ)
    set_threads(threads)
    try:
        run(spec, run_dir, index, count, shared_tracking=shared_tracking)
        code = 0
    except KeyboardInterrupt:
        code = INTERRUPTED
    except BaseException:
        code = 1
    # The attempt's outcome is decided: a Ctrl-C that lands while this process shuts down (its
    # finalizers running) would only print the traceback of an exception nobody can catch.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


def _outcome(spec: RunSpec, run_dir: Path, exitcode: int | None) -> Outcome:
    """What became of the attempt at ``spec``: finished, failed with an error.txt, or died unhandled
    (killed, segfault), in which case its staging folder is kept as a failure that says so."""
    if exitcode == 0 and run_folder.finished_hash(run_dir) == spec.config_hash:
        return Outcome(spec.run_id, True)
    if exitcode in (INTERRUPTED, -signal.SIGINT, -signal.SIGTERM):
        return Outcome(spec.run_id, False, "interrupted")
    stage = run_folder.staging_dir(run_dir)
    if stage.is_dir():
        message = f"run process died with exit code {exitcode}"
        atomic_write(stage / "error.txt", message + "\n")
        error = run_folder.keep_failure(run_dir, stage) / "error.txt"
        return Outcome(spec.run_id, False, f"{message} (see {error})")
    error = run_folder.error_file(run_dir)
    if error.is_file():
        last = error.read_text().strip().splitlines()[-1:] or [""]
        return Outcome(spec.run_id, False, f"{last[0]} (see {error})")
    return Outcome(spec.run_id, False, f"run process died with exit code {exitcode} before it started")


def launch_local(runs: list[tuple[RunSpec, Path]], jobs: int = 1, shared_tracking: dict[str, Path] | None = None
                 ) -> list[Outcome]:
    """Run each ``(spec, run_dir)``; ``jobs`` processes at a time (0: in this process).  The runs named
    in ``shared_tracking`` (run id -> folder) share their tracking there (:mod:`nerfslam.engine.shared_tracking`).

    Ctrl-C (KeyboardInterrupt) stops the run processes and propagates; their unfinished attempts
    are redone by the next sweep.
    """
    if jobs < 0:
        raise ValueError(f"jobs must be >= 0 (0: in this process), got {jobs}")
    count = len(runs)
    shared_tracking = shared_tracking or {}
    if jobs == 0:
        outcomes = []
        for index, (spec, run_dir) in enumerate(runs):
            try:
                run(spec, run_dir, index, count, shared_tracking=shared_tracking.get(spec.run_id))
                outcomes.append(Outcome(spec.run_id, True))
            except Exception:
                outcomes.append(_outcome(spec, run_dir, 1))
        return outcomes
    context = run_processes()
    pending = list(enumerate(runs))
    active: list[tuple[multiprocessing.Process, RunSpec, Path]] = []
    done: dict[str, Outcome] = {}
    try:
        while pending or active:
            while pending and len(active) < jobs:
                index, (spec, run_dir) = pending.pop(0)
                process = context.Process(target=_child, args=(spec, run_dir, index, count, share_of_cores(jobs),
                                                                   os.getcwd(), dict(os.environ),
                                                                   shared_tracking.get(spec.run_id)),
                                          name=spec.run_id)
                process.start()
                active.append((process, spec, run_dir))
            for item in list(active):
                process, spec, run_dir = item
                if not process.is_alive():
                    process.join()
                    done[spec.run_id] = _outcome(spec, run_dir, process.exitcode)
                    active.remove(item)
            time.sleep(0.05)
    except KeyboardInterrupt:
        for process, _, _ in active:
            process.terminate()
        for process, _, _ in active:
            process.join()
        raise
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
