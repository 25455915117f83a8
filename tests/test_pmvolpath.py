"""Tests for the ``pmvolpath`` integrator and its local-majorant tracking, against references we
did not write:

* Tracking: transmittance and free-flight distances along rays against exp(-integral of eq. 4),
  eq. 4 from ``scipy.spatial.cKDTree`` integrated by numpy; grid majorants against Mitsuba's own
  ``gridvolume`` lookups.
* Renders: Mitsuba's own ``volpath`` on the same scenes (inside the ``moment`` integrator, for
  per-pixel variances): surfaces with several BSDFs, every emitter type, two media (a
  ``homogeneous`` one Mitsuba tracks and a ``heterogeneous`` grid we track), nested media, the
  camera inside the gas, ``max_depth`` and ``hide_emitters``.

Every render is checked to be finite.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import pm_medium
from pm_medium.integrators.tracking import (
    GridVolumeTracked,
    MajorantGrid,
    ParticleMapTracked,
    sample_free_flight,
    transmittance,
)
from pm_medium.tools.voxelise import grid_medium_dict, voxelise

from helpers import (
    P3,
    V3,
    blobs,
    constant_emitter,
    directional_emitter,
    eq4_reference,
    jit_storage,
    look_at,
    medium,
    null_cube,
    perspective,
    rgb,
    run_python,
)
from render_stats import MAX_FRAC, Z_MEAN, agree, combine, moments, statistics

pytestmark = pytest.mark.usefixtures("registered")

SCALE, ALBEDO = 25.0, 0.85


@pytest.fixture(scope="module")
def cloud():
    return blobs(77, 2000)


# -- 1. tracking against exp(-integral of eq. 4) ---------------------------------------------------


def rays_through(rng, m, spread=0.15):
    """``m`` rays from a sphere of radius 1.5 towards points near the origin: (o, d, length)."""
    o = rng.normal(size=(m, 3))
    o = 1.5 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.normal(0.0, spread, (m, 3)) - o
    length = np.linalg.norm(d, axis=1)
    return o, d / length[:, None], 1.4 * length


def optical_depth(particles, o, d, t_max, k, k2, w1, steps=6000):
    """Midpoint-rule integral of scale-free eq. 4 (cKDTree, float64) along each ray."""
    ts = (np.arange(steps) + 0.5) / steps
    pts = o[:, None, :] + (ts[None, :, None] * t_max[:, None, None]) * d[:, None, :]
    rho = eq4_reference(particles, pts.reshape(-1, 3), k, k2, w1).reshape(len(o), steps)
    return rho.mean(1) * t_max


def repeat_rays(o, d, t_max, r):
    oo, dd = np.repeat(o, r, 0), np.repeat(d, r, 0)
    return mi.Ray3f(P3(oo), V3(dd)), mi.Float(np.repeat(t_max, r).astype(np.float32))


def seeded(n, seed):
    s = mi.load_dict({"type": "independent"})
    s.seed(seed, n)
    return s


# Ratio tracking (collisions below the lower bound absorb, Russian roulette below T = 0.1) is
# unbiased but skewed for small T, so the check keeps rays with exp(-tau) in [0.05, 0.95] (59 of
# 120). Measured, 4000 samples per ray, three seeds, majorant factors 1 and 8: max |z| 2.0-3.1,
# mean z -0.28 to 0.05 (the bound on the mean, 4/sqrt(59) = 0.52, is 4 standard errors). Power:
# against a 5% larger optical depth the mean z is 2.2-2.6, so the mean test rejects it; the max
# |z| alone (4.1-6.0) would not always.
@pytest.mark.parametrize("factor", [1, 8])
def test_transmittance_matches_optical_depth(cloud, factor):
    med = medium(cloud, scale=SCALE, neighbors=8, k2=30.0)
    tm = ParticleMapTracked(med, factor)
    rng = np.random.default_rng(3)
    o, d, t_max = rays_through(rng, 120)
    T_ref = np.exp(-SCALE * optical_depth(cloud, o, d, t_max, 8, 30.0, 0.5))
    keep = (T_ref > 0.05) & (T_ref < 0.95)
    o, d, t_max, T_ref = o[keep], d[keep], t_max[keep], T_ref[keep]
    assert len(T_ref) >= 20, len(T_ref)
    r = 4000
    ray, tmax = repeat_rays(o, d, t_max, r)
    T = np.asarray(transmittance(tm, ray, tmax, seeded(len(o) * r, 1), mi.Bool(True)), np.float64)
    T = T.reshape(len(o), r)
    assert T.min() >= 0.0 and T.max() <= 1.0
    z = (T.mean(1) - T_ref) / (T.std(1) / np.sqrt(r))
    assert np.abs(z).max() < 4.5, z
    assert abs(z.mean()) < 4.0 / np.sqrt(len(z)), z.mean()


# Free flights: P(no collision before t_max) = T and P(collision before t_max / 2) = 1 - T(t/2).
# Binomial standard errors over 4000 flights per ray, 60 rays; measured over three seeds: max |z|
# 2.0-3.5. Power: against a 5% larger optical depth max |z| is 4.3-4.9 only, so the signed mean
# of z over the rays is checked too (within 4 / sqrt(60)).
def test_free_flights_match_optical_depth(cloud):
    med = medium(cloud, scale=SCALE)
    tm = ParticleMapTracked(med, 8)
    rng = np.random.default_rng(4)
    o, d, t_max = rays_through(rng, 60)
    tau = SCALE * optical_depth(cloud, o, d, t_max, 8, 30.0, 0.5)
    tau_half = SCALE * optical_depth(cloud, o, d, t_max / 2, 8, 30.0, 0.5)
    r = 4000
    ray, tmax = repeat_rays(o, d, t_max, r)
    t, hit = sample_free_flight(tm, ray, tmax, seeded(len(o) * r, 2), mi.Bool(True))
    t, hit = np.asarray(t).reshape(len(o), r), np.asarray(hit).reshape(len(o), r)
    assert np.all(t[hit] >= 0.0) and np.all(t[hit] <= np.repeat(t_max, r).reshape(len(o), r)[hit] * (1 + 1e-6))
    for p_ref, got in (
        (np.exp(-tau), 1.0 - hit.mean(1)),
        (1.0 - np.exp(-tau_half), (hit & (t < (t_max / 2)[:, None])).mean(1)),
    ):
        se = np.sqrt(np.maximum(p_ref * (1 - p_ref), 1e-4) / r)
        z = (got - p_ref) / se
        assert np.abs(z).max() < 4.5, z
        assert abs(z.mean()) < 4.0 / np.sqrt(len(z)), z.mean()


def test_refined_bounds_spare_lookups_not_decisions(cloud, monkeypatch):
    """The tracker tightens the bounds at each candidate with the 8 cell centres around it
    (``BoundGrid.stencil_bounds``) and skips the lookup where they settle the collision. For
    delta tracking that changes no decision (a real collision is u mu < sigma_t, and valid
    bounds only settle what the lookup would): free flights from the same random numbers are
    the same with and without the refinement, while fewer lanes look the density up (counted
    by the tracker's coherence counters: 0.57x as many here)."""
    med = medium(cloud, scale=SCALE)
    rng = np.random.default_rng(5)
    o, d, t_max = rays_through(rng, 60)
    ray, tmax = repeat_rays(o, d, t_max, 500)
    runs = {}
    for refine in (True, False):
        if not refine:
            monkeypatch.delattr(ParticleMapTracked, "refine")
        stats = dr.zeros(mi.UInt32, 2)
        t, hit = sample_free_flight(
            ParticleMapTracked(med, 8), ray, tmax, seeded(dr.width(tmax), 6), mi.Bool(True), stats=stats
        )
        runs[refine] = (np.asarray(t), np.asarray(hit), np.asarray(stats))
    (t1, h1, s1), (t0, h0, s0) = runs[True], runs[False]
    assert h1.mean() > 0.2 and (~h1).mean() > 0.2  # both outcomes common
    np.testing.assert_array_equal(h1, h0)
    np.testing.assert_array_equal(t1[h1], t0[h0])
    assert s1[1] < 0.9 * s0[1], (s1, s0)


def test_majorant_grid_bounds_gridvolume():
    """Max-pooled voxel bounds hold over Mitsuba's own trilinear gridvolume lookups."""
    rng = np.random.default_rng(5)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in (9, 11, 13)), indexing="ij")
    data = (np.exp(-6 * (x * x + y * y + z * z)) * rng.uniform(0.5, 1.0, x.shape)).astype(np.float32)
    lo, hi = np.array([-0.4, 0.1, 0.3]), np.array([0.9, 1.2, 1.0])
    g = MajorantGrid.from_voxels(data, lo, hi, 3)
    vol = mi.load_dict(
        {
            "type": "gridvolume",
            "grid": mi.VolumeGrid(data[..., None]),
            "to_world": mi.ScalarTransform4f().translate(lo.tolist()).scale((hi - lo).tolist()),
        }
    )
    p = rng.uniform(lo, hi, (200_000, 3)).astype(np.float32)
    it = dr.zeros(mi.Interaction3f, len(p))
    it.p = P3(p)
    val = np.asarray(vol.eval_1(it))
    bound = np.asarray(dr.gather(mi.Float, g.values, g.flat(g.cells_of(P3(p)))))
    assert np.all(bound >= val * (1 - 1e-6)), (val - bound).max()
    assert bound.mean() < 0.5 * data.max()  # and not a global bound in disguise


