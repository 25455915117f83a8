"""Tests for the ``particlemap`` medium plugin against references we did not write.

* Density: eq. 4 from ``scipy.spatial.cKDTree`` kNN distances, in float64.
* Renders: Mitsuba's own ``volpath`` (inside the ``moment`` integrator, for per-pixel variances),
  and Mitsuba's ``heterogeneous`` + ``gridvolume`` medium holding the voxelised density.
* Scenes: loaded through Mitsuba's XML parser (``mi.load_string`` / ``mi.load_file``).

Every render in this file is checked to be finite.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from scipy.spatial import cKDTree

import pm_medium
from pm_medium.density import EPS
from pm_medium.tools.voxelise import grid_medium_dict, voxelise
from render_stats import MAX_FRAC, Z_MEAN, agree, combine, moments, render_checked, statistics

ROUND = 1e-6  # float32 rounding allowance on rho in [0, 1] (measured: <= 1.3e-7)


# -- data ------------------------------------------------------------------------------------------

def blobs(seed, n, k=4, sigma=0.05, spread=0.3):
    """``n`` particles in ``k`` Gaussian blobs (sigma ``sigma``) centred in [-spread, spread]^3."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-spread, spread, (k, 3))
    return (centres[rng.integers(0, k, n)] + rng.normal(0.0, sigma, (n, 3))).astype(np.float32)


@pytest.fixture(scope="module", autouse=True)
def registered(mitsuba_variant):
    pm_medium.register()


@pytest.fixture(scope="module")
def gas():
    return blobs(1234, 1500)


def P3(a):
    a = np.asarray(a, np.float32)
    return mi.Point3f(*(np.ascontiguousarray(a[:, d]) for d in range(3)))


def eq4_reference(particles, points, k, k2, w1):
    """Eq. 4 in float64 from cKDTree distances (float32 inputs, as the medium sees them)."""
    tree = cKDTree(np.asarray(particles, np.float32).astype(np.float64))
    d, _ = tree.query(np.asarray(points, np.float32).astype(np.float64), k=k)
    d = d.reshape(len(points), -1)
    return w1 * np.exp(-k2 * d[:, 0]) + (1.0 - w1) * np.exp(-k2 * d[:, -1])


def medium(positions, **kw):
    return pm_medium.load_dict({"type": "particlemap", "positions": positions, **kw})


def box_points(rng, bbox, m):
    lo, hi = np.asarray(bbox.min, np.float64), np.asarray(bbox.max, np.float64)
    return rng.uniform(lo, hi, (m, 3)).astype(np.float32)


def to_world_matrix(t):
    return np.array(t.matrix, np.float64).reshape(4, 4)


# -- 1. density against eq. 4 ----------------------------------------------------------------------

PARAMS = [  # (neighbors, k2, w1, to_world?)
    (8, 30.0, 0.5, False),
    (3, 60.0, 0.2, False),
    (20, 15.0, 0.9, False),
    (1, 30.0, 0.5, False),
    (8, 30.0, 0.5, True),
]


