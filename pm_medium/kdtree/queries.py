"""The particle map: particles in a left-balanced kd-tree, with Dr.Jit queries.

Both queries are array programs over many query points at once, each the one stack-free walk of
``traversal.walk`` with its own visit and cull: kNN culls subtrees whose box is farther than the
current k-th distance, the cylinder count those whose box (grown by the radius) the ray segment
misses. Culling by subtree boxes rather than split planes alone is what keeps queries far from a
clustered gas cheap: a split plane says little about where a subtree's particles are.
"""

from __future__ import annotations

import math
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from .._env import require_variant
from .._gather import hardware_gathers
from .._scatter import scatters_in_one_kernel
from ..geometry import as_point3f, box_dist2, coherent_order, ray_box, reorder_queries
from ..particles import validate_positions
from .build_jit import build_tree
from .traversal import (
    WideKeys,
    insert_keys,
    insert_sorted,
    key_distance,
    key_index,
    walk,
)

TINY = 1.1754944e-38  # smallest normal float32: a squared radius never rounds to 0
NONE = 0xFFFFFFFF  # "no particle" index
MAX_K = 64


def check_k(k) -> int:
    """``k`` as an int if it is a valid neighbour count (1..MAX_K), else ValueError naming the
    value. It may exceed a map's particle count: the missing neighbours are infinitely far,
    as those beyond a search's ``max_radius`` are (scipy's cKDTree answers so too)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise ValueError(f"knn: k must be an integer, got {k!r}")
    k = int(k)
    if k < 1 or k > MAX_K:
        raise ValueError(f"knn: k={k} is outside [1, {MAX_K}]")
    return k


class ParticleMap:
    """Particles stored in a kd-tree, answering kNN and cylinder-count queries on the device.

    Args:
        positions: particle positions, (N, 3) array-like (float32 after validation), in the
            particles' own coordinates.
        layout: the tree's device layout, ``"fast"`` (32 bytes per particle) or ``"compact"``
            (about 17.5 bytes per particle, slower walks): see ``traversal``.

    Requires a vectorised Mitsuba variant (``llvm_*`` or ``cuda_*``) to be set; the tree lives in
    that variant's arrays.

    Attributes:
        n: number of particles.
        bbox: ``mi.ScalarBoundingBox3f`` of the particles.
        build_seconds: wall time of the tree build and upload, until the device has finished.
    """

    def __init__(self, positions, source: str = "positions", layout: str = "fast"):
        require_variant()
        pts = validate_positions(positions, source=source, copy=False)  # read, never kept
        t0 = time.perf_counter()
        self._tree, root, perm = build_tree(pts, layout)
        self.n = int(pts.shape[0])
        self._n = self._tree.n  # opaque: a new map of another size reuses kernels
        root = np.asarray(root)  # the particles' box, read alone (6 floats)
        # Taken after that read, which waits for the device: the build's kernels run
        # asynchronously, and before it this read 0.16 s of a 3.6 s build at 10M.
        self.build_seconds = time.perf_counter() - t0
        lo, hi = root[:3], root[3:]
        self.bbox = mi.ScalarBoundingBox3f(mi.ScalarPoint3f(lo.tolist()), mi.ScalarPoint3f(hi.tolist()))
        self._spacing = None
        self.perm = np.array(perm, dtype=np.uint32)  # input index of each node's particle (host)

    @property
    def layout(self) -> str:
        """The tree's device layout (``"fast"`` or ``"compact"``)."""
        return self._tree.layout

    @property
    def nbytes(self) -> int:
        """Device bytes held by the tree."""
        return self._tree.nbytes

    def positions(self):
        """``mi.Point3f`` of the N particle positions in node (heap) order, on the device."""
        return self._tree.record(dr.arange(mi.UInt32, self.n), True)[0]

    def positions_numpy(self) -> np.ndarray:
        """(N, 3) float32 particle positions in node (heap) order."""
        return self._tree.points_numpy()

    def spacing(self) -> float:
        """Mean particle spacing: the median distance from a particle to its nearest other one
        (over up to 4096 evenly picked particles), world units; 0 for a single particle."""
        if self.n < 2:
            return 0.0
        if self._spacing is None:
            # The sampled nodes alone, read on the device (not a host copy of every record).
            pts = self._tree.record(dr.arange(mi.UInt32, 0, self.n, max(1, self.n // 4096)), True)[0]
            _, d2 = self.knn(pts, 2)  # the nearest is the particle itself
            self._spacing = float(np.median(np.asarray(d2)))
        return self._spacing

    def __repr__(self):
        b = self.bbox
        return (
            f"ParticleMap(n={self.n}, bbox=[{list(b.min)}, {list(b.max)}], layout={self.layout}, "
            f"memory={self.nbytes / 2**20:.1f} MiB)"
        )

    # -- queries -----------------------------------------------------------------------------

    def check_k(self, k) -> int:
        """``k`` as an int if it is a valid neighbour count for this map (see ``check_k``)."""
        return check_k(k)

    def start_nodes(self, lo: np.ndarray, hi: np.ndarray, limit: int = NONE) -> np.ndarray:
        """Deepest node whose subtree holds every particle inside each box [lo, hi] ((M, 3)).

        Descends while a box lies strictly on one side of a node's split plane: the node's own
        particle (on the plane) and all of the other side are then outside the box. A kNN
        bounded by a ball inside such a box can start its walk there. Returns (M,) uint32, each
        below ``limit`` (the descent stops above it: ``2**L - 1`` keeps the top L levels).
        Boxes are rounded outwards to float32 (never losing a particle on their faces).
        """
        lo = np.nextafter(np.asarray(lo, np.float32), np.float32(-np.inf))
        hi = np.nextafter(np.asarray(hi, np.float32), np.float32(np.inf))
        if lo.size == 0:  # no boxes (a width-0 loop would mix widths 0 and 1)
            return np.zeros(0, np.uint32)
        return np.asarray(self.start_nodes_device(as_point3f(lo), as_point3f(hi), limit)).astype(np.uint32)

    def start_nodes_device(self, lo, hi, limit: int = NONE):
        """``start_nodes`` of boxes given as ``mi.Point3f`` corners (at least one box), on the
        device: ``mi.UInt32``. The caller rounds the boxes outwards; they are taken as they are."""
        zero = dr.zeros(mi.UInt32, max(dr.width(lo), dr.width(hi)))
        tree, n = self._tree, dr.minimum(self._n, dr.opaque(mi.UInt32, min(int(limit), NONE)))

        def body(node, live):  # one tree level per step, every box at once
            p, axis = tree.record(node, live)
            split = dr.select(axis == 0, p.x, dr.select(axis == 1, p.y, p.z))
            b_lo = dr.select(axis == 0, lo.x, dr.select(axis == 1, lo.y, lo.z))
            b_hi = dr.select(axis == 0, hi.x, dr.select(axis == 1, hi.y, hi.z))
            go_l, go_r = b_hi < split, b_lo > split
            child = 2 * node + 1 + mi.UInt32(go_r)
            move = live & (go_l | go_r) & (child < n)
            return dr.select(move, child, node), move

        node, _ = dr.while_loop(
            state=(zero, zero == 0), cond=lambda node, live: live, body=body, label="pm_medium.start_nodes"
        )
        return node

    def knn(self, points, k: int, max_radius: float = math.inf, active=True, start=None):
        """Distances to the nearest and the k-th nearest particle of each query point.

        Args:
            points: ``mi.Point3f`` of query points (or (M, 3) numpy), particle coordinates.
            k: neighbour count, 1..64 (beyond N the missing neighbours are at ``inf``).
            max_radius: only particles closer than this count (strictly); bounds the search.
                A scalar, or an ``mi.Float`` per lane.
            active: optional ``mi.Bool`` mask; inactive lanes return ``inf``.
            start: optional per-lane ``mi.UInt32`` node to start from (see ``start_nodes``):
                the caller vouches that its subtree holds every particle within max_radius.

        Returns:
            ``(d_nearest, d_kth)``, two ``mi.Float`` of the query width, in the particles' units.
            ``d_kth`` is ``inf`` where fewer than k particles lie within ``max_radius`` (or
            exist), and
            ``d_nearest`` is ``inf`` where none does. Lanes of a per-lane radius that is <= 0
            or NaN find nothing. Squared distances are float32: distances beyond ~1.8e19 read
            as ``inf``.
        """
        k = self.check_k(k)
        if isinstance(max_radius, (int, float, np.floating, np.integer)):
            max_radius = float(max_radius)
            if not max_radius > 0.0:  # also catches NaN
                raise ValueError(f"knn: max_radius must be > 0, got {max_radius!r}")
        q = as_point3f(points)
        if dr.width(q) == 0:  # no queries: empty answers, not a width-0 loop
            return mi.Float(), mi.Float()
        if reorder_queries(q):
            w = dr.width(q)
            dest = coherent_order(q, self.bbox)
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
            with hardware_gathers():  # the walk's masks vary by lane (see pm_medium._gather)
                d_near, d_kth = self._knn(qs, k, max_radius, act, start)
                dr.eval(d_near, d_kth)  # one loop kernel for both; two gathers would trace it twice
            return dr.gather(mi.Float, d_near, dest), dr.gather(mi.Float, d_kth, dest)
        return self._knn(q, k, max_radius, active, start)

    def _knn(self, q, k, max_radius, active, start=None):
        best, r2max = self._walk(q, k, max_radius, active, start)
        d_near = dr.select(active & (best[0] < r2max), dr.sqrt(best[0]), dr.inf)
        d_kth = dr.select(active & (best[k - 1] < r2max), dr.sqrt(best[k - 1]), dr.inf)
        return d_near, d_kth

    def nearest_keys(self, points, k: int, max_radius: float = math.inf, keys=WideKeys):
        """The k nearest particles of each query point as sort keys, on the device.

        For building lookup tables on the device. Args as for ``knn`` (a scalar radius, or an
        ``mi.Float`` per lane); ``keys``: ``WideKeys`` (exact) or, for maps of fewer than
        ``CompactKeys.limit`` particles, a ``CompactKeys(r2)`` with r2 at least every lane's
        squared radius (the k smallest 32-bit keys, nearest to within 2^-8 of d^2).

        Returns:
            A tuple of k key arrays of the query width, ascending: key j of a lane is its j-th
            neighbour's squared float32 distance (bits) with its node index (read them with
            ``keys.index``, ``keys.d2_lo`` and ``keys.d2_hi``). Where fewer than j + 1
            particles lie within ``max_radius`` the index reads ``NONE``.
        """
        k = self.check_k(k)
        if self.n >= keys.limit:
            raise ValueError(f"nearest_keys: these keys hold node indices below {keys.limit}; the map has {self.n}")
        q = as_point3f(points)
        if dr.width(q) == 0:
            return tuple(type(keys.top())() for _ in range(k))
        radius = max_radius if isinstance(max_radius, mi.Float) else float(max_radius)
        best, _ = self._walk(q, k, radius, True, None, keys=keys)
        return tuple(best)

    def nearest(self, points, k: int, max_radius: float = math.inf, chunk: int = 1 << 16):
        """The k nearest particles of each query point, with their distances (host arrays).

        Args as for ``knn`` (scalar radius); ``chunk`` queries per kernel bound the memory of
        the k keys per lane.

        Returns:
            ``(index, dist)``: (M, k) uint32 node indices (into ``positions_numpy()``; 0xFFFFFFFF
            where fewer than k particles lie within ``max_radius``) and (M, k) float32 distances,
            ascending (``inf`` where missing).
        """
        k = self.check_k(k)
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        idx = np.empty((len(pts), k), np.uint32)
        dist = np.empty((len(pts), k), np.float32)
        for a in range(0, len(pts), chunk):
            with hardware_gathers():
                keys = self.nearest_keys(pts[a : a + chunk], k, max_radius)
                dr.eval(keys)  # the walk alone: fused with the scatters below it ran 40x longer
            # Row-major on the device (one contiguous read each instead of k arrays stacked).
            m = dr.width(keys[0])
            ids, d = dr.empty(mi.UInt32, m * k), dr.empty(mi.Float, m * k)
            at = dr.arange(mi.UInt32, m) * k

            def write(ids=ids, d=d, at=at, keys=keys):
                for j, key in enumerate(keys):
                    i = key_index(key)
                    dr.scatter(ids, i, at + j)
                    dr.scatter(d, dr.select(i == NONE, dr.inf, dr.sqrt(key_distance(key))), at + j)

            scatters_in_one_kernel(write)  # one kernel for the 2k scatters, not 2k
            dr.eval(ids, d)
            idx[a : a + chunk] = np.asarray(ids).reshape(m, k)
            dist[a : a + chunk] = np.asarray(d).reshape(m, k)
        return idx, dist

    def _walk(self, q, k, max_radius, active, start, keys=None):
        """The kNN walk: (best squared distances ascending, r2max); or, with a key codec ``keys``
        (``WideKeys``, ``CompactKeys``), (best keys ascending, r2max), a key being a squared
        distance's float bits with a node index (a missing entry's index is ``NONE``)."""
        # Squared radius, never rounded to 0 (a particle at distance 0 must still count); a lane
        # whose radius is <= 0 or NaN gets 0 and so finds nothing.
        if isinstance(max_radius, float):
            r2max = max(max_radius * max_radius, TINY)
        else:
            r2max = dr.select(max_radius > 0.0, dr.maximum(dr.square(max_radius), TINY), 0.0)
        # All loop state is derived from the query's width (NOTES: width-1 state next to width-N
        # queries gives wrong lanes at top level; inside a symbolic call dr.width is 1 anyway).
        zero_u = dr.zeros(mi.UInt32, dr.width(q))
        zero_f = dr.zeros(mi.Float, dr.width(q))
        tree = self._tree
        if keys is not None:
            best = tuple(keys.make(zero_f + r2max, zero_u + NONE) for _ in range(k))
            radius2 = keys.d2_hi  # a key's d^2 is at most this: culls keep what could insert
        else:
            best = tuple(zero_f + r2max for _ in range(k))  # squared distances, ascending
            radius2 = lambda b: b  # noqa: E731

        def visit(curr, p, arrived, *best):
            # The node's particle, on the way down: into the sorted k-best list.
            d2 = dr.squared_norm(p - q)
            ins = arrived & (d2 < radius2(best[k - 1]))
            if keys is None:
                return insert_sorted(best, d2, ins)
            return insert_keys(best, keys.make(d2, curr), ins, keys.top())

        def cull(lo, hi, *best):
            return box_dist2(q, lo, hi) < radius2(best[k - 1])

        def close_right(curr, p, axis):
            # The close child is on the query's side of the split plane.
            diff = dr.select(axis == 0, q.x - p.x, dr.select(axis == 1, q.y - p.y, q.z - p.z))
            return mi.UInt32(dr.select(diff >= 0.0, 1, 0))

        labels = tuple(f"best{j}" for j in range(k))
        state = walk(
            tree,
            best,
            visit,
            cull,
            close_right,
            start,
            mi.Bool(active) & (zero_u == 0),
            labels=labels,
            label="pm_medium.knn",
        )
        return state, r2max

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
        o = as_point3f(origin)
        d = mi.Vector3f(as_point3f(direction))
        w = max(dr.width(o), dr.width(d), dr.width(t_min), dr.width(t_max))
        if min(dr.width(o), dr.width(d)) == 0:  # no rays: no counts, not a width-0 loop
            return mi.UInt32()
        zero_u = dr.zeros(mi.UInt32, w)
        t_min = mi.Float(t_min) + dr.zeros(mi.Float, w)
        t_max = mi.Float(t_max) + dr.zeros(mi.Float, w)
        # Opaque (kernel parameters): the default radius changes with every rebuilt map.
        r2 = dr.opaque(mi.Float, radius * radius)
        rad = dr.opaque(mi.Float, radius)
        active = mi.Bool(active) & (zero_u == 0) & (t_min <= t_max)

        def visit(curr, p, arrived, count):
            v = p - o
            t = dr.dot(v, d)
            perp = v - t * d
            inside = arrived & (t >= t_min) & (t <= t_max) & (dr.squared_norm(perp) < r2)
            return (dr.select(inside, count + 1, count),)

        def cull(lo, hi, count):
            # Slab test against the box grown by the radius, which holds every point within
            # `radius` of the box: conservative; the visit tests each particle exactly.
            tn, tf = ray_box(o, d, lo - rad, hi + rad)
            return dr.maximum(tn, t_min) <= dr.minimum(tf, t_max)

        (count,) = walk(
            self._tree, (zero_u,), visit, cull, active=active, labels=("count",), label="pm_medium.cylinder"
        )
        return count