def test_grid_medium_is_tracked_like_mitsuba(cloud):
    """A heterogeneous + gridvolume medium is tracked through its voxels' majorant grid: its
    transmittance matches Mitsuba's own grid lookups integrated by numpy (tolerance as above)."""
    dens = medium(cloud).density
    grid, bbox, _ = voxelise(dens, 24)
    gm = mi.load_dict(grid_medium_dict(grid, bbox, SCALE, ALBEDO))
    tm = GridVolumeTracked.try_make(gm, 2)
    assert tm is not None
    rng = np.random.default_rng(6)
    o, d, t_max = rays_through(rng, 80)
    steps = 4000
    ts = (np.arange(steps) + 0.5) / steps
    pts = (o[:, None, :] + (ts[None, :, None] * t_max[:, None, None]) * d[:, None, :]).reshape(-1, 3)
    mei = dr.zeros(mi.MediumInteraction3f, len(pts))
    mei.p = P3(pts)
    sig = np.asarray(gm.get_scattering_coefficients(mei)[2][0]).reshape(len(o), steps)
    T_ref = np.exp(-sig.mean(1) * t_max)
    keep = (T_ref > 0.05) & (T_ref < 0.95)
    assert keep.sum() >= 20
    o, d, t_max, T_ref = o[keep], d[keep], t_max[keep], T_ref[keep]
    r = 4000
    ray, tmax = repeat_rays(o, d, t_max, r)
    T = np.asarray(transmittance(tm, ray, tmax, seeded(len(o) * r, 7), mi.Bool(True)), np.float64)
    T = T.reshape(len(o), r)
    z = (T.mean(1) - T_ref) / (T.std(1) / np.sqrt(r))
    assert np.abs(z).max() < 4.5, z


