#!/usr/bin/env python3
"""Benchmark rendering a particle-map gas: pmvolpath and volpath over the particle map and over its voxelised grids.

A benchmark, not a test (issue 10, "Benchmark" and "Memory"): one run renders each scene (same
camera, lights, spp, ``max_depth``) with several media in place of the gas and two integrators,
and times them side by side, render only:

1. ``pmvolpath particlemap``: the package's ``pmvolpath`` (local-majorant DDA tracking) over the
   ``particlemap`` medium with its default settings;
2. ``pmvolpath particlemap candidates=0``: the same without candidate tables (least memory);
3. ``particlemap``: Mitsuba's ``volpath`` over the particle map (the path before pmvolpath);
4. / 5. ``gridvolume 64^3`` / ``gridvolume 128^3``: ``volpath`` over the same density voxelised
   (``pm_medium.tools.voxelise`` of the scene's own medium) into ``heterogeneous`` +
   ``gridvolume``; voxelisation is timed apart and ``total = voxelise + render``;
6. / 7. ``pmvolpath gridvolume 64^3`` / ``128^3``: ``pmvolpath`` over those grids (it tracks them
   through its own majorant grid built from the voxels): both media under the same tracker;
8. ``homogeneous``: ``volpath`` with sigma_t = the particlemap's majorant everywhere in the gas's
   box and the same albedo: lookups that cost nothing, a timing floor only (a different picture);
9. ``particlemap naive`` (only with ``--naive``; minutes): ``volpath`` with ``lookup="naive"``.

Scenes: the spiral (``scenes/spiral.npy``, 20k particles) and the smoke plume
(``scenes/smoke_trails.npy``, 100k), each the interior of a null-BSDF cube sized to the medium's
box over a diffuse floor, lit by a constant environment and a directional light (``--scale``
sets their sigma_t = scale * rho); and ``scenes/steam_cup.xml`` as written (60k particles of
steam over a cup on a table under an area light, beside a glass marble holding a homogeneous
medium; its own k2 and scale), loaded with ``mi.load_file`` and its ``particlemap`` element
swapped for each medium by editing the XML (grids through ``voxelise.voxelize_scene``, the route
of ``pm-voxelize``).

Timing (``harness.render``, ``harness.rotation``): every competitor renders once at
``--warmup-spp`` first (Dr.Jit compiles its kernels then; that render's wall time and the kernel
compile time are reported apart; pmvolpath renders a second one, and a timed render that still
compiled a kernel is set aside and rendered again), then the best of ``--repeats`` timed renders, competitors
rotated within each repeat. The timed region is ``np.asarray(mi.render(...))`` (pmvolpath's
majorant grid of a gridvolume is rebuilt at every trace, so it is inside; a particle map's is
built once, at the warm-up). The naive mode renders at ``--naive-spp`` and its time is scaled
linearly to ``--spp`` ("extrapolated"). Scene loading (kd-tree, bound grid, tables, grid upload)
is reported but is in no total.

Also measured: device memory of each medium (particle map with and without candidate tables:
``medium.nbytes``, split into tree, bound grid, tables and the traversed positions, none until
``mi.traverse`` exposes them; grids: voxels x 4 bytes; pmvolpath's
majorant grids), and for each pmvolpath competitor, in one extra untimed render at
``--stats-spp``, the share of lanes that look the density up per step of the free-flight
tracking loop (lookup lanes / lanes in the loop), next to what ``integrator.stats`` counts.

Image agreement is measured against ``volpath`` over the 128^3 grid at the same seed: relative
mean difference and RMSE (also relative to the reference's mean), next to the same between two
128^3 renders with different seeds (Monte Carlo noise alone).

Writes ``docs/bench_render.json`` and ``docs/bench_render.png`` (after every scene), prints a
summary table and the targets: pmvolpath over the particle map at most 1.0x the render time of
volpath over the 128^3 grid, and at least 3x faster than volpath over the particle map, on every
scene.

Usage::

    python scripts/bench_render.py [--quick] [--res 256] [--spp 64] [--max-depth 8] [--repeats 1]
                                   [--scenes spiral plume steam_cup] [--naive [--naive-spp 4]]
                                   [--stats-spp 8] [--majorant-factor 8] [--warmup-spp 4]
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

import harness
from harness import ROOT, history_compile, render, render_uncompiled

SCENES = {
    "spiral": harness.SCENES / "spiral.npy",
    "plume": harness.SCENES / "smoke_trails.npy",
    "steam_cup": harness.SCENES / "steam_cup.xml",
}

# Media (one loaded scene each) ...
M_PM, M_PM0, M_NAIVE = "particlemap", "particlemap candidates=0", "particlemap naive"
M_G64, M_G128, M_HOMO = "gridvolume 64^3", "gridvolume 128^3", "homogeneous"
GRID_RES = {M_G64: 64, M_G128: 128}
# ... and the competitors: (integrator, medium). Keys of the previous benchmark keep their meaning
# (volpath over that medium); pmvolpath's are new.
VP, PMV = "volpath", "pmvolpath"
PMV_PM, PMV_PM0 = "pmvolpath particlemap", "pmvolpath particlemap candidates=0"
VP_PM, NAIVE, G64, G128, HOMO = M_PM, M_NAIVE, M_G64, M_G128, M_HOMO
PMV_G64, PMV_G128 = "pmvolpath gridvolume 64^3", "pmvolpath gridvolume 128^3"
COMPETITORS = {
    PMV_PM: (PMV, M_PM),
    PMV_PM0: (PMV, M_PM0),
    VP_PM: (VP, M_PM),
    NAIVE: (VP, M_NAIVE),
    G64: (VP, M_G64),
    G128: (VP, M_G128),
    PMV_G64: (PMV, M_G64),
    PMV_G128: (PMV, M_G128),
    HOMO: (VP, M_HOMO),
}
REF = G128
ALBEDO = 0.9
ENV_RADIANCE = 0.3
SUN_IRRADIANCE = 3.0
SUN_DIRECTION = [-0.4, -1.0, -0.3]
TARGET_VS_GRID = 1.0  # pmvolpath particlemap render <= this x volpath gridvolume 128^3 render
TARGET_VS_VOLPATH = 3.0  # volpath particlemap render >= this x pmvolpath particlemap render


# -- dict scenes (spiral, plume) -------------------------------------------------------------


def medium_dict(kind, positions, scale, grid=None, bbox=None, majorant=None):
    """The medium dict of one medium kind (``grid``/``bbox`` for gridvolume, ``majorant`` for
    homogeneous)."""
    from pm_medium.tools.voxelise import grid_medium_dict

    pm = {"type": "particlemap", "positions": positions, "scale": scale, "albedo": ALBEDO}
    if kind == M_PM:
        return pm
    if kind == M_PM0:
        return {**pm, "candidates": 0}
    if kind == M_NAIVE:
        return {**pm, "lookup": "naive"}
    if kind in GRID_RES:
        return grid_medium_dict(grid, bbox, scale, albedo=ALBEDO)
    if kind == M_HOMO:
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
        "sensor": {
            "type": "perspective",
            "fov": 40.0,
            "to_world": T().look_at(
                origin=eye, target=[float(c[0]), float(c[1] - 0.1 * h[1]), float(c[2])], up=[0, 1, 0]
            ),
            "film": {"type": "hdrfilm", "width": int(res), "height": int(res), "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": ENV_RADIANCE}},
        "sun": {
            "type": "directional",
            "direction": SUN_DIRECTION,
            "irradiance": {"type": "rgb", "value": SUN_IRRADIANCE},
        },
        "floor": {
            "type": "rectangle",
            "to_world": T()
            .translate([float(c[0]), floor_y, float(c[2])])
            .rotate([1, 0, 0], -90)
            .scale([float(4.0 * h.max())] * 3),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
        },
        "gas": {
            "type": "cube",
            "to_world": T().translate(c.tolist()).scale(h.tolist()),
            "bsdf": {"type": "null"},
            "interior": medium,
        },
    }


def gas_medium(scene):
    """The scene's (one) particlemap medium, else the first shape interior (the swapped gas)."""
    from pm_medium.media import particlemap_media

    pms = particlemap_media(scene)
    if pms:
        return pms[0]
    for s in scene.shapes():
        m = s.interior_medium()
        if m is not None:
            return m
    raise RuntimeError("no medium in the scene")


