"""Tests for the ``particlemap`` medium plugin (pm_medium.media.particlemap) against references
we did not write. Its density is tested in test_density.py.

* Renders: Mitsuba's own ``volpath`` (inside the ``moment`` integrator, for per-pixel variances),
  for every lookup mode, and Mitsuba's ``heterogeneous`` + ``gridvolume`` medium holding the
  voxelised density; ``volpathmis`` and ``prbvolpath`` against ``volpath``.
* Scenes: loaded through Mitsuba's XML parser (``mi.load_string`` / ``mi.load_file``).
* Parameters: the messages of bad ones, ``mi.traverse`` updates, plugin registration.

Every render in this file is checked to be finite.
"""

from __future__ import annotations

import gc
import subprocess
import sys
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest
from scipy.spatial import cKDTree

import pm_medium
from pm_medium.tools.voxelise import grid_medium_dict, voxelise

from helpers import P3, blobs, constant_emitter, directional_emitter, jit_storage, medium, null_cube, perspective
from render_stats import agree, assert_seed_noise, combine, moments, render_checked, statistics

pytestmark = pytest.mark.usefixtures("registered")


# -- 1. renders against each other and against Mitsuba's grid medium --------------------------------

RES, SPP = 24, 64
SCALE, ALBEDO = 15.0, 0.75
# Thresholds (render_stats): per-pixel z above 4 in at most 1% of pixels (5 of 576 here), image
# means within 4 standard errors; justified by the measurements below.


def moment_scene(interior):
    """volpath in the moment integrator; the gas (a medium dict) in a null cube, lit by a dim
    environment and the sun."""
    return {
        "type": "scene",
        "integrator": {"type": "moment", "nested": {"type": "volpath", "max_depth": 16}},
        "sensor": perspective([0, 0, 2.6], [0, 0, 0], RES, SPP),
        "env": constant_emitter(0.05),
        "sun": directional_emitter([0.3, -1, -1], 4.0),
        "cube": null_cube(interior),
    }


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
# Cost: 12 renders, 4-8 s on 2 cores; every test that uses them is marked slow.
@pytest.fixture(scope="module")
def renders(gas):
    base = {"type": "particlemap", "positions": gas, "scale": SCALE, "albedo": ALBEDO}
    configs = {
        "default": base,
        "exact": {**base, "lookup": "exact"},
        "nogrid": {**base, "lookup": "nogrid"},
        "naive": {**base, "lookup": "naive"},
        "double": {**base, "scale": 2 * SCALE},
    }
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


@pytest.mark.slow
def test_render_noise_model(renders):
    """Two seeds of one configuration pass the check: the variance estimate is not too small."""
    assert_seed_noise(*renders["default"], rms_low=0.3)
    assert combine(renders["default"])[0].mean() > 0.06  # the gas is visible above 0.05 background


@pytest.mark.slow
@pytest.mark.parametrize("other", ["exact", "nogrid", "naive", "grid128"])
def test_render_agrees(renders, other):
    a, b = combine(renders["default"]), combine(renders[other])
    assert agree(a, b), statistics(a, b)


@pytest.mark.slow
def test_render_detects_wrong_scale(renders):
    a, b = combine(renders["default"]), combine(renders["double"])
    assert not agree(a, b), statistics(a, b)
    g = combine(renders["grid128"])
    assert not agree(g, b), statistics(g, b)


# -- 2. XML scenes -----------------------------------------------------------------------------------

BOX_OBJ = (
    "\n".join(
        [
            "v -1 -1 -1",
            "v 1 -1 -1",
            "v 1 1 -1",
            "v -1 1 -1",
            "v -1 -1 1",
            "v 1 -1 1",
            "v 1 1 1",
            "v -1 1 1",
            "f 1 3 2",
            "f 1 4 3",
            "f 5 6 7",
            "f 5 7 8",
            "f 1 2 6",
            "f 1 6 5",
            "f 4 8 7",
            "f 4 7 3",
            "f 1 5 8",
            "f 1 8 4",
            "f 2 3 7",
            "f 2 7 6",
        ]
    )
    + "\n"
)

SHAPES = {
    "cube": '<shape type="cube"><bsdf type="null"/><ref name="interior" id="gas"/></shape>',
    "sphere": '<shape type="sphere"><float name="radius" value="1"/><bsdf type="null"/>'
    '<ref name="interior" id="gas"/></shape>',
    "obj": '<shape type="obj"><string name="filename" value="box.obj"/><bsdf type="null"/>'
    '<ref name="interior" id="gas"/></shape>',
}


def xml_sensor(fov, origin, width, height, sensor_medium=""):
    """A perspective sensor looking at the origin, 16 spp, an RGB film with a box filter."""
    return f"""<sensor type="perspective">
    <float name="fov" value="{fov}"/>
    <transform name="to_world"><lookat origin="{origin}" target="0,0,0" up="0,1,0"/></transform>
    {sensor_medium}
    <film type="hdrfilm"><integer name="width" value="{width}"/><integer name="height" value="{height}"/>
      <string name="pixel_format" value="rgb"/><rfilter type="box"/></film>
    <sampler type="independent"><integer name="sample_count" value="16"/></sampler>
  </sensor>"""


XML_LIGHTS = """<emitter type="constant"><rgb name="radiance" value="0.05"/></emitter>
  <emitter type="directional"><vector name="direction" value="0,-1,-1"/><rgb name="irradiance" value="4"/></emitter>"""

