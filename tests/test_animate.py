"""pm-animate: the time-step loop (simulate, update the scene, render) as files on disk.

What is checked, on a 16x16 scene with 2 spp (a box filter: each pixel sums its own two samples,
so renders are bit for bit repeatable whatever the thread count):
- one run's files: an EXR and PNG per frame with frame, time, particles and the dynamics
  settings in the header, a state per frame, run.json, frames.log, preview.gif;
- the same settings give the same frames and states bit for bit (a second run);
- a frame re-rendered from its saved state in a freshly loaded scene equals the frame;
- the in-place update (``mi.traverse``, ``<id>.positions``, ``params.update()``) equals a fresh
  load;
- a run killed with SIGKILL mid-animation and run again: every frame there once (frames.log),
  the frames finished before the kill untouched (same inode and mtime), no temporary files
  left, and the frames equal the uninterrupted run's;
- a Dask LocalCluster of two worker processes renders the same frames as this process, given
  as a client or as ``--scheduler ADDRESS`` (an unreachable address writes nothing);
- ``--tables auto`` (frames timed with and without candidate tables, the cheaper kept): the
  trial's steps by hand (and again when the gas changes), the same frames as ``--tables scene``
  bit for bit in process and on Dask workers (each its own trial), the tables in each frame's
  header, its report on the command line; short runs try nothing;
- a gas that dies away and one that starts empty: frames without particles render through an
  empty gas (every pixel the constant emitter's radiance) and the runs end;
- bad input (zero frames, negative dt, a scene without a particlemap medium, bad settings, a
  folder of another run) is exit status 2 with a message naming what is wrong.
"""

from __future__ import annotations

import gc
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import pm_medium
from pm_medium.dynamics import State
from pm_medium.tools import animate as anim
from pm_medium.tools import frames as fr
from pm_medium.tools import render as render_module
from pm_medium.tools.exr import read_exr

from helpers import interrupting_render

pytestmark = [
    pytest.mark.usefixtures("registered"),
    pytest.mark.filterwarnings("ignore:particlemap medium .* exposes no 'positions'"),
]

FRAMES, DT = 4, 0.1

SCENE = """<scene version="3.0.0">
    <default name="spp" value="2"/>
    <default name="res" value="16"/>
    <integrator type="volpath"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, 0, 3.2" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/></film>
    </sensor>
    {medium}
    <emitter type="constant"><rgb name="radiance" value="0.4, 0.45, 0.5"/></emitter>
    <emitter type="directional"><vector name="direction" value="-1, -1, -0.5"/>
        <rgb name="irradiance" value="3, 3, 3"/></emitter>
</scene>
"""
GAS = """<medium type="particlemap" id="gas">
        <string name="filename" value="gas.npy"/>
        <float name="k2" value="30"/>
        <float name="scale" value="8"/>
        <rgb name="albedo" value="0.8, 0.8, 0.8"/>
    </medium>
    <shape type="cube"><bsdf type="null"/><ref name="interior" id="gas"/></shape>"""
NO_GAS = """<medium type="homogeneous" id="fog"><float name="scale" value="0.5"/></medium>
    <shape type="cube"><bsdf type="null"/><ref name="interior" id="fog"/></shape>"""


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("animate_scene")
    rng = np.random.default_rng(11)
    np.save(d / "gas.npy", (rng.normal(0, 0.15, (800, 3)) + [0, -0.3, 0]).astype(np.float32))
    (d / "gas.xml").write_text(SCENE.format(medium=GAS))
    (d / "nogas.xml").write_text(SCENE.format(medium=NO_GAS))
    return d


def run(scene_dir, out, frames=FRAMES, **kw):
    kw.setdefault("progress", False)
    return anim.animate(scene_dir / "gas.xml", out, frames, DT, variant=mi.variant(), **kw)


def frames_of(out, frames=FRAMES):
    return [read_exr(Path(out) / f"frame_{f:05d}.exr")[0] for f in range(frames)]


@pytest.fixture(scope="module")
def reference(scene_dir, tmp_path_factory):
    """One uninterrupted in-process run, and its frames."""
    out = tmp_path_factory.mktemp("reference")
    r = run(scene_dir, out)
    return out, r, frames_of(out)


def test_files_and_headers(reference):
    out, r, frames = reference
    assert r.rendered == list(range(FRAMES)) and r.skipped == []
    for f in range(FRAMES):
        img, names, hdr = read_exr(out / f"frame_{f:05d}.exr")
        assert names == ["R", "G", "B"] and img.shape == (16, 16, 3) and np.isfinite(img).all()
        assert hdr["frame"] == f and hdr["seed"] == f and hdr["spp"] == 2
        assert hdr["time"] == pytest.approx(f * DT) and hdr["dt"] == pytest.approx(DT)
        st = State.load(out / "states" / f"state_{f:05d}.npz")
        assert hdr["particles"] == st.count > 700
        # The step and the state file's writing, timed apart (the frame's own cost and pm-animate's)
        assert hdr["step_seconds"] > 0 and hdr["state_seconds"] > 0
        assert hdr["state_seconds"] == pytest.approx(r.timings[f]["state"], rel=1e-6)  # (a float32 header)
        settings = json.loads(hdr["dynamics"])
        assert settings["initial"] == "scene" and settings["bounds"] == [[-1, -1, -1], [1, 1, 1]]
        assert (out / f"frame_{f:05d}.png").stat().st_size > 0
    assert frames[0].mean() > 0.05 and not np.array_equal(frames[0], frames[-1])  # the gas moved
    log = [json.loads(line) for line in (out / "frames.log").read_text().splitlines()]
    assert [e["frame"] for e in log] == list(range(FRAMES))
    run_json = json.loads((out / "run.json").read_text())
    assert run_json["frames"] == FRAMES and run_json["medium"] == "gas"
    import imageio.v3 as iio

    assert iio.imread(out / "preview.gif").shape[:3] == (FRAMES, 16, 16)


def test_preview_frames_are_averaged_down(tmp_path, monkeypatch):
    """Frames larger than PREVIEW_SIZE go into the GIF averaged over f x f blocks (f the least
    that fits), checked by hand on a gradient; smaller frames go in as they are."""
    import imageio.v3 as iio

    monkeypatch.setattr(anim, "PREVIEW_SIZE", 16)
    img = np.zeros((24, 40, 3), np.uint8)
    img[..., 0] = np.arange(40, dtype=np.uint8)[None, :] * 6  # red: 6 per column
    img[..., 2] = 200
    small = anim._preview_frame(img)  # f = ceil(40 / 16) = 3: 8 x 13 blocks
    assert small.shape == (8, 13, 3)
    np.testing.assert_array_equal(small[0, :, 0], [6 * (3 * j + 1) for j in range(13)])  # block means
    assert np.all(small[..., 2] == 200)
    np.testing.assert_array_equal(anim._preview_frame(img[:16, :16]), img[:16, :16])
    for f in range(3):  # (frames that differ: a GIF writer merges equal ones)
        img[..., 1] = 50 * f
        iio.imwrite(tmp_path / f"frame_{f:05d}.png", img)
    gif = anim.write_preview(tmp_path, 3, 0.1)
    assert iio.imread(gif).shape[:3] == (3, 8, 13)


