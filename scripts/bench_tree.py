#!/usr/bin/env python3
"""Benchmark the kd-tree build: ``ParticleMap`` against pykdtree and scipy's cKDTree, in paired rounds.

A benchmark, not a test (issue 11's target: the tree build within 1.5x of pykdtree's at 1M and
10M particles). The particles are ``bench_animate``'s plume (its first frame's particles, float32).
Ours is ``ParticleMap(positions)``: validation, the build and the upload to the device, until the
device has finished; pykdtree's ``KDTree(positions)`` (leaf size 16, its default) and cKDTree's
``cKDTree(positions)`` build on the host.

Timing (``harness.rounds``): per size, one untimed warm-up each, then ``--rounds`` rounds (default
15 up to 2M particles, 7 above), each building once with every competitor, their order rotated
round to round (above 2M, cKDTree, which takes 15-25 s at 10M, builds twice after the rounds
instead: best of 2, beside them). A round's builds run seconds apart, so contention that outlasts a round slows
all of them alike: the target reads the **median of the rounds' ratios** ours/pykdtree (with
quartiles), and the best-of ratio (fastest over fastest, what ``bench_animate`` reported before)
stands beside it. On this shared 2-core machine best-of ratios of nearly the same code moved by
0.24 between two runs at 10M (1.43x and 1.67x; stop 34).

``--against REV`` also times the build module as of a git revision (``pm_medium/kdtree/
build_jit.py`` at REV, everything else as checked out) in the same rounds, as a third
``ParticleMap``: the paired ratio ours/REV is the change's speed-up, and both maps are checked to
hold the same tree (device records and permutation, bit for bit). For build work: a change
measured this way against its parent gave ratios reproducible to about 1%, where separate runs
of best-of times differed by 5-20%.

Writes ``docs/bench_tree.json`` and ``docs/bench_tree.png`` (``--out``), prints a table and the
targets.

Usage::

    python scripts/bench_tree.py [--sizes 1000000 10000000] [--rounds R] [--against REV] [--quick]
"""

from __future__ import annotations

import sys
import time
from unittest import mock

import numpy as np

import harness

TARGET = 1.5  # ours within this factor of pykdtree's build
TARGET_MIN = 1_000_000  # the target's sizes: 1M and 10M (smaller ones are timed for context)
BUILD_MODULE = "pm_medium/kdtree/build_jit.py"


ROUNDS_LIMIT = 2_000_000  # above it: fewer rounds, and cKDTree outside them


def default_rounds(n: int) -> int:
    """Rounds at ``n`` particles: 15 up to ``ROUNDS_LIMIT`` (a build takes a fraction of a
    second), 7 above (a 10M round of ours and pykdtree takes about 10 s here)."""
    return 15 if n <= ROUNDS_LIMIT else 7


def build_module_at(rev: str):
    """(module, commit) of ``BUILD_MODULE`` as of git revision ``rev`` (``harness.module_at``)."""
    return harness.module_at(rev, BUILD_MODULE, "pm_medium.kdtree")


def same_tree(a, b) -> bool:
    """Whether two ``ParticleMap`` hold the same tree: records and permutation, bit for bit."""
    ra, rb = (np.asarray(m._tree.nodes).view(np.uint32) for m in (a, b))
    return a.layout == b.layout and np.array_equal(ra, rb) and np.array_equal(a.perm, b.perm)


