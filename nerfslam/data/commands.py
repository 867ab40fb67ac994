"""``nerfslam-exp data ...``: generate a synthetic scene, preview a dataset folder.

    nerfslam-exp data synth --scene diorama --out DIR [--frames N] [--width W] [--height H] [--seed S]
    nerfslam-exp data preview DIR --format replica [--out DIR] [--frames N] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import build, lookup, names
from nerfslam.data.errors import DataError

PREVIEW_POINTS = 300_000
"""Most points in the preview's point cloud (pixels are subsampled evenly to stay below)."""


def add_data_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``synth`` and ``preview`` under ``subparsers`` (each sets ``func(args) -> exit code``)."""
    from nerfslam.data.synthetic.scenes import SCENES

    synth = subparsers.add_parser(
        "synth", help="generate a synthetic scene in the Replica layout",
        description="Render a procedural textured room with exact depth, poses and mesh into DIR "
                    "(Replica layout, cam_params.json, mesh.ply). Same arguments, same bytes.")
    synth.add_argument("--scene", default="diorama", choices=sorted(SCENES), help="scene name (default: diorama)")
    synth.add_argument("--out", type=Path, required=True, help="folder to create (must not exist)")
    synth.add_argument("--frames", type=int, default=200, help="frames to render at 30 fps (default: 200)")
    synth.add_argument("--width", type=int, default=320, help="image width (default: 320)")
    synth.add_argument("--height", type=int, default=240, help="image height (default: 240)")
    synth.add_argument("--seed", type=int, default=0, help="layout, texture and trajectory seed (default: 0)")
    synth.add_argument("--supersample", type=int, default=4, help="rays per side of an edge pixel (default: 4)")
    synth.set_defaults(func=run_synth)

    preview = subparsers.add_parser(
        "preview", help="contact sheet and point cloud of a dataset folder",
        description="Write contact_sheet.png (RGB beside colour-mapped depth) and point_cloud.png (a headless "
                    "pyvista rendering of the back-projected depth of a few frames, with their cameras).")
    preview.add_argument("dir", type=Path, help="dataset folder (or transforms.json)")
    preview.add_argument("--format", required=True, choices=["replica", "tum", "transforms"], help="dataset format")
    preview.add_argument("--out", type=Path, default=None, help="output folder (default: ./preview-<folder name>)")
    preview.add_argument("--frames", type=int, default=8, help="frames shown, evenly spread (default: 8)")
    preview.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                         help="dataset option, e.g. --set camera=fr1 or --set dataset.width=320 (repeatable)")
    preview.set_defaults(func=run_preview)


def run_synth(args: argparse.Namespace) -> int:
    """Generate the scene ``args`` describe; prints where, how long, and how the camera moves."""
    from nerfslam.data.formats.replica import read_replica_trajectory
    from nerfslam.data.synthetic.generate import generate_scene, trajectory_speed

    if args.out.exists():
        print(f"nerfslam-exp data synth: {args.out} already exists; choose a new folder", file=sys.stderr)
        return 2
    start = time.perf_counter()
    generate_scene(args.out, args.scene, args.seed, args.frames, args.width, args.height, args.supersample)
    elapsed = time.perf_counter() - start
    step, turn = trajectory_speed(read_replica_trajectory(args.out / "traj.txt"))
    print(f"wrote {args.frames} frames of {args.scene} (seed {args.seed}, {args.width}x{args.height}) to {args.out} "
          f"in {elapsed:.1f} s ({args.frames / elapsed:.1f} frames/s); camera moves {100 * step:.1f} cm and "
          f"turns {turn:.2f} deg per frame (median)")
    return 0


def dataset_config(format_name: str, path: Path, options: list[str]):
    """The config of dataset ``format_name`` at ``path`` with ``key=value`` options applied (typed
    like the field's default); a key may be written as in a run's override, ``dataset.key``, which
    is how the readers' errors name it."""
    config_cls = lookup("dataset", format_name).config_cls
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    values = {"name": format_name, "path": str(path)}
    for option in options:
        key, sep, value = option.partition("=")
        key = key.removeprefix("dataset.")
        if not sep or key not in fields or key in ("name", "path"):
            valid = ", ".join(sorted(set(fields) - {"name", "path"}))
            raise ConfigError(f"--set {option!r}: expected KEY=VALUE with KEY one of {valid}")
        default = fields[key].default
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            try:
                value = type(default)(value)
            except ValueError:
                raise ConfigError(f"--set {option!r}: dataset.{key} takes {'a whole number' if isinstance(default, int) else 'a number'}, "
                                  f"got {value!r}") from None
        values[key] = value
    return config_cls(**values)


def run_preview(args: argparse.Namespace) -> int:
    """Write the contact sheet and point-cloud rendering of ``args.dir``."""
    from nerfslam.data.backproject import backproject_depth
    from nerfslam.data.images import write_rgb
    from nerfslam.viz.depth_images import contact_sheet
    from nerfslam.viz.point_cloud import render_point_cloud

    if args.format not in names("dataset"):
        raise ConfigError(f"--format: unknown dataset format {args.format!r}")
    try:
        sequence = build("dataset", dataset_config(args.format, args.dir, args.set))
        picks = np.unique(np.linspace(0, len(sequence) - 1, max(1, args.frames)).round().astype(int))
        frames = [sequence[int(i)] for i in picks]
    except DataError as err:
        print(f"nerfslam-exp data preview: {err}", file=sys.stderr)
        return 1
    out = args.out or Path(f"preview-{args.dir.name}")
    out.mkdir(parents=True, exist_ok=True)
    sheet = contact_sheet([f.rgb for f in frames], [f.depth for f in frames], columns=2)
    write_rgb(out / "contact_sheet.png", sheet)
    print(f"wrote {out / 'contact_sheet.png'} ({len(frames)} frames of {sequence.name})")
    posed = [f for f in frames if f.depth is not None and f.c2w is not None and np.isfinite(f.c2w).all()]
    if not posed:
        print("no frame has both depth and a pose: no point cloud")
        return 0
    every = max(1, int(np.ceil(sum(f.depth.size for f in posed) / PREVIEW_POINTS)))
    points, colours = [], []
    for frame in posed:
        xyz, valid = backproject_depth(frame.depth, frame.intrinsics, frame.c2w)
        points.append(xyz[::every])
        colours.append(frame.rgb[valid][::every])
    path = render_point_cloud(np.concatenate(points), np.concatenate(colours), out / "point_cloud.png",
                              cameras=np.stack([f.c2w for f in posed]))
    print(f"wrote {path} ({sum(len(p) for p in points)} points from {len(posed)} frames)")
    return 0
