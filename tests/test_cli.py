"""pm-render and the demo: the command lines a user runs."""
from __future__ import annotations

import shutil
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

from pm_medium.tools import cli, demo

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def scene_dir(tmp_path):
    for f in ("eg99.xml", "eg99.npy"):
        shutil.copy(ROOT / "scenes" / f, tmp_path / f)
    return tmp_path


def read_exr(path):
    return np.asarray(mi.Bitmap(str(path)))


def test_render_writes_exr_and_png(scene_dir, mitsuba_variant):
    out = scene_dir / "out" / "eg.exr"
    rc = cli.main([str(scene_dir / "eg99.xml"), "-o", str(out), "-m", mitsuba_variant,
                   "-D", "res=12", "-D", "k2=60", "--spp", "2", "-q"])
    assert rc == 0
    img = read_exr(out)
    assert img.shape[:2] == (12, 12) and np.isfinite(img).all() and img.mean() > 0
    assert out.with_suffix(".png").stat().st_size > 0


def test_defines_change_the_image(scene_dir, mitsuba_variant):
    """-D reaches the scene: a denser gas (larger scale) changes the render."""
    imgs = []
    for scale in ("2", "40"):
        out = scene_dir / f"s{scale}.exr"
        assert cli.main([str(scene_dir / "eg99.xml"), "-o", str(out), "-m", mitsuba_variant,
                         "-D", "res=12", "-D", f"scale={scale}", "--spp", "4", "-q"]) == 0
        imgs.append(read_exr(out))
    assert abs(imgs[0].mean() - imgs[1].mean()) > 0.01


def test_missing_scene_and_bad_scene(tmp_path, capsys, mitsuba_variant):
    assert cli.main([str(tmp_path / "none.xml"), "-m", mitsuba_variant, "-q"]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.xml"
    bad.write_text('<scene version="3.0.0"><medium type="particlemap" id="g">'
                   '<string name="filename" value="nope.npy"/></medium></scene>')
    assert cli.main([str(bad), "-m", mitsuba_variant, "-q"]) == 1
    err = capsys.readouterr().err
    assert "failed to load" in err and "nope.npy" in err


def test_bad_define_and_spp(scene_dir, mitsuba_variant):
    with pytest.raises(SystemExit, match="key=value"):
        cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "-D", "oops", "-q"])
    assert cli.main([str(scene_dir / "eg99.xml"), "-m", mitsuba_variant, "--spp", "0", "-q"]) == 2


def test_demo_describes_particle_maps(capsys, mitsuba_variant):
    assert demo.main(["--no-render", "-m", mitsuba_variant, str(ROOT / "scenes" / "eg99.npy")]) == 0
    out = capsys.readouterr().out
    assert "8200 particles" in out and "B/particle" in out and "build" in out
