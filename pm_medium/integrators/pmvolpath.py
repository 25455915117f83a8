"""The ``pmvolpath`` integrator: Mitsuba's volumetric path tracer with local-majorant tracking."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .._params import Params
from .._variant import per_variant
from ..media import scene_media
from .tracking import (
    DEFAULT_FACTOR,
    GridVolumeTracked,
    ParticleMapTracked,
    channel_mean,
    render_with_hardware_gathers,
    sample_free_flight,
    trace_once,
    transmittance,
)

_DOC = r"""
.. _integrator-pmvolpath:

Particle-map volumetric path tracer (:monosp:`pmvolpath`)
---------------------------------------------------------

.. pluginparameters::

 * - max_depth
   - |int|
   - Longest path depth in the output image (-1: infinite; 1: only emitters seen directly;
     2: direct illumination, single scattering) (Default: -1).

 * - rr_depth
   - |int|
   - Depth from which Russian roulette may end a path (Default: 5).

 * - hide_emitters
   - |bool|
   - Hide directly visible emitters (Default: false).

 * - majorant_factor
   - |int|
   - Fine cells of a medium's bound grid per cell of the coarse majorant grid the DDA walks,
     per axis, >= 1 (Default: 8).

 * - track_grids
   - |bool|
   - Also track Mitsuba's ``heterogeneous`` media over a one-channel, axis-aligned
     ``gridvolume`` through a majorant grid built from their voxels; false leaves them to
     Mitsuba's own tracking (Default: true).

The same light transport as Mitsuba's ``volpath``: multiple scattering, emitter sampling at medium
and surface interactions combined with BSDF and phase sampling by multiple importance sampling,
any BSDF, any emitter, nested and overlapping media and a sensor inside a medium. What differs is
how it moves through media. Mitsuba 3.9 tracks every medium against one global majorant; in
``particlemap`` media (and grid media, see ``track_grids``) this integrator samples free flights
(delta tracking) and estimates transmittance along shadow rays (ratio tracking) against local
majorants instead: a DDA walk over a coarse grid max-pooled from the medium's bound grid crosses
empty cells in one step, rejects most tentative collisions against the bound grid itself, and
looks the density up only where that bound allows a real collision, for all lanes of a SIMD
packet at the same loop step. Other media (``homogeneous``, spectral or rotated grids) are
tracked as ``volpath`` tracks them.

