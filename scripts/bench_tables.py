#!/usr/bin/env python3
"""Benchmark where candidate tables pay: render time with and without them against the share of
lookups a sample says they would certify (the default's rule, ``TABLE_MIN_SHARE``).

A benchmark, not a test. The plume of ``bench_animate`` at ``--sizes`` particles (denser gas in
the same box: cells hold more particles, certificates fail more; max_depth 8) and EG 99
(``scenes/eg99.xml`` with ``integrator=pmvolpath``, its defaults), each rendered under
``pmvolpath`` at ``--res`` and ``--spp`` twice in one run, with
tables forced (``candidates=48``) and without (``candidates=0``), best of ``--repeats`` renders
after a warm-up, the two rotated. Images are identical either way (tables answer bit for bit as
the tree walk does), so only time is compared. Per case: ``candidates.certified_share`` (the
sample the default decides on), the table build time and the render ratio without / with.

``--against REV`` also times today's tables against those of a git revision, as bench_walk and
bench_tree do for their modules: ``pm_medium/density/candidates.py`` at REV is imported beside
today's (``harness.module_at``), with the names it takes from ``pm_medium/kdtree/traversal.py``
(the table walk's keys) bound to that module at REV too; everything else is today's. Per case,
``--rounds`` (15) paired rounds of the table build and of the render with each revision's tables
give the median of the rounds' ratios today / REV with quartiles, as do rounds of the tables'
lookups alone (``LOOKUPS`` points in the busy cells, drawn in proportion to their bounds, in a
kernel of their own: what the tables change in a render, with less around it; comparable
only where both revisions' tables cover the same cells, since a lookup a table cannot certify
returns at once here and walks the tree only in a render), and the two images are compared
(rows that differ only in ties within a key's quantum give the same lookups; the same seed
then gives images equal but for float rounding in eq. 4's sums). Render differences of 5%
needed about 24 paired rounds to resolve on this shared machine (stop 38).

Writes ``docs/bench_tables.json`` and ``docs/bench_tables.png`` (the ratio against the share,
with the default's threshold; with ``--against``, beside it, the ratios today / REV) and prints
a table.

Usage::

    python scripts/bench_tables.py [--sizes 100000 200000 300000 500000 700000 1000000]
                                   [--res 256] [--spp 16] [--repeats 2] [--quick]
                                   [--against REV] [--rounds 15]
"""

from __future__ import annotations

import sys
import time
from unittest import mock

import numpy as np

import harness
from bench_animate import plume_positions, pm_medium_dict, scene_dict

CANDIDATES_MODULE = "pm_medium/density/candidates.py"
TRAVERSAL_MODULE = "pm_medium/kdtree/traversal.py"


def tables_at(rev: str):
    """(candidates module, commit) as of git revision ``rev``: ``CANDIDATES_MODULE`` imported
    beside today's, its names from today's traversal module (the keys: ``CompactKeys``,
    ``WideKeys``, ...) rebound to ``TRAVERSAL_MODULE`` at ``rev`` where that defines them, so
    a change to the table walk's keys is timed with the keys it came with."""
    from pm_medium.kdtree import traversal

    mod, sha = harness.module_at(rev, CANDIDATES_MODULE, "pm_medium.density")
    keys, _ = harness.module_at(sha, TRAVERSAL_MODULE, "pm_medium.kdtree")
    for name, value in list(vars(mod).items()):
        if getattr(traversal, name, None) is value and hasattr(keys, name):
            setattr(mod, name, getattr(keys, name))  # looked up at call time: the functions see it
    return mod, sha


LOOKUPS = 1 << 21  # table lookups per round of the lookup-only comparison


