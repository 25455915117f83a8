"""``write_grid_scene``: a scene file's particlemap medium rewritten as heterogeneous + gridvolume.

The rewritten XML must render what the dict-built ``grid_medium_dict`` scene renders (same grid,
placement, scale, albedo and phase), and its .vol file must load back into ``mi.VolumeGrid`` as
exactly the grid that was voxelised.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mitsuba as mi
import numpy as np
import pytest

import pm_medium
from pm_medium.tools import voxelize_cli
from pm_medium.tools.metrics import block_mean_se
from pm_medium.tools.voxelise import grid_medium_dict, read_vol, write_grid_scene

RES, SPP, GRID = 32, 16, 24
ALBEDO = (0.9, 0.8, 0.7)
G = 0.4
SCALE = 25.0
SUN = [0.3, -1.0, -0.4]
# The gas box is off-centre and not a cube, so a wrong translate or per-axis scale would show.
CENTRE, HALF = np.array([0.25, -0.15, 0.1]), np.array([0.55, 0.3, 0.4])


def _particles(n=3000, seed=5):
    rng = np.random.default_rng(seed)
    blobs = rng.normal(CENTRE + HALF * rng.uniform(-0.5, 0.5, (4, 3))[:, None, :], 0.08, (4, n // 4, 3))
    return np.clip(blobs.reshape(-1, 3), CENTRE - HALF, CENTRE + HALF).astype(np.float32)


def _xml(npy: str) -> str:
    """A small scene: the particlemap (scale as a parameter) in a null cube, lit by a sun and a sky."""
    s = " ".join
    return f"""<scene version="3.0.0">
    <default name="scale" value="1"/>
    <integrator type="volpath"><integer name="max_depth" value="4"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0.6, 0.9, 2.6" target="0.2, -0.1, 0.1" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="{SPP}"/></sampler>
        <film type="hdrfilm"><integer name="width" value="{RES}"/><integer name="height" value="{RES}"/>
            <rfilter type="box"/></film>
    </sensor>
    <medium type="particlemap" id="gas">
        <string name="filename" value="{npy}"/>
        <float name="k2" value="40"/>
        <float name="scale" value="$scale"/>
        <rgb name="albedo" value="{s(f"{a}," for a in ALBEDO)[:-1]}"/>
        <phase type="hg"><float name="g" value="{G}"/></phase>
    </medium>
    <shape type="cube">
        <transform name="to_world"><scale value="{s(f"{h * 1.1}," for h in HALF)[:-1]}"/>
            <translate value="{s(f"{c}," for c in CENTRE)[:-1]}"/></transform>
        <bsdf type="null"/>
        <ref name="interior" id="gas"/>
    </shape>
    <emitter type="directional"><vector name="direction" value="{s(f"{d}," for d in SUN)[:-1]}"/>
        <rgb name="irradiance" value="3"/></emitter>
    <emitter type="constant"><rgb name="radiance" value="0.3"/></emitter>