@pytest.mark.parametrize("k, k2, w1, transformed", PARAMS)
def test_density_matches_eq4(gas, k, k2, w1, transformed):
    rng = np.random.default_rng(k * 1000 + int(k2))
    kw = dict(neighbors=k, k2=k2, w1=w1)
    world = gas
    if transformed:
        t = mi.ScalarTransform4f().translate([0.3, -0.2, 0.1]).rotate([0, 1, 0], 30).scale(1.5)
        kw["to_world"] = t
        m4 = to_world_matrix(t)
        world = (gas.astype(np.float64) @ m4[:3, :3].T + m4[:3, 3]).astype(np.float32)
    meds = {"grid": medium(gas, **kw), "nogrid": medium(gas, lookup="nogrid", **kw),
            "naive": medium(gas, lookup="naive", **kw)}
    bbox = meds["grid"].density.bbox
    # Uniform over the box, all particles (where rho peaks), and points close to particles.
    pts = np.concatenate([box_points(rng, bbox, 20000), world,
                          world + rng.normal(0.0, 0.02, world.shape)]).astype(np.float32)
    lo, hi = np.asarray(bbox.min), np.asarray(bbox.max)
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    ref = eq4_reference(world, pts, k, k2, w1)
    for name, med in meds.items():
        got = med.density.eval_numpy(pts).astype(np.float64)
        err = got - ref
        assert np.all(np.isfinite(got)), name
        assert np.abs(err).max() <= EPS, (name, np.abs(err).max())
        assert err.max() <= ROUND, f"{name}: density above eq. 4 by {err.max():.3g}"
        if name == "naive":
            assert np.abs(err).max() <= ROUND, np.abs(err).max()
    naive = meds["naive"].density.eval_numpy(pts).astype(np.float64)
    for name in ("grid", "nogrid"):
        diff = meds[name].density.eval_numpy(pts) - naive
        assert np.abs(diff).max() <= EPS + ROUND and diff.max() <= ROUND, name


def test_density_outside_box_negligible(gas):
    """Outside the padded box the density is dropped; eq. 4 must be below EPS there."""
    med = medium(gas)
    b = med.density.bbox
    lo, hi = np.asarray(b.min, np.float64), np.asarray(b.max, np.float64)
    rng = np.random.default_rng(7)
    u = rng.normal(size=(4000, 3))
    shell = 0.5 * (lo + hi) + u / np.abs(u).max(1, keepdims=True) * (0.5 * (hi - lo) + 1e-3)
    ref = eq4_reference(gas, shell, med.density.neighbors, med.density.k2, med.density.w1)
    assert ref.max() < EPS
    assert np.all(med.density.eval_numpy(shell) == 0.0)


# -- 1b. candidate tables (the lookups traced into renders) ---------------------------------------

def traced_eval(density, pts):
    """Eq. 4 at ``pts`` traced into a symbolic call, as inside a renderer's kernel: the path
    that uses the candidate tables (wide direct calls walk the tree in Morton order instead)."""
    out = dr.switch(dr.zeros(mi.UInt32, len(pts)), [lambda q: density.eval(q)], P3(pts))
    return np.asarray(out, np.float64)


def table_points(rng, density, world, m=6000):
    """Box points, particles, jittered particles, and centres and corners of cells with tables
    (r = 0, where the table is exact, and the largest r, where its certificate fails most)."""
    cells = np.nonzero(density.table.slot_np != 0xFFFFFFFF)[0]
    cells = cells[rng.integers(0, len(cells), min(m, len(cells)))]
    centres = density.grid.centres(cells).astype(np.float64)
    corners = centres + 0.5 * density.grid.cell * rng.choice([-0.999, 0.999], (len(cells), 3))
    pts = np.concatenate([box_points(rng, density.bbox, 3 * m), world, centres, corners,
                          world + rng.normal(0.0, 0.02, world.shape)]).astype(np.float32)
    lo, hi = np.asarray(density.bbox.min), np.asarray(density.bbox.max)
    return pts[np.all((pts >= lo) & (pts <= hi), axis=1)]


@pytest.mark.parametrize("k, cand, n", [(8, 8, 1500), (8, 48, 1500), (8, 63, 1500), (1, 12, 1500),
                                        (20, 20, 1500), (8, 48, 20)])
