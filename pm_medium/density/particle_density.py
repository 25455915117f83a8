"""Eq. 4 density over a particle map: a bound grid and candidate tables composed.

``ParticleDensity`` answers points whose cell bound is negligible from the grid alone, searches a
ball no larger than the cell allows elsewhere, and inside kernels takes the answer from the cell's
candidate table whenever its certificate holds. The answer is the same as an unbounded kNN's to
within ``eps`` of eq. 4's peak, everywhere, and never above it.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..equations import density
from ..geometry import as_point3f, reorder_queries
from ..kdtree import ParticleMap
from .bound_grid import EPS, BoundGrid
from .candidates import MAX_CANDIDATES, CandidateTable, default_candidates

SEARCH_MODES = ("grid", "nogrid", "naive")
_WALK_SLACK = 1.0 + 1e-5  # a radius just above a found k-th distance keeps that neighbour


def hash01(p):
    """A uniform number in [0, 1) from the bits of a point (murmur3's 32-bit finaliser)."""
    bits = [dr.reinterpret_array(mi.UInt32, c) for c in (p.x, p.y, p.z)]
    h = bits[0] ^ (bits[1] * 0x9E3779B9) ^ (bits[2] * 0x85EBCA6B)
    h ^= h >> 16
    h *= 0x85EBCA6B
    h ^= h >> 13
    h *= 0xC2B2AE35
    h ^= h >> 16
    return mi.Float(h >> 8) * (1.0 / (1 << 24))


class ParticleDensity:
    """The density rho(x) of eq. 4 (values in [0, 1]) over a particle map, in world space.

    Args:
        pmap: the particles' ``ParticleMap`` (world coordinates).
        neighbors: N of eq. 4 (d_farthest is the N-th neighbour distance), 1..64; beyond the
            particle count the missing neighbours are infinitely far (the second term is 0).
        k2: falloff of eq. 4, inverse world units, > 0.
        w1: weight of the nearest-particle term, in [0, 1]; w2 = 1 - w1.
        resolution: bound-grid cells along the longest axis (None: ``default_resolution``).
        eps: neglected fraction of the peak; sets the padding and the search radius.
        search: how lookups search, one of ``SEARCH_MODES``: ``grid`` (the bound grid's early
            out, per-cell radii and start nodes, and candidate tables), ``nogrid`` (every lookup
            searches the ball of radius R from the root), ``naive`` (an unbounded kNN per lookup).
            The reference modes give the same density (``naive`` without the eps cut-off).
        candidates: K, particles kept per busy grid cell for table lookups (0: tree only; else
            neighbors..63; None: ``default_candidates``, built only where ``certified_share`` says
            tables pay). Only with ``search="grid"``.

    Attributes:
        grid: the ``BoundGrid`` (always built: it gives the majorant).
        table: the ``CandidateTable``, or None.
        bbox, radius, res, max_bound: the grid's (see ``BoundGrid``).
        candidates: K in use (0 without tables).
    """

    def __init__(
        self,
        pmap: ParticleMap,
        neighbors: int = 8,
        k2: float = 30.0,
        w1: float = 0.5,
        resolution: int | None = None,
        eps: float = EPS,
        search: str = "grid",
        candidates: int | None = None,
    ):
        if search not in SEARCH_MODES:
            raise ValueError(f"search={search!r} is not one of {', '.join(SEARCH_MODES)}")
        self.pmap = pmap
        self.neighbors = pmap.check_k(neighbors)
        self.k2, self.w1, self.eps = float(k2), float(w1), float(eps)
        self.search = search
        auto = candidates is None  # the default: tables only where they pay
        if candidates is None:
            candidates = default_candidates(self.neighbors)
        if (
            isinstance(candidates, bool)
            or not isinstance(candidates, (int, np.integer))
            or not (candidates == 0 or self.neighbors <= candidates <= MAX_CANDIDATES)
        ):
            raise ValueError(
                f"candidates={candidates!r} must be 0 (no tables) or an integer in "
                f"[neighbors={self.neighbors}, {MAX_CANDIDATES}]"
            )
        self.grid = BoundGrid(pmap, self.neighbors, self.k2, self.w1, resolution, self.eps)
        self.table = (
            CandidateTable.build(pmap, self.grid, self.neighbors, candidates, check_share=auto)
            if search == "grid" and candidates
            else None
        )
        if self.table is None:  # the grid is then most of the memory: see BoundGrid.store_in_bricks
            self.grid.store_in_bricks()
        self._inv_max = dr.opaque(mi.Float, 1.0 / self.grid.max_bound if self.grid.max_bound > 0 else 0.0)

    # -- what the grid and the tables say ------------------------------------------------------

    bbox = property(lambda self: self.grid.bbox, doc="The grid's padded box (world units).")
    radius = property(lambda self: self.grid.radius, doc="R = ln(1/eps) / k2, world units.")
    res = property(lambda self: self.grid.res, doc="Bound-grid resolution (x, y, z).")
    max_bound = property(lambda self: self.grid.max_bound, doc="Largest cell bound of eq. 4.")
    candidates = property(
        lambda self: self.table.candidates if self.table else 0, doc="Particles per candidate table (0: none)."
    )
    table_cells = property(lambda self: self.table.cells if self.table else 0, doc="Cells with a candidate table.")
    table_bytes = property(
        lambda self: self.table.nbytes if self.table else 0, doc="Device bytes of the candidate tables."
    )

    @property
    def nbytes(self) -> int:
        """Device bytes of the grid and the tables (the tree's are ``pmap.nbytes``)."""
        return self.grid.nbytes + self.table_bytes

    def upper_bound(self, p, active=True):
        """Upper bound of rho over the grid cell holding each world point ``p`` (0 outside)."""
        return self.grid.upper_bound(p, active)

    # -- lookups --------------------------------------------------------------------------------

    def eval(self, p, active=True):
        """Eq. 4 density at world points ``p`` (``mi.Point3f``) -> ``mi.Float`` in [0, 1].

        Exact to within ``eps`` (an absolute error, never an overestimate) except in ``naive``
        mode, which has no cut-off.
        """
        active = mi.Bool(active)
        if self.search == "naive":
            d_near, d_far = self.pmap.knn(p, self.neighbors, active=active)
            return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)
        if self.search == "nogrid":  # every lookup in the box searches the ball of radius R
            active &= self.grid.cell_index(p)[1]
            d_near, d_far = self.pmap.knn(p, self.neighbors, max_radius=self.radius, active=active)
            return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)
        idx, rec, inside = self.grid.locate(p, active)
        return self._eval_in_cell(p, idx, rec, active & inside)

    def _eval_in_cell(self, p, idx, rec, active):
        """Eq. 4 at ``p`` whose grid cell ``idx`` and its word ``rec`` the caller has found
        (``BoundGrid.locate``; mode ``grid``)."""
        radius = self.grid.radius_of(rec)
        active &= radius > 0.0  # cells whose bound is below eps: nothing worth finding
        walk, walk_radius = active, radius
        # Wide direct calls walk the tree in Morton order (ParticleMap.knn), which beats the
        # tables there; tables are for lookups traced into a kernel (media, integrators).
        use_table = self.table is not None and not reorder_queries(p)
        if use_table:
            ok, t_near, t_far = self.table.knn(p, idx, radius, active)
            walk = active & ~ok
            # The table's k-th distance already bounds the true one: walk only that ball.
            walk_radius = dr.select(dr.isfinite(t_far), dr.minimum(radius, t_far * _WALK_SLACK), radius)
        start = self.grid.start_of(rec)
        d_near, d_far = self.pmap.knn(p, self.neighbors, max_radius=walk_radius, active=walk, start=start)
        if use_table:
            d_near = dr.select(ok, t_near, d_near)
            d_far = dr.select(ok, t_far, d_far)
        return dr.select(active, density(d_near, d_far, self.k2, self.w1), 0.0)

    def eval_thinned(self, p, active=True, sample=None):
        """An unbiased, cheaper estimate of rho for delta and ratio tracking (``mi.Float``).

        In a cell whose bound is U, the search runs only with probability q = U / max_bound and
        returns rho / q, else 0. Its mean is rho; it never exceeds max_bound, since rho <= U.
        Under tracking against the majorant scale * max_bound this is delta tracking with the
        grid's local bounds as majorants: real collisions are distributed exactly as before,
        but only a fraction q of the tentative ones pays for a search.

        Args:
            p: ``mi.Point3f`` world points.
            active: ``mi.Bool`` lanes.
            sample: ``mi.Float`` uniform numbers in [0, 1) deciding the search, from the caller's
                sampler. None falls back to a hash of the point, which is itself random under
                tracking: only for callers that get no sampler (a medium's
                ``get_scattering_coefficients``).

        Without a grid to thin against (``search`` other than ``grid``) it returns ``eval``.
        """
        active = mi.Bool(active)
        if self.search != "grid" or self.max_bound <= 0.0:
            return self.eval(p, active)
        idx, rec, inside = self.grid.locate(p, active)
        active &= inside
        q = dr.minimum(self.grid.bound_of(rec) * self._inv_max, 1.0)
        u = hash01(p) if sample is None else sample
        keep = active & (u < q)
        rho = self._eval_in_cell(p, idx, rec, keep)
        return dr.select(keep & (q > 0.0), rho / q, 0.0)

    def eval_numpy(self, points) -> np.ndarray:
        """Convenience: eq. 4 at (M, 3) world points -> (M,) float32 numpy."""
        p = np.ascontiguousarray(points, dtype=np.float32)
        return np.asarray(self.eval(as_point3f(p)))

    def __repr__(self):
        return (
            f"ParticleDensity(n={self.pmap.n}, neighbors={self.neighbors}, k2={self.k2}, "
            f"w1={self.w1}, grid={tuple(int(v) for v in self.res)}, radius={self.radius:.4g}, "
            f"search={self.search!r})"
        )
