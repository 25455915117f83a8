"""Tests for pm_medium.kdtree: the numpy build (``build``), the Dr.Jit build (``build_jit``) and
``ParticleMap``'s queries (``queries``), against references we did not write.

* Tree structure: walked with numpy over the heap layout (children of i are 2i+1, 2i+2).
* The Dr.Jit build: the numpy build, node for node.
* kNN and ``nearest``: ``scipy.spatial.cKDTree.query`` in float64 on the same float32 points.
* Cylinder counts: a brute-force numpy count in float64.

Every query runs three ways: a direct call, a call under ``dr.switch`` (a symbolic call, which is
how volpath reaches a medium), and a call from inside a symbolic ``dr.while_loop`` body.

Float32 vs float64: results must agree to float32 rounding. Where a reference value lies within
rounding of a strict threshold (``max_radius``, the cylinder's radius, ``t_min``/``t_max``) the
outcome is legitimately ambiguous; such lanes / particles are identified from the float64
reference with an explicit error bound and only those are allowed either way. Everywhere else the
comparison is exact (counts) or to ``RTOL`` (distances).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pm_medium.geometry import box_dist2, fmax, fmin
from pm_medium.kdtree import LAYOUTS, MAX_K, ParticleMap, build_heap_kdtree, build_heap_kdtree_jit

from helpers import P3, V3, scatter_around

RTOL = 2e-6  # float32 distance: a handful of correctly rounded ops, each <= 6e-8 relative
ATOL = 1e-7
BAND = 1e-5  # relative band around a strict threshold inside which float32 may decide either way

# -- data ------------------------------------------------------------------------------------------

N_MAIN = 1000  # one N for all main sets: the kernels (N is a literal in them) are shared


def uniform(rng, n=N_MAIN):
    return rng.random((n, 3)).astype(np.float32)


def clustered(rng, n=N_MAIN, blobs=4, sigma=0.01):
    return scatter_around(rng, rng.random((blobs, 3)), n, sigma).astype(np.float32)


def filament(rng, n=N_MAIN):
    t = rng.random(n)
    curve = np.stack([0.5 + 0.4 * np.cos(6 * t), 0.5 + 0.4 * np.sin(6 * t), t], axis=1)
    return (curve + rng.normal(0.0, 1e-4, (n, 3))).astype(np.float32)


def plane(rng, n=N_MAIN):
    p = rng.random((n, 3)).astype(np.float32)
    p[:, 2] = 0.0
    return p


def line_axis(rng, n=N_MAIN):
    p = np.empty((n, 3), np.float32)
    p[:, 0] = rng.random(n)
    p[:, 1] = 0.5
    p[:, 2] = -0.25
    return p


def line_diag(rng, n=N_MAIN):
    t = rng.random(n).astype(np.float32)
    return np.stack([t, t, t], axis=1)


def repeated(rng, copies, distinct=20):
    """(base, p): ``distinct`` random points, and ``copies`` copies of each in random order."""
    base = rng.random((distinct, 3)).astype(np.float32)
    p = np.repeat(base, copies, axis=0)
    return base, p[rng.permutation(len(p))]


def duplicates(rng, n=N_MAIN):
    return repeated(rng, n // 20)[1]


DATASETS = {f.__name__: f for f in (uniform, clustered, filament, plane, line_axis, line_diag, duplicates)}


def make_queries(rng, pts, m_box=300, m_near=100, m_exact=100, m_far=100):
    """Queries inside the (grown) box, near and exactly at particles, and 1e3 outside."""
    lo, hi = pts.min(0).astype(np.float64), pts.max(0).astype(np.float64)
    ext = np.maximum(hi - lo, 1e-3)
    box = lo - 0.1 * ext + rng.random((m_box, 3)) * 1.2 * ext
    near = pts[rng.integers(0, len(pts), m_near)] + rng.normal(0.0, 1e-3, (m_near, 3))
    exact = pts[rng.integers(0, len(pts), m_exact)]
    u = rng.normal(size=(m_far, 3))
    far = 0.5 * (lo + hi) + 1e3 * u / np.linalg.norm(u, axis=1, keepdims=True)
    return np.concatenate([box, near, exact, far]).astype(np.float32)


# -- Dr.Jit glue -----------------------------------------------------------------------------------


def knn_call(pm, q, k, r, mode):
    m = len(q)
    Q = P3(q)
    if mode == "direct":
        out = pm.knn(Q, k, r)
    elif mode == "switch":
        out = dr.switch(dr.zeros(mi.UInt32, m), [lambda q_: pm.knn(q_, k, r)], Q)
    elif mode == "loop":

        def body(i, a, b):
            a, b = pm.knn(Q, k, r)
            return i + 1, a, b

        _, *out = dr.while_loop(
            (dr.zeros(mi.UInt32, m), dr.zeros(mi.Float, m), dr.zeros(mi.Float, m)), lambda i, a, b: i < 1, body
        )
    else:
        raise AssertionError(mode)
    return tuple(np.asarray(x).astype(np.float64) for x in out)


def cyl_call(pm, o, d, tmin, tmax, radius, mode):
    m = len(o)
    Oq, Dq, T0, T1 = P3(o), V3(d), mi.Float(tmin.astype(np.float32)), mi.Float(tmax.astype(np.float32))
    if mode == "direct":
        out = pm.count_in_cylinder(Oq, Dq, T0, T1, radius)
    elif mode == "switch":
        out = dr.switch(
            dr.zeros(mi.UInt32, m),
            [lambda o_, d_, a_, b_: pm.count_in_cylinder(o_, d_, a_, b_, radius)],
            Oq,
            Dq,
            T0,
            T1,
        )
    elif mode == "loop":

        def body(i, c):
            return i + 1, pm.count_in_cylinder(Oq, Dq, T0, T1, radius)

        _, out = dr.while_loop((dr.zeros(mi.UInt32, m), dr.zeros(mi.UInt32, m)), lambda i, c: i < 1, body)
    else:
        raise AssertionError(mode)
    return np.asarray(out).astype(np.int64)


MODES = ("direct", "switch", "loop")

# -- references ------------------------------------------------------------------------------------


def ref_knn(pts, q, k, r=math.inf):
    """(d_nearest, d_kth, ambiguous_nearest, ambiguous_kth) from cKDTree in float64."""
    tree = cKDTree(pts.astype(np.float64))
    ks = sorted({1, k})
    qd = q.astype(np.float64)
    d, _ = tree.query(qd, k=ks, distance_upper_bound=r)
    d = d.reshape(len(q), len(ks))
    if math.isinf(r):
        amb = np.zeros(d.shape, bool)
    else:
        du, _ = tree.query(qd, k=ks)
        du = du.reshape(len(q), len(ks))
        amb = np.abs(du - r) <= BAND * r
    return d[:, 0], d[:, -1], amb[:, 0], amb[:, -1]


def assert_dist(got, exp, amb, what):
    keep = ~amb
    g, e = got[keep], exp[keep]
    fin = np.isfinite(e)
    bad = np.flatnonzero(np.isfinite(g) != fin)
    assert bad.size == 0, (
        f"{what}: finite/inf mismatch at {bad.size} lanes, e.g. got {g[bad[:5]]} expected {e[bad[:5]]}"
    )
    np.testing.assert_allclose(g[fin], e[fin], rtol=RTOL, atol=ATOL, err_msg=what)
    # an ambiguous lane may go either way, but if finite it must still be the right distance
    ga, ea = got[amb], exp[amb]
    both = np.isfinite(ga) & np.isfinite(ea)
    np.testing.assert_allclose(ga[both], ea[both], rtol=RTOL, atol=ATOL, err_msg=what)


def check_knn(pm, pts, q, k, r, modes=MODES):
    en, ek, an, ak = ref_knn(pts, q, k, r)
    results = {}
    for mode in modes:
        dn, dk = knn_call(pm, q, k, r, mode)
        assert dn.shape == dk.shape == (len(q),)
        assert_dist(dn, en, an, f"d_nearest k={k} r={r} mode={mode}")
        assert_dist(dk, ek, ak, f"d_kth k={k} r={r} mode={mode}")
        results[mode] = (dn, dk)
    # the call paths agree with each other exactly, ambiguous lanes included
    first = results[modes[0]]
    for mode in modes[1:]:
        np.testing.assert_array_equal(results[mode][0], first[0], err_msg=mode)
        np.testing.assert_array_equal(results[mode][1], first[1], err_msg=mode)
    return en, ek


def ref_cylinder(pts, o, d, tmin, tmax, radius):
    """(lower, upper) brute-force counts in float64; they differ only where a particle lies within
    float32 rounding of the cylinder's surface or of its end caps."""
    P = pts.astype(np.float64)[None, :, :]
    Ob = o.astype(np.float32).astype(np.float64)[:, None, :]
    Db = d.astype(np.float32).astype(np.float64)[:, None, :]
    t0 = tmin.astype(np.float32).astype(np.float64)[:, None]
    t1 = tmax.astype(np.float32).astype(np.float64)[:, None]
    v = P - Ob
    t = np.sum(v * Db, axis=2)
    perp = v - t[..., None] * Db
    dist2 = np.sum(perp * perp, axis=2)
    r2 = radius * radius
    inside = (t >= t0) & (t <= t1) & (dist2 < r2)
    # Error bound of the float32 evaluation (u = 2^-24; v = p - o is one correctly rounded op):
    # |dt| <= ~5u|v|, |d perp_i| <= ~8u|v|, |d dist2| <= ~2|perp| * 8u|v| * sqrt(3) + 3u r^2 with
    # |perp| ~ r, plus the rounding of r^2 to float32. Twice that is "within rounding".
    u = 2.0**-24
    vn = np.linalg.norm(v, axis=2)
    eps_t = 2 * 5 * u * vn
    eps_r2 = 2 * (28 * u * radius * vn + 4 * u * r2)
    amb = (np.abs(t - t0) <= eps_t) | (np.abs(t - t1) <= eps_t) | (np.abs(dist2 - r2) <= eps_r2)
    amb &= (t >= t0 - eps_t) & (t <= t1 + eps_t) & (dist2 < r2 + eps_r2)
    lower = np.sum(inside & ~amb, axis=1)
    upper = np.sum(inside | amb, axis=1)
    return lower, upper