def test_table_lookups_equal_tree_walks(k, cand, n):
    """With tables the lookup must give the tree walk's float32 answer exactly, and eq. 4 (from
    cKDTree) within EPS; both the certified and the fall-back path must have run."""
    world = blobs(99 + n, n)
    rng = np.random.default_rng(k + cand)
    tab = medium(world, neighbors=k, candidates=cand).density
    tree = medium(world, neighbors=k, candidates=0).density
    assert tab.candidates == min(cand, n) and tree.candidates == 0 and tab.table_cells > 0
    pts = table_points(rng, tab, world)
    got = traced_eval(tab, pts)
    np.testing.assert_array_equal(got, traced_eval(tree, pts))
    err = got - eq4_reference(world, pts, k, tab.k2, tab.w1)
    assert np.abs(err).max() <= EPS and err.max() <= ROUND
    # Which path answered: the certificate's verdict per lane (lanes in cells with a table).
    q = P3(pts)
    idx, inside = tab.grid.cell_index(q)
    radius = tab.grid.search_radius(idx)
    has = inside & (radius > 0) & mi.Bool(tab.table.slot_np[np.asarray(idx)] != 0xFFFFFFFF)
    ok = np.asarray(tab.table.knn(q, idx, radius, has)[0])
    share = ok.sum() / max(1, np.asarray(has).sum())
    assert share > 0.3, share  # the tables answer most lookups in their cells
    if n > cand:
        assert share < 1.0, share  # and the certificate does refuse some (corners, K = k)


def test_candidates_default_and_memory(gas):
    d = medium(gas).density
    assert d.candidates == 48 and d.table_bytes >= d.table_cells * 48 * 4
    assert medium(gas, neighbors=50).density.candidates == 50  # at least neighbors
    assert medium(gas, neighbors=64).density.candidates == 0  # tables hold at most 63


# -- 2. majorant --------------------------------------------------------------------------------

@pytest.mark.parametrize("k, k2, w1", [(8, 30.0, 0.5), (3, 60.0, 0.2), (1, 30.0, 0.5)])
def test_majorant_bounds_density(gas, k, k2, w1):
    scale = 17.0
    med = medium(gas, neighbors=k, k2=k2, w1=w1, scale=scale)
    rng = np.random.default_rng(11)
    pts = np.concatenate([box_points(rng, med.density.bbox, 200_000), gas])
    ref = eq4_reference(gas, pts, k, k2, w1)
    majorant = np.asarray(med.get_majorant(mi.MediumInteraction3f())).ravel()
    assert np.all(majorant >= scale * ref.max() * (1 - ROUND)), (majorant, scale * ref.max())
    assert float(med.majorant[0]) == pytest.approx(scale * med.density.max_bound, rel=1e-6)
    ub = np.asarray(med.density.upper_bound(P3(pts)), np.float64)
    # The grid is stored as float32: allow its rounding (relative 6e-8) and nothing more.
    worst = np.argmin(ub - ref * (1 - ROUND))
    assert np.all(ub >= ref * (1 - ROUND)), (pts[worst], ub[worst], ref[worst])


def test_thinned_lookup_is_unbiased_and_bounded(gas):
    """eval_thinned (what volpath sees) searches in a fraction q = U/max of lookups and returns
    rho/q there: its mean over many random points must equal the exact mean, each value within
    [0, max_bound], and far fewer points may search. Tolerance: 4 standard errors of the mean of
    the difference, estimated from the same samples (the check fails for a 10% scale error)."""
    med = medium(gas)
    dens = med.density
    rng = np.random.default_rng(5)
    # points near the gas, where the bound is between negligible and the maximum
    pts = (np.repeat(gas, 200, axis=0) + rng.normal(scale=0.05, size=(len(gas) * 200, 3))).astype(np.float32)
    exact = dens.eval_numpy(pts).astype(np.float64)
    thin = np.asarray(dens.eval_thinned(P3(pts)), np.float64)
    assert thin.min() >= 0.0 and thin.max() <= dens.max_bound * (1 + 1e-6)
    diff = thin - exact
    se = diff.std() / np.sqrt(len(diff))
    assert abs(diff.mean()) < 4 * se, (diff.mean(), se)
    assert abs(0.9 * thin.mean() - exact.mean()) > 4 * se  # the test has power
    box = box_points(rng, dens.bbox, 100_000)  # where tracking's tentative collisions fall
    q = np.asarray(dens.upper_bound(P3(box)), np.float64) / dens.max_bound
    assert q.mean() < 0.25, q.mean()  # most tentative collisions do not search


