"""Tests for the ``lowalbedo`` integrator (pm_medium.integrators.lowalbedo) against references we
did not write.

* ``beer`` mode: Mitsuba's own ``volpath`` (max_depth=2: single scattering), per-pixel variances
  from Mitsuba's ``moment`` integrator wrapping each; also with the camera inside the gas.
* The paper's factors (eq. 1-4, step 4a-c): a brute-force numpy evaluation of the same discrete
  sum on one ray (cylinder counts over all particles, eq. 4 from ``scipy.spatial.cKDTree``), and
  convergence to it in steps and samples.
* Surfaces: Mitsuba's ``direct`` integrator on the scene without the gas.
* Properties of the sigmoid attenuation that hold exactly (no particles: no attenuation; never
  below exp(-tau)).
* Degenerate gases and grazing rays (finite images), two media, every Mitsuba emitter type,
  bad parameters, and llvm_ad_mono against llvm_ad_rgb.

The particle sets are ``helpers.blobs(..., clip=0.5)``: inside the medium's unit cube. Every
render in this file is checked to be finite.
"""

from __future__ import annotations

import math
import re

import mitsuba as mi
import numpy as np
import pytest
from scipy.spatial import cKDTree

import pm_medium
from pm_medium.integrators.lowalbedo import sigmoid_transmittance
from pm_medium.tools.voxelise import grid_medium_dict, voxelise

from helpers import (
    T4,
    blobs,
    box_bounds,
    constant_emitter,
    directional_emitter,
    eq4,
    film,
    independent,
    look_at,
    medium,
    null_cube,
    orthographic,
    perspective,
    rgb,
    run_python,
    script_result,
)
from render_stats import agree, assert_seed_noise, combine, moments, render_checked, statistics

pytestmark = pytest.mark.usefixtures("registered")


# -- ray geometry ----------------------------------------------------------------------------------


def slab(o, d, lo, hi):
    """Ray/box slab test on (M, 3) rays: (t_near, t_far); hit where t_near <= t_far."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    return np.max(np.minimum(t0, t1), -1), np.min(np.maximum(t0, t1), -1)


def sensor_rays(sensor, res, sub=3):
    """Ray origins and directions (res, res, sub*sub, 3) through a sub x sub grid of each pixel
    (corners and centre for sub=3), from the sensor itself."""
    u = np.linspace(0.0, 1.0, sub)
    px = (np.arange(res)[:, None] + u[None, :]) / res  # (res, sub)
    xs = np.broadcast_to(px[None, :, None, :, None], (res, res, sub, sub, 1))
    ys = np.broadcast_to(px[:, None, :, None, None], (res, res, sub, sub, 1))
    pos = np.concatenate([xs, ys], -1).reshape(-1, 2)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(pos[:, 0], pos[:, 1]), mi.Point2f(0.5, 0.5))
    n = len(pos)
    o = np.broadcast_to(np.asarray(ray.o, np.float64).T, (n, 3)).reshape(res, res, sub * sub, 3)
    d = np.broadcast_to(np.asarray(ray.d, np.float64).T, (n, 3)).reshape(res, res, sub * sub, 3)
    return o, d


# -- 1. beer mode against volpath (max_depth = 2: single scattering) ------------------------------

BEER_RES, VP_SPP, LA_SPP = 16, 256, 16
BEER_GAS = dict(seed=1, n=1500, k=3, sigma=0.08, spread=0.2, clip=0.5)
BEER_SCALE, BEER_ALBEDO = 15.0, 0.8


def sun_scene(nested, spp, scale=BEER_SCALE, gas=None, res=BEER_RES):
    """Camera outside; constant environment (seen through the gas) and a directional light."""
    return {
        "type": "scene",
        "integrator": {"type": "moment", "nested": nested},
        "sensor": perspective([0, 0, 3], [0, 0, 0], res, spp, fov=28),
        "env": constant_emitter(0.2),
        "sun": directional_emitter([0.5, -1, -0.5], 4.0),
        "gas": {
            "type": "particlemap",
            "positions": blobs(**BEER_GAS) if gas is None else gas,
            "scale": scale,
            "albedo": BEER_ALBEDO,
        },
        "cube": null_cube(),
    }


def floor_scene(nested, spp, scale=BEER_SCALE):
    """A point light and a diffuse floor under the gas (shadowed by it), seen from above."""
    return {
        "type": "scene",
        "integrator": {"type": "moment", "nested": nested},
        "sensor": perspective([0, 1.2, 3], [0, -0.3, 0], BEER_RES, spp, fov=40),
        "env": constant_emitter(0.1),
        "light": {"type": "point", "position": [0.6, 1.8, 0.4], "intensity": rgb(8.0)},
        "gas": {"type": "particlemap", "positions": blobs(**BEER_GAS), "scale": scale, "albedo": BEER_ALBEDO},
        "cube": null_cube(),
        "floor": {
            "type": "rectangle",
            "to_world": T4().translate([0, -1.05, 0]).rotate([1, 0, 0], -90).scale(2.5),
            "bsdf": {"type": "diffuse", "reflectance": rgb(0.5)},
        },
    }


def beer(steps):
    return {"type": "lowalbedo", "attenuation": "beer", "steps": steps}


# Noise measured (16x16, luminance Y, llvm_ad_rgb, three sets of seeds). Sun scene: image mean
# ~0.205 on a 0.2 background, gas pixels 0.155-0.28; floor scene: mean 0.13.
#   * volpath, 256 spp: standard error of the image mean 3.0e-4 per seed; seed vs seed image-mean
#     z -0.4 to -2.3, rms z 0.65-0.70, no pixel above z = 4.
#   * lowalbedo beer, 256 steps at most, 16 spp (one shadow ray per segment from a reservoir):
#     seed vs seed z_mean -1.3 to 0.9, rms z 0.53-0.60; floor scene (64 spp) rms z 0.84-0.93.
#   * volpath vs lowalbedo beer 256 steps, two sets of seeds: z_mean -1.3 / -1.1 (sun), 0.16 / 0.84
#     (floor); 16 steps -0.89 / -0.94; rms z 0.65-0.85.
#   * Power: volpath with the scale doubled against lowalbedo: image-mean z -13.6 to -15.3, 6-8% of
#     pixels above z = 4 (asserted below as a disagreement).
# Cost: 12 renders, 5-6 s on 2 cores; every test that uses them is marked slow.
@pytest.fixture(scope="module")
def beer_renders():
    vp = {"type": "volpath", "max_depth": 2}
    configs = {
        "volpath": (sun_scene, vp, VP_SPP, BEER_SCALE),
        "volpath_2x": (sun_scene, vp, VP_SPP, 2 * BEER_SCALE),
        "beer256": (sun_scene, beer(256), LA_SPP, BEER_SCALE),
        "beer16": (sun_scene, beer(16), LA_SPP, BEER_SCALE),
        "floor_volpath": (floor_scene, vp, VP_SPP, BEER_SCALE),
        "floor_beer256": (floor_scene, beer(256), 4 * LA_SPP, BEER_SCALE),
    }
    out = {}
    seed = 0
    for name, (make, nested, spp, scale) in configs.items():
        scene = pm_medium.load_dict(make(nested, spp, scale))
        out[name] = [moments(scene, seed := seed + 1, spp) for _ in range(2)]
    return out


@pytest.mark.slow
def test_beer_noise_model(beer_renders):
    for name in ("volpath", "beer256", "floor_volpath", "floor_beer256"):
        assert_seed_noise(*beer_renders[name], rms_low=0.2, label=(name,))
    m = combine(beer_renders["volpath"])[0]
    assert m.max() > 0.25 and m.min() < 0.17  # the gas both scatters light and attenuates the sky


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["", "floor_"])
def test_beer_matches_volpath(beer_renders, scene):
    a, b = combine(beer_renders[scene + "volpath"]), combine(beer_renders[scene + "beer256"])
    assert agree(a, b), statistics(a, b)


@pytest.mark.slow
def test_beer_detects_wrong_scale(beer_renders):
    a, b = combine(beer_renders["volpath_2x"]), combine(beer_renders["beer256"])
    assert not agree(a, b), statistics(a, b)


@pytest.mark.slow
def test_beer_matches_volpath_few_steps(beer_renders):
    """A stratified march is consistent: at 16 steps its bias is still below this noise.

    Measured: z_mean -0.89 / -0.94 over two sets of seeds. This is the render-level check of the
    eye attenuation that test_single_ray_beer checks on one ray: with each march point's optical
    depth taken one whole step too far (as an earlier, evenly spaced march once did), z_mean was
    +9.6, the in-scattered light 1.4% of the image too dark.
    """
    a, b = combine(beer_renders["volpath"]), combine(beer_renders["beer16"])
    assert agree(a, b), statistics(a, b)


def grid_sun_scene(nested, spp, res=24):
    """``sun_scene`` with the gas voxelised (24^3) into Mitsuba's heterogeneous + gridvolume."""
    scene = sun_scene(nested, spp)
    grid, bbox, _ = voxelise(medium(blobs(**BEER_GAS)).density, res)
    scene["gas"] = {**grid_medium_dict(grid, bbox, BEER_SCALE, BEER_ALBEDO), "id": "gas"}
    return scene


