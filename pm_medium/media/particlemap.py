"""The ``particlemap`` medium plugin: eq. 4 density from a particle map, inside any Mitsuba scene."""
from __future__ import annotations

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from .._params import Params
from ..density import EPS, MAX_CANDIDATES, ParticleDensity, default_candidates, default_resolution
from ..particlemap import MAX_K, ParticleMap, ray_box
from ..particles import load_particles, validate_positions

_DOC = r"""
Particle map medium (:monosp:`particlemap`)
-------------------------------------------

.. list-table::
   :header-rows: 1

 * - Parameter
   - Type
   - Description
   - Default
 * - filename
   - |string|
   - Particle file (.npy, .npz with ``positions``, .ply, .csv), resolved like Mitsuba's own file
     names (relative to the scene file). Exactly one of ``filename`` and ``positions``.
   -
 * - positions
   - tensor (N, 3)
   - Particle positions from Python (``mi.TensorXf``; ``pm_medium.load_dict`` also takes numpy).
   -
 * - to_world
   - |transform|
   - Particle coordinates to world space (applied once, before the kd-tree is built).
   - identity
 * - neighbors
   - |int|
   - N of eq. 4: d_farthest is the distance to the N-th nearest particle (1..64).
   - 8
 * - k2
   - |float|
   - Falloff of eq. 4, in inverse world units (> 0).
   - 30
 * - w1
   - |float|
   - Weight of the nearest-particle term of eq. 4, in [0, 1]; w2 = 1 - w1.
   - 0.5
 * - scale
   - |float|
   - Extinction: sigma_t = scale * rho, rho in [0, 1] from eq. 4 (>= 0). |exposed|
   - 1
 * - albedo
   - |float| or |spectrum|
   - Single-scattering albedo in [0, 1]: sigma_s = albedo * sigma_t. |exposed|
   - 0.75
 * - majorant_resolution
   - |int|
   - Cells along the longest axis of the upper-bound grid (1..512): about 3.5 N^(1/3), 32..128.
   -
 * - candidates
   - |int|
   - Particles kept per busy grid cell for fast lookups without a tree walk: 0 (none, least
     memory) or neighbors..63. Memory is about 4 bytes times this per busy cell (spiral, 20k
     particles: 27 MB at 48; smoke plume, 100k: 51 MB); results are identical.
   - 48 (at least neighbors)
 * - (Nested plugin)
   - |phase|
   - Phase function (``isotropic``, ``hg``, ``rayleigh``, ...).
   - isotropic

The density at a point x is the paper's eq. 4,
rho(x) = w1 exp(-k2 d_nearest(x)) + w2 exp(-k2 d_farthest(x)), from an N-nearest-neighbour search
of the particle map. The medium's box is the particles' bounds padded by R = ln(1e4)/k2, where eq. 4
falls below 1e-4 of its peak; the density neglected outside it and by the bounded searches is below
1e-4 * scale in sigma_t, everywhere. Lookups in cells of a coarse upper-bound grid where the bound
itself is negligible cost one gather; the grid's largest bound times ``scale`` is the majorant
(never below the true sigma_t). Under Mitsuba's trackers (volpath, volpathmis, prbvolpath) a lookup
in a cell with bound U searches only with probability U / max and returns sigma_t scaled up by
the inverse: an unbiased sigma_t that is delta tracking against the grid's local bounds, so most
tentative collisions cost one gather and a hash. The lookups that do search use the busy cells'
candidate tables (``candidates``) and need the tree only when the table cannot certify the answer:
inside a renderer's SIMD packets every lane waits for the slowest search, so short, uniform
searches decide the speed.

.. code-block:: xml

    <medium type="particlemap" id="gas">
        <string name="filename" value="spiral.npy"/>
        <float name="scale" value="40"/>
        <rgb name="albedo" value="0.9, 0.9, 0.9"/>
        <phase type="hg"><float name="g" value="0.3"/></phase>
    </medium>
"""


def read_parameters(props) -> dict:
    """Validate a ``particlemap`` Properties object; return plain Python values.

    Every bad value raises ``ValueError`` naming the parameter and the value.
    """
    prm = Params("particlemap", props)
    has_file, has_pos = "filename" in prm, "positions" in prm
    if has_file == has_pos:
        raise ValueError(f"{prm.where}: give exactly one of 'filename' and 'positions' "
                         f"(got {'both' if has_file else 'neither'})")
    out = {}
    if has_file:
        fname = str(props["filename"])
        resolved = Path(str(mi.file_resolver().resolve(fname)))
        out["source"] = str(resolved)
        out["positions"] = load_particles(resolved)
    else:
        pos = props["positions"]
        out["source"] = "positions"
        out["positions"] = validate_positions(np.asarray(pos), source="particlemap 'positions'")

    n = out["positions"].shape[0]
    out["neighbors"] = nb = prm.integer("neighbors", 8)
    if nb < 1 or nb > min(MAX_K, n):
        prm.fail("neighbors", nb, f"must be in [1, {min(MAX_K, n)}] (particle count {n}, max {MAX_K})")
    out["k2"] = prm.positive("k2", 30.0)
    out["w1"] = w1 = prm.number("w1", 0.5)
    if not 0.0 <= w1 <= 1.0:
        prm.fail("w1", w1, "must lie in [0, 1]")
    out["scale"] = prm.positive("scale", 1.0, zero_ok=True)
    alb = props["albedo"] if "albedo" in prm else 0.75
    if isinstance(alb, (int, float)) and not isinstance(alb, bool):
        alb = [float(alb)] * 3
    elif isinstance(alb, mi.Texture) or not hasattr(alb, "__len__"):
        prm.fail("albedo", alb, "must be a float or an RGB value (textures are not supported)")
    alb = [float(a) for a in alb]
    if len(alb) != 3 or not all(0.0 <= a <= 1.0 for a in alb):
        prm.fail("albedo", alb, "must lie in [0, 1]")
    out["albedo"] = alb
    out["resolution"] = res = prm.integer("majorant_resolution", default_resolution(n))
    if res < 1 or res > 512:
        prm.fail("majorant_resolution", res, "must be in [1, 512]")
    out["candidates"] = cand = prm.integer("candidates", default_candidates(nb))
    if not (cand == 0 or nb <= cand <= MAX_CANDIDATES):
        prm.fail("candidates", cand, f"must be 0 or in [neighbors={nb}, {MAX_CANDIDATES}]")
    out["to_world"] = props["to_world"] if "to_world" in prm else None
    # Reference modes for tests and benchmarks (undocumented): the naive and exact lookups.
    out["use_grid"] = prm.flag("use_grid", True)
    out["bounded"] = prm.flag("bounded", True)
    out["thinned"] = prm.flag("thinned", True)
    return out


