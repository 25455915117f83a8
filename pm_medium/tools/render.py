"""Rendering in passes, with progress: the one place ``pm-render`` and ``pm-compare`` render.

A render in a JIT variant (``llvm_*``, ``cuda_*``) is traced into one kernel and prints nothing
while it runs. ``render_passes`` splits the samples per pixel into passes, each an independent
render (its own seed) of part of the samples, shows a tqdm bar over the samples with an ETA,
and returns the passes' images averaged with weights proportional to their sample counts (equal
weights when the counts are equal). Each pass is an unbiased estimate of the pixel values, so the
average has the same expectation as one render of all the samples, and the variance of a render
of that many samples (for Mitsuba's independent sampler exactly; stratified samplers lose their
stratification across passes). It is not the same image bit for bit: ``passes=1`` is, and is
``mi.render(scene, spp=spp, seed=seed)`` itself.

How many passes (``passes=None``, "auto"): the first pass renders ``probe`` samples per pixel,
the most that keep it under ``PROBE_SAMPLES`` samples in all (at least 1): about a second of work
at the 5-10 us per sample this project's gas scenes take on a 2-core CPU. A render that fits in
it is that one pass (no overhead). Otherwise the first pass's time, which includes tracing and
compiling the kernel and so overestimates the cost, gives the samples that take about
``target_seconds`` (3 s), and the rest is split into equal passes of at least that size (and
at least the probe's). Every
distinct pass size is a distinct kernel (Mitsuba bakes the sample count into it; seeds are not
baked), so there are at most three sizes: the probe, and the rest's two nearest-integer sizes.
The split then depends on the machine's speed: ``passes=N`` gives a split (and image) that
depends only on N, for renders to be remade bit for bit.

Pass seeds: pass 0 uses ``seed``; pass i > 0 uses ``pass_seed(seed, i)``, a hash in
[2**20, 2**31) that no small seed a user or ``pm-compare`` picks can equal, so the passes of
renders with different seeds never share samples.

No pass holds more than ``MAX_PASS_SAMPLES`` (2^31) samples, pixels times spp: near 2^32
Mitsuba 3.9 renders garbage. A render that would needs more passes than asked for, one pass
included (a 3840x2160 frame at 512 spp takes two).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

#: Samples (pixels x spp) of the first pass in auto mode.
PROBE_SAMPLES = 1 << 18
#: Seconds of work per pass aimed at in auto mode ("a few seconds").
TARGET_SECONDS = 3.0
#: Samples (pixels x spp) a pass may hold, whatever ``passes`` asks: Mitsuba 3.9's LLVM render of
#: a 4x4 film at 268,435,455 spp (2^32 - 16 samples) came back black in 0.1 s, and from 2^32 on
#: Mitsuba splits the render itself; 2^31 rendered correctly (8.4 s). Passes that would hold
#: more are split further (deterministically: the plan depends on spp, the film and ``passes``).
MAX_PASS_SAMPLES = 1 << 31
#: Bytes a render takes per film pixel, at least: Mitsuba's film and output (29-33 measured,
#: chimney under pmvolpath at 2048^2 and 4096^2, 1 spp) and the pixels' float32 copy here.
FILM_BYTES_PER_PIXEL = 40


def physical_memory() -> int | None:
    """This machine's physical memory in bytes, or None where the system does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def film_problem(width: int, height: int) -> str | None:
    """None, or why a film of ``width`` x ``height`` pixels cannot be rendered here: no pixels,
    more than a pass may hold (``MAX_PASS_SAMPLES``), or more memory than the machine has
    at ``FILM_BYTES_PER_PIXEL`` (the system would kill the render mid-way)."""
    pixels = int(width) * int(height)
    if min(int(width), int(height)) < 1:
        return f"the film is {width}x{height} pixels: nothing to render"
    if pixels > MAX_PASS_SAMPLES:  # (not even one sample per pixel fits a pass)
        return f"the film is {width}x{height} = {pixels:,} pixels, more than the 2^31 samples a render pass may hold"
    memory = physical_memory()
    if memory and pixels * FILM_BYTES_PER_PIXEL > memory:
        return (
            f"the film is {width}x{height} = {pixels:,} pixels, at least {pixels * FILM_BYTES_PER_PIXEL / 2**30:.3g} "
            f"GiB to render ({FILM_BYTES_PER_PIXEL} bytes a pixel), more than this machine's {memory / 2**30:.3g} GiB"
        )
    return None


