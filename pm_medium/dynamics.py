"""Particle dynamics for the paper's time-step loop (its section 2, steps 1-2): emit particles,
move them, age them, remove them. Vectorised over particles (the move, turbulence included, as
one Dr.Jit kernel on the CPU; emission and removal in numpy), seeded and deterministic; no grid
solver and no pressure projection.

The model, per particle (position x, velocity v, age a; world units and seconds)::

    dx/dt = u(x, t) + v                       advection by the flow, plus the particle's own drift
    dv/dt = b exp(-buoyancy_decay a) - drag v  buoyancy (cooling with age), drag towards the flow
    u(x, t) = wind + curl psi(x, t)            a divergence-free turbulent flow (curl noise)

``v`` is the particle's velocity relative to the flow: emitters give it (``Emitter.velocity``
plus ``jitter``), buoyancy accelerates it, drag relaxes it to the terminal drift ``b / drag``.
The flow ``u`` is a steady wind plus ``CurlNoise``: the curl of a vector potential that is a sum
of a few seeded sinusoid modes, ``psi = sum_m a_m sin(k_m . x + w_m t + phi_m)``, so ``u = sum_m
(k_m x a_m) cos(k_m . x + w_m t + phi_m)``, whose divergence ``-sum_m (k_m . (k_m x a_m)) sin(..)``
is zero exactly: the flow neither bunches nor thins the gas, it only stirs it.

A step of ``dt`` (``Simulation.step``):

1. moves every particle: ``v`` by the exact solution of its linear ODE over the step (buoyancy
   taken at the mid-step age), ``x`` by the midpoint rule on ``u`` (evaluated at the mid-step
   point and time) plus the mean of the old and new ``v``; ages grow by ``dt``;
2. emits, for each emitter, a Poisson(``rate * dt``) number of particles, spread uniformly
   over its region, each born at a uniform time within the step (its age is the time since,
   its position moved by its initial velocity for that long), so a stream has no banding;
3. removes particles whose age reached ``lifetime`` and, with ``bounds``, those outside it.

Order is kept (survivors in order, then the new ones, emitter by emitter), every random number
comes from one ``numpy.random.Generator`` (PCG64) seeded by ``seed``, and the turbulence modes
from a second stream of the same seed; sums over modes are written out per mode, elementwise
(no BLAS), so the result of a step depends only on the state and the settings, bit for bit,
whatever the particle count. (Step 1 runs as one kernel of Dr.Jit's LLVM backend, float64,
whatever the Mitsuba variant, the same operations and bits as numpy's passes around a kernel of
the sums; where that backend cannot run, numpy computes it all, with numpy's sine and cosine,
which differ from Dr.Jit's by an ulp or so.) A state
saved to ``.npz`` (``State.save``: positions, velocities, ages, the generator's state, time,
step count, the settings) and loaded again (``Simulation.resume``) continues exactly as the
uninterrupted run on the same machine.

Errors: every bad setting raises ``ValueError`` naming the parameter and the value (negative
``dt`` or ``rate``, ``lifetime <= 0``, NaN anywhere); a step that would produce a non-finite
particle raises ``FloatingPointError`` instead of returning it.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import drjit as dr
import numpy as np

from ._env import llvm_usable
from ._io import atomic_open
from ._memory import aligned_array
from .particles import _sum_is_finite

__all__ = [
    "STATE_VERSION",
    "CurlNoise",
    "Dynamics",
    "Emitter",
    "Simulation",
    "State",
    "check_dt",
]

#: Version of the ``.npz`` state layout.
STATE_VERSION = 1
EMITTER_SHAPES = ("box", "sphere", "disk", "point")


# -- validation ------------------------------------------------------------------------------


# Particles one emitter may add in one step: beyond this a step's arrays alone take gigabytes
# (a rate of 1e12 asked numpy for 298 GiB).
MAX_EMITTED = 5e7


def _real(where: str, name: str, value, *, lo=None, lo_open=False, hi=None, inf_ok=False) -> float:
    """``value`` as a float, or ValueError naming ``where.name`` and the value."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be a number")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not inf_ok):
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be finite" + (" (or inf)" if inf_ok else ""))
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and v > hi:
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be <= {hi:g}")
    return v


