"""Components registered by group and name, each with its config dataclass.

A component is a class whose constructor takes its config dataclass first::

    @dataclass
    class TSDFConfig(ComponentConfig):
        voxels: int = 256
        \"\"\"Grid resolution along the longest side of the scene bounds.\"\"\"

    @register("mapper", "tsdf", TSDFConfig)
    class TSDFMapper:
        def __init__(self, config: TSDFConfig, **context): ...

YAML then selects it with ``mapper: {name: tsdf, voxels: 128}``.  The built-in components live in
the modules listed in :data:`BUILTIN_MODULES`, imported on the first look-up so that importing
``nerfslam.config`` stays cheap.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
from typing import Any, Callable

from nerfslam.config.errors import ConfigError

GROUPS = ("dataset", "tracker", "covariance", "mapper")
"""The component groups a run is assembled from."""

BUILTIN_MODULES = (
    "nerfslam.data.formats.replica",
    "nerfslam.data.formats.tum",
    "nerfslam.data.formats.transforms",
    "nerfslam.data.synthetic.dataset",
    "nerfslam.tracking.oracle",
    "nerfslam.tracking.dense_ba",
    "nerfslam.tracking.covariance",
    "nerfslam.mapping.fusion.tsdf",
    "nerfslam.mapping.nerf.mapper",
)
"""Modules whose import registers the built-in components (missing ones are skipped)."""


@dataclasses.dataclass
class ComponentConfig:
    """Base of every component config: ``name`` selects the registered component."""

    name: str = ""
    """Registered name of the component (e.g. ``oracle``, ``tsdf``)."""


@dataclasses.dataclass(frozen=True)
class Entry:
    group: str
    name: str
    config_cls: type
    component_cls: type


_REGISTRY: dict[str, dict[str, Entry]] = {group: {} for group in GROUPS}
_builtins_loaded = False


def register(group: str, name: str, config_cls: type) -> Callable[[type], type]:
    """Class decorator registering ``component_cls`` under ``group``/``name`` with its config."""
    if group not in _REGISTRY:
        raise ValueError(f"unknown component group {group!r}; groups are {', '.join(GROUPS)}")
    if not (dataclasses.is_dataclass(config_cls) and issubclass(config_cls, ComponentConfig)):
        raise TypeError(f"{config_cls!r} must be a dataclass deriving from ComponentConfig")

    def decorate(component_cls: type) -> type:
        _REGISTRY[group][name] = Entry(group, name, config_cls, component_cls)
        return component_cls

    return decorate


def _load_builtins() -> None:
    global _builtins_loaded
    if _builtins_loaded:
        return
    _builtins_loaded = True
    for module in BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            # Only a module that does not exist (yet) is skipped; a broken import inside one raises.
            if err.name is None or not module.startswith(err.name):
                raise


def names(group: str) -> list[str]:
    """Registered names of ``group``, sorted."""
    _load_builtins()
    return sorted(_REGISTRY[group])


def lookup(group: str, name: str) -> Entry:
    """The entry of ``group``/``name``; an unknown name lists the registered ones."""
    _load_builtins()
    entries = _REGISTRY[group]
    if name not in entries:
        known = ", ".join(sorted(entries)) or "none"
        close = difflib.get_close_matches(str(name), entries, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ConfigError(f"{group}.name: unknown {group} {name!r}{hint}; registered: {known}")
    return entries[name]


def build(group: str, config: ComponentConfig, **context: Any) -> Any:
    """Instantiate the component that ``config.name`` selects, passing ``context`` through."""
    return lookup(group, config.name).component_cls(config, **context)