# Beer mode renders grid media too (for comparisons against the paper's texture-based competitor):
# the same 24^3 grid under volpath (max_depth 2) and lowalbedo beer (128 steps). Measured on this
# scene, two seeds each, three seed sets: z_mean -1.45 to -0.52, rms z 0.54-0.63, no pixel above
# z = 4; with the grid's scale doubled under volpath, z_mean -15.1 to -15.5 and 9-10% of pixels
# above z = 4.
def test_beer_renders_grid_media_like_volpath():
    vp = {"type": "volpath", "max_depth": 2}
    a = combine([moments(pm_medium.load_dict(grid_sun_scene(vp, VP_SPP)), s, VP_SPP) for s in (1, 2)])
    b = combine([moments(pm_medium.load_dict(grid_sun_scene(beer(128), LA_SPP)), s, LA_SPP) for s in (3, 4)])
    assert agree(a, b), statistics(a, b)
    wrong = grid_sun_scene(vp, VP_SPP)
    wrong["gas"]["scale"] = 2 * BEER_SCALE
    c = combine([moments(pm_medium.load_dict(wrong), s, VP_SPP) for s in (5, 6)])
    assert not agree(c, b), statistics(c, b)


# -- 2. sigmoid attenuation: exact properties ---------------------------------------------------


@pytest.mark.parametrize("tau", [0.0, 0.5, 1.0, 3.0])
@pytest.mark.parametrize("k1", [1e-3, 0.1, 1.0, 50.0])
def test_sigmoid_transmittance_bounds(k1, tau):
    counts = np.arange(10001)
    got = np.asarray(sigmoid_transmittance(mi.UInt32(counts), k1, tau), np.float64)
    ref = np.exp(-tau * (2.0 / (1.0 + np.exp(-k1 * counts.astype(np.float64))) - 1.0))
    assert np.all(np.isfinite(got))
    assert got[0] == 1.0  # no particles: no attenuation, exactly
    assert np.all(np.diff(got) <= 0.0)  # more particles never attenuate less
    floor = math.exp(-tau)
    assert got.min() >= floor * (1 - 1e-6), (got.min(), floor)  # attenuation <= 1 - exp(-tau)
    assert np.abs(got - ref).max() <= 1e-6
    if tau > 0 and k1 >= 0.1:
        assert got[-1] == pytest.approx(floor, rel=1e-6)  # saturates at exp(-tau)
    if tau > 0:
        assert got[1] < 1.0


ZERO_GAS = dict(seed=11, n=600, k=2, sigma=0.05, spread=0.15, clip=0.5)
BG = 0.5


def zero_scene(spp, integrator=None, gas=True, albedo=0.0, half=0.9, res=24, **gas_kw):
    """Orthographic view down -z onto a constant environment through the gas (a point light
    besides, for in-scattering)."""
    scene = {
        "type": "scene",
        "integrator": integrator or {"type": "lowalbedo"},
        "sensor": orthographic([0, 0, 3], [0, 0, 0], half, res, spp),
        "env": constant_emitter(BG),
        "light": {"type": "point", "position": [1.5, 1.5, 1.5], "intensity": rgb(5.0)},
    }
    if gas:
        scene["gas"] = {
            "type": "particlemap",
            "positions": blobs(**ZERO_GAS),
            "albedo": albedo,
            "scale": 20.0,
            **gas_kw,
        }
        scene["cube"] = null_cube()
    return scene


def footprint_distance(sensor, res, particles):
    """Per pixel, the smallest distance from a particle to any ray of the pixel's footprint
    (orthographic view along -z: rays are parallel, footprints axis-aligned squares in x, y)."""
    o, _ = sensor_rays(sensor, res, sub=2)
    lo, hi = o[..., :2].min(2), o[..., :2].max(2)  # (res, res, 2)
    p = particles[:, :2].astype(np.float64)
    gap = np.maximum(np.maximum(lo[:, :, None, :] - p, p - hi[:, :, None, :]), 0.0)
    return np.sqrt((gap**2).sum(-1)).min(-1)


def test_no_particles_no_attenuation():
    """Sigmoid mode: a ray with no particle within the radius is not attenuated at all.

    (a) pixels whose rays miss the medium's box equal the gas-free scene, with in-scattering on;
    (b) with albedo 0, pixels whose rays cross the box but pass no particle closer than the
    radius equal the gas-free scene too, exactly: f(0) = 0.
    """
    spp, res, radius = 16, 24, 0.03
    integ = {"type": "lowalbedo", "radius": radius, "tau": 2.0, "k1": 0.5, "steps": 16}
    empty = render_checked(pm_medium.load_dict(zero_scene(spp, integ, gas=False)), seed=1)[..., :3]
    assert np.all(empty == np.float32(BG))

    scene = pm_medium.load_dict(zero_scene(spp, integ, albedo=0.8))
    med = scene.shapes()[0].interior_medium()
    lit = render_checked(scene, seed=2)[..., :3]
    o, d = sensor_rays(scene.sensors()[0], res, sub=3)
    lo, hi = box_bounds(med.bbox, pad=1e-3)
    tn, tf = slab(o, d, lo, hi)
    misses = np.all(tn > tf, axis=-1)
    assert 40 < misses.sum() < res * res - 100, misses.sum()
    assert np.all(lit[misses] == empty[misses])
    assert lit[~misses].max() > BG + 0.05  # the gas scatters the point light elsewhere

    scene0 = pm_medium.load_dict(zero_scene(spp, integ, albedo=0.0))
    dark = render_checked(scene0, seed=3)[..., :3]
    dist = footprint_distance(scene0.sensors()[0], res, blobs(**ZERO_GAS))
    clear = (dist > radius + 1e-4) & ~misses
    assert clear.sum() >= 40, clear.sum()  # rays through the box's padding, past every particle
    assert np.all(dark[clear] == empty[clear]), np.abs(dark[clear] - empty[clear]).max()
    hit = dist == 0.0  # every ray of the pixel passes within the radius of some particle
    assert hit.sum() >= 10 and np.all(dark[hit] < BG)