def _vec3(where: str, name: str, value) -> tuple:
    """A finite 3-vector (a scalar s is refused: give [s, s, s])."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be 3 numbers") from None
    if a.shape != (3,):
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be 3 numbers (x, y, z)")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be finite (no NaN or inf)")
    return tuple(float(x) for x in a)


def _integer(where: str, name: str, value, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be an integer")
    if value < lo or (hi is not None and value > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{where}: parameter '{name}' = {value!r} must be {rng}")
    return int(value)


def check_dt(dt, name: str = "dt") -> float:
    """A time step: finite and > 0 (ValueError naming ``name`` and the value otherwise)."""
    return _real("dynamics", name, dt, lo=0.0, lo_open=True)


def _finite_array(where: str, name: str, value, shape_tail: tuple) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: '{name}' cannot be read as an array of numbers") from None
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ValueError(
            f"{where}: '{name}' must have shape (N, {', '.join(map(str, shape_tail))})".replace(", )", ")")
            + f", got {a.shape}"
        )
    bad = ~np.isfinite(a).all(axis=tuple(range(1, a.ndim)))  # (a reshape fails on 0 rows)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"{where}: '{name}' has {int(bad.sum())} rows with NaN or inf; the first is row {i}: {a[i].tolist()}"
        )
    return a


def _check_keys(where: str, d: dict, allowed) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a table of settings, got {d!r}")
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise ValueError(
            f"{where}: unknown parameter{'s' if len(extra) > 1 else ''} "
            f"{', '.join(repr(k) for k in extra)} (known: {', '.join(sorted(allowed))})"
        )


# -- settings --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Emitter:
    """A source of particles.

    shape: ``box`` (``size`` = half extents (x, y, z), or one number for a cube), ``sphere``
        (``size`` = radius), ``disk`` (radius ``size``, perpendicular to ``normal``), ``point``.
    center: the region's centre (world units).
    rate: particles per second, >= 0 (each step emits Poisson(rate * dt) of them).
    velocity: initial velocity (world units per second, relative to the flow).
    jitter: standard deviation of a Gaussian added to each velocity component, >= 0.
    normal: the disk's axis (any length but zero).
    """

    center: tuple = (0.0, 0.0, 0.0)
    rate: float = 1000.0
    shape: str = "disk"
    size: object = 0.1
    velocity: tuple = (0.0, 0.0, 0.0)
    jitter: float = 0.0
    normal: tuple = (0.0, 1.0, 0.0)

    def __post_init__(self):
        w = "emitter"
        set_ = object.__setattr__
        set_(self, "center", _vec3(w, "center", self.center))
        set_(self, "rate", _real(w, "rate", self.rate, lo=0.0))
        if self.shape not in EMITTER_SHAPES:
            raise ValueError(f"{w}: parameter 'shape' = {self.shape!r} is not one of {', '.join(EMITTER_SHAPES)}")
        if self.shape == "box" and not np.isscalar(self.size):
            size = _vec3(w, "size", self.size)
            if min(size) < 0:
                raise ValueError(f"{w}: parameter 'size' = {list(self.size)!r} must be >= 0")
        else:
            size = _real(w, "size", self.size, lo=0.0)
            if self.shape == "box":
                size = (size,) * 3
        set_(self, "size", size)
        set_(self, "velocity", _vec3(w, "velocity", self.velocity))
        set_(self, "jitter", _real(w, "jitter", self.jitter, lo=0.0))
        n = _vec3(w, "normal", self.normal)
        if not any(n):
            raise ValueError(f"{w}: parameter 'normal' = {list(n)!r} must not be zero")
        set_(self, "normal", n)
        set_(self, "_axis", _unit(n))  # (any length: 1e-200 and 1e200 too, whose squares under- or overflow)

    def extent(self) -> np.ndarray:
        """(3,) half extents of a box around the region (world units): the box's own, a sphere's
        radius, a disk's radius times the sine of its normal's angle to each axis, 0 for a point."""
        if self.shape == "point":
            return np.zeros(3)
        if self.shape == "box":
            return np.asarray(self.size, np.float64)
        if self.shape == "sphere":
            return np.full(3, float(self.size))
        n = self._axis
        return float(self.size) * np.sqrt(np.maximum(0.0, 1.0 - n * n))

    def sample(self, rng: np.random.Generator, n: int):
        """``n`` positions in the region and their initial velocities, (n, 3) float64 each."""
        c = np.asarray(self.center)
        if self.shape == "point" or n == 0:
            pos = np.repeat(c[None], n, axis=0)
        elif self.shape == "box":
            pos = c + np.asarray(self.size) * rng.uniform(-1.0, 1.0, (n, 3))
        elif self.shape == "sphere":
            d = rng.standard_normal((n, 3))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
            pos = c + self.size * np.cbrt(rng.uniform(0.0, 1.0, n))[:, None] * d
        else:  # disk
            e1, e2 = _basis(self._axis)
            r = self.size * np.sqrt(rng.uniform(0.0, 1.0, n))
            phi = rng.uniform(0.0, 2.0 * math.pi, n)
            pos = c + (r * np.cos(phi))[:, None] * e1 + (r * np.sin(phi))[:, None] * e2
        vel = np.repeat(np.asarray(self.velocity)[None], n, axis=0)
        if self.jitter > 0 and n:
            vel = vel + self.jitter * rng.standard_normal((n, 3))
        return pos, vel

    def to_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size) if isinstance(self.size, tuple) else self.size
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# Dr.Jit's float64 sin and cos reduce their argument well to about 1e9 and return values far
# outside [-1, 1] beyond (cos(1e10) = -4.6e126 in Dr.Jit 1.5): arguments past REDUCE_FROM (a
# particle that far off has run away) are reduced by 2 pi here first, in two parts, and the
# result is clipped, so that the flow stays bounded. Below it the argument is not touched: the
# same bits as before.
REDUCE_FROM = 1e8
_TWO_PI_HI = 6.283185307179586  # float64(2 pi), and the rest of 2 pi below it
_TWO_PI_LO = 2.4492935982947064e-16


def _reduced(a):
    """Dr.Jit float64 ``a``, or where |a| > ``REDUCE_FROM``, a - 2 pi round(a / 2 pi) clipped to
    [-4, 4] (beyond about 1e15 float64 no longer resolves the phase at all)."""
    q = dr.round(a * (1.0 / _TWO_PI_HI))
    r = dr.clip(dr.fma(-q, _TWO_PI_LO, dr.fma(-q, _TWO_PI_HI, a)), -4.0, 4.0)
    return dr.select(dr.abs(a) > REDUCE_FROM, r, a)


def _relax(c: float, t):
    """(1 - exp(-c t)) / c, accurate for any c >= 0 (t at c = 0)."""
    t = np.asarray(t, np.float64)
    ct = c * t
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = -np.expm1(-ct) / c if c > 0 else t
    return np.where(ct < 1e-8, t * (1.0 - 0.5 * ct), exact)


def _unit(v) -> np.ndarray:
    """``v`` (3,) finite, not zero, scaled to unit length. Where its squares would under- or
    overflow float64 (a length beyond 1e+-150), its largest component divides it first."""
    v = np.asarray(v, np.float64)
    with np.errstate(over="ignore", under="ignore"):  # (caught below)
        length = float(np.linalg.norm(v))
    if not 1e-150 < length < 1e150:
        v = v / np.abs(v).max()
        length = float(np.linalg.norm(v))
    return v / length


def _basis(n: np.ndarray):
    """Two unit vectors orthogonal to the unit vector ``n`` and to each other."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