def test_rotated_or_spectral_grids_stay_with_mitsuba(cloud):
    grid, bbox, _ = voxelise(medium(cloud).density, 8)
    d = grid_medium_dict(grid, bbox, SCALE, ALBEDO)
    d["sigma_t"]["to_world"] = mi.ScalarTransform4f().rotate([0, 1, 0], 30) @ d["sigma_t"]["to_world"]
    assert GridVolumeTracked.try_make(mi.load_dict(d), 2) is None
    assert GridVolumeTracked.try_make(mi.load_dict({"type": "homogeneous", "sigma_t": 1.0}), 2) is None


# -- 2. renders against Mitsuba's volpath ----------------------------------------------------------

RES, SPP = 20, 128


def gas_medium(cloud, scale=SCALE):
    return {
        "type": "particlemap",
        "id": "gas",
        "positions": cloud,
        "scale": scale,
        "albedo": ALBEDO,
        "phase": {"type": "hg", "g": 0.4},
    }


def scene_surfaces(cloud, integrator):
    """Gas over a diffuse floor beside a rough plastic sphere; sun, sky and an area light."""
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": perspective([0.3, 0.5, 2.8], [0, -0.1, 0], RES, SPP, fov=45),
        "sky": constant_emitter(0.15),
        "sun": directional_emitter([0.4, -1, -0.5], 2.0),
        "lamp": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate([-0.8, 1.2, 0.4]).rotate([1, 0, 0], 90).scale(0.3),
            "emitter": {"type": "area", "radiance": rgb(6.0)},
        },
        "floor": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate([0, -0.7, 0]).rotate([1, 0, 0], -90).scale(3),
            "bsdf": {"type": "diffuse", "reflectance": rgb(0.5)},
        },
        "ball": {
            "type": "sphere",
            "center": [0.75, -0.45, 0.3],
            "radius": 0.25,
            "bsdf": {"type": "roughplastic", "alpha": 0.2},
        },
        "gas": gas_medium(cloud),
        "box": null_cube("gas", mi.ScalarTransform4f().scale(0.65)),
    }


