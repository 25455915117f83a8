#!/usr/bin/env python3
"""Benchmark the kd-tree walk against the walk of a git revision, in paired rounds, on the queries that use it.

A benchmark, not a test: what a change to ``pm_medium/kdtree/traversal.py`` buys, its ``walk``
or its trees' device layouts. That module and ``pm_medium/kdtree/build_jit.py`` (which packs the
layouts) as of ``--against REV`` (default ``HEAD~1``) are imported beside today's
(``harness.module_at``; the revision's build packs the revision's layouts), and every case
below builds its maps and runs its queries under each revision in turn: ``ParticleMap`` calls
``build_tree`` and ``walk`` through ``pm_medium.kdtree.queries``, which is where they are
swapped; everything else is today's. Each case first checks that both revisions give the same
answers, bit for bit (images too), then times ``--rounds`` (7) paired rounds, the two
revisions' order alternating, and reports the median of the rounds' ratios today/REV with
quartiles. On this shared machine single timings of the same code moved by 1.3-1.5x; paired
medians of the same comparison moved by 0.02-0.15 between runs (stop 35), so read differences
below that as noise.

Cases, on ``bench_animate``'s plume (fast tree layout unless named ``compact``):

- ``grid 8-NN``: the bound grid's build queries, 8-NN at the centres of the cells near the gas
  (100k and 1M particles);
- ``table walk``: the candidate tables' build walk, 49 nearest keys at the busy cells' centres
  (100k);
- ``random 8-NN``: 400k points uniform over the padded box, within the search radius (100k);
- ``cylinder``: 200k rays' particle counts in a cylinder of radius 0.02 (100k);
- ``render``: the plume under ``pmvolpath`` (max_depth 8), 128x128, with the medium's default
  settings (100k: candidate tables; 1M: none) and at 100k without tables (``candidates`` 0).

Writes ``docs/bench_walk.json`` and ``docs/bench_walk.png`` (``--out``) and prints a table.

Usage::

    python scripts/bench_walk.py [--against REV] [--rounds 7] [--cases grid table ...] [--quick]
"""

from __future__ import annotations

import sys
import time
from unittest import mock

import numpy as np

import harness

WALK_MODULE = "pm_medium/kdtree/traversal.py"
BUILD_MODULE = "pm_medium/kdtree/build_jit.py"
CASES = ("grid", "table", "random", "cylinder", "render")


def query_cases(n: int, which, layout: str = "fast") -> dict:
    """name -> callable returning host arrays, for the walk cases at ``n`` particles."""
    import drjit as dr
    import mitsuba as mi

    from pm_medium._gather import hardware_gathers
    from pm_medium.density import BoundGrid
    from pm_medium.density import candidates as C
    from pm_medium.kdtree import ParticleMap

    from bench_animate import K2, plume_positions

    pos = plume_positions(n)[0].astype(np.float32)
    pm = ParticleMap(pos, layout=layout)
    grid = BoundGrid(pm, 8, K2, 0.5)
    tag = f"{n // 1000}k" + ("" if layout == "fast" else f" {layout}")
    out = {}

    def knn8(points, radius):  # 8-NN within ``radius``, on hardware gathers as the medium's builds run them
        def run():
            with hardware_gathers():
                a, b = pm.knn(points, 8, max_radius=radius)
                dr.eval(a, b)
            return np.asarray(a), np.asarray(b)

        return run

    if "grid" in which:
        centres = grid.centre_points(grid.queried_cells(pm))  # the build's own queries
        dr.eval(centres)

        out[f"grid 8-NN {tag}"] = knn8(centres, grid._far)
    if "table" in which:
        cells = C.busy_cells(grid)

        def table_walk():
            ids, cert = C.centre_keys(pm, grid, cells, C.CANDIDATES)
            dr.eval(ids, cert)
            return (np.asarray(cert),) + tuple(np.asarray(i) for i in ids)

        out[f"table walk {tag}"] = table_walk
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(grid.bbox.min), np.asarray(grid.bbox.max)
    if "random" in which:
        x = rng.uniform(lo, hi, (400_000, 3)).astype(np.float32)

        out[f"random 8-NN {tag}"] = knn8(x, grid.radius)
    if "cylinder" in which:
        o = rng.uniform(lo, hi, (200_000, 3)).astype(np.float32)
        d = rng.normal(size=(200_000, 3)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)

        def cylinder():
            c = pm.count_in_cylinder(o, d, mi.Float(0.0), mi.Float(0.5), 0.02)
            dr.eval(c)
            return (np.asarray(c),)

        out[f"cylinder {tag}"] = cylinder
    return out


