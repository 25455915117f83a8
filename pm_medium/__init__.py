"""pm_medium: gaseous media stored as particle maps, for Mitsuba 3.

After N. Adabala and S. Manohar, "Gaseous Volume Visualization Using Particle Maps" (EG 1999).
Layers, left to right: particles (I/O, validation) -> kdtree (the particle map: builds, one
traversal, queries) -> density (bound grid, candidate tables, eq. 4) -> media / integrators
(Mitsuba plugins) -> tools (voxelise, command line). Imports point left only.
"""

from __future__ import annotations

__version__ = "0.1.0"

from ._env import check_llvm, require_variant
from .particles import load_particles, validate_positions


def register() -> None:
    """Register the ``particlemap`` medium and the ``lowalbedo`` and ``pmvolpath`` integrators
    for the current variant."""
    from .plugins import register as _register

    _register()


def load_dict(scene: dict, **kwargs):
    """``mi.load_dict`` with the plugins registered; numpy (or nested-list) ``positions`` are accepted."""
    from .plugins import load_dict as _load_dict

    return _load_dict(scene, **kwargs)


def __getattr__(name):
    # ParticleMap needs mitsuba/drjit; import lazily so loading particles stays cheap.
    if name == "ParticleMap":
        from .kdtree import ParticleMap

        return ParticleMap
    if name == "ParticleDensity":
        from .density import ParticleDensity

        return ParticleDensity
    if name in ("voxelize", "Voxelization"):
        from .tools import voxelise

        return getattr(voxelise, name)
    raise AttributeError(f"module 'pm_medium' has no attribute {name!r}")


__all__ = [
    "load_particles",
    "validate_positions",
    "ParticleMap",
    "ParticleDensity",
    "register",
    "load_dict",
    "check_llvm",
    "require_variant",
    "voxelize",
    "Voxelization",
]
