"""pm-render and the demo: the command lines a user runs."""

from __future__ import annotations

import shutil
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import pm_medium
from pm_medium.tools import cli, demo, exr

from helpers import interrupting_render

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def scene_dir(tmp_path):
    for f in ("eg99.xml", "eg99.npy"):
        shutil.copy(ROOT / "scenes" / f, tmp_path / f)
    return tmp_path


def read_exr(path):
    """pm-render's output as Mitsuba's own reader sees it."""
    return np.asarray(mi.Bitmap(str(path)))


@pytest.fixture
def renders(monkeypatch):
    """The tensors mi.render returns inside pm-render, as float32 numpy arrays."""
    seen = []
    render = mi.render

    def spy(*args, **kwargs):
        img = render(*args, **kwargs)
        seen.append(np.array(img, dtype=np.float32))
        return img

    monkeypatch.setattr(mi, "render", spy)
    return seen


TINY = """<scene version="3.0.0">
    <default name="pf" value="rgb"/>
    {integrator}
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="2"/></sampler>
        <film type="hdrfilm"><integer name="width" value="6"/><integer name="height" value="4"/>
            <string name="pixel_format" value="$pf"/></film>
    </sensor>
    <shape type="sphere"><bsdf type="diffuse"/></shape>
    <emitter type="constant"/>
</scene>
"""


def test_render_writes_exr_and_png(scene_dir, mitsuba_variant):
    out = scene_dir / "out" / "eg.exr"
    rc = cli.main(
        [
            str(scene_dir / "eg99.xml"),
            "-o",
            str(out),
            "-m",
            mitsuba_variant,
            "-D",
            "res=12",
            "-D",
            "k2=60",
            "--spp",
            "2",
            "-q",
        ]
    )
    assert rc == 0
    img = read_exr(out)
    assert img.shape[:2] == (12, 12) and np.isfinite(img).all() and img.mean() > 0
    assert out.with_suffix(".png").stat().st_size > 0


def test_exr_is_the_render_with_its_settings(scene_dir, mitsuba_variant, renders):
    """The EXR holds the render bit for bit, under the film's channel names, and its header
    says how it was made (read back through read_exr)."""
    out = scene_dir / "eg.exr"
    assert (
        cli.main(
            [
                str(scene_dir / "eg99.xml"),
                "-o",
                str(out),
                "-m",
                mitsuba_variant,
                "-D",
                "res=12",
                "-D",
                "k2=60",
                "--spp",
                "2",
                "--seed",
                "5",
                "-q",
            ]
        )
        == 0
    )
    img, names, header = exr.read_exr(out)
    assert names == ["R", "G", "B"]
    assert len(renders) == 1 and img.shape == renders[0].shape == (12, 12, 3)
    assert np.array_equal(img.view(np.uint32), renders[0].view(np.uint32))
    assert header["scene"] == str((scene_dir / "eg99.xml").resolve())
    assert header["variant"] == mitsuba_variant
    assert (header["spp"], header["seed"]) == (2, 5)
    assert header["integrator"].startswith("LowAlbedoIntegrator[")
    assert header["defines"] == "res=12 k2=60"
    assert header["pm_medium_version"] == pm_medium.__version__
    assert header["mitsuba_version"] == mi.__version__
    assert isinstance(header["render_seconds"], float) and header["render_seconds"] > 0
    # The scene's own sample count when --spp is not given.
    assert (
        cli.main(
            [str(scene_dir / "eg99.xml"), "-o", str(out), "-m", mitsuba_variant, "-D", "res=8", "-D", "spp=3", "-q"]
        )
        == 0
    )
    img, _, header = exr.read_exr(out)
    assert header["spp"] == 3 and (header["seed"], header["defines"]) == (0, "res=8 spp=3")
    assert np.array_equal(img.view(np.uint32), renders[1].view(np.uint32))