.. warning::

   This integrator is not supported in variants which track polarization states (like
   Mitsuba's own ``prbvolpath``): loading it in a ``*_polarized`` variant raises an error.
   Mitsuba's ``volpath`` renders ``particlemap`` media in those variants.

.. tabs::

    .. code-tab:: xml
        :name: lst-pmvolpath

        <integrator type="pmvolpath">
            <integer name="max_depth" value="16"/>
        </integrator>

    .. code-tab:: python

        'integrator': {
            'type': 'pmvolpath',
            'max_depth': 16,
        }
"""


def read_parameters(props) -> dict:
    """Validate a ``pmvolpath`` Properties object; every bad value names itself."""
    prm = Params("pmvolpath", props)
    p = {
        "max_depth": prm.integer("max_depth", -1),
        "rr_depth": prm.integer("rr_depth", 5),
        "hide_emitters": prm.flag("hide_emitters", False),
        "majorant_factor": prm.integer("majorant_factor", DEFAULT_FACTOR),
        "track_grids": prm.flag("track_grids", True),
    }
    if p["max_depth"] < -1 or p["max_depth"] == 0:
        prm.fail("max_depth", p["max_depth"], "must be -1 (infinite) or >= 1")
    if p["rr_depth"] < 1:
        prm.fail("rr_depth", p["rr_depth"], "must be >= 1")
    if p["majorant_factor"] < 1:
        prm.fail("majorant_factor", p["majorant_factor"], "must be >= 1")
    return p


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (beta = 2), 0 where it is not finite."""
    a2, b2 = dr.square(pdf_a), dr.square(pdf_b)
    w = a2 / (a2 + b2)
    return dr.select(dr.isfinite(w), w, 0.0)


def index_spectrum(spec, idx):
    """Channel ``idx`` of a spectrum (the tracking channel of spectral extinction)."""
    m = spec[0]
    if mi.is_rgb:
        m[idx == 1] = spec[1]
        m[idx == 2] = spec[2]
    return m


@per_variant
def integrator_class():
    """The ``pmvolpath`` SamplingIntegrator class for the current variant (made once per variant)."""
    from ..media.particlemap import medium_class

    medium_cls = medium_class()

    class PMVolpathIntegrator(mi.SamplingIntegrator):
        __doc__ = _DOC

        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)
            if mi.is_polarized:
                # Its throughput is a spectrum, not a Mueller matrix in a tracked Stokes frame:
                # say so at load, not with a Dr.Jit type error inside the first render.
                raise ValueError(
                    f"pmvolpath: variant {mi.variant()!r} tracks polarization, which pmvolpath "
                    "does not support (as Mitsuba's prbvolpath does not); use integrator "
                    "'volpath' or a variant without '_polarized'"
                )
            p = read_parameters(props)
            self.max_depth = p["max_depth"] if p["max_depth"] >= 0 else 0xFFFFFFFF
            self.rr_depth = p["rr_depth"]
            self.hide_emitters = p["hide_emitters"]
            self.factor = p["majorant_factor"]
            self.track_grids = p["track_grids"]
            # Coherence counter (for benchmarks): set to dr.zeros(mi.UInt32, 2) before a render to
            # count, in the shadow rays' ratio tracking, [lanes in the loop at each of its steps,
            # lanes looking the density up at that step]. (A second counter for free flights made
            # Dr.Jit 1.5 fail with 'variable remains dirty'; bench_render counts those itself.)
            self.stats = None

        # -- scene set-up (Python, at trace time) -------------------------------------------

        def tracked(self, scene):
            """(tracked media, whether media tracked by Mitsuba remain) of ``scene``.

            A particle map's majorant grid is built once per bound grid (``ParticleMapTracked``);
            a grid medium's is rebuilt at every trace, since its voxels may have been updated.
            Nothing is kept between traces: the integrator holds no medium of any scene.
            """
            tracked, other = [], False
            for m in scene_media(scene, getattr(self, "render_sensor", None)):
                if isinstance(m, medium_cls):
                    tracked.append(ParticleMapTracked(m, self.factor))
                    continue
                tm = GridVolumeTracked.try_make(m, self.factor) if self.track_grids else None
                if tm is None:
                    other = True
                else:
                    tracked.append(tm)
            return tracked, other

        render = render_with_hardware_gathers  # see pm_medium._gather

        # -- the path ------------------------------------------------------------------------

        @trace_once
        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            tracked, other = self.tracked(scene)
            ray = mi.Ray3f(ray)
            active = mi.Bool(active)
            depth = mi.UInt32(0)
            L = mi.Spectrum(0.0)
            throughput = mi.Spectrum(1.0)
            eta = mi.Float(1.0)
            si = dr.zeros(mi.SurfaceInteraction3f)
            needs_intersection = mi.Bool(True)
            last_scatter_event = dr.zeros(mi.Interaction3f)
            last_scatter_direction_pdf = mi.Float(1.0)
            medium = dr.select(active, mi.MediumPtr(medium), dr.zeros(mi.MediumPtr))
            valid_ray = mi.Bool(False)
            specular_chain = mi.Bool(True)
            channel = mi.UInt32(0)
            if dr.hint(mi.is_rgb and other, mode="scalar"):
                n_channels = dr.size_v(mi.Spectrum)
                channel = mi.UInt32(dr.minimum(n_channels * sampler.next_1d(active), n_channels - 1))

            while dr.hint(active, label="pmvolpath"):
                active &= dr.any(throughput != 0.0)
                q = dr.minimum(dr.max(throughput) * dr.square(eta), 0.99)
                perform_rr = depth > self.rr_depth
                active &= (sampler.next_1d(active) < q) | ~perform_rr
                throughput[perform_rr] = throughput * dr.rcp(q)
                # As volpath: a path that reached max_depth at a surface ends here (without
                # this, the emitter it hit next was counted: one bounce too many).
                active &= depth < self.max_depth

                active_medium = active & (medium != None)  # noqa: E711 -- Dr.Jit pointer comparison
                active_surface = active & ~active_medium
                # Every lane that needs one intersects here, in a medium or not: volpath's second
                # call site for surface lanes ran for any packet with a mix of both (3-10% of the
                # render time on the benchmarks' scenes), and it would see the same ray.
                intersect = needs_intersection & active
                si[intersect] = scene.ray_intersect(ray, intersect)
                needs_intersection &= ~active

                # -- the medium event: a real collision, a null one, or the medium's exit ------
                mei, weight, scatter, stay, escaped = self.medium_event(
                    scene, sampler, ray, si, medium, channel, tracked, other, active_medium
                )
                throughput[active_medium] = throughput * weight
                depth[scatter] += 1
                last_scatter_event[scatter] = mei
                active &= depth < self.max_depth
                scatter &= active
                phase_ctx = mi.PhaseFunctionContext(sampler)
                phase = mei.medium.phase_function()
                phase[~scatter] = dr.zeros(mi.PhaseFunctionPtr)

                # -- surfaces and emitters hit --------------------------------------------------
                active_surface |= escaped
                count_direct = (active_surface & (depth == 0)) | specular_chain
                emitter = si.emitter(scene)
                active_e = active_surface & (emitter != None)  # noqa: E711
                if dr.hint(self.hide_emitters, mode="scalar"):
                    active_e &= depth != 0
                ds = mi.DirectionSample3f(scene, si, last_scatter_event)
                emitter_pdf = scene.pdf_emitter_direction(last_scatter_event, ds, active_e)
                emitted = emitter.eval(si, active_e)
                contrib = dr.select(
                    count_direct,
                    throughput * emitted,
                    throughput * mis_weight(last_scatter_direction_pdf, emitter_pdf) * emitted,
                )
                L[active_e] = L + contrib

                active_surface &= si.is_valid()
                ctx = mi.BSDFContext()
                bsdf = si.bsdf(ray)

                # -- emitter sampling at the medium or surface vertex ---------------------------
                active_e_surface = (
                    active_surface & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth) & (depth + 1 < self.max_depth)
                )
                sample_emitters = mei.medium.use_emitter_sampling()
                specular_chain &= ~scatter
                specular_chain |= scatter & ~sample_emitters
                active_e_medium = scatter & sample_emitters
                active_e = active_e_surface | active_e_medium
                emitted, ds = self.sample_emitter(
                    mei,
                    si,
                    active_e_medium,
                    active_e_surface,
                    scene,
                    sampler,
                    medium,
                    channel,
                    tracked,
                    other,
                    active_e,
                )
                bsdf_val, bsdf_pdf = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), active_e_surface)
                phase_val, phase_pdf = phase.eval_pdf(phase_ctx, mei, ds.d, active_e_medium)
                nee_weight = dr.select(active_e_surface, bsdf_val, phase_val)
                nee_pdf = dr.select(ds.delta, 0.0, dr.select(active_e_surface, bsdf_pdf, phase_pdf))
                L[active_e] = L + throughput * nee_weight * mis_weight(ds.pdf, nee_pdf) * emitted

                # -- phase sampling -------------------------------------------------------------
                valid_ray |= scatter
                wo, phase_weight, phase_pdf = phase.sample(
                    phase_ctx, mei, sampler.next_1d(scatter), sampler.next_2d(scatter), scatter
                )
                scatter &= phase_pdf > 0.0
                throughput[scatter] = throughput * phase_weight
                ray[scatter] = mei.spawn_ray(wo)
                needs_intersection |= scatter
                last_scatter_direction_pdf[scatter] = phase_pdf

                # -- BSDF sampling --------------------------------------------------------------
                bs, bsdf_weight = bsdf.sample(
                    ctx, si, sampler.next_1d(active_surface), sampler.next_2d(active_surface), active_surface
                )
                active_surface &= bs.pdf > 0.0
                throughput[active_surface] = throughput * bsdf_weight
                eta[active_surface] = eta * bs.eta
                ray[active_surface] = si.spawn_ray(si.to_world(bs.wo))
                needs_intersection |= active_surface
                non_null = active_surface & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
                depth[non_null] += 1
                last_scatter_event[non_null] = si
                last_scatter_direction_pdf[non_null] = bs.pdf
                valid_ray |= non_null
                specular_chain |= non_null & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                specular_chain &= ~(active_surface & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Smooth))
                crossing = active_surface & si.is_medium_transition()
                medium[crossing] = si.target_medium(ray.d)
                active &= active_surface | stay
            return L, valid_ray, []

        def medium_event(self, scene, sampler, ray, si, medium, channel, tracked, other, active):
            """Sample what happens to ``ray`` in its medium before the surface ``si``.

            Returns (mei, weight, scatter, stay, escaped): the interaction of lanes that
            scatter (real collisions), the throughput weight, the lanes that scatter, the lanes
            that stay in the medium (scatter, or a null collision in a Mitsuba-tracked medium,
            whose ray moves to it), and the lanes that reach ``si``. ``ray`` and ``si.t`` are
            updated in place for null collisions.
            """
            mei = dr.zeros(mi.MediumInteraction3f)
            weight = mi.Spectrum(1.0)
            scatter = mi.Bool(False)
            escaped = mi.Bool(False)
            mine = mi.Bool(False)
            for tm in tracked:  # a Python loop over the scene's few media, unrolled at trace time
                in_m = active & (medium == tm.ptr)
                t, hit = sample_free_flight(tm, ray, si.t, sampler, in_m)
                hit &= in_m
                mei_t = dr.zeros(mi.MediumInteraction3f)
                mei_t.t = t
                mei_t.p = ray(t)
                mei_t.wi = -ray.d
                mei_t.sh_frame = mi.Frame3f(mei_t.wi)
                mei_t.time = ray.time
                mei_t.wavelengths = ray.wavelengths
                mei_t.medium = tm.ptr
                mei[hit] = mei_t
                weight[hit] = weight * tm.albedo(mei_t, hit)
                scatter |= hit
                escaped |= in_m & ~hit
                mine |= in_m
            stay = mi.Bool(scatter)
            if other:  # Mitsuba's own tracking for the remaining media, as volpath does
                act = active & ~mine
                m = medium
                mei_m = m.sample_interaction(ray, sampler.next_1d(act), channel, act)
                mei_m.t[act & (si.t < mei_m.t)] = dr.inf
                tr, pdf = m.transmittance_eval_pdf(mei_m, si, act)
                tr_pdf = index_spectrum(pdf, channel)
                weight[act] = weight * dr.select(tr_pdf > 0.0, tr / tr_pdf, 0.0)
                escaped |= act & ~mei_m.is_valid()
                act &= mei_m.is_valid()
                prob = channel_mean(mei_m.sigma_t / mei_m.combined_extinction)
                null = act & (sampler.next_1d(act) >= prob)
                real = act & ~null
                weight[null] = weight * mei_m.sigma_n / (1.0 - prob)
                weight[real] = weight * mei_m.sigma_s / prob
                ray.o[null] = mei_m.p
                si.t[null] = si.t - mei_m.t
                mei[real] = mei_m
                scatter |= real
                stay |= act
            return mei, weight, scatter, stay, escaped

        @dr.syntax
        def sample_emitter(
            self, mei, si, active_medium, active_surface, scene, sampler, medium, channel, tracked, other, active
        ):
            """Emitter sampling from a medium or surface vertex: (emitted * transmittance, ds)."""
            active = mi.Bool(active)
            ref = dr.zeros(mi.Interaction3f)
            ref[active_medium] = mei
            ref[active_surface] = si
            ds, emitter_val = scene.sample_emitter_direction(ref, sampler.next_2d(active), False, active)
            invalid = ds.pdf == 0.0
            emitter_val[invalid] = 0.0
            active &= ~invalid
            medium = dr.select(active, medium, dr.zeros(mi.MediumPtr))
            medium[active_surface & si.is_medium_transition()] = si.target_medium(ds.d)
            ray = ref.spawn_ray_to(ds.p)
            max_dist = mi.Float(ray.maxt)
            total = mi.Float(0.0)
            si = dr.zeros(mi.SurfaceInteraction3f)
            needs_intersection = mi.Bool(True)
            T = mi.Spectrum(1.0)
            while dr.hint(active, label="pmvolpath.shadow"):
                remaining = max_dist - total
                ray.maxt = remaining
                active &= remaining > 0.0
                needs_intersection &= active
                si[needs_intersection] = scene.ray_intersect(ray, needs_intersection)
                needs_intersection &= False
                active_medium = active & (medium != None)  # noqa: E711
                active_surface = active & ~active_medium
                seg = dr.minimum(si.t, remaining)
                mine = mi.Bool(False)
                for tm in tracked:
                    in_m = active_medium & (medium == tm.ptr)
                    # an attribute, not a local: @dr.syntax would make a local array loop state
                    T[in_m] = T * transmittance(tm, ray, seg, sampler, in_m, self.stats)
                    mine |= in_m
                stay = mi.Bool(False)
                step = mi.Float(si.t)
                if dr.hint(other, mode="scalar"):
                    act = active_medium & ~mine
                    mei_m = medium.sample_interaction(ray, sampler.next_1d(act), channel, act)
                    mei_m.t[act & (si.t < mei_m.t)] = dr.inf
                    homog = act & medium.is_homogeneous()
                    mei_m.t[homog] = dr.minimum(remaining, si.t)
                    T[homog] = T * medium.transmittance_eval_pdf(mei_m, si, homog)[0]
                    mei_m.t[homog] = dr.inf
                    escaped = act & ~mei_m.is_valid()
                    stay = act & mei_m.is_valid()
                    ray.o[stay] = mei_m.p
                    si.t[stay] = si.t - mei_m.t
                    T[stay] = T * mei_m.sigma_n / mei_m.combined_extinction
                    step[stay] = mei_m.t
                    active_surface |= escaped
                active_surface |= mine
                active_surface &= si.is_valid() & ~stay
                bsdf = si.bsdf(ray)
                T[active_surface] = T * bsdf.eval_null_transmission(si, active_surface)
                ray[active_surface] = si.spawn_ray(mi.Vector3f(ray.d))
                ray.maxt = remaining
                needs_intersection |= active_surface
                active &= (stay | active_surface) & dr.any(T != 0.0)
                total[active] = total + step
                crossing = active_surface & si.is_medium_transition()
                medium[crossing] = si.target_medium(ray.d)
            return emitter_val * T, ds

        def to_string(self):
            return (
                f"PMVolpathIntegrator[max_depth = {self.max_depth}, rr_depth = {self.rr_depth}, "
                f"majorant_factor = {self.factor}]"
            )

    return PMVolpathIntegrator