@pytest.mark.parametrize("tau", [0.5, 2.0])
def test_sigmoid_never_below_exp_minus_tau(tau):
    """Albedo 0 (pure attenuation): the sky seen through the gas is never darker than
    exp(-tau) * the sky, and reaches it where the gas is dense and k1 large."""
    spp, radius = 16, 0.03
    floor = math.exp(-tau)
    ratios = {}
    for k1 in (0.01, 1000.0):
        integ = {"type": "lowalbedo", "radius": radius, "tau": tau, "k1": k1, "steps": 8}
        img = render_checked(pm_medium.load_dict(zero_scene(spp, integ, albedo=0.0)), seed=4)[..., :3]
        ratios[k1] = img / BG
        assert ratios[k1].min() >= floor * (1 - 1e-6), (k1, ratios[k1].min(), floor)
        assert ratios[k1].max() <= 1.0 + 1e-6
    assert ratios[1000.0].min() == pytest.approx(floor, rel=1e-5)  # count >= 1 gives f = 1
    assert ratios[0.01].min() > floor * 1.02  # small k1: few particles attenuate little
    assert np.all(ratios[1000.0] <= ratios[0.01] + 1e-6)  # f grows with k1 at fixed count


# -- 3. one ray against a brute-force numpy evaluation of the paper's formulas -------------------

RAY_ORIGIN = np.array([0.1, 0.05, 3.0])
RAY_TARGET = np.array([0.0, 0.0, 0.0])
LIGHT_POS = np.array([1.5, 1.0, 0.5])
LIGHT_I = 10.0
RAY_SCALE, RAY_ALBEDO, RAY_K2, RAY_W1, RAY_NB = 10.0, 0.9, 30.0, 0.5, 8
RAY_SPP = 16384


def ray_scene(integrator, spp=RAY_SPP, res=1, moment=True):
    """Orthographic film with a 1e-5 footprint: every sample of every pixel is (to 1e-5) the
    same ray."""
    return {
        "type": "scene",
        "integrator": {"type": "moment", "nested": integrator} if moment else integrator,
        "sensor": orthographic(RAY_ORIGIN.tolist(), RAY_TARGET.tolist(), 1e-5, res, spp),
        "light": {"type": "point", "position": LIGHT_POS.tolist(), "intensity": rgb(LIGHT_I)},
        "gas": {
            "type": "particlemap",
            "positions": ray_gas(),
            "scale": RAY_SCALE,
            "albedo": RAY_ALBEDO,
            "k2": RAY_K2,
            "w1": RAY_W1,
            "neighbors": RAY_NB,
        },
        "cube": null_cube(),
    }


def ray_gas():
    rng = np.random.default_rng(5)
    return np.clip(rng.normal(0.0, 0.1, (3000, 3)), -0.5, 0.5).astype(np.float32)


class RayReference:
    """The paper's discrete brightness sum along one ray, by brute force in float64."""

    def __init__(self, box):
        self.P = ray_gas().astype(np.float64)
        self.tree = cKDTree(self.P)
        self.lo, self.hi = box
        self.o = RAY_ORIGIN
        self.d = (RAY_TARGET - RAY_ORIGIN) / np.linalg.norm(RAY_TARGET - RAY_ORIGIN)
        t0, t1 = slab(self.o[None], self.d[None], self.lo, self.hi)
        self.s0, self.s1 = float(t0[0]), float(t1[0])

    def rho(self, pts):
        return eq4(self.tree, pts, RAY_NB, RAY_K2, RAY_W1)

    def light(self, p):
        w = LIGHT_POS - p
        dist = np.linalg.norm(w, axis=1)
        return w / dist[:, None], dist

    def counts_to_light(self, p, w, radius):
        """Particles within ``radius`` of the ray p + t w, t >= 0 (the light is outside the box)."""
        out = np.zeros(len(p))
        for a in range(0, len(p), 256):
            v = self.P[None, :, :] - p[a : a + 256, None, :]
            t = np.einsum("mnk,mk->mn", v, w[a : a + 256])
            perp2 = np.einsum("mnk,mnk->mn", v, v) - t * t
            out[a : a + 256] = ((t >= 0) & (perp2 < radius * radius)).sum(1)
        return out

    def sigmoid(self, steps, k1, tau, radius, m=2048):
        """Per jitter xi (a grid of m), the sum over march points of
        T_eye * I_light * phase * sigma_s * dt; also versions with one factor changed."""
        f = lambda c: 2.0 / (1.0 + np.exp(-k1 * c)) - 1.0  # noqa: E731 -- eq. 3
        xi = (np.arange(m) + 0.5) / m
        dt = (self.s1 - self.s0) / steps
        v = self.P - self.o
        t_axis = v @ self.d
        near = np.sort(t_axis[(v * v).sum(1) - t_axis**2 < radius * radius])
        n_total = np.searchsorted(near, self.s1, "right") - np.searchsorted(near, self.s0, "left")
        g = {k: np.zeros(m) for k in ("paper", "no_eye", "no_light", "eye_whole_ray", "no_phase")}
        for i in range(steps):
            t = self.s0 + (i + xi) * dt
            p = self.o + t[:, None] * self.d
            c_eye = np.searchsorted(near, t, "right") - np.searchsorted(near, self.s0, "left")
            w, dist = self.light(p)
            c_light = self.counts_to_light(p, w, radius)
            t_eye, t_light = np.exp(-tau * f(c_eye)), np.exp(-tau * f(c_light))
            sigma_s = RAY_ALBEDO * RAY_SCALE * self.rho(p)
            base = LIGHT_I / dist**2 * sigma_s * dt
            g["paper"] += t_eye * base * t_light / (4 * np.pi)
            g["no_eye"] += base * t_light / (4 * np.pi)
            g["no_light"] += t_eye * base / (4 * np.pi)
            g["eye_whole_ray"] += np.exp(-tau * f(n_total)) * base * t_light / (4 * np.pi)
            g["no_phase"] += t_eye * base * t_light
        return g

    def beer_integral(self, m=4096, shadow_points=256):
        """The single-scattering integral along the ray, in float64 by the midpoint rule:
        int T(s0, t) sigma_s(t) I / dist^2 / (4 pi) T_light(t) dt, T = exp(-optical depth); also
        with the eye or the light attenuation left out ("no_eye", "no_light")."""
        dt = (self.s1 - self.s0) / m
        t = self.s0 + (np.arange(m) + 0.5) * dt
        p = self.o + t[:, None] * self.d
        sigma_t = RAY_SCALE * self.rho(p)
        depth = np.cumsum(sigma_t) * dt - 0.5 * sigma_t * dt  # to each midpoint
        w, dist = self.light(p)
        dts = slab(p, w, self.lo, self.hi)[1] / shadow_points
        tt = (np.arange(shadow_points)[None, :] + 0.5) * dts[:, None]
        q = p[:, None, :] + tt[..., None] * w[:, None, :]
        sig = RAY_SCALE * self.rho(q.reshape(-1, 3)).reshape(tt.shape)
        t_light = np.exp(-sig.sum(1) * dts)
        base = LIGHT_I / dist**2 / (4 * np.pi) * RAY_ALBEDO * sigma_t * dt
        return {
            "exact": float(np.sum(np.exp(-depth) * base * t_light)),
            "no_eye": float(np.sum(base * t_light)),
            "no_light": float(np.sum(np.exp(-depth) * base)),
        }


@pytest.fixture(scope="module")
def ray_ref():
    scene = pm_medium.load_dict(ray_scene({"type": "lowalbedo"}, spp=1))
    med = scene.shapes()[0].interior_medium()
    ref = RayReference(box_bounds(med.bbox))
    # The film's rays are the one ray of the reference (to the 1e-5 footprint).
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.5, mi.Point2f([0.0, 0.5, 1.0], [0.0, 0.5, 1.0]), mi.Point2f(0.5, 0.5))
    d = np.asarray(ray.d, np.float64).T
    o = np.asarray(ray.o, np.float64).T
    assert np.abs(d - ref.d).max() < 1e-6
    off = o - ref.o
    assert np.linalg.norm(off - (off @ ref.d)[:, None] * ref.d, axis=1).max() < 2e-5
    assert 1.0 < ref.s1 - ref.s0 < 2.0  # the ray crosses the whole box
    return ref


