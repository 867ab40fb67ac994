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
from nerfslam.interfaces import Frame, KeyframePacket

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


def test_a_sweep_run_one_run_at_a_time_still_tracks_each_group_once(experiment, tmp_path, tracked_frames):
    """reproduce_paper.py runs a sweep one run per call: the group's last member, alone in its call,
    replays the recording the first one left (it used to track again), and then nothing is left."""
    out, runs = tmp_path / "out", load_experiment(experiment)
    for spec in grouped(runs.runs):
        assert all(o.ok for o in run_experiment(runs, out, [spec.run_id], jobs=0, echo=lambda *_: None))
    assert [len(frames) for frames in tracked_frames.values()] == [12, 12]  # of 3 runs: 2 trackings
    fast = json.loads((out / "runs" / "fast" / "results.json").read_text())
    assert fast["tracking_replayed_from"]["run_id"] == "slow"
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


class _Sends:
    """A tracker that returns the given packets, one per frame."""

    map_frame_is_world, uses_ground_truth = False, False

    def __init__(self, packets):
        self.packets = iter(packets)

    def track(self, frame):
        return next(self.packets)

    def finish(self):
        return None

    def trajectory(self):
        return torch.zeros(0, dtype=torch.int64), torch.zeros(0, 4, 4)


def test_a_keyframe_re_sent_with_another_image_replays_with_that_image(tmp_path):
    intrinsics = toy_components.ToySequence(toy_components.ToyDatasetConfig()).intrinsics
    first, second, other = (torch.rand(1, intrinsics.height, intrinsics.width, 3) for _ in range(3))

    def packet(ids, images):
        k = len(ids)
        return KeyframePacket(frame_ids=torch.tensor(ids), poses=torch.eye(4).repeat(k, 1, 1),
                              pose_covariances=torch.eye(6).repeat(k, 1, 1), images=images, depths=None,
                              depth_variances=None, intrinsics=intrinsics, frame_index=ids[-1])

    sent = [packet([0], first), packet([0, 1], torch.cat([first, second])), packet([0, 1], torch.cat([other, second]))]
    frames = [Frame(i, 0.0, first[0].numpy(), None, None, intrinsics) for i in range(3)]
    recorder = RecordingTracker(_Sends(sent), tmp_path, "g", "key", "first")
    for frame in frames:
        recorder.track(frame)
    recorder.finish()
    replay = ReplayedTracker(tmp_path / "g", like=recorder)
    for frame, theirs in zip(frames, sent):
        ours = replay.track(frame)
        assert torch.equal(ours.images, theirs.images) and ours.depths is None
    assert len(list((tmp_path / "g").glob("image_*.pt"))) == 2  # written once each; the re-sent other image inline


def test_a_sibling_that_recorded_the_same_meanwhile_leaves_the_first_recording_in_place(experiment, tmp_path):
    spec = load_experiment(experiment).runs[0]
    sequence = toy_components.ToySequence(spec.config.dataset)
    frames = [sequence.observation(i) for i in range(len(sequence))]
    folder = tmp_path / "tracking"

    def recorder(run_id):
        tracker = toy_components.ToyTracker(spec.config.tracker, ground_truth=sequence.ground_truth,
                                            intrinsics=sequence.intrinsics)
        return RecordingTracker(tracker, folder, "g", "key", run_id)

    first, second = recorder("first"), recorder("second")
    second.staging = folder / ".g.other-process"  # as another process's would be
    second.staging.mkdir()
    for frame in frames:
        first.track(frame), second.track(frame)
    first.finish()
    replay = ReplayedTracker(folder / "g", like=first)  # a third run starts replaying it
    replay.track(frames[0])
    second.finish()
    assert json.loads((folder / "g" / shared_tracking.RECORDING).read_text())["run_id"] == "first"
    assert sum(replay.track(frame) is not None for frame in frames[1:]) == 3 and replay.finish() is None
    assert [p.name for p in folder.iterdir()] == ["g"]


def test_parallel_runs_of_a_group_finish_and_leave_no_recording(experiment, tmp_path):
    out = tmp_path / "out"
    outcomes = run_experiment(load_experiment(experiment), out, jobs=2, echo=lambda *_: None)
    assert all(o.ok for o in outcomes) and len(outcomes) == 3
    assert len(list(out.glob("runs/*/results.json"))) == 3 and not (out / "tracking").exists()


def test_the_fingerprint_follows_the_datasets_files_but_not_the_experiments_output_among_them(experiment, tmp_path):
    cfg = load_experiment(experiment).runs[0].config
    data = tmp_path / "data"
    (data / "rgb").mkdir(parents=True)
    (data / "rgb" / "0.png").write_bytes(b"frame")
    sequence = toy_components.ToySequence(cfg.dataset)
    sequence.source = data / "transforms.json"  # a file source: the files beside it count
    (data / "transforms.json").write_text("{}")
    key = shared_tracking.fingerprint(cfg, sequence, ignore=data / "out")
    (data / "out" / "tracking").mkdir(parents=True)
    (data / "out" / "tracking" / "packet.pt").write_bytes(b"a recording")
    assert shared_tracking.fingerprint(cfg, sequence, ignore=data / "out") == key
    (data / "rgb" / "0.png").write_bytes(b"another frame")
    assert shared_tracking.fingerprint(cfg, sequence, ignore=data / "out") != key
