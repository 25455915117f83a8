"""Tests for pm_medium.density (the bound grid, the candidate tables, ``ParticleDensity``'s exact
and thinned lookups), reached through the ``particlemap`` medium, against references we did not
write.

* Eq. 4: ``scipy.spatial.cKDTree`` kNN distances in float64 (``helpers.eq4_reference``), for the
  default, ``nogrid`` and ``naive`` lookups, with and without ``to_world``; outside the padded box,
  eq. 4 itself must be below ``EPS``.
* Candidate tables: the tree walk's float32 answer, bit for bit, under a symbolic call (as inside
  a renderer's kernel), and eq. 4 from cKDTree.
* Majorant and per-cell upper bounds: the cKDTree eq. 4 at 200k points and at every particle.
* Thinned lookups: the exact lookups' mean over many points (unbiased), within [0, max_bound],
  deciding by the caller's random numbers when given them.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from pm_medium.density import EPS

from helpers import P3, T4, blobs, box_bounds, box_points, eq4_reference, medium

pytestmark = pytest.mark.usefixtures("registered")

ROUND = 1e-6  # float32 rounding allowance on rho in [0, 1] (measured: <= 1.3e-7)


def to_world_matrix(t):
    return np.array(t.matrix, np.float64).reshape(4, 4)


def inside(pts, bbox):
    """The rows of ``pts`` inside ``bbox`` (its faces included)."""
    lo, hi = np.asarray(bbox.min), np.asarray(bbox.max)
    return pts[np.all((pts >= lo) & (pts <= hi), axis=1)]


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
        t = T4().translate([0.3, -0.2, 0.1]).rotate([0, 1, 0], 30).scale(1.5)
        kw["to_world"] = t
        m4 = to_world_matrix(t)
        world = (gas.astype(np.float64) @ m4[:3, :3].T + m4[:3, 3]).astype(np.float32)
    meds = {
        "grid": medium(gas, **kw),
        "nogrid": medium(gas, lookup="nogrid", **kw),
        "naive": medium(gas, lookup="naive", **kw),
    }
    bbox = meds["grid"].density.bbox
    # Uniform over the box, all particles (where rho peaks), and points close to particles.
    pts = np.concatenate([box_points(rng, bbox, 20000), world, world + rng.normal(0.0, 0.02, world.shape)]).astype(
        np.float32
    )
    pts = inside(pts, bbox)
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
    lo, hi = box_bounds(med.density.bbox)
    rng = np.random.default_rng(7)
    u = rng.normal(size=(4000, 3))
    shell = 0.5 * (lo + hi) + u / np.abs(u).max(1, keepdims=True) * (0.5 * (hi - lo) + 1e-3)
    ref = eq4_reference(gas, shell, med.density.neighbors, med.density.k2, med.density.w1)
    assert ref.max() < EPS
    assert np.all(med.density.eval_numpy(shell) == 0.0)


# -- 2. candidate tables (the lookups traced into renders) -----------------------------------------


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
    pts = np.concatenate(
        [box_points(rng, density.bbox, 3 * m), world, centres, corners, world + rng.normal(0.0, 0.02, world.shape)]
    ).astype(np.float32)
    return inside(pts, density.bbox)


@pytest.mark.parametrize(
    "k, cand, n", [(8, 8, 1500), (8, 48, 1500), (8, 63, 1500), (1, 12, 1500), (20, 20, 1500), (8, 48, 20)]
)
def test_table_lookups_equal_tree_walks(k, cand, n):
    """With tables the lookup must give the tree walk's float32 answer exactly, and eq. 4 (from
    cKDTree) within EPS; both the certified and the fall-back path must have run."""
    check_tables_equal_tree_walks(k, cand, n)


def test_tables_built_in_chunks_equal_tree_walks(monkeypatch):
    """The tables' rows are built on the device a chunk of cells at a time (65536 by default,
    more than these gases have): in chunks of 97 cells, the last one partial, lookups must still
    give the tree walk's answers."""
    from pm_medium.density.candidates import CandidateTable

    rows = CandidateTable._rows
    monkeypatch.setattr(CandidateTable, "_rows", staticmethod(lambda *args: rows(*args, chunk=97)))
    check_tables_equal_tree_walks(8, 48, 1500)


