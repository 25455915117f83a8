"""The ``particlemap`` medium plugin: eq. 4 density from a particle map, inside any Mitsuba scene."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from .._params import Params
from .._trace import gc_paused
from .._variant import per_variant
from ..density import (
    EPS,
    MAX_CANDIDATES,
    ParticleDensity,
)
from ..equations import negligible_radius
from ..geometry import opaque3, ray_box
from ..kdtree import LAYOUTS, MAX_K, ParticleMap
from ..particles import _sum_is_finite, column_bounds, load_particles, validate_positions

_DOC = r"""
.. _medium-particlemap:

Particle map medium (:monosp:`particlemap`)
-------------------------------------------

.. pluginparameters::

 * - filename
   - |string|
   - Particle file (``.npy``, ``.npz`` with ``positions``, ``.ply``, ``.csv``), resolved like
     Mitsuba's own file names (relative to the scene file). Exactly one of ``filename`` and
     ``positions``. A file of zero particles is an empty gas (below).

 * - positions
   - |tensor|
   - (N, 3) particle positions from Python (``mi.TensorXf``; ``pm_medium.load_dict`` also takes
     a numpy array). Exposed also for a scene loaded from a file: set new positions through
     ``mi.traverse`` and ``params.update()`` and the tree, bound grid and tables are rebuilt (the
     particle count may change, to 0 as well; bad positions raise and keep the old ones). The exposed
     (N, 3) tensor is made on the device at the first ``mi.traverse`` (12 bytes per particle;
     until then the tree's copy of the points is the only one there).
   - |exposed|

 * - to_world
   - |transform|
   - Particle coordinates to world space, an affine transform applied once before the kd-tree
     is built (Default: identity).

 * - neighbors
   - |int|
   - N of eq. 4: d_farthest is the distance to the N-th nearest particle, 1..64. Where the gas
     has fewer than N particles (a puff dissipating in ``pm-animate``), the missing ones count
     as infinitely far, as those beyond the searches' reach do: eq. 4's second term is 0
     (Default: 8).

 * - k2
   - |float|
   - Falloff of eq. 4, inverse world units, > 0. The gas's box is padded by R = ln(1e4)/k2,
     beyond which eq. 4 is below 1e-4 of its peak; float32 must resolve 1/k2 at the box's
     coordinates and hold squared distances across it, or loading raises (Default: 30).

 * - w1
   - |float|
   - Weight of eq. 4's nearest-particle term, in [0, 1]; w2 = 1 - w1 (Default: 0.5).

 * - scale
   - |float|
   - Extinction: sigma_t = scale * rho, with rho in [0, 1] from eq. 4; >= 0, and small enough
     that the mean free path at the majorant spans 8 float32 steps of the box's coordinates
     (about 2e6 for a gas within |coordinate| 1: beyond, tracking cannot advance rays). Exposed
     to ``mi.traverse``, as ``albedo`` is; a bad update is refused and keeps both (Default: 1).
   - |exposed|

 * - albedo
   - |float| or |rgb|
   - Single-scattering albedo in [0, 1]: sigma_s = albedo * sigma_t; a uniform
     ``<spectrum value="a"/>`` is the float a. An RGB value is upsampled to a spectrum in
     spectral variants and taken as its luminance in mono ones, as Mitsuba's own media take an
     ``<rgb>`` albedo (Default: 0.75).
   - |exposed|

 * - majorant_resolution
   - |int|
   - Cells along the longest axis of the bound grid, 1..512. Finer cells bound eq. 4 more
     tightly and render faster, but cost more to build (at every update in an animation): on
     the 100k-particle chimney 160 made 960x960, 16-spp frames 0.86x as long as 128 did, and
     256x256 ones 1.26x as long (Default: about 3.5 N^(1/3), between 32 and 128).

 * - candidates
   - |int|
   - Particles kept per busy grid cell for lookups without a tree walk: 0 (no tables, least
     memory), neighbors..63, or -1 for the default. About 2 bytes per candidate per busy cell;
     results are identical with and without them, and so are images wherever a render repeats
     bit for bit (a box filter; a Gaussian's splats add up in a thread-dependent order)
     (Default: -1: 48, at least ``neighbors``, and no tables where a sample of lookups shows
     they would certify fewer than 65% of them: dense gas in coarse cells, where they cost
     time). Exposed: an update rebuilds the tables (or drops them) for the particles the medium
     holds; a bad value raises and keeps the old one. Whether they pay depends on the frame as
     well (small frames rarely repay their build), so ``pm-animate`` tries both (``--tables``).
     Large frames can pay for them below that: 48 on the 1M plume (60%) rendered 1280x720,
     16 spp 1.02-1.24x faster (two runs), for 1.3 s more load; at 256x256 it saved less than
     it cost.
     For less memory than a 128^3 grid of the same gas, 0 with ``tree`` ``compact``: 0.28-0.97x
     its memory on the benchmarks' scenes (the bound grid then keeps only its 4^3 bricks where
     lookups search, and the tree is 16-40% of the rest), at 2.1-2.8x the default's render
     time (``scripts/bench_memory.py``).
   - |exposed|

 * - tree
   - |string|
   - Device layout of the kd-tree: ``fast`` (32 bytes per particle) or ``compact`` (about 17.5
     bytes per particle: subtree boxes as 5-bit codes). Answers are identical; the compact
     tree's kNN walks take 1.7-2.7x as long (``scripts/bench_particlemap.py``), renders
     0.83-1.15x with tables and 1.34-1.55x without, loads 1.7-2.0x
     (``scripts/bench_memory.py``) (Default: ``fast``).

 * - lookup
   - |string|
   - How density lookups are answered; the last three are validation and benchmarking modes.
     ``thinned``: under Mitsuba's trackers a lookup in a cell with bound U searches only with
     probability U / max and returns sigma_t divided by it (unbiased, cheaper).
     ``exact``: every lookup uses the bound grid and searches (no thinning).
     ``nogrid``: every lookup searches a ball of radius ln(1e4)/k2 from the tree's root.
     ``naive``: every lookup is an unbounded kNN (Default: ``thinned``).

 * - (Nested plugin)
   - |phase|
   - Phase function (Default: ``isotropic``).

The density at a point x is the paper's eq. 4,
rho(x) = w1 exp(-k2 d_nearest(x)) + w2 exp(-k2 d_farthest(x)), from an N-nearest-neighbour search
of the particle map. The medium's box is the particles' bounds padded by R = ln(1e4)/k2, where
eq. 4 falls below 1e-4 of its peak; the density neglected outside it and by the bounded searches
is below 1e-4 * scale in sigma_t, everywhere. A coarse bound grid holds an upper bound of eq. 4
per cell: lookups where the bound is negligible cost one gather, and its largest bound times
``scale`` is the majorant (never below the true sigma_t). Mitsuba 3.9 tracks against that one
global majorant and lets a Python medium override neither ``sample_interaction`` nor
``transmittance_eval_pdf``, so ``thinned`` lookups bring the grid's local bounds into its
tracking: most tentative collisions cost a gather and a hash. Lookups that do search take the
answer from the busy cells' candidate tables when it can be certified, and walk the tree only
otherwise: inside a renderer's SIMD packets every lane waits for the slowest search, so short,
uniform searches decide the speed.

Positions are float32, as Mitsuba's rays are, so far from the origin they are coarse: at the
box's largest coordinate M the spacing of float32 numbers is u, and eq. 4 computed from rounded
positions can be off by a factor up to exp(delta), delta = sqrt(3) k2 u. Loading fails, naming
``k2`` and M, when delta > 0.1 (a gas at 1e6 with k2 = 30: u = 1/16, delta = 3.2). Mitsuba also
moves every ray leaving a surface by about 9e-5 (1 + |p|) world units, so a surface that cuts
the gas (its null shape included) skips a layer that thick: a ``UserWarning`` says so when that
offset at M is more than a tenth of the shorter of the falloff length 1/k2 and the mean free
path at the majorant (a gas far from the origin, or an optically thick one). A null shape that
encloses the medium's whole box cuts nothing: outside the box eq. 4 is below 1e-4 of its peak.

A gas of no particles (an empty file or ``positions`` of shape (0, 3): a puff not yet emitted,
or one that has died away) has sigma_t = 0 everywhere and renders as if the medium were not
there. Its structures are those of one stand-in particle at the world's origin, so kernels
trace as they do for any gas, and ``sigma_scale`` (the factor from eq. 4 to sigma_t: ``scale``,
0 for an empty gas), ``majorant`` and ``count_in_cylinder`` are 0.

Integrators reach the medium through its public interface (used by ``lowalbedo``):
``sigma_t(p, active, thinned, sample)``, ``majorant``, ``count_in_cylinder(ray, t_min, t_max,
radius, active)``, ``default_radius``, ``ray_interval(ray)``, ``bound_grid``, ``bbox``,
``albedo``, ``scale``, ``sigma_scale``, ``n_particles``, ``to_world``, ``particle_map``,
``density`` and ``nbytes``.

.. tabs::

    .. code-tab:: xml
        :name: lst-particlemap

        <medium type="particlemap" id="gas">
            <string name="filename" value="spiral.npy"/>
            <float name="scale" value="40"/>
            <rgb name="albedo" value="0.9, 0.9, 0.9"/>
            <phase type="hg">
                <float name="g" value="0.3"/>
            </phase>
        </medium>
        <shape type="cube">
            <bsdf type="null"/>
            <ref name="interior" id="gas"/>
        </shape>

    .. code-tab:: python

        'gas': {
            'type': 'particlemap',
            'positions': mi.TensorXf(positions),  # (N, 3)
            'scale': 40.0,
            'albedo': {'type': 'rgb', 'value': [0.9, 0.9, 0.9]},
            'phase': {'type': 'hg', 'g': 0.3},
        }
"""

LOOKUP_MODES = ("thinned", "exact", "nogrid", "naive")
# The density's search for each lookup mode; thinning is the medium's choice on top of "grid".
_SEARCH = {"thinned": "grid", "exact": "grid", "nogrid": "nogrid", "naive": "naive"}
_STAND_IN = np.zeros((1, 3), np.float32)  # the structures of an empty gas: one particle at the origin


AUTO_CANDIDATES = -1  # 'candidates' for the default: tables of 48 where a sample says they pay


def candidates_ok(value, neighbors: int) -> bool:
    """Whether ``value`` is a valid 'candidates': -1 (default), 0 (none) or in [neighbors, 63]."""
    return value in (AUTO_CANDIDATES, 0) or neighbors <= value <= MAX_CANDIDATES


def candidates_setting(value: int):
    """The density's ``candidates`` setting for a parameter value: None for -1 (the default)."""
    return None if value == AUTO_CANDIDATES else int(value)


def candidates_param(setting) -> int:
    """The parameter value (as traversed) of a density setting: -1 for None (the default)."""
    return AUTO_CANDIDATES if setting is None else int(setting)


def candidates_rule(neighbors: int) -> str:
    return f"must be -1 (the default), 0 (no tables) or in [neighbors={neighbors}, {MAX_CANDIDATES}]"


def read_parameters(props) -> dict:
    """Validate a ``particlemap`` Properties object; return plain Python values.

    Every bad value raises ``ValueError`` naming the parameter and the value.
    """
    prm = Params("particlemap", props)
    has_file, has_pos = "filename" in prm, "positions" in prm
    if has_file == has_pos:
        raise ValueError(
            f"{prm.where}: give exactly one of 'filename' and 'positions' (got {'both' if has_file else 'neither'})"
        )
    out = {}
    if has_file:
        fname = str(props["filename"])
        if not fname.strip():  # (it would resolve to the scene's folder)
            prm.fail("filename", fname, "is empty: it must name a particle file")
        resolved = Path(str(mi.file_resolver().resolve(fname)))
        out["source"] = str(resolved)
        where = f"{prm.where}: parameter 'filename' = {fname!r}"
        try:
            out["positions"] = load_particles(resolved, allow_empty=True)
        except FileNotFoundError:
            raise FileNotFoundError(
                f"{where}: no such particle file, beside the scene or on Mitsuba's search path"
            ) from None
        except ValueError as e:  # the file's own problem, with the parameter (and the resolved
            msg = str(e)  # path where it differs from the value given)
            if msg.startswith(f"{resolved}: ") and str(resolved) == fname:
                msg = msg[len(f"{resolved}: ") :]
            raise ValueError(f"{where}: {msg}") from None
    else:
        pos = props["positions"]
        out["source"] = "positions"
        out["positions"] = validate_positions(np.asarray(pos), source="particlemap 'positions'", allow_empty=True)

    out["neighbors"] = nb = prm.integer("neighbors", 8)
    if nb < 1 or nb > MAX_K:
        prm.fail("neighbors", nb, f"must be in [1, {MAX_K}]")
    out["k2"] = prm.positive("k2", 30.0)
    out["w1"] = w1 = prm.number("w1", 0.5)
    if not 0.0 <= w1 <= 1.0:
        prm.fail("w1", w1, "must lie in [0, 1]")
    out["scale"] = prm.positive("scale", 1.0, zero_ok=True)
    alb = props["albedo"] if "albedo" in prm else 0.75
    if isinstance(alb, str):  # (its characters would be read as channels)
        prm.fail("albedo", alb, "must be a float or an RGB value, not a string (<float> or <rgb>)")
    if hasattr(alb, "is_uniform") and hasattr(alb, "values"):  # a <spectrum>
        if not alb.is_uniform():
            prm.fail(
                "albedo",
                alb,
                "must be a float, an RGB value or a uniform spectrum (one that varies with "
                "wavelength is not supported: give an <rgb>)",
            )
        alb = float(alb.values[0])
    if isinstance(alb, (int, float)) and not isinstance(alb, bool):
        alb = [float(alb)] * 3
    elif isinstance(alb, mi.Texture) or not hasattr(alb, "__len__"):
        prm.fail("albedo", alb, "must be a float or an RGB value (textures are not supported)")
    alb = [float(a) for a in alb]
    if len(alb) != 3 or not all(0.0 <= a <= 1.0 for a in alb):
        prm.fail("albedo", alb, "must lie in [0, 1]")
    out["albedo"] = alb
    # None: follow the particle count (default_resolution), also when 'positions' changes
    out["resolution"] = res = prm.integer("majorant_resolution", None)
    if res is not None and (res < 1 or res > 512):
        prm.fail("majorant_resolution", res, "must be in [1, 512]")
    # None (-1): the default size, built only where a sample of lookups says tables pay
    cand = prm.integer("candidates", AUTO_CANDIDATES)
    if not candidates_ok(cand, nb):
        prm.fail("candidates", cand, candidates_rule(nb))
    out["candidates"] = candidates_setting(cand)
    out["to_world"] = None  # else its (4, 4) float64 matrix
    if "to_world" in prm:
        m = np.array(props["to_world"].matrix, dtype=np.float64).reshape(4, 4)
        # The particles are moved by its affine part only: a projective row would be dropped.
        if not (np.isfinite(m).all() and np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0])):
            prm.fail("to_world", m.round(6).tolist(), "must be a finite affine transform (last row 0, 0, 0, 1)")
        out["to_world"] = m
    out["tree"] = prm.choice("tree", "fast", LAYOUTS)
    out["lookup"] = prm.choice("lookup", "thinned", LOOKUP_MODES)
    out["where"] = prm.where
    return out