XML = """<scene version="3.0.0">
  <medium type="particlemap" id="gas">
    <string name="filename" value="gas.npy"/>
    <float name="scale" value="20"/>
    <rgb name="albedo" value="0.9, 0.9, 0.9"/>
    {phase}
  </medium>
  <integrator type="volpath"><integer name="max_depth" value="16"/></integrator>
  {sensor}
  {lights}
  {shape}
</scene>"""


@pytest.fixture
def xml_dir(tmp_path):
    np.save(tmp_path / "gas.npy", blobs(5, 600, k=2, sigma=0.08, spread=0.2))
    (tmp_path / "box.obj").write_text(BOX_OBJ)
    return tmp_path


def load_xml(directory, shape="cube", origin="0,0,3", sensor_medium="", phase=""):
    (directory / "scene.xml").write_text(
        XML.format(
            phase=phase, sensor=xml_sensor(40, origin, 16, 16, sensor_medium), lights=XML_LIGHTS, shape=SHAPES[shape]
        )
    )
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


@pytest.mark.parametrize(
    "phase", ['<phase type="hg"><float name="g" value="0.6"/></phase>', '<phase type="rayleigh"/>']
)
def test_xml_phase_functions(xml_dir, phase):
    scene = load_xml(xml_dir, "cube", phase=phase)
    name = scene.shapes()[0].interior_medium().phase_function().class_name()
    assert ("HG" in name) if "hg" in phase else ("Rayleigh" in name), name
    img = render_checked(scene, seed=3)[..., :3]
    assert img[4:12, 4:12].mean() > 0.06


def test_xml_two_media(tmp_path):
    np.save(tmp_path / "a.npy", blobs(21, 700, k=2, sigma=0.05, spread=0.15))
    np.save(tmp_path / "b.npy", blobs(22, 400, k=3, sigma=0.05, spread=0.15))
    xml = f"""<scene version="3.0.0">
      <medium type="particlemap" id="left">
        <string name="filename" value="a.npy"/><float name="scale" value="25"/>
        <transform name="to_world"><translate x="-0.9"/></transform>
      </medium>
      <medium type="particlemap" id="right">
        <string name="filename" value="b.npy"/><float name="scale" value="25"/><float name="k2" value="40"/>
        <transform name="to_world"><translate x="0.9"/></transform>
      </medium>
      <integrator type="volpath"/>
      {xml_sensor(50, "0,0,4", 32, 16)}
      {XML_LIGHTS}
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
    """mi.load_string, the medium nested in its shape, the particle file given by absolute path;
    the tree layout as an XML string."""
    np.save(tmp_path / "g.npy", gas)
    scene = mi.load_string(
        """<scene version="3.0.0">
      <shape type="cube"><bsdf type="null"/>
        <medium type="particlemap" name="interior">
          <string name="filename" value="%s"/><float name="scale" value="5"/>
          <string name="tree" value="compact"/>
        </medium></shape></scene>"""
        % (tmp_path / "g.npy")
    )
    pmap = scene.shapes()[0].interior_medium().particle_map
    assert pmap.n == len(gas) and pmap.layout == "compact"


# -- 3. bad parameters ---------------------------------------------------------------------------

SMALL = blobs(3, 20)

BAD = [
    ({"scale": -1.0}, r"'scale' = -1\.0"),
    ({"k2": -2.0}, r"'k2' = -2\.0"),
    ({"k2": 0.0}, r"'k2' = 0\.0"),
    # R = ln(1e4)/k2 pads the box past float32 squared distances: every search would find
    # nothing (it rendered no gas at all, silently, before the check).
    ({"k2": 1e-20}, r"padded by R = ln\(1e4\)/k2 = 9\.21e\+20 \(parameter 'k2' = 1e-20.*spans"),
    ({"w1": 1.5}, r"'w1' = 1\.5"),
    ({"w1": -0.1}, r"'w1' = -0\.1"),
    ({"neighbors": 0}, r"'neighbors' = 0"),
    ({"neighbors": 65}, r"'neighbors' = 65 must be in \[1, 64\]"),
    ({"albedo": 1.5}, r"'albedo' = \[1\.5"),
    ({"albedo": {"type": "rgb", "value": [0.5, 1.2, 0.5]}}, r"'albedo' = \[0\.5, 1\.2"),
    ({"candidates": 5}, r"'candidates' = 5 must be -1 \(the default\), 0 \(no tables\) or in \[neighbors=8, 63\]"),
    ({"candidates": 64}, r"'candidates' = 64"),
    ({"candidates": -2}, r"'candidates' = -2"),
    ({"candidates": 1.5}, r"'candidates' = 1\.5 must be an integer"),
    ({"lookup": "fast"}, r"'lookup' = 'fast' is not one of thinned, exact, nogrid, naive"),
    ({"lookup": "use_grid"}, r"'lookup' = 'use_grid' is not one of"),
    ({"tree": "small"}, r"'tree' = 'small' is not one of fast, compact"),
    # A string's characters were read as channels ('101' -> (1, 0, 1)).
    ({"albedo": "101"}, r"'albedo' = '101' must be a float or an RGB value, not a string"),
    # (refused as "a float or an RGB value", though the documentation said "or spectrum")
    (
        {"albedo": {"type": "spectrum", "value": [(400.0, 0.1), (700.0, 0.9)]}},
        r"'albedo' = .* must be a float, an RGB value or a uniform spectrum \(one that varies with wavelength",
    ),
    # A mean free path below float32's steps at the box's coordinates: trackers cannot advance
    # rays (16x16 at 1 spp took 43 s at 1e8; at 1e12 a render did not end).
    ({"scale": 1e12}, r"'scale' = 1e\+12 gives the gas a majorant sigma_t of .* float32 steps"),
    # The same where eq. 4's falloff makes the box: 'k2' is named (it blamed the scale, and
    # advised moving a gas already at the origin).
    (
        {"k2": 1e-4, "scale": 40.0},
        r"'k2' = 0\.0001 pads the gas's box by R = ln\(1e4\)/k2 = 9\.21e\+04 .* a larger 'k2'",
    ),
]


@pytest.mark.parametrize("extra, msg", BAD, ids=[f"{next(iter(e))}={list(e.values())[0]}" for e, _ in BAD])
def test_bad_parameters(extra, msg):
    with pytest.raises(Exception, match=msg):
        medium(SMALL, **extra)


def test_none_value_is_refused_by_load_dict():
    """A parameter given as None (a Python default passed on) is a ValueError naming it and its
    place, before Mitsuba 3.9.1's load_dict, which crashes the process on one (segfault)."""
    with pytest.raises(ValueError, match=r"parameter 'k2' of 'particlemap' at the top is None"):
        medium(SMALL, k2=None)
    scene = {"type": "scene", "gas": {"type": "particlemap", "positions": SMALL, "phase": {"type": "hg", "g": None}}}
    with pytest.raises(ValueError, match=r"parameter 'g' of 'hg' at gas.phase is None"):
        pm_medium.load_dict(scene)