scene_medium = gas_medium  # the older name


class DictScene:
    """Spiral and plume: particles from a .npy, the scene built as a dict around their box."""

    def __init__(self, path, args):
        import pm_medium

        self.path, self.args = Path(path), args
        self.positions = np.load(path).astype(np.float32)
        self.particles = len(self.positions)
        self.scale = args.scale
        # The cube is sized to the medium's own box, so load the medium alone once for it.
        probe = pm_medium.load_dict(medium_dict(M_PM, self.positions, args.scale))
        self.bbox = probe.bbox
        del probe

    def describe(self):
        return {
            "file": str(self.path.relative_to(ROOT)),
            "kind": "dict scene (bench_render.scene_dict)",
            "scale": self.scale,
            "albedo": ALBEDO,
        }

    def load(self, kind, grid=None, majorant=None, voxelized_bbox=None):
        import pm_medium

        a = self.args
        return pm_medium.load_dict(
            scene_dict(
                medium_dict(kind, self.positions, self.scale, grid=grid, bbox=voxelized_bbox, majorant=majorant),
                self.bbox,
                a.res,
                a.spp,
                a.max_depth,
            )
        )

    def close(self):
        pass


class XmlScene:
    """A scene file with one ``particlemap`` medium (steam_cup.xml): each other medium is the
    same file with that element edited, written to a temporary folder with a ``<path>`` back to
    the scene's folder (so its relative file names resolve); grids by ``voxelize_scene``."""

    def __init__(self, path, args):
        import mitsuba as mi

        self.path, self.args = Path(path), args
        self.defines = {
            "res": str(args.res),
            "spp": str(args.spp),
            "max_depth": str(args.max_depth),
            "integrator": "volpath",
        }
        self.tmp = tempfile.TemporaryDirectory(prefix="bench_render_")
        self.base = mi.load_file(str(self.path), **self.defines)  # the particlemap scene itself
        med = gas_medium(self.base)
        self.particles = int(med.particle_map.n) if hasattr(med.particle_map, "n") else None
        self.scale = float(np.asarray(med.scale).ravel()[0])
        self.bbox = med.bbox

    def describe(self):
        return {
            "file": str(self.path.relative_to(ROOT)),
            "kind": "scene file (mi.load_file), medium swapped in the XML",
            "defines": self.defines,
            "scale": self.scale,
        }

    def edited(self, name, edit):
        """The scene file with ``edit(element, its parent)`` applied to its particlemap element,
        written as ``name``.xml in the temporary folder; returns its path."""
        tree = ET.parse(self.path)
        root = tree.getroot()
        parent = {child: p for p in root.iter() for child in p}
        elems = [e for e in root.iter("medium") if e.get("type") == "particlemap"]
        if len(elems) != 1:
            raise ValueError(f"{self.path}: expected one particlemap medium, found {len(elems)}")
        edit(elems[0], parent[elems[0]])
        root.insert(0, ET.Element("path", value=str(self.path.resolve().parent)))
        out = Path(self.tmp.name) / f"{name}.xml"
        tree.write(out)
        return out

    def load(self, kind, grid=None, majorant=None, voxelized_bbox=None):
        import mitsuba as mi

        from pm_medium.tools.voxelise import voxelize_scene

        if kind == M_PM:
            return mi.load_file(str(self.path), **self.defines)
        if kind in (M_PM0, M_NAIVE):

            def edit(e, _):
                if kind == M_PM0:
                    ET.SubElement(e, "integer", name="candidates", value="0")
                else:
                    ET.SubElement(e, "string", name="lookup", value="naive")

            return mi.load_file(str(self.edited(kind.replace(" ", "_").replace("=", "")[:24], edit)), **self.defines)
        if kind in GRID_RES:
            out = Path(self.tmp.name) / f"grid{GRID_RES[kind]}.xml"
            vox = voxelize_scene(self.path, out, GRID_RES[kind], defines=self.defines, scene=self.base, progress=False)
            if grid is not None and vox.grid.shape != grid.shape:
                raise RuntimeError(f"voxelize_scene gave {vox.grid.shape}, voxelise {grid.shape}")
            return mi.load_file(str(out))
        if kind == M_HOMO:

            def edit(e, up):
                new = ET.Element("medium", {k: v for k, v in e.attrib.items() if k != "type"}, type="homogeneous")
                ET.SubElement(new, "float", name="sigma_t", value=repr(float(majorant)))
                for child in e:
                    if child.get("name") == "albedo" or child.tag == "phase":
                        new.append(child)
                i = list(up).index(e)
                up.remove(e)
                up.insert(i, new)

            return mi.load_file(str(self.edited("homogeneous", edit)), **self.defines)
        raise ValueError(kind)

    def close(self):
        self.base = None
        self.tmp.cleanup()