# float32 and eq. 4. Positions (particles, and the points Mitsuba asks about) are float32; at
# the box's largest coordinate M they lie on a lattice of spacing u = spacing(float32(M)). A
# distance from a rounded point to a rounded particle is off by at most sqrt(3) u (u/2 per axis
# for each), and eq. 4's terms exp(-k2 d) then by a factor up to exp(delta), delta = sqrt(3) k2 u.
# Measured (blobs, k2 = 30): delta 0.05 at 1e4 gave at most 2.4% off, delta 3.2 at 1e6 233%.
MAX_FLOAT32_DELTA = 0.1
# The kd-tree's squared distances are float32 (largest 3.4e38): a box wider than this would have
# them overflow to inf between a cell centre and the particles, and searches find nothing.
MAX_FLOAT32_SPAN = 1e18
# Mitsuba offsets rays leaving a surface by RayEpsilon (1 + max |p|) along the normal.
SURFACE_SKIP_WARN = 0.1
# Tracking steps rays by free paths: where the mean free path at the majorant spans few float32
# steps of the box's coordinates, t + tau / mu rounds back to t and rays stop advancing. Measured
# (1000-particle blob, |coordinate| < 1, pmvolpath, 16x16 at 1 spp): 0.23 s at 17 steps, 0.66 s at
# 5.6, 7 s at 1.8, 43 s at 0.6, and no end at 6e-5 (scale 1e12). Below this many steps: refused.
MIN_FREE_PATH_STEPS = 8.0
# sigma_t reported for thinned-out lookups (0): see get_scattering_coefficients.
_TINY_SIGMA_T = 1e-20


