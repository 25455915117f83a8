"""The one stack-free traversal of a left-balanced kd-tree, and the sorted k-best insertions
(of distances, and of keys that carry each neighbour's index: exact 64-bit ones, and 32-bit ones
that quantise the distance, for the candidate tables of maps below 2^17 particles).

I. Wald, "A Stack-Free Traversal Algorithm for Left-Balanced k-d Trees" (2022): nodes are in
heap order (children of i at 2i+1 and 2i+2), so the walk needs no stack, only ``(curr, prev)``.
Arriving at a node from its parent we *visit* its particle and go to the close child; back from
the close child we go to the far child; back from the far child we go up; the walk ends on
stepping above its start node. A child is entered only if the query's *cull* test accepts its
subtree's bounding box. Every query (kNN, cylinder counts) is this walk with its own visit and
cull, as in Wald's cudaKDTree, so it needs no ``dr.alloc_local`` and compiles inside a Mitsuba
medium's methods (symbolic virtual calls) as well as at top level.

Device layout of a node (``STRIDE`` float32 values, one record per node so a visit touches one
cache line): particle x y z, split axis, subtree box lo xyz, hi xyz.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

STRIDE = 10  # float32 values per node record
POINT, AXIS, LO, HI = 0, 3, 4, 7  # offsets in a node record


def parent(i):
    """Heap parent of node ``i``; the parent of the root is 0xFFFFFFFF in UInt32 arithmetic."""
    return ((i + 1) >> 1) - 1


def gather_point(nodes, idx, offset, active):
    """``mi.Point3f`` stored at ``offset`` in the records of nodes ``idx``."""
    base = idx * STRIDE + offset
    return mi.Point3f(*(dr.gather(mi.Float, nodes, base + a, active) for a in range(3)))


def insert_sorted(best, d2, mask):
    """Insert ``d2`` into the ascending list ``best`` (k values; the largest drops out) where
    ``mask`` is set: a min/max network, no branches. Returns the new list."""
    new = [dr.select(mask, dr.minimum(best[0], d2), best[0])]
    for j in range(1, len(best)):
        new.append(dr.select(mask, dr.minimum(best[j], dr.maximum(best[j - 1], d2)), best[j]))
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


COMPACT_BITS = 17  # node-index bits of a compact key
COMPACT_NONE = (1 << COMPACT_BITS) - 1  # a compact key's "no particle" index field
_KEEP = 0xFFFFFFFF ^ COMPACT_NONE  # a compact key's distance bits


class WideKeys:
    """64-bit k-best keys (``distance_key``): exact distances, any particle count."""

    limit = 0xFFFFFFFF  # node indices below this (NONE marks a missing neighbour)
    make = staticmethod(distance_key)
    d2_lo = d2_hi = staticmethod(key_distance)
    index = staticmethod(key_index)

    @staticmethod
    def top():
        return mi.UInt64(0xFFFFFFFFFFFFFFFF)


class CompactKeys:
    """32-bit k-best keys for maps of fewer than ``COMPACT_NONE`` particles, for walks bounded by
    a squared radius ``r2max``: the bits of d^2 / 2^e (a power of two taking ``r2max`` to at most
    1/2, so the float's top two bits are zero and drop out), their top 15 (7 exponent bits and 8
    mantissa bits: d^2 to within 2^-8 of itself) above a ``COMPACT_BITS``-bit node index. They
    order by that quantised d^2, ties by index, so a k-best list holds the k smallest keys, a set
    that can differ from the k nearest only within one quantum; ``d2_lo`` and ``d2_hi`` bracket a
    key's exact d^2. Half the registers of 64-bit keys: the 49-neighbour table walk 1.37x faster
    (0.184 -> 0.134 s over the 100k plume's busy cells). The scale is opaque, so walks of any
    radius share one kernel.
    """

    limit = COMPACT_NONE
    R2_MIN, R2_MAX = 2.0**-100, 2.0**100
    _LOW = (1 << (COMPACT_BITS - 2)) - 1  # the scaled float's bits below those a key keeps

    def __init__(self, r2max: float):
        if not (self.R2_MIN <= r2max <= self.R2_MAX):  # the scale must be a normal float32
            raise ValueError(f"CompactKeys: r2max must be in [2^-100, 2^100], got {r2max!r}")
        e = math.ceil(math.log2(r2max)) + 1
        self._scale = dr.opaque(mi.Float, 2.0**-e)
        self._inv = dr.opaque(mi.Float, 2.0**e)

    def make(self, d2, index):
        bits = dr.reinterpret_array(mi.UInt32, mi.Float(d2) * self._scale)  # exact: a power of 2
        return ((bits << 2) & _KEEP) | (mi.UInt32(index) & COMPACT_NONE)  # NONE -> COMPACT_NONE

    def d2_lo(self, key):
        return dr.reinterpret_array(mi.Float, (mi.UInt32(key) & _KEEP) >> 2) * self._inv

    def d2_hi(self, key):
        return dr.reinterpret_array(mi.Float, ((mi.UInt32(key) & _KEEP) >> 2) | self._LOW) * self._inv

    @staticmethod
    def index(key):
        i = mi.UInt32(key) & COMPACT_NONE
        return dr.select(i == COMPACT_NONE, mi.UInt32(0xFFFFFFFF), i)

    @staticmethod
    def top():
        return mi.UInt32(0xFFFFFFFF)


def insert_keys(best, key, mask, top):
    """Insert ``key`` into the ascending key list ``best`` where ``mask`` is set (min/max network;
    a masked lane inserts ``top``, the largest key of its type (``WideKeys.top()``,
    ``CompactKeys.top()``), which changes nothing)."""
    key = dr.select(mask, key, top)
    new = [dr.minimum(best[0], key)]
    for j in range(1, len(best)):
        new.append(dr.minimum(best[j], dr.maximum(best[j - 1], key)))
    return new


def walk(
    nodes,
    n: int,
    state: tuple,
    visit,
    cull,
    close_right=None,
    start=None,
    active=True,
    labels=(),
    label="pm_medium.kdtree.walk",
):
    """Walk the tree ``nodes`` (``n`` node records, see the module docstring) for every lane.

    Args:
        nodes: ``mi.Float`` node records.
        n: node count.
        state: tuple of per-lane Dr.Jit arrays, the query's own loop state; its width sets the
            walk's width (all of it must be full width: see NOTES on width-1 loop state).
        visit: ``visit(curr, p, mask, *state) -> state``, called every step; ``mask`` is set on
            the step that arrives at node ``curr`` from its parent, whose particle is ``p``.
        cull: ``cull(lo, hi, *state) -> Bool``: True where a subtree with box [lo, hi] may
            still hold an answer, given the state after the visit.
        close_right: ``close_right(curr, p) -> UInt32`` 1 where the right child is the close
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

    def body(curr, prev, *st):
        valid = curr < n
        p = gather_point(nodes, curr, POINT, valid)
        par = parent(curr)
        from_parent = prev == par
        st = tuple(visit(curr, p, from_parent, *st))
        if close_right is None:
            close = 2 * curr + 1
            far = close + 1
        else:
            right = close_right(curr, p)
            close = 2 * curr + 1 + right
            far = 2 * curr + 2 - right
        from_close = prev == close
        target = dr.select(from_parent, close, far)
        want = (from_parent | from_close) & (target < n)
        lo = gather_point(nodes, target, LO, want)
        hi = gather_point(nodes, target, HI, want)
        down = want & cull(lo, hi, *st)
        # Close child culled on the way down: pretend we came back from it, try the far one
        # (a leaf has neither, so it goes straight up: half the nodes visited are leaves).
        retry = from_parent & ~down & (2 * curr + 1 < n)
        nxt = dr.select(down, target, dr.select(retry, curr, par))
        prv = dr.select(retry, close, curr)
        return (nxt, prv, *st)

    labels = ("curr", "prev") + tuple(labels or (f"s{j}" for j in range(k)))
    out = dr.while_loop(state=(curr, stop) + tuple(state), cond=cond, body=body, labels=labels, label=label)
    return out[2:]