@pytest.mark.parametrize("k, cand", [(8, 48), (20, 20)])
def test_tables_from_wide_keys_equal_tree_walks(monkeypatch, k, cand):
    """Maps of ``CompactKeys.limit`` particles or more build their tables from exact 64-bit keys
    (``WideKeys``); the test gases are smaller, so that path is forced here."""
    from pm_medium.density import candidates
    from pm_medium.kdtree import WideKeys

    monkeypatch.setattr(candidates, "key_codec", lambda pmap, reach: WideKeys)
    check_tables_equal_tree_walks(k, cand, 1500)


def test_table_keys_take_the_fewest_index_bits():
    """The table walk's compact keys hold the fewest index bits the map needs (its indices and
    the all-ones "no particle" code: n < 2^bits - 1), 17 at least and 20 at most, so that maps
    below 2^17 - 1 particles keep every exponent (no floor); larger maps take exact 64-bit keys."""
    from types import SimpleNamespace

    from pm_medium.density.candidates import index_bits, key_codec
    from pm_medium.kdtree import WideKeys

    sizes = (1, 2**17 - 2, 2**17 - 1, 2**18 - 2, 2**18 - 1, 2**19 - 2, 2**19 - 1, 2**20 - 2)
    assert [index_bits(n) for n in sizes] == [17, 17, 18, 18, 19, 19, 20, 20]
    for n in sizes:
        codec = key_codec(SimpleNamespace(n=n), 0.3)
        assert codec.bits == index_bits(n) and n < codec.limit
        assert (codec.floor == 0.0) == (codec.bits == 17)
    assert key_codec(SimpleNamespace(n=2**20 - 1), 0.3) is WideKeys


@pytest.mark.parametrize("bits", [20, 22])
def test_tables_from_other_compact_keys_equal_tree_walks(monkeypatch, bits):
    """Tables from ``CompactKeys`` of other index widths than the test gases' 17 bits (which keep
    every exponent: no floor): 20, the 1M plume's, leave four (a floor at 0.55% of the widest
    reach); 22 leave two (a floor at 42%), so the keys of a row's nearest candidates share the
    lowest code and order by index alone, and the lookups' early exit must not read them as
    sorted (without the floor in its bound, 3.8% of these lookups differed at 22 bits)."""
    from pm_medium.density import candidates
    from pm_medium.kdtree import CompactKeys

    monkeypatch.setattr(candidates, "key_codec", lambda pmap, reach: CompactKeys(reach * reach, bits))
    check_tables_equal_tree_walks(8, 48, 1500)


def test_tables_with_two_bases_equal_tree_walks(monkeypatch):
    """Rows whose candidates' Morton ranks lie in two runs store offsets from two bases; the
    test gases are too small for runs 2^15 apart, so the span each base covers is cut to 60:
    most rows then need the second base and some none fits (they keep no table)."""
    from pm_medium.density import candidates

    monkeypatch.setattr(candidates, "SPAN", 60)
    tab = check_tables_equal_tree_walks(8, 48, 1500)
    rows = np.asarray(tab.table._table).reshape(tab.table.cells, -1)
    offs = np.concatenate([rows & 0xFFFF, rows >> 16], axis=1)
    second = (offs >= candidates.SEGMENT) & (offs != candidates.SENTINEL)
    assert second.any(axis=1).mean() > 0.3 and (~second).any()  # both bases are read
    assert np.all((offs[second] & 0x7FFF) < 60) and np.all(offs[offs < candidates.SEGMENT] < 60)
    assert tab.table.dropped > 0  # and rows that need a third run are left to the tree walk


def check_tables_equal_tree_walks(k, cand, n):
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
    return tab