@pytest.mark.parametrize(
    "pf, names",
    [
        ("rgb", ["R", "G", "B", "nested.X", "nested.Y", "nested.Z", "m2_nested.X", "m2_nested.Y", "m2_nested.Z"]),
        (
            "luminance_alpha",
            ["Y", "A", "nested.X", "nested.Y", "nested.Z", "m2_nested.X", "m2_nested.Y", "m2_nested.Z"],
        ),
    ],
)
def test_moment_film_channels_keep_their_names(tmp_path, mitsuba_variant, renders, pf, names):
    """A film with more channels than colour (the moment integrator) is written whole, under the
    names Mitsuba gives them, with a PNG of its colour channels."""
    scene = tmp_path / "moment.xml"
    scene.write_text(
        TINY.format(integrator='<integrator type="moment"><integrator type="path" name="nested"/></integrator>')
    )
    out = tmp_path / "m.exr"
    assert cli.main([str(scene), "-o", str(out), "-m", mitsuba_variant, "-D", f"pf={pf}", "-q"]) == 0
    img, got, header = exr.read_exr(out)
    assert got == names
    assert np.array_equal(img.view(np.uint32), renders[0].view(np.uint32))
    assert header["spp"] == 2
    assert out.with_suffix(".png").stat().st_size > 0
    theirs = mi.Bitmap(str(out))  # Mitsuba reads the same, in its own (canonical) order
    assert [f.name for f in theirs.struct_()] == exr.canonical_order(names)


def test_aov_film_is_written_whole(tmp_path, mitsuba_variant, renders):
    """The aov integrator returns fewer channels than its film holds: the EXR holds all the
    film's channels, as Mitsuba's Film.write saves them: the render's AOVs bit for bit, its
    colour to float rounding (the film's develop() divides by the weights in its own order)."""
    scene = tmp_path / "aov.xml"
    scene.write_text(
        TINY.format(
            integrator='<integrator type="aov">'
            '<string name="aovs" value="dd.y:depth,nn:sh_normal"/>'
            '<integrator type="path" name="i"/></integrator>'
        )
    )
    out = tmp_path / "a.exr"
    assert cli.main([str(scene), "-o", str(out), "-m", mitsuba_variant, "-q"]) == 0
    img, names, _ = exr.read_exr(out)
    assert names == ["R", "G", "B", "i.R", "i.G", "i.B", "i.A", "dd.y.T", "nn.X", "nn.Y", "nn.Z"]
    render = renders[0]
    assert render.shape[2] == 7  # R, G, B, dd.y.T, nn.X, nn.Y, nn.Z
    assert np.array_equal(img[:, :, 7:].view(np.uint32), render[:, :, 3:].view(np.uint32))
    np.testing.assert_allclose(img[:, :, :3], render[:, :, :3], rtol=1e-6)
    assert np.array_equal(img[:, :, 3:6], img[:, :, :3])  # the nested integrator's own copy
    assert out.with_suffix(".png").stat().st_size > 0


def test_defines_change_the_image(scene_dir, mitsuba_variant):
    """-D reaches the scene: a denser gas (larger scale) changes the render."""
    imgs = []
    for scale in ("2", "40"):
        out = scene_dir / f"s{scale}.exr"
        assert (
            cli.main(
                [
                    str(scene_dir / "eg99.xml"),
                    "-o",
                    str(out),
                    "-m",
                    mitsuba_variant,
                    "-D",
                    "res=12",
                    "-D",
                    f"scale={scale}",
                    "--spp",
                    "4",
                    "-q",
                ]
            )
            == 0
        )
        imgs.append(read_exr(out))
    assert abs(imgs[0].mean() - imgs[1].mean()) > 0.01


