"""What the machine can do fast, decided once and recorded with every run.

bfloat16 matrix products are fast only on native bf16 units (AVX512-BF16 or AMX-BF16 on x86 CPUs, and
CUDA devices of compute capability 8.0 and newer).  Elsewhere oneDNN emulates them: on a 2-core AVX2
EPYC a (196608, 64) x (64, 64) product took 800 ms in bfloat16 against 68 ms in float32, which made
the mapper 10x slower and its 120 s runs miss every quality target.  So ``mapper.mlp_precision: auto``
(the default) picks bfloat16 only on such hardware, and a bfloat16 forced elsewhere is warned about.
"""

from __future__ import annotations

import functools
import logging
import platform
import warnings
from pathlib import Path

import torch

log = logging.getLogger(__name__)

BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")
"""/proc/cpuinfo flags of native bfloat16 matrix units on x86 CPUs."""

EMULATED_BF16_SLOWDOWN = 12
"""How much slower emulated bfloat16 products were than float32 (800 against 68 ms, AVX2 EPYC)."""


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's ``key: value`` lines of /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    info = {}
    for line in text.split("\n\n", 1)[0].splitlines():
        key, _, value = line.partition(":")
        info[key.strip()] = value.strip()
    return info


def cpu_model() -> str:
    """The CPU's model name (e.g. 'AMD EPYC 7B13'), or what the platform reports."""
    return _cpuinfo().get("model name") or platform.processor() or platform.machine() or "unknown"


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` multiplies bfloat16 matrices on native units rather than emulating them."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    flags = set(_cpuinfo().get("flags", "").split())
    return bool(flags & set(BF16_CPU_FLAGS)) and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def mlp_precision(requested: str, device: torch.device | str = "cpu") -> str:
    """The precision the MLPs compute in: ``requested`` (``auto``, ``bfloat16`` or ``float32``) with
    ``auto`` resolved for ``device``; logs the choice, and warns once if bfloat16 is forced on a device
    that would emulate it."""
    native = native_bf16(device)
    if requested == "auto":
        chosen = "bfloat16" if native else "float32"
        log.info("mapper.mlp_precision auto: %s (%s native bfloat16 units on %s)", chosen,
                 "with" if native else "no", _device_name(device))
        return chosen
    if requested == "bfloat16" and not native:
        _warn_emulated_bf16(_device_name(device))
    return requested


@functools.cache
def _warn_emulated_bf16(device_name: str) -> None:
    warnings.warn(f"mapper.mlp_precision=bfloat16 on {device_name}, which has no native bfloat16 units: its "
                  f"products are emulated, about {EMULATED_BF16_SLOWDOWN}x slower than float32; use "
                  f"mapper.mlp_precision=auto or float32", RuntimeWarning, stacklevel=3)


def _device_name(device: torch.device | str) -> str:
    device = torch.device(device)
    return torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model()


def describe(device: torch.device | str, mlp_precision: str | None) -> dict[str, object]:
    """The ``hardware`` block of results.json: the CPU, the hash kernel's SIMD path, the MLP precision
    the run used (None for mappers without MLPs) and torch's intra-op threads."""
    from nerfslam.mapping.nerf import hashgrid_fused

    device = torch.device(device)
    return {
        "cpu": cpu_model(),
        "device": _device_name(device),
        "hashgrid_simd": hashgrid_fused.simd_path(),
        "native_bf16": native_bf16(device),
        "mlp_precision": mlp_precision,
        "threads": torch.get_num_threads(),
    }
