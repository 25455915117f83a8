"""The same left-balanced kd-tree build as ``build.build_heap_kdtree``, as Dr.Jit kernels.

Each level's stable partitions are a few fused kernels (gathers, an exclusive prefix sum, a
scatter) instead of some forty numpy passes: the build is memory-bound, and fusing the passes is
what makes 1M particles a fraction of a second. Per-level scalars are opaque, so the kernels are
compiled once and reused by every level and every later build. The last three levels need no
partition (``_finish``), and the initial orders are sorts of 64-bit keys (``_axis_orders``). The
numpy version stays as the readable reference; tests check that both build the same tree.

Each kernel reads and writes few per-particle arrays in sequence. Dr.Jit's LLVM
allocator starts every block of 2 MiB or more on a 2 MiB boundary, so element p of each such
array falls in the same cache set, and a kernel that streams more than about eight of them
evicts its own lines (the caches are 8-way). Below 2^20 particles the one-byte arrays are
smaller and sit elsewhere; above, they joined the aligned streams, and the build took 1.45x as
long at 1,048,574 particles as at 1,048,560 (AMD EPYC, 8-lane AVX2). Hence the three sides in
one byte, no separate "placed" flags, the relabel in two kernels and at most two scans per
level instead of three.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor

import drjit as dr
import mitsuba as mi
import numpy as np

from .._scatter import scatters_in_one_kernel
from .build import HeapKDTree
from .traversal import _MIN_Q_REL, _ROUND_MARGIN, AXIS_SHIFT, CODE_BITS, LAYOUTS, QMAX, CompactTree, FastTree, parent

_L, _M, _R = 0, 1, 2  # side of a particle relative to its node's median
TINY_Q = 2.0**-120  # smallest quantum: normal float32, so codes times it stay exact
FIELD = 21  # bits per order in the packed scan (three fit a 64-bit word): a left count, a median bit
PACK_LIMIT = 1 << (FIELD - 1)  # levels whose subtrees are smaller share one 64-bit scan
FIELD32 = 10  # the same in a 32-bit word
PACK32_LIMIT = 1 << (FIELD32 - 1)  # levels whose subtrees are smaller share one 32-bit scan
F64_KEYS_LIMIT = 1 << 30  # up to this many particles the sort keys sort as float64 (_axis_orders)


def _relabel(old, ax, order, cols, ids, flat=None):
    """Rename particles by their position in their node's split-axis order (``old``: the label
    there per position, ``ax``: the node's axis per position, ``mi.UInt32`` each).

    Gathers by particle label (coordinates, sides) are then local to each subtree's range
    instead of spread over the whole array: below the top levels they hit the caches. And at
    this level a particle's side is its label's place against its node's median: no side
    array to write and gather (see the level loop). ``flat``: the input's interleaved xyz, to
    read the coordinates from while labels are still input indices (one cache line per
    particle instead of three; ``ids`` is then the identity, and the new ids are the old labels
    themselves). Placed positions hold the same particle in every order, so ``old`` is a
    permutation.
    """
    UInt = mi.UInt32
    pos = dr.arange(UInt, dr.width(old))  # the new labels
    inv = dr.empty(UInt, dr.width(old))  # old is a permutation: every entry is written
    dr.scatter(inv, pos, old)  # inv[old label] = new label
    # In its node's own axis an order already reads the new labels in sequence.
    order = [dr.select(ax == d, pos, dr.gather(UInt, inv, order[d], ax != d)) for d in range(3)]
    dr.eval(order)  # a kernel of its own: with the columns' it streamed 11 arrays (module docstring)
    if flat is not None:
        cols = [dr.gather(mi.Float, flat, old * 3 + d) for d in range(3)]
        ids = old
    else:
        cols = [dr.gather(mi.Float, c, old) for c in cols]
        ids = dr.gather(UInt, ids, old)
    dr.eval(cols, ids)
    return order, cols, ids


RELABEL_FROM_ROOT = 1 << 22  # trees larger than this relabel at the root too (see the level loop)


def _side_of(x, median, Side):
    """``_L``, ``_M`` or ``_R`` (as ``Side``) of in-order position ``x`` (``mi.UInt32``) against its
    node's median position; after a relabelling also of the particle labelled ``x``."""
    return Side(dr.select(x < median, _L, dr.select(x == median, _M, _R)))