def pass_seed(seed: int, i: int) -> int:
    """The seed of pass ``i`` of a render with ``seed``: ``seed`` itself for pass 0, else a
    32-bit mix (splitmix64's finaliser) of both, in [2**20, 2**31)."""
    if i == 0:
        return int(seed)
    z = (int(seed) * 0x9E3779B97F4A7C15 + (i + 1) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & (2**64 - 1)
    z ^= z >> 31
    return (1 << 20) + int(z % ((1 << 31) - (1 << 20)))


def split_samples(spp: int, passes: int) -> list[int]:
    """``spp`` samples in ``passes`` passes as equal as can be (sizes q + 1 first, then q)."""
    if passes < 1 or spp < passes:
        raise ValueError(f"cannot split {spp} samples per pixel into {passes} passes (need 1 <= passes <= spp)")
    q, r = divmod(spp, passes)
    return [q + 1] * r + [q] * (passes - r)


def film_output(scene, img, sensor=0):
    """The render ``img`` (tensor or array) as (H, W, C) float32 pixels, and their C channel names.

    The names are those of the film's developed ``Bitmap`` (R, G, B for an RGB film; Y; X, Y, Z;
    with ``A``; and for the ``moment`` integrator or AOVs the layer names, such as nested.X).
    Where the film holds more channels than the render returned (Mitsuba 3.9's ``aov``
    integrator returns its AOVs without the nested integrator's own copy of its colour), the
    pixels are the film's ``develop()``, all its channels, the ones Mitsuba's ``Film.write``
    saves.
    """

    def hwc(a):
        a = np.asarray(a, dtype=np.float32)
        return a[:, :, None] if a.ndim == 2 else a

    pixels = hwc(img)
    film = scene.sensors()[sensor].film()
    names = [f.name for f in film.bitmap().struct_()]
    if len(names) != pixels.shape[2]:
        pixels = hwc(film.develop())
    if len(names) != pixels.shape[2]:  # never pair pixels with the wrong names
        names = [f"ch{i}" for i in range(pixels.shape[2])]
    return pixels, names


@dataclass
class PassRender:
    """What ``render_passes`` returns.

    pixels: (H, W, C) float32, the passes' weighted average; channels: the C names
    (``film_output``); spp: samples per pixel in all; seed: the render's seed; pass_spp and
    pass_seeds: each pass's samples and seed; pass_seconds: each pass's wall time (kernels
    included: the pixels are read back before the clock stops); seconds: their sum.
    """

    pixels: np.ndarray
    channels: list
    spp: int
    seed: int
    pass_spp: list = field(default_factory=list)
    pass_seeds: list = field(default_factory=list)
    pass_seconds: list = field(default_factory=list)

    @property
    def passes(self) -> int:
        return len(self.pass_spp)

    @property
    def seconds(self) -> float:
        return float(sum(self.pass_seconds))


def scene_spp(scene, sensor=0) -> int:
    """The sample count of the scene's sensor's sampler."""
    return int(scene.sensors()[sensor].sampler().sample_count())


# Samplers whose samples can be exactly 1.0 in float32 (Mitsuba 3.9: stratified.cpp, multijitter.cpp).
_SAMPLERS_REACHING_ONE = {"StratifiedSampler": "stratified", "MultijitterSampler": "multijitter"}


def nonfinite_hint(scene, sensor=0) -> str:
    """Why a render of ``scene`` may have non-finite pixels that are not ours to fix, or "".

    Mitsuba 3.9's ``volpath`` and ``volpathmis`` weight a real collision by sigma_s / sigma_t,
    and the stratified and multijitter samplers can draw exactly 1.0, which takes a real
    collision where sigma_t = 0 (null probability 1): 0/0. The ``particlemap`` medium and the
    grids ``pm_medium.voxelize`` writes never report sigma_t = 0 there; other media with zero
    density can.
    """
    try:
        name = scene.sensors()[sensor].sampler().class_name()
    except (AttributeError, IndexError):
        return ""
    if name not in _SAMPLERS_REACHING_ONE:
        return ""
    return (
        f" (the scene's {_SAMPLERS_REACHING_ONE[name]!r} sampler can draw exactly 1.0, which Mitsuba 3.9's "
        "volpath and volpathmis turn into a NaN wherever a medium's sigma_t is 0; use sampler "
        "'independent', or integrator 'pmvolpath')"
    )


@contextmanager
def _interrupts_kept():
    """Around ``mi.render``: a Ctrl-C that arrives during it is kept (the list yielded gets the
    signal) instead of lost, for the caller to raise once the render returns.

    Mitsuba 3.9's render installs its own SIGINT handler ("Received interrupt signal, winding
    down.."), which cancels the integrator, puts the previous handler back and raises the
    signal again; the JIT kernel finishes anyway and ``mi.render`` returns a complete image.
    With Python's default handler there, the KeyboardInterrupt it raised in the middle of the
    render's Python callbacks was lost, and ``should_stop()`` read False when the signal came
    before the render reset it: pm-animate went on rendering frames after Ctrl-C (2 of 3 tries
    here). Only in the main thread (signal handlers can be set nowhere else), and not where
    SIGINT is ignored (a background job)."""
    got = []
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.getsignal(signal.SIGINT)
        if previous is signal.SIG_IGN or previous is None:
            previous = None
        else:
            signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    try:
        yield got
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def render_passes(
    scene,
    spp=None,
    *,
    passes=None,
    seed: int = 0,
    integrator=None,
    sensor=0,
    progress=True,
    desc: str = "render",
    target_seconds: float = TARGET_SECONDS,
    leave: bool = True,
    position=None,
) -> PassRender:
    """Render ``scene`` in passes with a tqdm bar over the samples; see the module doc.

    Args:
        scene: a loaded ``mi.Scene``.
        spp: samples per pixel in all (None: the sensor's sampler's count).
        passes: number of passes (1..spp; None: chosen as the module doc says).
        seed: the render's seed (pass 0's; see ``pass_seed``).
        integrator: passed to ``mi.render`` (None: the scene's).
        sensor: sensor index.
        progress: show the bar (on stderr); ``desc``, ``leave``, ``position``: tqdm's.
        target_seconds: auto mode's seconds of work per pass.

    Returns a ``PassRender``. Raises ValueError for spp < 1 or passes out of [1, spp].
    """
    import mitsuba as mi

    # mi.render(spp=n) leaves the sensor's sampler at n (Mitsuba 3.9): its own count is restored
    # afterwards, or the next render of this scene without an spp would take the last pass's.
    own_spp = scene_spp(scene, sensor)
    spp = own_spp if spp is None else spp
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1:
        raise ValueError(f"spp={spp!r} must be an integer >= 1")
    spp = int(spp)
    w, h = scene.sensors()[sensor].film().crop_size()
    problem = film_problem(w, h)
    if problem:
        raise ValueError(problem)
    most = max(1, MAX_PASS_SAMPLES // max(1, int(w) * int(h)))  # spp a pass may hold
    if passes is not None:
        if isinstance(passes, bool) or not isinstance(passes, (int, np.integer)) or not (1 <= passes <= spp):
            raise ValueError(f"passes={passes!r} must be an integer in [1, spp={spp}]")
        plan = split_samples(spp, max(int(passes), -(-spp // most)))
    else:
        probe = int(min(spp, most, max(1, PROBE_SAMPLES // max(1, int(w) * int(h)))))
        plan = [probe] if probe == spp else None  # the rest is planned after the probe

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=spp, desc=desc, unit="spp", leave=leave, position=position, file=sys.stderr, dynamic_ncols=True
        )
    out = PassRender(pixels=None, channels=None, spp=spp, seed=int(seed))
    acc = None
    try:
        i = 0
        while sum(out.pass_spp) < spp:
            if plan is None:
                n = probe
            elif i >= len(plan):
                break
            else:
                n = plan[i]
            s = pass_seed(seed, i)
            t0 = time.perf_counter()
            with _interrupts_kept() as interrupted:
                img = mi.render(scene, integrator=integrator, sensor=sensor, spp=n, seed=s)
                pixels, names = film_output(scene, np.asarray(img), sensor)  # waits for the kernel
            if interrupted or (integrator or scene.integrator()).should_stop():
                raise KeyboardInterrupt
            dt = time.perf_counter() - t0
            out.pass_spp.append(n)
            out.pass_seeds.append(s)
            out.pass_seconds.append(dt)
            if acc is None:
                out.channels = names
                acc = pixels if n == spp else pixels.astype(np.float64) * (n / spp)
            else:
                acc += pixels.astype(np.float64) * (n / spp)
            if bar is not None:
                bar.set_postfix_str(f"pass {i + 1}" + (f"/{len(plan)}" if plan else ""), refresh=False)
                bar.update(n)
            if plan is None:  # the probe is done: plan the rest from its time per sample
                rest = spp - n
                per_pass = min(most, max(n, int(target_seconds * n / max(dt, 1e-9))))
                count = max(1, rest // per_pass, -(-rest // most))  # each pass >= per_pass >= the probe
                plan = [n] + split_samples(rest, count)
            i += 1
    finally:
        scene.sensors()[sensor].sampler().set_sample_count(own_spp)
        if bar is not None:
            bar.close()
    out.pixels = acc if acc.dtype == np.float32 else acc.astype(np.float32)
    return out
