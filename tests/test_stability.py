"""Stability where each method fails (issue 9), against references we did not write.

* The grid: a filament thinner than a voxel, in a close-up. Mitsuba's ``heterogeneous`` +
  ``gridvolume`` holding the voxelised density, at 32^3, 64^3, 128^3, against a numpy
  single-scattering evaluation (eq. 4 from ``scipy.spatial.cKDTree``, integrated along each
  ray); each image's error split into noise (two seeds) and bias.
* The particle map at its edges: neighbors = 1, neighbors = particle count, three particles (with neighbors 3 and 8),
  thousands of exact duplicates, all particles on a plane, a tiny cluster in a huge box, an
  optically thick gas, coordinates far from the origin (float32), a camera inside the gas, rays
  grazing the box and a null cube's face, a floor through the gas. References: eq. 4 from
  cKDTree, Mitsuba's grid medium at a resolution shown converged (64^3 and 128^3 agree), Mitsuba's
  homogeneous medium (the thick limit), Mitsuba's ``BoundingBox3f.ray_intersect``.

Every render here is checked to be finite (``render_stats.moments``). Time bounds: each render
test measures its own wall time and asserts a bound of about 10x what it took on this project's
2-core machine (measured figures beside each bound), so a hang or a 10x slowdown fails. The
whole file took about 60 s there.

Noise statistics (``render_stats``): per-pixel z above 4 in at most 1% of pixels, image means
within 4 standard errors (``agree``); the noise figures measured for each scene are beside it.
"""

from __future__ import annotations

import math
import time
import warnings

import mitsuba as mi
import numpy as np
import pytest

import pm_medium
from pm_medium.media.particlemap import MAX_FLOAT32_DELTA, float32_resolution
from pm_medium.tools.voxelise import grid_medium_dict, voxelise

from helpers import (
    P3,
    T4,
    V3,
    blobs,
    box_bounds,
    box_points,
    constant_emitter,
    directional_emitter,
    eq4_reference,
    medium,
    null_cube,
    orthographic,
    perspective,
    rgb,
)
from render_stats import agree, assert_seed_noise, combine, moments, statistics

pytestmark = pytest.mark.usefixtures("registered")

VOLPATH2 = {"type": "volpath", "max_depth": 2}  # single scattering (null surfaces do not count)
BEER = {"type": "lowalbedo", "attenuation": "beer"}
SIGMOID = {"type": "lowalbedo"}


# -- helpers (local to this file) -----------------------------------------------------------------


def pm_dict(positions, **kw):
    """A ``particlemap`` medium dict over numpy ``positions``."""
    return {"type": "particlemap", "positions": positions, **kw}


def grid_dict(positions, res, **kw):
    """Mitsuba's ``heterogeneous`` medium holding the particle map's eq. 4 voxelised at res^3
    (cell centres, trilinear), same scale and albedo."""
    grid, bbox, _ = voxelise(medium(positions, **kw).density, res)
    return grid_medium_dict(grid, bbox, kw.get("scale", 1.0), kw.get("albedo", 0.75))


def render_runs(scene, spp, seeds=(1, 2)):
    """``moments`` of ``scene`` (a dict with a ``moment`` integrator) for each seed, and the
    wall time of the load and all renders."""
    t0 = time.perf_counter()
    sc = pm_medium.load_dict(scene)
    runs = [moments(sc, s, spp) for s in seeds]
    return runs, time.perf_counter() - t0


def moment_of(nested):
    return {"type": "moment", "nested": nested}


def lit_scene(
    interior, spp, nested=VOLPATH2, res=16, origin=(0, 0, 2.6), fov=35.0, cube=None, env=0.05, sun=12.0, **extra
):
    """The gas as the interior of a null cube, seen by a perspective camera, under a dim
    environment and the sun; ``extra`` entries are added to the scene."""
    return {
        "type": "scene",
        "integrator": moment_of(nested),
        "sensor": perspective(list(origin), [0, 0, 0], res, spp, fov=fov),
        "env": constant_emitter(env),
        "sun": directional_emitter([0.3, -1, -1], sun),
        "cube": cube or null_cube(interior),
        **extra,
    }


