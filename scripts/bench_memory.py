#!/usr/bin/env python3
"""Benchmark the particle map's device memory against its render time under pmvolpath: which
settings meet the memory aim of issue 10 (no more than the 128^3 grid) and at what speed.

A benchmark, not a test. The memory of a ``particlemap`` medium is its kd-tree (40 or about 17.5
bytes per particle), its bound grid (4 bytes per cell, ``majorant_resolution`` cells along the longest
axis; without tables only the 4^3 bricks where lookups search, about half) and its candidate
tables (``candidates``, about 2 bytes per candidate per busy cell), plus pmvolpath's majorant
grid (a few KiB); the ``positions`` tensor ``mi.traverse`` exposes (12 bytes per particle) is
made only when traversed, which a render is not: ``medium.nbytes``, which equals what Dr.Jit itself counts as live
(tests/test_medium.py), as the 128^3 grid's medium holds its voxels alone. Finer bound grids
bound eq. 4 more tightly (fewer lookups search) and tables make the searches short, both at a
cost in memory. So one run renders
each scene of ``bench_render`` (spiral, plume, steam cup: same scenes, camera and lights) under
``pmvolpath`` with the particle map at every ``--resolutions`` value, with default tables and
without (``candidates=0``), with each kd-tree layout of ``--trees`` (the medium's ``tree``:
``fast``, 32 bytes per particle, or ``compact``, about 17.5), and the package's default
settings, next to ``volpath`` over the scene's gas voxelised to 128^3 (the speed reference of
issue 10's targets) and ``pmvolpath`` over that grid, at ``--res`` and ``--spp``: the best of
``--repeats`` timed renders after warm-ups (``bench_render``'s harness: competitors rotated, a
timed render that compiled a kernel is set aside and rendered again). Load time (tree, bound
grid, tables) is reported apart; it is what an animation pays per frame (issue 11).

Per setting: device bytes and their ratio to the 128^3 grid's voxels, render time and its ratio
to volpath over the grid, load seconds, and the image's mean against the default setting's (the
settings change only how lookups are found and how tentative collisions are thinned, not the
density: means agree within noise). Per scene: the fastest setting within the memory aim, and
whether it also meets the speed target (at most 1.0x volpath over the 128^3 grid).

Writes ``docs/bench_memory.json`` and ``docs/bench_memory.png`` (render time against memory per
scene, both relative to the 128^3 grid, the region meeting both marked) and prints a table.

Usage::

    python scripts/bench_memory.py [--quick] [--res 256] [--spp 16] [--repeats 2]
                                   [--resolutions 48 64 80 96 128] [--scenes spiral plume steam_cup]
                                   [--trees fast compact]
"""

from __future__ import annotations

import itertools
import math
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from bench_render import (
    ALBEDO,
    M_G128,
    M_PM,
    PMV,
    SCENES,
    VP,
    DictScene,
    XmlScene,
    gas_medium,
    make_integrator,
    medium_dict,
    scene_dict,
)

import harness
from harness import render, render_uncompiled

DEFAULT = "default"
VP_G128, PMV_G128 = "volpath gridvolume 128^3", "pmvolpath gridvolume 128^3"
AIM_MEMORY = 1.0  # device bytes <= this x the 128^3 grid's voxels (issue 10, "Memory")
TARGET_TIME = 1.0  # render <= this x volpath over the 128^3 grid (issue 10, "Benchmark")


def settings(resolutions, trees=("fast",)):
    """``{label: particlemap parameters}``: the default, then each resolution with and without
    tables, each with every tree layout in ``trees`` (labels name a layout other than fast)."""
    base = {DEFAULT: {}, f"{DEFAULT} candidates=0": {"candidates": 0}}
    for r in resolutions:
        base[f"res {r}"] = {"majorant_resolution": int(r)}
        base[f"res {r} candidates=0"] = {"majorant_resolution": int(r), "candidates": 0}
    out = {}
    for tree in trees:
        tag, extra = ("", {}) if tree == "fast" else (f" tree={tree}", {"tree": tree})
        out.update({lbl + tag: {**prm, **extra} for lbl, prm in base.items()})
    return out


def load_particlemap(src, label, params):
    """``src``'s scene with its particlemap medium given ``params`` (dict: name -> int or str)."""
    import mitsuba as mi

    import pm_medium

    if isinstance(src, DictScene):
        a = src.args
        med = {**medium_dict(M_PM, src.positions, src.scale), **params}
        return pm_medium.load_dict(scene_dict(med, src.bbox, a.res, a.spp, a.max_depth))

    def edit(e, _):
        for child in [c for c in e if c.get("name") in params]:
            e.remove(child)
        for k, v in params.items():
            kind, value = ("string", v) if isinstance(v, str) else ("integer", str(int(v)))
            ET.SubElement(e, kind, name=k, value=value)

    name = "pm_" + "".join(ch if ch.isalnum() else "_" for ch in label)
    return mi.load_file(str(src.edited(name, edit)), **src.defines)


