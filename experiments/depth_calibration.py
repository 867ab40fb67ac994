"""Does the tracker's depth variance describe its depth error?  Tracks a sequence (no mapping) and
prints one JSON object: the tracker's ATE, whether every pose, depth and variance it sent is finite,
its depth metrics as a run reports them, and the error against the predicted sigma per tenth of the
pixels, with each tenth's share of the weighted depth loss's weights
(:func:`nerfslam.eval.tracker_depth.uncertainty_deciles`).

    python experiments/depth_calibration.py                               # conf/slam.yaml: diorama
    python experiments/depth_calibration.py conf/slam.yaml dataset.scene=gallery

The depths are each keyframe's last packet, scaled to metres by the Sim(3) that aligns the
trajectory, as in a run's ``results.json``.  It needs ground-truth depth (synthetic, Replica, TUM).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nerfslam.config.registry import build
from nerfslam.config.sweep import load_experiment
from nerfslam.eval.protocols import Evaluator
from nerfslam.eval.tracker_depth import TrackerDepthCollector, tracker_depth_metrics, uncertainty_deciles

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config", nargs="?", default=str(REPO / "conf" / "slam.yaml"), help="experiment YAML (its first run)")
    parser.add_argument("overrides", nargs="*", help="dotted overrides, e.g. dataset.scene=office")
    args = parser.parse_args(argv)
    cfg = load_experiment(Path(args.config), args.overrides).runs[0].config
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    sequence = build("dataset", cfg.dataset)
    tracker = build("tracker", cfg.tracker, intrinsics=sequence.intrinsics, ground_truth=sequence.ground_truth,
                    covariance=build("covariance", cfg.covariance), seed=cfg.seed, device="cpu")
    collector = TrackerDepthCollector()
    start = time.perf_counter()
    for frame in itertools.chain(sequence.observations(), [None]):  # None: the end, finish()
        packet = tracker.track(frame) if frame is not None else tracker.finish()
        if packet is not None:
            collector.on_keyframe(None, packet)
    seconds = time.perf_counter() - start
    ids, poses = tracker.trajectory()
    if not len(ids):
        print(f"{args.config}: the tracker made no keyframe in {len(sequence)} frames", file=sys.stderr)
        return 1
    sim3, alignment = Evaluator(sequence, cfg.eval, "cpu").alignment(ids, poses)
    report = {
        "config": args.config, "overrides": args.overrides, "scene": sequence.name, "frames": len(sequence),
        "keyframes": len(ids), "frames_per_s": len(sequence) / seconds, "ate_rmse_cm": alignment["ate_rmse_cm"],
        "all_finite": bool(torch.isfinite(poses).all()) and all(np.isfinite(d).all() and np.isfinite(v).all()
                                                               for d, v in collector.depths.values()),
        **tracker_depth_metrics(collector.depths, sequence.ground_truth, sim3.scale),
        "calibration": uncertainty_deciles(collector.depths, sequence.ground_truth, sim3.scale,
                                           getattr(cfg.mapper, "depth_variance_floor", 0.0)),
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
