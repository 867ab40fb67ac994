"""The run loop, run folders, sweeps that resume and failures that stay contained (toy components)."""

import csv
import json

import pytest
import torch

import toy_components  # noqa: F401
from nerfslam.config import load_experiment
from nerfslam.engine.callbacks import Callback
from nerfslam.engine.experiment import run_experiment
from nerfslam.engine.run import run

@pytest.fixture
def experiment(tmp_path):
    return toy_components.write_toy_experiment(
        tmp_path / "toy_exp.yaml", "toy_exp", trainer={"max_steps": 20, "eval_every_steps": 5, "frames_per_step": 1},
        eval={"held_out_stride": 1}, sweep={"variants": {"slow": {"mapper.rate": 0.05}, "fast": {"mapper.rate": 0.5}}})


class Recorder(Callback):
    def __init__(self):
        self.calls = []

    def on_run_start(self, state):
        self.calls.append("start")

    def on_keyframe(self, state, packet):
        self.calls.append("keyframe")

    def on_evaluate(self, state, metrics):
        self.calls.append(("evaluate", state.step))

    def on_run_end(self, state):
        self.calls.append("end")


def test_run_folder_contents_and_hooks(experiment, tmp_path):
    spec = load_experiment(experiment).runs[1]
    recorder = Recorder()
    run_dir = run(spec, tmp_path / "out" / spec.run_id, extra_callbacks=[recorder])
    assert {"config.yaml", "metrics.csv", "results.json", "log.txt", "trajectory.txt", "toy_map.pt"} <= {
        p.name for p in run_dir.iterdir()}
    results = json.loads((run_dir / "results.json").read_text())
    assert results["variant"] == "fast" and results["config_hash"] == spec.config_hash
    assert results["scene"] == "toy12" and results["keyframes"] == 4 and results["frames"] == 12
    train, held = results["metrics"]["train_views"], results["metrics"]["held_out"]
    assert train["frames"] == [0, 3, 6, 9] and len(train["per_frame"]["psnr"]) == 4
    assert set(held["frames"]).isdisjoint(train["frames"]) and len(held["frames"]) == 8
    assert train["depth_l1_cm"] == pytest.approx(0.0, abs=1e-4)
    assert results["metrics"]["ate_rmse_cm"] == pytest.approx(0.0, abs=1e-4)
    assert results["mode"] == "interleaved" and results["peak_rss_mb"] > 0
    timing = results["timing"]
    assert timing["frames_dropped"] == 0 and timing["tracking_fps"] > 0
    # interleaved, one frame per step: every keyframe is used by the step right after its frame
    assert 0 < timing["keyframe_latency_s"]["median"] <= timing["keyframe_latency_s"]["max"] < timing["wall_s"]
    # hooks: start, 4 keyframes, evaluations every 5 steps and at the end, end
    assert recorder.calls[0] == "start" and recorder.calls[-1] == "end"
    assert recorder.calls.count("keyframe") == 4
    assert [c[1] for c in recorder.calls if isinstance(c, tuple)] == [5, 10, 15, 20, 20]
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert list(rows[0])[:4] == ["Iter", "Dt", "PSNR", "L1"] and len(rows) == 5
    psnrs = [float(r["PSNR"]) for r in rows]
    assert psnrs[-1] > psnrs[0]  # the toy mapper converges, so the curve must rise
    assert all(float(a["Dt"]) <= float(b["Dt"]) for a, b in zip(rows, rows[1:]))


@pytest.mark.parametrize("pixel_stride, final_renders", [(1, 4), (3, 12)])
def test_the_final_evaluation_does_not_render_again_what_the_last_scheduled_one_did(experiment, tmp_path, monkeypatch,
                                                                                   pixel_stride, final_renders):
    """The toy run evaluates at steps 5, 10, 15 and 20 (up to 4 train and 4 held-out views; 2
    keyframes by step 5) and then finally at step 20 (all 4 train and 8 held-out views): the map has
    not changed since the last scheduled evaluation, so at the same pixel stride the final one
    renders only the 4 views that one did not; scheduled renders on every third pixel are not the
    final's full ones, so then it renders all 12."""
    calls = []
    render = toy_components.ToyMapper.render
    monkeypatch.setattr(toy_components.ToyMapper, "render", lambda self, *args: calls.append(self.steps) or render(self, *args))
    run(load_experiment(experiment, [f"eval.schedule_pixel_stride={pixel_stride}"]).runs[1], tmp_path / "out")
    assert [calls.count(step) for step in (5, 10, 15, 20)] == [6, 8, 8, 8 + final_renders]