def lookup_points(grid, cells, n: int = LOOKUPS, seed: int = 0):
    """``(points, cells, radii)`` on the device for ``n`` table lookups: each in one of ``cells``
    (flat indices), picked in proportion to its bound (where tracking looks up density most),
    uniform within it, with the cell's search radius."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(seed)
    w = grid.upper_np[cells].astype(np.float64)
    pick = rng.choice(cells, n, p=w / w.sum())
    pts = grid.centres(pick) + (rng.random((n, 3)) - 0.5) * grid.cell
    p = mi.Point3f(*(mi.Float(pts[:, a].astype(np.float32)) for a in range(3)))
    idx, inside = grid.cell_index(p)
    rad = dr.select(inside, grid.search_radius(idx), 0.0)
    dr.eval(p, idx, rad)
    return p, idx, rad


def lookup_run(table, pts):
    """A callable doing ``table``'s lookups at ``pts`` (``lookup_points``), returning host
    (certified, d_kth)."""
    import drjit as dr

    p, idx, rad = pts

    def run():
        ok, _, dk = table.knn(p, idx, rad, rad > 0.0)
        dr.eval(ok, dk)
        return np.asarray(ok), np.asarray(dk)

    return harness.synced(run)


def against_rev(medium, scene, cells, load, old, args) -> dict:
    """Paired rounds of today's table build, render and lookups against those of ``old`` (a
    candidates module, ``tables_at``) for one gas: ``medium`` and ``scene`` are today's with
    tables forced, ``cells`` its busy cells (``busy_cells``), ``load(k)`` gives (medium, scene)
    with ``candidates`` = k, here loaded with ``old``'s tables."""
    import drjit as dr

    from pm_medium.density import candidates, particle_density

    d = medium.density
    with mock.patch.object(particle_density, "CandidateTable", old.CandidateTable):
        m_old, s_old = load(48)
    m_new, s_new = medium, scene
    tabs = {"today": candidates.CandidateTable, "rev": old.CandidateTable}
    builds = {
        k: harness.synced(lambda t=t: t.build(d.pmap, d.grid, d.neighbors, 48, check_share=False))
        for k, t in tabs.items()
    }
    renders = {k: (lambda s=s: harness.render(s, args.spp, seed=1)[1]) for k, s in (("today", s_new), ("rev", s_old))}
    img = {k: np.asarray(f(), np.float64) for k, f in renders.items()}  # also the warm-up
    b = harness.rounds(builds, args.rounds)
    r = harness.rounds(renders, args.rounds, warm_up=False)
    diff = np.abs(img["today"] - img["rev"])
    t_new, t_old = (x.density.table for x in (m_new, m_old))
    out, q = {}, None
    if t_new is not None and t_old is not None:
        # The lookups alone, in a kernel of their own: what the tables change in a render, with
        # less else around it to add noise. Both grids are the same (same particles, today's code).
        pts = lookup_points(d.grid, cells)
        runs = {"today": lookup_run(t_new, pts), "rev": lookup_run(t_old, pts)}
        ans = {k: f() for k, f in runs.items()}  # also the warm-up
        both = ans["today"][0] & ans["rev"][0]
        q = harness.rounds(runs, args.rounds, warm_up=False)
        out = {
            "lookups": harness.paired_ratio(q["today"], q["rev"]),
            "lookup_count": LOOKUPS,
            "certified": {k: float(a[0].mean()) for k, a in ans.items()},
            "lookups_same_where_both_certified": bool(np.array_equal(ans["today"][1][both], ans["rev"][1][both])),
        }
    dr.sync_thread()
    return out | {
        "build": harness.paired_ratio(b["today"], b["rev"]),
        "render": harness.paired_ratio(r["today"], r["rev"]),
        "round_seconds": {"build": b, "render": r, "lookups": q},
        "images_identical": bool(np.array_equal(img["today"], img["rev"])),
        "image_max_abs_diff": float(diff.max()),
        "image_mean_rel_diff": float(abs(img["today"].mean() - img["rev"].mean()) / max(img["rev"].mean(), 1e-30)),
        "table_cells": {"today": t_new.cells if t_new else 0, "rev": t_old.cells if t_old else 0},
        "dropped": {"today": getattr(t_new, "dropped", None), "rev": getattr(t_old, "dropped", None)},
    }


