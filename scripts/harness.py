"""What the benchmarks in scripts/ share: set-up, interleaved best-of timing, machine facts,
tables, PASS/FAIL targets and the JSON and chart they write.

A benchmark (``bench_*.py``) is a case file that says what it measures and imports this module;
``python scripts/bench_x.py`` puts scripts/ first on ``sys.path``, and the package is installed
(editable) in the project's venv, so nothing edits ``sys.path``.

Timing rules, the same in every benchmark: one untimed warm-up per competitor first (Dr.Jit
compiles its kernels then), then the best of ``repeats`` runs, the competitors rotated within each
repeat (``rotation``) so that noise from other work on the machine hits all of them alike. Where a
ratio is the target, ``rounds`` keeps every run and ``paired_ratio`` takes the median of the
rounds' ratios: on this shared machine best-of ratios of the same code moved by 0.24 run to run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SCENES = ROOT / "scenes"


# -- set-up ----------------------------------------------------------------------------------


def arg_parser(doc: str) -> argparse.ArgumentParser:
    """A parser described by the first paragraph of ``doc``, with ``--variant`` and ``--out``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", type=Path, default=DOCS, help="where the JSON and chart go")
    return ap


def setup(variant: str, renderer: bool = True) -> None:
    """Select ``variant``; with ``renderer``, also silence Mitsuba below warnings, record Dr.Jit's
    kernel history (for ``history_compile``) and register the package's plugins."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(variant)
    if renderer:
        mi.set_log_level(mi.LogLevel.Warn)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        import pm_medium

        pm_medium.register()


def command_line(argv=None) -> str:
    """The command as run: the script's name and its arguments."""
    return " ".join([Path(sys.argv[0]).name] + list(argv or sys.argv[1:]))


# -- timing ----------------------------------------------------------------------------------


def rotation(names, repeats: int) -> list:
    """``(repeat, name)`` in run order: every name once per repeat, who goes first rotated."""
    names = list(names)
    return [(r, n) for r in range(repeats) for n in names[r % len(names) :] + names[: r % len(names)]]


def best_of(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Warm up each callable once, then its best wall time of ``repeats`` calls, interleaved.

    Each callable does its whole job (Dr.Jit ones evaluate and sync inside) and returns its result.
    Returns ``(best seconds per name, result of the last call per name)``.
    """
    results = {n: f() for n, f in fns.items()}  # warm-up: Dr.Jit compiles kernels on first use
    best = {n: math.inf for n in fns}
    for _, n in rotation(fns, repeats):
        results[n] = None  # drop the previous result before timing (memory)
        t0 = time.perf_counter()
        results[n] = fns[n]()
        best[n] = min(best[n], time.perf_counter() - t0)
    return best, results


def synced(f):
    """``f`` followed by ``dr.sync_thread()``: a Dr.Jit callable timed until the device is done
    (kernels run asynchronously). Returns what ``f`` returns."""

    def run():
        import drjit as dr

        out = f()
        dr.sync_thread()
        return out

    return run


def rounds(fns: dict, repeats: int, warm_up: bool = True) -> dict:
    """Warm up each callable once (unless the caller has: ``warm_up`` False), then ``repeats``
    rounds of one call each, rotated within a round (``rotation``). Returns ``{name: [seconds
    of round 0, 1, ...]}``.

    For ratios on a shared machine: a round's calls run seconds apart, so contention that lasts
    longer than a round slows every competitor of that round alike, and the median over rounds
    of their per-round ratio (``paired_ratio``) ignores the rounds a burst hit one of them in.
    """
    if warm_up:
        for f in fns.values():
            f()  # warm-up: Dr.Jit compiles kernels on first use
    secs = {n: [0.0] * repeats for n in fns}
    for r, n in rotation(fns, repeats):
        t0 = time.perf_counter()
        out = fns[n]()
        secs[n][r] = time.perf_counter() - t0
        del out  # before the next call (memory)
    return secs


def paired_ratio(num, den) -> dict:
    """Per-round ratios ``num[r] / den[r]`` of two ``rounds`` lists: their median, quartiles,
    extremes and count, and the best-of ratio ``min(num) / min(den)`` beside them."""
    r = np.asarray(num, np.float64) / np.asarray(den, np.float64)
    q1, med, q3 = np.percentile(r, [25, 50, 75])
    return {
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "min": float(r.min()),
        "max": float(r.max()),
        "rounds": int(len(r)),
        "best_of": float(min(num) / min(den)),
    }


def module_at(rev: str, path: str, package: str):
    """(module, commit): the package module at ``path`` (e.g. ``pm_medium/kdtree/build_jit.py``)
    as of git revision ``rev``, imported beside the checked-out one inside ``package`` (so its
    relative imports resolve to today's modules). For benchmarks that time a change against its
    parent in one process. Exits with git's message when ``rev`` or ``path`` is unknown."""
    import importlib.util

    git = ["git", "-C", str(ROOT)]
    run = lambda *a: subprocess.run(git + list(a), capture_output=True, text=True, check=True)  # noqa: E731
    try:
        sha = run("rev-parse", "--verify", f"{rev}^{{commit}}").stdout.strip()
        src = run("show", f"{sha}:{path}").stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"{Path(sys.argv[0]).name}: revision {rev!r}, {path}: {e.stderr.strip() or e}") from None
    name = f"{package}._{Path(path).stem}_at_{sha[:12]}"
    mod = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader=None))
    mod.__package__ = package
    sys.modules[name] = mod
    exec(compile(src, f"{sha[:12]}:{path}", "exec"), mod.__dict__)
    return mod, sha