def test_thinned_lookup_takes_the_callers_random_numbers(gas):
    """With ``sample`` given (an integrator's sampler), thinning decides by it, not the hash:
    u = 0 always searches (rho / q), u = 1 never does, and uniform u is unbiased as above."""
    med = medium(gas, scale=3.0)
    dens = med.density
    rng = np.random.default_rng(6)
    pts = (np.repeat(gas, 100, axis=0) + rng.normal(scale=0.05, size=(len(gas) * 100, 3))).astype(np.float32)
    p = P3(pts)
    exact = dens.eval_numpy(pts).astype(np.float64)
    q = np.minimum(np.asarray(dens.upper_bound(p), np.float64) / dens.max_bound, 1.0)
    zeros, ones = mi.Float(np.zeros(len(pts), np.float32)), mi.Float(np.ones(len(pts), np.float32))
    always = np.asarray(dens.eval_thinned(p, sample=zeros), np.float64)
    np.testing.assert_allclose(always[q > 0] * q[q > 0], exact[q > 0], rtol=1e-5, atol=1e-7)
    assert np.all(np.asarray(dens.eval_thinned(p, sample=ones)) == 0.0)
    u = mi.Float(rng.random(len(pts)).astype(np.float32))
    thin = np.asarray(med.sigma_t(p, thinned=True, sample=u), np.float64) / 3.0
    diff = thin - exact
    assert abs(diff.mean()) < 4 * diff.std() / np.sqrt(len(diff)), diff.mean()
    # The reference lookups never thin: sigma_t(thinned=True) is then the exact value.
    ref = medium(gas, scale=3.0, lookup="exact")
    np.testing.assert_array_equal(np.asarray(ref.sigma_t(p, thinned=True, sample=ones)),
                                  np.asarray(ref.sigma_t(p)))


# -- 3. renders against each other and against Mitsuba's grid medium --------------------------------

RES, SPP = 24, 64
SCALE, ALBEDO = 15.0, 0.75
# Thresholds (render_stats): per-pixel z above 4 in at most 1% of pixels (5 of 576 here), image
# means within 4 standard errors; justified by the measurements below.


def camera(origin, fov=30.0, res=RES, spp=SPP):
    return {"type": "perspective", "fov": fov,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgb",
                     "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": spp}}


def moment_scene(interior):
    return {"type": "scene",
            "integrator": {"type": "moment", "nested": {"type": "volpath", "max_depth": 16}},
            "sensor": camera([0, 0, 2.6]),
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.05}},
            "sun": {"type": "directional", "direction": [0.3, -1, -1],
                    "irradiance": {"type": "rgb", "value": 4.0}},
            "cube": {"type": "cube", "bsdf": {"type": "null"}, "interior": interior}}


