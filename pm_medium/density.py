"""Eq. 4 density over a particle map, with an upper-bound grid that makes lookups cheap.

Rendering asks for the density everywhere in the medium's box, mostly where there is almost no
gas. ``ParticleDensity`` answers those points from a coarse grid and searches the tree only where
the gas is. Per cell (centre c, half-diagonal h) one kNN query at c gives, by the triangle
inequality (the k-th neighbour distance is 1-Lipschitz), for every x in the cell:

    d_nearest(x) >= d_nearest(c) - h,    d_k(x) >= d_k(c) - h,    d_k(x) <= d_k(c) + h.

The first two give an upper bound U of eq. 4 over the cell (a tight majorant, and cells with
U <= eps need no search at all); the last bounds the search radius of any lookup in the cell, so
dense cells search a small ball from the start. Cells where lookups are frequent also keep the K
nearest particles of their centre: a lookup there tests those K (fewer, with an early exit) and
needs the tree only when a certificate (below) fails, which makes lookups inside a renderer's
kernel 2-3x cheaper, at about 4 K bytes per such cell. Searches never go beyond R = ln(1/eps)/k2, where
both terms of eq. 4 are below eps. The neglected density is therefore below ``eps`` (default 1e-4)
of eq. 4's peak of 1, everywhere.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .equations import density, negligible_radius
from .particlemap import ParticleMap, _reorder_queries, insert_sorted

EPS = 1e-4  # neglected fraction of eq. 4's peak (documented bound)
CANDIDATES = 48  # default particles stored per cell for certified lookups (0: none)
MAX_CANDIDATES = 63  # the table build asks the tree for K + 1 <= 64 neighbours
TABLE_MIN_Q = 0.03  # cells whose bound is below this fraction of the max keep no table
_CERT_SLACK = 1.0 - 1e-5  # float32 slack on the certificate and the early exit
_STEP = 4  # table candidates tested per loop step (indices read as one packet)
_WALK_SLACK = 1.0 + 1e-5  # a radius just above a found k-th distance keeps that neighbour
_RADIUS_MARGIN = 1.0 + 1e-4  # float32 slack so a bounded search never loses the k-th neighbour


def _hash01(p):
    """A uniform number in [0, 1) from the bits of a point (murmur3's 32-bit finaliser)."""
    bits = [dr.reinterpret_array(mi.UInt32, c) for c in (p.x, p.y, p.z)]
    h = bits[0] ^ (bits[1] * 0x9E3779B9) ^ (bits[2] * 0x85EBCA6B)
    h ^= h >> 16
    h *= 0x85EBCA6B
    h ^= h >> 13
    h *= 0xC2B2AE35
    h ^= h >> 16
    return mi.Float(h >> 8) * (1.0 / (1 << 24))


def default_resolution(n_particles: int) -> int:
    """Grid cells along the box's longest axis for ``n_particles``: about 3.5 N^(1/3), 32..128.

    Finer cells bound eq. 4 more tightly, so fewer thinned lookups search (spiral, 20k: mean
    bound/max 0.060 at 54 cells, 0.045 at 96, 0.041 at 128) at a build cost of one kNN per cell
    (0.06 s, 0.57 s, 0.97 s there).
    """
    return int(min(128, max(32, round(3.5 * n_particles ** (1.0 / 3.0)))))


def default_candidates(neighbors: int) -> int:
    """Table size K for ``neighbors``: 48, at least ``neighbors``; 0 when that exceeds 63.

    Chosen by an exploratory sweep on the smoke plume (100k particles, volpath at 128 x 128, 16
    spp; ad-hoc timings, not a benchmark in scripts/): with one candidate per loop step K = 32,
    48, 63 took 5.4, 4.4 and 4.1 s against 11.8 s without tables; with four per step 48 and 60
    took 3.74 and 3.69 s, so more than 48 buys little. 48 certifies 94% of the searching lookups.
    """
    k = max(CANDIDATES, int(neighbors))
    return k if k <= MAX_CANDIDATES else 0


class ParticleDensity:
    """The density rho(x) of eq. 4 (values in [0, 1]) over a particle map, in world space.

    Args:
        pmap: the particles' ``ParticleMap`` (world coordinates).
        neighbors: N of eq. 4 (d_farthest is the N-th neighbour distance), 1..64, <= particles.
        k2: falloff of eq. 4, inverse world units, > 0.
        w1: weight of the nearest-particle term, in [0, 1]; w2 = 1 - w1.
        resolution: grid cells along the longest axis (None: ``default_resolution``).
        eps: neglected fraction of the peak; sets the padding and the search radius.
        use_grid: False disables the grid's early-out and per-cell radius (reference mode).
        bounded: False searches without any radius (the naive reference); implies no grid.
        candidates: K, particles kept per busy grid cell for table lookups (0: tree only;
            else neighbors..63; None: ``default_candidates``); about 4 K bytes per such cell
            (see ``_build_table``).

    Attributes:
        bbox: ``mi.ScalarBoundingBox3f``, the particles' bounds padded by R = ln(1/eps)/k2:
            outside it the density is below ``eps``.
        radius: R, world units.
        res: grid resolution (3 ints, x y z).
        max_bound: the largest cell upper bound, a conservative max of rho over the box.
        table_cells, table_bytes: cells with a candidate table, and the tables' device bytes.
    """

    def __init__(self, pmap: ParticleMap, neighbors: int = 8, k2: float = 30.0, w1: float = 0.5,
                 resolution: int | None = None, eps: float = EPS, use_grid: bool = True,
                 bounded: bool = True, candidates: int | None = None):
        self.pmap = pmap
        self.neighbors = pmap._check_k(neighbors)
        self.k2, self.w1, self.eps = float(k2), float(w1), float(eps)
        self.use_grid = bool(use_grid and bounded)
        self.bounded = bool(bounded)
        self.radius = negligible_radius(self.k2, self.eps)
        pad = mi.ScalarVector3f(self.radius)
        self.bbox = mi.ScalarBoundingBox3f(pmap.bbox.min - pad, pmap.bbox.max + pad)
        ext = np.asarray(self.bbox.extents(), dtype=np.float64)
        longest = int(resolution or default_resolution(pmap.n))
        self.res = np.maximum(1, np.ceil(longest * ext / ext.max()).astype(int))
        self.cell = ext / self.res
        if candidates is None:
            candidates = default_candidates(self.neighbors)
        if isinstance(candidates, bool) or not isinstance(candidates, (int, np.integer)) or not (
                candidates == 0 or self.neighbors <= candidates <= MAX_CANDIDATES):
            raise ValueError(f"candidates={candidates!r} must be 0 (no tables) or an integer in "
                             f"[neighbors={self.neighbors}, {MAX_CANDIDATES}]")
        self.candidates = int(candidates) if self.use_grid else 0
        self._build_table(self._build_grid())

    # -- grid ---------------------------------------------------------------------------------

    def _build_grid(self):
        """The bound grid: per cell the bound U, the search radius and the start node."""
        centres = self._centres(np.arange(int(np.prod(self.res))))
        h = 0.5 * float(np.linalg.norm(self.cell)) * _RADIUS_MARGIN
        dn, dk = self.pmap.knn(centres, self.neighbors, max_radius=self.radius + h)
        # No neighbour within R + h of c means none within R of any x in the cell: that term is
        # at most its weight * eps there, and counting it so keeps U above the *true* density.
        far = self.radius + h
        dn = np.where(np.isfinite(dn := np.asarray(dn, np.float64)), dn, far)
        dk = np.where(np.isfinite(dk := np.asarray(dk, np.float64)), dk, far)
        upper = density(np.maximum(dn - h, 0.0), np.maximum(dk - h, 0.0), self.k2, self.w1)
        search = np.minimum(self.radius, (dk + h) * _RADIUS_MARGIN)
        # Cells where even the bound is negligible get radius 0: no search at all.
        search = np.where(upper <= self.eps * (1.0 + 1e-6), 0.0, search)
        self.upper_np = upper.astype(np.float32)
        # The true maximum sits at a particle in the densest spot: rho = w1 + w2 exp(-k2 d_N) there,
        # so this bound (within exp(k2 h) on the second term) is tight; refining it with
        # subcells was tried and gained under 5% on the scenes here.
        self.max_bound = float(upper.max()) if upper.size else 0.0
        # Start node per cell: the deepest subtree holding every particle within the search
        # radius of any point of the cell, so searches skip the tree's top levels.
        start = np.zeros(len(search), np.uint32)
        live = search > 0
        half = 0.5 * self.cell
        grow = (search[live] * _RADIUS_MARGIN)[:, None] + half[None, :]
        start[live] = self.pmap.start_nodes(centres[live] - grow, centres[live] + grow)
        self._upper = mi.Float(self.upper_np)
        search = search.astype(np.float32)
        self._search = mi.Float(search)
        self._start = mi.UInt32(start)
        dr.eval(self._upper, self._search, self._start)
        self._lo = mi.ScalarPoint3f(self.bbox.min)
        self._inv_cell = mi.ScalarVector3f((1.0 / self.cell).tolist())
        self._cell = mi.ScalarVector3f(self.cell.tolist())
        self._res = mi.ScalarVector3i([int(v) for v in self.res])
        return search  # per-cell search radii (host, float32), for the tables

    def _build_table(self, search):
        """Per-cell candidate tables: the K nearest particles of each cell's centre.

        For a point x at distance r from its cell's centre c, every particle outside the table
        is at least D - r from x, D being the centre's (K+1)-th neighbour distance. So when the
        k-th nearest table particle is closer than D - r, the table's k nearest are the true
        ones (the *certificate*) and the lookup needs no tree walk: K distance tests at most,
        in sorted order with an early exit. Points the table cannot certify search the tree.
        Only cells holding most of the searches get a table (bound >= TABLE_MIN_Q of the
        max: 97-98% of them on the spiral and the plume), which keeps its memory near 4 K bytes per
        such cell.
        """
        self.table_cells = 0
        self.table_bytes = 0
        K = min(self.candidates, self.pmap.n)
        if K < self.neighbors or self.max_bound <= 0.0:
            self.candidates = 0
            return
        cells = np.nonzero((search > 0) & (self.upper_np >= TABLE_MIN_Q * self.max_bound))[0]
        self.table_cells = len(cells)
        if len(cells) == 0:
            self.candidates = 0
            return
        h = 0.5 * float(np.linalg.norm(self.cell))
        reach = float(search[cells].max()) + h  # nothing farther can matter to any lookup
        ids, dist = self.pmap.nearest(self._centres(cells), min(K + 1, self.pmap.n), max_radius=reach)
        # D: every particle outside the table is at least this far from the centre.
        cert = dist[:, K] if K < self.pmap.n else np.full(len(cells), np.inf, np.float32)
        cert = np.where(np.isfinite(cert), cert, reach).astype(np.float32)
        table = ids[:, :K].copy()
        if K % _STEP:  # lookups read candidates _STEP at a time
            pad = np.full((len(cells), _STEP - K % _STEP), 0xFFFFFFFF, np.uint32)
            table = np.concatenate([table, pad], 1)
        table[table == 0xFFFFFFFF] = self.pmap.n  # a far sentinel particle: never inserted
        slot = np.full(len(search), 0xFFFFFFFF, np.uint32)
        slot[cells] = np.arange(len(cells), dtype=np.uint32)
        pos = np.zeros((self.pmap.n + 1, 4), np.float32)
        pos[:-1, :3] = self.pmap.positions_numpy()
        pos[-1, :3] = 1e18
        self._table = mi.UInt32(table.ravel())
        self._cert = mi.Float(cert)
        self._slot = mi.UInt32(slot)
        self._pos4 = mi.Float(pos.ravel())
        dr.eval(self._table, self._cert, self._slot, self._pos4)
        self._abs_slack = 1e-5 * float(self.cell.min())
        self._steps = table.shape[1] // _STEP
        self.candidates = K
        self.table_bytes = table.nbytes + cert.nbytes + slot.nbytes + pos.nbytes

    def _centres(self, cells):
        """(M, 3) float32 world centres of grid cells ``cells`` (flat indices, x fastest)."""
        rx, ry, _ = (int(v) for v in self.res)
        ijk = np.stack([cells % rx, (cells // rx) % ry, cells // (rx * ry)], 1).astype(np.float64)
        return (np.asarray(self.bbox.min, np.float64) + (ijk + 0.5) * self.cell).astype(np.float32)

    def cell_coords(self, p):
        """Integer grid coordinates (mi.Vector3i, unclamped) of world points ``p``."""
        return mi.Vector3i(dr.floor((p - self._lo) * self._inv_cell))

    def cell_index(self, p):
        """(UInt32 cell index, Bool inside box) of world points ``p`` (mi.Point3f)."""
        c = self.cell_coords(p)
        inside = dr.all((c >= 0) & (c < self._res))
        c = dr.clip(c, 0, self._res - 1)
        idx = mi.UInt32((c.z * self._res.y + c.y) * self._res.x + c.x)
        return idx, inside

    def upper_bound(self, p, active=True):
        """Upper bound of rho over the grid cell holding each world point ``p`` (0 outside)."""
        idx, inside = self.cell_index(p)
        return dr.select(inside, dr.gather(mi.Float, self._upper, idx, active & inside), 0.0)

    # -- lookups --------------------------------------------------------------------------------

    def eval(self, p, active=True):
        """Eq. 4 density at world points ``p`` (mi.Point3f) -> mi.Float in [0, 1].

        Exact to within ``eps`` (an absolute error, never an overestimate) in the default mode.
        """
        active = mi.Bool(active)
        if not self.bounded:
            d_near, d_far = self.pmap.knn(p, self.neighbors, active=active)
            return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)
        idx, inside = self.cell_index(p)
        return self._eval_in_cell(p, idx, active & inside)

    def _eval_in_cell(self, p, idx, active):
        """Eq. 4 at ``p`` whose grid cell ``idx`` the caller has found (bounded modes)."""
        if not self.use_grid:
            d_near, d_far = self.pmap.knn(p, self.neighbors, max_radius=self.radius, active=active)
            return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)
        radius = dr.gather(mi.Float, self._search, idx, active)
        active &= radius > 0.0  # cells whose bound is below eps: nothing worth finding
        walk, walk_radius = active, radius
        # Wide direct calls walk the tree in Morton order (ParticleMap.knn), which beats the
        # tables there; tables are for lookups traced into a kernel (media, integrators).
        use_table = self.candidates and not _reorder_queries(p)
        if use_table:
            ok, t_near, t_far = self._table_knn(p, idx, radius, active)
            walk = active & ~ok
            # The table's k-th distance already bounds the true one: walk only that ball.
            walk_radius = dr.select(dr.isfinite(t_far), dr.minimum(radius, t_far * _WALK_SLACK), radius)
        start = dr.gather(mi.UInt32, self._start, idx, walk)
        d_near, d_far = self.pmap.knn(p, self.neighbors, max_radius=walk_radius, active=walk, start=start)
        if use_table:
            d_near = dr.select(ok, t_near, d_near)
            d_far = dr.select(ok, t_far, d_far)
        return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)

    def _table_knn(self, p, idx, radius, active):
        """kNN from the cell's candidate table: (certified mask, d_nearest, d_kth).

        Same answer as ``ParticleMap.knn`` with the cell's radius wherever the mask is set
        (same float32 distances, same strict insertion), see ``_build_table``.
        """
        k = self.neighbors
        slot = dr.gather(mi.UInt32, self._slot, idx, active)
        has = active & (slot != 0xFFFFFFFF)
        c = self._lo + (mi.Vector3f(self.cell_coords(p)) + 0.5) * self._cell
        # r, rounded up: float32 centres and norms may differ from the build's by an ulp or so.
        rx = dr.norm(p - c) * (1.0 + 1e-5) + self._abs_slack
        r2max = dr.maximum(dr.square(radius), 1.1754944e-38)
        zero_u = dr.zeros(mi.UInt32, dr.width(slot))

        def position(i):
            rec = dr.gather(mi.Array4f, self._pos4, i, has)
            return mi.Point3f(rec[0], rec[1], rec[2])

        def insert(best, s):
            d2 = dr.squared_norm(s - p)  # the tree's float32 distance, for identical answers
            return insert_sorted(best, d2, d2 < best[k - 1])

        best = tuple(r2max + dr.zeros(mi.Float, dr.width(slot)) for _ in range(k))
        steps = self._steps
        ids_t = {2: mi.Array2u, 4: mi.Array4u}[_STEP]

        def cond(j, *best):
            return has & (j < steps)

        def body(j, *best):
            # _STEP candidates per step, their indices in one packet load.
            ids = dr.gather(ids_t, self._table, slot * steps + j, has)
            new = best
            for m in range(_STEP):
                s = position(ids[m])
                new = insert(new, s)
            # Sorted by distance to c: every later candidate is >= |s - c| - r from p.
            lb = (dr.norm(s - c) - rx) * _CERT_SLACK
            done = (lb > 0.0) & (dr.square(lb) > new[k - 1])
            return (dr.select(done, steps, j + 1), *new)

        state = dr.while_loop(state=(zero_u,) + best, cond=cond, body=body,
                              labels=("j",) + tuple(f"best{m}" for m in range(k)),
                              label="pm_medium.table_knn")
        best = state[1:]
        margin = (dr.gather(mi.Float, self._cert, slot, has) - rx) * _CERT_SLACK
        ok = has & (margin > 0.0) & (best[k - 1] < dr.square(margin))
        d_near = dr.select(has & (best[0] < r2max), dr.sqrt(best[0]), dr.inf)
        d_kth = dr.select(has & (best[k - 1] < r2max), dr.sqrt(best[k - 1]), dr.inf)
        return ok, d_near, d_kth

    def eval_thinned(self, p, active=True):
        """An unbiased, cheaper estimate of rho for delta and ratio tracking (mi.Float).

        In a cell whose bound is U, the search runs only with probability q = U / max_bound
        (decided by a hash of the point, which is itself random under tracking) and returns
        rho / q, else 0. Its mean is rho; it never exceeds max_bound, since rho <= U. Under
        volpath's tracking against the majorant scale * max_bound this is delta tracking with the
        grid's local bounds as majorants: real collisions are distributed exactly as before,
        but only a fraction q of the tentative ones pays for a search.
        """
        active = mi.Bool(active)
        if not self.use_grid or self.max_bound <= 0.0:
            return self.eval(p, active)
        idx, inside = self.cell_index(p)
        active &= inside
        upper = dr.gather(mi.Float, self._upper, idx, active)
        q = dr.minimum(upper * (1.0 / self.max_bound), 1.0)
        keep = active & (_hash01(p) < q)
        rho = self._eval_in_cell(p, idx, keep)
        return dr.select(keep & (q > 0.0), rho / q, 0.0)

    def eval_numpy(self, points) -> np.ndarray:
        """Convenience: eq. 4 at (M, 3) world points -> (M,) float32 numpy."""
        p = np.ascontiguousarray(points, dtype=np.float32)
        return np.asarray(self.eval(mi.Point3f(*(p[:, a] for a in range(3)))))

    def __repr__(self):
        return (f"ParticleDensity(n={self.pmap.n}, neighbors={self.neighbors}, k2={self.k2}, "
                f"w1={self.w1}, grid={tuple(int(v) for v in self.res)}, radius={self.radius:.4g})")
