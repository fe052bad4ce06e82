"""What the benchmarks share: latency summaries and the description of the machine a number was measured on."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# Published dense peaks (FLOP/s) of the GPUs we are lent: fp32 on CUDA cores, and the tensor cores' TF32 and
# bf16 (NVIDIA H100 datasheet, SXM5; the H200 has the H100's compute). Matched against ``device_kind``.
GPU_PEAKS = {
    "H100 PCIe": {"fp32": 51.2e12, "tf32": 378e12, "bf16": 756e12},
    "H100": {"fp32": 66.9e12, "tf32": 494.7e12, "bf16": 989.4e12},
    "H200": {"fp32": 66.9e12, "tf32": 494.7e12, "bf16": 989.4e12},
}
# fp32 FLOP per cycle per core (two FMA units): AVX-512 64, AVX2 32 (REFERENCE.md)
CPU_FLOP_PER_CYCLE = {"avx512": 64, "avx2": 32}


def machine_info() -> dict:
    """The device JAX runs on and the host: ``platform``, ``device``, ``cpu_count``, ``machine``, ``jax_version``."""
    device = jax.devices()[0]
    return {"platform": device.platform, "device": device.device_kind, "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "jax_version": jax.__version__}


def cpu_info() -> dict:
    """This host's CPU from ``/proc/cpuinfo``: ``cpu`` (model), ``isa`` (avx512 / avx2 / the machine), ``mhz``
    (the first core's clock now; ``None`` if unknown) and ``cores`` this process may use."""
    cpu, mhz, flags = platform.processor() or platform.machine(), None, []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("cpu MHz") and mhz is None:
                mhz = float(line.split(":", 1)[1])
            if line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
    except OSError:
        pass
    isa = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else platform.machine()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "isa": isa, "mhz": mhz, "cores": cores}


def peak_flops() -> dict:
    """The published or computed peak FLOP/s of ``jax.devices()[0]``: ``{"fp32", "tf32"?, "bf16"?, "source"}``
    (a CPU: cores × fp32 FLOP/cycle × clock; its bf16 products run at the fp32 rate at best). ``{}`` if unknown."""
    device = jax.devices()[0]
    if device.platform == "gpu":
        kind = device.device_kind
        for name, peaks in GPU_PEAKS.items():
            if name in kind:
                return {**peaks, "source": f"datasheet ({name})"}
        return {}
    info = cpu_info()
    per_cycle = CPU_FLOP_PER_CYCLE.get(info["isa"])
    if per_cycle is None or info["mhz"] is None:
        return {}
    fp32 = info["cores"] * per_cycle * info["mhz"] * 1e6
    return {"fp32": fp32, "bf16": fp32,
            "source": f"{info['cores']} cores x {per_cycle} FLOP/cycle ({info['isa']}) x {info['mhz']:.0f} MHz"}


def time_calls(fn, calls: int, warmup: int) -> list[float]:
    """Wall seconds of each of ``calls`` calls of ``fn()``, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def percentiles(times_s, scale: float, qs: tuple[int, ...] = (50, 90)) -> dict[str, float]:
    """``{"p<q>": ..., "mean": ..., "n": ...}`` of the times ``times_s`` (seconds) multiplied by ``scale``."""
    t = np.asarray(times_s) * scale
    return {**{f"p{q}": float(np.percentile(t, q)) for q in qs}, "mean": float(t.mean()), "n": int(t.size)}


def matmul_floor(threads: int, size: int = 2048, reps: int = 10) -> dict[str, float]:
    """GFLOP/s of a ``size``³ fp32 matmul in XLA (and PyTorch where installed) on ``threads`` threads."""
    flops = 2 * size**3
    out = {}
    x = jnp.ones((size, size), jnp.float32)
    mm = jax.jit(lambda a, b: a @ b)
    out["jax"] = flops / min(time_calls(lambda: mm(x, x).block_until_ready(), reps, 1)) / 1e9
    try:
        import torch
    except ImportError:
        return out
    torch.set_num_threads(threads)
    t = torch.ones(size, size)
    out["torch"] = flops / min(time_calls(lambda: t @ t, reps, 1)) / 1e9
    return out


def cpu_machine_info(threads: int) -> dict:
    """``machine_info`` plus the CPU, its ISA and clock, the threads a CPU benchmark ran on, XLA's flags and the
    versions of every runtime."""
    from compact_jax.deploy.runtimes import package_versions

    cpu = cpu_info()
    versions = package_versions()
    return {**machine_info(), "cpu": cpu["cpu"], "isa": cpu["isa"], "mhz": cpu["mhz"], "affinity": cpu["cores"],
            "threads": threads, "jax_threads": "XLA default (every core this process may use)",
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "python": platform.python_version(), "versions": versions}
