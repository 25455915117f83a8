#!/usr/bin/env python3
"""Benchmark the paper's time-step loop per frame: particle map rebuilt against gridvolume re-voxelised, and Dask.

A benchmark, not a test (issue 11, "Benchmark"). A rising, drifting plume (``pm_medium.dynamics``:
an emitter at its base keeping the count steady, buoyancy, drag, wind, curl noise, a 4 s
lifetime; started from particles spread along the plume as it would be) moves frame by frame,
and each frame is made two ways, side by side in one run, from the same particles:

1. ``particle map``: the step, the map's rebuild (the medium's update: kd-tree, bound grid and
   candidate tables; in place through ``mi.traverse(scene)["gas.positions"]`` +
   ``params.update()`` when the medium exposes ``positions``, else a new medium from the
   particles through ``mi.load_dict``, the same build, and the scene re-assembled around it,
   timed apart as ``scene``) and the render;
2. ``gridvolume R^3``: the same step, then what voxelising eq. 4 needs of the particles and no
   more (``voxel_source``: a kd-tree and a bound grid of R cells, no candidate tables; timed as
   ``grid_source``), then ``pm_medium.tools.voxelise.voxelise(source, R)``, the grid loaded as
   ``heterogeneous`` + ``gridvolume`` (``grid_medium_dict``) in the same null cube, and the
   render: what re-voxelising a texture-based gas costs per frame. R is the resolution that
   matches the particle map within noise, as the comparison tool says (issue 11): before the
   frames, ``pm-compare`` renders the case's first particles (the same scene as an XML file, the
   frame's size, spp and integrator; its reference at 4x the spp) with grids at
   ``--compare-resolutions`` (32 64 96 128) and R is the coarsest whose relMSE bias is below its
   noise at the frame's spp (the finest when none is). ``--grid-res R`` sets it instead. This
   grid's box follows the gas, and Mitsuba 3.9's ``gridvolume`` bakes its ``to_world`` into the
   render kernel, so each frame compiles one;
2b. ``gridvolume, fixed box``: what a Mitsuba user animating a grid would rather do, one box for
   the whole animation (the union of the timed frames' padded particle bounds, from a second run
   of the same seeded simulation, timed apart), voxels no larger than R's, the voxels updated in
   place each frame (``mi.traverse`` ``...sigma_t.data`` + ``params.update()``): its kernels
   compile once.

Both render the same scene (camera, floor, lights, the gas's null cube fixed to the simulation's
bounds) with the same integrator (``--integrator``, default ``pmvolpath``, ``--max-depth`` 8),
spp and seed. (Under Mitsuba's ``volpath`` each frame's new grid medium, in the box that follows
the gas, changes the media its symbolic call dispatches to, so every scene's render kernel, the
map's included, compiles again in every frame: the timings then hold compiles.) Cases: 100k
particles at ``--res`` (256) and ``--spp`` (16), 1M at ``--res-1m`` (128) and ``--spp-1m`` (4).
Timing: frame 0 is a warm-up (kernels compile; reported apart), then ``--frames`` (5) timed
frames, the three competitors' order rotated frame to frame; per-frame medians reported, and
Dr.Jit's kernel cache misses in timed renders (a rebuild that forced recompiles shows there).
Dr.Jit's kernel cache starts empty (``--kernel-cache fresh``, a temporary ``DRJIT_CACHE_DIR``):
with the user's cache, kernels compiled by earlier runs of the same seeded frames were read from
disk, and the grid following the gas looked as cheap as a fixed box. (The previous frame's grid
scene is dropped before the next one loads: alive, it compiled one more kernel on every side in
frame 1. Under ``pmvolpath`` no timed frame now compiles a map or fixed-box kernel.) Since the
share depends on what a frame costs, the last frame is rendered again at 4x the spp
(``frame_cost``: that render, the share it gives, and from the two spp the spp at which the
rebuild would be the target's 5%, render time taken as linear in spp). And since the benchmark's
frames are small, each case's last frame is rendered once more at a frame a user would render
(``--hd-frame``, default 1280x720 at 16 spp), by the map and by the fixed-box grid, each in a new
scene of that film around the frame's medium (a 1-spp warm-up, then a timed render that compiled
nothing): ``hd_frame``, the rebuild's measured share of the map's frame there and the grid's
frame over the map's (the frames' other costs are the timed frames' medians). The target is
still judged at the benchmark's frame; the full-size share stands beside it. The fixed-box grid
there has the benchmark frame's R unless ``--hd-compare`` asks ``pm-compare`` again, at the
full-size frame and spp with the last frame's particles: smaller pixels could show a bias that
the small frames hid, and then the grid of the full-size frame is the coarsest within noise
there, voxelised and timed (tree and bound grid, voxelise, in-place update; best of 2) apart.
It costs 6-8 min at 100k and 10-14 min at 1M here, so it is not on by default.

3. Dask: the same plume (100k; ``--dask-particles``) animated by ``pm_medium.tools.animate``
   (``pm-animate``'s loop, files and all) for ``--dask-frames`` frames at ``--dask-res`` and
   ``--dask-spp``, once in this process and once on a ``LocalCluster`` of 2 single-threaded
   worker processes (started before the clock; its start-up reported apart); the speed-up is
   the ratio of the two wall times. One untimed in-process frame first fills Dr.Jit's kernel
   cache on disk, which both runs then read.

4. What the rebuild buys (``--sweep-resolutions``, default 48 64 96 128 160): the 100k case's
   frame with the medium's ``majorant_resolution`` at each value and once without tables,
   in-place rebuild and render, best of 3: the rebuild's share against the frame's total. The
   same for the 1M case's frame (``--sweep-1m-resolutions``, default 64 96 128; it has no
   tables, so no setting without them).

5. The rebuild's parts (kd-tree, bound grid, candidate tables), built standalone from each
   case's last particles, best of 3; and the kd-tree build alone (``ParticleMap``: build and
   upload) against pykdtree and scipy's cKDTree at 1M and 10M of the plume's particles
   (``--tree-sizes``, default 100k, 1M and 10M) in paired rounds, as ``bench_tree`` times them
   (15 rounds up to 2M particles, 7 above; the target reads the median of the rounds' ratios).
   pykdtree's build of a case's particle count is the least any kd-tree rebuild costs here: its
   share of the case's frame (the target's detail) is the share's floor. The rebuild's two kNN
   passes (8 nearest at the bound grid's queried cell centres, 49 at the busy cells' for the
   tables) are timed against pykdtree's and cKDTree's answers to the same queries
   (``rebuild_queries``): the target's detail also gives the pykdtree passes' share.

Writes ``docs/bench_animate.json`` and ``docs/bench_animate.png``, prints a table and the
targets: the map's rebuild under 5% of the particle map's frame time at 100k and at 1M, the
rebuild at 1M under 1 s, and the tree build within 1.5x of pykdtree's. The chart's third panel
puts the rebuild's share against the frame's render time: the frames measured and the curve of
the case's rebuild, with the render from which the share is below 5%. ``--replot JSON`` draws
the chart of an earlier run's JSON again, measuring nothing.

Usage::

    python scripts/bench_animate.py [--quick] [--frames 3] [--grid-res R | --compare-resolutions 32 64 96 128]
                                    [--res 256] [--spp 16]
                                    [--res-1m 128] [--spp-1m 4] [--cases 100k 1M] [--no-dask]
                                    [--dask-frames 16] [--dask-res 128] [--dask-spp 8]
                                    [--kernel-cache fresh|shared] [--sweep-resolutions 48 64 96 128 160]
                                    [--sweep-1m-resolutions 64 96 128] [--hd-frame 1280x720x16|none]
                                    [--hd-compare]
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import bench_tree
import harness

DT = 1 / 24
LIFETIME = 4.0
BOUNDS = [[-1.2, 0.0, -1.0], [1.6, 3.0, 1.0]]
K2, SCALE, ALBEDO = 60.0, 12.0, 0.9
ENV, SUN_DIR, SUN = [0.1, 0.12, 0.16], [-0.6, -1.0, -0.4], [3.0, 2.9, 2.7]
TARGET_REBUILD_SHARE = 0.05
TARGET_REBUILD_1M = 1.0
SPP_FACTOR = 4  # the share measured again at this many times the spp (frame_cost)


# -- the gas ---------------------------------------------------------------------------------


def spp_text(spp: float) -> str:
    """The spp at which the rebuild's share would be the target, from a fit linear in spp; past
    1e5 (quick runs' tiny frames gave 3e10) the fit says no more than that."""
    if spp <= 0:  # (the render's fixed overhead alone takes the share below the target)
        return "any spp"
    return f"about {spp:.0f} spp" if spp <= 1e5 else "over 100000 spp (beyond the linear fit)"


def plume_settings(n: int, seed: int = 0) -> dict:
    """The benchmark's dynamics settings (a ``Dynamics.from_dict`` table) for about n particles."""
    rise = 0.55
    return {
        "seed": seed,
        "lifetime": LIFETIME,
        "drag": 2.0,
        "buoyancy": [0.0, 2 * rise, 0.0],
        "wind": [0.12, 0.0, 0.0],
        "bounds": BOUNDS,
        "emitters": [
            {
                "shape": "disk",
                "center": [0.0, 0.05, 0.0],
                "size": 0.12,
                "rate": n / LIFETIME,
                "velocity": [0.0, rise, 0.0],
                "jitter": 0.05,
            }
        ],
        "turbulence": {"amplitude": 0.25, "scale": 1.2, "modes": 8, "frequency": 0.15},
    }


def plume(n: int, seed: int = 0):
    """A ``Simulation`` of about n particles: spread along the plume as the dynamics would have
    them after a lifetime (so no pre-roll is needed), with uniform ages."""
    from pm_medium.dynamics import Simulation

    pos, age = plume_positions(n, seed)
    return Simulation(plume_settings(n, seed), initial=pos, initial_ages=age)


def plume_positions(n: int, seed: int = 0):
    """(positions (n, 3) float64, ages (n,)) of the plume as ``plume`` starts it."""
    rng = np.random.default_rng(seed + 1)
    age = rng.uniform(0.0, LIFETIME, n)
    r = 0.12 * np.sqrt(rng.uniform(0, 1, n)) + 0.09 * np.sqrt(age)
    phi = rng.uniform(0, 2 * math.pi, n)
    pos = np.stack([0.12 * age + r * np.cos(phi), 0.05 + 0.55 * age, r * np.sin(phi)], axis=1)
    pos += 0.02 * rng.standard_normal((n, 3))
    lo, hi = np.array(BOUNDS[0]) + 1e-3, np.array(BOUNDS[1]) - 1e-3
    return np.clip(pos, lo, hi), age


# -- scenes ----------------------------------------------------------------------------------


def scene_dict(medium, res: int, spp: int, integrator: dict, height: int | None = None) -> dict:
    """The benchmark's scene around ``medium``: a film ``res`` wide and ``height`` (None: ``res``) high."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    lo, hi = np.array(BOUNDS[0]), np.array(BOUNDS[1])
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective",
            "fov": 42.0,
            "to_world": T().look_at(origin=[float(c[0]), 1.7, 5.6], target=[float(c[0]), 1.35, 0.0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": int(res), "height": int(height or res), "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": ENV}},
        "sun": {"type": "directional", "direction": SUN_DIR, "irradiance": {"type": "rgb", "value": SUN}},
        "floor": {
            "type": "rectangle",
            "to_world": T().translate([0.0, -0.005, 0.0]).rotate([1, 0, 0], -90).scale(6.0),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.45}},
        },
        "gas": {
            "type": "cube",
            "to_world": T().translate(c.tolist()).scale(h.tolist()),
            "bsdf": {"type": "null"},
            "interior": medium,
        },
    }


def pm_medium_dict(positions, **params) -> dict:
    """The benchmark's ``particlemap`` dict; ``params``: further medium parameters (the sweep's)."""
    import mitsuba as mi

    d = {"type": "particlemap", "positions": mi.TensorXf(positions), "k2": K2, "scale": SCALE, "albedo": ALBEDO}
    return d | params


SCENE_XML = """<scene version="3.0.0">
    <default name="spp" value="8"/>
    <default name="res" value="128"/>
    <default name="height" value="$res"/>
    <integrator type="{integrator}"><integer name="max_depth" value="{max_depth}"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="42"/>
        <transform name="to_world"><lookat origin="{cx}, 1.7, 5.6" target="{cx}, 1.35, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$height"/>
            <rfilter type="box"/></film>
    </sensor>
    <medium type="particlemap" id="gas">
        <string name="filename" value="gas.npy"/>
        <float name="k2" value="{k2}"/><float name="scale" value="{scale}"/><float name="albedo" value="{albedo}"/>
    </medium>
    <shape type="cube">
        <transform name="to_world">
            <scale x="{hx}" y="{hy}" z="{hz}"/><translate x="{cx}" y="{cy}" z="{cz}"/>
        </transform>
        <bsdf type="null"/><ref name="interior" id="gas"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="6"/><rotate x="1" angle="-90"/><translate y="-0.005"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.45"/></bsdf>
    </shape>
    <emitter type="constant"><rgb name="radiance" value="{env}"/></emitter>
    <emitter type="directional">
        <vector name="direction" value="{sun_dir}"/><rgb name="irradiance" value="{sun}"/>
    </emitter>