def test_same_seed_same_frames(reference, scene_dir, tmp_path):
    out, _, frames = reference
    run(scene_dir, tmp_path)
    for a, b in zip(frames, frames_of(tmp_path)):
        assert np.array_equal(a, b)
    for f in range(FRAMES):
        a = State.load(out / "states" / f"state_{f:05d}.npz")
        b = State.load(tmp_path / "states" / f"state_{f:05d}.npz")
        assert np.array_equal(a.positions, b.positions) and a.rng.bit_generator.state == b.rng.bit_generator.state


ENV = np.array([0.4, 0.45, 0.5], np.float32)  # the scene's constant emitter: all else in view is gas


def test_frames_without_particles_render_an_empty_gas(scene_dir, tmp_path):
    """A gas that dies away (ages from 0, a lifetime of 2.5 steps, no emitter) and one that
    starts empty (an emitter, no pre-roll): the frames without particles render through an
    empty gas (the medium given zero particles in place), so with nothing else in view every
    pixel is the constant emitter's radiance; frames with particles show them. Both runs end,
    writing every frame (they stopped at the first empty frame before)."""
    dies = {"initial": "scene", "initial_ages": "zero", "lifetime": 0.25, "emitters": [], "preroll": 0.0}
    r = run(scene_dir, tmp_path / "dies", sim=dies)
    starts = {"initial": "none", "preroll": 0.0, "emitters": [{"center": [0, -0.3, 0], "size": 0.2, "rate": 4000}]}
    s = run(scene_dir, tmp_path / "starts", sim=starts)
    for res, out, empty in ((r, tmp_path / "dies", {3}), (s, tmp_path / "starts", {0})):
        assert res.rendered == list(range(FRAMES))
        for f in range(FRAMES):
            img, _, hdr = read_exr(out / f"frame_{f:05d}.exr")
            assert (hdr["particles"] == 0) == (f in empty), (f, hdr["particles"])
            assert hdr["update"] == "inplace"
            if f in empty:
                np.testing.assert_allclose(img, np.broadcast_to(ENV, img.shape), rtol=1e-6)
            else:
                assert np.abs(img - ENV).max() > 0.05  # the gas is in view
    # A scene whose particle file is empty: sized by its null cube, fed by the emitter alone.
    empty_dir = tmp_path / "empty_scene"
    empty_dir.mkdir()
    (empty_dir / "gas.xml").write_text((scene_dir / "gas.xml").read_text())
    np.save(empty_dir / "gas.npy", np.zeros((0, 3), np.float32))
    e = run(empty_dir, tmp_path / "fed", sim=starts)
    assert e.rendered == list(range(FRAMES))
    for f in range(FRAMES):
        img, _, hdr = read_exr(tmp_path / "fed" / f"frame_{f:05d}.exr")
        assert (hdr["particles"] == 0) == (f == 0)
        if f == 0:
            np.testing.assert_allclose(img, np.broadcast_to(ENV, img.shape), rtol=1e-6)
        else:
            assert np.abs(img - ENV).max() > 0.05
    with pytest.raises(anim.AnimateError, match=r"nothing to animate: the gas starts with no particles"):
        run(empty_dir, tmp_path / "nothing")  # (no emitter with a rate: every frame the same empty gas)
    assert not (tmp_path / "nothing").exists()
    # Resumed from its last state, which holds no particle (loading it failed on 0 rows).
    more = run(scene_dir, tmp_path / "dies", frames=FRAMES + 1, sim=dies)
    assert more.rendered == [FRAMES] and more.skipped == list(range(FRAMES))
    img, _, hdr = read_exr(tmp_path / "dies" / f"frame_{FRAMES:05d}.exr")
    assert hdr["particles"] == 0
    np.testing.assert_allclose(img, np.broadcast_to(ENV, img.shape), rtol=1e-6)


def test_bounds_follow_the_mediums_to_world(reference, scene_dir, tmp_path):
    """The default bounds (the null cube's box, world coordinates) are taken into the particles'
    own: a scene whose particles are stored at half size, with a to_world that doubles them (the
    same gas in the world), runs the reference's simulation at half size, bit for bit (powers of
    two), and renders its frames. Before, the world box was applied to the half-size coordinates."""
    out, _, frames = reference
    half = tmp_path / "half"
    half.mkdir()
    np.save(half / "gas.npy", np.load(scene_dir / "gas.npy") / np.float32(2))
    doubled = '<transform name="to_world"><scale value="2"/></transform><float name="k2"'
    scaled = GAS.replace('<float name="k2"', doubled)
    (half / "gas.xml").write_text(SCENE.format(medium=scaled))
    r = run(half, tmp_path / "o")
    assert r.settings["bounds"] == [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]]  # the cube [-1, 1]^3, halved
    for f in range(FRAMES):
        a = State.load(out / "states" / f"state_{f:05d}.npz").positions
        b = State.load(tmp_path / "o" / "states" / f"state_{f:05d}.npz").positions
        np.testing.assert_array_equal(a, 2 * b)
    for a, b in zip(frames, frames_of(tmp_path / "o")):
        np.testing.assert_array_equal(a, b)


def test_defaults_rise_along_the_worlds_up(reference, scene_dir, tmp_path):
    """Particles stored z-up (as Blender writes them) under a to_world that turns their +z to the
    world's +y: the default dynamics rise along their z, the world's up, as the reference run's
    rise along y (not along their own y, sideways in the world). The particles' own velocities
    (buoyancy, drag, the emitter's) do not see the turbulence, which is not the reference's (its
    modes are fixed in the particles' coordinates), so their mean is the reference's, turned:
    about 0.21 up at every frame, within 5%, and under 2% of that across."""
    out, _, _ = reference
    zup = tmp_path / "zup"
    zup.mkdir()
    w = np.load(scene_dir / "gas.npy")
    np.save(zup / "gas.npy", np.stack([w[:, 0], -w[:, 2], w[:, 1]], 1))  # world (x, y, z) = own (x, z, -y)
    turn = '<transform name="to_world"><rotate x="1" angle="-90"/></transform><float name="k2"'
    (zup / "gas.xml").write_text(SCENE.format(medium=GAS.replace('<float name="k2"', turn)))
    r = run(zup, tmp_path / "o")
    np.testing.assert_allclose(r.settings["emitters"][0]["normal"], [0, 0, 1], atol=1e-12)
    for f in range(FRAMES):
        name = f"state_{f:05d}.npz"
        ref = State.load(out / "states" / name).velocities.mean(0)
        own = State.load(tmp_path / "o" / "states" / name).velocities.mean(0)
        assert ref[1] > 0.1 and abs(own[2] - ref[1]) < 0.05 * ref[1], (f, own, ref)
        assert abs(own[0]) < 0.02 * ref[1] and abs(own[1]) < 0.02 * ref[1], (f, own, ref)