def test_same_config_same_metrics(experiment, tmp_path):
    spec = load_experiment(experiment).runs[0]
    a = json.loads((run(spec, tmp_path / "a") / "results.json").read_text())
    b = json.loads((run(spec, tmp_path / "b") / "results.json").read_text())
    assert a["metrics"] == b["metrics"]


def test_failed_run_writes_error_and_siblings_finish(experiment, tmp_path):
    exp = load_experiment(experiment, ["dataset.fail_at=5"])
    exp.runs[1] = load_experiment(experiment).runs[1]
    outcomes = run_experiment(exp, tmp_path / "out", jobs=0, echo=lambda *_: None)
    assert [o.ok for o in outcomes] == [False, True]
    failed = tmp_path / "out" / "runs" / exp.runs[0].run_id
    assert "frame 5 is broken on purpose" in (failed / "error.txt").read_text()
    assert not (failed / "results.json").exists()
    assert "broken on purpose" in outcomes[0].message


def test_crash_of_a_run_process_is_contained(experiment, tmp_path):
    exp = load_experiment(experiment)
    exp.runs[0] = load_experiment(experiment, ["mapper.crash_step=3"]).runs[0]
    outcomes = run_experiment(exp, tmp_path / "out", jobs=2, echo=lambda *_: None)
    assert [o.ok for o in outcomes] == [False, True]
    assert "exit code 3" in outcomes[0].message
    assert (tmp_path / "out" / "runs" / exp.runs[1].run_id / "results.json").is_file()