</scene>
"""


def write_scene_xml(folder: Path, positions, integrator: str, max_depth: int) -> Path:
    lo, hi = np.array(BOUNDS[0]), np.array(BOUNDS[1])
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    np.save(folder / "gas.npy", np.asarray(positions, np.float32))
    xml = SCENE_XML.format(
        integrator=integrator,
        max_depth=max_depth,
        k2=K2,
        scale=SCALE,
        albedo=ALBEDO,
        cx=c[0],
        cy=c[1],
        cz=c[2],
        hx=h[0],
        hy=h[1],
        hz=h[2],
        env=", ".join(map(str, ENV)),
        sun_dir=", ".join(map(str, SUN_DIR)),
        sun=", ".join(map(str, SUN)),
    )
    path = folder / "plume.xml"
    path.write_text(xml)
    return path


# -- per-frame competitors -------------------------------------------------------------------


class ParticleMapFrames:
    """The particle map's frames: in place when the medium has ``positions``, else rebuilt."""

    def __init__(self, positions, res, spp, integrator, **params):
        import mitsuba as mi

        from pm_medium.tools import frames

        self.res, self.spp, self.integrator, self.params_ = res, spp, integrator, params
        self.medium = mi.load_dict(pm_medium_dict(positions, **params))
        self.scene = mi.load_dict(scene_dict(self.medium, res, spp, integrator))
        self.params = mi.traverse(self.scene)
        self.inplace = frames.positions_key(self.params, self.medium) is not None
        self.mode = "in place (mi.traverse positions)" if self.inplace else "rebuilt (mi.load_dict medium)"

    def rebuild(self, positions) -> tuple[float, float]:
        """(map rebuild seconds, scene assembly seconds)."""
        import drjit as dr
        import mitsuba as mi

        from pm_medium.tools import frames

        t0 = time.perf_counter()
        if self.inplace:
            frames.update_positions(self.scene, self.medium, positions, self.params)
            dr.sync_thread()
            return time.perf_counter() - t0, 0.0
        self.medium = None
        self.medium = mi.load_dict(pm_medium_dict(positions, **self.params_))
        dr.sync_thread()
        t1 = time.perf_counter()
        self.scene = mi.load_dict(scene_dict(self.medium, self.res, self.spp, self.integrator))
        return t1 - t0, time.perf_counter() - t1


class FixedBoxGrid:
    """The grid re-voxelised each frame into one box fixed for the whole animation, updated in
    place (``mi.traverse(scene)[...sigma_t.data]`` + ``params.update()``), as a Mitsuba user
    animating a grid would: Mitsuba 3.9's ``gridvolume`` bakes its ``to_world`` into the render
    kernel, so a box that follows the gas compiles a new kernel each frame, and a fixed one
    compiles once."""

    def __init__(self, density, bbox, resolution: int, res, spp, integrator):
        import mitsuba as mi

        from pm_medium.tools.voxelise import grid_medium_dict, voxelise

        self.bbox, self.resolution = bbox, int(resolution)
        grid, _, _ = voxelise(density, self.resolution, bbox=bbox)
        self.voxels = int(grid.size)
        self.scene = mi.load_dict(scene_dict(grid_medium_dict(grid, bbox, SCALE, albedo=ALBEDO), res, spp, integrator))
        self.params = mi.traverse(self.scene)
        keys = [k for k in self.params.keys() if k.endswith("sigma_t.data")]
        if len(keys) != 1:
            raise RuntimeError(f"expected one gridvolume 'sigma_t.data' in the scene, found {keys}")
        self.key = keys[0]

    def update(self, density) -> tuple[float, float]:
        """(voxelise seconds, in-place update seconds) for this frame's ``density``."""
        import drjit as dr
        import mitsuba as mi

        from pm_medium.tools.voxelise import voxelise

        t0 = time.perf_counter()
        grid, _, _ = voxelise(density, self.resolution, bbox=self.bbox)
        t1 = time.perf_counter()
        self.params[self.key] = mi.TensorXf(np.ascontiguousarray(grid)[..., None])
        self.params.update()
        dr.sync_thread()
        return t1 - t0, time.perf_counter() - t1


