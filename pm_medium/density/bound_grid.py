"""The bound grid: per cell an upper bound of eq. 4, a search radius and a start node.

Rendering asks for the density everywhere in the medium's box, mostly where there is almost no
gas. Per cell (centre c, half-diagonal h) one kNN query at c gives, by the triangle inequality
(the k-th neighbour distance is 1-Lipschitz), for every x in the cell:

    d_nearest(x) >= d_nearest(c) - h,    d_k(x) >= d_k(c) - h,    d_k(x) <= d_k(c) + h.

The first two give an upper bound U of eq. 4 over the cell (a local majorant; cells with
U <= eps need no search at all); the last bounds the search radius of any lookup in the cell, so
dense cells search a small ball from the start, beginning at the deepest subtree that holds it.
Searches never go beyond R = ln(1/eps)/k2, where both terms of eq. 4 are below eps, so the density
neglected anywhere is below ``eps`` of eq. 4's peak of 1. This is pbrt-v4's majorant grid with
the bounds of a particle set instead of a voxel grid's maxima.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..equations import density, negligible_radius
from ..geometry import opaque3
from ..kdtree import ParticleMap

EPS = 1e-4  # neglected fraction of eq. 4's peak (documented bound)
RADIUS_MARGIN = 1.0 + 1e-4  # float32 slack so a bounded search never loses the k-th neighbour


def default_resolution(n_particles: int) -> int:
    """Grid cells along the box's longest axis for ``n_particles``: about 3.5 N^(1/3), 32..128.

    Finer cells bound eq. 4 more tightly, so fewer thinned lookups search, at a build cost of one
    kNN per cell; past 128 cells the bound barely tightens.
    """
    return int(min(128, max(32, round(3.5 * n_particles ** (1.0 / 3.0)))))


class BoundGrid:
    """Upper bounds of eq. 4 over the cells of a grid covering a particle map's padded box.

    Args:
        pmap: the particles' ``ParticleMap`` (world coordinates).
        neighbors, k2, w1: eq. 4's N, falloff (inverse world units) and nearest-term weight.
        resolution: cells along the box's longest axis (others in proportion; None: default).
        eps: neglected fraction of eq. 4's peak; sets the padding R and the largest search.

    Attributes:
        bbox: ``mi.ScalarBoundingBox3f``, the particles' bounds padded by R (outside it eq. 4 is
            below ``eps``); world units.
        radius: R = ln(1/eps) / k2, world units.
        res: (3,) int numpy, cells along x, y, z.
        cell: (3,) float64 numpy, cell size, world units.
        upper_np: (cells,) float32 numpy, the bound U of each cell (flat index, x fastest).
        search_np: (cells,) float32 numpy, the search radius of any lookup in the cell (0: the
            bound is negligible, no search).
        max_bound: the largest U: a conservative maximum of eq. 4 over the box.
    """

    def __init__(
        self, pmap: ParticleMap, neighbors: int, k2: float, w1: float, resolution: int | None = None, eps: float = EPS
    ):
        self.k2, self.w1, self.eps = float(k2), float(w1), float(eps)
        self.radius = negligible_radius(self.k2, self.eps)
        pad = mi.ScalarVector3f(self.radius)
        self.bbox = mi.ScalarBoundingBox3f(pmap.bbox.min - pad, pmap.bbox.max + pad)
        ext = np.asarray(self.bbox.extents(), dtype=np.float64)
        longest = int(resolution or default_resolution(pmap.n))
        self.res = np.maximum(1, np.ceil(longest * ext / ext.max()).astype(int))
        self.cell = ext / self.res
        # Opaque (kernel parameters, not literals): a rebuilt grid reuses compiled kernels.
        self._lo = opaque3(mi.Point3f, self.bbox.min)
        self._inv_cell = opaque3(mi.Vector3f, 1.0 / self.cell)
        self._cell = opaque3(mi.Vector3f, self.cell)
        self._res = opaque3(mi.Vector3i, self.res)

        centres = self.centres(np.arange(self.size))
        h = self.half_diagonal * RADIUS_MARGIN
        dn, dk = pmap.knn(centres, neighbors, max_radius=dr.opaque(mi.Float, self.radius + h))
        # No neighbour within R + h of c means none within R of any x in the cell: that term is
        # at most its weight * eps there, and counting it so keeps U above the *true* density.
        far = self.radius + h
        dn = np.where(np.isfinite(dn := np.asarray(dn, np.float64)), dn, far)
        dk = np.where(np.isfinite(dk := np.asarray(dk, np.float64)), dk, far)
        upper = density(np.maximum(dn - h, 0.0), np.maximum(dk - h, 0.0), self.k2, self.w1)
        search = np.minimum(self.radius, (dk + h) * RADIUS_MARGIN)
        # Cells where even the bound is negligible get radius 0: no search at all.
        search = np.where(upper <= self.eps * (1.0 + 1e-6), 0.0, search)
        self.upper_np = upper.astype(np.float32)
        self.search_np = search.astype(np.float32)
        # The true maximum sits at a particle in the densest spot: rho = w1 + w2 exp(-k2 d_N) there,
        # so this bound (within exp(k2 h) on the second term) is tight; refining it with
        # subcells was tried and gained little on the scenes here.
        self.max_bound = float(upper.max()) if upper.size else 0.0
        # Start node per cell: the deepest subtree holding every particle within the search
        # radius of any point of the cell, so searches skip the tree's top levels.
        start = np.zeros(self.size, np.uint32)
        live = search > 0
        grow = (search[live] * RADIUS_MARGIN)[:, None] + 0.5 * self.cell[None, :]
        start[live] = pmap.start_nodes(centres[live] - grow, centres[live] + grow)
        # The centre's distances, for bounds at a point rather than over the whole cell (the
        # local-majorant tracker's fine bounds): 8 more bytes per cell.
        self._centre_d = mi.Float(np.stack([dn, dk], 1).astype(np.float32).ravel())
        self._far = dr.opaque(mi.Float, far)
        self._r_slack = dr.opaque(mi.Float, 1e-6 * float(self.cell.min()))
        self._upper = mi.Float(self.upper_np)
        self._search = mi.Float(self.search_np)
        self._start = mi.UInt32(start)
        dr.eval(self._upper, self._search, self._start)

    @property
    def size(self) -> int:
        """Number of cells."""
        return int(np.prod(self.res))

    @property
    def half_diagonal(self) -> float:
        """Half the diagonal of a cell, world units: no point of a cell is farther from its centre."""
        return 0.5 * float(np.linalg.norm(self.cell))

    @property
    def nbytes(self) -> int:
        """Device bytes: bound, search radius, start node and the centre's two distances per cell."""
        return 20 * self.size

    def centres(self, cells) -> np.ndarray:
        """(M, 3) float32 world centres of cells ``cells`` (flat indices, x fastest)."""
        rx, ry, _ = (int(v) for v in self.res)
        cells = np.asarray(cells)
        ijk = np.stack([cells % rx, (cells // rx) % ry, cells // (rx * ry)], 1).astype(np.float64)
        return (np.asarray(self.bbox.min, np.float64) + (ijk + 0.5) * self.cell).astype(np.float32)

    def cell_coords(self, p):
        """Integer cell coordinates (``mi.Vector3i``, unclamped) of world points ``p``."""
        return mi.Vector3i(dr.floor((p - self._lo) * self._inv_cell))

    def cell_centre(self, p):
        """World centre (``mi.Point3f``) of the cell holding each world point ``p``."""
        return self._lo + (mi.Vector3f(self.cell_coords(p)) + 0.5) * self._cell

    def cell_index(self, p):
        """(``mi.UInt32`` flat cell index, ``mi.Bool`` inside the box) of world points ``p``."""
        c = self.cell_coords(p)
        inside = dr.all((c >= 0) & (c < self._res))
        c = dr.clip(c, 0, self._res - 1)
        idx = mi.UInt32((c.z * self._res.y + c.y) * self._res.x + c.x)
        return idx, inside

    def bound(self, idx, active=True):
        """The bound U of cells ``idx`` (``mi.Float``)."""
        return dr.gather(mi.Float, self._upper, idx, active)

    def search_radius(self, idx, active=True):
        """The search radius of lookups in cells ``idx`` (``mi.Float``, world units; 0: none)."""
        return dr.gather(mi.Float, self._search, idx, active)

    def start_node(self, idx, active=True):
        """The kd-tree node where searches in cells ``idx`` start (``mi.UInt32``)."""
        return dr.gather(mi.UInt32, self._start, idx, active)

    def point_bounds(self, p, active=True):
        """(lower, upper) bounds of eq. 4 at world points ``p`` (``mi.Float`` each; 0 outside
        the box), from the distances at the centre c of p's cell and r = |p - c|:
        d(p) >= d(c) - r and d(p) <= d(c) + r for the nearest and the N-th neighbour. Tighter
        than the cell's bound, which takes the worst r of the cell. The lower bound counts a term
        only where its distance stays within the search radius (lookups neglect what is beyond).
        """
        idx, inside = self.cell_index(p)
        active = mi.Bool(active) & inside
        d = dr.gather(mi.Array2f, self._centre_d, idx, active)
        c = self.cell_centre(p)
        r = dr.norm(p - c) * (1.0 + 1e-5) + self._r_slack
        upper = density(dr.maximum(d[0] - r, 0.0), dr.maximum(d[1] - r, 0.0), self.k2, self.w1)
        # A lookup finds the neighbours within the cell's search radius; the farthest of them is
        # within d(c) + r, so each term counts only where that stays inside the radius.
        radius = self.search_radius(idx, active)
        near, kth = d[0] + r, d[1] + r
        lower = density(
            dr.select(near < radius, near, dr.inf), dr.select(kth < radius, kth, dr.inf), self.k2, self.w1
        ) * (1.0 - 1e-5)
        lower = dr.select(d[1] < self._far, lower, 0.0)
        return dr.select(active, lower, 0.0), dr.select(active, upper * (1.0 + 1e-5), 0.0)

    def upper_bound(self, p, active=True):
        """Upper bound of eq. 4 over the cell holding each world point ``p`` (0 outside the box)."""
        idx, inside = self.cell_index(p)
        return dr.select(inside, self.bound(idx, mi.Bool(active) & inside), 0.0)