def history_compile():
    """(compile seconds, JIT kernels, cache misses, disk-cache hits) from Dr.Jit's kernel history
    since it was last read (reading it clears it)."""
    import drjit as dr

    jit = [e for e in dr.kernel_history() if e.get("type") == dr.KernelType.JIT]
    comp = sum(e.get("codegen_time", 0.0) + e.get("backend_time", 0.0) for e in jit) / 1e3  # ms -> s
    misses = sum(1 for e in jit if not e.get("cache_hit"))
    disk = sum(1 for e in jit if e.get("cache_disk"))
    return comp, len(jit), misses, disk


def render(scene, spp: int, seed: int = 0, integrator=None):
    """One timed render: ``(wall seconds, image as numpy, history_compile() of this render)``.

    The timed region is ``np.asarray(mi.render(...))``: tracing, compiling (if not cached) and
    running the kernel, and the copy out.
    """
    import drjit as dr
    import mitsuba as mi

    dr.kernel_history()  # clear
    dr.sync_thread()
    kw = {} if integrator is None else {"integrator": integrator}
    t0 = time.perf_counter()
    img = np.asarray(mi.render(scene, spp=spp, seed=seed, **kw))
    secs = time.perf_counter() - t0
    return secs, img, history_compile()


def render_uncompiled(scene, spp: int, seed: int = 0, integrator=None):
    """A timed render that compiled no kernel: ``render``, rendered once more when the first
    compiled one (a warm-up at another spp did not make it; it is cached now).

    Returns ``(seconds, image, history_compile(), discarded)``, those of the kept run, and
    ``discarded``: None, or ``{"seconds", "compile_seconds", "cache_misses"}`` of the run set
    aside.
    """
    secs, img, hist = render(scene, spp, seed, integrator)
    if not hist[2]:
        return secs, img, hist, None
    discarded = {"seconds": secs, "compile_seconds": hist[0], "cache_misses": hist[2]}
    img = None
    secs, img, hist = render(scene, spp, seed, integrator)
    return secs, img, hist, discarded


def rmse(img, ref) -> float:
    """Root mean square difference over all pixels and channels, in float64."""
    d = img.astype(np.float64) - ref.astype(np.float64)
    return float(np.sqrt(np.mean(d * d)))


