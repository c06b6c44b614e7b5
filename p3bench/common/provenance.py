"""What every result records about where it came from: package versions and the machine."""

from __future__ import annotations

import functools
import math
import platform
import time
from importlib import metadata

#: Distributions whose versions change results.
TRACKED_PACKAGES = (
    "p3bench",
    "numpy",
    "torch",
    "gymnasium",
    "mujoco",
    "stable-baselines3",
    "h5py",
    "pandas",
    "scipy",
    "rerun-sdk",
)


def package_versions() -> dict[str, str]:
    """Return ``{distribution: version}`` for the tracked packages (``"absent"`` when not installed)."""
    versions: dict[str, str] = {}
    for name in TRACKED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    versions["python"] = platform.python_version()
    return versions


def _cpuinfo_field(name: str) -> str | None:
    """The first ``name : value`` of ``/proc/cpuinfo`` (``None`` where there is none, e.g. not Linux)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.split(":", 1)[0].strip() == name:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    return _cpuinfo_field("model name") or platform.processor() or platform.machine()


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where unknown)."""
    return set((_cpuinfo_field("flags") or "").split())


def measure_gemm_gflops(size: int = 512, repeats: int = 7) -> float:
    """This machine's float32 GEMM speed on one torch thread now (GFLOP/s, best of ``repeats``; about 20 ms).

    Recorded beside every run and model (:func:`machine_record`, measured afresh for each, since the reading
    moves with what else runs: a process that starts several runs hours apart must not give them all its
    first one), so that wall times measured on one machine can be rescaled to another (the CPU varies between
    machines here: a ratio of GEMM speeds carries over, seconds do not).
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        left, right = torch.randn(size, size), torch.randn(size, size)
        torch.matmul(left, right)  # warm-up
        best = math.inf
        for _ in range(repeats):
            start = time.perf_counter()
            torch.matmul(left, right)
            best = min(best, time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)
    return 2 * size**3 / best / 1e9


#: :func:`measure_gemm_gflops` once per process: the speed a sweep's plan rescales stored times to
gemm_gflops = functools.cache(measure_gemm_gflops)


def machine_record() -> dict[str, object]:
    """What a result records about the machine it was measured on, its GEMM speed measured now
    (:func:`measure_gemm_gflops`; it rescales the result's times), and the vector instruction set that torch's
    CPU kernels dispatch to (``cpu_capability``: ``AVX512``, ``AVX2``, ...).

    The capability is part of a result's bits: the same code, seed and CPU vendor give float-level different
    rollouts under AVX-512 and AVX2 kernels, and P3's ES amplifies them (measured, session 40: a walker2d run
    made on an AVX2 machine is repeated bit for bit on an AVX-512 one only under ``ATEN_CPU_CAPABILITY=avx2``).
    """
    import torch  # lazily, as in measure_gemm_gflops

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_name(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "gemm_gflops_1_thread": round(measure_gemm_gflops(), 2),
    }
