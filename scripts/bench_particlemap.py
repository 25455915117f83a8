#!/usr/bin/env python3
"""Benchmark the particle map against scipy's cKDTree and pykdtree, side by side in one run.

A benchmark, not a test: each case times the competitors as ``harness.best_of`` does (a warm-up
call each, then the best of ``--repeats`` runs, competitors rotated within every repeat) and
reports speed-ups ``t_competitor / t_ours``. Cases:

1. build of N = 10k, 100k, 1M uniform points in [0, 1]^3 (and ours' bytes per particle);
2. kNN (k = 8, 32) for 1M queries: uniform points / uniform queries, and two clustered gases
   (the spiral, 20k particles, and the smoke plume, 100k) queried uniformly over their bounding
   box padded by 10% per side, unbounded and with ``max_radius = ln(1e4) / 30`` (where eq. 4's
   exp(-k2 d) < 1e-4 at k2 = 30); cKDTree and pykdtree get the same ``distance_upper_bound``;
3. cylinder counts for 100k rays over the spiral and the plume against a scipy baseline
   (``cKDTree.query_ball_point`` at samples every radius/2 along each ray, union, exact filter)
   timed on a 2k-ray subset and scaled per ray; counts checked against brute force on 200 rays.

Every case also times ours on the compact tree layout (``ParticleMap(layout="compact")``, the
medium's ``tree``) beside the rest, and checks its answers are the fast layout's bit for bit;
its time over the fast layout's is the table's "compact x" (the targets are the default's).

Writes ``docs/bench_particlemap.json`` and ``docs/bench_particlemap.png`` and prints a summary
table and the targets. ``--quick`` shrinks every size 10x for a smoke run.

Usage::

    python scripts/bench_particlemap.py [--variant llvm_ad_rgb] [--repeats 3] [--quick]
"""

from __future__ import annotations

import itertools
import json
import math
import time

import numpy as np

import harness
import make_particles
from harness import best_of

SEED = 2024
K2 = 30.0
MAX_RADIUS = math.log(1e4) / K2  # exp(-K2 d) < 1e-4 beyond this distance: ~0.307
CYL_RADIUS = 0.02
CYL_EPS = 1e-3  # relative radius tolerance for float32 surface flips in the count checks
RTOL = 1e-4

OURS, CK, PK = "ours", "cKDTree", "pykdtree"
COMPACT = "ours compact"  # the same queries on the compact tree layout (timed beside ours)


def compact_entry(secs, res, same) -> dict:
    """Pop the compact layout's time and result from ``secs``/``res`` (so the speed-ups stay
    ours against the references) and describe it: seconds, time over ours' and whether its
    answers are ours bit for bit (``same(result)``)."""
    t = secs.pop(COMPACT)
    out = res.pop(COMPACT)
    return {"seconds": t, "time_vs_fast": t / secs[OURS], "identical": bool(same(out))}


def speedups(seconds: dict) -> dict:
    """Speed-up of ours over each competitor: t_competitor / t_ours."""
    t = seconds[OURS]
    return {f"vs_{n}": seconds[n] / t for n in seconds if n != OURS and seconds[n] is not None}


# -- data ------------------------------------------------------------------------------------


def uniform(n, rng):
    return rng.random((n, 3), dtype=np.float32)


def padded_box_queries(points, m, rng, pad=0.1):
    lo, hi = points.min(axis=0), points.max(axis=0)
    ext = hi - lo
    lo, hi = lo - pad * ext, hi + pad * ext
    return (lo + rng.random((m, 3)) * (hi - lo)).astype(np.float32)


def to_point3f(a):
    import drjit as dr
    import mitsuba as mi

    p = mi.Point3f(*(np.ascontiguousarray(a[:, d], dtype=np.float32) for d in range(3)))
    dr.eval(p)
    return p