@dataclass(frozen=True)
class CurlNoise:
    """Settings of the divergence-free turbulence: the curl of a sum of ``modes`` sinusoids.

    amplitude: root-mean-square speed of the turbulent flow (world units per second), >= 0
        (0: none).
    scale: the largest wavelength (world units), > 0; wavelengths are drawn log-uniformly in
        [scale / 4, scale].
    modes: number of sinusoid modes, 1..64.
    frequency: how fast the pattern changes: each mode's phase moves at an angular rate drawn
        uniformly in [0.5, 1.5] * 2 pi * frequency (per second), >= 0 (0: a steady flow).
    """

    amplitude: float = 0.0
    scale: float = 1.0
    modes: int = 8
    frequency: float = 0.2

    def __post_init__(self):
        w = "turbulence"
        object.__setattr__(self, "amplitude", _real(w, "amplitude", self.amplitude, lo=0.0))
        object.__setattr__(self, "scale", _real(w, "scale", self.scale, lo=0.0, lo_open=True))
        object.__setattr__(self, "modes", _integer(w, "modes", self.modes, 1, 64))
        object.__setattr__(self, "frequency", _real(w, "frequency", self.frequency, lo=0.0))


class CurlField:
    """The turbulent flow of ``CurlNoise`` settings, its modes drawn from ``rng``.

    ``velocity(x, t)`` is ``curl potential(x, t)``, evaluated analytically; both take (N, 3)
    points and return (N, 3) float64. The amplitudes are normalised so that the flow's mean
    square speed over space is ``amplitude ** 2``. ``backend``: ``"drjit"`` (Dr.Jit's LLVM
    backend, float64) or ``"numpy"``; None takes Dr.Jit where its LLVM backend can run.
    """

    BACKENDS = ("drjit", "numpy")

    def __init__(self, settings: CurlNoise, rng: np.random.Generator, backend: str | None = None):
        if backend is None:
            backend = "drjit" if llvm_usable() else "numpy"
        if backend not in self.BACKENDS:
            raise ValueError(f"CurlField: backend={backend!r} is not one of {', '.join(self.BACKENDS)}")
        self.backend = backend
        self._opaque = None  # the modes' constants as Dr.Jit scalars, made at first use
        m = settings.modes
        lam = settings.scale * np.exp(rng.uniform(math.log(0.25), 0.0, m))
        kdir = rng.standard_normal((m, 3))
        kdir /= np.linalg.norm(kdir, axis=1, keepdims=True)
        self.k = kdir * (2.0 * math.pi / lam)[:, None]  # (m, 3) wave vectors
        a = rng.standard_normal((m, 3))
        self.phase = rng.uniform(0.0, 2.0 * math.pi, m)
        self.omega = 2.0 * math.pi * settings.frequency * rng.uniform(0.5, 1.5, m)
        c = np.cross(self.k, a)  # curl of a sin(k.x + ..) is (k x a) cos(k.x + ..)
        ms = 0.5 * float(np.sum(c * c))  # mean over space of |u|^2 (modes' cosines uncorrelated)
        f = settings.amplitude / math.sqrt(ms) if ms > 0 and settings.amplitude > 0 else 0.0
        self.a = a * f
        self.c = c * f
        self.active = f > 0

    _CHUNK = 1 << 13  # points per pass (see _sum_modes)

    def _arg(self, x, t, i):
        k = self.k[i]
        return x[:, 0] * k[0] + x[:, 1] * k[1] + x[:, 2] * k[2] + (self.phase[i] + self.omega[i] * t)

    # what -> (numpy's and Dr.Jit's fn, the weights' attribute) of the sums below
    _SUMS = {"potential": (np.sin, dr.sin, "a"), "velocity": (np.cos, dr.cos, "c")}

    def _sum_modes(self, what: str, x, t: float) -> np.ndarray:
        """sum_i fn(k_i . x + phase_i + omega_i t) w_i at points ``x``: (N, 3) float64; fn, w:
        sin and ``a`` for the ``"potential"``, cos and ``c`` for the ``"velocity"``.

        Mode by mode and elementwise, as the module promises: no BLAS, so each particle's sum
        is the same operations in the same order whatever the particle count (a threaded
        matrix product was faster, but its blocking may round edge rows differently, and its
        spinning threads slowed the map rebuild after each step). Over chunks of 8192 points,
        so that the per-mode passes stay in the L2 cache: the 1M-particle step 0.91 -> 0.65 s,
        bit for bit the whole-array passes' result.
        """
        x = np.asarray(x, np.float64)
        if self.backend == "drjit" and len(x):
            return self._sum_modes_drjit(what, x, t)
        fn, _, name = self._SUMS[what]
        weights = getattr(self, name)
        out = np.zeros_like(x)
        for a in range(0, len(x), self._CHUNK):
            xc, oc = x[a : a + self._CHUNK], out[a : a + self._CHUNK]
            for i in range(len(self.k)):
                oc += fn(self._arg(xc, t, i))[:, None] * weights[i]
        return out

    def _sum_modes_drjit(self, what: str, x, t: float) -> np.ndarray:
        """``_sum_modes`` as one Dr.Jit kernel (LLVM backend, float64): the same operations per
        particle in the same order, fused, 8x faster than numpy's passes at 1M particles."""
        out = self.sums_jit(what, [aligned_array(dr.llvm.Float64, x[:, a]) for a in range(3)], t)
        dr.eval(out)
        return np.stack([np.asarray(o) for o in out], axis=1)

    def sums_jit(self, what: str, X, t: float) -> list:
        """``_sum_modes`` traced, not evaluated: X, the points' three coordinates as
        ``dr.llvm.Float64`` arrays (numpy columns through ``aligned_array``: else a kernel per
        alignment) -> the three sums, for callers that fuse more into the kernel. The modes'
        constants and the time are opaque (kernel parameters), so every step reuses one
        compiled kernel."""
        F = dr.llvm.Float64
        if self._opaque is None:
            self._opaque = {n: [[dr.opaque(F, float(v)) for v in row] for row in getattr(self, n)] for n in "kac"}
        _, f, name = self._SUMS[what]
        k, w = self._opaque["k"], self._opaque[name]
        out = [dr.zeros(F, dr.width(X[0])) for _ in range(3)]
        for i in range(len(k)):
            shift = dr.opaque(F, float(self.phase[i] + self.omega[i] * t))
            v = f(_reduced(X[0] * k[i][0] + X[1] * k[i][1] + X[2] * k[i][2] + shift))
            out = [o + v * wa for o, wa in zip(out, w[i])]
        return out

    def potential(self, x, t: float) -> np.ndarray:
        """The vector potential psi at points ``x`` (N, 3) and time ``t``."""
        return self._sum_modes("potential", x, t)

    def velocity(self, x, t: float) -> np.ndarray:
        """The flow ``curl psi`` at points ``x`` (N, 3) and time ``t``: sum_i cos(k_i . x +
        phase_i + omega_i t) (k_i x a_i)."""
        if not self.active:
            return np.zeros_like(np.asarray(x, np.float64))
        return self._sum_modes("velocity", x, t)