def bench_scene(name, path, args, tqdm):
    import drjit as dr

    from pm_medium.tools.voxelise import voxelise

    src = (XmlScene if path.suffix == ".xml" else DictScene)(path, args)
    configs = settings(args.resolutions, args.trees)
    scenes, load_secs = {}, {}
    for label, params in tqdm(configs.items(), desc=f"{name}: load", leave=False):
        best = math.inf
        for _ in range(2):  # the second load reuses the first one's kernels: what a rebuild pays
            scenes[label] = None
            t0 = time.perf_counter()
            scenes[label] = load_particlemap(src, label, params)
            dr.sync_thread()
            best = min(best, time.perf_counter() - t0)
        load_secs[label] = best
    pm_labels = list(scenes)
    med = gas_medium(scenes[DEFAULT])
    grid, vbbox, vox_secs = voxelise(med.density, 128)
    grid_bytes = int(grid.size) * 4
    scenes[VP_G128] = scenes[PMV_G128] = src.load(M_G128, grid=grid, voxelized_bbox=vbbox)
    integrators = {lbl: make_integrator(PMV, args) for lbl in pm_labels}
    integrators[PMV_G128] = make_integrator(PMV, args)
    integrators[VP_G128] = make_integrator(VP, args)

    comps = {}
    for lbl in tqdm(list(integrators), desc=f"{name}: warm-up", unit="render", leave=False):
        sc, it = scenes[lbl], integrators[lbl]
        render(sc, args.warmup_spp, integrator=it)
        c = comps[lbl] = {"integrator": VP if lbl == VP_G128 else PMV}
        if lbl != VP_G128:
            render(sc, args.warmup_spp, integrator=it)  # its first trace builds the majorant grid
            c["majorant_grid_bytes"] = int(sum(tm.grid.nbytes for tm in it.tracked(sc)[0]))
        if lbl in pm_labels:
            m = gas_medium(sc)
            c.update(
                params=configs[lbl],
                bound_grid_res_xyz=[int(v) for v in m.density.grid.res],
                candidates=int(m.density.table.candidates) if m.density.table else 0,
                medium_bytes=int(m.nbytes),
                breakdown={
                    "tree": int(m.particle_map.nbytes),
                    "bound_grid": int(m.density.grid.nbytes),
                    "candidate_tables": int(m.density.table_bytes),
                    "positions": int(m.positions_nbytes),
                },
                load_seconds=load_secs[lbl],
            )
        else:
            c["medium_bytes"] = grid_bytes
        c["device_bytes"] = c["medium_bytes"] + c.get("majorant_grid_bytes", 0)
        c["memory_vs_grid128"] = c["device_bytes"] / grid_bytes

    images = {}
    for _, lbl in tqdm(harness.rotation(comps, args.repeats), desc=f"{name}: timed", leave=False):
        c = comps[lbl]
        secs, img, _, discarded = render_uncompiled(scenes[lbl], args.spp, seed=1, integrator=integrators[lbl])
        if discarded:
            c.setdefault("discarded_compiling_runs", []).append(discarded)
        c["render_seconds"] = min(c.get("render_seconds", math.inf), secs)
        images[lbl] = img
    ref_t = comps[VP_G128]["render_seconds"]
    ref_mean = float(images[DEFAULT].mean())
    for lbl, c in comps.items():
        c["render_vs_volpath_grid128"] = c["render_seconds"] / ref_t
        c["finite"] = bool(np.isfinite(images[lbl]).all())
        c["mean_vs_default"] = float(images[lbl].mean()) / ref_mean - 1.0
    # Noise of one image's mean, for reading mean_vs_default: two seeds of the default.
    _, other, _ = render(scenes[DEFAULT], args.spp, seed=2, integrator=integrators[DEFAULT])
    noise = float(other.mean()) / ref_mean - 1.0

    fits = [lbl for lbl in pm_labels if comps[lbl]["memory_vs_grid128"] <= AIM_MEMORY]
    fastest = min(fits, key=lambda lbl: comps[lbl]["render_seconds"]) if fits else None
    out = {
        "scene": name,
        "file": str(Path(path).relative_to(harness.ROOT)),
        "particles": int(med.particle_map.n),
        "grid128_shape_zyx": list(grid.shape),
        "grid128_bytes": grid_bytes,
        "voxelise128_seconds": vox_secs,
        "mean_noise_two_seeds": noise,
        "fastest_within_memory_aim": fastest,
        "competitors": comps,
    }
    scenes.clear()
    src.close()
    return out