def agreement(img, ref):
    """Image agreement with ``ref``: relative mean difference, RMSE and RMSE / the ref's mean."""
    m = float(ref.mean())
    rmse = harness.rmse(img, ref)
    return {"rel_mean_diff": float(img.mean() - m) / m, "rmse": rmse, "rel_rmse": rmse / m}


def make_integrator(kind, args):
    import mitsuba as mi

    if kind == VP:
        return mi.load_dict({"type": "volpath", "max_depth": int(args.max_depth)})
    return mi.load_dict(
        {"type": "pmvolpath", "max_depth": int(args.max_depth), "majorant_factor": int(args.majorant_factor)}
    )


def lookup_counts(scene, args, spp):
    """One untimed pmvolpath render at ``spp`` that counts lanes in its tracking loops.

    ``pmvolpath``'s ``integrator.stats`` is read as the integrator counts it; the free flights
    are counted here as well, by handing ``tracking.sample_free_flight`` (as pmvolpath calls it)
    a counter of its own for this render. Returns the JSON record.
    """
    import drjit as dr
    import mitsuba as mi

    from pm_medium.integrators import pmvolpath as mod

    integ = make_integrator(PMV, args)
    ff = dr.zeros(mi.UInt32, 2)
    orig = mod.sample_free_flight

    def counted(tm, ray, t_max, sampler, active, stats=None):
        return orig(tm, ray, t_max, sampler, active, ff)

    integ.stats = dr.zeros(mi.UInt32, 2)
    mod.sample_free_flight = counted
    try:
        secs, _, (comp, _, _, _) = render(scene, spp, seed=2, integrator=integ)
    finally:
        mod.sample_free_flight = orig
    own = [int(v) for v in np.asarray(integ.stats)]
    ffc = [int(v) for v in np.asarray(ff)]

    def rec(c):
        return {"loop_lanes": c[0], "lookup_lanes": c[1], "share": c[1] / c[0] if c[0] else None}

    return {
        "spp": spp,
        "render_seconds": secs,
        "compile_seconds": comp,
        "free_flight": rec(ffc),
        "integrator_stats": rec(own),
    }


# -- one scene -------------------------------------------------------------------------------