# -- machine ---------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def git_describe():
    try:
        return (
            subprocess.run(
                ["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
                capture_output=True,
                text=True,
                timeout=10,
                check=False,
            ).stdout.strip()
            or None
        )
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
    return {
        "git": git_describe(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_model": cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "variant": variant,
        "drjit_threads": dr.thread_count(),
        "loadavg": load,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "llvm": ".".join(map(str, dr.detail.llvm_version())) if variant.startswith("llvm") else None,
        "llvm_target": llvm_target() if variant.startswith("llvm") else None,
        "versions": {p: ver(p) for p in ("pm-medium",) + tuple(packages)},
    }


def llvm_target():
    """Dr.Jit's LLVM target: ``{"cpu": "znver3", "vector_width": 8}`` (16 lanes on AVX-512, 8 on
    AVX2), read from libdrjit-core (its C API has no Python binding), or None. Timings from
    machines of different widths are not comparable: the SIMD packets differ."""
    import ctypes

    import drjit as dr

    try:
        lib = ctypes.CDLL(str(Path(dr.__file__).parent / "libdrjit-core.so"))
        cpu, width = lib._Z19jit_llvm_target_cpuv, lib._Z21jit_llvm_vector_widthv
    except (OSError, AttributeError):
        return None
    cpu.restype, width.restype = ctypes.c_char_p, ctypes.c_uint32
    return {"cpu": (cpu() or b"").decode(), "vector_width": int(width())}


def describe(info: dict, packages=("mitsuba", "drjit"), chart: bool = False) -> str:
    """One line on the machine and versions: for the printed summary, or (``chart``) a title."""
    v = info["versions"]
    sep = ", variant " if chart else "; "
    t = info.get("llvm_target")
    cpu = info["cpu_model"] + (f" ({t['cpu']}, {t['vector_width']} lanes)" if t else "")
    return f"{cpu}, {info['cpu_count']} CPUs{sep}{info['variant']}; " + ", ".join(f"{p} {v[p]}" for p in packages)


# -- report ----------------------------------------------------------------------------------


def table(columns, rows) -> str:
    """A text table: ``columns`` is ``[(title, width)]`` (negative width: left-aligned); each row
    a list of cells (strings; cells beyond the columns are appended as they are) or a string."""

    def line(cells):
        fixed = [f"{c:<{-w}}" if w < 0 else f"{c:>{w}}" for c, (_, w) in zip(cells, columns)]
        return " ".join(fixed) + "".join(cells[len(columns) :])

    head = line([t for t, _ in columns])
    return "\n".join([head, "-" * len(head)] + [r if isinstance(r, str) else line(r) for r in rows])


def target(name: str, ok: bool, detail: str, scene=None, **extra) -> dict:
    """A PASS/FAIL target as the JSON records it: ``{scene?, target, pass, **extra, detail}``."""
    return {**({} if scene is None else {"scene": scene}), "target": name, "pass": bool(ok), **extra, "detail": detail}


def print_targets(targets) -> None:
    for t in targets:
        where = f"[{t['scene']}] " if "scene" in t else ""
        print(f"{'PASS' if t['pass'] else 'FAIL'}  {where}{t['target']}: {t['detail']}")


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def grouped_bars(ax, series, width: float, fmt=None, fontsize=8):
    """Series side by side at x = 0, 1, ...: ``series`` is ``[(label, values, color)]`` (None or
    NaN: no bar); with ``fmt`` (e.g. ``"{:.1f}"``), each bar labelled. Returns the x positions."""
    x = np.arange(len(series[0][1]))
    for i, (label, values, color) in enumerate(series):
        vals = np.array([np.nan if v is None else v for v in values], np.float64)
        bars = ax.bar(x + (i - (len(series) - 1) / 2) * width, vals, width, label=label, color=color)
        if fmt:
            ax.bar_label(
                bars, labels=["" if np.isnan(v) else fmt.format(v) for v in vals], fontsize=fontsize, padding=1
            )
    return x


def srgb(img: np.ndarray) -> np.ndarray:
    """Linear RGB (the first three channels) clipped to [0, 1], to sRGB in [0, 1]."""
    a = np.clip(img[..., :3], 0.0, 1.0)
    return np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055)


def finish(runtime: float, paths, compiled_in_timed=()) -> None:
    """The closing lines: kernels compiled inside timed runs (if any), run time, files written."""
    if compiled_in_timed:
        print("note: kernels compiled inside timed renders for " + ", ".join(compiled_in_timed))
    print(f"\nruntime {runtime:.1f} s; wrote " + " and ".join(str(p) for p in paths))
