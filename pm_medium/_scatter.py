"""Several scatters into one array, as one kernel.

Outside a symbolic region Dr.Jit evaluates an array's pending scatter as soon as another
scatter into the same array is recorded (drjit-core pull request 110): W scatters into the
columns of a row-major array are W kernels, and each recomputes every input it reads that is
not already evaluated. Measured (Dr.Jit 1.5, LLVM, 2 cores): the ten fields of 1M kd-tree
records took ten kernels, 11-16 ms; recorded in one symbolic region, one kernel of 4.4-5.8 ms.
Inside a symbolic region the scatters are only recorded, and the outermost region's end
schedules them together, so the next evaluation launches one kernel.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


def scatters_in_one_kernel(body) -> None:
    """Call ``body()``, which only records scatters (and the arithmetic and gathers feeding
    them), inside a symbolic region, so its scatters into one target share a kernel. The
    targets are written at their next evaluation (``dr.eval``), as for any scatter.

    ``body`` must not evaluate anything (no ``dr.eval``, no reads to the host): Dr.Jit refuses
    to evaluate a scatter's target inside the region.
    """

    def run():
        body()
        return ()

    # An opaque true condition of width 1: the region is traced (mode 'symbolic') and
    # broadcasts to its scatters' width; a literal True would run ``body`` directly.
    dr.if_stmt((), dr.opaque(mi.Bool, True), run, lambda: (), mode="symbolic")
