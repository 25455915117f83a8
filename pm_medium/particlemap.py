"""The particle map: particles in a left-balanced kd-tree, with Dr.Jit queries.

Both queries are array programs over many query points at once: one symbolic ``dr.while_loop``
walks the tree for every lane, stack-free (I. Wald, "A Stack-Free Traversal Algorithm for
Left-Balanced k-d Trees", 2022), so they need no ``dr.alloc_local`` and compile inside a Mitsuba
medium's methods (symbolic virtual calls) as well as at top level.

The state of a walk is ``(curr, prev)``: arriving at a node from its parent we process it and go
to the close child; back from the close child we go to the far child; back from the far child we
go up; the walk ends above the root. A child is entered only if its subtree's bounding box can
still contain an answer (within the current k-th distance for kNN, or near enough to the ray for
the cylinder count). Culling by subtree boxes rather than split planes alone is what keeps queries
far from a clustered gas cheap: a split plane says little about where a subtree's particles are.
"""
from __future__ import annotations

import math
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from ._env import require_variant
from .kdtree_jit import build_heap_kdtree_jit
from .particles import validate_positions

_STRIDE = 10  # floats per node record
_TINY = 1.1754944e-38  # smallest normal float32
_NONE = 0xFFFFFFFF
_SORT_BITS = 6  # 32^3 cells for the coherent query order
_SORT_MIN_WIDTH = 1 << 14  # "above the root": parent of node 0 in UInt32 arithmetic
MAX_K = 64


def _parent(i):
    return ((i + 1) >> 1) - 1


def _gather_point(nodes, idx, offset, active):
    """Point3f stored at ``offset`` in the records of nodes ``idx``."""
    base = idx * _STRIDE + offset
    return mi.Point3f(*(dr.gather(mi.Float, nodes, base + a, active) for a in range(3)))


def insert_sorted(best, d2, mask):
    """Insert ``d2`` into the ascending list ``best`` (k values; the largest drops out) where
    ``mask`` is set: a min/max network, no branches. Returns the new list."""
    new = [dr.select(mask, dr.minimum(best[0], d2), best[0])]
    for j in range(1, len(best)):
        new.append(dr.select(mask, dr.minimum(best[j], dr.maximum(best[j - 1], d2)), best[j]))
    return new


def _box_dist2(q, lo, hi):
    """Squared distance from points ``q`` to boxes [lo, hi] (0 inside)."""
    d = dr.maximum(dr.maximum(lo - q, q - hi), 0.0)
    return dr.squared_norm(d)