@dataclass(frozen=True)
class Dynamics:
    """Settings of a simulation (see the module doc for the model).

    seed: the random streams' seed (emission and the turbulence modes), an integer >= 0.
    emitters: a tuple of ``Emitter`` (or dicts of their fields).
    wind: the flow's steady part (world units per second).
    buoyancy: the buoyant acceleration of a new particle (world units per s^2).
    buoyancy_decay: rate (1/s) at which buoyancy fades with age (a cooling gas), >= 0.
    drag: rate (1/s) at which a particle's own velocity relaxes to the flow's, >= 0.
    lifetime: age (s) at which a particle is removed, > 0 (inf: never).
    bounds: None, or ((x, y, z), (x, y, z)), the box outside which particles are removed (an
        emitter whose whole region lies outside it is refused: it would emit nothing that stays).
    turbulence: ``CurlNoise`` (or a dict of its fields).
    """

    seed: int = 0
    emitters: tuple = ()
    wind: tuple = (0.0, 0.0, 0.0)
    buoyancy: tuple = (0.0, 1.0, 0.0)
    buoyancy_decay: float = 0.0
    drag: float = 1.0
    lifetime: float = math.inf
    bounds: object = None
    turbulence: CurlNoise = field(default_factory=CurlNoise)

    def __post_init__(self):
        w = "dynamics"
        set_ = object.__setattr__
        set_(self, "seed", _integer(w, "seed", self.seed, 0, 2**63 - 1))
        ems = self.emitters
        if isinstance(ems, (Emitter, dict)):
            ems = (ems,)
        if not isinstance(ems, (list, tuple)):
            raise ValueError(f"{w}: parameter 'emitters' = {ems!r} must be a list of emitters (Emitter or dict)")
        out = []
        for i, e in enumerate(ems):
            if isinstance(e, dict):
                _check_keys(f"emitters[{i}]", e, Emitter.__dataclass_fields__)
                try:
                    e = Emitter(**e)
                except ValueError as err:
                    raise ValueError(str(err).replace("emitter:", f"emitters[{i}]:", 1)) from None
            elif not isinstance(e, Emitter):
                raise ValueError(f"{w}: emitters[{i}] = {e!r} must be an Emitter or a dict")
            out.append(e)
        set_(self, "emitters", tuple(out))
        set_(self, "wind", _vec3(w, "wind", self.wind))
        set_(self, "buoyancy", _vec3(w, "buoyancy", self.buoyancy))
        set_(self, "buoyancy_decay", _real(w, "buoyancy_decay", self.buoyancy_decay, lo=0.0))
        set_(self, "drag", _real(w, "drag", self.drag, lo=0.0))
        set_(self, "lifetime", _real(w, "lifetime", self.lifetime, lo=0.0, lo_open=True, inf_ok=True))
        if self.bounds is not None:
            try:
                lo, hi = self.bounds
            except (TypeError, ValueError):
                raise ValueError(
                    f"{w}: parameter 'bounds' = {self.bounds!r} must be "
                    "[[x, y, z], [x, y, z]] (lower and upper corner) or null"
                ) from None
            lo, hi = _vec3(w, "bounds", lo), _vec3(w, "bounds", hi)
            if any(a > b for a, b in zip(lo, hi)):
                raise ValueError(
                    f"{w}: parameter 'bounds' = {[list(lo), list(hi)]!r}: the lower "
                    "corner must not exceed the upper one"
                )
            set_(self, "bounds", (lo, hi))
            for i, e in enumerate(self.emitters):
                # Particles emitted outside the bounds are removed in the step that makes them,
                # so such an emitter would leave the frames empty without a word.
                c, r = np.asarray(e.center), e.extent()
                if e.rate > 0 and (np.any(c + r < lo) or np.any(c - r > hi)):
                    box = ", ".join("[" + ", ".join(f"{v:.6g}" for v in corner) + "]" for corner in (lo, hi))
                    raise ValueError(
                        f"emitters[{i}]: its region (a {e.shape} at center "
                        f"[{', '.join(f'{v:.6g}' for v in e.center)}]) lies outside parameter 'bounds' = "
                        f"[{box}], outside which particles are removed: every particle it emits would be "
                        "removed at once (move it inside, or widen 'bounds')"
                    )
        t = self.turbulence
        if isinstance(t, dict):
            _check_keys("turbulence", t, CurlNoise.__dataclass_fields__)
            t = CurlNoise(**t)
        elif not isinstance(t, CurlNoise):
            raise ValueError(f"{w}: parameter 'turbulence' = {t!r} must be a CurlNoise or a dict")
        set_(self, "turbulence", t)

    @classmethod
    def from_dict(cls, d: dict) -> Dynamics:
        """From a plain dict (a JSON or TOML table); unknown keys are errors."""
        _check_keys("dynamics", d, cls.__dataclass_fields__)
        d = dict(d)
        if isinstance(d.get("lifetime"), str) and d["lifetime"].lower() in ("inf", "infinity"):
            d["lifetime"] = math.inf
        return cls(**d)

    def to_dict(self) -> dict:
        """Plain JSON-able values (``lifetime`` inf as the string "inf")."""
        return {
            "seed": self.seed,
            "emitters": [e.to_dict() for e in self.emitters],
            "wind": list(self.wind),
            "buoyancy": list(self.buoyancy),
            "buoyancy_decay": self.buoyancy_decay,
            "drag": self.drag,
            "lifetime": "inf" if math.isinf(self.lifetime) else self.lifetime,
            "bounds": None if self.bounds is None else [list(self.bounds[0]), list(self.bounds[1])],
            "turbulence": asdict(self.turbulence),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def check_step(self, dt: float) -> None:
        """ValueError naming the emitter and its rate when a step of ``dt`` seconds would emit
        more than ``MAX_EMITTED`` particles (a caller can check before it writes anything)."""
        for i, em in enumerate(self.emitters):
            if em.rate * dt > MAX_EMITTED:
                raise ValueError(
                    f"emitter {i}: parameter 'rate' = {em.rate:g} emits about {em.rate * dt:.3g} particles "
                    f"in a step of dt = {dt:g} s, more than the {MAX_EMITTED:g} a step may add"
                )


# -- state -----------------------------------------------------------------------------------


@dataclass
class State:
    """Particles at one time: positions and velocities (N, 3) float64, ages (N,) float64 (s),
    the time (s), the number of steps taken, the generator (its state is part of the state)
    and the settings it belongs to (``Dynamics.to_json``)."""

    positions: np.ndarray
    velocities: np.ndarray
    ages: np.ndarray
    time: float
    steps: int
    rng: np.random.Generator
    settings: str = ""

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])

    def positions_f32(self) -> np.ndarray:
        """Positions as the (N, 3) float32 array a particlemap medium takes; FloatingPointError
        naming the first particle beyond float32's range (a simulation that ran away)."""
        with np.errstate(over="ignore"):  # (reported below)
            out = np.ascontiguousarray(self.positions, dtype=np.float32)
        if not _sum_is_finite(out):
            i = int(np.flatnonzero(~np.isfinite(out).all(axis=1))[0])
            raise FloatingPointError(
                f"dynamics: at step {self.steps} (t = {self.time:g} s) particle {i} is at "
                f"{self.positions[i].tolist()}, beyond float32's range, which a particlemap medium holds; "
                "use a smaller dt or milder settings"
            )
        return out

    def copy(self) -> State:
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = self.rng.bit_generator.state
        return State(
            self.positions.copy(), self.velocities.copy(), self.ages.copy(), self.time, self.steps, rng, self.settings
        )

    def save(self, path) -> Path:
        """Write the state to ``path`` (.npz), atomically (a temporary file, then a rename)."""
        path = Path(os.fspath(path))
        with atomic_open(path, "wb") as fh:
            np.savez(
                fh,
                version=np.int64(STATE_VERSION),
                positions=self.positions,
                velocities=self.velocities,
                ages=self.ages,
                time=np.float64(self.time),
                steps=np.int64(self.steps),
                rng_state=np.str_(json.dumps(self.rng.bit_generator.state)),
                settings=np.str_(self.settings),
            )
        return path

    @classmethod
    def load(cls, path) -> State:
        """Read a state written by ``save``; ValueError naming the file when it is not one."""
        path = Path(os.fspath(path))
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):  # (a .npy under the name: an array)
                raise ValueError("an array, not an .npz archive of one")
            with z:
                missing = {
                    "version",
                    "positions",
                    "velocities",
                    "ages",
                    "time",
                    "steps",
                    "rng_state",
                    "settings",
                } - set(z.files)
                if missing:
                    raise ValueError(f"missing {', '.join(sorted(missing))}")
                if int(z["version"]) != STATE_VERSION:
                    raise ValueError(f"state version {int(z['version'])}, expected {STATE_VERSION}")
                pos, vel, age = z["positions"], z["velocities"], z["ages"]
                t, steps = float(z["time"]), int(z["steps"])
                rng_state, settings = json.loads(str(z["rng_state"])), str(z["settings"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:  # (cut short, or not one)
            raise ValueError(f"{path}: not a pm_medium simulation state: {e or type(e).__name__}") from None
        where = f"{path}"
        pos = _finite_array(where, "positions", pos, (3,))
        vel = _finite_array(where, "velocities", vel, (3,))
        age = _finite_array(where, "ages", age.reshape(-1, 1), (1,)).ravel()
        if not (len(pos) == len(vel) == len(age)):
            raise ValueError(
                f"{path}: positions, velocities and ages differ in length ({len(pos)}, {len(vel)}, {len(age)})"
            )
        rng = np.random.Generator(np.random.PCG64())
        try:
            rng.bit_generator.state = rng_state
        except (TypeError, ValueError, KeyError) as e:
            raise ValueError(
                f"{path}: not a pm_medium simulation state: its generator state is not PCG64's ({e})"
            ) from None
        return cls(pos, vel, age, t, steps, rng, settings)


# -- the simulation --------------------------------------------------------------------------


def _take_join(parts: list, idx: list) -> np.ndarray:
    """The rows ``idx[i]`` (None: all) of each of ``parts`` (arrays alike but in length), joined
    in order into one new array: one copy, where a join and then a take made two (take: 3.5x
    faster than a boolean index on (N, 3) rows)."""
    counts = [len(p) if i is None else len(i) for p, i in zip(parts, idx)]
    out = np.empty((sum(counts),) + parts[0].shape[1:], parts[0].dtype)
    at = 0
    for p, i, n in zip(parts, idx, counts):
        if i is None:
            out[at : at + n] = p
        else:
            np.take(p, i, axis=0, out=out[at : at + n], mode="clip")  # (in range; "raise" buffers out)
        at += n
    return out


class Simulation:
    """A particle system under ``Dynamics``: ``step(dt)`` advances ``state``.

    ``initial``: optional (N, 3) starting positions (world units); ``initial_ages`` (N,) (default
    0; ``"uniform"``: uniform in [0, lifetime), so that a gas given at the start renews itself
    gradually instead of vanishing at once); ``initial_velocities`` (N, 3) (default: the drift
    a particle born at rest has at its age, ``buoyancy (1 - exp(-drag age)) / drag``, so a gas
    of old particles moves at its terminal drift from the start and one of new ones starts at
    rest).
    """

    def __init__(self, dynamics: Dynamics, initial=None, initial_velocities=None, initial_ages=None):
        if isinstance(dynamics, dict):
            dynamics = Dynamics.from_dict(dynamics)
        if not isinstance(dynamics, Dynamics):
            raise TypeError(f"simulation: 'dynamics' = {dynamics!r} must be a Dynamics or a dict of its settings")
        self.dynamics = d = dynamics
        ss = np.random.SeedSequence(d.seed)
        stream, modes = ss.spawn(2)
        rng = np.random.Generator(np.random.PCG64(stream))
        self.field = CurlField(d.turbulence, np.random.Generator(np.random.PCG64(modes)))
        if initial is None:
            pos = np.zeros((0, 3))
        else:
            pos = _finite_array("simulation", "initial positions", initial, (3,))
        n = len(pos)
        if isinstance(initial_ages, str):
            if initial_ages != "uniform":
                raise ValueError(f"simulation: initial ages {initial_ages!r} must be an array, None or 'uniform'")
            span = d.lifetime if math.isfinite(d.lifetime) else 0.0
            age = rng.uniform(0.0, span, n) if span > 0 else np.zeros(n)
        elif initial_ages is None:
            age = np.zeros(n)
        else:
            age = _finite_array(
                "simulation", "initial ages", np.asarray(initial_ages, np.float64).reshape(-1, 1), (1,)
            ).ravel()
            if len(age) != n or (age < 0).any():
                raise ValueError(f"simulation: initial ages must be {n} values >= 0")
        if initial_velocities is None:
            vel = self.drift_at_age(age)
        else:
            vel = _finite_array("simulation", "initial velocities", initial_velocities, (3,))
            if len(vel) != n:
                raise ValueError(f"simulation: {len(vel)} initial velocities for {n} positions")
        self.state = State(pos, vel, age, 0.0, 0, rng, d.to_json())

    @classmethod
    def resume(cls, dynamics: Dynamics, path) -> Simulation:
        """The simulation continued from a state saved by ``State.save`` with these settings
        (ValueError naming the settings that differ)."""
        if isinstance(dynamics, dict):
            dynamics = Dynamics.from_dict(dynamics)
        state = State.load(path)
        if state.settings != dynamics.to_json():
            try:
                saved = json.loads(state.settings)
            except ValueError:
                saved = {}
            now = dynamics.to_dict()
            diff = sorted(
                k
                for k in set(saved) | set(now)
                if json.dumps(saved.get(k), sort_keys=True) != json.dumps(now.get(k), sort_keys=True)
            )
            raise ValueError(
                f"{path}: saved with other dynamics settings (differing: "
                f"{', '.join(diff) or 'unreadable settings'}); cannot resume"
            )
        sim = cls(dynamics)
        sim.state = state
        return sim

    def save(self, path) -> Path:
        return self.state.save(path)

    # -- the model --------------------------------------------------------------------------

    def buoyancy(self, ages) -> np.ndarray:
        """The buoyant acceleration at ``ages`` (N,) -> (N, 3)."""
        d = self.dynamics
        b = np.asarray(d.buoyancy)[None, :]
        if d.buoyancy_decay > 0:
            return b * np.exp(-d.buoyancy_decay * np.asarray(ages, np.float64))[:, None]
        return np.repeat(b, len(ages), axis=0)

    def drift_at_age(self, ages) -> np.ndarray:
        """The drift of a particle born at rest, at ``ages`` (N,): ``b (1 - exp(-drag a)) / drag``
        with the buoyancy b at the half age (exact without buoyancy_decay), (N, 3)."""
        ages = np.asarray(ages, np.float64)
        return self.buoyancy(0.5 * ages) * _relax(self.dynamics.drag, ages)[:, None]

    def flow(self, x, t: float) -> np.ndarray:
        """The flow u(x, t) = wind + curl noise at points ``x`` (N, 3)."""
        return self.field.velocity(x, t) + np.asarray(self.dynamics.wind)

    def _move(self, x, v, age, t: float, dt: float):
        """Step 1 of ``step`` in numpy: (positions, velocities) (N, 3) after ``dt`` seconds.
        v' = b(a) - c v exactly over the step (b at the mid-step age); x by the midpoint rule on
        the flow, plus the mean of the old and new v."""
        d = self.dynamics
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite results are caught after
            b = self.buoyancy(age + 0.5 * dt)
            v_new = v * math.exp(-d.drag * dt) + b * float(_relax(d.drag, dt))
            v_mean = 0.5 * (v + v_new)
            x_mid = x + (0.5 * dt) * (self.flow(x, t) + v)
            x_new = x + dt * (self.flow(x_mid, t + 0.5 * dt) + v_mean)
        return x_new, v_new

    def _move_drjit(self, x, v, age, t: float, dt: float):
        """``_move`` as one Dr.Jit kernel (LLVM backend, float64), the turbulence's sums
        (``CurlField.sums_jit``) fused in: the same operations per particle in the same order as
        numpy's passes around two kernels of sums did, with the same bits (float64 adds and
        multiplies round alike; the buoyancy's fade is numpy's), and a particle moves as it does
        alone. The 1M plume's step 0.59x the time (0.09 s against 0.15 s). The settings, dt and
        the time are opaque: every step reuses one compiled kernel."""
        F = dr.llvm.Float64
        d, f = self.dynamics, self.field

        def col(a):  # (N, 3) numpy -> three aligned columns
            return [aligned_array(F, a[:, i]) for i in range(3)]

        def c(value):
            return dr.opaque(F, float(value))

        def flow(X, time):
            u = f.sums_jit("velocity", X, time) if f.active else [dr.zeros(F, dr.width(X[0]))] * 3
            return [ui + c(w) for ui, w in zip(u, d.wind)]

        X, V = col(x), col(v)
        b = [c(bi) for bi in d.buoyancy]
        if d.buoyancy_decay > 0:  # numpy's exponential, as ``buoyancy``: the same bits as ``_move``
            fade = aligned_array(F, np.exp(-d.buoyancy_decay * (age + 0.5 * dt)))
            b = [bi * fade for bi in b]
        decay, relax = c(math.exp(-d.drag * dt)), c(_relax(d.drag, dt))
        V_new = [vi * decay + bi * relax for vi, bi in zip(V, b)]
        half, step = c(0.5 * dt), c(dt)
        X_mid = [xi + half * (ui + vi) for xi, ui, vi in zip(X, flow(X, t), V)]
        u_mid = flow(X_mid, t + 0.5 * dt)
        X_new = [xi + step * (ui + 0.5 * (vi + wi)) for xi, ui, vi, wi in zip(X, u_mid, V, V_new)]
        dr.eval(X_new, V_new)
        return tuple(np.stack([np.asarray(a) for a in cols], axis=1) for cols in (X_new, V_new))

    def _keep(self, x, age):
        """Which of the particles at ``x`` ((n, 3)) with ``age`` ((n,)) stay: younger than the
        lifetime, inside the bounds (if any); (n,) bool, or None when all stay."""
        d = self.dynamics
        keep = age < d.lifetime
        if d.bounds is not None:
            lo, hi = np.asarray(d.bounds[0]), np.asarray(d.bounds[1])
            for a in range(3):  # by columns: numpy's reductions across (N, 3) rows are slow
                keep &= (x[:, a] >= lo[a]) & (x[:, a] <= hi[a])
        return None if keep.all() else keep

    def step(self, dt) -> State:
        """Advance the state by ``dt`` seconds (> 0); returns the new state (also ``state``)."""
        dt = check_dt(dt)
        d, s = self.dynamics, self.state
        x, v, age, t = s.positions, s.velocities, s.ages, s.time
        # 1. move.
        if self.field.backend == "drjit" and len(x):
            x_new, v_new = self._move_drjit(x, v, age, t, dt)
        else:
            x_new, v_new = self._move(x, v, age, t, dt)
        age_new = age + dt
        # 2. emit, each particle born at a uniform time within the step.
        parts_x, parts_v, parts_a = [x_new], [v_new], [age_new]
        d.check_step(dt)  # before the state changes: nothing is lost
        for em in d.emitters:
            n = int(s.rng.poisson(em.rate * dt)) if em.rate > 0 else 0
            if n == 0:
                continue
            px, pv = em.sample(s.rng, n)
            pa = dt * s.rng.uniform(0.0, 1.0, n)
            parts_x.append(px + pv * pa[:, None])
            parts_v.append(pv)
            parts_a.append(pa)
        # 3. remove, then join: each part's survivors are taken straight into the new arrays
        # (one copy of each; joining first and then taking copied the moved particles twice).
        keeps = [self._keep(px, pa) for px, pa in zip(parts_x, parts_a)]
        if len(parts_x) > 1 or keeps[0] is not None:  # (else the moved arrays are the new state)
            idx = [None if k is None else np.flatnonzero(k) for k in keeps]
            x_new, v_new, age_new = (_take_join(p, idx) for p in (parts_x, parts_v, parts_a))
        # Rows are scanned only when a sum says something is not finite (NaN and Inf propagate).
        fine = _sum_is_finite(x_new) and _sum_is_finite(v_new)
        ok = None if fine else np.isfinite(x_new).all(axis=1) & np.isfinite(v_new).all(axis=1)
        if ok is not None and not ok.all():
            i = int(np.argmax(~ok))
            raise FloatingPointError(
                f"dynamics: step {s.steps + 1} (t = {t + dt:g} s, dt = {dt:g}) made {int((~ok).sum())} "
                f"particles non-finite (the first: position {x_new[i].tolist()}, velocity "
                f"{v_new[i].tolist()}); use a smaller dt or milder settings"
            )
        s.positions, s.velocities, s.ages = x_new, v_new, age_new
        s.time = t + dt
        s.steps += 1
        return s

    def advance(self, seconds, dt) -> State:
        """Steps of ``dt`` until ``seconds`` more have passed (the last one shorter if need be)."""
        seconds = _real("dynamics", "seconds", seconds, lo=0.0)
        dt = check_dt(dt)
        n = math.ceil(seconds / dt - 1e-9) if seconds > 0 else 0
        for i in range(n):
            self.step(min(dt, seconds - i * dt))
        return self.state
