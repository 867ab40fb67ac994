"""Turn a merged config dict into typed dataclasses, with errors that say what and where.

An unknown key names the key, the file it came from and the closest valid key; a wrong type names
the key and the expected type; a component name is looked up in the registry.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, Literal, Union

from nerfslam.config.errors import ConfigError
from nerfslam.config.load import Origins
from nerfslam.config.registry import GROUPS, lookup
from nerfslam.config.schema import RunConfig


def to_run_config(data: dict[str, Any], origins: Origins) -> RunConfig:
    """Validate ``data`` (merged, interpolations resolved) into a :class:`RunConfig`."""
    values = dict(data)
    for group in GROUPS:
        node = values.get(group)
        if node is None:
            raise ConfigError(f"{group}: missing; every run needs a {group} (e.g. {group}: {{name: ...}})")
        if not isinstance(node, dict) or "name" not in node:
            where = origins.get(group) or origins.get(f"{group}.name", "config")
            raise ConfigError(f"{group}: must be a mapping with a 'name' key ({where})")
        entry = lookup(group, node["name"])
        values[group] = build_dataclass(entry.config_cls, node, f"{group}.", origins)
    return build_dataclass(RunConfig, values, "", origins, prebuilt=set(GROUPS))


def build_dataclass(cls: type, data: dict[str, Any], prefix: str, origins: Origins, prebuilt: set[str] = frozenset()) -> Any:
    """Instantiate dataclass ``cls`` from ``data``; nested dataclass fields recurse."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(_unknown_key_message(dotted, key, list(fields), origins))
        if key in prebuilt:
            kwargs[key] = value
            continue
        expected = hints[key]
        if dataclasses.is_dataclass(expected):
            if not isinstance(value, dict):
                raise ConfigError(f"{dotted}: expected a mapping of {expected.__name__} keys, got {value!r} ({_origin(origins, dotted)})")
            kwargs[key] = build_dataclass(expected, value, dotted + ".", origins)
        else:
            kwargs[key] = check_type(value, expected, dotted, origins)
    return cls(**kwargs)


def _origin(origins: Origins, dotted: str) -> str:
    """Where the value at ``dotted`` was set: its own origin, else that of the keys a mapping given
    for it set (``trainer.max_steps={x: 1}`` on the command line), else its nearest parent's."""
    if dotted in origins:
        return origins[dotted]
    own = [o for k, o in origins.items() if k.startswith(dotted + ".")]
    if own:
        return own[0]
    parts = dotted.split(".")
    for n in range(len(parts) - 1, 0, -1):
        parent = ".".join(parts[:n])
        below = [o for k, o in origins.items() if k.startswith(parent + ".")]
        if parent in origins:
            return origins[parent]
        if below:
            return below[0]
    return "config"


def _unknown_key_message(dotted: str, key: str, valid: list[str], origins: Origins) -> str:
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]}?" if close else ""
    return f"{dotted}: unknown key (from {_origin(origins, dotted)}){hint} Valid keys: {', '.join(sorted(valid))}"


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def check_type(value: Any, expected: Any, dotted: str, origins: Origins) -> Any:
    """``value`` if it matches ``expected`` (ints are accepted and converted where a float is
    expected); otherwise a ConfigError naming ``dotted`` and the expected type."""
    if expected is Any:
        return value
    origin = typing.get_origin(expected)
    args = typing.get_args(expected)

    def fail() -> ConfigError:
        return ConfigError(
            f"{dotted}: expected {_type_name(expected)}, got {value!r} ({type(value).__name__}) "
            f"(from {_origin(origins, dotted)})"
        )

    if origin is Literal:
        if value in args:
            return value
        close = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ConfigError(f"{dotted}: {value!r} is not {_type_name(expected)}{hint} (from {_origin(origins, dotted)})")
    if origin in (Union, types.UnionType):
        for option in args:
            try:
                return check_type(value, option, dotted, origins)
            except ConfigError:
                continue
        raise fail()
    if expected is type(None):
        if value is None:
            return None
        raise fail()
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise fail()
        item = args[0] if args else Any
        return [check_type(v, item, f"{dotted}[{i}]", origins) for i, v in enumerate(value)]
    if origin is dict or expected is dict:
        if not isinstance(value, dict):
            raise fail()
        return value
    if expected is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail()
        return float(value)
    if expected is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail()
        return value
    if expected in (str, bool):
        if not isinstance(value, expected):
            raise fail()
        return value
    if isinstance(expected, type) and not isinstance(value, expected):
        raise fail()
    return value