def test_missing_scene_and_bad_scene(tmp_path, capsys, mitsuba_variant):
    assert cli.main([str(tmp_path / "none.xml"), "-m", mitsuba_variant, "-q"]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.xml"
    bad.write_text(
        '<scene version="3.0.0"><medium type="particlemap" id="g">'
        '<string name="filename" value="nope.npy"/></medium></scene>'
    )
    assert cli.main([str(bad), "-m", mitsuba_variant, "-q"]) == 1
    err = capsys.readouterr().err
    assert "failed to load" in err and "nope.npy" in err
    # A Python plugin's error: Mitsuba's parser embeds the traceback; the user gets the place
    # in the file and the error, which names the parameter and the value.
    bad.write_text(
        '<scene version="3.0.0"><integrator type="pmvolpath"><integer name="max_depth" value="0"/></integrator></scene>'
    )
    assert cli.main([str(bad), "-m", mitsuba_variant, "-q"]) == 1
    err = capsys.readouterr().err
    assert "bad.xml (line 1" in err and "'max_depth' = 0 must be" in err, err
    assert "Traceback" not in err and 'File "' not in err, err


def test_render_error_prints_its_cause(scene_dir, capsys, mitsuba_variant):
    """An integrator's check that fails once the render starts (Dr.Jit wraps it in an error that
    says only "see above") reaches the user as that check's own message, with exit code 1."""
    xml = (
        (scene_dir / "eg99.xml")
        .read_text()
        .replace(
            '<integrator type="$integrator"/>',
            '<integrator type="lowalbedo"><float name="step_size" value="1e-9"/></integrator>',
        )
    )
    assert "step_size" in xml
    (scene_dir / "tiny_step.xml").write_text(xml)
    assert cli.main([str(scene_dir / "tiny_step.xml"), "-m", mitsuba_variant, "-q", "--spp", "1"]) == 1
    err = capsys.readouterr().err
    assert "render failed:\nValueError: lowalbedo: parameter 'step_size' = 1e-09 gives up to" in err, err
    assert "see above" not in err and "Traceback" not in err, err


def test_load_error_keeps_the_place_and_the_whole_message():
    text = (
        'At scene.xml (line 3, col 6): failed to instantiate medium plugin of type "particlemap": '
        'Traceback (most recent call last):\n  File "x.py", line 1, in <module>\n    f()\n'
        "ValueError: particlemap 'g': parameter 'k2' = -1\nmust be > 0"
    )
    assert cli.load_error(RuntimeError(text)) == (
        'At scene.xml (line 3, col 6): failed to instantiate medium plugin of type "particlemap":\n'
        "ValueError: particlemap 'g': parameter 'k2' = -1\nmust be > 0"
    )
    assert cli.load_error(RuntimeError("plain")) == "plain"


def test_bad_define_and_spp(scene_dir, mitsuba_variant):
    with pytest.raises(SystemExit, match="key=value"):
        cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-D", "oops", "-q"])
    assert cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "--spp", "0", "-q"]) == 2


def test_bad_seed_film_and_output(scene_dir, tmp_path, mitsuba_variant, capsys):
    """User errors are one line naming the option and the value, before any render (they were
    tracebacks from mi.sample_tea_32, mkdir, os.replace and Dr.Jit's kernel)."""
    eg = str(scene_dir / "eg99.xml")
    assert cli.main([eg, "-m", mitsuba_variant, "-D", "res=50000", "-o", str(tmp_path / "big.exr"), "-q"]) == 2
    assert "the film is 50000x50000 = 2,500,000,000 pixels, more than the 2^31" in capsys.readouterr().err
    # 2^31 .. 2^32 - 1 rendered, then the EXR header's signed 32-bit int refused the seed
    for seed in ("-5", str(2**31), str(2**32)):
        assert cli.main([eg, "-m", mitsuba_variant, "--seed", seed, "-q"]) == 2
        assert f"--seed must be an integer in [0, 2147483647], got {seed}" in capsys.readouterr().err
    (tmp_path / "d" / "eg99.exr").mkdir(parents=True)  # (-o d writes d/eg99.exr, here a folder)
    assert cli.main([eg, "-m", mitsuba_variant, "-o", str(tmp_path / "d"), "-q"]) == 2
    assert "eg99.exr: is a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # (-o "" was a traceback from Path.with_suffix)
        cli.main([eg, "-m", mitsuba_variant, "-o", "", "-q"])
    assert "argument -o/--output: '' is an empty path" in capsys.readouterr().err
    blocked = tmp_path / "file"
    blocked.write_text("")
    assert cli.main([eg, "-m", mitsuba_variant, "-o", str(blocked / "a.exr"), "-q"]) == 2
    assert "cannot make its folder" in capsys.readouterr().err
    assert cli.main([eg, "-m", mitsuba_variant, "-D", "res=0", "-q"]) == 2
    assert "the film is 0x0 pixels" in capsys.readouterr().err


