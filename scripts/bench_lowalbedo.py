#!/usr/bin/env python3
"""Benchmark the ``lowalbedo`` integrator: frame times of the paper's scenes, and equal error vs volpath.

A benchmark, not a test. One run, two parts, side by side:

1. Frame time: each of the paper's three scenes (``scenes/spiral.xml`` with ``scale=8``,
   ``scenes/smoke_trails.xml``, ``scenes/eg99.xml``), loaded with
   ``mi.load_file(path, res=..., spp='1', integrator='lowalbedo')``: the paper's mode
   (``attenuation=sigmoid``, 64 march steps), 512x512 at 1 spp. A warm-up render first (its wall
   time and Dr.Jit's kernel compile time reported apart), then the best of ``--repeats``. Target:
   every scene at 512x512 in 30 s or less (PASS/FAIL per scene).
2. Equal error, ``attenuation=beer`` (physically consistent single scattering, where ``lowalbedo``
   and Mitsuba's ``volpath`` with ``max_depth=2`` converge to the same image), on the spiral
   scene at a smaller resolution (``--eq-res``, default 128), thin and thick (``--eq-scale``,
   default 8 and 60): a converged reference by volpath
   max_depth=2 at ``--ref-spp`` (rendered in passes with seeds of their own, apart from the
   measured renders' seeds; its two halves give an estimate of its own noise), then RMSE vs that
   reference and time of lowalbedo beer (its defaults: at most 64 points placed by the majorant,
   one shadow ray per segment, by ratio tracking) at 1..16 spp and of volpath
   at 1..256 spp. For each lowalbedo point: the time volpath needs for the same RMSE,
   interpolated log-log between the measured volpath points. lowalbedo beer has a small
   quadrature bias (finite steps), so its error plateaus: measured from an untimed lowalbedo
   render at ``--plateau-spp`` (two independent halves), bias^2 = MSE - its noise^2 - the
   reference's noise^2, plus the image-mean difference; a fit MSE = p^2 + c / spp over the
   timed points is reported too.

The timed region is ``np.asarray(mi.render(...))``. Writes ``docs/bench_lowalbedo.json`` and
``docs/bench_lowalbedo.png`` (bar chart of frame times with the 30 s line; RMSE vs seconds
log-log) and prints summary tables. ``--quick``: 128x128 frames, eq-res 32, ref-spp 64, volpath
up to 64 spp, 1 repeat (a smoke run; its PASS/FAIL uses the 128x128 time scaled by pixel count
to 512x512, marked as an estimate).

Usage::

    python scripts/bench_lowalbedo.py [--quick] [--variant llvm_ad_rgb] [--repeats 2]
                                      [--frame-res 512] [--eq-res 128] [--ref-spp 1024]
"""

from __future__ import annotations

import math
import time

import numpy as np

import harness
from harness import render, rmse

SCENES = {"spiral": ("spiral.xml", {"scale": "8"}), "smoke_trails": ("smoke_trails.xml", {}), "eg99": ("eg99.xml", {})}
TARGET_RES = 512
TARGET_SECONDS = 30.0
STEPS = 64
LO, VP = "lowalbedo beer", "volpath max_depth=2"
SEED_MEASURED = 1  # measured renders: seeds 1, 2, ...
SEED_REF = 1_000_000  # reference passes: seeds 1e6, 1e6 + 1, ...
SEED_PLATEAU = 2_000_000  # lowalbedo high-spp (plateau) passes
REF_PASS_SPP = 128  # reference rendered in passes of at most this many spp (memory)


# -- part 1: frame times ---------------------------------------------------------------------