def bench_scene(name, path, args, tqdm):
    import drjit as dr

    from pm_medium.tools.voxelise import voxelise

    src = (XmlScene if path.suffix == ".xml" else DictScene)(path, args)
    comps = {
        k: {"name": k, "integrator": COMPETITORS[k][0], "medium": COMPETITORS[k][1]}
        for k in COMPETITORS
        if not (k == NAIVE and not args.naive)
    }
    kinds = list(dict.fromkeys(c["medium"] for c in comps.values()))

    scenes, load_secs = {}, {}

    def load(kind, **kw):
        t0 = time.perf_counter()
        sc = src.load(kind, **kw)
        dr.sync_thread()
        scenes[kind], load_secs[kind] = sc, time.perf_counter() - t0

    load(M_PM)
    med = gas_medium(scenes[M_PM])
    density = med.density  # the loaded scene's own density object
    majorant = float(med.majorant[0])
    bbox = med.bbox
    particles = src.particles if src.particles is not None else int(med.particle_map.n)
    assert np.allclose(np.asarray(med.bbox.min), np.asarray(src.bbox.min)), "bbox mismatch"

    # Voxelise: a small warm-up compiles the lookup kernel; then best of --repeats per resolution.
    dr.kernel_history()
    _, _, t_vwarm = voxelise(density, 8)
    v_comp = history_compile()[0]
    grids, vox_secs = {}, {}
    for kind, res in GRID_RES.items():
        best = math.inf
        for _ in range(args.repeats):
            g, vbbox, t = voxelise(density, res)
            best = min(best, t)
        grids[kind], vox_secs[kind] = (g, vbbox), best
    for kind in kinds:
        if kind == M_PM:
            continue
        kw = (
            {"grid": grids[kind][0], "voxelized_bbox": grids[kind][1]}
            if kind in GRID_RES
            else {"majorant": majorant}
            if kind == M_HOMO
            else {}
        )
        load(kind, **kw)

    # Memory of each medium on the device.
    mem = {
        "particlemap": med.nbytes,
        "particlemap_tree": med.particle_map.nbytes,
        "particlemap_bound_grid": med.density.grid.nbytes,
        "particlemap_candidate_tables": med.density.table_bytes,
        "particlemap_positions": med.positions_nbytes,
    }
    if M_PM0 in scenes:
        m0 = gas_medium(scenes[M_PM0])
        mem.update(particlemap_candidates0=m0.nbytes, particlemap_candidates0_tables=m0.density.table_bytes)
    for kind, res in GRID_RES.items():
        mem[f"gridvolume_{res}"] = int(grids[kind][0].size) * 4
    device_bytes = {
        M_PM: mem["particlemap"],
        M_PM0: mem.get("particlemap_candidates0"),
        M_G64: mem["gridvolume_64"],
        M_G128: mem["gridvolume_128"],
    }
    if M_NAIVE in scenes:
        device_bytes[M_NAIVE] = mem["particlemap_naive"] = gas_medium(scenes[M_NAIVE]).nbytes

    integrators = {k: make_integrator(c["integrator"], args) for k, c in comps.items()}
    for c in comps.values():
        kind = c["medium"]
        c["scene_load_seconds"] = load_secs[kind]
        if device_bytes.get(kind) is not None:
            c["device_bytes"] = device_bytes[kind]
        if kind in GRID_RES:
            g = grids[kind][0]
            c.update(
                voxelise_seconds=vox_secs[kind],
                grid_shape_zyx=list(g.shape),
                voxelise_warmup_seconds=t_vwarm,
                voxelise_warmup_compile_seconds=v_comp,
            )
        if kind in (M_PM, M_PM0):
            m = gas_medium(scenes[kind])
            c["device_bytes_breakdown"] = {
                "tree": m.particle_map.nbytes,
                "bound_grid": m.density.grid.nbytes,
                "candidate_tables": m.density.table_bytes,
                "positions": m.positions_nbytes,
            }

    # Warm-up: one render at tiny spp per competitor compiles its kernels (reused at any spp).
    for k in tqdm(list(comps), desc=f"{name}: warm-up", unit="render", leave=False):
        c = comps[k]
        secs, _, (comp, nk, miss, disk) = render(scenes[c["medium"]], args.warmup_spp, integrator=integrators[k])
        c.update(
            first_render_seconds=secs,
            first_render_spp=args.warmup_spp,
            compile_seconds=comp,
            first_render_jit_kernels=nk,
            first_render_cache_misses=miss,
            first_render_disk_cache_hits=disk,
        )
        if c["integrator"] == PMV:
            # pmvolpath builds a particle map's majorant grid during its first trace, which then
            # differs from every later one: a second warm-up compiles the kernel the timed use.
            _, _, (comp2, _, miss2, _) = render(scenes[c["medium"]], args.warmup_spp, integrator=integrators[k])
            c.update(second_warmup_compile_seconds=comp2, second_warmup_cache_misses=miss2)
            # its majorant grids (built at those traces), and whether Mitsuba tracks other media
            tracked, other = integrators[k].tracked(scenes[c["medium"]])
            c["majorant_grid_bytes"] = int(sum(tm.grid.nbytes for tm in tracked))
            c["majorant_grid_res_xyz"] = [[int(v) for v in tm.grid.res] for tm in tracked]
            c["other_media_tracked_by_mitsuba"] = bool(other)
    for c in comps.values():
        if c["integrator"] == PMV and c["medium"] in (M_PM, M_G64, M_G128):
            key = "particlemap" if c["medium"] == M_PM else f"gridvolume_{GRID_RES[c['medium']]}"
            mem[f"majorant_grid_{key}"] = c["majorant_grid_bytes"]

    # Timed renders: best of --repeats, order rotated per repeat.
    images = {}
    for k, c in comps.items():
        spp = args.naive_spp if (k == NAIVE and args.naive_spp) else args.spp
        c.update(
            spp_rendered=spp,
            render_runs=[],
            timed_render_cache_misses=0,
            loadavg_1min_after_runs=[],
            discarded_compiling_runs=[],
        )
    for _, k in tqdm(harness.rotation(comps, args.repeats), desc=f"{name}: timed", unit="render", leave=False):
        c = comps[k]
        images[k] = None
        # A kernel compiled inside the timed run when the warm-up at warmup_spp did not make it
        # (pmvolpath in a scene with a gaussian filter bakes the spp in): that run is set aside.
        secs, images[k], (_, _, miss, _), discarded = render_uncompiled(
            scenes[c["medium"]], c["spp_rendered"], integrator=integrators[k]
        )
        if discarded:
            c["discarded_compiling_runs"].append(discarded)
        c["render_runs"].append(secs)
        c["loadavg_1min_after_runs"].append(os.getloadavg()[0])  # > ~2 on 2 cores: contention
        c["timed_render_cache_misses"] += miss
    # Noise floor for the agreement numbers: the reference again, another seed.
    _, ref2, _ = render(scenes[comps[REF]["medium"]], args.spp, seed=1, integrator=integrators[REF])

    # Lookup coherence of the free-flight loop (untimed, counters on).
    if args.stats_spp:
        for k in tqdm(
            [k for k, c in comps.items() if c["integrator"] == PMV], desc=f"{name}: counts", unit="render", leave=False
        ):
            c = comps[k]
            c["lookup_counts"] = lookup_counts(scenes[c["medium"]], args, min(args.stats_spp, args.spp))
            c["free_flight_lookup_share"] = c["lookup_counts"]["free_flight"]["share"]

    ref = images[REF]
    for k, c in comps.items():
        t = min(c["render_runs"])
        c["render_seconds_measured"] = t
        c["extrapolated"] = c["spp_rendered"] != args.spp
        c["render_seconds"] = t * args.spp / c["spp_rendered"]
        c["total_seconds"] = c["render_seconds"] + c.get("voxelise_seconds", 0.0)
        c["image_mean"] = float(images[k].mean())
        c["image_finite"] = bool(np.isfinite(images[k]).all())
        c["agreement_vs_gridvolume_128"] = agreement(images[k], ref)
    t_ref, r_ref = comps[REF]["total_seconds"], comps[REF]["render_seconds"]
    t_naive = comps[NAIVE]["total_seconds"] if NAIVE in comps else None
    r_vp = comps[VP_PM]["render_seconds"]
    for c in comps.values():
        c["ratio_vs_grid128_total"] = c["total_seconds"] / t_ref
        c["ratio_vs_grid128_render"] = c["render_seconds"] / r_ref
        c["speedup_vs_volpath_particlemap"] = r_vp / c["render_seconds"]
        c["speedup_vs_naive"] = t_naive / c["total_seconds"] if t_naive else None

    # Both media under the same tracker (pmvolpath), render only.
    pm_s = comps[PMV_PM]["render_seconds"]
    same = {"pmvolpath_particlemap_seconds": pm_s}
    for gk, res in ((PMV_G64, 64), (PMV_G128, 128)):
        g_s = comps[gk]["render_seconds"]
        same[f"pmvolpath_grid{res}_seconds"] = g_s
        same[f"particlemap_over_grid{res}"] = pm_s / g_s
    r = same["particlemap_over_grid128"]
    same["faster_vs_grid128"] = PMV_PM if r < 1.0 else PMV_G128
    same["statement"] = (
        f"under pmvolpath, the particle map renders in {pm_s:.2f} s and the 128^3 grid in "
        f"{comps[PMV_G128]['render_seconds']:.2f} s (64^3: "
        f"{comps[PMV_G64]['render_seconds']:.2f} s): the "
        + (f"particle map is {1 / r:.2f}x faster" if r < 1.0 else f"128^3 grid is {r:.2f}x faster")
    )
    mem_ratio = {k: (v / mem["gridvolume_128"] if v is not None else None) for k, v in mem.items()}

    out = {
        "scene": name,
        **src.describe(),
        "particles": particles,
        "bbox": [list(map(float, bbox.min)), list(map(float, bbox.max))],
        "majorant": majorant,
        "density_grid": [int(v) for v in density.res],
        "spp": args.spp,
        "res": args.res,
        "noise_floor": agreement(ref2, ref),
        "memory_bytes": mem,
        "memory_vs_grid128": mem_ratio,
        "same_tracker": same,
        "free_flight_lookup_share": comps[PMV_PM].get("free_flight_lookup_share"),
        "competitors": comps,
        "_images": {**images, "_ref2": ref2},
    }
    src.close()
    return out