def float32_resolution(lo, hi, k2: float):
    """(M, u, delta) of a world box [lo, hi]: its largest |coordinate| M, the float32 spacing u
    there and delta = sqrt(3) k2 u, the bound on ln of eq. 4's relative error from rounding."""
    M = float(max(np.abs(np.asarray(lo, np.float64)).max(), np.abs(np.asarray(hi, np.float64)).max()))
    u = float(np.spacing(np.float32(M)))
    return M, u, math.sqrt(3.0) * k2 * u


def check_float32(where: str, lo, hi, k2: float) -> None:
    """ValueError naming ``k2`` and the box's magnitude when float32 positions cannot resolve
    eq. 4 there (delta > MAX_FLOAT32_DELTA), or when the box is so large that float32 squared
    distances across it overflow (every search would then find nothing: no gas, silently)."""
    span = float(np.linalg.norm(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
    if not span <= MAX_FLOAT32_SPAN:
        raise ValueError(
            f"{where}: the gas's box, padded by R = ln(1e4)/k2 = {negligible_radius(k2, EPS):.3g} (parameter "
            f"'k2' = {k2:g}; outside R eq. 4 is below 1e-4 of its peak), spans {span:.3g} world "
            f"units, beyond the {MAX_FLOAT32_SPAN:g} whose squared distances float32 holds. Use a "
            f"larger 'k2' (a shorter falloff) or scale the scene down, for instance with 'to_world'"
        )
    M, u, delta = float32_resolution(lo, hi, k2)
    if delta > MAX_FLOAT32_DELTA:
        k2_max = MAX_FLOAT32_DELTA / (math.sqrt(3.0) * u)
        factor = f"{math.exp(delta):.3g}" if delta < 700.0 else "more than 1e304"  # exp overflows
        raise ValueError(
            f"{where}: the gas's box reaches |coordinate| = {M:.6g} (world units), where float32 "
            f"positions (Mitsuba's rays and the particles) are {u:.3g} apart; with parameter "
            f"'k2' = {k2:g} (falloff length 1/k2 = {1.0 / k2:.3g}) eq. 4 can be off by a factor "
            f"up to exp({delta:.3g}) = {factor} there, so this gas cannot be "
            f"rendered where it is. Move it (and the scene) towards the origin, for instance "
            f"with 'to_world', or use 'k2' <= {k2_max:.3g} (delta <= {MAX_FLOAT32_DELTA})"
        )


def check_tracking(where: str, lo, hi, k2: float, scale: float, max_bound: float) -> None:
    """ValueError naming ``scale`` when the mean free path at the gas's majorant,
    1 / (scale * max_bound) world units, spans fewer than ``MIN_FREE_PATH_STEPS`` float32 steps
    at the box's largest |coordinate|: trackers (Mitsuba's volpath, pmvolpath) could not advance
    rays through the gas, and a render would not end."""
    sigma_max = scale * max_bound
    if sigma_max <= 0.0:
        return
    M, u, _ = float32_resolution(lo, hi, k2)
    steps = 1.0 / (sigma_max * u)
    if not steps >= MIN_FREE_PATH_STEPS:
        pad = negligible_radius(k2, EPS)
        if pad > 0.5 * M:  # the box is mostly eq. 4's falloff: k2, not the scale, is what to change
            raise ValueError(
                f"{where}: parameter 'k2' = {k2:g} pads the gas's box by R = ln(1e4)/k2 = {pad:.3g} world "
                f"units (outside R eq. 4 is below 1e-4 of its peak), to |coordinate| up to {M:.6g}, where "
                f"float32 steps of {u:.3g} leave the mean free path at 'scale' = {scale:g} ({1.0 / sigma_max:.3g}) "
                f"only {steps:.3g} steps, below the {MIN_FREE_PATH_STEPS:g} in which tracking can advance rays "
                "(a render would not end). Use a larger 'k2' (a shorter falloff), or a smaller 'scale'"
            )
        raise ValueError(
            f"{where}: parameter 'scale' = {scale:g} gives the gas a majorant sigma_t of "
            f"{sigma_max:.3g} (inverse world units), a mean free path of {1.0 / sigma_max:.3g} world "
            f"units: {steps:.3g} float32 steps at the box's |coordinate| up to {M:.6g} (spacing "
            f"{u:.3g}), below the {MIN_FREE_PATH_STEPS:g} in which tracking can still advance rays "
            f"through the gas (a render would not end). Use 'scale' <= "
            f"{1.0 / (MIN_FREE_PATH_STEPS * u * max_bound):.3g}, or move the gas towards the origin "
            f"(for instance with 'to_world')"
        )


def surface_skip(lo, hi, k2: float, sigma_max: float):
    """(offset, skip) for a world box [lo, hi]: Mitsuba's offset of rays leaving a surface at
    the box's largest coordinate, world units, and that offset in units of the shorter of the
    falloff length 1/k2 and the mean free path 1/sigma_max."""
    M, _, _ = float32_resolution(lo, hi, k2)
    offset = float(mi.math.RayEpsilon) * (1.0 + M)
    return offset, offset * max(k2, sigma_max)


def _to_world(points: np.ndarray, m, where: str) -> np.ndarray:
    """(N, 3) float32 ``points`` moved by the affine (4, 4) matrix ``m`` (None: as they are),
    in float64; ValueError naming 'to_world' when one lands beyond float32's range."""
    if m is None:
        return points
    p = points.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    with np.errstate(over="ignore"):  # beyond float32: inf, reported below
        world = p.astype(np.float32)
    if not _sum_is_finite(world):
        bad = int(np.flatnonzero(~np.isfinite(world).all(1))[0])
        raise ValueError(
            f"{where}: parameter 'to_world' takes particle {bad} {tuple(float(v) for v in points[bad])} "
            f"to {tuple(float(v) for v in world[bad])}, beyond float32's range"
        )
    return world


@per_variant
def medium_class():
    """The ``particlemap`` Medium class for the current variant (made once per variant)."""

    class ParticleMapMedium(mi.Medium):
        __doc__ = _DOC

        def __init__(self, props):
            mi.Medium.__init__(self, props)
            p = read_parameters(props)
            self.m_is_homogeneous = False
            self.m_has_spectral_extinction = False
            self.source = p["source"]
            self.lookup = p["lookup"]
            self._where = f"{p['where']} ({p['source']})"
            self._settings = {k: p[k] for k in ("neighbors", "k2", "w1", "resolution", "candidates", "tree")}
            self._positions = None  # the traversed tensor, made when first read (``positions``)
            self._to_world = p["to_world"]
            self._scale_ok = p["scale"]  # the last valid values, restored after a bad update
            # Traversed, so an Int32 that params write into in place (a Python int would not be).
            self._candidates = mi.Int32(candidates_param(p["candidates"]))
            self._build(p["positions"], p["source"])
            self.scale = mi.Float(p["scale"])
            # RGB in every variant, as Mitsuba's <rgb> albedo is: ``albedo_at`` turns it into the
            # variant's spectrum (an averaged grey in spectral variants, once, lost the colour).
            self.albedo = mi.Color3f(*p["albedo"])
            self._albedo_ok = list(p["albedo"])
            self.parameters_changed()

        def _build(self, positions, source):
            """The particle map, bound grid and tables of ``positions`` ((N, 3) float32, the
            particles' own coordinates), replacing the current ones only once all are built.
            ``positions`` is the medium's from here on: callers pass ``validate_positions``'s
            fresh copy, kept as it is (a second copy cost 5 ms per rebuild at 1M)."""
            st = self._settings
            # An empty gas is built on a stand-in particle (the structures need one) that
            # sigma_scale = 0 and the masked counts keep out of every result.
            empty = len(positions) == 0
            world = _STAND_IN if empty else _to_world(positions, self._to_world, self._where)
            # Before any build: the padded box, in float64, and whether float32 resolves it.
            pad = negligible_radius(st["k2"], EPS)
            lo, hi = column_bounds(world)
            check_float32(self._where, lo - pad, hi + pad, st["k2"])
            pmap = ParticleMap(world, source=source, layout=st["tree"])
            density = ParticleDensity(
                pmap,
                neighbors=st["neighbors"],
                k2=st["k2"],
                w1=st["w1"],
                resolution=st["resolution"],
                eps=EPS,
                search=_SEARCH[self.lookup],
                candidates=st["candidates"],
            )
            # Against the scale this update brings, if it is a valid one (it is checked after).
            scale = self._scale_value()
            check_tracking(
                self._where,
                density.bbox.min,
                density.bbox.max,
                st["k2"],
                self._scale_ok if scale is None else scale,
                density.max_bound,
            )
            self.particle_map, self.density = pmap, density
            self.n_particles = 0 if empty else pmap.n
            self._gas = dr.opaque(mi.Float, 0.0 if empty else 1.0)  # opaque: no new kernel for an empty gas
            self._has_gas = dr.opaque(mi.Bool, not empty)
            # The host copy the traversed tensor is made from (``positions``) and restored from
            # after a bad update: a numpy array, not a view of the device tensor (on LLVM, that
            # would keep a device array alive).
            self._built = positions
            self.bbox = density.bbox
            # At each rebuild, not at first use: integrators read it while tracing, where a kNN
            # cannot be evaluated.
            self.default_radius = pmap.spacing()
            self._lo = opaque3(mi.Point3f, self.bbox.min)  # opaque: see geometry.opaque3
            self._hi = opaque3(mi.Point3f, self.bbox.max)

        # -- the interface for integrators ---------------------------------------------------

        @property
        def bound_grid(self):
            """The ``BoundGrid`` of eq. 4 (local majorants of rho, world units)."""
            return self.density.grid

        @property
        def to_world(self):
            """The (4, 4) float64 numpy matrix from the particles' own coordinates to the world's
            (the parameter ``to_world``), or None where they are the world's."""
            return None if self._to_world is None else self._to_world.copy()

        @property
        def nbytes(self) -> int:
            """Device bytes held by the medium: tree, bound grid, candidate tables and the
            traversed ``positions`` (``positions_nbytes``). Dr.Jit's own count of live variables
            agrees (tests/test_medium.py)."""
            return self.particle_map.nbytes + self.density.nbytes + self.positions_nbytes

        @property
        def positions(self):
            """The (N, 3) ``mi.TensorXf`` that ``mi.traverse`` exposes, in the particles' own
            coordinates. Made at the first read (``traverse`` reads it): a scene that is only
            rendered keeps no second copy of the points on the device. mi.traverse's params
            write into this object in place, so once made it is never replaced."""
            if self._positions is None:
                self._positions = mi.TensorXf(self._built)
            return self._positions

        @property
        def positions_nbytes(self) -> int:
            """Device bytes of the ``positions`` tensor (12 per particle once ``mi.traverse``
            has exposed it, else 0)."""
            return 0 if self._positions is None else 4 * dr.width(self._positions.array)

        def sigma_t(self, p, active=True, thinned=False, sample=None):
            """Extinction at world points ``p`` (``mi.Float``, inverse world units).

            With ``thinned`` an unbiased estimate for trackers, never above ``majorant``: in
            lookup mode ``thinned`` it searches with probability U / max (deciding with
            ``sample``, an ``mi.Float`` in [0, 1) from the caller's sampler; None: a hash of
            ``p``); in the reference modes it is the exact value.
            """
            if thinned and self.lookup == "thinned":
                rho = self.density.eval_thinned(p, active, sample)
            else:
                rho = self.density.eval(p, active)
            return self.sigma_scale * rho

        @property
        def majorant(self):
            """Global majorant of ``sigma_t`` (opaque ``mi.Float``): scale * the largest bound."""
            return self._majorant

        def count_in_cylinder(self, ray, t_min, t_max, radius=None, active=True):
            """Particles within ``radius`` (world units; None: ``default_radius``) of ``ray``'s
            axis with ray parameter in [t_min, t_max] (``mi.UInt32``): the paper's range search.
            ``ray.d`` must be unit length."""
            r = self.default_radius if radius is None else radius
            count = self.particle_map.count_in_cylinder(ray.o, ray.d, t_min, t_max, r, active)
            return dr.select(self._has_gas, count, 0)  # (an empty gas's stand-in is no particle)

        def ray_interval(self, ray):
            """(hit, t_near, t_far) of the line of ``ray`` through the medium's box, unclipped,
            as Mitsuba's ``BoundingBox3f.ray_intersect`` returns it (callers clip to the ray)."""
            tn, tf = ray_box(ray.o, ray.d, self._lo, self._hi)
            return tn <= tf, tn, tf

        # -- Mitsuba's Medium interface ------------------------------------------------------

        # Majorant: the grid's largest upper bound of eq. 4, times scale. Opaque, so changing
        # scale through mi.traverse does not recompile kernels.
        def parameters_changed(self, keys=None):
            moved = bool(keys) and "positions" in keys  # new particles (the paper's time-step loop)
            tables = bool(keys) and "candidates" in keys  # tables made or dropped: same particles
            if moved or tables:
                settings = dict(self._settings)
                try:
                    if tables:
                        self._settings["candidates"] = self._candidates_value()
                    if moved:
                        where = f"{self._where}: parameter 'positions'"
                        fresh = validate_positions(np.asarray(self.positions), source=where, allow_empty=True)
                        self._build(fresh, "positions")
                    else:
                        self._build(self._built, "positions")  # (validated when they came)
                except Exception:  # any failure, not only the checks': a bad update loses nothing
                    self._settings = settings
                    if moved:
                        mi.set_property(self.positions, mi.TensorXf(self._built))
                    mi.set_property(self._candidates, mi.Int32(candidates_param(settings["candidates"])))
                    self._restore_scale_albedo()  # (an update may bring them too)
                    raise
            self._check_scale_albedo()
            # Opaque, as max_bound: literals would make these products new width-1 kernels every frame.
            self.sigma_scale = self.scale * self._gas
            self._majorant = self.sigma_scale * dr.opaque(mi.Float, self.density.max_bound)
            dr.make_opaque(self.scale, self.sigma_scale, self._majorant, self.albedo)
            self._albedo_model = _albedo_model(self._albedo_ok)
            self._warn_surface_offset()

        def _candidates_value(self):
            # The traversed 'candidates' as the density's setting (None: the default), or raise.
            v = np.asarray(self._candidates).ravel()
            nb = self._settings["neighbors"]
            if v.size != 1 or not candidates_ok(int(v[0]), nb):
                raise ValueError(
                    f"{self._where}: parameter 'candidates' = {v.tolist()!r} {candidates_rule(nb)}; "
                    "the previous value is kept"
                )
            return candidates_setting(int(v[0]))

        def _check_scale_albedo(self):
            # mi.traverse writes into self.scale and self.albedo in place, so they are checked
            # here, and never rebound (params would go on writing into the old objects). A bad
            # value restores both as they were: the update loses nothing.
            scale = self._scale_value()
            albedo = np.asarray(self.albedo, np.float64).ravel()
            try:
                if scale is None:
                    raise ValueError(
                        f"{self._where}: parameter 'scale' = "
                        f"{np.asarray(self.scale, np.float64).ravel().tolist()!r} must be one finite value >= 0"
                    )
                if albedo.size != len(self._albedo_ok) or not np.all((albedo >= 0.0) & (albedo <= 1.0)):
                    raise ValueError(
                        f"{self._where}: parameter 'albedo' = {albedo.tolist()!r} must be "
                        f"{len(self._albedo_ok)} values in [0, 1]"
                    )
                d = self.density
                check_tracking(self._where, d.bbox.min, d.bbox.max, d.k2, scale, d.max_bound)
            except ValueError as e:
                self._restore_scale_albedo()
                raise ValueError(f"{e}; the previous 'scale' and 'albedo' are kept") from None
            self._scale_ok, self._albedo_ok = scale, albedo.tolist()

        def _scale_value(self):
            # The current scale as a float, or None unless it is one finite value >= 0 (before
            # __init__ sets it: the value read from the properties).
            v = np.asarray(getattr(self, "scale", self._scale_ok), np.float64).ravel()
            return float(v[0]) if v.size == 1 and np.isfinite(v[0]) and v[0] >= 0.0 else None

        def _restore_scale_albedo(self):
            mi.set_property(self.scale, mi.Float(self._scale_ok))
            mi.set_property(self.albedo, type(self.albedo)(*self._albedo_ok))

        def _warn_surface_offset(self):
            # Mitsuba moves rays leaving a surface by RayEpsilon (1 + |p|): a surface cutting
            # the gas skips that layer, whose optical depth the shadow rays from below it still
            # see (measured, tests/test_stability.py: a slab at scale 1e4 cut by its null cube's
            # face came out at 0.59 of the closed form, Mitsuba's homogeneous medium at 0.43).
            # Warn when the offset is a tenth of a falloff length or of a mean free path.
            if not self.n_particles:  # (no gas for a surface to cut)
                return
            k2 = self.density.k2
            sigma_max = float(np.asarray(self._majorant).ravel()[0])
            lo, hi = self.bbox.min, self.bbox.max
            offset, skip = surface_skip(lo, hi, k2, sigma_max)
            if skip > SURFACE_SKIP_WARN:
                M, _, _ = float32_resolution(lo, hi, k2)
                box = f"[{', '.join(f'{v:.4g}' for v in lo)}] - [{', '.join(f'{v:.4g}' for v in hi)}]"
                warnings.warn(
                    f"{self._where}: Mitsuba moves rays leaving a surface by {offset:.3g} world "
                    f"units at this gas's |coordinate| up to {M:.6g}: {skip:.3g} times the "
                    f"shorter of the falloff length 1/k2 (parameter 'k2' = {k2:g}) and the mean "
                    f"free path at the majorant (parameter 'scale' = "
                    f"{float(np.asarray(self.scale).ravel()[0]):g}). A surface that cuts the gas, "
                    f"its null shape included, skips a layer that thick and the image can be "
                    f"wrong (too dark, for a thick gas). Enclose the medium's whole box {box} in "
                    f"its null shape (outside it eq. 4 is below 1e-4 of its peak) and keep other "
                    f"surfaces out of the gas, or move the gas towards the origin (a smaller "
                    f"|coordinate|), for instance with 'to_world'",
                    UserWarning,
                    stacklevel=2,
                )

        def traverse(self, callback):
            mi.Medium.traverse(self, callback)  # (the phase function, as Mitsuba's own media expose it)
            callback.put("scale", self.scale, mi.ParamFlags.NonDifferentiable)
            callback.put("albedo", self.albedo, mi.ParamFlags.NonDifferentiable)
            # (N, 3) in the particles' own coordinates (to_world applies); N may change.
            callback.put("positions", self.positions, mi.ParamFlags.NonDifferentiable)
            callback.put("candidates", self._candidates, mi.ParamFlags.NonDifferentiable)

        @gc_paused  # called while Mitsuba traces a kernel: see pm_medium._trace
        def get_majorant(self, mei, active=True):
            return mi.UnpolarizedSpectrum(self._majorant)

        @gc_paused  # called while Mitsuba traces a kernel: see pm_medium._trace
        def get_scattering_coefficients(self, mei, active=True):
            # Tracking needs only an unbiased sigma_t below the majorant. Mitsuba passes no
            # sampler here, so thinning decides by the hash of the (random) position.
            sigma_t = mi.UnpolarizedSpectrum(self.sigma_t(mei.p, active, thinned=True))
            sigma_n = mi.UnpolarizedSpectrum(self._majorant) - sigma_t
            # volpath takes a real collision when its sample >= sigma_n / majorant and weights
            # it by sigma_s / sigma_t: where thinning gives sigma_t = 0 that ratio is 1, and
            # Mitsuba 3.9's stratified and multijitter samplers can return exactly 1.0, so
            # 0 / 0 = NaN. A tiny sigma_t there (sigma_n unchanged: the same decisions) makes
            # that weight the albedo.
            sigma_t = dr.select(sigma_t > 0.0, sigma_t, _TINY_SIGMA_T)
            sigma_s = self.albedo_at(mei.wavelengths) * sigma_t
            return sigma_s, sigma_n, sigma_t

        def albedo_at(self, wavelengths):
            """The single-scattering albedo (``mi.UnpolarizedSpectrum``) at ``wavelengths``
            (nm; ignored in RGB and mono variants), as Mitsuba's ``srgb`` texture, which an
            ``<rgb>`` albedo of its own media becomes, evaluates ``albedo``: the RGB value
            itself, its spectral upsampling, or its luminance."""
            if _is_rgb():
                return mi.UnpolarizedSpectrum(self.albedo)
            if mi.is_spectral:
                return mi.srgb_model_eval(self._albedo_model, wavelengths)
            return mi.UnpolarizedSpectrum(self._albedo_model)

        @gc_paused  # called while Mitsuba traces a kernel: see pm_medium._trace
        def intersect_aabb(self, ray):
            return self.ray_interval(ray)

        def to_string(self):
            d = self.density
            return (
                f"ParticleMapMedium[\n  source = {self.source},\n  particles = {self.n_particles},\n"
                f"  neighbors = {d.neighbors}, k2 = {d.k2}, w1 = {d.w1},\n"
                f"  scale = {self.scale[0]}, majorant = {self._majorant[0]},\n"
                f"  lookup = {self.lookup}, tree = {self.particle_map.layout}, bbox = {self.bbox},\n"
                f"  grid = {tuple(int(v) for v in d.res)}\n]"
            )

    return ParticleMapMedium


def _is_rgb():
    return "rgb" in mi.variant()


def _albedo_model(rgb):
    """What ``albedo_at`` evaluates for the RGB albedo ``rgb`` (3 floats in [0, 1]): in
    spectral variants the coefficients of Mitsuba's sRGB spectral upsampling, in mono ones the
    luminance, opaque (a new albedo is no new kernel); None in RGB variants."""
    if _is_rgb():
        return None
    rgb = mi.ScalarColor3f(*rgb)
    model = mi.Color3f(mi.srgb_model_fetch(rgb)) if mi.is_spectral else mi.Float(mi.luminance(rgb))
    dr.make_opaque(model)
    return model
