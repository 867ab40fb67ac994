"""The paper's figures, built from run folders (see :mod:`nerfslam.viz.run_files` for what each
reads and the ``log.*`` settings that make a run write it).

- :func:`overview_figure` (Fig. 1): input keyframe, its depth uncertainty, the window's point cloud
  thresholded by uncertainty, the map rendered from the same pose, and the map's mesh.
- :func:`render_grid_figure` (Fig. 5): renders of several runs after the same mapping time.
- :func:`depth_weighting_figure` (Fig. 6): raw vs weighted depth renders, and the tracker's point
  cloud before and after thresholding.
- :func:`depth_calibration_figure`: depth error against predicted sigma.

Fig. 7 is ``convergence.png`` of :mod:`nerfslam.report`.  Image figures are written as PNG, plots
as PNG and SVG, each atomically; a missing input raises an error naming the file.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import matplotlib.ticker
import numpy as np
import torch
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure

from nerfslam.atomic import atomic_write
from nerfslam.data.images import resize_depth, resize_rgb
from nerfslam.eval.metrics import depth_l1_cm, psnr
from nerfslam.eval.tracker_depth import calibration_bins
from nerfslam.mesh.view import render_image, run_scene
from nerfslam.viz.point_cloud import point_cloud_image
from nerfslam.viz.run_files import (
    Snapshot, map_unit, open_sequence, read_keyframe_render, read_keyframes, read_snapshot, run_label,
)
from nerfslam.viz.uncertainty import GAUSSIAN_ONE_SIGMA, depth_errors, depth_sigma, window_points

PAPER_MAX_SIGMA = 1.0
"""The paper's visualisation threshold on the depth standard deviation (sigma_d <= 1.0)."""
DEPTH_COLORMAP = "turbo"
SIGMA_COLORMAP = "viridis"
CLOUD_SIZE = (800, 600)
"""Pixels of the point-cloud renders."""

RunRef = Path | str | tuple[str, Path | str]
"""A run folder, or ``(label, run folder)`` to override its results.json label."""


def save_figure(fig: Figure, stem: Path, formats: Sequence[str] = ("png",)) -> list[Path]:
    """Write ``fig`` as ``stem.<fmt>`` for each format, atomically, with fixed metadata (same input,
    same bytes); creates the folder.  Returns the paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = []
    with matplotlib.rc_context({"svg.hashsalt": "nerfslam"}):
        for fmt in formats:
            buffer = io.BytesIO()
            fig.savefig(buffer, format=fmt, metadata={"Software": None} if fmt == "png" else {"Date": None})
            written.append(atomic_write(stem.with_name(f"{stem.name}.{fmt}"), buffer.getvalue()))
    return written


def _resolve(run: RunRef) -> tuple[str, Path]:
    if isinstance(run, tuple):
        return run[0], Path(run[1])
    return run_label(Path(run)), Path(run)


def _image_axis(ax, image: np.ndarray, title: str) -> None:
    ax.imshow(np.clip(image, 0, 1), interpolation="nearest")
    ax.set_title(title, fontsize=10)
    ax.set_axis_off()


def _depth_axis(ax, depth: np.ndarray, norm: Normalize, title: str):
    cmap = matplotlib.colormaps[DEPTH_COLORMAP].with_extremes(bad="black")
    shown = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    mappable = ax.imshow(shown, cmap=cmap, norm=norm, interpolation="nearest")
    ax.set_title(title, fontsize=10)
    ax.set_axis_off()
    return mappable


def _depth_norm(*depths: np.ndarray) -> Normalize:
    """One depth colour scale for several maps: 2nd-98th percentile of their valid values."""
    valid = np.concatenate([d[np.isfinite(d) & (d > 0)] for d in depths])
    if valid.size == 0:
        raise ValueError("no valid depth to set a colour scale from")
    lo, hi = np.percentile(valid, [2, 98])
    return Normalize(float(lo), float(max(hi, lo + 1e-3)))


def _ground_truth_view(run_dir: Path, frame: int, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth ``rgb (H, W, 3)`` and ``depth (H, W)`` of ``frame`` at ``shape``, from the run's dataset."""
    view = open_sequence(run_dir)[frame]
    h, w = shape
    depth = view.depth if view.depth is not None else np.zeros(view.rgb.shape[:2], np.float32)
    return resize_rgb(view.rgb, w, h), resize_depth(depth, w, h)


