"""How much can weighting by the tracker's depth variances gain where a map averages the views of a
surface point?  An offline NeRF sees each surface point in many keyframes, and its rendered depth
there is pulled towards some average of those keyframes' depths: with equal weights (``raw``) or
with the inverse variances (``weighted``, Eq. 4).  This script measures both averages directly,
without a NeRF, on a tracker's keyframe depths (each keyframe's last packet, as an offline mapper
trains on them).

Every ``--stride``-th pixel of every keyframe with a ground-truth depth is a surface point (ground-
truth depth and pose).  It is projected into every keyframe; a keyframe sees it where its own
ground-truth depth agrees to ``--tolerance``.  There the tracker's depth error (metres along that
keyframe's z; the tracker's depths scaled to metres by one median ratio to the ground truth) and its
variance are one view.  Per point with at least two views: the error of one view, of the equal-weight
mean and of the inverse-variance mean (mean absolute values over the points), and how much of the
spread of log variance lies within points (across their views) rather than between points.  Weighting
can only change a point's average where its views' variances differ, and it helps only where the
errors are not shared by the views.  Prints one JSON object.

    python experiments/view_weighting.py conf/ablation_depth_oracle.yaml
    python experiments/view_weighting.py conf/ablation_depth.yaml
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from nerfslam.config.sweep import load_experiment
from nerfslam.engine.assembly import build_tracking
from nerfslam.engine.frame_stream import FrameStream
from nerfslam.engine.run import set_threads
from nerfslam.engine.tracking_feed import tracking_events
from nerfslam.geometry.camera import Intrinsics


@dataclasses.dataclass
class KeyframeView:
    """One keyframe at the tracker's depth resolution.

    Attributes:
        depth: ``(H, W)`` the tracker's z-depth, metres (0 or non-finite: invalid).
        variance: ``(H, W)`` its variance, metres squared (0 or non-finite: invalid).
        gt_depth: ``(H, W)`` ground-truth z-depth, metres (0: invalid).
        gt_c2w: ``(4, 4)`` ground-truth camera-to-world, OpenCV axes.
    """

    depth: np.ndarray
    variance: np.ndarray
    gt_depth: np.ndarray
    gt_c2w: np.ndarray


def surface_views(views: list[KeyframeView], intrinsics: Intrinsics, stride: int = 4, tolerance: float = 0.02
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's views of surface points (see the module docstring).

    Returns:
        ``errors, variances (P, V)``: for each of ``P`` points (every ``stride``-th pixel with a
        ground-truth depth of every keyframe) the tracker's depth error and variance in each of the
        ``V`` keyframes, NaN where that keyframe does not see the point or has no valid depth there.
    """
    h, w = views[0].gt_depth.shape
    first = stride // 2
    v_grid, u_grid = np.mgrid[first:h:stride, first:w:stride].astype(np.float64)
    errors, variances = [], []
    for source in views:
        z = source.gt_depth[first::stride, first::stride].astype(np.float64)
        valid = z > 0
        points_cam = intrinsics.unproject(u_grid[valid], v_grid[valid], z[valid])
        points = points_cam @ source.gt_c2w[:3, :3].T + source.gt_c2w[:3, 3]
        err = np.full((len(points), len(views)), np.nan)
        var = np.full_like(err, np.nan)
        for k, target in enumerate(views):
            cam = (points - target.gt_c2w[:3, 3]) @ target.gt_c2w[:3, :3]
            depth = cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(intrinsics.fx * cam[:, 0] / depth + intrinsics.cx)
                v = np.round(intrinsics.fy * cam[:, 1] / depth + intrinsics.cy)
            inside = np.flatnonzero((depth > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
            rows, cols = v[inside].astype(int), u[inside].astype(int)
            truth, estimate, spread = target.gt_depth[rows, cols], target.depth[rows, cols], target.variance[rows, cols]
            seen = ((truth > 0) & (np.abs(truth - depth[inside]) <= tolerance * depth[inside])
                    & np.isfinite(estimate) & (estimate > 0) & np.isfinite(spread) & (spread > 0))
            err[inside[seen], k] = estimate[seen] - truth[seen]
            var[inside[seen], k] = spread[seen]
        errors.append(err)
        variances.append(var)
    return np.concatenate(errors), np.concatenate(variances)


def combine_views(errors: np.ndarray, variances: np.ndarray, min_views: int = 2) -> dict:
    """Equal-weight and inverse-variance means of each point's views (``errors, variances (P, V)``,
    NaN where a point has no view; points with fewer than ``min_views`` views left out).

    Returns ``{"points", "views_per_point", "one_view_cm", "equal_weights_cm", "inverse_variance_cm",
    "weighted_over_equal", "log_variance_within_share"}``: the mean absolute error of a single view,
    of the two means, their ratio, and the share of the spread (sum of squares about the mean) of log
    variance that lies within points.
    """
    seen = np.isfinite(errors)
    keep = seen.sum(1) >= min_views
    if not keep.any():
        raise ValueError(f"no surface point has {min_views} views")
    seen, e, variances = seen[keep], np.where(seen, errors, 0.0)[keep], np.where(seen, variances, 1.0)[keep]
    log_var = np.where(seen, np.log(variances), 0.0)
    weights = np.where(seen, 1.0 / variances, 0.0)
    count = seen.sum(1)
    equal = np.abs(e.sum(1) / count)
    weighted = np.abs((weights * e).sum(1) / weights.sum(1))
    point_mean = log_var.sum(1) / count
    within = float(np.sum(np.where(seen, log_var - point_mean[:, None], 0.0) ** 2))
    pooled = log_var[seen]
    total = float(np.sum((pooled - pooled.mean()) ** 2))
    return {
        "points": int(keep.sum()),
        "views_per_point": float(count.mean()),
        "one_view_cm": 100.0 * float((np.abs(e).sum(1) / count).mean()),
        "equal_weights_cm": 100.0 * float(equal.mean()),
        "inverse_variance_cm": 100.0 * float(weighted.mean()),
        "weighted_over_equal": float(weighted.mean() / equal.mean()),
        "log_variance_within_share": within / total if total > 0 else 0.0,
    }


def tracked_keyframes(config) -> tuple[list[KeyframeView], Intrinsics, float]:
    """Track ``config``'s sequence; every keyframe of its last packet holding it, at the packets'
    resolution, the tracker's depths scaled to metres by the median ratio of ground truth to them
    (1 for a tracker in metres).  Returns ``(views, intrinsics, scale)``."""
    sequence, tracker = build_tracking(config, torch.device("cpu"))
    last: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    intrinsics = None
    for event in tracking_events(FrameStream(sequence), tracker):
        packet = event.packet
        if packet is None or packet.depths is None or packet.depth_variances is None:
            continue
        intrinsics = packet.intrinsics
        for k, frame_id in enumerate(packet.frame_ids.tolist()):
            last[frame_id] = (packet.depths[k].double().numpy(), packet.depth_variances[k].double().numpy())
    if intrinsics is None:
        raise ValueError(f"{config.tracker.name}: no packet with depths and variances")
    size = (intrinsics.width, intrinsics.height)
    views = []
    for frame_id, (depth, variance) in sorted(last.items()):
        gt = sequence.ground_truth.depth(frame_id)
        pose = sequence.ground_truth.poses[frame_id]
        if gt is None or not np.isfinite(pose).all():
            continue
        gt = cv2.resize(gt, size, interpolation=cv2.INTER_NEAREST) if gt.shape[::-1] != size else gt
        views.append(KeyframeView(depth, variance, gt.astype(np.float64), pose.astype(np.float64)))
    if len(views) < 2:
        raise ValueError(f"{sequence.name}: fewer than two keyframes with ground-truth depth and pose")
    ratios = np.concatenate([(v.gt_depth / v.depth)[(v.gt_depth > 0) & (v.depth > 0) & np.isfinite(v.variance)]
                             for v in views])
    scale = float(np.median(ratios))
    for view in views:
        view.depth, view.variance = view.depth * scale, view.variance * scale**2
    return views, intrinsics, scale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config", help="experiment YAML (its first run's dataset and tracker)")
    parser.add_argument("overrides", nargs="*", help="dotted overrides, e.g. tracker.outlier_fraction=0")
    parser.add_argument("--stride", type=int, default=4, help="every this-many-th pixel of a keyframe is a point")
    parser.add_argument("--tolerance", type=float, default=0.02,
                        help="a keyframe sees a point where its ground-truth depth agrees to this fraction")
    args = parser.parse_args(argv)
    config = load_experiment(Path(args.config), args.overrides).runs[0].config
    set_threads(config.threads)
    try:
        views, intrinsics, scale = tracked_keyframes(config)
    except ValueError as error:
        print(f"{args.config}: {error}", file=sys.stderr)
        return 1
    report = {"config": args.config, "overrides": args.overrides, "tracker": config.tracker.name,
              "keyframes": len(views), "depth_scale": scale,
              **combine_views(*surface_views(views, intrinsics, args.stride, args.tolerance))}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
