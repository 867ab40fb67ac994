"""The fused CPU hash encoding: builds ``_kernels/hashgrid.c`` at first use and wraps it in autograd.

The kernel is plain C with OpenMP, compiled with the system C compiler (``$CC``, else ``cc``) into a
cache folder (``$NERFSLAM_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/nerfslam`` or ``~/.cache/nerfslam``)
keyed by a hash of the source, compiler and flags, and loaded with :mod:`ctypes`.  Plain C keeps the
build to about a second and free of the torch ABI; ``torch.utils.cpp_extension`` would take a minute on
two cores.  When no compiler works, :func:`load_kernel` returns ``None`` and :func:`kernel_error` says
why, so that :class:`~nerfslam.mapping.nerf.hashgrid.HashGrid` can fall back to its plain path.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("_kernels") / "hashgrid.c"
"""The kernel's C source."""

CFLAGS = (("-O3", "-ffp-contract=off", "-fopenmp", "-shared", "-fPIC"), ("-O3", "-ffp-contract=off", "-shared", "-fPIC"))
"""Compiler flags, tried in turn: the second builds a single-threaded kernel for compilers without
OpenMP (Apple's clang).  No ``-march=native``: a cache folder shared by different machines must stay
loadable on all of them, so the kernel picks its vector path (AVX-512 or AVX2) at run time.  No fused
multiply-adds (``-ffp-contract=off``): baseline x86-64 has none, and the vector paths must round as
the scalar one."""

SIMD_PATHS = ("scalar", "avx2", "avx512")
"""The kernel's paths for float tables with two features per level, narrowest first (the C kernel's
``SIMD_SCALAR``, ``SIMD_AVX2``, ``SIMD_AVX512``); the widest the CPU runs up to a cap serves."""

AUTO = "auto"
"""The cap that picks, when the kernel loads, the faster of the vector paths this CPU runs
(:func:`fastest_path`).  Which is faster depends on the CPU, not on its flags: on the 2-core Xeon
(AVX-512, AMX) of earlier development machines, 2^17 points at the default grid took 25.5 ms forward
on the AVX2 path and 42.4 ms with AVX-512 (its 16-wide gathers slowed by Intel's gather microcode
mitigation, Downfall, 2023); on the 2-core AMD EPYC (AVX-512) of later ones, 16.3 against 25.6 ms
(benchmark.py), and a 320x240 render took 0.91x as long.  The paths are bit-identical, so the choice
changes speed only."""

DEFAULT_SIMD_CAP = AUTO
"""The cap in force unless asked otherwise."""

SIMD_ENV = "NERFSLAM_HASHGRID_SIMD"
"""Environment variable that sets the cap when the kernel loads (``scalar``, ``avx2``, ``avx512`` or
``auto``): how a machine with AVX-512 tests and measures what a CPU without it runs."""

KERNEL_DTYPES = (torch.float32, torch.float64)
"""Table/point dtypes the kernel is built for."""

KERNEL_SUFFIXES = {
    (torch.float32, torch.float32): "f32",
    (torch.float64, torch.float64): "f64",
    (torch.float32, torch.bfloat16): "f32_bf16",
}
"""Kernel name suffix of each (table dtype, features dtype): features in the table's dtype, or bfloat16
from a float32 table (rounded to nearest, ties to even, as torch rounds)."""

GRAIN = 2**16
"""Point-levels per thread: smaller calls run on fewer threads, since waking and joining a thread costs
more than it saves there (milliseconds on a loaded machine)."""

_lock = threading.Lock()
_state: dict[str, object] = {}