def pixel_moments(scene, seed, spp=RAY_SPP):
    img = render_checked(scene, seed=seed)
    m1, m2 = float(img[0, 0, 4]), float(img[0, 0, 7])
    return m1, math.sqrt(max(m2 - m1 * m1, 0.0) / spp)


# Noise: the only randomness in a sample is the jitter xi (a point light is sampled
# deterministically; the footprint is 1e-5), so the moment integrator's standard error of the
# pixel is that of the numpy g(xi) over its grid: measured ratio 0.998-1.004. 16384 spp give a
# relative standard error of 0.06-1.2%. Measured z of lowalbedo against the reference: within
# [-0.85, 0.65] over the 6 cases; each wrong factor ("no_eye", ...) is off by |z| >= 26. The
# reference's own error (a midpoint grid of 2048 jitters on a piecewise smooth g) is below
# 1.8e-4 relative, < 0.02 standard errors (2048 against 8192 grid points).
@pytest.mark.parametrize("steps", [1, 3, pytest.param(8, marks=pytest.mark.slow)])
@pytest.mark.parametrize("k1", [0.01, 0.1])
def test_single_ray_sigmoid(ray_ref, steps, k1):
    tau, radius = 1.5, 0.03
    g = ray_ref.sigmoid(steps, k1, tau, radius)
    integ = {"type": "lowalbedo", "steps": steps, "k1": k1, "tau": tau, "radius": radius}
    got, se = pixel_moments(pm_medium.load_dict(ray_scene(integ)), seed=steps)
    ref = g["paper"].mean()
    se_ref = g["paper"].std() / math.sqrt(RAY_SPP)
    assert 0.5 * se_ref < se < 2.0 * se_ref, (se, se_ref)  # the noise model is the jitter's
    z = (got - ref) / se_ref
    assert abs(z) < 4.0, (got, ref, z)
    # Power: each factor changed shifts the pixel by many standard errors.
    for name in ("no_eye", "no_light", "eye_whole_ray", "no_phase"):
        alt = g[name].mean()
        assert abs(got - alt) > 8 * se_ref, (name, got, alt)


def test_single_ray_sigmoid_reservoir(ray_ref):
    """The paper's march with its shadow rays at two points per segment drawn from a reservoir
    (weights T_eye sigma_s dt): the same sum in expectation as a shadow ray at every point, with
    more noise (the pixel's own standard error, 0.33% relative at 16384 spp). Measured: z = 1.69,
    -2.04, 0.63 for seeds 21-23."""
    steps, k1, tau, radius = 8, 0.1, 1.5, 0.03
    ref = ray_ref.sigmoid(steps, k1, tau, radius)["paper"].mean()
    integ = {"type": "lowalbedo", "steps": steps, "k1": k1, "tau": tau, "radius": radius, "shadow_rays": 2}
    got, se = pixel_moments(pm_medium.load_dict(ray_scene(integ)), seed=21)
    z = (got - ref) / se
    assert abs(z) < 4.0, (got, ref, z)


@pytest.fixture(scope="module")
def beer_integral(ray_ref):
    return ray_ref.beer_integral()


@pytest.mark.parametrize(
    "extra",
    [
        {"steps": 256, "step_depth": 0.02},  # a shadow ray per segment, from a reservoir
        {"steps": 256, "step_depth": 0.02, "shadow_rays": -1},  # one at every point
        {"steps": 256, "step_depth": 0.02, "shadow_rays": 3},
        {},  # the defaults (64 points at most, one per 0.25 of the majorant's optical depth)
    ],
)
def test_single_ray_beer(ray_ref, beer_integral, extra):
    """Beer mode converges to the single-scattering integral along the ray, evaluated by hand
    (the midpoint rule in float64 over cKDTree's eq. 4), whichever points carry shadow rays.

    The march's points are stratified in the majorant's optical depth and its eye attenuation
    is exp(-sum of sigma_t dt over the points before, and xi of the point's own), a quadrature
    whose bias falls with the points' spacing. Measured (seeds 11 and 12): z = 0.10 / -0.70 (one
    shadow ray per segment, relative standard error 0.8%), 1.10 / -0.81 (a shadow ray at every
    point, 0.06%: the quadrature's bias at step_depth 0.02 is below 0.1%), 0.37 / -0.25 (three),
    -0.25 / 1.59 (defaults). Coarser marches show their bias: 4 points z = -5.9 / -5.5, one point
    per unit of majorant depth -3.8 / -2.1. The reference's own error (4096 against 8192
    midpoints) is 8e-6 relative. Power: leaving out the eye or the light attenuation moves the
    reference by many standard errors (asserted).
    """
    g = beer_integral
    got, se = pixel_moments(pm_medium.load_dict(ray_scene({**beer(64), **extra})), seed=11)
    z = (got - g["exact"]) / se
    assert abs(z) < 4.0, f"got {got:.6g}, reference {g['exact']:.6g} (z = {z:.1f})"
    for name in ("no_eye", "no_light"):
        assert abs(got - g[name]) > 8 * se, (name, got, g[name])


# -- 4. degenerate inputs: never NaN/Inf ------------------------------------------------------------


def degenerate_cases():
    rng = np.random.default_rng(3)
    plane = rng.uniform(-0.4, 0.4, (400, 3)).astype(np.float32)
    plane[:, 2] = 0.0  # all particles on the plane z = 0, facing the camera
    dup = np.repeat(np.array([[0.1, -0.1, 0.0]], np.float32), 50, axis=0)
    g = blobs(7, 500, k=3, sigma=0.08, spread=0.2, clip=0.5)
    return {
        "single_particle": (np.array([[0.0, 0.0, 0.0]], np.float32), {"neighbors": 1}),
        "plane": (plane, {}),
        "duplicates": (dup, {}),
        "camera_inside": (g, {}),
        "grazing": (g, {}),
        "zero_scale": (g, {"scale": 0.0}),
    }


def degenerate_scene(positions, mode, sensor, **gas_kw):
    return {
        "type": "scene",
        "integrator": {"type": "lowalbedo", "attenuation": mode, "steps": 16},
        "sensor": sensor,
        "gas": {"type": "particlemap", "positions": positions, "scale": 20.0, **gas_kw},
        "cube": null_cube(),
        "env": constant_emitter(0.2),
        "sun": directional_emitter([0.2, -1, -0.4], 3.0),
        "floor": {
            "type": "rectangle",
            "bsdf": {"type": "diffuse"},
            "to_world": T4().translate([0, -1.5, 0]).rotate([1, 0, 0], -90).scale(4),
        },
    }


@pytest.mark.parametrize("mode", ["sigmoid", "beer"])
@pytest.mark.parametrize("case", list(degenerate_cases()))
def test_degenerate_finite(case, mode):
    positions, gas_kw = degenerate_cases()[case]
    if case == "grazing":  # rays close to the cube's top face y = 1 (exact: test_grazing_rays_finite)
        sensor = perspective([0, 1, 3], [0, 1, 0], 8, 4, fov=40)
    elif case == "camera_inside":
        sensor = perspective([0, 0, 0.2], [0, 0, -1], 8, 4, fov=60, medium={"type": "ref", "id": "gas"})
    else:
        sensor = perspective([0, 0, 3], [0, 0, 0], 8, 4, fov=30)
    scene = pm_medium.load_dict(degenerate_scene(positions, mode, sensor, **gas_kw))
    img = render_checked(scene, seed=1)[..., :3]
    assert img.min() >= 0.0 and img.max() > 0.0
    if case == "camera_inside":
        assert scene.sensors()[0].get_medium() is not None
        # Without the sensor's medium the camera sits in vacuum: no gas before the cube's far face.
        sensor = {k: v for k, v in sensor.items() if k != "medium"}
        vacuum = pm_medium.load_dict(degenerate_scene(positions, mode, sensor, **gas_kw))
        ref = render_checked(vacuum, seed=1)[..., :3]
        assert abs(img.mean() - ref.mean()) > 0.01, (img.mean(), ref.mean())


