"""The nerfslam-exp command line: help, dry runs, config errors (faults and kills: test_faults.py)."""

import subprocess
import sys

import pytest

import toy_components  # noqa: F401
from nerfslam.cli import main

EXP = toy_components.THREE_VARIANT_SWEEP.format(name="cli_toy")


@pytest.fixture
def experiment(tmp_path):
    path = tmp_path / "cli_toy.yaml"
    path.write_text(EXP)
    return path


def nerfslam_exp(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "nerfslam.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300, **kwargs)


@pytest.mark.parametrize("args", [["--help"], ["run", "--help"], ["report", "--help"], ["data", "--help"]])
def test_help(args, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 0
    assert "usage: nerfslam-exp" in capsys.readouterr().out


def test_dry_run_lists_variants(experiment, capsys, tmp_path):
    assert main([str(experiment), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    for run_id, label, rate in [("no-depth", "no depth", 0.1), ("raw-depth", "raw depth", 0.25),
                                ("weighted-depth", "weighted depth", 0.3)]:
        assert f"- {run_id}  [{label}]" in out and f"mapper.rate = {rate}" in out
    assert not (tmp_path / "o").exists()
    assert main([str(experiment), "--dry-run", "--variant", "raw*"]) == 0
    assert "raw-depth" in (out := capsys.readouterr().out) and "no-depth" not in out


def test_misspelt_key_exits_nonzero_naming_key_and_suggestion(experiment, capsys):
    assert main([str(experiment), "mapper.rat=0.5", "--dry-run"]) != 0
    err = capsys.readouterr().err
    assert "mapper.rat" in err and "did you mean rate?" in err and "command line" in err


@pytest.mark.parametrize("override", ["mapper.voxels=4", "trainer.max_steps=-1", "dataset.stride=0",
                                      "tracker.window=0", "dataset.fx=500", "eval.protocols=[novel]"])
def test_a_value_a_component_would_refuse_fails_the_dry_run(override, capsys, tmp_path):
    """Range checks run when the config is made, so --dry-run catches them, naming the key
    (``dataset.fx`` alone: explicit intrinsics come in fours)."""
    from pathlib import Path

    smoke = Path(__file__).parents[1] / "conf" / "smoke.yaml"
    args = [str(smoke), override, "--dry-run", "--out", str(tmp_path / "o")]
    if override.startswith("dataset.fx"):
        args[1:1] = ["dataset=replica", "dataset.path=" + str(tmp_path)]
    assert main(args) == 2
    assert override.split("=")[0] in capsys.readouterr().err


def test_failed_run_gives_nonzero_exit_and_names_it(experiment, tmp_path):
    result = nerfslam_exp(experiment, "dataset.fail_at=3", "--variant", "no depth", "--out", tmp_path / "o")
    assert result.returncode == 1
    assert "FAILED no-depth" in result.stdout and "no-depth" in result.stderr


def test_report_subcommand(experiment, tmp_path):
    out = tmp_path / "o"
    assert nerfslam_exp(experiment, "--variant", "raw depth", "--out", out).returncode == 0
    (out / "table.md").unlink()
    result = nerfslam_exp("report", out)
    assert result.returncode == 0 and (out / "table.md").is_file()
    assert nerfslam_exp("report", tmp_path / "nothing").returncode == 2
