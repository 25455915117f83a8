#!/usr/bin/env python3
"""Benchmark rendering with the ``particlemap`` medium against its naive mode and voxelised grids.

A benchmark, not a test: one run renders the same scene (camera, lights, spp, ``volpath``
integrator) with five media in place of the gas and times them side by side:

1. ``particlemap``: default settings (upper-bound grid, bounded kNN searches);
2. ``particlemap naive``: ``lookup="naive"`` (no grid, an unbounded kNN per lookup);
3. / 4. the same density voxelised (``pm_medium.tools.voxelise`` of the scene's own medium
   ``.density``) into ``heterogeneous`` + ``gridvolume`` at 64^3 and 128^3; voxelisation is
   timed apart and ``total = voxelise + render``;
5. ``homogeneous`` with sigma_t = the particlemap's majorant and the same albedo: lookups that
   cost nothing, a timing floor only (its image is a different picture).

Scenes: the spiral (``scenes/spiral.npy``, 20k particles) and the smoke plume
(``scenes/smoke_trails.npy``, 100k), each the interior of a null-BSDF cube sized to the medium's
box over a diffuse floor, lit by a constant environment and a directional light.

Timing (``harness.render``, ``harness.rotation``): every competitor renders once at
``--warmup-spp`` first (Dr.Jit compiles its kernels then; that first render's wall time and the
kernel compile time are reported separately), then the best of ``--repeats`` timed renders,
competitors rotated within each repeat. The timed region is ``np.asarray(mi.render(...))``.
The naive mode may be rendered at ``--naive-spp`` and its time scaled linearly to ``--spp``
(marked "extrapolated"). Scene loading (kd-tree and majorant grid
build, shared by the particlemap and voxelised media) is reported but not part of any total.

Image agreement is measured against the 128^3 gridvolume: relative mean difference and RMSE
(also relative to the reference's mean), next to the RMSE between two 128^3 renders with
different seeds (Monte Carlo noise alone).

Writes ``docs/bench_render.json`` and ``docs/bench_render.png``, prints a summary table and the
targets (particlemap within 3x of the 128^3 gridvolume time with voxelisation included; at least
20x faster than naive).

Usage::

    python scripts/bench_render.py [--quick] [--res 256] [--spp 64] [--max-depth 8]
                                   [--repeats 1] [--skip-naive] [--naive-spp 4]
"""
from __future__ import annotations

import math
import os
import time

import harness
import numpy as np
from harness import ROOT, history_compile, render

SCENES = {"spiral": harness.SCENES / "spiral.npy", "plume": harness.SCENES / "smoke_trails.npy"}
PM, NAIVE, G64, G128, HOMO = "particlemap", "particlemap naive", "gridvolume 64^3", "gridvolume 128^3", "homogeneous"
COMPETITORS = (PM, NAIVE, G64, G128, HOMO)
GRID_RES = {G64: 64, G128: 128}
REF = G128
ALBEDO = 0.9
ENV_RADIANCE = 0.3
SUN_IRRADIANCE = 3.0
SUN_DIRECTION = [-0.4, -1.0, -0.3]
TARGET_VS_GRID = 3.0
TARGET_VS_NAIVE = 20.0


# -- scene -----------------------------------------------------------------------------------

def medium_dict(kind, positions, scale, grid=None, bbox=None, majorant=None):
    """The medium dict of one competitor (``grid``/``bbox`` for gridvolume, ``majorant`` for homogeneous)."""
    from pm_medium.tools.voxelise import grid_medium_dict

    if kind == PM:
        return {"type": "particlemap", "positions": positions, "scale": scale, "albedo": ALBEDO}
    if kind == NAIVE:
        return {"type": "particlemap", "positions": positions, "scale": scale, "albedo": ALBEDO,
                "lookup": "naive"}
    if kind in GRID_RES:
        return grid_medium_dict(grid, bbox, scale, albedo=ALBEDO)
    if kind == HOMO:
        return {"type": "homogeneous", "sigma_t": float(majorant), "albedo": ALBEDO}
    raise ValueError(kind)