@pytest.mark.parametrize("cand", [0, 48])
def test_compact_tree_answers_as_the_fast_one(cand):
    """The compact tree (quantised subtree boxes) changes which subtrees a walk enters, never
    what it finds: the bound grid's cells, the tables and eq. 4 at every point are the fast
    tree's, bit for bit, with tables and without; and it holds about 0.56x the memory (16 bytes
    per node and the anchors' grids against 64 per internal node)."""
    world = blobs(77, 3000)
    fast = medium(world, candidates=cand).density
    small = medium(world, candidates=cand, tree="compact").density
    assert small.pmap.layout == "compact" and small.pmap.nbytes < 0.6 * fast.pmap.nbytes
    np.testing.assert_array_equal(small.grid.words_np, fast.grid.words_np)
    assert small.table_bytes == fast.table_bytes and small.candidates == fast.candidates
    if cand:
        assert fast.table_cells > 0
        np.testing.assert_array_equal(np.asarray(small.table._table), np.asarray(fast.table._table))
    rng = np.random.default_rng(cand)
    lo, hi = world.min(0) - 0.1, world.max(0) + 0.1
    pts = np.concatenate([lo + rng.random((4000, 3)) * (hi - lo), world[:2000] + rng.normal(0, 0.01, (2000, 3))])
    pts = pts.astype(np.float32)
    np.testing.assert_array_equal(traced_eval(small, pts), traced_eval(fast, pts))
    np.testing.assert_array_equal(np.asarray(small.eval(P3(pts))), np.asarray(fast.eval(P3(pts))))


def test_candidates_default_and_memory(gas):
    d = medium(gas).density
    # 16-bit offsets per candidate; this gas's cells all fit (none left without a table).
    assert d.candidates == 48 and d.table_bytes >= d.table_cells * 48 * 2 and d.table.dropped == 0
    assert medium(gas, neighbors=50, candidates=50).density.candidates == 50  # at least neighbors
    assert medium(gas, neighbors=64).density.candidates == 0  # tables hold at most 63


def certified_rate(density, rng, m=20000):
    """Share of uniform lookups in cells with a table that the tables certify (their own verdict)."""
    cells = np.nonzero(density.table.slot_np != 0xFFFFFFFF)[0]
    cells = cells[rng.integers(0, len(cells), m)]
    pts = density.grid.centres(cells) + (rng.random((m, 3)) - 0.5) * 0.999 * density.grid.cell
    q = P3(pts.astype(np.float32))
    idx, inside = density.grid.cell_index(q)
    radius = density.grid.search_radius(idx)
    has = inside & (radius > 0)
    ok = np.asarray(density.table.knn(q, idx, radius, has)[0])
    return ok.sum() / max(1, np.asarray(has).sum())


@pytest.mark.parametrize(
    "neighbors, n, res, built", [(8, 1500, None, True), (50, 1500, None, False), (8, 30000, 12, False)]
)
def test_default_tables_only_where_they_certify(neighbors, n, res, built):
    """The default builds tables only where a sample says they certify >= TABLE_MIN_SHARE of
    lookups. Checked against the tables' own verdicts on 20000 fresh uniform lookups, with the
    tables forced (an explicit ``candidates``): the rule must agree with what they would do.
    Cases: the test gas (measured 0.96-0.99 certified), K = k (the certificate needs K > k), and
    30000 particles in 12 coarse cells (dense gas in coarse cells)."""
    from pm_medium.density.candidates import TABLE_MIN_SHARE

    world = blobs(1234, n)
    extra = {} if res is None else {"majorant_resolution": res}
    default = medium(world, neighbors=neighbors, **extra).density
    forced = medium(world, neighbors=neighbors, candidates=max(48, neighbors), **extra).density
    rate = certified_rate(forced, np.random.default_rng(5))
    assert (default.table is not None) == built
    # The sample (512 cells x 8 points) and this measurement differ by noise; a margin of 0.1
    # keeps the verdict away from the threshold in both directions.
    assert rate >= TABLE_MIN_SHARE + 0.1 if built else rate <= TABLE_MIN_SHARE - 0.1, rate


# -- 3. majorant and thinning ----------------------------------------------------------------------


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


