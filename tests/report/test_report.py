"""Report from a fake experiment folder: tables (values, averages, bold), CSV, plots, atomic writes."""

import csv
import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from nerfslam.report import write_report
from nerfslam.atomic import atomic_write
from nerfslam.report.collect import collect_runs, method_label
from nerfslam.report.plots import convergence_figure, mean_curve

CSV_HEADER = "Iter,Dt,PSNR,L1,SSIM,HeldOut_PSNR,HeldOut_L1,HeldOut_SSIM,ATE_cm,Keyframes,Frames,Loss"

# (run_id, variant, sweep_index, scene, train (psnr, l1), held_out (psnr, l1) or None, ate_cm or None)
RUNS = [
    ("weighted__scene-diorama__seed-0", "weighted depth", 0, "diorama", (26.0, 3.0), (23.0, 5.0), 1.5),
    ("weighted__scene-diorama__seed-1", "weighted depth", 1, "diorama", (28.0, 5.0), (25.0, 7.0), 2.5),
    ("weighted__scene-room_0__seed-0", "weighted depth", 2, "room_0", (26.0, 2.0), (21.0, 3.0), None),
    ("no-depth__scene-diorama__seed-0", "no depth", 3, "diorama", (25.0, 8.0), (22.0, 9.0), 4.0),
    ("no-depth__scene-room_0__seed-0", "no depth", 5, "room_0", (27.0, 6.0), None, None),
]


def _protocol(psnr: float, l1: float) -> dict:
    return {"psnr": psnr, "ssim": psnr / 40, "depth_l1_cm": l1, "frames": [0, 4],
            "per_frame": {"psnr": [psnr, psnr], "ssim": [0.5, 0.5], "depth_l1_cm": [l1, l1]}}


def _write_run(exp: Path, run_id, variant, index, scene, train, held, ate, curve_rows=None, mesh=None, grid=None):
    run_dir = exp / "runs" / run_id
    run_dir.mkdir(parents=True)
    metrics = {"train_views": _protocol(*train)}
    if mesh is not None:
        metrics["mesh"] = dict(zip(("accuracy_cm", "completion_cm", "completion_ratio"), mesh))
    if held is not None:
        metrics["held_out"] = _protocol(*held)
    if ate is not None:
        metrics["ate_rmse_cm"] = ate
    results = {
        "run_id": run_id, "variant": variant, "sweep_index": index, "grid": {"dataset.scene": scene, **(grid or {})},
        "scene": scene, "experiment": "ablation_depth", "config_hash": "abc", "status": "ok",
        "metrics": metrics, "timing": {"tracking_s": 1.0, "mapping_s": 2.0, "wall_s": 10.0 + index},
        "peak_rss_mb": 100.0, "versions": {"torch": "2.13"},
    }
    (run_dir / "results.json").write_text(json.dumps(results))
    if curve_rows is None:
        # PSNR rises and L1 falls towards the final values; 10 ms per iteration.  As the Trainer
        # writes it, the last row is the final evaluation (more views, so other numbers).
        curve_rows = [(it, it * 0.01, train[0] * it / 100, train[1] + 10 * (1 - it / 100),
                       "" if held is None else held[0] * it / 100, "" if held is None else held[1])
                      for it in (10, 50, 100)]
        curve_rows.append((100, 1.0, train[0] + 5, train[1], "" if held is None else held[0] + 5, "" if held is None else held[1]))
    lines = [CSV_HEADER] + [f"{it},{dt},{p},{l1},0.5,{hp},{hl},,,3,10,0.1" for it, dt, p, l1, hp, hl in curve_rows]
    (run_dir / "metrics.csv").write_text("\n".join(lines) + "\n")
    return run_dir


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> tuple[Path, list[str]]:
    """A fake experiment (2 variants x 2 scenes, a second seed, one failed and one unfinished run)
    and the names of its report files; tests only read it."""
    exp = tmp_path_factory.mktemp("report") / "ablation_depth"
    for run in RUNS:
        _write_run(exp, *run)
    failed = exp / "runs" / "no-depth__scene-lab__seed-0"
    failed.mkdir()
    (failed / "error.txt").write_text("Traceback (most recent call last):\n  ...\nRuntimeError: CUDA out of memory\n")
    (exp / "runs" / "no-depth__scene-kitchen__seed-0").mkdir()  # killed before writing anything
    return exp, sorted(p.name for p in write_report(exp))