def case(name, load, args, old=None):
    """Share, table build seconds and render seconds with / without tables for one gas, and
    with ``old`` (a candidates module, ``tables_at``) the paired ratios today / that revision;
    ``load(k)`` gives (medium, scene) with ``candidates`` = k."""
    import drjit as dr

    from pm_medium.density.candidates import CandidateTable, busy_cells, certified_share

    media, scenes = {}, {}
    for k in (48, 0):
        media[k], scenes[k] = load(k)
    d = media[48].density
    g = d.grid
    cells = busy_cells(g)
    share = certified_share(d.pmap, g, d.neighbors, 48, cells)
    t0 = time.perf_counter()
    CandidateTable.build(d.pmap, g, d.neighbors, 48, check_share=False)
    dr.sync_thread()
    build = time.perf_counter() - t0
    best, _ = harness.best_of(
        {k: (lambda s=scenes[k]: harness.render(s, args.spp, seed=1)[0]) for k in (48, 0)}, args.repeats
    )
    row = {
        "case": name,
        "particles": d.pmap.n,
        "certified_share": share,
        "table_build_seconds": build,
        "render_seconds": {"tables": best[48], "none": best[0]},
        "none_over_tables": best[0] / best[48],
        "table_bytes": d.table_bytes,
    }
    print(
        f"  {name}: share {share:.3f}, tables build {build:.3f} s, render {best[48]:.3f} s with / "
        f"{best[0]:.3f} s without: {row['none_over_tables']:.2f}x",
        flush=True,
    )
    if old is not None:
        del media[0], scenes[0]  # (memory: the comparison loads a scene of its own)
        row["against"] = a = against_rev(media[48], scenes[48], cells, load, old, args)
        print(
            f"    today / REV: build {a['build']['median']:.3f}x (quartiles {a['build']['q1']:.2f}-"
            f"{a['build']['q3']:.2f}), render {a['render']['median']:.3f}x (quartiles "
            f"{a['render']['q1']:.2f}-{a['render']['q3']:.2f}); tables {a['table_cells']['today']} / "
            f"{a['table_cells']['rev']} cells; images identical {a['images_identical']} "
            f"(max diff {a['image_max_abs_diff']:.2g})",
            flush=True,
        )
        if "lookups" in a:
            print(
                f"    lookups alone ({LOOKUPS} points): today / REV {a['lookups']['median']:.3f}x (quartiles "
                f"{a['lookups']['q1']:.2f}-{a['lookups']['q3']:.2f}); certified {a['certified']['today']:.4f} / "
                f"{a['certified']['rev']:.4f}; same answers where both certify "
                f"{a['lookups_same_where_both_certified']}",
                flush=True,
            )
    return row


def plot_against(ax, rows, sha: str, args) -> None:
    """Today / REV per case (build, render and the lookups alone: medians of paired rounds, bars
    the quartiles)."""
    y = np.arange(len(rows))[::-1]
    kinds = (("build", "tab:orange", 0.27), ("render", "tab:blue", 0.0), ("lookups", "tab:green", -0.27))
    for what, colour, dy in kinds:
        got = [(yi, r["against"][what]) for yi, r in zip(y, rows) if what in r["against"]]
        if not got:
            continue
        med = np.array([a["median"] for _, a in got])
        err = np.array([[a["median"] - a["q1"], a["q3"] - a["median"]] for _, a in got]).T
        ys = np.array([yi for yi, _ in got]) + dy
        ax.barh(ys, med, height=0.25, xerr=err, color=colour, capsize=2, label=what)
        for yi, (_, a) in zip(ys, got):  # (right of the quartile bar)
            ax.text(a["q3"], yi, f" {a['median']:.2f}x", va="center", fontsize=7)
    ax.axvline(1.0, color="k", lw=0.8)
    q = [r["against"][w][b] for r in rows for w, _, _ in kinds if w in r["against"] for b in ("q1", "q3")]
    ax.set_xlim(max(0.0, min(min(q), 1.0) - 0.1), max(max(q), 1.0) + 0.12)
    ax.set_yticks(y, [r["case"] for r in rows], fontsize=8)
    ax.set_xlabel("time today / time with the revision's tables")
    ax.set_title(
        f"Against the tables at {sha[:10]}: medians of {args.rounds} paired rounds (bars: quartiles)", fontsize=8
    )
    ax.legend(fontsize=7)


