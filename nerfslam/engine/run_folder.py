"""Run folders that a rerun never destroys: a run is built beside its folder and swapped in when done.

    runs/<run_id>/                  the last finished run (or the last failure, when none finished)
    runs/.<run_id>.partial/         the attempt in progress; a killed attempt's is removed by the next
    runs/<run_id>/failed_attempt/   the newest attempt's folder, error.txt in it, when it failed after
                                    an earlier attempt had finished: that run stays, marked stale
    runs/.<run_id>.previous/        an older run, for the instant between the two renames of a swap
    replaced/<run_id>-<hash>/       a finished run of other settings (config hash), which a finished
                                    run of the new settings took the place of

A swap is two renames (the old folder aside, the new one in); :func:`recover` repairs a swap that a
kill cut between them, so a finished run is always found under its name, or under ``.previous``.  A
changed setting (a new hash for the same run id) costs no finished result: the old run moves to
``replaced/``, outside ``runs/``, so tables show the new one only.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

FAILED_ATTEMPT = "failed_attempt"
"""Folder inside a finished run that holds a later attempt which failed (its error.txt, log.txt)."""


def staging_dir(run_dir: Path) -> Path:
    """The hidden sibling in which an attempt at ``run_dir`` is built."""
    return run_dir.parent / f".{run_dir.name}.partial"


def _previous_dir(run_dir: Path) -> Path:
    return run_dir.parent / f".{run_dir.name}.previous"


def finished_hash(run_dir: Path) -> str | None:
    """The config hash of the finished run in ``run_dir`` (a results.json with status ok), else None."""
    try:
        data = json.loads((Path(run_dir) / "results.json").read_text())
    except (OSError, ValueError):
        return None
    return data.get("config_hash") if isinstance(data, dict) and data.get("status", "ok") == "ok" else None


def replaced_dir(run_dir: Path, config_hash: str) -> Path:
    """Where a finished run of ``run_dir`` with ``config_hash`` goes when a run of other settings
    replaces it: ``<out>/replaced/<run_id>-<hash>/``."""
    run_dir = Path(run_dir)
    return run_dir.parent.parent / "replaced" / f"{run_dir.name}-{config_hash}"


def replaced_by(run_dir: Path, config_hash: str) -> Path | None:
    """Where the finished run in ``run_dir`` goes once a run of ``config_hash`` finishes there: its
    :func:`replaced_dir` when its own hash differs, None when there is none or it is the same."""
    old = finished_hash(run_dir)
    return None if old in (None, config_hash) else replaced_dir(run_dir, old)


def _retire(run_dir: Path, previous: Path) -> None:
    """Dispose of ``previous``, the folder a swap put aside for the new ``run_dir``: moved to
    :func:`replaced_dir` when it holds a finished run of another config hash than ``run_dir``'s,
    deleted otherwise (a failure, or the same settings run again)."""
    old = finished_hash(previous)
    if old is None or old == finished_hash(run_dir):
        shutil.rmtree(previous, ignore_errors=True)
        return
    kept = replaced_dir(run_dir, old)
    kept.parent.mkdir(parents=True, exist_ok=True)
    if kept.exists():  # an earlier run of the same settings, replaced before: this one is newer
        shutil.rmtree(kept)
    os.replace(previous, kept)


def recover(run_dir: Path) -> None:
    """Finish or undo a swap that a kill cut short, so that ``run_dir`` is whole again."""
    run_dir = Path(run_dir)
    previous = _previous_dir(run_dir)
    if previous.exists():
        if run_dir.exists():  # the swap's second rename happened: the old run goes where commit sends it
            _retire(run_dir, previous)
        else:  # killed between the renames: put the old run back
            os.replace(previous, run_dir)


def begin(run_dir: Path) -> Path:
    """:func:`recover` ``run_dir``, drop a killed attempt's leftovers and return a new, empty
    staging folder for it; ``run_dir`` itself is left as it is."""
    run_dir = Path(run_dir)
    recover(run_dir)
    stage = staging_dir(run_dir)
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    return stage


def commit(run_dir: Path, stage: Path) -> None:
    """Swap the attempt ``stage`` in as ``run_dir``.  The old ``run_dir`` is deleted after, unless it
    holds a finished run of other settings: that one moves to :func:`replaced_dir` (an older run
    of those same settings there gives way to it)."""
    run_dir = Path(run_dir)
    previous = _previous_dir(run_dir)
    if run_dir.exists():
        os.replace(run_dir, previous)
    os.replace(stage, run_dir)
    if previous.exists():
        _retire(run_dir, previous)


def keep_failure(run_dir: Path, stage: Path) -> Path:
    """Keep the failed attempt ``stage`` without losing a finished run; returns where it went.

    After a finished run it goes inside it, as :data:`FAILED_ATTEMPT`; otherwise it replaces
    ``run_dir`` (nothing, or an older failure, was there).
    """
    run_dir = Path(run_dir)
    if finished_hash(run_dir) is None:
        commit(run_dir, stage)
        return run_dir
    target = run_dir / FAILED_ATTEMPT
    if target.exists():
        shutil.rmtree(target)
    os.replace(stage, target)
    return target


def error_file(run_dir: Path) -> Path:
    """Where the newest failure of ``run_dir`` left its error.txt."""
    run_dir = Path(run_dir)
    nested = run_dir / FAILED_ATTEMPT / "error.txt"
    return nested if nested.is_file() else run_dir / "error.txt"