# Noise measured on this scene (24x24, 64 spp, 1500 particles, scale 15, luminance Y, llvm_ad_rgb):
#   * moment integrator: relative per-pixel standard error 8-23% inside the gas, ~0 on the
#     background (hence the floor); standard error of the image mean 5.1e-4 on a mean of 0.080.
#   * 10 independent seeds of the default medium: empirical std of the image mean 4.7e-4, i.e. the
#     moment-based standard error (5.1e-4) is right to within 10%. 5 disjoint seed pairs:
#     image-mean z in [-1.2, 1.6], max per-pixel z 2.2-3.5, no pixel above 4, rms z 0.62-0.68
#     (per pixel the estimate is conservative: a bright outlier raises its own variance).
#   * So Z_MEAN = 4 is ~4 empirical standard deviations of the mean difference, and a per-pixel
#     cut of z = 4 (0 of 2880 measured pixel pairs exceeded it) with 1% of pixels allowed over
#     it leaves room for noise. test_render_noise_model re-measures seed-vs-seed on every run.
#   * Power: scale doubled gives image-mean z = -18 against the default (and against grid128);
#     test_render_detects_wrong_scale asserts it is rejected.
@pytest.fixture(scope="module")
def renders(gas):
    base = {"type": "particlemap", "positions": gas, "scale": SCALE, "albedo": ALBEDO}
    configs = {"default": base, "exact": {**base, "lookup": "exact"}, "nogrid": {**base, "lookup": "nogrid"},
               "naive": {**base, "lookup": "naive"}, "double": {**base, "scale": 2 * SCALE}}
    out = {}
    seed = 0
    for name, med in configs.items():
        scene = pm_medium.load_dict(moment_scene(med))
        out[name] = [moments(scene, seed := seed + 1, SPP) for _ in range(2)]
    ref_medium = medium(gas, scale=SCALE, albedo=ALBEDO)
    grid, bbox, _ = voxelise(ref_medium.density, 128)
    scene = mi.load_dict(moment_scene(grid_medium_dict(grid, bbox, SCALE, ALBEDO)))
    out["grid128"] = [moments(scene, seed := seed + 1, SPP) for _ in range(2)]
    return out


def test_render_noise_model(renders):
    """Two seeds of one configuration pass the check: the variance estimate is not too small."""
    a, b = renders["default"]
    frac, z_mean, rms = statistics(a, b)
    assert frac <= MAX_FRAC and abs(z_mean) <= Z_MEAN, (frac, z_mean, rms)
    assert 0.3 < rms < 1.5, rms  # sanity: the z statistic has roughly unit scale
    assert combine(renders["default"])[0].mean() > 0.06  # the gas is visible above 0.05 background


@pytest.mark.parametrize("other", ["exact", "nogrid", "naive", "grid128"])
def test_render_agrees(renders, other):
    a, b = combine(renders["default"]), combine(renders[other])
    assert agree(a, b), statistics(a, b)


def test_render_detects_wrong_scale(renders):
    a, b = combine(renders["default"]), combine(renders["double"])
    assert not agree(a, b), statistics(a, b)
    g = combine(renders["grid128"])
    assert not agree(g, b), statistics(g, b)


# -- 4. XML scenes -----------------------------------------------------------------------------------

BOX_OBJ = "\n".join(["v -1 -1 -1", "v 1 -1 -1", "v 1 1 -1", "v -1 1 -1",
                     "v -1 -1 1", "v 1 -1 1", "v 1 1 1", "v -1 1 1",
                     "f 1 3 2", "f 1 4 3", "f 5 6 7", "f 5 7 8", "f 1 2 6", "f 1 6 5",
                     "f 4 8 7", "f 4 7 3", "f 1 5 8", "f 1 8 4", "f 2 3 7", "f 2 7 6"]) + "\n"

SHAPES = {
    "cube": '<shape type="cube"><bsdf type="null"/><ref name="interior" id="gas"/></shape>',
    "sphere": '<shape type="sphere"><float name="radius" value="1"/><bsdf type="null"/>'
              '<ref name="interior" id="gas"/></shape>',
    "obj": '<shape type="obj"><string name="filename" value="box.obj"/><bsdf type="null"/>'
           '<ref name="interior" id="gas"/></shape>',
}

XML = """<scene version="3.0.0">
  <medium type="particlemap" id="gas">
    <string name="filename" value="gas.npy"/>
    <float name="scale" value="20"/>
    <rgb name="albedo" value="0.9, 0.9, 0.9"/>
    {phase}
  </medium>
  <integrator type="volpath"><integer name="max_depth" value="16"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="{origin}" target="0,0,0" up="0,1,0"/></transform>
    {sensor_medium}
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
      <string name="pixel_format" value="rgb"/><rfilter type="box"/></film>
    <sampler type="independent"><integer name="sample_count" value="16"/></sampler>
  </sensor>
  <emitter type="constant"><rgb name="radiance" value="0.05"/></emitter>
  <emitter type="directional"><vector name="direction" value="0,-1,-1"/><rgb name="irradiance" value="4"/></emitter>
  {shape}
</scene>"""


