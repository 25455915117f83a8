"""Tests for pm_medium._scatter: scatters recorded in one symbolic region write what plain
scatters write (numpy fancy assignment is the reference), in one kernel per width."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from pm_medium._scatter import scatters_in_one_kernel

from helpers import traced


def test_row_major_columns_in_one_kernel():
    """W columns of an (m, W) row-major array, one masked and fed by a gather: the values are
    numpy's, and they take one kernel."""
    rng = np.random.default_rng(3)
    m, w = 1000, 6
    cols = rng.normal(size=(w, m)).astype(np.float32)
    src = rng.normal(size=m).astype(np.float32)
    perm = rng.permutation(m).astype(np.uint32)
    keep = rng.random(m) < 0.5
    cols_d = [mi.Float(c) for c in cols]
    src_d, perm_d, keep_d = mi.Float(src), mi.UInt32(perm), mi.Bool(keep)
    dr.eval(cols_d, src_d, perm_d, keep_d)

    def run():
        out = dr.zeros(mi.Float, m * w)
        dr.eval(out)
        at = dr.arange(mi.UInt32, m) * w

        def body():
            for j in range(w - 1):
                dr.scatter(out, cols_d[j], at + j)
            dr.scatter(out, dr.gather(mi.Float, src_d, perm_d), at + (w - 1), keep_d)

        scatters_in_one_kernel(body)
        dr.eval(out)
        return np.asarray(out).reshape(m, w)

    got, kernels = traced(run)
    ref = np.zeros((m, w), np.float32)
    ref[:, : w - 1] = cols[: w - 1].T
    ref[keep, w - 1] = src[perm][keep]
    np.testing.assert_array_equal(got, ref)
    assert len(kernels) == 1, [ops for ops, _ in kernels]


def test_repeated_scatters_keep_their_order():
    """Two scatters into the same slots: the later one wins, as when each is its own kernel."""
    m = 257
    a = dr.zeros(mi.UInt32, m)
    dr.eval(a)
    idx = dr.arange(mi.UInt32, m)

    def body():
        dr.scatter(a, mi.UInt32(1), idx)
        dr.scatter(a, mi.UInt32(2), idx, (idx & 1) == 0)

    scatters_in_one_kernel(body)
    got = np.asarray(a)
    np.testing.assert_array_equal(got, np.where(np.arange(m) % 2 == 0, 2, 1))