def voxel_source(positions, resolution: int):
    """What voxelising eq. 4 needs of the particles, and no more: the kd-tree and a bound grid
    of the voxels' own resolution (it gives the padded box and skips empty voxels), without
    candidate tables (a ``ParticleDensity``; same neighbours, k2 and w1 as the medium). Returns
    ``(density, seconds)``."""
    import drjit as dr

    from pm_medium.density import ParticleDensity
    from pm_medium.kdtree import ParticleMap

    t0 = time.perf_counter()
    d = ParticleDensity(ParticleMap(positions), 8, K2, 0.5, resolution=resolution, candidates=0)
    dr.sync_thread()
    return d, time.perf_counter() - t0


def animation_box(n: int, steps: int):
    """The tightest box fixed for the benchmark's frames: the union, over the ``steps`` frames a
    case renders, of the particles' bounds padded by eq. 4's negligible radius (as the bound
    grid pads them), from a second run of the same seeded simulation. Returns
    ``(mi.ScalarBoundingBox3f, seconds)``."""
    import mitsuba as mi

    from pm_medium.density.bound_grid import EPS
    from pm_medium.equations import negligible_radius

    t0 = time.perf_counter()
    sim = plume(n)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for _ in range(steps):
        sim.step(DT)
        pos = sim.state.positions_f32()
        lo, hi = np.minimum(lo, pos.min(axis=0)), np.maximum(hi, pos.max(axis=0))
    pad = negligible_radius(K2, EPS)
    box = mi.ScalarBoundingBox3f(mi.ScalarPoint3f(*(lo - pad)), mi.ScalarPoint3f(*(hi + pad)))
    return box, time.perf_counter() - t0


def fixed_resolution(grid_res: int, gas_box, fixed_box) -> int:
    """Cells along the fixed box's longest axis for voxels no larger than those of ``grid_res``
    cells along the gas's own box (the resolution that matched the map within noise)."""
    gas = float(np.max(np.asarray(gas_box.extents(), np.float64)))
    fixed = float(np.max(np.asarray(fixed_box.extents(), np.float64)))
    return int(math.ceil(grid_res * fixed / gas - 1e-9))


def matching_grid(positions, res: int, spp: int, args, height: int | None = None) -> dict:
    """The grid resolution that matches the particle map within noise on this frame (``res``
    wide, ``height`` high; None: square), by ``pm-compare``: the coarsest of
    ``args.compare_resolutions`` whose relMSE bias is below its noise at ``spp``, else the
    finest. Returns {"resolution", "within_noise", "grids": {resolution: relMSE value, noise,
    bias, below}, "seconds"}.

    It runs as the command line, in a process of its own, so that nothing of its scenes stays in
    this one: run in this one while the integrators still cached every medium they had traced,
    the late release of those media made every later frame recompile its render kernels.
    """
    from pm_medium.tools import compare

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        xml = write_scene_xml(Path(tmp), positions, args.integrator, args.max_depth)
        out = Path(tmp) / "compare"
        argv = [str(xml), "-o", str(out), "-m", args.variant, "-D", f"res={res}", "-D", f"spp={spp}"]
        argv += ["-D", f"height={height or res}"]
        argv += ["--spp", str(spp), "--resolutions", ",".join(map(str, args.compare_resolutions)), "-q"]
        run = subprocess.run([sys.executable, "-m", "pm_medium.tools.compare", *argv], capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"pm-compare {' '.join(argv)} exited with {run.returncode}:\n{run.stderr[-2000:]}")
        results = json.loads((out / "results.json").read_text())
    methods = results["methods"]
    grids = {}
    for c in results["configurations"]:
        if c["method"] != compare.PM and c["spp"] == spp:
            m = c["metrics"]["relmse"]
            grids[int(methods[c["method"]]["resolution_arg"])] = {
                "relmse": m["value"],
                "noise": m["noise"],
                "bias": m["bias"],
                "below": bool(c["bias_below_noise"]["relmse"]),
            }
    best = results["readings"]["coarsest_grid_within_noise"].get(str(spp))
    r = int(methods[best]["resolution_arg"]) if best else max(grids)
    return {"resolution": r, "within_noise": best is not None, "grids": grids, "seconds": time.perf_counter() - t0}


def parse_frame(text: str):
    """``WxHxSPP`` (e.g. ``1280x720x16``) as (width, height, spp); ``none``: None."""
    if text.lower() == "none":
        return None
    try:
        w, h, spp = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--hd-frame: expected WIDTHxHEIGHTxSPP (e.g. 1280x720x16) or none, got {text!r}") from None
    if min(w, h, spp) < 1:
        raise ValueError(f"--hd-frame: width, height and spp must be >= 1, got {text!r}")
    return w, h, spp


def only_medium(scene):
    """The one medium of the benchmark's ``scene`` (the gas's; ``pm_medium.media.scene_media``)."""
    from pm_medium.media import scene_media

    media = scene_media(scene)
    if len(media) != 1:
        raise RuntimeError(f"expected one medium in the scene, found {len(media)}")
    return media[0]


def hd_frame(media: dict, frame, outside_seconds: dict, integrator) -> dict:
    """The case's last frame rendered again at a full-size frame (``frame``: width, height, spp)
    by each of ``media`` (name -> the medium object of the frame), in a new scene of that film
    around the same medium: a 1-spp warm-up (compiles), then one timed render that compiled
    nothing (``harness.render_uncompiled``). ``outside_seconds``: name -> the frame's own median
    seconds outside the render (step, rebuild or voxelising). Returns the frame's size and, per
    medium, the render seconds, the frame's total and the render's kernel misses."""
    import mitsuba as mi

    w, h, spp = frame
    out = {"width": w, "height": h, "spp": spp}
    for who, medium in media.items():
        scene = mi.load_dict(scene_dict(medium, w, spp, integrator, height=h))
        harness.render(scene, 1, seed=0)
        secs, _, (_, _, misses, _), discarded = harness.render_uncompiled(scene, spp, seed=1)
        scene = None
        out[who] = {
            "render_seconds": secs,
            "frame_seconds": outside_seconds[who] + secs,
            "kernel_misses": misses,
            "discarded": discarded,
        }
    return out


def match_line(match: dict) -> str:
    """``matching_grid``'s answer in words: each grid's relMSE bias / noise, and its pick."""
    grids = ", ".join(f"{q}^3 {g['bias']:.2e} / {g['noise']:.2e}" for q, g in sorted(match["grids"].items()))
    verdict = " is the coarsest within noise" if match["within_noise"] else " (none within noise)"
    return f"relMSE bias / noise {grids}: {match['resolution']}^3{verdict}"


def hd_matched_grid(name, pos, grid_res, box, pm, frame, args, integrator, step_seconds):
    """``--hd-compare``: ``pm-compare`` at the full-size ``frame`` (width, height, spp) on the
    last frame's particles ``pos``; when it picks another R than the benchmark frame's
    ``grid_res``, a fixed-box grid of voxels no larger than its own, voxelised from ``pos``.
    Returns (the match, that grid, its frame's seconds outside the render: ``step_seconds`` +
    tree and bound grid + voxelise + in-place update, best of 2); the last two are None when
    the match is ``grid_res``: the benchmark frame's grid and its timed medians then stand."""
    w, h, spp = frame
    match = matching_grid(pos, w, spp, args, height=h)
    r = match["resolution"]
    print(f"  [{name}] pm-compare at {w}x{h}, {spp} spp ({match['seconds']:.0f} s): " + match_line(match), flush=True)
    if r == grid_res:
        return match, None, None
    # (The scene's film is never rendered: hd_frame puts the medium in a scene of its own.)
    grid = FixedBoxGrid(pm.medium.density, box, fixed_resolution(r, pm.medium.density.bbox, box), 1, 1, integrator)
    costs = []
    for _ in range(2):
        source, t_source = voxel_source(pos, r)
        costs.append(t_source + sum(grid.update(source)))
        source = None
    return match, grid, step_seconds + min(costs)