def test_initial_positions_are_the_particles_own():
    """A medium given positions (no file to read) and a to_world: its initial particles are the
    ones given, in their order and own coordinates (the tree's are the world's, doubled here)."""
    pts = np.random.default_rng(5).normal(size=(50, 3)).astype(np.float32)
    m = pm_medium.load_dict({"type": "particlemap", "positions": pts, "to_world": mi.ScalarTransform4f().scale(2.0)})
    np.testing.assert_array_equal(fr.initial_positions(m), pts)
    assert fr.initial_positions(pm_medium.load_dict({"type": "particlemap", "positions": pts[:0]})).shape == (0, 3)


def test_frame_rerenders_from_its_state(reference, scene_dir, tmp_path):
    out, _, frames = reference
    st = State.load(out / "states" / "state_00002.npz")
    scene = fr.load_scene_with_particles(scene_dir / "gas.xml", st.positions_f32(), "gas", tmp_path)
    img = np.asarray(mi.render(scene, seed=2, spp=2))
    assert np.array_equal(img, frames[2])


def test_frame_rerenders_from_its_state_with_pm_render(scene_dir, tmp_path, monkeypatch):
    """As the shipped animation scenes allow: a scene whose particle file is a define renders a
    frame's state with pm-render (-D particles=STATE, the frame's seed, --seed + f), the frame's
    image bit for bit; the path relative to the working folder, as a user types it."""
    from pm_medium.tools import cli as render_cli

    (tmp_path / "gas.npy").write_bytes((scene_dir / "gas.npy").read_bytes())
    xml = tmp_path / "defined.xml"
    xml.write_text(
        SCENE.replace(
            '<default name="spp" value="2"/>',
            '<default name="spp" value="2"/><default name="particles" value="gas.npy"/>',
        ).format(medium=GAS.replace('value="gas.npy"', 'value="$particles"'))
    )
    base = ["-m", mi.variant(), "-q"]
    assert (
        anim.main(
            [str(xml), "-o", str(tmp_path / "run"), "--frames", "3", "--dt", str(DT), "--seed", "4", "--local", *base]
        )
        == 0
    )
    monkeypatch.chdir(tmp_path)
    state = Path("run") / "states" / "state_00002.npz"
    argv = [str(xml), "-D", f"particles={state}", "--seed", "6", "--passes", "1", "-o", str(tmp_path / "again.exr")]
    assert render_cli.main(argv + base) == 0
    np.testing.assert_array_equal(
        read_exr(tmp_path / "again.exr")[0], read_exr(tmp_path / "run" / "frame_00002.exr")[0]
    )


@pytest.fixture
def kernel_history():
    """Dr.Jit records launched kernels (``dr.kernel_history()``) only with this flag on."""
    import drjit as dr

    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    yield
    dr.set_flag(dr.JitFlag.KernelHistory, old)


def test_inplace_update_equals_fresh_load(scene_dir, tmp_path, kernel_history):
    import drjit as dr

    scene = mi.load_file(str(scene_dir / "gas.xml"))
    medium = fr.find_particlemap(scene)
    rng = np.random.default_rng(3)
    params = None
    for n in (900, 650):  # the count changes between frames
        pos = (rng.normal(0, 0.2, (n, 3)) + [0.1, 0, 0]).astype(np.float32)
        params = fr.update_positions(scene, medium, pos, params)
        dr.kernel_history()  # clear
        img = np.asarray(mi.render(scene, seed=5, spp=2))
        history = dr.kernel_history()
        assert any(k.get("type") == dr.KernelType.JIT for k in history), "no kernel recorded"
        compiled = [k for k in history if k.get("type") == dr.KernelType.JIT and not k.get("cache_hit")]
        fresh = fr.load_scene_with_particles(scene_dir / "gas.xml", pos, "gas", tmp_path / str(n))
        assert np.array_equal(img, np.asarray(mi.render(fresh, seed=5, spp=2)))
        # The fresh scene's medium must be gone before the next render: volpath's symbolic call
        # dispatches over every live medium, and one more instance is another kernel.
        del fresh
        gc.collect()
        if n == 650:
            assert not compiled, "the second update recompiled kernels"


# Kernel reuse across in-place updates. Dr.Jit's LLVM backend compiles a gather of adjacent values
# from a numpy-made buffer to one packet load only when the buffer happens to be 64-byte aligned,
# so before the medium copied its tables into aligned memory the render kernel came in several
# variants, one per alignment pattern of the rebuilt buffers: measured over 8 updates of a 30k
# plume, 3 distinct render kernels under pmvolpath; lowalbedo also baked the default cylinder
# radius (which changes with every map) into its kernel and compiled a new one every frame. The
# kernels' hashes are compared, not the cache counters, so kernels cached on disk by an earlier
# run cannot hide a variant. The same held for the rebuild's own kernels, from numpy-made query
# points, radii and indices: 2-8 of its ~80 kernels differed between two updates of a 100k plume.
# The tree's build has a few kernels more in deeper trees: a relabelling every fifth level, and
# scans by subtree size (32-bit fields below 512 particles, 64-bit below 2^20, pairs above). So
# the counts here share one depth (1024 to 2047 particles: levels 0-10), and a map that grows
# past such a threshold compiles those kernels once, not per frame. So, too, do the bound grid's
# kNN queries, reordered from ``SORT_MIN_WIDTH`` (2^14) queried cells on: every map here has more.
@pytest.mark.parametrize("integrator", ["pmvolpath", "volpath", "lowalbedo"])
def test_inplace_updates_reuse_kernels(scene_dir, integrator, kernel_history):
    import drjit as dr

    scene = mi.load_file(str(scene_dir / "gas.xml"))
    medium = fr.find_particlemap(scene)
    integ = mi.load_dict({"type": integrator})
    rng = np.random.default_rng(8)
    params, kernels, updates = None, [], []

    def jit_hashes():
        jit = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
        assert jit, "no kernel recorded: is JitFlag.KernelHistory on?"
        return frozenset(str(k["hash"]) for k in jit)

    for f, n in enumerate((1500, 1100, 2040, 1300, 1800, 1130, 1700)):
        pos = (rng.normal(0, 0.2, (n, 3)) + [0.1, 0, 0]).astype(np.float32)
        dr.kernel_history()  # clear
        params = fr.update_positions(scene, medium, pos, params)
        dr.sync_thread()
        updates.append(jit_hashes())  # the rebuild's own kernels: tree, bound grid, tables
        np.asarray(mi.render(scene, integrator=integ, seed=f + 1, spp=1))
        kernels.append(jit_hashes())
    assert all(k == kernels[1] for k in kernels[1:]), [sorted(k) for k in kernels]
    assert all(u == updates[1] for u in updates[1:]), [len(u ^ updates[1]) for u in updates]


def _stat(p):
    s = os.stat(p)
    return s.st_ino, s.st_mtime_ns