</scene>
"""


def _dict_scene(medium: dict) -> dict:
    """The same scene as ``_xml`` written as a dict, ``medium`` in the cube."""
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": 4},
        "sensor": {
            "type": "perspective",
            "fov": 40.0,
            "to_world": T().look_at(origin=[0.6, 0.9, 2.6], target=[0.2, -0.1, 0.1], up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": SPP},
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
        },
        "cube": {
            "type": "cube",
            "to_world": T().translate(CENTRE.tolist()).scale((HALF * 1.1).tolist()),
            "bsdf": {"type": "null"},
            "interior": medium,
        },
        "sun": {"type": "directional", "direction": SUN, "irradiance": {"type": "rgb", "value": 3.0}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}},
    }


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """(scene dir, rewritten XML, .vol, grid, bbox), written once for the module."""
    pm_medium.register()
    d = tmp_path_factory.mktemp("gridscene")
    np.save(d / "gas.npy", _particles())
    (d / "scene.xml").write_text(_xml("gas.npy"))
    out = d / "out" / "scene_grid.xml"  # another directory: relative names must still resolve
    grid, bbox = write_grid_scene(d / "scene.xml", out, GRID, defines={"scale": SCALE})
    return d, out, out.with_suffix(".vol"), grid, bbox


def _render(scene, seed):
    img = np.asarray(mi.render(scene, seed=seed), np.float64)
    assert np.all(np.isfinite(img))
    return img


def test_rewritten_xml_structure(written):
    _, out, vol, grid, bbox = written
    root = ET.parse(out).getroot()
    assert not [m for m in root.iter("medium") if m.get("type") == "particlemap"]
    (med,) = root.iter("medium")
    assert med.get("type") == "heterogeneous" and med.get("id") == "gas"
    assert float(med.find("float[@name='scale']").get("value")) == SCALE
    (v,) = med.iter("volume")
    assert v.get("name") == "sigma_t" and v.get("type") == "gridvolume"
    assert (out.parent / v.find("string[@name='filename']").get("value")).resolve() == vol.resolve()
    assert med.find("phase").get("type") == "hg"
    ext = np.asarray(bbox.extents())  # GRID cells along the longest axis, the others in proportion
    assert grid.shape[::-1] == tuple(int(v) for v in np.ceil(GRID * ext / ext.max()))


def test_vol_round_trips_exactly(written):
    _, _, vol, grid, bbox = written
    vg = mi.VolumeGrid(str(vol))
    assert list(vg.size()) == [grid.shape[2], grid.shape[1], grid.shape[0]] and vg.channel_count() == 1
    np.testing.assert_array_equal(np.array(vg), grid)  # bit for bit
    header = np.frombuffer(vol.read_bytes()[24:48], "<f4")
    np.testing.assert_array_equal(header, np.array(list(bbox.min) + list(bbox.max), np.float32))


def test_rewritten_xml_renders_like_the_dict_grid_scene(written):
    _, out, _, grid, bbox = written
    xml_scene = mi.load_file(str(out))
    phase = {"type": "hg", "g": G}
    dict_scene = mi.load_dict(_dict_scene(grid_medium_dict(grid, bbox, SCALE, ALBEDO, phase=phase)))
    d0, d1, x2 = _render(dict_scene, 0), _render(dict_scene, 1), _render(xml_scene, 2)
    noise = np.sqrt(np.mean((d1 - d0) ** 2))  # seed-to-seed RMSE of the dict scene
    assert noise > 0
    # Tolerances from the seed-to-seed noise, measured over 40 seed triples of this scene (32x32,
    # 16 spp, noise RMSE about 5% of the image mean): with independent seeds, x2 - d0 has the
    # spread of d1 - d0 when the scenes agree, and RMSE(x2, d0) / RMSE(d1, d0) ranged 0.88-1.13
    # (allowed: 1.25; the grid's to_world at half size gave 1.32-1.89). The image means differed
    # by at most 3.7 "standard errors" from the per-pixel spread (their spread was 1.7 of them,
    # pixel noise not being quite independent; allowed: 6).
    assert np.sqrt(np.mean((x2 - d0) ** 2)) < 1.25 * noise
    se_mean = np.std(d1 - d0) / np.sqrt(d0.size)
    assert abs(x2.mean() - d0.mean()) < 6.0 * se_mean
    # At the same seed both scenes draw the same samples, so what is left is float rounding of the
    # two ways of building the transforms: measured 1e-6 of the noise (allowed: 0.01). This one
    # sees small errors too: the grid moved by one voxel gave 0.97 of the noise here, while the
    # independent-seed checks above cannot tell it from noise at this size.
    x0 = _render(xml_scene, 0)
    assert np.sqrt(np.mean((x0 - d0) ** 2)) < 0.01 * noise


def test_needs_exactly_one_particlemap(tmp_path):
    pm_medium.register()
    np.save(tmp_path / "gas.npy", _particles())
    text = _xml("gas.npy")
    (tmp_path / "two.xml").write_text(
        text.replace(
            '<shape type="cube">',
            '<medium type="particlemap" id="gas2"><string name="filename" value="gas.npy"/>'
            '</medium><shape type="cube"><ref name="exterior" id="gas2"/>',
            1,
        )
    )
    with pytest.raises(ValueError, match="exactly one particlemap"):
        write_grid_scene(tmp_path / "two.xml", tmp_path / "o.xml", 8)


# -- pm-voxelize --------------------------------------------------------------------------------

VSPP, VRES = 64, 24
_BODY = """<scene version="3.0.0">
    <integrator type="volpath"><integer name="max_depth" value="4"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0.6, 0.9, 2.6" target="0.2, -0.1, 0.1" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="{spp}"/></sampler>
        <film type="hdrfilm"><integer name="width" value="{res}"/><integer name="height" value="{res}"/>
            <rfilter type="box"/></film>
    </sensor>
    <emitter type="directional"><vector name="direction" value="0.3, -1, -0.4"/>
        <rgb name="irradiance" value="3"/></emitter>
    <emitter type="constant"><rgb name="radiance" value="0.3"/></emitter>
    {gas}
