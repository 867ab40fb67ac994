"""The run loop's three modes (offline, interleaved, concurrent) and real-time replay, with toy components."""

import json
import threading

import numpy as np
import pytest
import torch

import toy_components
from nerfslam.config import load_experiment
from nerfslam.config.errors import ConfigError
from nerfslam.engine.callbacks import Callback
from nerfslam.engine.frame_stream import FrameStream
from nerfslam.engine.run import run



def write_experiment(tmp_path):
    return toy_components.write_toy_experiment(tmp_path / "toy_modes.yaml", "toy_modes", trainer={
        "max_steps": 20, "eval_every_steps": 0}, eval={"held_out_stride": 1})


class PacketRecorder(Callback):
    """What reached the mapper: each packet's frame ids and poses."""

    def __init__(self):
        self.packets = []

    def on_keyframe(self, state, packet):
        self.packets.append((packet.frame_ids.tolist(), packet.poses.clone()))


def run_toy(tmp_path, *overrides, callbacks=()):
    spec = load_experiment(write_experiment(tmp_path), list(overrides)).runs[0]
    run_dir = tmp_path / "out" / "_".join(o.replace("=", "-") for o in overrides)
    return run(spec, run_dir, extra_callbacks=list(callbacks))


def results_of(run_dir):
    return json.loads((run_dir / "results.json").read_text())


def test_slow_mapper_never_delays_a_fast_tracker_in_concurrent_mode(tmp_path):
    slow = ["mapper.step_s=0.5", "trainer.max_time_s=1"]
    interleaved = results_of(run_toy(tmp_path, "trainer.mode=interleaved", *slow))["timing"]
    concurrent = results_of(run_toy(tmp_path, "trainer.mode=concurrent", *slow))["timing"]
    # interleaved: the tracker waits for a 0.5 s step after each of its 12 frames
    assert interleaved["tracking_wall_s"] > 3.0
    # concurrent: all 12 frames are through before the first step ends
    assert concurrent["tracking_wall_s"] < 0.5
    assert concurrent["tracking_fps"] > 10 * interleaved["tracking_fps"]


def test_concurrent_budget_is_mapping_after_the_last_frame_and_zero_stops_with_the_tracker(tmp_path):
    common = ["trainer.mode=concurrent", "dataset.sleep_s=0.02", "mapper.step_s=0.01", "trainer.max_steps=100000"]
    after = results_of(run_toy(tmp_path, *common, "trainer.max_time_s=0.3"))
    assert after["mode"] == "concurrent"
    rates = after["timing"]["mapping_steps_per_s"]
    assert rates["during_tracking"] > 0 and rates["after_tracking"] > 0
    assert 0.3 <= after["timing"]["mapping_after_tracking_s"] < 0.3 + 0.2
    stop = results_of(run_toy(tmp_path, *common, "trainer.max_time_s=0"))
    assert stop["timing"]["mapping_after_tracking_s"] == 0 and stop["timing"]["mapping_steps_per_s"]["after_tracking"] is None
    assert 0 < stop["steps"] < 100000


def test_concurrent_and_offline_runs_receive_the_same_tracker_output(tmp_path):
    """Concurrent results depend on timing, the tracker's own output must not."""
    outputs = {}
    for mode in ("offline", "interleaved", "concurrent"):
        recorder = PacketRecorder()
        run_toy(tmp_path, f"trainer.mode={mode}", "dataset.sleep_s=0.01", callbacks=[recorder])
        outputs[mode] = recorder.packets
    reference = outputs["offline"]
    assert [ids for ids, _ in reference] == [[0], [0, 3], [0, 3, 6], [0, 3, 6, 9]]
    for mode in ("interleaved", "concurrent"):
        assert [ids for ids, _ in outputs[mode]] == [ids for ids, _ in reference]
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(outputs[mode], reference))


@pytest.mark.parametrize("failing, words", [
    ("tracker.fail_at=7", "the tracker failed on frame 7: RuntimeError: toy tracker: broken on purpose"),
    ("mapper.fails_at_step=3", "the mapper failed at step 3: RuntimeError: toy mapper: broken on purpose"),
])
def test_a_component_that_raises_in_a_concurrent_run_ends_it_with_an_error_naming_it(tmp_path, failing, words):
    raised = []
    threads = torch.get_num_threads()

    def attempt():
        try:
            run_toy(tmp_path, "trainer.mode=concurrent", "dataset.sleep_s=0.01", failing)
        except RuntimeError as error:
            raised.append(error)

    attempt_thread = threading.Thread(target=attempt, daemon=True)
    attempt_thread.start()
    attempt_thread.join(60)
    assert not attempt_thread.is_alive(), "the failed run hangs"
    assert len(raised) == 1 and words.split(":")[0] in str(raised[0])
    assert torch.get_num_threads() == threads  # a run ran on one thread per side; the next one gets them back
    error = next((tmp_path / "out").rglob("error.txt")).read_text()
    assert words in error.strip().splitlines()[-1]


def test_realtime_and_frames_per_step_settings_are_checked_at_load(tmp_path):
    path = write_experiment(tmp_path)
    with pytest.raises(ConfigError, match="trainer.realtime: needs trainer.mode"):
        load_experiment(path, ["trainer.mode=offline", "trainer.realtime=true"])
    with pytest.raises(ConfigError, match="trainer.mode: offline"):
        load_experiment(path, ["trainer.frames_per_step=0"])
    with pytest.raises(ConfigError, match="trainer.realtime_policy"):
        load_experiment(path, ["trainer.realtime_policy=skip"])


class FakeClock:
    """A clock that moves only when slept on or when the test advances it (a tracker's work)."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        assert seconds > 0
        self.now += seconds


class Stamped:
    def __init__(self, timestamps):
        self.timestamps = np.asarray(timestamps)
        self.read = []

    def __len__(self):
        return len(self.timestamps)

    def observation(self, i):
        self.read.append(i)
        return i


def test_realtime_replay_waits_for_each_frame_at_its_timestamp():
    clock = FakeClock()
    stream = FrameStream(Stamped([5.0, 5.1, 5.2, 5.3]), realtime=True, clock=clock, sleep=clock.sleep)
    arrivals = [(frame, arrival - 100.0) for frame, arrival in stream]  # a tracker that takes no time
    assert [f for f, _ in arrivals] == [0, 1, 2, 3]
    assert np.allclose([a for _, a in arrivals], [0.0, 0.1, 0.2, 0.3]) and clock.now == pytest.approx(100.3)


@pytest.mark.parametrize("policy, tracked, dropped", [("queue", [0, 1, 2, 3, 4, 5, 6], 0), ("drop", [0, 2, 5, 6], 3)])
def test_a_tracker_behind_real_time_queues_or_drops_frames(policy, tracked, dropped):
    """Frames every 0.1 s; the tracker takes 0.25 s per frame."""
    clock = FakeClock()
    sequence = Stamped(np.arange(7) * 0.1)
    stream = FrameStream(sequence, realtime=True, policy=policy, clock=clock, sleep=clock.sleep)
    got = []
    for frame, arrival in stream:
        got.append(frame)
        assert arrival <= clock.now  # never handed a frame before it arrived
        clock.now += 0.25
    assert got == tracked and stream.dropped == dropped
    assert sequence.read == tracked  # a dropped frame is never read
