"""Environment checks: a usable libLLVM for the llvm_* variants, and a selected Mitsuba variant."""

from __future__ import annotations

MIN_LLVM = 16
LLVM_FIX = (
    "install LLVM 16 or newer (Debian/Ubuntu: `sudo apt-get install -y libllvm19`, or run "
    "scripts/dev.sh, which does it), or point DRJIT_LIBLLVM_PATH at such a libLLVM.so"
)


def check_llvm(variant: str | None = None) -> None:
    """Raise RuntimeError if an llvm_* variant would run on a libLLVM older than 16.

    With LLVM 14/15 (Debian 12's default) Dr.Jit aborts the process at the first kernel
    ("LLVM ERROR: Cannot select ... fminimum"); failing here with the fix is kinder.
    """
    import drjit as dr
    import mitsuba as mi

    variant = variant or mi.variant()
    if not variant or not variant.startswith("llvm_"):
        return
    try:
        version = tuple(dr.detail.llvm_version())
    except Exception:  # noqa: BLE001 -- no LLVM loaded at all
        version = ()
    if not version or version[0] == 0:
        raise RuntimeError(
            f"pm_medium: variant {variant!r} needs libLLVM >= {MIN_LLVM}, but Dr.Jit found none; {LLVM_FIX}."
        )
    if version[0] < MIN_LLVM:
        raise RuntimeError(
            f"pm_medium: variant {variant!r} would use libLLVM "
            f"{'.'.join(map(str, version))}, which makes Dr.Jit abort; {LLVM_FIX}."
        )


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