def test_output_takes_the_exr_extension(scene_dir, tmp_path, mitsuba_variant):
    """-o a.png writes a.exr and its PNG preview a.png, as Mitsuba's hdrfilm makes a file's
    extension its format's (it once wrote the EXR to a.png and then the PNG over it)."""
    out = tmp_path / "a.png"
    assert cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-o", str(out), "--spp", "1", "-q"]) == 0
    assert read_exr(tmp_path / "a.exr").shape[-1] >= 3
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_output_into_a_folder(scene_dir, tmp_path, mitsuba_variant, monkeypatch):
    """-o FOLDER (one that exists, or a path ending in /, or .) writes SCENE.exr and its PNG in
    it; Mitsuba's own -o, and ours before, wrote FOLDER.exr beside it."""
    (tmp_path / "old").mkdir()
    monkeypatch.chdir(tmp_path)
    for given, folder in (
        (str(tmp_path / "old"), tmp_path / "old"),
        (f"{tmp_path / 'new'}/", tmp_path / "new"),
        (".", tmp_path),
    ):
        assert cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-o", given, "--spp", "1", "-q"]) == 0
        assert read_exr(folder / "eg99.exr").shape[-1] >= 3 and (folder / "eg99.png").is_file()
        (folder / "eg99.exr").unlink()
    assert not list(tmp_path.glob("*.exr.*")) and not (tmp_path / "old.exr").exists()


def test_demo_describes_particle_maps(capsys, mitsuba_variant):
    assert demo.main(["--no-render", "-m", mitsuba_variant, str(ROOT / "scenes" / "eg99.npy")]) == 0
    out = capsys.readouterr().out
    assert "8200 particles" in out and "B/particle" in out and "build" in out


# -- pm-render --passes: progress by passes, the same estimate -------------------------------------


@pytest.fixture
def render_calls(monkeypatch):
    """(image, kwargs) of every mi.render call inside pm-render."""
    seen = []
    render = mi.render

    def spy(*args, **kwargs):
        img = render(*args, **kwargs)
        seen.append((np.array(img, dtype=np.float64), kwargs))
        return img

    monkeypatch.setattr(mi, "render", spy)
    return seen


def test_ctrl_c_during_a_render_stops_the_command(scene_dir, tmp_path, mitsuba_variant, monkeypatch, capsys):
    """A Ctrl-C that comes while mi.render runs is kept until it returns, then raised: the render
    itself ends (it would anyway: Mitsuba's JIT kernel does not stop), and pm-render exits 130
    writing nothing. (Mitsuba 3.9's own handler cancelled the integrator, and the interrupt was
    lost in 2 of 3 tries: pm-animate went on rendering frames.)"""
    from pm_medium.tools import render as R

    pm_medium.register()
    done = interrupting_render(monkeypatch, after=1)
    scene = mi.load_file(str(scene_dir / "eg99.xml"), res="8")
    with pytest.raises(KeyboardInterrupt):
        R.render_passes(scene, 8, passes=4, progress=False)
    assert len(done) == 2  # the interrupted pass finished, and no pass after it began
    done = interrupting_render(monkeypatch, after=0)
    out = tmp_path / "i.exr"
    assert cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-D", "res=8", "-o", str(out), "-q"]) == 130
    assert "pm-render: interrupted; nothing written" in capsys.readouterr().err and not out.exists()