# -- report ----------------------------------------------------------------------------------


def targets(results):
    out = []
    for s in results:
        c = s["competitors"]
        pm, ref, vp = c[PMV_PM], c[REF], c[VP_PM]
        ratio = pm["render_seconds"] / ref["render_seconds"]
        out.append(
            harness.target(
                f"pmvolpath particlemap at most {TARGET_VS_GRID:g}x the time of volpath gridvolume 128^3 (render only)",
                ratio <= TARGET_VS_GRID,
                scene=s["scene"],
                value=ratio,
                detail=f"pmvolpath particlemap {pm['render_seconds']:.2f} s / volpath gridvolume-128 "
                f"{ref['render_seconds']:.2f} s = {ratio:.2f}x the time (voxelising it took "
                f"{ref['voxelise_seconds']:.2f} s more)",
            )
        )
        x = vp["render_seconds"] / pm["render_seconds"]
        out.append(
            harness.target(
                f"pmvolpath particlemap at least {TARGET_VS_VOLPATH:g}x faster than volpath particlemap",
                x >= TARGET_VS_VOLPATH,
                scene=s["scene"],
                value=x,
                detail=f"volpath particlemap {vp['render_seconds']:.2f} s / pmvolpath particlemap "
                f"{pm['render_seconds']:.2f} s = {x:.2f}x",
            )
        )
    return out


def _mib(b):
    return "-" if b is None else f"{b / 2**20:.1f}"


def _share(r):
    return "-" if r["share"] is None else f"{r['share']:.3f} ({r['lookup_lanes']:,} / {r['loop_lanes']:,})"