def scene_dict(medium, bbox, res, spp, max_depth):
    """The benchmark scene: ``medium`` inside a null-BSDF cube over ``bbox``, on a diffuse floor."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    lo, hi = np.asarray(bbox.min, np.float64), np.asarray(bbox.max, np.float64)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    r = float(np.linalg.norm(h))
    floor_y = float(lo[1] - 0.01 * h[1])  # just below the box, never coplanar with its face
    eye = [float(c[0]), float(c[1] + 0.4 * r), float(c[2] + 2.7 * r)]
    return {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth)},
        "sensor": {"type": "perspective", "fov": 40.0,
                   "to_world": T().look_at(origin=eye, target=[float(c[0]), float(c[1] - 0.1 * h[1]), float(c[2])],
                                           up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": int(res), "height": int(res),
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": int(spp)}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": ENV_RADIANCE}},
        "sun": {"type": "directional", "direction": SUN_DIRECTION,
                "irradiance": {"type": "rgb", "value": SUN_IRRADIANCE}},
        "floor": {"type": "rectangle",
                  "to_world": T().translate([float(c[0]), floor_y, float(c[2])])
                                 .rotate([1, 0, 0], -90).scale([float(4.0 * h.max())] * 3),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
        "gas": {"type": "cube", "to_world": T().translate(c.tolist()).scale(h.tolist()),
                "bsdf": {"type": "null"}, "interior": medium},
    }


def scene_medium(scene):
    """The medium inside the scene's cube."""
    for s in scene.shapes():
        m = s.interior_medium()
        if m is not None:
            return m
    raise RuntimeError("no medium in the scene")


def agreement(img, ref):
    """Image agreement with ``ref``: relative mean difference, RMSE and RMSE / the ref's mean."""
    m = float(ref.mean())
    rmse = harness.rmse(img, ref)
    return {"rel_mean_diff": float(img.mean() - m) / m, "rmse": rmse, "rel_rmse": rmse / m}


# -- one scene -------------------------------------------------------------------------------

def bench_scene(name, path, args, tqdm):
    import drjit as dr

    import pm_medium
    from pm_medium.tools.voxelise import voxelise

    positions = np.load(path).astype(np.float32)
    # The cube is sized to the medium's own box, so load the medium alone once for it.
    probe = pm_medium.load_dict(medium_dict(PM, positions, args.scale))
    bbox = probe.bbox
    del probe

    def load(kind, **kw):
        t0 = time.perf_counter()
        sc = pm_medium.load_dict(scene_dict(medium_dict(kind, positions, args.scale, **kw), bbox,
                                            args.res, args.spp, args.max_depth))
        dr.sync_thread()
        return sc, time.perf_counter() - t0

    comps = {k: {"name": k} for k in COMPETITORS if not (k == NAIVE and args.skip_naive)}
    scenes = {}
    scenes[PM], comps[PM]["scene_load_seconds"] = load(PM)
    med = scene_medium(scenes[PM])
    density = med.density  # the loaded scene's own density object
    majorant = float(med.majorant[0])
    comps[PM]["device_bytes"] = med.nbytes
    assert np.allclose(np.asarray(med.bbox.min), np.asarray(bbox.min)), "bbox mismatch"

    # Voxelise: a small warm-up compiles the lookup kernel; then best of --repeats per resolution.
    dr.kernel_history()
    _, _, t_vwarm = voxelise(density, 8)
    v_comp = history_compile()[0]
    grids = {}
    for kind, res in GRID_RES.items():
        best = math.inf
        for _ in range(args.repeats):
            g, _, t = voxelise(density, res)
            best = min(best, t)
        grids[kind] = g
        comps[kind].update(voxelise_seconds=best, device_bytes=int(g.size) * 4, grid_shape_zyx=list(g.shape),
                           voxelise_warmup_seconds=t_vwarm, voxelise_warmup_compile_seconds=v_comp)
    for kind, c in comps.items():
        if kind == PM:
            continue
        kw = ({"grid": grids[kind], "bbox": bbox} if kind in GRID_RES else
              {"majorant": majorant} if kind == HOMO else {})
        scenes[kind], c["scene_load_seconds"] = load(kind, **kw)
        if kind == NAIVE:
            c["device_bytes"] = scene_medium(scenes[kind]).nbytes

    # Warm-up: one render at tiny spp per competitor compiles its kernels (reused at any spp).
    for kind in tqdm(list(comps), desc=f"{name}: warm-up", unit="medium", leave=False):
        secs, _, (comp, nk, miss, disk) = render(scenes[kind], args.warmup_spp)
        comps[kind].update(first_render_seconds=secs, first_render_spp=args.warmup_spp,
                           compile_seconds=comp, first_render_jit_kernels=nk,
                           first_render_cache_misses=miss, first_render_disk_cache_hits=disk)

    # Timed renders: best of --repeats, order rotated per repeat.
    images = {}
    for kind, c in comps.items():
        spp = args.naive_spp if (kind == NAIVE and args.naive_spp) else args.spp
        c.update(spp_rendered=spp, render_runs=[], timed_render_cache_misses=0, loadavg_1min_after_runs=[])
    for _, kind in tqdm(harness.rotation(comps, args.repeats), desc=f"{name}: timed", unit="render",
                        leave=False):
        c = comps[kind]
        images[kind] = None
        secs, images[kind], (_, _, miss, _) = render(scenes[kind], c["spp_rendered"])
        c["render_runs"].append(secs)
        c["loadavg_1min_after_runs"].append(os.getloadavg()[0])  # > ~2 on 2 cores: contention
        c["timed_render_cache_misses"] += miss
    # Noise floor for the agreement numbers: the reference again, another seed.
    _, ref2, _ = render(scenes[REF], args.spp, seed=1)

    ref = images[REF]
    for kind, c in comps.items():
        t = min(c["render_runs"])
        c["render_seconds_measured"] = t
        c["extrapolated"] = c["spp_rendered"] != args.spp
        c["render_seconds"] = t * args.spp / c["spp_rendered"]
        c["total_seconds"] = c["render_seconds"] + c.get("voxelise_seconds", 0.0)
        c["image_mean"] = float(images[kind].mean())
        c["agreement_vs_gridvolume_128"] = agreement(images[kind], ref)
    t_ref = comps[REF]["total_seconds"]
    t_naive = comps[NAIVE]["total_seconds"] if NAIVE in comps else None
    for c in comps.values():
        c["ratio_vs_grid128_total"] = c["total_seconds"] / t_ref
        c["speedup_vs_naive"] = t_naive / c["total_seconds"] if t_naive else None
    return {"scene": name, "file": str(path.relative_to(ROOT)), "particles": len(positions),
            "bbox": [list(map(float, bbox.min)), list(map(float, bbox.max))], "majorant": majorant,
            "density_grid": [int(v) for v in density.res], "spp": args.spp, "res": args.res,
            "noise_floor": agreement(ref2, ref), "competitors": comps,
            "_images": {**images, "_ref2": ref2}}