@pytest.fixture
def xml_dir(tmp_path):
    np.save(tmp_path / "gas.npy", blobs(5, 600, k=2, sigma=0.08, spread=0.2))
    (tmp_path / "box.obj").write_text(BOX_OBJ)
    return tmp_path


def load_xml(directory, shape="cube", origin="0,0,3", sensor_medium="", phase=""):
    (directory / "scene.xml").write_text(XML.format(shape=SHAPES[shape], origin=origin,
                                                    sensor_medium=sensor_medium, phase=phase))
    return mi.load_file(str(directory / "scene.xml"))


@pytest.mark.parametrize("shape", ["cube", "sphere", "obj"])
def test_xml_shapes(xml_dir, shape, monkeypatch):
    monkeypatch.chdir("/")  # 'gas.npy' must resolve relative to the scene file, not the cwd
    scene = load_xml(xml_dir, shape)
    med = scene.shapes()[0].interior_medium()
    assert med.source == str(xml_dir / "gas.npy")
    img = render_checked(scene, seed=1)[..., :3]
    centre = img[4:12, 4:12].mean()
    assert centre > 0.08, centre  # gas lit by the sun, well above the 0.05 background
    assert np.abs(img[0, 0] - 0.05).max() < 0.01  # a corner sees only the background


@pytest.mark.parametrize("ref", ['<ref id="gas"/>', '<ref name="medium" id="gas"/>'])
def test_xml_camera_inside_medium(xml_dir, ref):
    scene = load_xml(xml_dir, "cube", origin="0,0,0.5", sensor_medium=ref)
    assert scene.sensors()[0].get_medium() is not None
    img = render_checked(scene, seed=2)[..., :3]
    empty = render_checked(load_xml(xml_dir, "cube", origin="0,0,0.5"), seed=2)[..., :3]
    assert img.mean() > 0.0
    # The camera medium adds in-scattered sunlight from the gas in front of the lens.
    assert img.mean() > empty.mean() + 0.02, (img.mean(), empty.mean())


@pytest.mark.parametrize("phase", ['<phase type="hg"><float name="g" value="0.6"/></phase>',
                                   '<phase type="rayleigh"/>'])
def test_xml_phase_functions(xml_dir, phase):
    scene = load_xml(xml_dir, "cube", phase=phase)
    name = scene.shapes()[0].interior_medium().phase_function().class_name()
    assert ("HG" in name) if "hg" in phase else ("Rayleigh" in name), name
    img = render_checked(scene, seed=3)[..., :3]
    assert img[4:12, 4:12].mean() > 0.06