def dense_words(monkeypatch):
    """A list that receives, at every bound-grid build, its cells' words as built (flat, x
    fastest; without tables the grid then stores them in bricks)."""
    from pm_medium.density.bound_grid import BoundGrid

    seen, finish = [], BoundGrid._finish

    def spy(self, *args):
        words, upper = finish(self, *args)
        seen.append(np.array(words, dtype=np.uint32, copy=True))
        return words, upper

    monkeypatch.setattr(BoundGrid, "_finish", spy)
    return seen


def decode_words(grid, words):
    """(dn_lo, dk_lo, searches) of words in numpy float64: the codes times the quantum."""
    from pm_medium.density.bound_grid import CODE_BITS, NO_SEARCH, QMAX, START_SHIFT

    w = np.asarray(words, np.uint64)
    return (w & QMAX) * grid._q, ((w >> CODE_BITS) & QMAX) * grid._q, (w >> START_SHIFT) != NO_SEARCH


@pytest.mark.parametrize("k2", [20.0, 27.0, 30.0, 41.0, 60.0, 77.0, 100.0])
def test_cells_far_from_gas_search_nothing(monkeypatch, k2):
    """Cells with no particle within R + h of their centre (cKDTree) are skipped by lookups
    (search radius 0) and bound eq. 4 by eps as built: both need the centre's "none found"
    distance to read as the top code, which a float division can round one below for some R.
    Stored in bricks, such a cell's bound is its brick's largest, still below 2 eps."""
    from scipy.spatial import cKDTree

    seen = dense_words(monkeypatch)
    gas = blobs(7, 1500, k=3, sigma=0.04)
    grid = medium(gas, neighbors=8, k2=k2).density.grid
    centres = grid.centres(np.arange(grid.size)).astype(np.float64)
    d, _ = cKDTree(gas.astype(np.float64)).query(centres, k=1)
    far = d > (grid.radius + grid.half_diagonal) * (1 + 1e-4) + 1e-6
    assert far.sum() > 0.2 * grid.size  # the test gas leaves a good part of its box empty
    assert np.all(grid.search_np[far] == 0.0)
    dn_lo, dk_lo, _ = decode_words(grid, seen[-1])
    np.testing.assert_allclose(dn_lo[far], grid._q * 511, rtol=1e-6)  # the top code ...
    np.testing.assert_allclose(dk_lo[far], grid._q * 511, rtol=1e-6)  # ... for both distances
    upper = grid.upper_np[far]
    assert np.all(upper >= EPS * (1 - 2e-5)) and np.all(upper <= 2 * EPS * (1 + 2e-5))


@pytest.mark.parametrize("k2, res", [(15.0, 40), (30.0, 64), (60.0, 33)])
def test_queried_cells_are_those_near_the_gas(k2, res):
    """The cells the build queries or puts in the far halo (``split_cells``), two disjoint
    sets, hold every cell with a particle within R + h of its centre (cKDTree): the others are
    given "none found" unqueried. And only cells
    with one within R + h + 2 h, the most by which the distance to the nearest occupied cell's
    box understates the distance to its particle (a box dilation by R + h kept cells up to
    sqrt(3) (R + h) away; gaps half a cell short, up to R + h + 3 h), and some beyond R + 1.5 h:
    the rule is no tighter than that."""
    from scipy.spatial import cKDTree

    gas = blobs(7, 1500, k=3, sigma=0.04)
    dens = medium(gas, neighbors=8, k2=k2, majorant_resolution=res).density
    grid = dens.grid
    reach = grid.query_reach
    assert reach >= grid.radius + grid.half_diagonal
    queried, halo, _ = grid.split_cells(dens.pmap)
    np.testing.assert_array_equal(queried, grid.queried_cells(dens.pmap))
    assert len(np.intersect1d(queried, halo)) == 0
    keep = np.zeros(grid.size, bool)
    keep[queried] = keep[halo] = True
    centres = grid.centres(np.arange(grid.size)).astype(np.float64)
    d, _ = cKDTree(dens.pmap.positions_numpy().astype(np.float64)).query(centres, k=1)
    near = d < reach
    assert 0.1 * grid.size < near.sum() < 0.9 * grid.size  # the gas leaves part of its box empty
    assert np.all(keep[near])
    slack = grid._slack() + 1e-6  # float32 rounding of cells and centres
    assert np.all(d[keep] <= reach + 2.0 * grid.half_diagonal + slack)
    assert (d[keep] > reach + 1.5 * grid.half_diagonal).any()