def bench_case(name, n, res, spp, args, integrator):
    import drjit as dr
    import mitsuba as mi

    from pm_medium.tools.voxelise import grid_medium_dict, voxelise

    t0 = time.perf_counter()
    sim = plume(n)
    t_init = time.perf_counter() - t0
    if args.grid_res is None:
        match = matching_grid(sim.state.positions_f32(), res, spp, args)
        grid_res = match["resolution"]
        print(f"\n[{name}] pm-compare ({match['seconds']:.0f} s) at {spp} spp: " + match_line(match), flush=True)
    else:
        match, grid_res = None, args.grid_res
    print(
        f"\n[{name}] {n} particles, {res}x{res}, {spp} spp, gridvolume {grid_res}^3, {args.frames} timed frames",
        flush=True,
    )
    pm = ParticleMapFrames(sim.state.positions_f32(), res, spp, integrator)
    # The fixed-box grid: voxels no larger than the matched grid's, in the box of all the frames.
    box, t_box = animation_box(n, args.frames + 1)
    fixed_res = fixed_resolution(grid_res, pm.medium.density.bbox, box)
    fixed_grid = FixedBoxGrid(pm.medium.density, box, fixed_res, res, spp, integrator)
    print(
        f"  fixed box ({', '.join(f'{v:.3f}' for v in box.min)}) - ({', '.join(f'{v:.3f}' for v in box.max)}), "
        f"the frames' union ({t_box:.1f} s to simulate apart): gridvolume {fixed_res} cells along its "
        f"longest axis, {fixed_grid.voxels:,} voxels",
        flush=True,
    )
    grid_scene = None
    rows = []
    competitors = ["pm", "grid", "fixed"]
    for f in range(args.frames + 1):
        row = {"frame": f, "particles": None}
        t0 = time.perf_counter()
        sim.step(DT)
        row["step"] = time.perf_counter() - t0
        pos = sim.state.positions_f32()
        row["particles"] = int(len(pos))
        row["rebuild"], row["scene"] = pm.rebuild(pos)
        # The grids: eq. 4 of this frame's particles at the cell centres, from a tree and a
        # coarse bound grid of their own (not the map's tables), as a new heterogeneous medium
        # in the box of this frame's gas (it follows the gas) ...
        source, row["grid_source"] = voxel_source(pos, grid_res)
        t0 = time.perf_counter()
        grid, bbox, _ = voxelise(source, grid_res)
        row["voxelise"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        # The previous frame's grid scene goes first, as an animating user's would: alive while
        # the next one loads, its medium would take a new instance ID, and every scene's render
        # kernel (a dispatch over the live media) would compile once more.
        grid_scene = scenes = None
        grid_scene = mi.load_dict(scene_dict(grid_medium_dict(grid, bbox, SCALE, albedo=ALBEDO), res, spp, integrator))
        dr.sync_thread()
        row["grid_load"] = time.perf_counter() - t0
        row["voxels"] = int(grid.size)
        # ... and in the fixed box, its voxels updated in place.
        row["voxelise_fixed"], row["fixed_update"] = fixed_grid.update(source)
        source = None
        scenes = {"pm": pm.scene, "grid": grid_scene, "fixed": fixed_grid.scene}
        for who in competitors[f % 3 :] + competitors[: f % 3]:  # order rotated frame to frame
            secs, img, (comp, kernels, misses, _) = harness.render(scenes[who], spp, seed=f)
            row[f"render_{who}"] = secs
            row[f"compile_{who}"] = comp
            row[f"misses_{who}"] = misses
            row[f"mean_{who}"] = float(img[..., :3].mean())
        row["pm_total"] = row["step"] + row["rebuild"] + row["scene"] + row["render_pm"]
        row["grid_total"] = row["step"] + row["grid_source"] + row["voxelise"] + row["grid_load"] + row["render_grid"]
        row["fixed_total"] = (
            row["step"] + row["grid_source"] + row["voxelise_fixed"] + row["fixed_update"] + row["render_fixed"]
        )
        rows.append(row)
        tag = "warm-up" if f == 0 else "timed"
        print(
            f"  frame {f} ({tag}): {row['particles']} particles; step {row['step']:.3f} s, map "
            f"rebuild {row['rebuild']:.3f} s, render {row['render_pm']:.2f} s | grids' tree and bound grid "
            f"{row['grid_source']:.3f} s; following the gas: voxelise {row['voxelise']:.2f} s, load "
            f"{row['grid_load']:.3f} s, render {row['render_grid']:.2f} s | fixed box: voxelise "
            f"{row['voxelise_fixed']:.2f} s, update {row['fixed_update']:.3f} s, render "
            f"{row['render_fixed']:.2f} s; kernel misses (compile s) "
            + ", ".join(f"{w} {row[f'misses_{w}']} ({row[f'compile_{w}']:.2f})" for w in competitors),
            flush=True,
        )
    pmap, grid = standalone_map(pos)
    parts = rebuild_parts(pos, pmap, grid)
    print("  " + parts_line(parts), flush=True)
    queries = rebuild_queries(pos, pmap, grid)
    del pmap, grid
    print("  " + queries_line(queries), flush=True)
    timed = rows[1:]
    # The share depends on the frame's cost: the last frame again at SPP_FACTOR x the spp (a
    # warm-up, then timed) gives render time as overhead + per-spp cost, and so the spp at which
    # the rebuild would be the target share of this frame.
    big = SPP_FACTOR * spp
    harness.render(pm.scene, big, seed=0)
    t_big, _, (_, _, miss_big, _) = harness.render(pm.scene, big, seed=1)
    med = {
        k: statistics.median(r[k] for r in timed)
        for k in (
            "step",
            "rebuild",
            "scene",
            "render_pm",
            "grid_source",
            "voxelise",
            "grid_load",
            "render_grid",
            "voxelise_fixed",
            "fixed_update",
            "render_fixed",
            "pm_total",
            "grid_total",
            "fixed_total",
        )
    }
    per_spp = max(t_big - med["render_pm"], 1e-9) / (big - spp)
    overhead = med["render_pm"] - spp * per_spp
    fixed = med["step"] + med["rebuild"] + med["scene"]
    need = med["rebuild"] / TARGET_REBUILD_SHARE - fixed  # render seconds at the target share
    frame_cost = {
        "spp": big,
        "render_seconds": t_big,
        "kernel_misses": miss_big,
        "rebuild_share": med["rebuild"] / (fixed + t_big),
        "render_seconds_per_spp": per_spp,
        "render_overhead_seconds": overhead,
        "spp_for_target_share": (need - overhead) / per_spp,
    }
    print(
        f"  at {big} spp the render takes {t_big:.2f} s and the rebuild is "
        f"{100 * frame_cost['rebuild_share']:.1f}% of the frame; it would be "
        f"{100 * TARGET_REBUILD_SHARE:.0f}% at {spp_text(frame_cost['spp_for_target_share'])} "
        f"({res}x{res}; linear in spp, from {spp} and {big})",
        flush=True,
    )
    hd = None
    if args.hd_frame:
        # What the share is at a frame a user would render: the map and the fixed-box grid (the
        # grid's best) at that size, each with its own frame's costs outside the render.
        hd_grid, hd_grid_outside, hd_match = fixed_grid, med["fixed_total"] - med["render_fixed"], None
        if args.hd_compare:
            hd_match, grid, outside = hd_matched_grid(
                name, pos, grid_res, box, pm, args.hd_frame, args, integrator, med["step"]
            )
            if grid is not None:
                hd_grid, hd_grid_outside = grid, outside
        hd = hd_frame(
            {"pm": pm.medium, "fixed": only_medium(hd_grid.scene)},
            args.hd_frame,
            {"pm": fixed, "fixed": hd_grid_outside},
            integrator,
        )
        hd["grid_match"] = hd_match
        hd["fixed_resolution"] = hd_grid.resolution
        hd["rebuild_share"] = med["rebuild"] / hd["pm"]["frame_seconds"]
        hd["fixed_over_pm"] = hd["fixed"]["frame_seconds"] / hd["pm"]["frame_seconds"]
        print(
            f"  at {hd['width']}x{hd['height']}, {hd['spp']} spp: the map's render {hd['pm']['render_seconds']:.1f} s, "
            f"the rebuild {100 * hd['rebuild_share']:.1f}% of its frame; the fixed-box grid's frame "
            f"({hd_grid.resolution} cells) {hd['fixed_over_pm']:.2f}x the map's",
            flush=True,
        )
    return {
        "case": name,
        "particles": n,
        "frame_cost": frame_cost,
        "hd_frame": hd,
        "compile_seconds_median": {w: statistics.median(r[f"compile_{w}"] for r in timed) for w in competitors},
        "res": res,
        "spp": spp,
        "grid_res": grid_res,
        "grid_res_choice": match,
        "fixed_box": {
            "min": [float(v) for v in box.min],
            "max": [float(v) for v in box.max],
            "resolution": fixed_res,
            "voxels": fixed_grid.voxels,
            "simulate_seconds": t_box,
        },
        "update": pm.mode,
        "init_seconds": t_init,
        "frames": rows,
        "median": med,
        "rebuild_parts": parts,
        "rebuild_queries": queries,
        "rebuild_share": med["rebuild"] / med["pm_total"],
        "grid_over_pm": med["grid_total"] / med["pm_total"],
        "fixed_over_pm": med["fixed_total"] / med["pm_total"],
        "timed_kernel_misses": {w: sum(r[f"misses_{w}"] for r in timed) for w in competitors},
    }


def sweep_settings(resolutions, without_tables: bool = True) -> list[dict]:
    """The sweep's medium settings: each ``majorant_resolution``, then (``without_tables``) the
    default's without tables (``candidates`` 0)."""
    return [{"majorant_resolution": int(r)} for r in resolutions] + ([{"candidates": 0}] if without_tables else [])


def setting_label(params: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in params.items()) or "default"


def bench_sweep(n, res, spp, settings, integrator, updates: int = 3) -> dict:
    """What the rebuild buys: for each medium setting, the in-place rebuild and the render of a
    case's frame (best of ``updates`` after a warm-up; the same seeded frames for each), and
    the rebuild's share of the two. A coarser bound grid, or no tables, rebuilds faster and
    renders slower; the default (bound grid of ``default_resolution`` cells, tables) is not
    chosen for this benchmark and is in the sweep as it is."""
    from pm_medium.density import default_resolution

    print(
        f"\n[sweep] {n} particles, {res}x{res}, {spp} spp: the map's settings, rebuild against render "
        f"(default bound grid {default_resolution(n)} cells)",
        flush=True,
    )
    rows = []
    for params in tqdm(settings, desc="sweep", unit="setting", leave=False):
        sim = plume(n)
        sim.step(DT)
        pm = ParticleMapFrames(sim.state.positions_f32(), res, spp, integrator, **params)
        harness.render(pm.scene, spp, seed=0)  # warm-up: kernels compile
        rebuild, render, misses = math.inf, math.inf, 0
        for f in range(updates):
            sim.step(DT)
            rebuild = min(rebuild, pm.rebuild(sim.state.positions_f32())[0])
            secs, _, (_, _, miss, _) = harness.render(pm.scene, spp, seed=f + 1)
            render, misses = min(render, secs), misses + miss
        d = pm.medium.density
        row = {
            "params": params,
            "bound_grid_res_xyz": [int(v) for v in d.res],
            "table_cells": int(d.table_cells),
            "medium_bytes": int(pm.medium.nbytes),
            "rebuild": rebuild,
            "render": render,
            "frame": rebuild + render,
            "rebuild_share": rebuild / (rebuild + render),
            "kernel_misses": misses,
        }
        rows.append(row)
        print(
            f"  {setting_label(params):<28} rebuild {rebuild:.3f} s, render {render:.2f} s, both "
            f"{row['frame']:.2f} s, share {100 * row['rebuild_share']:.1f}%"
            + ("" if row["table_cells"] else " (no tables)"),
            flush=True,
        )
        pm = None
    best = min(rows, key=lambda r: r["frame"])
    return {"particles": n, "res": res, "spp": spp, "updates": updates, "rows": rows, "fastest": best["params"]}


def standalone_map(positions):
    """(``ParticleMap``, ``BoundGrid``) of ``positions`` as the medium builds them (8 neighbours,
    the benchmark's k2, w1 = 0.5), for ``rebuild_parts`` and ``rebuild_queries``."""
    from pm_medium.density import BoundGrid
    from pm_medium.kdtree import ParticleMap

    pmap = ParticleMap(positions)
    return pmap, BoundGrid(pmap, 8, K2, 0.5)


def rebuild_parts(positions, pmap, grid, repeats: int = 3) -> dict:
    """Seconds (best of ``repeats``) of the rebuild's parts, built standalone from ``positions``
    as the medium builds them: the kd-tree (with upload), the bound grid, the candidate tables
    (including the sample that decides whether to build them) and their count. ``pmap``,
    ``grid``: ``standalone_map`` of ``positions``, the ones the grid and tables are built on."""
    from pm_medium.density import BoundGrid, CandidateTable, default_candidates
    from pm_medium.kdtree import ParticleMap

    best, res = harness.best_of(
        {
            "tree": harness.synced(lambda: ParticleMap(positions)),
            "bound grid": harness.synced(lambda: BoundGrid(pmap, 8, K2, 0.5)),
            "tables": harness.synced(lambda: CandidateTable.build(pmap, grid, 8, default_candidates(8))),
        },
        repeats,
    )
    table = res["tables"]
    return best | {"table cells": table.cells if table else 0}


def rebuild_queries(positions, pmap, grid, repeats: int = 3) -> dict:
    """Seconds (best of ``repeats``) of the rebuild's two kNN passes, ours against pykdtree and
    scipy's cKDTree (all cores) asked the same: 8 nearest at the centres of the bound grid's
    queried cells within its query reach, and K + 1 = 49 nearest at the centres of the busy
    cells (those that get a table) within the tables' largest reach (ours reach each cell's
    own). Their trees are built before the clock; the points are the same float32 centres.
    ``pmap``, ``grid``: ``standalone_map`` of ``positions``."""
    import drjit as dr
    import mitsuba as mi
    from pykdtree.kdtree import KDTree
    from scipy.spatial import cKDTree

    from pm_medium._gather import hardware_gathers
    from pm_medium._memory import aligned_array
    from pm_medium.density import default_candidates
    from pm_medium.density.candidates import _reach, busy_cells, centre_keys

    K = default_candidates(8)
    near = aligned_array(mi.UInt32, grid.queried_cells(pmap))
    busy = busy_cells(grid)
    pts, pts_busy = grid.centre_points(near), grid.centre_points(aligned_array(mi.UInt32, busy.astype(np.uint32)))
    dr.eval(pts, pts_busy)
    host = [np.stack([np.asarray(c) for c in p], 1) for p in (pts, pts_busy)]
    reach8 = grid.query_reach
    reach49 = float(_reach(grid, busy).max())  # the tables' walks' own reach
    far = dr.opaque(mi.Float, reach8)

    def ours_8nn():
        with hardware_gathers():  # as the build runs it
            return dr.eval(*pmap.knn(pts, 8, max_radius=far))

    kd, ck = KDTree(positions), cKDTree(positions)
    best, _ = harness.best_of(
        {
            "ours 8-NN": harness.synced(ours_8nn),
            "pykdtree 8-NN": lambda: kd.query(host[0], k=8, distance_upper_bound=reach8),
            "cKDTree 8-NN": lambda: ck.query(host[0], k=8, distance_upper_bound=reach8, workers=-1),
            "ours 49-NN": harness.synced(lambda: centre_keys(pmap, grid, busy, K)),
            "pykdtree 49-NN": lambda: kd.query(host[1], k=K + 1, distance_upper_bound=reach49),
            "cKDTree 49-NN": lambda: ck.query(host[1], k=K + 1, distance_upper_bound=reach49, workers=-1),
        },
        repeats,
    )
    return best | {"queried cells": int(dr.width(near)), "busy cells": len(busy)}


def queries_line(q: dict) -> str:
    """One line of ``rebuild_queries``' figures."""
    parts = []
    for k, cells in (("8-NN", "queried cells"), ("49-NN", "busy cells")):
        o = q[f"ours {k}"]
        parts.append(
            f"{k} at {q[cells]:,} cells: ours {o:.3f} s, pykdtree {q[f'pykdtree {k}']:.3f} s "
            f"({q[f'pykdtree {k}'] / o:.2f}x ours), cKDTree {q[f'cKDTree {k}']:.3f} s ({q[f'cKDTree {k}'] / o:.2f}x)"
        )
    return "rebuild's queries, best of 3: " + "; ".join(parts)


def parts_line(p: dict) -> str:
    """One line of ``rebuild_parts``' figures."""
    return (
        f"rebuild parts, standalone best of 3: tree {p['tree']:.3f} s, bound grid {p['bound grid']:.3f} s, "
        f"tables {p['tables']:.3f} s ({p['table cells']} cells with a table)"
    )


# -- Dask ------------------------------------------------------------------------------------


def bench_dask(args):
    import logging

    from dask.distributed import Client, LocalCluster

    from pm_medium.tools import animate

    n, frames = args.dask_particles, args.dask_frames
    print(
        f"\n[dask] {n} particles, {frames} frames at {args.dask_res}x{args.dask_res}, "
        f"{args.dask_spp} spp: one process against a 2-worker LocalCluster",
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="bench_animate_") as tmp:
        tmp = Path(tmp)
        sim = plume(n)
        xml = write_scene_xml(tmp, sim.state.positions_f32(), args.integrator, args.max_depth)
        sim_file = tmp / "sim.json"
        sim_file.write_text(json.dumps({**plume_settings(n), "initial_ages": "uniform"}))
        kw = {
            "defines": {"res": str(args.dask_res), "spp": str(args.dask_spp)},
            "sim": sim_file,
            "variant": args.variant,
            "progress": False,
            "preview": False,
        }
        animate.animate(xml, tmp / "warmup", 1, DT, workers=0, **kw)  # fills the kernel cache
        t0 = time.perf_counter()
        r_local = animate.animate(xml, tmp / "local", frames, DT, workers=0, **kw)
        t_local = time.perf_counter() - t0
        t0 = time.perf_counter()
        cluster = LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.WARNING
        )
        client = Client(cluster)
        t_start = time.perf_counter() - t0
        try:
            t0 = time.perf_counter()
            r_dask = animate.animate(xml, tmp / "dask", frames, DT, client=client, **kw)
            t_dask = time.perf_counter() - t0
        finally:
            client.close()
            cluster.close()
        same = all(np.array_equal(_exr(tmp / "local", f), _exr(tmp / "dask", f)) for f in range(frames))
        steady = {"local": _steady(tmp / "local", 1), "dask": _steady(tmp / "dask", 2)}
    print(
        f"  one process {t_local:.1f} s ({t_local / frames:.2f} s/frame), 2 workers {t_dask:.1f} s "
        f"({t_dask / frames:.2f} s/frame; cluster start {t_start:.1f} s apart): speed-up "
        f"{t_local / t_dask:.2f}x; once warm {steady['local']:.2f} against "
        f"{steady['dask']:.2f} s/frame: {steady['local'] / steady['dask']:.2f}x; frames identical: "
        f"{same}",
        flush=True,
    )
    return {
        "particles": n,
        "frames": frames,
        "res": args.dask_res,
        "spp": args.dask_spp,
        "update": r_local.mode,
        "local_seconds": t_local,
        "dask_seconds": t_dask,
        "cluster_start_seconds": t_start,
        "speedup": t_local / t_dask,
        "identical_frames": same,
        "steady_seconds_per_frame": steady,
        "steady_speedup": steady["local"] / steady["dask"],
        "local_frame_timings": r_local.timings,
        "dask_frame_timings": r_dask.timings,
    }


