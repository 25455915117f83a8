"""Helpers shared by the test files: particle sets, Dr.Jit glue, references we did not write
(eq. 4 from ``scipy.spatial.cKDTree``), box sampling, and builders for Mitsuba scene dicts.

Nothing here is a test. Every function is deterministic given its arguments (seeds and ``rng``
are passed in), so a test that calls it computes the same thing on every run. The render-noise
statistics are in ``render_stats``.
"""

from __future__ import annotations

import gc
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
from scipy.spatial import cKDTree

import pm_medium

# -- Dr.Jit glue ------------------------------------------------------------------------------------


_ITEM_BYTES = {"bool": 1, "i8": 1, "u8": 1, "f16": 2, "i16": 2, "u16": 2, "f32": 4, "i32": 4, "u32": 4}


def jit_storage() -> int:
    """Bytes of all evaluated Dr.Jit variables, from Dr.Jit's own list of live variables
    (``dr.whos``): each listed variable with storage counts its element count times its type's
    size, exactly (the total ``whos`` prints has 4 significant digits, too coarse for the
    differences tests take). After a garbage collection."""
    gc.collect()
    dr.sync_thread()
    text = dr.whos(as_string=True)
    total = 0
    for line in text.splitlines():
        # ID, backend, type, status..., refs, size, storage (a number and a unit), label
        m = re.match(r"\s*\d+\s+(?:LLVM|CUDA)\s+(\w+)\s+.*?\s(\d+)\s+(\d+)\s+[\d.]+ (?:B|KiB|MiB|GiB)\b", line)
        if m:
            total += int(m[3]) * _ITEM_BYTES.get(m[1], 8)
    # The rows must add up to the total whos prints (to its 4 digits): a changed layout fails
    # here instead of reading as no memory at all.
    m = re.search(r"Storage\s*:\s*([\d.]+)\s*(B|KiB|MiB|GiB) on device", text)
    printed = float(m[1]) * {"B": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30}[m[2]] if m else None
    assert printed is not None and abs(total - printed) <= 0.01 * printed + 4096, (total, printed)
    return total