@pytest.mark.parametrize("k, k2, res", [(8, 30.0, 64), (3, 60.0, 45), (20, 13.0, 40)])
def test_the_far_halo_bounds_eq4_without_a_query(monkeypatch, k, k2, res):
    """Far halo cells (``split_cells``: no kNN at their centres) exist on a gas with empty
    space, and their words hold lower ends only: both codes at most the centre's nearest
    distance by cKDTree, so U bounds eq. 4 (float64, cKDTree) at random points of those cells,
    and at most ``HALO_BOUND`` (up to the codes' quantum); lookups there search R, so the
    medium's density equals the reference lookup's (``lookup`` "nogrid") at those points.
    Against the grid without a halo (``HALO_BOUND`` = 0): the same cells search (those whose
    query may skip them stay queried), the other cells' words are the same, and the sum of the
    bounds rises by less than ``HALO_SHARE``, the budget (measured: 0.21-0.42%)."""
    from scipy.spatial import cKDTree

    from pm_medium.density import bound_grid as bg

    seen = dense_words(monkeypatch)
    gas = blobs(5, 1200, k=3, sigma=0.05)
    kw = dict(neighbors=k, k2=k2, majorant_resolution=res)
    med = medium(gas, **kw)
    grid = med.density.grid
    _, halo, lo = grid.split_cells(med.density.pmap)
    assert len(halo) > 0.01 * grid.size
    d, _ = cKDTree(gas.astype(np.float64)).query(grid.centres(halo).astype(np.float64), k=1)
    assert np.all(lo <= d)
    dn_lo, dk_lo, searches = decode_words(grid, seen[-1])
    assert np.all(dn_lo[halo] <= d) and np.all(dk_lo[halo] <= d)
    assert np.all(grid.search_np[halo] == np.float32(grid.radius))
    upper = grid.upper_np[halo]
    assert upper.max() <= bg.HALO_BOUND * np.exp(k2 * grid._q) * (1 + 1e-4)
    rng = np.random.default_rng(4)
    pick = rng.choice(halo, 20000)
    pts = (grid.centres(pick) + (rng.random((len(pick), 3)) - 0.5) * grid.cell).astype(np.float32)
    rho = eq4_reference(gas, pts, k, k2, 0.5)
    assert np.all(rho <= grid.upper_np[pick].astype(np.float64)), (rho - grid.upper_np[pick]).max()
    got = med.density.eval_numpy(pts)
    want = medium(gas, lookup="nogrid", **kw).density.eval_numpy(pts)
    np.testing.assert_array_equal(got, want)
    monkeypatch.setattr(bg, "HALO_BOUND", 0.0)
    plain = medium(gas, **kw).density.grid
    assert len(plain.split_cells(med.density.pmap)[1]) == 0
    np.testing.assert_array_equal(plain.search_np > 0, searches)
    others = np.ones(grid.size, bool)
    others[halo] = False
    np.testing.assert_array_equal(seen[0][others], seen[-1][others])  # med's, plain's
    with_halo, without = (float(g.upper_np[searches].astype(np.float64).sum()) for g in (grid, plain))
    assert without < with_halo < without * (1.0 + bg.HALO_SHARE), with_halo / without - 1.0


