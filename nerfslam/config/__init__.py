"""Experiment configuration: YAML with inheritance, dotted overrides, validation and sweeps."""

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import ComponentConfig, build, register
from nerfslam.config.schema import EvalConfig, LogConfig, RunConfig, TrainerConfig
from nerfslam.config.sweep import Experiment, RunSpec, config_hash, load_experiment

__all__ = [
    "ComponentConfig",
    "ConfigError",
    "EvalConfig",
    "Experiment",
    "LogConfig",
    "RunConfig",
    "RunSpec",
    "TrainerConfig",
    "build",
    "config_hash",
    "load_experiment",
    "register",
]