def agree_kth(ours, ref):
    """d_kth agreement within RTOL; inf only equals inf."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    inf_o, inf_r = np.isinf(ours), np.isinf(ref)
    if not np.array_equal(inf_o, inf_r):
        return False, int(np.count_nonzero(inf_o != inf_r))
    fin = ~inf_o
    bad = ~np.isclose(ours[fin], ref[fin], rtol=RTOL, atol=0.0)
    return not bad.any(), int(np.count_nonzero(bad))


# -- cases -----------------------------------------------------------------------------------


def case_build(n, rng, repeats):
    import drjit as dr
    from pykdtree.kdtree import KDTree
    from scipy.spatial import cKDTree

    from pm_medium.kdtree import ParticleMap

    p = uniform(n, rng)
    p64 = p.astype(np.float64)  # cKDTree works in float64; convert outside its timing
    internal = []

    def ours(layout="fast"):
        pm = ParticleMap(p, layout=layout)
        dr.sync_thread()
        if layout == "fast":
            internal.append(pm.build_seconds)
        return pm

    secs, res = best_of(
        {
            OURS: ours,
            COMPACT: lambda: ours("compact"),
            CK: lambda: cKDTree(p64),
            PK: lambda: KDTree(p, leafsize=16),
        },
        repeats,
    )
    pm, pm_c = res[OURS], res[COMPACT]
    compact = compact_entry(secs, res, lambda c: np.array_equal(c.positions_numpy(), pm.positions_numpy()))
    compact["bytes_per_particle"] = pm_c.nbytes / n
    return {
        "case": f"build N={n:,}",
        "kind": "build",
        "n": n,
        "seconds": secs,
        "throughput": {k: n / v for k, v in secs.items()},
        "throughput_unit": "points/s",
        "speedup": speedups(secs),
        "ours_build_seconds_internal_min": min(internal),
        "ours_bytes_per_particle": pm.nbytes / n,
        "compact": compact,
        "agree": True,
    }


def knn_cases(name, points, queries, ks, bounded_too, repeats):
    """kNN cases for one particle set; yields a closure per (k, bound) so tqdm can show them."""
    for k in ks:
        for bound in [math.inf, MAX_RADIUS] if bounded_too else [math.inf]:
            yield (lambda k=k, bound=bound: case_knn(name, points, queries, k, bound, repeats))


def case_knn(name, points, queries, k, bound, repeats):
    import drjit as dr
    from pykdtree.kdtree import KDTree
    from scipy.spatial import cKDTree

    from pm_medium.kdtree import ParticleMap

    pm = ParticleMap(points)
    pm_c = ParticleMap(points, layout="compact")
    ck = cKDTree(points.astype(np.float64))
    pk = KDTree(points, leafsize=16)  # float32 data and queries: pykdtree's fast path
    q32 = np.ascontiguousarray(queries, np.float32)
    q64 = q32.astype(np.float64)
    qp = to_point3f(q32)
    ub = np.inf if math.isinf(bound) else bound

    def ours(tree=pm):
        dn, dk = tree.knn(qp, k, max_radius=bound)
        dr.eval(dn, dk)
        dr.sync_thread()
        return dn, dk

    secs, res = best_of(
        {
            OURS: ours,
            COMPACT: lambda: ours(pm_c),
            CK: lambda: ck.query(q64, k, workers=-1, distance_upper_bound=ub)[0],
            # squared distances skip pykdtree's sqrt pass (its fastest setting); rooted below, untimed
            PK: lambda: pk.query(q32, k, distance_upper_bound=None if math.isinf(bound) else bound, sqr_dists=True)[0],
        },
        repeats,
    )
    dn, dk = res[OURS]
    compact = compact_entry(
        secs,
        res,
        lambda c: np.array_equal(np.asarray(c[0]), np.asarray(dn)) and np.array_equal(np.asarray(c[1]), np.asarray(dk)),
    )
    ref = res[CK]
    ok, nbad = agree_kth(np.asarray(dk), ref[:, -1])
    ok_near, _ = agree_kth(np.asarray(dn), ref[:, 0])
    pk_kth = np.sqrt(res[PK][:, -1].astype(np.float64))
    ok_pk, _ = agree_kth(pk_kth, ref[:, -1])
    m = len(q32)
    label = f"kNN k={k} {name}" + ("" if math.isinf(bound) else f" r<{bound:.3f}")
    return {
        "case": label,
        "kind": "knn",
        "set": name,
        "n": len(points),
        "queries": m,
        "k": k,
        "max_radius": None if math.isinf(bound) else bound,
        "seconds": secs,
        "throughput": {n_: m / v for n_, v in secs.items()},
        "throughput_unit": "queries/s",
        "speedup": speedups(secs),
        "agree": ok,
        "mismatches": nbad,
        "agree_nearest": ok_near,
        "agree_pykdtree_vs_cKDTree": ok_pk,
        "frac_kth_inf": float(np.mean(np.isinf(ref[:, -1]))),
        "compact": compact,
    }


def make_rays(points, m, rng):
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    c, half = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    R = 1.5 * half
    u = rng.standard_normal((m, 3))
    o = c + R * u / np.linalg.norm(u, axis=1, keepdims=True)
    target = lo + rng.random((m, 3)) * (hi - lo)
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32), float(2.0 * R)


def brute_counts(points, o, d, t_max, radii):
    """Brute-force float64 counts, one row per radius in ``radii``."""
    p = points.astype(np.float64)
    r2 = np.asarray(radii, np.float64) ** 2
    out = np.empty((len(r2), len(o)), np.int64)
    for i in range(len(o)):
        v = p - o[i].astype(np.float64)
        t = v @ d[i].astype(np.float64)
        perp2 = np.einsum("ij,ij->i", v, v) - t * t
        sel = perp2[(t >= 0.0) & (t <= t_max)]
        out[:, i] = [np.count_nonzero(sel < x) for x in r2]
    return out


def scipy_cylinder_counts(ck, points64, o, d, t_max, radius, chunk=250, check_radii=None):
    """Cylinder counts from cKDTree ball queries at samples every radius/2 along each ray.

    A ball of radius sqrt(r^2 + (h/2)^2) around samples h apart covers the cylinder; the union of
    the balls' particles is then filtered exactly (float64), so the counts are exact. With
    ``check_radii`` (all <= radius), returns one row of counts per radius instead (for checks).
    """
    radii = [radius] if check_radii is None else list(check_radii)
    radius = max(radii)
    h = radius / 2.0
    ts = np.arange(0.0, t_max + h, h)
    rb = math.sqrt(radius * radius + (h / 2.0) ** 2)
    out = np.zeros((len(radii), len(o)), np.int64)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    for s in range(0, len(o), chunk):
        oo, dd = o64[s : s + chunk], d64[s : s + chunk]
        samples = (oo[:, None, :] + ts[None, :, None] * dd[:, None, :]).reshape(-1, 3)
        hits = ck.query_ball_point(samples, rb, workers=-1, return_sorted=False)
        lens = np.fromiter(map(len, hits), np.int64, len(hits))
        idx = np.fromiter(itertools.chain.from_iterable(hits), np.int64, int(lens.sum()))
        ray = np.repeat(np.arange(len(oo)).repeat(len(ts)), lens)
        key = np.unique(ray * len(points64) + idx)
        ray, idx = key // len(points64), key % len(points64)
        v = points64[idx] - oo[ray]
        t = np.einsum("ij,ij->i", v, dd[ray])
        perp2 = np.einsum("ij,ij->i", v, v) - t * t
        in_t = (t >= 0.0) & (t <= t_max)
        for j, r in enumerate(radii):
            out[j, s : s + chunk] = np.bincount(ray[in_t & (perp2 < r * r)], minlength=len(oo))
    return out[0] if check_radii is None else out


def case_cylinder(name, points, m, m_base, m_brute, rng, repeats):
    import drjit as dr
    import mitsuba as mi
    from scipy.spatial import cKDTree

    from pm_medium.kdtree import ParticleMap

    pm = ParticleMap(points)
    pm_c = ParticleMap(points, layout="compact")
    p64 = points.astype(np.float64)
    ck = cKDTree(p64)
    o, d, t_max = make_rays(points, m, rng)
    op, dp = to_point3f(o), mi.Vector3f(to_point3f(d))
    ob, db = o[:m_base], d[:m_base]

    def ours(tree=pm):
        c = tree.count_in_cylinder(op, dp, 0.0, t_max, CYL_RADIUS)
        dr.eval(c)
        dr.sync_thread()
        return c

    secs, res = best_of(
        {
            OURS: ours,
            COMPACT: lambda: ours(pm_c),
            CK: lambda: scipy_cylinder_counts(ck, p64, ob, db, t_max, CYL_RADIUS),
        },
        repeats,
    )
    counts = np.asarray(res[OURS]).astype(np.int64)
    compact = compact_entry(secs, res, lambda c: np.array_equal(np.asarray(c).astype(np.int64), counts))
    # Ours works in float32, the references in float64: a particle within float32 rounding of
    # the cylinder's surface may flip. So ours must lie between the exact counts for radii
    # r(1 -/+ CYL_EPS), and the baseline must equal the brute force exactly.
    radii = (CYL_RADIUS * (1 - CYL_EPS), CYL_RADIUS, CYL_RADIUS * (1 + CYL_EPS))
    brute = brute_counts(points, o[:m_brute], d[:m_brute], t_max, radii)
    base3 = scipy_cylinder_counts(ck, p64, ob, db, t_max, CYL_RADIUS, check_radii=radii)
    cb, cs = counts[:m_brute], counts[:m_base]
    ok_brute = bool(np.all((brute[0] <= cb) & (cb <= brute[2])))
    ok_base = bool(np.all((base3[0] <= cs) & (cs <= base3[2])))
    ok_base_exact_vs_brute = bool(np.array_equal(base3[1][:m_brute], brute[1]))
    ok_timed_base = bool(np.array_equal(res[CK], base3[1]))
    t_ck_scaled = secs[CK] / m_base * m  # per-ray time of the subset, scaled to all rays
    seconds = {OURS: secs[OURS], CK: t_ck_scaled, PK: None}
    return {
        "case": f"cylinder {name}",
        "kind": "cylinder",
        "set": name,
        "n": len(points),
        "rays": m,
        "baseline_rays": m_base,
        "brute_rays": m_brute,
        "radius": CYL_RADIUS,
        "t_max": t_max,
        "seconds": seconds,
        "cKDTree_subset_seconds": secs[CK],
        "throughput": {OURS: m / secs[OURS], CK: m_base / secs[CK], PK: None},
        "throughput_unit": "rays/s",
        "speedup": {"vs_cKDTree": t_ck_scaled / secs[OURS]},
        "agree": ok_brute and ok_base and ok_base_exact_vs_brute and ok_timed_base,
        "agree_brute_force": ok_brute,
        "agree_scipy_baseline": ok_base,
        "agree_baseline_vs_brute_exact": ok_base_exact_vs_brute and ok_timed_base,
        "agree_tolerance_rel_radius": CYL_EPS,
        "rays_not_exactly_equal_brute": int(np.count_nonzero(cb != brute[1])),
        "rays_not_exactly_equal_baseline": int(np.count_nonzero(cs != base3[1])),
        "mean_count": float(counts.mean()),
        "compact": compact,
    }


# -- report ----------------------------------------------------------------------------------

PACKAGES = ("mitsuba", "drjit", "scipy", "pykdtree", "numpy")


def fmt_s(v):
    return "-" if v is None else f"{v:.4f}"


def fmt_x(v):
    return "-" if v is None else f"{v:.2f}x"


def summary_table(cases):
    cols = [
        ("case", -30),
        ("ours s", 9),
        ("cKDTree s", 10),
        ("pykdtree s", 10),
        ("vs cKDTree", 11),
        ("vs pykdtree", 12),
        ("compact x", 10),
        (" agree", 0),
    ]
    return harness.table(
        cols,
        [
            [
                c["case"],
                fmt_s(c["seconds"][OURS]),
                fmt_s(c["seconds"][CK]),
                fmt_s(c["seconds"].get(PK)),
                fmt_x(c["speedup"].get("vs_cKDTree")),
                fmt_x(c["speedup"].get("vs_pykdtree")),
                fmt_x(c["compact"]["time_vs_fast"]),
                " yes" if c["agree"] and c["compact"]["identical"] else " NO",
            ]
            for c in cases
        ],
    )


def targets(cases, n_big):
    knn8 = [c for c in cases if c["kind"] == "knn" and c["k"] == 8]
    uni = [c for c in knn8 if c["set"] == "uniform"]
    clu = [c for c in knn8 if c["set"] != "uniform"]
    build = [c for c in cases if c["kind"] == "build" and c["n"] == n_big]
    out = []

    def each(xs):
        return ", ".join(f"{k}: {v:.2f}x" for k, v in xs.items())

    if uni:
        x = uni[0]["speedup"]["vs_cKDTree"]
        out.append(harness.target("kNN k=8 uniform >= 3x cKDTree", x >= 3.0, f"{x:.2f}x"))
    if clu:
        xs = {c["case"]: c["speedup"]["vs_cKDTree"] for c in clu}
        out.append(
            harness.target(
                "kNN k=8 clustered >= 5x cKDTree (every clustered k=8 case)", min(xs.values()) >= 5.0, each(xs)
            )
        )
    if uni + clu:
        xs = {c["case"]: c["speedup"]["vs_pykdtree"] for c in uni + clu}
        out.append(
            harness.target("kNN k=8 ahead of pykdtree (uniform and clustered)", min(xs.values()) > 1.0, each(xs))
        )
    if build:
        s = build[0]["seconds"]
        ratio = s[OURS] / s[CK]
        out.append(
            harness.target(
                f"build N={n_big:,} within 1.5x of cKDTree build",
                ratio <= 1.5,
                f"ours {s[OURS]:.3f} s / cKDTree {s[CK]:.3f} s = {ratio:.2f}x the time",
            )
        )
    return out


def plot(cases, info, path, quick):
    plt = harness.pyplot()
    q = [c for c in cases if c["kind"] != "build"]
    b = [c for c in cases if c["kind"] == "build"]
    fig = plt.figure(figsize=(15, 9.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, height_ratios=[1.25, 1], width_ratios=[1.4, 1])

    def pk_x(c):  # pykdtree's speed-up over cKDTree
        return c["seconds"][CK] / c["seconds"][PK] if c["seconds"].get(PK) else None

    ax = fig.add_subplot(gs[0, :])
    xs = harness.grouped_bars(
        ax,
        [
            ("ours (ParticleMap)", [c["speedup"]["vs_cKDTree"] for c in q], "tab:blue"),
            ("pykdtree", [pk_x(c) for c in q], "tab:orange"),
        ],
        0.38,
        "{:.1f}",
    )
    ax.axhline(1.0, color="k", lw=1, ls="--", label="cKDTree (1x)")
    ax.set_yscale("log")
    ax.set_xticks(
        xs,
        [c["case"].replace(" r<", "\nr<") + ("" if c["agree"] else "\n(DISAGREE)") for c in q],
        rotation=30,
        ha="right",
        fontsize=9,
    )
    ax.set_ylabel("speed-up over cKDTree  (t_cKDTree / t)")
    ax.set_title(
        "Queries: speed-up over scipy cKDTree (cylinder: vs. ball-query baseline; no pykdtree equivalent)", fontsize=11
    )
    ax.legend(loc="upper left", fontsize=9)
    ax.grid(axis="y", which="both", alpha=0.3)

    ax2 = fig.add_subplot(gs[1, 0])
    xb = harness.grouped_bars(
        ax2,
        [
            (n, [c["seconds"][n] for c in b], col)
            for n, col in ((OURS, "tab:blue"), (CK, "tab:green"), (PK, "tab:orange"))
        ],
        0.27,
        "{:.3g}",
    )
    ax2.set_yscale("log")
    ax2.set_xticks(xb, [f"N={c['n']:,}" for c in b])
    ax2.set_ylabel("build time (s, best of repeats)")
    ax2.set_title("Build time (uniform points)", fontsize=11)
    ax2.legend(fontsize=9)
    ax2.grid(axis="y", which="both", alpha=0.3)

    ax3 = fig.add_subplot(gs[1, 1])
    bx, px = [c["speedup"]["vs_cKDTree"] for c in b], [pk_x(c) for c in b]
    harness.grouped_bars(ax3, [("ours", bx, "tab:blue"), ("pykdtree", px, "tab:orange")], 0.4)
    ax3.axhline(1.0, color="k", lw=1, ls="--", label="cKDTree (1x)")
    ax3.axhline(1 / 1.5, color="tab:red", lw=1, ls=":", label="target: 1/1.5x")
    ax3.set_yscale("log")
    if b:
        ax3.set_ylim(0.5 * min(bx + px + [1 / 1.5]), 12 * max(bx + px + [1.0]))  # room for legend
    ax3.set_xticks(xb, [f"N={c['n']:,}" for c in b])
    ax3.set_ylabel("build speed-up over cKDTree")
    ax3.set_title(
        f"Build speed-up; ours uses {b[0]['ours_bytes_per_particle']:.0f} B/particle" if b else "Build", fontsize=11
    )
    ax3.legend(fontsize=9, ncol=2, loc="upper left")
    ax3.grid(axis="y", which="both", alpha=0.3)

    fig.suptitle(
        f"pm_medium ParticleMap vs cKDTree vs pykdtree{'  [QUICK, sizes /10]' if quick else ''}\n"
        f"{harness.describe(info, PACKAGES, chart=True)}; best of {info['repeats']}",
        fontsize=11,
    )
    harness.save_figure(fig, path, dpi=110)


# -- main ------------------------------------------------------------------------------------


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="shrink every size 10x (smoke run)")
    args = ap.parse_args(argv)
    harness.setup(args.variant, renderer=False)
    from tqdm import tqdm

    t_start = time.perf_counter()
    s = 10 if args.quick else 1
    builds = [10_000 // s, 100_000 // s, 1_000_000 // s]
    m_q = 1_000_000 // s
    rng = np.random.default_rng(SEED)
    sets = {
        "spiral": make_particles.spiral(20_000 // s, np.random.default_rng([1999, 0])),
        "plume": make_particles.smoke_trails(100_000 // s, np.random.default_rng([1999, 1])),
    }
    uni_p, uni_q = uniform(1_000_000 // s, rng), uniform(m_q, rng)

    jobs = [lambda n=n: case_build(n, rng, args.repeats) for n in builds]
    jobs += list(knn_cases("uniform", uni_p, uni_q, (8, 32), False, args.repeats))
    for name, pts in sets.items():
        qs = padded_box_queries(pts, m_q, rng)
        jobs += list(knn_cases(name, pts, qs, (8, 32), True, args.repeats))
    for name, pts in sets.items():
        jobs.append(
            lambda name=name, pts=pts: case_cylinder(name, pts, 100_000 // s, 2_000 // s, 200 // s, rng, args.repeats)
        )

    cases = []
    for job in tqdm(jobs, desc="cases", unit="case"):
        c = job()
        cases.append(c)
        if not c["agree"]:
            tqdm.write(
                "!" * 78
                + f"\n!!! DISAGREEMENT in {c['case']}: "
                + json.dumps({k: v for k, v in c.items() if k.startswith(("agree", "mism", "rays_not"))})
                + "\n"
                + "!" * 78
            )

    info = harness.machine_info(args.variant, ("mitsuba", "drjit", "numpy", "scipy", "pykdtree"))
    info["repeats"] = args.repeats
    tg = targets(cases, builds[-1])
    runtime = time.perf_counter() - t_start
    paths = args.out / "bench_particlemap.json", args.out / "bench_particlemap.png"
    harness.write_json(
        paths[0],
        {
            "machine": info,
            "quick": args.quick,
            "max_radius": MAX_RADIUS,
            "k2": K2,
            "cylinder_radius": CYL_RADIUS,
            "rtol": RTOL,
            "runtime_seconds": runtime,
            "notes": [
                "speed-up = t_competitor / t_ours (>1: ours faster)",
                (
                    "ours: queries pre-uploaded as mi.Point3f; timed region includes dr.eval and "
                    "dr.sync_thread; returns only d_nearest, d_kth (no indices)"
                ),
                (
                    "cKDTree: float64 data/queries (converted outside timing), workers=-1; "
                    "returns k distances and indices"
                ),
                "pykdtree: float32 data/queries, leafsize=16, sqr_dists=True; OpenMP",
                ("cylinder cKDTree: query_ball_point baseline on a ray subset, seconds scaled to all rays"),
            ],
            "cases": cases,
            "targets": tg,
        },
    )
    plot(cases, info, paths[1], args.quick)

    print(f"\n{harness.describe(info, PACKAGES)}{'  [QUICK]' if args.quick else ''}")
    print(summary_table(cases))
    for c in cases:
        if c["kind"] == "build":
            print(
                f"  ours {c['case']}: {c['ours_bytes_per_particle']:.0f} bytes/particle "
                f"(compact: {c['compact']['bytes_per_particle']:.1f})"
            )
    print()
    harness.print_targets(tg)
    bad = [c["case"] for c in cases if not c["agree"]]
    if bad:
        print("!!! RESULTS DISAGREE in: " + ", ".join(bad))
    harness.finish(runtime, paths)


if __name__ == "__main__":
    main()
