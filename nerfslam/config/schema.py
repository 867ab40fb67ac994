"""The run configuration: fixed sections as dataclasses, components selected by name.

A run config is what one run of tracker -> covariances -> mapper needs.  The component groups
(``dataset``, ``tracker``, ``covariance``, ``mapper``) hold the registered component's own config
dataclass (see :mod:`nerfslam.config.registry`); the other sections are fixed.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from nerfslam.config.errors import ConfigError



@dataclasses.dataclass
class TrainerConfig:
    """The run loop: how frames reach the tracker and how long the mapper works (see
    :mod:`nerfslam.engine.trainer` for the three modes)."""

    mode: Literal["offline", "interleaved", "concurrent"] = "interleaved"
    """``offline``: the whole sequence is tracked before mapping starts.  ``interleaved``:
    ``frames_per_step`` frames, then one mapper step, in one thread.  ``concurrent``: the tracker runs
    in a thread of its own and the mapper trains on what has arrived, as in the paper's system."""
    max_steps: int = 1000
    """Mapper steps at most.  Offline and interleaved: the run stops at the first budget spent once the
    last frame is tracked.  Concurrent: a cap on all steps, during tracking included."""
    max_time_s: float = 0.0
    """Mapping-time budget in seconds, excluding evaluation.  Offline and interleaved: of all mapping,
    0 = no time limit.  Concurrent: of mapping after the last frame, 0 = stop with the tracker."""
    frames_per_step: int = 1
    """Interleaved mode: frames fed to the tracker before each mapper step."""
    realtime: bool = False
    """Frames arrive at the sequence's own rate (its timestamps) instead of as fast as the tracker
    takes them; interleaved and concurrent modes only."""
    realtime_policy: Literal["queue", "drop"] = "queue"
    """When the tracker falls behind real time: ``queue`` tracks every frame, late (latency grows);
    ``drop`` skips to the newest frame that has arrived (``timing.frames_dropped`` counts the rest)."""
    eval_every_steps: int = 0
    """Evaluate every this many mapper steps (0 = off); the end of a run always evaluates."""
    eval_every_s: float = 0.0
    """Evaluate every this many seconds of mapping time (0 = off)."""
    progress: bool = True
    """Show a live progress line when stderr is a terminal (never under CI)."""

    def __post_init__(self) -> None:
        for key in ("max_steps", "max_time_s", "eval_every_steps", "eval_every_s"):
            if not getattr(self, key) >= 0:
                raise ConfigError(f"trainer.{key}: must be non-negative, got {getattr(self, key)!r}")
        if not self.frames_per_step >= 1:
            raise ConfigError(f"trainer.frames_per_step: must be at least 1, got {self.frames_per_step!r} "
                              "(to track the whole sequence before mapping, set trainer.mode: offline)")
        if self.realtime and self.mode == "offline":
            raise ConfigError("trainer.realtime: needs trainer.mode interleaved or concurrent (offline tracks "
                              "every frame before mapping starts)")


PROTOCOLS = ("train_views", "held_out", "novel_views")
"""The evaluation protocols (:mod:`nerfslam.eval.protocols`), in table order; ``results.json``
holds one section of metrics per protocol a run scored."""


