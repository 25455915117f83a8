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

A cell stores only what the bounds derive from, in one 4-byte word, as a grid volume of the same
resolution holds a float32 per voxel: d_nearest(c) and d_k(c) as 9-bit codes of [0, R + h] (each
bound takes the conservative end of its code's interval; the quantum q is 1/511 of R + h, so a
bound is at most exp(k2 q) looser than exact distances would give, k2 q = (ln(1/eps) + k2 h)/511:
1.02 on the benchmarks' plume) and a 14-bit start node
among the tree's top 14 levels, whose top value flags cells where no lookup searches. U and the
search radius are recomputed at each lookup instead of read. (Measured against 16-bit codes and
unrestricted start nodes, 8 bytes per cell, on the plume at 100k and 1M particles and the steam
cup: render times within noise; 8-bit codes with 16-bit start nodes were 5-10% slower.)

The far halo: most cells within R + h of a particle lie in the padding around the gas, where
eq. 4 is small. There the occupancy alone (the distance from a cell's centre to the nearest
occupied cell's box, a lower end of its nearest distance) bounds eq. 4 over the cell, up to
e^(2 k2 h) more loosely; the cells where that bound is lowest, as many as keep their bounds' sum
within ``HALO_SHARE`` of a lower end of the grid's, take it as both codes instead of a kNN at
their centres. Their start value ``HALO`` says they have no upper ends: lookups there search R
from the root (``split_cells``).

Without candidate tables, where the grid is most of the medium's memory, the words are stored
in bricks of 4^3 cells behind a brick index of one word per brick, as a sparse voxel grid is
(``store_in_bricks``): about half a padded box's cells are so far from the gas that no lookup
searches there, and a brick of such cells is its index entry alone (a flag and, for the bound,
the brick's smallest codes: U there is the brick's largest, a bound still, of a density lookups
take as 0). So the grid holds 0.48-0.59 of the dense grid's bytes on the benchmarks' scenes. A
lookup reads its brick's entry, then its word (no second read in a skipped brick): renders took
about 2.5% longer (steam cup and plume, 16 of 16 settings slower), too much where tables (the
default) already hold three quarters of the memory.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import drjit as dr
import mitsuba as mi
import numpy as np

from .._gather import hardware_gathers
from .._memory import aligned_array
from ..equations import density, negligible_radius
from ..geometry import opaque3
from ..kdtree import ParticleMap

EPS = 1e-4  # neglected fraction of eq. 4's peak (documented bound)
RADIUS_MARGIN = 1.0 + 1e-4  # float32 slack so a bounded search never loses the k-th neighbour
CODE_BITS = 9  # the centre's two distances are stored as 9-bit codes of [0, far]
QMAX = (1 << CODE_BITS) - 1
START_SHIFT = 2 * CODE_BITS  # the start node fills the word's top 32 - 18 = 14 bits
NO_SEARCH = (1 << (32 - START_SHIFT)) - 1  # start value: the bound is negligible, no search
HALO = NO_SEARCH - 1  # start value: a far halo cell (codes are lower ends only; lookups search R)
START_LIMIT = HALO  # start nodes are below it: the tree's top 14 levels (heap order) less one node
NO_SEARCH_WORD = NO_SEARCH << START_SHIFT  # the start bits of a word where no lookup searches
BRICK_SHIFT = 2  # words are stored in bricks of 4^3 cells ...
BRICK = 1 << BRICK_SHIFT
UNIFORM = 1 << 31  # ... and a brick whose cells all skip the search is its index entry alone
UP = 1.0 + 1e-5  # float32 slack on upper bounds (rounding must never take them below the truth)
HALO_BOUND = 1e-2  # the far halo: cells whose occupancy bound of eq. 4 is at most this (of its peak) ...
HALO_SHARE = 0.02  # ... and whose bounds add up to at most this share of a lower end of the grid's
CELL_SLACK = 1e-3  # of a cell, and 8 float32 ulps of the box: more than rounding may put a particle outside its cell


def default_resolution(n_particles: int) -> int:
    """Grid cells along the box's longest axis for ``n_particles``: about 3.5 N^(1/3), 32..128.

    Finer cells bound eq. 4 more tightly, so fewer thinned lookups search, at a build cost of one
    kNN per cell; past 128 cells the bound barely tightens.
    """
    return int(min(128, max(32, round(3.5 * n_particles ** (1.0 / 3.0)))))


def _gaps(n: int, size: float, r2: float) -> list:
    """(o, gap^2) for cells o = 1, 2, ... apart along an axis of ``n`` cells of ``size``, while
    the gap from one's centre to the other's side, (o - 1/2) ``size``, is within reach
    (gap^2 <= ``r2``); float32 gaps."""
    out = []
    for o in range(1, n):
        gap2 = ((o - 0.5) * size) ** 2
        if gap2 > r2:
            break
        out.append((o, np.float32(gap2)))
    return out


def _row_gaps(occ: np.ndarray, size: float, r2: float) -> np.ndarray:
    """The x pass of ``_near_gaps`` on the occupancy ``occ`` ((rz, ry, rx) bool): per cell,
    the squared gap to the nearest occupied cell of its row (0 in an occupied one, 4 ``r2``
    where none is within reach), float32.

    The occupancy is binary, so this is the nearest occupied cell's index on either side (two
    running extrema) looked up in a table of gaps: a few passes instead of two per offset.
    """
    rx = occ.shape[2]
    idx = np.arange(rx, dtype=np.int32)
    big = np.int32(1 << 30)
    left = np.maximum.accumulate(np.where(occ, idx, -big), axis=2)
    right = np.minimum.accumulate(np.where(occ, idx, big)[:, :, ::-1], axis=2)[:, :, ::-1]
    table = np.full(rx + 1, np.float32(4.0 * r2))  # by cells to the nearest; rx: none in the row
    table[0] = 0.0
    for o, gap2 in _gaps(rx, size, r2):
        table[o] = gap2
    return table[np.minimum(np.minimum(idx - left, right - idx), rx)]


def _min_plus(d2: np.ndarray, axis: int, size: float, r2: float) -> np.ndarray:
    """One pass of ``_near_gaps`` along ``axis``: per cell, the least of d2 at a cell o apart
    along the axis plus that gap squared (``_gaps``), float32."""
    out = d2.copy()
    tmp = np.empty_like(d2)  # reused: a fresh temporary per offset cost page faults
    for o, gap2 in _gaps(d2.shape[axis], size, r2):
        a, b = [slice(None)] * 3, [slice(None)] * 3
        a[axis], b[axis] = slice(o, None), slice(None, -o)
        a, b = tuple(a), tuple(b)
        np.minimum(out[a], np.add(d2[b], gap2, out=tmp[a]), out=out[a])
        np.minimum(out[b], np.add(d2[a], gap2, out=tmp[b]), out=out[b])
    return out


def _in_slabs(fn, a: np.ndarray, axis: int, dtype=None) -> np.ndarray:
    """``fn`` applied to slabs of ``a`` along ``axis`` in as many threads as Dr.Jit uses
    (numpy's ufuncs release the GIL), the results (of ``dtype``; None: ``a``'s) put together;
    ``fn`` must treat slabs along that axis independently."""
    threads = max(1, min(dr.thread_count(), 16))
    if threads == 1 or a.size < 1 << 16 or a.shape[axis] < threads:
        return fn(a)
    out = np.empty(a.shape, dtype or a.dtype)
    cuts = np.linspace(0, a.shape[axis], threads + 1).astype(int)
    slabs = [
        tuple(slice(c0, c1) if d == axis else slice(None) for d in range(a.ndim)) for c0, c1 in zip(cuts, cuts[1:])
    ]

    def run(s):
        out[s] = fn(a[s])

    with ThreadPoolExecutor(threads) as ex:
        list(ex.map(run, slabs))
    return out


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
        upper_np: (cells,) float32 numpy, the bound U of each cell (flat index, x fastest),
            decoded from the device words at each read (the grid keeps no host copy).
        search_np: (cells,) float32 numpy, the search radius of any lookup in the cell (0: the
            bound is negligible, no search), decoded likewise.
        max_bound: the largest U: a conservative maximum of eq. 4 over the box.

    Only the cell words stay on the device (``nbytes``): U and the radius are decoded from them
    where they are needed, so that no per-cell float outlives the build.
    """

    def __init__(
        self, pmap: ParticleMap, neighbors: int, k2: float, w1: float, resolution: int | None = None, eps: float = EPS
    ):
        self.k2, self.w1, self.eps = float(k2), float(w1), float(eps)
        self.radius = negligible_radius(self.k2, self.eps)
        # Cells whose bound is at most this skip their search (it bounds eq. 4 there).
        self._no_search_bound = self.eps * UP * (1.0 + 1e-6)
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
        self._bres = opaque3(mi.Vector3i, -(-self.res // BRICK))

        h = self.half_diagonal * RADIUS_MARGIN
        far = self.query_reach
        # Only cells that may have a particle within R + h of their centre need the query; the
        # others get the answer it would give (none found), and the far halo's codes come from
        # the occupancy alone (``split_cells``).
        near, halo, halo_lo = self.split_cells(pmap)
        self._q = far / QMAX
        self._far = dr.opaque(mi.Float, far)
        self._qd = dr.opaque(mi.Float, self._q)
        self._hd = dr.opaque(mi.Float, h)
        self._r_slack = dr.opaque(mi.Float, 1e-6 * float(self.cell.min()))
        with hardware_gathers():  # the walk's masks vary by lane (see pm_medium._gather)
            dn_near, dk_near = pmap.knn(self.centre_points(near), neighbors, max_radius=self._far)
            dr.eval(dn_near, dk_near)
        # The rest of the build runs on the device, in the float32 arithmetic lookups use; only
        # the cell words stay (U and the search radius are decoded from them where needed).
        if len(halo) < 2:  # stand-ins (lo = inf, at a cell of no halo): see ``_finish``
            stand = np.uint32(1 if len(halo) and halo[0] == 0 else 0)
            halo = np.concatenate([halo, np.full(2 - len(halo), stand, np.uint32)])
            halo_lo = np.concatenate([halo_lo, np.full(2 - len(halo_lo), np.inf, np.float32)])
        self._cells, upper = self._finish(
            pmap,
            aligned_array(mi.UInt32, near),
            dn_near,
            dk_near,
            aligned_array(mi.UInt32, halo),
            aligned_array(mi.Float, halo_lo),
        )
        self.max_bound = float(dr.max(upper)[0]) if self.size else 0.0
        self._index = None  # dense until ``store_in_bricks``

    def store_in_bricks(self):
        """Keep the words in 4^3 bricks behind a brick index (see the module's docstring): 0.48-0.59
        of the dense bytes on the benchmarks' scenes, for one more read per lookup (renders
        about 2.5% slower). Worth it where the grid is most of the memory, without tables."""
        if self._index is None:
            self._index, self._cells = self._bricked(np.asarray(self._cells))

    @property
    def bricks(self):
        """Stored 4^3 bricks (int), or None while the grid is dense."""
        return None if self._index is None else dr.width(self._cells) // BRICK**3

    def _bricked(self, words: np.ndarray):
        """(brick index, brick words) on the device, from the dense words (flat, x fastest).

        Bricks are numbered x fastest, cells within a brick likewise. An entry is the brick's
        slot among the stored bricks, or ``UNIFORM`` | the smallest codes of its cells where no
        cell searches. Cells that pad the grid to whole bricks are never read (lookups clamp).
        """
        rx, ry, rz = (int(v) for v in self.res)
        bx, by, bz = (int(v) for v in -(-self.res // BRICK))
        pad = np.full((bz * BRICK, by * BRICK, bx * BRICK), 0xFFFFFFFF, np.uint32)  # no search, top codes
        pad[:rz, :ry, :rx] = words.reshape(rz, ry, rx)
        w = pad.reshape(bz, BRICK, by, BRICK, bx, BRICK).transpose(0, 2, 4, 1, 3, 5).reshape(-1, BRICK**3)
        uniform = np.all((w >> START_SHIFT) == NO_SEARCH, axis=1)
        codes = (w & QMAX).min(1) | (((w >> CODE_BITS) & QMAX).min(1) << CODE_BITS)
        slot = np.cumsum(~uniform, dtype=np.uint32) - 1
        index = np.where(uniform, UNIFORM | codes, slot).astype(np.uint32)
        stored = w[~uniform]
        if not len(stored):  # (a width-0 array would mix badly with width-1 ones in a gather)
            stored = np.full((1, BRICK**3), 0xFFFFFFFF, np.uint32)
        index, stored = aligned_array(mi.UInt32, index), aligned_array(mi.UInt32, stored)
        dr.eval(index, stored)
        return index, stored

    def _finish(self, pmap: ParticleMap, near, dn_near, dk_near, halo, halo_lo):
        """(cell words, U) of every cell, on the device, from the kNN at the centres of cells
        ``near`` (``mi.UInt32``) and, for the far halo's cells ``halo`` (``mi.UInt32``), a lower
        end ``halo_lo`` (``mi.Float``; inf: a stand-in, no cell) of the nearest distance at
        their centres; other cells have no particle within R + h."""
        far, q = self._far, self._qd
        # No neighbour within R + h of c means none within R of any x in the cell: that term is
        # at most its weight * eps there, and counting it so keeps U above the *true* density.
        dn, dk = (dr.zeros(mi.Float, self.size) + far for _ in range(2))
        # In the halo d_k(c) >= d_nearest(c) >= lo: codes of lo for both keep U above eq. 4.
        # (Scattered with or without a halo, at least two wide, so that frames reuse one set
        # of kernels: Dr.Jit compiles width-1 arrays as broadcasts. A stand-in, lo = inf at a
        # cell outside the halo, writes "none found" and no flag, before the queried cells'
        # answers.)
        in_halo = dr.zeros(mi.Bool, self.size)
        dr.scatter(dn, dr.minimum(halo_lo, far), halo)
        dr.scatter(dk, dr.minimum(halo_lo, far), halo)
        dr.scatter(in_halo, halo_lo < dr.inf, halo)
        dr.scatter(dn, dr.minimum(dn_near, far), near)
        dr.scatter(dk, dr.minimum(dk_near, far), near)

        def code(d):
            # The centre's distance d as a 9-bit code Q with Q q <= d < (Q + 1) q in the float32
            # products lookups compute (a rounded d / q can be one off either way), and every
            # bound takes the end of that interval that keeps it conservative. "None within
            # R + h" reads as the top code exactly, so such cells are skipped, not searched.
            c = dr.floor(d / q)
            c = dr.select(c * q > d, c - 1.0, c)
            c = dr.select((c + 1.0) * q <= d, c + 1.0, c)
            return dr.select(d >= far, QMAX, mi.UInt32(dr.clip(c, 0.0, QMAX)))

        qn, qk = code(dn), code(dk)
        upper = self._cell_bound(mi.Float(qn) * q, mi.Float(qk) * q)
        dk_hi = dr.minimum(mi.Float(qk) + 1.0, QMAX) * q
        # Cells where even the bound is negligible get radius 0: no search at all, as do cells
        # with no particle within R + h of the centre (U = eps * UP there, up to rounding).
        live = (qn < QMAX) & (upper > self._no_search_bound)
        search = dr.select(live, dr.minimum(self.radius, (dk_hi + self._hd) * RADIUS_MARGIN), 0.0)
        search = dr.select(live & in_halo, self.radius, search)  # no upper end of d_k there
        dr.eval(qn, qk, upper, search)
        # Start node per live cell: the deepest subtree (within the top 14 levels, to fit the
        # word) holding every particle within the search radius of any point of the cell, so
        # searches skip the tree's top levels. Boxes are grown by a float32 slack, outwards.
        # The far halo's lookups (few: its bounds are low) start at the root.
        ids = dr.compress(live & ~in_halo)
        start = dr.select(live & in_halo, HALO, dr.zeros(mi.UInt32, self.size) + NO_SEARCH)
        if dr.width(ids):  # (no live cell at all: width-0 arrays would mix with width-1 ones)
            c = self.centre_points(ids)
            grow = dr.gather(mi.Float, search, ids) * (RADIUS_MARGIN * (1.0 + 1e-5)) + 0.5 * self._cell
            slack = dr.abs(c) * 1e-6 + self._r_slack
            dr.scatter(start, pmap.start_nodes_device(c - grow - slack, c + grow + slack, START_LIMIT), ids)
        # One word per cell, (codes, start node; NO_SEARCH where no lookup searches): a lookup
        # reads one, and needs no exponential to know its radius.
        cells = qn | (qk << CODE_BITS) | (start << START_SHIFT)
        dr.eval(cells)
        return cells, upper

    @property
    def query_reach(self) -> float:
        """R + h (world units, h the half-diagonal with its float32 margin): the build's kNN at a
        cell's centre looks no farther, and cells with no particle this close get none."""
        return self.radius + self.half_diagonal * RADIUS_MARGIN

    def queried_cells(self, pmap: ParticleMap) -> np.ndarray:
        """(M,) uint32 numpy, ascending: the flat indices of the cells whose centres the build
        asks for their nearest particles (within ``query_reach``); recomputed from ``pmap``."""
        return self.split_cells(pmap)[0]

    def split_cells(self, pmap: ParticleMap):
        """The cells that may have a particle within ``query_reach`` of their centre, in two
        parts (flat indices, uint32 numpy, ascending; recomputed from ``pmap``):

        - queried: the build's kNN at their centres gives their codes;
        - halo, with ``lo`` ((H,) float32, world units): the far halo, whose codes are ``lo``,
          the distance from the centre to the nearest occupied cell's box (``_near_gaps``),
          a lower end of both distances there.

        The halo takes the cells where ``lo``'s bound of eq. 4 over the cell, density(lo - h,
        lo - h), is lowest (at most ``HALO_BOUND``), as many as keep its sum within
        ``HALO_SHARE`` of a lower end of the sum of every cell's bound, w1 e^(-k2 (lo + h))
        each (the nearest particle lies in that box, at most 2h beyond ``lo``). So the halo adds
        about that share at most to the sum of the grid's bounds, which lowalbedo's points and
        the trackers' tentative collisions follow (its codes round ``lo`` down by up to a
        quantum: up to 1% more on the review's 17 gases). Cells whose bound is within e^(2 k2 h) of
        ``eps`` stay queried: their query may find them negligible (no search).

        On the chimney (100k particles, 128 cells) the halo holds 63k of the 243k cells within
        reach, the same cells are live, and the sum of the bounds is 0.31% higher: the grid's
        build 0.8x the time and the in-place update 0.90-0.91x (medians of paired rounds, 20
        and 40), renders under pmvolpath 0.99x and 1.01x at 320x320 and 480x480 (within
        noise). Every cell up to ``HALO_BOUND`` in the halo, with no budget, made its sum 3.3x
        the exact one there; on a sparse gas, where the halo outweighs the gas (three
        particles, k2 = 10), that raised the grid's sum 10% and lowalbedo's transmittance
        estimate (beer) read an rms z of 1.84 against volpath's (0.90 without a halo; 0.89
        with the budget). Lookups in the halo find the same neighbours, searching R from the
        root.
        """
        reach, slack = self.query_reach, self._slack()
        d2 = self._near_gaps(pmap, reach)
        cells = np.nonzero(d2 <= np.float32((reach + slack) ** 2))[0].astype(np.uint32)
        lo = np.maximum(np.sqrt(d2[cells].astype(np.float64)) - slack, 0.0)
        h = self.half_diagonal * RADIUS_MARGIN
        x = np.maximum(lo - h, 0.0)
        bound = density(x, x, self.k2, self.w1) * UP  # both distances at lo - h: eq. 4's bound over the cell
        # Eq. 4 with the nearest particle at the far side of its box and no k-th term: a lower
        # end of every cell's bound.
        budget = HALO_SHARE * float(np.sum(density(lo + h + slack, np.inf, self.k2, self.w1)))
        floor = self.eps * np.exp(2.0 * self.k2 * h)
        # The lowest bounds first, in bins of lo of a thousandth of R + h (taken whole, so the
        # sum stays within the budget; one pass instead of a sort).
        cand = (bound > floor) & (bound <= HALO_BOUND)
        bins = np.minimum((lo * (1024.0 / reach)).astype(np.int64), 1023)
        per_bin = np.bincount(bins[cand], weights=bound[cand], minlength=1024)[::-1]  # farthest first
        n_bins = int(np.searchsorted(np.cumsum(per_bin), budget, side="right"))
        take = cand & (bins >= 1024 - n_bins)
        return cells[~take], cells[take], lo[take].astype(np.float32)

    def _near_gaps(self, pmap: ParticleMap, reach: float) -> np.ndarray:
        """(cells,) float32, flat (x fastest): per cell, the squared distance from its centre to
        the nearest occupied cell's box where that is within ``reach`` plus the slack (else
        more than that squared).

        A particle in cell o is at least sqrt(sum_a (max(|c_a - o_a| - 1/2, 0) cell_a)^2) from
        the centre of cell c (the distance to o's box), less a slack (``_slack``: float32
        rounding may count a particle in a cell it lies just outside). The least of that over
        the occupied cells is a separable minimum, one pass per axis (an exact distance
        transform of the occupancy under that metric). Against dilating the occupied cells by a
        box of ``reach`` (whose corners lie sqrt(3) ``reach`` away), 23% fewer kNN queries on the
        benchmarks' plume at 100k and 1M, for 0.02 s more here: the grid's build 1.03-1.12x
        faster at 100k and 1.12-1.13x at 1M (median of 5, two runs; words bit for bit the same).
        Gaps half a cell shorter (until stop 49) queried 2.5-60% more cells (the chimney 262k
        instead of 243k) for the same words, bit for bit on seven gases: the cells now left out
        are those whose query found none within reach (far ones, quickly: the chimney's update
        0.99x the time, within noise).
        The x pass reads the occupancy's rows directly (``_row_gaps``), the y and z passes run
        in slabs side by side (``_in_slabs``): on the chimney's 944k cells 0.43-0.48x the time of
        two slice passes per offset and axis (0.18-0.20 s to 0.08 s of its 1.7 s rebuild; the
        same cells; the plume's 365k cells 0.90-0.96x).
        """
        rx, ry, rz = (int(v) for v in self.res)
        idx, _ = self.cell_index(pmap.positions())  # clamped: the box holds every particle anyway
        hits = dr.zeros(mi.UInt32, self.size)
        dr.scatter(hits, 1, idx)
        occ = np.asarray(hits).reshape(rz, ry, rx) != 0
        reach += self._slack()
        r2 = reach * reach
        # Squared distances in float32 (empty cells at 4 r2, beyond any threshold): x, then y,
        # then z, each pass adding its axis' gap to the last one's.
        d2 = _in_slabs(lambda part: _row_gaps(part, float(self.cell[0]), r2), occ, 0, np.float32)
        for axis, size in ((1, self.cell[1]), (0, self.cell[2])):
            d2 = _in_slabs(lambda part, axis=axis, size=size: _min_plus(part, axis, float(size), r2), d2, 1 - axis)
        return d2.reshape(-1)

    def _slack(self) -> float:
        """World units (float64): more than float32 rounding may take a particle outside the
        box of the cell it is counted in (``cell_index``) or a centre from its place:
        ``CELL_SLACK`` of the smallest cell side, 8 float32 ulps of the box's largest
        |coordinate| and 2^-20 of its longest side."""
        lo, hi = np.asarray(self.bbox.min, np.float64), np.asarray(self.bbox.max, np.float64)
        ulp = float(np.spacing(np.float32(np.abs(np.concatenate([lo, hi])).max())))
        return CELL_SLACK * float(self.cell.min()) + 8.0 * ulp + float((hi - lo).max()) * 2.0**-20

    @property
    def upper_np(self) -> np.ndarray:
        """(cells,) float32 numpy: the bound U of every cell, decoded from the device words."""
        return self._host(self.bound(dr.arange(mi.UInt32, self.size)))

    @property
    def tracking_upper_np(self) -> np.ndarray:
        """(cells,) float32 numpy: U where lookups search, and where none does the floor that
        bounds every such cell (``eps`` UP, the threshold below which a cell skips its search).
        The trackers' majorant grids are pooled from this: the words of cells where no lookup
        searches differ between dense storage (with candidate tables) and bricks (without),
        those of cells that search do not, so the majorants, and the images, are the same with
        tables and without (lookups return 0 in those cells either way; the floor keeps the
        majorant above the density that the reference lookup modes find there).
        """
        return np.where(self.search_np > 0, self.upper_np, np.float32(self._no_search_bound))

    @property
    def search_np(self) -> np.ndarray:
        """(cells,) float32 numpy: the search radius of every cell (0: no search), decoded."""
        return self._host(self.search_radius(dr.arange(mi.UInt32, self.size)))

    def search_of(self, cells) -> np.ndarray:
        """(M,) float32 numpy: the search radius of cells ``cells`` (flat indices, numpy),
        decoded on the device for those cells alone."""
        cells = np.asarray(cells, np.uint32)
        return (
            self._host(self.search_radius(aligned_array(mi.UInt32, cells))) if len(cells) else np.zeros(0, np.float32)
        )

    def _host(self, values) -> np.ndarray:
        # A copy: on LLVM numpy would otherwise view (and keep alive) the device array.
        return np.array(values, dtype=np.float32, copy=True) if self.size else np.zeros(0, np.float32)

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
        """Device bytes: a word per cell (the centre's two distances, 9 bits each, and a start
        node, 14 bits), of the stored bricks only once in bricks, and then the brick index."""
        return 4 * (dr.width(self._cells) + (0 if self._index is None else dr.width(self._index)))

    def centres(self, cells) -> np.ndarray:
        """(M, 3) float32 world centres of cells ``cells`` (flat indices, x fastest)."""
        rx, ry, _ = (int(v) for v in self.res)
        cells = np.asarray(cells)
        ijk = np.stack([cells % rx, (cells // rx) % ry, cells // (rx * ry)], 1).astype(np.float64)
        return (np.asarray(self.bbox.min, np.float64) + (ijk + 0.5) * self.cell).astype(np.float32)

    def centre_points(self, cells):
        """``mi.Point3f`` world centres of cells ``cells`` (flat indices, numpy or ``mi.UInt32``),
        on the device, by the formula lookups use (``cell_centre``), so builds and lookups agree
        to the bit."""
        idx = cells if isinstance(cells, mi.UInt32) else aligned_array(mi.UInt32, np.asarray(cells, np.uint32))
        return self._centre_of(self._coords_of(idx))

    def cell_coords(self, p):
        """Integer cell coordinates (``mi.Vector3i``, unclamped) of world points ``p``."""
        return mi.Vector3i(dr.floor((p - self._lo) * self._inv_cell))

    def cell_centre(self, p):
        """World centre (``mi.Point3f``) of the cell holding each world point ``p``."""
        return self._centre_of(self.cell_coords(p))

    def _centre_of(self, c):
        """World centres (``mi.Point3f``) of cells at integer coordinates ``c`` (``mi.Vector3i``)."""
        return self._lo + (mi.Vector3f(c) + 0.5) * self._cell

    def _flat(self, c):
        """Flat indices (x fastest, ``mi.UInt32``) of cells at integer coordinates ``c``."""
        return mi.UInt32((c.z * self._res.y + c.y) * self._res.x + c.x)

    def _coords_of(self, idx):
        """Integer coordinates (``mi.Vector3i``) of cells with flat indices ``idx``."""
        rx, ry = mi.UInt32(self._res.x), mi.UInt32(self._res.y)
        return mi.Vector3i(mi.Int32(idx % rx), mi.Int32((idx // rx) % ry), mi.Int32(idx // (rx * ry)))

    def _reach(self, p, centre):
        """|p - centre| rounded up (``mi.Float``): float32 centres and norms must never take a
        distance bound below the truth."""
        return dr.norm(p - centre) * (1.0 + 1e-5) + self._r_slack

    def _cell_of(self, p):
        """(clamped integer coordinates, flat index, inside the box) of world points ``p``."""
        c = self.cell_coords(p)
        inside = dr.all((c >= 0) & (c < self._res))
        c = dr.clip(c, 0, self._res - 1)
        return c, self._flat(c), inside

    def cell_index(self, p):
        """(``mi.UInt32`` flat cell index, ``mi.Bool`` inside the box) of world points ``p``."""
        _, idx, inside = self._cell_of(p)
        return idx, inside

    def _word(self, c, idx, active):
        """The words of cells at (clamped) integer coordinates ``c`` (``mi.Vector3i``; unused
        while dense), flat index ``idx``: in bricks, the brick's index entry, then (in a stored
        brick) the cell's."""
        if self._index is None:
            return dr.gather(mi.UInt32, self._cells, idx, active)
        b = ((c.z >> BRICK_SHIFT) * self._bres.y + (c.y >> BRICK_SHIFT)) * self._bres.x + (c.x >> BRICK_SHIFT)
        entry = dr.gather(mi.UInt32, self._index, mi.UInt32(b), active)
        uniform = entry >= UNIFORM
        m = BRICK - 1
        local = mi.UInt32((((c.z & m) << BRICK_SHIFT) | (c.y & m)) << BRICK_SHIFT | (c.x & m))
        word = dr.gather(mi.UInt32, self._cells, (entry << (3 * BRICK_SHIFT)) | local, active & ~uniform)
        return dr.select(uniform, entry | NO_SEARCH_WORD, word)

    def words(self, idx, active=True):
        """The words of cells ``idx`` (flat indices, x fastest; ``mi.UInt32``)."""
        if self._index is None:
            return self._word(None, idx, active)
        return self._word(self._coords_of(idx), idx, active)

    @property
    def words_np(self) -> np.ndarray:
        """(cells,) uint32 numpy: every cell's word, as a dense grid would hold it."""
        w = self.words(dr.arange(mi.UInt32, self.size)) if self.size else mi.UInt32()
        return np.array(w, dtype=np.uint32, copy=True)

    def locate(self, p, active=True):
        """(flat cell index ``mi.UInt32``, the cell's word, ``mi.Bool`` inside the box) of
        world points ``p``: the one read of the grid a lookup makes."""
        c, idx, inside = self._cell_of(p)
        return idx, self._word(c, idx, mi.Bool(active) & inside), inside

    def _decode(self, rec):
        """(dn_lo, dk_lo, dk_hi, start node or NO_SEARCH) of cell words ``rec``."""
        qn, qk = mi.Float(rec & QMAX), mi.Float((rec >> CODE_BITS) & QMAX)
        return qn * self._qd, qk * self._qd, dr.minimum(qk + 1.0, QMAX) * self._qd, rec >> START_SHIFT

    def _radius(self, dk_hi, start):
        """The search radius from the N-th distance's upper end and the start node's flag."""
        search = dr.minimum(self.radius, (dk_hi + self._hd) * RADIUS_MARGIN)
        search = dr.select(start == HALO, self.radius, search)  # the far halo: no upper end
        return dr.select(start == NO_SEARCH, 0.0, search)

    def _cell_bound(self, dn_lo, dk_lo):
        return density(dr.maximum(dn_lo - self._hd, 0.0), dr.maximum(dk_lo - self._hd, 0.0), self.k2, self.w1) * UP

    def bound(self, idx, active=True):
        """The bound U of cells ``idx`` (``mi.Float``)."""
        return self.bound_of(self.words(idx, active))

    def search_radius(self, idx, active=True):
        """The search radius of lookups in cells ``idx`` (``mi.Float``, world units; 0: none)."""
        return self.radius_of(self.words(idx, active))

    def bound_of(self, rec):
        """The bound U (``mi.Float``) of cells whose words are ``rec`` (``locate``)."""
        dn, dk, _, _ = self._decode(rec)
        return self._cell_bound(dn, dk)

    def radius_of(self, rec):
        """The search radius (``mi.Float``, world units; 0: none) of cells whose words are ``rec``."""
        _, _, dk_hi, start = self._decode(rec)
        return self._radius(dk_hi, start)

    @staticmethod
    def start_of(rec):
        """The kd-tree node (``mi.UInt32``) where searches start in cells whose words are ``rec``."""
        start = rec >> START_SHIFT
        return dr.select(start >= HALO, 0, start)  # the far halo and skipped cells: the root

    def point_bounds(self, p, active=True):
        """(lower, upper) bounds of eq. 4 at world points ``p`` (``mi.Float`` each; 0 outside
        the box), from the distances at the centre c of p's cell and r = |p - c|:
        d(p) >= d(c) - r and d(p) <= d(c) + r for the nearest and the N-th neighbour. Tighter
        than the cell's bound, which takes the worst r of the cell. The lower bound counts a term
        only where its distance stays within the search radius (lookups neglect what is beyond).
        """
        _, rec, inside = self.locate(p, active)
        active = mi.Bool(active) & inside
        dn_lo, dk_lo, dk_hi, start = self._decode(rec)
        dn_hi = dn_lo + self._qd
        r = self._reach(p, self.cell_centre(p))
        upper = density(dr.maximum(dn_lo - r, 0.0), dr.maximum(dk_lo - r, 0.0), self.k2, self.w1)
        # A lookup finds the neighbours within the cell's search radius; the farthest of them is
        # within d(c) + r, so each term counts only where that stays inside the radius.
        radius = self._radius(dk_hi, start)
        near, kth = dn_hi + r, dk_hi + r
        lower = density(
            dr.select(near < radius, near, dr.inf), dr.select(kth < radius, kth, dr.inf), self.k2, self.w1
        ) * (1.0 - 1e-5)
        lower = dr.select((dk_lo < self._far) & (start != HALO), lower, 0.0)  # the halo: no upper ends
        return dr.select(active, lower, 0.0), dr.select(active, upper * UP, 0.0)

    def stencil_bounds(self, p, active=True):
        """(lower, upper) bounds of eq. 4 at world points ``p`` (``mi.Float`` each; 0 outside
        the box), as ``point_bounds`` but from the centres q of the 8 cells around p (the
        trilinear stencil, which holds p's own cell): each gives d(p) >= d(q) - |p - q| and
        d(p) <= d(q) + |p - q|, and the tightest of each is kept. Eight reads of the grid instead
        of one, so the tracker asks only where ``point_bounds`` left a lookup to make: there
        the gap between the bounds shrinks by about a quarter (steam cup), and with it the
        share of tentative collisions that need a lookup.

        Lower ends of distances come from every word (a skipped brick's entry holds its
        smallest codes: lower still); upper ends only from cells that search (their own codes)
        and codes below the top one (which means "none within R + h", no upper end). As in
        ``point_bounds`` the lower bound counts a term only within p's own cell's search radius.
        """
        active = mi.Bool(active)
        _, rec, inside = self.locate(p, active)
        active &= inside
        own_dk_lo = self._decode(rec)[1]
        radius = self.radius_of(rec)
        base = mi.Vector3i(dr.floor((p - self._lo) * self._inv_cell - 0.5))
        zero = dr.zeros(mi.Float, dr.width(p.x))
        dn_lo, dk_lo, dn_hi, dk_hi = zero, zero, zero + dr.inf, zero + dr.inf
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    c = base + mi.Vector3i(dx, dy, dz)
                    ok = active & dr.all((c >= 0) & (c < self._res))
                    c = dr.clip(c, 0, self._res - 1)
                    w = self._word(c, self._flat(c), ok)
                    qn, qk = w & QMAX, (w >> CODE_BITS) & QMAX
                    own_codes = ok & ((w >> START_SHIFT) < HALO)  # exact codes, not the halo's
                    r = self._reach(p, self._centre_of(c))
                    dn_lo = dr.select(ok, dr.maximum(dn_lo, mi.Float(qn) * self._qd - r), dn_lo)
                    dk_lo = dr.select(ok, dr.maximum(dk_lo, mi.Float(qk) * self._qd - r), dk_lo)
                    dn_hi = dr.select(
                        own_codes & (qn < QMAX), dr.minimum(dn_hi, mi.Float(qn + 1) * self._qd + r), dn_hi
                    )
                    dk_hi = dr.select(
                        own_codes & (qk < QMAX), dr.minimum(dk_hi, mi.Float(qk + 1) * self._qd + r), dk_hi
                    )
        upper = density(dn_lo, dk_lo, self.k2, self.w1) * UP
        lower = density(
            dr.select(dn_hi < radius, dn_hi, dr.inf), dr.select(dk_hi < radius, dk_hi, dr.inf), self.k2, self.w1
        ) * (1.0 - 1e-5)
        lower = dr.select(own_dk_lo < self._far, lower, 0.0)
        return dr.select(active, lower, 0.0), dr.select(active, upper, 0.0)

    def upper_bound(self, p, active=True):
        """Upper bound of eq. 4 over the cell holding each world point ``p`` (0 outside the box)."""
        _, rec, inside = self.locate(p, active)
        return dr.select(inside, self.bound_of(rec), 0.0)