@pytest.mark.parametrize(
    "bad, problem",
    [
        (np.array([["a", "b", "c"]]), "dtype <U1"),
        (np.array([[True, False, True]] * 20), "dtype bool"),
        (np.full((20, 3), 1e300), "too large for float32"),
        (np.zeros((20, 2)), r"shape \(N, 3\), found shape \(20, 2\)"),
    ],
)
def test_load_dict_checks_numpy_positions_before_float32(bad, problem):
    """Numpy positions given to pm_medium.load_dict are checked as a file's are, before any
    cast to float32 (which read strings and bools as numbers and 1e300 as inf), naming the
    parameter."""
    with pytest.raises(ValueError, match=r"load_dict: parameter 'positions' of 'particlemap' at gas: .*" + problem):
        pm_medium.load_dict({"type": "scene", "gas": {"type": "particlemap", "positions": bad}})


def test_load_dict_takes_nested_lists_of_positions():
    """Positions as a list of [x, y, z] lists (Mitsuba's own load_dict refused them) load as the
    same array does; a ragged list is the same error naming the parameter."""
    lists = SMALL.astype(np.float64).tolist()
    a = pm_medium.load_dict({"type": "particlemap", "positions": lists})
    b = pm_medium.load_dict({"type": "particlemap", "positions": SMALL})
    np.testing.assert_array_equal(a.particle_map.positions_numpy(), b.particle_map.positions_numpy())
    with pytest.raises(ValueError, match=r"load_dict: parameter 'positions' of 'particlemap' at the top: "):
        pm_medium.load_dict({"type": "particlemap", "positions": [[0, 0, 0], [1, 2]]})


def test_bad_to_world():
    """A to_world the particles cannot follow is refused at load, naming it: a projective matrix
    (its last row was dropped silently), NaN entries, and a scale that takes particles past
    float32's range."""
    T = mi.ScalarTransform4f
    affine = r"parameter 'to_world' = \[\[.*\]\] must be a finite affine transform \(last row 0, 0, 0, 1\)"
    for tw, msg in (
        (mi.ScalarProjectiveTransform4f().perspective(30, 0.1, 10), affine),
        (T().translate([float("nan"), 0.0, 0.0]), affine),
        (T([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]), affine),
        (T().scale(3e38), r"parameter 'to_world' takes particle \d+ \(.*\) to \(.*inf.*\), beyond float32's range"),
    ):
        with pytest.raises(Exception, match=msg):  # Mitsuba's parser wraps the ValueError
            medium(SMALL + np.float32(5.0), to_world=tw)  # (5 * 3e38 is past float32's 3.4e38)
    assert medium(SMALL, to_world=T().scale(2.0)).particle_map.n == len(SMALL)  # a good one loads


def test_gas_too_sparse_for_any_density_loads():
    """w1 = 0 and 8 particles 10 falloff reaches apart: no point has its 8th neighbour within R,
    so every cell's bound is negligible and no lookup searches (a width-0 set of live cells once
    crashed Dr.Jit in the bound grid's start nodes); eq. 4 is below eps everywhere (cKDTree)."""
    from scipy.spatial import cKDTree

    from pm_medium.density import EPS

    pts = (np.indices((2, 2, 2)).reshape(3, -1).T * 3.0).astype(np.float32)  # R = ln(1e4)/30 = 0.31
    med = medium(pts, neighbors=8, w1=0.0)
    assert not np.any(med.density.grid.search_np > 0)
    q = (np.random.default_rng(3).random((2000, 3)) * 3.6 - 0.3).astype(np.float32)
    d8, _ = cKDTree(pts.astype(np.float64)).query(q.astype(np.float64), k=8)
    assert np.all(np.exp(-30.0 * d8[:, -1]) < EPS)  # the reference: negligible everywhere
    assert np.all(med.density.eval_numpy(q) == 0.0)