def test_grids_with_no_one_or_many_halo_cells_share_their_kernels(monkeypatch):
    """A frame's bound grid compiles nothing new whatever its far halo holds (none, one cell,
    thousands): the halo's arrays are at least two wide, since Dr.Jit compiles width-1 arrays
    as broadcasts (a review at stop 49 found 3 kernels more for a halo of none or one cell). The
    kernels' hashes compared, as in test_inplace_updates_reuse_kernels. Each grid still bounds
    eq. 4 at its halo cells' centres (cKDTree)."""
    from scipy.spatial import cKDTree

    from pm_medium.density import bound_grid as bg
    from pm_medium.kdtree import ParticleMap

    gas = blobs(1, 3000)
    pmap = ParticleMap(gas)
    split = bg.BoundGrid.split_cells

    def one_cell(self, pm):
        q, h, lo = split(self, pm)
        return np.sort(np.concatenate([q, h[1:]])), h[:1], lo[:1]

    def build(halo):
        monkeypatch.setattr(bg, "HALO_BOUND", 0.0 if halo == "none" else 1e-2)
        monkeypatch.setattr(bg.BoundGrid, "split_cells", one_cell if halo == "one" else split)
        old = dr.flag(dr.JitFlag.KernelHistory)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            dr.kernel_history()  # clear
            grid = bg.BoundGrid(pmap, 8, 30.0, 0.5, 64)
            dr.sync_thread()
            hashes = frozenset(str(k["hash"]) for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT)
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, old)
        halo_cells = grid.split_cells(pmap)[1] if halo != "one" else split(grid, pmap)[1][:1]
        return grid, hashes, halo_cells

    build("many")  # compile
    seen = {}
    for halo in ("many", "none", "one", "many"):
        grid, hashes, cells = build(halo)
        assert (len(cells) > 1000) if halo == "many" else (len(cells) == (halo == "one"))
        seen.setdefault(halo, hashes)
        if len(cells):
            d, _ = cKDTree(gas.astype(np.float64)).query(grid.centres(cells).astype(np.float64), k=8)
            rho = 0.5 * np.exp(-30.0 * d[:, 0]) + 0.5 * np.exp(-30.0 * d[:, -1])  # eq. 4, w1 = 0.5
            assert np.all(rho <= grid.upper_np[cells])
    assert seen["none"] == seen["many"] and seen["one"] == seen["many"], [len(h ^ seen["many"]) for h in seen.values()]


