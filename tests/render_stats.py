"""Noise statistics shared by the render tests: per-pixel moments from Mitsuba's ``moment``
integrator, and the z-tests that compare two renders within their measured noise.

Each test file documents the noise it measured on its own scenes; the thresholds here are the
ones those measurements justify for both.
"""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np

# Per-sample variance floor, as mitsuba.python.testing uses: pixels that only ever see the constant
# background have zero sample variance, and rim pixels where few samples meet the gas underestimate
# theirs.
VAR_FLOOR = 1e-4
Z_PIXEL, MAX_FRAC = 4.0, 0.01  # per-pixel |z| > 4 in at most 1% of pixels
Z_MEAN = 4.0  # image means agree to 4 standard errors


def render_checked(scene, **kw):
    """Render to float64 numpy, asserting that no pixel is NaN or Inf."""
    img = np.asarray(mi.render(scene, **kw), np.float64)
    assert np.all(np.isfinite(img)), "render has NaN/Inf"
    return img


def moments(scene, seed, spp):
    """(mean Y, variance of the mean Y) per pixel, from the ``moment`` integrator (box filter)."""
    img = render_checked(scene, seed=seed)
    m1, m2 = img[..., 4], img[..., 7]  # channels: RGB, nested.XYZ, m2_nested.XYZ
    return m1, np.maximum(m2 - m1 * m1, VAR_FLOOR) / spp


def combine(runs):
    """The mean of independent ``moments`` runs, with its variance."""
    m = np.mean([r[0] for r in runs], axis=0)
    v = np.sum([r[1] for r in runs], axis=0) / len(runs) ** 2
    return m, v


def statistics(a, b, mask=None):
    """(fraction of pixels with |z| > Z_PIXEL, z of the mean difference, rms z) over ``mask``."""
    (ma, va), (mb, vb) = a, b
    if mask is not None:
        ma, va, mb, vb = ma[mask], va[mask], mb[mask], vb[mask]
    z = np.abs(ma - mb) / np.sqrt(va + vb)
    z_mean = (ma.mean() - mb.mean()) / (math.sqrt(va.sum() + vb.sum()) / ma.size)
    return float((z > Z_PIXEL).mean()), float(z_mean), float(np.sqrt(np.mean(z * z)))


def agree(a, b, mask=None):
    """Two renders agree within noise: few outlier pixels and image means within Z_MEAN."""
    frac, z_mean, _ = statistics(a, b, mask)
    return frac <= MAX_FRAC and abs(z_mean) <= Z_MEAN


def assert_seed_noise(a, b, rms_low, label=()):
    """Two seeds of one configuration pass the agreement check (the variance estimate is not too
    small), and their z statistic has roughly unit scale: ``rms_low`` < rms z < 1.5."""
    frac, z_mean, rms = statistics(a, b)
    assert frac <= MAX_FRAC and abs(z_mean) <= Z_MEAN, (*label, frac, z_mean, rms)
    assert rms_low < rms < 1.5, (*label, rms)
