"""The learner's device and what it can do; the seeds of a run.

:func:`resolve_device` reads ``device`` (``auto``, ``cpu``, ``cuda:N``),
:func:`seed_everything` seeds torch, NumPy and Python at the start of a run, and
:func:`bf16_matmul_units` says whether a device multiplies bfloat16 matrices natively (where
bfloat16 is not emulated and slower than float32).

Example:
    >>> import torch
    >>> bf16_matmul_units(torch.device("cpu"), flags="fpu sse2 avx2 avx512f avx512_bf16")
    'CPU flags avx512_bf16'
    >>> bf16_matmul_units(torch.device("cpu"), flags="fpu sse2 avx2 avx512f") is None
    True
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from torchrl_cdpp.app.settings import ConfigError

__all__ = [
    "BF16_CPU_FLAGS",
    "COMPILE_BACKENDS",
    "bf16_matmul_units",
    "compile_with_eager_random",
    "cpu_flags",
    "resolve_device",
    "seed_everything",
]


def resolve_device(name: str) -> torch.device:
    """``"auto"`` is CUDA when available, else CPU; a CUDA device that is absent is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name} is invalid: CUDA is not available on this machine")
    return device


def seed_everything(seed: int) -> None:
    """Seeds torch, NumPy and Python's ``random``."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


#: The torch.compile backends of ``compile_backend``, the default first: Inductor generates fused
#: code; ``aot_eager`` (Dynamo and AOTAutograd) and ``eager`` (Dynamo alone) trace as it does and
#: run the traced graphs as they are, torch's backends for telling a tracing problem from a
#: code-generation one.
COMPILE_BACKENDS = ("inductor", "aot_eager", "eager")


def compile_with_eager_random() -> None:
    """Makes torch.compile'd code draw random numbers with eager's generator (process-wide).

    Inductor's own CPU normals are far slower than eager's ``torch.randn`` (about 2 ms per CDPP
    update at batch 64, docs/PERFORMANCE.md); the app's ``compile=true`` and the benchmarks
    that mimic it set this once.
    """
    import torch._inductor.config as inductor_config

    inductor_config.fallback_random = True


#: CPU flags (as /proc/cpuinfo names them) of bfloat16 matrix instructions: Intel AMX, and the
#: AVX512-BF16 dot products of Cooper Lake, Sapphire Rapids and AMD Zen 4 and later.
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """The flags of the first CPU in ``/proc/cpuinfo`` (or in the text given); empty if none."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:  # not Linux: no flags known, so nothing is assumed
            return set()
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("flags", "Features"):
            return set(value.split())
    return set()


def bf16_matmul_units(device: torch.device, flags: str | None = None) -> str | None:
    """Why ``device`` multiplies bfloat16 matrices natively (a short reason), else ``None``.

    CPU: one of :data:`BF16_CPU_FLAGS` in ``/proc/cpuinfo`` (or in ``flags``: a flags string
    such as lscpu prints, or a cpuinfo text). CUDA: ``torch.cuda.is_bf16_supported(including_emulation=False)``.
    """
    device = torch.device(device)
    if device.type == "cuda":
        # Native bfloat16 only: with emulation allowed, pre-Ampere GPUs (V100, T4) say True.
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False):
            return f"{torch.cuda.get_device_name(device)} supports bfloat16"
        return None
    if device.type != "cpu":
        return None
    if flags is not None and ":" not in flags:
        present = set(flags.split())  # a bare flags string
    else:
        present = cpu_flags(flags)
    found = [flag for flag in BF16_CPU_FLAGS if flag in present]
    return f"CPU flags {', '.join(found)}" if found else None