def summary_table(results):
    cols = [
        ("scene", -9),
        ("competitor", -35),
        ("spp", 4),
        ("voxel s", 8),
        ("render s", 9),
        ("vs g128", 8),
        ("vs vp-pm", 9),
        ("total s", 8),
        ("1st rndr s", 10),
        ("compile s", 9),
        ("rel mean", 9),
        ("rel RMSE", 9),
        ("MiB", 6),
        ("maj KiB", 8),
    ]
    rows = []
    for s in results:
        for k, c in s["competitors"].items():
            ag, vx = c["agreement_vs_gridvolume_128"], c.get("voxelise_seconds")
            mg = c.get("majorant_grid_bytes")
            rows.append(
                [
                    s["scene"],
                    k,
                    str(c["spp_rendered"]),
                    "-" if vx is None else f"{vx:.2f}",
                    f"{c['render_seconds']:.2f}",
                    f"{c['ratio_vs_grid128_render']:.2f}x",
                    f"{c['speedup_vs_volpath_particlemap']:.2f}x",
                    f"{c['total_seconds']:.2f}",
                    f"{c['first_render_seconds']:.2f}",
                    f"{c['compile_seconds']:.2f}",
                    f"{ag['rel_mean_diff']:+.3f}",
                    f"{ag['rel_rmse']:.3f}",
                    _mib(c.get("device_bytes")),
                    "-" if mg is None else f"{mg / 1024:.1f}",
                    "  extrapolated" if c["extrapolated"] else "",
                    "  (floor; different image)" if k == HOMO else "",
                    "" if c["image_finite"] else "  NON-FINITE PIXELS",
                ]
            )
        nf = s["noise_floor"]
        rows.append(
            f"{s['scene']:<9} {'(noise: g128 seed 1 vs 0)':<35} rel mean {nf['rel_mean_diff']:+.3f}, "
            f"rel RMSE {nf['rel_rmse']:.3f}"
        )
    lines = [
        harness.table(cols, rows),
        "",
        (
            "vs g128 = render / render(volpath gridvolume 128^3); vs vp-pm = render(volpath particlemap) / "
            "render; MiB: the gas medium on the device; maj KiB: pmvolpath's majorant grids"
        ),
        "",
    ]
    for s in results:
        m, mr = s["memory_bytes"], s["memory_vs_grid128"]
        lines.append(f"[{s['scene']}] same tracker: {s['same_tracker']['statement']}")
        if NAIVE in s["competitors"]:
            nv = s["competitors"][NAIVE]
            lines.append(
                f"[{s['scene']}] naive (total {nv['total_seconds']:.2f} s"
                + (f", extrapolated from {nv['spp_rendered']} spp" if nv["extrapolated"] else "")
                + "): speedup over it "
                + ", ".join(
                    f"{k} {c['speedup_vs_naive']:.1f}x"
                    for k, c in s["competitors"].items()
                    if k in (PMV_PM, VP_PM, G128)
                )
            )
        lines.append(
            f"[{s['scene']}] memory: particle map {_mib(m['particlemap'])} MiB ({mr['particlemap']:.2f}x "
            f"the 128^3 grid; tree {_mib(m['particlemap_tree'])}, bound grid "
            f"{_mib(m['particlemap_bound_grid'])}, tables {_mib(m['particlemap_candidate_tables'])}"
            + (f", positions {_mib(m['particlemap_positions'])}" if "particlemap_positions" in m else "")
            + "), "
            + (
                f"candidates=0 {_mib(m['particlemap_candidates0'])} MiB ({mr['particlemap_candidates0']:.2f}x), "
                if "particlemap_candidates0" in m
                else ""
            )
            + f"grids 64^3 {_mib(m['gridvolume_64'])} / 128^3 {_mib(m['gridvolume_128'])} MiB; "
            + "pmvolpath majorant grids "
            + ", ".join(
                f"{k[len('majorant_grid_') :]} {v / 1024:.1f} KiB"
                for k, v in m.items()
                if k.startswith("majorant_grid_")
            )
        )
        for k, c in s["competitors"].items():
            lc = c.get("lookup_counts")
            if lc:
                lines.append(
                    f"[{s['scene']}] {k}: free-flight lookup share {_share(lc['free_flight'])}; "
                    f"integrator.stats {_share(lc['integrator_stats'])} ({lc['spp']} spp)"
                )
    return "\n".join(lines)


COLORS = {
    PMV_PM: "tab:blue",
    PMV_PM0: "tab:cyan",
    VP_PM: "tab:orange",
    NAIVE: "tab:red",
    G64: "tab:olive",
    G128: "tab:green",
    PMV_G64: "yellowgreen",
    PMV_G128: "darkgreen",
    HOMO: "tab:gray",
}


