"""notebooks/analysis.ipynb runs top to bottom on a small generated sweep (nbclient)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from figure_sweep import tiny_sweep

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "analysis.ipynb"


def outputs(nb, output_type=None):
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            if output_type is None or output.output_type == output_type:
                yield output


@pytest.fixture(scope="module")
def executed(tmp_path_factory, monkeypatch_module):
    root = tmp_path_factory.getbasetemp() / "figure_sweep"
    tiny_sweep(root)
    monkeypatch_module.setenv("NERFSLAM_RESULTS", str(root))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    return nb


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch


def test_notebook_runs_and_notes_missing_experiments(executed, tmp_path_factory):
    text = "".join(o.text for o in outputs(executed, "stream"))
    for name in ("table_synthetic", "table_fusion", "ablation_pose", "ablation_depth"):
        assert f"note: {name} is not in" in text
    assert "experiments: tiny_figures" in text
    assert not list(outputs(executed, "error"))


def test_notebook_shows_tables_and_plots(executed):
    html = "".join(o.data.get("text/html", "") for o in outputs(executed, "display_data"))
    assert "TSDF-Fusion" in html and "sigma-Fusion" in html  # the pivoted tables and the protocol gaps
    assert "psnr_gap_db" in html and "within_one_sigma" in html  # protocol comparison, calibration bins
    images = [o for o in outputs(executed, "display_data") if "image/png" in o.data]
    assert len(images) == 3  # convergence, train vs held-out, calibration