def test_camera_inside_matches_volpath():
    """Beer mode with the camera inside the gas (sensor medium): the march starts at the lens.

    Noise: 8x8, volpath 256 spp / lowalbedo 64 spp, two seeds each; the variance floor dominates
    lowalbedo's per-pixel standard error (9e-4). Measured with this test's seeds: z_mean 1.1, no
    pixel above z = 4 (with the march's old one-step-beyond depth, see test_single_ray_beer, four
    sets of seeds gave z_mean 0.9 to 1.8).
    """

    def scene(nested, spp):
        return {
            "type": "scene",
            "integrator": {"type": "moment", "nested": nested},
            "sensor": perspective([0.05, 0.0, 0.25], [0, 0, -1], 8, spp, fov=60, medium={"type": "ref", "id": "gas"}),
            "env": constant_emitter(0.2),
            "sun": directional_emitter([0.5, -1, -0.5], 4.0),
            "gas": {"type": "particlemap", "positions": blobs(**BEER_GAS), "scale": 6.0, "albedo": BEER_ALBEDO},
            "cube": null_cube(),
        }

    vp = pm_medium.load_dict(scene({"type": "volpath", "max_depth": 2}, 256))
    la = pm_medium.load_dict(scene(beer(256), 64))
    a = combine([moments(vp, s, 256) for s in (1, 2)])
    b = combine([moments(la, s, 64) for s in (3, 4)])
    assert agree(a, b), statistics(a, b)
    assert abs(a[0].mean() - 0.2) > 0.01  # the gas around the lens matters


@pytest.mark.parametrize("mode", ["sigmoid", "beer"])
def test_grazing_rays_finite(mode):
    """Single exact rays (radiancemeters) along the cube's top face, along its edge, along the
    medium box's top face and edge, and one straight through a particle."""
    gas = blobs(7, 500, k=3, sigma=0.08, spread=0.2, clip=0.5)
    med = medium(gas)
    lo, hi = box_bounds(med.bbox)
    rays = [
        ([-3.0, 1.0, 0.0], [1, 0, 0]),
        ([-3.0, 1.0, 1.0], [1, 0, 0]),
        ([-3.0, float(hi[1]), 0.0], [1, 0, 0]),
        ([-3.0, float(hi[1]), float(hi[2])], [1, 0, 0]),
        ([0.0, float(lo[1]), 3.0], [0, 0, -1]),
        ([*gas[0, :2].tolist(), 3.0], [0, 0, -1]),
    ]
    scene = degenerate_scene(gas, mode, perspective([0, 1, 3], [0, 1, 0], 8, 4, fov=40))
    for i, (o, d) in enumerate(rays):
        scene[f"meter{i}"] = {
            "type": "radiancemeter",
            "origin": o,
            "direction": d,
            "film": film(1),
            "sampler": independent(64),
        }
    scene = pm_medium.load_dict(scene)
    for i in range(len(scene.sensors())):
        img = render_checked(scene, sensor=i, seed=i)
        assert img.min() >= 0.0, (i, img.min())


# -- 5. convergence -----------------------------------------------------------------------------------

CONV = {"k1": 0.1, "tau": 1.5, "radius": 0.03}


def ray_grid(steps, spp, seed):
    """16x16 renders of the single ray (256 independent pixel estimates), sigmoid mode."""
    scene = ray_scene({"type": "lowalbedo", "steps": steps, **CONV}, spp, res=16, moment=False)
    return render_checked(pm_medium.load_dict(scene), seed=seed)[..., 0]


@pytest.fixture(scope="module")
def ray_converged(ray_ref):  # 2-2.5 s: its tests are marked slow
    """The ray's converged pixel: the numpy expectation (sigmoid mode's mean is the same at any
    step count, since each march point's count is exact), checked against a 64-step, 4096-spp
    render of it."""
    ref = ray_ref.sigmoid(8, CONV["k1"], CONV["tau"], CONV["radius"])["paper"].mean()
    scene = ray_scene({"type": "lowalbedo", "steps": 64, **CONV}, spp=4096)
    got, se = pixel_moments(pm_medium.load_dict(scene), seed=77, spp=4096)
    assert abs(got - ref) < 4 * se, (got, ref, se)
    return ref


def rmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


# Sigmoid mode's error is the jitter's variance alone, which stratification shrinks; the pixel
# footprint is a point, so no count varies within a pixel. Measured RMSE over the 256 pixels,
# three seeds: steps 2, 8, 32 at 64 spp: 0.016-0.018, 0.0017-0.0019, 2.3e-4-2.5e-4 (ratios
# 6.9-10); spp 4, 16, 64 at 8 steps: 0.0069-0.0071, 0.0034-0.0035, 0.0018-0.0019 (ratios
# 1.85-2.1, 1/sqrt(spp)). An RMSE over 256 pixels is uncertain by ~4.4%, a ratio of two by ~6%.
@pytest.mark.slow
def test_converges_with_steps_sigmoid(ray_converged):
    errs = [rmse(ray_grid(s, 64, seed=s), ray_converged) for s in (2, 8, 32)]
    assert errs[0] > 3 * errs[1] and errs[1] > 3 * errs[2], errs


@pytest.mark.slow
def test_converges_with_spp_sigmoid(ray_converged):
    errs = [rmse(ray_grid(8, s, seed=s + 1), ray_converged) for s in (4, 16, 64)]
    assert errs[0] > 1.5 * errs[1] and errs[1] > 1.5 * errs[2], errs


def conv_render_beer(steps, spp, seed, step_depth=0.0):
    scene = sun_scene(None, spp)
    # A shadow ray at every point (the reservoir's noise would hide the quadrature's bias).
    scene["integrator"] = {**beer(steps), "step_depth": step_depth, "shadow_rays": -1}
    return render_checked(pm_medium.load_dict(scene), seed=seed)[..., :3]


# Beer mode (16x16 sun scene, a shadow ray at every march point): the quadrature's bias (exp of a
# marched optical depth) must show above the noise, so every render takes 256 spp. Reference 256
# steps, 256 spp; two such references differ by RMSE 6.6e-4-6.9e-4. Measured, two seeds: 2, 8, 32
# points per segment: RMSE 0.0054-0.0069, 0.0017-0.0019, 7.4e-4-9.7e-4 (ratios 3.2-3.7 and
# 1.9-2.3, the last near the noise floor); at most 256 points, one per 2, 0.5 and 0.125 of the
# majorant's optical depth: 0.0025-0.0026, 0.0012-0.0014, 7.7e-4-7.8e-4 (ratios 1.8-2.0 and
# 1.6-1.8).
@pytest.mark.slow
def test_converges_with_steps_beer():
    ref = conv_render_beer(256, 256, seed=100)
    errs = [rmse(conv_render_beer(s, 256, seed=s), ref) for s in (2, 8, 32)]
    assert errs[0] > 1.5 * errs[1] and errs[1] > 1.5 * errs[2], errs
    errs = [rmse(conv_render_beer(256, 256, seed=s, step_depth=sd), ref) for s, sd in ((1, 2.0), (2, 0.5), (3, 0.125))]
    assert errs[0] > 1.4 * errs[1] and errs[1] > 1.4 * errs[2], errs


# -- 6. surfaces: floor and area lights --------------------------------------------------------------

SURF_RES = 24
SURF_RADIUS = 0.03
TOP = dict(centre=np.array([0.4, 1.2, 0.3]), half=0.2)  # facing down
BACK = dict(centre=np.array([0.0, 0.1, -1.3]), half=(1.8, 0.45))  # facing +z, seen by the camera
BACK_L = 1.0


def surf_gas():
    return blobs(21, 800, k=2, sigma=0.06, spread=0.1, clip=0.5)