def _steady(folder: Path, workers: int) -> float:
    """Seconds per frame once each of ``workers`` renderers delivered its first frame (from
    frames.log's write times): the throughput with the scene loaded and its kernels compiled."""
    t = sorted(json.loads(line)["written"] for line in (folder / "frames.log").read_text().splitlines())
    w = min(workers, len(t) - 1)
    return (t[-1] - t[w - 1]) / max(1, len(t) - w)


def _exr(folder: Path, f: int):
    from pm_medium.tools.exr import read_exr

    return read_exr(folder / f"frame_{f:05d}.exr")[0]


# -- report ----------------------------------------------------------------------------------


def targets(cases, trees=()):
    out = []
    # pykdtree's build of a case's particle count, where timed: the least a rebuild of any
    # kd-tree costs on this CPU, so the floor of the rebuild's share of that case's frame.
    floor = {t["particles"]: t["seconds"]["pykdtree"] for t in trees if "pykdtree" in t["seconds"]}
    out += bench_tree.targets(trees)
    for c in cases:
        share = c["rebuild_share"]
        pk = floor.get(c["particles"])
        pk_note = "" if pk is None else f"; pykdtree's build alone {100 * pk / c['median']['pm_total']:.1f}%"
        q = c.get("rebuild_queries")
        if q:  # the same rebuild's kNN passes in pykdtree (the 49-NN where this case builds tables)
            pq = q["pykdtree 8-NN"] + (q["pykdtree 49-NN"] if c["rebuild_parts"]["table cells"] else 0.0)
            pk_note += f"; pykdtree's kNN passes of this rebuild {100 * pq / c['median']['pm_total']:.1f}%"
        hd = c.get("hd_frame")
        if hd:
            pk_note += f"; {100 * hd['rebuild_share']:.1f}% at {hd['width']}x{hd['height']}, {hd['spp']} spp"
        out.append(
            harness.target(
                "map rebuild under 5% of the frame",
                share < TARGET_REBUILD_SHARE,
                f"{100 * share:.1f}% ({c['median']['rebuild']:.3f} s of {c['median']['pm_total']:.2f} s; "
                f"{100 * c['frame_cost']['rebuild_share']:.1f}% at {c['frame_cost']['spp']} spp, the "
                f"target at {spp_text(c['frame_cost']['spp_for_target_share'])}{pk_note})",
                scene=c["case"],
                value=share,
            )
        )
        if c["particles"] >= 1_000_000:
            r = c["median"]["rebuild"]
            out.append(
                harness.target(
                    "map rebuild at 1M under 1 s", r < TARGET_REBUILD_1M, f"{r:.3f} s", scene=c["case"], value=r
                )
            )
    return out


