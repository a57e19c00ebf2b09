"""What every benchmark records about the machine it ran on: the CPU's model and the instruction
sets that change our kernels' speed (AVX-512, AVX2), the core count, and JAX's device."""

from __future__ import annotations

import os
import platform

__all__ = ["cpu_info", "machine_info"]


def cpu_info() -> dict:
    """``cpu_model``, ``avx512f``, ``avx2`` (bool) and ``cores`` (usable by this process)."""
    model, flags = "", []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and not model:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags") and not flags:
                    flags = line.split(":", 1)[1].split()
                if model and flags:
                    break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu_model": model or platform.processor() or platform.machine(), "avx512f": "avx512f" in flags,
            "avx2": "avx2" in flags, "cores": cores}


def machine_info() -> dict:
    """:func:`cpu_info` and JAX's version, platform and first device (imports JAX)."""
    import jax

    return cpu_info() | {"jax": jax.__version__, "platform": jax.default_backend(), "device": str(jax.devices()[0]),
                         "device_kind": jax.devices()[0].device_kind}
