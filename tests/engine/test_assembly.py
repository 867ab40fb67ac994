"""The assembly gives ground truth and ground-truth bounds only to the trackers that declare them."""

import dataclasses

import numpy as np
import pytest
import torch

import toy_components
from nerfslam.config import load_experiment
from nerfslam.config.registry import register
from nerfslam.engine.assembly import assemble, build_tracking


@dataclasses.dataclass
class SpyTrackerConfig(toy_components.ToyTrackerConfig):
    pass


@register("tracker", "spy_own_frame", SpyTrackerConfig)
class OwnFrameSpy(toy_components.ToyTracker):
    """A tracker with a map frame of its own that reads no ground truth: records what it was given."""

    map_frame_is_world = False
    uses_ground_truth = False

    def __init__(self, config, ground_truth=None, **context):
        super().__init__(config, ground_truth=ground_truth, **context)
        self.given_ground_truth = ground_truth


@register("tracker", "spy_undeclared", SpyTrackerConfig)
class UndeclaredSpy:
    def __init__(self, config, **_):
        pass


def config(tmp_path, tracker):
    path = toy_components.write_toy_experiment(tmp_path / "exp.yaml", "assembly", dataset={"frames": 6},
                                               tracker={"name": tracker})
    return load_experiment(path).runs[0].config


def test_only_a_tracker_that_declares_it_gets_ground_truth_and_the_true_bounds(tmp_path):
    oracle = assemble(config(tmp_path, "toy"), torch.device("cpu"))
    assert oracle.tracker.gt is oracle.sequence.ground_truth
    np.testing.assert_array_equal(oracle.mapper.bounds, oracle.sequence.ground_truth.bounds())
    own = assemble(config(tmp_path, "spy_own_frame"), torch.device("cpu"))
    assert own.tracker.given_ground_truth is None
    assert own.mapper.bounds is None


def test_a_tracker_that_declares_nothing_is_refused_by_name(tmp_path):
    with pytest.raises(TypeError, match=r"tracker 'spy_undeclared' \(UndeclaredSpy\) must declare .*map_frame_is_world, uses_ground_truth"):
        build_tracking(config(tmp_path, "spy_undeclared"), torch.device("cpu"))