def compare(sizes, rounds=None, against=None, competitors=("pykdtree", "cKDTree"), progress=print) -> list:
    """Paired rounds of the builds at each size of ``sizes``. ``against``: (module, commit) from
    ``build_module_at``, timed as a third ``ParticleMap`` (``ours@<commit>``).

    Returns one row per size: ``particles``, ``rounds``, ``seconds`` (best per competitor),
    ``median_seconds``, ``round_seconds`` (every round's), ``paired`` (``harness.paired_ratio``
    of ours over each other competitor), ``ours_over_<name>`` (its median: what the target reads)
    and, with ``against``, ``same_tree``.
    """
    from scipy.spatial import cKDTree

    from pm_medium.kdtree import ParticleMap, queries

    from bench_animate import plume_positions

    try:
        from pykdtree.kdtree import KDTree
    except ImportError:  # the bench extra: pip install -e .[bench]
        KDTree = None

    out = []
    for n in sizes:
        pos = plume_positions(n)[0].astype(np.float32)
        fns = {"ours": harness.synced(lambda p=pos: ParticleMap(p))}
        old_name = None
        if against is not None:
            mod, sha = against
            old_name = f"ours@{sha[:7]}"

            def old(p=pos, build=mod.build_tree):
                with mock.patch.object(queries, "build_tree", build):  # ParticleMap builds with it
                    return ParticleMap(p)

            fns[old_name] = harness.synced(old)
        if "pykdtree" in competitors and KDTree is not None:
            fns["pykdtree"] = lambda p=pos: KDTree(p)
        # Above ROUNDS_LIMIT cKDTree (15-25 s at 10M) builds twice after the rounds instead of
        # in them: inside, it spread each round's pair of ours and pykdtree over half a minute.
        aside = {}
        if "cKDTree" in competitors:
            if n <= ROUNDS_LIMIT:
                fns["cKDTree"] = lambda p=pos: cKDTree(p)
            else:
                aside["cKDTree"] = lambda p=pos: cKDTree(p)
        r = int(rounds or default_rounds(n))
        secs = harness.rounds(fns, r)
        apart = {k: min(harness.rounds({k: f}, 2, warm_up=False)[k]) for k, f in aside.items()}  # best of 2
        row = {
            "particles": n,
            "rounds": r,
            "seconds": {k: min(v) for k, v in secs.items()} | apart,
            "outside_rounds": sorted(apart),
            "median_seconds": {k: float(np.median(v)) for k, v in secs.items()},
            "round_seconds": secs,
            "paired": {k: harness.paired_ratio(secs["ours"], secs[k]) for k in secs if k != "ours"},
        }
        row |= {f"ours_over_{k}": p["median"] for k, p in row["paired"].items()}
        row |= {f"ours_over_{k}": row["seconds"]["ours"] / t for k, t in apart.items()}  # best-of only
        if old_name is not None:
            row["same_tree"] = same_tree(fns["ours"](), fns[old_name]())
        progress("  " + line(row))
        out.append(row)
    return out


def line(row: dict) -> str:
    """One line of a ``compare`` row: ours' best and median, and each ratio's median (quartiles)."""
    sec, med = row["seconds"], row["median_seconds"]
    s = f"{row['particles']:,} particles, {row['rounds']} rounds: ours {sec['ours']:.3f} s (median {med['ours']:.3f})"
    for k, p in row["paired"].items():
        s += (
            f"; {k} {sec[k]:.3f} s: ours/{k} {p['median']:.2f}x (quartiles {p['q1']:.2f}-{p['q3']:.2f},"
            f" best-of {p['best_of']:.2f}x)"
        )
    for k in row.get("outside_rounds", ()):
        s += f"; {k} {sec[k]:.3f} s, best of 2 outside the rounds: ours/{k} {row[f'ours_over_{k}']:.2f}x (best-of)"
    if "same_tree" in row:
        s += f"; same tree: {row['same_tree']}"
    return s


def targets(rows) -> list:
    out = []
    for t in rows:
        if "same_tree" in t:
            out.append(
                harness.target(
                    "the same tree as the revision compared against",
                    t["same_tree"],
                    str(t["same_tree"]),
                    scene=f"{t['particles']:,} particles",
                )
            )
        p = t["paired"].get("pykdtree")
        if p is None or t["particles"] < TARGET_MIN:
            continue
        out.append(
            harness.target(
                "tree build within 1.5x of pykdtree's",
                p["median"] <= TARGET,
                f"{p['median']:.2f}x, median of {p['rounds']} paired rounds (quartiles {p['q1']:.2f}-{p['q3']:.2f}; "
                f"best-of {p['best_of']:.2f}x: {t['seconds']['ours']:.3f} s against {t['seconds']['pykdtree']:.3f} s)",
                scene=f"{t['particles']:,} particles",
                value=p["median"],
            )
        )
    return out


def table(rows) -> str:
    names = list(dict.fromkeys(k for t in rows for k in t["seconds"] if k != "ours"))
    cols = [("particles", 11), ("rounds", 7), ("ours s", 8)] + [(f"{k} s", max(10, len(k) + 3)) for k in names]
    cols += [(f"ours/{k}", max(12, len(k) + 6)) for k in names]
    body = []
    for t in rows:
        cells = [f"{t['particles']:,}", str(t["rounds"]), f"{t['seconds']['ours']:.3f}"]
        cells += [f"{t['seconds'][k]:.3f}" if k in t["seconds"] else "-" for k in names]
        cells += [ratio_cell(t, k) for k in names]
        body.append(cells)
    return harness.table(cols, body) + (
        "\n(seconds: best of the rounds; ratios: median of the rounds' paired ratios; in brackets: "
        "best-of, a competitor timed outside the rounds)"
    )