def test_xml_two_media(tmp_path):
    np.save(tmp_path / "a.npy", blobs(21, 700, k=2, sigma=0.05, spread=0.15))
    np.save(tmp_path / "b.npy", blobs(22, 400, k=3, sigma=0.05, spread=0.15))
    xml = """<scene version="3.0.0">
      <medium type="particlemap" id="left">
        <string name="filename" value="a.npy"/><float name="scale" value="25"/>
        <transform name="to_world"><translate x="-0.9"/></transform>
      </medium>
      <medium type="particlemap" id="right">
        <string name="filename" value="b.npy"/><float name="scale" value="25"/><float name="k2" value="40"/>
        <transform name="to_world"><translate x="0.9"/></transform>
      </medium>
      <integrator type="volpath"/>
      <sensor type="perspective"><float name="fov" value="50"/>
        <transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="16"/>
          <string name="pixel_format" value="rgb"/><rfilter type="box"/></film>
        <sampler type="independent"><integer name="sample_count" value="16"/></sampler>
      </sensor>
      <emitter type="constant"><rgb name="radiance" value="0.05"/></emitter>
      <emitter type="directional"><vector name="direction" value="0,-1,-1"/><rgb name="irradiance" value="4"/></emitter>
      <shape type="cube"><transform name="to_world"><scale value="0.7"/><translate x="-0.9"/></transform>
        <bsdf type="null"/><ref name="interior" id="left"/></shape>
      <shape type="cube"><transform name="to_world"><scale value="0.7"/><translate x="0.9"/></transform>
        <bsdf type="null"/><ref name="interior" id="right"/></shape>
    </scene>"""
    (tmp_path / "scene.xml").write_text(xml)
    scene = mi.load_file(str(tmp_path / "scene.xml"))
    media = {s.interior_medium().particle_map.n for s in scene.shapes()}
    assert media == {700, 400}
    img = render_checked(scene, seed=4)[..., :3].mean(-1)
    bg = 0.05
    assert abs(img[0, 0] - bg) < 0.01 and abs(img[0, 15] - bg) < 0.01  # between/outside: background
    left, right = img[:, :16], img[:, 16:]
    assert left.max() > 2 * bg and right.max() > 2 * bg, (left.max(), right.max())
    # Measured: 25 and 17 pixels above 1.5x background (of 256 per half; the blobs are small).
    assert (left > 1.5 * bg).sum() >= 8 and (right > 1.5 * bg).sum() >= 8


def test_load_string(gas, tmp_path):
    """mi.load_string, the medium nested in its shape, the particle file given by absolute path."""
    np.save(tmp_path / "g.npy", gas)
    scene = mi.load_string("""<scene version="3.0.0">
      <shape type="cube"><bsdf type="null"/>
        <medium type="particlemap" name="interior">
          <string name="filename" value="%s"/><float name="scale" value="5"/>
        </medium></shape></scene>""" % (tmp_path / "g.npy"))
    assert scene.shapes()[0].interior_medium().particle_map.n == len(gas)


# -- 5. bad parameters ---------------------------------------------------------------------------

SMALL = blobs(3, 20)

BAD = [
    ({"scale": -1.0}, r"'scale' = -1\.0"),
    ({"k2": -2.0}, r"'k2' = -2\.0"),
    ({"k2": 0.0}, r"'k2' = 0\.0"),
    ({"w1": 1.5}, r"'w1' = 1\.5"),
    ({"w1": -0.1}, r"'w1' = -0\.1"),
    ({"neighbors": 0}, r"'neighbors' = 0"),
    ({"neighbors": 21}, r"'neighbors' = 21"),
    ({"albedo": 1.5}, r"'albedo' = \[1\.5"),
    ({"albedo": {"type": "rgb", "value": [0.5, 1.2, 0.5]}}, r"'albedo' = \[0\.5, 1\.2"),
    ({"candidates": 5}, r"'candidates' = 5 must be 0 or in \[neighbors=8, 63\]"),
    ({"candidates": 64}, r"'candidates' = 64"),
    ({"candidates": -1}, r"'candidates' = -1"),
    ({"candidates": 1.5}, r"'candidates' = 1\.5 must be an integer"),
    ({"lookup": "fast"}, r"'lookup' = 'fast' is not one of thinned, exact, nogrid, naive"),
    ({"lookup": "use_grid"}, r"'lookup' = 'use_grid' is not one of"),
]


@pytest.mark.parametrize("extra, msg", BAD, ids=[f"{next(iter(e))}={list(e.values())[0]}" for e, _ in BAD])
def test_bad_parameters(extra, msg):
    with pytest.raises(Exception, match=msg):
        medium(SMALL, **extra)


