"""Geometry helpers shared by the kd-tree, the density grid and the plugins (pure Dr.Jit).

Nothing here knows about particles: points, boxes, rays and the Morton order of grid cells.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ._memory import aligned_array

SORT_BITS = 6  # 32^3 cells for the coherent query order
SORT_MIN_WIDTH = 1 << 14  # direct calls at least this wide are reordered (see reorder_queries)


def opaque3(cls, values):
    """A width-1 ``cls`` (``mi.Point3f``, ``mi.Vector3f``, ``mi.Vector3i``) whose components are
    opaque: kernel parameters, not literals, so that kernels tracing it are reused when the
    values change (a new particle map per frame compiles nothing new)."""
    scalar = dr.value_t(cls)
    cast = int if dr.is_integral_v(scalar) else float
    return cls(*(dr.opaque(scalar, cast(v)) for v in values))


def as_point3f(x):
    """``mi.Point3f`` from a Dr.Jit 3-vector or an (M, 3) / (3,) numpy array."""
    if isinstance(x, np.ndarray):
        a = np.asarray(x, dtype=np.float32)
        if a.ndim == 1 and a.shape == (3,):
            return mi.Point3f(*(float(v) for v in a))
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"query points must have shape (M, 3), got {a.shape}")
        # Aligned copies: numpy's own memory is aligned by chance, and each alignment is a kernel.
        return mi.Point3f(*(aligned_array(mi.Float, a[:, d]) for d in range(3)))
    return mi.Point3f(x)


def fmin(a, b):
    """min(a, b) of Dr.Jit floats as a compare and a select, for the walks' hot loops.

    The same value as ``dr.minimum`` wherever neither is NaN (a NaN ``a`` is returned as it is).
    ``dr.minimum`` is LLVM's IEEE ``minimum``, whose NaN and signed-zero rules cost extra
    instructions and registers on x86; this is one ``minps``. With ``fmax``, in the k-best
    insertion and the box culls: ``pmvolpath`` renders of the plume 1.07x faster at 100k
    particles and 1.20x at 1M (AMD EPYC, znver1; median of 8 interleaved renders, 128^2 at 16
    spp; images bit for bit the same); the bound grid's build 0.84-1.19x in interleaved ad hoc
    runs, as wide as this machine's noise (in ``bench_animate`` the 1M grid went from 0.70 s to
    0.52 s while pykdtree's build, the yardstick, went from 0.240 s to 0.218 s), and
    ``lowalbedo`` within noise.
    """
    return dr.select(b < a, b, a)


def fmax(a, b):
    """max(a, b) as a compare and a select (see ``fmin``; a NaN ``a`` is returned as it is)."""
    return dr.select(b > a, b, a)


def box_dist2(q, lo, hi):
    """Squared distance from points ``q`` to boxes [lo, hi] (0 inside; NaN for a NaN ``q``)."""
    return dr.squared_norm(fmax(fmax(lo - q, q - hi), 0.0))


def ray_box(o, d, lo, hi):
    """Slab test: the parameter interval (t_near, t_far) of the line o + t d inside [lo, hi].

    Empty when t_near > t_far. A zero direction component keeps the whole line (inside the
    slab) or none of it. Pure Dr.Jit, so it works in every variant (Mitsuba 3.9's
    ``BoundingBox3f.ray_intersect`` rejects its own arguments after a variant switch).
    """
    inv_d = dr.rcp(d)
    t0 = (lo - o) * inv_d
    t1 = (hi - o) * inv_d
    near = fmin(t0, t1)
    far = fmax(t0, t1)
    for a in range(3):
        # A parallel axis' t0 and t1 may be NaN (0 * inf): they are replaced here.
        par = d[a] == 0.0
        inside = (o[a] >= lo[a]) & (o[a] <= hi[a])
        near[a] = dr.select(par, dr.select(inside, -dr.inf, dr.inf), near[a])
        far[a] = dr.select(par, dr.select(inside, dr.inf, -dr.inf), far[a])
    return dr.max(near), dr.min(far)


def morton_cell(q, bbox: mi.ScalarBoundingBox3f, bits: int = SORT_BITS):
    """Morton index (UInt32, ``3*bits`` bits) of the grid cell of ``q`` over ``bbox``, clamped."""
    res = 1 << bits
    extent = opaque3(mi.Vector3f, np.maximum(np.asarray(bbox.extents(), np.float64), 1e-30))
    rel = (q - opaque3(mi.Point3f, bbox.min)) / extent
    code = dr.zeros(mi.UInt32, dr.width(q))
    for a in range(3):
        c = mi.UInt32(dr.clip(mi.Int32(dr.floor(rel[a] * res)), 0, res - 1))
        for b in range(bits):  # interleave the bits of the three cell coordinates
            code |= ((c >> b) & 1) << (3 * b + a)
    return code


def coherent_order(q, bbox):
    """Destination slot of each query when queries are grouped by Morton cell (counting sort).

    Neighbouring lanes of a SIMD packet then walk the same part of a tree and share its cache
    lines. Only at top level; inside a symbolic call lanes cannot be reordered.
    """
    cell = morton_cell(q, bbox)
    counts = dr.zeros(mi.UInt32, 1 << (3 * SORT_BITS))
    rank = dr.scatter_inc(counts, cell)
    dr.eval(rank)  # a scatter_inc result must be materialised before other kernels use it
    start = dr.prefix_sum(counts)  # exclusive
    return dr.gather(mi.UInt32, start, cell) + rank


def reorder_queries(q) -> bool:
    """Whether a query of width ``dr.width(q)`` should be reordered: a large direct call, not
    one traced inside a symbolic call or loop (where lanes cannot move)."""
    return (not dr.flag(dr.JitFlag.SymbolicScope)) and dr.width(q) >= SORT_MIN_WIDTH
