"""The synthetic benchmark as a dataset (``dataset.name: synthetic``): generated on first use.

A scene is generated once into a cache folder (``cache_dir``, default ``$NERFSLAM_CACHE`` or
``~/.cache/nerfslam/synthetic``), one sub-folder per scene, seed, length and size, and then read back
through the Replica loader, so every run goes through that loader too.  A lock file keeps two
processes from generating the same scene at once; the folder appears only when complete.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import register
from nerfslam.atomic import file_lock
from nerfslam.data.errors import DataError
from nerfslam.data.formats.replica import ReplicaConfig, ReplicaDataset
from nerfslam.data.sequence import DatasetConfig
from nerfslam.data.synthetic.generate import GENERATOR_VERSION, generate_scene, read_description, scene_description
from nerfslam.data.synthetic.scenes import FPS, SCENES

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    """``$NERFSLAM_CACHE`` when set, else ``~/.cache/nerfslam/synthetic``."""
    env = os.environ.get("NERFSLAM_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "nerfslam" / "synthetic"


@dataclasses.dataclass
class SyntheticConfig(DatasetConfig):
    """A generated scene of the synthetic benchmark (its camera is its own: no intrinsics to give)."""

    scene: str = "diorama"
    """Scene name (diorama, office, lounge, studio, library, kitchen, gallery, attic, workshop, bedroom)."""
    seed: int = 0
    """Seed of the scene's layout, textures and camera path."""
    frames: int = 200
    """Frames to generate (30 fps; start/stop/stride then select among them)."""
    width: int = 320
    """Rendered width."""
    height: int = 240
    """Rendered height."""
    supersample: int = 4
    """Rays per side of an edge pixel (anti-aliasing)."""
    cache_dir: str = ""
    """Where generated scenes are kept ("" = $NERFSLAM_CACHE or ~/.cache/nerfslam/synthetic)."""
    path: str = ""
    """Folder of the generated scene ("" = a sub-folder of cache_dir named after the scene)."""
    fps: float = FPS
    """Frame rate of the generated sequence."""


def scene_folder(config: SyntheticConfig) -> Path:
    """Where the scene of ``config`` lives: ``path`` if set, else named after it in the cache."""
    if config.path:
        return Path(config.path).expanduser()
    cache = Path(config.cache_dir).expanduser() if config.cache_dir else default_cache_dir()
    key = (f"{config.scene}-seed{config.seed}-{config.frames}f-{config.width}x{config.height}-ss{config.supersample}"
           f"-v{GENERATOR_VERSION}")  # a new generator version never meets an old cached copy
    return cache / key


def ensure_scene(config: SyntheticConfig) -> Path:
    """Generate the scene of ``config`` unless a complete copy is there; returns its folder."""
    if config.scene not in SCENES:
        raise ConfigError(f"dataset.scene: unknown synthetic scene {config.scene!r}; scenes: {', '.join(SCENES)}")
    folder = scene_folder(config)
    wanted = scene_description(config.scene, config.seed, config.frames, config.width, config.height, config.supersample)
    with file_lock(folder.parent / f".{folder.name}.lock"):
        if folder.exists():
            found = read_description(folder)
            if found != wanted:
                raise DataError(
                    f"{folder / 'scene.json'}: this folder holds {found or 'something else'}, not the scene asked "
                    f"for ({wanted}); point dataset.path elsewhere or delete the folder"
                )
            log.info("synthetic scene %s: using %s", config.scene, folder)
        else:
            log.info("synthetic scene %s: generating into %s", config.scene, folder)
            generate_scene(folder, config.scene, config.seed, config.frames, config.width, config.height,
                           config.supersample)
    return folder


@register("dataset", "synthetic", SyntheticConfig)
class SyntheticDataset(ReplicaDataset):
    """A synthetic scene, generated on first use, read back through the Replica loader at its
    rendered resolution."""

    def __init__(self, config: SyntheticConfig, **_: object) -> None:
        folder = ensure_scene(config)
        replica = ReplicaConfig(name="replica", path=str(folder), start=config.start, stop=config.stop,
                                stride=config.stride, fps=config.fps)
        super().__init__(replica)
        self.name = config.scene
