"""Vectorised build of a left-balanced kd-tree in heap order (numpy only, no Dr.Jit).

The tree has one particle per node. Node ``i`` has children ``2i+1`` and ``2i+2``; every index below
N is a node, so the tree needs no child pointers and no leaf buckets. A node splits along the widest
extent of its own subtree's particles, at the particle that keeps the tree left-balanced (all levels
full but the last, which fills from the left).

The build works one tree level at a time over all nodes of that level together. It keeps, for each
axis, the particles in an order sorted by that axis *within* each current subtree; each subtree
occupies a fixed, contiguous range of those orders (its in-order range). So a subtree's bounds are
read off the first and last entries of the three orders, its median along the split axis is at a
known position, and moving to the next level is a stable partition of each order around that median:
prefix sums, no sorting after the three initial sorts, and no Python loop over nodes.

Each axis' initial order is stable (equal coordinates keep their input order), so the tree is a
function of the input alone and both builds agree node for node, ties included.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HeapKDTree:
    """A built tree, all arrays in heap order (index = node).

    Attributes:
        points: (N, 3) float32, the particle stored at each node.
        dim:    (N,) uint8, split axis of each node (0, 1, 2).
        lo, hi: (N, 3) float32, bounds of each node's subtree (its own particle included).
        perm:   (N,) int64, index into the input array of each node's particle.
    """

    points: np.ndarray
    dim: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    perm: np.ndarray


def sort_keys(col: np.ndarray) -> np.ndarray:
    """(N,) uint64 keys of float32 values ``col`` whose ascending order is its stable argsort.

    The high half is the value's bits made order-preserving as unsigned integers (negatives have
    every bit flipped, others only the sign; -0.0 sorts just below +0.0), the low half the input
    index, which breaks ties. Sorting 64-bit integers is several times faster than an argsort of
    floats in numpy (a vectorised integer sort): 0.11 s against 0.5-0.6 s at 10M.
    """
    b = np.ascontiguousarray(col, dtype=np.float32).view(np.uint32)
    flip = np.where(b >> 31 != 0, np.uint32(0xFFFFFFFF), np.uint32(0x80000000))
    return ((b ^ flip).astype(np.uint64) << np.uint64(32)) | np.arange(len(b), dtype=np.uint64)


def axis_order(col: np.ndarray) -> np.ndarray:
    """(N,) uint32 stable argsort of float32 values ``col``, through ``sort_keys``."""
    return (np.sort(sort_keys(col)) & np.uint64(0xFFFFFFFF)).astype(np.uint32)


def subtree_sizes(nodes: np.ndarray, n: int) -> np.ndarray:
    """Number of heap nodes below and including each of ``nodes`` in a heap of ``n`` nodes."""
    nodes = np.asarray(nodes, dtype=np.int64)
    size = np.zeros(nodes.shape, dtype=np.int64)
    first, width = nodes.copy(), np.ones_like(nodes)
    while True:  # one pass per tree level below the nodes (log2 n passes, vectorised over nodes)
        live = first < n
        if not live.any():
            return size
        size += np.where(live, np.minimum(first + width, n) - first, 0)
        first, width = 2 * first + 1, 2 * width


def build_heap_kdtree(points: np.ndarray) -> HeapKDTree:
    """Build the left-balanced kd-tree of ``points`` ((N, 3) float32, N >= 1)."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    n = pts.shape[0]
    idx_t = np.int32 if n < 2**31 - 1 else np.int64
    cols = [np.ascontiguousarray(pts[:, d]) for d in range(3)]
    # order[d][p]: particle at in-order position p, sorted by axis d within each subtree's range.
    order = [axis_order(c).astype(idx_t) for c in cols]
    pos = np.arange(n, dtype=idx_t)

    dim = np.zeros(n, np.uint8)
    lo = np.empty((n, 3), np.float32)
    hi = np.empty((n, 3), np.float32)
    median_pos = np.empty(n, idx_t)  # in-order position of each node's particle

    start = np.zeros(1, idx_t)  # in-order start of each node of the current level
    node_of_pos = np.zeros(n, idx_t)  # local index (within the level) of the node owning p
    placed = np.zeros(n, bool)
    side = np.zeros(n, np.int8)
    base = 0  # heap index of the level's first node
    while base < n:
        nodes = np.arange(base, min(2 * base + 1, n))
        size = subtree_sizes(nodes, n).astype(idx_t)
        left = subtree_sizes(2 * nodes + 1, n).astype(idx_t)
        last = start + size - 1
        for d in range(3):  # bounds come free: first and last of each range in the d-order
            lo[nodes, d] = cols[d][order[d][start]]
            hi[nodes, d] = cols[d][order[d][last]]
        split = np.argmax(hi[nodes] - lo[nodes], axis=1).astype(np.uint8)
        dim[nodes] = split
        mid = start + left
        median_pos[nodes] = mid
        if base * 2 + 1 >= n:  # last level: every node is a leaf, nothing left to partition
            break

        act = ~placed
        ln = np.where(act, node_of_pos, 0)
        mid_p = mid[ln]
        # Which side of its node's median each particle falls on, read in the split axis' order.
        rel = np.sign(pos - mid_p).astype(np.int8)
        split_p = split[ln]
        for d in range(3):
            sel = act & (split_p == d)
            side[order[d][sel]] = rel[sel]
        start_p = start[ln]
        before = np.maximum(start - 1, 0)
        has_before = start > 0
        for d in range(3):
            s = side[order[d]]
            # One prefix sum counts both sides: left count in the low 32 bits, right in the high.
            c = np.cumsum((s == -1).view(np.uint8).astype(np.int64) + ((s == 1).astype(np.int64) << 32))
            c0 = np.where(has_before, c[before], 0)[ln]
            rel_c = c - c0
            new = np.where(
                s == -1,
                start_p + (rel_c & 0xFFFFFFFF).astype(idx_t) - 1,
                np.where(s == 1, mid_p + (rel_c >> 32).astype(idx_t), mid_p),
            )
            new[placed] = pos[placed]
            reordered = np.empty_like(order[d])
            reordered[new] = order[d]
            order[d] = reordered

        # Next level: positions left of a median go to child 2i+1, right ones to 2i+2.
        child_local = 2 * (ln.astype(np.int64) + base) + 1 - (2 * base + 1)
        node_of_pos = np.where(pos < mid_p, child_local, child_local + 1).astype(idx_t)
        now = act & (pos == mid_p)
        placed |= now
        side[order[0][now]] = 2  # placed for good: never moves again
        nxt = np.arange(2 * base + 1, min(4 * base + 3, n))
        parent_local = (nxt - 1) // 2 - base
        is_right = (nxt % 2) == 0
        start = np.where(is_right, mid[parent_local] + 1, start[parent_local]).astype(idx_t)
        base = 2 * base + 1

    perm = order[0][median_pos].astype(np.int64)
    return HeapKDTree(points=pts[perm], dim=dim, lo=lo, hi=hi, perm=perm)