def targets(results):
    tg = []
    for s in results:
        lbl = s["fastest_within_memory_aim"]
        d = s["competitors"][DEFAULT]
        tg.append(
            harness.target(
                "default settings within the memory aim",
                d["memory_vs_grid128"] <= AIM_MEMORY,
                f"{d['device_bytes'] / 2**20:.1f} MiB = {d['memory_vs_grid128']:.2f}x the 128^3 grid, "
                f"render {d['render_vs_volpath_grid128']:.2f}x volpath over it",
                s["scene"],
            )
        )
        if lbl is None:
            tg.append(harness.target("a setting within the memory aim", False, "none", s["scene"]))
            continue
        c = s["competitors"][lbl]
        tg.append(
            harness.target(
                "fastest setting within the memory aim meets the speed target",
                c["render_vs_volpath_grid128"] <= TARGET_TIME,
                f"{lbl}: {c['memory_vs_grid128']:.2f}x the grid's memory, render "
                f"{c['render_vs_volpath_grid128']:.2f}x volpath over the 128^3 grid (target {TARGET_TIME})",
                s["scene"],
            )
        )
    return tg


def summary_table(results):
    cols = [
        ("scene", -10),
        ("setting", -38),
        ("MiB", 7),
        ("x grid", 7),
        ("render s", 9),
        ("x vp g128", 10),
        ("load s", 7),
        ("mean", 8),
    ]
    rows = []
    for s in results:
        for lbl, c in s["competitors"].items():
            both = c["memory_vs_grid128"] <= AIM_MEMORY and c["render_vs_volpath_grid128"] <= TARGET_TIME
            load = c.get("load_seconds")
            rows.append(
                [
                    s["scene"],
                    lbl,
                    f"{c['device_bytes'] / 2**20:.2f}",
                    f"{c['memory_vs_grid128']:.2f}",
                    f"{c['render_seconds']:.2f}",
                    f"{c['render_vs_volpath_grid128']:.2f}",
                    "-" if load is None else f"{load:.2f}",
                    f"{100 * c['mean_vs_default']:+.2f}%",
                    "  both" if both and "params" in c else "",
                ]
            )
    return harness.table(cols, rows)


