"""Device arrays from numpy that compile the same kernels every time.

Dr.Jit's LLVM backend takes a numpy array's memory as it is and marks it *unaligned* unless its
address is a multiple of 64 bytes; a gather of 2, 4 or 8 adjacent values (``dr.gather(mi.Array4f,
...)``) from an unaligned buffer compiles to separate loads, from an aligned one to a packet load.
numpy aligns its allocations to 16 bytes only, so whether a rebuilt table got packet loads was up
to the allocator, and each combination was a kernel of its own: renders after an in-place update
recompiled in some frames and not others. Copying into 64-byte-aligned memory first makes every
build take the packet path.
"""

from __future__ import annotations

import numpy as np

ALIGN = 64  # bytes


def aligned_array(cls, values: np.ndarray):
    """A ``cls`` (flat Dr.Jit array type, e.g. ``mi.Float``) holding ``values`` (raveled), built
    from a 64-byte-aligned copy."""
    values = np.asarray(values)
    raw = np.empty(values.nbytes + ALIGN, np.uint8)
    start = (-raw.ctypes.data) % ALIGN
    buf = raw[start : start + values.nbytes].view(values.dtype).reshape(values.shape)
    buf[...] = values  # one copy, also from a strided view (a column of an (M, 3) array)
    return cls(buf.ravel())