def test_passes_average_independent_renders(scene_dir, mitsuba_variant, render_calls, capsys):
    """--passes 4: four renders of 4 spp with four different seeds, the EXR their mean, the
    split in the header, and a progress bar over the samples on stderr."""
    out = scene_dir / "p4.exr"
    assert (
        cli.main(
            [
                str(scene_dir / "eg99.xml"),
                "-o",
                str(out),
                "-m",
                mitsuba_variant,
                "-D",
                "res=12",
                "--spp",
                "16",
                "--passes",
                "4",
                "--seed",
                "3",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "16/16" in err and "spp" in err and "pass 4/4" in err  # the bar reached the end
    assert [kw["spp"] for _, kw in render_calls] == [4, 4, 4, 4]
    seeds = [kw["seed"] for _, kw in render_calls]
    assert seeds[0] == 3 and len(set(seeds)) == 4
    img, _, header = exr.read_exr(out)
    np.testing.assert_allclose(img, np.mean([r for r, _ in render_calls], axis=0), rtol=1e-6, atol=1e-7)
    assert (header["spp"], header["passes"], header["pass_spp"]) == (16, 4, "4,4,4,4")
    # Uneven splits: sizes differ by one at most and add up.
    render_calls.clear()
    assert (
        cli.main(
            [
                str(scene_dir / "eg99.xml"),
                "-o",
                str(out),
                "-m",
                mitsuba_variant,
                "-D",
                "res=12",
                "--spp",
                "10",
                "--passes",
                "4",
                "-q",
            ]
        )
        == 0
    )
    assert [kw["spp"] for _, kw in render_calls] == [3, 3, 2, 2]
    img, _, header = exr.read_exr(out)
    w = np.array([3, 3, 2, 2]) / 10
    np.testing.assert_allclose(img, np.tensordot(w, [r for r, _ in render_calls], 1), rtol=1e-6, atol=1e-7)
    assert capsys.readouterr().err == ""  # -q: no bar


def test_passes_render_the_same_image_within_noise(scene_dir, mitsuba_variant):
    """Four passes against one render of the same samples, with a second one-pass render (another
    seed) as the noise level. Tolerances measured over 30 seeds of this scene (24x24, 16 spp):
    RMSE(4 passes, 1 pass) / RMSE(1 pass, 1 pass) was 0.86-1.21 (mean 1.01, sd 0.09; allowed
    1.35), and passes that reuse one seed gave 1.42-1.79; the mean difference over its 4x4-block
    standard error had |z| <= 2.7 (sd 1.3; allowed 5)."""
    from pm_medium.tools.metrics import block_mean_se

    def render(passes, seed):
        out = scene_dir / f"r{passes}_{seed}.exr"
        assert (
            cli.main(
                [
                    str(scene_dir / "eg99.xml"),
                    "-o",
                    str(out),
                    "-m",
                    mitsuba_variant,
                    "-D",
                    "res=24",
                    "-D",
                    "k2=60",
                    "--spp",
                    "16",
                    "--passes",
                    str(passes),
                    "--seed",
                    str(seed),
                    "-q",
                ]
            )
            == 0
        )
        return exr.read_exr(out)[0].astype(np.float64)

    one, four, other = render(1, 11), render(4, 11), render(1, 111)
    noise = np.sqrt(np.mean((other - one) ** 2))
    assert noise > 0 and not np.array_equal(one, four)
    assert np.sqrt(np.mean((four - one) ** 2)) < 1.35 * noise
    m, se = block_mean_se((four - one).mean(axis=2), 4)
    assert abs(m) < 5 * se


def test_auto_passes_plan(scene_dir, mitsuba_variant, monkeypatch):
    """Auto mode: a first (probe) pass, then equal passes sized by its time; at most three pass
    sizes (each size is a kernel compile); small renders stay one pass."""
    from pm_medium.tools import render as R

    pm_medium.register()
    scene = mi.load_file(str(scene_dir / "eg99.xml"), res="8")
    assert R.render_passes(scene, 12, progress=False).pass_spp == [12]  # 768 samples: one pass
    monkeypatch.setattr(R, "PROBE_SAMPLES", 64 * 2)  # two spp of an 8x8 film
    r = R.render_passes(scene, 23, progress=False, target_seconds=1e-9)
    assert r.pass_spp[0] == 2 and sum(r.pass_spp) == 23 and len(r.pass_spp) > 2
    assert len(set(r.pass_spp)) <= 3 and min(r.pass_spp[1:]) >= 2
    assert len(set(r.pass_seeds)) == len(r.pass_seeds) and r.pass_seeds[0] == 0
    assert r.seconds == pytest.approx(sum(r.pass_seconds)) and r.pixels.dtype == np.float32
    r = R.render_passes(scene, 23, progress=False, target_seconds=1e9)  # a fast machine
    assert r.pass_spp == [2, 21]


def test_no_pass_holds_more_than_max_pass_samples(scene_dir, mitsuba_variant, monkeypatch):
    """However many passes are asked for (one included, as pm-animate asks), no pass holds more
    than MAX_PASS_SAMPLES samples; within it the plan is as asked. (Mitsuba 3.9 rendered a pass
    of 2^32 - 16 samples black: the real cap, 2^31, is too many to render in a test.)"""
    from pm_medium.tools import render as R

    pm_medium.register()
    scene = mi.load_file(str(scene_dir / "eg99.xml"), res="8")
    assert R.render_passes(scene, 20, passes=1, progress=False).pass_spp == [20]
    monkeypatch.setattr(R, "MAX_PASS_SAMPLES", 64 * 6)  # six spp of an 8x8 film
    assert R.render_passes(scene, 20, passes=1, progress=False).pass_spp == [5, 5, 5, 5]
    assert R.render_passes(scene, 20, passes=5, progress=False).pass_spp == [4, 4, 4, 4, 4]
    assert R.render_passes(scene, 6, passes=1, progress=False).pass_spp == [6]
    monkeypatch.setattr(R, "PROBE_SAMPLES", 64 * 2)
    for target in (1e-9, 1e9):  # auto mode, on a slow machine and on a fast one
        r = R.render_passes(scene, 23, progress=False, target_seconds=target)
        assert sum(r.pass_spp) == 23 and max(r.pass_spp) <= 6 and len(set(r.pass_spp)) <= 3, r.pass_spp


def test_passes_leave_the_scenes_sample_count(scene_dir, mitsuba_variant):
    """A render in passes leaves the sensor's sampler at the scene's own count (Mitsuba's
    ``mi.render(spp=n)`` sets it to n): the sampler reads 16 again, and a second render without
    an spp takes the scene's 16, not the last pass's 4."""
    from pm_medium.tools import render as R

    pm_medium.register()
    scene = mi.load_file(str(scene_dir / "eg99.xml"), res="8", spp="16")
    sampler = scene.sensors()[0].sampler()
    assert sampler.sample_count() == 16
    assert R.render_passes(scene, passes=4, progress=False).pass_spp == [4, 4, 4, 4]
    assert sampler.sample_count() == 16
    assert sum(R.render_passes(scene, progress=False).pass_spp) == 16


def test_pass_seeds_never_collide():
    from pm_medium.tools.render import pass_seed, split_samples

    seeds = {pass_seed(s, i) for s in range(50) for i in range(1, 200)}
    assert len(seeds) == 50 * 199 and min(seeds) >= 2**20 and max(seeds) < 2**31
    assert pass_seed(7, 0) == 7
    assert split_samples(7, 3) == [3, 2, 2]
    with pytest.raises(ValueError, match="passes"):
        split_samples(3, 4)


def test_bad_passes(scene_dir, mitsuba_variant, capsys):
    for bad in ("0", "-2", "many"):
        with pytest.raises(SystemExit):
            cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "--passes", bad, "-q"])
        assert "--passes" in capsys.readouterr().err
    assert (
        cli.main(
            [str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-D", "res=8", "--spp", "4", "--passes", "5", "-q"]
        )
        == 2
    )
    assert "--passes 5 is more than the 4 samples" in capsys.readouterr().err


@pytest.mark.parametrize("module", ["cli", "animate", "compare", "voxelize_cli"])
def test_help_is_plain_text(module, capsys):
    # --help prints argparse's text, where reST markup (``pm-render``) shows as it is.
    import importlib

    main = importlib.import_module(f"pm_medium.tools.{module}").main
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and out.startswith("usage: pm-")
    assert "``" not in out


def test_cuda_variant_without_a_device_names_the_cpu_one():
    # On a machine with a usable CUDA device the variant is selected; without one (CI) the
    # error says so and names the llvm_ variant to use instead. In a fresh interpreter: a
    # failed cuda_* import must not touch this test process's Dr.Jit state.
    import subprocess
    import sys

    code = (
        "from pm_medium.tools import cli\n"
        "cuda = cli.default_variant() == 'cuda_ad_rgb'\n"
        "try:\n"
        "    print('selected', cli.use_variant('cuda_ad_mono', error=ValueError), cuda)\n"
        "except ValueError as e:\n"
        "    print('refused', cuda, e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout
    if out.startswith("selected"):
        assert out.split()[1:3] == ["cuda_ad_mono", "True"]
    else:
        assert out.startswith("refused False ") and "'cuda_ad_mono'" in out and "use llvm_ad_mono" in out, out


@pytest.mark.parametrize("sampler", ["stratified", "independent"])
def test_non_finite_pixels_are_refused_and_explained(tmp_path, mitsuba_variant, monkeypatch, capsys, sampler):
    """A render with a NaN pixel writes no image (exit 3). With the stratified or multijitter
    sampler the error says why Mitsuba's own volpath can make one (a sample of exactly 1.0 at
    sigma_t = 0) and what to use instead; with the independent sampler it claims nothing."""
    from pm_medium.tools import compare

    xml = tmp_path / "s.xml"
    xml.write_text(
        TINY.format(integrator='<integrator type="path"/>').replace(
            'sampler type="independent"', f'sampler type="{sampler}"'
        )
    )
    render = mi.render

    def with_a_nan(*args, **kwargs):
        img = np.array(render(*args, **kwargs))
        img[1, 2, 0] = np.nan
        return mi.TensorXf(img)

    monkeypatch.setattr(mi, "render", with_a_nan)
    out = tmp_path / "o.exr"
    assert cli.main([str(xml), "-o", str(out), "-m", mitsuba_variant, "-q"]) == 3
    err = capsys.readouterr().err
    assert "1 non-finite pixel values in the render" in err
    assert not out.exists() and not out.with_suffix(".png").exists()
    hinted = "'stratified' sampler can draw exactly 1.0" in err and "'independent'" in err
    assert hinted == (sampler == "stratified"), err
    scene = mi.load_file(str(xml))
    with pytest.raises(compare._NonFinite) as e:
        compare._check_finite(np.array([0.5, np.inf]), "grid32 at 4 spp (seed 0)", scene)
    assert str(e.value).startswith("1 non-finite pixel values in grid32 at 4 spp (seed 0)")
    assert ("volpath and volpathmis" in str(e.value)) == (sampler == "stratified")


def test_warnings_print_as_one_line_naming_the_command(scene_dir, tmp_path, mitsuba_variant, monkeypatch, capsys):
    """A warning during a command (the medium's surface-offset warning, say) prints as
    'pm-render: warning: ...', not with the file, line and source line of the pm_medium code
    that raised it; Python's own display is back afterwards."""
    import warnings

    real = cli.render_passes

    def warning_render(*args, **kwargs):
        warnings.warn("the gas is far from the origin", UserWarning, stacklevel=2)
        return real(*args, **kwargs)

    monkeypatch.setattr(cli, "render_passes", warning_render)
    before = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        argv = [str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-o", str(tmp_path / "a.exr"), "--spp", "1", "-q"]
        assert cli.main(argv) == 0
    err = capsys.readouterr().err
    assert "pm-render: warning: the gas is far from the origin\n" in err
    assert ".py:" not in err and "UserWarning" not in err
    assert warnings.showwarning is before