def surf_scene(nested, spp, gas=True):
    scene = {
        "type": "scene",
        "integrator": {"type": "moment", "nested": nested},
        "sensor": perspective([0, 0.6, 3.4], [0, -0.45, 0], SURF_RES, spp, fov=50),
        "env": constant_emitter(0.05),
        "top": {
            "type": "rectangle",
            "to_world": T4().translate(TOP["centre"].tolist()).rotate([1, 0, 0], 90).scale(TOP["half"]),
            "emitter": {"type": "area", "radiance": rgb(32.0)},
        },
        "back": {
            "type": "rectangle",
            "to_world": T4().translate(BACK["centre"].tolist()).scale([*BACK["half"], 1]),
            "bsdf": {"type": "diffuse", "reflectance": rgb(0.0)},
            "emitter": {"type": "area", "radiance": rgb(BACK_L)},
        },
        "floor": {
            "type": "rectangle",
            "to_world": T4().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(3),
            "bsdf": {"type": "diffuse", "reflectance": rgb(0.5)},
        },
    }
    if gas:
        scene["gas"] = {"type": "particlemap", "positions": surf_gas(), "scale": 20.0, "albedo": 0.3}
        scene["cube"] = null_cube(to_world=T4().scale(0.75))
    return scene


def count_near_segments(a, b, particles, radius):
    """Particles within ``radius`` of each segment a -> b ((M, 3) each), brute force."""
    P = particles.astype(np.float64)
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    u = seg / length[:, None]
    v = P[None] - a[:, None]
    t = np.einsum("mnk,mk->mn", v, u)
    perp2 = np.einsum("mnk,mnk->mn", v, v) - t * t
    return ((t >= 0) & (t <= length[:, None]) & (perp2 < radius * radius)).sum(1)


def rect_lit_past_particles(p, centre, half, normal_axis, particles, radius):
    """For floor points p ((M, 3)): True where no segment from p to any point of the light
    rectangle passes within ``radius`` of a particle (sigmoid mode: no shadow at all), tested
    conservatively by projecting each particle and its cylinder from p onto the light's plane."""
    hx, hy = (half, half) if np.isscalar(half) else half
    axes = [ax for ax in range(3) if ax != normal_axis]
    u = particles.astype(np.float64)[None] - p[:, None]  # (M, N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (centre[normal_axis] - p[:, None, normal_axis]) / u[..., normal_axis]
        cos = np.abs(u[..., normal_axis]) / np.linalg.norm(u, axis=-1)
    between = np.isfinite(s) & (s >= 1.0)  # the particle lies between p and the light's plane
    s = np.where(between, s, 0.0)
    x = p[:, None] + s[..., None] * u
    # The cylinder's cross-section seen from p, on the (oblique) plane: r s / cos, 1.5x of it.
    grow = 1.5 * radius * s / np.where(between, cos, 1.0) + 0.01
    near = (np.abs(x[..., axes[0]] - centre[axes[0]]) < hx + grow) & (
        np.abs(x[..., axes[1]] - centre[axes[1]]) < hy + grow
    )
    return ~np.any(between & near, axis=1)


def surf_masks(sensor, box):
    """Per pixel: floor_clear (floor seen past the gas's box, lit past every particle),
    floor_shadow (floor point whose path to the top light's centre passes >= 15 particles),
    light_clear / light_through (the back light seen past the box / through >= 10 particles)."""
    o, d = sensor_rays(sensor, SURF_RES, sub=3)
    lo, hi = box[0] - 0.02, box[1] + 0.02
    tn, tf = slab(o, d, lo, hi)
    sees_box = np.any((tn <= tf) & (tf > 0), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 1] < 0, (-1.0 - o[..., 1]) / d[..., 1], np.inf)
    p_floor = o + np.where(np.isfinite(t_floor), t_floor, 0.0)[..., None] * d
    on_floor = np.isfinite(t_floor) & (np.abs(p_floor[..., 0]) < 3) & (np.abs(p_floor[..., 2]) < 3)
    t_back = (BACK["centre"][2] - o[..., 2]) / d[..., 2]
    p_back = o + t_back[..., None] * d
    on_back = (
        (t_back > 0)
        & (np.abs(p_back[..., 0] - BACK["centre"][0]) < BACK["half"][0])
        & (np.abs(p_back[..., 1] - BACK["centre"][1]) < BACK["half"][1])
    )
    floor_first = on_floor & ~(on_back & (t_back < t_floor))
    back_first = on_back & ~(on_floor & (t_floor < t_back))
    particles = surf_gas()
    pf = p_floor.reshape(-1, 3)
    lit = np.ones(len(pf), bool)
    for light, axis in ((TOP, 1), (BACK, 2)):
        lit &= rect_lit_past_particles(pf, light["centre"], light["half"], axis, particles, SURF_RADIUS)
    lit = lit.reshape(p_floor.shape[:3])
    floor_clear = np.all(floor_first & lit, -1) & ~sees_box
    centre = (slice(None), slice(None), 4)  # the pixel's central ray
    pc = p_floor[centre].reshape(-1, 3)
    n_top = count_near_segments(pc, np.broadcast_to(TOP["centre"], pc.shape), particles, SURF_RADIUS)
    floor_shadow = np.all(floor_first, -1) & (n_top.reshape(SURF_RES, SURF_RES) >= 8)
    oc, pb = o[centre].reshape(-1, 3), p_back[centre].reshape(-1, 3)
    n_eye = count_near_segments(oc, pb, particles, SURF_RADIUS).reshape(SURF_RES, SURF_RES)
    light_clear = np.all(back_first, -1) & ~sees_box
    light_through = np.all(back_first, -1) & (n_eye >= 6)
    return floor_clear, floor_shadow, light_clear, light_through


# Noise (24x24; lowalbedo 32 spp and direct 128 spp, two seeds each; three sets of seeds):
# lowalbedo seed vs seed z_mean -1.3 to 1.0, rms z 0.87-0.92; direct -1.8 to 1.5, rms 0.80-0.83.
# On the 135 floor_clear pixels (mean 0.143, per-pixel standard error 0.017) lowalbedo vs
# direct: z_mean -1.3 to 0.0, no pixel above z = 4. The gas hides part of the dim environment
# (0.05) from those floor points: < 3e-4 of a pixel, far below its standard error.
# Shadow: floor_shadow pixels at 0.56-0.58 of direct's; light_through pixels at most 0.45.
@pytest.fixture(scope="module")
def surf_renders():
    integ = {"type": "lowalbedo", "tau": 3.0, "k1": 0.2, "steps": 32, "radius": SURF_RADIUS}
    la = pm_medium.load_dict(surf_scene(integ, 32))
    di = pm_medium.load_dict(surf_scene({"type": "direct"}, 128, gas=False))
    med = next(s.interior_medium() for s in la.shapes() if s.interior_medium() is not None)
    masks = surf_masks(la.sensors()[0], box_bounds(med.bbox))
    return (combine([moments(la, s, 32) for s in (1, 2)]), combine([moments(di, s, 128) for s in (3, 4)]), masks)


def test_floor_matches_direct_away_from_gas(surf_renders):
    la, di, (floor_clear, *_) = surf_renders
    assert floor_clear.sum() >= 100, floor_clear.sum()
    assert agree(la, di, floor_clear), statistics(la, di, floor_clear)
    assert di[0][floor_clear].mean() > 0.08  # lit floor, not just the environment


def test_gas_casts_shadow(surf_renders):
    la, di, (floor_clear, floor_shadow, _, _) = surf_renders
    assert floor_shadow.sum() >= 4, floor_shadow.sum()
    assert la[0][floor_shadow].mean() < 0.8 * di[0][floor_shadow].mean(), (
        la[0][floor_shadow].mean(),
        di[0][floor_shadow].mean(),
    )


