"""Certified candidate tables: kNN lookups inside kernels without a tree walk.

Inside a renderer's kernel a SIMD packet of lanes waits for its slowest lane's search, so what
counts is a short, uniform search. Each busy cell of the bound grid keeps the K nearest particles
of its centre c, sorted by distance to c. For a point x at distance r from c, every particle
outside the table is at least D - r from x, D being the centre's (K+1)-th neighbour distance. So
when the k-th nearest table particle is closer than D - r, the table's k nearest are the true ones
(the *certificate*) and the lookup needs no tree walk: K distance tests at most, in sorted order
with an early exit. Points the table cannot certify search the tree, within the ball the table
already found.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .._gather import hardware_gathers
from .._memory import aligned_array
from .._scatter import scatters_in_one_kernel
from ..geometry import as_point3f, morton_cell
from ..kdtree import NONE, TINY, CompactKeys, ParticleMap, WideKeys, insert_sorted
from ..kdtree.traversal import COMPACT_BITS
from .bound_grid import BoundGrid

CANDIDATES = 48  # default particles stored per cell (0: no tables)
MAX_CANDIDATES = 63  # the build asks the tree for K + 1 <= 64 neighbours
TABLE_MIN_Q = 0.03  # cells whose bound is below this fraction of the max keep no table
TABLE_MIN_SHARE = 0.65  # no tables when a sample says they would certify fewer lookups than this
STEP = 4  # candidates tested per loop step (their indices read as one packet)
_CERT_SLACK = 1.0 - 1e-5  # float32 slack on the certificate and the early exit
# Rows built from compact keys are in distance order only to within their quantum (d^2 to 2^-8):
# a later candidate is at least this fraction (< sqrt(1 - 2^-8)) of an earlier one's distance.
_ORDER_SLACK = 0.998
SENTINEL = 0xFFFF  # a table's empty slot (offsets are 16 bits)
SEGMENT = 0x8000  # an offset's top bit: from the row's second base (offsets are 15 bits)
SPAN = SEGMENT - 1  # each base's offsets are below this (<= SEGMENT - 1: none reads SENTINEL)


def default_candidates(neighbors: int) -> int:
    """Table size K for ``neighbors``: 48, at least ``neighbors``; 0 when that exceeds 63.

    Larger tables certify more lookups and cost 2 bytes per candidate per busy cell; beyond 48
    the gain in render time was small on the smoke plume, and 32 rendered 6-10% slower (ad hoc
    runs, quoted in the README; bench_render times 48 against no tables).
    """
    k = max(CANDIDATES, int(neighbors))
    return k if k <= MAX_CANDIDATES else 0


def index_bits(n: int) -> int:
    """Node-index bits of the table walk's compact keys for a map of ``n`` particles: the fewest
    that hold its indices (``n`` below 2^bits - 1), at least 17 and at most ``COMPACT_BITS``.

    Fewer index bits leave the distance code more exponent range: no floor at 17 bits, one under
    0.002% of the walk's radius at 19, 0.55% at 20. The lookups' early exit gives up that floor
    (``CandidateTable.knn``): with 17 bits the 100k plume's lookups took 0.955x their time with
    20 (`bench_tables --against`, the lookups alone, quartiles 0.90-0.99; renders within
    noise), so small maps need not pay for the index range of large ones."""
    return min(COMPACT_BITS, max(17, (int(n) + 1).bit_length()))


def key_codec(pmap: ParticleMap, reach: float):
    """The k-best keys of a table walk within ``reach``: ``CompactKeys`` of ``index_bits``
    (32-bit; the walk 2.7-2.9x faster than with 64-bit keys at 100k-1M particles on znver1,
    1.37x at 100k on the Xeon) where the map's node indices and the squared reach fit them,
    else ``WideKeys``."""
    fits = pmap.n < CompactKeys.limit and CompactKeys.R2_MIN <= reach * reach <= CompactKeys.R2_MAX
    return CompactKeys(reach * reach, index_bits(pmap.n)) if fits else WideKeys


def _reach(grid: BoundGrid, cells) -> np.ndarray:
    """(len(cells),) float64: how far a table walk from each cell's centre looks (its search
    radius plus a half-diagonal, rounded up)."""
    return (grid.search_of(cells).astype(np.float64) + grid.half_diagonal) * (1.0 + 1e-5)


def table_codec(pmap: ParticleMap, grid: BoundGrid, cells):
    """``key_codec`` for the table walks of ``cells``: one scale for all of them."""
    return key_codec(pmap, float(_reach(grid, cells).max()) * (1.0 + 1e-5))  # bounds every float32 reach


def centre_keys(pmap: ParticleMap, grid: BoundGrid, cells, K: int, codec=None):
    """The K nearest particles of the centres of ``cells`` and their certificates, on the device.

    Returns ``(ids, cert)``: K ``mi.UInt32`` arrays of node indices, ascending by distance
    (``NONE`` where missing; with ``CompactKeys`` the K smallest keys, in distance order to
    within their quantum and ``floor``), and ``mi.Float`` D, a lower bound of the (K+1)-th key's
    distance (the search's reach where there is none): every particle outside a cell's K is at
    least D from its centre. Each cell's walk reaches no farther than its own search radius plus
    a half-diagonal: no lookup in the cell looks beyond (and the tighter ball from the start
    made the table walk 1.16x faster than one reach for all, on the 100k plume's busy cells).
    ``codec``: the keys (None: ``table_codec`` of ``cells``).
    """
    reach_np = _reach(grid, cells)
    reach = aligned_array(mi.Float, reach_np.astype(np.float32))
    codec = codec or table_codec(pmap, grid, cells)
    with hardware_gathers():  # the walk's masks vary by lane (see pm_medium._gather)
        keys = pmap.nearest_keys(grid.centre_points(cells), min(K + 1, pmap.n), max_radius=reach, keys=codec)
        dr.eval(keys)  # the walk alone: fused with the kernel that reads its keys it ran 40x longer
    if K < pmap.n:
        cert = dr.select(codec.index(keys[K]) == NONE, reach, dr.sqrt(codec.d2_lo(keys[K])))
    else:
        cert = reach
    return [codec.index(k) for k in keys[:K]], cert


def busy_cells(grid: BoundGrid) -> np.ndarray:
    """Flat indices (int64 numpy, ascending) of the cells that get a table: those where lookups
    search and whose bound is at least ``TABLE_MIN_Q`` of the grid's largest."""
    return np.nonzero((grid.search_np > 0) & (grid.upper_np >= TABLE_MIN_Q * grid.max_bound))[0]


def certified_share(
    pmap: ParticleMap, grid: BoundGrid, neighbors: int, K: int, cells, samples: int = 512, points: int = 8
):
    """Share of lookups in ``cells`` that tables of K would certify, estimated on a sample.

    Up to ``samples`` of the cells (evenly spaced in index order) get their table's certificate
    D (the centre's (K+1)-th neighbour distance) and ``points`` fixed pseudo-random lookups each
    (seeded: a rebuild of the same particles decides the same way); a lookup at x, r = |x - c|,
    is certified when its k-th neighbour (within the cell's search radius) is closer than D - r,
    as in ``CandidateTable.knn``. ``cells``: flat indices of the busy cells (x fastest);
    ``K``: table size; ``neighbors``: eq. 4's N. Returns a float in [0, 1].
    """
    pick = np.asarray(cells)[np.unique(np.linspace(0, len(cells) - 1, min(samples, len(cells))).astype(np.int64))]
    search = grid.search_of(pick).astype(np.float64)
    centres = grid.centres(pick).astype(np.float64)
    cert = np.asarray(centre_keys(pmap, grid, pick, K)[1], np.float64)
    offsets = (np.random.default_rng(0).random((len(pick), points, 3)) - 0.5) * grid.cell
    x = (centres[:, None, :] + offsets).reshape(-1, 3)
    radius = np.repeat(search, points)
    _, dk = pmap.knn(x, neighbors, max_radius=aligned_array(mi.Float, radius.astype(np.float32)))
    dk = np.minimum(np.asarray(dk, np.float64), radius)
    r = np.linalg.norm(offsets, axis=2).reshape(-1)
    return float(np.mean(dk < np.repeat(cert, points) - r))


class CandidateTable:
    """The K nearest particles of the centres of a bound grid's busy cells, with certificates.

    Build with ``CandidateTable.build`` (None when no cell needs a table, or when tables would
    not pay: ``certified_share`` below ``TABLE_MIN_SHARE``). Only cells that hold most of the
    searches get one: a bound of at least ``TABLE_MIN_Q`` of the grid's maximum.

    Attributes:
        candidates: K, particles per table.
        cells: number of cells with a table.
        dropped: busy cells left without one (their candidates spanned more than 16 bits).
        slot_np: (grid cells,) uint32 numpy, each cell's table row (0xFFFFFFFF: none).
        nbytes: device bytes (tables, certificates, bases, the occupancy bits and the particles'
            positions).
    """

    def __init__(self, pmap: ParticleMap, grid: BoundGrid, neighbors: int, K: int, cells: np.ndarray):
        self.neighbors, self.candidates = int(neighbors), int(K)
        self.grid = grid
        # Candidates are stored as 16-bit offsets into a copy of the positions in Morton order,
        # where a cell's nearest particles lie close together: half the bytes of 32-bit
        # indices. Each is 15 bits from one of the row's two bases (the top bit says which):
        # nearest particles that straddle a large Morton block sit in two runs of ranks, and
        # one 16-bit base left 11-13% of the 300k plume's busy cells and 24-26% of the 1M
        # plume's without a table; two cover all but 1% and 3-4%, and the plume rendered
        # 1.10-1.15x faster at 300k, 1.03x at 1M and the same at 100k (paired medians of 24
        # renders). A cell whose candidates need more keeps no table (its lookups walk the tree).
        pos = pmap.positions_numpy()
        code = np.asarray(morton_cell(as_point3f(pos), pmap.bbox, 10))
        order = np.argsort(code)  # any order of equal codes will do; introsort is 4x faster here
        rank = np.empty(pmap.n, np.uint32)
        rank[order] = np.arange(pmap.n, dtype=np.uint32)
        codec = table_codec(pmap, grid, cells)
        off, base, cert, fits = self._rows(pmap, grid, cells, K, aligned_array(mi.UInt32, rank), codec)
        cells, off, base, cert = cells[fits], off[fits], base[fits], cert[fits]
        self.cells = len(cells)
        self.dropped = int((~fits).sum())
        # Which cells have a table, one bit each, and per 32 cells the tables before them: a
        # cell's row is that count plus the set bits below its own (8 bytes per 32 cells
        # instead of a 4-byte row index per cell).
        self._cells_np = cells
        bits = np.zeros(-(-grid.size // 32) * 32, bool)
        bits[cells] = True
        mask = np.packbits(bits, bitorder="little").view("<u4").astype(np.uint32)
        prefix = np.concatenate([[0], np.cumsum(bits.reshape(-1, 32).sum(1))[:-1]]).astype(np.uint32)
        occupancy = np.stack([mask, prefix], 1)
        pos4 = np.zeros((pmap.n + 1, 4), np.float32)
        pos4[:-1, :3] = pos[order]
        pos4[-1, :3] = 1e18  # the sentinel offset's particle: far, never inserted
        words = np.ascontiguousarray(off)  # two 16-bit offsets per word, low first
        self._table = aligned_array(mi.UInt32, words)
        self._cert = aligned_array(mi.Float, cert)
        self._base = aligned_array(mi.UInt32, base.astype(np.uint32))  # (M, 2), one read per lookup
        self._occupancy = aligned_array(mi.UInt32, occupancy)
        self._pos4 = aligned_array(mi.Float, pos4)
        self._far_id = dr.opaque(mi.UInt32, pmap.n)
        dr.eval(self._table, self._cert, self._base, self._occupancy, self._pos4)
        self._abs_slack = dr.opaque(mi.Float, 1e-5 * float(grid.cell.min()))
        self._floor = dr.opaque(mi.Float, codec.floor)  # rows order by distance only above it
        self._steps = 2 * off.shape[1] // STEP
        self.nbytes = words.nbytes + cert.nbytes + base.nbytes + occupancy.nbytes + pos4.nbytes

    @staticmethod
    def _rows(pmap, grid, cells, K, rank, codec, chunk: int = 1 << 16):
        """Each cell's table row, built on the device, ``chunk`` cells per kernel.

        Returns host arrays: (M, W) uint32 words of 16-bit offsets (two per word, low first;
        ``SENTINEL`` in empty slots, the row padded to a multiple of ``STEP``), (M, 2) uint32
        bases (the row's smallest Morton rank, and its smallest at least ``SPAN`` above that:
        offsets with the ``SEGMENT`` bit count from the second), (M,) float32 certificates and
        (M,) bool, whether the row's offsets fit. ``rank``: ``mi.UInt32`` Morton rank per node;
        ``codec``: the walks' keys (``table_codec`` of all of ``cells``).
        """
        slots = -(-K // STEP) * STEP
        W = slots // 2
        words = np.empty((len(cells), W), np.uint32)
        base = np.empty((len(cells), 2), np.uint32)
        cert = np.empty(len(cells), np.float32)
        fits = np.empty(len(cells), bool)
        for a in range(0, len(cells), chunk):
            ids, d = centre_keys(pmap, grid, cells[a : a + chunk], K, codec)
            r = [dr.gather(mi.UInt32, rank, i, i != NONE) for i in ids]
            # Two bases, greedily: the smallest rank, then the smallest beyond its reach (the
            # fewest intervals of SPAN that cover a set of points start at its leftmost one).
            lo = mi.UInt32(NONE)
            for i, ri in zip(ids, r):
                lo = dr.minimum(lo, dr.select(i != NONE, ri, NONE))
            far = [(i != NONE) & (ri - lo >= SPAN) for i, ri in zip(ids, r)]
            hi = mi.UInt32(NONE)
            for f, ri in zip(far, r):
                hi = dr.minimum(hi, dr.select(f, ri, NONE))
            span = mi.UInt32(0)
            offs = []
            for i, ri, f in zip(ids, r, far):
                o = dr.select(f, ri - hi, ri - lo)
                span = dr.maximum(span, dr.select(i != NONE, o, 0))
                o = dr.minimum(dr.select(f, o | SEGMENT, o), SENTINEL)  # a row that does not fit is dropped
                offs.append(dr.select(i != NONE, o, SENTINEL))
            offs += [mi.UInt32(SENTINEL)] * (slots - K)
            m = dr.width(d)
            out = dr.empty(mi.UInt32, m * W)
            at = dr.arange(mi.UInt32, m) * W

            def write(out=out, at=at, offs=offs):
                for w in range(W):
                    dr.scatter(out, offs[2 * w] | (offs[2 * w + 1] << 16), at + w)

            # One kernel for the W words, not W that each redo the K rank gathers.
            scatters_in_one_kernel(write)
            ok = span < SPAN
            hi = dr.select(hi == NONE, lo, hi)
            dr.eval(out, lo, hi, d, ok)
            words[a : a + m] = np.asarray(out).reshape(m, W)
            base[a : a + m, 0], base[a : a + m, 1] = np.asarray(lo), np.asarray(hi)
            cert[a : a + m], fits[a : a + m] = np.asarray(d), np.asarray(ok)
        return words, base, cert, fits

    @property
    def slot_np(self) -> np.ndarray:
        """(grid cells,) uint32 numpy, each cell's table row (0xFFFFFFFF: none); host only."""
        slot = np.full(self.grid.size, NONE, np.uint32)
        slot[self._cells_np] = np.arange(len(self._cells_np), dtype=np.uint32)
        return slot

    @classmethod
    def build(cls, pmap: ParticleMap, grid: BoundGrid, neighbors: int, candidates: int, check_share: bool = True):
        """The tables of ``grid``'s busy cells with ``candidates`` particles each, or None when
        ``candidates`` (capped at the particle count) is below ``neighbors``, no cell is busy, or
        (``check_share``) a sample of lookups says tables would certify fewer than
        ``TABLE_MIN_SHARE`` of them."""
        K = min(int(candidates), pmap.n)
        if K < neighbors or grid.max_bound <= 0.0:
            return None
        cells = busy_cells(grid)
        if not len(cells):
            return None
        # Dense gas in coarse cells makes most lookups read a table and then walk the tree
        # anyway. scripts/bench_tables.py (plume, pmvolpath, 256x256, 16 spp; render time without
        # tables over with): certified share 0.96 -> 1.96x, 0.87 -> 1.33x, 0.80 -> 1.27x,
        # 0.70 -> 1.12x, 0.65 (700k) -> 1.11x, 0.60 (1M particles, 128 cells along the box) ->
        # 0.97x; EG 99 at 0.67 -> 1.19x. Near and below the crossover the tables cost build
        # time and memory for little (at 700k a 0.58 s build for 0.23 s of render: a loss in
        # the time-step loop, which rebuilds every frame), so they are built only above 0.65.
        if check_share and certified_share(pmap, grid, neighbors, K, cells) < TABLE_MIN_SHARE:
            return None
        return cls(pmap, grid, neighbors, K, cells)

    def knn(self, p, idx, radius, active):
        """kNN of world points ``p`` from their cell's table: (certified, d_nearest, d_kth).

        Args:
            p: ``mi.Point3f`` world points; ``idx``: their cells (``BoundGrid.cell_index``);
            radius: ``mi.Float`` search radius of each lane (the cell's); active: ``mi.Bool``.

        Returns:
            ``mi.Bool`` certified lanes and two ``mi.Float`` distances (world units): the same
            answer as ``ParticleMap.knn`` with ``radius`` wherever the mask is set (same float32
            distances, same strict insertion).
        """
        k = self.neighbors
        occ = dr.gather(mi.Array2u, self._occupancy, idx >> 5, active)
        bit = idx & 31
        has = active & (((occ[0] >> bit) & 1) != 0)
        slot = occ[1] + dr.popcnt(occ[0] & ((mi.UInt32(1) << bit) - 1))
        base = dr.gather(mi.Array2u, self._base, slot, has)
        c = self.grid.cell_centre(p)
        # r, rounded up: float32 centres and norms may differ from the build's by an ulp or so.
        rx = dr.norm(p - c) * (1.0 + 1e-5) + self._abs_slack
        r2max = dr.maximum(dr.square(radius), TINY)
        zero_u = dr.zeros(mi.UInt32, dr.width(slot))
        steps = self._steps

        def position(i):
            rec = dr.gather(mi.Array4f, self._pos4, i, has)
            return mi.Point3f(rec[0], rec[1], rec[2])

        def cond(j, *best):
            return has & (j < steps)

        def body(j, *best):
            # STEP candidates per step: their offsets in one 8-byte load.
            words = dr.gather(mi.Array2u, self._table, slot * steps + j, has)
            new = best
            for m in range(STEP):
                o = (words[m // 2] >> (16 * (m % 2))) & SENTINEL
                at = dr.select(o >= SEGMENT, base[1] + (o & (SEGMENT - 1)), base[0] + o)
                s = position(dr.select(o == SENTINEL, self._far_id, at))
                d2 = dr.squared_norm(s - p)  # the tree's float32 distance, for identical answers
                new = insert_sorted(new, d2, d2 < new[k - 1])
            # Sorted by distance to c: every later candidate is >= |s - c| - r from p (to within
            # the compact keys' order; below their floor they order by index, so there >= 0).
            ds = dr.norm(s - c)
            lb = (dr.minimum(ds * _ORDER_SLACK, ds - self._floor) - rx) * _CERT_SLACK
            done = (lb > 0.0) & (dr.square(lb) > new[k - 1])
            return (dr.select(done, steps, j + 1), *new)

        best = tuple(r2max + dr.zeros(mi.Float, dr.width(slot)) for _ in range(k))
        state = dr.while_loop(
            state=(zero_u,) + best,
            cond=cond,
            body=body,
            labels=("j",) + tuple(f"best{m}" for m in range(k)),
            label="pm_medium.table_knn",
        )
        best = state[1:]
        margin = (dr.gather(mi.Float, self._cert, slot, has) - rx) * _CERT_SLACK
        ok = has & (margin > 0.0) & (best[k - 1] < dr.square(margin))
        d_near = dr.select(has & (best[0] < r2max), dr.sqrt(best[0]), dr.inf)
        d_kth = dr.select(has & (best[k - 1] < r2max), dr.sqrt(best[k - 1]), dr.inf)
        return ok, d_near, d_kth
