"""Tests for pm_medium._gather: the build-time walks compiled with hardware gathers build the
same bound grid and candidate tables, bit for bit, as without; the switch reaches the kernels'
IR and is undone on exit. (Whether it is faster is bench_animate's question, not a test's.)"""

from __future__ import annotations

import threading

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from pm_medium import _gather
from pm_medium.density import BoundGrid, CandidateTable
from pm_medium.kdtree import ParticleMap

from helpers import blobs, traced


def _built(monkeypatch, choice: str, pmap):
    """(bound grid words, table words, table cells) with PM_MEDIUM_HARDWARE_GATHERS=choice."""
    monkeypatch.setenv(_gather.ENV, choice)
    grid = BoundGrid(pmap, 8, 60.0, 0.5, resolution=40)
    table = CandidateTable.build(pmap, grid, 8, 24, check_share=False)
    return np.asarray(grid._cells).copy(), np.asarray(table._table).copy(), table._cells_np.copy()


def test_same_grid_and_tables_either_way(monkeypatch):
    pmap = ParticleMap(blobs(7, 4000).astype(np.float32))
    off = _built(monkeypatch, "0", pmap)
    on = _built(monkeypatch, "1", pmap)
    assert len(off[2]) > 0  # tables were built at all
    for a, b in zip(off, on):
        np.testing.assert_array_equal(a, b)


def _walk_irs(force):
    """IR of the kNN walk kernels compiled inside ``hardware_gathers(force)``, and its flag."""
    pmap = ParticleMap(blobs(8, 500).astype(np.float32))
    q = mi.Point3f(*(mi.Float(np.linspace(-0.3, 0.3, 77, dtype=np.float32) + 0.01 * j) for j in range(3)))

    def run():
        with _gather.hardware_gathers(force=force) as on:
            dn, dk = pmap.knn(q, 5, max_radius=0.2 + 0.001 * force)  # a radius per case: no cache hit
            dr.eval(dn, dk)
        return on

    on, kernels = traced(run)
    return [ir for _, ir in kernels], on


def test_feature_reaches_the_kernels_and_is_undone():
    before = _gather._target().get()
    irs, on = _walk_irs(True)
    assert on and irs and all(_gather.FEATURE in ir for ir in irs)
    assert _gather._target().get() == before
    irs, on = _walk_irs(False)
    assert not on and irs and not any(_gather.FEATURE in ir for ir in irs)


def test_choice(monkeypatch):
    monkeypatch.setenv(_gather.ENV, "1")
    assert _gather.wanted("skylake")
    monkeypatch.setenv(_gather.ENV, "0")
    assert not _gather.wanted("znver3")
    monkeypatch.delenv(_gather.ENV)
    assert _gather.wanted("znver3") and _gather.wanted("znver1")
    assert not _gather.wanted("znver2") and not _gather.wanted("znver4") and not _gather.wanted("skylake")
    monkeypatch.setenv(_gather.ENV, "yes")
    with pytest.raises(ValueError, match=r"PM_MEDIUM_HARDWARE_GATHERS must be 0, 1 or unset, got 'yes'"):
        _gather.wanted("znver3")


@pytest.mark.parametrize("integrator", ["pmvolpath", "lowalbedo"])
def test_our_integrators_render_the_same_with_hardware_gathers(monkeypatch, integrator):
    """Our integrators' render kernels compile with the feature when it is wanted, and without
    when not; the images agree to the film's own run-to-run differences (its float sums arrive
    in thread order: two renders of one setting differ by up to 1.4e-6 relative, measured on
    the steam cup), so 1e-5 relative."""
    from test_pmvolpath import scene_emitters

    import pm_medium

    scene = pm_medium.load_dict(scene_emitters(blobs(77, 2000), {"type": integrator}))
    images, flags = {}, {}
    for choice in ("0", "1"):
        monkeypatch.setenv(_gather.ENV, choice)
        images[choice], kernels = traced(lambda: np.asarray(mi.render(scene, spp=4, seed=5), np.float64))
        flags[choice] = _gather.FEATURE in max(kernels)[1]  # the path kernel: the most operations
    assert flags == {"0": False, "1": True}
    assert np.isfinite(images["1"]).all() and images["0"].max() > 0
    np.testing.assert_allclose(images["1"], images["0"], rtol=1e-5, atol=1e-7)


def test_direct_knn_and_nearest_the_same_with_hardware_gathers(monkeypatch):
    """Direct calls wide enough to be reordered evaluate their walk inside: with the feature
    on and off they answer alike, bit for bit, and only 'on' compiles it into the walk."""
    from pm_medium.geometry import SORT_MIN_WIDTH

    pmap = ParticleMap(blobs(9, 3000).astype(np.float32))
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.5, 0.5, (SORT_MIN_WIDTH + 5, 3)).astype(np.float32)
    out, flags = {}, {}
    for choice in ("0", "1"):
        monkeypatch.setenv(_gather.ENV, choice)

        def run():
            dn, dk = pmap.knn(pts, 6)
            idx, dist = pmap.nearest(pts[:500], 4)
            return np.asarray(dn).copy(), np.asarray(dk).copy(), idx, dist

        out[choice], kernels = traced(run)
        flags[choice] = sum(_gather.FEATURE in ir for _, ir in kernels)
    assert flags["0"] == 0 and flags["1"] >= 2  # the knn walk and the nearest walk
    for a, b in zip(out["0"], out["1"]):
        np.testing.assert_array_equal(a, b)


def test_threads_entering_at_once_keep_the_target_whole():
    """Mitsuba instantiates an XML scene's plugins in parallel threads, so two particlemap media
    enter ``hardware_gathers`` at once. The target is process-wide: without a lock one thread's
    restore took the feature away from another inside its context, and drjit-core freed the CPU
    name another thread was reading (``cpu.decode()`` raised UnicodeDecodeError on its garbage,
    in one full run of the suite). Each thread must see the feature for as long as it is inside,
    and the target must come back as it was."""
    api = _gather._target()
    before = api.get()
    errors = []

    def enter():
        try:
            for _ in range(200):
                with _gather.hardware_gathers(force=True) as on:
                    for _ in range(3):
                        cpu, features, _ = api.get()
                        if not on or cpu != before[0] or _gather.FEATURE.encode() not in features.split(b","):
                            errors.append((on, cpu, features[-40:]))
        except Exception as e:  # noqa: BLE001 (any failure in a thread is the test's)
            errors.append(repr(e))

    threads = [threading.Thread(target=enter) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]
    assert api.get() == before
