"""The one stack-free traversal of a left-balanced kd-tree, and the sorted k-best insertions
(of distances, and of keys that carry each neighbour's index: exact 64-bit ones, and 32-bit ones
that quantise the distance, for the candidate tables of maps below 2^20 - 1 particles).

I. Wald, "A Stack-Free Traversal Algorithm for Left-Balanced k-d Trees" (2022): nodes are in
heap order (children of i at 2i+1 and 2i+2), so the walk needs no stack, only ``(curr, prev)``.
Arriving at a node from its parent we *visit* its particle and go to the close child; back from
the close child we go to the far child; back from the far child we go up; the walk ends on
stepping above its start node. A child is entered only if the query's *cull* test accepts its
subtree's bounding box. In the fast layout a child that is a leaf is never entered: the step
that tries it visits its particle (read from its box, which is the particle), which saves the
steps into and out of it (``FastTree.inline_leaves``). Every query (kNN, cylinder counts) is
this walk with its own visit and cull, as in Wald's cudaKDTree, so it needs no
``dr.alloc_local`` and compiles inside a Mitsuba medium's methods (symbolic virtual calls) as
well as at top level.

Two device layouts of the same tree (``LAYOUTS``), one interface (``record``, ``child_box``):

- ``FastTree`` ("fast", the default): one 64-byte record per internal node, the particle
  x y z, the split axis and its two children's subtree boxes (float32), so that a walk step
  reads one cache line; leaves need no record (a leaf's box is its particle): 32 bytes per
  particle.
- ``CompactTree`` ("compact"): one 16-byte record per node, the particle x y z (float32 bits)
  and a word packing the split axis (top 2 bits) with the node's subtree box as six 5-bit codes
  (lo xyz, hi xyz) on the grid of its *anchor*: its parent if that is on the top ``levels``
  levels, else its ancestor on the last of them. Each of those top nodes keeps its grid in
  float32 (origin and quantum per axis, 24 bytes; ``build_jit.anchor_grid``); ``levels`` keeps
  every node within ``ANCHOR_DEPTH`` levels of its anchor. Codes round outwards (lo down, hi
  up, beyond the decode's rounding), so a decoded box holds the exact one: culls stay
  conservative and queries exact. About 17.5 bytes per particle. Slower, because quantised
  boxes cull less (6% more steps for an 8-NN over the spiral's box) and each step decodes:
  ``bench_particlemap`` timed kNN at 1.00-1.13x the fast layout's, cylinder counts 1.12-1.18x,
  before the fast layout visited leaves from their parents; since, on znver1, 1.30-1.32x for
  8-NN, 1.75-1.83x for 32-NN and 1.20-1.30x for cylinder counts, against the fast layout's
  earlier 40-byte records; against its 64-byte records (``FastTree``), 1.67-2.07x for 8-NN,
  2.08-2.71x for 32-NN and 1.75-2.36x for cylinder counts (stop 41). Culling by split planes
  alone below the top 12 levels (16 bytes, no codes) was tried: renders without tables 1.7x
  slower.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ..geometry import fmax, fmin

LAYOUTS = ("fast", "compact")  # ParticleMap(layout=...), the medium's 'tree' parameter
CODE_BITS = 5  # bits per box coordinate code (compact)
QMAX = (1 << CODE_BITS) - 1
AXIS_SHIFT = 6 * CODE_BITS  # the axis fills a compact word's top 2 bits
ANCHOR_DEPTH = 4  # a compact node is at most this many levels below its anchor (3-5: within 3%)
# An anchor's grid: codes 0..QMAX span its box and _ROUND_MARGIN quanta each side; a quantum is
# never below 2^-13 / QMAX of the box's magnitude, so it spans many float32 steps there and the
# rounding of the build's and the decode's arithmetic stays well below the margin.
_MIN_Q_REL = 2.0**-13
_ROUND_MARGIN = 0.125  # codes round outwards by this many quanta beyond the exact ones


def box_levels(n: int) -> int:
    """Tree levels (from the root) whose nodes are compact anchors, for ``n`` nodes: at least 1,
    and enough that the last level is at most ``ANCHOR_DEPTH`` below the last of them."""
    return max(1, n.bit_length() - ANCHOR_DEPTH)


def parent(i):
    """Heap parent of node ``i``; the parent of the root is 0xFFFFFFFF in UInt32 arithmetic."""
    return ((i + 1) >> 1) - 1


class FastTree:
    """The fast layout's device array (see the module docstring).

    Internal node i (i < n // 2) has a 64-byte record, slot i + 1 of ``nodes``, in four
    packets of four float32: its particle and split axis, then its children's subtree boxes,
    left and right, as (lo xyz, hi x) each, then (hi y z) of both. Slot 0 holds the root's box
    in its left place. Leaves have no record: a leaf's box is its particle, which its parent's
    record holds. So a walk step reads one cache line, the node's, in three packet loads.
    Against ten-float records per node (ten separate gathers over two lines; ``bench_walk
    --against 5f2a15f``, paired medians of 7, znver1, answers bit for bit the same): 8-NN at the
    bound grid's centres 0.48x the time at 1M and 0.54x at 100k, the tables' walks 0.76x,
    cylinder counts 0.72x, renders 0.73x (1M plume) and 0.80x (100k, no tables); in 32 bytes
    per particle instead of 40.

    Attributes:
        nodes: ``mi.Float`` of ``(n // 2 + 1) * STRIDE`` values, the records.
        n: node count, ``mi.UInt32`` (opaque: maps of other sizes reuse the kernels).
        count: node count, int.
    """

    layout = "fast"
    # Leaves are visited from their parent (``walk``): a leaf's box is its particle, so that
    # costs no read. Against stepping into them (bench_walk, paired, stop 35): 8-NN at the
    # bound grid's centres 0.89-0.90x the time, cylinder counts 0.90x, renders 0.92-0.96x,
    # table walks 0.98x; the compact layout's walk, unchanged, read 0.91-0.99x (the noise).
    inline_leaves = True
    STRIDE = 16  # float32 values per record (slot)
    PACKET = 4  # float32 values per packet load
    BOX = 1  # first packet of the children's boxes: (lo xyz, hi x), left then right
    HI_YZ = 6  # the (hi y, hi z) pairs, left then right, in units of 2 values

    def __init__(self, nodes, n: int):
        self.nodes = nodes
        self.count = int(n)
        self.n = dr.opaque(mi.UInt32, self.count)
        self._half = self.n >> 1  # the first leaf

    @staticmethod
    def slots(n: int) -> int:
        """Records of a tree of ``n`` nodes: one per internal node, and slot 0 for the root's box."""
        return n // 2 + 1

    @property
    def nbytes(self) -> int:
        """Device bytes of the records."""
        return self.slots(self.count) * self.STRIDE * 4

    def arrays(self) -> tuple:
        """The device arrays (for ``dr.eval``)."""
        return (self.nodes,)

    @staticmethod
    def is_right(idx):
        """Whether nodes ``idx`` are right children (the root counts as its slot's left one)."""
        return (idx != 0) & ((idx & 1) == 0)

    def record(self, idx, active):
        """``(p, axis)``: the particle (``mi.Point3f``) and split axis (``mi.UInt32``; 0 for a
        leaf) of nodes ``idx``. A leaf's particle is its box's corner in its parent's record."""
        leaf = idx >= self._half
        slot = dr.select(leaf, parent(idx) + 1, idx + 1)
        at = dr.select(leaf, self.BOX + mi.UInt32(self.is_right(idx)), 0)
        r = dr.gather(mi.Array4f, self.nodes, slot * (self.STRIDE // self.PACKET) + at, active)
        return mi.Point3f(r[0], r[1], r[2]), dr.select(leaf, 0, mi.UInt32(r[3]))

    def child_box(self, child, parent_idx, active):
        """``(lo, hi)``, two ``mi.Point3f``: the subtree boxes of nodes ``child``, children of
        ``parent_idx`` (whose record holds them; the root's parent is slot 0)."""
        right = mi.UInt32(self.is_right(child))
        slot = parent_idx + 1
        a = dr.gather(mi.Array4f, self.nodes, slot * (self.STRIDE // self.PACKET) + self.BOX + right, active)
        b = dr.gather(mi.Array2f, self.nodes, slot * (self.STRIDE // 2) + self.HI_YZ + right, active)
        return mi.Point3f(a[0], a[1], a[2]), mi.Point3f(a[3], b[0], b[1])

    def child(self, child, parent_idx, want, leaf):
        """``(lo, hi, p)``: the subtree boxes of nodes ``child`` where ``want`` (children of
        ``parent_idx``), and the particle of those that are leaves (``leaf``): a leaf's box is
        its particle, exactly, so that is the box's lower corner, no further read."""
        lo, hi = self.child_box(child, parent_idx, want)
        return lo, hi, lo

    def node_box(self, idx, active=True):
        """The subtree boxes of nodes ``idx`` (any nodes)."""
        return self.child_box(idx, parent(idx), active)

    def points_numpy(self):
        """(N, 3) float32 particles in heap order (a copy)."""
        rec = np.asarray(self.nodes).reshape(self.slots(self.count), self.STRIDE)
        half = self.count // 2
        i = np.arange(half, self.count)
        cols = (self.PACKET * (self.BOX + self.is_right(i)))[:, None] + np.arange(3)  # a leaf: its box's lower corner
        leaves = rec[parent(i) + 1][np.arange(len(i))[:, None], cols]
        return np.concatenate([rec[1 : half + 1, :3], leaves])


class CompactTree:
    """The compact layout's device arrays (see the module docstring).

    Attributes:
        nodes: ``mi.UInt32`` of ``n * STRIDE`` words, the node records in heap order.
        grids: ``mi.Float`` of ``nb * 6`` values, the code grids of the first ``nb`` nodes
            (origin xyz, quantum xyz).
        n, count: as ``FastTree``.
        levels: tree levels whose nodes are anchors (``box_levels``).
        last_level: ``levels - 1``, the anchors' last level, ``mi.Int32`` (opaque).
    """

    layout = "compact"
    # Leaves are stepped into (``walk``): a coded box does not hold the particle, and reading
    # it from the parent made 8-NN queries 1.05-1.07x and cylinder counts 1.19x slower (ad
    # hoc paired runs, stop 35).
    inline_leaves = False
    STRIDE = 4  # 32-bit words per node record: x, y, z, packed word
    WORD = 3

    def __init__(self, nodes, grids, n: int):
        self.nodes, self.grids = nodes, grids
        self.count = int(n)
        self.n = dr.opaque(mi.UInt32, self.count)
        self.levels = box_levels(self.count)
        # Opaque, as n: a map of another size (an in-place update) must reuse the kernels.
        self.last_level = dr.opaque(mi.Int32, self.levels - 1)

    @property
    def anchors(self) -> int:
        """Number of nodes with a grid (the top ``levels`` levels, at most n)."""
        return min(self.count, (1 << self.levels) - 1)

    @property
    def nbytes(self) -> int:
        """Device bytes of the records and the grids."""
        return self.count * self.STRIDE * 4 + self.anchors * 6 * 4

    def arrays(self) -> tuple:
        """The device arrays (for ``dr.eval``)."""
        return (self.nodes, self.grids)

    def record(self, idx, active):
        """As ``FastTree.record`` (four gathers: packet gathers measured no faster on LLVM)."""
        rec = [dr.gather(mi.UInt32, self.nodes, idx * self.STRIDE + j, active) for j in range(self.STRIDE)]
        p = mi.Point3f(*(dr.reinterpret_array(mi.Float, rec[a]) for a in range(3)))
        return p, rec[self.WORD] >> AXIS_SHIFT

    def anchor(self, idx):
        """The node on whose grid the children of nodes ``idx`` are coded: ``idx`` itself on
        the top ``levels`` levels, else its ancestor on the last of them."""
        depth = mi.Int32(31 - dr.lzcnt(idx + 1))
        shift = mi.UInt32(dr.maximum(depth - self.last_level, 0))
        return ((idx + 1) >> shift) - 1

    def code_anchor(self, idx):
        """The node on whose grid nodes ``idx`` are coded: their parent's ``anchor`` (the
        root's is itself)."""
        return self.anchor(dr.select(idx == 0, 0, parent(idx)))

    def child_box(self, child, parent_idx, active):
        """As ``FastTree.child_box``, decoded on the grid of ``anchor(parent_idx)``, which the
        walk knows before it knows which child."""
        return self._decode(child, self.anchor(parent_idx), active)

    def node_box(self, idx, active=True):
        """The subtree boxes of nodes ``idx`` (any nodes)."""
        return self._decode(idx, self.code_anchor(idx), active)

    def _decode(self, idx, grid, active):
        base = grid * 6
        org = [dr.gather(mi.Float, self.grids, base + j, active) for j in range(3)]
        q = [dr.gather(mi.Float, self.grids, base + 3 + j, active) for j in range(3)]
        word = dr.gather(mi.UInt32, self.nodes, idx * self.STRIDE + self.WORD, active)
        lo = [dr.fma(mi.Float((word >> (CODE_BITS * j)) & QMAX), q[j], org[j]) for j in range(3)]
        hi = [dr.fma(mi.Float((word >> (CODE_BITS * (3 + j))) & QMAX), q[j], org[j]) for j in range(3)]
        return mi.Point3f(*lo), mi.Point3f(*hi)

    def points_numpy(self):
        """(N, 3) float32 particles in heap order (a copy)."""
        words = np.asarray(self.nodes).reshape(self.count, self.STRIDE)
        return words[:, :3].view(np.float32).copy()


def insert_sorted(best, d2, mask):
    """Insert ``d2`` into the ascending list ``best`` (k values; the largest drops out) where
    ``mask`` is set: a min/max network, no branches. Returns the new list.

    Masked-off lanes insert +inf, which the network leaves out: one select instead of one per
    entry (2k + 1 operations per insertion instead of 3k; the lists are the same).
    """
    d2 = dr.select(mask, d2, dr.inf)
    new = [fmin(best[0], d2)]  # (no NaN here: the callers' masks compare d2 first)
    for j in range(1, len(best)):
        new.append(fmin(best[j], fmax(best[j - 1], d2)))
    return new


def distance_key(d2, index):
    """64-bit sort keys: a non-negative squared distance's float32 bits above a 32-bit index.

    Such bits order as the values they encode, so keys order by distance (ties by index), and a
    k-best list of keys carries each neighbour's index through one min/max network instead of a
    select network per array (25-30% faster at k = 49, for the candidate tables).
    """
    return (mi.UInt64(dr.reinterpret_array(mi.UInt32, mi.Float(d2))) << 32) | mi.UInt64(index)


def key_distance(key):
    """The squared distance (``mi.Float``) of ``distance_key`` keys."""
    return dr.reinterpret_array(mi.Float, mi.UInt32(key >> 32))


def key_index(key):
    """The node index (``mi.UInt32``) of ``distance_key`` keys."""
    return mi.UInt32(key & 0xFFFFFFFF)


COMPACT_BITS = 20  # node-index bits of a compact key: maps of up to 2^20 - 2 particles
COMPACT_NONE = (1 << COMPACT_BITS) - 1  # a compact key's "no particle" index field
MANTISSA_BITS = 8  # a compact key's d^2 to within 2^-8 of itself (above its floor)


class WideKeys:
    """64-bit k-best keys (``distance_key``): exact distances, any particle count."""

    limit = 0xFFFFFFFF  # node indices below this (NONE marks a missing neighbour)
    floor = 0.0  # keys order exactly by distance, down to 0
    make = staticmethod(distance_key)
    d2_lo = d2_hi = staticmethod(key_distance)
    index = staticmethod(key_index)

    @staticmethod
    def top():
        # Above every valid key (a non-negative float's bits leave the top bit clear), and the
        # largest as a signed integer too: ``insert_keys`` compares these keys signed.
        return mi.UInt64(0x7FFFFFFFFFFFFFFF)


class CompactKeys:
    """32-bit k-best keys for maps of fewer than ``limit`` (2^bits - 1) particles, for walks
    bounded by a squared radius ``r2max``.

    A key codes d^2 / 2^e (a power of two taking ``r2max`` to at most 1/2, so the float's sign
    and top exponent bit are zero) in its top 32 - ``bits`` bits, above a ``bits``-bit node
    index: the float's top 8 mantissa bits (d^2 to within 2^-8 of itself) under its exponent,
    counted in 24 - ``bits`` bits up from the lowest such a code reaches. Smaller d^2 (below
    ``floor``^2: under 2^-14 r2max at 20 bits, so ``floor`` is under 0.8% of the walk's
    radius; none at 17 bits, which keep all 7 exponent bits) share the lowest code, where keys
    order by index alone. So keys order by that quantised d^2, ties by index, and a k-best
    list holds the k smallest keys, a set that can differ from the k nearest only within one
    quantum (or below the floor); ``d2_lo`` and ``d2_hi`` bracket a key's exact d^2. Half the
    registers of 64-bit keys: the 49-neighbour table walk 1.37x faster with 17 index bits on
    the Xeon (0.184 -> 0.134 s over the 100k plume's busy cells), 2.7-2.9x on znver1; 20 bits
    (the default) cover the 1M plume, whose table walk took 2.9x as long with 64-bit keys; the
    tables take the fewest bits a map needs (``density.candidates.index_bits``), so smaller maps
    keep more exponent range. The scale is opaque, so walks of any radius share one kernel (one
    per index width).
    """

    limit = COMPACT_NONE  # the default keys' (an instance's own: 2^bits - 1)
    R2_MIN, R2_MAX = 2.0**-100, 2.0**100

    def __init__(self, r2max: float, bits: int = COMPACT_BITS):
        if not (self.R2_MIN <= r2max <= self.R2_MAX):  # the scale must be a normal float32
            raise ValueError(f"CompactKeys: r2max must be in [2^-100, 2^100], got {r2max!r}")
        if not 17 <= bits <= 23:  # at least one exponent bit, at most the seven a float has
            raise ValueError(f"CompactKeys: bits must be in 17..23, got {bits!r}")
        e = math.ceil(math.log2(r2max)) + 1
        self._scale = dr.opaque(mi.Float, 2.0**-e)
        self._inv = dr.opaque(mi.Float, 2.0**e)
        self.bits = int(bits)
        self.limit = self._none = (1 << self.bits) - 1  # also the "no particle" index field
        self._shift = 23 - MANTISSA_BITS  # float bits below the kept mantissa
        self._low = (1 << self._shift) - 1
        # Lowest exponent kept (as the float's biased exponent field): 2^(32 - bits - 8) codes
        # reach down from the top one a key can hold, 126; 7 exponent bits keep them all.
        self._e_min = max(0, 127 - (1 << (32 - self.bits - MANTISSA_BITS)))
        self._base = self._e_min << 23
        # Every d^2 in the lowest code is below the code's top: that distance, rounded up.
        top = 2.0 ** (self._e_min - 127 + e) * (1.0 + 2.0**-MANTISSA_BITS)
        self.floor = 0.0 if self._e_min == 0 else math.sqrt(top) * (1.0 + 1e-5)

    def make(self, d2, index):
        bits = dr.reinterpret_array(mi.UInt32, mi.Float(d2) * self._scale)  # exact: a power of 2
        code = dr.select(bits > self._base, bits - self._base, 0) >> self._shift
        return (code << self.bits) | (mi.UInt32(index) & self._none)  # NONE -> all ones

    def _code(self, key):
        return mi.UInt32(key) >> self.bits

    def d2_lo(self, key):
        code = self._code(key)
        lo = dr.reinterpret_array(mi.Float, (code << self._shift) + self._base) * self._inv
        return dr.select(code == 0, 0.0, lo)  # the lowest code holds everything below it

    def d2_hi(self, key):
        bits = ((self._code(key) << self._shift) | self._low) + self._base
        return dr.reinterpret_array(mi.Float, bits) * self._inv

    def index(self, key):
        i = mi.UInt32(key) & self._none
        return dr.select(i == self._none, mi.UInt32(0xFFFFFFFF), i)

    @staticmethod
    def top():
        return mi.UInt32(0xFFFFFFFF)


def insert_keys(best, key, mask, top):
    """Insert ``key`` into the ascending key list ``best`` where ``mask`` is set (min/max network;
    a masked lane inserts ``top``, the largest key of its type (``WideKeys.top()``,
    ``CompactKeys.top()``), which changes nothing)."""
    key = dr.select(mask, key, top)
    # 64-bit keys have their top bit clear, so as signed integers they order the same; AVX2 has
    # signed 64-bit compares but no unsigned ones (the table walk above 2^17 particles 1.28x faster).
    wide = isinstance(key, mi.UInt64)
    if wide:
        best, key = [dr.reinterpret_array(mi.Int64, b) for b in best], dr.reinterpret_array(mi.Int64, key)
    new = [dr.minimum(best[0], key)]
    for j in range(1, len(best)):
        new.append(dr.minimum(best[j], dr.maximum(best[j - 1], key)))
    return [dr.reinterpret_array(mi.UInt64, b) for b in new] if wide else new


def walk(
    tree,
    state: tuple,
    visit,
    cull,
    close_right=None,
    start=None,
    active=True,
    labels=(),
    label="pm_medium.kdtree.walk",
):
    """Walk ``tree`` (a ``FastTree`` or ``CompactTree``) for every lane.

    Args:
        tree: the tree's device arrays.
        state: tuple of per-lane Dr.Jit arrays, the query's own loop state; its width sets the
            walk's width (all of it must be full width: see NOTES on width-1 loop state).
        visit: ``visit(curr, p, mask, *state) -> state``; ``mask`` is set where node ``curr``,
            whose particle is ``p``, is visited: on arriving from its parent, or, in a tree
            whose ``inline_leaves`` is set, for a leaf, when its parent tries it (called twice
            a step then). It must test the particle exactly: such leaves are not culled.
        cull: ``cull(lo, hi, *state) -> Bool``: True where a subtree with box [lo, hi] may
            still hold an answer, given the state after the visit.
        close_right: ``close_right(curr, p, axis) -> UInt32`` 1 where the right child is the close
            one (visited first); None visits left children first.
        start: optional per-lane ``mi.UInt32`` node to start from (default: the root).
        active: ``mi.Bool`` lanes that walk at all.

    Returns:
        The final ``state``.
    """
    zero_u = dr.zeros(mi.UInt32, dr.width(state[0]))
    curr = zero_u if start is None else zero_u + start
    stop = parent(curr)
    active = mi.Bool(active) & (zero_u == 0)
    k = len(state)

    def cond(curr, prev, *st):
        return active & (curr != stop)

    n = tree.n
    half = n >> 1  # the first leaf
    inline = tree.inline_leaves

    def body(curr, prev, *st):
        valid = curr < n
        p, axis = tree.record(curr, valid)
        par = parent(curr)
        from_parent = prev == par
        st = tuple(visit(curr, p, from_parent, *st))
        if close_right is None:
            close = 2 * curr + 1
            far = close + 1
        else:
            right = close_right(curr, p, axis)
            close = 2 * curr + 1 + right
            far = 2 * curr + 2 - right
        from_close = prev == close
        target = dr.select(from_parent, close, far)
        want = (from_parent | from_close) & (target < n)
        if inline:
            # A child that is a leaf (node i is one iff i >= n // 2 in a left-balanced heap)
            # is visited from here, not stepped into: the visit tests its particle exactly, so
            # it needs no cull, and the walk saves the step into the leaf and the one back.
            leaf = want & (target >= half)
            lo, hi, leaf_p = tree.child(target, curr, want, leaf)
            st = tuple(visit(target, leaf_p, leaf, *st))
            down = want & ~leaf & cull(lo, hi, *st)
        else:
            lo, hi = tree.child_box(target, curr, want)
            down = want & cull(lo, hi, *st)
        # Close child culled or visited on the way down: pretend we came back from it, try the
        # far one (a leaf has neither, so it goes straight up; so does a node whose far child
        # was a leaf visited now).
        retry = from_parent & ~down & (2 * curr + 1 < n)
        nxt = dr.select(down, target, dr.select(retry, curr, par))
        prv = dr.select(retry, close, curr)
        return (nxt, prv, *st)

    labels = ("curr", "prev") + tuple(labels or (f"s{j}" for j in range(k)))
    out = dr.while_loop(state=(curr, stop) + tuple(state), cond=cond, body=body, labels=labels, label=label)
    return out[2:]