def test_parallel_runs_share_the_cores(experiment, tmp_path):
    """Two runs at once each take half of torch's threads (what their results.json records), not all."""
    exp = load_experiment(experiment)
    run_experiment(exp, tmp_path / "out", jobs=2, echo=lambda *_: None)
    used = {json.loads((tmp_path / "out" / "runs" / r.run_id / "results.json").read_text())["hardware"]["threads"]
            for r in exp.runs}
    assert used == {max(1, torch.get_num_threads() // 2)}


def test_a_run_process_starts_in_the_launching_processs_folder_and_environment(experiment, tmp_path, monkeypatch):
    """Run processes are forks of a server that imports once (Linux): each must still see the folder
    and environment of its launch, not those of the server's start (the first sweep of a session)."""
    exp = load_experiment(experiment)
    for mark in ("first", "second"):
        (tmp_path / mark).mkdir()
        monkeypatch.chdir(tmp_path / mark)
        monkeypatch.setenv(toy_components.PROCESS_MARK, mark)
        run_experiment(exp, tmp_path / mark / "out", jobs=1, patterns=["fast"], echo=lambda *_: None)
        seen = json.loads((tmp_path / mark / "out" / "runs" / "fast" / "process.json").read_text())
        assert seen == {"cwd": str(tmp_path / mark), "mark": mark}


def test_rerun_skips_finished_and_force_reruns(experiment, tmp_path):
    exp = load_experiment(experiment)
    out = tmp_path / "out"
    run_experiment(exp, out, jobs=0, echo=lambda *_: None)
    results = out / "runs" / exp.runs[0].run_id / "results.json"
    before = results.stat().st_mtime_ns
    lines = []
    run_experiment(exp, out, jobs=0, echo=lines.append)
    assert results.stat().st_mtime_ns == before and sum(line.startswith("skip ") for line in lines) == 2
    # a changed config (new hash) is not skipped
    changed = load_experiment(experiment, ["trainer.max_steps=10"])
    run_experiment(changed, out, jobs=0, patterns=["slow"], echo=lambda *_: None)
    assert results.stat().st_mtime_ns != before
    before = results.stat().st_mtime_ns
    run_experiment(changed, out, jobs=0, patterns=["slow"], force=True, echo=lambda *_: None)
    assert results.stat().st_mtime_ns != before


def test_time_budget_stops_mapping(experiment, tmp_path):
    spec = load_experiment(experiment, ["trainer.max_steps=1000000", "trainer.max_time_s=0.2",
                                        "trainer.eval_every_steps=0"]).runs[0]
    results = json.loads((run(spec, tmp_path / "r") / "results.json").read_text())
    assert 0.2 <= results["timing"]["mapping_s"] < 1.0 and results["steps"] < 1000000


def test_snapshots_render_chosen_frames_and_save_the_last_packet(experiment, tmp_path):
    import numpy as np

    spec = load_experiment(experiment, ["log.snapshot_frames=[4]", "log.snapshot_times_s=[0.0]",
                                        "log.save_keyframes=true"]).runs[1]
    run_dir = run(spec, tmp_path / "r")
    names = sorted(p.name for p in (run_dir / "renders").glob("*_frame0*"))
    assert names == ["final_frame00004.npz", "final_frame00004.png", "t00000s_frame00004.npz", "t00000s_frame00004.png"]
    final = np.load(run_dir / "renders" / "final_frame00004.npz")
    assert final["rgb"].shape == (12, 16, 3) and np.allclose(final["depth"], toy_components.WALL_Z)
    packet = np.load(run_dir / "keyframes.npz")
    assert packet["frame_ids"].tolist() == [0, 3, 6, 9] and packet["depths"].shape == (4, 12, 16)
    # The newest keyframe only (what Fig. 1 shows).
    assert sorted(p.name for p in (run_dir / "renders").glob("final_keyframe*")) == ["final_keyframe00009.npz"]
    keyframe = np.load(run_dir / "renders" / "final_keyframe00009.npz")
    assert keyframe["rgb"].shape == (12, 16, 3) and np.allclose(keyframe["depth"], toy_components.WALL_Z)
    with pytest.raises(ValueError, match="frame 99 is outside"):
        run(load_experiment(experiment, ["log.snapshot_frames=[99]"]).runs[0], tmp_path / "bad")


def test_submitit_local_executor_runs_the_same_function(experiment, tmp_path):
    pytest.importorskip("submitit")
    exp = load_experiment(experiment)
    outcomes = run_experiment(exp, tmp_path / "out", launcher="submitit", cluster="local", echo=lambda *_: None)
    assert [o.ok for o in outcomes] == [True, True]
    for spec in exp.runs:
        results = json.loads((tmp_path / "out" / "runs" / spec.run_id / "results.json").read_text())
        assert results["config_hash"] == spec.config_hash


def test_tensorboard_events_when_installed(experiment, tmp_path):
    pytest.importorskip("tensorboard")
    spec = load_experiment(experiment, ["log.tensorboard=true"]).runs[0]
    run_dir = run(spec, tmp_path / "r")
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))


def test_tensorboard_asked_for_but_not_installed_is_said(experiment, tmp_path, monkeypatch):
    from nerfslam.engine.loggers import TensorBoardLogger

    monkeypatch.setattr(TensorBoardLogger, "available", staticmethod(lambda: False))
    spec = load_experiment(experiment, ["log.tensorboard=true"]).runs[0]
    run_dir = run(spec, tmp_path / "r")
    assert not (run_dir / "tensorboard").exists()
    assert "log.tensorboard: tensorboard is not installed" in (run_dir / "log.txt").read_text()