def bench_frames(args, tqdm):
    import drjit as dr
    import mitsuba as mi

    out = []
    for name in tqdm(args.scenes, desc="frames", unit="scene"):
        fname, extra = SCENES[name]
        t0 = time.perf_counter()
        scene = mi.load_file(
            str(harness.SCENES / fname), res=str(args.frame_res), spp="1", integrator="lowalbedo", **extra
        )
        dr.sync_thread()
        load_s = time.perf_counter() - t0
        integ = scene.integrator()
        w_s, _, (comp, nk, miss, disk) = render(scene, 1, seed=0)
        runs, t_miss, img = [], 0, None
        for r in tqdm(range(args.repeats), desc=f"{name}: timed", unit="render", leave=False):
            img = None
            s, img, (_, _, m, _) = render(scene, 1, seed=SEED_MEASURED + r)
            runs.append(s)
            t_miss += m
        best = min(runs)
        scaled = best * (TARGET_RES / args.frame_res) ** 2
        judged = best if args.frame_res == TARGET_RES else scaled
        out.append(
            {
                "scene": name,
                "file": f"scenes/{fname}",
                "defines": {"res": str(args.frame_res), "spp": "1", "integrator": "lowalbedo", **extra},
                "integrator": str(integ),
                "res": args.frame_res,
                "spp": 1,
                "steps": STEPS,
                "attenuation": "sigmoid",
                "scene_load_seconds": load_s,
                "warmup_render_seconds": w_s,
                "compile_seconds": comp,
                "warmup_jit_kernels": nk,
                "warmup_cache_misses": miss,
                "warmup_disk_cache_hits": disk,
                "render_runs": runs,
                "render_seconds": best,
                "timed_render_cache_misses": t_miss,
                "image_mean": float(img.mean()),
                "seconds_at_512_estimated": None if args.frame_res == TARGET_RES else scaled,
                "target_seconds": TARGET_SECONDS,
                "pass": bool(judged <= TARGET_SECONDS),
                "pass_judged_on": "measured 512x512"
                if args.frame_res == TARGET_RES
                else f"{args.frame_res}x{args.frame_res} time scaled by pixel count to 512x512 (estimate)",
            }
        )
        del scene, integ
    return out


# -- part 2: equal error ---------------------------------------------------------------------


def time_points(scene, integ, spps, repeats, tqdm, label, ref, seed0):
    """Best-of-``repeats`` time and RMSE (first run's image) vs ``ref`` per spp; order rotated."""
    pts = {s: {"spp": s, "runs": [], "cache_misses": 0} for s in spps}
    for r, s in tqdm(harness.rotation(spps, repeats), desc=f"{label}", unit="render", leave=False):
        secs, img, (_, _, miss, _) = render(scene, s, seed=seed0 + r, integrator=integ)
        p = pts[s]
        p["runs"].append(secs)
        p["cache_misses"] += miss
        if r == 0:
            p["rmse"] = rmse(img, ref)
            p["image_mean"] = float(img.mean())
        del img
    for p in pts.values():
        p["seconds"] = min(p["runs"])
    return [pts[s] for s in spps]


def equal_time(r, vp_pts):
    """Seconds volpath needs for RMSE ``r``: log-log interpolation between measured points.

    Returns (seconds, how): how = 'interpolated', 'extrapolated' (below volpath's lowest RMSE:
    t ~ rmse^-2 from the last point, Monte Carlo's rate), or 'at_most' (above volpath's highest
    RMSE: volpath's cheapest point is already that good; its time is an upper bound).
    """
    rs = np.array([p["rmse"] for p in vp_pts], np.float64)
    ts = np.array([p["seconds"] for p in vp_pts], np.float64)
    if r >= rs[0]:
        return float(ts[0]), "at_most"
    for i in range(len(rs) - 1):  # first crossing along increasing spp
        if rs[i] >= r >= rs[i + 1]:
            lr0, lr1 = math.log(rs[i]), math.log(rs[i + 1])
            lt0, lt1 = math.log(ts[i]), math.log(ts[i + 1])
            f = 0.0 if lr0 == lr1 else (math.log(r) - lr0) / (lr1 - lr0)
            return float(math.exp(lt0 + f * (lt1 - lt0))), "interpolated"
    i = int(np.argmin(rs))
    return float(ts[i] * (rs[i] / r) ** 2), "extrapolated"


