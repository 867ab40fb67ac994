"""Read an experiment's run folders (``<exp>/runs/<run_id>/``) into records for tables and plots.

A run is *finished* when its ``results.json`` says ``"status": "ok"``, *failed* when it has an
``error.txt`` (or a results.json with another status), and *unfinished* otherwise (still running, or
killed; its attempt is built in a hidden ``.<run_id>.partial`` folder, see
:mod:`nerfslam.engine.run_folder`). Only finished runs enter tables and plots; the other two are
listed in ``table.md``.  A finished run whose rerun failed is *stale*: it stays in the tables, marked.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from nerfslam.config.schema import PROTOCOLS
from nerfslam.engine.run_folder import FAILED_ATTEMPT

IMAGE_METRICS = ("psnr", "ssim", "depth_l1_cm", "depth_l1_covered_cm", "depth_coverage")
"""Per-protocol metrics of ``results.json["metrics"][protocol]``."""

MESH = "mesh"
"""The section of ``results.json["metrics"]`` holding the mesh metrics (see :mod:`nerfslam.eval.mesh_metrics`)."""
MESH_METRICS = ("accuracy_cm", "completion_cm", "completion_ratio")
"""Metrics of ``results.json["metrics"]["mesh"]``."""
SECTIONS = {**{p: IMAGE_METRICS for p in PROTOCOLS}, MESH: MESH_METRICS}
"""The sections of ``results.json["metrics"]`` that tables read, with their metrics, in table order."""

CURVE_REQUIRED_COLUMNS = ("Iter", "Dt", "PSNR", "L1")
"""Columns every ``metrics.csv`` starts with (see ``nerfslam.engine.loggers``)."""

_REQUIRED_KEYS = ("run_id", "variant", "sweep_index", "scene", "metrics")


@dataclasses.dataclass
class RunResult:
    """One finished run.

    Attributes:
        run_id: folder name under ``runs/``.
        variant: the row this run belongs to (table rows, legend entries): its sweep variant's label
            and, for a grid over settings other than the scene and the seed, the run's values of
            those (see :func:`method_label`), so that only runs that differ in seed share a table
            cell.
        scene: the scene name (table columns).
        sweep_index: position of the run in the sweep; orders the methods.
        metrics: ``{section: {metric: value}}`` for the protocols the run evaluated and, when its
            mesh was scored, ``mesh`` (see :data:`SECTIONS`); a metric that was not computed (or is
            NaN) is absent.
        ate_rmse_cm: trajectory error after Sim(3) alignment, when the run has one.
        wall_s: wall-clock seconds of the run, when recorded.
        experiment: the experiment's name, when recorded.
        curve: ``{column: (R,) float array}`` from ``metrics.csv`` (NaN where a cell is empty): the
            scheduled evaluations, without the final one when there are others (see
            :func:`scheduled_evaluations`); None when the run has no metrics.csv or it has no rows.
        stale: the last line of the error of a later attempt that failed, when one did: the values
            are this earlier, finished run's, not the current config's.
        tracker_ate_rmse_cm: the tracker's own keyframe ATE, before any refinement by the mapper.
        sim3_scale: the scale of the Sim(3) that aligned the map to ground truth (1 for metric maps).
        views: ``{protocol: views scored}``.
        mode: ``trainer.mode`` of the run (offline, interleaved, concurrent), when recorded.
        timing: the run's ``results.json["timing"]`` block (see :func:`nerfslam.engine.trainer.timing`).
    """

    run_id: str
    variant: str
    scene: str
    sweep_index: int
    metrics: dict[str, dict[str, float]]
    ate_rmse_cm: float | None
    wall_s: float | None
    experiment: str | None
    curve: dict[str, np.ndarray] | None
    stale: str | None = None
    tracker_ate_rmse_cm: float | None = None
    sim3_scale: float | None = None
    views: dict[str, int] = dataclasses.field(default_factory=dict)
    mode: str | None = None
    timing: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class FailedRun:
    """A run that ended with an error: its id and the last line of ``error.txt``."""

    run_id: str
    message: str


@dataclasses.dataclass
class Sweep:
    """All run folders of one experiment: finished runs in sweep order, failed and unfinished ids."""

    runs: list[RunResult]
    failed: list[FailedRun]
    unfinished: list[str]

    @property
    def experiment(self) -> str | None:
        """Name of the experiment, from the first finished run that records it."""
        return next((r.experiment for r in self.runs if r.experiment), None)


def _number(value: Any) -> float | None:
    """A finite-or-infinite float, or None for missing / NaN / non-numeric values."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return None if math.isnan(value) else float(value)


def _last_error_line(path: Path) -> str:
    lines = [line.strip() for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1] if lines else "(empty error.txt)"