def build_heap_kdtree_jit(points: np.ndarray) -> HeapKDTree:
    """Build the left-balanced kd-tree of ``points`` ((N, 3) float32, N >= 1) with Dr.Jit.

    Returns the same ``HeapKDTree`` (numpy arrays) as ``build_heap_kdtree``.
    """
    pts = np.ascontiguousarray(points, dtype=np.float32)
    xyz, dim, lo, hi, perm = _build(pts)
    col = lambda v: np.stack([np.asarray(c) for c in v], axis=1)  # noqa: E731
    return HeapKDTree(
        points=col(xyz),
        dim=np.asarray(dim).astype(np.uint8),
        lo=col(lo),
        hi=col(hi),
        perm=np.asarray(perm).astype(np.int64),
    )


def _axis_orders(cols):
    """The three columns' stable argsorts (``mi.UInt32`` each), as ``build.axis_order``: keys
    built on the device, sorted side by side on the host (numpy's sort releases the GIL and is
    vectorised; Dr.Jit has no sort), and their index fields read back.

    Below 2^30 particles the keys are (value bits << 30 | index): their top two bits are clear,
    so read as float64 they are positive, finite and ordered as the integers are, and numpy
    sorts float64 fastest (1M keys: 21.8 ms against 31.6 ms as uint64, best of 15).
    """
    n = dr.width(cols[0])
    shift = 30 if n <= F64_KEYS_LIMIT else 32
    keys = [np.asarray(_sort_keys(c, shift)) for c in cols]
    # In place: the keys are ours alone (on the CPU a view of the fresh kernel output, else a
    # host copy), and a sorted copy would cost page faults on 8 bytes per particle per axis.
    keys = [k if k.flags.writeable else k.copy() for k in keys]
    views = [k.view(np.float64) if shift == 30 else k for k in keys]
    if n < 1 << 16:
        for k in views:
            k.sort()
    else:
        with ThreadPoolExecutor(3) as ex:
            list(ex.map(np.ndarray.sort, views))
    return [mi.UInt32(mi.UInt64(k) & ((1 << shift) - 1)) for k in keys]


def _sortable(v):
    """``build.sort_keys``'s high half: float32 bits that order as unsigned integers."""
    b = dr.reinterpret_array(mi.UInt32, v)
    return b ^ dr.select((b >> 31) != 0, mi.UInt32(0xFFFFFFFF), mi.UInt32(0x80000000))


def _sort_keys(col, shift=32):
    """``build.sort_keys`` of a ``mi.Float`` column, on the device (``mi.UInt64``), the value
    bits shifted by ``shift`` (30 or 32) above the index: one fused kernel instead of several
    numpy passes (0.4-0.6 s at 10M on the host)."""
    return (mi.UInt64(_sortable(col)) << shift) | mi.UInt64(dr.arange(mi.UInt32, dr.width(col)))


def _by_axis(order, ax, at, active=True):
    """``order[ax][at]`` per lane (``mi.UInt32``): each lane reads only its own axis' order."""
    a = [dr.gather(mi.UInt32, order[d], at, (ax == d) & active) for d in range(3)]
    return dr.select(ax == 0, a[0], dr.select(ax == 1, a[1], a[2]))


def _widest(ext):
    """The axis (``mi.UInt32``) of the largest of three extents, the first of equals (as numpy's
    argmax)."""
    UInt = mi.UInt32
    return dr.select((ext[0] >= ext[1]) & (ext[0] >= ext[2]), UInt(0), dr.select(ext[1] >= ext[2], UInt(1), UInt(2)))


def _packed_sides(sd):
    """``(packed, sides)``: the three orders' sides (``_L``, ``_M``, ``_R``) as 2-bit fields of
    one byte array, to evaluate, and the three read back from it: one stream where there were
    three (see the module docstring)."""
    packed = type(sd[0])(mi.UInt32(sd[0]) | (mi.UInt32(sd[1]) << 2) | (mi.UInt32(sd[2]) << 4))
    return packed, [(packed >> (2 * d)) & 3 for d in range(3)]