def cache_dir() -> Path:
    """Folder holding the compiled kernels."""
    if "NERFSLAM_KERNEL_CACHE" in os.environ:
        return Path(os.environ["NERFSLAM_KERNEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "nerfslam"


def _build(compiler: str, flags: tuple[str, ...], target: Path) -> None:
    """Compiles :data:`SOURCE` into ``target`` atomically (parallel processes may race here)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *flags, str(SOURCE), "-o", tmp], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} {' '.join(flags)} failed on {SOURCE}:\n{proc.stderr.strip()}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _build_cached(compiler: str) -> Path:
    """A cached build for one of :data:`CFLAGS`, else a new build for the first that compiles."""
    targets = []
    for flags in CFLAGS:
        key = "\0".join([SOURCE.read_text(), compiler, *flags, sys.platform, platform.machine()])
        targets.append((flags, cache_dir() / f"hashgrid-{hashlib.sha256(key.encode()).hexdigest()[:16]}.so"))
    for _, target in targets:
        if target.is_file():
            return target
    errors = []
    for flags, target in targets:
        try:
            _build(compiler, flags, target)
            return target
        except RuntimeError as exc:
            errors.append(str(exc))
    raise RuntimeError("\n".join(errors))


def _declare(lib: ctypes.CDLL) -> None:
    ptr, i64, c_int = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    # points/table/grad, resolution, offset, dense, n, num_levels, F, num_threads, result
    for suffix in KERNEL_SUFFIXES.values():
        for kind, num_arrays in (("forward", 5), ("backward_table", 5), ("backward_points", 6)):
            # getattr caches the function object; lib[name] would return a fresh, undeclared one.
            fn = getattr(lib, f"hashgrid_{kind}_{suffix}")
            fn.argtypes = [ptr] * num_arrays + [i64] * 3 + [c_int, ptr]
            fn.restype = None
    lib.hashgrid_simd.argtypes, lib.hashgrid_simd.restype = [c_int], c_int


def load_kernel() -> ctypes.CDLL | None:
    """The compiled kernel library, building it on the first call; ``None`` if that failed."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]  # type: ignore[return-value]
        lib, error = None, None
        try:
            if not SOURCE.is_file():
                raise RuntimeError(f"kernel source {SOURCE} is missing from the installation")
            compiler = shutil.which(os.environ.get("CC", "cc"))
            if compiler is None:
                raise RuntimeError(f"no C compiler found (CC={os.environ.get('CC', 'cc')!r})")
            lib = ctypes.CDLL(str(_build_cached(compiler)))
            _declare(lib)
            lib.hashgrid_simd(_cap_index(lib, os.environ.get(SIMD_ENV) or DEFAULT_SIMD_CAP, SIMD_ENV))
        except (OSError, RuntimeError, AttributeError) as exc:
            error = str(exc)
        _state["lib"], _state["error"] = lib, error
        return lib


def _cap_index(lib: ctypes.CDLL, name: str, source: str) -> int:
    """The kernel's index of cap ``name`` (:data:`AUTO` resolved by :func:`_auto_path`); ``source``
    names where a bad one came from."""
    if name not in (*SIMD_PATHS, AUTO):
        raise ValueError(f"{source}: expected one of {', '.join((*SIMD_PATHS, AUTO))}, got {name!r}")
    return SIMD_PATHS.index(_auto_path(lib) if name == AUTO else name)


def _auto_path(lib: ctypes.CDLL) -> str:
    """:func:`fastest_path`, timed once per process."""
    if "fastest" not in _state:
        _state["fastest"] = fastest_path(lib)
    return _state["fastest"]  # type: ignore[return-value]


def fastest_path(lib: ctypes.CDLL, points: int = 2**15, repeats: int = 5) -> str:
    """The vector path this CPU runs that computes a forward fastest (one thread; medians of
    ``repeats``, the paths interleaved), at ``points`` random points of a grid of the default's 16
    levels of 16-2048 cells per axis, hashed into 2^16 rows each (8 MiB, so that the gathers leave the
    caches as the default grid's do); ``"scalar"`` where the CPU runs no vector path.  Takes ~0.1 s;
    leaves the kernel capped at the widest path."""
    widest = lib.hashgrid_simd(len(SIMD_PATHS) - 1)
    candidates = list(SIMD_PATHS[1 : widest + 1])
    if len(candidates) <= 1:
        return candidates[0] if candidates else "scalar"
    from nerfslam.mapping.nerf.hashgrid import level_resolutions  # (it imports this module)

    generator = torch.Generator().manual_seed(0)
    layout = LevelLayout.of(level_resolutions(16, 16, 2048), tuple(range(0, 17 * 2**16, 2**16)), (False,) * 16)
    table = torch.rand(16 * 2**16, 2, generator=generator)
    x = torch.rand(points, 3, generator=generator)
    out = torch.empty(points, 32, dtype=torch.bfloat16)
    seconds: dict[str, list[float]] = {path: [] for path in candidates}
    for _ in range(repeats):
        for path in candidates:
            lib.hashgrid_simd(SIMD_PATHS.index(path))
            start = time.perf_counter()
            _call("forward", (torch.float32, torch.bfloat16), x, table, layout=layout, n=points, features=2,
                  result=out, num_threads=1, lib=lib)
            seconds[path].append(time.perf_counter() - start)
    lib.hashgrid_simd(widest)
    median = {path: sorted(times)[len(times) // 2] for path, times in seconds.items()}
    fastest = min(median, key=median.get)
    log.info("hash-grid kernel: the %s path (forward %s, one thread, timed at load)", fastest,
             ", ".join(f"{path} {1000 * t:.1f} ms" for path, t in median.items()))
    return fastest


def simd_path(cap: str | None = None) -> str:
    """The path that serves float tables with 2 features per level (vector paths are bit-identical to
    the scalar loops): the widest this CPU runs up to the cap (:data:`DEFAULT_SIMD_CAP`, or
    :data:`SIMD_ENV`), or up to ``cap`` when given, which then stays in force (tests, benchmarks;
    :data:`AUTO`: the path chosen at load).  ``"scalar"`` without a kernel."""
    lib = load_kernel()
    if lib is None:
        return "scalar"
    return SIMD_PATHS[lib.hashgrid_simd(-1 if cap is None else _cap_index(lib, cap, "simd_path"))]


def simd_paths() -> tuple[str, ...]:
    """Every path this CPU can run, narrowest first."""
    lib = load_kernel()
    if lib is None:
        return ("scalar",)
    current = lib.hashgrid_simd(-1)
    try:
        widest = lib.hashgrid_simd(len(SIMD_PATHS) - 1)
    finally:
        lib.hashgrid_simd(current)
    return SIMD_PATHS[: widest + 1]


def kernel_error() -> str | None:
    """Why the kernel could not be loaded, or ``None`` (also before the first :func:`load_kernel`)."""
    return _state.get("error")  # type: ignore[return-value]


@dataclass(frozen=True)
class LevelLayout:
    """Where each level lives in the table, as the kernel reads it (CPU tensors).

    resolution: ``(L,)`` int64 cells per axis; offset: ``(L + 1,)`` int64 first row of each level
    (the last entry is the row count); dense: ``(L,)`` uint8, 1 where the level is indexed densely.
    """

    resolution: torch.Tensor
    offset: torch.Tensor
    dense: torch.Tensor

    @classmethod
    def of(cls, resolutions: tuple[int, ...], offsets: tuple[int, ...], dense: tuple[bool, ...]) -> "LevelLayout":
        return cls(
            torch.tensor(resolutions, dtype=torch.int64),
            torch.tensor(offsets, dtype=torch.int64),
            torch.tensor(dense, dtype=torch.uint8),
        )


def _threads(n: int, num_levels: int) -> int:
    """Threads for ``n`` points: torch's setting, fewer for small calls (see :data:`GRAIN`)."""
    return max(1, min(torch.get_num_threads(), num_levels, n * num_levels // GRAIN))


def _call(kind: str, dtypes: tuple[torch.dtype, torch.dtype], *tensors: torch.Tensor, layout: LevelLayout, n: int,
          features: int, result: torch.Tensor, num_threads: int, lib: ctypes.CDLL | None = None) -> None:
    """The kernel ``kind`` for ``dtypes`` on ``tensors``, into ``result``; ``lib`` the library (default
    :func:`load_kernel`'s, which :func:`fastest_path` cannot ask for while it loads)."""
    lib = lib or load_kernel()
    if lib is None:
        raise RuntimeError(f"fused hash-grid kernel unavailable: {kernel_error()}")
    num_levels = layout.resolution.numel()
    fn = getattr(lib, f"hashgrid_{kind}_{KERNEL_SUFFIXES[dtypes]}")
    fn(*(t.data_ptr() for t in tensors), layout.resolution.data_ptr(), layout.offset.data_ptr(),
       layout.dense.data_ptr(), n, num_levels, features, num_threads, result.data_ptr())


class FusedHashEncoding(torch.autograd.Function):
    """``points (N, 3)``, ``table (rows, F)`` -> ``features (N, L * F)``, CPU, float32 or float64.

    Both inputs must be contiguous and of the same dtype.  The features are in ``out_dtype`` (``None``:
    the table's; see :data:`KERNEL_SUFFIXES` for the pairs served), and so must be their gradient.  The
    backward saves only the points (and a
    reference to the table) and recomputes corners and weights; the point gradient is computed only
    when the points require it (it costs about one more forward).  Not twice differentiable.
    """

    @staticmethod
    def forward(ctx, points: torch.Tensor, table: torch.Tensor, layout: LevelLayout,
                out_dtype: torch.dtype | None = None) -> torch.Tensor:
        dtypes = (table.dtype, out_dtype or table.dtype)
        # The kernel reads raw memory: anything else would be read as garbage, so refuse it here.
        if not (points.device.type == table.device.type == "cpu" and points.dtype == table.dtype
                and dtypes in KERNEL_SUFFIXES and points.is_contiguous() and table.is_contiguous()
                and points.ndim == 2 and points.shape[1] == 3 and table.ndim == 2
                and table.shape[0] == int(layout.offset[-1])):
            raise ValueError(f"FusedHashEncoding needs contiguous CPU points (N, 3) and table "
                             f"({int(layout.offset[-1])}, F) of one dtype in {KERNEL_DTYPES}, features in "
                             f"that dtype or bfloat16 from float32, got points {tuple(points.shape)} "
                             f"{points.dtype} on {points.device}, table {tuple(table.shape)} {table.dtype} "
                             f"on {table.device} and features in {dtypes[1]}")
        n, features, num_levels = points.shape[0], table.shape[1], layout.resolution.numel()
        out = torch.empty(n, num_levels * features, dtype=dtypes[1])
        _call("forward", dtypes, points, table, layout=layout, n=n, features=features, result=out,
              num_threads=_threads(n, num_levels))
        ctx.save_for_backward(points, table)
        ctx.layout, ctx.dtypes = layout, dtypes
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_features: torch.Tensor):
        points, table = ctx.saved_tensors
        layout: LevelLayout = ctx.layout
        n, features, num_levels = points.shape[0], table.shape[1], layout.resolution.numel()
        grad_features = grad_features.to(ctx.dtypes[1]).contiguous()
        grad_points = grad_table = None
        num_threads = _threads(n, num_levels)
        if ctx.needs_input_grad[1]:
            grad_table = torch.empty_like(table)  # the kernel zeroes it, level by level
            _call("backward_table", ctx.dtypes, points, grad_features, layout=layout, n=n, features=features,
                  result=grad_table, num_threads=num_threads)
        if ctx.needs_input_grad[0]:
            partial = torch.zeros(num_threads, n, 3, dtype=table.dtype)
            _call("backward_points", ctx.dtypes, points, table, grad_features, layout=layout, n=n,
                  features=features, result=partial, num_threads=num_threads)
            grad_points = partial.sum(0)
        return grad_points, grad_table, None, None