def test_bad_sources(tmp_path):
    np.save(tmp_path / "p.npy", SMALL)
    with pytest.raises(Exception, match=r"exactly one of 'filename' and 'positions'.*both"):
        medium(SMALL, filename=str(tmp_path / "p.npy"))
    with pytest.raises(Exception, match=r"exactly one of 'filename' and 'positions'.*neither"):
        pm_medium.load_dict({"type": "particlemap"})
    missing = tmp_path / "no_such_particles.npy"
    with pytest.raises(Exception, match=r"parameter 'filename' = '[^']*no_such_particles.npy': no such particle file"):
        pm_medium.load_dict({"type": "particlemap", "filename": str(missing)})
    with pytest.raises(Exception, match=r"parameter 'filename' = '' is empty: it must name a particle file"):
        pm_medium.load_dict({"type": "particlemap", "filename": ""})  # (it resolved to a folder)
    np.save(tmp_path / "flat.npy", SMALL[:, :2])
    with pytest.raises(Exception, match=r"parameter 'filename' = '[^']*flat.npy': expected .*\(N, 3\)"):
        pm_medium.load_dict({"type": "particlemap", "filename": str(tmp_path / "flat.npy")})
    bad = SMALL.copy()
    bad[7, 1] = np.nan
    with pytest.raises(Exception, match=r"positions.*NaN.*row 7"):
        medium(bad)


def test_good_rgb_albedo_accepted():
    med = medium(SMALL, albedo={"type": "rgb", "value": [0.5, 0.2, 1.0]})
    assert np.allclose(np.asarray(med.albedo).ravel(), [0.5, 0.2, 1.0])
    # A uniform <spectrum> is its value (it was refused).
    med = medium(SMALL, albedo={"type": "spectrum", "value": 0.35})
    assert np.allclose(np.asarray(med.albedo).ravel(), [0.35] * 3)


# -- 4. scene parameters ----------------------------------------------------------------------------


def plain_scene(gas, spp=32):
    return {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": 16},
        "gas": {"type": "particlemap", "positions": gas, "scale": SCALE},
        "sensor": perspective([0, 0, 2.6], [0, 0, 0], 16, spp),
        "env": constant_emitter(0.5),
        "sun": directional_emitter([0.3, -1, -1], 1.0),
        "cube": null_cube("gas"),
    }


@pytest.mark.parametrize("integrator", ["volpath", "pmvolpath"])
def test_positions_update_equals_fresh_load(gas, integrator):
    """New particles through mi.traverse (the time-step loop) give the image of a scene loaded
    from them, bit for bit at the same seed, also when the count changes (down to 5 particles,
    fewer than neighbors = 8, and back); four times in a row."""
    scene = pm_medium.load_dict(plain_scene(gas))
    scene_int = mi.load_dict({"type": integrator, "max_depth": 16})
    params = mi.traverse(scene)
    assert params["gas.positions"].shape == (len(gas), 3)
    updates = (gas[::2] + np.float32(0.05), gas[:700] * np.float32(0.9), gas[:5], gas[::3])
    for i, new in enumerate(updates):
        params["gas.positions"] = mi.TensorXf(new)
        params.update()
        med = scene.shapes()[0].interior_medium()
        assert med.particle_map.n == len(new)
        got = render_checked(scene, integrator=scene_int, seed=3)
        fresh = render_checked(pm_medium.load_dict(plain_scene(new)), integrator=scene_int, seed=3)
        np.testing.assert_array_equal(got, fresh, err_msg=f"update {i}")


EMPTY = np.zeros((0, 3), np.float32)
# Integrators that render an empty gas: Mitsuba's volumetric ones, ours, the paper's in both modes.
EMPTY_INTEGRATORS = {
    "volpath": {"type": "volpath", "max_depth": 16},
    "volpathmis": {"type": "volpathmis", "max_depth": 16},
    "prbvolpath": {"type": "prbvolpath", "max_depth": 16},
    "pmvolpath": {"type": "pmvolpath", "max_depth": 16},
    "lowalbedo": {"type": "lowalbedo"},
    "lowalbedo beer": {"type": "lowalbedo", "attenuation": "beer"},
}


@pytest.mark.parametrize("integrator", list(EMPTY_INTEGRATORS))
def test_empty_gas_renders_as_no_gas(gas, integrator):
    """A gas of zero particles, loaded so or reached by an in-place update, renders as no gas:
    the camera sees the constant emitter through the null cube, 0.5 in every pixel (its
    structures' stand-in particle sits at the origin, in view, and shows nowhere). Its sigma_t
    and cylinder counts are 0 there, the majorant 0; the particles given back render the image
    of a fresh load of them, bit for bit."""
    scene_int = mi.load_dict(EMPTY_INTEGRATORS[integrator])
    empty = pm_medium.load_dict(plain_scene(EMPTY, spp=4))
    med = empty.shapes()[0].interior_medium()
    assert med.n_particles == 0 and "particles = 0" in str(med)
    np.testing.assert_allclose(render_checked(empty, integrator=scene_int, seed=1), 0.5, rtol=1e-6)

    scene = pm_medium.load_dict(plain_scene(gas, spp=4))
    med = scene.shapes()[0].interior_medium()
    params = mi.traverse(scene)
    params["gas.positions"] = mi.TensorXf(EMPTY)
    params.update()
    assert med.n_particles == 0 and params["gas.positions"].shape == (0, 3)
    np.testing.assert_allclose(render_checked(scene, integrator=scene_int, seed=1), 0.5, rtol=1e-6)
    at = np.concatenate([np.zeros((1, 3), np.float32), gas[:63]])
    assert not np.any(np.asarray(med.sigma_t(mi.Point3f(*(at[:, a] for a in range(3))))))
    assert float(np.asarray(med.majorant)[0]) == 0.0
    ray = mi.Ray3f(mi.Point3f(-2.0, 0.0, 0.0), mi.Vector3f(1.0, 0.0, 0.0))
    assert int(np.asarray(med.count_in_cylinder(ray, 0.0, 4.0, 0.5))[0]) == 0  # through the stand-in
    params["gas.positions"] = mi.TensorXf(gas)
    params.update()
    assert med.n_particles == len(gas)
    fresh = pm_medium.load_dict(plain_scene(gas, spp=4))
    np.testing.assert_array_equal(
        render_checked(scene, integrator=scene_int, seed=2), render_checked(fresh, integrator=scene_int, seed=2)
    )


