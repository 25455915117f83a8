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

Writes ``docs/bench_tables.json`` and ``docs/bench_tables.png`` (the ratio against the share,
with the default's threshold) and prints a table.

Usage::

    python scripts/bench_tables.py [--sizes 100000 200000 300000 500000 700000 1000000]
                                   [--res 256] [--spp 16] [--repeats 2] [--quick]
"""

from __future__ import annotations

import sys
import time

import numpy as np

import harness
from bench_animate import plume_positions, pm_medium_dict, scene_dict


def case(name, load, args):
    """Share, table build seconds and render seconds with / without tables for one gas;
    ``load(k)`` gives (medium, scene) with ``candidates`` = k."""
    import drjit as dr

    from pm_medium.density.candidates import TABLE_MIN_Q, CandidateTable, certified_share

    media, scenes = {}, {}
    for k in (48, 0):
        media[k], scenes[k] = load(k)
    d = media[48].density
    g = d.grid
    cells = np.nonzero((g.search_np > 0) & (g.upper_np >= TABLE_MIN_Q * g.max_bound))[0]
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
    return row


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=None)
    ap.add_argument("--res", type=int, default=None)
    ap.add_argument("--spp", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a smoke run: 20k and 50k particles, 32x32, 2 spp")
    args = ap.parse_args(argv)
    q = args.quick
    args.sizes = args.sizes or ([20_000, 50_000] if q else [100_000, 200_000, 300_000, 500_000, 700_000, 1_000_000])
    args.res = args.res or (32 if q else 256)
    args.spp = args.spp or (2 if q else 16)
    harness.setup(args.variant)
    import mitsuba as mi

    from pm_medium.density.candidates import TABLE_MIN_SHARE

    info = harness.machine_info(args.variant)
    print(harness.describe(info), flush=True)
    t_run = time.perf_counter()
    integ = {"type": "pmvolpath", "max_depth": 8}
    rows = []
    for n in args.sizes:
        pos = plume_positions(n)[0].astype(np.float32)

        def plume_case(k, p=pos):
            m = mi.load_dict({**pm_medium_dict(p), "candidates": k})
            return m, mi.load_dict(scene_dict(m, args.res, args.spp, integ))

        rows.append(case(f"plume {n // 1000}k", plume_case, args))

    # EG 99 as its scene file has it, with the candidates line added to its particlemap medium.
    from pm_medium.media import particlemap_media

    text = (harness.SCENES / "eg99.xml").read_text()
    tag = '<medium type="particlemap" id="gas">'
    mi.Thread.thread().file_resolver().prepend(str(harness.SCENES))

    def eg99_case(k):
        sc = mi.load_string(
            text.replace(tag, tag + f'<integer name="candidates" value="{k}"/>'),
            res=str(args.res),
            spp=str(args.spp),
            integrator="pmvolpath",
        )
        return particlemap_media(sc)[0], sc

    rows.append(case("eg99", eg99_case, args))
    cols = [
        ("case", -12),
        ("particles", 9),
        ("share", 6),
        ("build s", 8),
        ("tables s", 9),
        ("none s", 8),
        ("none/tab", 9),
    ]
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
        for r in rows
    ]
    print("\n" + harness.table(cols, table))
    print(f"(default: tables where the share is at least {TABLE_MIN_SHARE})")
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
            "cases": rows,
        },
    )
    plt = harness.pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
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
    fig.tight_layout()
    harness.save_figure(fig, out_png, dpi=110)
    harness.finish(time.perf_counter() - t_run, [out_json, out_png])
    return 0


if __name__ == "__main__":
    sys.exit(main())
