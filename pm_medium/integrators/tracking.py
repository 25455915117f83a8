"""Free-flight sampling and transmittance against local majorants, by a DDA walk over a grid.

Mitsuba 3.9 tracks every medium against one global majorant, so in a clustered gas most tentative
collisions are null. Here a medium is tracked through a coarse ``MajorantGrid`` (pbrt-v4's
majorant grid and DDA iterator): each cell holds a bound of sigma_t over it, empty cells are
crossed in one step, and tentative collisions fall at the cell's rate. A *tracked medium* may
also give a finer bound at the collision point (the particle map's bound grid, a gather): a
collision above it is rejected without a lookup. What survives is a Poisson process at the fine
bound's rate, and only those points look the density up, so:

- delta tracking (free flights) accepts a candidate with probability sigma_t / bound;
- ratio tracking (transmittance) multiplies by 1 - sigma_t / bound at each candidate.

Both are unbiased for any bound >= sigma_t. The loops are written so that each kind of work
runs coherently, for all the lanes of a SIMD packet that need it at the same loop step: the
innermost loop only crosses cells (DDA steps) to every lane's next tentative collision, the loop
around it handles those collisions (samples, fine bounds, cheap rejections) until every lane
stands at a candidate, and the outer loop then looks the density up for all of them at once.
Before that lookup a medium may tighten the bounds at its candidates (``refine``: the particle
map's bounds from the 8 cell centres around the point, eight reads of its grid, too many for
every tentative collision but few beside a kNN search); candidates they settle skip the lookup.
For delta tracking that changes no decision, only which ones need a search (0.57x as many lookups
in tests/test_pmvolpath.py's cloud; the steam cup without tables rendered 1.07x faster).
"""

from __future__ import annotations

import functools
import re
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from .._gather import hardware_gathers
from .._trace import gc_paused
from ..geometry import opaque3

RR_THRESHOLD = 0.1  # ratio tracking: below this transmittance, Russian roulette
ABSORB_BELOW_LOWER = True  # ratio tracking: collisions below the lower bound absorb (see transmittance)
DEFAULT_FACTOR = 8  # fine bound-grid cells per coarse majorant cell, per axis (bench_render)


def channel_mean(spec):
    """The mean over a spectrum's channels, per lane (``mi.Float``), as C++ ``dr::mean`` is.

    Dr.Jit 1.5's Python ``dr.mean`` of a ``Color3f`` multiplies by the array's width and divides
    by three times it, both as literals: every render kernel that called it was compiled anew for
    each image size and sample count (measured: a new lowalbedo kernel at every spp).
    """
    return dr.sum(spec, axis=0) * (1.0 / dr.size_v(spec))


def trace_once(method):
    """Decorator for an integrator's ``sample``: trace its loops with Dr.Jit's ``OptimizeLoops``
    off.

    That flag re-traces a symbolic loop whose state holds a variable the body never changes (a
    ray's time and wavelengths, for one) to bake it in as a constant. For these integrators the
    second trace of the whole path loop, Python running every nested loop again, was 40% of a
    128x128, 1 spp ``lowalbedo`` render (0.052 s against 0.030 s), and the baked constants bought
    nothing at 256x256, 16 spp (0.84 s against 0.80 s; ``pmvolpath`` 0.635 against 0.639 s).
    Images are identical. Scoped to the call: the user's own flags are left alone. Python's
    automatic garbage collection is paused for the trace too (``pm_medium._trace``).
    """

    @functools.wraps(method)
    @gc_paused  # see pm_medium._trace: a collection mid-trace can make Dr.Jit abort
    def sample(*args, **kwargs):
        with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False):
            return method(*args, **kwargs)

    return sample


