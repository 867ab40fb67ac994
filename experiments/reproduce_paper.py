"""Regenerate the paper's tables and figures on the synthetic benchmark with one command.

    python experiments/reproduce_paper.py                      # full budgets, into results/
    python experiments/reproduce_paper.py --quick --out /tmp/q # minutes on a laptop CPU
    python experiments/reproduce_paper.py --only ablation_depth --set trainer.max_time_s=30

Each experiment of :data:`EXPERIMENTS` runs into ``<out>/<name>/`` through
:func:`nerfslam.engine.experiment.run_experiment` (finished runs are skipped, so an interrupted
reproduction resumes; ``--force`` reruns), which also writes its ``table.md/.tex/.csv`` and
``convergence.png/.svg`` (Fig. 7 is ``ablation_depth/convergence.png``).  Then the figures of
:data:`FIGURES` are built into ``<out>/figures/`` from the run folders, each from the first of its
candidate sources that exists; a figure with no source is skipped with a note.  A config file that
does not exist yet is skipped with a note too, and so is an experiment whose dataset folder is absent
(online_tum reads ``../shared/data/tum_fr3_teddy``: run from the repository root).

``--quick`` shrinks every experiment (fewer and smaller frames, seconds of mapping instead of
minutes, one scene of each grid); its numbers are a smoke test of the pipeline, not results.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class PaperExperiment:
    """One experiment config of the paper and the overrides the figures need from it."""

    name: str
    """Experiment name: its output folder ``<out>/<name>/``."""
    config: str
    """Config file, relative to the repository root."""
    makes: str
    """What of the paper it reproduces (printed)."""
    overrides: tuple[str, ...] = ()
    """Dotted overrides for the figures, formatted with the mode's :data:`SNAPSHOT_TIMES`: applied under
    ``--quick`` only, since the config file itself holds the full mode's (so that
    ``nerfslam-exp CONFIG --out results/NAME`` computes the committed runs' hashes and skips them)."""
    quick: tuple[str, ...] = ()
    """Overrides of ``--quick`` for this experiment (sizes and budgets; after the formatted ``overrides``)."""


SNAPSHOT_TIMES = {"full": {"fig5_s": 60, "fig6_s": 120}, "quick": {"fig5_s": 2, "fig6_s": 4}}
"""Mapping seconds at which Fig. 5 and Fig. 6 show the renders (the paper: 60 s and 120 s)."""

QUICK_EVAL = ("eval.max_views=1", "eval.mesh_resolution=64")
"""Every experiment under ``--quick``: one view per protocol, a coarse mesh (rendering is most of a
quick run)."""

QUICK_SYNTHETIC = ("dataset.frames=32", "dataset.width=160", "dataset.height=120", "dataset.supersample=1",
                   *QUICK_EVAL)
"""A synthetic experiment under ``--quick``: a short, small sequence (the dense BA tracker's grid is
80x60 there, as at 320x240: ``tracker.ba_min_width``)."""

QUICK_TUM = ("dataset.stop=32", *QUICK_EVAL)
"""The TUM clip under ``--quick``: its first 32 frames at the config's 320x240 (at 160x120 the slow
start of the clip makes no keyframe in 60 frames)."""

QUICK_NERF = ("trainer.max_time_s=4", "trainer.eval_every_s=2", "eval.schedule_views=1")
"""``--quick`` budgets of the NeRF experiments: 4 s of mapping (the fusion ones are step-limited)."""