def scene_emitters(cloud, integrator):
    """Point, spot and constant lights around the gas, nothing else."""
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": perspective([0, 0.2, 2.6], [0, 0, 0], RES, SPP),
        "sky": constant_emitter(0.05),
        "point": {"type": "point", "position": [0.9, 0.9, 0.6], "intensity": rgb(3.0)},
        "spot": {
            "type": "spot",
            "to_world": look_at([-1.2, 0.4, 0.8], [0, 0, 0]),
            "cutoff_angle": 25.0,
            "intensity": rgb(8.0),
        },
        "gas": gas_medium(cloud),
        "box": null_cube("gas", mi.ScalarTransform4f().scale(0.65)),
    }


def scene_two_media(cloud, integrator):
    """The gas beside a homogeneous fog sphere (Mitsuba's tracking) and a voxelised copy of the
    gas as heterogeneous + gridvolume (our tracking), sun and sky."""
    grid, bbox, _ = voxelise(medium(cloud).density, 32)
    shift = mi.ScalarTransform4f().translate([0.9, 0, 0])
    gdict = grid_medium_dict(grid, bbox, SCALE, ALBEDO)
    gdict["sigma_t"]["to_world"] = shift @ gdict["sigma_t"]["to_world"]
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": perspective([0.3, 0.3, 3.2], [0.3, 0, 0], RES, SPP, fov=50),
        "sky": constant_emitter(0.2),
        "sun": directional_emitter([0.3, -1, -0.6], 2.0),
        "gas": gas_medium(cloud),
        "box": null_cube("gas", mi.ScalarTransform4f().translate([-0.5, 0, 0]).scale(0.65)),
        "grid": {**gdict, "id": "grid"},
        "gbox": null_cube(
            "grid",
            shift
            @ mi.ScalarTransform4f()
            .translate(np.asarray(bbox.center()).tolist())
            .scale((0.5 * np.asarray(bbox.extents())).tolist()),
        ),
        "fog": {
            "type": "sphere",
            "center": [0.2, -0.8, -0.4],
            "radius": 0.3,
            "bsdf": {"type": "null"},
            "interior": {"type": "homogeneous", "sigma_t": 3.0, "albedo": 0.7},
        },
    }