@pytest.fixture
def experiment(report) -> Path:
    return report[0]


def _markdown_table(md: str, heading: str) -> dict[tuple[str, str], list[str]]:
    """``{(method, metric): cells}`` of the Markdown table under ``heading``."""
    section = md.split(f"## {heading}")[1].split("\n## ")[0]
    rows, method = {}, None
    for line in section.splitlines():
        if not line.startswith("| ") or line.startswith("| Method"):
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        method = cells[0].strip("*") or method
        rows[(method, cells[1].split(" [")[0])] = cells[2:]
    return rows


def test_markdown_tables(experiment):
    md = (experiment / "table.md").read_text()
    assert "| Method | Metric | diorama | room_0 | Avg. |" in md
    train = _markdown_table(md, "Train views (keyframes, refined poses)")
    # Methods in sweep order (not alphabetical); seeds averaged: (3 + 5) / 2 = 4, (26 + 28) / 2 = 27.
    assert list(dict.fromkeys(m for m, _ in train)) == ["weighted depth", "no depth"]
    assert train[("weighted depth", "Depth L1")] == ["**4.00**", "**2.00**", "**3.00**"]
    assert train[("weighted depth", "PSNR")] == ["**27.00**", "26.00", "**26.50**"]
    assert train[("no depth", "Depth L1")] == ["8.00", "6.00", "7.00"]
    assert train[("no depth", "PSNR")] == ["25.00", "**27.00**", "26.00"]

    held = _markdown_table(md, "Held-out views (non-keyframes, GT poses Sim(3)-aligned)")
    # no depth has no held-out room_0: a dash, no average, and a lone value is not bolded.
    assert held[("no depth", "Depth L1")] == ["9.00", "—", "—"]
    assert held[("weighted depth", "Depth L1")] == ["**6.00**", "3.00", "4.50"]
    assert held[("weighted depth", "PSNR")] == ["**24.00**", "21.00", "22.50"]
    assert "mean over 1-2 runs" in md

    assert "`no-depth__scene-lab__seed-0`: RuntimeError: CUDA out of memory" in md
    assert "## Unfinished runs" in md and "`no-depth__scene-kitchen__seed-0`" in md


def test_a_grid_over_settings_makes_rows_and_one_over_seeds_is_averaged(tmp_path):
    exp = tmp_path / "grid"
    for index, (voxels, seed, l1) in enumerate([(32, 0, 10.0), (32, 1, 12.0), (96, 0, 4.0), (96, 1, 6.0)]):
        _write_run(exp, f"tsdf__voxels-{voxels}__seed-{seed}", "tsdf", index, "diorama", (20.0, l1), None, None,
                   grid={"mapper.voxels": voxels, "seed": seed})
    write_report(exp)
    train = _markdown_table((exp / "table.md").read_text(), "Train views (keyframes, refined poses)")
    assert train[("tsdf (mapper.voxels=32)", "Depth L1")][0] == "11.00"  # its two seeds, not all four runs
    assert train[("tsdf (mapper.voxels=96)", "Depth L1")][0] == "**5.00**"
    assert "tsdf (mapper.voxels=96)" in (exp / "table.csv").read_text()
    # a sequence setting that keeps the scene's name makes rows too; the keys that choose it do not
    assert method_label("ours", {"dataset.scene": "office", "dataset.frames": 100, "seed": 1}) == "ours (dataset.frames=100)"