class ParticleMap:
    """Particles stored in a kd-tree, answering kNN and cylinder-count queries on the device.

    Args:
        positions: particle positions, (N, 3) array-like (float32 after validation), in the
            particles' own coordinates.

    Requires a vectorised Mitsuba variant (``llvm_*`` or ``cuda_*``) to be set; the tree lives in
    that variant's arrays. Device memory is 40 bytes per particle: position (12), split axis (4),
    subtree box (24), packed in one record per node.

    Attributes:
        n: number of particles.
        bbox: ``mi.ScalarBoundingBox3f`` of the particles.
        build_seconds: wall time of the tree build (host) and upload.
    """

    def __init__(self, positions, source: str = "positions"):
        require_variant()
        pts = validate_positions(positions, source=source)
        t0 = time.perf_counter()
        tree = build_heap_kdtree_jit(pts)
        self.n = int(pts.shape[0])
        # One 40-byte record per node, (x, y, z, axis, lo xyz, hi xyz): a visit touches one cache
        # line instead of ten arrays, which decides speed once the tree outgrows the caches.
        rec = np.empty((self.n, _STRIDE), np.float32)
        rec[:, 0:3] = tree.points
        rec[:, 3] = tree.dim
        rec[:, 4:7] = tree.lo
        rec[:, 7:10] = tree.hi
        self._nodes = mi.Float(rec.ravel())
        dr.eval(self._nodes)
        self.build_seconds = time.perf_counter() - t0
        lo, hi = tree.lo[0], tree.hi[0]
        self.bbox = mi.ScalarBoundingBox3f(mi.ScalarPoint3f(lo.tolist()), mi.ScalarPoint3f(hi.tolist()))
        self._spacing = None
        self.perm = tree.perm  # input index of each node's particle (host, for tools and tests)
        self.tree = tree  # host copy (numpy), for building per-cell start nodes

    @property
    def nbytes(self) -> int:
        """Device bytes held by the tree."""
        return self.n * _STRIDE * 4

    def positions_numpy(self) -> np.ndarray:
        """(N, 3) float32 particle positions in node (heap) order."""
        return np.asarray(self._nodes).reshape(self.n, _STRIDE)[:, 0:3].copy()

    def spacing(self) -> float:
        """Mean particle spacing: the median distance from a particle to its nearest other one
        (over up to 4096 evenly picked particles), world units; 0 for a single particle."""
        if self.n < 2:
            return 0.0
        if self._spacing is None:
            pts = self.positions_numpy()[:: max(1, self.n // 4096)]
            _, d2 = self.knn(pts, 2)  # the nearest is the particle itself
            self._spacing = float(np.median(np.asarray(d2)))
        return self._spacing

    def __repr__(self):
        b = self.bbox
        return (f"ParticleMap(n={self.n}, bbox=[{list(b.min)}, {list(b.max)}], "
                f"memory={self.nbytes / 2**20:.1f} MiB)")

    # -- queries -----------------------------------------------------------------------------

    def _check_k(self, k):
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise ValueError(f"knn: k must be an integer, got {k!r}")
        k = int(k)
        if k < 1 or k > MAX_K:
            raise ValueError(f"knn: k={k} is outside [1, {MAX_K}]")
        if k > self.n:
            raise ValueError(f"knn: k={k} is larger than the particle count N={self.n}")
        return k

    def start_nodes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Deepest node whose subtree holds every particle inside each box [lo, hi] ((M, 3)).

        Descends while a box lies strictly on one side of a node's split plane: the node's own
        particle (on the plane) and all of the other side are then outside the box. A kNN
        bounded by a ball inside such a box can start its walk there. Returns (M,) uint32.
        """
        t = self.tree
        node = np.zeros(len(lo), np.int64)
        live = np.ones(len(lo), bool)
        while live.any():  # one pass per tree level, vectorised over boxes
            i = node[live]
            d = t.dim[i].astype(np.int64)
            split = t.points[i, d]
            go_l = hi[live, d] < split
            go_r = lo[live, d] > split
            child = 2 * i + 1 + go_r
            move = (go_l | go_r) & (child < self.n)
            node[np.nonzero(live)[0][move]] = child[move]
            live[np.nonzero(live)[0][~move]] = False
        return node.astype(np.uint32)

    def knn(self, points, k: int, max_radius: float = math.inf, active=True, start=None):
        """Distances to the nearest and the k-th nearest particle of each query point.

        Args:
            points: ``mi.Point3f`` of query points (or (M, 3) numpy), particle coordinates.
            k: neighbour count, 1..64 and at most N.
            max_radius: only particles closer than this count (strictly); bounds the search.
                A scalar, or an ``mi.Float`` per lane.
            active: optional ``mi.Bool`` mask; inactive lanes return ``inf``.
            start: optional per-lane ``mi.UInt32`` node to start from (see ``start_nodes``):
                the caller vouches that its subtree holds every particle within max_radius.

        Returns:
            ``(d_nearest, d_kth)``, two ``mi.Float`` of the query width, in the particles' units.
            ``d_kth`` is ``inf`` where fewer than k particles lie within ``max_radius``, and
            ``d_nearest`` is ``inf`` where none does. Lanes of a per-lane radius that is <= 0
            or NaN find nothing. Squared distances are float32: distances beyond ~1.8e19 read
            as ``inf``.
        """
        k = self._check_k(k)
        if isinstance(max_radius, (int, float, np.floating, np.integer)):
            max_radius = float(max_radius)
            if not max_radius > 0.0:  # also catches NaN
                raise ValueError(f"knn: max_radius must be > 0, got {max_radius!r}")
        q = _as_point3f(points)
        if _reorder_queries(q):
            w = dr.width(q)
            dest = _coherent_order(q, self.bbox)
            qs = dr.zeros(mi.Point3f, w)
            dr.scatter(qs, q, dest)
            act = dr.zeros(mi.Bool, w)
            dr.scatter(act, mi.Bool(active) | dr.zeros(mi.Bool, w), dest)
            if not isinstance(max_radius, float):
                rs = dr.zeros(mi.Float, w)
                dr.scatter(rs, mi.Float(max_radius) + dr.zeros(mi.Float, w), dest)
                max_radius = rs
            if start is not None:
                st = dr.zeros(mi.UInt32, w)
                dr.scatter(st, mi.UInt32(start) + dr.zeros(mi.UInt32, w), dest)
                start = st
            d_near, d_kth = self._knn(qs, k, max_radius, act, start)
            dr.eval(d_near, d_kth)  # one loop kernel for both; two gathers would trace it twice
            return dr.gather(mi.Float, d_near, dest), dr.gather(mi.Float, d_kth, dest)
        return self._knn(q, k, max_radius, active, start)

    def _knn(self, q, k, max_radius, active, start=None):
        (best, r2max), _ = self._walk(q, k, max_radius, active, start, with_index=False)
        d_near = dr.select(active & (best[0] < r2max), dr.sqrt(best[0]), dr.inf)
        d_kth = dr.select(active & (best[k - 1] < r2max), dr.sqrt(best[k - 1]), dr.inf)
        return d_near, d_kth

    def nearest(self, points, k: int, max_radius: float = math.inf, chunk: int = 1 << 16):
        """The k nearest particles of each query point, with their distances (host arrays).

        For building lookup tables, not for kernels. Args as for ``knn`` (scalar radius).

        Returns:
            ``(index, dist)``: (M, k) uint32 node indices (into ``positions_numpy()``; 0xFFFFFFFF
            where fewer than k particles lie within ``max_radius``) and (M, k) float32 distances,
            ascending (``inf`` where missing).
        """
        k = self._check_k(k)
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        idx = np.empty((len(pts), k), np.uint32)
        dist = np.empty((len(pts), k), np.float32)
        for a in range(0, len(pts), chunk):  # bounded memory: 2k state variables per lane
            q = _as_point3f(pts[a:a + chunk])
            (best, r2max), ids = self._walk(q, k, float(max_radius), True, None, with_index=True)
            found = [b < r2max for b in best]
            d = [dr.select(f, dr.sqrt(b), dr.inf) for f, b in zip(found, best)]
            i = [dr.select(f, j, _NONE) for f, j in zip(found, ids)]
            dr.eval(d, i)
            dist[a:a + chunk] = np.stack([np.asarray(x) for x in d], 1)
            idx[a:a + chunk] = np.stack([np.asarray(x) for x in i], 1)
        return idx, dist

    def _walk(self, q, k, max_radius, active, start, with_index):
        """The kNN walk: ((best squared distances ascending, r2max), node indices or None)."""
        # Squared radius, never rounded to 0 (a particle at distance 0 must still count); a lane
        # whose radius is <= 0 or NaN gets 0 and so finds nothing.
        if isinstance(max_radius, float):
            r2max = max(max_radius * max_radius, _TINY)
        else:
            r2max = dr.select(max_radius > 0.0, dr.maximum(dr.square(max_radius), _TINY), 0.0)
        n = self.n
        # All loop state is derived from the query's width (NOTES: width-1 state next to width-N
        # queries gives wrong lanes at top level; inside a symbolic call dr.width is 1 anyway).
        zero_u = dr.zeros(mi.UInt32, dr.width(q))
        zero_f = dr.zeros(mi.Float, dr.width(q))
        best = tuple(zero_f + r2max for _ in range(k))  # squared distances, ascending
        ids = tuple(zero_u + _NONE for _ in range(k)) if with_index else ()
        # The walk starts at `start` (default: the root) and ends on stepping above it.
        curr = zero_u if start is None else zero_u + start
        stop = _parent(curr)
        prev = stop
        active = mi.Bool(active) & (zero_u == 0)
        nb = len(ids)

        def cond(curr, prev, *st):
            return active & (curr != stop)

        def body(curr, prev, *st):
            best, ids = st[:k], st[k:]
            valid = curr < n
            p = _gather_point(self._nodes, curr, 0, valid)
            axis = dr.gather(mi.Float, self._nodes, curr * _STRIDE + 3, valid)
            parent = _parent(curr)
            from_parent = prev == parent
            # Process the node's particle on the way down: insert into the sorted k-best list.
            d2 = dr.squared_norm(p - q)
            ins = from_parent & (d2 < best[k - 1])
            if nb:  # with indices: a select network that moves each pair together
                new, nid = [], []
                for j in range(k):
                    here = ins & (d2 < best[j])
                    if j == 0:
                        new.append(dr.select(here, d2, best[0]))
                        nid.append(dr.select(here, curr, ids[0]))
                    else:
                        shift = ins & (d2 < best[j - 1])
                        new.append(dr.select(shift, best[j - 1], dr.select(here, d2, best[j])))
                        nid.append(dr.select(shift, ids[j - 1], dr.select(here, curr, ids[j])))
            else:
                new, nid = insert_sorted(best, d2, ins), []
            r2 = new[k - 1]
            # Close child: the side of the split plane the query lies on.
            diff = dr.select(axis == 0, q.x - p.x, dr.select(axis == 1, q.y - p.y, q.z - p.z))
            right_close = mi.UInt32(dr.select(diff >= 0.0, 1, 0))
            close = 2 * curr + 1 + right_close
            far = 2 * curr + 2 - right_close
            from_close = prev == close
            target = dr.select(from_parent, close, far)
            want = (from_parent | from_close) & (target < n)
            lo = _gather_point(self._nodes, target, 4, want)
            hi = _gather_point(self._nodes, target, 7, want)
            down = want & (_box_dist2(q, lo, hi) < r2)
            # Close child culled on the way down: pretend we came back from it, try the far one
            # (a leaf has neither, so it goes straight up: half the nodes visited are leaves).
            retry = from_parent & ~down & (2 * curr + 1 < n)
            nxt = dr.select(down, target, dr.select(retry, curr, parent))
            prv = dr.select(retry, close, curr)
            return (nxt, prv, *new, *nid)

        labels = ("curr", "prev") + tuple(f"best{j}" for j in range(k)) + tuple(f"id{j}" for j in range(nb))
        state = dr.while_loop(state=(curr, prev) + best + ids, cond=cond, body=body,
                              labels=labels, label="pm_medium.knn")
        return (state[2:2 + k], r2max), (state[2 + k:] if nb else None)

    def count_in_cylinder(self, origin, direction, t_min, t_max, radius: float, active=True):
        """Number of particles in a finite cylinder around each ray (the paper's range search).

        A particle p counts when its distance to the ray's axis is below ``radius`` and its
        projection ``t = dot(p - origin, direction)`` lies in ``[t_min, t_max]``.

        Args:
            origin, direction: ``mi.Point3f`` / ``mi.Vector3f`` (or (M, 3) numpy); ``direction``
                must be unit length. Particle coordinates.
            t_min, t_max: ``mi.Float`` (or scalars), per lane; an empty range counts nothing.
            radius: cylinder radius (scalar, > 0), particle units.
            active: optional ``mi.Bool`` mask; inactive lanes count 0.

        Returns:
            ``mi.UInt32`` counts, of the query width.
        """
        radius = float(radius)
        if not radius > 0.0 or math.isinf(radius):
            raise ValueError(f"count_in_cylinder: radius must be finite and > 0, got {radius!r}")
        o = _as_point3f(origin)
        d = mi.Vector3f(_as_point3f(direction))
        w = max(dr.width(o), dr.width(d), dr.width(t_min), dr.width(t_max))
        zero_u = dr.zeros(mi.UInt32, w)
        t_min = mi.Float(t_min) + dr.zeros(mi.Float, w)
        t_max = mi.Float(t_max) + dr.zeros(mi.Float, w)
        r2 = radius * radius
        n = self.n
        # Slab test against boxes grown by the radius: a conservative cull, exact per-particle
        # test below.
        active = mi.Bool(active) & (zero_u == 0) & (t_min <= t_max)

        def box_hit(lo, hi):
            # Boxes grown by the radius hold every point within `radius` of the box.
            tn, tf = ray_box(o, d, lo - radius, hi + radius)
            return dr.maximum(tn, t_min) <= dr.minimum(tf, t_max)

        def cond(curr, prev, count):
            return active & (curr != _NONE)

        def body(curr, prev, count):
            valid = curr < n
            p = _gather_point(self._nodes, curr, 0, valid)
            parent = _parent(curr)
            from_parent = prev == parent
            v = p - o
            t = dr.dot(v, d)
            perp = v - t * d
            inside = from_parent & (t >= t_min) & (t <= t_max) & (dr.squared_norm(perp) < r2)
            count = dr.select(inside, count + 1, count)
            left = 2 * curr + 1
            from_left = prev == left
            target = dr.select(from_parent, left, left + 1)
            want = (from_parent | from_left) & (target < n)
            lo = _gather_point(self._nodes, target, 4, want)
            hi = _gather_point(self._nodes, target, 7, want)
            down = want & box_hit(lo, hi)
            retry = from_parent & ~down & (left < n)
            nxt = dr.select(down, target, dr.select(retry, curr, parent))
            prv = dr.select(retry, left, curr)
            return nxt, prv, count

        _, _, count = dr.while_loop(state=(zero_u, zero_u + _NONE, zero_u), cond=cond, body=body,
                                    labels=("curr", "prev", "count"), label="pm_medium.cylinder")
        return count


def ray_box(o, d, lo, hi):
    """Slab test: the parameter interval (t_near, t_far) of the line o + t d inside [lo, hi].

    Empty when t_near > t_far. A zero direction component keeps the whole line (inside the
    slab) or none of it. Pure Dr.Jit, so it works in every variant (Mitsuba 3.9's
    ``BoundingBox3f.ray_intersect`` rejects its own arguments after a variant switch).
    """
    inv_d = dr.rcp(d)
    t0 = (lo - o) * inv_d
    t1 = (hi - o) * inv_d
    near = dr.minimum(t0, t1)
    far = dr.maximum(t0, t1)
    for a in range(3):
        par = d[a] == 0.0
        inside = (o[a] >= lo[a]) & (o[a] <= hi[a])
        near[a] = dr.select(par, dr.select(inside, -dr.inf, dr.inf), near[a])
        far[a] = dr.select(par, dr.select(inside, dr.inf, -dr.inf), far[a])
    return dr.max(near), dr.min(far)


def _morton_cell(q, bbox: mi.ScalarBoundingBox3f, bits: int = _SORT_BITS):
    """Morton index (UInt32, ``3*bits`` bits) of the grid cell of ``q`` over ``bbox``, clamped."""
    res = 1 << bits
    extent = dr.maximum(mi.ScalarVector3f(bbox.extents()), 1e-30)
    rel = (q - mi.ScalarPoint3f(bbox.min)) / extent
    code = dr.zeros(mi.UInt32, dr.width(q))
    for a in range(3):
        c = mi.UInt32(dr.clip(mi.Int32(dr.floor(rel[a] * res)), 0, res - 1))
        for b in range(bits):  # interleave the bits of the three cell coordinates
            code |= ((c >> b) & 1) << (3 * b + a)
    return code


def _coherent_order(q, bbox):
    """Destination slot of each query when queries are grouped by Morton cell (counting sort).

    Neighbouring lanes of a SIMD packet then walk the same part of the tree: measured 2.4x faster
    for 1M random queries. Only at top level; inside a symbolic call lanes cannot be reordered.
    """
    cell = _morton_cell(q, bbox)
    counts = dr.zeros(mi.UInt32, 1 << (3 * _SORT_BITS))
    rank = dr.scatter_inc(counts, cell)
    dr.eval(rank)  # a scatter_inc result must be materialised before other kernels use it
    start = dr.prefix_sum(counts)  # exclusive
    return dr.gather(mi.UInt32, start, cell) + rank


def _reorder_queries(q):
    """Whether to reorder: a large direct call (not traced inside a symbolic call or loop)."""
    return (not dr.flag(dr.JitFlag.SymbolicScope)) and dr.width(q) >= _SORT_MIN_WIDTH


def _as_point3f(x):
    """``mi.Point3f`` from a Dr.Jit 3-vector or an (M, 3) / (3,) numpy array."""
    if isinstance(x, np.ndarray):
        a = np.asarray(x, dtype=np.float32)
        if a.ndim == 1 and a.shape == (3,):
            return mi.Point3f(*(float(v) for v in a))
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"query points must have shape (M, 3), got {a.shape}")
        return mi.Point3f(*(np.ascontiguousarray(a[:, d]) for d in range(3)))
    return mi.Point3f(x)
