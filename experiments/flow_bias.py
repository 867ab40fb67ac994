"""Is the dense BA tracker's flow biased, and where?  For frame pairs of a sequence with ground-truth
poses and depth, the flow the BA would get (the tracker's own DIS frontend, on its grid) is set
against the flow the ground truth predicts, and the difference is projected on each pixel's parallax
direction (how its target moves with its inverse depth): positive is more parallax than the truth,
which the BA turns into a depth too near.  Prints one JSON object: per quarter of the pixels by
ground-truth depth (nearest first), split at the median flow confidence, the share of pixels, the
median parallax error (BA pixels), the share of positive ones, and the depth ratio that error implies
on its own (``rho / (rho + error / parallax_per_inverse_depth)``; 1 is unbiased).

    python experiments/flow_bias.py conf/slam.yaml dataset=tum dataset.path=../shared/data/tum_fr3_teddy

The pairs are frames ``i`` and ``i + gap`` for ``--pairs`` evenly spread ``i`` and each ``--gaps``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from nerfslam.config.sweep import load_experiment
from nerfslam.engine.assembly import build_tracking
from nerfslam.engine.run import set_threads
from nerfslam.eval.tracker_depth import equal_count_bins
from nerfslam.geometry.camera import Intrinsics
from nerfslam.tracking.dense_ba import DenseBATracker

REPO = Path(__file__).resolve().parents[1]


def parallax_errors(flow: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, b_from_a: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``flow (h, w, 2)`` from view ``a`` to ``b`` (pixels of ``intrinsics``) against the flow that
    ``a``'s z-depth ``depth (h, w)`` (> 0) and the relative pose ``b_from_a (4, 4)`` predict.

    Returns:
        ``error (h, w)``: the difference along the parallax direction, in pixels (positive: more
        parallax than the truth); ``parallax (h, w)``: pixels the target moves per unit of inverse
        depth (1 / the depth's unit).
    """
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = intrinsics.unproject(u, v)
    R, t = b_from_a[:3, :3], b_from_a[:3, 3]

    def target(rho: np.ndarray) -> np.ndarray:  # where the point at inverse depth rho on each ray lands in b
        q = rays @ R.T + rho[..., None] * t
        return np.stack([intrinsics.fx * q[..., 0] / q[..., 2] + intrinsics.cx,
                         intrinsics.fy * q[..., 1] / q[..., 2] + intrinsics.cy], axis=-1)

    rho = 1.0 / depth
    step = 1e-4 * np.maximum(rho, 1e-3)
    direction = (target(rho + step) - target(rho)) / step[..., None]
    parallax = np.linalg.norm(direction, axis=-1)
    error = ((flow - (target(rho) - np.stack([u, v], axis=-1))) * direction).sum(-1) / np.maximum(parallax, 1e-12)
    return error, parallax


def grouped(error: np.ndarray, parallax: np.ndarray, depth: np.ndarray, confidence: np.ndarray) -> list[dict]:
    """:func:`parallax_errors` of pixels ``(N,)`` grouped by quarters of ``depth`` (nearest first) and
    by ``confidence`` at or below / above its median (see the module docstring)."""
    quarter = equal_count_bins(depth, 4)
    confident = confidence > np.median(confidence)
    groups = []
    for q in range(quarter.max() + 1):
        for high in (False, True):
            m = (quarter == q) & (confident == high)
            if not m.any():
                continue
            rho = 1.0 / depth[m]
            implied = rho / np.maximum(rho + error[m] / np.maximum(parallax[m], 1e-12), 1e-12)
            groups.append({"depth_m": [float(depth[m].min()), float(depth[m].max())],
                           "confidence": "above median" if high else "at or below median",
                           "share": float(m.mean()), "median_parallax_error_px": float(np.median(error[m])),
                           "positive_share": float(np.mean(error[m] > 0)),
                           "implied_depth_ratio": float(np.median(implied))})
    return groups


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config", nargs="?", default=str(REPO / "conf" / "slam.yaml"), help="experiment YAML (its first run)")
    parser.add_argument("overrides", nargs="*", help="dotted overrides, e.g. dataset.scene=office")
    parser.add_argument("--pairs", type=int, default=9, help="first frames, evenly spread")
    parser.add_argument("--gaps", type=int, nargs="+", default=[3, 6], help="frames from each first frame to its second")
    args = parser.parse_args(argv)
    cfg = load_experiment(Path(args.config), args.overrides).runs[0].config
    set_threads(cfg.threads)
    sequence, tracker = build_tracking(cfg, torch.device("cpu"))
    if not isinstance(tracker, DenseBATracker):
        print(f"{args.config}: needs tracker dense_ba (its flow frontend), not {cfg.tracker.name}", file=sys.stderr)
        return 2
    intrinsics, poses = tracker.ba_intrinsics, sequence.ground_truth.poses
    size = (intrinsics.width, intrinsics.height)
    columns: list[list[np.ndarray]] = [[], [], [], []]
    for i in np.linspace(0, len(sequence) - 1 - max(args.gaps), args.pairs).round().astype(int):
        for j in (int(i) + gap for gap in args.gaps):
            depth = sequence.ground_truth.depth(int(i))
            if depth is None or not (np.isfinite(poses[i]).all() and np.isfinite(poses[j]).all()):
                continue
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            pair = tracker.flow.pair(*(tracker.flow.prepare(sequence[k].rgb) for k in (int(i), j)))
            error, parallax = parallax_errors(pair.flow_ab, np.where(depth > 0, depth, 1.0), intrinsics,
                                              np.linalg.inv(poses[j]) @ poses[i])
            valid = depth > 0
            for column, values in zip(columns, (error, parallax, depth, pair.conf_ab)):
                column.append(values[valid])
    if not columns[0]:
        print(f"{args.config}: no pair with ground-truth poses and depth", file=sys.stderr)
        return 1
    report = {"config": args.config, "overrides": args.overrides, "scene": sequence.name, "pairs": len(columns[0]),
              "groups": grouped(*(np.concatenate(column) for column in columns))}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
