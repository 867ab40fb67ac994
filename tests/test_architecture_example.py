"""docs/architecture.md's worked example runs: its tracker replays a trajectory file through a whole
run, and the run recovers that trajectory."""

import json
import re
import sys
import types
from pathlib import Path

import pytest

import toy_components
from nerfslam.config import load_experiment
from nerfslam.data.formats.tum import write_tum_trajectory
from nerfslam.engine.run import run

DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


@pytest.fixture()
def replay_module(monkeypatch):
    code = re.search(r"```python\n# my_lab/replay.py\n(.*?)```", DOC.read_text(), re.S).group(1)
    module = types.ModuleType("my_lab_replay")
    monkeypatch.setitem(sys.modules, "my_lab_replay", module)
    exec(compile(code, str(DOC), "exec"), module.__dict__)
    return module


def test_the_worked_example_replays_a_trajectory_through_a_run(tmp_path, replay_module):
    exp = toy_components.write_toy_experiment(
        tmp_path / "replay.yaml", "replay", tracker={"name": "replay", "keyframe_every": 3},
        trainer={"max_steps": 5, "mode": "offline"}, eval={"held_out_stride": 1})
    spec = load_experiment(exp).runs[0]
    sequence = toy_components.ToySequence(spec.config.dataset)
    # the "other system's" file: the ground truth, on a clock 4 ms off the frames' (the toy camera
    # slides along a line, so a Sim(3) cannot be aligned away: the poses are compared as given)
    write_tum_trajectory(tmp_path / "other.txt", sequence.timestamps + 0.004, sequence.ground_truth.poses)
    spec = load_experiment(exp, [f"tracker.path={tmp_path / 'other.txt'}"]).runs[0]
    results = json.loads((run(spec, tmp_path / "out") / "results.json").read_text())
    assert results["keyframes"] == 4 and results["status"] == "ok"
    assert results["metrics"]["tracker_ate_rmse_cm"] < 1e-3