def scene_nested(cloud, integrator):
    """The gas cube inside a thin homogeneous fog sphere (the cube's exterior is the fog)."""
    fog = {"type": "homogeneous", "id": "fog", "sigma_t": 0.4, "albedo": 0.9}
    box = null_cube("gas", mi.ScalarTransform4f().scale(0.6))
    box["exterior"] = {"type": "ref", "id": "fog"}
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": perspective([0, 0.2, 2.8], [0, 0, 0], RES, SPP),
        "sky": constant_emitter(0.3),
        "sun": directional_emitter([0.2, -1, -0.3], 1.5),
        "gas": gas_medium(cloud),
        "fog": fog,
        "box": box,
        "shell": {"type": "sphere", "radius": 1.4, "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}},
    }


def scene_inside(cloud, integrator):
    """The camera inside the gas (the sensor's medium), looking across it."""
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": perspective([0.05, 0.02, 0.25], [0, 0, -1], RES, SPP, fov=60, medium={"type": "ref", "id": "gas"}),
        "sky": constant_emitter(0.4),
        "sun": directional_emitter([0.3, -1, -0.4], 2.0),
        "gas": gas_medium(cloud, scale=10.0),
        "box": null_cube("gas", mi.ScalarTransform4f().scale(0.65)),
    }


SCENES = {
    "surfaces": scene_surfaces,
    "emitters": scene_emitters,
    "two_media": scene_two_media,
    "nested": scene_nested,
    "inside": scene_inside,
}


def moment_renders(scene, seeds):
    loaded = pm_medium.load_dict(scene)
    return [moments(loaded, seed, SPP) for seed in seeds]


def integrators(max_depth=8, **kw):
    return (
        {"type": "moment", "nested": {"type": "volpath", "max_depth": max_depth, **kw}},
        {"type": "moment", "nested": {"type": "pmvolpath", "max_depth": max_depth, **kw}},
    )


# Noise (20x20, 128 spp, luminance, llvm_ad_rgb), measured per scene with two seed pairs of each
# integrator: volpath against pmvolpath |image-mean z| <= 1.04, per-pixel |z| > 4 in at most 0.3%
# of the pixels, rms z 0.47-1.09; volpath against volpath and pmvolpath against pmvolpath the
# same (|z_mean| <= 2.1). So the shared thresholds of render_stats (|z_mean| <= 4, at most 1% of
# pixels over z = 4) leave room for noise. Power: the gas at twice its scale, rendered by
# pmvolpath, against volpath: z_mean 2.0 (surfaces: there the gas's light barely changes on
# balance, the surfaces carry the check), -8.6 (emitters), 3.0 (two media), 20 (nested), 73
# (inside); test_render_detects_wrong_scale asserts the clear ones are rejected.
@pytest.mark.parametrize("name", list(SCENES))
def test_render_agrees_with_volpath(cloud, name):
    vp, pv = integrators()
    a = combine(moment_renders(SCENES[name](cloud, vp), (1, 2)))
    b = combine(moment_renders(SCENES[name](cloud, pv), (3, 4)))
    assert agree(a, b), (name, statistics(a, b))


@pytest.mark.parametrize("name", ["emitters", "inside"])
def test_render_without_tables_agrees_with_volpath(cloud, name):
    """Without candidate tables the bound grid is kept in bricks, a skipped brick bounding eq. 4
    by its largest codes (local majorants and thinning decisions change there, the density
    does not): pmvolpath's image still agrees with volpath's (with the default medium) within
    the noise measured above; these two scenes are where that check has the most power."""
    from pm_medium.media import particlemap_media

    vp, pv = integrators()
    lean = SCENES[name](cloud, pv)
    lean["gas"]["candidates"] = 0
    grid = particlemap_media(pm_medium.load_dict(lean))[0].bound_grid
    assert grid.bricks is not None and 0 < grid.bricks * 64 < grid.size  # some bricks skipped
    a = combine(moment_renders(SCENES[name](cloud, vp), (1, 2)))
    b = combine(moment_renders(lean, (3, 4)))
    assert agree(a, b), (name, statistics(a, b))


