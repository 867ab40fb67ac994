"""Benchmark TSDF-Fusion and sigma-Fusion: integration throughput, meshing and evaluation-render cost.

Runs the oracle tracker (ground-truth poses, noisy or exact depth) over a generated synthetic scene,
fuses every keyframe into a grid of ``--voxels`` along the scene's longest side, and prints one JSON
object: keyframes integrated per second, marching-cubes time, ray-cast render time per image at the
scene's resolution (the first render of a mesh also builds its BVH: reported apart), and the
rendered Depth L1 against ground truth at every 10th frame's ground-truth pose, over the pixels the
mesh covers (a sanity check of the ordering, not the evaluation protocol).  Timings are wall-clock
on whatever else the machine is doing.

    python experiments/benchmark_fusion.py --scene diorama --frames 120 --voxels 256 --threads 2
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from nerfslam.config.registry import build, lookup
from nerfslam.engine.frame_stream import FrameStream
from nerfslam.engine.tracking_feed import tracking_events
from nerfslam.tracking.oracle import OracleTrackerConfig


def _oracle_packets(sequence, depth: str, seed: int) -> tuple[list, float]:
    """Every packet of the oracle tracker over ``sequence``, and the seconds spent inside it."""
    tracker = build("tracker", OracleTrackerConfig(poses="gt", depth=depth), ground_truth=sequence.ground_truth, seed=seed)
    events = list(tracking_events(FrameStream(sequence), tracker))
    return [e.packet for e in events if e.packet is not None], sum(e.seconds for e in events)


def _benchmark_mapper(name: str, packets: list, sequence, voxels: int, views: list[int], device: str) -> dict:
    config = lookup("mapper", name).config_cls(name=name, voxels=voxels)
    mapper = build("mapper", config, bounds=sequence.ground_truth.bounds(), device=device)
    for packet in packets:
        mapper.add_packet(packet)
    steps = int(mapper.step()["pending_keyframes"])  # the first step allocates the grid: not timed
    if steps == 0:
        raise SystemExit("need at least two keyframes to time integration; use more --frames")
    start = time.perf_counter()
    for _ in range(steps):
        mapper.step()
    integrate_s = time.perf_counter() - start
    start = time.perf_counter()
    mesh = mapper.mesh()
    mesh_s = time.perf_counter() - start
    errors, hits, render_s = [], [], []
    for i in views:
        start = time.perf_counter()
        depth = mapper.render(torch.from_numpy(sequence.ground_truth.poses[i]), sequence.intrinsics).depth.numpy()
        render_s.append(time.perf_counter() - start)
        truth = sequence.ground_truth.depth(i)
        valid = truth > 0
        hit = valid & np.isfinite(depth)
        errors.append(np.abs(depth - truth)[hit])
        hits.append(hit.sum() / valid.sum())
    errors = np.concatenate(errors)
    return {
        "grid": list(mapper.volume.shape),
        "voxel_size_m": mapper.volume.voxel_size,
        "keyframes": len(mapper.keyframe_poses()[0]),
        "integrate_keyframes_per_s": steps / integrate_s,
        "integrate_ms_per_keyframe": 1e3 * integrate_s / steps,
        "marching_cubes_s": mesh_s,
        "mesh_faces": len(mesh.faces),
        "first_render_ms": 1e3 * render_s[0],
        "render_ms_per_image": 1e3 * float(np.median(render_s[1:] or render_s)),
        "depth_l1_cm": 100 * float(errors.mean()),
        "depth_median_cm": 100 * float(np.median(errors)),
        "hit_fraction": float(np.mean(hits)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="diorama")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--voxels", type=int, default=256)
    parser.add_argument("--depth", choices=["noisy", "gt"], default="noisy")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    dataset_config = lookup("dataset", "synthetic").config_cls(
        name="synthetic", scene=args.scene, frames=args.frames, width=args.width, height=args.height
    )
    sequence = build("dataset", dataset_config)
    packets, tracking_s = _oracle_packets(sequence, args.depth, args.seed)
    views = list(range(0, len(sequence), 10))
    result = {
        "scene": args.scene,
        "frames": len(sequence),
        "resolution": [sequence.intrinsics.width, sequence.intrinsics.height],
        "depth": args.depth,
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "oracle_frames_per_s": len(sequence) / tracking_s,
        "mappers": {name: _benchmark_mapper(name, packets, sequence, args.voxels, views, args.device) for name in ("tsdf", "sigma_fusion")},
        "note": "wall-clock timings; on a shared machine they include other processes' load",
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