def sweep_table(sweep) -> str:
    """The sweep's rows as a table."""
    cols = [("setting", -28), ("bound grid", -12), ("tables", 8), ("MiB", 6), ("rebuild", 8), ("render", 7)]
    cols += [("both", 6), ("share %", 8)]
    rows = [
        [
            setting_label(r["params"]),
            "x".join(map(str, r["bound_grid_res_xyz"])),
            str(r["table_cells"]),
            f"{r['medium_bytes'] / 2**20:.1f}",
            f"{r['rebuild']:.3f}",
            f"{r['render']:.2f}",
            f"{r['frame']:.2f}",
            f"{100 * r['rebuild_share']:.1f}",
        ]
        for r in sweep["rows"]
    ]
    return (
        f"sweep, {sweep['particles']:,} particles at {sweep['res']}x{sweep['res']}, {sweep['spp']} spp "
        f"(best of {sweep['updates']} in-place updates and renders; tables: cells with one):\n"
        + harness.table(cols, rows)
        + f"\nshortest rebuild + render: {setting_label(sweep['fastest'])}"
    )


def summary(cases, dask, trees=(), sweeps=()):
    cols = [
        ("case", -6),
        ("particles", 9),
        ("update", -10),
        ("step", 7),
        ("rebuild", 8),
        ("render", 7),
        ("PM frame", 9),
        ("grid tree", 9),
        ("voxelise", 9),
        ("grid load", 9),
        ("render", 7),
        ("grid frame", 10),
        ("grid/PM", 8),
        ("fixed frame", 11),
        ("fixed/PM", 8),
        ("rebuild %", 9),
    ]
    rows = []
    for c in cases:
        m = c["median"]
        rows.append(
            [
                c["case"],
                str(c["particles"]),
                "in place" if "in place" in c["update"] else "rebuilt",
                f"{m['step']:.3f}",
                f"{m['rebuild'] + m['scene']:.3f}",
                f"{m['render_pm']:.2f}",
                f"{m['pm_total']:.2f}",
                f"{m['grid_source']:.3f}",
                f"{m['voxelise']:.2f}",
                f"{m['grid_load']:.3f}",
                f"{m['render_grid']:.2f}",
                f"{m['grid_total']:.2f}",
                f"{c['grid_over_pm']:.2f}x",
                f"{m['fixed_total']:.2f}",
                f"{c['fixed_over_pm']:.2f}x",
                f"{100 * c['rebuild_share']:.1f}",
            ]
        )
    text = harness.table(cols, rows) + (
        "\n(seconds, median per timed frame; the grids' frames include the step and what voxelising needs: "
        "a tree and a bound grid of the voxels' resolution, no tables (grid tree); grid: a box following "
        "the gas, loaded anew; fixed: one box for all frames, updated in place)"
    )
    for c in cases:
        fb, k = c["fixed_box"], c["timed_kernel_misses"]
        text += (
            f"\n[{c['case']}] grid {c['grid_res']}^3 following the gas, fixed box {fb['resolution']} cells "
            f"({fb['voxels']:,} voxels); kernel misses in timed renders: map {k['pm']}, grid {k['grid']}, "
            f"fixed {k['fixed']}"
        )
        text += f"\n[{c['case']}] " + parts_line(c["rebuild_parts"])
        if "rebuild_queries" in c:
            text += f"\n[{c['case']}] " + queries_line(c["rebuild_queries"])
    for t in trees:
        text += "\ntree build, " + bench_tree.line(t)
    if dask:
        text += (
            f"\nDask: {dask['frames']} frames of {dask['particles']} particles, one process "
            f"{dask['local_seconds']:.1f} s, 2-worker LocalCluster {dask['dask_seconds']:.1f} s: "
            f"{dask['speedup']:.2f}x (cluster start {dask['cluster_start_seconds']:.1f} s apart); once each "
            f"renderer is warm {dask['steady_speedup']:.2f}x"
        )
    for sweep in sweeps:
        text += "\n" + sweep_table(sweep)
    return text