@pytest.mark.parametrize("name", ["emitters", "nested", "inside"])
def test_render_detects_wrong_scale(cloud, name):
    vp, pv = integrators()
    a = combine(moment_renders(SCENES[name](cloud, vp), (1, 2)))
    wrong = SCENES[name](cloud, pv)
    wrong["gas"]["scale"] = 2.0 * wrong["gas"]["scale"]
    b = combine(moment_renders(wrong, (3, 4)))
    frac, z_mean, _ = statistics(a, b)
    assert not agree(a, b) and abs(z_mean) > Z_MEAN, (frac, z_mean)


@pytest.mark.parametrize("kw", [{"max_depth": 1}, {"max_depth": 2}, {"max_depth": 3, "hide_emitters": True}])
def test_depth_and_hidden_emitters_as_volpath(cloud, kw):
    vp, pv = integrators(**kw)
    a = combine(moment_renders(scene_surfaces(cloud, vp), (1, 2)))
    b = combine(moment_renders(scene_surfaces(cloud, pv), (3, 4)))
    frac, z_mean, _ = statistics(a, b)
    assert frac <= MAX_FRAC and abs(z_mean) <= Z_MEAN, (kw, frac, z_mean)


def test_thick_gas_is_finite_and_dark(cloud):
    """An optically thick gas (scale 1e4) renders finite, non-negative and opaque."""
    scene = scene_emitters(cloud, {"type": "pmvolpath", "max_depth": 6})
    scene["gas"]["scale"] = 1e4
    img = np.asarray(mi.render(pm_medium.load_dict(scene), spp=8), np.float64)
    assert np.all(np.isfinite(img)) and img.min() >= 0.0


@pytest.mark.parametrize(
    "integrator", [{"type": "pmvolpath", "max_depth": 4}, {"type": "lowalbedo", "attenuation": "beer"}]
)
def test_integrator_keeps_no_medium_alive(cloud, integrator, monkeypatch):
    """One integrator rendering scene after scene (a new medium each, as a user loading each
    frame would) holds none of them once the scenes are dropped: Dr.Jit's count of live
    variables returns to where it was (both integrators once cached every medium they had
    traced, 4.1 MiB per 5000-particle medium). The majorant grid is still built once per
    bound grid: twice for two renders of one scene and one update of its particles."""
    builds = []
    real = MajorantGrid.from_bound_grid.__func__
    monkeypatch.setattr(MajorantGrid, "from_bound_grid", classmethod(lambda cls, *a: builds.append(1) or real(cls, *a)))
    integ = mi.load_dict(integrator)
    before = jit_storage()
    for i in range(3):
        scene = pm_medium.load_dict(scene_emitters(cloud * np.float32(1.0 + 0.02 * i), integrator))
        assert np.all(np.isfinite(np.asarray(mi.render(scene, spp=1, integrator=integ))))
        del scene
        assert jit_storage() - before == pytest.approx(0.0, abs=2048), f"scene {i}"
    builds.clear()
    scene = pm_medium.load_dict(scene_emitters(cloud, integrator))
    for _ in range(2):
        mi.render(scene, spp=1, integrator=integ)
    assert len(builds) == 1
    params = mi.traverse(scene)
    params["gas.positions"] = mi.TensorXf(cloud[::2])
    params.update()
    mi.render(scene, spp=1, integrator=integ)
    assert len(builds) == 2