def plot(results, info, args, path):
    plt = harness.pyplot()
    ns = len(results)
    ncomp = max(len(s["competitors"]) for s in results)
    fig = plt.figure(figsize=(max(7.6 * ns, 11.0), 15.0), constrained_layout=True)
    gs = fig.add_gridspec(3, ns, height_ratios=[2.6, 1.2, 1.5])
    for j, s in enumerate(results):
        comps = s["competitors"]
        ks = list(comps)
        x = np.arange(len(ks))
        labels = [
            f"{comps[k]['integrator']}\n"
            + comps[k]["medium"]
            .replace("gridvolume ", "grid ")
            .replace(" candidates=0", "\ncandidates=0")
            .replace(" naive", "\nnaive")
            for k in ks
        ]

        # seconds, render with voxelisation on top, and the ratios
        ax = fig.add_subplot(gs[0, j])
        rend = [comps[k]["render_seconds"] for k in ks]
        vox = [comps[k].get("voxelise_seconds", 0.0) for k in ks]
        ax.bar(x, rend, 0.62, color=[COLORS[k] for k in ks], label="render")
        ax.bar(x, vox, 0.62, bottom=rend, color="k", alpha=0.35, hatch="//", label="voxelise")
        for i, k in enumerate(ks):
            c = comps[k]
            lab = f"{c['render_seconds']:.3g} s\n{c['ratio_vs_grid128_render']:.2f}x g128"
            if k != VP_PM:
                lab += f"\n{c['speedup_vs_volpath_particlemap']:.2f}x faster\nthan vp-pm"
            if c["extrapolated"]:
                lab += f"\nextrapolated\nfrom {c['spp_rendered']} spp"
            ax.text(i, c["total_seconds"] * 1.12, lab, ha="center", va="bottom", fontsize=7)
        ax.axhline(
            comps[REF]["render_seconds"] * TARGET_VS_GRID,
            color="tab:green",
            ls=":",
            lw=1.2,
            label=f"target: {TARGET_VS_GRID:g}x volpath gridvolume-128 render",
        )
        ax.axhline(
            comps[VP_PM]["render_seconds"] / TARGET_VS_VOLPATH,
            color="tab:orange",
            ls=":",
            lw=1.2,
            label=f"target: volpath particlemap / {TARGET_VS_VOLPATH:g}",
        )
        ax.set_yscale("log")
        tot = [comps[k]["total_seconds"] for k in ks]
        ax.set_ylim(min(tot) / 3, max(tot) * 20)
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_ylabel(f"seconds (best of {args.repeats}; render at {s['spp']} spp)")
        st = s["same_tracker"]
        ax.set_title(
            f"{s['scene']} ({s['particles']:,} particles, majorant {s['majorant']:.3g})\n"
            f"same tracker: pmvolpath particlemap / grid-128 = {st['particlemap_over_grid128']:.2f}x",
            fontsize=10,
        )
        ax.grid(axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")

        # device memory of each medium (and pmvolpath's majorant grids on top)
        am = fig.add_subplot(gs[1, j])
        mb = [comps[k].get("device_bytes", 0) / 2**20 for k in ks]
        mg = [comps[k].get("majorant_grid_bytes", 0) / 2**20 for k in ks]
        am.bar(x, mb, 0.62, color=[COLORS[k] for k in ks], label="medium")
        am.bar(x, mg, 0.62, bottom=mb, color="k", alpha=0.5, label="pmvolpath majorant grid")
        g128 = s["memory_bytes"]["gridvolume_128"] / 2**20
        am.axhline(g128, color="tab:green", ls=":", lw=1.2, label="128^3 grid")
        for i in range(len(ks)):
            if mb[i] > 0:
                am.text(
                    i, (mb[i] + mg[i]) * 1.1, f"{mb[i]:.3g}\n{mb[i] / g128:.2f}x", ha="center", va="bottom", fontsize=7
                )
        am.set_yscale("log")
        pos = [v for v in mb if v > 0]
        am.set_ylim(min(pos) / 3, max(pos) * 8)
        am.set_xticks(x, labels, fontsize=6)
        am.set_ylabel("device MiB (gas medium)")
        ff = s.get("free_flight_lookup_share")
        am.set_title(
            "memory" + ("" if ff is None else f"; pmvolpath particlemap free-flight lookup share {ff:.3f}"), fontsize=9
        )
        am.grid(axis="y", which="both", alpha=0.3)
        am.legend(fontsize=7, loc="upper right")

        # the images
        ncol = (ncomp + 1) // 2
        sub = gs[2, j].subgridspec(2, ncol)
        for i, k in enumerate(ks):
            a = fig.add_subplot(sub[i // ncol, i % ncol])
            a.imshow(harness.srgb(s["_images"][k]), interpolation="nearest")
            a.set_xticks([])
            a.set_yticks([])
            ag = comps[k]["agreement_vs_gridvolume_128"]
            a.set_title(
                f"{labels[i].replace(chr(10), ' ')}\n{comps[k]['spp_rendered']} spp, rel RMSE {ag['rel_rmse']:.2f}",
                fontsize=6,
            )
    fig.suptitle(
        f"pm_medium render benchmark: pmvolpath and volpath, max_depth {args.max_depth}, "
        f"{args.res}x{args.res}, {args.spp} spp{'  [QUICK]' if args.quick else ''}\n"
        f"{harness.describe(info, chart=True)}\nkernel compilation excluded (warm-up renders "
        f"first); rel RMSE against volpath gridvolume 128^3 at the same seed",
        fontsize=11,
    )
    harness.save_figure(fig, path, dpi=100)


NOTES = [
    (
        "timed region: np.asarray(mi.render(scene, spp, integrator=...)); best of repeats, after a warm-up "
        "render at warmup_spp that compiles the kernels (first_render_seconds, compile_seconds = Dr.Jit "
        "codegen + backend time of that render; disk-cache hits make it small); pmvolpath competitors "
        "render a second warm-up (its first trace builds a particle map's majorant grid and differs "
        "from later ones); a timed render that still compiled a kernel is listed in "
        "discarded_compiling_runs and rendered again at once, the kept run is in render_runs; "
        "timed_render_cache_misses counts misses in kept runs and should be 0"
    ),
    (
        "competitors: integrator (volpath = Mitsuba's, pmvolpath = the package's local-majorant tracker) "
        "over medium; the keys 'particlemap', 'particlemap naive', 'gridvolume 64^3', 'gridvolume 128^3' "
        "and 'homogeneous' are volpath, as in the previous benchmark"
    ),
    (
        "device_bytes: what the gas medium holds on the device (particlemap: kd-tree + bound grid + "
        "candidate tables, split in device_bytes_breakdown; gridvolume: its float32 grid); "
        "majorant_grid_bytes: pmvolpath's majorant grids of the media it tracks; scene-level "
        "memory_bytes gathers them, memory_vs_grid128 divides by the 128^3 grid"
    ),
    (
        "total_seconds = render_seconds + voxelise_seconds (gridvolume only); scene_load_seconds "
        "(kd-tree / bound grid / tables / grid upload) is not in any total; pmvolpath rebuilds a "
        "gridvolume's majorant grid at every trace, so that is inside its render_seconds"
    ),
    (
        "extrapolated: rendered at spp_rendered, render_seconds = measured * spp / spp_rendered; its "
        "agreement numbers are for the lower-spp image"
    ),
    (
        "ratio_vs_grid128_render = render / render(volpath gridvolume 128^3); ratio_vs_grid128_total = "
        "total / total(volpath gridvolume 128^3); speedup_vs_volpath_particlemap = render(volpath "
        "particlemap) / render; speedup_vs_naive = total(naive) / total (with --naive)"
    ),
    (
        "same_tracker: pmvolpath over the particle map against pmvolpath over the grids, render only; "
        "particlemap_over_gridN > 1 means the grid is faster"
    ),
    (
        "lookup_counts (pmvolpath competitors; one untimed render at its spp, seed 2): free_flight = "
        "lanes in the free-flight tracking loop summed over its steps (loop_lanes) and lanes looking "
        "the density up at those steps (lookup_lanes), counted by passing a counter to "
        "tracking.sample_free_flight; integrator_stats = integrator.stats as pmvolpath itself counts "
        "it (up to commit 16d1188: the shadow rays' ratio tracking, since pmvolpath passes the counter "
        "to transmittance and None to sample_free_flight); share = lookup_lanes / loop_lanes; "
        "free_flight_lookup_share = the free_flight share"
    ),
    (
        "agreement vs volpath gridvolume 128^3 at the same seed: rel_mean_diff = (mean - mean_ref) / "
        "mean_ref, rmse over all pixels and channels, rel_rmse = rmse / mean_ref; noise_floor: the "
        "reference rendered with another seed. volpath competitors draw the same random numbers as "
        "the reference for most of each path, so their noise is partly shared with it and their "
        "rel_rmse can fall below the noise floor; pmvolpath draws its own, and within noise it reads "
        "near the noise floor (about sqrt(2) x one image's noise when both are equally noisy)"
    ),
    (
        "homogeneous: sigma_t = particlemap majorant everywhere in the gas's box, a timing floor only; "
        "its image is a different picture"
    ),
    (
        "loadavg_1min_after_runs: the 1-minute load average after each timed render (this benchmark "
        "alone gives about drjit_threads; more means other work shared the CPUs)"
    ),
    "voxelise_seconds: best of repeats after a warm-up voxelisation at 8^3 (voxelise_warmup_seconds)",
    (
        "steam_cup: scenes/steam_cup.xml with its own k2, scale and albedo (not --scale); the other "
        "media are the same XML with the particlemap element edited (candidates=0, lookup=naive, a "
        "homogeneous element) or voxelised by pm_medium.tools.voxelise.voxelize_scene"
    ),
]


def write_outputs(results, info, args, runtime, partial):
    """Write docs/bench_render.json and .png for the scenes done so far; return the targets."""
    tg = targets(results)
    clean = [{k: v for k, v in s.items() if not k.startswith("_")} for s in results]
    out = {
        "machine": info,
        "quick": args.quick,
        "command": harness.command_line(),
        "settings": {
            "res": args.res,
            "spp": args.spp,
            "max_depth": args.max_depth,
            "integrators": {
                VP: {"max_depth": args.max_depth},
                PMV: {"max_depth": args.max_depth, "majorant_factor": args.majorant_factor},
            },
            "competitors": {
                k: {"integrator": i, "medium": m}
                for k, (i, m) in COMPETITORS.items()
                if not (k == NAIVE and not args.naive)
            },
            "repeats": args.repeats,
            "warmup_spp": args.warmup_spp,
            "stats_spp": args.stats_spp,
            "naive": args.naive,
            "skip_naive": not args.naive,
            "naive_spp": args.naive_spp,
            "scale": args.scale,
            "albedo": ALBEDO,
            "env_radiance": ENV_RADIANCE,
            "sun_irradiance": SUN_IRRADIANCE,
            "sun_direction": SUN_DIRECTION,
            "reference": REF,
            "target_vs_grid128_render": TARGET_VS_GRID,
            "target_vs_volpath_particlemap": TARGET_VS_VOLPATH,
        },
        "runtime_seconds": runtime,
        "partial": partial,
        "scenes_requested": list(args.scenes),
        "notes": NOTES,
        "scenes": clean,
        "targets": tg,
    }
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
    ap.add_argument(
        "--warmup-spp",
        type=int,
        default=None,
        help="spp of the warm-up renders (default 4, or --spp if less). With a gaussian "
        "reconstruction filter (steam_cup) Mitsuba's kernel depends on the spp: 4 "
        "compiled the kernel 32 and 64 use, not the one of 1, 2 or odd counts",
    )
    ap.add_argument(
        "--naive", action="store_true", help="also render the naive particle map (volpath, lookup=naive; minutes)"
    )
    ap.add_argument(
        "--naive-spp",
        type=int,
        default=4,
        help="render the naive mode at this spp and scale its time to --spp (extrapolated; 0: at --spp)",
    )
    ap.add_argument(
        "--stats-spp",
        type=int,
        default=8,
        help="spp of the untimed render counting pmvolpath's tracking lookups (0: none)",
    )
    ap.add_argument("--majorant-factor", type=int, default=8, help="pmvolpath's majorant_factor")
    ap.add_argument(
        "--scale",
        type=float,
        default=35.0,
        help="particlemap scale (sigma_t = scale * rho) of the spiral and plume scenes",
    )
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    args = ap.parse_args(argv)
    args.res = args.res or (64 if args.quick else 256)
    args.spp = args.spp or (4 if args.quick else 64)
    args.warmup_spp = args.warmup_spp or min(4, args.spp)
    if not args.naive_spp or args.naive_spp >= args.spp:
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

    print(
        f"\n{harness.describe(info)}; {args.res}x{args.res}, {args.spp} spp, max_depth "
        f"{args.max_depth}, best of {args.repeats}{'  [QUICK]' if args.quick else ''}"
    )
    print(summary_table(results))
    print()
    harness.print_targets(tg)
    harness.finish(
        runtime,
        [args.out / "bench_render.json", args.out / "bench_render.png"],
        [f"{s['scene']}/{k}" for s in results for k, c in s["competitors"].items() if c["timed_render_cache_misses"]],
    )


if __name__ == "__main__":
    main()
