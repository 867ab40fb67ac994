"""``nerfslam-exp data synth`` and ``data preview`` through their argparse wiring."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from PIL import Image

from nerfslam.config.errors import ConfigError
from nerfslam.data.commands import add_data_commands


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    add_data_commands(parser.add_subparsers(dest="data_command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_synth_writes_a_replica_scene(tmp_path, capsys):
    out = tmp_path / "kitchen"
    assert run(["synth", "--scene", "kitchen", "--out", str(out), "--frames", "3", "--width", "32",
                "--height", "24", "--seed", "2"]) == 0
    assert "wrote 3 frames of kitchen" in capsys.readouterr().out
    assert len(list((out / "results").glob("frame*.png"))) == 3
    assert (out / "mesh.ply").is_file() and (out / "cam_params.json").is_file()
    assert run(["synth", "--scene", "kitchen", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_synth_rejects_unknown_scene(tmp_path):
    with pytest.raises(SystemExit):
        run(["synth", "--scene", "nowhere", "--out", str(tmp_path / "x")])


def test_preview_writes_contact_sheet_and_point_cloud(tiny_scene, tmp_path, capsys):
    out = tmp_path / "preview"
    assert run(["preview", str(tiny_scene), "--format", "replica", "--out", str(out), "--frames", "3"]) == 0
    sheet = np.asarray(Image.open(out / "contact_sheet.png"))
    assert sheet.shape[1] > 2 * 2 * 64 and sheet.shape[0] > 2 * 48  # 2 columns of rgb+depth, 2 rows
    cloud = np.asarray(Image.open(out / "point_cloud.png").convert("RGB")).astype(float)
    assert cloud.std() > 10  # something was drawn on the white background
    assert "point_cloud.png" in capsys.readouterr().out


def test_preview_reports_bad_input(tmp_path, capsys):
    assert run(["preview", str(tmp_path / "missing"), "--format", "replica"]) == 1
    assert "dataset folder not found" in capsys.readouterr().err


def test_preview_options_may_be_written_as_run_overrides(tiny_scene):
    """The readers' errors name their keys as ``dataset.key`` (a run's override); preview's ``--set``
    takes them that way too."""
    from nerfslam.data.commands import dataset_config

    assert dataset_config("replica", tiny_scene, ["dataset.width=32", "stride=2"]) == \
        dataset_config("replica", tiny_scene, ["width=32", "dataset.stride=2"])
    assert dataset_config("replica", tiny_scene, ["dataset.width=32"]).width == 32
    with pytest.raises(ConfigError, match=r"--set 'width=abc': dataset.width takes a whole number, got 'abc'"):
        dataset_config("replica", tiny_scene, ["width=abc"])
