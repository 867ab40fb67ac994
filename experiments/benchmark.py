"""Throughput benchmarks of nerfslam's hot paths; prints one JSON object.

    python experiments/benchmark.py                    # every section
    python experiments/benchmark.py --only hashgrid    # chosen sections

A section is a function ``(args) -> dict`` registered in :data:`SECTIONS`; its options are added in
:func:`parse_args`.  Timings are medians of ``--repeats`` runs after ``--warmup`` runs.  Implementations
are timed interleaved within one run: on a shared machine the absolute numbers include the other
processes' load, so compare the ratios.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import platform
import statistics
import time
from typing import Callable

import cv2
import torch

from nerfslam.config.schema import PROTOCOLS
from nerfslam.engine.launchers import die_with_launcher
from nerfslam.engine.results import peak_rss_mb
from nerfslam.engine.run import set_threads
from nerfslam.mapping.nerf import hashgrid_fused
from nerfslam.mapping.nerf.hashgrid import HashGrid

HASHGRID_CONFIG = dict(num_levels=16, features_per_level=2, log2_table_size=19, base_resolution=16,
                       max_resolution=2048)
"""The grid of the issue's target (Instant-NGP's default)."""

NERFSTUDIO_FORWARD_BACKWARD_S = 1.27
"""nerfstudio's pure-PyTorch HashEncoding, forward+backward of 2^17 points at HASHGRID_CONFIG, measured
on a 2-core machine like ours (shared/notes/cpu-performance.md); the target is 5x faster."""


def _proc_status_mb(field: str) -> float:
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith(field + ":"))
    return int(line.split()[1]) / 2**10  # kB


def first_call_memory(fn: Callable[[], object]) -> dict[str, float] | None:
    """Peak RSS while ``fn()`` runs and its rise over the RSS before (Linux ``VmHWM``; ``None`` elsewhere).

    Meant for a fresh process: later calls reuse memory the allocator kept, which hides their peaks.
    """
    try:
        before = _proc_status_mb("VmRSS")
    except OSError:
        return None
    fn()
    peak = _proc_status_mb("VmHWM")
    return {"peak_rss_mb": round(peak, 1), "peak_rss_rise_mb": round(peak - before, 1)}


def in_fresh_process(fn: Callable, *args):
    """``fn(*args)`` in a new interpreter (spawned: its peak RSS starts from nothing) that dies with
    this one, so that a killed benchmark leaves nothing running to skew the next measurement."""
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=context, initializer=die_with_launcher) as pool:
        return pool.submit(fn, *args).result()


def interleaved_medians(steps: dict[str, Callable[[], object]], repeats: int, warmup: int) -> dict[str, dict]:
    """Median wall time (``wall_s``) and process CPU time, all threads (``cpu_s``), of each step; the
    steps run in turn each round so that all see the same load.  On a loaded machine wall time also
    counts waiting for a core, which CPU time does not."""
    samples: dict[str, dict[str, list[float]]] = {name: {"wall_s": [], "cpu_s": []} for name in steps}
    for round_ in range(warmup + repeats):
        for name, fn in steps.items():
            wall, cpu = time.perf_counter(), time.process_time()
            fn()
            if round_ >= warmup:
                samples[name]["wall_s"].append(time.perf_counter() - wall)
                samples[name]["cpu_s"].append(time.process_time() - cpu)
    return {name: {key: statistics.median(values) for key, values in times.items()}
            for name, times in samples.items()}


def _hashgrid_inputs(implementation: str, points: int, seed: int):
    torch.manual_seed(seed)
    grid = HashGrid(**HASHGRID_CONFIG, implementation=implementation)
    generator = torch.Generator().manual_seed(seed)
    return grid, torch.rand(points, 3, generator=generator), torch.randn(points, grid.output_dim, generator=generator)


def _hashgrid_steps(grid: HashGrid, points: torch.Tensor, grad_out: torch.Tensor) -> dict[str, Callable[[], None]]:
    """What the mapper does with the encoding: forward (recording autograd), and forward+backward to the
    table, without and with the point gradient that pose refinement needs."""

    def forward() -> None:
        grid(points)

    def forward_backward(point_grad: bool = False) -> None:
        grid(points.requires_grad_(point_grad)).backward(grad_out)
        # Dropped so that each call, and its memory peak, includes allocating the gradients.
        grid.table.grad = points.grad = None
        points.requires_grad_(False)

    return {"forward": forward, "forward_backward": forward_backward,
            "forward_backward_point_grad": lambda: forward_backward(True)}


def _hashgrid_memory(implementation: str, points: int, seed: int, threads: int) -> dict[str, float] | None:
    torch.set_num_threads(threads)
    steps = _hashgrid_steps(*_hashgrid_inputs(implementation, points, seed))
    return first_call_memory(steps["forward_backward"])


def _capped(path: str, fn: Callable[[], None]) -> Callable[[], None]:
    """``fn`` run with the fused kernel capped at SIMD ``path``."""

    def call() -> None:
        hashgrid_fused.simd_path(path)
        fn()

    return call


def bench_hashgrid(args: argparse.Namespace) -> dict:
    """Hash-grid points/s at HASHGRID_CONFIG: the fused kernel on every SIMD path this CPU runs
    (``fused-avx512``, ``fused-avx2``, ``fused-scalar``), and plain PyTorch, interleaved in one run."""
    n = args.hashgrid_points
    implementations = ["plain"]
    result: dict = {"config": HASHGRID_CONFIG, "points": n}
    steps: dict[str, Callable[[], None]] = {}
    if hashgrid_fused.load_kernel() is None:
        result["fused"] = {"unavailable": hashgrid_fused.kernel_error()}
    else:
        fused_steps = _hashgrid_steps(*_hashgrid_inputs("fused", n, args.seed))
        for path in reversed(hashgrid_fused.simd_paths()):
            implementations.append(f"fused-{path}")
            steps.update({f"fused-{path}/{step}": _capped(path, fn) for step, fn in fused_steps.items()})
    steps.update({f"plain/{step}": fn for step, fn in _hashgrid_steps(*_hashgrid_inputs("plain", n, args.seed)).items()})
    try:
        seconds = interleaved_medians(steps, args.repeats, args.warmup)
    finally:
        hashgrid_fused.simd_path(hashgrid_fused.DEFAULT_SIMD_CAP)
    for impl in implementations:
        entry = {}
        for key, value in seconds.items():
            if key.startswith(f"{impl}/"):
                step = key.split("/", 1)[1]
                entry[f"{step}_s"] = round(value["wall_s"], 4)
                entry[f"{step}_cpu_s"] = round(value["cpu_s"], 4)
                entry[f"{step}_points_per_s"] = round(n / value["wall_s"])
        if impl == "plain" or impl == implementations[1]:  # the kernel's memory does not depend on the path
            entry["forward_backward_memory"] = in_fresh_process(_hashgrid_memory, impl.split("-")[0], n, args.seed,
                                                                args.threads)
        entry["speedup_over_nerfstudio"] = round(NERFSTUDIO_FORWARD_BACKWARD_S / entry["forward_backward_s"], 2)
        result[impl] = entry
    target = NERFSTUDIO_FORWARD_BACKWARD_S / 5
    result["target"] = {"nerfstudio_forward_backward_s": NERFSTUDIO_FORWARD_BACKWARD_S,
                        "forward_backward_s_max": round(target, 3),
                        "met": {impl: result[impl]["forward_backward_s"] <= target for impl in implementations}}
    return result


MAPPER_PATHS = {
    "avx512+bf16": dict(cpu="native", simd="avx512", mlp_precision="bfloat16"),
    "avx2+bf16": dict(cpu="native", simd="avx2", mlp_precision="bfloat16"),
    "avx2+bf16+refine_poses": dict(cpu="native", simd="avx2", mlp_precision="bfloat16", refine_poses=True),
    "avx2+fp32": dict(cpu="avx2", simd="avx2", mlp_precision="float32"),
    "avx2+fp32+refine_poses": dict(cpu="avx2", simd="avx2", mlp_precision="float32", refine_poses=True),
    "scalar+fp32": dict(cpu="avx2", simd="scalar", mlp_precision="float32"),
}
"""Mapper configurations timed on each CPU path (fused hash grid, stratified samples, HASHGRID_CONFIG):
``cpu`` native, or ``avx2``: oneDNN and ATen capped as on a CPU without AVX-512 (:data:`CPU_CAPS`);
``simd`` the hash kernel's path; on a native bf16 CPU, ``avx2+bf16`` is what the defaults pick.  Pose
refinement adds the hash grid's point gradient (about one more forward) and the poses' Adam."""

CPU_CAPS = {
    "native": {},
    "avx2": {"ONEDNN_MAX_CPU_ISA": "AVX2", "DNNL_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"},
}
"""Environment that makes oneDNN and ATen behave as on a CPU without AVX-512 (set before torch is
imported, in a fresh process); there ``scalar`` is the hash kernel's fallback, not a CPU without AVX2."""