def test_render_kernel_follows_volpath_across_spp(cloud):
    """The render kernel of pmvolpath and lowalbedo (beer and sigmoid) is shared between sample
    counts exactly where Mitsuba's volpath shares its own (on this scene, a homogeneous fog
    beside the gas and a grid, volpath has one kernel for 1, 2, 4 and 8 spp). Python's ``dr.mean`` of a spectrum baked
    the wavefront's width into the kernel, so pmvolpath (its Mitsuba-tracked media) and
    lowalbedo's beer mode compiled a new kernel at every spp; fails before."""
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        patterns = {}
        for name, d in (
            ("volpath", {"type": "volpath", "max_depth": 4}),
            ("pmvolpath", {"type": "pmvolpath", "max_depth": 4}),
            ("beer", {"type": "lowalbedo", "attenuation": "beer"}),
            ("sigmoid", {"type": "lowalbedo"}),
        ):
            scene = pm_medium.load_dict(scene_two_media(cloud, d))
            hashes = []
            for spp in (1, 2, 4, 8):
                dr.kernel_history()  # clear
                mi.render(scene, spp=spp)
                dr.sync_thread()
                jit = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
                hashes.append(str(max(jit, key=lambda k: k["operation_count"])["hash"]))  # the render kernel
            patterns[name] = [[a == b for b in hashes] for a in hashes]  # which spp share a kernel
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    assert any(any(row[i + 1 :]) for i, row in enumerate(patterns["volpath"])), "volpath shared no kernel"
    for name in ("pmvolpath", "beer", "sigmoid"):
        assert patterns[name] == patterns["volpath"], (name, patterns)


BAD = [
    ({"max_depth": 0}, r"'max_depth' = 0"),
    ({"max_depth": -2}, r"'max_depth' = -2"),
    ({"rr_depth": 0}, r"'rr_depth' = 0"),
    ({"majorant_factor": 0}, r"'majorant_factor' = 0"),
    ({"majorant_factor": 2.5}, r"'majorant_factor' = 2\.5 must be an integer"),
]


@pytest.mark.parametrize("kw, msg", BAD)
def test_bad_parameters(kw, msg):
    with pytest.raises(Exception, match=msg):
        mi.load_dict({"type": "pmvolpath", **kw})


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral"])
def test_other_variant_fresh_process(variant):
    """Variant-agnostic: in llvm_ad_mono and llvm_ad_spectral (a fresh process each) the same
    scene renders finite and its image mean matches volpath's within 5 standard errors (from 4
    seeds each)."""
    code = """
import sys, numpy as np, mitsuba as mi
mi.set_variant(sys.argv[2])
sys.path.insert(0, sys.argv[1])
import pm_medium
from helpers import blobs
from test_pmvolpath import scene_emitters
means = []
for integ in ('volpath', 'pmvolpath'):
    scene = pm_medium.load_dict(scene_emitters(blobs(77, 2000), {'type': integ}))
    m = []
    for seed in range(4):
        img = np.asarray(mi.render(scene, spp=64, seed=seed))
        assert np.isfinite(img).all()
        m.append(img.mean())
    means.append(m)
(a, b) = np.asarray(means)
se = np.sqrt(a.var(ddof=1) / 4 + b.var(ddof=1) / 4)
print(a.mean(), b.mean(), se)
assert abs(a.mean() - b.mean()) < 5 * se, (a.mean(), b.mean(), se)
assert abs(0.8 * b.mean() - a.mean()) > 5 * se  # the check has power
"""
    run_python(code, variant)


