"""Convergence plot in the style of the paper's Fig. 7: PSNR and Depth L1 against mapping iterations,
with mapping time on a secondary axis, one line per variant.

Each variant's line is the mean over its runs (scenes, seeds) at matched iterations. Runs evaluated
at different iterations (time-based schedules) are linearly interpolated onto the union of their
evaluation iterations within the range all of them cover. The time axis maps iterations to the mean
mapping time ``Dt`` over all runs, so it is exact when variants run at the same speed and an average
otherwise (the axis label says so).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Callable

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from nerfslam.atomic import atomic_write
from nerfslam.report.collect import RunResult

# metrics.csv columns (written by nerfslam.engine.loggers): train-view and held-out PSNR / L1.
PANELS = (
    ("PSNR [dB]", "PSNR", "HeldOut_PSNR"),
    ("Depth L1 [cm]", "L1", "HeldOut_L1"),
)
_TRAIN_STYLE = {"linestyle": "-", "marker": "o"}
_HELD_OUT_STYLE = {"linestyle": "--", "marker": "s", "markerfacecolor": "white"}


def mean_curve(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """Mean of several ``(iters (R,), values (R,))`` curves at matched iterations.

    NaN values are dropped first; curves are interpolated onto the union of their iterations inside
    the range common to all of them. Returns ``(iters (M,), mean (M,))``, or None when no curve has a
    value or the ranges do not overlap.
    """
    clean = []
    for iters, values in curves:
        ok = np.isfinite(iters) & np.isfinite(values)
        if ok.any():
            order = np.argsort(iters[ok], kind="stable")
            clean.append((iters[ok][order], values[ok][order]))
    if not clean:
        return None
    lo, hi = max(c[0][0] for c in clean), min(c[0][-1] for c in clean)
    grid = np.unique(np.concatenate([c[0] for c in clean]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if grid.size == 0:
        return None
    return grid, np.mean([np.interp(grid, it, v) for it, v in clean], axis=0)


def _linear_map(x: np.ndarray, y: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Piecewise-linear ``x -> y`` through increasing points, extended linearly beyond both ends."""
    slope_lo = (y[1] - y[0]) / (x[1] - x[0])
    slope_hi = (y[-1] - y[-2]) / (x[-1] - x[-2])

    def f(v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=np.float64)
        inside = np.interp(v, x, y)
        return np.where(v < x[0], y[0] + (v - x[0]) * slope_lo, np.where(v > x[-1], y[-1] + (v - x[-1]) * slope_hi, inside))

    return f


def _time_axis(runs: list[RunResult]) -> tuple[Callable, Callable] | None:
    """``(iter -> seconds, seconds -> iter)`` from the mean Dt over all runs, anchored at (0, 0)."""
    mean = mean_curve([(r.curve["Iter"], r.curve["Dt"]) for r in runs if r.curve is not None])
    if mean is None:
        return None
    iters, dt = np.concatenate([[0.0], mean[0]]), np.concatenate([[0.0], np.maximum.accumulate(mean[1])])
    # Both directions need strictly increasing points: keep the points where both grow.
    keep = np.concatenate([[True], (np.diff(iters) > 0) & (np.diff(dt) > 0)])
    iters, dt = iters[keep], dt[keep]
    if iters.size < 2:
        return None
    return _linear_map(iters, dt), _linear_map(dt, iters)


def convergence_figure(runs: list[RunResult], title: str | None = None) -> Figure:
    """Two panels (PSNR, Depth L1) against iterations; solid train views, dashed held-out views.

    ``runs`` in sweep order, each with a ``curve``; variants are coloured and ordered as they appear.
    """
    variants = list(dict.fromkeys(r.variant for r in runs))
    colors = matplotlib.colormaps["tab10"].colors
    fig = Figure(figsize=(11, 4.6), dpi=150, layout="constrained")
    axes = fig.subplots(1, 2)
    time_axis = _time_axis(runs)
    any_held_out = False
    for ax, (ylabel, train_col, held_col) in zip(axes, PANELS):
        last_iter = 0.0
        for i, variant in enumerate(variants):
            mine = [r.curve for r in runs if r.variant == variant and r.curve is not None]
            for column, style in ((train_col, _TRAIN_STYLE), (held_col, _HELD_OUT_STYLE)):
                mean = mean_curve([(c["Iter"], c[column]) for c in mine if column in c])
                if mean is None:
                    continue
                any_held_out |= column == held_col
                # Markers only where points are few enough to tell apart (and a lone point is visible).
                marker_style = style if mean[0].size <= 25 else {**style, "marker": None}
                ax.plot(*mean, color=colors[i % len(colors)], linewidth=1.8, markersize=5, **marker_style)
                last_iter = max(last_iter, float(np.nanmax(mean[0])))
        # Iterations from 0, so that a short run's one or two evaluations sit where they happened
        # rather than alone in the middle of an axis autoscaled around them.
        ax.set_xlim(0, 1.08 * last_iter if last_iter > 0 else 1)
        ax.margins(y=0.15)
        ax.set_xlabel("Iter [-]")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if time_axis is not None:
            top = ax.secondary_xaxis("top", functions=time_axis)
            top.set_xlabel("mapping time Δt [s] (mean over runs)")
    handles = [Line2D([], [], color=colors[i % len(colors)], linewidth=2, label=v) for i, v in enumerate(variants)]
    if any_held_out:
        handles += [Line2D([], [], color="0.3", label="train views", **_TRAIN_STYLE),
                    Line2D([], [], color="0.3", label="held-out views", **_HELD_OUT_STYLE)]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 6), frameon=False)
    protocol = "" if any_held_out else " on train views"
    heading = f"Convergence{protocol} (mean over scenes and seeds)"
    fig.suptitle(f"{title}: {heading[0].lower()}{heading[1:]}" if title else heading)
    return fig


def write_convergence_plots(runs: list[RunResult], out_dir: Path, title: str | None = None) -> list[Path]:
    """Write ``convergence.png`` and ``convergence.svg`` into ``out_dir``; returns the written paths.

    Writes nothing (returns ``[]``) when no run has rows in its ``metrics.csv``.
    """
    with_curves = [r for r in runs if r.curve is not None]
    if not with_curves:
        return []
    fig = convergence_figure(with_curves, title)
    written = []
    # Fixed SVG metadata and ids so that the same results give byte-identical files.
    with matplotlib.rc_context({"svg.hashsalt": "nerfslam"}):
        for fmt, metadata in (("png", {"Software": None}), ("svg", {"Date": None})):
            buffer = io.BytesIO()
            fig.savefig(buffer, format=fmt, metadata=metadata)
            written.append(atomic_write(Path(out_dir) / f"convergence.{fmt}", buffer.getvalue()))
    return written