def read_curve(path: Path) -> dict[str, np.ndarray] | None:
    """Columns of a ``metrics.csv`` as float arrays ``(R,)``; None when the file has no data rows.

    Empty or unparsable cells (a row cut short when a run was killed) become NaN; rows without an
    ``Iter`` are dropped.

    Raises:
        ValueError: the header lacks one of ``Iter, Dt, PSNR, L1`` (names the file and the column).
    """
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        missing = [c for c in CURVE_REQUIRED_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{path}: metrics.csv lacks column(s) {', '.join(missing)} (header: {header})")
        rows = list(reader)

    def cell(text: str | None) -> float:
        try:
            return float(text)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return math.nan

    columns = {name: np.array([cell(row.get(name)) for row in rows], dtype=np.float64) for name in header}
    keep = np.isfinite(columns["Iter"])
    if not keep.any():
        return None
    return {name: values[keep] for name, values in columns.items()}


def scheduled_evaluations(curve: dict[str, np.ndarray] | None) -> dict[str, np.ndarray] | None:
    """A finished run's curve without its last row, the final evaluation, when rows come before it.

    The Trainer writes the final evaluation last, on ``eval.max_views`` views, while the scheduled
    ones score ``eval.schedule_views``: drawn on one line, the change of view set would pass for a
    jump in quality at the end.  The final numbers are the tables' (``results.json``).
    """
    if curve is None or len(curve["Iter"]) < 2:
        return curve
    return {name: values[:-1] for name, values in curve.items()}


def _read_results(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    for key in _REQUIRED_KEYS:
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r}")
    if not isinstance(data["metrics"], dict):
        raise ValueError(f"{path}: 'metrics' must be an object, got {type(data['metrics']).__name__}")
    return data


SCENE_KEYS = ("dataset.scene", "dataset.path", "dataset.root", "dataset.name")
"""Grid keys that choose the sequence, whose name is a table's column."""


def method_label(variant: str, grid: dict[str, Any] | None) -> str:
    """``variant`` followed by the run's grid values that make it another method: every grid key but
    the seed (runs of several seeds are averaged) and those that choose the scene (a table's
    columns, :data:`SCENE_KEYS`); ``dataset.frames`` or ``dataset.width`` make rows, as they do not
    change a scene's name.  E.g. ``"tsdf (mapper.voxels=32)"``; the label alone without such a grid."""
    settings = [f"{key}={value}" for key, value in (grid or {}).items() if key != "seed" and key not in SCENE_KEYS]
    return f"{variant} ({', '.join(settings)})" if settings else variant


def _run_result(run_dir: Path, data: dict[str, Any]) -> RunResult:
    metrics: dict[str, dict[str, float]] = {}
    for section, keys in SECTIONS.items():
        block = data["metrics"].get(section)
        if isinstance(block, dict):
            values = {m: v for m in keys if (v := _number(block.get(m))) is not None}
            if values:
                metrics[section] = values
    timing = data.get("timing") or {}
    curve_path = run_dir / "metrics.csv"
    failed_attempt = run_dir / FAILED_ATTEMPT / "error.txt"
    return RunResult(
        run_id=str(data["run_id"]),
        variant=method_label(str(data["variant"]), data.get("grid") if isinstance(data.get("grid"), dict) else None),
        scene=str(data["scene"]),
        sweep_index=int(data["sweep_index"]),
        metrics=metrics,
        ate_rmse_cm=_number(data["metrics"].get("ate_rmse_cm")),
        wall_s=_number(timing.get("wall_s")),
        experiment=data.get("experiment"),
        curve=scheduled_evaluations(read_curve(curve_path)) if curve_path.is_file() else None,
        stale=_last_error_line(failed_attempt) if failed_attempt.is_file() else None,
        tracker_ate_rmse_cm=_number(data["metrics"].get("tracker_ate_rmse_cm")),
        sim3_scale=_number(data["metrics"].get("sim3_scale")),
        views={p: len(b.get("frames") or []) for p in PROTOCOLS if isinstance(b := data["metrics"].get(p), dict)},
        mode=data.get("mode"),
        timing=timing if isinstance(timing, dict) else {},
    )


def collect_runs(exp_dir: Path) -> Sweep:
    """Read every ``exp_dir/runs/*/`` folder.

    Raises:
        FileNotFoundError: ``exp_dir/runs`` does not exist.
        ValueError: a results.json or metrics.csv is malformed (the message names the file).
    """
    runs_dir = Path(exp_dir) / "runs"
    if not runs_dir.is_dir():
        raise FileNotFoundError(f"no run folders: {runs_dir} does not exist")
    runs, failed, unfinished = [], [], []
    folders = sorted(p for p in runs_dir.iterdir() if p.is_dir())
    # An attempt in progress (or killed) with no folder of its own yet: ".<run_id>.partial".
    attempts = {p.name[1:].removesuffix(".partial") for p in folders if p.name.startswith(".") and p.name.endswith(".partial")}
    unfinished += sorted(attempts - {p.name for p in folders})
    for run_dir in (p for p in folders if not p.name.startswith(".")):
        results_path, error_path = run_dir / "results.json", run_dir / "error.txt"
        data = _read_results(results_path) if results_path.is_file() else None
        if data is not None and data.get("status", "ok") == "ok":
            runs.append(_run_result(run_dir, data))
        elif error_path.is_file():
            failed.append(FailedRun(run_dir.name, _last_error_line(error_path)))
        elif data is not None:
            failed.append(FailedRun(run_dir.name, f"status {data.get('status')!r} in results.json"))
        else:
            unfinished.append(run_dir.name)
    runs.sort(key=lambda r: (r.sweep_index, r.run_id))
    return Sweep(runs, failed, unfinished)