MAPPER_TARGETS = {"avx2+fp32": 7.0, "avx2+bf16": 6.2}
"""Steps/s a path must reach: the lower path's target, and the fastest path's figure before the
AVX2 work (6.2-7.4 on the development machines then)."""


def _mapper_packet(keyframes: int = 20, width: int = 320, height: int = 240, seed: int = 0):
    """Keyframes of random colour looking out from a circle at walls 2 m away (stratified sampling
    cost does not depend on the content)."""
    import math

    from nerfslam.geometry.camera import Intrinsics
    from nerfslam.geometry.lie import so3_exp
    from nerfslam.interfaces import KeyframePacket

    generator = torch.Generator().manual_seed(seed)
    angles = torch.arange(keyframes) * (2 * math.pi / keyframes)
    poses = torch.eye(4).repeat(keyframes, 1, 1)
    poses[:, :3, :3] = so3_exp(torch.stack([torch.zeros_like(angles), angles, torch.zeros_like(angles)], -1))
    poses[:, :3, 3] = 0.5 * torch.stack([torch.sin(angles), torch.zeros_like(angles), torch.cos(angles)], -1)
    depths = torch.full((keyframes, height, width), 2.0)
    return KeyframePacket(
        frame_ids=torch.arange(keyframes), poses=poses, pose_covariances=torch.eye(6).repeat(keyframes, 1, 1),
        images=torch.rand(keyframes, height, width, 3, generator=generator), depths=depths,
        depth_variances=torch.full_like(depths, 1e-4),
        intrinsics=Intrinsics(0.8 * width, 0.8 * width, width / 2, height / 2, width, height),
    )


