"""The scripts of experiments/ loaded as modules for the tests, as they load when run from there."""

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load(name: str) -> ModuleType:
    """``experiments/{name}.py`` as a module.  While the file runs, experiments/ is on ``sys.path`` (a
    script may import another, as it does when run from there) and the module is in ``sys.modules``
    (dataclasses look their module up then); neither stays."""
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(EXPERIMENTS))
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(EXPERIMENTS))
        del sys.modules[name]
    return module