def unit(v):
    v = np.asarray(v, np.float64)
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


def make_rays(rng, pts, m=400):
    """Rays through the particles (random, axis-aligned, with zero components, in-plane) plus
    rays that miss, empty t ranges and infinite ones. Returns o, d, tmin, tmax, expected_zero."""
    lo, hi = pts.min(0).astype(np.float64), pts.max(0).astype(np.float64)
    ext = float(max((hi - lo).max(), 1e-2))
    centre = 0.5 * (lo + hi)
    groups = []
    # 1. random directions through a random particle (+ jitter)
    n1 = m // 2
    d1 = unit(rng.normal(size=(n1, 3)))
    target = pts[rng.integers(0, len(pts), n1)] + rng.normal(0, 0.02 * ext, (n1, 3))
    s = rng.uniform(0.2, 1.0, (n1, 1)) * ext
    groups.append((target - s * d1, d1))
    # 2. axis-aligned directions (exact zeros), +- each axis
    n2 = m // 8
    axes = np.eye(3, dtype=np.float32)[rng.integers(0, 3, n2)] * rng.choice([-1, 1], (n2, 1))
    target = pts[rng.integers(0, len(pts), n2)] + rng.normal(0, 0.02 * ext, (n2, 3))
    groups.append((target - 0.7 * ext * axes, axes.astype(np.float32)))
    # 3. one exactly-zero component, the ray in a plane through a particle's coordinate
    n3 = m // 8
    d3 = rng.normal(size=(n3, 3))
    zc = rng.integers(0, 3, n3)
    d3[np.arange(n3), zc] = 0.0
    d3 = unit(d3)
    target = pts[rng.integers(0, len(pts), n3)].astype(np.float64)
    jit = rng.normal(0, 0.02 * ext, (n3, 3))
    jit[np.arange(n3), zc] = 0.0  # origin's coordinate on the zero axis = the particle's, exactly
    o3 = target + jit - 0.7 * ext * d3
    o3[np.arange(n3), zc] = target[np.arange(n3), zc]
    groups.append((o3, d3))
    n_hit = n1 + n2 + n3
    # 4. misses: far off the particles, along an axis or parallel to the box
    n4 = m - n_hit
    d4 = np.eye(3, dtype=np.float32)[rng.integers(0, 3, n4)]
    off = np.roll(d4, 1, axis=1).astype(np.float64)  # a perpendicular axis
    o4 = centre + 10.0 * ext * off - 2.0 * ext * d4
    d4 = np.where(rng.random((n4, 1)) < 0.5, d4, unit(d4 + 1e-3 * rng.normal(size=(n4, 3))))
    groups.append((o4, d4))
    o = np.concatenate([g[0] for g in groups]).astype(np.float32)
    d = np.concatenate([g[1] for g in groups]).astype(np.float32)
    tmin = rng.uniform(-0.5, 0.5, m) * ext
    tmax = tmin + rng.uniform(0.0, 2.0, m) * ext
    # some lanes: infinite range; some: t_min > t_max (empty); some: range beyond the particles
    idx = rng.permutation(n_hit)
    inf_l, empty_l, beyond_l = idx[: n_hit // 10], idx[n_hit // 10 : n_hit // 5], idx[n_hit // 5 : n_hit // 4]
    tmin[inf_l], tmax[inf_l] = -np.inf, np.inf
    tmin[empty_l], tmax[empty_l] = tmax[empty_l] + 1e-3, tmin[empty_l]
    tmin[beyond_l], tmax[beyond_l] = 50 * ext, 60 * ext
    zero = np.zeros(m, bool)
    zero[n_hit:] = True
    zero[empty_l] = True
    zero[beyond_l] = True
    return o, d, tmin.astype(np.float32), tmax.astype(np.float32), zero


def check_cylinder(pm, pts, o, d, tmin, tmax, radius, zero=None, modes=MODES):
    lower, upper = ref_cylinder(pts, o, d, tmin, tmax, radius)
    n_amb = int(np.sum(lower != upper))
    assert n_amb <= max(2, len(o) // 100), f"reference too ambiguous ({n_amb} lanes): test is too loose"
    outs = []
    for mode in modes:
        got = cyl_call(pm, o, d, tmin, tmax, radius, mode)
        assert got.shape == (len(o),)
        bad = np.flatnonzero((got < lower) | (got > upper))
        assert bad.size == 0, (
            f"radius={radius} mode={mode}: {bad.size} lanes wrong, e.g. lane {bad[0]}"
            f" o={o[bad[0]].tolist()} d={d[bad[0]].tolist()} t=[{tmin[bad[0]]}, "
            f"{tmax[bad[0]]}] got {got[bad[0]]} expected {lower[bad[0]]}..{upper[bad[0]]}"
        )
        if zero is not None:
            assert np.all(got[zero] == 0), mode
        outs.append(got)
    for got in outs[1:]:
        np.testing.assert_array_equal(got, outs[0])
    return lower, upper


# -- tree structure -------------------------------------------------------------------------------


def subtree(i, n):
    out, first, width = [], i, 1
    while first < n:
        out.extend(range(first, min(first + width, n)))
        first, width = 2 * first + 1, 2 * width
    return np.asarray(out, dtype=np.int64)


def check_tree(points):
    points = np.asarray(points, np.float32)
    n = len(points)
    t = build_heap_kdtree(points)
    assert t.points.shape == (n, 3) and t.points.dtype == np.float32
    assert t.lo.shape == t.hi.shape == (n, 3) and t.dim.shape == (n,) and t.perm.shape == (n,)
    np.testing.assert_array_equal(np.sort(t.perm), np.arange(n))
    np.testing.assert_array_equal(t.points, points[t.perm])
    for i in range(n):
        sub = subtree(i, n)
        lo, hi = t.points[sub].min(0), t.points[sub].max(0)
        np.testing.assert_array_equal(t.lo[i], lo, err_msg=f"lo of node {i}, n={n}")
        np.testing.assert_array_equal(t.hi[i], hi, err_msg=f"hi of node {i}, n={n}")
        ax = int(np.argmax(hi - lo))
        assert int(t.dim[i]) == ax, f"node {i}, n={n}: dim {t.dim[i]} but widest axis {ax}"
        s = t.points[i, ax]
        left, right = subtree(2 * i + 1, n), subtree(2 * i + 2, n)
        assert np.all(t.points[left, ax] <= s), f"node {i}, n={n}: left subtree beyond split"
        assert np.all(t.points[right, ax] >= s), f"node {i}, n={n}: right subtree below split"
    return t


SIZES = sorted(
    {1, 2, 3, 4, 5, 6, 7, 8, 9, 15, 16, 17, 31, 32, 33, 63, 64, 65, 127, 128, 129, 255, 256, 257, 300, 11, 42, 100, 200}
)


@pytest.mark.parametrize("n", SIZES)
def test_tree_uniform(n):
    check_tree(np.random.default_rng(n).random((n, 3)).astype(np.float32))


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 9, 31, 64, 100, 257])
@pytest.mark.parametrize("kind", ["grid", "equal", "plane", "line", "dups", "diag"])
def test_tree_degenerate(kind, n):
    rng = np.random.default_rng(1000 + n)
    if kind == "grid":  # many ties on every axis
        p = rng.integers(0, 3, (n, 3)).astype(np.float32)
    elif kind == "equal":
        p = np.full((n, 3), 0.25, np.float32)
    elif kind == "plane":
        p = rng.random((n, 3)).astype(np.float32)
        p[:, 1] = -1.0
    elif kind == "line":
        p = np.zeros((n, 3), np.float32)
        p[:, 2] = rng.random(n)
    elif kind == "dups":
        base = rng.random((max(1, n // 5), 3)).astype(np.float32)
        p = base[rng.integers(0, len(base), n)]
    else:
        t = rng.random(n).astype(np.float32)
        p = np.stack([t, -t, 2 * t], axis=1)
    check_tree(p)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 80).flatmap(
        lambda n: st.lists(
            st.tuples(*[st.sampled_from([0.0, 1.0, -1.0, 0.5]) | st.floats(-1e3, 1e3, width=32)] * 3),
            min_size=n,
            max_size=n,
        )
    )
)
def test_tree_property(rows):
    check_tree(np.asarray(rows, np.float32))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_particlemap_layout(layout):
    rng = np.random.default_rng(5)
    p = clustered(rng, 300)
    pm = ParticleMap(p, layout=layout)
    # fast: 64-byte records for the 150 internal nodes and the root's box; compact: 16-byte
    # records and 24-byte grids for the top 9 - 4 = 5 levels (31 nodes).
    assert pm.n == 300 and pm.layout == layout
    assert pm.nbytes == {"fast": 151 * 64, "compact": 300 * 16 + 31 * 24}[layout]
    np.testing.assert_array_equal(np.sort(pm.perm), np.arange(300))
    np.testing.assert_array_equal(pm.positions_numpy(), p[pm.perm])
    np.testing.assert_array_equal(np.asarray(list(pm.bbox.min)), p.min(0))
    np.testing.assert_array_equal(np.asarray(list(pm.bbox.max)), p.max(0))


def test_layout_must_be_known():
    with pytest.raises(ValueError, match=r"layout must be one of fast, compact, got 'tiny'"):
        ParticleMap(uniform(np.random.default_rng(3), 20), layout="tiny")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("name", ["uniform", "clustered", "line_axis", "duplicates", "far_offset"])
def test_walk_boxes_hold_their_subtrees(name, layout):
    """The box the walk culls each node by holds the node's whole subtree (brute force over
    heap order): exactly it in the fast layout; in the compact one (5-bit codes on its
    anchor's grid) close to it, within 1.2 quanta (one of rounding down or up, an eighth of
    margin, float32 rounding), a quantum being (the anchor's extent, or 2^-13 of its magnitude
    if larger) / (31 - 1/4). far_offset: a cloud 1e3 from the origin, where float32 steps
    (6e-5) are not far below a deep box's extent."""
    from pm_medium.kdtree.traversal import QMAX

    rng = np.random.default_rng(21)
    if name == "far_offset":
        p = (1e3 + rng.random((3000, 3))).astype(np.float32)
    else:
        p = DATASETS[name](rng, 3000)
    pm = ParticleMap(p, layout=layout)
    n, nodes = pm.n, pm.positions_numpy()
    lo_true = np.empty((n, 3), np.float32)
    hi_true = np.empty((n, 3), np.float32)
    for i in reversed(range(n)):  # children before parents: a subtree's box from its children's
        kids = [c for c in (2 * i + 1, 2 * i + 2) if c < n]
        lo_true[i] = np.min([nodes[i]] + [lo_true[c] for c in kids], axis=0)
        hi_true[i] = np.max([nodes[i]] + [hi_true[c] for c in kids], axis=0)
    tree = pm._tree
    idx = dr.arange(mi.UInt32, n)
    lo, hi = tree.node_box(idx)
    lo, hi = np.stack([np.asarray(c) for c in lo], 1), np.stack([np.asarray(c) for c in hi], 1)
    if layout == "fast":
        np.testing.assert_array_equal(lo, lo_true)
        np.testing.assert_array_equal(hi, hi_true)
        return
    assert np.all(lo <= lo_true) and np.all(hi >= hi_true), f"{name}: a decoded box misses its subtree"
    a = np.asarray(tree.code_anchor(idx))
    assert a.max() < tree.anchors and np.all(a[1:] < np.arange(1, n))  # an ancestor (the root: itself)
    alo, ahi = lo_true[a].astype(np.float64), hi_true[a].astype(np.float64)
    q = np.maximum(ahi - alo, 2.0**-13 * np.maximum(np.abs(alo), np.abs(ahi))) / (QMAX - 0.25)
    slack = 1.2 * q + 1e-6 * np.abs(alo) + 1e-30
    assert np.all(lo_true - lo <= slack) and np.all(hi - hi_true <= slack), f"{name}: decoded boxes too loose"


def depth(i):
    """Level of heap node ``i`` (the root's is 0)."""
    return int(math.floor(math.log2(i + 1)))


@pytest.mark.parametrize("name", ["uniform", "clustered", "duplicates"])
def test_start_nodes_hold_the_box_and_respect_the_limit(maps, name):
    """Every particle inside a box lies in its start node's subtree (brute force over node
    positions); a ``limit`` of 2^L - 1 returns the same descent's ancestor on level L - 1 at
    most (the bound grid keeps the top 14 levels to fit its 4-byte cells)."""
    pts, pm, _ = maps[name]
    rng = np.random.default_rng(11)
    nodes = pm.positions_numpy()
    centre = nodes[rng.integers(0, len(nodes), 200)] + rng.normal(0, 0.01, (200, 3)).astype(np.float32)
    half = rng.uniform(1e-4, 0.2, (200, 1)).astype(np.float32) * rng.uniform(0.3, 1, (200, 3)).astype(np.float32)
    lo, hi = centre - half, centre + half
    free = pm.start_nodes(lo, hi)
    assert free.max() < pm.n and np.mean(free > 0) > 0.5  # most small boxes start below the root
    for limit in (3, 31, 255):
        capped = pm.start_nodes(lo, hi, limit=limit)
        assert capped.max() < limit
        for f, c in zip(free, capped):
            a = int(f)
            while depth(a) > depth(limit) - 1:
                a = (a - 1) // 2
            assert c == a
    for b in range(len(lo)):
        inside = np.nonzero(np.all((nodes >= lo[b]) & (nodes <= hi[b]), axis=1))[0]
        assert np.isin(inside, subtree(int(free[b]), pm.n)).all()


# -- kNN -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=LAYOUTS)
def maps(request):
    """name -> (points, ParticleMap, queries), built once per tree layout: every query test
    runs on both."""
    out = {}
    for i, (name, f) in enumerate(DATASETS.items()):
        rng = np.random.default_rng(100 + i)
        p = f(rng)
        out[name] = (p, ParticleMap(p, layout=request.param), make_queries(rng, p))
    return out


KS = (1, 2, 8, 32)


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("name", list(DATASETS))
def test_knn_unbounded(maps, name, k):
    p, pm, q = maps[name]
    en, ek = check_knn(pm, p, q, k, math.inf)
    assert np.all(np.isfinite(ek))


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("name", list(DATASETS))
def test_knn_max_radius(maps, name, k):
    p, pm, q = maps[name]
    r = 0.15
    en, ek = check_knn(pm, p, q, k, r)
    far = slice(len(q) - 100, None)  # the last 100 queries are 1e3 away: nothing within r
    assert np.all(np.isinf(en[far])) and np.all(np.isinf(ek[far]))
    assert np.isfinite(en).any()  # and the bound is not trivially empty


def test_knn_single_particle():
    p = np.array([[0.25, -0.5, 2.0]], np.float32)
    pm = ParticleMap(p)
    rng = np.random.default_rng(3)
    q = np.concatenate([p, p + rng.normal(0, 0.3, (50, 3)), p + 1e3]).astype(np.float32)
    check_knn(pm, p, q, 1, math.inf)
    check_knn(pm, p, q, 1, 0.4)
    dn, dk = knn_call(pm, p, 1, math.inf, "direct")
    assert dn[0] == 0.0 and dk[0] == 0.0
    # k beyond the particle count: the missing neighbours are infinitely far, as cKDTree says
    _, ek = check_knn(pm, p, q, 2, math.inf)
    assert np.all(np.isinf(ek))


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("n", [3, 10])
def test_knn_k_beyond_the_particle_count(n, layout):
    """k = 8 and 32 of 3 or 10 particles, bounded and not, in every call path, against cKDTree
    (which pads with inf); ``nearest`` of n + 5 gives the n in order, then NONE at inf."""
    rng = np.random.default_rng(n)
    p = uniform(rng, n)
    pm = ParticleMap(p, layout=layout)
    q = np.concatenate([p, rng.uniform(-1.2, 1.2, (200, 3))]).astype(np.float32)
    for k in (8, 32):
        for r in (math.inf, 0.7):
            check_knn(pm, p, q, k, r)
    idx, dist = pm.nearest(q, n + 5)
    ref, _ = cKDTree(p.astype(np.float64)).query(q.astype(np.float64), k=n)
    np.testing.assert_allclose(dist[:, :n], ref, rtol=RTOL, atol=ATOL)
    assert np.all(np.isinf(dist[:, n:])) and np.all(idx[:, n:] == 0xFFFFFFFF)
    assert np.all(idx[:, :n] < n)


def test_knn_duplicates_exact_zero():
    """50 copies of 20 points, queried at the points: the 50 nearest are all at distance 0."""
    base, p = repeated(np.random.default_rng(4), 50)
    pm = ParticleMap(p)
    for k, modes in ((32, MODES), (50, ("direct",)), (51, ("direct",))):
        dn, dk = check_knn(pm, p, base, k, math.inf, modes=modes)
        assert np.all(dn == 0.0)
        assert np.all(dk == 0.0) if k <= 50 else np.all(dk > 0.0)


def test_knn_numpy_and_single_point_input():
    rng = np.random.default_rng(6)
    p = uniform(rng, 200)
    pm = ParticleMap(p)
    q = rng.random((30, 3)).astype(np.float32)
    en, ek, _, _ = ref_knn(p, q, 4)
    dn, dk = (np.asarray(x) for x in pm.knn(q, 4))  # (M, 3) numpy accepted
    np.testing.assert_allclose(dn, en, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(dk, ek, rtol=RTOL, atol=ATOL)
    dn1, dk1 = (np.asarray(x) for x in pm.knn(q[3], 4))  # a single (3,) point
    np.testing.assert_allclose(dn1, en[3:4], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(dk1, ek[3:4], rtol=RTOL, atol=ATOL)


def test_queries_with_no_points():
    """Zero query points (an empty selection, a grid with no busy cell) get empty answers of the
    right shapes, not a Dr.Jit width error from a width-0 loop beside width-1 constants."""
    pm = ParticleMap(uniform(np.random.default_rng(7), 50))
    none = np.zeros((0, 3), np.float32)
    for radius in (math.inf, 0.1):
        dn, dk = pm.knn(none, 4, max_radius=radius)
        assert np.asarray(dn).shape == np.asarray(dk).shape == (0,)
    assert pm.start_nodes(none, none).shape == (0,)
    idx, dist = pm.nearest(none, 4)
    assert idx.shape == dist.shape == (0, 4)
    assert np.asarray(pm.count_in_cylinder(none, none, 0.0, 1.0, 0.1)).shape == (0,)


def test_knn_active_mask():
    rng = np.random.default_rng(7)
    p = uniform(rng, 500)
    pm = ParticleMap(p)
    for m in (300, 20000):  # small and reordered (Morton) paths
        q = rng.random((m, 3)).astype(np.float32)
        act = rng.random(m) < 0.5
        en, ek, _, _ = ref_knn(p, q, 3)
        dn, dk = (np.asarray(x) for x in pm.knn(P3(q), 3, active=mi.Bool(act)))
        assert np.all(np.isinf(dn[~act])) and np.all(np.isinf(dk[~act]))
        np.testing.assert_allclose(dn[act], en[act], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(dk[act], ek[act], rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("name", ["clustered", "plane", "line_axis"])
def test_knn_large_width_reordered(name):
    """M >= 16384 direct calls reorder queries by Morton cell; results must come back in order.
    The same queries under dr.switch (no reordering) and in small direct chunks must agree."""
    rng = np.random.default_rng(8)
    n = 20000 if name == "clustered" else N_MAIN
    p = DATASETS[name](rng, n)
    pm = ParticleMap(p)
    q = np.concatenate([make_queries(rng, p, m_box=12000, m_near=4000, m_exact=2000, m_far=2000)])
    assert len(q) >= 1 << 14
    k = 8
    check_knn(pm, p, q, k, math.inf, modes=("direct", "switch"))
    check_knn(pm, p, q, k, 0.05, modes=("direct", "switch"))
    chunk = np.concatenate([np.asarray(pm.knn(P3(q[i : i + 5000]), k)[1]) for i in range(0, len(q), 5000)])
    np.testing.assert_array_equal(chunk, np.asarray(pm.knn(P3(q), k)[1]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_knn_property(data):
    n = data.draw(st.integers(1, 40), label="n")
    coord = st.sampled_from([0.0, 0.5, -0.5, 1.0]) | st.floats(-1, 1, width=32)
    pts = np.asarray(
        data.draw(st.lists(st.tuples(coord, coord, coord), min_size=n, max_size=n), label="points"), np.float32
    )
    m = data.draw(st.integers(1, 12), label="m")
    qc = st.floats(-2, 2, width=32)
    q = np.asarray(data.draw(st.lists(st.tuples(qc, qc, qc), min_size=m, max_size=m), label="q"), np.float32)
    if data.draw(st.booleans(), label="query at particles"):
        q = np.concatenate([q, pts[:3]])
    k = data.draw(st.sampled_from([k for k in (1, 2, 3, 5, 8) if k <= n]), label="k")
    r = data.draw(st.sampled_from([math.inf, 0.3, 1.0]), label="max_radius")
    mode = data.draw(st.sampled_from(["direct", "switch"]), label="mode")
    layout = data.draw(st.sampled_from(LAYOUTS), label="layout")
    check_knn(ParticleMap(pts, layout=layout), pts, q, k, r, modes=(mode,))


def test_knn_per_lane_max_radius():
    """max_radius as an mi.Float, one bound per lane: small direct, reordered direct, dr.switch."""
    rng = np.random.default_rng(15)
    p = clustered(rng, N_MAIN)
    pm = ParticleMap(p)
    tree = cKDTree(p.astype(np.float64))
    for m in (500, 1 << 14):
        q = make_queries(rng, p, m - 150, 50, 50, 50)
        r = rng.uniform(0.005, 0.3, len(q))
        du, _ = tree.query(q.astype(np.float64), k=[1, 5])
        rf = r.astype(np.float32).astype(np.float64)[:, None]
        exp = np.where(du < rf, du, np.inf)
        amb = np.abs(du - rf) <= BAND * rf
        R = mi.Float(r.astype(np.float32))
        direct = [np.asarray(x).astype(np.float64) for x in pm.knn(P3(q), 5, R)]
        sw = [
            np.asarray(x).astype(np.float64)
            for x in dr.switch(dr.zeros(mi.UInt32, len(q)), [lambda q_, r_: pm.knn(q_, 5, r_)], P3(q), R)
        ]
        for got in (direct, sw):
            assert_dist(got[0], exp[:, 0], amb[:, 0], f"per-lane d_nearest m={m}")
            assert_dist(got[1], exp[:, 1], amb[:, 1], f"per-lane d_kth m={m}")
        np.testing.assert_array_equal(direct[1], sw[1])


def test_knn_exact_ties_strict_radius():
    """A particle at exactly max_radius does not count (strict), as in cKDTree."""
    p = np.array([[0.5, 0, 0], [1, 0, 0], [0.25, 0.5, 0.5]], np.float32)
    pm = ParticleMap(p)
    q = np.zeros((1, 3), np.float32)
    for mode in ("direct", "switch"):
        assert knn_call(pm, q, 1, 0.5, mode) == (np.inf, np.inf)
        assert knn_call(pm, q, 2, 1.0, mode) == (0.5, 0.75)
        assert knn_call(pm, q, 3, 1.0, mode) == (0.5, np.inf)
    d, _ = cKDTree(p.astype(np.float64)).query(q, k=[1, 2, 3], distance_upper_bound=1.0)
    np.testing.assert_array_equal(d[0], [0.5, 0.75, np.inf])


# Edge cases of the search radius and of float32 range:


def test_knn_nonpositive_per_lane_max_radius():
    """A lane whose per-lane max_radius is <= 0 finds nothing (a squared -0.6 must not act
    as +0.6)."""
    pm = ParticleMap(np.array([[0.5, 0, 0], [1, 0, 0]], np.float32))
    q = mi.Point3f([0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    dn, dk = pm.knn(q, 1, mi.Float([0.6, -0.6]))
    np.testing.assert_array_equal(np.asarray(dn), [0.5, np.inf])
    dn, dk = pm.knn(q, 1, mi.Float([np.nan, 0.6]))
    np.testing.assert_array_equal(np.asarray(dn), [np.inf, 0.5])


def test_cheap_min_max_agree_with_numpy_where_no_nan():
    """``geometry.fmin``/``fmax`` (compare and select, the walks' min/max) give numpy's
    minimum/maximum on every pair of non-NaN floats, infinities and signed zeros included (as
    values: -0 == +0), and return a NaN first argument as it is. (No subnormals: Dr.Jit's CPU
    kernels flush them to zero, whatever the operation.)"""
    rng = np.random.default_rng(7)
    special = np.array([0.0, -0.0, np.inf, -np.inf, 1.2e-38, -1.2e-38, 3.4e38], np.float32)
    a = np.concatenate([rng.normal(0, 1e3, 4000).astype(np.float32), np.repeat(special, len(special))])
    b = np.concatenate([rng.normal(0, 1e3, 4000).astype(np.float32), np.tile(special, len(special))])
    b[:200] = a[:200]  # ties
    fa, fb = mi.Float(a), mi.Float(b)
    np.testing.assert_array_equal(np.asarray(fmin(fa, fb)), np.minimum(a, b))
    np.testing.assert_array_equal(np.asarray(fmax(fa, fb)), np.maximum(a, b))
    nan = mi.Float([np.nan, np.nan])
    assert np.isnan(np.asarray(fmin(nan, mi.Float([1.0, -np.inf])))).all()
    assert np.isnan(np.asarray(fmax(nan, mi.Float([1.0, np.inf])))).all()


def test_box_distance_agrees_with_numpy():
    """``geometry.box_dist2`` (the kNN's cull) against the squared distance to a box in float64
    numpy: points inside (0), on faces, outside, at infinity; a NaN point gives NaN (so the walk
    culls every subtree and finds nothing)."""
    rng = np.random.default_rng(8)
    lo = rng.random((3000, 3)).astype(np.float32)
    hi = lo + rng.random((3000, 3)).astype(np.float32)
    q = (rng.random((3000, 3)) * 3 - 1).astype(np.float32)
    q[:300] = lo[:300]  # on a corner
    q[300:400, 0] = np.inf
    d = np.maximum(np.maximum(lo.astype(np.float64) - q, q - hi.astype(np.float64)), 0.0)
    want = (d * d).sum(1)
    got = np.asarray(box_dist2(P3(q), P3(lo), P3(hi)))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=0)
    got = np.asarray(box_dist2(mi.Point3f(np.nan, 0.5, 0.5), mi.Point3f(0, 0, 0), mi.Point3f(1, 1, 1)))
    assert np.isnan(got).all()


@pytest.mark.parametrize("layout", LAYOUTS)
def test_knn_of_nan_and_infinite_points_finds_nothing(layout):
    """A NaN or infinite query point has no neighbour at a finite distance (cKDTree's answer
    for the finite radius): the walk ends at once instead of visiting the tree."""
    p = uniform(np.random.default_rng(9))
    pm = ParticleMap(p, layout=layout)
    q = np.array([[np.nan, 0.5, 0.5], [0.5, np.inf, 0.5], [0.5, 0.5, 0.5]], np.float32)
    dn, dk = pm.knn(P3(q), 4, max_radius=10.0)
    want, _ = cKDTree(p.astype(np.float64)).query(q[2:].astype(np.float64), k=4)
    np.testing.assert_array_equal(np.asarray(dn)[:2], [np.inf, np.inf])
    np.testing.assert_array_equal(np.asarray(dk)[:2], [np.inf, np.inf])
    np.testing.assert_allclose(np.asarray(dk)[2], want[0, 3], rtol=RTOL)


def test_knn_tiny_max_radius_zero_distance():
    """max_radius = 1e-30 > 0 = distance of a query placed on a particle, so the particle is
    within the bound (cKDTree returns 0), but max_radius**2 underflows to 0 in float32 and the
    strict test d2 < 0 rejects it: knn returns inf."""
    p = np.array([[0.5, 0.0, 0.0]], np.float32)
    pm = ParticleMap(p)
    d, _ = cKDTree(p.astype(np.float64)).query(p.astype(np.float64), k=1, distance_upper_bound=1e-30)
    assert d[0] == 0.0
    dn, dk = pm.knn(P3(p), 1, 1e-30)
    np.testing.assert_array_equal(np.asarray(dn), [0.0])


def test_knn_huge_distance_documented_range():
    """Squared distances are float32: distances up to 1e18 are exact (cKDTree agrees), and the
    documented limit holds beyond ~1.8e19, where the squared distance overflows and knn says inf."""
    p = np.zeros((1, 3), np.float32)
    pm = ParticleMap(p)
    q = np.array([[1e18, 0, 0]], np.float32)
    ref, _ = cKDTree(p.astype(np.float64)).query(q.astype(np.float64), k=1)
    dn, dk = pm.knn(P3(q), 1)
    np.testing.assert_allclose(np.asarray(dk), ref, rtol=RTOL)
    dn, dk = pm.knn(P3(np.array([[1e20, 0, 0]], np.float32)), 1)
    assert np.isinf(np.asarray(dk)).all()


# -- cylinder --------------------------------------------------------------------------------------

CYL_SETS = ("uniform", "clustered", "plane", "duplicates", "line_axis")


@pytest.mark.parametrize("radius", [0.03, 0.1])
@pytest.mark.parametrize("name", CYL_SETS)
def test_cylinder(maps, name, radius):
    p, pm, _ = maps[name]
    rng = np.random.default_rng([CYL_SETS.index(name), int(radius * 1000)])
    o, d, tmin, tmax, zero = make_rays(rng, p)
    lower, upper = check_cylinder(pm, p, o, d, tmin, tmax, radius, zero)
    assert upper.max() > 0  # the test is not vacuous


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6, 7, 100, 3001])
def test_fast_walk_visits_leaves_from_their_parents_with_the_same_answers(n, monkeypatch):
    """The fast layout's walk visits leaves (nodes >= n // 2) from their parents instead of
    stepping into them: kNN distances (k = 1, 8, n, and 8 within a radius), table keys and
    cylinder counts equal those of the walk that steps into every node, which the compact
    layout keeps (and brute force checks above), for every tree shape up to 7 nodes (k = n
    up to 64)."""
    from pm_medium.kdtree import WideKeys
    from pm_medium.kdtree.traversal import FastTree

    rng = np.random.default_rng(n)
    p = clustered(rng, n) if n > 7 else rng.random((n, 3)).astype(np.float32)
    pm = ParticleMap(p)
    nodes = pm.positions_numpy()
    lo, hi = pm._tree.node_box(dr.arange(mi.UInt32, n))
    leaves = np.arange(n) >= n // 2
    assert np.all(2 * np.arange(n)[leaves] + 1 >= n) and np.all(2 * np.arange(n)[~leaves] + 1 < n)
    for c in (lo, hi):  # a leaf's box is its particle: the parent reads it from the box
        np.testing.assert_array_equal(np.stack([np.asarray(v) for v in c], 1)[leaves], nodes[leaves])
    q = make_queries(rng, p, m_box=200, m_near=50, m_exact=50, m_far=50)
    o, d, tmin, tmax, _ = make_rays(rng, p, m=200)

    def answers():
        out = [np.asarray(v) for k in sorted({1, min(8, n), min(n, 64)}) for v in pm.knn(q, k)]
        out += [np.asarray(v) for v in pm.knn(q, min(8, n), max_radius=0.2)]
        out += [np.asarray(v) for v in pm.nearest_keys(q, min(9, n), max_radius=0.3, keys=WideKeys)]
        out.append(np.asarray(pm.count_in_cylinder(o, d, mi.Float(tmin), mi.Float(tmax), 0.05)))
        return out

    assert FastTree.inline_leaves
    inline = answers()
    monkeypatch.setattr(FastTree, "inline_leaves", False)
    stepped = answers()
    for a, b in zip(inline, stepped):
        np.testing.assert_array_equal(a, b)


def test_cylinder_in_plane_rays():
    """Particles on z=0, rays lying in that plane (d.z == 0 and o.z == 0 exactly)."""
    rng = np.random.default_rng(9)
    p = plane(rng, N_MAIN)
    pm = ParticleMap(p)
    m = 300
    d = rng.normal(size=(m, 3))
    d[:, 2] = 0.0
    d = unit(d)
    d[: m // 4] = np.eye(3, dtype=np.float32)[rng.integers(0, 2, m // 4)]  # +x or +y exactly
    o = rng.random((m, 3)).astype(np.float32) - 0.5 * d
    o[:, 2] = 0.0
    tmin = rng.uniform(-0.3, 0.3, m).astype(np.float32)
    tmax = (tmin + rng.uniform(0, 1.5, m)).astype(np.float32)
    lower, upper = check_cylinder(pm, p, o, d, tmin, tmax, 0.03)
    assert lower.sum() > m  # plenty of hits


def test_cylinder_scalar_t_and_broadcast():
    rng = np.random.default_rng(10)
    p = uniform(rng, 500)
    pm = ParticleMap(p)
    m = 200
    o = rng.random((m, 3)).astype(np.float32)
    d = unit(rng.normal(size=(m, 3)))
    got = np.asarray(pm.count_in_cylinder(P3(o), V3(d), -0.25, 0.75, 0.1)).astype(np.int64)
    lower, upper = ref_cylinder(p, o, d, np.full(m, -0.25), np.full(m, 0.75), 0.1)
    assert np.all((got >= lower) & (got <= upper))
    # numpy origins / directions, and one shared direction for all lanes
    got2 = np.asarray(pm.count_in_cylinder(o, mi.Vector3f(0, 1, 0), -0.25, 0.75, 0.1)).astype(np.int64)
    dy = np.tile(np.array([[0, 1, 0]], np.float32), (m, 1))
    lower, upper = ref_cylinder(p, o, dy, np.full(m, -0.25), np.full(m, 0.75), 0.1)
    assert np.all((got2 >= lower) & (got2 <= upper))
    # empty range on every lane
    assert np.all(np.asarray(pm.count_in_cylinder(P3(o), V3(d), 1.0, 0.5, 0.1)) == 0)
    # active mask
    act = rng.random(m) < 0.5
    got3 = np.asarray(pm.count_in_cylinder(P3(o), V3(d), -0.25, 0.75, 0.1, active=mi.Bool(act)))
    assert np.all(got3[~act] == 0)
    np.testing.assert_array_equal(got3[act], got[act])


def test_cylinder_duplicates_exact():
    """A ray straight through a point with 50 copies counts all 50 (or more, never fewer)."""
    base, p = repeated(np.random.default_rng(11), 50)
    pm = ParticleMap(p)
    o = base - np.array([0.5, 0, 0], np.float32)
    d = np.tile(np.array([[1, 0, 0]], np.float32), (20, 1))
    tmin, tmax = np.full(20, 0.4, np.float32), np.full(20, 0.6, np.float32)
    lower, upper = check_cylinder(pm, p, o, d, tmin, tmax, 1e-3)
    np.testing.assert_array_equal(lower, upper)
    assert np.all(lower >= 50)


def test_cylinder_exact_ties():
    """End caps are inclusive (t in [t_min, t_max]), the radius is strict (distance < radius);
    all values below are exact in float32."""
    p = np.array([[0.25, 0.5, 0.5], [0.5, 0.75, 0.5], [0.75, 0.5, 0.5]], np.float32)
    pm = ParticleMap(p)
    o = np.array([[0.0, 0.5, 0.5]] * 4, np.float32)
    d = np.array([[1.0, 0, 0]] * 4, np.float32)
    tmin = np.array([0.25, 0.0, 0.0, 0.25], np.float32)
    tmax = np.array([0.25, 0.75, 0.75, 0.75], np.float32)
    for radius, exp in ((0.01, [1, 2, 2, 2]), (0.25, [1, 2, 2, 2]), (0.2500001, [1, 3, 3, 3])):
        lower, upper = ref_cylinder(p, o, d, tmin, tmax, radius)
        for mode in ("direct", "switch"):
            got = cyl_call(pm, o, d, tmin, tmax, radius, mode)
            np.testing.assert_array_equal(got, exp, err_msg=f"radius={radius} {mode}")
        assert np.all((lower <= np.asarray(exp)) & (np.asarray(exp) <= upper))


# -- errors ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_map():
    rng = np.random.default_rng(12)
    p = uniform(rng, 10)
    return ParticleMap(p)


@pytest.mark.parametrize(
    "k, msg",
    [
        (0, r"knn: k=0 is outside \[1, 64\]"),
        (-3, r"knn: k=-3 is outside \[1, 64\]"),
        (MAX_K + 1, r"knn: k=65 is outside \[1, 64\]"),
        (2.0, r"knn: k must be an integer, got 2\.0"),
        (2.5, r"knn: k must be an integer"),
        (True, r"knn: k must be an integer, got True"),
        ("3", r"knn: k must be an integer, got '3'"),
    ],
)
def test_knn_bad_k(small_map, k, msg):
    with pytest.raises(ValueError, match=msg):
        small_map.knn(P3(np.zeros((4, 3))), k)


def test_knn_k_above_64_with_large_n():
    p = np.random.default_rng(13).random((100, 3)).astype(np.float32)
    pm = ParticleMap(p)
    with pytest.raises(ValueError, match=r"k=65 is outside \[1, 64\]"):
        pm.knn(P3(np.zeros((4, 3))), 65)
    pm.knn(P3(np.zeros((4, 3))), np.int64(64))  # numpy integers are fine, 64 is allowed


@pytest.mark.parametrize("r", [0.0, -1.0, float("nan"), -math.inf])
def test_knn_bad_max_radius(small_map, r):
    with pytest.raises(ValueError, match=r"knn: max_radius must be > 0, got"):
        small_map.knn(P3(np.zeros((4, 3))), 1, r)


@pytest.mark.parametrize("r", [0.0, -0.5, math.inf, float("nan")])
def test_cylinder_bad_radius(small_map, r):
    with pytest.raises(ValueError, match=r"count_in_cylinder: radius must be finite and > 0, got"):
        small_map.count_in_cylinder(P3(np.zeros((4, 3))), V3(np.tile([1.0, 0, 0], (4, 1))), 0.0, 1.0, r)


@pytest.mark.parametrize("shape", [(5, 2), (5, 4), (3, 3, 1), (2,), (4,)])
def test_bad_query_shape(small_map, shape):
    bad = np.zeros(shape, np.float32)
    with pytest.raises(ValueError, match=r"query points must have shape \(M, 3\), got"):
        small_map.knn(bad, 1)
    with pytest.raises(ValueError, match=r"query points must have shape \(M, 3\)"):
        small_map.count_in_cylinder(bad, np.tile(np.float32([1, 0, 0]), (5, 1)), 0.0, 1.0, 0.1)
    with pytest.raises(ValueError, match=r"query points must have shape \(M, 3\)"):
        small_map.count_in_cylinder(np.zeros((5, 3), np.float32), bad, 0.0, 1.0, 0.1)


@pytest.mark.parametrize(
    "positions, msg",
    [
        (np.zeros((0, 3), np.float32), r"positions: contains zero particles"),
        (
            np.array([[0, 0, 0], [1, np.nan, 0]], np.float32),
            r"positions: 1 of 2 rows contain NaN or Inf; "
            r"the first is row 1",
        ),
        (np.array([[np.inf, 0, 0]]), r"1 of 1 rows contain NaN or Inf"),
        (np.zeros((4, 2)), r"expected an array of shape \(N, 3\)"),
    ],
)
def test_particlemap_bad_positions(positions, msg):
    with pytest.raises(ValueError, match=msg):
        ParticleMap(positions)


# -- a second variant ------------------------------------------------------------------------------


def test_llvm_ad_mono_variant():
    prev = mi.variant()
    try:
        mi.set_variant("llvm_ad_mono")
        rng = np.random.default_rng(14)
        p = clustered(rng, 400)
        pm = ParticleMap(p)
        q = make_queries(rng, p, 50, 20, 20, 10)
        check_knn(pm, p, q, 4, math.inf, modes=("direct", "switch"))
        check_knn(pm, p, q, 4, 0.05, modes=("direct",))
        o, d, tmin, tmax, zero = make_rays(rng, p, 100)
        check_cylinder(pm, p, o, d, tmin, tmax, 0.05, zero, modes=("direct", "switch"))
    finally:
        mi.set_variant(prev)
    assert mi.variant() == "llvm_ad_rgb"


# -- the Dr.Jit build is the numpy build, fused ---------------------------------------------------


@pytest.mark.parametrize("scans", ["packed", "pair", "packed64", "mixed", "mixed32"])
@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 9, 100, 1000, 5000])
def test_jit_build_equals_numpy_build(n, scans, monkeypatch):
    """ParticleMap builds with build_jit; the numpy build is the readable reference. Same input,
    same argsort: the trees must be identical, node for node (ties included: rounded points).
    Every partition scan: the packed ones (levels whose subtrees are below PACK32_LIMIT
    particles scan 32-bit words, below PACK_LIMIT 64-bit ones), the 64-bit and 32-bit pair
    (larger subtrees, as at the top of a 10M tree), and packed scans whose totals carry between
    fields (narrow fields at n = 5000: only differences are exact)."""
    from pm_medium.kdtree import build_jit

    if scans in ("pair", "packed64", "mixed"):
        monkeypatch.setattr(build_jit, "PACK32_LIMIT", 0)
    if scans == "pair":
        monkeypatch.setattr(build_jit, "PACK_LIMIT", 0)
    elif scans == "mixed":  # 6-bit fields
        monkeypatch.setattr(build_jit, "FIELD", 6)
        monkeypatch.setattr(build_jit, "PACK_LIMIT", 1 << 5)
    elif scans == "mixed32":  # 4-bit fields
        monkeypatch.setattr(build_jit, "FIELD32", 4)
        monkeypatch.setattr(build_jit, "PACK32_LIMIT", 1 << 3)
    rng = np.random.default_rng(n)
    for p in (rng.random((n, 3)).astype(np.float32), np.round(rng.random((n, 3)) * 3).astype(np.float32)):
        a, b = build_heap_kdtree(p), build_heap_kdtree_jit(p)
        for field in ("points", "dim", "lo", "hi", "perm"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


@pytest.mark.parametrize("n", [9, 1000, 70_000])
def test_jit_build_with_integer_sort_keys(n, monkeypatch):
    """Beyond F64_KEYS_LIMIT particles the sort keys sort as uint64 (32-bit index fields), not
    float64: that path too builds the numpy build's tree (70k: the threaded sorts)."""
    from pm_medium.kdtree import build_jit

    monkeypatch.setattr(build_jit, "F64_KEYS_LIMIT", 0)
    rng = np.random.default_rng(n)
    p = np.round(rng.random((n, 3)) * 50).astype(np.float32)  # ties: the index decides
    a, b = build_heap_kdtree(p), build_heap_kdtree_jit(p)
    for field in ("points", "dim", "lo", "hi", "perm"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


@pytest.mark.parametrize("n", [9, 100, 1000, 5000, 70_000])
def test_jit_build_relabelling_from_the_root(n, monkeypatch):
    """Trees beyond RELABEL_FROM_ROOT particles relabel at levels 0, 5, 10, ... instead of
    4, 9, 14, ...: that schedule too builds the numpy build's tree (ties included)."""
    from pm_medium.kdtree import build_jit

    monkeypatch.setattr(build_jit, "RELABEL_FROM_ROOT", 0)
    rng = np.random.default_rng(n + 1)
    for p in (rng.random((n, 3)).astype(np.float32), np.round(rng.normal(0, 9, (n, 3))).astype(np.float32)):
        a, b = build_heap_kdtree(p), build_heap_kdtree_jit(p)
        for field in ("points", "dim", "lo", "hi", "perm"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_level_ranges_match_an_inorder_walk():
    """``build_jit._level_ranges`` (each in-order position's node at a level, by arithmetic)
    against an in-order walk of the left-balanced heap itself: for every n up to 300 and every
    level the build partitions, the owning node, whether the position is in its subtree, the
    subtree's first position and the node's own position (its median); and ``_left_before``,
    the particles in the left subtrees of the level's earlier nodes."""
    from pm_medium.kdtree.build_jit import _left_before, _level_ranges

    for n in range(2, 301):
        inorder, stack, i = [], [], 0  # heap indices in in-order, by an explicit stack
        while stack or i < n:
            while i < n:
                stack.append(i)
                i = 2 * i + 1
            i = stack.pop()
            inorder.append(i)
            i = 2 * i + 2
        inorder = np.array(inorder)
        pos_of = np.empty(n, np.int64)
        pos_of[inorder] = np.arange(n)
        depth = n.bit_length() - 1
        level_of = np.floor(np.log2(inorder + 1)).astype(int)
        for level in range(depth):
            owner = inorder + 1
            owner = np.where(level_of >= level, (owner >> np.maximum(level_of - level, 0)) - 1, -1)
            act = owner >= 0
            first = np.full(n, -1)
            for node in np.unique(owner[act]):
                first[owner == node] = np.flatnonzero(owner == node)[0]
            pos = mi.UInt32(np.arange(n, dtype=np.uint32))
            r = n - (1 << depth) + 1  # nodes on the last level
            j, a, start, mid = (np.asarray(v) for v in _level_ranges(pos, depth - level, r))
            msg = f"n={n} level={level}"
            np.testing.assert_array_equal(a, act, err_msg=msg)
            np.testing.assert_array_equal(j[act], owner[act] - (2**level - 1), err_msg=msg)
            np.testing.assert_array_equal(start[act], first[act], err_msg=msg)
            np.testing.assert_array_equal(mid[act], pos_of[owner[act]], err_msg=msg)
            nodes = np.arange(2**level - 1, min(2 ** (level + 1) - 1, n))
            left = np.array([pos_of[i] - first[owner == i][0] for i in nodes])
            before = np.asarray(_left_before(mi.UInt32(np.arange(len(nodes), dtype=np.uint32)), depth - level, r))
            np.testing.assert_array_equal(before, np.cumsum(left) - left, err_msg=msg)


@pytest.mark.parametrize("k, r", [(1, math.inf), (9, math.inf), (49, math.inf), (33, 0.08), (64, 0.05)])
def test_nearest_indices_match_ckdtree(k, r):
    """``nearest`` (the table builder's query): the k nearest node indices and distances, against
    cKDTree on the same float32 points; missing neighbours (beyond r) are NONE / inf."""
    rng = np.random.default_rng(k)
    pts = uniform(rng, 3000)
    pm = ParticleMap(pts)
    q = np.concatenate([uniform(rng, 2000), pts[:500]]).astype(np.float32)
    idx, dist = pm.nearest(q, k, r, chunk=1500)  # several chunks
    node_pts = pm.positions_numpy().astype(np.float64)
    d, i = cKDTree(node_pts).query(q.astype(np.float64), k=k, distance_upper_bound=r)
    d, i = d.reshape(len(q), k), i.reshape(len(q), k)
    found = np.isfinite(d)
    np.testing.assert_array_equal(np.isfinite(dist), found)
    assert np.all(idx[~found] == 0xFFFFFFFF)
    np.testing.assert_allclose(dist[found], d[found], rtol=1e-6, atol=1e-7)
    assert np.all(np.diff(np.where(found, dist, 1e30), axis=1) >= 0)  # ascending
    # Indices may differ only between particles at (float32-)equal distances.
    same = idx[found].astype(np.int64) == i[found]
    ours = np.linalg.norm(node_pts[idx[found].astype(np.int64)] - q[np.nonzero(found)[0]], axis=1)
    np.testing.assert_allclose(ours[~same], d[found][~same], rtol=1e-6, atol=1e-7)
    assert same.mean() > 0.999


@pytest.mark.parametrize(
    "k, r, per_lane, bits",
    [(9, 0.3, False, 20), (49, 0.3, False, 20), (64, 0.05, False, 20), (49, 0.3, True, 20), (49, 0.3, False, 17)]
    + [(9, 0.3, False, 22), (49, 0.3, True, 23)],
)
def test_compact_keys_hold_the_k_smallest_quantised_distances(k, r, per_lane, bits):
    """``CompactKeys`` (the table walk's 32-bit keys) against brute-force float32 distances: each
    key's interval [d2_lo, d2_hi] holds its particle's squared distance and is at most 2^-8 of
    it wide, or is the lowest code's [0, floor^2]; keys ascend; and every particle left out that
    lies within r is no closer than the k-th key's d2_lo (the k smallest up to one quantum),
    while every one kept is within r of the query or in r's own quantum. Missing neighbours read
    NONE. ``per_lane``: each query has its own radius in [0.2 r, r] (the tables' walks), the
    keys' scale set by r. ``bits``: index bits (20, the default; 17 keeps every exponent, so no
    floor; 22 and 23 leave 2 and 1 exponent bits, floors at 42% and 83% of r, so that many keys
    share the lowest code)."""
    from pm_medium.kdtree import CompactKeys

    rng = np.random.default_rng(k + 1)
    pts = clustered(rng, 3000)
    pm = ParticleMap(pts)
    q = np.concatenate([uniform(rng, 400), pts[:200] + rng.normal(0, 0.005, (200, 3))]).astype(np.float32)
    codec = CompactKeys(r * r, bits)
    assert (codec.floor == 0.0) == (bits == 17) and codec.limit == (1 << bits) - 1
    rad = (rng.uniform(0.2, 1.0, len(q)) * r).astype(np.float32) if per_lane else np.full(len(q), r, np.float32)
    keys = pm.nearest_keys(q, k, mi.Float(rad) if per_lane else r, keys=codec)
    r2 = rad.astype(np.float64) ** 2
    idx = np.stack([np.asarray(codec.index(key)) for key in keys], 1)
    lo = np.stack([np.asarray(codec.d2_lo(key)) for key in keys], 1).astype(np.float64)
    hi = np.stack([np.asarray(codec.d2_hi(key)) for key in keys], 1).astype(np.float64)
    raw = np.stack([np.asarray(key) for key in keys], 1)
    node = pm.positions_numpy()
    d2 = np.sum(np.square(node[None, :, :] - q[:, None, :]), axis=2, dtype=np.float32).astype(np.float64)
    found = idx != 0xFFFFFFFF
    assert found.any() and (~found).any()  # both kept and missing neighbours are checked
    step = np.diff(raw.astype(np.int64), axis=1)
    assert np.all(step >= 0) and np.all(step[found[:, 1:]] > 0)  # ascending; found ones strictly
    rows, cols = np.nonzero(found)
    mine = d2[rows, idx[rows, cols].astype(np.int64)]
    assert np.all(lo[found] <= mine) and np.all(mine <= hi[found])
    lowest = found & (lo == 0.0)  # the lowest code: everything below the floor
    assert np.all(hi[lowest] <= codec.floor**2)
    assert np.all(hi[found & ~lowest] - lo[found & ~lowest] <= 2.0**-8 * hi[found & ~lowest])
    if bits >= 22:
        assert lowest.sum() > 100  # the floor is exercised
    assert np.all(mine < np.maximum(r2[rows] * (1 + 2.0**-7), codec.floor**2))  # within r, or r's quantum
    for m in range(len(q)):
        kept = idx[m][found[m]].astype(np.int64)
        out = np.setdiff1d(np.nonzero(d2[m] < r2[m])[0], kept)
        if len(kept) < k:
            assert len(out) == 0  # fewer than k within r: all of them are kept
        elif len(out):
            assert d2[m, out].min() >= lo[m, k - 1]
    small = ParticleMap(pts[:300])
    codec.limit = 300  # a map of as many particles as the keys' index field holds: refused
    with pytest.raises(ValueError, match="hold node indices below 300; the map has 300"):
        small.nearest_keys(q, 4, r, keys=codec)
    for bad in (0.0, math.inf, math.nan, 2.0**-110, 2.0**110):  # no normal float32 scale
        with pytest.raises(ValueError, match="r2max must be in"):
            CompactKeys(bad)
    for bad in (16, 24):  # no exponent bit left, or more than a float has
        with pytest.raises(ValueError, match="bits must be in 17..23, got"):
            CompactKeys(1.0, bad)