# -- report ----------------------------------------------------------------------------------

def targets(results):
    out = []
    for s in results:
        c = s["competitors"]
        pm, ref = c[PM], c[REF]
        ratio = pm["total_seconds"] / ref["total_seconds"]
        out.append(harness.target(
            f"particlemap within {TARGET_VS_GRID:g}x of 128^3 gridvolume time (voxelisation included)",
            ratio <= TARGET_VS_GRID, scene=s["scene"], value=ratio,
            detail=f"particlemap {pm['total_seconds']:.2f} s / gridvolume-128 {ref['total_seconds']:.2f} s "
                   f"(voxelise {ref['voxelise_seconds']:.2f} + render {ref['render_seconds']:.2f}) = "
                   f"{ratio:.2f}x the time"))
        if NAIVE in c:
            nv = c[NAIVE]
            x = nv["total_seconds"] / pm["total_seconds"]
            ex = f" (extrapolated from {nv['spp_rendered']} spp)" if nv["extrapolated"] else ""
            out.append(harness.target(
                f"particlemap at least {TARGET_VS_NAIVE:g}x faster than naive", x >= TARGET_VS_NAIVE,
                scene=s["scene"], value=x, extrapolated=nv["extrapolated"],
                detail=f"naive {nv['total_seconds']:.2f} s{ex} / particlemap {pm['total_seconds']:.2f} s "
                       f"= {x:.1f}x"))
    return out


def summary_table(results):
    cols = [("scene", -7), ("medium", -18), ("spp", 4), ("voxel s", 8), ("render s", 9), ("total s", 9),
            ("vs g128", 8), ("vs naive", 9), ("1st rndr s", 10), ("compile s", 9), ("rel mean", 9),
            ("rel RMSE", 9), ("MiB", 6)]
    rows = []
    for s in results:
        for k, c in s["competitors"].items():
            ag, vx, sn = c["agreement_vs_gridvolume_128"], c.get("voxelise_seconds"), c["speedup_vs_naive"]
            rows.append([s["scene"], k, str(c["spp_rendered"]), "-" if vx is None else f"{vx:.2f}",
                         f"{c['render_seconds']:.2f}", f"{c['total_seconds']:.2f}",
                         f"{c['ratio_vs_grid128_total']:.2f}x", "-" if sn is None else f"{sn:.1f}x",
                         f"{c['first_render_seconds']:.2f}", f"{c['compile_seconds']:.2f}",
                         f"{ag['rel_mean_diff']:+.3f}", f"{ag['rel_rmse']:.3f}",
                         f"{c['device_bytes'] / 2**20:.1f}" if "device_bytes" in c else "-",
                         "  extrapolated" if c["extrapolated"] else "",
                         "  (floor; different image)" if k == HOMO else ""])
        nf = s["noise_floor"]
        rows.append(f"{s['scene']:<7} {'(noise: g128 seed 1 vs 0)':<27} rel mean {nf['rel_mean_diff']:+.3f}, "
                    f"rel RMSE {nf['rel_rmse']:.3f}")
    return harness.table(cols, rows)


