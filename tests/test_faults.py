"""Fault injection: failed, crashed, killed and interrupted runs, two sweeps on one folder, and bad
command lines. After each, what is on disk is checked: nothing that had finished may be lost."""

import errno
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import toy_components  # noqa: F401
from nerfslam.cli import main
from nerfslam.config import load_experiment
from nerfslam.engine import out_folder, run_folder
from nerfslam.engine.experiment import run_experiment
from nerfslam.engine.out_folder import hold_experiment_folder

EXP = toy_components.THREE_VARIANT_SWEEP.format(name="fault_toy")
SLOW = ["dataset.sleep_s=0.15"]
"""~1.2 s of frame reading per run: time to kill or interrupt a sweep between runs."""


@pytest.fixture
def experiment(tmp_path):
    path = tmp_path / "fault_toy.yaml"
    path.write_text(EXP)
    return path


def quiet(*_):
    pass


def nerfslam_exp(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "nerfslam.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300, **kwargs)


def _default_sigint():
    """A sweep started from a terminal: SIGINT at its default.  An ignored SIGINT is inherited
    through exec, and CPython installs its KeyboardInterrupt handler only over the default, so a
    test process that ignores it (as this suite's process did in CI) would start a sweep deaf to
    Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_sweep(*args):
    return subprocess.Popen([sys.executable, "-m", "nerfslam.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)


def wait_for(path, timeout_s=120.0):
    deadline = time.time() + timeout_s
    while not path.exists() and time.time() < deadline:
        time.sleep(0.05)
    assert path.exists(), f"{path} never appeared"


def live_processes(session):
    """Pids of the live (not zombie) processes of ``session`` (Linux /proc)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == session and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def wait_for_no_process(session, timeout_s=15.0):
    deadline = time.time() + timeout_s
    while live_processes(session) and time.time() < deadline:
        time.sleep(0.1)
    assert not live_processes(session), f"processes of the killed sweep still run: {live_processes(session)}"


def finished(out):
    """``{run_id: results.json text}`` of the finished runs under ``out``."""
    return {p.parent.name: p.read_text() for p in sorted(out.glob("runs/*/results.json"))}


# --- reruns never destroy a finished run ---------------------------------------------------------

def test_failed_rerun_keeps_the_finished_run_with_its_error_beside_it_and_a_stale_row(experiment, tmp_path):
    out = tmp_path / "out"
    assert all(o.ok for o in run_experiment(load_experiment(experiment), out, ["no depth"], jobs=0, echo=quiet))
    before = finished(out)
    # a changed override (new hash) whose run fails at frame 5
    broken = load_experiment(experiment, ["dataset.fail_at=5"])
    [outcome] = run_experiment(broken, out, ["no depth"], jobs=0, echo=quiet)
    assert not outcome.ok and "broken on purpose" in outcome.message
    assert finished(out) == before
    run_dir = out / "runs" / "no-depth"
    assert "frame 5 is broken on purpose" in (run_dir / run_folder.FAILED_ATTEMPT / "error.txt").read_text()
    table = (out / "table.md").read_text()
    assert "## Stale results" in table and "`no-depth`" in table and "†" in table
    assert not list((out / "runs").glob(".*"))  # no staging folder left behind
    # the same rerun, fixed: swapped in; the old run, with the old failure, is kept aside, not deleted
    fixed = load_experiment(experiment, ["dataset.fail_at=-1", "trainer.max_steps=6"])
    lines = []
    assert all(o.ok for o in run_experiment(fixed, out, ["no depth"], jobs=0, echo=lines.append))
    assert json.loads((run_dir / "results.json").read_text())["config_hash"] == fixed.runs[0].config_hash
    assert not (run_dir / run_folder.FAILED_ATTEMPT).exists()
    assert "Stale" not in (out / "table.md").read_text()
    old_hash = json.loads(before["no-depth"])["config_hash"]
    kept = out / "replaced" / f"no-depth-{old_hash}"
    assert (kept / "results.json").read_text() == before["no-depth"]
    assert (kept / run_folder.FAILED_ATTEMPT / "error.txt").is_file()
    assert any("settings changed" in line and str(kept) in line for line in lines)
    assert f"moves to {kept}" in (run_dir / "log.txt").read_text()
    assert not logging.getLogger("nerfslam").handlers  # the run's log.txt and console handlers are gone


def test_a_swap_cut_after_its_second_rename_keeps_a_replaced_run_of_other_settings(experiment, tmp_path, capsys):
    out = tmp_path / "out"
    run_experiment(load_experiment(experiment), out, ["no depth"], jobs=0, echo=quiet)
    before = finished(out)["no-depth"]
    assert main([str(experiment), "trainer.max_steps=6", "--variant", "no depth", "--out", str(out), "--dry-run"]) == 0
    assert "to run; its settings changed since its finished run" in capsys.readouterr().out
    changed = load_experiment(experiment, ["trainer.max_steps=6"])
    run_experiment(changed, out, ["no depth"], jobs=0, echo=quiet)
    run_dir = out / "runs" / "no-depth"
    kept = out / "replaced" / f"no-depth-{json.loads(before)['config_hash']}"
    os.replace(kept, run_folder._previous_dir(run_dir))  # as if killed before the old run was put aside
    run_folder.recover(run_dir)
    assert (kept / "results.json").read_text() == before
    assert json.loads((run_dir / "results.json").read_text())["config_hash"] == changed.runs[0].config_hash


def test_crashed_rerun_process_keeps_the_finished_run(experiment, tmp_path):
    out = tmp_path / "out"
    run_experiment(load_experiment(experiment), out, ["raw depth"], jobs=0, echo=quiet)
    before = finished(out)
    crashing = load_experiment(experiment, ["mapper.crash_step=3"])  # os._exit(3) mid-run
    [outcome] = run_experiment(crashing, out, ["raw depth"], jobs=1, echo=quiet)
    assert not outcome.ok and "exit code 3" in outcome.message
    assert finished(out) == before
    error = out / "runs" / "raw-depth" / run_folder.FAILED_ATTEMPT / "error.txt"
    assert "exit code 3" in error.read_text()


def test_failure_with_no_finished_run_takes_the_run_folder(experiment, tmp_path):
    out = tmp_path / "out"
    broken = load_experiment(experiment, ["dataset.fail_at=2"])
    [outcome] = run_experiment(broken, out, ["weighted depth"], jobs=0, echo=quiet)
    run_dir = out / "runs" / "weighted-depth"
    assert not outcome.ok and (run_dir / "error.txt").is_file() and not (run_dir / "results.json").exists()
    assert "## Failed runs" in (out / "table.md").read_text()


def test_swap_cut_between_its_two_renames_is_repaired(experiment, tmp_path):
    out = tmp_path / "out"
    exp = load_experiment(experiment)
    run_experiment(exp, out, ["no depth"], jobs=0, echo=quiet)
    before = finished(out)
    run_dir = out / "runs" / "no-depth"
    os.replace(run_dir, run_folder._previous_dir(run_dir))  # killed after the first rename
    lines = []
    run_experiment(exp, out, ["no depth"], jobs=0, echo=lines.append)
    assert "skip no-depth (no depth): finished" in lines and finished(out) == before


@pytest.mark.parametrize("mode", ["interleaved", "concurrent"])
def test_sweep_killed_with_sigkill_resumes_and_a_killed_rerun_loses_nothing(experiment, tmp_path, mode):
    out = tmp_path / "out"
    slow = [*SLOW, f"trainer.mode={mode}"]
    process = start_sweep(experiment, *slow, "--out", out)
    wait_for(out / "runs" / "no-depth" / "results.json")
    os.kill(process.pid, signal.SIGKILL)  # the sweep alone, not its process group
    process.wait()
    wait_for_no_process(process.pid)  # the run process dies with the sweep, and its fork server with it
    before = finished(out)
    assert "no-depth" in before and "weighted-depth" not in before
    result = nerfslam_exp(experiment, *slow, "--out", out)
    assert result.returncode == 0, result.stderr
    for run_id in before:
        assert f"skip {run_id}" in result.stdout
    done = finished(out)
    assert {k: done[k] for k in before} == before and len(done) == 3
    # A forced rerun killed mid-way: the finished runs are all still there.
    process = start_sweep(experiment, *slow, "--out", out, "--force")
    wait_for(out / "runs" / ".no-depth.partial" / "log.txt")
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    wait_for_no_process(process.pid)
    assert finished(out) == done
    assert "**no depth**" in (out / "table.md").read_text()
    # half-written files only inside the killed attempt's staging folder, which the next one removes
    assert all(".partial" in str(p.relative_to(out)) for p in out.rglob(".*.tmp*"))


def test_ctrl_c_ends_the_sweep_cleanly_and_a_rerun_resumes(experiment, tmp_path):
    out = tmp_path / "out"
    process = start_sweep(experiment, *SLOW, "--out", out)
    wait_for(out / "runs" / "no-depth" / "results.json")
    os.killpg(process.pid, signal.SIGINT)  # what a terminal sends on Ctrl-C: the whole group
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130 and "interrupted; rerun to resume" in stderr
    assert "Traceback" not in stderr
    before = finished(out)
    assert "no-depth" in before and not list(out.glob("runs/*/error.txt"))
    result = nerfslam_exp(experiment, *SLOW, "--out", out)
    assert result.returncode == 0 and "skip no-depth" in result.stdout and len(finished(out)) == 3


# --- one sweep per folder ------------------------------------------------------------------------

HOLDER = textwrap.dedent("""
    import sys, time
    from nerfslam.engine.out_folder import hold_experiment_folder
    with hold_experiment_folder(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(120)
""")


def test_second_sweep_on_a_folder_exits_at_once_naming_the_holder_and_a_dead_holder_is_taken_over(experiment,
                                                                                                 tmp_path, capsys):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        start = time.perf_counter()
        assert main([str(experiment), "--out", str(out)]) == 2
        assert time.perf_counter() - start < 10
        err = capsys.readouterr().err
        assert f"pid {holder.pid}" in err and "another nerfslam-exp" in err
        assert not (out / "runs").exists()
    finally:
        holder.kill()
        holder.wait()
    # the dead holder's lock file is still there, with its pid: taken over
    assert (out / out_folder.LOCK_NAME).read_text().strip() == str(holder.pid)
    with hold_experiment_folder(out):
        assert (out / out_folder.LOCK_NAME).read_text().strip() == str(os.getpid())


# --- a command line that fails cleanly -----------------------------------------------------------

@pytest.mark.parametrize("jobs", ["0", "-1", "two"])
def test_jobs_must_be_a_positive_whole_number(experiment, jobs, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([str(experiment), "--jobs", jobs])
    assert exit_.value.code == 2 and "--jobs" in capsys.readouterr().err


def test_overrides_may_follow_options(experiment, tmp_path, capsys):
    assert main([str(experiment), "--out", str(tmp_path / "o"), "--dry-run", "dataset.frames=6", "--variant",
                 "raw*", "trainer.max_steps=3"]) == 0
    out = capsys.readouterr().out
    overridden = load_experiment(experiment, ["dataset.frames=6", "trainer.max_steps=3"]).runs[1]
    assert f"- raw-depth  [raw depth]  hash {overridden.config_hash}  to run" in out


def test_top_level_help_lists_the_run_options(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for option in ("--out", "--jobs", "--variant", "--dry-run", "--force", "--in-process"):
        assert option in out


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1
    return err


def test_out_that_is_a_file_is_a_one_line_error(experiment, tmp_path, capsys):
    path = tmp_path / "a_file"
    path.write_text("x")
    assert main([str(experiment), "--out", str(path)]) == 2
    assert "is a file" in _one_line_error(capsys)


@pytest.mark.parametrize("code, words", [(errno.EACCES, "not writable"), (errno.EROFS, "not writable"),
                                         (errno.ENOSPC, "no space left")])
def test_unwritable_or_full_out_is_a_one_line_error(experiment, tmp_path, capsys, monkeypatch, code, words):
    # Injected, since root (as in CI) may write into a read-only folder and no disk here is full.
    def refuse(*_, **__):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(out_folder, "open", refuse, raising=False)
    assert main([str(experiment), "--out", str(tmp_path / "o")]) == 2
    err = _one_line_error(capsys)
    assert words in err and str(tmp_path / "o") in err


def test_launcher_refuses_negative_jobs_instead_of_hanging(experiment, tmp_path):
    with pytest.raises(ValueError, match="jobs must be >= 0"):
        run_experiment(load_experiment(experiment), tmp_path / "o", jobs=-1, echo=quiet)


# --- feedback --------------------------------------------------------------------------------------

class FakeTerminal:
    def __init__(self, tty=True):
        self.text, self.tty = "", tty

    def write(self, text):
        self.text += text

    def flush(self):
        pass

    def isatty(self):
        return self.tty


def test_progress_line_shows_frames_steps_metrics_and_eta_on_a_terminal_only(monkeypatch):
    from nerfslam.config.schema import TrainerConfig
    from nerfslam.engine.callbacks import RunState
    from nerfslam.engine.loggers import ProgressLine

    monkeypatch.delenv("CI", raising=False)
    assert ProgressLine.wanted(FakeTerminal()) and not ProgressLine.wanted(FakeTerminal(tty=False))
    monkeypatch.setenv("CI", "true")
    assert not ProgressLine.wanted(FakeTerminal())
    terminal = FakeTerminal()
    line = ProgressLine(TrainerConfig(max_steps=1000, max_time_s=100), "raw depth", 1, 3, stream=terminal)
    state = RunState(run_dir=None, run_id="raw-depth", label="raw depth", frame_count=200, frames_tracked=50,
                     tracking_s=5.0, step=10, mapping_s=20.0,
                     last_metrics={"train_views": {"psnr": 25.5, "depth_l1_cm": 12.34}})
    # 150 frames at 0.1 s, then 80 s of the time budget (sooner than 990 steps at 2 s)
    assert line.eta_s(state) == pytest.approx(15.0 + 80.0)
    line.on_evaluate(state, state.last_metrics)
    shown = terminal.text.split("\r")[-1]
    for part in ("run 2/3 raw depth", "frames 50/200", "steps 10", "PSNR 25.50 dB", "L1 12.3 cm", "ETA 1m35s"):
        assert part in shown
    # concurrent: the mapping during tracking is free; 100 s of mapping follow the last frame
    concurrent = ProgressLine(TrainerConfig(mode="concurrent", max_steps=1000, max_time_s=100), "ours", stream=terminal)
    assert concurrent.eta_s(state) == pytest.approx(15.0 + 100.0)
    state.tracking_done, state.mapping_s_at_tracking_end, state.mapping_s = True, 20.0, 50.0
    assert concurrent.eta_s(state) == pytest.approx(70.0)


def test_convergence_plot_of_a_single_evaluation_has_markers_and_an_axis_from_zero():
    from nerfslam.report.collect import RunResult
    from nerfslam.report.plots import convergence_figure

    curve = {"Iter": np.array([200.0]), "Dt": np.array([1.5]), "PSNR": np.array([21.0]), "L1": np.array([4.0]),
             "HeldOut_PSNR": np.array([np.nan]), "HeldOut_L1": np.array([np.nan])}
    run = RunResult("a", "TSDF", "diorama", 0, {}, None, None, "smoke", curve)
    figure = convergence_figure([run])
    for ax in figure.axes[:2]:
        [line] = ax.get_lines()
        assert line.get_marker() == "o"
        left, right = ax.get_xlim()
        assert left == 0 and right > 200


# --- evaluation failures are recorded, not fatal ---------------------------------------------------

def test_mirrored_trajectory_is_reported_and_the_run_still_finishes(experiment, tmp_path):
    exp = load_experiment(experiment, ["tracker.mirror=true"])
    [outcome] = run_experiment(exp, tmp_path / "out", ["no depth"], jobs=0, echo=quiet)
    assert outcome.ok, outcome.message
    results = json.loads((tmp_path / "out" / "runs" / "no-depth" / "results.json").read_text())
    assert results["status"] == "ok" and "mirrored" in results["metrics"]["alignment_error"]
    assert "mirrored" in results["metrics"]["tracker_alignment_error"]
    assert results["metrics"]["held_out"]["psnr"] > 0  # held-out views were still rendered and scored


def test_failed_scheduled_evaluation_is_a_row_of_metrics_csv_and_the_run_goes_on(experiment, tmp_path):
    import csv

    exp = load_experiment(experiment, ["mapper.render_fails_at_step=5"])
    [outcome] = run_experiment(exp, tmp_path / "out", ["raw depth"], jobs=0, echo=quiet)
    assert outcome.ok, outcome.message
    rows = list(csv.DictReader((tmp_path / "out" / "runs" / "raw-depth" / "metrics.csv").open()))
    assert [r["Iter"] for r in rows] == ["5", "10", "10"]
    assert "scheduled evaluation at step 5" in rows[0]["EvalError"] and "broken on purpose" in rows[0]["EvalError"]
    assert rows[0]["PSNR"] == "" and rows[1]["EvalError"] == "" and float(rows[1]["PSNR"]) > 0


def test_failed_final_evaluation_writes_a_partial_results_json_and_keeps_the_finished_run(experiment, tmp_path):
    out = tmp_path / "out"
    run_experiment(load_experiment(experiment), out, ["weighted depth"], jobs=0, echo=quiet)
    before = finished(out)
    broken = load_experiment(experiment, ["mapper.render_fails_at_step=10"])  # the last step: the final eval
    [outcome] = run_experiment(broken, out, ["weighted depth"], jobs=0, echo=quiet)
    assert not outcome.ok and "final evaluation at step 10" in outcome.message
    assert finished(out) == before  # the earlier finished run stays
    attempt = out / "runs" / "weighted-depth" / run_folder.FAILED_ATTEMPT
    partial = json.loads((attempt / "results.json").read_text())
    assert partial["status"] == "partial" and "broken on purpose" in partial["error"]
    assert partial["metrics"]["tracker_ate_rmse_cm"] == pytest.approx(0.0, abs=1e-4)  # the rest was written
    # with no earlier run, the partial run is listed as failed in the table
    fresh = tmp_path / "fresh"
    run_experiment(broken, fresh, ["weighted depth"], jobs=0, echo=quiet)
    assert "## Failed runs" in (fresh / "table.md").read_text()
