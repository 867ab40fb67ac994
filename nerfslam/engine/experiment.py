"""Run a sweep: pick the runs, skip the finished ones, launch the rest, write the report.

Runs that can share their tracking (:mod:`nerfslam.engine.shared_tracking`) run one after the other
and share it through ``out/tracking/``, which holds recordings only while an unfinished run of the
experiment still needs them.
"""

from __future__ import annotations

import fnmatch
import logging
from pathlib import Path

from nerfslam.config.sweep import Experiment, RunSpec
from nerfslam.engine import run_folder, shared_tracking
from nerfslam.engine.launchers import Outcome, launch_local, launch_submitit
from nerfslam.engine.out_folder import hold_experiment_folder

log = logging.getLogger(__name__)


def select(runs: list[RunSpec], patterns: list[str]) -> list[RunSpec]:
    """Runs whose label or id matches any of ``patterns`` (globs allowed); all when none given."""
    if not patterns:
        return list(runs)
    chosen = [r for r in runs if any(fnmatch.fnmatchcase(r.label, p) or fnmatch.fnmatchcase(r.run_id, p) for p in patterns)]
    if not chosen:
        known = ", ".join(f"{r.label!r} ({r.run_id})" for r in runs)
        raise ValueError(f"--variant {' '.join(patterns)}: matches no run; runs are {known}")
    return chosen


def is_finished(spec: RunSpec, run_dir: Path) -> bool:
    """True when ``run_dir`` holds a finished run of this exact config."""
    return run_folder.finished_hash(run_dir) == spec.config_hash


def replaced_note(spec: RunSpec, run_dir: Path) -> str:
    """What running ``spec`` does to a finished run of other settings in ``run_dir``, or ``""``."""
    kept = run_folder.replaced_by(run_dir, spec.config_hash)
    if kept is None:
        return ""
    return (f"its settings changed since its finished run (hash {run_folder.finished_hash(run_dir)} -> "
            f"{spec.config_hash}); that run is kept in {kept} once the new one finishes (replacing one of "
            f"the same settings kept there before)")


def _unfinished(experiment: Experiment, out: Path, but: list[tuple[RunSpec, Path]] = ()) -> list[RunSpec]:
    """The experiment's runs (all of them, not only those selected) not finished under ``out``, other
    than those in ``but``."""
    skip = {spec.run_id for spec, _ in but}
    return [s for s in experiment.runs if s.run_id not in skip and not is_finished(s, out / "runs" / s.run_id)]


def run_experiment(experiment: Experiment, out: Path, patterns: list[str] = (), jobs: int = 1, force: bool = False,
                   launcher: str = "local", cluster: str | None = None, echo=print) -> list[Outcome]:
    """Run the selected runs of ``experiment`` under ``out/runs/`` and rebuild ``out``'s report.

    Holds ``out``'s lock throughout (:func:`~nerfslam.engine.out_folder.hold_experiment_folder`), so a
    second sweep on the same folder stops at once.  Returns one outcome per selected run (finished
    ones skipped count as ok).
    """
    runs = select(experiment.runs, list(patterns))
    with hold_experiment_folder(out):
        return _run_locked(experiment, runs, out, jobs, force, launcher, cluster, echo)


def _run_locked(experiment: Experiment, runs: list[RunSpec], out: Path, jobs: int, force: bool, launcher: str,
                cluster: str | None, echo) -> list[Outcome]:
    from nerfslam.report import write_report

    todo, outcomes = [], []
    for spec in shared_tracking.grouped(runs):
        run_dir = out / "runs" / spec.run_id
        run_folder.recover(run_dir)  # safe under the lock: no other sweep is mid-swap here
        if not force and is_finished(spec, run_dir):
            echo(f"skip {spec.run_id} ({spec.label}): finished")
            outcomes.append(Outcome(spec.run_id, True, "skipped"))
        else:
            todo.append((spec, run_dir))
            if note := replaced_note(spec, run_dir):
                echo(f"run {spec.run_id} ({spec.label}): {note}")
    recordings = out / "tracking"
    if todo:
        echo(f"running {len(todo)} of {len(runs)} runs of {experiment.name} into {out}")
        if launcher == "local":
            share = shared_tracking.sharing([spec for spec, _ in todo] + _unfinished(experiment, out, but=todo),
                                            recordings)
            outcomes += launch_local(todo, jobs, {spec.run_id: recordings for spec, _ in todo
                                                  if shared_tracking.group_of(spec.config) in share})
        elif launcher == "submitit":
            outcomes += launch_submitit(todo, out / "submitit", cluster)
        else:
            raise ValueError(f"--launcher {launcher!r}: unknown; use local or submitit")
    shared_tracking.prune(recordings, shared_tracking.sharing(_unfinished(experiment, out), recordings))
    for path in write_report(out):
        echo(f"wrote {path}")
    failed = [o for o in outcomes if not o.ok]
    for outcome in failed:
        echo(f"FAILED {outcome.run_id}: {outcome.message}")
    return outcomes
