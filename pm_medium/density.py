"""Eq. 4 density over a particle map, with an upper-bound grid that makes lookups cheap.

Rendering asks for the density everywhere in the medium's box, mostly where there is almost no
gas. ``ParticleDensity`` answers those points from a coarse grid and searches the tree only where
the gas is. Per cell (centre c, half-diagonal h) one kNN query at c gives, by the triangle
inequality (the k-th neighbour distance is 1-Lipschitz), for every x in the cell:

    d_nearest(x) >= d_nearest(c) - h,    d_k(x) >= d_k(c) - h,    d_k(x) <= d_k(c) + h.

The first two give an upper bound U of eq. 4 over the cell (a tight majorant, and cells with
U <= eps need no search at all); the last bounds the search radius of any lookup in the cell, so
dense cells search a small ball from the start. Searches never go beyond R = ln(1/eps)/k2, where
both terms of eq. 4 are below eps. The neglected density is therefore below ``eps`` (default 1e-4)
of eq. 4's peak of 1, everywhere.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .equations import density, negligible_radius
from .particlemap import ParticleMap

EPS = 1e-4  # neglected fraction of eq. 4's peak (documented bound)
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

    Attributes:
        bbox: ``mi.ScalarBoundingBox3f``, the particles' bounds padded by R = ln(1/eps)/k2:
            outside it the density is below ``eps``.
        radius: R, world units.
        res: grid resolution (3 ints, x y z).
        max_bound: the largest cell upper bound, a conservative max of rho over the box.
    """

    def __init__(self, pmap: ParticleMap, neighbors: int = 8, k2: float = 30.0, w1: float = 0.5,
                 resolution: int | None = None, eps: float = EPS, use_grid: bool = True,
                 bounded: bool = True):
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
        self._build_grid()

    # -- grid ---------------------------------------------------------------------------------

    def _build_grid(self):
        rx, ry, rz = (int(v) for v in self.res)
        lo = np.asarray(self.bbox.min, np.float64)
        # Cell centres, x fastest (index = (z * ry + y) * rx + x).
        z, y, x = np.meshgrid(np.arange(rz), np.arange(ry), np.arange(rx), indexing="ij")
        centres = np.stack([x.ravel(), y.ravel(), z.ravel()], 1).astype(np.float64)
        centres = (lo + (centres + 0.5) * self.cell).astype(np.float32)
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
        self._search = mi.Float(search.astype(np.float32))
        self._start = mi.UInt32(start)
        dr.eval(self._upper, self._search, self._start)
        self._lo = mi.ScalarPoint3f(self.bbox.min)
        self._inv_cell = mi.ScalarVector3f((1.0 / self.cell).tolist())
        self._res = mi.ScalarVector3i([int(v) for v in self.res])

    def cell_index(self, p):
        """(UInt32 cell index, Bool inside box) of world points ``p`` (mi.Point3f)."""
        rel = (p - self._lo) * self._inv_cell
        c = mi.Vector3i(dr.floor(rel))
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
        if self.use_grid:
            radius = dr.gather(mi.Float, self._search, idx, active)
            active &= radius > 0.0  # cells whose bound is below eps: nothing worth finding
            start = dr.gather(mi.UInt32, self._start, idx, active)
        else:
            radius, start = self.radius, None
        d_near, d_far = self.pmap.knn(p, self.neighbors, max_radius=radius, active=active, start=start)
        return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)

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
