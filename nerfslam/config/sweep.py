"""Expand an experiment file into its runs: named variants crossed with a grid of values.

An experiment file may hold::

    sweep:
      variants:
        no depth: {mapper.depth_loss: none}
        weighted depth: {mapper.depth_loss: weighted}
      grid:
        dataset.scene: [diorama, office]

giving four runs.  Overrides apply in the order file < variant < grid < command line.  A run's id
is a filesystem-safe slug of its variant and grid values (never a timestamp), so a rerun finds it.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib
import itertools
import json
import re
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from nerfslam.config.errors import ConfigError
from nerfslam.config.load import COMMAND_LINE, apply_overrides, parse_override, read_tree
from nerfslam.config.schema import RunConfig
from nerfslam.config.validate import to_run_config


@dataclasses.dataclass
class RunSpec:
    """One run of an experiment."""

    run_id: str
    """Folder name under ``<out>/runs/``."""
    label: str
    """The variant's label, used in legends and tables."""
    sweep_index: int
    """Position in the sweep (keeps tables and legends in the file's order)."""
    grid: dict[str, Any]
    """The grid values of this run, by dotted key."""
    config: RunConfig

    @property
    def config_hash(self) -> str:
        return config_hash(self.config)

    def differences(self, reference: RunConfig) -> dict[str, tuple[Any, Any]]:
        """Dotted keys whose value differs from ``reference``: ``key -> (reference, this)``."""
        ours, theirs = flatten(config_dict(self.config)), flatten(config_dict(reference))
        return {k: (theirs.get(k), v) for k, v in ours.items() if theirs.get(k) != v}


@dataclasses.dataclass
class Experiment:
    name: str
    path: Path
    runs: list[RunSpec]
    base: RunConfig
    """The experiment without any variant or grid value (what ``--dry-run`` diffs against)."""


def slug(text: str) -> str:
    """Filesystem-safe, lower-case: ``"weighted depth (1/var)"`` -> ``"weighted-depth-1-var"``."""
    return re.sub(r"[^a-z0-9.]+", "-", str(text).lower()).strip("-.") or "x"


def config_dict(config: RunConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


_NOT_HASHED = {"trainer.progress"}
"""Keys that change how a run is shown, not what it computes."""

_HASHED_UNLESS = {"tracker.seeded_neighbors": 0, "tracker.fill_smoothness": 0.0, "tracker.global_ba": False,
                  "tracker.loop_edges": 2, "tracker.loop_min_overlap": 0.5, "tracker.global_ba_max_gb": 0.0,
                  "tracker.lost_min_consistent": 0.5, "tracker.lost_max_residual_px": 0.0,
                  "tracker.init_estimator": "ransac", "tracker.ba_min_width": 80,
                  "mapper.mesh_view_stride": 1, "eval.schedule_pixel_stride": 1, "dataset.distortion": None,
                  "dataset.depth_scale": 5000.0}
"""Keys added after runs were finished with hashes that lack them, and the value that computes what
those runs computed: a key at that value is left out of the hash, so that the finished runs still
match and are skipped, and any other value makes a new run.  (``lost_min_consistent`` at 0.5 computes
what they did because its check never fires on their sequences: the same poses and depths to the
bit on all eleven, measured when it came.)"""


def config_hash(config: RunConfig) -> str:
    """Short stable hash of everything that determines a run's result."""
    items = {k: v for k, v in flatten(config_dict(config)).items()
             if k not in _NOT_HASHED and not (k in _HASHED_UNLESS and v == _HASHED_UNLESS[k])}
    return hashlib.sha256(json.dumps(items, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _sweep_shape(sweep: Any, path: Path) -> tuple[dict[str, dict], dict[str, list]]:
    if sweep is None:
        return {}, {}
    if not isinstance(sweep, dict):
        raise ConfigError(f"sweep: must be a mapping with 'variants' and/or 'grid' ({path})")
    unknown = set(sweep) - {"variants", "grid"}
    if unknown:
        raise ConfigError(f"sweep.{sorted(unknown)[0]}: unknown key ({path}); a sweep has 'variants' and 'grid'")
    variants = sweep.get("variants") or {}
    grid = sweep.get("grid") or {}
    if not isinstance(variants, dict) or not all(isinstance(v, dict) or v is None for v in variants.values()):
        raise ConfigError(f"sweep.variants: must map each label to a mapping of dotted overrides ({path})")
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError(f"sweep.grid: must map each dotted key to a non-empty list of values ({path})")
    return {str(k): dict(v or {}) for k, v in variants.items()}, grid


def _grid_slug(grid: dict[str, Any]) -> str:
    short = [k.split(".")[-1] for k in grid]
    parts = []
    for (key, value), name in zip(grid.items(), short):
        name = name if short.count(name) == 1 else key
        parts.append(f"{slug(name)}-{slug(value)}")
    return "__".join(parts)


def import_plugins(modules: list[str], where: str) -> None:
    """Import the modules that register a user's own components."""
    if not isinstance(modules, list):
        raise ConfigError(f"plugins: must be a list of module names ({where})")
    for module in modules:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ConfigError(f"plugins: cannot import {module!r} ({where}): {err}") from None


def _resolve(data: dict, where: str) -> dict:
    try:
        return OmegaConf.to_container(OmegaConf.create(data), resolve=True)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{where}: interpolation failed: {err}") from None


def load_experiment(path: str | Path, overrides: list[str] = ()) -> Experiment:
    """Read the experiment file, expand its sweep and validate every run."""
    path = Path(path).resolve()
    data, origins = read_tree(path)
    variants, grid = _sweep_shape(data.pop("sweep", None), path)
    origins = {k: v for k, v in origins.items() if not k.startswith("sweep")}
    data.setdefault("name", path.stem)
    import_plugins(data.get("plugins") or [], str(path))
    cli = dict(parse_override(o) for o in overrides)
    search_dirs = [path.parent, Path.cwd() / "conf"]

    def make(variant: dict, variant_origin: str, grid_values: dict) -> RunConfig:
        d, o = copy.deepcopy(data), dict(origins)
        apply_overrides(d, o, variant, variant_origin, search_dirs)
        apply_overrides(d, o, grid_values, f"sweep grid in {path}", search_dirs)
        apply_overrides(d, o, cli, COMMAND_LINE, search_dirs)
        return to_run_config(_resolve(d, str(path)), o)

    base = make({}, "", {})
    runs: list[RunSpec] = []
    labelled = variants or {str(data["name"]): {}}
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())] if grid else [{}]
    for label, variant in labelled.items():
        for grid_values in combos:
            run_id = "__".join(p for p in (slug(label) if variants else "", _grid_slug(grid_values)) if p) or "run"
            config = make(variant, f"sweep variant {label!r} in {path}", grid_values)
            runs.append(RunSpec(run_id, label, len(runs), grid_values, config))
    seen: dict[str, str] = {}
    for run in runs:
        if run.run_id in seen:
            raise ConfigError(f"{path}: variants {seen[run.run_id]!r} and {run.label!r} give the same run id {run.run_id!r}")
        seen[run.run_id] = run.label
    return Experiment(str(data["name"]), path, runs, base)