def _scores(snapshot: Snapshot, gt_rgb: np.ndarray, gt_depth: np.ndarray) -> str:
    """``PSNR .. dB, L1 .. cm`` of a snapshot against ground truth (L1 only with ground-truth depth)."""
    text = f"PSNR {psnr(torch.from_numpy(snapshot.rgb), torch.from_numpy(gt_rgb)):.1f} dB"
    if (gt_depth > 0).any():
        text += f", L1 {depth_l1_cm(torch.from_numpy(snapshot.depth), torch.from_numpy(gt_depth)):.1f} cm"
    return text


def _cloud_panel(ax, points: np.ndarray, colours: np.ndarray, cameras: np.ndarray, focus: np.ndarray,
                 title: str) -> None:
    if len(points) == 0:
        raise ValueError(f"point cloud '{title}' is empty: nothing to show")
    image = point_cloud_image(points, colours, cameras, CLOUD_SIZE, point_size=2.0, view="behind_cameras", focus=focus)
    _image_axis(ax, image.astype(np.float32) / 255.0, title)


def _robust_focus(points: np.ndarray) -> np.ndarray:
    """The points inside the 1st-99th percentile box: what a view should frame (outliers may fall outside)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    return points[inside] if inside.any() else points


def overview_figure(run_dir: Path, out_stem: Path, frame: int | None = None,
                    max_sigma: float = PAPER_MAX_SIGMA, cloud_stride: int = 1) -> list[Path]:
    """Fig. 1: input keyframe, predicted depth sigma, thresholded point cloud of the window, map
    render, and the map's mesh with the keyframe cameras (the view of ``nerfslam-exp show``).

    Reads ``keyframes.npz``, ``renders/final_keyframe<frame>.npz`` and ``mesh_world.ply`` (exported
    first when missing, see :mod:`nerfslam.mesh.export`).

    Args:
        run_dir: a run made with ``log.save_keyframes: true`` and a tracker that gives depth.
        out_stem: output path without suffix; writes ``<out_stem>.png``.
        frame: the keyframe shown (sequence index); default the newest of the window, the only one
            whose render a run writes.
        max_sigma: keep points with predicted sigma at most this (map units).
        cloud_stride: back-project every n-th pixel per axis.
    """
    run_dir = Path(run_dir)
    window = read_keyframes(run_dir)
    window.require_depth()
    k = window.index_of(frame) if frame is not None else len(window.frame_ids) - 1
    frame_id = int(window.frame_ids[k])
    render_rgb, _ = read_keyframe_render(run_dir, frame_id)
    unit = map_unit(run_dir)
    sigma = depth_sigma(window)
    all_points, _ = window_points(window, stride=cloud_stride)
    points, colours = window_points(window, max_sigma, stride=cloud_stride)
    if len(points) == 0:
        raise ValueError(f"{window.path}: no pixel has sigma_d <= {max_sigma:g} {unit}; nothing to show")

    scene = run_scene(run_dir)
    fig = Figure(figsize=(21, 3.9), dpi=150, layout="constrained")
    axes = fig.subplots(1, 5, width_ratios=[1, 1.15, 1.1, 1, 1.1])
    _image_axis(axes[0], window.images[k], f"input keyframe (frame {frame_id})")
    shown = sigma[k][np.isfinite(sigma[k]) & (sigma[k] > 0)]
    if shown.size == 0:
        raise ValueError(f"{window.path}: keyframe {frame_id} has no valid depth sigma")
    lo, hi = np.percentile(shown, [1, 99])
    cmap = matplotlib.colormaps[SIGMA_COLORMAP].with_extremes(bad="0.6")
    mappable = axes[1].imshow(sigma[k], cmap=cmap, norm=LogNorm(float(lo), float(max(hi, lo * 1.01))),
                              interpolation="nearest")
    axes[1].set_title("depth uncertainty σ_d (grey: no depth)", fontsize=10)
    axes[1].set_axis_off()
    bar = fig.colorbar(mappable, ax=axes[1], fraction=0.05, pad=0.02)
    bar.set_label(f"σ_d [{unit}]")
    if lo <= max_sigma <= hi:
        bar.ax.axhline(max_sigma, color="red", linewidth=1.5)
        bar.set_label(f"σ_d [{unit}] (red: threshold {max_sigma:g})")
    kept = 100.0 * len(points) / max(len(all_points), 1)
    _cloud_panel(axes[2], points, colours, window.poses, _robust_focus(points),
                 f"window point cloud, σ_d ≤ {max_sigma:g} {unit}\n({len(points):,} points, {kept:.0f}% kept; "
                 f"{len(window.frame_ids)} keyframes in red)")
    _image_axis(axes[3], render_rgb, f"map rendered from keyframe {frame_id}")
    _image_axis(axes[4], render_image(scene.mesh, scene.lines, scene.view, CLOUD_SIZE).astype(np.float32) / 255.0,
                f"map mesh ({scene.subtitle.split(';')[0]})\nkeyframe cameras in orange")
    fig.suptitle(f"{run_label(run_dir)}: input, uncertainty, thresholded point cloud, map render and mesh")
    return save_figure(fig, out_stem)


def render_grid_figure(runs: Sequence[RunRef], out_stem: Path, time_s: float | None = 60.0,
                       frame: int | None = None, title: str | None = None) -> list[Path]:
    """Fig. 5: ground truth beside each run's render (colour above, depth below) after ``time_s``
    seconds of mapping (None: at the end), all of one view.

    Reads ``renders/t<time>s_frame<frame>.npz`` of each run (``log.snapshot_times_s``) and the
    ground truth from the first run's dataset.  Titles give each render's PSNR and Depth L1.

    Args:
        runs: run folders or ``(label, folder)`` pairs, in panel order.
        out_stem: output path without suffix; writes ``<out_stem>.png``.
        frame: the view (sequence index); default the lowest-numbered render of the first run.
    """
    if not runs:
        raise ValueError("render_grid_figure: no runs given")
    resolved = [_resolve(r) for r in runs]
    first = read_snapshot(resolved[0][1], time_s, frame)
    snapshots = [first] + [read_snapshot(d, time_s, first.frame) for _, d in resolved[1:]]
    gt_rgb, gt_depth = _ground_truth_view(resolved[0][1], first.frame, first.rgb.shape[:2])
    norm = _depth_norm(gt_depth, *[s.depth for s in snapshots])

    columns = len(snapshots) + 1
    fig = Figure(figsize=(3.2 * columns + 0.8, 5.4), dpi=150, layout="constrained")
    axes = fig.subplots(2, columns, squeeze=False)
    _image_axis(axes[0, 0], gt_rgb, f"ground truth (frame {first.frame})")
    mappable = _depth_axis(axes[1, 0], gt_depth, norm, "ground-truth depth")
    for c, ((label, _), snap) in enumerate(zip(resolved, snapshots), start=1):
        _image_axis(axes[0, c], snap.rgb, f"{label}\n{_scores(snap, gt_rgb, gt_depth)}")
        _depth_axis(axes[1, c], snap.depth, norm, f"{label}: depth")
    fig.colorbar(mappable, ax=axes[1, :].tolist(), fraction=0.02, pad=0.01).set_label("depth [m] (black: no hit)")
    when = "at the end of mapping" if time_s is None else f"after {time_s:g} s of mapping"
    fig.suptitle(title or f"Renders {when}, from the ground-truth pose of frame {first.frame}")
    return save_figure(fig, out_stem)


def depth_weighting_figure(raw_run: RunRef, weighted_run: RunRef, out_stem: Path, time_s: float | None = 120.0,
                           frame: int | None = None, max_sigma: float = PAPER_MAX_SIGMA,
                           cloud_stride: int = 1) -> list[Path]:
    """Fig. 6: the tracker's point cloud before (top) and after (bottom) thresholding at ``max_sigma``,
    beside the raw-depth (top) and weighted-depth (bottom) renders, colour and depth, after ``time_s``.

    Reads ``keyframes.npz`` of ``weighted_run`` (both runs share the tracker) and each run's
    ``renders/t<time>s_frame<frame>.npz``.

    Args:
        raw_run, weighted_run: run folders or ``(label, folder)`` pairs.
        out_stem: output path without suffix; writes ``<out_stem>.png``.
        time_s: mapping time of the renders (None: at the end of the run).
        frame: the view (sequence index); default the lowest-numbered render of ``raw_run``.
        max_sigma: threshold of the bottom point cloud (map units).
        cloud_stride: back-project every n-th pixel per axis.
    """
    (raw_label, raw_dir), (weighted_label, weighted_dir) = _resolve(raw_run), _resolve(weighted_run)
    window = read_keyframes(weighted_dir)
    window.require_depth()
    unit = map_unit(weighted_dir)
    raw_snap = read_snapshot(raw_dir, time_s, frame)
    weighted_snap = read_snapshot(weighted_dir, time_s, raw_snap.frame)
    gt_rgb, gt_depth = _ground_truth_view(weighted_dir, raw_snap.frame, raw_snap.rgb.shape[:2])
    all_points, all_colours = window_points(window, stride=cloud_stride)
    points, colours = window_points(window, max_sigma, stride=cloud_stride)
    focus = _robust_focus(points if len(points) else all_points)
    norm = _depth_norm(gt_depth, raw_snap.depth, weighted_snap.depth)

    fig = Figure(figsize=(13.5, 7.2), dpi=150, layout="constrained")
    axes = fig.subplots(2, 3, width_ratios=[1.25, 1, 1])
    _cloud_panel(axes[0, 0], all_points, all_colours, window.poses, focus,
                 f"tracker point cloud, raw ({len(all_points):,} points)")
    kept = 100.0 * len(points) / max(len(all_points), 1)
    _cloud_panel(axes[1, 0], points, colours, window.poses, focus,
                 f"after thresholding σ_d ≤ {max_sigma:g} {unit} ({kept:.0f}% kept)")
    mappable = None
    for row, (label, snap) in enumerate(((raw_label, raw_snap), (weighted_label, weighted_snap))):
        _image_axis(axes[row, 1], snap.rgb, f"{label}\n{_scores(snap, gt_rgb, gt_depth)}")
        mappable = _depth_axis(axes[row, 2], snap.depth, norm, f"{label}: rendered depth")
    fig.colorbar(mappable, ax=axes[:, 2].tolist(), fraction=0.04, pad=0.02).set_label("depth [m] (black: no hit)")
    when = "at the end of mapping" if time_s is None else f"after {time_s:g} s of mapping"
    fig.suptitle(f"Raw vs uncertainty-weighted depth supervision, renders {when} (frame {raw_snap.frame})")
    return save_figure(fig, out_stem)


def calibration_figure(bins_by_label: dict[str, dict[str, np.ndarray]], title: str | None = None) -> Figure:
    """Two panels from :func:`~nerfslam.eval.tracker_depth.calibration_bins` results, one line per label:
    RMS depth error against the RMS predicted sigma (log-log, diagonal = calibrated), and the fraction
    of errors within one sigma (68.3% for a calibrated Gaussian)."""
    if not bins_by_label:
        raise ValueError("calibration_figure: no runs to plot")
    colors = matplotlib.colormaps["tab10"].colors
    fig = Figure(figsize=(10.5, 4.3), dpi=150, layout="constrained")
    left, right = fig.subplots(1, 2)
    extent = []
    for i, (label, bins) in enumerate(bins_by_label.items()):
        color = colors[i % len(colors)]
        left.plot(bins["sigma_rms"] * 100, bins["error_rms"] * 100, "o-", color=color, label=f"{label}: RMS error")
        left.plot(bins["sigma_rms"] * 100, bins["error_median_abs"] * 100, "s--", color=color, markerfacecolor="white",
                  label=f"{label}: median |error|")
        right.plot(bins["sigma_rms"] * 100, bins["within_one_sigma"] * 100, "o-", color=color, label=label)
        extent += [bins["sigma_rms"].min() * 100, bins["sigma_rms"].max() * 100]
    line = np.array([min(extent), max(extent)])
    left.plot(line, line, color="0.4", linestyle=":", label="calibrated (error = σ)")
    left.set_xscale("log")
    left.set_yscale("log")
    left.set_xlabel("predicted σ_d, RMS per bin [cm]")
    left.set_ylabel("depth error [cm]")
    left.legend(fontsize=8)
    right.axhline(GAUSSIAN_ONE_SIGMA * 100, color="0.4", linestyle=":", label="calibrated Gaussian (68.3%)")
    right.set_xscale("log")
    right.set_ylim(0, 100)
    right.set_xlabel("predicted σ_d, RMS per bin [cm]")
    right.set_ylabel("pixels with |error| ≤ σ_d [%]")
    right.legend(fontsize=8)
    plain = matplotlib.ticker.FuncFormatter(lambda value, _: f"{value:g}")
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        for axis in (ax.xaxis, ax.yaxis) if ax is left else (ax.xaxis,):
            axis.set_major_formatter(plain)
            axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    fig.suptitle(title or "Depth uncertainty calibration of the tracker's last window (bins of equal pixel count)")
    return fig


CALIBRATION_COLUMNS = ("label", "run", "bin", "count", "sigma_rms_m", "error_rms_m", "error_median_abs_m",
                       "within_one_sigma")
"""Columns of the calibration table written beside the calibration figure."""


def depth_calibration_figure(runs: Sequence[RunRef], out_stem: Path, bins: int = 10) -> list[Path]:
    """Depth error against predicted sigma for each run's saved window (ground truth from its
    dataset); writes ``<out_stem>.png``, ``.svg`` and the binned values as ``<out_stem>.csv``
    (:data:`CALIBRATION_COLUMNS`, metres), small enough to commit where the runs are not."""
    resolved = [_resolve(r) for r in runs]
    table = {}
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CALIBRATION_COLUMNS)
    for label, run_dir in resolved:
        errors = depth_errors(run_dir)
        table[label] = binned = calibration_bins(errors.sigma, errors.error, bins)
        for b in range(len(binned["count"])):
            values = [binned[k][b] for k in ("sigma_rms", "error_rms", "error_median_abs", "within_one_sigma")]
            writer.writerow([label, run_dir.name, b, int(binned["count"][b]), *(f"{v:.6g}" for v in values)])
    written = save_figure(calibration_figure(table), out_stem, ("png", "svg"))
    return written + [atomic_write(Path(out_stem).with_name(f"{Path(out_stem).name}.csv"), buffer.getvalue())]


def read_calibration_table(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """The per-label bins of a table written by :func:`depth_calibration_figure` (input of
    :func:`calibration_figure`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = set(CALIBRATION_COLUMNS) - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
        rows = list(reader)
    table: dict[str, dict[str, list[float]]] = {}
    for row in rows:
        bins = table.setdefault(row["label"], {k: [] for k in ("count", "sigma_rms", "error_rms", "error_median_abs",
                                                                "within_one_sigma")})
        bins["count"].append(float(row["count"]))
        for key in ("sigma_rms", "error_rms", "error_median_abs"):
            bins[key].append(float(row[f"{key}_m"]))
        bins["within_one_sigma"].append(float(row["within_one_sigma"]))
    return {label: {k: np.asarray(v) for k, v in bins.items()} for label, bins in table.items()}