def test_tracker_depth_metrics_rank_sigma_against_error():
    import numpy as np

    from nerfslam.eval.tracker_depth import tracker_depth_metrics

    rng = np.random.default_rng(0)
    gt = np.full((40, 50), 2.0, np.float32)
    sigma = rng.uniform(0.01, 0.3, gt.shape).astype(np.float32)
    depth = gt + sigma * rng.standard_normal(gt.shape).astype(np.float32)
    truth = type("GT", (), {"depth": lambda self, i: gt})()
    # depths reported in half-metre map units: the scale must bring them back before comparing
    calibrated = tracker_depth_metrics({0: (depth / 2, (sigma / 2) ** 2)}, truth, scale=2.0)
    assert calibrated["depth_uncertainty"]["spearman"] > 0.4
    assert calibrated["depth_uncertainty"]["error_below_median_sigma_cm"] < 0.5 * calibrated["depth_uncertainty"]["error_above_median_sigma_cm"]
    assert calibrated["depth_error_cm"]["mean"] == pytest.approx(np.abs(depth - gt).mean() * 100, rel=1e-4)
    # Gaussian errors of the predicted sigma fall within it 68 % of the time; sigmas 3x too large, 99.7 %
    assert calibrated["depth_uncertainty"]["within_1sigma"] == pytest.approx(0.6827, abs=0.02)
    inflated = tracker_depth_metrics({0: (depth, (3 * sigma) ** 2)}, truth, 1.0)
    assert inflated["depth_uncertainty"]["within_1sigma"] == pytest.approx(0.9973, abs=0.005)
    shuffled = tracker_depth_metrics({0: (depth, rng.permutation(sigma.ravel()).reshape(gt.shape) ** 2)}, truth, 1.0)
    assert abs(shuffled["depth_uncertainty"]["spearman"]) < 0.1
    assert calibrated["depth_error_cm"]["coverage"] == 1.0
    # a tracker that sends the left half only is judged on it, and its coverage says so
    half = np.where(np.arange(gt.shape[1]) < gt.shape[1] // 2, depth, 0.0)
    covered = tracker_depth_metrics({0: (half, np.where(half > 0, sigma**2, np.inf))}, truth, 1.0)
    assert covered["depth_error_cm"]["coverage"] == 0.5
    assert covered["depth_error_cm"]["mean"] == pytest.approx(np.abs(depth - gt)[:, : gt.shape[1] // 2].mean() * 100, rel=1e-4)
    # every pixel invalid under the packets' rule (depth 0, variance inf): nothing to compare
    assert tracker_depth_metrics({0: (np.zeros_like(depth), np.full_like(depth, np.inf))}, truth, 1.0) == {}


def test_uncertainty_deciles_match_calibrated_noise_and_expose_overconfident_pixels():
    import numpy as np

    from nerfslam.eval.tracker_depth import uncertainty_deciles

    rng = np.random.default_rng(1)
    gt = np.full((100, 100), 2.0)
    sigma = np.exp(rng.uniform(np.log(0.01), np.log(0.5), gt.shape))
    depth = gt + sigma * rng.standard_normal(gt.shape)
    truth = type("GT", (), {"depth": lambda self, i: gt})()
    calibrated = uncertainty_deciles({0: (depth / 2, (sigma / 2) ** 2)}, truth, scale=2.0)
    deciles = calibrated["deciles"]
    assert calibrated["pixels"] == gt.size and len(deciles["count"]) == 10
    # honest sigmas: the error of each tenth is its sigma (in metres, after the scale)
    assert np.allclose(deciles["error_rms"], deciles["sigma_rms"], rtol=0.1)
    shares = deciles["weight_share"]
    assert sum(shares) == pytest.approx(1.0) and shares == sorted(shares, reverse=True)
    assert calibrated["weighted_mean_error_cm"] < calibrated["mean_error_cm"]
    # A few pixels 1 m off that claim 1 cm: the weighted error shows it, the plain mean hardly.
    liars = rng.choice(gt.size, 50, replace=False)
    depth.flat[liars], sigma.flat[liars] = 3.0, 0.01
    fooled = uncertainty_deciles({0: (depth, sigma**2)}, truth, scale=1.0)
    assert fooled["mean_error_cm"] < 1.2 * calibrated["mean_error_cm"]
    assert fooled["weighted_mean_error_cm"] > 3 * calibrated["weighted_mean_error_cm"]
    # The loss's variance floor caps what a pixel can weigh.
    floored = uncertainty_deciles({0: (depth, sigma**2)}, truth, scale=1.0, variance_floor=0.05**2)
    assert floored["deciles"]["weight_share"][0] < fooled["deciles"]["weight_share"][0]


def test_keyframe_scale_drift_recovers_each_keyframes_scale_and_what_it_costs_the_sigmas():
    import numpy as np

    from nerfslam.eval.tracker_depth import keyframe_scale_drift, tracker_depth_metrics

    rng = np.random.default_rng(2)
    gt = np.full((60, 80), 2.0)
    truth = type("GT", (), {"depth": lambda self, i: gt})()
    drifts = np.array([0.95, 1.0, 1.02, 1.05])  # keyframe k's map is 1 / drift too deep
    depths = {}
    for k, drift in enumerate(drifts):
        sigma = np.exp(rng.uniform(np.log(0.005), np.log(0.05), gt.shape))
        depths[k] = ((gt + sigma * rng.standard_normal(gt.shape)) / drift / 2, (sigma / drift / 2) ** 2)
    report = keyframe_scale_drift(depths, truth, scale=2.0)
    assert report["keyframes"] == 4
    assert report["ratio_min"] == pytest.approx(0.95, abs=2e-3) and report["ratio_max"] == pytest.approx(1.05, abs=2e-3)
    assert report["ratio_std"] == pytest.approx(np.std(drifts), abs=2e-3)
    # Sigmas honest but for the drift: rescaled, 68 % within one sigma; as sent, far fewer.
    assert report["within_1sigma_rescaled"] == pytest.approx(0.68, abs=0.03)
    plain = tracker_depth_metrics(depths, truth, scale=2.0)["depth_uncertainty"]["within_1sigma"]
    assert plain < 0.45
    assert keyframe_scale_drift({}, truth, scale=1.0) == {}


def test_errors_by_depth_find_a_background_left_too_near():
    import numpy as np

    from nerfslam.eval.tracker_depth import errors_by_depth

    rng = np.random.default_rng(3)
    gt = np.repeat(np.linspace(1.0, 4.0, 80)[None, :], 60, axis=0)  # depth grows to the right
    truth = type("GT", (), {"depth": lambda self, i: gt})()
    depth = gt + 0.01 * rng.standard_normal(gt.shape)
    far = gt > 2.5
    depth[far] = 0.5 * gt[far]  # the far half at half its depth, as a BA that never moved it
    sigma = np.full(gt.shape, 0.02)
    groups = errors_by_depth({0: (depth / 2, (sigma / 2) ** 2)}, truth, scale=2.0)  # half-metre map units
    assert len(groups) == 4 and sum(g["share"] for g in groups) == pytest.approx(1.0)
    assert [g["gt_m"][0] for g in groups] == sorted(g["gt_m"][0] for g in groups)  # nearest first
    near, farthest = groups[0], groups[-1]
    assert near["median_ratio"] == pytest.approx(1.0, abs=0.01) and near["median_error_cm"] < 2
    assert farthest["median_ratio"] == pytest.approx(0.5, abs=0.01)
    assert farthest["median_error_cm"] == pytest.approx(50 * np.median(gt[gt >= groups[-1]["gt_m"][0]]), rel=0.01)
    assert near["median_sigma_cm"] == pytest.approx(2.0)
    assert errors_by_depth({0: (np.zeros_like(gt), np.full_like(gt, np.inf))}, truth, 1.0) == []


def test_a_runs_warnings_reach_stderr_one_line_each_and_log_txt_in_full(tmp_path, capsys):
    from nerfslam.engine.run import _attach_logs, log

    handlers = _attach_logs(tmp_path, "my-run")
    try:
        log.info("only in the file")
        log.warning("skipping 3 of 9 frames")
        try:
            raise ValueError("inner detail")
        except ValueError:
            log.exception("mesh export failed")
    finally:
        for handler in handlers:
            log.removeHandler(handler)
            handler.close()
    log.warning("after the run")
    err = capsys.readouterr().err
    assert "run my-run: WARNING skipping 3 of 9 frames" in err and "run my-run: ERROR mesh export failed" in err
    assert "only in the file" not in err and "Traceback" not in err and "run my-run: WARNING after the run" not in err
    text = (tmp_path / "log.txt").read_text()
    assert "only in the file" in text and "skipping 3 of 9 frames" in text and "ValueError: inner detail" in text