</scene>
"""
_PM = """<medium type="particlemap" id="gas"><string name="filename" value="gas.npy"/>
        <float name="k2" value="40"/><float name="scale" value="{scale}"/>
        <rgb name="albedo" value="0.9, 0.8, 0.7"/>
        <phase type="hg"><float name="g" value="{g}"/></phase></medium>
    <shape type="cube"><transform name="to_world"><scale x="0.7" y="0.45" z="0.55"/>
        <translate x="0.25" y="-0.15" z="0.1"/></transform>
        <bsdf type="null"/><ref name="interior" id="gas"/></shape>"""
_FLAGS = ["-D", "k2=40", "-D", f"scale={SCALE}", "-D", "albedo=0.9,0.8,0.7", "-D", f"g={G}", "-q"]


def _within_noise(grid_img, pm_a, pm_b):
    """The grid's render against the particle map's, with a second particle-map seed as the
    noise level. Tolerances measured over 12 seed triples of each test below (32x32, 64 spp):
    RMSE(grid, pm) / RMSE(pm, pm) was 0.88-1.13 (sd 0.07; allowed 1.3) and the mean difference
    over its 4x4-block standard error |z| <= 1.81 (sd 0.98; allowed 4.5). The exact checks of
    what the XML encodes are the same-seed comparisons with Mitsuba's dict-built grid scenes."""
    noise = np.sqrt(np.mean((pm_b - pm_a) ** 2))
    assert noise > 0
    ratio = np.sqrt(np.mean((grid_img - pm_a) ** 2)) / noise
    m, se = block_mean_se((grid_img - pm_a).mean(axis=2), 4)
    assert ratio < 1.3, ratio
    assert abs(m) < 4.5 * se, (m, se)