def grid_stack(m: dict, voxelise: str, load: str, render: str) -> list:
    """A grid competitor's bar: the step, its tree and coarse bounds, then the medians named."""
    parts = [("step", "step"), ("tree + coarse bounds", "grid_source"), ("voxelise", voxelise)]
    return [(label, m[key]) for label, key in parts + [("grid load", load), ("render", render)]]


def share_panel(ax, cases):
    """The rebuild's share of the frame against what the frame's render costs, per case: the
    frames measured (the benchmark's, at 4x its spp, at the full-size frame) and the curve
    rebuild / (step + rebuild + render) of the case's median step and rebuild, which do not
    depend on the frame, with the target's 5%: a frame whose render costs more than where a
    curve crosses it meets the target."""
    tones = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    pct = 100 * TARGET_REBUILD_SHARE
    for c, tone in zip(cases, tones):
        m = c["median"]
        fixed = m["step"] + m["rebuild"] + m["scene"]
        points = [(m["render_pm"], c["rebuild_share"], f"{c['res']}^2, {c['spp']} spp")]
        fc = c.get("frame_cost")
        if fc:
            points.append((fc["render_seconds"], fc["rebuild_share"], f"{c['res']}^2, {fc['spp']} spp"))
        hd = c.get("hd_frame")
        if hd:
            points.append(
                (hd["pm"]["render_seconds"], hd["rebuild_share"], f"{hd['width']}x{hd['height']}, {hd['spp']} spp")
            )
        xs = [p[0] for p in points]
        ax.scatter(xs, [100 * p[1] for p in points], color=tone, zorder=3, label=f"{c['case']}: measured")
        for x, y, text in points:
            ax.annotate(text, (x, 100 * y), textcoords="offset points", xytext=(4, 4), fontsize=6, color=tone)
        r = np.geomspace(0.5 * min(xs), 4 * max(xs), 64)
        ax.plot(r, 100 * m["rebuild"] / (fixed + r), color=tone, lw=1, alpha=0.7, label=f"{c['case']}: its rebuild")
        cross = m["rebuild"] / TARGET_REBUILD_SHARE - fixed  # the render at which the share is the target
        ax.axvline(cross, color=tone, ls=":", lw=0.8)
        ax.text(
            cross,
            0.02,
            f" {c['case']}: {pct:g}% from a {cross:.1f} s render",
            rotation=90,
            fontsize=6,
            color=tone,
            va="bottom",
            transform=ax.get_xaxis_transform(),
        )
    ax.axhline(pct, color="black", ls="--", lw=0.8, label=f"target: {pct:g}%")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(0.3, 100)
    ax.set_xlabel("render seconds of the frame", fontsize=8)
    ax.set_ylabel("rebuild, % of step + rebuild + render")
    ax.set_title("the rebuild's share against the frame's size", fontsize=9)
    ax.legend(fontsize=6, loc="upper right")