def plateau_fit(pts):
    """Least squares MSE = b + c / spp over the points; (sqrt(b), c), b clipped at 0."""
    spp = np.array([p["spp"] for p in pts], np.float64)
    mse = np.array([p["rmse"] ** 2 for p in pts], np.float64)
    A = np.stack([np.ones_like(spp), 1.0 / spp], axis=1)
    (b, c), *_ = np.linalg.lstsq(A, mse, rcond=None)
    return math.sqrt(max(b, 0.0)), float(c)


def render_halves(scene, integ, spp, seed0, tqdm, desc):
    """Render ``spp`` in an even number of passes (<= REF_PASS_SPP each, seeds from ``seed0``).

    Returns (average image, estimated RMSE of that average vs its expectation, seconds, passes,
    spp per pass): the noise estimate is half the RMSE between the two halves' averages.
    """
    n_pass = max(2, math.ceil(spp / REF_PASS_SPP))
    n_pass += n_pass % 2
    pass_spp = max(1, spp // n_pass)
    acc = [None, None]
    t0 = time.perf_counter()
    for k in tqdm(range(n_pass), desc=f"{desc} ({n_pass} x {pass_spp} spp)", unit="pass", leave=False):
        _, img, _ = render(scene, pass_spp, seed=seed0 + k, integrator=integ)
        h = k % 2
        acc[h] = img.astype(np.float64) if acc[h] is None else acc[h] + img
    secs = time.perf_counter() - t0
    a, b = acc[0] / (n_pass // 2), acc[1] / (n_pass // 2)
    return 0.5 * (a + b), 0.5 * rmse(a, b), secs, n_pass, pass_spp


def bench_equal_error(args, tqdm, scale):
    import drjit as dr
    import mitsuba as mi

    fname, _extra = SCENES["spiral"]
    defines = {"res": str(args.eq_res), "spp": "1", "integrator": "volpath", "scale": str(scale)}
    scene = mi.load_file(str(harness.SCENES / fname), **defines)
    dr.sync_thread()
    lo = mi.load_dict({"type": "lowalbedo", "attenuation": "beer", "steps": STEPS})
    vp = mi.load_dict({"type": "volpath", "max_depth": 2})

    # Reference: volpath max_depth=2 in passes, seeds apart from the measured renders'.
    ref, ref_noise, ref_s, n_pass, pass_spp = render_halves(scene, vp, args.ref_spp, SEED_REF, tqdm, "reference")
    ref_mean = float(ref.mean())

    # Warm-up (compiles both integrators' kernels), then the measured points.
    warm = {}
    for name, integ in ((LO, lo), (VP, vp)):
        s, _, (comp, nk, miss, disk) = render(scene, 1, seed=0, integrator=integ)
        warm[name] = {
            "warmup_render_seconds": s,
            "compile_seconds": comp,
            "jit_kernels": nk,
            "cache_misses": miss,
            "disk_cache_hits": disk,
        }
    lo_pts = time_points(scene, lo, args.lo_spp, args.repeats, tqdm, LO, ref, SEED_MEASURED)
    vp_pts = time_points(scene, vp, args.vp_spp, args.repeats, tqdm, VP, ref, SEED_MEASURED)
    for p in lo_pts + vp_pts:
        p["rel_rmse"] = p["rmse"] / ref_mean
        p["rmse_minus_ref_noise"] = math.sqrt(max(p["rmse"] ** 2 - ref_noise**2, 0.0))
    for p in lo_pts:
        t_vp, how = equal_time(p["rmse"], vp_pts)
        p["volpath_seconds_same_rmse"] = t_vp
        p["volpath_how"] = how
        p["speedup_vs_volpath"] = t_vp / p["seconds"]
    plateau, c = plateau_fit(lo_pts)
    fit_bias = math.sqrt(max(plateau**2 - ref_noise**2, 0.0))
    vp_plateau, _ = plateau_fit(vp_pts)
    meas = None
    if args.plateau_spp > 0:  # lowalbedo at high spp, untimed: its bias against the reference
        hi, hi_noise, hi_s, hi_np, hi_ps = render_halves(
            scene, lo, args.plateau_spp, SEED_PLATEAU, tqdm, "lowalbedo plateau"
        )
        tot = rmse(hi, ref)
        b2 = tot**2 - hi_noise**2 - ref_noise**2
        bias = math.sqrt(max(b2, 0.0))
        floor = math.sqrt(bias**2 + ref_noise**2)
        meas = {
            "spp": hi_np * hi_ps,
            "passes": hi_np,
            "seconds_untimed_region": hi_s,
            "rmse_vs_reference": tot,
            "own_noise_rmse_estimate": hi_noise,
            "bias_rmse_estimate": bias,
            "rel_bias_rmse_estimate": bias / ref_mean,
            "bias_squared_raw": b2,
            "rmse_floor_vs_this_reference": floor,
            "rel_rmse_floor_vs_this_reference": floor / ref_mean,
            "mean_rel_diff": float(hi.mean()) / ref_mean - 1.0,
            "note": "bias^2 = RMSE(plateau render, ref)^2 - own noise^2 - reference noise^2 "
            "(noises from independent halves); floor = sqrt(bias^2 + ref noise^2) is what "
            "lowalbedo's RMSE vs this reference tends to as spp grows",
        }
    return {
        "scene": "spiral",
        "file": f"scenes/{fname}",
        "defines": defines,
        "res": args.eq_res,
        "scale": scale,
        "integrators": {
            LO: {"attenuation": "beer", "steps": STEPS, "string": str(lo)},
            VP: {"max_depth": 2, "string": str(vp)},
        },
        "reference": {
            "integrator": VP,
            "spp": n_pass * pass_spp,
            "passes": n_pass,
            "pass_spp": pass_spp,
            "seeds": [SEED_REF, SEED_REF + n_pass - 1],
            "seconds": ref_s,
            "mean": ref_mean,
            "noise_rmse_estimate": ref_noise,
            "noise_rel_rmse_estimate": ref_noise / ref_mean,
        },
        "measured_seeds": [SEED_MEASURED, SEED_MEASURED + args.repeats - 1],
        "warmup": warm,
        "lowalbedo": lo_pts,
        "volpath": vp_pts,
        "lowalbedo_plateau": {
            "measured": meas,
            "fit": {
                "rmse_plateau_vs_reference": plateau,
                "rel_rmse_plateau_vs_reference": plateau / ref_mean,
                "bias_rmse_estimate": fit_bias,
                "noise_coefficient": c,
                "how": "least squares MSE = plateau^2 + c / spp over the timed "
                "lowalbedo points; bias = sqrt(plateau^2 - ref_noise^2); "
                "poorly constrained when noise dominates at the top spp",
            },
            "mean_rel_diff_at_max_timed_spp": lo_pts[-1]["image_mean"] / ref_mean - 1.0,
        },
        "volpath_fitted_plateau_rmse": vp_plateau,
        "_ref": ref,
    }


# -- report ----------------------------------------------------------------------------------


def frames_table(frames):
    cols = [
        ("scene", -13),
        ("res", 7),
        ("spp", 3),
        ("steps", 5),
        ("load s", 7),
        ("warm-up s", 9),
        ("compile s", 9),
        ("best s", 8),
        ("@512 est s", 10),
        ("target", 7),
        (" result", 0),
    ]
    rows = []
    for f in frames:
        est = f["seconds_at_512_estimated"]
        rows.append(
            [
                f["scene"],
                f"{f['res']}x{f['res']}",
                str(f["spp"]),
                str(f["steps"]),
                f"{f['scene_load_seconds']:.2f}",
                f"{f['warmup_render_seconds']:.2f}",
                f"{f['compile_seconds']:.2f}",
                f"{f['render_seconds']:.3f}",
                "-" if est is None else f"{est:.2f}",
                f"{f['target_seconds']:.0f}s",
                " " + ("PASS" if f["pass"] else "FAIL") + ("" if est is None else " (est.)"),
            ]
        )
    return harness.table(cols, rows)


def frame_targets(frames):
    """The per-scene frame-time targets, for printing (the JSON has them in ``frames``)."""
    out = []
    for f in frames:
        est = f["seconds_at_512_estimated"]
        t = f["render_seconds"] if est is None else est
        how = "" if est is None else f" (estimate: {f['res']}x{f['res']} time x {(TARGET_RES / f['res']) ** 2:g})"
        out.append(
            harness.target(
                f"{TARGET_RES}x{TARGET_RES} frame in <= {TARGET_SECONDS:g} s",
                f["pass"],
                f"{t:.2f} s{how}",
                scene=f["scene"],
            )
        )
    return out


def eq_targets(eqs):
    """Beer mode at volpath (max_depth 2) speed at equal RMSE, at every timed spp, per scale."""
    out = []
    for eq in eqs:
        sp = [p["speedup_vs_volpath"] for p in eq["lowalbedo"]]
        out.append(
            harness.target(
                "lowalbedo beer at least volpath max_depth=2's speed at equal RMSE",
                min(sp) >= 1.0,
                f"{min(sp):.2f}x-{max(sp):.2f}x over {len(sp)} spp counts",
                scene=f"spiral scale {eq['scale']:g}",
                speedups=sp,
            )
        )
    return out


def eq_table(eq):
    cols = [
        ("integrator", -20),
        ("spp", 4),
        ("seconds", 9),
        ("RMSE", 9),
        ("rel RMSE", 9),
        ("volpath s @ same RMSE", 22),
        ("speed-up", 9),
    ]

    def row(name, p):
        return [name, str(p["spp"]), f"{p['seconds']:.3f}", f"{p['rmse']:.5f}", f"{p['rel_rmse']:.4f}"]

    rows = []
    for p in eq["lowalbedo"]:
        how = {"interpolated": "", "extrapolated": " (extrap.)", "at_most": " (<=, vp 1spp)"}[p["volpath_how"]]
        rows.append(
            row(LO, p) + [f"{p['volpath_seconds_same_rmse']:>9.3f}{how:<13}", f"{p['speedup_vs_volpath']:.2f}x"]
        )
    rows += [row(VP, p) for p in eq["volpath"]]
    r, pl = eq["reference"], eq["lowalbedo_plateau"]
    rows.append(
        f"reference: {VP}, {r['spp']} spp ({r['passes']} passes), {r['seconds']:.1f} s; "
        f"its own noise ~ RMSE {r['noise_rmse_estimate']:.5f} (rel {r['noise_rel_rmse_estimate']:.4f})"
    )
    m = pl["measured"]
    if m:
        rows.append(
            f"lowalbedo beer quadrature bias (untimed {m['spp']} spp render): bias RMSE ~ "
            f"{m['bias_rmse_estimate']:.5f} (rel {m['rel_bias_rmse_estimate']:.4f}), image mean "
            f"{m['mean_rel_diff']:+.4f} rel; its RMSE vs this reference levels off at ~ "
            f"{m['rmse_floor_vs_this_reference']:.5f} (rel {m['rel_rmse_floor_vs_this_reference']:.4f})"
        )
    f = pl["fit"]
    rows.append(
        f"  fit MSE = p^2 + c/spp over the timed points: p = {f['rmse_plateau_vs_reference']:.5f} "
        f"(bias ~ {f['bias_rmse_estimate']:.5f}; rough where noise dominates)"
    )
    return harness.table(cols, rows)


def plot(frames, eqs, info, args, path):
    plt = harness.pyplot()
    fig, (ax, *bxs) = plt.subplots(
        1,
        1 + max(len(eqs), 1),
        figsize=(8 + 7 * max(len(eqs), 1), 6.4),
        constrained_layout=True,
        gridspec_kw={"width_ratios": [1] + [1.35] * max(len(eqs), 1)},
    )
    # (1) frame times
    if frames:
        names = [f["scene"] for f in frames]
        x = np.arange(len(names))
        best = [f["render_seconds"] for f in frames]
        warm = [f["warmup_render_seconds"] for f in frames]
        w = 0.38
        ax.bar(x - w / 2, warm, w, color="tab:gray", alpha=0.6, label="warm-up render (incl. compile)")
        bars = ax.bar(
            x + w / 2,
            best,
            w,
            color=["tab:green" if f["pass"] else "tab:red" for f in frames],
            label=f"best of {args.repeats} (green PASS / red FAIL)",
        )
        ax.bar_label(bars, labels=[f"{v:.3g} s" for v in best], fontsize=9, padding=2)
        if args.frame_res != TARGET_RES:
            est = [f["seconds_at_512_estimated"] for f in frames]
            ax.hlines(
                est,
                x + w / 2 - w / 2,
                x + w / 2 + w / 2,
                color="k",
                lw=2,
                zorder=3,
                label=f"scaled to {TARGET_RES}x{TARGET_RES} by pixel count (estimate)",
            )
            for xi, e in zip(x, est):
                ax.text(xi + w / 2, e * 1.08, f"~{e:.3g} s", ha="center", va="bottom", fontsize=8)
        ax.axhline(
            TARGET_SECONDS,
            color="tab:red",
            ls="--",
            lw=1.3,
            label=f"target {TARGET_SECONDS:g} s per {TARGET_RES}x{TARGET_RES} frame",
        )
        ax.set_yscale("log")
        vals = best + warm + [TARGET_SECONDS]
        ax.set_ylim(min(vals) / 3, max(vals) * 8)
        ax.set_xticks(x, names)
        ax.set_ylabel("seconds per frame")
        ax.grid(axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"lowalbedo (sigmoid, {STEPS} steps), {args.frame_res}x{args.frame_res}, 1 spp", fontsize=11)

    # (2) error vs time, one panel per scale
    for eq, bx in zip(eqs, bxs):
        lo, vp = eq["lowalbedo"], eq["volpath"]
        for pts, col, lab, mk in ((vp, "tab:blue", VP, "s"), (lo, "tab:orange", LO, "o")):
            t = [p["seconds"] for p in pts]
            r = [p["rmse"] for p in pts]
            bx.plot(t, r, marker=mk, color=col, label=lab)
            for p in pts:
                bx.annotate(
                    f"{p['spp']}",
                    (p["seconds"], p["rmse"]),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=7,
                    color=col,
                )
        for p in lo:  # equal-RMSE connectors to the volpath curve
            bx.plot([p["seconds"], p["volpath_seconds_same_rmse"]], [p["rmse"]] * 2, ":", color="tab:gray", lw=0.9)
        m = eq["lowalbedo_plateau"]["measured"]
        if m:
            bx.axhline(
                m["rmse_floor_vs_this_reference"],
                color="tab:orange",
                ls="--",
                lw=1,
                label=f"lowalbedo floor vs this reference ~ {m['rmse_floor_vs_this_reference']:.3g} "
                f"(bias ~ {m['bias_rmse_estimate']:.3g}, from {m['spp']} spp)",
            )
        rn = eq["reference"]["noise_rmse_estimate"]
        bx.axhline(
            rn, color="k", ls="-.", lw=1, label=f"reference's own noise ~ {rn:.3g} ({eq['reference']['spp']} spp)"
        )
        bx.set_xscale("log")
        bx.set_yscale("log")
        ys = [p["rmse"] for p in lo + vp] + [rn] + ([m["rmse_floor_vs_this_reference"]] if m else [])
        bx.set_ylim(min(ys) / 2.2, max(ys) * 1.3)  # room below the lines for the legend
        bx.set_xlabel(f"seconds per render (best of {args.repeats}); labels: spp")
        bx.set_ylabel("RMSE vs reference")
        bx.grid(which="both", alpha=0.3)
        bx.legend(fontsize=8, loc="lower left")
        bx.set_title(
            f"Equal error, beer mode: spiral (scale {eq['scale']:g}) at {args.eq_res}x{args.eq_res} "
            f"(not 512); dotted: volpath time at the same RMSE",
            fontsize=10,
        )
    fig.suptitle(
        f"pm_medium lowalbedo benchmark{'  [QUICK]' if args.quick else ''}\n"
        f"{harness.describe(info, chart=True)}; kernel compilation excluded from timed "
        f"renders (warm-up render first)",
        fontsize=11,
    )
    harness.save_figure(fig, path, dpi=100)


# -- main ------------------------------------------------------------------------------------


def spp_list(s):
    return [int(v) for v in s.split(",") if v.strip()]


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: 128x128 frames, eq-res 32, ref-spp 64, volpath up to 64 spp, 1 repeat",
    )
    ap.add_argument("--repeats", type=int, default=None, help="best of this many timed renders (default 2; quick 1)")
    ap.add_argument("--frame-res", type=int, default=None, help=f"part 1 frame size (default {TARGET_RES}; quick 128)")
    ap.add_argument("--eq-res", type=int, default=None, help="part 2 image size (default 128; quick 32)")
    ap.add_argument(
        "--eq-scale",
        type=float,
        nargs="+",
        default=[8.0, 60.0],
        help="spiral's scales in part 2 (8 as in part 1: thin; 60: thick; default both)",
    )
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 1024; quick 64)")
    ap.add_argument(
        "--plateau-spp",
        type=int,
        default=None,
        help="untimed lowalbedo spp for its bias plateau (default 64; quick 16; 0: skip)",
    )
    ap.add_argument("--lo-spp", type=spp_list, default=None, help="lowalbedo spp list (default 1,2,4,8,16)")
    ap.add_argument(
        "--vp-spp", type=spp_list, default=None, help="volpath spp list (default 1,2,...,256; quick up to 64)"
    )
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument("--skip-frames", action="store_true", help="skip part 1")
    ap.add_argument("--skip-equal-error", action="store_true", help="skip part 2")
    args = ap.parse_args(argv)
    q = args.quick
    args.repeats = args.repeats or (1 if q else 2)
    args.frame_res = args.frame_res or (128 if q else TARGET_RES)
    args.eq_res = args.eq_res or (32 if q else 128)
    args.ref_spp = args.ref_spp or (64 if q else 1024)
    args.plateau_spp = (16 if q else 64) if args.plateau_spp is None else args.plateau_spp
    args.lo_spp = args.lo_spp or [1, 2, 4, 8, 16]
    args.vp_spp = args.vp_spp or [2**i for i in range(7 if q else 9)]

    harness.setup(args.variant)
    from tqdm import tqdm

    t_start = time.perf_counter()
    frames = [] if args.skip_frames else bench_frames(args, tqdm)
    eqs = [] if args.skip_equal_error else [bench_equal_error(args, tqdm, sc) for sc in args.eq_scale]
    runtime = time.perf_counter() - t_start

    info = harness.machine_info(args.variant, ("mitsuba", "drjit", "numpy", "matplotlib"))
    info["repeats"] = args.repeats
    eq_clean = [{k: v for k, v in eq.items() if not k.startswith("_")} for eq in eqs]
    out = {
        "machine": info,
        "quick": q,
        "command": harness.command_line(argv),
        "settings": {
            "repeats": args.repeats,
            "frame_res": args.frame_res,
            "frame_spp": 1,
            "frame_steps": STEPS,
            "frame_attenuation": "sigmoid",
            "scenes": args.scenes,
            "target_res": TARGET_RES,
            "target_seconds": TARGET_SECONDS,
            "eq_res": args.eq_res,
            "eq_scale": args.eq_scale,
            "ref_spp": args.ref_spp,
            "plateau_spp": args.plateau_spp,
            "seed_plateau": SEED_PLATEAU,
            "lo_spp": args.lo_spp,
            "vp_spp": args.vp_spp,
            "steps": STEPS,
            "seed_measured": SEED_MEASURED,
            "seed_reference": SEED_REF,
            "ref_pass_spp": REF_PASS_SPP,
        },
        "runtime_seconds": runtime,
        "notes": [
            (
                "timed region: np.asarray(mi.render(...)); best of repeats after a warm-up render "
                "(compile_seconds = Dr.Jit codegen + backend time of the warm-up; disk-cache hits "
                "make it small); timed_render_cache_misses / cache_misses should be 0"
            ),
            (
                "frames: mi.load_file(scene, res, spp='1', integrator='lowalbedo'[, scale='8' for "
                "spiral]); lowalbedo defaults: attenuation sigmoid, steps 64; scene_load_seconds "
                "(particle map build) not in any time"
            ),
            (
                "equal error: RMSE over all pixels and channels vs a volpath max_depth=2 reference "
                "rendered with other seeds; rel = / reference mean; the reference's own noise "
                "(estimated from its two halves) adds in quadrature to every RMSE alike"
            ),
            (
                "volpath_seconds_same_rmse: log-log interpolation between measured volpath points; "
                "'extrapolated' beyond its lowest RMSE with t ~ rmse^-2; 'at_most' when volpath's "
                "cheapest point already has lower RMSE (its time, an upper bound)"
            ),
            "speedup_vs_volpath = volpath_seconds_same_rmse / lowalbedo seconds",
            (
                "lowalbedo beer is biased by its finite eye-ray quadrature (steps), so its "
                "RMSE levels off: lowalbedo_plateau.measured (untimed high-spp render) and .fit"
            ),
            (
                "timed points: a spp value first seen may compile a kernel (Dr.Jit specialises on "
                "spp; the disk cache keeps it); best of repeats >= 2 hides it, cache_misses shows it"
            ),
        ],
        "frames": frames,
        "equal_error": eq_clean,  # one per scale
        "targets": frame_targets(frames) + eq_targets(eq_clean),
    }
    paths = args.out / "bench_lowalbedo.json", args.out / "bench_lowalbedo.png"
    harness.write_json(paths[0], out)
    plot(frames, eqs, info, args, paths[1])

    print(f"\n{harness.describe(info)}; best of {args.repeats}{'  [QUICK]' if q else ''}")
    if frames:
        print(
            f"\n(1) lowalbedo sigmoid, {STEPS} steps, 1 spp, {args.frame_res}x{args.frame_res}; "
            f"target {TARGET_SECONDS:g} s per {TARGET_RES}x{TARGET_RES} frame"
        )
        print(frames_table(frames))
    for eq in eqs:
        print(
            f"\n(2) equal error, beer mode, spiral scale {eq['scale']:g} at {args.eq_res}x{args.eq_res} "
            f"(smaller than the {TARGET_RES}x{TARGET_RES} frames)"
        )
        print(eq_table(eq))
    print()
    harness.print_targets(frame_targets(frames) + eq_targets(eq_clean))
    miss = [f["scene"] for f in frames if f["timed_render_cache_misses"]]
    for eq in eqs:
        miss += [
            f"{n} {p['spp']} spp (scale {eq['scale']:g})"
            for n, pts in ((LO, eq["lowalbedo"]), (VP, eq["volpath"]))
            for p in pts
            if p["cache_misses"]
        ]
    harness.finish(runtime, paths, miss)


if __name__ == "__main__":
    main()