def test_emitter_seen_through_gas(surf_renders):
    la, di, (_, _, light_clear, light_through) = surf_renders
    assert light_clear.sum() >= 10 and light_through.sum() >= 3, (light_clear.sum(), light_through.sum())
    # Past the gas's box: the emitter's radiance exactly (black BSDF: nothing else adds).
    assert np.all(la[0][light_clear] == np.float32(BACK_L)), la[0][light_clear]
    assert np.all(di[0][light_clear] == np.float32(BACK_L))
    # Through the gas: attenuated (sigmoid: down to exp(-3) of it), in-scattering besides.
    assert np.all(la[0][light_through] < 0.85 * BACK_L), la[0][light_through]
    assert np.all(la[0][light_through] >= math.exp(-3.0) * BACK_L * (1 - 1e-6))


# -- 7. two particlemap media --------------------------------------------------------------------------


def two_media_scene(which, mode, spp):
    scene = {
        "type": "scene",
        "integrator": {
            "type": "moment",
            "nested": {"type": "lowalbedo", "attenuation": mode, "steps": 32, "k1": 0.1, "tau": 1.5},
        },
        "sensor": perspective([0, 0, 4], [0, 0, 0], 32, spp, fov=45, h=16),
        "env": constant_emitter(0.1),
        "sun": directional_emitter([0.5, -1, -0.5], 4.0),
    }
    for name, x, seed in (("left", -0.8, 31), ("right", 0.8, 32)):
        if name in which:
            scene[name] = {
                "type": "particlemap",
                "scale": 20.0,
                "albedo": 0.8,
                "positions": blobs(seed, 600, k=2, sigma=0.05, spread=0.15, clip=0.5) * 1.2 + np.float32([x, 0, 0]),
            }
            scene[name + "_cube"] = null_cube(name, T4().translate([x, 0, 0]).scale(0.6))
    return pm_medium.load_dict(scene)


@pytest.mark.parametrize("mode", ["sigmoid", "beer"])
def test_two_media(mode):
    """Both media render, each as it does alone (the light reaches neither through the other).

    Noise: 32x16, 32 spp; each half against the single-medium render, two sets of seeds:
    z_mean -1.2 to 1.0, rms z 0.35-0.50, no pixel above z = 4.
    """
    spp = 32
    both = moments(two_media_scene(("left", "right"), mode, spp), 1, spp)
    left = moments(two_media_scene(("left",), mode, spp), 2, spp)
    right = moments(two_media_scene(("right",), mode, spp), 3, spp)
    half = np.zeros((16, 32), bool)
    half[:, :16] = True
    assert agree(both, left, half), statistics(both, left, half)
    assert agree(both, right, ~half), statistics(both, right, ~half)
    m = both[0]
    assert m[:, :16].max() > 0.15 and m[:, 16:].max() > 0.15, (m[:, :16].max(), m[:, 16:].max())
    assert np.all(m[:, 15:17] == np.float32(0.1))  # between the cubes: the environment only


# -- 8. bad parameters ---------------------------------------------------------------------------------

BAD = [
    ({"k1": 0.0}, r"'k1' = 0\.0 must be finite and > 0"),
    ({"k1": -1.0}, r"'k1' = -1\.0"),
    ({"k1": float("nan")}, r"'k1' = nan"),
    ({"radius": 0.0}, r"'radius' = 0\.0 must be finite and > 0"),
    ({"radius": -0.1}, r"'radius' = -0\.1"),
    ({"steps": 0}, r"'steps' = 0 must be in \[1, 65536\]"),
    ({"steps": -4}, r"'steps' = -4"),
    ({"steps": 2.5}, r"'steps' = 2\.5 must be an integer"),
    ({"steps": 65537}, r"'steps' = 65537 must be in \[1, 65536\]"),
    ({"attenuation": "linear"}, r"'attenuation' = 'linear' is not one of sigmoid, beer"),
    ({"tau": -1.0}, r"'tau' = -1\.0 must be finite and >= 0"),
    ({"tau": float("inf")}, r"'tau' = inf"),
    ({"step_size": -0.5}, r"'step_size' = -0\.5"),
    ({"max_segments": 0}, r"'max_segments' = 0"),
    ({"shadow_rays": 0}, r"'shadow_rays' = 0 must be -1 \(every march point\) or >= 1"),
    ({"shadow_rays": -2}, r"'shadow_rays' = -2"),
    ({"step_depth": -0.1}, r"'step_depth' = -0\.1 must be finite and >= 0"),
]


@pytest.mark.parametrize("extra, msg", BAD, ids=[f"{next(iter(e))}={list(e.values())[0]}" for e, _ in BAD])
def test_bad_parameters(extra, msg):
    with pytest.raises(Exception, match=msg):
        mi.load_dict({"type": "lowalbedo", **extra})


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"attenuation": "beer"},
        {"tau": 0.0},
        {"k1": 5.0, "radius": 0.01},
        {"steps": 1},
        {"step_size": 0.01},
        {"hide_emitters": True},
        {"attenuation": "beer", "shadow_rays": -1, "step_depth": 0.0},
        {"shadow_rays": 4},
    ],
)
def test_good_parameters(extra):
    assert "LowAlbedoIntegrator" in str(mi.load_dict({"type": "lowalbedo", **extra}))


@pytest.mark.parametrize("mode", ["sigmoid", "beer"])
def test_step_size_far_below_the_gas_is_refused_before_marching(mode):
    """A step_size that would put millions of march points across the gas raises when the render
    starts, naming the parameter, the medium and the step that would do (it marched for hours)."""
    scene = sun_scene(None, 1, res=4)
    scene["integrator"] = {"type": "lowalbedo", "attenuation": mode, "step_size": 1e-9}
    with pytest.raises(Exception) as info:
        mi.render(pm_medium.load_dict(scene))
    e = info.value
    while e.__cause__ is not None:  # Dr.Jit wraps it in a "see above"
        e = e.__cause__
    assert re.search(
        r"'step_size' = 1e-09 gives up to .* march points .*more than 65536; use a step_size of at least", str(e)
    ), e


def test_max_segments_counts_null_surfaces_crossed(gas):
    """'max_segments' is the number of null surfaces an eye ray may cross, as documented: the
    gas's null cube has two faces on every ray through it, so 2 renders the default's image bit
    for bit, and 1 stops each ray at the back face, leaving out exactly the environment seen
    through the cube: the image with hide_emitters (1 once rendered black, and 2 hid it)."""

    def image(**extra):
        scene = {
            "type": "scene",
            "integrator": {"type": "lowalbedo", **extra},
            "gas": {"type": "particlemap", "positions": gas, "scale": 10.0},
            "cube": null_cube("gas"),
            "sensor": perspective([0, 0, 2.6], [0, 0, 0], 8, 4),
            "env": constant_emitter(0.5),
            "sun": directional_emitter([0.3, -1, -1], 1.0),
        }
        return render_checked(pm_medium.load_dict(scene), seed=2)

    default = image()
    np.testing.assert_array_equal(image(max_segments=2), default)
    np.testing.assert_array_equal(image(max_segments=1), image(hide_emitters=True))
    assert image(max_segments=1).mean() > 0.02 and default.mean() > image(max_segments=1).mean() + 0.1


# -- 9. another variant ----------------------------------------------------------------------------------


def variant_renders():
    """Both attenuation modes on the 8x8 sun scene (64 spp, 32 steps, seed 1) in the current
    variant: mode -> the (8, 8) image's mean over its channels."""
    out = {}
    for mode in ("sigmoid", "beer"):
        scene = sun_scene(None, 64, res=8)
        scene["integrator"] = {"type": "lowalbedo", "attenuation": mode, "steps": 32}
        out[mode] = render_checked(pm_medium.load_dict(scene), seed=1).mean(-1)
    return out


MONO_SCRIPT = r"""
import json, sys
import mitsuba as mi
mi.set_variant("llvm_ad_mono")
sys.path.insert(0, sys.argv[1])
import pm_medium
from test_lowalbedo import variant_renders
pm_medium.register()
print("RESULT " + json.dumps({mode: img.tolist() for mode, img in variant_renders().items()}))
"""


