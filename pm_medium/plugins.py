"""Registration of pm_medium's Mitsuba plugins, in one place."""

from __future__ import annotations

import mitsuba as mi

from ._env import require_variant

_REGISTERED: set[str] = set()


def register() -> None:
    """Register ``particlemap`` (medium), ``lowalbedo`` and ``pmvolpath`` (integrators) for the
    current variant.

    Call after ``mi.set_variant(...)``; calling it again (also after switching variants) is
    harmless. Raises RuntimeError when no vectorised variant is set.
    """
    variant = require_variant()
    if variant in _REGISTERED:
        return
    from .media.particlemap import medium_class

    cls = medium_class()
    mi.register_medium("particlemap", lambda props: cls(props))
    from .integrators import lowalbedo, pmvolpath

    for name, module in (("lowalbedo", lowalbedo), ("pmvolpath", pmvolpath)):
        icls = module.integrator_class()
        mi.register_integrator(name, lambda props, icls=icls: icls(props))
    _REGISTERED.add(variant)


def load_dict(scene: dict, **kwargs):
    """``mi.load_dict`` that also accepts numpy arrays (and nested lists) for ``positions``,
    validated and converted to TensorXf.

    A parameter whose value is None is refused with a ValueError naming it: Mitsuba 3.9.1's own
    ``load_dict`` crashes the process on one (a segmentation fault)."""
    import numpy as np

    from .particles import validate_positions

    def convert(node, path):
        if isinstance(node, dict):
            out = {}
            place = f"of {node.get('type', '?')!r} at {path or 'the top'}"
            for k, v in node.items():
                if v is None:
                    raise ValueError(f"load_dict: parameter {k!r} {place} is None: give a value or leave it out")
                if k == "positions" and isinstance(v, (np.ndarray, list, tuple)):
                    # Checked before float32: a cast would read strings, bools and complex
                    # numbers, and turn values beyond float32 into inf.
                    where = f"load_dict: parameter 'positions' {place}"
                    out[k] = mi.TensorXf(validate_positions(v, source=where, allow_empty=True))
                else:
                    out[k] = convert(v, f"{path}.{k}" if path else str(k))
            return out
        return node

    register()
    return mi.load_dict(convert(scene, ""), **kwargs)