def plot(results, info, args, path):
    plt = harness.pyplot()
    ns = len(results)
    ncomp = max(len(s["competitors"]) for s in results)
    fig = plt.figure(figsize=(max(7.2 * ns, 11.0), 10.5), constrained_layout=True)
    gs = fig.add_gridspec(2, ns, height_ratios=[2.4, 1])
    colors = {PM: "tab:blue", NAIVE: "tab:red", G64: "tab:olive", G128: "tab:green", HOMO: "tab:gray"}
    for j, s in enumerate(results):
        ax = fig.add_subplot(gs[0, j])
        comps = s["competitors"]
        ks = list(comps)
        x = np.arange(len(ks))
        render = [comps[k]["render_seconds"] for k in ks]
        vox = [comps[k].get("voxelise_seconds", 0.0) for k in ks]
        ax.bar(x, render, 0.62, color=[colors[k] for k in ks], label="render")
        ax.bar(x, vox, 0.62, bottom=render, color="k", alpha=0.35, hatch="//", label="voxelise")
        for i, k in enumerate(ks):
            c = comps[k]
            lab = f"{c['total_seconds']:.3g} s"
            if k in GRID_RES:
                lab += f"\n(vox {c['voxelise_seconds']:.2g})"
            if c["extrapolated"]:
                lab += f"\nextrapolated\nfrom {c['spp_rendered']} spp"
            ax.text(i, c["total_seconds"] * 1.12, lab, ha="center", va="bottom", fontsize=8)
        ax.axhline(comps[REF]["total_seconds"] * TARGET_VS_GRID, color="tab:green", ls=":", lw=1.2,
                   label=f"target: {TARGET_VS_GRID:g}x gridvolume-128 total")
        if NAIVE in comps:
            ax.axhline(comps[NAIVE]["total_seconds"] / TARGET_VS_NAIVE, color="tab:red", ls=":", lw=1.2,
                       label=f"target: naive / {TARGET_VS_NAIVE:g}")
        ax.set_yscale("log")
        tot = [comps[k]["total_seconds"] for k in ks]
        ax.set_ylim(min(tot) / 3, max(tot) * 12)
        ax.set_xticks(x, [k.replace(" ", "\n", 1) for k in ks], fontsize=9)
        ax.set_ylabel(f"seconds (best of {args.repeats}; render at {s['spp']} spp)")
        ax.set_title(f"{s['scene']} ({s['particles']:,} particles, majorant {s['majorant']:.3g})",
                     fontsize=11)
        ax.grid(axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        sub = gs[1, j].subgridspec(1, ncomp)
        for i, k in enumerate(ks):
            a = fig.add_subplot(sub[0, i])
            a.imshow(harness.srgb(s["_images"][k]), interpolation="nearest")
            a.set_xticks([])
            a.set_yticks([])
            ag = comps[k]["agreement_vs_gridvolume_128"]
            a.set_title(f"{k}\n{comps[k]['spp_rendered']} spp, rel RMSE {ag['rel_rmse']:.2f}", fontsize=7)
    fig.suptitle(f"pm_medium render benchmark: volpath max_depth {args.max_depth}, {args.res}x{args.res}, "
                 f"{args.spp} spp{'  [QUICK]' if args.quick else ''}\n"
                 f"{harness.describe(info, chart=True)}; kernel compilation excluded "
                 f"(warm-up render first)", fontsize=11)
    harness.save_figure(fig, path, dpi=100)


def write_outputs(results, info, args, runtime, partial):
    """Write docs/bench_render.json and .png for the scenes done so far; return the targets."""
    tg = targets(results)
    clean = [{k: v for k, v in s.items() if not k.startswith("_")} for s in results]
    out = {"machine": info, "quick": args.quick, "command": harness.command_line(),
           "settings": {"res": args.res, "spp": args.spp, "max_depth": args.max_depth,
                        "integrator": "volpath", "repeats": args.repeats, "warmup_spp": args.warmup_spp,
                        "naive_spp": args.naive_spp, "skip_naive": args.skip_naive, "scale": args.scale,
                        "albedo": ALBEDO, "env_radiance": ENV_RADIANCE, "sun_irradiance": SUN_IRRADIANCE,
                        "sun_direction": SUN_DIRECTION, "reference": REF},
           "runtime_seconds": runtime, "partial": partial,
           "scenes_requested": list(args.scenes),
           "notes": [("timed region: np.asarray(mi.render(scene, spp)); best of repeats, after a warm-up "
                     "render at warmup_spp that compiles the kernels (first_render_seconds, "
                     "compile_seconds = Dr.Jit codegen + backend time of that render; disk-cache hits "
                     "make it small); timed_render_cache_misses should be 0"),
                     ("device_bytes: what the medium holds on the device (particlemap: kd-tree + bound "
                     "grid + candidate tables; gridvolume: its float32 grid)"),
                     ("total_seconds = render_seconds + voxelise_seconds (gridvolume only); "
                     "scene_load_seconds (kd-tree / majorant grid / grid upload) is not in any total"),
                     ("extrapolated: rendered at spp_rendered, render_seconds = measured * spp / "
                     "spp_rendered; its agreement numbers are for the lower-spp image"),
                     ("ratio_vs_grid128_total = total / total(gridvolume 128^3); "
                     "speedup_vs_naive = total(naive) / total"),
                     ("agreement vs gridvolume 128^3 at the same seed: rel_mean_diff = (mean - mean_ref) "
                     "/ mean_ref, rmse over all pixels and channels, rel_rmse = rmse / mean_ref; "
                     "noise_floor: the reference rendered with another seed"),
                     ("homogeneous: sigma_t = particlemap majorant everywhere in the box, a timing "
                     "floor only; its image is a different picture"),
                     ("loadavg_1min_after_runs: the 1-minute load average after each timed render "
                     "(this benchmark alone gives about drjit_threads; more means other work shared "
                     "the CPUs)"),
                     ("voxelise_seconds: best of repeats after a warm-up voxelisation at 8^3 "
                     "(voxelise_warmup_seconds)")],
           "scenes": clean, "targets": tg}
    harness.write_json(args.out / "bench_render.json", out)
    plot(results, info, args, args.out / "bench_render.png")
    return tg


# -- main ------------------------------------------------------------------------------------

def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--res", type=int, default=None, help="image width = height (default 256; quick 64)")
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel (default 64; quick 4)")
    ap.add_argument("--quick", action="store_true", help="64x64, 4 spp (smoke run)")
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1, help="best of this many timed renders")
    ap.add_argument("--warmup-spp", type=int, default=1)
    ap.add_argument("--skip-naive", action="store_true")
    ap.add_argument("--naive-spp", type=int, default=None,
                    help="render the naive mode at this spp and scale its time to --spp (extrapolated)")
    ap.add_argument("--scale", type=float, default=35.0, help="particlemap scale (sigma_t = scale * rho)")
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    args = ap.parse_args(argv)
    args.res = args.res or (64 if args.quick else 256)
    args.spp = args.spp or (4 if args.quick else 64)
    if args.naive_spp is not None and args.naive_spp >= args.spp:
        args.naive_spp = None

    harness.setup(args.variant)
    from tqdm import tqdm

    t_start = time.perf_counter()
    info = harness.machine_info(args.variant, ("mitsuba", "drjit", "numpy", "matplotlib"))
    info["repeats"] = args.repeats
    results = []
    for name in tqdm(args.scenes, desc="scenes", unit="scene"):
        results.append(bench_scene(name, SCENES[name], args, tqdm))
        # Written after every scene, so a run cut short keeps what it finished.
        runtime = time.perf_counter() - t_start
        tg = write_outputs(results, info, args, runtime, partial=len(results) < len(args.scenes))

    print(f"\n{harness.describe(info)}; {args.res}x{args.res}, {args.spp} spp, volpath max_depth "
          f"{args.max_depth}, best of {args.repeats}{'  [QUICK]' if args.quick else ''}")
    print(summary_table(results))
    print()
    harness.print_targets(tg)
    harness.finish(runtime, [args.out / "bench_render.json", args.out / "bench_render.png"],
                   [f"{s['scene']}/{k}" for s in results for k, c in s["competitors"].items()
                    if c["timed_render_cache_misses"]])


if __name__ == "__main__":
    main()
