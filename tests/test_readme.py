"""The README's Python time-step loop runs as it stands, and what it writes is Mitsuba's own render
of the particles it ends with, loaded fresh from a file."""

from __future__ import annotations

import re
from pathlib import Path

import mitsuba as mi
import numpy as np

from pm_medium.tools.exr import read_exr

ROOT = Path(__file__).resolve().parents[1]
MARK = "<!-- tests/test_readme.py runs this block as it stands -->"
MARK_SCENE = "<!-- tests/test_readme.py runs this block (with the scene's res and spp made small) -->"


def readme_block(mark: str) -> str:
    """The ```python block right after ``mark`` in the README."""
    text = (ROOT / "README.md").read_text()
    assert text.count(mark) == 1, f"README.md: the marker {mark!r} must appear once"
    m = re.match(r"\s*```python\n(.*?)\n```", text.split(mark, 1)[1], re.S)
    assert m, f"README.md: no ```python block right after {mark!r}"
    return m.group(1)


def test_readme_scene_block_runs(monkeypatch, mitsuba_variant):
    monkeypatch.chdir(ROOT)
    load_file = mi.load_file
    # The block renders scenes/spiral.xml at its 256x256, 16 spp three times; 32x32, 2 spp here.
    monkeypatch.setattr(mi, "load_file", lambda path, **kw: load_file(path, **({"res": 32, "spp": 2} | kw)))
    ns: dict = {}
    exec(compile(readme_block(MARK_SCENE), "README.md", "exec"), ns)
    for name in ("image", "fast", "paper"):
        img = np.asarray(ns[name])
        assert img.shape == (32, 32, 3) and np.isfinite(img).all(), name
        assert img.mean() > 0, name  # lit by an environment: nothing renders black


def test_readme_loop_runs_and_writes_what_a_fresh_load_renders(tmp_path, monkeypatch, mitsuba_variant):
    (tmp_path / "scenes").symlink_to(ROOT / "scenes")  # the block runs from the repository's root
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(readme_block(MARK), "README.md", "exec"), ns)
    frames = [read_exr(tmp_path / "out" / f"loop_{f:02d}.exr")[0] for f in range(4)]
    assert all(np.isfinite(img).all() for img in frames)
    # The gas moves: consecutive frames differ (renders of one state at one seed are identical).
    assert all(not np.array_equal(a, b) for a, b in zip(frames, frames[1:]))
    # The last frame, from the in-place update, is what Mitsuba renders from a fresh load of the
    # same particles at the same seed (box filter: renders repeat bit for bit).
    last = tmp_path / "last.npy"
    np.save(last, ns["sim"].state.positions_f32())
    fresh = mi.load_file(str(ROOT / "scenes" / "chimney.xml"), res=128, spp=8, particles=str(last))
    ref = np.asarray(mi.render(fresh, seed=3), np.float32)
    np.testing.assert_array_equal(frames[-1][..., : ref.shape[-1]], ref)