def test_bad_sources(tmp_path):
    np.save(tmp_path / "p.npy", SMALL)
    with pytest.raises(Exception, match=r"exactly one of 'filename' and 'positions'.*both"):
        medium(SMALL, filename=str(tmp_path / "p.npy"))
    with pytest.raises(Exception, match=r"exactly one of 'filename' and 'positions'.*neither"):
        pm_medium.load_dict({"type": "particlemap"})
    missing = tmp_path / "no_such_particles.npy"
    with pytest.raises(Exception, match="no_such_particles.npy"):
        pm_medium.load_dict({"type": "particlemap", "filename": str(missing)})
    bad = SMALL.copy()
    bad[7, 1] = np.nan
    with pytest.raises(Exception, match=r"positions.*NaN.*row 7"):
        medium(bad)


def test_good_rgb_albedo_accepted():
    med = medium(SMALL, albedo={"type": "rgb", "value": [0.5, 0.2, 1.0]})
    assert np.allclose(np.asarray(med.albedo).ravel(), [0.5, 0.2, 1.0])


# -- 6. scene parameters ----------------------------------------------------------------------------

def plain_scene(gas, spp=32):
    return {"type": "scene", "integrator": {"type": "volpath", "max_depth": 16},
            "gas": {"type": "particlemap", "positions": gas, "scale": SCALE},
            "sensor": camera([0, 0, 2.6], res=16, spp=spp),
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}},
            "sun": {"type": "directional", "direction": [0.3, -1, -1],
                    "irradiance": {"type": "rgb", "value": 1.0}},
            "cube": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "gas"}}}


def test_traverse_scale_albedo(gas):
    scene = pm_medium.load_dict(plain_scene(gas))
    med = scene.shapes()[0].interior_medium()
    pmap, maj = med.particle_map, float(np.asarray(med.get_majorant(mi.MediumInteraction3f())).ravel()[0])
    params = mi.traverse(scene)
    assert "gas.scale" in params and "gas.albedo" in params
    before = render_checked(scene, seed=5)[..., :3].mean()
    # Bright background (0.5) behind the gas: more extinction darkens the image.
    params["gas.scale"] = 2 * SCALE
    params.update()
    assert med.particle_map is pmap
    maj2 = float(np.asarray(med.get_majorant(mi.MediumInteraction3f())).ravel()[0])
    assert maj2 == pytest.approx(2 * maj, rel=1e-6)
    after = render_checked(scene, seed=5)[..., :3].mean()
    assert after < before - 0.01, (before, after)
    params["gas.albedo"] = mi.Color3f(0.1, 0.1, 0.1)
    params.update()
    dark = render_checked(scene, seed=5)[..., :3].mean()
    assert dark < after - 0.01, (after, dark)
    assert med.particle_map is pmap


# -- 7. registration -------------------------------------------------------------------------------

def test_register_twice_harmless(gas):
    pm_medium.register()
    pm_medium.register()
    assert medium(gas[:100]).particle_map.n == 100


def test_register_without_variant_fails():
    r = subprocess.run([sys.executable, "-c", "import pm_medium; pm_medium.register()"],
                       capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode != 0
    assert "set_variant" in r.stderr, r.stderr


# -- Mitsuba's other volumetric integrators ------------------------------------------------------

def test_volpathmis_and_prbvolpath_render_the_medium():
    """volpathmis and prbvolpath (forward) render the particlemap medium like volpath: finite,
    same image mean. Measured on this scene (16x16, 64 spp, 4 seeds each): means 0.4522, 0.4517,
    0.4501 with seed-to-seed std 0.0018, 0.0012, 0.0029; the tolerance, 0.015 (5x the largest
    std of a single render), fails for a 4% change in brightness."""
    root = Path(__file__).resolve().parents[1]
    means = {}
    for integ in ("volpath", "volpathmis", "prbvolpath"):
        scene = mi.load_file(str(root / "scenes" / "eg99.xml"), res="16", spp="64", integrator=integ)
        img = np.asarray(mi.render(scene, seed=7))
        assert np.isfinite(img).all()
        means[integ] = float(img.mean())
    assert abs(means["volpathmis"] - means["volpath"]) < 0.015, means
    assert abs(means["prbvolpath"] - means["volpath"]) < 0.015, means