def plot(cases, dask, info, path: Path, trees=(), sweeps=()):
    plt = harness.pyplot()
    shares = [c for c in cases if c.get("frame_cost") or c.get("hd_frame")]
    panels = len(cases) + (1 if shares else 0) + (1 if dask else 0) + (1 if trees else 0) + len(sweeps)
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 4.2), squeeze=False)
    colours = {
        "step": "#999999",
        "rebuild": "#1f77b4",
        "scene": "#aec7e8",
        "render": "#2ca02c",
        "tree + coarse bounds": "#9467bd",
        "voxelise": "#d62728",
        "grid load": "#ff9896",
    }
    for ax, c in zip(axes[0], cases):
        m = c["median"]
        stacks = {
            "particle map": [
                ("step", m["step"]),
                ("rebuild", m["rebuild"]),
                ("scene", m["scene"]),
                ("render", m["render_pm"]),
            ],
            f"grid {c['grid_res']}^3\nfollowing": grid_stack(m, "voxelise", "grid_load", "render_grid"),
            f"grid {c['fixed_box']['resolution']}\nfixed box": grid_stack(
                m, "voxelise_fixed", "fixed_update", "render_fixed"
            ),
        }
        seen = set()
        for x, parts in enumerate(stacks.values()):
            bottom = 0.0
            for part, v in parts:
                ax.bar(x, v, 0.6, bottom=bottom, color=colours[part], label=None if part in seen else part)
                seen.add(part)
                bottom += v
            ax.text(x, bottom, f"{bottom:.2f} s", ha="center", va="bottom", fontsize=8)
        ax.set_xticks(range(len(stacks)), list(stacks), fontsize=8)
        ax.set_ylabel("seconds per frame (median)")
        ax.set_title(f"{c['case']}: {c['particles']:,} particles, {c['res']}^2, {c['spp']} spp", fontsize=9)
        # Head room for the legend above the bars (it hid the grid's total).
        top = max(sum(v for _, v in parts) for parts in stacks.values())
        ax.set_ylim(0, 1.45 * top)
        ax.legend(fontsize=7, ncol=3, loc="upper center")
    if shares:
        share_panel(axes[0][len(cases)], shares)
    first = len(cases) + (1 if shares else 0)  # the Dask and tree panels, if any, come after
    if dask:
        ax = axes[0][first]
        vals = [dask["local_seconds"] / dask["frames"], dask["dask_seconds"] / dask["frames"]]
        bars = ax.bar([0, 1], vals, 0.6, color=["#7f7f7f", "#9467bd"])
        ax.bar_label(bars, labels=[f"{v:.2f} s" for v in vals], fontsize=8)
        ax.set_xticks([0, 1], ["one process", "2 Dask workers"])
        ax.set_ylabel("seconds per frame (wall)")
        ax.set_title(f"pm-animate, {dask['particles']:,} particles: {dask['speedup']:.2f}x", fontsize=9)
    if trees:
        ax = axes[0][first + (1 if dask else 0)]
        names = list(trees[0]["seconds"])
        tones = {"ours": "#1f77b4", "pykdtree": "#ff7f0e", "cKDTree": "#7f7f7f"}
        series = [(k, [t["seconds"][k] for t in trees], tones.get(k)) for k in names]
        harness.grouped_bars(ax, series, 0.8 / len(names), fmt="{:.3g}")
        ax.set_xticks(range(len(trees)), [f"{t['particles']:,}" for t in trees])
        ax.set_yscale("log")
        ax.set_ylabel("tree build seconds (best of the paired rounds)")
        ax.set_title("kd-tree build, the plume's particles", fontsize=9)
        ax.legend(fontsize=7)
    for ax, sweep in zip(axes[0][len(axes[0]) - len(sweeps) :], sweeps):
        rows = sweep["rows"]
        x = np.arange(len(rows))
        reb = [r["rebuild"] for r in rows]
        ren = [r["render"] for r in rows]
        ax.bar(x, reb, 0.6, color=colours["rebuild"], label="rebuild")
        ax.bar(x, ren, 0.6, bottom=reb, color=colours["render"], label="render")
        for i, r in enumerate(rows):
            ax.text(i, r["frame"], f"{100 * r['rebuild_share']:.0f}%", ha="center", va="bottom", fontsize=7)
        names = [
            str(r["params"].get("majorant_resolution", "")) or ("no tables" if "candidates" in r["params"] else "?")
            for r in rows
        ]
        ax.set_xticks(x, names, fontsize=7)
        ax.set_xlabel("majorant_resolution; %: the rebuild's share", fontsize=8)
        ax.set_ylabel("seconds: in-place rebuild + render")
        ax.set_title(f"what the rebuild buys, {sweep['particles']:,} particles, {sweep['spp']} spp", fontsize=9)
        ax.set_ylim(0, 1.25 * max(r["frame"] for r in rows))
        ax.legend(fontsize=7)
    fig.suptitle(
        "Per frame: particle map rebuilt vs gridvolume re-voxelised; Dask\n" + harness.describe(info, chart=True),
        fontsize=9,
    )
    fig.tight_layout()
    harness.save_figure(fig, path, dpi=110)


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument(
        "--quick", action="store_true", help="a smoke run: 20k and 100k particles, 32x32, 2 spp, 32^3 grid, 2 frames"
    )
    ap.add_argument("--frames", type=int, default=None, help="timed frames per case (default 5)")
    ap.add_argument(
        "--grid-res", type=int, default=None, help="gridvolume resolution (default: pm-compare's choice, see above)"
    )
    ap.add_argument(
        "--compare-resolutions",
        type=int,
        nargs="+",
        default=None,
        help="grid resolutions pm-compare tries (default 32 64 96 128; quick 16 32)",
    )
    ap.add_argument("--res", type=int, default=None, help="100k case: image size (default 256)")
    ap.add_argument("--spp", type=int, default=None, help="100k case: samples per pixel (default 16)")
    ap.add_argument("--res-1m", type=int, default=None, help="1M case: image size (default 128)")
    ap.add_argument("--spp-1m", type=int, default=None, help="1M case: samples per pixel (default 4)")
    ap.add_argument("--cases", nargs="+", choices=("100k", "1M"), default=["100k", "1M"])
    ap.add_argument("--integrator", default="pmvolpath", help="pmvolpath (default) or volpath (both media; see above)")
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask comparison")
    ap.add_argument(
        "--hd-frame",
        default=None,
        help="each case's last frame rendered again at WIDTHxHEIGHTxSPP by the map and the fixed-box "
        "grid, for the share at a full-size frame (default 1280x720x16; quick 64x36x2; none: skip)",
    )
    ap.add_argument(
        "--hd-compare",
        action="store_true",
        help="pm-compare again at the --hd-frame for its grid (6-8 min at 100k, 10-14 min at 1M on 2 cores; "
        "default: the benchmark frame's)",
    )
    ap.add_argument(
        "--kernel-cache",
        choices=("fresh", "shared"),
        default="fresh",
        help="fresh (default): Dr.Jit's kernel cache in an empty folder for this run, so that no "
        "competitor reads kernels an earlier run compiled; shared: the user's ~/.drjit",
    )
    ap.add_argument(
        "--sweep-resolutions",
        type=int,
        nargs="*",
        default=None,
        help="the 100k sweep's majorant_resolution settings (default 48 64 96 128 160; quick 32; "
        "the flag alone: no sweep)",
    )
    ap.add_argument(
        "--sweep-1m-resolutions",
        type=int,
        nargs="*",
        default=None,
        help="the 1M sweep's majorant_resolution settings (default 64 96 128; quick none; the flag alone: no sweep)",
    )
    ap.add_argument(
        "--tree-sizes", type=int, nargs="+", default=None, help="tree-build comparison sizes (default 100k 1M 10M)"
    )
    ap.add_argument("--dask-particles", type=int, default=None, help="default 100000 (quick 20000)")
    ap.add_argument("--dask-frames", type=int, default=None, help="default 16 (quick 4)")
    ap.add_argument("--dask-res", type=int, default=None, help="default 128 (quick 32)")
    ap.add_argument("--dask-spp", type=int, default=None, help="default 8 (quick 2)")
    ap.add_argument(
        "--replot",
        type=Path,
        default=None,
        metavar="JSON",
        help="draw the chart of an earlier run's bench_animate.json into --out, measuring nothing",
    )
    args = ap.parse_args(argv)
    if args.replot is not None:
        try:
            d = json.loads(args.replot.read_text())
            cases, sweeps = d["cases"], [w for w in (d.get("sweep"), d.get("sweep_1m")) if w]
            args.out.mkdir(parents=True, exist_ok=True)
            out_png = args.out / "bench_animate.png"
            plot(cases, d.get("dask"), d["machine"], out_png, d.get("tree_build") or (), sweeps)
        except (OSError, ValueError, KeyError) as e:
            ap.error(f"--replot {args.replot}: {e}")
        print(f"wrote {out_png} from {args.replot}")
        return 0
    q = args.quick
    pick = lambda v, full, quick: v if v is not None else (quick if q else full)  # noqa: E731
    args.frames = pick(args.frames, 5, 2)  # 3 left the median to the first frames after warm-up
    args.compare_resolutions = sorted(set(pick(args.compare_resolutions, [32, 64, 96, 128], [16, 32])))
    if (args.grid_res is not None and args.grid_res < 1) or min(args.compare_resolutions) < 1:
        ap.error("--grid-res and --compare-resolutions must be >= 1")
    args.res, args.spp = pick(args.res, 256, 32), pick(args.spp, 16, 2)
    args.res_1m, args.spp_1m = pick(args.res_1m, 128, 32), pick(args.spp_1m, 4, 2)
    args.dask_particles = pick(args.dask_particles, 100_000, 20_000)
    args.dask_frames = pick(args.dask_frames, 16, 4)  # 8 read 0.75-1.23x once warm, run to run
    args.dask_res, args.dask_spp = pick(args.dask_res, 128, 32), pick(args.dask_spp, 8, 2)
    try:
        args.hd_frame = parse_frame(pick(args.hd_frame, "1280x720x16", "64x36x2"))
    except ValueError as e:
        ap.error(str(e))
    if args.hd_compare and not args.hd_frame:
        ap.error("--hd-compare needs an --hd-frame (it was none)")

    args.sweep_resolutions = pick(args.sweep_resolutions, [48, 64, 96, 128, 160], [32])
    args.sweep_1m_resolutions = pick(args.sweep_1m_resolutions, [64, 96, 128], [])
    if any(r < 1 or r > 512 for r in args.sweep_resolutions + args.sweep_1m_resolutions):
        ap.error("--sweep-resolutions and --sweep-1m-resolutions must be in [1, 512]")

    cache = None
    if args.kernel_cache == "fresh":
        # Read when Dr.Jit starts (and inherited by pm-compare's process and the Dask workers).
        if "drjit" in sys.modules:
            raise RuntimeError("Dr.Jit was imported before the kernel cache folder was set")
        cache = tempfile.TemporaryDirectory(prefix="bench_animate_drjit_")
        os.environ["DRJIT_CACHE_DIR"] = cache.name
    harness.setup(args.variant)
    info = harness.machine_info(args.variant, packages=("mitsuba", "drjit", "numpy", "dask", "distributed"))
    info["kernel_cache"] = args.kernel_cache
    print(harness.describe(info), flush=True)
    integrator = {"type": args.integrator, "max_depth": int(args.max_depth)}
    t_run = time.perf_counter()
    sizes = {
        "100k": (20_000 if q else 100_000, args.res, args.spp),
        "1M": (100_000 if q else 1_000_000, args.res_1m, args.spp_1m),
    }
    label = {"100k": "20k" if q else "100k", "1M": "100k" if q else "1M"}  # quick: smaller gases
    cases = [bench_case(label[name], *sizes[name], args, integrator) for name in args.cases]
    sweep = sweep_1m = None
    if args.sweep_resolutions:
        sweep = bench_sweep(*sizes["100k"], sweep_settings(args.sweep_resolutions), integrator)
    if args.sweep_1m_resolutions:  # no tables at 1M (the sample declines them), so no "candidates 0"
        settings_1m = sweep_settings(args.sweep_1m_resolutions, without_tables=False)
        sweep_1m = bench_sweep(*sizes["1M"], settings_1m, integrator)
    sweeps = [w for w in (sweep, sweep_1m) if w]
    print("\n[tree build] the plume's particles", flush=True)
    trees = bench_tree.compare(
        args.tree_sizes or ([100_000, 1_000_000] if q else [100_000, 1_000_000, 10_000_000]), 3 if q else None
    )
    dask = None if args.no_dask else bench_dask(args)
    tg = targets(cases, trees)
    print("\n" + summary(cases, dask, trees, sweeps))
    harness.print_targets(tg)
    out_json, out_png = args.out / "bench_animate.json", args.out / "bench_animate.png"
    harness.write_json(
        out_json,
        {
            "benchmark": "bench_animate",
            "command": harness.command_line(argv),
            "quick": q,
            "machine": info,
            "settings": vars(args) | {"out": str(args.out)},
            "dynamics": plume_settings(0),
            "cases": cases,
            "tree_build": trees,
            "dask": dask,
            "sweep": sweep,
            "sweep_1m": sweep_1m,
            "targets": tg,
        },
    )
    plot(cases, dask, info, out_png, trees, sweeps)
    harness.finish(
        time.perf_counter() - t_run, [out_json, out_png], [c["case"] for c in cases if c["timed_kernel_misses"]["pm"]]
    )
    if cache is not None:
        cache.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