def ratio_cell(t: dict, k: str) -> str:
    if k in t["paired"]:
        return f"{t['paired'][k]['median']:.2f}x"
    return f"({t[f'ours_over_{k}']:.2f}x)" if k in t["seconds"] else "-"


def plot(rows, info, path) -> None:
    plt = harness.pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.6))
    names = list(dict.fromkeys(k for t in rows for k in t["seconds"]))
    tones = {"ours": "tab:blue", "pykdtree": "tab:orange", "cKDTree": "tab:green"}
    x = harness.grouped_bars(
        ax1,
        [(k, [t["seconds"].get(k) for t in rows], tones.get(k, "tab:gray")) for k in names],
        0.8 / len(names),
        "{:.3g}",
    )
    ax1.set_xticks(x, [f"{t['particles']:,}" for t in rows])
    ax1.set_yscale("log")
    ax1.set_ylabel("build seconds (best of the rounds)")
    ax1.set_xlabel("particles (the plume)")
    ax1.legend(fontsize=8)
    others = [k for k in rows[0]["paired"] if k != "cKDTree"]
    width = 0.8 / max(1, len(others))
    for i, k in enumerate(others):
        data = [np.asarray(t["round_seconds"]["ours"]) / np.asarray(t["round_seconds"][k]) for t in rows]
        pos = np.arange(len(rows)) + (i - (len(others) - 1) / 2) * width
        bp = ax2.boxplot(
            data, positions=pos, widths=width * 0.8, patch_artist=True, manage_ticks=False, medianprops={"color": "k"}
        )
        for b in bp["boxes"]:
            b.set_facecolor(tones.get(k, "tab:gray"))
        ax2.plot([], [], color=tones.get(k, "tab:gray"), lw=6, label=f"ours / {k}")
    ax2.axhline(TARGET, color="k", ls="--", lw=1, label=f"target {TARGET}x of pykdtree")
    ax2.set_xticks(range(len(rows)), [f"{t['particles']:,}" for t in rows])
    ax2.set_ylabel("per-round time ratio")
    ax2.set_xlabel("particles")
    ax2.legend(fontsize=8)
    fig.suptitle("kd-tree build, paired rounds: " + harness.describe(info, chart=True), fontsize=9)
    fig.tight_layout()
    harness.save_figure(fig, path, 110)


def main(argv=None) -> int:
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="particle counts (default 100k 1M 10M)")
    ap.add_argument("--rounds", type=int, default=None, help="rounds per size (default 15 up to 2M, 7 above)")
    ap.add_argument("--against", default=None, metavar="REV", help="also time the build module at git revision REV")
    ap.add_argument("--no-ckdtree", action="store_true", help="leave scipy's cKDTree out (the slowest)")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 20k and 100k particles, 3 rounds")
    args = ap.parse_args(argv)
    if args.rounds is not None and args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    sizes = args.sizes or ([20_000, 100_000] if args.quick else [100_000, 1_000_000, 10_000_000])
    if min(sizes) < 1:
        ap.error(f"--sizes must be >= 1, got {min(sizes)}")
    rounds = args.rounds or (3 if args.quick else None)
    harness.setup(args.variant, renderer=False)
    info = harness.machine_info(args.variant, packages=("mitsuba", "drjit", "numpy", "scipy", "pykdtree"))
    print(harness.describe(info), flush=True)
    against = build_module_at(args.against) if args.against else None
    competitors = ("pykdtree",) if args.no_ckdtree else ("pykdtree", "cKDTree")
    t_run = time.perf_counter()
    rows = compare(sizes, rounds, against, competitors)
    tg = targets(rows)
    print("\n" + table(rows))
    harness.print_targets(tg)
    out_json, out_png = args.out / "bench_tree.json", args.out / "bench_tree.png"
    harness.write_json(
        out_json,
        {
            "benchmark": "bench_tree",
            "command": harness.command_line(argv),
            "machine": info,
            "settings": vars(args) | {"out": str(args.out), "sizes": sizes},
            "against": None if against is None else against[1],
            "builds": rows,
            "targets": tg,
        },
    )
    plot(rows, info, out_png)
    harness.finish(time.perf_counter() - t_run, [out_json, out_png])
    return 0


if __name__ == "__main__":
    sys.exit(main())
