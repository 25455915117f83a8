"""``pm_medium.voxelize`` and the ``.vol`` writer.

The voxeliser is checked against eq. 4 evaluated from ``scipy.spatial.cKDTree`` (a reference we
did not write) at cell centres computed here from Mitsuba's gridvolume convention; the .vol files
against Mitsuba's own reader (``mi.VolumeGrid(path)``) and its ``gridvolume`` plugin loaded from
a scene file.
"""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import pytest
from scipy.spatial import cKDTree

import pm_medium
from pm_medium.tools.voxelise import grid_medium_dict, read_vol, voxelise, write_vol

from helpers import P3, T4, box_points, constant_emitter, null_cube, perspective

pytestmark = pytest.mark.usefixtures("registered")

K, K2, W1 = 6, 35.0, 0.4
EPS = 1e-4  # the density's documented cut-off: exact to within 1e-4 of the peak, never above


def _particles(seed=7, n=1500):
    """Two elongated blobs in a box that is far from a cube (so the axes cannot be confused)."""
    rng = np.random.default_rng(seed)
    a = rng.normal([0.3, -0.1, 0.2], [0.25, 0.05, 0.1], (n // 2, 3))
    b = rng.normal([-0.2, 0.1, -0.1], [0.08, 0.04, 0.15], (n - n // 2, 3))
    return np.concatenate([a, b]).astype(np.float32)


def _centres(bbox, res):
    """World cell centres in (z, y, x) order: gridvolume's sample (i, j, k) sits at
    min + (i + 0.5, j + 0.5, k + 0.5) * extents / res (written out here, not taken from the
    package)."""
    lo, hi = np.array(bbox.min, np.float64), np.array(bbox.max, np.float64)
    axes = [lo[a] + (np.arange(res[a]) + 0.5) * (hi[a] - lo[a]) / res[a] for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x, y, z], -1).reshape(-1, 3)


def _eq4(pts, q):
    d, _ = cKDTree(pts.astype(np.float64)).query(q, k=K)
    return W1 * np.exp(-K2 * d[:, 0]) + (1 - W1) * np.exp(-K2 * d[:, -1])


@pytest.fixture(scope="module")
def pts():
    return _particles()


@pytest.fixture(scope="module")
def density(pts):
    """The particles' eq. 4 as ``voxelize`` builds it from an array (tree and bound grid)."""
    from pm_medium.density import ParticleDensity
    from pm_medium.kdtree import ParticleMap

    return ParticleDensity(ParticleMap(pts), K, K2, W1)


@pytest.fixture(scope="module")
def medium(pts, registered):
    return pm_medium.load_dict(
        {
            "type": "particlemap",
            "positions": pts,
            "neighbors": K,
            "k2": K2,
            "w1": W1,
            "scale": 12.5,
            "albedo": {"type": "rgb", "value": [0.9, 0.7, 0.5]},
        }
    )


def test_matches_ckdtree_eq4_at_cell_centres_non_cubic(pts):
    res = (23, 9, 14)  # (x, y, z), none equal, none in proportion to the box
    v = pm_medium.voxelize(pts, res, neighbors=K, k2=K2, w1=W1)
    assert v.grid.shape == (14, 9, 23) and v.grid.dtype == np.float32
    assert v.resolution == res and v.cells == 23 * 9 * 14
    # The medium's box: the particles' bounds padded by R = ln(1/eps) / k2 (float32 rounding).
    pad = math.log(1 / EPS) / K2
    np.testing.assert_allclose(np.array(v.bbox.min), pts.min(0) - pad, atol=1e-5)
    np.testing.assert_allclose(np.array(v.bbox.max), pts.max(0) + pad, atol=1e-5)
    ref = _eq4(pts, _centres(v.bbox, res)).reshape(v.grid.shape)
    err = ref - v.grid
    # Never above eq. 4 (beyond float32 rounding of values <= 1), never more than eps below.
    assert err.min() > -2e-6 and err.max() <= EPS + 2e-6
    assert ref.max() > 0.3 and np.mean(np.abs(err)) < 1e-5  # a real signal, mostly exact


def test_int_resolution_is_the_longest_axis(pts):
    v = pm_medium.voxelize(pts, 20, neighbors=K, k2=K2, w1=W1)
    ext = np.array(v.bbox.extents(), np.float64)
    assert v.resolution[int(np.argmax(ext))] == 20
    assert v.resolution == tuple(math.ceil(20 * e / ext.max()) for e in ext)
    assert len(set(v.resolution)) == 3  # the box is not a cube: three different counts


def test_medium_and_array_agree_and_memory_figures(pts, medium):
    vm = pm_medium.voxelize(medium, (12, 7, 9))
    va = pm_medium.voxelize(pts, (12, 7, 9), neighbors=K, k2=K2, w1=W1)
    np.testing.assert_array_equal(vm.grid, va.grid)  # same eq. 4, same box, same cells
    assert (vm.neighbors, vm.k2, vm.w1) == (K, K2, W1)
    assert vm.scale == 12.5 and vm.albedo == pytest.approx((0.9, 0.7, 0.5))
    assert va.scale is None and va.albedo is None
    assert vm.nbytes == 4 * 12 * 7 * 9 == vm.grid.nbytes
    assert vm.particles == len(pts) and vm.particle_map_nbytes == medium.particle_map.nbytes
    assert vm.particle_map_nbytes == 64 * (len(pts) // 2 + 1)  # the default (fast) tree: 64 B per internal node
    assert vm.medium_nbytes == medium.nbytes
    assert vm.seconds > 0 and va.build_seconds > 0 and vm.build_seconds == 0
    # The older call returns the same grid.
    grid, bbox, secs = voxelise(medium.density, (12, 7, 9))
    np.testing.assert_array_equal(grid, vm.grid)
    assert secs > 0 and list(bbox.min) == list(vm.bbox.min)
    assert "12x7x9 cells" in vm.summary() and "MiB" in vm.summary()


def test_gridvolume_puts_samples_at_the_cell_centres(medium):
    """Mitsuba's own gridvolume, placed as grid_medium_dict places it, returns the grid's values
    at our cell centres and trilinear blends between them: the convention matches."""
    v = pm_medium.voxelize(medium, (10, 6, 8))
    d = v.medium_dict()["sigma_t"]
    vol = mi.load_dict(d)
    c = _centres(v.bbox, v.resolution)
    si = mi.SurfaceInteraction3f()
    si.p = mi.Point3f(*(c[:, a].astype(np.float32) for a in range(3)))
    got = np.asarray(vol.eval(si))[0].reshape(v.grid.shape)
    np.testing.assert_allclose(got, v.grid, atol=2e-6)
    # Half-way between two neighbours along x: their mean.
    i, j, k = 3, 2, 4
    lo, ext = np.array(v.bbox.min), np.array(v.bbox.extents())
    p = lo + (np.array([i + 1.0, j + 0.5, k + 0.5])) * ext / np.array(v.resolution)
    si.p = mi.Point3f(*(float(x) for x in p))
    mid = float(np.asarray(vol.eval(si))[0][0])
    assert mid == pytest.approx(0.5 * (v.grid[k, j, i] + v.grid[k, j, i + 1]), abs=2e-6)


def test_progress_bar(pts, capsys):
    pm_medium.voxelize(pts, (16, 8, 8), neighbors=K, k2=K2, w1=W1, progress=True, chunk=128)
    err = capsys.readouterr().err
    assert "voxelize" in err and "100%" in err and "cell" in err
    pm_medium.voxelize(pts, (16, 8, 8), neighbors=K, k2=K2, w1=W1, progress=False, chunk=128)
    assert capsys.readouterr().err == ""


def test_exported_lazily():
    assert "voxelize" in pm_medium.__all__ and "Voxelization" in pm_medium.__all__
    assert pm_medium.voxelize.__module__ == "pm_medium.tools.voxelise"


def test_bad_arguments_are_named(pts, medium, tmp_path):
    with pytest.raises(ValueError, match="missing neighbors, k2, w1.*k2=30"):
        pm_medium.voxelize(pts, 8)
    with pytest.raises(ValueError, match="missing w1"):
        pm_medium.voxelize(pts, 8, neighbors=8, k2=30)
    with pytest.raises(ValueError, match="k2 given, but the medium brings its own"):
        pm_medium.voxelize(medium, 8, k2=10)
    empty = pm_medium.load_dict({"type": "particlemap", "positions": np.zeros((0, 3), np.float32)})
    with pytest.raises(ValueError, match="the particlemap medium holds no particles: nothing to voxelise"):
        pm_medium.voxelize(empty, 8)  # (its density is a stand-in particle's)
    for bad in (0, -3, 5000, 2.5, True, (4, 4), (4, 0, 4), "8"):
        with pytest.raises(ValueError, match="resolution="):
            pm_medium.voxelize(medium, bad)
    with pytest.raises(ValueError, match="'k2' = -1"):
        pm_medium.voxelize(pts, 8, neighbors=8, k2=-1, w1=0.5)
    with pytest.raises(ValueError, match="'neighbors' = 0"):
        pm_medium.voxelize(pts, 8, neighbors=0, k2=30, w1=0.5)
    with pytest.raises(ValueError, match="'w1' = 2"):
        pm_medium.voxelize(pts, 8, neighbors=8, k2=30, w1=2)
    with pytest.raises(ValueError, match="bbox="):
        pm_medium.voxelize(medium, 8, bbox=([0, 0, 0], [1, -1, 1]))
    fog = mi.load_dict({"type": "homogeneous"})
    with pytest.raises(TypeError, match="expects a particlemap medium.*HomogeneousMedium"):
        pm_medium.voxelize(fog, 8)
    np.save(tmp_path / "p.npy", pts)  # a file path works like the array
    v = pm_medium.voxelize(tmp_path / "p.npy", (5, 4, 3), neighbors=K, k2=K2, w1=W1)
    assert v.grid.shape == (3, 4, 5) and v.source.endswith("p.npy")


# -- .vol files --------------------------------------------------------------------------------


def _grid(seed=0, shape=(5, 7, 11)):
    rng = np.random.default_rng(seed)
    g = rng.random(shape, dtype=np.float32)
    g.flat[:4] = [0.0, 1e-30, 3.4e38, -2.5]  # edge values survive bit for bit
    return g


BOX = ([-1.5, 0.25, 2.0], [0.5, 1.0, 7.0])  # (min, max), as write_vol takes it


def test_vol_round_trip_through_volumegrid(tmp_path):
    g = _grid()
    path = write_vol(tmp_path / "g.vol", g, BOX)
    vg = mi.VolumeGrid(str(path))
    assert list(vg.size()) == [11, 7, 5] and vg.channel_count() == 1
    np.testing.assert_array_equal(np.array(vg), g)  # one channel: (z, y, x)
    back, (lo, hi) = read_vol(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, g)
    np.testing.assert_array_equal(lo, [-1.5, 0.25, 2.0])
    np.testing.assert_array_equal(hi, [0.5, 1.0, 7.0])
    # Mitsuba's own writer gives back our file byte for byte (header with its box included),
    # and writes a grid made in memory (over the unit cube) exactly as write_vol does.
    vg.write(str(tmp_path / "theirs.vol"))
    assert (tmp_path / "theirs.vol").read_bytes() == path.read_bytes()
    mi.VolumeGrid(g).write(str(tmp_path / "unit_theirs.vol"))
    ours = write_vol(tmp_path / "unit_ours.vol", g, ([0, 0, 0], [1, 1, 1]))
    assert (tmp_path / "unit_theirs.vol").read_bytes() == ours.read_bytes()
    # Several channels: interleaved per cell, as Mitsuba reads them.
    g3 = np.random.default_rng(1).random((3, 4, 2, 3), dtype=np.float32)
    vg3 = mi.VolumeGrid(str(write_vol(tmp_path / "g3.vol", g3, BOX)))
    assert vg3.channel_count() == 3
    np.testing.assert_array_equal(np.array(vg3), g3)
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write leaves nothing behind


def test_vol_round_trip_through_a_scene_file(tmp_path):
    g = _grid(3, (4, 6, 9))
    write_vol(tmp_path / "g.vol", g, BOX)
    (tmp_path / "s.xml").write_text("""<scene version="3.0.0">
        <medium type="heterogeneous" id="smoke">
            <volume name="sigma_t" type="gridvolume">
                <string name="filename" value="g.vol"/>
                <string name="filter_type" value="nearest"/>
            </volume>
        </medium>
        <shape type="cube"><bsdf type="null"/><ref name="interior" id="smoke"/></shape>
    </scene>""")
    scene = mi.load_file(str(tmp_path / "s.xml"))
    params = mi.traverse(scene)
    names = params.keys()
    (key,) = [k for k in names if k.endswith("sigma_t.data")]
    data = np.array(params[key])
    assert data.shape == (4, 6, 9, 1)
    np.testing.assert_array_equal(data[..., 0], g)


def test_vol_writer_refuses_bad_grids(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        write_vol(tmp_path / "a.vol", np.full((2, 2, 2), np.nan), BOX)
    with pytest.raises(ValueError, match=r"\(z, y, x\)"):
        write_vol(tmp_path / "a.vol", np.zeros((2, 2)), BOX)
    with pytest.raises(ValueError, match="max > min"):
        write_vol(tmp_path / "a.vol", np.zeros((2, 2, 2)), ([0, 0, 0], [1, 0, 1]))
    assert not (tmp_path / "a.vol").exists()
    (tmp_path / "x.vol").write_bytes(b"VOL\x03" + bytes(10))
    with pytest.raises(ValueError, match="x.vol"):
        read_vol(tmp_path / "x.vol")


def test_grid_medium_dict_from_voxelization_renders(medium):
    """The Voxelization's medium dict carries the medium's scale and albedo into Mitsuba."""
    v = pm_medium.voxelize(medium, 8)
    d = v.medium_dict()
    assert d["scale"] == 12.5 and d["albedo"]["value"] == pytest.approx([0.9, 0.7, 0.5])
    het = mi.load_dict(d)
    assert "heterogeneous" in str(het).lower()
    ref = grid_medium_dict(v.grid, v.bbox, 12.5, v.albedo)
    assert ref["scale"] == d["scale"]


def test_voxelising_again_reuses_its_kernel(density):
    """Re-voxelising (a frame of an animation) launches the kernel of the first call, whatever the
    grid: its query points go through 64-byte-aligned copies (``as_point3f``). numpy aligns its
    allocations to 16 bytes only, and Dr.Jit compiles an aligned and an unaligned input into two
    kernels: before, the points were fresh numpy columns, and bench_animate's grids recompiled in
    2 of 4 frames (0.06 s each). Kernel hashes are compared, not cache counters, so a variant an
    earlier run left on disk cannot hide. Resolutions 9-16 make column buffers of 1-16 KB, which
    numpy's allocator places at any 16-byte boundary (64-byte aligned one time in four): with
    numpy's copies the 8 calls would share one kernel with probability about (3/4)^24 = 1e-3, every
    column unaligned every time (measured: it failed in each of three runs, one of them with 5
    distinct kernels in its first 6 calls)."""
    import drjit as dr

    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        hashes = []
        for res in range(9, 17):
            dr.kernel_history()  # clear
            voxelise(density, res)
            hashes.append({k["hash"] for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT})
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    assert all(hashes), "no kernel recorded"
    assert all(h == hashes[0] for h in hashes), [sorted(h) for h in hashes]


def test_voxelised_cells_are_never_zero(pts, density):
    """Cells where eq. 4 falls below the cut-off hold ``FLOOR``, not 0, and so does Mitsuba's
    gridvolume between them: a sigma_t that Mitsuba's volpath may divide by (see the next test).
    Everywhere else the grid is the density's own lookups, unchanged."""
    from pm_medium.tools.voxelise import FLOOR

    v = pm_medium.voxelize(pts, 20, neighbors=K, k2=K2, w1=W1)
    exact = density.eval_numpy(_centres(v.bbox, v.resolution).astype(np.float32)).reshape(v.grid.shape)
    assert (exact == 0).mean() > 0.3  # a box mostly empty of gas, as the medium's padding makes it
    np.testing.assert_array_equal(v.grid, np.maximum(exact, np.float32(FLOOR)))
    vol = mi.load_dict(v.medium_dict()["sigma_t"])
    si = mi.SurfaceInteraction3f()
    si.p = P3(box_points(np.random.default_rng(2), v.bbox, 4096))
    assert np.asarray(vol.eval(si))[0].min() > 0.0


def test_volpath_with_a_stratified_sampler_renders_a_voxelised_grid_finite():
    """Mitsuba 3.9's volpath weights a real collision by sigma_s / sigma_t, and its stratified
    sampler can draw exactly 1.0 (``(p + jitter) / spp`` rounds up in float32), which takes a real
    collision even where sigma_t = 0 (null probability 1): 0/0. Over a voxelised grid with exact
    zeros this seed gave one NaN pixel on the machine the test was written on (seeds 42 and 68 of
    96, 16x16 at 1024 spp; which seeds meet a 1.0 depends on the CPU's arithmetic, hence the test
    above); with the grid's floor, none in the 96. About 1 s."""
    from pm_medium.tools.voxelise import grid_medium_dict

    rng = np.random.default_rng(1)
    blobs = np.concatenate([rng.normal(c, 0.08, (400, 3)) for c in rng.uniform(-0.5, 0.5, (5, 3))])
    v = pm_medium.voxelize(blobs.astype(np.float32), 24, neighbors=8, k2=40.0, w1=0.5)
    box = T4().translate(mi.ScalarPoint3f(v.bbox.center())).scale(0.5 * mi.ScalarVector3f(v.bbox.extents()))
    stratified = {"type": "stratified", "sample_count": 1024}
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": 8},
            "sensor": perspective([0, 0, 3.5], [0, 0, 0], 16, 1024, fov=40.0, sampler=stratified),
            "emitter": constant_emitter(1.0),
            "cube": null_cube(grid_medium_dict(v.grid, v.bbox, 20.0, 0.9), to_world=box),
        }
    )
    img = np.asarray(mi.render(scene, seed=42))
    assert np.isfinite(img).all(), f"{int((~np.isfinite(img)).any(axis=2).sum())} non-finite pixels"
    assert img.mean() > 0.1  # light came through: a render, not a black frame