def run_python(code: str, *args, timeout: int = 300) -> str:
    """Run ``code`` in a fresh interpreter from the repository root, with ``sys.argv[1]`` the tests
    folder (so that it can import these helpers) and ``args`` after it; assert that it exits 0
    (a native abort included) and return its standard output."""
    here = Path(__file__).resolve().parent
    r = subprocess.run(
        [sys.executable, "-c", code, str(here), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=here.parent,
    )
    assert r.returncode == 0, (r.returncode, r.stdout[-2000:], r.stderr[-3000:])
    return r.stdout


def script_result(stdout: str) -> str:
    """What a script printed after its last ``RESULT `` (after any coloured log lines)."""
    return stdout.rsplit("RESULT ", 1)[1]


# -- particle sets ---------------------------------------------------------------------------------


def scatter_around(rng, centres, n, sigma):
    """``n`` float64 points, each a random one of ``centres`` plus Gaussian noise (std ``sigma``)."""
    centres = np.asarray(centres)
    return centres[rng.integers(0, len(centres), n)] + rng.normal(0.0, sigma, (n, 3))


def blobs(seed, n, k=4, sigma=0.05, spread=0.3, clip=None):
    """``n`` float32 particles in ``k`` Gaussian blobs (std ``sigma``) whose centres are uniform in
    [-spread, spread]^3; with ``clip``, coordinates are clipped to [-clip, clip] first."""
    rng = np.random.default_rng(seed)
    pts = scatter_around(rng, rng.uniform(-spread, spread, (k, 3)), n, sigma)
    if clip is not None:
        pts = np.clip(pts, -clip, clip)
    return pts.astype(np.float32)


# -- Dr.Jit glue -----------------------------------------------------------------------------------


def P3(a):
    """(M, 3) array -> ``mi.Point3f`` (float32, one contiguous array per coordinate)."""
    a = np.asarray(a, np.float32)
    return mi.Point3f(*(np.ascontiguousarray(a[:, d]) for d in range(3)))


def V3(a):
    """(M, 3) array -> ``mi.Vector3f``."""
    a = np.asarray(a, np.float32)
    return mi.Vector3f(*(np.ascontiguousarray(a[:, d]) for d in range(3)))


# -- eq. 4 from cKDTree ----------------------------------------------------------------------------


def eq4(tree, points, k, k2, w1):
    """Eq. 4 in float64 at (M, 3) ``points`` from a ``cKDTree``'s nearest and k-th distances."""
    d, _ = tree.query(points, k=k)
    d = d.reshape(len(points), -1)
    return w1 * np.exp(-k2 * d[:, 0]) + (1.0 - w1) * np.exp(-k2 * d[:, -1])


def eq4_reference(particles, points, k, k2, w1):
    """Eq. 4 in float64 from cKDTree distances (float32 inputs, as the medium sees them)."""
    tree = cKDTree(np.asarray(particles, np.float32).astype(np.float64))
    return eq4(tree, np.asarray(points, np.float32).astype(np.float64), k, k2, w1)


# -- boxes -----------------------------------------------------------------------------------------


def box_bounds(bbox, pad=0.0):
    """(lo, hi) of a Mitsuba bounding box as float64 arrays, grown by ``pad`` on every side."""
    return np.asarray(bbox.min, np.float64) - pad, np.asarray(bbox.max, np.float64) + pad


def box_points(rng, bbox, m):
    """``m`` float32 points uniform in ``bbox``."""
    lo, hi = box_bounds(bbox)
    return rng.uniform(lo, hi, (m, 3)).astype(np.float32)


# -- the plugins -----------------------------------------------------------------------------------


def medium(positions, **kw):
    """A ``particlemap`` medium over ``positions`` (numpy), other parameters from ``kw``."""
    return pm_medium.load_dict({"type": "particlemap", "positions": positions, **kw})


# -- scene dicts -----------------------------------------------------------------------------------


def T4():
    return mi.ScalarTransform4f()


def look_at(origin, target, up=(0, 1, 0)):
    return T4().look_at(origin=origin, target=target, up=list(up))


def rgb(value):
    return {"type": "rgb", "value": value}


def constant_emitter(radiance):
    """Mitsuba's ``constant`` environment, RGB radiance."""
    return {"type": "constant", "radiance": rgb(radiance)}


def directional_emitter(direction, irradiance):
    """A ``directional`` light (the sun), RGB irradiance."""
    return {"type": "directional", "direction": direction, "irradiance": rgb(irradiance)}


def independent(spp):
    return {"type": "independent", "sample_count": spp}


def film(w, h=None, pixel_format="rgb"):
    """An ``hdrfilm`` of w x h (h = w by default) with a box filter: one pixel, one footprint."""
    return {"type": "hdrfilm", "width": w, "height": h or w, "pixel_format": pixel_format, "rfilter": {"type": "box"}}


def perspective(origin, target, res, spp, fov=30.0, h=None, **extra):
    """A perspective camera at ``origin`` looking at ``target`` (up +y), res x (h or res) pixels."""
    return {
        "type": "perspective",
        "fov": fov,
        "film": film(res, h),
        "to_world": look_at(origin, target),
        "sampler": independent(spp),
        **extra,
    }


def orthographic(origin, target, half, res, spp):
    """Parallel rays along target - origin; the film covers [-half, half]^2 around the axis."""
    return {
        "type": "orthographic",
        "film": film(res),
        "to_world": look_at(origin, target) @ T4().scale([half, half, 1]),
        "sampler": independent(spp),
    }


def null_cube(interior="gas", to_world=None):
    """The unit cube [-1, 1]^3 with a null BSDF around a medium: the id of one in the scene (a
    string), or a medium dict nested in it."""
    d = {
        "type": "cube",
        "bsdf": {"type": "null"},
        "interior": {"type": "ref", "id": interior} if isinstance(interior, str) else interior,
    }
    if to_world is not None:
        d["to_world"] = to_world
    return d


def traced(run):
    """``(run()'s result, [(operation count, IR text)] of the JIT kernels it launched)``."""
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # clear
        out = run()
        dr.sync_thread()
        hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT and k.get("ir")]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    ir = lambda k: k["ir"].getvalue() if hasattr(k["ir"], "getvalue") else str(k["ir"])  # noqa: E731
    return out, [(k["operation_count"], ir(k)) for k in hist]


# -- interrupts --------------------------------------------------------------------------------


def interrupting_render(monkeypatch, after: int):
    """mi.render that sends this process SIGINT while its ``after``-th call (0-based) runs, as
    Ctrl-C during a render does; returns the list of calls that ran to their end."""
    done = []
    render = mi.render

    def fake(*args, **kwargs):
        if len(done) == after:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # Python runs the SIGINT handler here
        # With Python's default handler, the KeyboardInterrupt it raised was lost in this render
        # (which also resets the integrator's should_stop): the test failed, DID NOT RAISE.
        img = render(*args, **kwargs)
        done.append(kwargs.get("seed"))
        return img

    monkeypatch.setattr(mi, "render", fake)
    return done