def plot(results, info, args, path):
    plt = harness.pyplot()
    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results), 4.6), squeeze=False)
    for ax, s in zip(axes[0], results):
        comps = s["competitors"]
        xs = [c["memory_vs_grid128"] for c in comps.values()]
        ys = [c["render_vs_volpath_grid128"] for c in comps.values()]
        lo_x, hi_x = min(xs + [AIM_MEMORY]) / 1.6, max(xs + [AIM_MEMORY]) * 1.6
        lo_y, hi_y = min(ys + [TARGET_TIME]) / 1.4, max(ys + [TARGET_TIME]) * 1.4
        ax.fill_between([lo_x, AIM_MEMORY], lo_y, TARGET_TIME, color="tab:green", alpha=0.12, lw=0)
        ax.axvline(AIM_MEMORY, color="tab:green", ls=":", lw=1.2)
        ax.axhline(TARGET_TIME, color="tab:green", ls=":", lw=1.2)
        for (tree, color), (tables, marker) in itertools.product(
            (("fast", "tab:blue"), ("compact", "tab:purple")), ((True, "o"), (False, "s"))
        ):
            pts = [
                (c["memory_vs_grid128"], c["render_vs_volpath_grid128"], c["bound_grid_res_xyz"], c["candidates"])
                for lbl, c in comps.items()
                if lbl.startswith("res")
                and (c["params"].get("candidates") != 0) == tables
                and c["params"].get("tree", "fast") == tree
            ]
            pts.sort(key=lambda p: max(p[2]))
            if pts:
                ax.plot(
                    [p[0] for p in pts],
                    [p[1] for p in pts],
                    marker=marker,
                    mfc=color if tables else "white",
                    color=color,
                    ls="-" if tree == "fast" else "--",
                    label=f"{tree} tree, " + ("default tables" if tables else "candidates=0"),
                )
                for x, y, res, k in pts:
                    note = str(max(res)) + (" no tables" if tables and k == 0 else "")
                    ax.annotate(note, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        d = comps[DEFAULT]
        ax.plot(d["memory_vs_grid128"], d["render_vs_volpath_grid128"], "*", ms=13, color="tab:red", label="default")
        for lbl, color in ((VP_G128, "k"), (PMV_G128, "tab:orange")):
            c = comps[lbl]
            ax.plot(c["memory_vs_grid128"], c["render_vs_volpath_grid128"], "D", color=color, label=lbl)
        ax.set(
            xscale="log",
            yscale="log",
            xlim=(lo_x, hi_x),
            ylim=(lo_y, hi_y),
            xlabel="device memory / 128^3 grid's voxels",
            ylabel="render time / volpath over the 128^3 grid",
            title=f"{s['scene']} ({s['particles']:,} particles)",
        )
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(
        f"pmvolpath over the particle map: memory against time, by majorant_resolution (labels; "
        f"'no tables': the default rule built none); shaded: within the memory aim and the speed target\n"
        f"{harness.describe(info, chart=True)}; "
        f"{args.res}x{args.res}, {args.spp} spp, max_depth {args.max_depth}, best of {args.repeats}",
        fontsize=9,
    )
    fig.tight_layout()
    harness.save_figure(fig, path, 110)


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--res", type=int, default=None, help="image width = height (default 256; quick 64)")
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel (default 16; quick 2)")
    ap.add_argument("--quick", action="store_true", help="64x64, 2 spp, resolutions 32 64 (smoke run)")
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=2, help="best of this many timed renders")
    ap.add_argument("--warmup-spp", type=int, default=None, help="spp of the warm-up renders (default 4)")
    ap.add_argument("--majorant-factor", type=int, default=8, help="pmvolpath's majorant_factor")
    ap.add_argument("--scale", type=float, default=35.0, help="spiral and plume scale, as bench_render")
    ap.add_argument("--resolutions", type=int, nargs="+", default=None, help="majorant_resolution values")
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument(
        "--trees",
        nargs="+",
        choices=["fast", "compact"],
        default=["fast", "compact"],
        help="kd-tree layouts (the medium's 'tree' parameter)",
    )
    args = ap.parse_args(argv)
    args.res = args.res or (64 if args.quick else 256)
    args.spp = args.spp or (2 if args.quick else 16)
    args.warmup_spp = args.warmup_spp or min(4, args.spp)
    args.resolutions = args.resolutions or ([32, 64] if args.quick else [48, 64, 80, 96, 128])
    if any(not 1 <= r <= 512 for r in args.resolutions):
        ap.error(f"--resolutions must be in [1, 512], got {args.resolutions}")

    harness.setup(args.variant)
    from tqdm import tqdm

    t0 = time.perf_counter()
    info = harness.machine_info(args.variant, ("mitsuba", "drjit", "numpy", "matplotlib"))
    info["repeats"] = args.repeats
    results = []
    js, png = args.out / "bench_memory.json", args.out / "bench_memory.png"
    for name in tqdm(args.scenes, desc="scenes", unit="scene"):
        results.append(bench_scene(name, SCENES[name], args, tqdm))
        tg = targets(results)
        harness.write_json(
            js,
            {
                "benchmark": "bench_memory",
                "command": harness.command_line(argv),
                "quick": args.quick,
                "machine": info,
                "settings": {
                    "res": args.res,
                    "spp": args.spp,
                    "max_depth": args.max_depth,
                    "repeats": args.repeats,
                    "warmup_spp": args.warmup_spp,
                    "majorant_factor": args.majorant_factor,
                    "resolutions": args.resolutions,
                    "trees": args.trees,
                    "scale": args.scale,
                    "albedo": ALBEDO,
                    "aim_memory_vs_grid128": AIM_MEMORY,
                    "target_render_vs_volpath_grid128": TARGET_TIME,
                },
                "notes": [
                    "device_bytes = medium_bytes (particle map: tree + bound grid + candidate tables, "
                    "in breakdown; grid: voxels x 4) + majorant_grid_bytes (pmvolpath's, built at its "
                    "first trace); memory_vs_grid128 divides by the 128^3 grid's voxel bytes",
                    "render_seconds: best of repeats of np.asarray(mi.render(...)) at seed 1 after two "
                    "warm-ups (one for volpath); render_vs_volpath_grid128 divides by volpath over the grid",
                    "load_seconds: the second of two loads of the scene (tree, bound grid, tables; kernels "
                    "compiled by the first), the cost an in-place update pays per frame",
                    "mean_vs_default: image mean / the default setting's - 1, seed 1 each; "
                    "mean_noise_two_seeds: the default's seed 2 against its seed 1 (noise alone)",
                ],
                "scenes": results,
                "targets": tg,
                "runtime_seconds": time.perf_counter() - t0,
                "partial": len(results) < len(args.scenes),
            },
        )
        plot(results, info, args, png)
    print(
        f"\n{harness.describe(info)}; {args.res}x{args.res}, {args.spp} spp, max_depth {args.max_depth}, "
        f"best of {args.repeats}{'  [QUICK]' if args.quick else ''}"
    )
    print(summary_table(results))
    print()
    harness.print_targets(tg)
    harness.finish(time.perf_counter() - t0, [js, png])


if __name__ == "__main__":
    main()
