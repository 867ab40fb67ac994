"""A tiny finished sweep with every artefact the figures and the notebook read (shared by
tests/viz/test_figures.py and tests/test_notebook.py): a 24-frame 64x48 synthetic scene, oracle
poses with noisy depth, TSDF-Fusion and sigma-Fusion on a 48-voxel grid, snapshots after 0 s of
mapping and at the end, the tracker's last window and the mesh saved."""

from pathlib import Path

from nerfslam.config import load_experiment
from nerfslam.engine.experiment import run_experiment

NAME = "tiny_figures"
SNAPSHOT_TIME_S = 0.0

EXPERIMENT = """
inherit_from: {base}
name: tiny_figures
dataset: {{name: synthetic, scene: diorama, frames: 24, width: 64, height: 48, supersample: 1, cache_dir: {cache}}}
tracker: {{name: oracle, poses: gt, depth: noisy}}
mapper: {{name: tsdf, voxels: 48}}
trainer: {{max_steps: 10, max_time_s: 0, mode: offline, eval_every_s: 0, eval_every_steps: 5, progress: false}}
eval: {{held_out_stride: 4, max_views: 2, schedule_views: 1}}
log: {{tensorboard: false, snapshot_times_s: [0.0], save_keyframes: true, save_mesh: true}}
sweep:
  variants:
    TSDF-Fusion: {{mapper.name: tsdf}}
    sigma-Fusion: {{mapper.name: sigma_fusion}}
"""


def tiny_sweep(root: Path) -> Path:
    """Run the sweep into ``root/tiny_figures`` unless it is there already (finished runs are
    skipped, so every test module of a session shares one); returns the experiment folder."""
    root.mkdir(parents=True, exist_ok=True)
    config = root / f"{NAME}.yaml"
    base = Path(__file__).resolve().parents[1] / "conf" / "base.yaml"
    config.write_text(EXPERIMENT.format(base=base, cache=root / "cache"))
    out = root / NAME
    outcomes = run_experiment(load_experiment(config), out, jobs=0, echo=lambda _: None)
    failed = [o for o in outcomes if not o.ok]
    assert not failed, f"tiny sweep failed: {failed}"
    return out