def test_latex_table(experiment):
    tex = (experiment / "table.tex").read_text()
    blocks = tex.split("\\begin{table}")[1:]
    assert len(blocks) == 2
    train, held = blocks
    for block, protocol in ((train, "train views (keyframes, refined poses)"),
                            (held, "held-out views (non-keyframes, GT poses Sim(3)-aligned)")):
        assert block.index("\\toprule") < block.index("\\midrule") < block.index("\\bottomrule")
        assert protocol in block.split("\\caption{")[1]
        assert "\\texttt{room\\_0}" in block
    row = next(line for line in train.splitlines() if "weighted depth" in line)
    assert "\\multirow{3}{*}{\\textbf{weighted depth}}" in row
    cells = [c.strip() for c in row.rstrip("\\ ").split("&")]
    assert cells[2:] == ["\\textbf{4.00}", "\\textbf{2.00}", "\\textbf{3.00}"]
    no_depth_held_l1 = next(line for line in held.splitlines() if "no depth" in line)
    assert no_depth_held_l1.rstrip("\\ ").split("&")[-2:] == [" --- ", " ---"]


def test_csv_has_one_row_per_run_and_protocol(experiment):
    with open(experiment / "table.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["run_id", "variant", "scene", "protocol", "psnr", "ssim", "depth_l1_cm",
                             "depth_l1_covered_cm", "depth_coverage", "ate_rmse_cm", "wall_s"]
    assert len(rows) == 5 + 4  # five finished runs, four with held-out views
    first = rows[0]
    assert (first["run_id"], first["protocol"], float(first["psnr"]), float(first["ate_rmse_cm"]), float(first["wall_s"])) == \
        ("weighted__scene-diorama__seed-0", "train_views", 26.0, 1.5, 10.0)
    room = next(r for r in rows if r["run_id"] == "weighted__scene-room_0__seed-0")
    assert room["ate_rmse_cm"] == ""


