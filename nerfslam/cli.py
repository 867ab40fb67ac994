"""``nerfslam-exp``: run an experiment sweep (the default), rebuild a report, or work with data.

    nerfslam-exp conf/ablation_depth.yaml [dotted.overrides ...] [--out DIR] [--jobs N]
                 [--variant NAME ...] [--dry-run] [--force] [--in-process] [--launcher local|submitit]

Options and overrides may come in any order.  Errors (bad config, bad data, an unusable --out) are
one line on stderr and exit code 2; Ctrl-C ends a sweep with exit code 130, and a rerun resumes it.
    nerfslam-exp report results/ablation_depth
    nerfslam-exp export RUN_DIR [--resolution N] [--out FILE]
    nerfslam-exp show RUN_DIR [--resolution N] [--out DIR]
    nerfslam-exp data synth --scene diorama --out DIR
    nerfslam-exp data preview DIR --format replica
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nerfslam.config.errors import ConfigError
from nerfslam.engine.out_folder import OutputFolderError

SUBCOMMANDS = ("run", "report", "export", "show", "data")
DEFAULT_OUT = Path("runs")
"""Parent of the default experiment folder: ``runs/<experiment name>``, never the committed results/."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _add_run(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run", help="run an experiment sweep (the default subcommand)",
        description="Expand the experiment's sweep into runs, skip the finished ones, run the rest and write "
                    "tables and convergence plots into the output folder.",
    )
    p.add_argument("config", help="experiment YAML, e.g. conf/ablation_depth.yaml")
    p.add_argument("overrides", nargs="*", help="dotted overrides applied to every run, e.g. mapper.depth_loss=raw "
                   "trainer.max_time_s=30; GROUP=NAME loads conf/GROUP/NAME.yaml (e.g. dataset=replica)")
    p.add_argument("--out", type=Path, help=f"experiment folder (default {DEFAULT_OUT}/<experiment name>; the "
                   "committed reference results are results/<experiment name>)")
    p.add_argument("--jobs", type=_positive_int, default=1, help="runs in parallel, each in its own process (>= 1)")
    p.add_argument("--in-process", action="store_true",
                   help="run every run in this process, one after the other (for debuggers)")
    p.add_argument("--variant", action="append", default=[], metavar="NAME",
                   help="run only variants whose label or run id matches (repeatable, globs allowed)")
    p.add_argument("--dry-run", action="store_true", help="list each run's id, label and differences; run nothing")
    p.add_argument("--force", action="store_true", help="rerun runs that already finished")
    p.add_argument("--launcher", choices=("local", "submitit"), default="local",
                   help="local processes, or submitit (SLURM when available)")
    p.add_argument("--cluster", choices=("auto", "local", "slurm"), default="auto",
                   help="submitit executor (local: submitit's local executor, for tests)")
    p.set_defaults(func=_cmd_run)
    return p


def _cmd_run(args: argparse.Namespace) -> int:
    from nerfslam.config.sweep import load_experiment
    from nerfslam.engine.experiment import is_finished, replaced_note, run_experiment, select

    experiment = load_experiment(args.config, args.overrides)
    runs = select(experiment.runs, args.variant)
    out = args.out or DEFAULT_OUT / experiment.name
    if args.dry_run:
        print(f"experiment {experiment.name}: {len(runs)} run(s) into {out}")
        for spec in runs:
            run_dir = out / "runs" / spec.run_id
            status = "done" if is_finished(spec, run_dir) else "; ".join(filter(None, ["to run", replaced_note(spec, run_dir)]))
            print(f"- {spec.run_id}  [{spec.label}]  hash {spec.config_hash}  {status}")
            for key, (_, value) in sorted(spec.differences(experiment.base).items()):
                print(f"    {key} = {value!r}")
        return 0
    cluster = None if args.cluster == "auto" else args.cluster
    jobs = 0 if args.in_process else args.jobs
    try:
        outcomes = run_experiment(experiment, out, args.variant, jobs, args.force, args.launcher, cluster)
    except KeyboardInterrupt:
        print(f"interrupted; rerun to resume (finished runs in {out} are kept)", file=sys.stderr)
        return 130
    failed = [o.run_id for o in outcomes if not o.ok]
    if failed:
        print(f"{len(failed)} of {len(outcomes)} runs failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    print(f"all {len(outcomes)} runs finished; results in {out}")
    return 0


def _add_report(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="rebuild the tables and plots of a (partly) finished sweep",
        description="Read DIR/runs/*/results.json and metrics.csv and write table.md, table.tex, table.csv, "
                    "convergence.png and convergence.svg into DIR.",
    )
    p.add_argument("dir", type=Path, help="experiment folder, e.g. results/ablation_depth")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args: argparse.Namespace) -> int:
    from nerfslam.report import write_report

    if not (args.dir / "runs").is_dir():
        print(f"{args.dir}: no runs/ folder here; is this an experiment folder?", file=sys.stderr)
        return 2
    for path in write_report(args.dir):
        print(f"wrote {path}")
    return 0