def plot(rows, info, args, sha, path) -> None:
    """The chart: render ratio against certified share (and, with ``sha``, today / that revision)."""
    from pm_medium.density.candidates import TABLE_MIN_SHARE

    plt = harness.pyplot()
    fig, axes = plt.subplots(1, 2 if sha else 1, figsize=(11, 4.2) if sha else (5.5, 4.2), squeeze=False)
    ax = axes[0, 0]
    for r in rows:
        ax.plot(r["certified_share"], r["none_over_tables"], "o", color="#1f77b4")
        ax.annotate(
            r["case"],
            (r["certified_share"], r["none_over_tables"]),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )
    ax.axhline(1.0, color="#999999", lw=0.8)
    ax.axvline(TABLE_MIN_SHARE, color="#d62728", lw=0.8, ls="--", label=f"default threshold {TABLE_MIN_SHARE}")
    ax.set_xlabel("certified share (sample of lookups)")
    ax.set_ylabel("render time without tables / with")
    ax.set_title(
        f"Candidate tables, pmvolpath {args.res}x{args.res}, {args.spp} spp\n" + harness.describe(info, chart=True),
        fontsize=8,
    )
    ax.legend(fontsize=7)
    if sha:
        plot_against(axes[0, 1], rows, sha, args)
    fig.tight_layout()
    harness.save_figure(fig, path, dpi=110)


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=None)
    ap.add_argument("--res", type=int, default=None)
    ap.add_argument("--spp", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a smoke run: 20k and 50k particles, 32x32, 2 spp")
    ap.add_argument("--against", metavar="REV", help="also time today's tables against this revision's")
    ap.add_argument("--rounds", type=int, default=None, help="paired rounds with --against (default 15, quick 3)")
    args = ap.parse_args(argv)
    q = args.quick
    args.rounds = args.rounds or (3 if q else 15)
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    args.sizes = args.sizes or ([20_000, 50_000] if q else [100_000, 200_000, 300_000, 500_000, 700_000, 1_000_000])
    args.res = args.res or (32 if q else 256)
    args.spp = args.spp or (2 if q else 16)
    harness.setup(args.variant)
    import mitsuba as mi

    from pm_medium.density.candidates import TABLE_MIN_SHARE

    info = harness.machine_info(args.variant)
    print(harness.describe(info), flush=True)
    old, sha = tables_at(args.against) if args.against else (None, None)
    t_run = time.perf_counter()
    integ = {"type": "pmvolpath", "max_depth": 8}
    rows = []
    for n in args.sizes:
        pos = plume_positions(n)[0].astype(np.float32)

        def plume_case(k, p=pos):
            m = mi.load_dict({**pm_medium_dict(p), "candidates": k})
            return m, mi.load_dict(scene_dict(m, args.res, args.spp, integ))

        rows.append(case(f"plume {n // 1000}k", plume_case, args, old))

    # EG 99 as its scene file has it, with the candidates line added to its particlemap medium.
    from pm_medium.media import particlemap_media

    text = (harness.SCENES / "eg99.xml").read_text()
    tag = '<medium type="particlemap" id="gas">'
    mi.file_resolver().prepend(str(harness.SCENES))

    def eg99_case(k):
        sc = mi.load_string(
            text.replace(tag, tag + f'<integer name="candidates" value="{k}"/>'),
            res=str(args.res),
            spp=str(args.spp),
            integrator="pmvolpath",
        )
        return particlemap_media(sc)[0], sc

    rows.append(case("eg99", eg99_case, args, old))
    cols = [
        ("case", -12),
        ("particles", 9),
        ("share", 6),
        ("build s", 8),
        ("tables s", 9),
        ("none s", 8),
        ("none/tab", 9),
    ] + ([("build/REV", 10), ("render/REV", 11), ("lookups/REV", 12), ("cells/REV", 14)] if old else [])
    table = [
        [
            r["case"],
            str(r["particles"]),
            f"{r['certified_share']:.3f}",
            f"{r['table_build_seconds']:.3f}",
            f"{r['render_seconds']['tables']:.3f}",
            f"{r['render_seconds']['none']:.3f}",
            f"{r['none_over_tables']:.2f}x",
        ]
        + (
            [
                f"{r['against']['build']['median']:.3f}x",
                f"{r['against']['render']['median']:.3f}x",
                f"{r['against']['lookups']['median']:.3f}x" if "lookups" in r["against"] else "-",
                "{today}/{rev}".format(**r["against"]["table_cells"]),
            ]
            if old
            else []
        )
        for r in rows
    ]
    print("\n" + harness.table(cols, table))
    print(f"(default: tables where the share is at least {TABLE_MIN_SHARE})")
    if old:
        print(f"(today / tables at {sha[:10]}: medians of {args.rounds} paired rounds)")
    out_json, out_png = args.out / "bench_tables.json", args.out / "bench_tables.png"
    harness.write_json(
        out_json,
        {
            "benchmark": "bench_tables",
            "command": harness.command_line(argv),
            "quick": q,
            "machine": info,
            "settings": {k: v for k, v in vars(args).items() if k != "out"},
            "threshold": TABLE_MIN_SHARE,
            "against": sha,
            "cases": rows,
        },
    )
    plot(rows, info, args, sha, out_png)
    harness.finish(time.perf_counter() - t_run, [out_json, out_png])
    return 0


if __name__ == "__main__":
    sys.exit(main())