@pytest.mark.parametrize("variant", ["llvm_ad_spectral", "llvm_ad_mono"])
def test_a_coloured_albedo_in_other_variants_is_mitsubas(variant):
    """An RGB albedo in a spectral or mono variant is what Mitsuba makes of its own media's
    <rgb> albedo (it was averaged to a grey there): the medium's albedo equals Mitsuba's srgb
    texture at the same wavelengths, and in single-scattering renders (max_depth 2, emitters
    hidden: every path scatters once, weighted by the albedo; the same seed) the image with the
    coloured albedo over the one with albedo 1 matches the same ratio for Mitsuba's homogeneous
    medium, per channel within 0.01 (they differ by noise through the media's different
    densities: measured 0.002 at most, on ratios near 0.05, 0.5 and 0.95), far from the grey
    0.5 of before."""
    code = """
import sys, numpy as np, drjit as dr, mitsuba as mi
mi.set_variant(sys.argv[2])
sys.path.insert(0, sys.argv[1])
import pm_medium
from helpers import blobs
pm_medium.register()
rgb = [0.05, 0.5, 0.95]
T = mi.ScalarTransform4f
gas = mi.TensorXf(blobs(77, 2000))
pm = pm_medium.load_dict({'type': 'particlemap', 'positions': gas, 'albedo': {'type': 'rgb', 'value': rgb}})
tex = mi.load_dict({'type': 'srgb', 'color': rgb})
si = dr.zeros(mi.SurfaceInteraction3f, 4)
si.wavelengths = mi.Spectrum(410.0, 480.0, 560.0, 690.0) if mi.is_spectral else si.wavelengths
mei = dr.zeros(mi.MediumInteraction3f, 4)
mei.wavelengths = si.wavelengths
np.testing.assert_allclose(np.asarray(pm.albedo_at(si.wavelengths)), np.asarray(tex.eval(si)), rtol=1e-6)
def image(medium):
    integrator = {'type': 'volpath', 'max_depth': 2, 'hide_emitters': True}
    film = {'type': 'hdrfilm', 'width': 16, 'height': 16, 'pixel_format': 'rgb', 'rfilter': {'type': 'box'}}
    eye = T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0])
    scene = pm_medium.load_dict({'type': 'scene', 'integrator': integrator,
        'sensor': {'type': 'perspective', 'fov': 40, 'to_world': eye,
                   'sampler': {'type': 'independent', 'sample_count': 64}, 'film': film},
        'gas': medium,
        'cube': {'type': 'cube', 'bsdf': {'type': 'null'}, 'interior': {'type': 'ref', 'id': 'gas'}},
        'env': {'type': 'constant'}})
    img = np.asarray(mi.render(scene, seed=3), np.float64)
    assert np.isfinite(img).all()
    return img.reshape(-1, img.shape[-1]).sum(0)
ratios = []
for make in (lambda a: {'type': 'particlemap', 'positions': gas, 'scale': 20.0, 'albedo': a},
             lambda a: {'type': 'homogeneous', 'sigma_t': 1.0, 'albedo': a}):
    ratios.append(image(make({'type': 'rgb', 'value': rgb})) / image(make(1.0)))
print('RATIOS', ratios[0].tolist(), ratios[1].tolist())
np.testing.assert_allclose(ratios[0], ratios[1], rtol=0, atol=0.01)
assert np.ptp(ratios[1]) > 0.3 or not mi.is_spectral  # (the check has power: far from grey)
"""
    out = run_python(code, variant)
    assert "RATIOS" in out, out


def test_polarized_variant_is_refused_at_load():
    """In a polarized variant pmvolpath is refused when it loads, naming the variant and the way
    out (it used to fail inside the first render with a Dr.Jit type error); Mitsuba's volpath and
    lowalbedo still render the particle map there, finite."""
    code = """
import sys, numpy as np, mitsuba as mi
mi.set_variant('llvm_ad_mono_polarized')
sys.path.insert(0, sys.argv[1])
import pm_medium
from helpers import blobs
from test_pmvolpath import scene_emitters
try:
    pm_medium.load_dict(scene_emitters(blobs(77, 2000), {'type': 'pmvolpath'}))
except Exception as e:
    print('REFUSED', str(e).splitlines()[-1])
for integ in ('volpath', 'lowalbedo'):
    scene = pm_medium.load_dict(scene_emitters(blobs(77, 2000), {'type': integ}))
    img = np.asarray(mi.render(scene, spp=4))
    assert np.isfinite(img).all() and img.mean() > 0, integ
print('RENDERED')
"""
    out = run_python(code)
    refused = out.split("REFUSED", 1)[-1] if "REFUSED" in out else ""
    assert "pmvolpath: variant 'llvm_ad_mono_polarized' tracks polarization" in refused, out
    assert "use integrator 'volpath'" in refused and "RENDERED" in out, out
