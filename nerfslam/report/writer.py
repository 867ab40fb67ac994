"""Rebuild an experiment's report from its run folders."""

from __future__ import annotations

import logging
from pathlib import Path

from nerfslam.atomic import atomic_write
from nerfslam.report.collect import collect_runs
from nerfslam.report.plots import write_convergence_plots
from nerfslam.report.tables import build_tables, to_csv, to_latex, to_markdown

log = logging.getLogger(__name__)


def write_report(exp_dir: Path) -> list[Path]:
    """Write ``table.md``, ``table.tex``, ``table.csv``, ``convergence.png`` and ``convergence.svg``.

    Reads ``exp_dir/runs/*/results.json`` and ``metrics.csv``. ``table.md`` is always written (it also
    lists failed and unfinished runs); the LaTeX and CSV tables need at least one finished run, the
    plots at least one metrics.csv row. Every file is written atomically.

    Returns:
        The paths written.
    """
    exp_dir = Path(exp_dir)
    sweep = collect_runs(exp_dir)
    tables = build_tables(sweep.runs)
    written = [atomic_write(exp_dir / "table.md", to_markdown(tables, sweep))]
    if sweep.runs:
        written.append(atomic_write(exp_dir / "table.tex", to_latex(tables, sweep.experiment or exp_dir.name)))
        written.append(atomic_write(exp_dir / "table.csv", to_csv(sweep.runs)))
    written += write_convergence_plots(sweep.runs, exp_dir, title=sweep.experiment)
    log.info("report of %s: %d finished, %d failed, %d unfinished runs; wrote %s", exp_dir,
             len(sweep.runs), len(sweep.failed), len(sweep.unfinished), ", ".join(p.name for p in written))
    return written
