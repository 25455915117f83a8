"""Hardware gathers for kd-tree walks, on CPUs where LLVM would not use them.

Inside a symbolic loop every Dr.Jit gather is masked by the loop's active lanes. LLVM's cost
model gives AMD Zen cores no "fast-gather" tuning, so on AVX2 it scalarises a masked gather into
a branch per lane on its mask bit. The lanes of a kd-tree walk finish at different steps: their
masks vary from lane to lane, and those branches mispredict. Measured on an AMD EPYC (Zen 3, 2
cores): a masked 32-bit gather took 2.3 ns per element with a random mask against 0.4 ns with
all lanes on, and 1.1 ns as the hardware gather (``vpgatherdd``). Compiled with the feature
(median of 5-6 interleaved rounds in one process, results the same):

- the bound grid's and the candidate tables' walks: the 100k plume's in-place rebuild 1.42x
  faster, the 1M one 1.17x (grids and tables bit for bit the same);
- direct ``ParticleMap.knn`` calls wide enough to evaluate their walk inside, and ``nearest``:
  k = 8 at 1M queries on 1M particles 1.30-1.32x faster (answers bit for bit the same);
- the render kernels of ``pmvolpath`` and ``lowalbedo`` (their ``render``): the 100k plume
  1.15-1.22x faster, the steam cup 1.17x, the chimney 1.11x, the spiral under ``lowalbedo``
  1.31x; the 1M plume (no tables: its walks wait on memory) 0.95-1.04x. Images agree to the
  film's own run-to-run differences.

On an AMD EPYC of the first Zen generation (``znver1``, 2 cores; ``bench_gathers`` and an ad
hoc script, December 24, best of 3 after a warm-up) the same: the bound grid's walks 1.28x
faster at 100k and 1.22x at 1M, the tables' 1.42x, ``knn`` (k = 8, 1M queries) 1.25x, renders
1.08x (100k plume under ``pmvolpath``), 1.16x (steam cup), 1.12-1.18x (chimney), 1.29x (spiral
under ``lowalbedo``) and 0.96-0.98x on the 1M plume; outputs the same. On a fifth-generation
Zen EPYC (``znver5``, AVX-512; ``bench_gathers``, December 25) every case read 0.97-1.03x:
with AVX-512 LLVM gathers masked lanes in hardware anyway, so the switch changes nothing there.

Dr.Jit compiles for the CPU it detects; drjit-core's public ``jit_llvm_set_target`` changes the
features, and its Python bindings do not expose it, so it is reached through ctypes (any failure
leaves the target alone). The features are written into each kernel's IR, so kernels compiled
under them are cached apart from the rest; kernels compiled outside these calls (Mitsuba's own
integrators, ``volpath`` with our medium) never see them.

``PM_MEDIUM_HARDWARE_GATHERS``: ``1`` uses them on any LLVM target, ``0`` never (other values are
refused with a ValueError naming it); unset, only on the CPUs measured (``znver1``, ``znver3``).

The target is process-wide, and drjit-core frees the old target strings when they change. So
one thread at a time is inside ``hardware_gathers`` (a re-entrant lock, held for the whole
context): Mitsuba builds an XML scene's plugins in parallel threads, and two particlemap media
entering at once took the feature from each other mid-walk and read a freed CPU name (garbage,
found in a full test run). Their builds take turns, as do our integrators' renders in two
threads; a kernel that a thread outside compiles meanwhile takes the feature too (still correct).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import threading

FEATURE = "+fast-gather"
MEASURED_CPUS = ("znver1", "znver3")  # Zen 2 and 4 not measured: left as LLVM compiles them
ENV = "PM_MEDIUM_HARDWARE_GATHERS"
_LOCK = threading.RLock()  # held for a whole hardware_gathers context (see the module docstring)


class _LLVMTarget:
    """drjit-core's target calls (C++ linkage: mangled names), through ctypes."""

    def __init__(self, lib):
        self._cpu = lib._Z19jit_llvm_target_cpuv
        self._cpu.restype = ctypes.c_char_p
        self._features = lib._Z24jit_llvm_target_featuresv
        self._features.restype = ctypes.c_char_p
        self._width = lib._Z21jit_llvm_vector_widthv
        self._width.restype = ctypes.c_uint32
        self._set = lib._Z19jit_llvm_set_targetPKcS0_j
        self._set.argtypes = (ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32)
        self._set.restype = None

    def get(self):
        """``(cpu, features, vector width)``; cpu None before the backend is initialised."""
        return self._cpu(), self._features(), int(self._width())

    def set(self, cpu: bytes, features: bytes | None, width: int) -> None:
        self._set(cpu, features, width)


@functools.lru_cache(maxsize=1)
def _target() -> _LLVMTarget | None:
    import drjit as dr

    try:
        return _LLVMTarget(ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so")))
    except (OSError, AttributeError):  # another build or platform: leave the target alone
        return None


def wanted(cpu: str) -> bool:
    """Whether to compile the walks with hardware gathers on LLVM target ``cpu`` (see the module
    docstring for ``PM_MEDIUM_HARDWARE_GATHERS``)."""
    choice = os.environ.get(ENV, "").strip()
    if choice not in ("", "0", "1"):
        raise ValueError(f"{ENV} must be 0, 1 or unset, got {choice!r}")
    if choice:
        return choice == "1"
    return cpu in MEASURED_CPUS


@contextlib.contextmanager
def hardware_gathers(force: bool | None = None):
    """Compile the kernels evaluated inside with LLVM's ``+fast-gather`` (hardware gathers),
    where ``wanted`` (or ``force``) says so and the variant is an LLVM one; the target is
    restored on exit. Results are the same either way: only instruction selection changes."""
    import mitsuba as mi

    api = _target() if (mi.variant() or "").startswith("llvm_") else None
    if api is None:
        yield False
        return
    # One thread at a time, for the whole context: the target is process-wide, and drjit-core
    # frees its strings on each change (see the module docstring).
    with _LOCK:
        cpu, features, width = api.get()
        on = cpu is not None and (force if force is not None else wanted(cpu.decode()))
        on = on and FEATURE.encode() not in (features or b"").split(b",")
        if on:
            api.set(cpu, (features + b"," if features else b"") + FEATURE.encode(), width)
        try:
            yield on
        finally:
            if on:
                api.set(cpu, features, width)
