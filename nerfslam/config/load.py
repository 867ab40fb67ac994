"""Read experiment YAML: ``inherit_from``, merging, dotted overrides, and where each key came from.

Merging rules (README, "How configs compose"): dicts merge, lists and scalars replace, later wins.  A
component node whose ``name`` changes is replaced rather than merged, so choosing another component
starts it from its own defaults plus the keys given (as Hydra's config groups do), instead of
carrying the old component's leftover keys into the new one.

Every leaf remembers its origin (a file path, ``command line`` or a sweep variant) so that
validation errors can say where a bad key was written.
"""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import yaml

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import GROUPS

Origins = dict[str, str]
"""Dotted key -> where its value was written."""

COMMAND_LINE = "command line"


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with YAML 1.2's floats: PyYAML follows YAML 1.1, where a number needs a
    dot to be a float, so ``lr: 1e-4`` or ``tracker.ba.depth_prior=1e-4`` would be the string
    ``'1e-4'`` (and fail validation)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def load_yaml(text: str) -> Any:
    """``text`` read as YAML (safe: plain data only), exponents without a dot read as floats."""
    return yaml.load(text, Loader=_Loader)


def read_tree(path: str | Path) -> tuple[dict[str, Any], Origins]:
    """Load ``path`` with everything it inherits from, merged; also the origin of every key."""
    return _read(Path(path).resolve(), stack=())


def _read(path: Path, stack: tuple[Path, ...]) -> tuple[dict[str, Any], Origins]:
    if path in stack:
        chain = " -> ".join(str(p) for p in (*stack, path))
        raise ConfigError(f"{path}: inherit_from cycle: {chain}")
    if not path.is_file():
        named_by = f" (named by inherit_from in {stack[-1]})" if stack else ""
        raise ConfigError(f"{path}: config file not found{named_by}")
    try:
        data = load_yaml(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    parents = data.pop("inherit_from", None)
    if isinstance(parents, str):
        parents = [parents]
    if parents is not None and not (isinstance(parents, list) and all(isinstance(p, str) for p in parents)):
        raise ConfigError(f"{path}: inherit_from must be a path or a list of paths")
    merged: dict[str, Any] = {}
    origins: Origins = {}
    for parent in parents or []:
        parent_data, parent_origins = _read((path.parent / parent).resolve(), (*stack, path))
        merge_into(merged, origins, parent_data, parent_origins)
    merge_into(merged, origins, data, {key: str(path) for key in leaf_keys(data)})
    return merged, origins


def leaf_keys(data: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys of every leaf of a nested dict (an empty dict counts as a leaf)."""
    keys = []
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            keys.extend(leaf_keys(value, dotted + "."))
        else:
            keys.append(dotted)
    return keys


def merge_into(base: dict, base_origins: Origins, over: dict, over_origins: Origins, prefix: str = "") -> None:
    """Merge ``over`` into ``base`` in place (dicts merge, the rest replaces), origins alongside."""
    for key, value in over.items():
        dotted = f"{prefix}{key}"
        current = base.get(key)
        switches_component = (
            prefix == ""
            and key in GROUPS
            and isinstance(current, dict)
            and isinstance(value, dict)
            and "name" in value
            and value["name"] != current.get("name")
        )
        if switches_component:
            _drop_origins(base_origins, dotted)
            base[key] = {}
            current = base[key]
        if isinstance(current, dict) and isinstance(value, dict):
            merge_into(current, base_origins, value, over_origins, dotted + ".")
            continue
        _drop_origins(base_origins, dotted)
        base[key] = copy.deepcopy(value)
        for leaf in leaf_keys(value, dotted + ".") if isinstance(value, dict) and value else [dotted]:
            base_origins[leaf] = over_origins.get(leaf, over_origins.get(dotted, "?"))


def _drop_origins(origins: Origins, dotted: str) -> None:
    for key in [k for k in origins if k == dotted or k.startswith(dotted + ".")]:
        del origins[key]


def parse_override(text: str) -> tuple[str, Any]:
    """``"mapper.iters=200"`` -> ``("mapper.iters", 200)``; the value is read as YAML."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"{COMMAND_LINE}: override {text!r} is not of the form dotted.key=value")
    try:
        value = load_yaml(raw) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"{COMMAND_LINE}: override {text!r}: value is not valid YAML: {err}") from None
    return key, value


def apply_overrides(
    data: dict,
    origins: Origins,
    overrides: dict[str, Any],
    origin: str,
    search_dirs: list[Path] = (),
) -> None:
    """Apply dotted ``overrides`` to ``data`` in place.

    ``group=name`` (a component group without a dot) loads ``<dir>/<group>/<name>.yaml`` from the
    first of ``search_dirs`` that has it into that node.  ``group.name=other`` switches the
    component: the node restarts from ``{name: other}`` and then takes the other keys given here,
    whatever order they were written in.
    """
    ordered = sorted(overrides.items(), key=lambda kv: not (kv[0] in GROUPS or kv[0].endswith(".name")))
    for key, value in ordered:
        if key in GROUPS and isinstance(value, str):
            node, node_origins = read_tree(_find_group_file(key, value, search_dirs))
            merge_into(data, origins, {key: node}, {f"{key}.{k}": o for k, o in node_origins.items()})
            continue
        parts = key.split(".")
        if len(parts) == 2 and parts[0] in GROUPS and parts[1] == "name":
            current = data.get(parts[0])
            if isinstance(current, dict) and current.get("name") != value:
                _drop_origins(origins, parts[0])
                data[parts[0]] = {}
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                where = ".".join(parts[: depth + 1])
                raise ConfigError(f"{key}: cannot set a key inside {where!r}, which is a {type(child).__name__} ({origin})")
            node = child
        merge_into(node, origins, {parts[-1]: value}, {key: origin}, prefix=".".join(parts[:-1]) + "." if len(parts) > 1 else "")


def _find_group_file(group: str, name: str, search_dirs: list[Path]) -> Path:
    tried = list(dict.fromkeys(Path(d).resolve() / group / f"{name}.yaml" for d in search_dirs))  # each folder once
    for candidate in tried:
        if candidate.is_file():
            return candidate
    looked = ", ".join(str(p) for p in tried) or "no search directories"
    raise ConfigError(f"{group}={name} ({COMMAND_LINE}): no file {group}/{name}.yaml (looked in {looked})")