def check_mono_against_rgb(mono, rgb_imgs):
    for mode in rgb_imgs:
        m = np.asarray(mono[mode], np.float64)
        assert np.all(np.isfinite(m)), mode
        assert m.shape == rgb_imgs[mode].shape == (8, 8)
        # Grey scene, same seed: measured identical to float rounding (rel. 1e-7).
        assert np.abs(m - rgb_imgs[mode]).max() <= 1e-4 * rgb_imgs[mode].max(), (mode, np.abs(m - rgb_imgs[mode]).max())


def test_mono_variant_fresh_process():
    """llvm_ad_mono as the process's first variant: it renders, and matches llvm_ad_rgb."""
    import json

    mono = json.loads(script_result(run_python(MONO_SCRIPT)))
    check_mono_against_rgb(mono, variant_renders())


SWITCH_SCRIPT = r"""
import json, sys
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
sys.path.insert(0, sys.argv[1])
import pm_medium
from test_lowalbedo import variant_renders
pm_medium.register()
rgb = variant_renders()
try:
    mi.set_variant("llvm_ad_mono")
    pm_medium.register()
    mono = variant_renders()
finally:
    mi.set_variant("llvm_ad_rgb")
    pm_medium.register()
out = {"rgb": {k: v.tolist() for k, v in rgb.items()}, "mono": {k: v.tolist() for k, v in mono.items()}}
out["variant"] = mi.variant()
out["rgb_again"] = variant_renders()["beer"].tolist()  # the restored variant still renders
print("RESULT " + json.dumps(out))
"""


def test_mono_variant_after_rgb():
    """Switching to llvm_ad_mono in a process that has already rendered llvm_ad_rgb, then back:
    mono renders both modes and matches llvm_ad_rgb, and the session's variant is restored and
    renders again.

    A regression test for the variant switch: the two variants share Mitsuba's BoundingBox3f
    binding, whose ray_intersect accepts only the first-loaded variant's Ray3f ("incompatible
    function arguments"), so the medium's box test is its own slab test
    (``ParticleMapMedium.ray_interval``, ``pm_medium.geometry.ray_box``), which this exercises
    through the integrator's march and shadow rays. In a process of its own: one full-suite run
    died with SIGABRT inside this test's first render when it ran in pytest's process, and a
    native abort there ends the whole run with no report.
    """
    import json

    out = json.loads(script_result(run_python(SWITCH_SCRIPT)))
    rgb = {k: np.asarray(v, np.float64) for k, v in out["rgb"].items()}
    check_mono_against_rgb(out["mono"], rgb)
    assert out["variant"] == "llvm_ad_rgb"
    np.testing.assert_array_equal(np.asarray(out["rgb_again"]), rgb["beer"])


GC_SCRIPT = r"""
import gc, sys
import numpy as np
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
sys.path.insert(0, sys.argv[1])
import pm_medium
from helpers import T4, blobs, look_at, perspective
from pm_medium.integrators.lowalbedo import integrator_class
pm_medium.register()
gas = blobs(21, 1500, k=3, sigma=0.08, spread=0.2, clip=0.5)


def scene(albedo):
    return pm_medium.load_dict({
        "type": "scene",
        "integrator": {"type": "lowalbedo", "attenuation": "beer", "steps": 16},
        "sensor": perspective([0, 0, 3], [0, 0, 0], 12, 64, fov=35),
        "light": {"type": "rectangle", "emitter": {"type": "area", "radiance": 6.0},
                  "to_world": look_at([0.5, 2.0, 0.5], [0, 0, 0], up=[0, 0, 1])},
        "box": {"type": "cube", "to_world": T4().scale(0.9), "bsdf": {"type": "null"},
                "interior": {"type": "particlemap", "positions": gas, "scale": 10.0, "albedo": albedo}},
    })


final = scene(0.9)
for i in range(2):  # earlier scenes, rendered, then left in reference cycles (garbage)
    s = scene(0.1 * i)
    mi.render(s, spp=4)
    cycle = [s]
    cycle.append(cycle)
    del s, cycle
cls = integrator_class()
direct_surface = cls.direct_surface


def hooked(self, *args, **kwargs):
    # Between the trace's first and second Emitter::eval: collect at nearly every allocation.
    gc.set_threshold(1, 1, 1)
    return direct_surface(self, *args, **kwargs)


cls.direct_surface = hooked
img = np.asarray(mi.render(final, spp=4, seed=12345))
gc.set_threshold(700, 10, 10)
print("RESULT", bool(np.isfinite(img).all()), float(img.mean()))
"""


def test_collection_mid_trace_does_not_abort():
    """A garbage collection that frees an earlier scene's emitter in the middle of a kernel's
    trace (Python's automatic collector, made to run there) leaves the render intact. It made
    Dr.Jit emit one callable twice ("invalid redefinition of function"), and Dr.Jit aborted the
    process: two full test runs died so, in this file's emitter tests. The integrators' traces
    now run with automatic collection paused (``pm_medium._trace``). In a process of its own,
    since the failure is an abort; fails before."""
    out = run_python(GC_SCRIPT)
    finite, mean = script_result(out).split()
    assert finite == "True" and float(mean) > 0.0, out[-500:]


# -- every kind of Mitsuba emitter lights the gas --------------------------------------------------

EMITTERS = {
    "point": {"type": "point", "position": [1.5, 2.0, 1.0], "intensity": 8.0},
    "spot": {"type": "spot", "to_world": None, "intensity": 20.0, "cutoff_angle": 30.0},
    "directional": {"type": "directional", "direction": [-1.0, -1.0, -0.5], "irradiance": 3.0},
    "area": {"type": "rectangle", "emitter": {"type": "area", "radiance": 6.0}},
    "constant": {"type": "constant", "radiance": 1.0},
    "envmap": {"type": "envmap"},
}


def emitter_dict(name):
    e = dict(EMITTERS[name])
    if name == "spot":
        e["to_world"] = look_at([1.5, 2.0, 1.0], [0, 0, 0])
    if name == "area":
        e["to_world"] = look_at([0.5, 2.0, 0.5], [0, 0, 0], up=[0, 0, 1])
    if name == "envmap":  # a small HDR sky: brighter above the horizon
        sky = np.ones((8, 16, 3), np.float32) * 0.2
        sky[:4] = 2.0
        e["bitmap"] = mi.Bitmap(sky)
    return e


@pytest.mark.parametrize("mode", ["sigmoid", "beer"])
@pytest.mark.parametrize("name", sorted(EMITTERS))
def test_every_emitter_lights_the_gas(name, mode):
    """Through emitter sampling each emitter type scatters light off the gas: the gas region is
    brighter with albedo 0.9 than with albedo 0 (same seed), and every image is finite.
    Measured (4x4 centre pixels, 64 spp): the lit gas is 0.033 (point, beer) to 1.78 (envmap,
    sigmoid) against 0 for the light-only emitters and about half for the background-filling
    ones, so the margin (0.01 + 20% of the dark value) fails only if the gas is not lit."""
    gas = blobs(21, 1500, k=3, sigma=0.08, spread=0.2, clip=0.5)
    imgs = []
    for albedo in (0.0, 0.9):
        scene = pm_medium.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "lowalbedo", "attenuation": mode, "steps": 16},
                "sensor": perspective([0, 0, 3], [0, 0, 0], 12, 64, fov=35),
                "light": emitter_dict(name),
                "box": {
                    "type": "cube",
                    "to_world": T4().scale(0.9),
                    "bsdf": {"type": "null"},
                    "interior": {"type": "particlemap", "positions": gas, "scale": 10.0, "albedo": albedo},
                },
            }
        )
        imgs.append(render_checked(scene, seed=3))
    centre = (slice(4, 8), slice(4, 8))
    dark, lit = imgs[0][centre].mean(), imgs[1][centre].mean()
    assert lit > dark + 0.01 + 0.2 * max(dark, 0.0), (name, mode, dark, lit)