def _build_mapper(name: str, args: argparse.Namespace):
    """The mapper of path ``name`` with the benchmark's keyframes, and its hash-kernel path."""
    from nerfslam.mapping.nerf.mapper import NeRFMapper, NeRFMapperConfig

    options = dict(MAPPER_PATHS[name])
    simd = options.pop("simd")
    options.pop("cpu")
    config = NeRFMapperConfig(**HASHGRID_CONFIG, **options, hashgrid_implementation="fused",
                              rays_per_batch=args.mapper_rays, samples_per_ray=args.mapper_samples)
    mapper = NeRFMapper(config, seed=args.seed, bounds=[[-3.0, -3.0, -3.0], [3.0, 3.0, 3.0]])
    mapper.add_packet(_mapper_packet(seed=args.seed))
    return mapper, simd


def _mapper_group(names: list[str], args: argparse.Namespace) -> dict:
    """In a fresh process (whose oneDNN/ATen the caller capped): the mappers of ``names`` timed
    interleaved, ``--repeats`` steps each after ``--warmup`` (medians), so that they share the load."""
    torch.set_num_threads(args.threads)
    mappers, first_step_s = {}, {}
    for name in names:
        mapper, simd = _build_mapper(name, args)
        hashgrid_fused.simd_path(simd)
        start = time.perf_counter()
        mapper.step()
        first_step_s[name] = time.perf_counter() - start
        mappers[name] = (mapper, simd)

    def step(mapper, simd):
        hashgrid_fused.simd_path(simd)
        mapper.step()

    seconds = interleaved_medians({n: (lambda m=m, s=s: step(m, s)) for n, (m, s) in mappers.items()},
                                  args.repeats, args.warmup)
    return {name: {"step_s": round(seconds[name]["wall_s"], 4), "step_cpu_s": round(seconds[name]["cpu_s"], 4),
                   "steps_per_s": round(1 / seconds[name]["wall_s"], 2), "first_step_s": round(first_step_s[name], 2),
                   "aten_cpu_capability": torch.backends.cpu.get_cpu_capability(), "hashgrid_simd": simd,
                   "mlp_precision": mapper.mlp_precision}
            for name, (mapper, simd) in mappers.items()}


