"""Does the tracker's depth variance describe its depth error?  Tracks a sequence (no mapping) and
prints one JSON object: the tracker's ATE and frames per second (time inside the tracker), whether
every pose and depth it sent is finite (a packet's valid depths have finite variances), its depth
metrics as a run reports them, the error against the predicted sigma per tenth of the pixels, with
each tenth's share of the weighted depth loss's weights
(:func:`nerfslam.eval.tracker_depth.uncertainty_deciles`), how far each keyframe's depth scale
strays from the map's (:func:`nerfslam.eval.tracker_depth.keyframe_scale_drift`), and the error per
quarter of the pixels by ground-truth depth, nearest first (:func:`nerfslam.eval.tracker_depth.errors_by_depth`).

    python experiments/depth_calibration.py                               # conf/slam.yaml: diorama
    python experiments/depth_calibration.py conf/slam.yaml dataset.scene=gallery
    python experiments/depth_calibration.py --ground-truth-poses conf/slam.yaml dataset.scene=gallery

``--ground-truth-poses`` hands the dense BA tracker the ground-truth poses (its ``known_poses``): the
same flow and BA then estimate the depths alone, and the depth error is the matcher's own limit,
beside which the tracker's error shows what its pose errors add (``"poses"`` in the report says
which it was).

The depths are each keyframe's last packet, scaled to metres by the Sim(3) that aligns the
trajectory, as in a run's ``results.json``.  It needs ground-truth depth (synthetic, Replica, TUM).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from nerfslam.config.sweep import load_experiment
from nerfslam.engine.assembly import build_tracking
from nerfslam.engine.frame_stream import FrameStream
from nerfslam.engine.run import set_threads
from nerfslam.engine.tracking_feed import tracking_events
from nerfslam.eval.protocols import Evaluator
from nerfslam.eval.tracker_depth import (errors_by_depth, keyframe_depths, keyframe_scale_drift, tracker_depth_metrics,
                                         uncertainty_deciles)
from nerfslam.tracking.dense_ba import DenseBATracker

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config", nargs="?", default=str(REPO / "conf" / "slam.yaml"), help="experiment YAML (its first run)")
    parser.add_argument("overrides", nargs="*", help="dotted overrides, e.g. dataset.scene=office")
    parser.add_argument("--ground-truth-poses", action="store_true",
                        help="give the dense BA tracker the ground-truth poses: the depth error of its matcher and BA alone")
    args = parser.parse_args(argv)
    cfg = load_experiment(Path(args.config), args.overrides).runs[0].config
    set_threads(cfg.threads)
    sequence, tracker = build_tracking(cfg, torch.device("cpu"))
    if args.ground_truth_poses:
        if not isinstance(tracker, DenseBATracker):
            print(f"{args.config}: --ground-truth-poses needs tracker dense_ba, not {cfg.tracker.name}", file=sys.stderr)
            return 2
        tracker = DenseBATracker(cfg.tracker, sequence.intrinsics, tracker.covariance, seed=cfg.seed,
                                 known_poses=sequence.ground_truth.poses)
    depths: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    seconds = 0.0
    for event in tracking_events(FrameStream(sequence), tracker):
        seconds += event.seconds
        if event.packet is not None:
            depths.update(keyframe_depths(event.packet))
    ids, poses = tracker.trajectory()
    if not len(ids):
        print(f"{args.config}: the tracker made no keyframe in {len(sequence)} frames", file=sys.stderr)
        return 1
    sim3, alignment = Evaluator(sequence, cfg.eval, "cpu").alignment(ids, poses)
    report = {
        "config": args.config, "overrides": args.overrides, "scene": sequence.name, "frames": len(sequence),
        "poses": "ground truth" if args.ground_truth_poses else "tracked",
        "keyframes": len(ids), "frames_per_s": len(sequence) / seconds, "ate_rmse_cm": alignment["ate_rmse_cm"],
        "all_finite": bool(torch.isfinite(poses).all()) and all(np.isfinite(d).all() for d, _ in depths.values()),
        **tracker_depth_metrics(depths, sequence.ground_truth, sim3.scale),
        "calibration": uncertainty_deciles(depths, sequence.ground_truth, sim3.scale,
                                           getattr(cfg.mapper, "depth_variance_floor", 0.0)),
        "scale_drift": keyframe_scale_drift(depths, sequence.ground_truth, sim3.scale),
        "by_depth": errors_by_depth(depths, sequence.ground_truth, sim3.scale),
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