@dataclasses.dataclass
class EvalConfig:
    """Which views are rendered and compared to ground truth, and at what resolution."""

    protocols: list[str] = dataclasses.field(default_factory=lambda: ["train_views", "held_out", "novel_views"])
    """Protocols to report: ``train_views`` (keyframes from refined poses) and ``held_out``
    (non-keyframes from ground-truth poses mapped into the map by the Sim(3) alignment)."""
    width: int = 0
    """Evaluation resolution (0 = the dataset's); intrinsics are scaled to it."""
    height: int = 0
    """Evaluation height (0 = the dataset's)."""
    held_out_stride: int = 5
    """Evaluate every this-many-th non-keyframe frame in ``held_out``."""
    max_views: int = 0
    """Most views per protocol in the final evaluation, evenly spread (0 = all)."""
    schedule_views: int = 4
    """Views per protocol in the evaluations during the run (convergence curves); cheaper than the
    final one, evenly spread."""
    schedule_pixel_stride: int = 3
    """The evaluations during the run score every this-many-th pixel in each direction of each view
    (a render costs its pixels; :meth:`~nerfslam.geometry.camera.Intrinsics.subsampled`): the
    convergence curves' PSNR and Depth L1 are then estimates over a regular pixel sample, and their
    SSIM that of the subsampled images.  The final evaluation scores every pixel."""
    mesh_metrics: bool = True
    """At the end of a run, mesh the map and score it against the dataset's ground-truth mesh, when
    it ships one (``metrics.mesh``: accuracy, completion, completion ratio; see
    :mod:`nerfslam.eval.mesh_metrics`)."""
    mesh_resolution: int = 256
    """Voxels along the longest side of the scene box when a NeRF is meshed (the fusion mappers'
    meshes keep their own grid)."""

    def __post_init__(self) -> None:
        unknown = [p for p in self.protocols if p not in PROTOCOLS]
        if unknown:
            raise ConfigError(f"eval.protocols: unknown protocol {unknown[0]!r}; known: {', '.join(PROTOCOLS)}")
        if not self.schedule_pixel_stride >= 1:
            raise ConfigError(f"eval.schedule_pixel_stride: must be at least 1, got {self.schedule_pixel_stride!r}")
        for key in ("width", "height", "held_out_stride", "max_views", "schedule_views"):
            if not getattr(self, key) >= 0:
                raise ConfigError(f"eval.{key}: must be non-negative, got {getattr(self, key)!r}")
        if not self.mesh_resolution >= 8:
            raise ConfigError(f"eval.mesh_resolution: must be at least 8, got {self.mesh_resolution!r}")


@dataclasses.dataclass
class LogConfig:
    """What a run writes besides metrics.csv and results.json."""

    tensorboard: bool = True
    """Write TensorBoard event files when tensorboard is installed."""
    snapshot_frames: list[int] = dataclasses.field(default_factory=list)
    """Frames rendered from their ground-truth poses (Sim(3)-aligned into the map) into
    ``renders/`` at each of ``snapshot_times_s`` and at the end of the run (the figures' views)."""
    snapshot_times_s: list[float] = dataclasses.field(default_factory=list)
    """Mapping times (seconds) at which ``snapshot_frames`` are rendered."""
    save_keyframes: bool = False
    """Save the tracker's last packet (window images, depths, variances, poses) as ``keyframes.npz``,
    and the map's render of its newest keyframe (what Fig. 1 shows) in ``renders/``."""
    save_mapper: bool = True
    """Let the mapper write its artefacts (mesh, checkpoint) into the run folder."""
    save_mesh: bool = False
    """Write the map's mesh in the world frame as ``mesh_world.ply`` (+ ``mesh_world.json``), as
    ``nerfslam-exp export`` does (:mod:`nerfslam.mesh.export`)."""


@dataclasses.dataclass
class RunConfig:
    """One run: the experiment it belongs to, the components, and the fixed sections."""

    name: str = "experiment"
    """Experiment name: the default output folder is ``runs/<name>``."""
    description: str = ""
    """Free text shown in reports."""
    seed: int = 0
    """Seeds python, numpy and torch at the start of the run."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where tensors live: ``auto`` picks CUDA when present."""
    threads: int = 0
    """Threads for torch's and OpenCV's operations (0 = their defaults; in ``trainer.mode: concurrent``,
    1, so that the tracker and the mapper each take one core; N gives each of them N)."""
    plugins: list[str] = dataclasses.field(default_factory=list)
    """Modules imported before the config is validated, so that the components they register can be
    named (e.g. ``[my_lab.trackers]``); they must be importable (installed or on PYTHONPATH)."""
    dataset: Any = None
    tracker: Any = None
    covariance: Any = None
    mapper: Any = None
    trainer: TrainerConfig = dataclasses.field(default_factory=TrainerConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    log: LogConfig = dataclasses.field(default_factory=LogConfig)