def render_case(n: int, res: int, spp: int, **params):
    """(name, callable) rendering the plume scene at ``n`` particles; the callable takes a seed."""
    import drjit as dr
    import mitsuba as mi

    from bench_animate import plume_positions, pm_medium_dict, scene_dict

    pos = plume_positions(n)[0].astype(np.float32)
    scene = mi.load_dict(scene_dict(pm_medium_dict(pos, **params), res, spp, {"type": "pmvolpath", "max_depth": 8}))
    label = f"render {n // 1000}k {res}^2 {spp} spp" + (" no tables" if params.get("candidates") == 0 else "")

    def render(seed=0):
        img = np.asarray(mi.render(scene, spp=spp, seed=seed))
        dr.sync_thread()
        return (img,)

    return label, render


def kdtree_at(rev: str):
    """``((walk, build_tree), commit)``: the walk of ``WALK_MODULE`` and the build of
    ``BUILD_MODULE`` as of ``rev``, the build's names from the traversal module (its layouts)
    rebound to the revision's, so that it packs the trees that revision's walk reads."""
    from pm_medium.kdtree import traversal

    trav, sha = harness.module_at(rev, WALK_MODULE, "pm_medium.kdtree")
    build, _ = harness.module_at(sha, BUILD_MODULE, "pm_medium.kdtree")
    for name, value in list(vars(build).items()):
        if hasattr(trav, name) and getattr(traversal, name, None) is value:
            setattr(build, name, getattr(trav, name))
    return (trav.walk, build.build_tree), sha


def under(kdtree):
    """A context in which ``ParticleMap`` builds and walks with ``kdtree`` ((walk, build_tree))."""
    import contextlib

    from pm_medium.kdtree import queries

    walk, build_tree = kdtree
    stack = contextlib.ExitStack()
    stack.enter_context(mock.patch.object(queries, "walk", walk))
    stack.enter_context(mock.patch.object(queries, "build_tree", build_tree))
    return stack


def under_each(make, kdtrees: dict) -> dict:
    """{revision: callable}: ``make()`` (a dict of name -> callable, whose maps it builds) run
    under each revision's kd-tree, its callables wrapped to run under it too."""
    out = {}
    for rev, kd in kdtrees.items():
        with under(kd):
            fns = make()
        for name, fn in fns.items():

            def run(fn=fn, kd=kd):
                with under(kd):
                    return fn()

            out.setdefault(name, {})[rev] = harness.synced(run)
    return out


def paired(fns: dict, rounds: int) -> dict:
    """Same answers under both revisions (``fns``: revision -> callable), then ``rounds`` paired
    rounds (``harness.rounds``)."""
    a, b = (f() for f in fns.values())  # also the warm-up: each revision's kernels compile here
    same = len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    secs = harness.rounds(fns, rounds, warm_up=False)
    first, second = secs.values()
    return {"same": bool(same), "round_seconds": secs, "paired": harness.paired_ratio(first, second)}


def plot(rows, info, against: str, path) -> None:
    plt = harness.pyplot()
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(rows) + 1.6))
    y = np.arange(len(rows))[::-1]
    med = [r["paired"]["median"] for r in rows]
    err = np.array([[m - r["paired"]["q1"], r["paired"]["q3"] - m] for m, r in zip(med, rows)]).T
    ax.barh(y, med, xerr=err, color=["tab:blue" if m <= 1.0 else "tab:red" for m in med], capsize=3)
    for yi, m, r in zip(y, med, rows):
        ax.text(r["paired"]["q3"] + 0.005, yi, f"{m:.2f}x", va="center", fontsize=8)
    ax.axvline(1.0, color="k", lw=1)
    lo = min(r["paired"]["q1"] for r in rows)
    ax.set_xlim(max(0.0, min(lo, 1.0) - 0.1), max(1.0, max(r["paired"]["q3"] for r in rows)) + 0.08)
    ax.set_yticks(y, [r["case"] for r in rows], fontsize=8)
    ax.set_xlabel(f"time today / time at {against[:10]} (median of paired rounds; bars: quartiles)")
    ax.set_title("kd-tree walk and layout against a revision's: " + harness.describe(info, chart=True), fontsize=8)
    fig.tight_layout()
    harness.save_figure(fig, path, 110)