def test_empty_gas_over_a_lit_floor_equals_mitsubas_empty_medium():
    """Shadow rays through an empty gas: a diffuse floor under the sun, seen and lit through the
    null cube, renders with volpath exactly as it does with Mitsuba's homogeneous medium of
    sigma_t = 0 in the cube (both media have majorant 0, so the samples are drawn alike)."""

    def scene(interior):
        return {
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": 8},
            "sensor": perspective([0, 1.5, 3.0], [0, -0.5, 0], 16, 8),
            "sun": directional_emitter([0.3, -1, -0.5], 2.0),
            "env": constant_emitter(0.2),
            "floor": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, -1.2, 0]).rotate([1, 0, 0], -90).scale(3),
                "bsdf": {"type": "diffuse"},
            },
            "cube": null_cube(interior),
        }

    ours = render_checked(pm_medium.load_dict(scene({"type": "particlemap", "positions": EMPTY})), seed=5)
    theirs = render_checked(mi.load_dict(scene({"type": "homogeneous", "sigma_t": 0.0})), seed=5)
    assert ours.max() > 0.3  # the lit floor is in view
    np.testing.assert_array_equal(ours, theirs)


def test_empty_particle_files_load_as_an_empty_gas(tmp_path):
    """From an XML scene, through Mitsuba's parser: an .npy of shape (0, 3), an .npz state of
    no particles, a PLY of no vertices and a CSV with only its header are empty gases; a CSV
    with nothing in it at all stays an error (a file whose writing failed, perhaps)."""
    np.save(tmp_path / "e.npy", EMPTY)
    np.savez(tmp_path / "e.npz", positions=EMPTY)
    (tmp_path / "e.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    (tmp_path / "e.csv").write_text("x,y,z\n")
    (tmp_path / "blank.csv").write_text("")
    xml = """<scene version="3.0.0"><medium type="particlemap" id="gas">
        <string name="filename" value="{}"/></medium>
        <shape type="cube"><bsdf type="null"/><ref name="interior" id="gas"/></shape></scene>"""
    for name in ("e.npy", "e.npz", "e.ply", "e.csv"):
        scene = mi.load_string(xml.format(tmp_path / name))
        assert scene.shapes()[0].interior_medium().n_particles == 0, name
    with pytest.raises(
        Exception, match=r"parameter 'filename' = .*blank.csv.*contains zero particles \(the CSV file is empty"
    ):
        mi.load_string(xml.format(tmp_path / "blank.csv"))


def test_default_radius_follows_the_particles(gas):
    """The cylinder radius lowalbedo counts with by default is the particles' median
    nearest-neighbour distance over every (n // 4096)-th node's particle (cKDTree over all of
    them), and an in-place update gives the new particles'."""
    scene = pm_medium.load_dict(plain_scene(gas))
    med = scene.shapes()[0].interior_medium()
    params = mi.traverse(scene)
    for new in (None, gas[::2] * np.float32(1.7)):
        if new is not None:
            params["gas.positions"] = mi.TensorXf(new)
            params.update()
        pts = gas if new is None else new
        sample = pts[med.particle_map.perm[:: max(1, len(pts) // 4096)]].astype(np.float64)
        d, _ = cKDTree(pts.astype(np.float64)).query(sample, k=2)
        assert med.default_radius == pytest.approx(np.median(d[:, 1]), rel=1e-6)


def test_bad_positions_update_keeps_the_map(gas):
    scene = pm_medium.load_dict(plain_scene(gas))
    med = scene.shapes()[0].interior_medium()
    before = render_checked(scene, seed=4)
    params = mi.traverse(scene)
    bad = gas.copy()
    bad[7, 1] = np.nan
    params["gas.positions"] = mi.TensorXf(bad)
    with pytest.raises(ValueError, match=r"parameter 'positions'.*NaN.*row 7"):
        params.update()
    assert med.particle_map.n == len(gas)
    np.testing.assert_array_equal(np.asarray(med.positions), gas)  # the old particles, restored
    np.testing.assert_array_equal(render_checked(scene, seed=4), before)
    # Coordinates float32 cannot resolve at this k2: the float32 check's own error (its message
    # once overflowed math.exp at delta > 709, and that OverflowError left the bad positions in
    # the parameter).
    params = mi.traverse(scene)
    params["gas.positions"] = mi.TensorXf(gas + np.float32(1e30))
    with pytest.raises(ValueError, match=r"\|coordinate\| = 1e\+30 .*'k2' = 30 .*more than 1e304"):
        params.update()
    assert med.particle_map.n == len(gas)
    np.testing.assert_array_equal(np.asarray(med.positions), gas)
    np.testing.assert_array_equal(render_checked(scene, seed=4), before)


def test_bad_positions_update_restores_the_last_good_one(gas):
    """After a good update with another count, a bad one restores the updated particles, not
    the loaded ones: the host copy it restores from is replaced at every rebuild."""
    scene = pm_medium.load_dict(plain_scene(gas))
    med = scene.shapes()[0].interior_medium()
    params = mi.traverse(scene)
    params["gas.positions"] = mi.TensorXf(gas[::2])
    params.update()
    bad = gas.copy()
    bad[3, 0] = np.inf
    params["gas.positions"] = mi.TensorXf(bad)
    with pytest.raises(ValueError, match=r"NaN or Inf.*row 3"):
        params.update()
    np.testing.assert_array_equal(np.asarray(med.positions), gas[::2])
    assert med.particle_map.n == len(gas[::2])


@pytest.mark.parametrize("integrator", ["volpath", "pmvolpath", "lowalbedo"])
def test_compact_tree_renders_the_same_image(gas, integrator):
    """The compact kd-tree answers every query as the fast one, so a scene renders the same
    image bit for bit at the same seed: under Mitsuba's volpath (its own tracking, our lookups),
    pmvolpath (tables and the walks they fall back to) and lowalbedo (cylinder counts)."""
    integ = mi.load_dict({"type": integrator} if integrator == "lowalbedo" else {"type": integrator, "max_depth": 16})
    images = []
    for tree in ("fast", "compact"):
        sc = plain_scene(gas, spp=4)
        sc["gas"]["tree"] = tree
        scene = pm_medium.load_dict(sc)
        assert scene.shapes()[0].interior_medium().particle_map.layout == tree
        images.append(render_checked(scene, integrator=integ, seed=5))
    np.testing.assert_array_equal(images[1], images[0])


@pytest.mark.parametrize(
    "extra", [{}, {"candidates": 0, "majorant_resolution": 48}, {"tree": "compact", "majorant_resolution": 48}]
)
def test_nbytes_is_what_the_device_holds(extra):
    """``nbytes`` (the memory benchmark's figure) is all a medium keeps alive on the device,
    measured by Dr.Jit's own accounting of live variables: on load, after an in-place update
    with another count, and nothing once the medium is gone. (Host copies that viewed device
    arrays once kept two per-cell floats alive, 1.39x the figure on the spiral.)"""
    pos = np.load(Path(__file__).resolve().parents[1] / "scenes" / "spiral.npy")[:8000]
    before = jit_storage()
    med = medium(pos, k2=60.0, **extra)
    held = jit_storage() - before
    # Exact but for the medium's own few parameters (scale, albedo, phase: about 100 bytes).
    assert held == pytest.approx(med.nbytes, abs=1024), (held, med.nbytes)
    # Until traversed, the tree holds the only device copy of the points: the exposed tensor
    # (12 bytes per particle) is made by mi.traverse, with the particles as loaded.
    assert med.positions_nbytes == 0
    params = mi.traverse(med)
    assert med.positions_nbytes == 12 * len(pos)
    assert jit_storage() - before == pytest.approx(med.nbytes, abs=1024)
    np.testing.assert_array_equal(np.asarray(params["positions"]), pos.astype(np.float32))
    params["positions"] = mi.TensorXf(pos[:6000] * np.float32(1.1))
    params.update()
    assert med.particle_map.n == 6000
    assert jit_storage() - before == pytest.approx(med.nbytes, abs=1024)
    del med, params
    assert jit_storage() - before == pytest.approx(0.0, abs=1024)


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


def test_traverse_updates_equal_fresh_loads(gas):
    """Every scale and albedo written through mi.traverse takes effect, also after a positions
    update: the image equals that of a scene loaded with those values, bit for bit at the same
    seed. (The medium once rebound its scale at each update, so from the second write on params
    wrote into an object it no longer read.)"""
    scene = pm_medium.load_dict(plain_scene(gas, spp=4))
    params = mi.traverse(scene)
    cur = gas
    for scale, albedo, pos in ((5.0, 0.75, None), (2 * SCALE, 0.75, None), (SCALE, 0.3, gas[::2]), (3.0, 0.9, None)):
        if pos is not None:
            params["gas.positions"] = mi.TensorXf(pos)
            cur = pos
        params["gas.scale"] = scale
        params["gas.albedo"] = mi.Color3f(albedo)
        params.update()
        fresh = plain_scene(cur, spp=4)
        fresh["gas"].update(scale=scale, albedo=albedo)
        np.testing.assert_array_equal(
            render_checked(scene, seed=6), render_checked(pm_medium.load_dict(fresh), seed=6), err_msg=str(scale)
        )


@pytest.mark.parametrize(
    "key, value, msg",
    [
        ("scale", float("inf"), r"'scale' = \[inf\] must be one finite value >= 0"),
        ("scale", float("nan"), r"'scale' = \[nan\]"),
        ("scale", -5.0, r"'scale' = \[-5\.0\]"),
        ("scale", 1e12, r"'scale' = 1e\+12 gives the gas a majorant .* float32 steps"),
        ("albedo", (float("nan"),) * 3, r"'albedo' = \[nan, nan, nan\] must be 3 values in \[0, 1\]"),
        ("albedo", (-1.0,) * 3, r"'albedo' = \[-1\.0"),
        ("albedo", (0.5, 3.0, 0.5), r"'albedo' = \[0\.5, 3\.0, 0\.5\]"),
    ],
)
def test_bad_scale_albedo_update_keeps_the_values(gas, key, value, msg):
    """A bad scale or albedo through mi.traverse is an error naming it and the value (once: NaN
    or Inf pixels, a render without end, negative or brighter-than-lit pixels), and loses
    nothing: the image is as before, and the next good update takes effect."""
    scene = pm_medium.load_dict(plain_scene(gas, spp=4))
    med = scene.shapes()[0].interior_medium()
    before = render_checked(scene, seed=4)
    params = mi.traverse(scene)
    params[f"gas.{key}"] = mi.Color3f(*value) if key == "albedo" else value
    with pytest.raises(ValueError, match=msg + r".*the previous 'scale' and 'albedo' are kept"):
        params.update()
    np.testing.assert_array_equal(render_checked(scene, seed=4), before)
    params["gas.scale"] = 2 * SCALE
    params.update()
    assert float(np.asarray(med.scale).ravel()[0]) == 2 * SCALE


def test_update_of_positions_and_scale_together(gas):
    """Positions and scale in one update are checked together: a scale too large for float32
    tracking fails the update naming 'scale', and the particles, scale and albedo are as they
    were; a valid pair takes effect as a fresh load would."""
    scene = pm_medium.load_dict(plain_scene(gas, spp=4))
    med = scene.shapes()[0].interior_medium()
    before = render_checked(scene, seed=7)
    params = mi.traverse(scene)
    params["gas.positions"] = mi.TensorXf(gas[::2])
    params["gas.scale"] = 1e12
    with pytest.raises(ValueError, match=r"'scale' = 1e\+12 gives the gas a majorant"):
        params.update()
    assert med.particle_map.n == len(gas) and float(np.asarray(med.scale).ravel()[0]) == SCALE
    np.testing.assert_array_equal(render_checked(scene, seed=7), before)
    params["gas.positions"] = mi.TensorXf(gas[::2])
    params["gas.scale"] = 2 * SCALE
    params.update()
    fresh = plain_scene(gas[::2], spp=4)
    fresh["gas"]["scale"] = 2 * SCALE
    np.testing.assert_array_equal(render_checked(scene, seed=7), render_checked(pm_medium.load_dict(fresh), seed=7))


def _integrator(name):
    return mi.load_dict({"type": name} if name == "lowalbedo" else {"type": name, "max_depth": 16})


@pytest.mark.parametrize("integrator", ["volpath", "pmvolpath", "lowalbedo"])
def test_candidates_update_gives_the_same_image(gas, integrator):
    """'candidates' through mi.traverse: 0 drops the tables and -1 (the default) builds them
    again, each as a fresh load with that value; and the image is the same bit for bit with
    tables and without (table lookups give the tree's float32 answer, and the trackers'
    majorants do not depend on the grid's storage). pm-animate's --tables auto relies on it."""
    scene = pm_medium.load_dict(plain_scene(gas, spp=4))
    med = scene.shapes()[0].interior_medium()
    cells = med.density.table_cells
    assert cells > 0  # the default builds tables for this gas, else nothing here is tested
    integ = _integrator(integrator)
    with_tables = render_checked(scene, integrator=integ, seed=8)
    params = mi.traverse(scene)
    assert int(np.asarray(params["gas.candidates"])[0]) == -1
    params["gas.candidates"] = 0
    params.update()
    assert med.density.table_cells == 0 and med.density.grid.bricks is not None
    fresh = plain_scene(gas, spp=4)
    fresh["gas"]["candidates"] = 0
    without = render_checked(scene, integrator=integ, seed=8)
    np.testing.assert_array_equal(without, render_checked(pm_medium.load_dict(fresh), integrator=integ, seed=8))
    np.testing.assert_array_equal(without, with_tables)
    params["gas.candidates"] = -1
    params.update()
    assert med.density.table_cells == cells
    fresh["gas"]["candidates"] = -1  # the default, also when written out
    assert pm_medium.load_dict(fresh).shapes()[0].interior_medium().density.table_cells == cells
    np.testing.assert_array_equal(render_checked(scene, integrator=integ, seed=8), with_tables)


@pytest.mark.parametrize("value", [5, 64, -2])
def test_bad_candidates_update_keeps_the_tables(gas, value):
    """A bad 'candidates' through mi.traverse is an error naming it and the value, and loses
    nothing: the tables, the value and the image are as before; with new positions in the same
    update, the particles too."""
    scene = pm_medium.load_dict(plain_scene(gas, spp=4))
    med = scene.shapes()[0].interior_medium()
    cells, before = med.density.table_cells, render_checked(scene, seed=9)
    params = mi.traverse(scene)
    params["gas.candidates"] = value
    params["gas.positions"] = mi.TensorXf(gas[::2])
    with pytest.raises(
        ValueError,
        match=rf"parameter 'candidates' = \[{value}\] must be -1 \(the default\), 0 \(no tables\) or in "
        r"\[neighbors=8, 63\]; the previous value is kept",
    ):
        params.update()
    assert med.density.table_cells == cells and med.particle_map.n == len(gas)
    assert int(np.asarray(params["gas.candidates"])[0]) == -1
    np.testing.assert_array_equal(np.asarray(med.positions), gas)
    np.testing.assert_array_equal(render_checked(scene, seed=9), before)


def test_scale_limit_renders_finite():
    """The largest scale the float32 check lets through still renders: half the limit its error
    names loads, and renders finite pixels under pmvolpath and Mitsuba's volpath (4x4 at 1 spp,
    with the medium warning about surface offsets at that density). Work grows with the scale:
    Mitsuba's volpath tracks the whole box at the global majorant, millions of null collisions
    per ray here (2 s for these 16 rays; 16x16 took 25 s)."""
    with pytest.raises(Exception, match=r"'scale' <= ") as err:
        medium(SMALL, scale=1e12)
    limit = float(str(err.value).split("'scale' <= ")[1].split(",")[0])
    assert 1e5 < limit < 1e8, limit  # |coordinate| about 1 (spacing 6e-8 to 1.2e-7), rho <= 1
    for integrator in ("pmvolpath", "volpath"):
        sc = plain_scene(SMALL, spp=1)
        sc["sensor"] = perspective([0, 0, 2.6], [0, 0, 0], 4, 1)
        sc["gas"]["scale"] = 0.5 * limit
        sc["integrator"] = {"type": integrator, "max_depth": 4}
        with pytest.warns(UserWarning, match="Mitsuba moves rays leaving a surface"):
            scene = pm_medium.load_dict(sc)
        render_checked(scene, seed=1)  # asserts every pixel finite


# -- 5. registration -------------------------------------------------------------------------------


def test_register_twice_harmless(gas):
    pm_medium.register()
    pm_medium.register()
    assert medium(gas[:100]).particle_map.n == 100


def test_register_without_variant_fails():
    r = subprocess.run(
        [sys.executable, "-c", "import pm_medium; pm_medium.register()"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert r.returncode != 0
    assert "set_variant" in r.stderr, r.stderr


# -- 6. Mitsuba's other volumetric integrators ------------------------------------------------------


def test_volpathmis_and_prbvolpath_render_the_medium():
    """volpathmis and prbvolpath (forward) render the particlemap medium like volpath: finite,
    same image mean. Measured on this scene (16x16, 64 spp, 4 seeds each): means 0.4522, 0.4517,
    0.4501 with seed-to-seed std 0.0018, 0.0012, 0.0029; the tolerance, 0.015 (5x the largest
    std of a single render), fails for a 4% change in brightness."""
    root = Path(__file__).resolve().parents[1]
    means = {}
    for integ in ("volpath", "volpathmis", "prbvolpath"):
        scene = mi.load_file(str(root / "scenes" / "eg99.xml"), res="16", spp="64", integrator=integ)
        # prbvolpath traces in Python, where a collection mid-trace can abort Dr.Jit (see
        # pm_medium._trace): nothing is left to collect once the previous scene is gone.
        gc.collect()
        img = np.asarray(mi.render(scene, seed=7))
        assert np.isfinite(img).all()
        means[integ] = float(img.mean())
    assert abs(means["volpathmis"] - means["volpath"]) < 0.015, means
    assert abs(means["prbvolpath"] - means["volpath"]) < 0.015, means


def test_thinned_out_points_keep_volpath_weights_finite(gas):
    """Mitsuba 3.9.1's volpath (src/integrators/volpath.cpp) takes a null collision when its
    sample is below sigma_n / majorant, else a real one weighted by sigma_s / sigma_t. Where
    thinning finds no extinction that probability is exactly 1, and the stratified and
    multijitter samplers can return exactly 1.0 ((p + jitter) / spp rounds up in float32, about
    2^-24 of draws): a real collision with weight 0 / 0. That made NaN pixels (6 in 32 seeds
    of a 16x16 stratified render at 1024 spp, 10 with multijitter). Where thinning finds none,
    the medium now reports a tiny sigma_t with the albedo's sigma_s, and sigma_n equal to the
    majorant as before: the same null-collision probability, a finite weight.
    """
    import drjit as dr

    med = medium(gas, scale=SCALE, albedo=ALBEDO)
    pts = np.random.default_rng(3).uniform(-0.6, 0.6, (20000, 3)).astype(np.float32)
    p = P3(pts)
    mei = dr.zeros(mi.MediumInteraction3f, len(pts))
    mei.p = p
    sigma_s, sigma_n, sigma_t = (np.asarray(v[0], np.float64) for v in med.get_scattering_coefficients(mei))
    majorant = float(np.asarray(med.get_majorant(mei)[0]).ravel()[0])
    estimate = np.asarray(med.sigma_t(p, thinned=True), np.float64)  # what tracking samples
    out = estimate == 0.0
    assert 0.3 < out.mean() < 0.99, out.mean()  # both kinds of point occur
    assert (sigma_t > 0.0).all()
    np.testing.assert_allclose(sigma_s / sigma_t, ALBEDO, rtol=1e-6)  # volpath's real-collision weight
    # The decisions: sigma_n / majorant is 1 where thinning found nothing, and elsewhere the
    # estimate's complement, as before.
    assert (sigma_n[out] == majorant).all()
    np.testing.assert_allclose(sigma_n[~out], majorant - estimate[~out], rtol=1e-6)
    np.testing.assert_array_equal(sigma_t[~out], estimate[~out].astype(np.float32))


def test_volpath_with_a_stratified_sampler_renders_finite():
    """The render the test above stands for: Mitsuba's volpath with the stratified sampler over
    a 2000-particle gas (16x16 at 1024 spp, 2.3 s). Seed 4 gave 3 NaN pixels before the medium
    reported a tiny sigma_t where thinning found none (on this repository's AMD EPYC machine;
    which seeds meet a 1.0 sample depends on the CPU's float arithmetic, so elsewhere it may
    pass either way: the test above is the one that fails everywhere)."""
    scene = pm_medium.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": 8},
            "sensor": perspective(
                [0, 0, 1.6], [0, 0, 0], 16, 1024, sampler={"type": "stratified", "sample_count": 1024}
            ),
            "env": constant_emitter(1.0),
            "gas": {"type": "particlemap", "positions": blobs(77, 2000), "scale": 25.0, "albedo": 0.85},
            "cube": null_cube(),
        }
    )
    img = np.asarray(mi.render(scene, seed=4))
    assert np.isfinite(img).all(), np.argwhere(~np.isfinite(img).all(-1)).tolist()