def blocks(m, b=4):
    """(mean, variance) per pixel -> per b x b block of pixels."""
    mu, var = m
    h, w = mu.shape
    return mu.reshape(h // b, b, w // b, b).mean((1, 3)), var.reshape(h // b, b, w // b, b).sum((1, 3)) / b**4


def assert_agree(a_runs, b_runs, label, block=1):
    """Two renders (lists of ``moments``) agree within noise, per pixel or per block of pixels.

    Blocks for lowalbedo against volpath: where the gas is thin, a pixel of volpath at 64 spp
    that saw no scattering event has a low mean and a low variance estimate, and the per-pixel
    test then fails on noise (measured: 12 of 256 pixels above z = 4 for one seed pair of the
    three-particle gas, 1 for another); 4x4 blocks pool the samples (rms z 1.0 for both)."""
    a, b = combine(a_runs), combine(b_runs)
    if block > 1:
        a, b = blocks(a, block), blocks(b, block)
    print(label, "(fraction |z| > 4, z of the means, rms z):", statistics(a, b))  # shown with -s
    assert agree(a, b), (label, statistics(a, b))


# -- 1. the grid: a filament thinner than a voxel --------------------------------------------------

# A filament: a line of particles 0.002 apart along x, gently curved (so voxel alignment varies
# along it), k2 = 150: eq. 4 falls to half within about 0.005 of the axis. Its box (x +-0.46,
# y and z +-0.065) gives voxels of 0.029 x 0.026 at 32^3, 0.014 at 64^3, 0.007 at 128^3; the
# close-up's pixels are 0.0037 wide. Orthographic view along -z, the sun shining along -z too:
# then the light reaching a point and the view from it cross the same column, and single
# scattering has a closed form per ray, L = albedo E / (4 pi) (1 - exp(-2 tau)) / 2 with
# tau = scale * integral of rho dz: the numpy reference integrates eq. 4 (cKDTree) along z by the
# trapezoid rule on 64 points and averages 4x4 rays per pixel (box filter). Against 8x8 rays
# and 192 points its mean squared error is 1.3e-10, below every bias below by 1000x.
FIL_K2, FIL_SCALE, FIL_ALBEDO, FIL_E = 150.0, 60.0, 0.8, 3.0
FIL_RES, FIL_HALF, FIL_SPP = 32, 0.06, 1024


def filament():
    x = np.arange(-0.4, 0.4, 0.002)
    return np.stack([x, 0.004 * np.sin(9 * x) + 0.0013, 0.003 * np.cos(7 * x)], 1).astype(np.float32)


def filament_scene(interior, spp):
    return {
        "type": "scene",
        "integrator": VOLPATH2,
        "sensor": orthographic([0, 0, 2], [0, 0, 0], FIL_HALF, FIL_RES, spp),
        "sun": directional_emitter([0, 0, -1], FIL_E),
        "cube": null_cube(interior),
    }


def filament_reference(particles, bbox, sub=4, nz=64):
    """Single scattering per pixel, (row, column) as Mitsuba's film: row 0 is +y, columns +x."""
    lo, hi = box_bounds(bbox)
    n = FIL_RES * sub
    u = (np.arange(n) + 0.5) / n * 2 * FIL_HALF - FIL_HALF
    zs = np.linspace(lo[2], hi[2], nz)
    X, Y, Z = np.meshgrid(u, u, zs, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    rho = eq4_reference(particles, pts, 8, FIL_K2, 0.5).reshape(n, n, nz)
    tau = FIL_SCALE * np.trapezoid(rho, zs, axis=2)
    f = FIL_ALBEDO * FIL_E / (4 * np.pi) * (1 - np.exp(-2 * tau)) / 2
    return f.reshape(FIL_RES, sub, FIL_RES, sub).mean((1, 3)).T[::-1]


def bias_and_noise(a, b, ref):
    """Per-pixel means over the image: (bias^2, its standard error, noise), from two seeds a, b.

    E[((a+b)/2 - ref)^2] = bias^2 + var/2 and E[(a-b)^2]/4 = var/2, so bias^2 is their
    difference; noise is var/2, the variance of the two seeds' mean."""
    terms = ((a + b) / 2 - ref) ** 2 - (a - b) ** 2 / 4
    return float(terms.mean()), float(terms.std() / math.sqrt(terms.size)), float(np.mean((a - b) ** 2) / 4)


# Measured (32x32, 1024 spp, seeds 1 and 2; bias^2 +- its standard error, noise = variance of the
# two seeds' mean, per pixel; the reference's mean pixel value is 0.0161, so its square 2.6e-4):
#   particle map  bias^2 1.0e-7 +- 1.0e-7 (zero within 1 s.e.), noise 9.8e-7
#   grid 32^3     bias^2 1.08e-4 +- 5e-6, noise 1.4e-6: image mean 0.0233, 44% too bright
#   grid 64^3     bias^2 1.25e-5 +- 1e-6
#   grid 128^3    bias^2 5.1e-7 +- 1.2e-7 (below the noise at 1024 spp)
#   grid 256^3    bias^2 2.1e-7 +- 1.1e-7 (not rendered here)
# Ratios 32/64 = 8.6, 64/128 = 25. At 256 spp the same figures: 1.6e-7 +- 3.8e-7 (map),
# 1.14e-4, 1.30e-5, 6.2e-7. Cost: 5 s with the grids and the reference.
@pytest.fixture(scope="module")
def filament_errors():
    fil = filament()
    kw = {"k2": FIL_K2, "scale": FIL_SCALE, "albedo": FIL_ALBEDO}
    ref = filament_reference(fil, medium(fil, **kw).bbox)
    media = {"map": pm_dict(fil, **kw), **{r: grid_dict(fil, r, **kw) for r in (32, 64, 128)}}
    out = {}
    for name, med in media.items():
        t0 = time.perf_counter()
        scene = pm_medium.load_dict(filament_scene(med, FIL_SPP))
        a, b = (np.asarray(mi.render(scene, seed=s), np.float64)[..., 0] for s in (1, 2))
        assert np.isfinite(a).all() and np.isfinite(b).all(), name
        out[name] = bias_and_noise(a, b, ref) + (time.perf_counter() - t0,)
        print("filament", name, "bias^2, s.e., noise, seconds:", out[name], a.mean(), ref.mean())
    return out


def test_filament_particle_map_unbiased(filament_errors):
    b2, se, noise, seconds = filament_errors["map"]
    assert abs(b2) < 3 * se + 1e-8, filament_errors["map"]  # zero within 3 standard errors
    assert b2 < 0.2 * noise, filament_errors["map"]
    assert seconds < 30, seconds  # measured 2.1 s


def test_filament_grid_bias_exceeds_noise_and_shrinks(filament_errors):
    e = filament_errors
    b32, b64, b128 = (e[r][0] for r in (32, 64, 128))
    # 32^3: the bias is far above the noise and the map's bias (measured 75x the noise).
    assert b32 > 20 * e[32][2] and b32 > 20 * e[32][1], e[32]
    assert b32 > 100 * max(e["map"][0], e["map"][1]), (e[32], e["map"])
    # ...and shrinks with resolution (measured 8.6x and 25x per doubling).
    assert b32 > 4 * b64 > 0 and b64 > 4 * b128, (b32, b64, b128)
    assert b64 > 5 * e[64][1], e[64]  # still clearly resolved at 64^3 (measured 12 s.e.)
    # At 128^3 the grid's bias is below the noise of 1024 spp (measured 0.5x).
    assert b128 < e[128][2], e[128]
    for r in (32, 64, 128):
        assert e[r][3] < 30, (r, e[r][3])  # measured 0.7 s each


# -- 2. particle-map edge cases: eq. 4 against cKDTree ----------------------------------------------

GAS = blobs(1, 500, k=2, sigma=0.1, spread=0.2)
THREE = np.array([[0, 0, 0], [0.2, 0.1, 0], [-0.1, 0.3, 0.1]], np.float32)
DUPLICATES = np.concatenate([np.repeat(GAS[:3], 2000, 0), GAS[3:200]]).astype(np.float32)
PLANE = GAS.copy()
PLANE[:, 1] = 0.05
CLUSTER = blobs(7, 300, k=2, sigma=0.05, spread=0.1)
FAR = np.array([[8, 8, 8], [-8, -8, -8], [8, -8, 3], [-8, 6, -8]], np.float32)
HUGE_BOX = np.concatenate([CLUSTER, FAR])

EDGE_CASES = {
    "neighbors=1": (GAS, {"neighbors": 1}),
    "neighbors=N": (GAS[:40], {"neighbors": 40}),
    "three particles": (THREE, {"neighbors": 3, "k2": 10.0}),
    "three particles, neighbors 8": (THREE, {"k2": 10.0}),
    "6000 duplicates": (DUPLICATES, {}),
    "plane": (PLANE, {}),
    "cluster in a huge box": (HUGE_BOX, {}),
}


@pytest.mark.parametrize("case", list(EDGE_CASES))
def test_edge_case_density_matches_eq4(case):
    """Eq. 4 at points spread over the box and near the particles equals cKDTree's within the
    documented cut-off (1e-4 of the peak; measured at most 1.0e-4, 7e-8 near particles), the
    majorant bounds it, and loading takes under 10 s (measured 0.02-0.7 s)."""
    pos, kw = EDGE_CASES[case]
    k, k2, w1 = kw.get("neighbors", 8), kw.get("k2", 30.0), kw.get("w1", 0.5)
    t0 = time.perf_counter()
    med = medium(pos, **kw)
    assert time.perf_counter() - t0 < 10
    rng = np.random.default_rng(3)
    near = pos[rng.integers(0, len(pos), 3000)] + rng.normal(0, 0.03, (3000, 3))
    pts = np.concatenate([box_points(rng, med.bbox, 3000), near.astype(np.float32)])
    got = med.density.eval_numpy(pts).astype(np.float64)
    ref = eq4_reference(pos, pts, k, k2, w1)
    assert np.isfinite(got).all()
    assert np.abs(got - ref).max() <= 1.0001e-4 + 1e-6 * ref.max(), np.abs(got - ref).max()
    assert got.max() <= med.density.max_bound * (1 + 1e-6)


def test_fewer_particles_than_neighbors_by_hand():
    """Three particles with the default neighbors = 8 (a puff's last particles in pm-animate):
    the five missing neighbours are infinitely far, so eq. 4's second term is 0 and at each
    particle rho = w1 exp(0) = w1 exactly, in every lookup mode; with neighbors = 3 the same
    points read w1 + w2 exp(-k2 d_3) by hand."""
    d3 = np.linalg.norm(THREE[:, None] - THREE[None], axis=2).max(1).astype(np.float64)
    for lookup in ("thinned", "exact", "nogrid", "naive"):
        dens = medium(THREE, k2=10.0, w1=0.3, lookup=lookup).density
        np.testing.assert_allclose(dens.eval_numpy(THREE), 0.3, rtol=1e-6, err_msg=lookup)
        three = medium(THREE, k2=10.0, w1=0.3, neighbors=3, lookup=lookup).density
        np.testing.assert_allclose(three.eval_numpy(THREE), 0.3 + 0.7 * np.exp(-10.0 * d3), rtol=1e-5, err_msg=lookup)


# -- 3. particle-map edge cases: renders against Mitsuba's grid -------------------------------------

# Each gas at scale 25, albedo 0.8, in the unit null cube; 16x16, 64 spp (volpath), two seeds
# per medium. The grid reference is shown converged for each case: 64^3 and 128^3 agree with
# each other within noise, and the particle map agrees with 128^3. Measured (image-mean z of the
# map against 128^3; 64^3 against 128^3): neighbors=1 -0.6, -0.7; neighbors=N -1.2, 0.1;
# three 0.8, -0.6; duplicates 0.2, 0.0; plane -0.4, -0.2; no pixel above z = 4. lowalbedo in beer
# mode (32 spp) against volpath, 4x4 blocks: measured z_mean within +-1.0. Power: the same scenes at double
# scale are rejected (test_edge_case_detects_wrong_scale). Cost: 2-3 s per case.
EDGE_SCALE, EDGE_ALBEDO, EDGE_SPP, BEER_SPP = 25.0, 0.8, 64, 32
RENDER_CASES = [
    "neighbors=1",
    "neighbors=N",
    "three particles",
    "three particles, neighbors 8",
    "6000 duplicates",
    "plane",
]


@pytest.fixture(scope="module")
def edge_renders():
    out = {}
    for case in RENDER_CASES:
        pos, kw = EDGE_CASES[case]
        kw = dict(kw, scale=EDGE_SCALE, albedo=EDGE_ALBEDO)
        runs = {}
        t0 = time.perf_counter()
        runs["map"], runs["map_s"] = render_runs(lit_scene(pm_dict(pos, **kw), EDGE_SPP), EDGE_SPP)
        for r in (64, 128):
            runs[r], _ = render_runs(lit_scene(grid_dict(pos, r, **kw), EDGE_SPP), EDGE_SPP, seeds=(3, 4))
        beer = lit_scene(pm_dict(pos, **kw), BEER_SPP, BEER)
        runs["beer"], runs["beer_s"] = render_runs(beer, BEER_SPP, seeds=(5, 6))
        runs["seconds"] = time.perf_counter() - t0
        out[case] = runs
    return out


@pytest.mark.parametrize("case", RENDER_CASES)
def test_edge_case_matches_converged_grid(edge_renders, case):
    r = edge_renders[case]
    assert_seed_noise(*r["map"], rms_low=0.2, label=(case,))
    assert_agree(r[64], r[128], (case, "grid 64 vs 128: converged"))
    assert_agree(r["map"], r[128], (case, "map vs grid 128"))
    assert_agree(r["beer"], r["map"], (case, "lowalbedo beer vs volpath"), block=4)
    gas = combine(r["map"])[0].mean()
    assert gas > 0.055, gas  # the gas is visible over the 0.05 background (measured 0.058-0.078)
    assert r["map_s"] < 20 and r["beer_s"] < 20, (r["map_s"], r["beer_s"])  # measured 0.4-0.8 s


def test_edge_case_detects_wrong_density(edge_renders):
    """Power of the comparison: the plane's map with k2 = 40 instead of 30 is rejected against
    the grid (measured image-mean z -7.0; albedo 0.6 instead of 0.8: -6.0; twice the scale only
    3.7, as more extinction also dims the background behind the gas)."""
    pos, kw = EDGE_CASES["plane"]
    kw = dict(kw, scale=EDGE_SCALE, albedo=EDGE_ALBEDO, k2=40.0)
    wrong, _ = render_runs(lit_scene(pm_dict(pos, **kw), EDGE_SPP), EDGE_SPP, seeds=(7, 8))
    a, b = combine(wrong), combine(edge_renders["plane"][128])
    print("plane with k2 = 40 vs grid of k2 = 30", statistics(a, b))
    assert not agree(a, b), statistics(a, b)


# -- 4. far from the origin: float32 ---------------------------------------------------------------


def shifted(offset):
    """GAS moved by ``offset`` along x: (float64 exact positions, float32 as the medium gets them)."""
    exact = GAS.astype(np.float64) + np.array([offset, 0.0, 0.0])
    return exact, exact.astype(np.float32)


@pytest.mark.parametrize("via", ["positions", "to_world"])
def test_far_from_origin_is_an_error(via):
    """At 1e6 float32 positions are 1/16 apart, twice eq. 4's falloff length 1/k2 = 1/30: the
    medium refuses the gas, naming k2, the box's magnitude and the spacing (the rule:
    delta = sqrt(3) k2 u > 0.1, here 3.2), whether the offset is in the positions or in to_world."""
    if via == "positions":
        kw = {"positions": shifted(1e6)[1]}
    else:
        kw = {"positions": GAS, "to_world": T4().translate([1e6, 0, 0])}
    with pytest.raises(
        Exception,
        match=r"reaches \|coordinate\| = 1e\+06 .* 0\.0625 apart; with "
        r"parameter 'k2' = 30 .*cannot be rendered",
    ):
        pm_medium.load_dict({"type": "particlemap", **kw})


def test_float32_rule_bounds_the_density_error():
    """Where the medium accepts a far gas (delta <= 0.1), eq. 4 from its float32 positions and
    float32 query points is within a factor exp(delta) of eq. 4 in float64 from the exact
    positions (cKDTree). Measured, k2 = 30: delta 3.2e-3 at 1e3 gave at most 1.7e-3 relative,
    delta 0.051 at 1e4 at most 0.024 (blobs, points within 0.03 of particles, rho > 0.01)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    rel_q = GAS[rng.integers(0, len(GAS), 3000)].astype(np.float64) + rng.normal(0, 0.03, (3000, 3))
    for offset in (1e3, 1e4):
        exact, f32 = shifted(offset)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # surface offsets: the next test
            med = medium(f32)
        q = rel_q + [offset, 0.0, 0.0]
        d, _ = cKDTree(exact).query(q, k=8)
        ref = 0.5 * np.exp(-30.0 * d[:, 0]) + 0.5 * np.exp(-30.0 * d[:, -1])
        got = med.density.eval_numpy(q.astype(np.float32)).astype(np.float64)
        _, _, delta = float32_resolution(*box_bounds(med.bbox), 30.0)
        assert delta <= MAX_FLOAT32_DELTA
        sel = ref > 0.01
        rel = np.abs(np.log(got[sel] / ref[sel]))
        assert rel.max() <= delta, (offset, rel.max(), delta)


# Images far from the origin (k2 = 30, scale 10): 16x16, 64 spp, camera and null cube moved with
# the gas. Mitsuba moves every ray leaving a surface by RayEpsilon (1 + |p|): 0.0028 at 30, 0.89
# at 1e4, where the null cube's own faces then skip gas. Measured here (image-mean z against the
# gas at the origin): 30: -1.0, no warning; 1e4: mean 0.1155 against 0.1084, z 14.7, warned.
# Earlier, 24x24: 100 gave -1.6 (warned: the offset is 0.27 falloff lengths, but this gas lies
# far from its cube's faces), 3e3 5.9; with k2 = 3 (the gas reaching the cube's faces) 100 gave
# -1.6 without a warning, 300 -4.1 (warned), 1e3 -15.5.
def far_scene(offset, spp):
    o = [offset, 0.0, 0.0]
    return {
        "type": "scene",
        "integrator": moment_of(VOLPATH2),
        "sensor": perspective([offset, 0, 2.5], o, 16, spp, fov=35),
        "env": constant_emitter(0.1),
        "sun": directional_emitter([0.3, -1, -1], 3.0),
        "cube": null_cube(pm_dict(shifted(offset)[1], scale=10.0), to_world=T4().translate(o)),
    }


def test_far_from_origin_warns_where_the_image_goes_wrong():
    runs = {}
    for offset in (0.0, 30.0, 1e4):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            runs[offset], seconds = render_runs(far_scene(offset, 64), 64)
        msgs = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
        runs[offset, "warned"] = msgs
        assert seconds < 20, seconds  # measured 0.5 s
    assert not runs[0.0, "warned"] and not runs[30.0, "warned"], runs[30.0, "warned"]
    assert_agree(runs[30.0], runs[0.0], "30 from the origin")
    (msg,) = set(runs[1e4, "warned"])
    assert "moves rays leaving a surface by 0.894" in msg and "'k2' = 30" in msg, msg
    a, b = combine(runs[1e4]), combine(runs[0.0])
    print("1e4 from the origin vs at the origin", statistics(a, b), a[0].mean(), b[0].mean())
    assert abs(statistics(a, b)[1]) > 10, statistics(a, b)  # the warning was needed


# -- 5. an optically thick gas (scale 1e4) --------------------------------------------------------

# A slab of particles on a 0.03 lattice, |x|, |y| <= 0.6, |z| <= 0.09 (11767 particles), k2 = 30,
# scale 1e4: the optical depth down to the slab's mid-plane is over 500, the mean free path inside
# 1e-4. Orthographic view down -z onto its centre (+-0.15), the sun from above at mu0 = 0.89.
# Single scattering from a plane-parallel semi-infinite gas of constant albedo does not depend on
# the density profile: L = albedo E p mu0 / (mu0 + mu), p = 1/(4 pi), mu = 1 (a closed form, the
# reference), here 0.902. Measured with the null cube [-1, 1]^3 enclosing the medium's box
# (8x8, 2 x 64 spp): 0.908 +- 0.008 at scale 1e4 (0.909 at 1e2, 0.895 at 1e3), 3 s.
# lowalbedo beer: 0.903 +- 0.005 (16 spp, 1.6 s).
# With the null cube cutting the slab (its top face at z = 0.05, inside the gas) the same scene
# gave 0.53 +- 0.01, and Mitsuba's homogeneous medium at sigma_t 7500 in that cube 0.39: the rays
# that enter through the face are moved about 1e-4 into the gas (Mitsuba's RayEpsilon (1 + |p|)),
# but the shadow rays from below cross that layer, a factor exp(-sigma_t 1e-4 / mu0). (In
# another scene, a homogeneous cube seen face-on with the sun at mu0 = 0.49, analytic 0.625:
# sigma_t 30 / 300 / 3000 / 7500 / 30000 gave 0.618 / 0.572 / 0.265 / 0.076 / 0.0.) The medium
# warns about it.
_g = np.arange(-0.6, 0.6001, 0.03)
_X, _Y, _Z = np.meshgrid(_g, _g, np.arange(-0.09, 0.0901, 0.03), indexing="ij")
SLAB = np.stack([_X.ravel(), _Y.ravel(), _Z.ravel()], 1).astype(np.float32)
THICK_SCALE, THICK_ALBEDO, THICK_E = 1e4, 0.8, 30.0
THICK_SUN = np.array([0.4, -0.3, -1.0])
_MU0 = 1.0 / float(np.linalg.norm(THICK_SUN))
THICK_L = THICK_ALBEDO * THICK_E / (4 * np.pi) * _MU0 / (_MU0 + 1.0)


def thick_scene(interior, spp, nested=VOLPATH2, res=8, cube=None):
    return {
        "type": "scene",
        "integrator": moment_of(nested),
        "sensor": orthographic([0, 0, 3], [0, 0, 0], 0.15, res, spp),
        "sun": directional_emitter(THICK_SUN.tolist(), THICK_E),
        "cube": null_cube(interior, to_world=cube),
    }


def thick_pm(scale=THICK_SCALE):
    return pm_dict(SLAB, k2=30.0, scale=scale, albedo=THICK_ALBEDO)


def image_mean(runs):
    """(mean over the image, its standard error) of combined ``moments`` runs."""
    m, v = combine(runs)
    return float(m.mean()), float(math.sqrt(v.sum()) / m.size)


def test_thick_gas_matches_plane_parallel_limit():
    spp = 64
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        runs, seconds = render_runs(thick_scene(thick_pm(), spp), spp)
    assert seconds < 60, seconds  # measured 3-8 s (NOTES: max_depth 16 took 54 s at 48x48)
    mean, se = image_mean(runs)
    # Within 4 standard errors and 3% (the lattice's bumps; measured 0.8 s.e., 0.7%).
    assert abs(mean - THICK_L) < 4 * se + 0.03 * THICK_L, (mean, se, THICK_L)
    # The medium cannot see its null shape, so it warns here too (the shape encloses its box).
    assert any("skips a layer" in str(w.message) for w in caught)


def test_thick_gas_cut_by_its_null_shape_warns():
    """The same slab seen through a null cube whose top face lies inside the gas: the medium
    warns, naming scale, and the image is far too dark, as with Mitsuba's own homogeneous
    medium (the cause is Mitsuba's surface offset, which the warning names)."""
    spp = 16
    cut = T4().translate([0, 0, -0.45]) @ T4().scale(0.5)  # z in [-0.95, 0.05]
    with pytest.warns(UserWarning, match=r"moves rays leaving a surface by .*'scale' = 10000"):
        runs, _ = render_runs(thick_scene(thick_pm(), spp, cube=cut), spp)
    mean, _se = image_mean(runs)
    assert mean < 0.8 * THICK_L, (mean, THICK_L)  # measured 0.53 +- 0.01 against 0.90
    hom = {"type": "homogeneous", "sigma_t": 7500.0, "albedo": THICK_ALBEDO}
    hmean, _ = image_mean(render_runs(thick_scene(hom, spp, cube=cut), spp)[0])
    assert hmean < 0.6 * THICK_L, hmean  # measured 0.39 +- 0.02


def test_thick_gas_sigmoid_grows_with_scale():
    """The paper's sigmoid attenuation does not depend on scale (it counts particles), while
    in-scattering is albedo * scale * rho: so lowalbedo's image is exactly affine in scale, and a
    thick gas comes out far brighter than the physical limit (measured mean 1.2e3 at scale 1e4
    against 0.90). The image stays finite. For a thick gas users need beer mode or volpath."""
    imgs = {}
    for scale in (1e2, 1e3, THICK_SCALE):
        t0 = time.perf_counter()
        scene = pm_medium.load_dict({**thick_scene(thick_pm(scale), 4), "integrator": SIGMOID})
        imgs[scale] = np.asarray(mi.render(scene, seed=1), np.float64)[..., :3]
        assert np.isfinite(imgs[scale]).all()
        assert time.perf_counter() - t0 < 20  # measured 0.5 s
    ratio = (imgs[THICK_SCALE] - imgs[1e3]) / (imgs[1e3] - imgs[1e2])
    assert np.allclose(ratio, 10.0, rtol=1e-3), (ratio.min(), ratio.max())
    assert imgs[THICK_SCALE].mean() > 100 * THICK_L, imgs[THICK_SCALE].mean()


def test_thick_gas_beer_matches_plane_parallel_limit():
    """lowalbedo in beer mode on the thick slab: the closed form within 4 standard errors and 3%
    (measured 0.903 +- 0.005 against 0.902), in bounded time. Before 16d1188 (ratio tracking against the
    global majorant) a thick gas took 230 s at 16x16, 16 spp; now 0.7 s."""
    spp = 16
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the enclosing-cube warning: above
        runs, seconds = render_runs(thick_scene(thick_pm(), spp, BEER), spp)
    assert seconds < 30, seconds  # measured 1.5 s
    mean, se = image_mean(runs)
    assert abs(mean - THICK_L) < 4 * se + 0.03 * THICK_L, (mean, se, THICK_L)


# -- 6. a tiny cluster in a huge box -----------------------------------------------------------------


# CLUSTER (300 particles within about 0.3) plus four particles 8-14 away: the medium's box is
# 16.6 wide, its bound grid's cells (32 along each axis) 0.52, as large as the cluster. The camera
# at z = 30 frames the cluster (fov 1.5 degrees), the null cube encloses the whole box, so every
# camera ray tracks through 16.6 of box at the majorant. Reference: Mitsuba's grid of the cluster
# alone (the far particles add nothing near it: exp(-30 * 8)) at 128^3 in the unit null cube.
# Measured (16x16, 64 spp): map vs grid image-mean z -1.3, rms z 0.9 (grid 64^3 and 192^3 the
# same within 0.3); the map took 5-9 s at 24x24 with the box at +-20, about 2 s here.
def huge_scene(interior, spp, nested=VOLPATH2, cube=9.0):
    return {
        "type": "scene",
        "integrator": moment_of(nested),
        "sensor": perspective([0, 0, 30], [0, 0, 0], 16, spp, fov=1.5),
        "env": constant_emitter(0.05),
        "sun": directional_emitter([0.3, -1, -1], 4.0),
        "cube": null_cube(interior, to_world=T4().scale(cube)),
    }


@pytest.fixture(scope="module")
def huge_map():
    """volpath renders of HUGE_BOX in a null cube enclosing its box, and their wall time."""
    kw = {"scale": EDGE_SCALE, "albedo": EDGE_ALBEDO}
    med = medium(HUGE_BOX, **kw)
    lo, hi = box_bounds(med.bbox)
    assert (hi - lo).min() > 16 and np.all(np.abs(lo) < 9) and np.all(np.abs(hi) < 9)
    return render_runs(huge_scene(pm_dict(HUGE_BOX, **kw), 64), 64)


def test_cluster_in_huge_box(huge_map):
    """The map against Mitsuba's grid of the cluster alone (agree), and the grid's own failure:
    voxelising the huge box at 128^3 gives voxels of 0.13, four falloff lengths, and that grid's
    image is wrong far beyond noise (measured image-mean z -9.7: mean 0.084 against 0.077)."""
    kw = {"scale": EDGE_SCALE, "albedo": EDGE_ALBEDO}
    pm, seconds = huge_map
    assert seconds < 40, seconds  # measured 2-5 s
    assert_seed_noise(*pm, rms_low=0.2)
    assert combine(pm)[0].mean() > 0.06  # the cluster fills the frame over the 0.05 background
    ref, _ = render_runs(huge_scene(grid_dict(CLUSTER, 128, **kw), 64, cube=1.0), 64, seeds=(3, 4))
    assert_agree(pm, ref, "cluster in a huge box vs grid of the cluster")
    coarse, _ = render_runs(huge_scene(grid_dict(HUGE_BOX, 128, **kw), 64), 64, seeds=(3, 4))
    a, b = combine(pm), combine(coarse)
    print("huge box: map vs grid 128 of the huge box", statistics(a, b))
    assert not agree(a, b), statistics(a, b)


def test_cluster_in_huge_box_lowalbedo_beer_fitted_cube(huge_map):
    """lowalbedo's beer march with the null cube fitted around the cluster (the far particles
    outside it): 64 steps over 2 units, and the image agrees with volpath's of the whole box
    (measured 4x4-block image-mean z -0.1 and 0.8 for two seed pairs)."""
    kw = {"scale": EDGE_SCALE, "albedo": EDGE_ALBEDO}
    beer, seconds = render_runs(huge_scene(pm_dict(HUGE_BOX, **kw), 32, BEER, cube=1.0), 32, seeds=(5, 6))
    assert seconds < 60, seconds  # measured 4-5 s
    assert_agree(beer, huge_map[0], "lowalbedo beer, fitted cube, vs volpath", block=4)


def test_cluster_in_huge_box_lowalbedo_beer_default_steps(huge_map, beer_seeds=(5, 6)):
    """lowalbedo beer across the whole huge box, default settings: its march places its points
    by the majorant's optical depth, so they fall in the cluster, not across the empty box.
    Measured (4x4-block image-mean z, rms z): seeds 5, 6: 1.06, 1.30; seeds 7, 8: 1.25, 1.34.
    An evenly spaced march of 64 steps (as beer mode once did) put a step of 0.26, eight falloff
    lengths, across the box, and its cluster came out 5% too dark (z -5.1 here, -10 against
    volpath at 256 spp)."""
    kw = {"scale": EDGE_SCALE, "albedo": EDGE_ALBEDO}
    beer, _ = render_runs(huge_scene(pm_dict(HUGE_BOX, **kw), 64, BEER), 64, seeds=beer_seeds)
    assert_agree(beer, huge_map[0], "lowalbedo beer, huge cube, vs volpath", block=4)


# -- 7. a camera inside the gas ---------------------------------------------------------------------

# The sensor sits inside the gas (its medium is the gas), inside the null cube, looking across the
# densest part; GAS2 fills the cube's centre. Measured (16x16, 64 spp, image-mean z, rms z): map
# vs grid 128^3 -0.3, 0.96; grid 64^3 vs 128^3 -0.4, 0.99; lowalbedo beer (32 spp, 4x4 blocks)
# vs volpath -0.5, 1.1. No pixel above z = 4.
GAS2 = blobs(11, 800, k=3, sigma=0.1, spread=0.25)
INSIDE_KW = {"scale": 12.0, "albedo": 0.8}


def inside_scene(interior, spp, nested=VOLPATH2):
    sensor = perspective([0.05, 0.02, 0.1], [0, 0, -1], 16, spp, fov=70)
    sensor["medium"] = {"type": "ref", "id": "gas"}
    return {
        "type": "scene",
        "integrator": moment_of(nested),
        "gas": interior,
        "sensor": sensor,
        "env": constant_emitter(0.05),
        "sun": directional_emitter([0.3, -1, -1], 4.0),
        "cube": null_cube("gas"),
    }


def test_camera_inside_matches_grid():
    spp = 64
    pm, seconds = render_runs(inside_scene(pm_dict(GAS2, **INSIDE_KW), spp), spp)
    assert seconds < 20, seconds  # measured 0.5 s
    g128, _ = render_runs(inside_scene(grid_dict(GAS2, 128, **INSIDE_KW), spp), spp, seeds=(3, 4))
    g64, _ = render_runs(inside_scene(grid_dict(GAS2, 64, **INSIDE_KW), spp), spp, seeds=(5, 6))
    assert_agree(g64, g128, "camera inside: grid 64 vs 128")
    assert_agree(pm, g128, "camera inside: map vs grid 128")
    beer, _ = render_runs(inside_scene(pm_dict(GAS2, **INSIDE_KW), 32, BEER), 32, seeds=(7, 8))
    assert_agree(beer, pm, "camera inside: lowalbedo beer vs volpath", block=4)


# -- 8. rays grazing the box and a null cube's face ----------------------------------------------


def test_ray_interval_on_faces_edges_corners_matches_mitsuba():
    """Rays lying in the box's faces, along its edges, through its corners, starting on a face,
    with zero direction components (both signs): the medium's ray_interval equals Mitsuba's
    BoundingBox3f.ray_intersect, and nothing is NaN."""
    med = medium(GAS2, **INSIDE_KW)
    lo, hi = box_bounds(med.bbox)
    lo, hi = lo.astype(np.float32).astype(np.float64), hi.astype(np.float32).astype(np.float64)
    mid = (lo + hi) / 2
    o, d = [], []
    for axis in range(3):
        for face in (lo, hi):
            for other in range(3):
                if other == axis:
                    continue
                p = mid.copy()
                p[axis] = face[axis]
                p[other] = lo[other] - 1.0
                for sign in (1.0, -1.0):
                    v = np.zeros(3)
                    v[other] = sign
                    o.append(p.copy())
                    d.append(v)
    o += [
        lo - [1, 0, 0],
        hi + [0, 1, 0],
        lo - 0.1,
        np.array([lo[0] - 0.5, hi[1] + 0.5, 0.0]),
        np.array([lo[0], 0.0, 0.0]),
        np.array([lo[0], 0.0, 0.0]),
        hi.copy(),
    ]
    d += [
        np.array([1.0, 0, 0]),
        np.array([0, -1.0, 0]),
        np.ones(3) / math.sqrt(3),
        np.array([1.0, -1.0, 0]) / math.sqrt(2),
        np.array([1.0, 0, 0]),
        np.array([-1.0, 0, 0]),
        np.array([-0.0, -0.0, -1.0]),
    ]
    ray = mi.Ray3f(P3(np.array(o)), V3(np.array(d)))
    hit, tn, tf = med.ray_interval(ray)
    box = mi.BoundingBox3f(mi.Point3f(*map(float, lo)), mi.Point3f(*map(float, hi)))
    ref_hit, ref_tn, ref_tf = box.ray_intersect(ray)
    hit, tn, tf = (np.asarray(x) for x in (hit, tn, tf))
    assert not np.isnan(tn).any() and not np.isnan(tf).any()
    assert np.array_equal(hit, np.asarray(ref_hit)) and hit.all()
    assert np.allclose(tn, np.asarray(ref_tn), rtol=1e-6, atol=1e-6), (tn, np.asarray(ref_tn))
    assert np.allclose(tf, np.asarray(ref_tf), rtol=1e-6, atol=1e-6), (tf, np.asarray(ref_tf))


def graze_scene(interior, spp, y, cube_scale, nested=VOLPATH2):
    """An orthographic film 2e-6 high around the plane y: every ray runs along -z within a few
    float32 steps of that plane (many exactly in it)."""
    return {
        "type": "scene",
        "integrator": moment_of(nested),
        "gas": interior,
        "sensor": orthographic([0.0, y, 3.0], [0.0, y, 0.0], 1e-6, 16, spp),
        "env": constant_emitter(0.1),
        "sun": directional_emitter([0.3, -1, -1], 4.0),
        "cube": null_cube("gas", to_world=T4().scale(cube_scale)),
    }


def test_rays_grazing_the_box_face_see_the_background():
    """Rays in the plane of the medium's box's top face (the null cube is larger): there eq. 4
    is below 1e-4 of its peak, so every integrator returns the background, finite (measured:
    exactly 0.1 everywhere, for volpath and both lowalbedo modes)."""
    y = float(np.float32(box_bounds(medium(GAS2, **INSIDE_KW).bbox)[1][1]))
    for nested, spp in ((VOLPATH2, 16), (BEER, 4), (SIGMOID, 4)):
        runs, seconds = render_runs(graze_scene(pm_dict(GAS2, **INSIDE_KW), spp, y, 1.0, nested), spp)
        m = combine(runs)[0]
        assert np.abs(m - 0.1).max() < 1e-3, (nested, np.abs(m - 0.1).max())
        assert seconds < 20, seconds


def test_rays_grazing_a_null_face_in_the_gas_match_grid():
    """Rays in the plane of a null cube's top face (y = 0.2) where the gas is dense: the map and
    Mitsuba's grid see the same gas (the shape decides, for both). Measured (16x16, 64 spp):
    image-mean z 1.3, rms z 0.8; lowalbedo beer (32 spp, 4x4 blocks) vs volpath 0.0, 0.6."""
    spp = 64
    pm, seconds = render_runs(graze_scene(pm_dict(GAS2, **INSIDE_KW), spp, 0.2, 0.2), spp)
    assert seconds < 20, seconds  # measured 0.7 s
    grid, _ = render_runs(graze_scene(grid_dict(GAS2, 128, **INSIDE_KW), spp, 0.2, 0.2), spp, seeds=(3, 4))
    assert_agree(pm, grid, "grazing a null face: map vs grid")
    assert combine(pm)[0].mean() > 0.11  # some rays see the gas (measured 0.121 over 0.1)
    beer, _ = render_runs(graze_scene(pm_dict(GAS2, **INSIDE_KW), 32, 0.2, 0.2, BEER), 32, seeds=(5, 6))
    assert_agree(beer, pm, "grazing a null face: lowalbedo beer vs volpath", block=4)


# -- 9. the gas intersecting a surface: a floor through it -------------------------------------------


# A diffuse floor at y = -0.05 through the gas, the gas on both of its sides (its interior and
# exterior medium), the floor inside the null cube (scale 0.999: a floor that reaches outside the
# cube would claim gas where there is none, and Mitsuba's grid and the map then differ: measured
# 3% apart, z = 5.4). volpath max_depth 3: the floor's light scattered by the gas too. Measured
# (16x16, 64 spp, image-mean z, rms z): map vs grid 128^3 -0.3, 0.8; grid 64^3 vs 128^3 -1.2,
# 0.8; lowalbedo beer (32 spp, 4x4 blocks) vs volpath max_depth 2 (both single scattering)
# -0.2, 0.9.
def floor_scene(interior, spp, nested=None):
    return {
        "type": "scene",
        "integrator": moment_of(nested or {"type": "volpath", "max_depth": 3}),
        "gas": interior,
        "sensor": perspective([0, 0.9, 2.4], [0, -0.1, 0], 16, spp, fov=40),
        "env": constant_emitter(0.1),
        "sun": directional_emitter([0.3, -1, -1], 3.0),
        "cube": null_cube("gas"),
        "floor": {
            "type": "rectangle",
            "to_world": T4().translate([0, -0.05, 0]).rotate([1, 0, 0], -90).scale(0.999),
            "bsdf": {"type": "diffuse", "reflectance": rgb(0.5)},
            "interior": {"type": "ref", "id": "gas"},
            "exterior": {"type": "ref", "id": "gas"},
        },
    }


def test_floor_through_gas_matches_grid():
    spp = 64
    pm, seconds = render_runs(floor_scene(pm_dict(GAS2, **INSIDE_KW), spp), spp)
    assert seconds < 20, seconds  # measured 0.8 s
    g128, _ = render_runs(floor_scene(grid_dict(GAS2, 128, **INSIDE_KW), spp), spp, seeds=(3, 4))
    g64, _ = render_runs(floor_scene(grid_dict(GAS2, 64, **INSIDE_KW), spp), spp, seeds=(5, 6))
    assert_agree(g64, g128, "floor: grid 64 vs 128")
    assert_agree(pm, g128, "floor: map vs grid 128")
    single, _ = render_runs(floor_scene(pm_dict(GAS2, **INSIDE_KW), spp, VOLPATH2), spp, seeds=(7, 8))
    beer, _ = render_runs(floor_scene(pm_dict(GAS2, **INSIDE_KW), 32, BEER), 32, seeds=(9, 10))
    assert_agree(beer, single, "floor: lowalbedo beer vs volpath max_depth 2", block=4)
