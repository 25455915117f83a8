"""Environment checks: a usable libLLVM for the llvm_* variants, and a selected Mitsuba variant;
and the identity of the installed source (for caches of rendered results)."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

MIN_LLVM = 16
LLVM_FIX = (
    "install LLVM 16 or newer (Debian/Ubuntu: `sudo apt-get install -y libllvm19`, or run "
    "scripts/dev.sh, which does it), or point DRJIT_LIBLLVM_PATH at such a libLLVM.so"
)


def _llvm_version() -> tuple:
    """The libLLVM version Dr.Jit loaded, e.g. (19, 1, 7); () where it found none."""
    import drjit as dr

    try:
        version = tuple(dr.detail.llvm_version())
    except Exception:  # noqa: BLE001 -- no LLVM loaded at all
        return ()
    return version if version and version[0] != 0 else ()


def check_llvm(variant: str | None = None) -> None:
    """Raise RuntimeError if an llvm_* variant would run on a libLLVM older than 16.

    With LLVM 14/15 (Debian 12's default) Dr.Jit aborts the process at the first kernel
    ("LLVM ERROR: Cannot select ... fminimum"); failing here with the fix is kinder.
    """
    import mitsuba as mi

    variant = variant or mi.variant()
    if not variant or not variant.startswith("llvm_"):
        return
    version = _llvm_version()
    if not version:
        raise RuntimeError(
            f"pm_medium: variant {variant!r} needs libLLVM >= {MIN_LLVM}, but Dr.Jit found none; {LLVM_FIX}."
        )
    if version[0] < MIN_LLVM:
        raise RuntimeError(
            f"pm_medium: variant {variant!r} would use libLLVM "
            f"{'.'.join(map(str, version))}, which makes Dr.Jit abort; {LLVM_FIX}."
        )


@functools.lru_cache(maxsize=1)
def llvm_usable() -> bool:
    """True when Dr.Jit's LLVM backend can run kernels here (it found a libLLVM >= 16), whatever
    the Mitsuba variant: CPU-side array work (the dynamics) may use it, and fall back to numpy
    where it cannot (with LLVM 14/15 a first kernel would abort the process)."""
    import drjit as dr

    try:
        if not dr.has_backend(dr.JitBackend.LLVM):
            return False
    except Exception:  # noqa: BLE001 -- no LLVM loaded at all
        return False
    version = _llvm_version()
    return bool(version) and version[0] >= MIN_LLVM


def require_variant() -> str:
    """Return the active Mitsuba variant, raising a clear error when none is set (or it is scalar)."""
    import mitsuba as mi

    variant = mi.variant()
    if not variant:
        raise RuntimeError(
            "pm_medium: no Mitsuba variant is set; call mi.set_variant('llvm_ad_rgb') (or a cuda_* variant) first."
        )
    if variant.startswith("scalar_"):
        raise RuntimeError(
            f"pm_medium: variant {variant!r} is scalar; pm_medium needs a vectorised variant (llvm_* or cuda_*)."
        )
    check_llvm(variant)
    return variant


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """16 hex digits identifying this copy of pm_medium's source: a SHA-256 of every ``.py``
    file under the package (relative path and bytes). Caches of renders key on it, so a changed
    renderer never reads the results of another (the version number changes only at releases)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]
