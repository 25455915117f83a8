"""The particle map's kd-tree: builds, the one traversal, and the queries.

- ``build``: the left-balanced kd-tree in heap order, built with numpy (the readable reference).
- ``build_jit``: the same build as fused Dr.Jit kernels (what ``ParticleMap`` uses).
- ``traversal``: the tree's two device layouts (fast, compact), the stack-free walk every query
  shares, and the sorted k-best insertions.
- ``queries``: ``ParticleMap``, the public face: the tree on the device, kNN and cylinder counts.
"""

from __future__ import annotations

from .build import HeapKDTree, build_heap_kdtree, subtree_sizes
from .build_jit import build_heap_kdtree_jit
from .queries import MAX_K, NONE, TINY, ParticleMap, check_k
from .traversal import LAYOUTS, CompactKeys, WideKeys, insert_sorted, key_distance, key_index, walk

__all__ = [
    "HeapKDTree",
    "build_heap_kdtree",
    "build_heap_kdtree_jit",
    "subtree_sizes",
    "ParticleMap",
    "LAYOUTS",
    "MAX_K",
    "NONE",
    "TINY",
    "check_k",
    "CompactKeys",
    "WideKeys",
    "insert_sorted",
    "key_distance",
    "key_index",
    "walk",
]
