#!/usr/bin/env python3
"""Benchmark of ``pm_medium._gather``: the kd-tree walks compiled with and without LLVM's
hardware gathers (``PM_MEDIUM_HARDWARE_GATHERS`` 1 against 0), side by side in one run.

A benchmark, not a test. Each case runs both ways, best of ``--repeats`` after a warm-up (each
way compiles its own kernels then), the two rotated: the bound grid and the candidate tables of
the ``bench_animate`` plume at 100k particles (the rebuild's walks), the bound grid at 1M, a
direct ``knn`` (k = 8) of 1M queries on the 1M plume, and renders under ``pmvolpath`` of the
100k plume (256x256, 16 spp) and of ``scenes/steam_cup.xml`` (128x128, its 16 spp). Outputs are
compared: bound-grid words, table words and kNN distances must be identical; images agree to
the film's own run-to-run differences (relative 1e-5).

Writes ``docs/bench_gathers.json`` and ``docs/bench_gathers.png`` (time without over with, per
case) and prints a table. On CPUs where LLVM already emits hardware gathers the two ways compile
the same code and the ratios read 1.

Usage::

    python scripts/bench_gathers.py [--repeats 3] [--quick]
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

import harness
from bench_animate import K2, plume_positions, pm_medium_dict, scene_dict

ENV = "PM_MEDIUM_HARDWARE_GATHERS"


def both_ways(name, run, same, repeats):
    """Time ``run()`` with the feature off ("0") and on ("1"); ``same(a, b)`` checks the outputs."""
    import drjit as dr

    def way(choice):
        def f():
            os.environ[ENV] = choice
            out = run()
            dr.sync_thread()
            return out

        return f

    best, res = harness.best_of({"off": way("0"), "on": way("1")}, repeats)
    os.environ.pop(ENV, None)
    row = {
        "case": name,
        "seconds": best,
        "off_over_on": best["off"] / best["on"],
        "same": bool(same(res["off"], res["on"])),
    }
    print(
        f"  {name}: off {best['off']:.3f} s, on {best['on']:.3f} s: {row['off_over_on']:.2f}x, same {row['same']}",
        flush=True,
    )
    return row


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="a smoke run: 20k / 50k particles, 32x32 renders")
    args = ap.parse_args(argv)
    harness.setup(args.variant)
    import drjit as dr
    import mitsuba as mi

    from pm_medium.density import BoundGrid, CandidateTable, default_candidates
    from pm_medium.kdtree import ParticleMap

    info = harness.machine_info(args.variant)
    print(harness.describe(info), flush=True)
    t_run = time.perf_counter()
    small, large = (20_000, 50_000) if args.quick else (100_000, 1_000_000)
    res, res_cup = (32, 32) if args.quick else (256, 128)
    equal = lambda a, b: all(np.array_equal(x, y) for x, y in zip(a, b))  # noqa: E731
    close = lambda a, b: np.allclose(a, b, rtol=1e-5, atol=1e-7)  # noqa: E731
    words = lambda g: (np.asarray(g._cells).copy(),)  # noqa: E731
    rows = []

    pm_s = ParticleMap(plume_positions(small)[0].astype(np.float32))
    grid_s = BoundGrid(pm_s, 8, K2, 0.5)
    rows.append(
        both_ways(f"bound grid {small // 1000}k", lambda: words(BoundGrid(pm_s, 8, K2, 0.5)), equal, args.repeats)
    )

    def tables():
        t = CandidateTable.build(pm_s, grid_s, 8, default_candidates(8), check_share=False)
        return (np.asarray(t._table).copy(),)

    rows.append(both_ways(f"tables {small // 1000}k", tables, equal, args.repeats))
    pos_l = plume_positions(large)[0].astype(np.float32)
    pm_l = ParticleMap(pos_l)
    rows.append(
        both_ways(f"bound grid {large // 1000}k", lambda: words(BoundGrid(pm_l, 8, K2, 0.5)), equal, args.repeats)
    )
    rng = np.random.default_rng(0)
    lo, hi = pos_l.min(0), pos_l.max(0)
    q = rng.uniform(lo, hi, (large, 3)).astype(np.float32)
    knn = lambda: tuple(np.asarray(v).copy() for v in pm_l.knn(q, 8))  # noqa: E731
    rows.append(both_ways(f"knn k=8, {large // 1000}k queries", knn, equal, args.repeats))

    integ = {"type": "pmvolpath", "max_depth": 8}
    plume = mi.load_dict(
        scene_dict(mi.load_dict(pm_medium_dict(plume_positions(small)[0].astype(np.float32))), res, 16, integ)
    )
    render = lambda s: lambda: np.asarray(mi.render(s, seed=1), np.float64)  # noqa: E731
    rows.append(both_ways(f"render plume {small // 1000}k, pmvolpath", render(plume), close, args.repeats))
    mi.file_resolver().prepend(str(harness.SCENES))
    cup = mi.load_file(str(harness.SCENES / "steam_cup.xml"), res=str(res_cup))
    rows.append(both_ways("render steam cup, pmvolpath", render(cup), close, args.repeats))
    dr.sync_thread()

    cols = [("case", -32), ("off s", 8), ("on s", 8), ("off/on", 7), ("same", 5)]
    print()
    print(
        harness.table(
            cols,
            [
                [
                    r["case"],
                    f"{r['seconds']['off']:.3f}",
                    f"{r['seconds']['on']:.3f}",
                    f"{r['off_over_on']:.2f}x",
                    "yes" if r["same"] else "NO",
                ]
                for r in rows
            ],
        )
    )
    targets = [
        harness.target(
            "outputs the same both ways",
            all(r["same"] for r in rows),
            ", ".join(r["case"] for r in rows if not r["same"]) or "every case",
        )
    ]
    print()
    harness.print_targets(targets)

    out = args.out / "bench_gathers.json"
    runtime = time.perf_counter() - t_run
    harness.write_json(
        out,
        {
            "machine": info,
            "command": harness.command_line(argv),
            "repeats": args.repeats,
            "quick": args.quick,
            "runtime_seconds": runtime,
            "cases": rows,
            "targets": targets,
        },
    )
    plt = harness.pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.barh([r["case"] for r in rows][::-1], [r["off_over_on"] for r in rows][::-1], color="#4477aa")
    ax.axvline(1.0, color="k", lw=0.8)
    for i, r in enumerate(rows[::-1]):
        ax.text(r["off_over_on"], i, f" {r['off_over_on']:.2f}x", va="center", fontsize=8)
    ax.set_xlabel(f"time without hardware gathers / with (best of {args.repeats}, one run)")
    ax.set_title(harness.describe(info, chart=True), fontsize=8)
    fig.tight_layout()
    chart = args.out / "bench_gathers.png"
    harness.save_figure(fig, chart, 110)
    harness.finish(runtime, [out, chart])
    return 0 if all(t["pass"] for t in targets) else 1


if __name__ == "__main__":
    sys.exit(main())
