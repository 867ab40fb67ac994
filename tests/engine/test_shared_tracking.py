"""Runs that differ only in what they do with the tracker's output track once (toy components)."""

import json

import pytest
import torch

import toy_components
from nerfslam.config import load_experiment
from nerfslam.engine import shared_tracking
from nerfslam.engine.experiment import run_experiment
from nerfslam.engine.run import run
from nerfslam.engine.shared_tracking import RecordingTracker, ReplayedTracker, group_of, grouped

PACKET_FIELDS = ("frame_ids", "poses", "pose_covariances", "images", "depths", "depth_variances")


@pytest.fixture
def experiment(tmp_path):
    """Three offline runs: two mappers on one tracking (first and last) and a third on another tracker's."""
    return toy_components.write_toy_experiment(
        tmp_path / "shared.yaml", "shared", trainer={"mode": "offline", "max_steps": 6, "eval_every_steps": 3},
        eval={"held_out_stride": 1},
        sweep={"variants": {"slow": {"mapper.rate": 0.05}, "other tracker": {"tracker.every": 4, "mapper.rate": 0.5},
                            "fast": {"mapper.rate": 0.5}}})


@pytest.fixture
def tracked_frames(monkeypatch):
    """Frame indices that toy trackers were called on, per tracker instance."""
    calls: dict[int, list[int]] = {}
    track = toy_components.ToyTracker.track

    def counting(self, frame):
        calls.setdefault(id(self), []).append(frame.index)
        return track(self, frame)

    monkeypatch.setattr(toy_components.ToyTracker, "track", counting)
    return calls


def test_only_offline_runs_share_and_the_mapper_does_not_split_a_group(experiment):
    slow, other, fast = load_experiment(experiment).runs
    assert group_of(slow.config) == group_of(fast.config) != group_of(other.config)
    assert [spec.label for spec in grouped([slow, other, fast])] == ["slow", "fast", "other tracker"]
    for key, value in (("trainer.mode", "concurrent"), ("trainer.mode", "interleaved")):
        assert group_of(load_experiment(experiment, [f"{key}={value}"]).runs[0].config) is None, key
    for key, value in (("seed", 1), ("dataset.frames", 10), ("covariance.name", "none"), ("threads", 1)):
        changed = load_experiment(experiment, [f"{key}={value}"]).runs[0].config
        assert group_of(changed) != group_of(slow.config), key


def test_a_replay_returns_the_recorded_packets_to_the_bit_and_the_trajectory(experiment, tmp_path):
    spec = load_experiment(experiment).runs[0]
    sequence = toy_components.ToySequence(spec.config.dataset)
    tracker = toy_components.ToyTracker(spec.config.tracker, ground_truth=sequence.ground_truth,
                                        intrinsics=sequence.intrinsics)
    recorder = RecordingTracker(tracker, tmp_path / "tracking", "g", "key", "first")
    frames = [sequence.observation(i) for i in range(len(sequence))]
    sent = [recorder.track(frame) for frame in frames[:5]]
    assert not (tmp_path / "tracking" / "g").exists()  # complete or not at all
    sent += [recorder.track(frame) for frame in frames[5:]] + [recorder.finish()]
    replay = ReplayedTracker(tmp_path / "tracking" / "g", like=tracker)
    replayed = [replay.track(frame) for frame in frames] + [replay.finish()]
    assert [p is None for p in replayed] == [p is None for p in sent] and sum(p is not None for p in sent) == 4
    for ours, theirs in zip(replayed, sent):
        if theirs is not None:
            assert ours.frame_index == theirs.frame_index and ours.intrinsics == theirs.intrinsics
            assert all(torch.equal(getattr(ours, f), getattr(theirs, f)) for f in PACKET_FIELDS)
    for ours, theirs in zip(replay.trajectory(), tracker.trajectory()):
        assert torch.equal(ours, theirs)
    assert replay.source["run_id"] == "first" and replay.source["tracking_s"] > 0
    with pytest.raises(RuntimeError, match=r"tracking.g.*frame 3.*delete the folder"):
        again = ReplayedTracker(tmp_path / "tracking" / "g", like=tracker)
        again.track(frames[0]), again.track(frames[3])


def test_a_sweep_tracks_each_group_once_maps_the_same_and_leaves_no_recording(experiment, tmp_path, tracked_frames):
    out = tmp_path / "out"
    outcomes = run_experiment(load_experiment(experiment), out, jobs=0, echo=lambda *_: None)
    assert all(o.ok for o in outcomes)
    assert [len(frames) for frames in tracked_frames.values()] == [12, 12]  # of 3 runs: 2 trackings
    results = {p.parent.name: json.loads(p.read_text()) for p in out.glob("runs/*/results.json")}
    assert "tracking_replayed_from" not in results["slow"] and "tracking_replayed_from" not in results["other-tracker"]
    assert results["fast"]["tracking_replayed_from"]["run_id"] == "slow"
    # The replaying run maps what the same run alone, tracking itself, maps.
    alone = json.loads((run(load_experiment(experiment).runs[2], tmp_path / "alone") / "results.json").read_text())
    assert results["fast"]["metrics"] == alone["metrics"] and results["fast"]["keyframes"] == alone["keyframes"] == 4
    assert not (out / "tracking").exists()


def test_a_recording_made_by_other_code_is_tracked_again_and_replaced(experiment, tmp_path, tracked_frames, monkeypatch):
    slow, _, fast = load_experiment(experiment).runs
    folder = tmp_path / "tracking"
    run(slow, tmp_path / "slow", shared_tracking=folder)
    monkeypatch.setattr(shared_tracking, "_code_digest", lambda: "changed")
    run(fast, tmp_path / "fast", shared_tracking=folder)
    assert len(tracked_frames) == 2  # the second run tracked too
    recording = json.loads((folder / group_of(fast.config) / shared_tracking.RECORDING).read_text())
    assert recording["run_id"] == fast.run_id
    assert "tracking_replayed_from" not in json.loads((tmp_path / "fast" / "results.json").read_text())