def test_resume_after_kill(reference, scene_dir, tmp_path):
    _, _, frames = reference
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "pm_medium.tools.animate",
        str(scene_dir / "gas.xml"),
        "--frames",
        str(FRAMES),
        "--dt",
        str(DT),
        "-o",
        str(out),
        "--local",
        "-q",
        "-m",
        mi.variant(),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    log = out / "frames.log"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if log.exists() and len(log.read_text().splitlines()) >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"pm-animate ended before the kill: {proc.stderr.read().decode()}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    before = {p.name: _stat(p) for p in out.glob("frame_*.exr")}
    assert 2 <= len(before) < FRAMES, sorted(before)
    for p in out.glob("frame_*.exr"):  # what the kill left is whole
        read_exr(p)

    r = run(scene_dir, out)
    assert sorted(r.skipped + r.rendered) == list(range(FRAMES))
    assert set(r.skipped) == {int(n[6:11]) for n in before}
    written = [json.loads(line)["frame"] for line in log.read_text().splitlines()]
    assert sorted(written) == list(range(FRAMES)), written  # each frame written once
    assert {n: _stat(out / n) for n in before} == before  # finished frames untouched
    assert not [p for d in (out, out / "states") for p in d.glob(".*tmp*")]
    for a, b in zip(frames, frames_of(out)):
        assert np.array_equal(a, b)


def test_ctrl_c_during_a_frame_stops_the_run_and_it_resumes(reference, scene_dir, tmp_path, monkeypatch, capsys):
    """Ctrl-C while frame 2 renders: pm-animate exits 130 with frames 0 and 1 written and
    nothing of frame 2; the same command then finishes the run, every frame equal to the
    uninterrupted run's. (It went on rendering every frame: Mitsuba's render lost the signal.)"""
    _, _, frames = reference
    done = interrupting_render(monkeypatch, after=2)
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT), "--no-preview") == 130
    assert "interrupted; run the same command again to resume" in capsys.readouterr().err
    assert len(done) == 3 and sorted(p.name for p in tmp_path.glob("o/frame_*.exr")) == [
        "frame_00000.exr",
        "frame_00001.exr",
    ]
    monkeypatch.undo()
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT)) == 0
    for a, b in zip(frames, frames_of(tmp_path / "o")):
        assert np.array_equal(a, b)


def test_a_frame_with_nan_pixels_is_an_error_and_not_written(scene_dir, tmp_path, monkeypatch, capsys):
    """A render with a NaN pixel (here put there by a wrapped render_passes) stops the run with
    a message naming the frame, and no file of that frame is written; the frames before it
    are kept. (pm-animate wrote such frames; pm-render and pm-compare refused them.)"""
    from pm_medium.tools import render as R

    real = R.render_passes
    calls = []

    def nan_on_second(*args, **kwargs):
        r = real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            r.pixels = r.pixels.copy()
            r.pixels[3, 4, 1] = np.nan
        return r

    monkeypatch.setattr(R, "render_passes", nan_on_second)
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT)) == 2
    assert "frame 1: 1 non-finite pixel values in the render; nothing written" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "o").glob("frame_*")) == ["frame_00000.exr", "frame_00000.png"]


def test_a_state_that_cannot_be_written_stops_the_run_naming_it(reference, scene_dir, tmp_path, monkeypatch, capsys):
    """A state write that fails (here the disk "full" at frame 2's state) stops the run with a
    message naming the state's file instead of a traceback; the states and frames before it
    are kept whole, and the same command then finishes the run with the uninterrupted run's
    frames. (It ended in a traceback.)"""
    import errno

    from pm_medium.dynamics import State

    real = State.save

    def full_at_frame_2(self, path):
        if Path(path).name == "state_00002.npz":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, path)

    monkeypatch.setattr(State, "save", full_at_frame_2)
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT), "--no-preview") == 2
    err = capsys.readouterr().err
    assert "state_00002.npz: cannot write the simulation's state (No space left on device)" in err
    assert "Traceback" not in err
    o = tmp_path / "o"
    assert sorted(p.name for p in (o / "states").iterdir()) == ["state_00000.npz", "state_00001.npz"]
    assert sorted(p.name for p in o.glob("frame_*.exr")) == ["frame_00000.exr", "frame_00001.exr"]
    assert not list(o.rglob(".*tmp*"))
    monkeypatch.undo()
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT)) == 0
    for a, b in zip(reference[2], frames_of(o)):
        assert np.array_equal(a, b)


def test_a_frame_that_cannot_be_written_stops_the_run_naming_it(reference, scene_dir, tmp_path, monkeypatch, capsys):
    """A frame's PNG that cannot be written (the disk "full" at frame 1) stops the run with a
    message naming the file, not a traceback; the same command then finishes the run."""
    import errno

    real = anim.write_png

    def full_at_frame_1(path, *args):
        if Path(path).name == "frame_00001.png":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, *args)

    monkeypatch.setattr(anim, "write_png", full_at_frame_1)
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT), "--no-preview") == 2
    err = capsys.readouterr().err
    assert "frame_00001.png: No space left on device; run the same command again to resume" in err
    assert "Traceback" not in err
    monkeypatch.undo()
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT)) == 0
    for a, b in zip(reference[2], frames_of(tmp_path / "o")):
        assert np.array_equal(a, b)
    assert (tmp_path / "o" / "frame_00001.png").exists()


def test_a_second_run_into_the_same_folder_is_refused(scene_dir, tmp_path, capsys):
    """While a run holds its folder (the lock another process would hold; here taken in this
    one), a second run there is refused naming the holder, before it removes any of the
    first one's temporary files as stale; once the lock is let go, the run goes ahead."""
    out = tmp_path / "o"
    out.mkdir()
    held = anim.lock_folder(out)
    tmp = out / ".frame_00000.exr.1234.abcd.tmp"  # a frame the first run is writing
    tmp.write_bytes(b"partial")
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", str(DT)) == 2
    assert f"-o {out}: another pm-animate run (pid {os.getpid()}) is writing there" in capsys.readouterr().err
    assert tmp.exists() and not (out / "run.json").exists()
    held.close()
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", str(DT)) == 0
    assert not tmp.exists() and (out / "frame_00001.exr").exists()


def test_a_folder_without_locks_runs_unlocked(tmp_path, monkeypatch):
    """Where the file system cannot lock (ENOLCK: some network mounts), the run goes on without
    the lock instead of taking that for another run."""
    import errno
    import fcntl

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    assert anim.lock_folder(tmp_path) is None