def _mapper_memory(name: str, args: argparse.Namespace) -> dict[str, float] | None:
    """Peak RSS of a fresh process building the mapper of ``name`` and taking 4 steps."""
    torch.set_num_threads(args.threads)
    mapper, simd = _build_mapper(name, args)
    hashgrid_fused.simd_path(simd)
    mapper.step()  # the first step allocates the optimiser state
    return first_call_memory(lambda: [mapper.step() for _ in range(3)])


def in_fresh_process_with(env: dict[str, str], fn: Callable, *args):
    """:func:`in_fresh_process` with ``env`` added to the child's environment."""
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    try:
        return in_fresh_process(fn, *args)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def bench_mapper(args: argparse.Namespace) -> dict:
    """Full NeRF mapper steps/s (sampling, field, rendering, loss, backward, Adam) at ``--mapper-rays``
    x ``--mapper-samples`` on every CPU path this machine can run (:data:`MAPPER_PATHS`): one fresh
    process per ``cpu`` setting, its paths interleaved there; the peak RSS of each in its own process."""
    result: dict = {"hashgrid": HASHGRID_CONFIG, "rays": args.mapper_rays, "samples_per_ray": args.mapper_samples}
    if hashgrid_fused.load_kernel() is None:
        return {**result, "unavailable": hashgrid_fused.kernel_error()}
    runnable = hashgrid_fused.simd_paths()
    groups: dict[str, list[str]] = {}
    for name, options in MAPPER_PATHS.items():
        if options["simd"] not in runnable:
            result[name] = {"skipped": f"this CPU cannot run the {options['simd']} hash kernel"}
        else:
            groups.setdefault(options["cpu"], []).append(name)
    for cpu, names in groups.items():
        timings = in_fresh_process_with(CPU_CAPS[cpu], _mapper_group, names, args)
        for name in names:
            memory = in_fresh_process_with(CPU_CAPS[cpu], _mapper_memory, name, args)
            result[name] = {**timings[name], "memory": memory}
    result["targets"] = {name: {"steps_per_s_min": low, "met": result[name].get("steps_per_s", 0) >= low}
                         for name, low in MAPPER_TARGETS.items() if "steps_per_s" in result.get(name, {})}
    return result


TRACKING_FPS_MIN = 10
"""The tracker's target (#18, #19): 10 frames/s at 320x240 on one core (``--threads 1``), the rate it
must hold beside a mapper on the other core."""


def bench_tracking(args: argparse.Namespace) -> dict:
    """Dense BA tracker frames/s with ``conf/slam.yaml``'s dataset (the default synthetic scene at
    320x240, ``--tracking-frames`` frames), tracker and covariances: flow, BA, covariances and packets
    included, frame loading not; with the ATE it reached."""
    import dataclasses
    from pathlib import Path

    from nerfslam.config.sweep import load_experiment
    from nerfslam.engine.assembly import build_tracking
    from nerfslam.engine.frame_stream import FrameStream
    from nerfslam.engine.tracking_feed import tracking_events
    from nerfslam.eval.metrics import ate_rmse

    conf = Path(__file__).resolve().parents[1] / "conf" / "slam.yaml"
    config = load_experiment(conf, [f"dataset.frames={args.tracking_frames}"]).runs[0].config
    sequence, tracker = build_tracking(dataclasses.replace(config, seed=args.seed), torch.device("cpu"))
    seconds, packets, frames = 0.0, 0, len(sequence)
    for event in tracking_events(FrameStream(sequence), tracker):
        seconds += event.seconds
        packets += event.packet is not None
    frame_ids, poses = tracker.trajectory()
    ground_truth = torch.from_numpy(sequence.ground_truth.poses[frame_ids.numpy()])
    ate, _ = ate_rmse(poses[:, :3, 3].double(), ground_truth[:, :3, 3], align="sim3")
    fps = frames / seconds
    return {"scene": sequence.name, "resolution": [sequence.intrinsics.width, sequence.intrinsics.height],
            "frames": frames, "keyframes": len(frame_ids), "packets": packets, "seconds": round(seconds, 2),
            "frames_per_s": round(fps, 2), "ate_rmse_cm": round(ate * 100, 2),
            "threads": {"torch": torch.get_num_threads(), "opencv": cv2.getNumThreads()},
            "target": {"frames_per_s_min": TRACKING_FPS_MIN, "threads": 1,
                       "met": fps >= TRACKING_FPS_MIN and torch.get_num_threads() == cv2.getNumThreads() == 1}}