EXPERIMENTS = (
    PaperExperiment(
        "table_synthetic", "conf/table_synthetic.yaml",
        "Table 1: Depth L1 and PSNR per scene for TSDF-Fusion, sigma-Fusion, NeRF without depth and ours; "
        "Fig. 1",
        overrides=("log.save_keyframes=true", "log.snapshot_times_s=[{fig5_s}]"), quick=QUICK_SYNTHETIC + QUICK_NERF),
    PaperExperiment(
        "table_fusion", "conf/table_fusion.yaml",
        "Table 1's fusion baselines (TSDF-Fusion vs sigma-Fusion) on the oracle's noisy depth",
        overrides=("log.save_keyframes=true",), quick=QUICK_SYNTHETIC),
    PaperExperiment(
        "ablation_pose", "conf/ablation_pose.yaml",
        "Fig. 5: renders after 60 s with ground-truth / noisy poses and ground-truth / no depth, and ours",
        overrides=("log.snapshot_times_s=[{fig5_s}]",), quick=QUICK_SYNTHETIC + QUICK_NERF),
    PaperExperiment(
        "ablation_depth", "conf/ablation_depth.yaml",
        "Fig. 6 (raw vs weighted depth after 120 s) and Fig. 7 (convergence: no / raw / weighted depth)",
        overrides=("log.save_keyframes=true", "log.snapshot_times_s=[{fig6_s}]"), quick=QUICK_SYNTHETIC + QUICK_NERF),
    PaperExperiment(
        "ablation_depth_oracle", "conf/ablation_depth_oracle.yaml",
        "Fig. 7 on ground-truth poses with the oracle's noisy depth and variances (a controlled ablation)",
        overrides=("log.save_keyframes=true", "log.snapshot_times_s=[{fig6_s}]"), quick=QUICK_SYNTHETIC + QUICK_NERF),
    PaperExperiment(
        "online", "conf/online.yaml",
        "Sec. 3.3: offline against concurrent tracking and mapping on two synthetic scenes",
        quick=QUICK_SYNTHETIC + QUICK_NERF),
    PaperExperiment(
        "online_tum", "conf/online_tum.yaml",
        "Sec. 3.3 on real video: offline, concurrent and real-time concurrent runs on the shared TUM clip",
        quick=QUICK_TUM + QUICK_NERF),
)

Source = tuple[str, str]
"""``(experiment name, variant label)``; the run of the first grid point (first scene) is used."""


@dataclasses.dataclass(frozen=True)
class PaperFigure:
    """A figure and where its runs come from."""

    stem: str
    """File name under ``<out>/figures/`` without suffix."""
    title: str
    sources: tuple[tuple[Source, ...], ...]
    """Alternative source lists, best first: the figure uses the first list whose runs all exist."""
    build: Callable[[list[Path], Path, dict], list[Path]]
    """``build(run_dirs, out_stem, snapshot_times)`` writes the figure and returns its files."""
    extra: tuple[Source, ...] = ()
    """Runs appended when present (e.g. 'ours' beside the ablation variants)."""


def _fig1(runs: list[Path], stem: Path, times: dict) -> list[Path]:
    from nerfslam.viz.figures import overview_figure

    return overview_figure(runs[0], stem)


def _fig5(runs: list[Path], stem: Path, times: dict) -> list[Path]:
    from nerfslam.viz.figures import render_grid_figure

    return render_grid_figure(runs, stem, time_s=times["fig5_s"])


def _fig6(runs: list[Path], stem: Path, times: dict) -> list[Path]:
    from nerfslam.viz.figures import depth_weighting_figure

    return depth_weighting_figure(runs[0], runs[1], stem, time_s=times["fig6_s"])


def _calibration(runs: list[Path], stem: Path, times: dict) -> list[Path]:
    from nerfslam.viz.figures import depth_calibration_figure

    return depth_calibration_figure(runs, stem)