def main(argv=None) -> int:
    ap = harness.arg_parser(__doc__)
    ap.add_argument(
        "--against", default="HEAD~1", metavar="REV", help="the revision whose walk and tree layouts to time (HEAD~1)"
    )
    ap.add_argument("--rounds", type=int, default=None, help="paired rounds per case (default 7, quick 3)")
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--compact", action="store_true", help="also the query cases on the compact tree layout")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 20k particles (and 100k for '1M'), 32x32")
    args = ap.parse_args(argv)
    rounds = args.rounds or (3 if args.quick else 7)
    if rounds < 1:
        ap.error(f"--rounds must be >= 1, got {rounds}")
    harness.setup(args.variant)
    info = harness.machine_info(args.variant)
    print(harness.describe(info), flush=True)
    old, sha = kdtree_at(args.against)
    from pm_medium.kdtree import build_jit, traversal

    kdtrees = {"today": (traversal.walk, build_jit.build_tree), f"at {sha[:10]}": old}
    small, big = (20_000, 100_000) if args.quick else (100_000, 1_000_000)
    res = 32 if args.quick else 128
    t_run = time.perf_counter()

    def make():
        fns = {}
        if "grid" in args.cases:
            fns |= query_cases(big, ("grid",))
        fns |= query_cases(small, args.cases)
        if args.compact:
            fns |= query_cases(small, args.cases, layout="compact")
        if "render" in args.cases:
            for n, spp, params in ((small, 8, {}), (small, 8, {"candidates": 0}), (big, 4, {})):
                label, fn = render_case(n, res, spp, **params)
                fns[label] = fn
        return fns

    rows = []
    for name, fns in under_each(make, kdtrees).items():
        row = {"case": name} | paired(fns, rounds)
        p = row["paired"]
        print(
            f"  {name:32s} same answers {row['same']}; today/{sha[:10]} {p['median']:.3f}x "
            f"(quartiles {p['q1']:.2f}-{p['q3']:.2f}; best-of {p['best_of']:.2f}x)",
            flush=True,
        )
        rows.append(row)
    cols = [("case", -32), ("same", 5), ("median", 8), ("quartiles", 12), ("best-of", 8)]
    body = [
        [
            r["case"],
            str(r["same"]),
            f"{r['paired']['median']:.3f}",
            f"{r['paired']['q1']:.2f}-{r['paired']['q3']:.2f}",
            f"{r['paired']['best_of']:.2f}",
        ]
        for r in rows
    ]
    note = f"\n(time today / time with the kd-tree (walk and layout) at {sha[:10]}, {rounds} paired rounds)"
    print("\n" + harness.table(cols, body) + note)
    tg = [
        harness.target(
            "the same answers as the revision's kd-tree",
            all(r["same"] for r in rows),
            ", ".join(r["case"] for r in rows if not r["same"]) or "every case",
        )
    ]
    harness.print_targets(tg)
    out_json, out_png = args.out / "bench_walk.json", args.out / "bench_walk.png"
    harness.write_json(
        out_json,
        {
            "benchmark": "bench_walk",
            "command": harness.command_line(argv),
            "machine": info,
            "settings": vars(args) | {"out": str(args.out), "rounds": rounds},
            "against": sha,
            "cases": rows,
            "targets": tg,
        },
    )
    plot(rows, info, sha, out_png)
    harness.finish(time.perf_counter() - t_run, [out_json, out_png])
    return 0


if __name__ == "__main__":
    sys.exit(main())