def bench_evaluation(args: argparse.Namespace) -> dict:
    """A final evaluation of a finished NeRF run (``--checkpoint RUN_DIR``, its ``config.yaml``
    re-read) timed with and without the renders' empty-space skip, interleaved (one untimed round
    first, which also reads the ground truth; medians of ``--evaluation-repeats``), and how far the
    metrics move between the two (the skip must stay within rendering noise: 0.1 dB, 1 % of Depth L1)."""
    from pathlib import Path

    from nerfslam.config.registry import build
    from nerfslam.config.sweep import load_experiment
    from nerfslam.eval.protocols import Evaluator
    from nerfslam.mapping.nerf.mapper import NeRFMapper

    if args.checkpoint is None:
        return {"skipped": "give --checkpoint RUN_DIR (a NeRF run folder with nerf_mapper.ckpt)"}
    run_dir = Path(args.checkpoint)
    config = load_experiment(run_dir / "config.yaml").runs[0].config
    evaluator = Evaluator(build("dataset", config.dataset), config.eval, "cpu")
    mapper = NeRFMapper.load(run_dir)
    alphas = {"every_sample": 0.0, "skip_empty": mapper.config.render_skip_alpha}
    metrics: dict[str, dict] = {}

    def evaluate(name: str) -> None:
        mapper.config.render_skip_alpha = alphas[name]
        metrics[name] = evaluator.evaluate(mapper, final=True)

    seconds = interleaved_medians({name: (lambda n=name: evaluate(n)) for name in alphas}, args.evaluation_repeats, warmup=1)
    result: dict = {"run": str(run_dir), "render_skip_alpha": alphas["skip_empty"], "repeats": args.evaluation_repeats}
    for name in alphas:
        result[name] = {"seconds": round(seconds[name]["wall_s"], 2),
                        **{p: {k: metrics[name][p][k] for k in ("psnr", "depth_l1_cm")} for p in PROTOCOLS if p in metrics[name]}}
    result["skip_over_every_sample"] = round(seconds["skip_empty"]["wall_s"] / seconds["every_sample"]["wall_s"], 3)
    result["change"] = {p: {"psnr_db": result["skip_empty"][p]["psnr"] - result["every_sample"][p]["psnr"],
                            "depth_l1_relative": result["skip_empty"][p]["depth_l1_cm"] / result["every_sample"][p]["depth_l1_cm"] - 1}
                        for p in PROTOCOLS if p in result["every_sample"]}
    return result


SECTIONS: dict[str, Callable[[argparse.Namespace], dict]] = {
    "hashgrid": bench_hashgrid,
    "mapper": bench_mapper,
    "tracking": bench_tracking,
    "evaluation": bench_evaluation,
}
"""Section name -> benchmark; each returns a JSON-serialisable dict."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=sorted(SECTIONS), help="sections to run (default: all)")
    parser.add_argument("--threads", type=int, default=2,
                        help="threads of torch's and OpenCV's pools (the tracker's flow runs on OpenCV's)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hashgrid-points", type=int, default=2**17, help="points per hash-grid call")
    parser.add_argument("--mapper-rays", type=int, default=4096, help="rays per mapper step")
    parser.add_argument("--mapper-samples", type=int, default=48, help="stratified samples per ray")
    parser.add_argument("--tracking-frames", type=int, default=200, help="synthetic frames the tracker runs on")
    parser.add_argument("--checkpoint", help="evaluation: a finished NeRF run folder (nerf_mapper.ckpt, config.yaml)")
    parser.add_argument("--evaluation-repeats", type=int, default=2,
                        help="timed final evaluations per mode (each tens of seconds at 320x240)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    set_threads(args.threads)
    report: dict = {"conditions": {
        "torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "cpu_count": os.cpu_count(), "threads": args.threads, "repeats": args.repeats, "warmup": args.warmup,
        "load_average_before": [round(v, 2) for v in os.getloadavg()],
        "note": "absolute timings include other processes' load; compare implementations by their ratios"}}
    for name in args.only or SECTIONS:
        report[name] = SECTIONS[name](args)
    report["conditions"]["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    report["conditions"]["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
