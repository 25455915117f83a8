"""The ``lowalbedo`` integrator: the paper's low-albedo brightness integral (eq. 1-4) in Mitsuba."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .._params import Params
from .._variant import per_variant
from ..equations import logistic
from ..media import scene_media
from .tracking import (
    GridVolumeTracked,
    ParticleMapTracked,
    channel_mean,
    majorant_depth,
    march_majorant,
    render_with_hardware_gathers,
    trace_once,
    transmittance,
)

_DOC = r"""
.. _integrator-lowalbedo:

Low-albedo particle-map integrator (:monosp:`lowalbedo`)
--------------------------------------------------------

.. pluginparameters::

 * - attenuation
   - |string|
   - ``sigmoid``: the paper's attenuation, exp(-tau f(count)), with the particle count of a
     cylindrical range search mapped through eq. 3. ``beer``: exp(-integral of sigma_t), by
     marching the medium's density along eye rays at points placed by the medium's local
     majorants and ratio tracking through them (``pmvolpath``'s tracker) along shadow rays: a
     physically consistent single-scattering renderer (Default: ``sigmoid``).

 * - k1
   - |float|
   - Slope of eq. 3's logistic function, f(x) = 2 / (1 + exp(-k1 x)) - 1, > 0. The paper: small
     for many particles, large for few (Default: 0.1).

 * - radius
   - |float|
   - Cylinder radius of the range search, world units, > 0 (Default: for each medium, its
     particles' median nearest-neighbour distance, the medium's ``default_radius``).

 * - tau
   - |float|
   - tau of eq. 1 and 2, >= 0: attenuation exp(-tau f(count)), so never more than
     1 - exp(-tau) (Default: 1).

 * - steps
   - |int|
   - March points per ray segment inside a medium, 1..65536, jittered per sample; in beer mode
     the most there are (Default: 64).

 * - step_size
   - |float|
   - If > 0, march points this far apart instead (world units); ``steps`` then caps nothing,
     but a render whose media would take more than 65536 points across raises (Default: 0).

 * - step_depth
   - |float|
   - Beer mode: one march point per this much of the majorant's optical depth along the
     segment, at most ``steps`` (at least one); 0: always ``steps`` points. Thin parts of the
     gas then take few points, thick ones up to ``steps`` (Default: 0.25).

 * - shadow_rays
   - |int|
   - Shadow rays per ray segment inside a medium. -1: one at every march point, as the paper's
     step 4b does. n >= 1: n march points chosen per segment by weighted reservoir sampling, with
     probability proportional to their weight T_eye sigma_s dt, each carrying the whole segment's
     weight: the same sum in expectation, at n shadow rays instead of ``steps`` (Default: -1 in
     sigmoid mode, 1 in beer mode).

 * - max_segments
   - |int|
   - Null (medium boundary) surfaces an eye ray may cross, >= 1 (Default: 8).

 * - hide_emitters
   - |bool|
   - Hide directly visible emitters (Default: false).

Each eye ray is followed through the scene across null-BSDF surfaces (medium boundaries). Inside a
``particlemap`` medium it is marched: in sigmoid mode at evenly spaced points, in beer mode at
points stratified in the optical depth of the medium's majorant grid (none in empty cells, more
where the bound of sigma_t is high; each point's step is its stratum's depth over the majorant
there, so the sum of sigma_t times the steps is unbiased for the optical depth). At each point
p, as in the paper's step 4, (a) the eye
attenuation from the particles in a cylinder around the ray between the medium's entry and p,
kept as a running sum over each step's slab (beer: exp of the marched optical depth); (b) the
light from an emitter sampled by Mitsuba's
emitter sampling, shadowed by surfaces and attenuated the same way along the path from p to the
light, times the medium's phase function; (c) the density at p from eq. 4 as sigma_s =
albedo * scale * rho. Their product times the step length is summed along the ray (with
``shadow_rays`` n >= 1, (b) is evaluated at n points drawn from the others' products). Opaque
surfaces are shaded with direct illumination (emitter and BSDF sampling with MIS, like Mitsuba's
``direct``), attenuated by the gas towards the light and towards the eye. In beer mode
Mitsuba's ``heterogeneous`` media over a one-channel, axis-aligned ``gridvolume`` are rendered
the same way (marched, their shadow rays ratio-tracked through their voxels' majorants), so the
paper's texture-based competitor can be compared under the same integrator; other media along a
ray are crossed without attenuation.

Reading of eq. 1: the paper says of the attenuation integral "This term is evaluated from the
particle map by performing a cylindrical range search on it ... This number is transformed into a
value usable in the equation (1) by using [eq. 3]", and step 4a: "Use the obtained value in place
of the integral in the first term of the brightness equation." So the count, through eq. 3,
replaces the optical-depth integral: the factor is exp(-tau f(count)). With several media along a
ray, each medium's factor multiplies.

The integrator reaches each medium only through the tracker's view of it
(``tracking.TrackedMedium``: ``ray_interval``, ``sigma_t``, ``albedo``, the majorant grid) and,
for the sigmoid mode, the particlemap medium's ``count_in_cylinder`` and ``default_radius``.

.. tabs::

    .. code-tab:: xml
        :name: lst-lowalbedo

        <integrator type="lowalbedo">
            <string name="attenuation" value="sigmoid"/>
            <float name="k1" value="0.1"/>
            <integer name="steps" value="64"/>
        </integrator>

    .. code-tab:: python

        'integrator': {
            'type': 'lowalbedo',
            'attenuation': 'sigmoid',
            'k1': 0.1,
            'steps': 64,
        }
"""

ATTENUATION_MODES = ("sigmoid", "beer")
# Bound-grid cells per majorant cell, per axis: the beer march places its points by these
# majorants, and finer ones than pmvolpath's 8 put fewer points where there is no gas (measured on
# the spiral at scale 8 and 60, 64x64: factor 4 took 0.57x and 0.60x the time of factor 8).
MAJORANT_FACTOR = 4
# March points per ray segment, at most: at this many a 256x256 image at 1 spp already looks the
# density up 4e9 times per segment; past it a render runs for hours, which no image needs.
MAX_STEPS = 1 << 16


def read_parameters(props) -> dict:
    """Validate a ``lowalbedo`` Properties object; every bad value names itself."""
    prm = Params("lowalbedo", props)
    p = {}
    p["attenuation"] = prm.choice("attenuation", "sigmoid", ATTENUATION_MODES)
    p["k1"] = prm.positive("k1", 0.1)
    p["radius"] = prm.positive("radius", None)
    p["tau"] = prm.positive("tau", 1.0, zero_ok=True)
    p["steps"] = steps = prm.integer("steps", 64)
    if not 1 <= steps <= MAX_STEPS:
        prm.fail("steps", steps, f"must be in [1, {MAX_STEPS}]")
    p["step_size"] = prm.positive("step_size", 0.0, zero_ok=True, hint=" (0: use steps)")
    p["step_depth"] = prm.positive("step_depth", 0.25, zero_ok=True, hint=" (0: always steps)")
    p["shadow_rays"] = sr = prm.integer("shadow_rays", -1 if p["attenuation"] == "sigmoid" else 1)
    if sr == 0 or sr < -1:
        prm.fail("shadow_rays", sr, "must be -1 (every march point) or >= 1")
    p["max_segments"] = ms = prm.integer("max_segments", 8)
    if ms < 1:
        prm.fail("max_segments", ms, "must be >= 1")
    p["hide_emitters"] = prm.flag("hide_emitters", False)
    return p


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (beta = 2), 0 where both pdfs vanish."""
    a2, b2 = dr.square(pdf_a), dr.square(pdf_b)
    return dr.select(a2 > 0, a2 / (a2 + b2), 0.0)


def sigmoid_transmittance(count, k1, tau):
    """Eq. 1/2 as read with eq. 3: exp(-tau f(count)), in (exp(-tau), 1]."""
    return dr.exp(-tau * logistic(mi.Float(count), k1))


@per_variant
def integrator_class():
    """The ``lowalbedo`` SamplingIntegrator class for the current variant (made once per variant)."""
    from ..media.particlemap import medium_class

    medium_cls = medium_class()

    class LowAlbedoIntegrator(mi.SamplingIntegrator):
        __doc__ = _DOC

        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)
            p = read_parameters(props)
            self.mode = p["attenuation"]
            self.k1, self.tau, self.radius = p["k1"], p["tau"], p["radius"]
            self.steps, self.step_size = p["steps"], p["step_size"]
            self.max_segments = p["max_segments"]
            self.shadow_rays = p["shadow_rays"]
            self.step_depth = p["step_depth"]
            self.hide_emitters = p["hide_emitters"]

        # -- scene set-up (Python, at trace time) -------------------------------------------

        def media(self, scene):
            """The media this integrator renders, as the tracker sees them (``TrackedMedium``):
            every particlemap medium of the scene (shape interiors and exteriors, sensor media)
            and, in beer mode, every heterogeneous medium over a one-channel axis-aligned grid
            (the paper's texture-based competitor, so that both render the same way)."""
            found = []
            for m in scene_media(scene, getattr(self, "render_sensor", None)):
                if isinstance(m, medium_cls):
                    found.append(ParticleMapTracked(m, MAJORANT_FACTOR))  # majorants built once
                elif self.mode == "beer":
                    tm = GridVolumeTracked.try_make(m, MAJORANT_FACTOR)
                    if tm is not None:
                        found.append(tm)
            if self.step_size > 0:
                # A step far below the gas's size would march for hours: say so before.
                for tm in found:
                    points = tm.diagonal / self.step_size
                    if points > MAX_STEPS:
                        raise ValueError(
                            f"lowalbedo: parameter 'step_size' = {self.step_size:g} gives up to "
                            f"{points:.3g} march points per ray segment through medium "
                            f"{tm.medium.id() or type(tm.medium).__name__!r} (its box's diagonal is "
                            f"{tm.diagonal:.3g}), more than {MAX_STEPS}; use a step_size of at least "
                            f"{tm.diagonal / MAX_STEPS:.3g}, or 'steps'"
                        )
            return found

        def radius_for(self, m) -> float:
            return self.radius if self.radius is not None else max(m.default_radius, 1e-6)

        # -- attenuation along a straight segment inside one medium ------------------------

        def segment_transmittance(self, sampler, tm, ray, t_end, active):
            """Attenuation by medium ``tm`` along ``ray`` over [0, t_end] (Float, per lane)."""
            if self.mode == "sigmoid":
                hit, t0, t1 = tm.ray_interval(ray)
                t0 = dr.maximum(t0, 0.0)
                t1 = dr.minimum(t1, t_end)
                active = active & hit & (t1 > t0)
                m = tm.medium
                count = m.count_in_cylinder(ray, t0, t1, self.radius_for(m), active)
                return dr.select(active, sigmoid_transmittance(count, self.k1, self.tau), 1.0)
            # beer: ratio tracking through the medium's local majorants (pmvolpath's tracker),
            # an unbiased exp(-integral sigma_t) whose lookups run where the gas is.
            return transmittance(tm, ray, t_end, sampler, active)

        @dr.syntax
        def transmit(self, scene, sampler, ray, medium, max_dist, active):
            """Follow ``ray`` through null surfaces up to ``max_dist``; attenuation of every
            particlemap medium crossed. Returns (T, si, blocked): si is the first non-null hit
            (invalid on escape); blocked where that hit lies before ``max_dist``."""
            media = self.media(scene)
            active = mi.Bool(active)
            T = dr.select(active, mi.Float(1.0), 0.0)
            travelled = mi.Float(0.0)
            si = dr.zeros(mi.SurfaceInteraction3f)
            blocked = mi.Bool(False)
            seg = mi.UInt32(0)
            ray = mi.Ray3f(ray)
            medium = mi.MediumPtr(medium)
            while active:
                remaining = max_dist - travelled
                ray.maxt = remaining
                si = scene.ray_intersect(ray, active)
                t_end = dr.minimum(si.t, remaining)
                for tm in media:  # a Python loop over the scene's few media, unrolled at trace time
                    in_m = active & (medium == tm.ptr)
                    T[in_m] = T * self.segment_transmittance(sampler, tm, ray, t_end, in_m)
                bsdf = si.bsdf(ray)
                null = active & si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
                blocked |= active & si.is_valid() & ~null
                crossing = null & si.is_medium_transition()
                medium[crossing] = si.target_medium(ray.d)
                travelled[null] = travelled + si.t
                ray[null] = si.spawn_ray(ray.d)
                seg += 1
                active &= null & (seg < 2 * self.max_segments) & (T > 0.0)
            return T, si, blocked

        # -- light at a point ----------------------------------------------------------------

        def light_in_medium(self, scene, sampler, mei, medium, phase, active):
            """Emitter-sampled light arriving at ``mei`` times the phase function (Spectrum)."""
            ds, em_w = scene.sample_emitter_direction(mei, sampler.next_2d(active), False, active)
            active &= ds.pdf != 0.0
            ray = mei.spawn_ray_to(ds.p)
            T, _, blocked = self.transmit(scene, sampler, ray, medium, ray.maxt, active)
            ctx = mi.PhaseFunctionContext(sampler)
            ph, _ = phase.eval_pdf(ctx, mei, ds.d, active)
            return dr.select(active & ~blocked, em_w * ph * T, 0.0)

        def march(self, scene, sampler, tm, ray, t_end, active):
            """Paper's step 4 along one segment in medium ``tm``. Returns (L, T_exit)."""
            hit, t0, t1 = tm.ray_interval(ray)
            t0 = dr.maximum(t0, 0.0)
            t1 = dr.minimum(t1, t_end)
            active = mi.Bool(active) & hit & (t1 > t0)
            length = dr.select(active, t1 - t0, 0.0)
            if self.step_size > 0:
                n = mi.UInt32(dr.maximum(dr.ceil(length / self.step_size), 1.0))
            else:
                n = dr.full(mi.UInt32, self.steps, dr.width(length))
            xi = sampler.next_1d(active)  # one jitter per segment: stratified march points
            # Reservoirs (shadow_rays >= 1): one seed per segment, a hashed uniform per point.
            seed = mi.UInt32(dr.minimum(sampler.next_1d(active) * 4294967296.0, 4294967295.0))
            if self.mode == "sigmoid":
                L, T_exit, W, res = self.march_sigmoid(scene, sampler, tm, ray, t0, t1, n, xi, seed, active)
            else:
                # As many points as the majorant's optical depth D asks for, at most n.
                D = majorant_depth(tm, ray, t0, t1, active)
                if self.step_depth > 0:
                    n = dr.minimum(n, mi.UInt32(dr.maximum(dr.ceil(D / self.step_depth), 1.0)))
                L, T_exit, W, res = self.march_beer(scene, sampler, tm, ray, t0, t1, n, xi, seed, active, D)
            if self.shadow_rays > 0:
                L += self.reservoir_light(scene, sampler, tm, ray, W, res, active)
            return L, dr.select(active, T_exit, 1.0)

        # The light of the march points: at every point (shadow_rays = -1) or, with n >= 1
        # reservoirs, at n points each picked with probability w_k / W among the segment's points
        # (w_k = mean of f_k = T_eye sigma_s dt): f_j Ls_j W / w_j is unbiased for sum_k f_k Ls_k.

        def interaction(self, tm, ray, t):
            """The medium interaction at ray parameter ``t`` (looking back along ``ray``)."""
            mei = dr.zeros(mi.MediumInteraction3f)
            mei.wi = -ray.d
            mei.sh_frame = mi.Frame3f(mei.wi)
            mei.time = ray.time
            mei.wavelengths = ray.wavelengths
            mei.medium = tm.ptr
            mei.p = ray(t)
            mei.t = t
            return mei

        def empty_reservoirs(self, width):
            """(W, reservoirs): the weights' sum and per reservoir (t, f, w), none for -1."""
            S = max(self.shadow_rays, 0)
            return dr.zeros(mi.Float, width), tuple((mi.Float(0.0), mi.Spectrum(0.0), mi.Float(1.0)) for _ in range(S))

        def light_at(self, scene, sampler, tm, ray, seed, k, t, f, W, res, lit):
            """Point k at ``t`` with factor ``f``: (its light now, or 0 and the reservoirs updated)."""
            if self.shadow_rays < 0:
                mei = self.interaction(tm, ray, t)
                Ls = self.light_in_medium(scene, sampler, mei, tm.ptr, tm.medium.phase_function(), lit)
                return dr.select(lit, f * Ls, 0.0), W, res
            S = len(res)
            w = dr.select(lit, channel_mean(f), 0.0)
            W = W + w
            out = []
            for r, (t_r, f_r, w_r) in enumerate(res):  # unrolled at trace time
                take = lit & (w > 0.0) & (mi.sample_tea_float32(seed, k * S + r) * W < w)
                out.append((dr.select(take, t, t_r), dr.select(take, f, f_r), dr.select(take, w, w_r)))
            return mi.Spectrum(0.0), W, tuple(out)

        def reservoir_light(self, scene, sampler, tm, ray, W, res, active):
            L = mi.Spectrum(0.0)
            lit = mi.Bool(active) & (W > 0.0)
            for t_r, f_r, w_r in res:
                mei = self.interaction(tm, ray, t_r)
                Ls = self.light_in_medium(scene, sampler, mei, tm.ptr, tm.medium.phase_function(), lit)
                L += dr.select(lit, f_r * Ls * (W / (w_r * len(res))), 0.0)
            return L

        @dr.syntax
        def march_sigmoid(self, scene, sampler, tm, ray, t0, t1, n, xi, seed, active):
            """The paper's march: n points evenly spaced over [t0, t1], jittered by ``xi``; the eye
            attenuation from cylinder counts. Returns (L, T_exit, W, reservoirs)."""
            m = tm.medium
            dt = (t1 - t0) / mi.Float(n)
            radius = self.radius_for(m)
            W, res = self.empty_reservoirs(dr.width(dt))
            L = mi.Spectrum(0.0)
            count = mi.UInt32(0)
            t_prev = mi.Float(t0)
            i = mi.UInt32(0)
            while active & (i < n):
                t = t0 + (mi.Float(i) + xi) * dt
                sigma_t = tm.sigma_t(ray(t), active)
                # (a) eye attenuation from the entry to p
                count += m.count_in_cylinder(ray, t_prev, t, radius, active)
                T_eye = sigmoid_transmittance(count, self.k1, self.tau)
                t_prev = t
                # (c) density as sigma_s; (b) the light at p times the phase function
                lit = active & (sigma_t > 0.0)
                f = dr.select(lit, T_eye * tm.albedo(self.interaction(tm, ray, t), lit) * sigma_t * dt, 0.0)
                Lk, W, res = self.light_at(scene, sampler, tm, ray, seed, i, t, f, W, res, lit)
                L += Lk
                i += 1
            count += m.count_in_cylinder(ray, t_prev, t1, radius, active)
            return L, sigmoid_transmittance(count, self.k1, self.tau), W, res

        def march_beer(self, scene, sampler, tm, ray, t0, t1, n, xi, seed, active, D):
            """Beer's march: n points stratified in the majorant's optical depth over [t0, t1]
            (``tracking.march_majorant``: none in empty cells, more where the bound is high); the
            eye attenuation exp(-optical depth) from the points before. Returns (L, T_exit, W,
            reservoirs)."""
            W, res = self.empty_reservoirs(dr.width(t0))

            def visit(sampler, k, t, dt, sigma_t, carry, mask):
                L, depth, W, res = carry
                # (a) optical depth to the point: its strata before, then xi of its own
                T_eye = dr.exp(-(depth + sigma_t * xi * dt))
                depth = dr.select(mask, depth + sigma_t * dt, depth)
                lit = mask & (sigma_t > 0.0)
                f = dr.select(lit, T_eye * tm.albedo(self.interaction(tm, ray, t), lit) * sigma_t * dt, 0.0)
                Lk, W, res = self.light_at(scene, sampler, tm, ray, seed, k, t, f, W, res, lit)
                return L + Lk, depth, W, res

            zero = dr.zeros(mi.Float, dr.width(t0))
            carry = (mi.Spectrum(zero), zero, W, res)
            (L, depth, W, res), _ = march_majorant(tm, ray, t0, t1, n, xi, sampler, active, visit, carry, D)
            return L, dr.exp(-depth), W, res

        # -- surfaces ------------------------------------------------------------------------

        def direct_surface(self, scene, sampler, si, ray, medium, active):
            """Direct illumination at an opaque surface, emitter + BSDF sampling with MIS."""
            ctx = mi.BSDFContext()
            bsdf = si.bsdf(ray)
            active_e = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, em_w = scene.sample_emitter_direction(si, sampler.next_2d(active_e), False, active_e)
            active_e &= ds.pdf != 0.0
            sray = si.spawn_ray_to(ds.p)
            m_e = dr.select(si.is_medium_transition(), si.target_medium(ds.d), medium)
            T_e, _, blocked = self.transmit(scene, sampler, sray, m_e, sray.maxt, active_e)
            wo = si.to_local(ds.d)
            f_e, pdf_b = bsdf.eval_pdf(ctx, si, wo, active_e)
            w_e = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, pdf_b))
            L = dr.select(active_e & ~blocked, em_w * f_e * w_e * T_e, 0.0)

            bs, f_b = bsdf.sample(ctx, si, sampler.next_1d(active), sampler.next_2d(active), active)
            active_b = active & (bs.pdf > 0.0)
            bray = si.spawn_ray(si.to_world(bs.wo))
            m_b = dr.select(si.is_medium_transition(), si.target_medium(bray.d), medium)
            T_b, si_b, _ = self.transmit(scene, sampler, bray, m_b, dr.inf, active_b)
            emitter = si_b.emitter(scene)
            active_b &= emitter != None  # noqa: E711 -- Dr.Jit pointer comparison
            ds_b = mi.DirectionSample3f(scene, si_b, si)
            delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            pdf_e = scene.pdf_emitter_direction(si, ds_b, active_b & ~delta)
            w_b = dr.select(delta, 1.0, mis_weight(bs.pdf, pdf_e))
            L += dr.select(active_b, f_b * emitter.eval(si_b, active_b) * w_b * T_b, 0.0)
            return L

        render = render_with_hardware_gathers  # see pm_medium._gather

        # -- eye rays ------------------------------------------------------------------------

        @trace_once
        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            media = self.media(scene)
            ray = mi.Ray3f(ray)
            active = mi.Bool(active)
            medium = dr.select(active, mi.MediumPtr(medium), dr.zeros(mi.MediumPtr))
            L = mi.Spectrum(0.0)
            T = mi.Float(1.0)
            seg = mi.UInt32(0)
            stopped = mi.Bool(False)  # by a surface that is not a medium boundary
            while active:
                si = scene.ray_intersect(ray, active)
                for tm in media:  # a Python loop over the scene's few media, unrolled at trace time
                    in_m = active & (medium == tm.ptr)
                    Lm, Tm = self.march(scene, sampler, tm, ray, si.t, in_m)
                    L[in_m] = L + T * Lm
                    T[in_m] = T * Tm
                bsdf = si.bsdf(ray)
                null = active & si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
                final = active & ~null
                emitter = si.emitter(scene)
                seen = final & (emitter != None)  # noqa: E711
                if dr.hint(self.hide_emitters, mode="scalar"):
                    seen &= False
                L[seen] = L + T * emitter.eval(si, seen)
                opaque = final & si.is_valid()
                stopped |= opaque
                if opaque:
                    L[opaque] = L + T * self.direct_surface(scene, sampler, si, ray, medium, opaque)
                crossing = null & si.is_medium_transition()
                medium[crossing] = si.target_medium(ray.d)
                ray[null] = si.spawn_ray(ray.d)
                seg += 1
                active &= null & (seg <= self.max_segments) & (T > 0.0)  # crossed seg null surfaces
            # The film's alpha as volpath's: a sample is valid where a surface stopped it or, with
            # the gas's opacity 1 - T as its probability, the gas did (volpath: where a path
            # scattered). Drawn last, so the radiance's samples are as they were.
            valid = stopped | (sampler.next_1d() < 1.0 - T)
            return L, valid, []

        def to_string(self):
            return (
                f"LowAlbedoIntegrator[attenuation = {self.mode}, k1 = {self.k1}, "
                f"tau = {self.tau}, radius = {self.radius or 'auto'}, steps = {self.steps}, "
                f"step_depth = {self.step_depth}, shadow_rays = {self.shadow_rays}]"
            )

    return LowAlbedoIntegrator