def test_dask_two_workers_render_the_same_frames(reference, scene_dir, tmp_path):
    from dask.distributed import Client, LocalCluster

    _, _, frames = reference
    with (
        LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        r = run(scene_dir, tmp_path, client=client)
        assert r.rendered == list(range(FRAMES))
        # Each worker that rendered runs Dr.Jit on the worker's one thread, not one per core.
        threads = client.run(lambda: (os.getpid(), __import__("drjit").thread_count()))
    for a, b in zip(frames, frames_of(tmp_path)):
        assert np.array_equal(a, b)
    log = [json.loads(line) for line in (tmp_path / "frames.log").read_text().splitlines()]
    rendered = {e["worker_pid"] for e in log}
    assert {n for pid, n in threads.values() if pid in rendered} == {1}, (threads, rendered)
    assert sorted(e["frame"] for e in log) == list(range(FRAMES))
    assert all(e["worker_pid"] != os.getpid() for e in log)  # rendered on the workers
    assert fr._dask_worker_threads() is None  # outside a worker: Dr.Jit's default is left alone


def test_cli_renders_on_an_existing_scheduler(reference, scene_dir, tmp_path):
    """``--scheduler ADDRESS``: the frames render on that cluster's workers, equal to this
    process's; the command leaves the cluster running."""
    from dask.distributed import Client, LocalCluster

    _, _, frames = reference
    args = [str(scene_dir / "gas.xml"), "-o", str(tmp_path), "-q", "-m", mi.variant(), "--no-preview"]
    with (
        LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        assert (
            anim.main([*args, "--frames", str(FRAMES), "--dt", str(DT), "--scheduler", cluster.scheduler_address]) == 0
        )
        pids = set(client.run(os.getpid).values())  # the same two workers: still there
    for a, b in zip(frames, frames_of(tmp_path)):
        assert np.array_equal(a, b)
    log = [json.loads(line) for line in (tmp_path / "frames.log").read_text().splitlines()]
    assert sorted(e["frame"] for e in log) == list(range(FRAMES))
    assert {e["worker_pid"] for e in log} <= pids


def test_unreachable_scheduler_writes_nothing(scene_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(anim, "CONNECT_TIMEOUT", "1s")  # (20 s on the command line)
    out = tmp_path / "o"
    args = [str(scene_dir / "gas.xml"), "-o", str(out), "-q", "-m", mi.variant(), "--frames", "2", "--dt", "0.1"]
    assert anim.main([*args, "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "--scheduler tcp://127.0.0.1:9: cannot connect" in capsys.readouterr().err
    assert not out.exists()
    # An address Dask cannot parse: its ValueError was a traceback. (The half-made Client that
    # Dask leaves after it, collected during a later LocalCluster's start, hung this suite in
    # test_dask_worker_killed_mid_run: the address is now checked before any Client is made.)
    assert anim.main([*args, "--scheduler", "nonsense"]) == 2
    assert "--scheduler nonsense: not a scheduler address (missing port number" in capsys.readouterr().err
    assert not out.exists()


def test_dask_worker_killed_mid_run(reference, scene_dir, tmp_path):
    """SIGKILL to a worker while frames are in flight: Dask reruns its task elsewhere (its nanny
    starts a new worker); every frame arrives once and equals the in-process frame."""
    import threading

    from dask.distributed import Client, LocalCluster

    _, _, frames = reference
    log = tmp_path / "frames.log"
    with (
        LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        pids = client.run(os.getpid)
        box = {}
        t = threading.Thread(target=lambda: box.update(r=run(scene_dir, tmp_path, client=client)))
        t.start()
        deadline = time.time() + 120
        while time.time() < deadline and t.is_alive() and not (log.exists() and log.read_text()):
            time.sleep(0.01)
        first = json.loads(log.read_text().splitlines()[0])
        victim = next(p for p in pids.values() if p != first["worker_pid"])  # likely mid-frame
        os.kill(victim, signal.SIGKILL)
        t.join(180)
        assert not t.is_alive() and box["r"].rendered
        assert victim not in client.run(os.getpid).values()  # it did die
    written = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(e["frame"] for e in written) == list(range(FRAMES))
    for a, b in zip(frames, frames_of(tmp_path)):
        assert np.array_equal(a, b)


def cli(scene_dir, tmp_path, *extra, scene="gas.xml"):
    return anim.main([str(scene_dir / scene), "-o", str(tmp_path / "o"), "--local", "-q", "-m", mi.variant(), *extra])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--frames", "0", "--dt", "0.1"], "--frames must be an integer in [1, 1000000], got 0"),
        (["--frames", "100000000000", "--dt", "0.1"], "--frames must be an integer in [1, 1000000], got 100000000000"),
        (["--frames", "2", "--dt", "0.1", "-D", "res=50000"], "the film is 50000x50000 = 2,500,000,000 pixels"),
        # (a Dr.Jit traceback at frame 0's render, after the folder and frame 0's state were written)
        (["--frames", "2", "--dt", "0.1", "-D", "res=0"], "gas.xml: the film is 0x0 pixels: nothing to render"),
        (["--frames", "2", "--dt", "-0.1"], "--dt = -0.1 must be > 0"),
        # (a bare TypeError from Mitsuba's render, and seeds above 2^31 - 1 from the EXR header)
        (["--frames", "2", "--dt", "0.1", "--seed", "-1"], "--seed must be an integer in [0, 2147483646]"),
        (["--frames", "3", "--dt", "0.1", "--seed", "2147483646"], "--seed must be an integer in [0, 2147483645]"),
        (["--frames", "2", "--dt", "nan"], "--dt = nan must be finite"),
        (["--frames", "2", "--dt=-1/24"], "--dt = -0.041666666666666664 must be > 0"),
        (["--frames", "2", "--dt", "0.1", "--spp", "0"], "--spp must be an integer >= 1, got 0"),
        (["--frames", "2", "--dt", "0.1", "--medium", "smoke"], "no particlemap medium with id 'smoke'"),
        # (every frame rendered empty: its particles left the null shape's box in the step that made them)
        (
            ["--frames", "2", "--dt", "0.1", "--source", "100,100,100"],
            "--source 100,100,100: emitters[0]: its region (a disk at center [100, 100, 100]) lies outside "
            "parameter 'bounds'",
        ),
    ],
)
def test_bad_arguments(scene_dir, tmp_path, capsys, args, message):
    assert cli(scene_dir, tmp_path, *args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_dt_as_a_fraction_is_the_exact_quotient():
    # 1/24 is the float 1 / 24, which the rounded 0.0416667 (the README's command until stop 46)
    # was not; the chimney's frames are made at 1 / 24.
    assert anim._parser().parse_args(["s.xml", "-o", "o", "--frames", "1", "--dt", "1/24"]).dt == 1.0 / 24.0
    assert anim._parser().parse_args(["s.xml", "-o", "o", "--frames", "1", "--dt", "0.25"]).dt == 0.25


@pytest.mark.parametrize("dt", ["1/0", "1/24/2", "one"])
def test_dt_that_is_no_number_is_a_usage_error(scene_dir, tmp_path, capsys, dt):
    with pytest.raises(SystemExit) as e:  # (argparse's usage error)
        cli(scene_dir, tmp_path, "--frames", "2", "--dt", dt)
    assert e.value.code == 2
    assert f"--dt: '{dt}' is not a number of seconds or a fraction such as 1/24" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_make_particles_remakes_the_chimney_asset():
    """scenes/chimney.npy is pm-animate's frame 0 of the chimney scene at --dt 1/24: made again
    from the scene and its .toml, it must be the committed file bit for bit (a change to the
    dynamics that moves it must remake it: ``python scripts/make_particles.py --only chimney``)."""
    import importlib.util

    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location("make_particles", root / "scripts" / "make_particles.py")
    mp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mp)
    made = mp.chimney()
    committed = np.load(root / "scenes" / "chimney.npy")
    assert made.dtype == committed.dtype == np.float32
    assert made.shape == committed.shape and np.array_equal(made, committed)


def test_scene_without_particlemap(scene_dir, tmp_path, capsys):
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", "0.1", scene="nogas.xml") == 2
    err = capsys.readouterr().err
    assert "no particlemap medium to animate (the scene's media:" in err and "'fog'" in err


@pytest.mark.parametrize(
    ("sim", "message"),
    [
        ({"lifetime": 0}, "parameter 'lifetime' = 0 must be > 0"),
        ({"emitters": [{"rate": -3}]}, "emitters[0]: parameter 'rate' = -3 must be >= 0"),
        ({"emitters": [{"center": [50, 0, 0]}]}, "emitters[0]: its region (a disk at center [50, 0, 0]) lies outside"),
        ({"drag": "fast"}, "parameter 'drag' = 'fast' must be a number"),
        ({"gravity": [0, -9.8, 0]}, "unknown setting 'gravity'"),
        ({"substeps": 0}, "setting 'substeps' = 0 must be an integer in [1, 10000]"),
        ({"substeps": 10**9}, "setting 'substeps' = 1000000000 must be an integer in [1, 10000]"),
        # (5e5 steps, about an hour before frame 0 with nothing shown; --dt 1e-9 ran on until stopped)
        (
            {"preroll": 5.0, "substeps": 10000},
            "'preroll' = 5 s in steps of --dt / substeps = 1e-05 s takes 5e+05 steps",
        ),
        ({"initial": "cloud"}, "setting 'initial' = 'cloud' must be 'scene' or 'none'"),
        # (a TypeError traceback: 'int' object is not iterable)
        ({"emitters": 5}, "parameter 'emitters' = 5 must be a list of emitters"),
        # (it asked numpy for 298 GiB and ended in a MemoryError traceback)
        ({"emitters": [{"rate": 1e12}]}, "emitter 0: parameter 'rate' = 1e+12 emits about 1e+11 particles"),
    ],
)
def test_bad_settings(scene_dir, tmp_path, capsys, sim, message):
    f = tmp_path / "sim.json"
    f.write_text(json.dumps(sim))
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", "0.1", "--sim", str(f)) == 2
    err = capsys.readouterr().err
    assert message in err and f"--sim {f}: " in err  # the file, the parameter and the value
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_a_run_that_cannot_fit_in_memory_is_refused(scene_dir, tmp_path, capsys, monkeypatch):
    """Emitters whose particles cannot fit this machine's memory (made 64 MiB here) are refused
    before anything is written, by hand: 1e6/s over the run's 0.4 s (shorter than the 10 s
    lifetime) plus the 800 initial particles is 400,800 particles, 0.2 GiB at 550 bytes each.
    (A rate of 2e7/s on the chimney asked for 39 GiB on this 24 GiB machine.)"""
    monkeypatch.setattr(render_module, "physical_memory", lambda: 64 * 2**20)
    f = tmp_path / "sim.json"
    f.write_text(json.dumps({"lifetime": 10.0, "emitters": [{"rate": 1e6}]}))
    assert cli(scene_dir, tmp_path, "--frames", str(FRAMES), "--dt", str(DT), "--sim", str(f)) == 2
    err = capsys.readouterr().err
    assert "(rate 1e+06 particles/s in all, over 0.4 s: the lifetime, or the run if shorter)" in err
    assert "make about 4.01e+05 particles, about 0.205 GiB" in err and "more than this machine's 0.0625 GiB" in err
    assert not (tmp_path / "o").exists()
    # On a LocalCluster each worker holds its own map: 1e5/s gives 40,800 particles, 21 MiB at
    # 550 bytes in one process (it fits), but 330 + 3 x 300 = 1230 bytes with 3 workers is 48 MiB
    # and with 4 workers 1530 bytes, 60 MiB (they fit), with 5 workers 1830 bytes, 71 MiB (no).
    f.write_text(json.dumps({"lifetime": 10.0, "emitters": [{"rate": 1e5}]}))
    base = [str(scene_dir / "gas.xml"), "-o", str(tmp_path / "o"), "-q", "-m", mi.variant(), "--sim", str(f)]
    base += ["--frames", str(FRAMES), "--dt", str(DT)]
    assert anim.main([*base, "--workers", "5"]) == 2
    err = capsys.readouterr().err
    assert "about 4.08e+04 particles, about 0.0695 GiB at 1830 bytes a particle in a frame" in err
    assert "the simulation's 330 and 300 in each of 5 local Dask workers" in err
    assert not (tmp_path / "o").exists()
    monkeypatch.setattr(anim, "_connect", lambda *a: pytest.fail("the check comes before the cluster"))
    with pytest.raises(pytest.fail.Exception, match="the check comes before the cluster"):
        anim.main([*base, "--workers", "4"])  # it passed the check: it went on to start the cluster
    # The film too: 16x16 pixels at 40 bytes is 10 KiB; a 2000x2000 one (153 MiB) does not fit.
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", str(DT), "-D", "res=2000") == 2
    assert "the film is 2000x2000 = 4,000,000 pixels, at least 0.149 GiB to render" in capsys.readouterr().err


def test_unreadable_sim_file_and_output(scene_dir, tmp_path, capsys):
    """A binary --sim file and an -o that cannot be made are one-line errors naming them."""
    sim = tmp_path / "sim.toml"
    sim.write_bytes(b"\x93NUMPY\x01\x00")
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", "0.1", "--sim", str(sim)) == 2
    assert f"--sim {sim}: cannot read it as a text file" in capsys.readouterr().err
    blocked = tmp_path / "file"
    blocked.write_text("")
    args = [str(scene_dir / "gas.xml"), "-o", str(blocked / "o"), "--local", "-q", "-m", mi.variant()]
    assert anim.main([*args, "--frames", "2", "--dt", "0.1"]) == 2
    assert f"-o {blocked / 'o'}: cannot make the folder" in capsys.readouterr().err


def test_timing_summary_by_hand():
    """Medians over the frames after the first (it compiles), and the update's share of
    step + update + render, worked out by hand."""
    t = {
        0: {"step": 1.0, "update": 1.0, "render": 100.0, "state": 9.0},
        1: {"step": 0.1, "update": 0.5, "render": 2.0, "state": 0.05},
        2: {"step": 0.3, "update": 0.7, "render": 4.0, "state": 0.02},
        3: {"step": 0.2, "update": 0.6, "render": 3.0, "state": 0.03},
    }
    line = anim.timing_summary(t)
    # medians 0.2, 0.6, 3.0 (and 0.03 for the state file, outside the frame): the update is
    # 0.6 / 3.8 = 15.8% of the frame
    assert line == (
        "per frame (median of 3): step 0.200 s, map update 0.600 s (15.8% of the frame), render 3.00 s; "
        "state file 0.030 s"
    )
    assert "(median of 1): step 1.000 s, map update 1.000 s (1.0% of the frame)" in anim.timing_summary({0: t[0]})


def test_cli_reports_per_frame_timings(scene_dir, tmp_path, capsys):
    assert cli(scene_dir, tmp_path, "--frames", "3", "--dt", "0.05", "--no-preview") == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("pm-animate: gas.xml: 3 frames rendered in this process")
    assert out[1].startswith("pm-animate: per frame (median of 2): step ")
    assert "% of the frame), render " in out[1]


def test_table_trial_by_hand():
    """--tables auto's choice in one renderer, worked out by hand: frames 0 (compiles) and 1
    (timed, t1) with the default tables, then candidates = 0; frame 2 without them (t2, with
    compiles) decides when t2 < t1 (without), else frame 3 does (t3 against t1), however much
    slower t2 was; -1 (the default) is set again when tables won; nothing is tried when frame 0
    built none."""
    cases = [  # (t0, t1, t2, t3), kept, the frame deciding, the values set before frames 0..5
        ((3.0, 1.0, 0.9, 0.8), "without", 2, [None, None, 0, None, None, None]),
        ((3.0, 1.0, 3.5, 1.1), "with", 3, [None, None, 0, None, -1, None]),  # t2 compiled: not enough
        ((3.0, 1.0, 3.5, 0.9), "without", 3, [None, None, 0, None, None, None]),  # slow only while compiling
        ((3.0, 1.0, 3.0, 1.1), "with", 3, [None, None, 0, None, -1, None]),
        ((3.0, 1.0, 3.0, 0.9), "without", 3, [None, None, 0, None, None, None]),
    ]
    for times, kept, at, values in cases:
        trial, got, reports = fr.TableTrial(), [], []
        for secs in (*times, 0.5, 0.5):
            got.append(trial.before())
            reports.append(trial.after(secs, table_cells=100, particles=1000))
        assert got == values, times
        want = {"kept": kept, "with": 1.0, "without": times[at], "frames_without": at - 1}
        want.update(compiled=at == 2, particles=1000)
        assert reports == [want if f == at else None for f in range(6)], times
    trial = fr.TableTrial()
    assert trial.after(1.0, table_cells=0, particles=1000) is None
    assert [(trial.before(), trial.after(1.0, 0, 1000)) for _ in range(5)] == [(None, None)] * 5 and not trial.active


def test_table_trial_tries_again_when_the_gas_changes():
    """After a decision the choice stays while the particle count stays within 25% of the
    count then; beyond, one frame each way is timed again (both ways' kernels compiled by
    then), and a renderer whose first frame built no tables tries once the gas has grown and
    the default builds them (its first frame with tables compiles, so it is not timed)."""
    trial = fr.TableTrial()
    # frame: (seconds, table cells the frame had, particles) -> (value set before it, report)
    steps = [
        ((3.0, 100, 1000), (None, None)),
        ((1.0, 100, 1000), (None, None)),
        ((0.9, 0, 1000), (0, "without")),  # decides: no tables from here
        ((0.9, 0, 1200), (None, None)),  # +20%: stays
        ((0.9, 0, 1300), (None, None)),  # +30%: the next frame tries tables again
        ((1.5, 100, 1300), (-1, None)),  # timed with (already compiled), then candidates = 0
        ((1.0, 0, 1300), (0, "without")),  # timed without, compiled: decides at once
    ]
    for (secs, cells, n), (value, kept) in steps:
        assert trial.before() == value
        r = trial.after(secs, table_cells=cells, particles=n)
        assert (r or {}).get("kept") == kept, (secs, cells, n, r)
    want = {"kept": "without", "with": 1.5, "without": 1.0, "frames_without": 1, "compiled": False, "particles": 1300}
    assert r == want
    trial = fr.TableTrial()  # a gas too small for tables at first
    seq = [(0.5, 0, 100), (0.5, 0, 110), (0.5, 0, 200), (2.0, 80, 200), (1.0, 80, 200), (3.0, 0, 200)]
    got = []
    for secs, cells, n in seq:
        got.append(trial.before())
        got.append(trial.after(secs, table_cells=cells, particles=n))
    assert got[:8] == [None] * 8  # first frame without tables; +10%; +100%: tries; it compiles
    assert got[8:11] == [None, None, 0]  # timed with (1.0 s), then candidates = 0
    want = {"kept": "with", "with": 1.0, "without": 3.0, "frames_without": 1, "compiled": False, "particles": 200}
    assert got[11] == want  # (its kernels without tables compiled on frame 0)
    assert trial.before() == -1


def test_table_trial_keeps_the_frames(scene_dir, tmp_path):
    """pm-animate --tables auto (the default) on a run long enough for the trial: its frames
    equal --tables scene's bit for bit, the trial is reported once, and the frames' headers
    show the tables built (frames 0-1), dropped (2, or 2-3), and then as the trial chose."""
    frames = anim.TABLE_TRIAL_MIN_FRAMES
    auto = run(scene_dir, tmp_path / "auto", frames=frames, preview=False)
    scene = run(scene_dir, tmp_path / "scene", frames=frames, preview=False, tables="scene")
    for a, b in zip(frames_of(tmp_path / "auto", frames), frames_of(tmp_path / "scene", frames)):
        assert np.array_equal(a, b)
    assert scene.table_trials == [] and len(auto.table_trials) == 1
    t = auto.table_trials[0]
    assert t["kept"] in ("with", "without") and t["with"] > 0 and t["without"] > 0
    n = t["frames_without"]
    assert n in (1, 2) and (n == 2 or (t["kept"] == "without" and t["compiled"]))
    cells = [read_exr(tmp_path / "auto" / f"frame_{f:05d}.exr")[2]["table_cells"] for f in range(frames)]
    plain = [read_exr(tmp_path / "scene" / f"frame_{f:05d}.exr")[2]["table_cells"] for f in range(frames)]
    assert all(c > 0 for c in plain)  # the scene's default builds tables here, else nothing is tried
    assert cells[:2] == plain[:2] and cells[2 : 2 + n] == [0] * n
    assert cells[2 + n :] == (plain[2 + n :] if t["kept"] == "with" else [0] * (frames - 2 - n))


def test_dask_workers_run_their_own_table_trials(scene_dir, tmp_path):
    """On a Dask cluster each worker's renderer runs its own trial on the frames it gets: the
    frames equal an in-process --tables scene run's bit for bit, and the trials reported come
    from the workers."""
    from dask.distributed import Client, LocalCluster

    frames = anim.TABLE_TRIAL_MIN_FRAMES
    scene = run(scene_dir, tmp_path / "scene", frames=frames, preview=False, tables="scene")
    with (
        LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        auto = run(scene_dir, tmp_path / "auto", frames=frames, preview=False, client=client)
    assert scene.table_trials == [] and auto.rendered == list(range(frames))
    for a, b in zip(frames_of(tmp_path / "auto", frames), frames_of(tmp_path / "scene", frames)):
        assert np.array_equal(a, b)
    log = [json.loads(line) for line in (tmp_path / "auto" / "frames.log").read_text().splitlines()]
    workers = {e["worker_pid"] for e in log}
    assert auto.table_trials and {t["worker_pid"] for t in auto.table_trials} <= workers
    assert os.getpid() not in workers


def test_short_runs_and_bad_tables_mode(scene_dir, tmp_path, capsys):
    """Runs shorter than the trial keep the scene's tables; a --tables value that is not a
    mode is an error naming it."""
    r = run(scene_dir, tmp_path / "short", frames=anim.TABLE_TRIAL_MIN_FRAMES - 1, preview=False)
    assert r.table_trials == []
    assert read_exr(tmp_path / "short" / "frame_00003.exr")[2]["table_cells"] > 0
    with pytest.raises(anim.AnimateError, match=r"--tables must be one of auto, scene, got 'sometimes'"):
        run(scene_dir, tmp_path / "bad", tables="sometimes")
    with pytest.raises(SystemExit):
        cli(scene_dir, tmp_path, "--frames", "2", "--dt", "0.1", "--tables", "sometimes")
    assert "argument --tables: invalid choice: 'sometimes'" in capsys.readouterr().err


def test_cli_reports_the_table_trial(scene_dir, tmp_path, capsys):
    frames = str(anim.TABLE_TRIAL_MIN_FRAMES)
    assert cli(scene_dir, tmp_path, "--frames", frames, "--dt", "0.05", "--no-preview") == 0
    line = capsys.readouterr().out.splitlines()[2]
    assert re.fullmatch(
        r"pm-animate: candidate tables: a frame took \d+\.\d{3} s with them, \d+\.\d{3} s without"
        r"( \(compiling its kernels\))?; kept (with|without) them at \d+ particles \(renderer \d+\)",
        line,
    ), line


def test_an_empty_output_path_is_refused(scene_dir, tmp_path, capsys, monkeypatch):
    """``-o ""`` (an unset variable) was taken as the working directory and filled it."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        anim.main([str(scene_dir / "gas.xml"), "-o", "", "--local", "-q", "--frames", "2", "--dt", "0.1"])
    assert "argument -o/--output: '' is an empty path" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_defaults_that_do_not_fit_the_scene_name_it_not_sim(scene_dir, tmp_path, capsys):
    """With no --sim, the settings pm-animate draws from the scene are the scene's: a gas turned
    out of its null shape (so the default emitter, at the gas's base, lies outside the shape's
    bounds) is reported against the scene, not against a --sim never given."""
    turned = GAS.replace("</medium>", '<transform name="to_world"><translate x="5"/></transform></medium>')
    (tmp_path / "gas.npy").write_bytes((scene_dir / "gas.npy").read_bytes())
    (tmp_path / "turned.xml").write_text(SCENE.format(medium=turned))
    assert cli(tmp_path, tmp_path, "--frames", "2", "--dt", "0.1", scene="turned.xml") == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'turned.xml'}: the dynamics drawn from its gas (no --sim given): emitters[0]:" in err
    assert "--sim:" not in err


def test_a_runaway_simulation_stops_the_run_naming_the_frame(scene_dir, tmp_path, capsys):
    """A step whose particles leave float32's range (buoyancy 1e300 here: the float64 state stays
    finite) stops the run at that frame with a message (it was a traceback), the frames before
    it kept; likewise wind of 1e37, where Dr.Jit's cosine went to 1e126 before REDUCE_FROM."""
    for sim, message in (
        ({"bounds": None, "buoyancy": [0, 1e300, 0], "drag": 0}, "beyond float32's range"),
        ({"bounds": None, "wind": [1e37, 0, 0]}, "beyond"),
    ):
        f = tmp_path / "sim.json"
        f.write_text(json.dumps(sim))
        out = tmp_path / "o"
        assert cli(scene_dir, tmp_path, "--frames", "3", "--dt", "0.1", "--sim", str(f)) == 2
        err = capsys.readouterr().err
        assert "pm-animate: error: frame 1: " in err and message in err and "Traceback" not in err
        assert (out / "frame_00000.exr").exists() and not (out / "frame_00001.exr").exists()
        shutil.rmtree(out)


@pytest.mark.parametrize("text", ["[1, 2]", "null", '{"frames": "ten"}', "\x93NUMPY"])
def test_a_run_file_that_is_not_ours_is_refused(scene_dir, tmp_path, capsys, text):
    """An -o folder whose run.json is not a pm-animate run (another tool's, or damaged) is
    refused naming it; a list or null ended in an AttributeError traceback."""
    (tmp_path / "o").mkdir()
    data = text.encode("latin-1").decode("unicode_escape").encode("latin-1")
    (tmp_path / "o" / "run.json").write_bytes(data)
    assert cli(scene_dir, tmp_path, "--frames", "2", "--dt", "0.1") == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'o' / 'run.json'}: " in err and "use another -o" in err
    assert (tmp_path / "o" / "run.json").read_bytes() == data  # kept as it was, and no frame made
    assert not list((tmp_path / "o").rglob("*_0000*"))


def test_folder_of_another_run_is_refused(reference, scene_dir, capsys):
    out, _, _ = reference
    assert (
        anim.main(
            [
                str(scene_dir / "gas.xml"),
                "-o",
                str(out),
                "--local",
                "-q",
                "-m",
                mi.variant(),
                "--frames",
                str(FRAMES),
                "--dt",
                "0.2",
            ]
        )
        == 2
    )
    assert "holds a run with other settings (differing: dt)" in capsys.readouterr().err


def test_settings_files_and_source_defaults(tmp_path):
    pos = np.random.default_rng(0).normal(0, 0.1, (400, 3))
    base = anim.default_settings(pos, bounds=[[-1, -1, -1], [1, 1, 1]])
    assert base["initial"] == "scene" and base["preroll"] == 0
    em = base["emitters"][0]
    assert em["rate"] == pytest.approx(400 / base["lifetime"])  # keeps the count steady
    assert em["center"][1] == pytest.approx(pos[:, 1].min())
    src = anim.default_settings(pos, source=(0.5, 0.0, 0.0))
    assert src["initial"] == "none" and src["preroll"] == src["lifetime"]
    assert src["emitters"][0]["center"] == [0.5, 0.0, 0.0]
    toml = tmp_path / "sim.toml"
    toml.write_text('seed = 4\ndrag = 3.0\n[turbulence]\namplitude = 0.0\n[[emitters]]\nshape = "point"\nrate = 50.0\n')
    s = anim.resolve_settings(base, anim.read_sim_file(toml))
    assert s["seed"] == 4 and s["drag"] == 3.0 and s["emitters"][0]["shape"] == "point"
    assert s["turbulence"]["amplitude"] == 0.0 and s["turbulence"]["scale"] == base["turbulence"]["scale"]
    (tmp_path / "bad.toml").write_text("seed = = 3")
    with pytest.raises(anim.AnimateError, match="bad.toml: cannot parse"):
        anim.read_sim_file(tmp_path / "bad.toml")