def test_pm_voxelize_particles_writes_an_includable_medium(tmp_path, capsys):
    pm_medium.register()
    pts = _particles()
    np.save(tmp_path / "gas.npy", pts)
    assert (
        voxelize_cli.main(
            [str(tmp_path / "gas.npy"), "--resolution", str(VRES), "-o", str(tmp_path / "gas.vol"), *_FLAGS]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "gas.vol" in out and "gas.xml" in out and "MiB" in out and "particles" in out
    v = pm_medium.voxelize(pts, VRES, neighbors=8, k2=40, w1=0.5)
    grid, (lo, _) = read_vol(tmp_path / "gas.vol")
    np.testing.assert_array_equal(grid, v.grid)
    np.testing.assert_array_equal(lo, np.array(v.bbox.min, np.float32))
    root = ET.parse(tmp_path / "gas.xml").getroot()
    assert root.tag == "scene"
    (med,) = root.iter("medium")
    assert med.get("type") == "heterogeneous" and med.get("id") == "gas"
    assert float(med.find("float[@name='scale']").get("value")) == SCALE
    assert med.find("phase").get("type") == "hg"
    assert float(med.find("phase/float[@name='g']").get("value")) == G
    (cube,) = root.iter("shape")
    assert cube.find("ref").get("id") == "gas" and cube.find("bsdf").get("type") == "null"

    (tmp_path / "grid.xml").write_text(_BODY.format(spp=VSPP, res=RES, gas='<include filename="gas.xml"/>'))
    (tmp_path / "pm.xml").write_text(_BODY.format(spp=VSPP, res=RES, gas=_PM.format(scale=SCALE, g=G)))
    grid_scene, pm_scene = mi.load_file(str(tmp_path / "grid.xml")), mi.load_file(str(tmp_path / "pm.xml"))
    g0 = _render(grid_scene, 0)

    # The same medium as Mitsuba builds it from a dict (same grid, box, scale, albedo, phase and
    # cube): at the same seed the same samples, so only float rounding is left (as above).
    bb = v.bbox
    cube_dict = {
        "type": "cube",
        "bsdf": {"type": "null"},
        "to_world": mi.ScalarTransform4f().translate(bb.center()).scale(mi.ScalarVector3f(np.array(bb.extents()) / 2)),
        "interior": v.medium_dict(SCALE, ALBEDO, phase={"type": "hg", "g": G}),
    }
    d = _dict_scene(cube_dict["interior"])
    d["cube"] = cube_dict
    d["sensor"]["sampler"]["sample_count"] = VSPP
    dict_scene = mi.load_dict(d)
    d0, d1 = _render(dict_scene, 0), _render(dict_scene, 1)
    assert np.sqrt(np.mean((g0 - d0) ** 2)) < 0.01 * np.sqrt(np.mean((d1 - d0) ** 2))
    # And it renders like the particle map, within noise.
    _within_noise(_render(grid_scene, 7), _render(pm_scene, 3), _render(pm_scene, 4))


def test_pm_voxelize_scene_replaces_the_particlemap(tmp_path, capsys):
    pm_medium.register()
    np.save(tmp_path / "gas.npy", _particles())
    (tmp_path / "s.xml").write_text(
        _BODY.format(spp=VSPP, res=RES, gas=_PM.format(scale="$scale", g=G)).replace(
            "<integrator", '<default name="scale" value="1"/>\n    <integrator', 1
        )
    )
    vol = tmp_path / "out" / "s_grid.vol"
    assert (
        voxelize_cli.main(
            [str(tmp_path / "s.xml"), "--resolution", "32,20,26", "-o", str(vol), "-D", f"scale={SCALE}", "-q"]
        )
        == 0
    )
    xml = vol.with_suffix(".xml")
    assert "scene with the particlemap medium replaced" in capsys.readouterr().out
    root = ET.parse(xml).getroot()
    assert not [m for m in root.iter("medium") if m.get("type") == "particlemap"]
    assert root.find("default[@name='scale']").get("value") == str(SCALE)
    grid, _ = read_vol(vol)
    assert grid.shape == (26, 20, 32)  # (x, y, z) = 32, 20, 26 as asked
    pm_scene = mi.load_file(str(tmp_path / "s.xml"), scale=str(SCALE))
    _within_noise(_render(mi.load_file(str(xml)), 7), _render(pm_scene, 3), _render(pm_scene, 4))


def test_pm_voxelize_errors_name_file_parameter_and_value(tmp_path, capsys):
    pm_medium.register()
    np.save(tmp_path / "gas.npy", _particles(400))
    (tmp_path / "nogas.xml").write_text("""<scene version="3.0.0">
        <medium type="homogeneous" id="fog"/><shape type="sphere"><ref name="interior" id="fog"/>
        <bsdf type="null"/></shape></scene>""")
    np.save(tmp_path / "empty.npy", np.zeros((0, 3), np.float32))  # (an empty gas loads, as a medium)
    (tmp_path / "empty.xml").write_text("""<scene version="3.0.0">
        <medium type="particlemap" id="gas"><string name="filename" value="empty.npy"/></medium>
        <shape type="cube"><ref name="interior" id="gas"/><bsdf type="null"/></shape></scene>""")
    gas, vol = str(tmp_path / "gas.npy"), str(tmp_path / "o.vol")
    cases = [
        ([str(tmp_path / "empty.npy")], 2, ["empty.npy: contains zero particles", "nothing to voxelise"]),
        ([str(tmp_path / "empty.xml")], 2, ["empty.xml: its particlemap medium holds no particles"]),
        ([gas, "-D", "k2=-1"], 2, ["gas.npy", "'k2' = -1.0", "> 0"]),
        ([gas, "-D", "k2=abc"], 2, ["-D k2=abc", "must be a number"]),
        ([gas, "-D", "neighbors=2.5"], 2, ["neighbors", "integer"]),
        ([gas, "-D", "albedo=1,2"], 2, ["albedo=1,2", "r,g,b"]),
        ([gas, "-D", "g=1.5"], 2, ["g=1.5", "(-1, 1)"]),
        ([gas, "-D", "fog=1"], 2, ["'fog' is not a parameter", "k2"]),
        ([gas, "-D", "oops"], None, ["key=value"]),
        ([str(tmp_path / "none.npy")], 2, ["file not found", "none.npy"]),
        ([str(tmp_path / "nogas.xml")], 2, ["nogas.xml", "no particlemap medium", "HomogeneousMedium 'fog'"]),
        ([gas, "--resolution", "5000"], 2, ["resolution=5000", "4096"]),
        ([gas, "-o", str(tmp_path / "o.raw")], 2, ["o.raw", "must end in .vol"]),
        ([gas, "--xml", gas], 2, ["would overwrite the input"]),
        ([gas, "-o", str(tmp_path / "gas.npy" / "o.vol")], 2, ["cannot make its folder"]),
        # (an XML with id="" that did not load)
        ([gas, "--id", ""], 2, ["--id '': a medium id must be a non-empty name without spaces"]),
        ([gas, "--id", "my gas"], 2, ["--id 'my gas'"]),
    ]
    for argv, rc, words in cases:
        extra = [] if "-o" in argv else ["-o", vol]
        if rc is None:
            with pytest.raises(SystemExit, match="key=value"):
                voxelize_cli.main(argv + extra + ["-q"])
            continue
        assert voxelize_cli.main(argv + extra + ["-q"]) == rc, argv
        err = capsys.readouterr().err
        for w in words:
            assert w in err, (argv, w, err)
        assert "Traceback" not in err
    with pytest.raises(SystemExit):  # argparse: exit status 2, the flag named
        voxelize_cli.main([gas, "--resolution", "0"])
    assert "--resolution" in capsys.readouterr().err
    assert not (tmp_path / "o.vol").exists()


@pytest.mark.parametrize("fails", ["vol", "xml"])
def test_cli_write_errors_are_named_and_leave_no_half_result(tmp_path, capsys, monkeypatch, fails):
    """A grid or XML that cannot be written (a full disk) is a message naming the file, not a
    traceback, and a grid whose XML failed is removed: no .vol without the XML that uses it
    (an XML it could not write once left the grid behind)."""
    import errno

    from pm_medium.tools import voxelise

    pm_medium.register()
    np.save(tmp_path / "gas.npy", _particles(400))
    vol, xml = tmp_path / "o.vol", tmp_path / "o.xml"

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(vol if fails == "vol" else xml))

    monkeypatch.setattr(voxelise, "write_vol" if fails == "vol" else "_write_xml_atomic", full)
    argv = [str(tmp_path / "gas.npy"), "-o", str(vol), "--resolution", "8", "-q"]
    assert voxelize_cli.main(argv) == 1
    err = capsys.readouterr().err
    assert f"cannot write {vol if fails == 'vol' else xml}: No space left on device" in err and "Traceback" not in err
    assert not vol.exists() and not xml.exists()
