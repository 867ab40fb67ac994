"""A run's components built from its config: the one place that decides what each part is given.

- The tracker gets the sequence's intrinsics, the covariance estimator, the seed and the device, and
  the ground truth only when its class declares ``uses_ground_truth`` (:class:`nerfslam.interfaces.Tracker`).
- The mapper gets the scene's ground-truth bounds only when the tracker declares
  ``map_frame_is_world``; any other tracker's map frame is its own, and the mapper finds its bounds
  from the packets.

``nerfslam.engine.run`` and the experiment scripts build their components here.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from nerfslam.config.registry import build, lookup
from nerfslam.config.schema import RunConfig
from nerfslam.data.sequence import Sequence
from nerfslam.eval.protocols import Evaluator
from nerfslam.interfaces import Mapper, Tracker

TRACKER_DECLARATIONS = ("map_frame_is_world", "uses_ground_truth")
"""Class attributes every tracker declares (see :class:`nerfslam.interfaces.Tracker`)."""


@dataclasses.dataclass
class Components:
    """What one run is made of."""

    sequence: Sequence
    tracker: Tracker
    mapper: Mapper
    evaluator: Evaluator
    device: torch.device


def resolve_device(name: str) -> torch.device:
    """``config.device`` (``auto``, ``cpu`` or ``cuda``) as a torch device; ``cuda`` without one raises."""
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device: cuda was asked for but torch sees no CUDA device")
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def build_tracking(cfg: RunConfig, device: torch.device) -> tuple[Sequence, Tracker]:
    """The sequence and its tracker (with its covariance estimator)."""
    sequence = build("dataset", cfg.dataset)
    tracker_cls = lookup("tracker", cfg.tracker.name).component_cls
    missing = [name for name in TRACKER_DECLARATIONS if not isinstance(getattr(tracker_cls, name, None), bool)]
    if missing:
        raise TypeError(f"tracker {cfg.tracker.name!r} ({tracker_cls.__qualname__}) must declare the class "
                        f"attribute(s) {', '.join(missing)} as True or False (see nerfslam.interfaces.Tracker)")
    tracker = build("tracker", cfg.tracker, intrinsics=sequence.intrinsics,
                    ground_truth=sequence.ground_truth if tracker_cls.uses_ground_truth else None,
                    covariance=build("covariance", cfg.covariance), seed=cfg.seed, device=device)
    return sequence, tracker


def mapper_bounds(sequence: Sequence, tracker: Tracker) -> np.ndarray | None:
    """The bounds policy: the scene's ``(2, 3)`` ground-truth box (world metres) where the tracker's
    map frame is the world's, else None."""
    return sequence.ground_truth.bounds() if tracker.map_frame_is_world else None


def assemble(cfg: RunConfig, device: torch.device) -> Components:
    """Every component of the run ``cfg`` describes."""
    sequence, tracker = build_tracking(cfg, device)
    mapper = build("mapper", cfg.mapper, seed=cfg.seed, device=device, bounds=mapper_bounds(sequence, tracker))
    return Components(sequence, tracker, mapper, Evaluator(sequence, cfg.eval, device), device)