def _level_ranges(pos, sh, r):
    """Which node of a level owns each in-order position, from the positions alone.

    ``pos``: ``mi.UInt32`` in-order positions; ``sh``: the level's subtrees span 2^sh - 1 slots
    of the full levels (``depth - level``), ``r``: the nodes on the last level. Returns
    ``(j, act, start, mid)``: the node's index within the level, whether the position is in its
    subtree (not an ancestor's, placed earlier), the subtree's first position and its median's
    (``mi.UInt32`` each). A left-balanced tree's last level fills from the left, so subtree j
    holds w - 1 + clamp(r - j w, 0, w) particles (w = 2^sh) and starts at j w + min(r, j w),
    one ancestor between each two: position arithmetic instead of a per-position node array
    (a stream read and written per level) and two gathers by node per kernel.
    """
    UInt = mi.UInt32
    w = 1 << sh
    # Subtrees before b span 2 w slots each (theirs and an ancestor's), those after w; the one
    # holding the last level's end gives the same j either way.
    b = (r // w + 1) * w + r
    sh_o, r_o, w_o = dr.opaque(UInt, sh), dr.opaque(UInt, r), dr.opaque(UInt, w)
    j = dr.select(pos < dr.opaque(UInt, b), pos >> (sh_o + 1), (pos - r_o) >> sh_o)
    jw = j << sh_o
    start = jw + dr.minimum(r_o, jw)
    rest = dr.select(jw < r_o, r_o - jw, 0)  # the subtree's share of the last level, before clamping
    end = start + w_o - 1 + dr.minimum(rest, w_o)
    mid = start + (w_o >> 1) - 1 + dr.minimum(rest, w_o >> 1)
    return j, pos < end, start, mid


def _left_before(j, sh, r):
    """The particles in the left subtrees of a level's nodes before node ``j`` (``mi.UInt32``;
    ``sh``, ``r`` as in ``_level_ranges``): node j' has w/2 - 1 + clamp(r - j' w, 0, w/2) of them.

    Every node's range holds its left subtree and its median in every order, so the flags'
    exclusive scan at a range's start is this and j medians per order's field, when inactive
    positions flag nothing: arithmetic where a gather of the scan at the start was.
    """
    UInt = mi.UInt32
    w = 1 << sh
    h = w >> 1
    a = (r - h) // w + 1 if r >= h else 0  # nodes with a full share (h) of the last level
    tail = max(min(r - a * w, h), 0)  # node a's share
    sh1, a_o = dr.opaque(UInt, sh - 1), dr.opaque(UInt, a)
    return (j << sh1) - j + (dr.minimum(j, a_o) << sh1) + dr.select(j > a_o, dr.opaque(UInt, tail), 0)


def _field_at_start(before, j, bits, T):
    """One order's field of the flags' exclusive scan at node ``j``'s range start, as type ``T``:
    ``before`` (``_left_before``) left-side particles, and j medians in the field's top bit."""
    return T(before) + (T(j) << (bits - 1))


# Knuth's 16-comparator network for 7 elements (checked on all 2^7 inputs of zeros and ones).
_NET7 = ((0, 6), (2, 3), (4, 5), (0, 2), (1, 4), (3, 6), (0, 1), (2, 5), (3, 4), (1, 2), (4, 6), (2, 3), (4, 5))
_NET7 += ((1, 2), (3, 4), (5, 6))


def _sorted_on_axis(elems, present, ax):
    """``elems`` (tuples (x, y, z, id, label) per slot, as lanes) sorted on axis ``ax`` by
    (value, input index), as the stable orders; absent slots (``present`` False) sort last."""
    UInt = mi.UInt32
    big = UInt(0xFFFFFFFF)
    keyed = []
    for e, has in zip(elems, present):
        v = dr.select(ax == 0, e[0], dr.select(ax == 1, e[1], e[2]))
        keyed.append((dr.select(has, _sortable(v), big), dr.select(has, e[3], big)) + tuple(e))
    net = {3: ((0, 1), (1, 2), (0, 1)), 7: _NET7}[len(keyed)]
    for i, j in net:
        a, b = keyed[i], keyed[j]
        lt = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
        keyed[i] = tuple(dr.select(lt, y, x) for x, y in zip(a, b))
        keyed[j] = tuple(dr.select(lt, x, y) for x, y in zip(a, b))
    return [k[2:] for k in keyed]


def _box_and_axis(elems, present):
    """The box (lo, hi: 3 ``mi.Float`` each) of the present slots and its widest axis."""
    box_lo = [
        functools.reduce(dr.minimum, [dr.select(h, e[d], dr.inf) for e, h in zip(elems, present)]) for d in range(3)
    ]
    box_hi = [
        functools.reduce(dr.maximum, [dr.select(h, e[d], -dr.inf) for e, h in zip(elems, present)]) for d in range(3)
    ]
    return box_lo, box_hi, _widest([b - a for a, b in zip(box_lo, box_hi)])


def _write_node(node_label, lo, hi, dim, node, elem, box_lo, box_hi, ax, active):
    """Node ``node``'s particle, box and split axis (a leaf: its point, axis left at 0)."""
    dr.scatter(node_label, elem[4], node, active)
    for d in range(3):
        dr.scatter(lo[d], elem[d] if box_lo is None else box_lo[d], node, active)
        dr.scatter(hi[d], elem[d] if box_hi is None else box_hi[d], node, active)
    if ax is not None:
        dr.scatter(dim, ax, node, active)


def _write_small(node_label, lo, hi, dim, node, elems, size, n_o, active):
    """Node ``node`` of 1..3 particles (``elems``: 3 slots, the first ``size`` present) and its
    leaves: its box, axis, median (the second of its sorted particles if it has two or three,
    as a left-balanced subtree of 2 or 3 has one particle on its left) and the leaves' points."""
    present = [active & (j < size) for j in range(3)]
    box_lo, box_hi, ax = _box_and_axis(elems, present)
    srt = _sorted_on_axis(elems, present, ax)
    mid = [dr.select(size > 1, a, b) for a, b in zip(srt[1], srt[0])]
    _write_node(node_label, lo, hi, dim, node, mid, box_lo, box_hi, ax, active)
    for leaf, j in ((2 * node + 1, 0), (2 * node + 2, 2)):
        _write_node(node_label, lo, hi, dim, leaf, srt[j], None, None, None, active & (leaf < n_o))


def _finish(order, cols, ids, lo, hi, dim, start, mid, split, median_pos, base, sizes, n):
    """Finish the tree at the level starting at heap index ``base`` when at most three levels
    lie below it; returns each node's particle label (``mi.UInt32`` (n,)).

    The level's children then hold at most seven particles each: a contiguous run of their
    parent's split-axis order, which is already partitioned around the parent's median. Each
    child's box, split axis and median follow from its particles directly (a seven-element
    sorting network on its axis, ties by input index as in the stable orders); its children
    are the runs of that sorted list left and right of the median (at most three particles
    each), whose boxes, axes, medians and leaves follow the same way (three-element networks).
    That saves the last three levels' partitions, each a pass over every particle (against
    finishing two levels so: the 1M build 0.97-0.98x the time, median of 16 paired builds). The
    level's own particles sit at the median of their split axis' order; nodes placed earlier at
    their median in every order. Writes the boxes and axes of every node below ``base``'s level
    (leaves get their point and axis 0, as numpy's argmax of zero extents).
    """
    node_label = dr.gather(mi.UInt32, order[0], median_pos)
    dr.eval(node_label)
    args = (order, cols, ids, lo, hi, dim, start, mid, split, node_label, base, sizes, n)
    scatters_in_one_kernel(lambda: _finish_writes(*args))
    dr.eval(node_label, lo, hi, dim)
    return node_label


def _finish_writes(order, cols, ids, lo, hi, dim, start, mid, split, node_label, base, sizes, n):
    """``_finish``'s scatters: the level's particles, then its children, grandchildren and
    their leaves."""
    UInt = mi.UInt32
    level = (base + 1).bit_length() - 1
    base_o, n_o = dr.opaque(UInt, base), dr.opaque(UInt, n)
    dr.scatter(node_label, _by_axis(order, split, mid), dr.arange(UInt, dr.width(mid)) + base_o)

    first_child = 2 * base + 1
    child = dr.arange(UInt, min(2 * first_child + 1, n) - first_child) + dr.opaque(UInt, first_child)
    parent = (child - 1) // 2 - base_o
    ax_p = dr.gather(UInt, split, parent)
    run = dr.select((child & 1) == 0, dr.gather(UInt, mid, parent) + 1, dr.gather(UInt, start, parent))
    size = sizes(child, level + 1)  # 1..7
    present = [j < size for j in range(7)]
    labs = [_by_axis(order, ax_p, run + j, present[j]) for j in range(7)]
    elems = [
        tuple(dr.gather(mi.Float, cols[d], lb, h) for d in range(3)) + (dr.gather(UInt, ids, lb, h), lb)
        for lb, h in zip(labs, present)
    ]
    box_lo, box_hi, ax = _box_and_axis(elems, present)
    srt = _sorted_on_axis(elems, present, ax)
    # The child's left subtree, 0..3 particles (none in a tree whose children are its leaves).
    left = sizes(2 * child + 1, level + 2) if level + 2 < n.bit_length() else dr.zeros(UInt, dr.width(child))

    def at(k):
        """Per lane, the sorted slot k (``mi.UInt32``, 0..6) as a tuple of fields."""
        out = srt[6]
        for i in range(5, -1, -1):
            out = tuple(dr.select(k == i, a, b) for a, b in zip(srt[i], out))
        return out

    _write_node(node_label, lo, hi, dim, child, at(left), box_lo, box_hi, ax, True)
    g_left, g_right = 2 * child + 1, 2 * child + 2
    _write_small(node_label, lo, hi, dim, g_left, srt[:3], left, n_o, g_left < n_o)
    right = [at(left + 1 + j) for j in range(3)]
    _write_small(node_label, lo, hi, dim, g_right, right, size - left - 1, n_o, g_right < n_o)


def build_tree(points: np.ndarray, layout: str = "fast"):
    """Build the tree of ``points`` ((N, 3) float32, N >= 1) straight into a device layout
    (``traversal.LAYOUTS``).

    Returns ``(tree, root, perm)``: a ``traversal.FastTree`` or ``CompactTree``, ``mi.Float``
    (6,) the particles' box (lo xyz, hi xyz), and ``mi.UInt32`` (N,), the input index of each
    node's particle. Nothing per node goes through the host: the records are assembled by one
    scatter kernel at the end.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"kd-tree layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    xyz, dim, lo, hi, perm = _build(points)
    n = dr.width(perm)
    tree = _pack_fast(xyz, dim, lo, hi, n) if layout == "fast" else _pack_compact(xyz, dim, lo, hi, n)
    root = dr.empty(mi.Float, 6)  # the root's exact box: every particle's

    def write_root():
        for j, v in enumerate(lo + hi):
            dr.scatter(root, dr.gather(mi.Float, v, mi.UInt32(0)), mi.UInt32(j))

    scatters_in_one_kernel(write_root)
    # One evaluation: the points' gathers through the build's last labels fuse into the
    # records' scatter (the input-order columns need not outlive it: 12 bytes per particle less
    # at the peak than evaluating the points first; as fast, measured).
    dr.eval(tree.arrays(), root, perm)
    return tree, root, perm


def _pack_fast(xyz, dim, lo, hi, n):
    """``FastTree`` records in one scatter kernel: each internal node's particle and axis in
    its own slot, each node's box in its parent's (the root's in slot 0)."""
    T = FastTree
    nodes = dr.zeros(mi.Float, T.slots(n) * T.STRIDE)  # never-read places zero, not garbage
    i = dr.arange(mi.UInt32, n)
    own = (i + 1) * T.STRIDE  # internal nodes' slots (i < n // 2)
    box = (parent(i) + 1) * T.STRIDE  # the parent's slot (the root's: 0)
    right = mi.UInt32(T.is_right(i))
    at_lo = box + T.PACKET * (T.BOX + right)
    at_yz = box + 2 * (T.HI_YZ + right)
    internal = i < dr.opaque(mi.UInt32, n >> 1)  # opaque: a map of another size reuses the kernel
    fields = [(v, own + a, internal) for a, v in enumerate(xyz + [mi.Float(dim)])]
    fields += [(v, at_lo + a, True) for a, v in enumerate(lo + hi[:1])]
    fields += [(v, at_yz + a, True) for a, v in enumerate(hi[1:])]

    def write():
        for v, at, mask in fields:
            dr.scatter(nodes, v, at, mask)

    scatters_in_one_kernel(write)  # ten scatters into one array: one kernel, not ten
    return FastTree(nodes, n)


def _pack_compact(xyz, dim, lo, hi, n):
    """``CompactTree`` records (x, y, z, word) and the anchors' grids."""
    UInt = mi.UInt32
    idx = dr.arange(UInt, n)
    shape = CompactTree(None, None, n)  # what ``code_anchor`` reads
    a = shape.code_anchor(idx)
    # The grids of the anchors alone (the top levels: n/16 to n/8 nodes), then each node's codes
    # on its anchor's.
    first = dr.arange(UInt, shape.anchors)
    grid = [anchor_grid(dr.gather(mi.Float, lo[j], first), dr.gather(mi.Float, hi[j], first)) for j in range(3)]
    org, quantum = [g[0] for g in grid], [g[1] for g in grid]
    dr.eval(org, quantum)
    word = dim << AXIS_SHIFT
    for j in range(3):
        o, q = dr.gather(mi.Float, org[j], a), dr.gather(mi.Float, quantum[j], a)
        # Outwards by the margin: the build's and the decode's rounding are well below it.
        c_lo = dr.clip(dr.floor((lo[j] - o) / q - _ROUND_MARGIN), 0.0, QMAX)
        c_hi = dr.clip(dr.ceil((hi[j] - o) / q + _ROUND_MARGIN), 0.0, QMAX)
        word |= (UInt(c_lo) << (CODE_BITS * j)) | (UInt(c_hi) << (CODE_BITS * (3 + j)))
    S = CompactTree.STRIDE
    nodes = dr.empty(UInt, n * S)
    at = idx * S
    grids = dr.empty(mi.Float, shape.anchors * 6)  # per anchor: origin xyz, quantum xyz

    def write():  # four scatters into the records, six into the grids: two kernels
        for off, v in enumerate([dr.reinterpret_array(UInt, c) for c in xyz]):
            dr.scatter(nodes, v, at + off)
        dr.scatter(nodes, word, at + CompactTree.WORD)
        for j, v in enumerate(org + quantum):
            dr.scatter(grids, v, first * 6 + j)

    scatters_in_one_kernel(write)
    return CompactTree(nodes, grids, n)


def anchor_grid(lo, hi):
    """The code grid of boxes [lo, hi] (``mi.Float`` per axis): ``(origin, quantum)``: codes
    0..QMAX span [lo, hi] and a margin of ``_ROUND_MARGIN`` quanta each side, the quantum at
    least ``_MIN_Q_REL |box| / QMAX`` (so it spans many float32 steps there)."""
    mag = dr.maximum(dr.abs(lo), dr.abs(hi))
    q = dr.maximum(dr.maximum(hi - lo, mag * _MIN_Q_REL) * (1.0 / (QMAX - 2 * _ROUND_MARGIN)), TINY_Q)
    return lo - _ROUND_MARGIN * q, q


def _build(points: np.ndarray):
    """The build proper: ``(xyz, dim, lo, hi, perm)`` on the device, per node in heap order:
    the particle's coordinates (3 ``mi.Float``), split axis (``mi.UInt32``), subtree box
    (3 + 3 ``mi.Float``) and input index (``mi.UInt32``); the points and indices not yet
    evaluated (``build_tree`` fuses them into the records' kernel)."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    n = int(pts.shape[0])
    if n >= 1 << 31:  # the scans' fields hold counts below 2^31
        raise ValueError(f"kd-tree build: {n} particles; at most {(1 << 31) - 1} are supported")
    UInt = mi.UInt32
    # One upload, split into columns on the device (host column copies cost more at 10M).
    flat = mi.Float(pts.ravel())
    cols = [dr.gather(mi.Float, flat, dr.arange(UInt, n) * 3 + d) for d in range(3)]
    dr.eval(cols)
    order = _axis_orders(cols)
    Side = dr.uint8_array_t(UInt)  # one byte per particle: a quarter of the traffic
    side = dr.empty(Side, n)  # per particle; each level writes its active ones before reading

    # Per-node results stay on the device until the end, and so does the per-level bookkeeping
    # (node ranges, subtree sizes, range starts): host arrays of a level's nodes made the host
    # wait for the device and compete with it for the cores (a third of the build at 10M).
    # Every node's box is written, by its level or by _finish: no memsets (6 n words). Leaves'
    # axes are not (_finish leaves them at 0). With the leaner relabelling (_relabel), the 1M
    # build 1.03-1.08x faster (median of 7-15 interleaved builds, three runs; same tree).
    dim = dr.zeros(UInt, n)
    lo = [dr.empty(mi.Float, n) for _ in range(3)]
    hi = [dr.empty(mi.Float, n) for _ in range(3)]
    median_pos = dr.zeros(UInt, n)
    depth = n.bit_length() - 1  # levels 0..depth; all but the last are full

    def sizes(i, d):
        """Subtree sizes of heap nodes ``i`` (UInt32) at depth ``d``: full levels below, plus
        their share of the last level, which fills from the left."""
        w = dr.opaque(UInt, 1 << (depth - d))
        first = (i + 1) * w - 1  # the subtree's first slot on the last level
        return w - 1 + dr.select(first < n_o, dr.minimum(n_o - first, w), 0)

    n_o = dr.opaque(UInt, n)
    ids = dr.arange(UInt, n)  # input index of each particle label
    start = dr.zeros(UInt, 1)
    base = 0
    level = 0
    while base < n:
        # Relabel particles (see _relabel) every fifth level: with the streams above, 1.09x
        # faster at 100k and 1M (median of 6 rounds) than every third. Beyond about 4M
        # particles the side array outgrows the last-level cache, and the top levels' side
        # gathers (labels still input indices) missed it: relabelling at the root first (levels
        # 0, 5, 10, ...) made the 10M build 0.80-0.88x the time (paired medians of 3-4), 4M
        # 0.98x; at 2M it was 1.03x, at 1M 1.01-1.04x (levels 4, 9, 14 there).
        relabel = level % 5 == (0 if n > RELABEL_FROM_ROOT else 4)
        count = min(2 * base + 1, n) - base
        base_o = dr.opaque(UInt, base)
        node_ids = dr.arange(UInt, count) + base_o
        size = sizes(node_ids, level)
        left = sizes(2 * node_ids + 1, level + 1) if level < depth else dr.zeros(UInt, count)
        mid = start + left
        last = start + size - 1
        packed = (2 << (depth - level)) - 1 < PACK_LIMIT  # this level's subtrees: see the scans
        packed32 = (2 << (depth - level)) - 1 < PACK32_LIMIT
        level += 1
        # Subtree bounds: first and last of each range in the d-order.
        lo_l = [dr.gather(mi.Float, cols[d], dr.gather(UInt, order[d], start)) for d in range(3)]
        hi_l = [dr.gather(mi.Float, cols[d], dr.gather(UInt, order[d], last)) for d in range(3)]
        split = _widest([b - a for a, b in zip(lo_l, hi_l)])
        for d in range(3):
            dr.scatter(lo[d], lo_l[d], node_ids)
            dr.scatter(hi[d], hi_l[d], node_ids)
        dr.scatter(dim, split, node_ids)
        dr.scatter(median_pos, mid, node_ids)
        dr.eval(lo, hi, dim, split, median_pos, mid)
        if 2 * base + 1 >= n:  # a single particle: the root is a leaf
            node_label = dr.gather(UInt, order[0], median_pos)
            break
        if 16 * base + 15 >= n:  # at most three levels below: see _finish
            node_label = _finish(order, cols, ids, lo, hi, dim, start, mid, split, median_pos, base, sizes, n)
            break

        # Side of each active particle, read in the order of its node's split axis. Positions
        # as an index expression, not an array: an array would be one more stream, and
        # order[ax][pos] would take three gathers where it is three loads.
        pos = dr.arange(UInt, n)
        ln, act, s0, m_p = _level_ranges(pos, depth - level + 1, n - (1 << depth) + 1)
        ax = dr.gather(UInt, split, ln, act)
        part = dr.select(ax == 0, order[0], dr.select(ax == 1, order[1], order[2]))

        if relabel:
            order, cols, ids = _relabel(part, ax, order, cols, ids, flat)
            flat = None  # labels are no longer input indices
            sd = [_side_of(order[d], m_p, Side) for d in range(3)]  # labels: positions in the split order
        else:
            rel = _side_of(pos, m_p, Side)
            dr.scatter(side, rel, part, act)
            dr.eval(side)
            # In its own split axis' order a node's particles are already partitioned: their
            # side follows from their position, and only the other nodes' need the gather.
            own = [act & (ax == d) for d in range(3)]
            sd = [dr.select(own[d], rel, dr.gather(Side, side, order[d], ~own[d])) for d in range(3)]

        # Stable partition of each order around the medians: ranks from exclusive prefix sums.
        # The three axes side by side: each phase is one kernel for all three orders, so the
        # per-position work (node, median, range start) is shared.
        # An exclusive scan counts, per order, the left side and the median: a left element's
        # rank is the left ones before it in its node's range, a right element's what precedes
        # it there minus those and, if it came first, the median. The median sets the top bit
        # of its order's field (a range holds one), above a count that never reaches it.
        # s is stored (read back in order) rather than gathered again through order[d]
        # below: a second random gather cost more than the write and the read.
        bits = FIELD32 if packed32 else FIELD if packed else 32
        # Inactive positions flag nothing: the scan at a range's start is then arithmetic
        # (_left_before, ``x`` below), not a gather of the scan there.
        f = [dr.select(act, UInt(sd[d] == _L) | (UInt(sd[d] == _M) << (bits - 1)), 0) for d in range(3)]
        packed_sd, sd = _packed_sides(sd)
        before = _left_before(ln, depth - level + 1, n - (1 << depth) + 1)

        if packed32 or packed:
            # The three orders as fields of one scan word: one pass instead of three, 7-10% of
            # the build at 1M; 10-bit fields of a 32-bit word where the subtrees are below
            # PACK32_LIMIT (half the bytes: the 1M build's scans 30 -> 24 ms), else 21-bit
            # fields of a 64-bit one. The totals may carry from field to field, but a node's
            # counts are the difference of the scan at a position and at its range's start, of
            # fewer than 2^(bits - 1) positions, so no field of the difference carries (mod the
            # word). At 10M all but the top four levels scan so.
            Word = UInt if packed32 else mi.UInt64
            flag = Word(f[0]) | (Word(f[1]) << bits) | (Word(f[2]) << (2 * bits))
            dr.eval(packed_sd, flag)
            c = dr.prefix_sum(flag)
            dr.eval(c)
            # Fieldwise differences need no unpacking first: a prefix sum never falls, so no
            # field borrows.
            x = _field_at_start(before, ln, bits, Word)
            rel = c - (x + (x << bits) + (x << (2 * bits)))
            fields = [UInt((rel >> (bits * d)) & ((1 << bits) - 1)) for d in range(3)]
        else:
            # Two scans: the first two orders as 32-bit fields of one 64-bit scan (no carry:
            # n < 2^31), the third alone. With the packed sides, 4M particles built 1.5-1.8x and
            # 10M 1.45-1.55x faster than with three scans and three side arrays.
            f01 = mi.UInt64(f[0]) | (mi.UInt64(f[1]) << 32)
            dr.eval(packed_sd, f01, f[2])
            c01, c2 = dr.prefix_sum(f01), dr.prefix_sum(f[2])
            dr.eval(c01, c2)
            x64 = _field_at_start(before, ln, bits, mi.UInt64)
            r01 = c01 - (x64 + (x64 << 32))
            fields = [UInt(r01 & 0xFFFFFFFF), UInt(r01 >> 32), c2 - _field_at_start(before, ln, bits, UInt)]
        new_order = []
        for d in range(3):
            s, v = sd[d], fields[d]
            cl, median_before = v & ((1 << (bits - 1)) - 1), v >> (bits - 1)
            cr = pos - s0 - cl - median_before
            new = dr.select(s == _L, s0 + cl, dr.select(s == _R, m_p + 1 + cr, m_p))
            new = dr.select(act, new, pos)
            reordered = dr.empty(UInt, n)  # new is a permutation: every entry is written
            dr.scatter(reordered, order[d], new)
            new_order.append(reordered)
        # A placed particle's side goes stale, and need not be marked: it is read only at placed
        # positions (an active node's range holds its own particles alone), which flag nothing
        # (``f`` is masked by ``act``; 1.12x faster at 1M, 1.16x at 10M than marking them).
        order = new_order
        dr.eval(order)
        # The next level's range starts: a left child's is its parent's, a right child's
        # follows its parent's median.
        nxt = dr.arange(UInt, min(4 * base + 3, n) - (2 * base + 1)) + dr.opaque(UInt, 2 * base + 1)
        parent_local = (nxt - 1) // 2 - base_o
        right = (nxt & 1) == 0
        start = dr.select(right, dr.gather(UInt, mid, parent_local) + 1, dr.gather(UInt, start, parent_local))
        dr.eval(start)
        base = 2 * base + 1

    perm = dr.gather(UInt, ids, node_label)
    xyz = [dr.gather(mi.Float, c, node_label) for c in cols]  # through the current labels
    return xyz, dim, lo, hi, perm