FIGURES = (
    PaperFigure("fig1_overview", "Fig. 1: input, depth uncertainty, thresholded point cloud, NeRF render",
                sources=((("table_synthetic", "ours"),), (("ablation_depth", "weighted depth"),),
                         (("table_fusion", "sigma-Fusion"),)), build=_fig1),
    PaperFigure("fig5_pose_depth_ablation", "Fig. 5: renders after 60 s, pose and depth variants",
                sources=((("ablation_pose", "gt pose + gt depth"), ("ablation_pose", "gt pose + no depth"),
                          ("ablation_pose", "noisy pose + no depth"), ("ablation_pose", "noisy pose + gt depth")),),
                extra=(("ablation_pose", "ours"),), build=_fig5),
    PaperFigure("fig6_depth_weighting", "Fig. 6: raw vs weighted depth after 120 s, point cloud before/after thresholding",
                sources=((("ablation_depth", "raw depth"), ("ablation_depth", "weighted depth")),), build=_fig6),
    PaperFigure("depth_calibration", "Depth error against predicted sigma (tracker's last window)",
                sources=((("table_synthetic", "ours"), ("ablation_depth", "weighted depth")),
                         (("table_synthetic", "ours"),), (("ablation_depth", "weighted depth"),),
                         (("table_fusion", "sigma-Fusion"),)), build=_calibration),
)


def overrides_for(spec: PaperExperiment, quick: bool, extra: list[str]) -> list[str]:
    """The dotted overrides of ``spec`` in this mode, then the command line's ``--set`` ones."""
    chosen = [*(o.format(**SNAPSHOT_TIMES["quick"]) for o in spec.overrides), *spec.quick] if quick else []
    return chosen + list(extra)


def missing_data(experiment) -> str | None:
    """The first dataset folder a run of ``experiment`` names that does not exist (relative paths from
    the working directory, as the loaders read them), or None; the synthetic scenes need none."""
    for run in experiment.runs:
        path = run.config.dataset.path
        if path and not Path(path).expanduser().is_dir():
            return path
    return None


def first_grid_point(experiment) -> list[str]:
    """Run ids of the runs at the first value of every grid key (one scene per variant)."""
    first = dict(experiment.runs[0].grid)
    return [r.run_id for r in experiment.runs if r.grid == first]


def run_dir_of(experiments: dict, out: Path, source: Source) -> Path | None:
    """The finished run folder of ``source``, or None when its experiment or run is absent."""
    name, label = source
    experiment = experiments.get(name)
    if experiment is None:
        return None
    matches = [r for r in experiment.runs if r.label.lower() == label.lower()]
    if not matches:
        labels = ", ".join(repr(r.label) for r in experiment.runs)
        print(f"  note: {name} has no variant {label!r} (variants: {labels})")
        return None
    run_dir = out / name / "runs" / matches[0].run_id
    return run_dir if (run_dir / "results.json").is_file() else None


def build_figures(experiments: dict, out: Path, quick: bool) -> tuple[list[Path], list[str]]:
    """Build every figure whose runs exist; returns the files written and the notes on skipped ones."""
    times = SNAPSHOT_TIMES["quick" if quick else "full"]
    written, notes = [], []
    for figure in FIGURES:
        for sources in figure.sources:
            runs = [run_dir_of(experiments, out, s) for s in sources]
            if all(r is not None for r in runs):
                break
        else:
            wanted = " or ".join("(" + ", ".join(f"{e}: {v!r}" for e, v in s) + ")" for s in figure.sources)
            notes.append(f"skipped {figure.stem} ({figure.title}): needs finished runs of {wanted}")
            print(f"  {notes[-1]}")
            continue
        runs += [r for r in (run_dir_of(experiments, out, s) for s in figure.extra) if r is not None]
        try:
            files = figure.build(runs, out / "figures" / figure.stem, times)
        except (FileNotFoundError, ValueError) as err:
            notes.append(f"FAILED {figure.stem} ({figure.title}): {err}")
            print(f"  {notes[-1]}")
            continue
        used = ", ".join(str(r.relative_to(out)) for r in runs)
        print(f"  wrote {', '.join(str(f) for f in files)} from {used}")
        written += files
    return written, notes