def test_bricks_hold_every_searching_cell(monkeypatch):
    """The bricked grid answers as the dense one it was built from: the same word in every
    cell where lookups search; elsewhere no search, and codes no larger than the cell's own
    (a bound at least as high). It stores exactly the 4^3 bricks holding a searching cell
    (counted here from the dense words), fewer than all on a gas with empty space. With tables
    the grid stays dense."""
    seen = dense_words(monkeypatch)
    gas = blobs(7, 1500, k=3, sigma=0.04)
    grid = medium(gas, neighbors=8, k2=30.0, majorant_resolution=45, candidates=0).density.grid
    assert grid.bricks is not None  # no tables: in bricks
    dense, got = seen[-1], grid.words_np
    dn, dk, searches = decode_words(grid, dense)
    gdn, gdk, gsearches = decode_words(grid, got)
    np.testing.assert_array_equal(got[searches], dense[searches])
    assert not gsearches[~searches].any()
    assert np.all(gdn <= dn) and np.all(gdk <= dk)
    rx, ry, rz = (int(v) for v in grid.res)
    i = np.arange(grid.size)
    brick = ((i // (rx * ry)) // 4 * 1000 + (i // rx) % ry // 4) * 1000 + (i % rx) // 4
    stored = len(np.unique(brick[searches]))
    assert 0 < stored < len(np.unique(brick))
    assert grid.bricks == stored
    assert grid.nbytes == 4 * (len(np.unique(brick)) + 64 * stored)
    dense_grid = medium(gas, neighbors=8, k2=30.0, majorant_resolution=45, candidates=48).density
    assert dense_grid.table is not None and dense_grid.grid.bricks is None
    np.testing.assert_array_equal(dense_grid.grid.words_np, seen[-1])
    assert dense_grid.grid.nbytes == 4 * grid.size


def test_tracking_bounds_do_not_depend_on_the_storage():
    """The bounds the trackers' majorant grids are pooled from are the same, bit for bit, with
    tables (dense words) and without (bricks): U where lookups search, and elsewhere one floor,
    which is at least eq. 4 there by cKDTree (float64; what the reference lookup modes find
    there; grid lookups return 0). So images do not change with the tables."""
    from scipy.spatial import cKDTree

    gas = blobs(7, 1500, k=3, sigma=0.04)
    dense = medium(gas, neighbors=8, k2=30.0, majorant_resolution=45, candidates=48).density.grid
    bricked = medium(gas, neighbors=8, k2=30.0, majorant_resolution=45, candidates=0).density.grid
    assert dense.bricks is None and bricked.bricks is not None
    got = dense.tracking_upper_np
    np.testing.assert_array_equal(got, bricked.tracking_upper_np)
    searches = dense.search_np > 0
    assert 0 < searches.sum() < dense.size
    np.testing.assert_array_equal(got[searches], dense.upper_np[searches])
    floor = got[~searches]
    assert np.all(floor == floor[0]) and floor[0] >= dense.upper_np[~searches].max()
    cells = np.nonzero(~searches)[0]
    rng = np.random.default_rng(3)
    pick = rng.choice(cells, 20000)
    pts = dense.centres(pick) + (rng.random((len(pick), 3)) - 0.5) * dense.cell
    d, _ = cKDTree(gas.astype(np.float64)).query(pts, k=8)
    rho = 0.5 * np.exp(-30.0 * d[:, 0]) + 0.5 * np.exp(-30.0 * d[:, -1])  # eq. 4, w1 = 0.5
    assert rho.max() <= floor[0], (rho.max(), floor[0])


@pytest.mark.parametrize("k, k2", [(8, 30.0), (3, 60.0), (20, 13.0)])
def test_cell_codes_bracket_the_centres_distances(monkeypatch, k, k2):
    """Each cell's 9-bit codes Q (built on the device in float32) bracket the distances from its
    centre to the nearest and the k-th particle by cKDTree: Q q <= d < (Q + 1) q, as lookups
    decode them, and "none within R + h" reads as the top code. Tolerance: 2e-6 world units,
    float32 rounding of centres and distances near 1 (a code one off errs by q, 100x more).
    The words as built: stored in bricks, they stay so where lookups search
    (test_bricks_hold_every_searching_cell). The far halo's cells hold lower ends only
    (test_the_far_halo_bounds_eq4_without_a_query)."""
    from scipy.spatial import cKDTree

    from pm_medium.density.bound_grid import QMAX

    seen = dense_words(monkeypatch)
    gas = blobs(5, 1200, k=3, sigma=0.05)
    dens = medium(gas, neighbors=k, k2=k2).density
    grid = dens.grid
    exact = np.ones(grid.size, bool)
    exact[grid.split_cells(dens.pmap)[1]] = False
    assert (~exact).sum() > 0.01 * grid.size
    centres = grid.centres(np.arange(grid.size)).astype(np.float64)
    d, _ = cKDTree(gas.astype(np.float64)).query(centres, k=k)
    d = d.reshape(len(centres), -1)
    dn_lo, dk_lo, _ = decode_words(grid, seen[-1])
    dk_hi = np.minimum(dk_lo / grid._q + 1.0, QMAX) * grid._q
    q, far, tol = grid._q, grid._q * QMAX, 2e-6
    assert q * k2 < 0.05  # fine codes: a one-off code would exceed tol many times over
    for lo, true in ((dn_lo, d[:, 0]), (dk_lo, d[:, -1])):
        inner = exact & (true < far - tol)
        assert inner.sum() > 0.1 * grid.size and (~inner).sum() > 0.1 * grid.size
        assert np.all(lo[inner] <= true[inner] + tol)
        assert np.all(true[inner] < lo[inner] + q + tol)
        assert np.all(lo[exact & (true > far + tol)] >= far * (1 - 1e-6))  # the top code
    inner = exact & (d[:, -1] < far - q - tol)
    assert np.all(d[inner, -1] < dk_hi[inner] + tol)


def bound_test_points(gas, med, k, k2, w1, seed):
    """Points for the bound tests: 100k uniform in the medium's box, the particles and the
    particles jittered by 0.03 (those inside the box), with eq. 4 there by cKDTree (float64) and
    by the medium's lookup: (pts float32 (M, 3), ref, got)."""
    rng = np.random.default_rng(seed)
    pts = np.concatenate(
        [box_points(rng, med.density.bbox, 100_000), gas, gas + rng.normal(0.0, 0.03, gas.shape)]
    ).astype(np.float32)
    lo_b, hi_b = np.asarray(med.density.bbox.min), np.asarray(med.density.bbox.max)
    pts = pts[np.all((pts >= lo_b) & (pts <= hi_b), axis=1)]
    return pts, eq4_reference(gas, pts, k, k2, w1), med.density.eval_numpy(pts).astype(np.float64)


@pytest.mark.parametrize(
    "k, k2, w1, lookup",
    [(8, 30.0, 0.5, "thinned"), (3, 60.0, 0.2, "thinned"), (1, 30.0, 0.5, "thinned"), (8, 30.0, 0.5, "naive")],
)
def test_point_bounds_bracket_density(gas, k, k2, w1, lookup):
    """The bound grid's bounds at a point (the local-majorant tracker's): upper >= eq. 4 from
    cKDTree and >= the lookup, lower <= the lookup, upper <= the cell's bound; and tighter than the
    cell's bound on average (what makes them worth their arithmetic at each tentative collision)."""
    med = medium(gas, neighbors=k, k2=k2, w1=w1, lookup=lookup)
    pts, ref, got = bound_test_points(gas, med, k, k2, w1, seed=12)
    lower, upper = (np.asarray(v, np.float64) for v in med.bound_grid.point_bounds(P3(pts)))
    cell = np.asarray(med.density.upper_bound(P3(pts)), np.float64)
    assert np.all(upper >= ref * (1 - ROUND)) and np.all(upper >= got * (1 - ROUND))
    assert np.all(lower <= got), (lower - got).max()
    assert np.all(upper <= cell * (1 + 2e-5))  # point_bounds adds 1e-5 of float32 slack
    busy = cell > 0.05
    assert upper[busy].mean() < 0.9 * cell[busy].mean()
    assert lower[busy].mean() > 0.2 * got[busy].mean()  # a lower bound that is not just 0


@pytest.mark.parametrize(
    "k, k2, w1, candidates", [(8, 30.0, 0.5, None), (8, 30.0, 0.5, 0), (3, 60.0, 0.2, 0), (1, 30.0, 0.5, None)]
)
def test_stencil_bounds_bracket_density(gas, k, k2, w1, candidates):
    """The bounds from the 8 cell centres around a point (what the tracker refines a lookup's
    bounds with): upper >= eq. 4 from cKDTree and >= the lookup, lower <= the lookup, both at
    least as tight as ``point_bounds`` (the point's own centre is one of the 8), and on average
    tighter: the gap between them at busy points at most 0.95 of point_bounds' (measured 0.73-0.77
    here; a stencil of the own centre alone gives 1.0). With ``candidates`` 0 the grid is in
    bricks, whose skipped bricks hold only their smallest codes."""
    med = medium(gas, neighbors=k, k2=k2, w1=w1, **({} if candidates is None else {"candidates": candidates}))
    grid = med.bound_grid
    assert (grid.bricks is not None) == (candidates == 0)
    pts, ref, got = bound_test_points(gas, med, k, k2, w1, seed=13)
    lower, upper = (np.asarray(v, np.float64) for v in grid.stencil_bounds(P3(pts)))
    lo1, up1 = (np.asarray(v, np.float64) for v in grid.point_bounds(P3(pts)))
    assert np.all(upper >= ref * (1 - ROUND)) and np.all(upper >= got * (1 - ROUND))
    assert np.all(lower <= got), (lower - got).max()
    assert np.all(upper <= up1 * (1 + 1e-5)) and np.all(lower >= lo1 * (1 - 1e-5) - 1e-7)
    busy = up1 > 0.05 * up1.max()
    gap = (np.minimum(upper, up1) - np.maximum(lower, lo1))[busy].mean() / (up1 - lo1)[busy].mean()
    assert gap < 0.95, gap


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
    np.testing.assert_array_equal(np.asarray(ref.sigma_t(p, thinned=True, sample=ones)), np.asarray(ref.sigma_t(p)))
