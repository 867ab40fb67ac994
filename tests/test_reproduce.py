"""experiments/reproduce_paper.py: a tiny quick reproduction of one experiment, resumed without rerunning."""

import sys

import experiment_script
import pytest

SCRIPT_MODULE = experiment_script.load("reproduce_paper")
PAPER_EXPERIMENTS = [e.name for e in SCRIPT_MODULE.EXPERIMENTS]


@pytest.fixture(scope="module")
def reproduce():
    sys.modules["reproduce_paper"] = SCRIPT_MODULE  # as when the script runs, for the tests' duration
    yield SCRIPT_MODULE
    del sys.modules["reproduce_paper"]


def tiny_args(out, cache):
    return ["--quick", "--only", "table_fusion", "--out", str(out), "--jobs", "0",
            "--set", "dataset.frames=16", "--set", "dataset.width=64", "--set", "dataset.height=48",
            "--set", "mapper.voxels=40", "--set", "eval.max_views=2", "--set", f"dataset.cache_dir={cache}"]


def test_quick_reproduction_writes_tables_and_figures_and_resumes(reproduce, tmp_path, capsys):
    out = tmp_path / "results"
    assert reproduce.main(tiny_args(out, tmp_path / "cache")) == 0
    printed = capsys.readouterr().out
    assert "[1/1] table_fusion" in printed
    # --quick keeps the first scene of the grid only
    runs = sorted(p.name for p in (out / "table_fusion" / "runs").iterdir())
    assert runs == ["sigma-fusion__scene-diorama", "tsdf-fusion__scene-diorama"]
    for name in ("table.md", "table.tex", "table.csv", "convergence.png", "convergence.svg"):
        assert (out / "table_fusion" / name).is_file(), name
    # the figures table_fusion can feed are built, the others are skipped with a note naming their runs
    figures = {p.name for p in (out / "figures").iterdir()}
    assert figures == {"fig1_overview.png", "depth_calibration.png", "depth_calibration.svg", "depth_calibration.csv"}
    assert "skipped fig5_pose_depth_ablation" in printed and "ablation_pose: 'gt pose + gt depth'" in printed
    assert "skipped fig6_depth_weighting" in printed
    results = out / "table_fusion" / "runs" / "tsdf-fusion__scene-diorama" / "results.json"
    stamp = results.stat().st_mtime_ns

    assert reproduce.main(tiny_args(out, tmp_path / "cache")) == 0
    printed = capsys.readouterr().out
    assert printed.count(": finished") == 2 and "running" not in printed
    assert results.stat().st_mtime_ns == stamp


def test_overrides_per_mode(reproduce):
    ablation = next(e for e in reproduce.EXPERIMENTS if e.name == "ablation_depth")
    full = reproduce.overrides_for(ablation, quick=False, extra=["seed=3"])
    assert full == ["seed=3"]  # the full mode's figure settings are in the config file itself
    quick = reproduce.overrides_for(ablation, quick=True, extra=[])
    assert "log.snapshot_times_s=[4]" in quick and "trainer.max_time_s=4" in quick and "dataset.frames=32" in quick


def test_quick_overrides_fit_every_dataset(reproduce):
    """Each experiment's --quick overrides are keys of its own dataset (TUM has no frames/supersample)."""
    from nerfslam.config import load_experiment

    for spec in reproduce.EXPERIMENTS:
        experiment = load_experiment(reproduce.REPO / spec.config, reproduce.overrides_for(spec, True, []))
        assert all(r.config.eval.max_views == 1 for r in experiment.runs), spec.name
    tum = next(e for e in reproduce.EXPERIMENTS if e.name == "online_tum")
    assert load_experiment(reproduce.REPO / tum.config, reproduce.overrides_for(tum, True, [])).runs[0].config.dataset.stop == 32


def test_experiment_without_its_dataset_is_skipped(reproduce, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # ../shared/data/tum_fr3_teddy is not beside this folder
    assert reproduce.main(["--only", "online_tum", "--out", str(tmp_path / "out"), "--no-figures"]) == 0
    assert "skipped: its dataset folder ../shared/data/tum_fr3_teddy does not exist" in capsys.readouterr().out
    assert not (tmp_path / "out" / "online_tum").exists()


def test_missing_config_and_unknown_name(reproduce, tmp_path, capsys, monkeypatch):
    missing = reproduce.PaperExperiment("not_written_yet", "conf/not_written_yet.yaml", "nothing")
    monkeypatch.setattr(reproduce, "EXPERIMENTS", (missing,))
    assert reproduce.main(["--only", "not_written_yet", "--out", str(tmp_path), "--no-figures"]) == 0
    assert "skipped: " in capsys.readouterr().out and not (tmp_path / "not_written_yet").exists()
    assert reproduce.main(["--only", "table_synthetic_typo", "--out", str(tmp_path)]) == 2
    assert "unknown experiment" in capsys.readouterr().err


def test_config_files_hold_what_the_full_reproduction_adds_so_hashes_match(reproduce):
    """`nerfslam-exp conf/X.yaml --out results/X` must compute the committed runs' hashes: the full
    reproduction's figure settings live in the config files, not in overrides of the script."""
    from nerfslam.config import load_experiment

    for spec in reproduce.EXPERIMENTS:
        config = reproduce.REPO / spec.config
        assert reproduce.overrides_for(spec, quick=False, extra=[]) == []
        plain = load_experiment(config)
        # what the figures need, at the full mode's snapshot times, is already in the file
        figures = load_experiment(config, [o.format(**reproduce.SNAPSHOT_TIMES["full"]) for o in spec.overrides])
        assert [r.config_hash for r in plain.runs] == [r.config_hash for r in figures.runs], spec.name


@pytest.mark.parametrize("name", PAPER_EXPERIMENTS)
def test_committed_results_are_the_configs_runs(reproduce, name):
    """`nerfslam-exp conf/X.yaml --out results/X` skips every committed run of X: each run the config
    expands to has a finished folder under results/X whose hash is the config's, and no stale run
    folder of an older config sits beside it."""
    from nerfslam.config import load_experiment
    from nerfslam.engine.experiment import is_finished

    spec = next(e for e in reproduce.EXPERIMENTS if e.name == name)
    runs_dir = reproduce.REPO / "results" / name / "runs"
    experiment = load_experiment(reproduce.REPO / spec.config)
    unfinished = [r.run_id for r in experiment.runs if not is_finished(r, runs_dir / r.run_id)]
    assert not unfinished, f"results/{name}: {unfinished} would rerun"
    assert sorted(p.name for p in runs_dir.iterdir()) == sorted(r.run_id for r in experiment.runs), name