def _indented(report: bool) -> Callable[[str], None]:
    """``run_experiment``'s echo, indented; the report's ``wrote ...`` lines only when ``report``
    (the report is rewritten after every run, but listed once)."""

    def echo(text: str) -> None:
        if report or not text.startswith("wrote "):
            print(f"  {text}")

    return echo


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small frames, seconds of mapping, one scene per grid")
    p.add_argument("--out", type=Path, help="output folder (default results/, or results_quick/ with --quick)")
    p.add_argument("--only", action="append", default=[], metavar="NAME",
                   help=f"run only this experiment (repeatable): {', '.join(e.name for e in EXPERIMENTS)}")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="dotted override applied to every run, after the mode's (repeatable)")
    p.add_argument("--jobs", type=int, help="runs in parallel, each in its own process on its share of the cores "
                   "(0: in this process); default 1, and under --quick one per core: quick runs "
                   "are smoke tests, while a full run budgeted in seconds of mapping must not share its cores")
    p.add_argument("--force", action="store_true", help="rerun finished runs")
    p.add_argument("--no-figures", action="store_true", help="run the experiments only")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))
    from nerfslam.config import load_experiment
    from nerfslam.engine.experiment import run_experiment
    from nerfslam.engine.launchers import available_cores
    from nerfslam.engine.shared_tracking import grouped

    args = parse_args(argv)
    if args.jobs is None:
        args.jobs = available_cores() if args.quick else 1
    known = {e.name for e in EXPERIMENTS}
    unknown = [n for n in args.only if n not in known]
    if unknown:
        print(f"--only {unknown[0]}: unknown experiment; choose from {', '.join(sorted(known))}", file=sys.stderr)
        return 2
    out = args.out or REPO / ("results_quick" if args.quick else "results")
    chosen = [e for e in EXPERIMENTS if not args.only or e.name in args.only]
    experiments, failed = {}, []
    start = time.perf_counter()
    for n, spec in enumerate(chosen, start=1):
        config = REPO / spec.config
        print(f"[{n}/{len(chosen)}] {spec.name}: {spec.makes}")
        if not config.is_file():
            print(f"  skipped: {config} does not exist")
            continue
        overrides = overrides_for(spec, args.quick, args.overrides)
        experiment = load_experiment(config, overrides)
        absent = missing_data(experiment)
        if absent:
            print(f"  skipped: its dataset folder {absent} does not exist (run from the repository root, "
                  "with ../shared/data beside it)")
            continue
        # Runs that share their tracking one after the other: the first records it, the others replay it.
        run_ids = first_grid_point(experiment) if args.quick else [r.run_id for r in grouped(experiment.runs)]
        print(f"  {config.relative_to(REPO)} {' '.join(overrides)}")
        # One run at a time when runs go one after the other, so that each one's end is reported.
        batches = [[run_id] for run_id in run_ids] if args.jobs <= 1 else [run_ids]
        for b, batch in enumerate(batches, start=1):
            began = time.perf_counter()
            outcomes = run_experiment(experiment, out / spec.name, batch, args.jobs, args.force,
                                      echo=_indented(report=b == len(batches)))
            status = ", ".join("ok" if o.ok and o.message != "skipped" else o.message or "failed" for o in outcomes)
            print(f"  [{spec.name} {b}/{len(batches)}] {', '.join(batch)}: {status} ({time.perf_counter() - began:.0f} s)")
            failed += [f"{spec.name}/{o.run_id}" for o in outcomes if not o.ok]
        experiments[spec.name] = experiment
    if not args.no_figures:
        print("figures:")
        # Runs of experiments not chosen this time but finished earlier still feed the figures.
        for spec in EXPERIMENTS:
            config = REPO / spec.config
            if spec.name not in experiments and config.is_file() and (out / spec.name / "runs").is_dir():
                experiments[spec.name] = load_experiment(config, overrides_for(spec, args.quick, args.overrides))
        _, notes = build_figures(experiments, out, args.quick)
        failed += [n.split()[1] for n in notes if n.startswith("FAILED")]
    print(f"done in {time.perf_counter() - start:.0f} s; results in {out}")
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