def _run_folder(text: str) -> Path:
    path = Path(text)
    if not (path / "config.yaml").is_file():
        raise argparse.ArgumentTypeError(f"{path}: no config.yaml here; expected a run folder, e.g. runs/X/runs/<run_id>")
    return path


def _output_file(text: str) -> Path:
    """A file to write: not a folder, in a folder that exists (checked before any work is done)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: is a folder; give the file to write, e.g. {path / 'mesh.ply'}")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: its folder {path.parent} does not exist")
    return path


def _output_folder(text: str) -> Path:
    """A folder to write into (made if missing): not a file, nor under one."""
    path = Path(text)
    blocking = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{path}: {blocking} is a file, not a folder")
    return path


def _add_export(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="write a finished run's map as a coloured mesh (PLY) in the world frame",
        description="Mesh the run's map (the NeRF: its keyframe renders fused into a TSDF; the fusion mappers: "
                    "their mesh.ply), move it by the run's Sim(3) into the world frame when the data has ground-truth "
                    "poses (metres; else the map frame), drop the faces no keyframe saw, and write FILE with a "
                    "sidecar FILE.json saying the frame and units.",
    )
    p.add_argument("run_dir", type=_run_folder, metavar="RUN_DIR", help="a finished run's folder")
    p.add_argument("--resolution", type=_positive_int, default=256,
                   help="voxels along the scene box's longest side for a NeRF (default 256)")
    p.add_argument("--out", type=_output_file, help="the PLY to write (default RUN_DIR/mesh_world.ply)")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from nerfslam.mesh.export import export_run

    print(f"wrote {export_run(args.run_dir, args.resolution, args.out)}")
    return 0


def _add_show(subparsers) -> None:
    p = subparsers.add_parser(
        "show", help="write a 3D view of a finished run (interactive HTML, and a PNG)",
        description="Write view.html (opens in a browser, no server) and view.png: the run's mesh (exported first "
                    "when RUN_DIR/mesh_world.ply is missing), its keyframe cameras, and the estimated and "
                    "ground-truth trajectories.",
    )
    p.add_argument("run_dir", type=_run_folder, metavar="RUN_DIR", help="a finished run's folder")
    p.add_argument("--resolution", type=_positive_int, help="re-export the mesh at this resolution first")
    p.add_argument("--out", type=_output_folder, help="folder for view.html and view.png (default RUN_DIR)")
    p.set_defaults(func=_cmd_show)


def _cmd_show(args: argparse.Namespace) -> int:
    from nerfslam.mesh.view import show_run

    for path in show_run(args.run_dir, args.out, args.resolution):
        print(f"wrote {path}")
    return 0


def _add_data(subparsers) -> None:
    p = subparsers.add_parser("data", help="generate synthetic scenes, preview datasets",
                              description="Work with datasets: generate a synthetic scene, preview a folder.")
    from nerfslam.data.commands import add_data_commands

    add_data_commands(p.add_subparsers(dest="data_command", required=True, metavar="{synth,preview}"))


def parser() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """The top-level parser and its ``run`` subparser (which parses intermixed options itself)."""
    p = argparse.ArgumentParser(
        prog="nerfslam-exp",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run NeRF-SLAM experiments from YAML: tracker -> covariances -> mapper, sweeps, tables and plots. "
                    "`nerfslam-exp CONFIG ...` is short for `nerfslam-exp run CONFIG ...`.",
    )
    subparsers = p.add_subparsers(dest="command", required=True, metavar="{run,report,export,show,data}")
    run_parser = _add_run(subparsers)
    _add_report(subparsers)
    _add_export(subparsers)
    _add_show(subparsers)
    _add_data(subparsers)
    p.epilog = f"The run subcommand (the default; `nerfslam-exp run --help`):\n\n{run_parser.format_help()}"
    return p, run_parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in SUBCOMMANDS and argv[0] not in ("-h", "--help"):
        argv.insert(0, "run")
    top, run_parser = parser()
    # Overrides may follow options (`CONFIG --out DIR a.b=1`): intermixed parsing for `run`.
    args = run_parser.parse_intermixed_args(argv[1:]) if argv[:1] == ["run"] else top.parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, ValueError, FileNotFoundError, OutputFolderError) as err:
        print(f"nerfslam-exp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
