"""Machine and version facts that every benchmark records beside its timings."""
from __future__ import annotations

import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def git_describe():
    try:
        return subprocess.run(["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
                              capture_output=True, text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info(variant: str, packages=("mitsuba", "drjit", "numpy")) -> dict:
    """CPU, threads, load, LLVM and the versions of ``packages`` (distribution names)."""
    import drjit as dr

    def ver(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"git": git_describe(), "cpu_count": os.cpu_count(),
            "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "cpu_model": cpu_model(), "platform": platform.platform(),
            "python": platform.python_version(), "variant": variant,
            "drjit_threads": dr.thread_count(), "loadavg": load,
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "llvm": ".".join(map(str, dr.detail.llvm_version())) if variant.startswith("llvm") else None,
            "versions": {p: ver(p) for p in ("pm-medium",) + tuple(packages)}}


def history_compile():
    """(compile seconds, JIT kernels, cache misses, disk-cache hits) from Dr.Jit's kernel history."""
    import drjit as dr

    jit = [e for e in dr.kernel_history() if e.get("type") == dr.KernelType.JIT]
    comp = sum(e.get("codegen_time", 0.0) + e.get("backend_time", 0.0) for e in jit) / 1e3  # ms -> s
    misses = sum(1 for e in jit if not e.get("cache_hit"))
    disk = sum(1 for e in jit if e.get("cache_disk"))
    return comp, len(jit), misses, disk


def setup_renderer(variant: str) -> None:
    """Select ``variant``, silence Mitsuba's progress, record kernel history, register plugins."""
    import sys

    import drjit as dr
    import mitsuba as mi

    mi.set_variant(variant)
    mi.set_log_level(mi.LogLevel.Warn)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    sys.path.insert(0, str(ROOT))
    import pm_medium
    pm_medium.register()
