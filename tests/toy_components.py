"""Small components registered for the engine and config tests only (never shipped).

A flat textured wall seen by a camera sliding sideways: ground truth is exact and cheap, and a
mapper whose render improves with steps lets the tests see convergence in metrics.csv.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
import time

import numpy as np
import torch
import yaml

from nerfslam.config.registry import ComponentConfig, register
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Frame, KeyframePacket, Render

WALL_Z = 2.0
PROCESS_MARK = "NERFSLAM_TOY_MARK"
"""An environment variable the toy mapper records in ``process.json`` beside its map."""

THREE_VARIANT_SWEEP = """
name: {name}
plugins: [toy_components]
dataset: {{name: toy, frames: 8}}
tracker: {{name: toy, every: 2}}
covariance: {{name: toy}}
mapper: {{name: toy}}
trainer: {{max_steps: 10, eval_every_steps: 5, progress: false}}
log: {{tensorboard: false}}
sweep:
  variants:
    no depth: {{mapper.rate: 0.1}}
    raw depth: {{mapper.rate: 0.25}}
    weighted depth: {{mapper.rate: 0.3}}
"""
"""An experiment file of three toy runs, the name to be formatted in (the command-line tests')."""

TOY_RUN = {"dataset": {"name": "toy", "frames": 12}, "tracker": {"name": "toy", "every": 3},
           "covariance": {"name": "toy"}, "mapper": {"name": "toy"}, "trainer": {"progress": False},
           "log": {"tensorboard": False}}
"""The sections of a toy run that every engine test starts from."""


def write_toy_experiment(path: Path, name: str, **sections: dict) -> Path:
    """Write an experiment of one toy run to ``path`` and return it: :data:`TOY_RUN` with each given
    section's keys put over its own (``trainer={"max_steps": 5}``); a section that names a component
    (``tracker={"name": "replay"}``) and any other section (``eval``, ``sweep``) are taken as given."""
    doc = {"name": name, **{key: dict(value) for key, value in TOY_RUN.items()}}
    for key, value in sections.items():
        doc[key] = {**doc[key], **value} if key in TOY_RUN and "name" not in value else value
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


class ToyGroundTruth:
    def __init__(self, poses: np.ndarray, depth: np.ndarray):
        self.poses = poses
        self._depth = depth
        self.mesh_path = None
        self.novel_views = None

    def depth(self, i: int) -> np.ndarray:
        return self._depth

    def bounds(self) -> np.ndarray:
        return np.array([[-2.0, -2.0, 0.0], [2.0, 2.0, WALL_Z + 0.5]])


@dataclasses.dataclass
class ToyDatasetConfig(ComponentConfig):
    frames: int = 12
    """Number of frames."""
    width: int = 16
    """Image width."""
    height: int = 12
    """Image height."""
    fail_at: int = -1
    """Raise when this frame is read (-1: never), to test failure handling."""
    sleep_s: float = 0.0
    """Seconds to sleep per frame read, to make a run slow enough to be killed."""


@register("dataset", "toy", ToyDatasetConfig)
class ToySequence:
    def __init__(self, config: ToyDatasetConfig, **_):
        self.config = config
        self.name = f"toy{config.frames}"
        self.intrinsics = Intrinsics(20.0, 20.0, config.width / 2, config.height / 2, config.width, config.height)
        poses = np.tile(np.eye(4), (config.frames, 1, 1))
        poses[:, 0, 3] = np.linspace(0, 0.2, config.frames)
        self.fps = 30.0
        self.timestamps = np.arange(config.frames) / self.fps
        self.ground_truth = ToyGroundTruth(poses, np.full((config.height, config.width), WALL_Z, np.float32))
        rng = np.random.default_rng(0)
        self._rgb = rng.random((config.height, config.width, 3)).astype(np.float32)

    def __len__(self) -> int:
        return self.config.frames

    def __getitem__(self, i: int) -> Frame:
        if i == self.config.fail_at:
            raise RuntimeError(f"toy dataset: frame {i} is broken on purpose")
        time.sleep(self.config.sleep_s)
        return Frame(i, float(self.timestamps[i]), self._rgb, self.ground_truth.depth(i), self.ground_truth.poses[i], self.intrinsics)

    def observation(self, i: int) -> Frame:
        return self[i].observation()

    def observations(self):
        for i in range(len(self)):
            yield self.observation(i)


@dataclasses.dataclass
class ToyTrackerConfig(ComponentConfig):
    every: int = 3
    """A keyframe every this many frames."""
    mirror: bool = False
    """Report the camera centres mirrored through the origin (orientations kept), as a monocular
    start that chose the wrong decomposition would: no Sim(3) aligns them with the orientations."""
    fail_at: int = -1
    """Raise when tracking this frame (-1: never), to test failure handling."""


@register("tracker", "toy", ToyTrackerConfig)
class ToyTracker:
    map_frame_is_world = True
    uses_ground_truth = True

    def __init__(self, config: ToyTrackerConfig, ground_truth=None, intrinsics=None, **_):
        self.config, self.gt, self.intrinsics = config, ground_truth, intrinsics
        self.ids: list[int] = []
        self.images: list[np.ndarray] = []

    def track(self, frame: Frame) -> KeyframePacket | None:
        assert frame.depth is None and frame.c2w is None, "a tracker must not see ground truth"
        if frame.index == self.config.fail_at:
            raise RuntimeError(f"toy tracker: broken on purpose at frame {frame.index}")
        if frame.index % self.config.every:
            return None
        self.ids.append(frame.index)
        self.images.append(frame.rgb)
        k = len(self.ids)
        depth = torch.from_numpy(np.stack([self.gt.depth(i) for i in self.ids]))
        return KeyframePacket(
            frame_ids=torch.tensor(self.ids), poses=self.trajectory()[1],
            pose_covariances=torch.eye(6).repeat(k, 1, 1) * 1e-6, images=torch.from_numpy(np.stack(self.images)),
            depths=depth, depth_variances=torch.ones_like(depth), intrinsics=self.intrinsics, frame_index=frame.index,
        )

    def finish(self) -> None:
        return None

    def trajectory(self):
        poses = torch.from_numpy(self.gt.poses[self.ids]).float()
        if self.config.mirror:
            poses[:, :3, 3] *= -1
        return torch.tensor(self.ids), poses


@dataclasses.dataclass
class ToyMapperConfig(ComponentConfig):
    rate: float = 0.2
    """Fraction of the way the render moves toward the keyframes' mean image per step."""
    crash_step: int = -1
    """Kill the whole process with os._exit at this step (-1: never), to test crash isolation."""
    render_fails_at_step: int = -1
    """Renders raise while the mapper has taken this many steps (-1: never), to test evaluation failures."""
    fails_at_step: int = -1
    """This step raises (-1: never), to test failure handling."""
    step_s: float = 0.0
    """Seconds each step sleeps: a slow mapper."""


@register("mapper", "toy", ToyMapperConfig)
class ToyMapper:
    def __init__(self, config: ToyMapperConfig, seed: int = 0, bounds=None, **_):
        self.config, self.bounds = config, bounds  # bounds: kept for the assembly tests
        self.generator = torch.Generator().manual_seed(seed)
        self.estimate: torch.Tensor | None = None
        self.packet: KeyframePacket | None = None
        self.steps = 0

    def add_packet(self, packet: KeyframePacket) -> None:
        self.packet = packet
        if self.estimate is None:
            self.estimate = torch.rand(packet.images.shape[1:], generator=self.generator)

    def step(self) -> dict[str, float]:
        self.steps += 1
        if self.steps == self.config.crash_step:
            os._exit(3)
        if self.steps == self.config.fails_at_step:
            raise RuntimeError(f"toy mapper: broken on purpose at step {self.steps}")
        time.sleep(self.config.step_s)
        target = self.packet.images.mean(0)
        self.estimate += self.config.rate * (target - self.estimate)
        return {"loss": float((target - self.estimate).abs().mean())}

    def render(self, c2w: torch.Tensor, intrinsics: Intrinsics) -> Render:
        if self.steps == self.config.render_fails_at_step:
            raise RuntimeError(f"toy mapper: render broken on purpose at step {self.steps}")
        depth = torch.full((intrinsics.height, intrinsics.width), WALL_Z)
        rgb = self.estimate
        if rgb.shape[:2] != (intrinsics.height, intrinsics.width):
            rgb = torch.nn.functional.interpolate(rgb.permute(2, 0, 1)[None], (intrinsics.height, intrinsics.width))[0].permute(1, 2, 0)
        return Render(rgb=rgb, depth=depth)

    def keyframe_poses(self):
        return self.packet.frame_ids, self.packet.poses

    def save(self, run_dir) -> None:
        torch.save(self.estimate, run_dir / "toy_map.pt")
        # Where the run's process ran and what it saw (the launcher tests).
        (run_dir / "process.json").write_text(json.dumps({"cwd": os.getcwd(), "mark": os.environ.get(PROCESS_MARK)}))


@dataclasses.dataclass
class ToyCovarianceConfig(ComponentConfig):
    pass


@register("covariance", "toy", ToyCovarianceConfig)
class ToyCovariance:
    def __init__(self, config: ToyCovarianceConfig, **_):
        self.config = config