def test_mesh_metrics_get_their_own_table_and_csv_rows(tmp_path):
    exp = tmp_path / "table_fusion"
    _write_run(exp, "tsdf", "TSDF-Fusion", 0, "diorama", (25.0, 9.0), None, None, mesh=(3.0, 2.0, 91.0))
    _write_run(exp, "sigma", "sigma-Fusion", 1, "diorama", (25.0, 8.0), None, None, mesh=(2.5, 2.5, 93.0))
    _write_run(exp, "nerf", "NeRF", 2, "diorama", (30.0, 5.0), None, None)  # mesh not scored
    write_report(exp)
    md = (exp / "table.md").read_text()
    mesh = _markdown_table(md, "Mesh of the map against the ground-truth mesh")
    assert mesh[("TSDF-Fusion", "Accuracy")] == ["3.00", "3.00"]
    assert mesh[("sigma-Fusion", "Accuracy")] == ["**2.50**", "**2.50**"]
    assert mesh[("TSDF-Fusion", "Completion")] == ["**2.00**", "**2.00**"]  # lower is better
    assert mesh[("sigma-Fusion", "Completion ratio")] == ["**93.00**", "**93.00**"]  # higher is better
    assert mesh[("NeRF", "Accuracy")] == ["—", "—"]
    with open(exp / "table.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["protocol"] == "mesh"]
    assert [(r["run_id"], float(r["completion_ratio"]), r["psnr"]) for r in rows] == [("tsdf", 91.0, ""), ("sigma", 93.0, "")]
    assert "Completion ratio} [\\%]" in (exp / "table.tex").read_text()


def test_plots_are_valid_png_and_svg(report):
    experiment, written = report
    assert written == ["convergence.png", "convergence.svg", "table.csv", "table.md", "table.tex"]
    assert (experiment / "convergence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert ET.parse(experiment / "convergence.svg").getroot().tag.endswith("svg")
    leftovers = [p.name for p in experiment.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp")]
    assert leftovers == []


def test_rewriting_the_report_gives_identical_files(report):
    experiment, written = report
    before = {name: (experiment / name).read_bytes() for name in written}
    write_report(experiment)
    assert {name: (experiment / name).read_bytes() for name in written} == before


def test_convergence_lines_are_variant_means(experiment):
    fig = convergence_figure(collect_runs(experiment).runs)
    psnr_ax, l1_ax = fig.axes[:2]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["weighted depth", "no depth", "train views", "held-out views"]
    weighted_psnr = psnr_ax.lines[0]  # first variant, train views
    np.testing.assert_allclose(weighted_psnr.get_xdata(), [10, 50, 100])
    # Mean of the final PSNRs 26, 28, 26 scaled by it/100: the scheduled evaluations, not the final one.
    np.testing.assert_allclose(weighted_psnr.get_ydata(), np.array([0.1, 0.5, 1.0]) * (26 + 28 + 26) / 3)
    assert psnr_ax.get_xlabel() == "Iter [-]" and l1_ax.get_ylabel() == "Depth L1 [cm]"


def test_mean_curve_interpolates_mismatched_iterations():
    a = (np.array([0.0, 10.0, 20.0]), np.array([0.0, 10.0, 20.0]))
    b = (np.array([5.0, 15.0, 30.0]), np.array([50.0, 150.0, 300.0]))
    iters, mean = mean_curve([a, b])
    np.testing.assert_allclose(iters, [5, 10, 15, 20])
    np.testing.assert_allclose(mean, [(5 + 50) / 2, (10 + 100) / 2, (15 + 150) / 2, (20 + 200) / 2])
    assert mean_curve([(np.array([1.0]), np.array([np.nan]))]) is None


def test_no_curve_rows_skips_the_plots(tmp_path):
    exp = tmp_path / "exp"
    _write_run(exp, *RUNS[0], curve_rows=[])
    written = write_report(exp)
    assert sorted(p.name for p in written) == ["table.csv", "table.md", "table.tex"]
    assert not (exp / "convergence.png").exists()


def test_only_failed_runs_give_a_markdown_report(tmp_path):
    failed = tmp_path / "exp" / "runs" / "a"
    failed.mkdir(parents=True)
    (failed / "error.txt").write_text("ValueError: dataset.path: no such folder\n")
    assert [p.name for p in write_report(tmp_path / "exp")] == ["table.md"]
    md = (tmp_path / "exp" / "table.md").read_text()
    assert "No finished run has metrics yet." in md and "`a`: ValueError: dataset.path: no such folder" in md


def test_malformed_inputs_name_the_file(tmp_path):
    exp = tmp_path / "exp"
    run_dir = _write_run(exp, *RUNS[0])
    (run_dir / "metrics.csv").write_text("Iter,PSNR\n1,20\n")
    with pytest.raises(ValueError, match=r"metrics\.csv lacks column\(s\) Dt, L1"):
        write_report(exp)
    data = json.loads((run_dir / "results.json").read_text())
    del data["variant"]
    (run_dir / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"results\.json: missing key 'variant'"):
        write_report(exp)
    with pytest.raises(FileNotFoundError, match="runs"):
        write_report(tmp_path / "nowhere")


def test_atomic_write_keeps_the_old_file_when_interrupted(tmp_path, monkeypatch):
    target = tmp_path / "table.md"
    atomic_write(target, "old")

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.md"]


def test_scheduled_evaluations_drop_only_a_final_row_that_follows_others():
    from nerfslam.report.collect import scheduled_evaluations

    only_final = {"Iter": np.array([500.0]), "PSNR": np.array([30.0])}
    assert scheduled_evaluations(only_final) is only_final  # e.g. fusion runs: no schedule
    curve = {"Iter": np.array([100.0, 200.0, 200.0]), "PSNR": np.array([20.0, 25.0, 27.0])}
    np.testing.assert_array_equal(scheduled_evaluations(curve)["PSNR"], [20.0, 25.0])
    assert scheduled_evaluations(None) is None