def _to_world(points: np.ndarray, transform) -> np.ndarray:
    """Apply a Mitsuba (affine) transform to (N, 3) float32 points, in float64."""
    if transform is None:
        return points
    m = np.array(transform.matrix, dtype=np.float64).reshape(4, 4)
    p = points.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return p.astype(np.float32)


_CLASSES: dict[str, type] = {}


def medium_class():
    """The ``particlemap`` Medium class for the current variant (made once per variant)."""
    variant = mi.variant()
    if variant in _CLASSES:
        return _CLASSES[variant]

    class ParticleMapMedium(mi.Medium):
        __doc__ = _DOC

        def __init__(self, props):
            mi.Medium.__init__(self, props)
            p = read_parameters(props)
            self.m_is_homogeneous = False
            self.m_has_spectral_extinction = False
            self.source = p["source"]
            world = _to_world(p["positions"], p["to_world"])
            self.pmap = ParticleMap(world, source=p["source"])
            self.density = ParticleDensity(self.pmap, neighbors=p["neighbors"], k2=p["k2"],
                                           w1=p["w1"], resolution=p["resolution"], eps=EPS,
                                           use_grid=p["use_grid"], bounded=p["bounded"],
                                           candidates=p["candidates"])
            self.bbox = self.density.bbox
            self.spacing = self.pmap.spacing()
            self.thinned = p["thinned"]  # now: integrators read it while tracing
            self._lo = mi.ScalarPoint3f(self.bbox.min)
            self._hi = mi.ScalarPoint3f(self.bbox.max)
            self.scale = mi.Float(p["scale"])
            self.albedo = mi.Color3f(*p["albedo"]) if _is_rgb() else mi.UnpolarizedSpectrum(sum(p["albedo"]) / 3)
            self.parameters_changed()

        # Majorant: the grid's largest upper bound of eq. 4, times scale. Opaque, so changing
        # scale through mi.traverse does not recompile kernels.
        def parameters_changed(self, keys=None):
            self.scale = mi.Float(self.scale)
            self._majorant = self.scale * self.density.max_bound
            dr.make_opaque(self.scale, self._majorant, self.albedo)

        def traverse(self, callback):
            callback.put("scale", self.scale, mi.ParamFlags.NonDifferentiable)
            callback.put("albedo", self.albedo, mi.ParamFlags.NonDifferentiable)

        def get_majorant(self, mei, active=True):
            return mi.UnpolarizedSpectrum(self._majorant)

        def get_scattering_coefficients(self, mei, active=True):
            # Tracking only needs an unbiased sigma_t below the majorant: thin by the grid bound.
            rho = (self.density.eval_thinned(mei.p, active) if self.thinned
                   else self.density.eval(mei.p, active))
            sigma_t = mi.UnpolarizedSpectrum(self.scale * rho)
            sigma_s = self.albedo * sigma_t
            sigma_n = mi.UnpolarizedSpectrum(self._majorant) - sigma_t
            return sigma_s, sigma_n, sigma_t

        def intersect_aabb(self, ray):
            return self.ray_interval(ray)

        def ray_interval(self, ray):
            """(hit, t_near, t_far) of the line of ``ray`` through the medium's box, unclipped,
            as Mitsuba's ``BoundingBox3f.ray_intersect`` returns it (callers clip to the ray)."""
            tn, tf = ray_box(ray.o, ray.d, self._lo, self._hi)
            return tn <= tf, tn, tf

        def to_string(self):
            d = self.density
            return (f"ParticleMapMedium[\n  source = {self.source},\n  particles = {self.pmap.n},\n"
                    f"  neighbors = {d.neighbors}, k2 = {d.k2}, w1 = {d.w1},\n"
                    f"  scale = {self.scale[0]}, majorant = {self._majorant[0]},\n"
                    f"  bbox = {self.bbox},\n  grid = {tuple(int(v) for v in d.res)}\n]")

    _CLASSES[variant] = ParticleMapMedium
    return ParticleMapMedium


def _is_rgb():
    return "rgb" in mi.variant()