def render_with_hardware_gathers(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
    """An integrator's ``render`` (assign it in the class: ``render = render_with_hardware_gathers``):
    Mitsuba's ``SamplingIntegrator.render``, whose render kernel compiles here when evaluated,
    with hardware gathers where LLVM would branch per lane on the walks' masks
    (``pm_medium._gather``): the 100k plume under ``pmvolpath`` rendered 1.15-1.22x faster on
    Zen 3, the image the same. (The base render calls back into the override once; the inner
    context finds the feature set and leaves it.)"""
    # A sensor given apart from the scene may sit in a medium no shape of the scene refers to:
    # ``sample`` finds its media through this (``scene_media``'s ``sensor``).
    self.render_sensor = sensor if isinstance(sensor, mi.Sensor) else None
    try:
        with hardware_gathers():
            return mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, develop, evaluate)
    finally:
        self.render_sensor = None


def _pool_max(values: np.ndarray, factor: int) -> np.ndarray:
    """Max over ``factor``^3 blocks of a (z, y, x) array (the last block may be partial)."""
    f = int(factor)
    rz, ry, rx = values.shape
    cz, cy, cx = (-(-r // f) for r in (rz, ry, rx))
    pad = np.zeros((cz * f, cy * f, cx * f), values.dtype)
    pad[:rz, :ry, :rx] = values
    return pad.reshape(cz, f, cy, f, cx, f).max(axis=(1, 3, 5))


def _dilate_max(values: np.ndarray) -> np.ndarray:
    """Max over each voxel's 3^3 neighbourhood (clamped at the border), per axis."""
    out = values
    for ax in range(3):
        lo = np.concatenate([np.take(out, [0], ax), np.take(out, np.arange(out.shape[ax] - 1), ax)], ax)
        hi = np.concatenate([np.take(out, np.arange(1, out.shape[ax]), ax), np.take(out, [-1], ax)], ax)
        out = np.maximum(out, np.maximum(lo, hi))
    return out


class MajorantGrid:
    """Majorants over an axis-aligned world-space grid, for DDA tracking.

    Args:
        lo: (3,) world position of the grid's minimum corner.
        cell: (3,) cell size, world units.
        values: (rz, ry, rx) float32 numpy, a bound per cell; times the tracked medium's
            ``scale`` it bounds sigma_t (inverse world units) everywhere in the cell.
    """

    def __init__(self, lo, cell, values: np.ndarray):
        values = np.ascontiguousarray(values, np.float32)
        self.res = np.array(values.shape[::-1], np.int64)  # x, y, z
        self.cell_np = np.asarray(cell, np.float64)
        # Opaque (kernel parameters): a new grid per frame reuses the compiled kernels.
        self.lo = opaque3(mi.Point3f, lo)
        self.cell = opaque3(mi.Vector3f, self.cell_np)
        self.inv_cell = opaque3(mi.Vector3f, 1.0 / self.cell_np)
        self.res_v = opaque3(mi.Vector3i, self.res)
        self.values_np = values
        self.values = mi.Float(values.ravel())
        dr.eval(self.values)

    @property
    def nbytes(self) -> int:
        """Device bytes of the grid."""
        return 4 * self.values_np.size

    @classmethod
    def from_bound_grid(cls, bound_grid, factor: int):
        """Max-pool a particle map's ``BoundGrid`` by ``factor`` per axis (rho units)."""
        rx, ry, rz = (int(v) for v in bound_grid.res)
        fine = bound_grid.tracking_upper_np.reshape(rz, ry, rx)  # the same with tables and without
        return cls(np.asarray(bound_grid.bbox.min, np.float64), bound_grid.cell * factor, _pool_max(fine, factor))

    @classmethod
    def from_voxels(cls, data: np.ndarray, lo, hi, factor: int):
        """Bounds for a trilinear (or nearest) ``gridvolume`` holding ``data`` ((z, y, x)) over
        the box [lo, hi]: a point's lookup reads the voxels around it, so each voxel's bound is
        the max of its 3^3 neighbourhood, then max-pooled by ``factor``."""
        data = np.asarray(data, np.float32)
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        voxel = (hi - lo) / np.array(data.shape[::-1], np.float64)
        return cls(lo, voxel * factor, _pool_max(_dilate_max(data), factor))

    def cells_of(self, p):
        """Clamped integer cell coordinates (``mi.Vector3i``) of world points ``p``."""
        c = mi.Vector3i(dr.floor((p - self.lo) * self.inv_cell))
        return dr.clip(c, 0, self.res_v - 1)

    def flat(self, c):
        """Flat index (x fastest) of cell coordinates ``c``."""
        return mi.UInt32((c.z * self.res_v.y + c.y) * self.res_v.x + c.x)


class TrackedMedium:
    """What the tracker needs of a medium; subclasses fill in the three lookups.

    Attributes:
        ptr: the medium's ``mi.MediumPtr`` (which lanes are in it).
        grid: its ``MajorantGrid``.
        lo, hi: ``mi.Point3f`` (opaque), the box outside which sigma_t is 0 (world units).
        diagonal: that box's diagonal (a Python float, world units).
    """

    has_fine_bound = False

    def __init__(self, medium, grid: MajorantGrid, lo, hi):
        self.medium = medium
        self.ptr = mi.MediumPtr(medium)
        self.grid = grid
        self.lo, self.hi = opaque3(mi.Point3f, lo), opaque3(mi.Point3f, hi)
        self.diagonal = float(np.linalg.norm([float(b) - float(a) for a, b in zip(lo, hi)]))  # world units

    def scale(self):
        """Factor from grid values to sigma_t (``mi.Float``)."""
        raise NotImplementedError

    def bound(self, p, active):
        """(lower, upper) bounds of sigma_t at ``p``, the upper at most the grid's (only if
        ``has_fine_bound``)."""
        raise NotImplementedError

    # Optional: refine(p, lower, upper, active) -> tighter (lower, upper) of sigma_t at
    # candidates (see the module's docstring). None: every candidate is looked up.
    refine = None

    def sigma_t(self, p, active):
        """sigma_t at world points ``p`` (``mi.Float``), the exact value or an unbiased one."""
        raise NotImplementedError

    def albedo(self, mei, active):
        """Single-scattering albedo at the interaction (``mi.Spectrum``)."""
        raise NotImplementedError

    def ray_interval(self, ray):
        """(hit, t_near, t_far) of the line of ``ray`` through the box, unclipped."""
        from ..geometry import ray_box

        tn, tf = ray_box(ray.o, ray.d, self.lo, self.hi)
        return tn <= tf, tn, tf


# Majorant grids of particle maps, per bound grid and factor. Weak keys: an entry lives as long
# as its bound grid (its medium, until a rebuild replaces it), and nothing here keeps a medium
# alive (integrators that cached the tracked media held every medium they had rendered).
_MAJORANTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _majorants_of(bound_grid, factor: int) -> MajorantGrid:
    """``bound_grid`` max-pooled by ``factor``, built once per bound grid and factor."""
    per_factor = _MAJORANTS.setdefault(bound_grid, {})
    if factor not in per_factor:
        per_factor[factor] = MajorantGrid.from_bound_grid(bound_grid, factor)
    return per_factor[factor]


class ParticleMapTracked(TrackedMedium):
    """A ``particlemap`` medium: the coarse grid is its bound grid max-pooled by ``factor``, the
    fine bounds come from the bound grid's per-cell centre distances at the point itself (at
    candidates, from the 8 cell centres around it: ``refine``), and sigma_t is the medium's
    exact eq. 4 lookup.

    Cheap to make at every trace: the majorant grid is built once per bound grid (and factor)
    and shared, and an integrator keeps no tracked medium beyond its trace."""

    has_fine_bound = True

    def __init__(self, medium, factor: int):
        bg = medium.bound_grid
        super().__init__(medium, _majorants_of(bg, int(factor)), bg.bbox.min, bg.bbox.max)

    # sigma_scale, not scale: it is 0 for an empty gas, whose bound grid is a stand-in's.
    def scale(self):
        return self.medium.sigma_scale

    def bound(self, p, active):
        lo, hi = self.medium.bound_grid.point_bounds(p, active)
        s = self.medium.sigma_scale
        return s * lo, s * hi

    def refine(self, p, lower, upper, active):
        lo, hi = self.medium.bound_grid.stencil_bounds(p, active)
        s = self.medium.sigma_scale
        return dr.maximum(lower, s * lo), dr.minimum(upper, s * hi)

    def sigma_t(self, p, active):
        return self.medium.sigma_t(p, active)

    def albedo(self, mei, active):
        return mi.Spectrum(self.medium.albedo_at(mei.wavelengths))


_GRID_RE = re.compile(
    r"sigma_t = GridVolume\[\s*to_local = Transform\[\s*matrix=\[(?P<m>.*?)\]\],"
    r".*?bbox = BoundingBox3f\[\s*min = \[(?P<lo>[^\]]*)\],\s*max = \[(?P<hi>[^\]]*)\]"
    r".*?dimensions = \[(?P<dim>[^\]]*)\].*?channels = (?P<ch>\d+)",
    re.S,
)


class GridVolumeTracked(TrackedMedium):
    """Mitsuba's ``heterogeneous`` medium over a one-channel ``gridvolume`` placed by an
    axis-aligned ``to_world``: majorants from the voxel data (through ``mi.traverse``), sigma_t
    and the albedo from the medium itself."""

    def __init__(self, medium, data, lo, hi, factor: int):
        super().__init__(medium, MajorantGrid.from_voxels(data, lo, hi, factor), lo, hi)
        self._scale = mi.Float(float(mi.traverse(medium)["scale"]))
        dr.make_opaque(self._scale)

    @classmethod
    def try_make(cls, medium, factor: int):
        """The tracked form of ``medium``, or None where it is not a heterogeneous medium with a
        one-channel, axis-aligned grid (those stay with Mitsuba's own tracking)."""
        if medium.is_homogeneous():  # (has_spectral_extinction() is set for any grid in RGB)
            return None
        params = mi.traverse(medium)
        if "sigma_t.data" not in params or "scale" not in params:
            return None
        # The grid's box and resolution are not exposed to Python: read them off to_string()
        # (printed to 6 digits; the majorant's one-voxel dilation covers that rounding).
        m = _GRID_RE.search(str(medium))
        if m is None or int(m["ch"]) != 1:
            return None
        rows = [float(v) for v in re.findall(r"[-+0-9.eE]+", m["m"])]
        mat = np.array(rows[:16]).reshape(4, 4) if len(rows) >= 16 else None
        if mat is None or np.any(np.abs(mat[:3, :3] - np.diag(np.diag(mat[:3, :3]))) > 1e-6):
            return None  # rotated or sheared: the world-space grid would not follow the voxels
        data = np.asarray(params["sigma_t.data"], np.float32)
        if data.ndim == 4:
            data = data[..., 0]
        dim = [int(v) for v in m["dim"].split(",")]
        if list(data.shape[::-1]) != dim:
            return None
        lo = [float(v) for v in m["lo"].split(",")]
        hi = [float(v) for v in m["hi"].split(",")]
        return cls(medium, data, lo, hi, factor)

    def scale(self):
        return self._scale

    def sigma_t(self, p, active):
        mei = dr.zeros(mi.MediumInteraction3f)
        mei.p = p
        _, _, sigma_t = self.medium.get_scattering_coefficients(mei, active)
        return sigma_t[0]

    def albedo(self, mei, active):
        sigma_s, _, sigma_t = self.medium.get_scattering_coefficients(mei, active)
        return dr.select(sigma_t[0] > 0.0, sigma_s / sigma_t[0], 0.0)


def _interval(tm: TrackedMedium, ray, t_max, active):
    """The ray's parameter range [t0, t1] inside the medium's box, clipped to [0, t_max]."""
    from ..geometry import ray_box

    tn, tf = ray_box(ray.o, ray.d, tm.lo, tm.hi)
    t0 = dr.maximum(tn, 0.0)
    t1 = dr.minimum(tf, t_max)
    return t0, t1, mi.Bool(active) & (t0 < t1)


def _start(tm: TrackedMedium, ray, t0, t1, tau):
    """The DDA's initial state at ``t0`` (Amanatides & Woo): the cell, the ray parameter of its
    next face per axis, the step per axis, and ``tau``, the optical depth to the first point."""
    g = tm.grid
    scale = tm.scale()
    d = ray.d
    zero = dr.zeros(mi.Float, dr.width(t0))
    p0 = ray(t0)
    cell = g.cells_of(p0)
    pos = d >= 0.0
    step = dr.select(pos, mi.Vector3i(1), mi.Vector3i(-1))
    inv = dr.rcp(d)
    flat_d = d == 0.0
    t_delta = dr.select(flat_d, dr.inf, dr.abs(mi.Vector3f(g.cell) * inv))
    boundary = g.lo + (mi.Vector3f(cell) + dr.select(pos, 1.0, 0.0)) * g.cell
    t_next = dr.select(flat_d, dr.inf, (boundary - ray.o) * inv)
    return dict(
        g=g, scale=scale, t1=t1 + zero, t=t0 + zero, tau=tau, cell=cell, step=step, t_delta=t_delta, t_next=t_next
    )


def _exponential(sampler, active):
    """An exponential optical depth (``mi.Float``): the distance to a Poisson process's next point."""
    return -dr.log(1.0 - sampler.next_1d(active))


def _cross(cell, t_next, step, t_delta, cross):
    """Step the lanes of ``cross`` to the next cell along the axis of the nearest face (in place)."""
    ax_x = (t_next.x <= t_next.y) & (t_next.x <= t_next.z)
    ax_y = ~ax_x & (t_next.y <= t_next.z)
    ax_z = ~ax_x & ~ax_y
    for a, m in enumerate((ax_x, ax_y, ax_z)):
        mv = cross & m
        cell[a] = dr.select(mv, cell[a] + step[a], cell[a])
        t_next[a] = dr.select(mv, t_next[a] + t_delta[a], t_next[a])


def _skip(g, scale, t1, step, t_delta, t, tau, cell, t_next, walking):
    """Innermost loop: cross every cell whose majorant optical depth the lane's ``tau`` exceeds.

    Only DDA steps (a gather, a comparison, a face crossing): the collision's work (samples,
    fine bounds, the exponential) is left to the caller, once per tentative collision for all
    the lanes that found one. In one loop, every DDA step of a SIMD packet paid for that work
    whenever any lane had a collision (steam cup: 12.6 DDA steps per sample, 2.3 collisions).

    Returns (t, tau, cell, t_next, mu, coll): ``coll`` the lanes stopped in a cell holding a
    collision (at ``t + tau / mu``, ``mu`` that cell's majorant); the others left [t, t1].
    """

    def cond(t, tau, cell, t_next, mu, coll, walking):
        return walking

    def body(t, tau, cell, t_next, mu, coll, walking):
        mu = scale * dr.gather(mi.Float, g.values, g.flat(cell), walking)
        t_cell = dr.minimum(dr.minimum(dr.minimum(t_next.x, t_next.y), t_next.z), t1)
        need = mu * dr.maximum(t_cell - t, 0.0)
        coll = walking & (mu > 0.0) & (tau < need)
        cross = walking & ~coll
        tau = dr.select(cross, tau - need, tau)
        t = dr.select(cross, t_cell, t)
        _cross(cell, t_next, step, t_delta, cross)
        inside = dr.all((cell >= 0) & (cell < g.res_v))
        walking = cross & inside & (t_cell < t1)
        return t, tau, cell, t_next, mu, coll, walking

    w = dr.width(t)
    out = dr.while_loop(
        (t, tau, cell, t_next, dr.zeros(mi.Float, w), dr.zeros(mi.Bool, w), mi.Bool(walking)),
        cond,
        body,
        labels=("t", "tau", "cell", "t_next", "mu", "coll", "walking"),
        label="pm_medium.dda_skip",
    )
    return out[:6]


def _advance(tm, ray, st, sampler, live, accept_below_lower, stride=None):
    """Walk each live lane to its next candidate, or out of [t0, t1].

    A tentative collision at or above the fine upper bound is null, without a lookup. With
    ``accept_below_lower`` (free flights) one below the fine lower bound is real, without a
    lookup: the lane stops with ``hit``. Every other collision is a *candidate*: the lane stops
    there and the caller looks the density up, so every lane left at the end of this loop needs
    a lookup at the same step. Each step of this loop crosses cells to every lane's next
    tentative collision (``_skip``), then handles those collisions together.

    Returns (t, tau, cell, t_next, cand, hit, u_mu, lb, ub, live): ``u_mu`` is the candidate's
    uniform number times the cell's majorant, ``lb`` and ``ub`` the fine lower and upper bounds
    there (sigma_t units).

    With ``stride`` (``mi.Float`` optical depth per lane) the points are not random: each lane
    stops every ``stride`` of majorant optical depth, every point a candidate, and ``ub`` is the
    cell's majorant there (``march_majorant``).
    """
    g, scale, t1 = st["g"], st["scale"], st["t1"]
    step, t_delta = st["step"], st["t_delta"]
    fine = tm.has_fine_bound and stride is None

    def cond(sampler, t, tau, cell, t_next, cand, hit, u_mu, lb, ub, live):
        return live & ~cand

    def body(sampler, t, tau, cell, t_next, cand, hit, u_mu, lb, ub, live):
        run = live & ~cand
        t, tau, cell, t_next, mu, coll = _skip(g, scale, t1, step, t_delta, t, tau, cell, t_next, run)
        t_c = t + tau / mu
        if stride is not None:  # deterministic points: every one a candidate
            cand = cand | coll
            ub = dr.select(coll, mu, ub)
            fresh = stride
        else:
            u_c = sampler.next_1d(coll) * mu
            if fine:
                lower, upper = tm.bound(ray(t_c), coll)
                upper = dr.minimum(upper, mu)  # float rounding at cell faces must not raise the rate
            else:
                lower, upper = dr.zeros(mi.Float, dr.width(mu)), mu
            real = coll & (u_c < lower) if accept_below_lower else dr.zeros(mi.Bool, dr.width(mu))
            found = coll & ~real & (u_c < upper)
            hit = hit | real  # not in place: loop state must not alias
            cand = cand | found
            live = live & ~real
            u_mu = dr.select(found, u_c, u_mu)
            lb = dr.select(found, lower, lb)
            ub = dr.select(found, upper, ub)
            fresh = _exponential(sampler, coll)
        # The collision consumed the lane's optical depth: a fresh one from it, in the same cell.
        tau = dr.select(coll, fresh, tau)
        t = dr.select(coll, t_c, t)
        live = live & (coll | ~run)  # lanes the walk took out of [t0, t1] are done
        return sampler, t, tau, cell, t_next, cand, hit, u_mu, lb, ub, live

    w = dr.width(st["t"])
    state = (
        sampler,
        st["t"],
        st["tau"],
        st["cell"],
        st["t_next"],
        dr.zeros(mi.Bool, w),
        dr.zeros(mi.Bool, w),
        dr.zeros(mi.Float, w),
        dr.zeros(mi.Float, w),
        dr.zeros(mi.Float, w),
        mi.Bool(live),
    )
    out = dr.while_loop(
        state,
        cond,
        body,
        labels=("sampler", "t", "tau", "cell", "t_next", "cand", "hit", "u_mu", "lb", "ub", "live"),
        label="pm_medium.dda",
    )
    return out[1:]


def _count(stats, mask, slot):
    """Add the lanes of ``mask`` to ``stats[slot]`` (coherence counters; no-op without stats)."""
    if stats is not None:
        dr.scatter_add(stats, mi.UInt32(1), mi.UInt32(slot), mask)


def _track(tm, ray, st, sampler, live, carry, step, label, accept_below_lower, stride=None, stats=None):
    """The outer loop of delta tracking, ratio tracking and the majorant march.

    Each step walks every live lane to its next candidate (``_advance``) and looks sigma_t up
    there for all of them at once, one coherent lookup; ``step(sampler, t, cand, found, u_mu,
    lb, ub, sigma, carry)`` then returns the new ``carry`` (a tuple of Dr.Jit arrays) and the
    lanes that go on. ``stats``: see ``sample_free_flight``. Returns ``(t, carry)``.
    """
    carry = tuple(carry)
    refine = stride is None and tm.refine is not None

    def cond(sampler, t, tau, cell, t_next, live, *carry):
        return live

    def body(sampler, t, tau, cell, t_next, live, *carry):
        st.update(t=t, tau=tau, cell=cell, t_next=t_next)
        _count(stats, live, 0)
        t, tau, cell, t_next, cand, found, u_mu, lb, ub, live = _advance(
            tm, ray, st, sampler, live, accept_below_lower, stride
        )
        if refine:
            # Tighter bounds at the candidates (once per lookup step, not per DDA step): those
            # they settle need no lookup. Any bounds of sigma_t keep every estimator unbiased.
            lb, ub = tm.refine(ray(t), lb, ub, cand)
            null = cand & (u_mu >= ub)  # a null collision: the lane goes on from t
            sure = cand & (u_mu < lb) if accept_below_lower else dr.zeros(mi.Bool, dr.width(t))
            found, cand = found | sure, cand & ~null & ~sure
        _count(stats, cand, 1)
        sigma = tm.sigma_t(ray(t), cand)
        carry, live = step(sampler, t, cand, found, u_mu, lb, ub, sigma, tuple(carry))
        if refine:
            live = live | null
        return (sampler, t, tau, cell, t_next, live, *carry)

    out = dr.while_loop(
        (sampler, st["t"], st["tau"], st["cell"], st["t_next"], mi.Bool(live), *carry),
        cond,
        body,
        labels=("sampler", "t", "tau", "cell", "t_next", "live") + tuple(f"carry{i}" for i in range(len(carry))),
        label=label,
    )
    return out[1], tuple(out[6:])


def sample_free_flight(tm: TrackedMedium, ray, t_max, sampler, active, stats=None):
    """Delta tracking in ``tm`` along ``ray`` up to ``t_max``.

    Returns ``(t, hit)``: the distance of a real collision where ``hit``, else no collision
    before ``t_max`` (or the box's exit). ``stats`` (``mi.UInt32`` of 2, optional) accumulates
    [lanes in the outer loop at each of its steps, lanes looking the density up at that step]:
    their ratio is the share of active lanes per lookup step.
    """
    t0, t1, act = _interval(tm, ray, t_max, active)
    st = _start(tm, ray, t0, t1, _exponential(sampler, act))

    def step(sampler, t, cand, found, u_mu, lb, ub, sigma, carry):
        (hit,) = carry
        acc = cand & (u_mu < sigma)  # found: real below the lower bound, without a lookup
        return (hit | found | acc,), cand & ~acc

    hit = dr.zeros(mi.Bool, dr.width(t0))
    t, (hit,) = _track(tm, ray, st, sampler, act, (hit,), step, "pm_medium.delta_tracking", True, stats=stats)
    return t, hit


def transmittance(tm: TrackedMedium, ray, t_max, sampler, active, stats=None):
    """Ratio tracking in ``tm`` along ``ray`` over [0, t_max]: an unbiased transmittance
    estimate in [0, 1] (``mi.Float``; 1 for inactive lanes and outside the box)."""
    t0, t1, act = _interval(tm, ray, t_max, active)
    st = _start(tm, ray, t0, t1, _exponential(sampler, act))

    def step(sampler, t, cand, absorbed, u_mu, lb, ub, sigma, carry):
        (T,) = carry
        # Below the lower bound a collision absorbs (T = 0) without a lookup, with probability
        # lb / mu; above it the factor (ub - sigma) / (ub - lb) makes up the rest: the mean
        # factor per tentative collision is 1 - sigma / mu, as in plain ratio tracking.
        lb = lb if ABSORB_BELOW_LOWER else 0.0
        T = dr.select(absorbed, 0.0, T)
        T = dr.select(cand, T * dr.clip((ub - sigma) / dr.maximum(ub - lb, 1e-30), 0.0, 1.0), T)
        # Russian roulette once little light gets through: unbiased, and it spares the lookups
        # of shadow rays deep in the gas.
        low = cand & (T < RR_THRESHOLD)
        keep = sampler.next_1d(low) * RR_THRESHOLD < T
        T = dr.select(low, dr.select(keep, RR_THRESHOLD, 0.0), T)
        return (T,), cand & (T > 0.0)

    T = dr.zeros(mi.Float, dr.width(t0)) + 1.0
    _, (T,) = _track(tm, ray, st, sampler, act, (T,), step, "pm_medium.ratio_tracking", ABSORB_BELOW_LOWER, stats=stats)
    return T


def majorant_depth(tm: TrackedMedium, ray, t0, t1, active):
    """The majorant grid's optical depth along ``ray`` over [t0, t1] (``mi.Float``, one DDA walk
    without lookups): an upper bound of the optical depth of sigma_t there."""
    st = _start(tm, ray, t0, t1, dr.zeros(mi.Float, dr.width(t0)))
    g, scale, t1 = st["g"], st["scale"], st["t1"]
    step, t_delta = st["step"], st["t_delta"]

    def cond(t, cell, t_next, depth, live):
        return live

    def body(t, cell, t_next, depth, live):
        mu = scale * dr.gather(mi.Float, g.values, g.flat(cell), live)
        t_cell = dr.minimum(dr.minimum(dr.minimum(t_next.x, t_next.y), t_next.z), t1)
        depth = dr.select(live, depth + mu * dr.maximum(t_cell - t, 0.0), depth)
        t = dr.select(live, t_cell, t)
        _cross(cell, t_next, step, t_delta, live)
        live = live & dr.all((cell >= 0) & (cell < g.res_v)) & (t_cell < t1)
        return t, cell, t_next, depth, live

    out = dr.while_loop(
        (st["t"], st["cell"], st["t_next"], dr.zeros(mi.Float, dr.width(t0)), mi.Bool(active) & (t0 < t1)),
        cond,
        body,
        labels=("t", "cell", "t_next", "depth", "live"),
        label="pm_medium.majorant_depth",
    )
    return out[3]


def march_majorant(tm: TrackedMedium, ray, t0, t1, n, xi, sampler, active, visit, carry, total=None):
    """A march whose points are stratified in the majorant's optical depth along ``ray``.

    Over [t0, t1] the majorant's optical depth D is cut into ``n`` equal strata (per lane,
    ``mi.UInt32``) and one point placed in each at fraction ``xi`` (``mi.Float``, one jitter per
    lane): points fall where the bound of sigma_t is high and none in empty cells. Each point's
    step, in ray units, is dt = (D / n) / mu, mu the majorant at the point, so that
    sum sigma_t(t_k) dt_k estimates the integral of sigma_t without bias (stratified sampling
    with density mu / D).

    ``visit(sampler, k, t, dt, sigma_t, carry, mask)`` (k: the point's index; sigma_t looked up
    there) is called for every lane at its next point at the same loop step (one coherent
    lookup) and returns the new ``carry`` (a tuple of Dr.Jit arrays).
    ``total``: D if the caller has it (``majorant_depth``). Returns ``(carry, D)``.
    """
    if total is None:
        total = majorant_depth(tm, ray, t0, t1, active)
    n = mi.UInt32(n)
    stride = total / mi.Float(n)
    act = mi.Bool(active) & (total > 0.0)
    st = _start(tm, ray, t0, t1, xi * stride)

    def step(sampler, t, cand, found, u_mu, lb, mu, sigma, carry):
        k, *carry = carry
        carry = visit(sampler, k, t, stride / dr.maximum(mu, 1e-30), sigma, tuple(carry), cand)
        k = dr.select(cand, k + 1, k)
        return (k, *carry), cand & (k < n)

    k = dr.zeros(mi.UInt32, dr.width(t0))
    _, (_, *carry) = _track(tm, ray, st, sampler, act, (k, *carry), step, "pm_medium.march_majorant", False, stride)
    return tuple(carry), total
