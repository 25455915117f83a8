"""pm-compare: the noise/bias split of its metrics on synthetic images (numpy, known truth), and
the tool end to end on a tiny scene (files, JSON, chart, resume, regression exit codes)."""

from __future__ import annotations

import io
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from pm_medium.tools import compare
from pm_medium.tools import metrics as M
from pm_medium.tools.exr import read_exr

# -- synthetic images with known noise and bias -------------------------------------------------


def _truth(h=24, w=24):
    yy, xx = np.mgrid[0:h, 0:w] / h
    ref = (0.2 + 0.5 * np.sin(3 * xx) ** 2 + 0.3 * yy)[..., None] * np.array([1.0, 0.8, 0.6])
    bias = 0.05 * np.cos(5 * yy)[..., None] * np.ones(3)
    return ref, bias


def _blur(a):
    """3x3 box sum / 3 (wrapping): noise correlated over 3 pixels, the same variance."""
    h, w = a.shape[:2]
    p = np.pad(a, ((1, 1), (1, 1), (0, 0)), mode="wrap")
    return sum(p[i : i + h, j : j + w] for i in range(3) for j in range(3)) / 3.0


def test_split_recovers_known_noise_and_bias():
    """300 synthetic pairs X = R + b + N(0, s^2): the estimates average to the truth, and their
    standard errors describe their spread (z-scores with sd near 1; measured 0.87-0.97 for
    these three, the bias^2 one conservative where b varies over the image)."""
    rng = np.random.default_rng(1)
    ref, b = _truth()
    s = 0.1
    truth = {"noise": s * s, "bias2": float(np.mean(b * b)), "mse": s * s + float(np.mean(b * b)), "reference": 0.0}
    est = {k: [] for k in truth}
    z = {k: [] for k in ("noise", "bias2", "mse")}
    for _ in range(300):
        x1 = ref + b + rng.normal(0, s, ref.shape)
        x2 = ref + b + rng.normal(0, s, ref.shape)
        r = M.squared_split(x1, x2, ref)
        assert r["mse"] == pytest.approx(r["noise"] + r["bias2"] + r["reference"], rel=1e-12)
        for k, v in est.items():
            v.append(r[k])
        for k, v in z.items():
            v.append((r[k] - truth[k]) / r[k + "_se"])
    for k, v in est.items():
        sem = np.std(v) / np.sqrt(len(v))
        assert abs(np.mean(v) - truth[k]) < 4 * sem + 1e-15, k  # unbiased
    for k, v in z.items():
        assert 0.75 < np.std(v) < 1.25, (k, np.std(v))
        assert abs(np.mean(v)) < 0.3, k
    assert truth["bias2"] > 3 * np.std(est["bias2"])  # the bias is really measured here


def test_sixteen_blocks_still_give_calibrated_errors():
    """At 32x32, the fewest 8x8 blocks (16), the bias^2 standard error still describes its
    spread: z sd 1.04 measured over 1,500 trials with no bias (1.14 with noise correlated over
    3 pixels), and 1.9% of |z| beyond 2.5, as a t distribution of 15 degrees of freedom puts
    2.5% there. Here 400 trials: the sd's own standard error is about 0.04, the bounds 6 of
    them wide. (Stop 46 read -2.5 standard errors once at this size: chance, no block floor.)"""
    rng = np.random.default_rng(6)
    ref, _ = _truth(32, 32)
    assert M.block_size(32, 32) == 8
    z = []
    for _ in range(400):
        r = M.squared_split(ref + rng.normal(0, 0.05, ref.shape), ref + rng.normal(0, 0.05, ref.shape), ref)
        z.append(r["bias2"] / r["bias2_se"])
    assert 0.85 < np.std(z) < 1.3 and abs(np.mean(z)) < 0.2
    assert np.mean(np.abs(z) > 2.5) < 0.06


def test_reference_halves_take_the_reference_noise_off():
    """A noisy reference made of two halves: its variance is estimated and taken off the bias,
    which a single reference image would show as bias instead."""
    rng = np.random.default_rng(2)
    ref, b = _truth()
    b2, v = [], []
    b2_single = []
    for _ in range(200):
        ra = ref + rng.normal(0, 0.06, ref.shape)
        rb = ref + rng.normal(0, 0.06, ref.shape)
        r = 0.5 * (ra + rb)  # variance 0.0018
        x1 = ref + b + rng.normal(0, 0.1, ref.shape)
        x2 = ref + b + rng.normal(0, 0.1, ref.shape)
        out = M.squared_split(x1, x2, r, (ra, rb))
        b2.append(out["bias2"])
        v.append(out["reference"])
        b2_single.append(M.squared_split(x1, x2, r)["bias2"])
    true_b2 = float(np.mean(b * b))
    assert np.mean(v) == pytest.approx(0.06**2 / 2, rel=0.05)
    assert abs(np.mean(b2) - true_b2) < 4 * np.std(b2) / np.sqrt(len(b2))
    assert np.mean(b2_single) - true_b2 == pytest.approx(0.06**2 / 2, rel=0.1)


def test_relmse_weights_by_the_reference():
    rng = np.random.default_rng(3)
    ref, b = _truth()
    x1 = ref + b + rng.normal(0, 0.1, ref.shape)
    x2 = ref + b + rng.normal(0, 0.1, ref.shape)
    out = M.split(x1, x2, ref, flip=False)
    w = 1.0 / (ref**2 + M.REL_EPS)
    d1, d2 = x1 - ref, x2 - ref
    assert out["relmse"]["value"] == pytest.approx(np.mean(w * 0.5 * (d1**2 + d2**2)))
    assert out["relmse"]["noise"] == pytest.approx(np.mean(w * 0.5 * (x1 - x2) ** 2))
    assert out["relmse"]["bias"] == pytest.approx(np.mean(w * d1 * d2))
    assert out["rmse"]["value"] ** 2 == pytest.approx(out["rmse"]["noise"] ** 2 + out["rmse"]["bias2"])
    assert out["rmse"]["bias"] == pytest.approx(np.sqrt(out["rmse"]["bias2"]))
    assert M.bias_below_noise(out, "relmse") == (out["relmse"]["bias"] < out["relmse"]["noise"])


def test_block_errors_cover_correlated_noise():
    """Noise correlated over 3 pixels (as a reconstruction filter makes it): the 8x8-block
    standard error keeps the z-scores' sd near 1 (measured 1.23), the per-pixel one (block 1)
    does not (measured 2.1); with independent noise both are near 1 (1.01, 1.00)."""
    rng = np.random.default_rng(4)
    ref, b = _truth(48, 48)
    zb, zp = [], []
    for _ in range(200):
        n1, n2 = _blur(rng.normal(0, 0.1, ref.shape)), _blur(rng.normal(0, 0.1, ref.shape))
        for block, z in ((None, zb), (1, zp)):
            r = M.squared_split(ref + b + n1, ref + b + n2, ref, block=block)
            z.append((r["noise"] - 0.01) / r["noise_se"])
    assert M.block_size(48, 48) == 8
    assert np.std(zb) < 1.45 and np.std(zp) > 1.7


def test_block_size_and_mean():
    assert M.block_size(16, 16) == 4 and M.block_size(24, 24) == 4 and M.block_size(256, 256) == 8
    assert M.block_size(1, 3) == 1
    t = np.arange(12.0).reshape(3, 4)
    m, se = M.block_mean_se(t, 2)
    assert m == pytest.approx(t.mean())
    # By hand: blocks (2x2, edge blocks partial) sums 10, 18, 17, 21 of 4, 4, 2, 2 pixels.
    sums, ns = np.array([10.0, 18, 17, 21]), np.array([4, 4, 2, 2])
    assert se == pytest.approx(np.sqrt(4 / 3 * np.sum((sums - ns * t.mean()) ** 2)) / 12)


def test_flip_split_reads_noise_and_bias():
    """FLIP of pure noise: the seed-average (half the noise variance) looks closer to the
    reference than the two seeds to each other; of a pure bias (no noise): no noise level, and
    the bias is the whole error."""
    rng = np.random.default_rng(5)
    ref, b = _truth()
    x1 = ref + rng.normal(0, 0.05, ref.shape)
    x2 = ref + rng.normal(0, 0.05, ref.shape)
    noisy = M.flip_split(x1, x2, ref)
    assert 0 < noisy["bias"] < noisy["noise"] and noisy["value"] > noisy["bias"]
    assert noisy["map"].shape == (24, 24) and noisy["se"] > 0
    biased = M.flip_split(ref + 3 * b, ref + 3 * b, ref)
    assert biased["noise"] == 0 and biased["value"] > 0.01
    assert biased["bias"] == pytest.approx(biased["value"])
    same = M.flip_split(ref, ref, ref)
    assert same["value"] == same["noise"] == same["bias"] == 0
    # One parameter set (the reference's exposures) for every comparison.
    assert noisy["parameters"]["startExposure"] < noisy["parameters"]["stopExposure"]
    full = M.split(x1, x2, ref)
    assert full["flip"]["value"] == pytest.approx(noisy["value"])
    assert M.metric_value(full, "flip_noise") == pytest.approx(noisy["noise"])


def test_split_rejects_mismatched_images():
    ref, _ = _truth()
    with pytest.raises(ValueError, match="shapes differ"):
        M.squared_split(ref, ref[:-1], ref)


# -- readings: who wins at equal time and error, and where it is a tie ---------------------------


def _config(method, spp, seconds, err, se):
    m = {"value": err, "se": se, "noise": err, "noise_se": se, "bias": 0.0, "bias_se": se}  # (all noise)
    return {"method": method, "spp": spp, "render_seconds": seconds, "metrics": {"relmse": m}}


def _readings(pm, grid):
    """Readings of the map's runs ``pm`` and one grid's runs ``grid``, (spp, seconds, relMSE, se)."""
    configs = [_config("particlemap", *r) for r in pm] + [_config("grid_32", *r) for r in grid]
    methods = {"particlemap": {}, "grid_32": {"resolution_arg": 32}}
    return compare.readings(configs, methods, "relmse", "render")


def _readings2(pm, grid_32, grid_64):
    """Readings of the map's runs and two grids' runs, each (spp, seconds, relMSE, se)."""
    configs = [_config("particlemap", *r) for r in pm]
    configs += [_config(g, *r) for g, runs in (("grid_32", grid_32), ("grid_64", grid_64)) for r in runs]
    methods = {"particlemap": {}, "grid_32": {"resolution_arg": 32}, "grid_64": {"resolution_arg": 64}}
    return compare.readings(configs, methods, "relmse", "render")


def test_readings_name_a_winner_only_beyond_noise_and_timing():
    # The grid's errors at 1 s, interpolated log-log between (0.5 s, 0.1) and (2 s, 0.05), by
    # hand: 0.1 * (0.05 / 0.1) ** (log(2) / log(4)) = 0.0707; at 1.1 s (its time 10% longer, in
    # its favour) 0.0660; the map's 0.01 +- 0.001 is far below: the map wins outright.
    r = _readings([(8, 1.0, 0.01, 0.001)], [(4, 0.5, 0.1, 0.005), (16, 2.0, 0.05, 0.003)])
    row = r["equal_time"][0]
    assert row["grids"]["grid_32"] == pytest.approx(0.1 * 0.5**0.5)
    assert row["most_accurate"] == "particlemap" and row["tied"] == []
    assert r["tie"] == {"z": compare.TIE_Z, "time_factor": compare.TIME_TOLERANCE}
    # Equal error: the grid never reaches 0.01 within its runs, so the map is the fastest.
    assert r["equal_error"][0]["fastest"] == "particlemap" and r["equal_error"][0]["tied"] == []

    # The case a fresh session met: the map at 8 spp in 0.26 s, relMSE 0.030; the grid's 8-spp
    # run 0.04 s slower with relMSE 0.028. The interpolated 0.0333 at 0.26 s reads "map more
    # accurate", but at 0.286 s (10% longer) the grid's line gives 0.0297: within noise of the
    # map's, a tie, with the point estimates' winner named first.
    r = _readings([(8, 0.26, 0.030, 0.003)], [(4, 0.16, 0.06, 0.006), (8, 0.30, 0.028, 0.003)])
    row = r["equal_time"][0]
    assert row["grids"]["grid_32"] > 0.030
    assert row["most_accurate"] is None and row["tied"] == ["particlemap", "grid_32"]
    text = _printed(r)
    assert "a tie within 2 standard errors and 10% of time: particlemap, grid_32" in text

    # Same times, errors 0.010 and 0.012 with standard errors 0.004: 0.002 apart against
    # 2 * hypot(0.004, 0.004) = 0.0113, a tie; with standard errors 0.0004 (0.00113) the map wins.
    grid = [(4, 0.5, 0.012, 0.004), (16, 2.0, 0.012, 0.004)]
    assert _readings([(8, 1.0, 0.010, 0.004)], grid)["equal_time"][0]["tied"] == ["particlemap", "grid_32"]
    grid = [(4, 0.5, 0.012, 0.0004), (16, 2.0, 0.012, 0.0004)]
    assert _readings([(8, 1.0, 0.010, 0.0004)], grid)["equal_time"][0]["most_accurate"] == "particlemap"

    # A grid that wins by far is named, at equal time and at equal error.
    r = _readings([(8, 1.0, 0.05, 0.002)], [(4, 0.5, 0.01, 0.001), (16, 2.0, 0.004, 0.0005)])
    assert r["equal_time"][0]["most_accurate"] == "grid_32"
    assert r["equal_error"][0]["fastest"] == "grid_32"


def test_equal_error_ties_within_the_time_factor():
    # The grid reaches the map's 0.02 where the map does, at 1.0 s (by hand: from (0.5 s, 0.04) to
    # (2 s, 0.01) its error falls as 1 / t, so 0.02 at 0.5 * 2 s): a tie, whatever the noise; a
    # grid that needs 2x the time loses outright, even with its time 10% shorter.
    r = _readings([(8, 1.0, 0.02, 0.0001)], [(4, 0.5, 0.04, 0.0001), (16, 2.0, 0.01, 0.0001)])
    row = r["equal_error"][0]
    assert row["grids"]["grid_32"] == pytest.approx(1.0)
    assert row["fastest"] is None and set(row["tied"]) == {"particlemap", "grid_32"}
    r = _readings([(8, 1.0, 0.02, 0.0001)], [(4, 2.0, 0.04, 0.0001), (16, 8.0, 0.01, 0.0001)])
    assert r["equal_error"][0]["fastest"] == "particlemap" and r["equal_error"][0]["tied"] == []


def test_a_far_faster_grid_is_not_tied_because_its_runs_end():
    # A fresh reading of bench_compare's eg99 close-up: the grid's last run reaches the map's
    # relMSE in a tenth of the map's time, but the band's target (2 standard errors below) lies
    # past that run. By hand: the grid's last run, 8 spp in 1 s, relMSE 0.02 +- 0.0002, all
    # noise; the map's 0.02 +- 0.0002 at 10 s; target 0.02 - 2 * hypot(0.0002, 0.0002) =
    # 0.019434, reached past the run by its noise at 8 * 0.02 / 0.019434 = 8.23 spp, 1.029 s;
    # times 1.1 = 1.13 s, well before 10 s: the grid wins. (Its runs ending at 1 s read "a tie"
    # with the map at stop 47.)
    grid = [(4, 0.5, 0.04, 0.0004), (8, 1.0, 0.02, 0.0002)]
    r = _readings([(8, 10.0, 0.02, 0.0002)], grid)
    row = r["equal_error"][0]
    assert row["grids"]["grid_32"] == pytest.approx(1.0)
    assert row["fastest"] == "grid_32" and row["tied"] == []
    runs = [_config("grid_32", *g) for g in grid]
    assert compare._past_runs(runs, 0.019434, "render_seconds", "relmse", "value") == pytest.approx(1.0291, rel=1e-4)
    # A bias (or the reference's noise) at or above the target: never.
    runs[-1]["metrics"]["relmse"] |= {"noise": 0.001, "bias": 0.019}
    assert compare._past_runs(runs, 0.019, "render_seconds", "relmse", "value") is None


def test_timing_noise_in_a_grid_line_is_no_winner():
    # A fresh session's eg99 run at total time, where set-up dominates: the grid's 8-spp run
    # took 0.4103 s (relMSE 0.0210), its 2-spp run 0.4113 s (0.0905: slower and worse, timing
    # noise, left out of its line), its 32-spp run 0.430 s (0.0076). Over the band's times
    # around the map's 0.4235 s (0.385-0.466 s) its line runs from 0.0210 to 0.0076: its worst,
    # 0.0210, is not below the map's 0.0221 +- 0.0042, so a tie, though its point estimate at
    # 0.4235 s (0.0106) is lower. (Extending the rising segment backwards read 4e-18 there.)
    grid = [(8, 0.4103, 0.0210, 0.0038), (2, 0.4113, 0.0905, 0.0172), (32, 0.430, 0.0076, 0.00136)]
    row = _readings([(8, 0.4235, 0.0221, 0.0042)], grid)["equal_time"][0]
    assert row["grids"]["grid_32"] == pytest.approx(0.0106, rel=0.01)
    assert row["most_accurate"] is None and row["tied"] == ["grid_32", "particlemap"]
    # The grid's runs from 2 to 32 spp all within 5% of each other's time (0.4103-0.430 s):
    # the printout says its time axis is mostly noise.
    r = _readings([(8, 0.4235, 0.0221, 0.0042)], grid)
    assert r["time_spread"]["grid_32"] == pytest.approx(0.430 / 0.4103)
    assert "note: grid_32: all runs, whatever their spp, within 10% or so" in _printed(r)
    assert compare._envelope([(1.0, 0.02, 0.1), (1.01, 0.09, 0.1), (1.2, 0.008, 0.1)]) == [
        (1.0, 0.02, 0.1),
        (1.2, 0.008, 0.1),
    ]
    # A grid whose runs start 0.5% after the map's time is compared, at its nearest run: its
    # 0.0210 +- 0.0038 against the map's 0.0929 +- 0.0172 (2 * hypot = 0.035 apart at least).
    grid = [(8, 0.410, 0.0210, 0.0038), (32, 0.6, 0.005, 0.001)]
    r = _readings([(2, 0.408, 0.0929, 0.0172)], grid)
    row = r["equal_time"][0]
    assert row["grids"]["grid_32"] == 0.0210 and row["grid_nearest_run"]["grid_32"] == 0.410
    assert row["most_accurate"] == "grid_32"
    assert "grid_32 0.021 (its run at 0.41 s)" in _printed(r)


def test_a_grid_whose_runs_stop_within_noise_of_the_error_is_still_compared():
    # A fresh session's beer run: the map's 0.00481 +- 0.0011 at 0.3615 s; grid_32's last run
    # 0.00488 +- 0.00111 at 0.355 s, just above it, reaches it past its runs by its noise at
    # 0.355 * 0.00488 / 0.00481 = 0.3602 s; grid_64 reaches it along its runs near 0.41 s. All
    # three within the band (grid_32's time to 2 standard errors below the map's error is
    # 1.01 s): a tie of the three, where grid_32 was left out and grid_64 named fastest before.
    r = _readings2(
        [(32, 0.3615, 0.00481, 0.0011)],
        [(8, 0.2, 0.02, 0.004), (32, 0.355, 0.00488, 0.00111)],
        [(8, 0.25, 0.018, 0.0035), (32, 0.43, 0.0045, 0.001)],
    )
    row = r["equal_error"][0]
    assert row["grids"]["grid_32"] is None
    assert row["grids_past_runs"]["grid_32"] == pytest.approx(0.355 * 0.00488 / 0.00481)
    assert row["fastest"] is None and row["tied"][0] == "grid_32"
    assert set(row["tied"]) == {"grid_32", "particlemap", "grid_64"}
    assert "grid_32 0.36 s past its runs (its noise ~ 1/spp)" in _printed(r)


def test_a_grid_whose_runs_all_end_before_the_maps_time_is_read_past_them():
    # A fresh session's random case: grid_32's runs (0.5 s, 0.01; 0.85 s, 0.005, all noise)
    # end before the band's times around the map's 1.0 s (0.909-1.1 s); unread, the map was
    # "most accurate" at equal time (over grid_64) while grid_32 was "fastest" at equal error.
    # Read past its last run by its noise: 0.005 * 0.85 / 1.0 = 0.00425 at 1.0 s, and at worst
    # 0.005 * 0.85 / 0.909 = 0.00468 +- 5%: beyond 2 standard errors below the map's 0.02 +-
    # 0.001 and grid_64's best in the band (0.0449 at 1.1 s): grid_32 at both.
    grid_32 = [(4, 0.5, 0.01, 0.0005), (8, 0.85, 0.005, 0.00025)]
    r = _readings2([(8, 1.0, 0.02, 0.001)], grid_32, [(4, 0.95, 0.05, 0.0025), (8, 1.9, 0.03, 0.0015)])
    row = r["equal_time"][0]
    assert row["grids"]["grid_32"] is None
    assert row["grids_past_runs"]["grid_32"] == pytest.approx(0.005 * 0.85)
    assert row["most_accurate"] == "grid_32"
    assert r["equal_error"][0]["fastest"] == "grid_32"
    assert "grid_32 0.00425 past its runs (its noise ~ 1/spp)" in _printed(r)
    runs = [_config("grid_32", *g) for g in grid_32]
    v, se = compare._error_past_runs(runs, 1.7, "render_seconds", "relmse", "value")
    assert v == pytest.approx(0.0025) and se == pytest.approx(0.000125)  # twice the time, half the noise


def test_a_grid_is_read_past_the_end_of_its_own_line():
    # A third session's fuzz: the grid's 4-spp run (0.2791 s, 0.1056) is slower and worse than
    # its 2-spp run (0.1714 s, 0.0874 +- 0.00087), so its line ends at the 2-spp run; its noise
    # model must start there, not at the dropped 4-spp run (past the map's 0.2713 s, which left
    # the grid unread). From the 2-spp run, all noise: 0.0874 * 0.1714 / 0.2713 = 0.0552 at the
    # map's time, 0.0607 at worst (0.2466 s), far below the map's 0.319 +- 0.016: the grid wins.
    r = _readings([(1, 0.2713, 0.319, 0.016)], [(2, 0.1714, 0.0874, 0.00087), (4, 0.2791, 0.1056, 0.001)])
    row = r["equal_time"][0]
    assert row["grids_past_runs"]["grid_32"] == pytest.approx(0.0874 * 0.1714 / 0.2713)
    assert row["most_accurate"] == "grid_32"


def test_the_shared_load_is_taken_out_of_the_band():
    # Total time where the scene's load (0.9 s, in every total) swamps the renders: the map's
    # 8-spp run 1.0 s in all (0.1 s of render), relMSE 0.08 +- 0.004; the grid's set-up 0.93 s
    # (the load and 0.03 s of voxelising), its 1-spp run 0.95 s (0.09), its 16-spp run 0.96 s
    # (0.0044 +- 0.00005, all noise). With 10% on the whole 1.0 s the grid's 1-spp run falls in
    # the band and reads a tie. On the 0.1 s not shared the band is 0.091-0.11 s, past the
    # grid's runs (0.05, 0.06 s): read on by its noise, 0.0044 * 0.03 / (0.091 - 0.03) = 0.00217
    # at worst, far below the map's 0.08: the grid wins.
    def run(method, spp, setup, render, e, se):
        c = _config(method, spp, render, e, se)
        return c | {"setup_seconds": setup, "total_seconds": setup + render}

    configs = [run("particlemap", 8, 0.9, 0.1, 0.08, 0.004)]
    configs += [run("grid_32", 1, 0.93, 0.02, 0.09, 0.009), run("grid_32", 16, 0.93, 0.03, 0.0044, 0.00005)]
    methods = {"particlemap": {"load_seconds": 0.9}, "grid_32": {"resolution_arg": 32}}
    r = compare.readings(configs, methods, "relmse", "total")
    assert r["shared_seconds"] == 0.9
    row = r["equal_time"][0]
    assert row["seconds"] == 1.0 and row["most_accurate"] == "grid_32"
    assert row["grids_past_runs"]["grid_32"] == pytest.approx(0.0044 * 0.03 / 0.07)
    # Equal error: 0.08 reached between its runs, log-log on the unshared 0.05 and 0.06 s.
    reach = 0.9 + 0.05 * 1.2 ** (math.log(0.08 / 0.09) / math.log(0.0044 / 0.09))
    assert r["equal_error"][0]["fastest"] == "grid_32"
    assert r["equal_error"][0]["grids"]["grid_32"] == pytest.approx(reach)
    # Without the load recorded (nothing known to be shared): the tie.
    r = compare.readings(configs, {"particlemap": {}, "grid_32": {"resolution_arg": 32}}, "relmse", "total")
    assert r["shared_seconds"] == 0.0 and r["equal_time"][0]["most_accurate"] is None


def test_a_rival_reached_by_its_first_run_may_be_quicker_still():
    # bench_compare's smoke (k2 = 30) at total time: the map's 4-spp run 2.367 s of shared load
    # + 0.088 s, relMSE 0.0548 +- 0.0067; the grid's set-up 2.394 s, its 4-spp run 0.070 s more
    # (0.0433 +- 0.005), already below the map's error + 2 standard errors (0.0548 + 2 *
    # hypot(0.0067, 0.1155 * 0.0548) = 0.0732). Its first run only bounds its time from above:
    # by its noise 4 * 0.0433 / 0.0732 = 2.37 spp would do, and its render time, affine through
    # its 4- and 16-spp runs (0.006 s a sample over 0.046 s), 0.070 - 0.006 * (4 - 2.37) =
    # 0.060 s: 2.454 s, 0.087 s past the load, 0.079 s over the band's 1.1, against the map's
    # 0.088 s: a tie, where the first run's 0.097 s / 1.1 = 0.0882 s read "the map is faster" by
    # 0.2 ms. (In proportion to spp, 1 spp would have cost 0.0175 s: no overhead, a rival made
    # quicker than it can be.)
    def run(method, spp, setup, render, e, se):
        return _config(method, spp, render, e, se) | {"setup_seconds": setup, "total_seconds": setup + render}

    configs = [run("particlemap", 4, 2.367, 0.088, 0.0548, 0.0067)]
    configs += [run("particlemap", 16, 2.367, 0.186, 0.0131, 0.0015)]
    configs += [run("grid_32", 4, 2.394, 0.070, 0.0433, 0.005), run("grid_32", 16, 2.394, 0.142, 0.0111, 0.0012)]
    methods = {"particlemap": {"load_seconds": 2.367}, "grid_32": {"resolution_arg": 32}}
    row = compare.readings(configs, methods, "relmse", "total")["equal_error"][0]
    assert row["grids"]["grid_32"] == pytest.approx(2.464)  # (its first run: the point estimate)
    assert row["fastest"] is None and row["tied"] == ["particlemap", "grid_32"]
    b = compare._before_runs(configs[2:], 0.0732, "total_seconds", "relmse", "value")
    assert b == pytest.approx(2.394 + 0.070 - (0.072 / 12) * (4 - 4 * 0.0433 / 0.0732))
    # One run only: in proportion to spp.
    b = compare._before_runs(configs[2:3], 0.0732, "total_seconds", "relmse", "value")
    assert b == pytest.approx(2.394 + 0.070 * 0.0433 / 0.0732)


def test_a_tie_leaves_out_a_rival_the_others_beat_by_far():
    # The third session's fuzz: grid_64 reaches the map's 0.01 +- 0.0005 in 3.3 s (its 16-spp
    # run), against the map's 4.7 s, but its bias holds it at 0.0095: 2 standard errors below
    # the map's error it never gets, so it can beat no one. grid_32 needs 40 s * 3 = 120 s (its
    # last run, 0.03, all noise). The tie is grid_64 and the map; grid_32, which the map beats
    # by far (its 98 s / 1.1 to 0.0122 against 4.7 s), is left out of it, where before every
    # rival the point winner could not beat was "tied", however slow.
    r = _readings2([(8, 4.7, 0.01, 0.0005)], [(4, 10.0, 0.1, 0.01), (16, 40.0, 0.03, 0.003)], [])
    configs = [_config("particlemap", 8, 4.7, 0.01, 0.0005)]
    configs += [_config("grid_32", *g) for g in [(4, 10.0, 0.1, 0.01), (16, 40.0, 0.03, 0.003)]]
    configs += [_config("grid_64", *g) for g in [(4, 1.0, 0.03, 0.003), (16, 3.3, 0.01, 0.0005)]]
    configs[-1]["metrics"]["relmse"] |= {"noise": 0.0005, "bias": 0.0095}
    methods = {"particlemap": {}, "grid_32": {"resolution_arg": 32}, "grid_64": {"resolution_arg": 64}}
    row = compare.readings(configs, methods, "relmse", "render")["equal_error"][0]
    assert row["grids"]["grid_64"] == pytest.approx(3.3) and row["grids_past_runs"]["grid_32"] == pytest.approx(120)
    assert row["fastest"] is None and row["tied"] == ["grid_64", "particlemap"]
    assert r["equal_error"][0]["fastest"] == "particlemap"  # (grid_32 alone: the map, outright)


def test_grids_tied_among_themselves_are_said_to_beat_the_map():
    # Two grids 5% apart in time (a tie between them within the 10% band), each with relMSE
    # 0.001 at the map's 2 s against the map's 0.02 +- 0.0002: no single winner, but the map is
    # beaten beyond the band, and the printed line says so.
    a = [(4, 0.5, 0.004, 0.00004), (64, 8.0, 0.00025, 0.0000025)]
    runs = {"grid_32": a, "grid_64": [(s, t * 1.05, e, se) for s, t, e, se in a]}
    configs = [_config("particlemap", 16, 2.0, 0.02, 0.0002)]
    configs += [_config(g, *r) for g, rs in runs.items() for r in rs]
    methods = {"particlemap": {}, "grid_32": {"resolution_arg": 32}, "grid_64": {"resolution_arg": 64}}
    r = compare.readings(configs, methods, "relmse", "render")
    row = r["equal_time"][0]
    assert row["most_accurate"] is None and row["tied"] == ["grid_32", "grid_64"]
    buf = io.StringIO()
    compare.print_readings(r, methods, out=buf)
    text = buf.getvalue()
    assert "grid_32, grid_64 (the point estimates favour grid_32); each beats the particlemap beyond it" in text


def _bench_compare(monkeypatch):
    import importlib.util

    scripts = Path(__file__).resolve().parent.parent / "scripts"
    monkeypatch.syspath_prepend(str(scripts))
    spec = importlib.util.spec_from_file_location("bench_compare", scripts / "bench_compare.py")
    bc = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_compare", bc)  # (its dataclasses look themselves up)
    spec.loader.exec_module(bc)
    return bc


def _cell(pm, grids):
    """A bench_compare cell from (spp, seconds, relMSE, se) runs of the map and of each grid."""
    configs = []
    for method, runs in {"particlemap": pm, **grids}.items():
        for spp, t, e, se in runs:
            m = {"value": e, "se": se, "noise": e, "noise_se": se, "bias": 0.0, "bias_se": se, "reference": 0.0}
            configs.append(
                {"method": method, "spp": spp, "render_seconds": t, "setup_seconds": 0.0, "total_seconds": t}
                | {"metrics": {"relmse": m}, "relmse_bias_z": 0.0}
            )
    methods = {"particlemap": {"memory_bytes": 1}} | {
        g: {"resolution_arg": int(g[4:]), "memory_bytes": 1} for g in grids
    }
    cell = {"configurations": configs, "methods": methods}
    cell["readings"] = {"render": compare.readings(configs, methods, "relmse", "render")}
    return cell


def test_bench_compare_counts_a_tie_among_grids_as_a_grid_win(monkeypatch):
    # Two grids 5% apart in time (within the 10% band: tied with each other), both 20x below
    # the map's relMSE at its time (error ~ 1 / t: 0.004 at 0.5 s, so 0.001 at 2 s, against the
    # map's 0.02 +- 0.0002): the grids beat the map beyond the band, and the reading counts for
    # the grids, named by the point estimates' choice without the tie mark.
    bc = _bench_compare(monkeypatch)
    a = [(4, 0.5, 0.004, 0.00004), (64, 8.0, 0.00025, 0.0000025)]
    b = [(s, t * 1.05, e, se) for s, t, e, se in a]
    cell = _cell([(16, 2.0, 0.02, 0.0002)], {"grid32": a, "grid64": b})
    s = bc.summarise(cell)
    row = s["equal_time_render"][0]
    assert row["most_accurate_model"] is None and row["tied_model"] == ["grid32", "grid64"]
    assert bc.verdict(row, "most_accurate_model") == "grid"
    assert bc._winners(s["equal_time_render"], "most_accurate_model") == "g32"
    assert bc.verdict(s["equal_error_render"][0], "fastest_model") == "grid"
    # The map as accurate as the grids at its time (0.001 +- 0.0002 against 0.001): a tie that
    # includes the map, marked '~'.
    cell = _cell([(16, 2.0, 0.001, 0.0002)], {"grid32": a, "grid64": b})
    s = bc.summarise(cell)
    row = s["equal_time_render"][0]
    assert "particlemap" in row["tied_model"] and bc.verdict(row, "most_accurate_model") == "tie"
    assert bc._winners(s["equal_time_render"], "most_accurate_model").startswith("~")
    counts = bc.tally([{"status": "ok", "summary": s | {"equal_time_total": [], "equal_error_total": []}}])
    assert counts["top_spp"]["render"]["tie"] >= 1 and counts["top_spp"]["render"]["map"] == 0


def _printed(r) -> str:
    import io

    buf = io.StringIO()
    compare.print_readings(r, {"particlemap": {}, "grid_32": {"resolution_arg": 32}}, out=buf)
    return buf.getvalue()


# -- pm-compare end to end on a tiny scene --------------------------------------------------------

TINY = """<scene version="3.0.0">
    <default name="spp" value="8"/>
    <default name="res" value="16"/>
    <default name="scale" value="20"/>
    <integrator type="volpath"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0.3, 2.2" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/></film>
    </sensor>
    <medium type="particlemap" id="gas">
        <string name="filename" value="gas.npy"/>
        <float name="k2" value="40"/>
        <float name="scale" value="$scale"/>
        <rgb name="albedo" value="0.8, 0.8, 0.8"/>
        <phase type="hg"><float name="g" value="0.3"/></phase>
    </medium>
    <shape type="cube">
        <transform name="to_world"><scale value="0.6"/></transform>
        <bsdf type="null"/>
        <ref name="interior" id="gas"/>
    </shape>
    <emitter type="directional"><vector name="direction" value="0.3, -1, -0.4"/>
        <rgb name="irradiance" value="3"/></emitter>
    <emitter type="constant"><rgb name="radiance" value="0.3"/></emitter>
</scene>
"""
ARGS = ["--resolutions", "8,16", "--spp-list", "2,8", "--reference-spp", "32", "-q"]
# A second particlemap medium, the first's twin, in a cube of its own: Mitsuba 3.9's loaded
# scene then shows one particlemap medium where the XML holds two (measured, stop 46).
_MEDIUM = TINY[TINY.index("    <medium") : TINY.index("</medium>") + len("</medium>")]
TWO_MEDIA_TAIL = (
    _MEDIUM.replace('id="gas"', 'id="gas2"')
    + """
    <shape type="cube">
        <transform name="to_world"><scale value="0.6"/><translate x="1.5"/></transform>
        <bsdf type="null"/>
        <ref name="interior" id="gas2"/>
    </shape>
</scene>
"""
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, registered):
    d = tmp_path_factory.mktemp("compare")
    rng = np.random.default_rng(3)
    c = rng.uniform(-0.25, 0.25, (4, 3))
    pts = c[rng.integers(0, 4, 1200)] + rng.normal(0, 0.06, (1200, 3))
    np.save(d / "gas.npy", np.clip(pts, -0.5, 0.5).astype(np.float32))
    (d / "tiny.xml").write_text(TINY)
    return d / "tiny.xml"


@pytest.fixture
def renders(monkeypatch):
    """Every render pm-compare makes: (spp, seed) of each render_passes call."""
    calls = []
    real = compare.render_passes

    def spy(scene, spp, **kw):
        calls.append((spp, kw["seed"]))
        return real(scene, spp, **kw)

    monkeypatch.setattr(compare, "render_passes", spy)
    return calls


@pytest.fixture(scope="module")
def full(tiny, tmp_path_factory):
    """One full run: particle map and grids at 8 and 16 cells, 2 and 8 spp, a made reference."""
    out = tmp_path_factory.mktemp("full")
    assert compare.main([str(tiny), "-o", str(out), *ARGS]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_compare_writes_results_images_and_chart(full):
    out, res = full
    assert set(res["methods"]) == {"particlemap", "grid8", "grid16"}
    assert res["spp_list"] == [2, 8] and res["resolutions"] == [8, 16]
    assert len(res["configurations"]) == 6 and len(set(res["seeds"])) == 2
    pm = res["methods"]["particlemap"]
    assert pm["particles"] == 1200 and pm["particle_map_bytes"] == 64 * (1200 // 2 + 1)  # the fast tree
    assert pm["positions_bytes"] == 0  # never traversed: the tree holds the only device copy
    assert pm["memory_bytes"] == pm["particle_map_bytes"] + pm["density_bytes"] + pm["positions_bytes"]
    for g in ("grid8", "grid16"):
        m = res["methods"][g]
        x, y, z = m["resolution"]
        assert max(m["resolution"]) == int(g[4:]) and m["memory_bytes"] == 4 * x * y * z
        assert m["voxelize_seconds"] > 0 and m["load_seconds"] > 0
    for c in res["configurations"]:
        for metric in ("rmse", "relmse", "flip"):
            f = c["metrics"][metric]
            assert f["value"] > 0 and f["se"] > 0 and f["noise"] > 0 and "bias" in f
        rel = c["metrics"]["relmse"]
        assert rel["value"] == pytest.approx(rel["noise"] + rel["bias"] + rel["reference"])
        assert c["render_seconds"] > 0 and c["total_seconds"] > c["render_seconds"]
        assert len(c["render_seconds_seeds"]) == 2
        img, names, header = read_exr(c["diff"])
        assert names == ["R", "G", "B", "flip"] and img.shape == (16, 16, 4)
        assert header["method"] == c["method"] and header["spp"] == c["spp"]
        assert header["relmse"] == pytest.approx(rel["value"], rel=1e-6)
        assert (out / "images" / f"{c['method']}_spp{c['spp']}.png").stat().st_size > 0
    # Noise falls with spp (4x the samples: about a quarter of the variance). Its estimate from
    # two seeds over 256 pixels of a max_depth 3 render is heavy-tailed: measured 8-spp/2-spp
    # ratios 0.33-0.50 (particle map) and 0.50-0.59 (grids) over two builds whose random streams
    # differed, so the bound is 0.75.
    by = {(c["method"], c["spp"]): c["metrics"]["relmse"]["noise"] for c in res["configurations"]}
    for m in res["methods"]:
        assert by[(m, 8)] < 0.75 * by[(m, 2)], (m, by)
    assert res["reference"]["source"] == "made" and res["reference"]["spp"] == 32
    assert "block" in res["notes"]["uncertainty"] and "bias2" in res["notes"]["rmse"]
    r = res["readings"]
    assert r["metric"] == "relmse" and len(r["equal_time"]) == 2 and len(r["equal_error"]) == 2
    assert set(r["coarsest_grid_within_noise"]) == {"2", "8"}
    assert r["pareto_front"] and all(p["method"] in res["methods"] for p in r["pareto_front"])
    png = (out / "chart.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    ref, names, _ = read_exr(out / "reference.exr")
    assert names == ["R", "G", "B"] and ref.shape == (16, 16, 3) and ref.mean() > 0


def test_compare_resumes_without_rendering(full, tiny, renders, capsys):
    out, before = full
    assert compare.main([str(tiny), "-o", str(out), *ARGS]) == 0
    assert renders == []  # every run and the reference are on disk
    after = json.loads((out / "results.json").read_text())
    assert [c["metrics"] for c in after["configurations"]] == [c["metrics"] for c in before["configurations"]]
    # The times too, setup included (the scene's load was measured again, and every equal-time
    # figure moved with it).
    assert [c["total_seconds"] for c in after["configurations"]] == [
        c["total_seconds"] for c in before["configurations"]
    ]
    assert "At equal time" in capsys.readouterr().out


def test_compare_renders_afresh_after_a_code_change(full, tiny, renders, monkeypatch):
    """The cache is keyed on pm_medium's source: another build must not read this one's renders
    (it did, keyed on the version number alone, which changes only at releases)."""
    out, _ = full
    monkeypatch.setattr(compare, "source_digest", lambda: "another build")
    assert compare.main([str(tiny), "-o", str(out), *ARGS]) == 0
    # The reference's two halves, then 3 methods x 2 spp x 2 seeds.
    assert len(renders) == 2 + 3 * 2 * 2


def test_compare_resumes_after_an_interrupt(tiny, tmp_path, monkeypatch):
    real = compare.render_passes
    calls = []

    def interrupting(scene, spp, **kw):
        calls.append(spp)
        if len(calls) == 5:  # the two reference halves and two runs are done
            raise KeyboardInterrupt
        return real(scene, spp, **kw)

    monkeypatch.setattr(compare, "render_passes", interrupting)
    args = [str(tiny), "-o", str(tmp_path), "--resolutions", "8", "--spp-list", "2,4", "--reference-spp", "8", "-q"]
    assert compare.main(args) == 130
    assert len(list(tmp_path.glob("runs/*/*.json"))) == 2
    assert len(list(tmp_path.glob("reference/*.exr"))) == 1
    calls.clear()
    monkeypatch.setattr(compare, "render_passes", lambda *a, **k: (calls.append(a[1]), real(*a, **k))[1])
    assert compare.main(args) == 0
    assert len(calls) == 2 * 2 * 2 - 2  # the runs not done, nothing else
    # More spp later: only the new ones render.
    calls.clear()
    assert compare.main(args[:-3] + ["--spp-list", "2,4,8", "--reference-spp", "8", "-q"]) == 0
    assert calls == [8, 8, 8, 8]


def test_regression_mode_exit_codes(full, tiny, tmp_path, renders, capsys):
    """Only the particle map renders (two seeds at the scene's spp); exit 0 under the threshold,
    1 above it with the metric, its value and the difference image named."""
    ref = full[0] / "reference.exr"
    base = [str(tiny), "--reference", str(ref), "-q"]
    assert compare.main(base + ["-o", str(tmp_path / "a"), "--threshold", "relmse=0.5", "--threshold", "flip=0.9"]) == 0
    out = capsys.readouterr().out
    assert "PASS relmse = " in out and "flip = " in out
    assert renders == [(8, 0), (8, 1)]  # the scene's 8 spp, two seeds, no grids
    res = json.loads((tmp_path / "a" / "results.json").read_text())
    assert set(res["methods"]) == {"particlemap"} and res["passed"] is True
    assert res["reference"]["source"] == "given"
    rc = compare.main(base + ["-o", str(tmp_path / "a"), "--threshold", "relmse=1e-9"])
    out = capsys.readouterr().out
    assert rc == 1
    line = next(x for x in out.splitlines() if "FAIL" in x)
    value = float(line.split("relmse = ")[1].split()[0])
    diff = line.split("difference image: ")[1].strip()
    assert value > 1e-9 and (tmp_path / "a" / "diff" / "particlemap_spp8.exr").samefile(diff)
    assert json.loads((tmp_path / "a" / "results.json").read_text())["passed"] is False


def test_regression_mode_catches_a_changed_scene(tiny, tmp_path):
    """The bias figures tell a changed gas (scale 20 -> 30) from the same one at the same noise.
    Measured over 10 seeds (16x16, 32 spp, against a 1024-spp particle-map render): the same
    scene gave relmse_bias <= 1.3e-4 and flip_bias <= 2.6e-3; scale 30 gave relmse_bias >=
    9.6e-4 and flip_bias >= 1.05e-2 (scale 26: >= 3.1e-4 and >= 6.5e-3). Thresholds 5e-4 and
    6e-3."""
    import mitsuba as mi

    from pm_medium.tools.exr import write_exr
    from pm_medium.tools.render import render_passes

    r = render_passes(mi.load_file(str(tiny)), 1024, passes=1, seed=999, progress=False)
    ref = write_exr(tmp_path / "ref.exr", r.pixels, r.channels)
    base = [
        str(tiny),
        "--reference",
        str(ref),
        "--spp",
        "32",
        "--seed",
        "40",
        "-q",
        "--threshold",
        "relmse_bias=5e-4",
        "--threshold",
        "flip_bias=6e-3",
    ]
    assert compare.main(base + ["-o", str(tmp_path / "same")]) == 0
    assert compare.main(base + ["-o", str(tmp_path / "denser"), "-D", "scale=30"]) == 1
    res = json.loads((tmp_path / "denser" / "results.json").read_text())
    assert res["passed"] is False and res["spp_list"] == [32]


def test_bad_flags_and_inputs(tiny, tmp_path, full, capsys):
    nogas = tmp_path / "nogas.xml"
    nogas.write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    small = tmp_path / "small.exr"
    from pm_medium.tools.exr import write_exr

    write_exr(small, np.zeros((4, 4, 3), np.float32))
    # (an all-black reference: HDR-FLIP aborted the process, exit 134; and two media in one scene)
    black = tmp_path / "black.exr"
    write_exr(black, np.zeros((16, 16, 3), np.float32))
    two = tiny.parent / "two.xml"  # (beside gas.npy)
    two.write_text(tiny.read_text().replace("</scene>", TWO_MEDIA_TAIL))
    (tmp_path / "empty").mkdir()  # the same scene, its gas emptied: it loads, but has nothing to compare
    (tmp_path / "empty" / "tiny.xml").write_text(tiny.read_text())
    np.save(tmp_path / "empty" / "gas.npy", np.zeros((0, 3), np.float32))
    s = str(tiny)
    cases = [
        ([s, "--spp-list", "0,4"], "--spp-list: 0 is out of range"),
        ([s, "--spp-list", "4,x"], "'x' is not one"),
        ([s, "--spp", "4", "--spp-list", "4"], "not both"),
        ([s, "--resolutions", "5000"], "--resolutions: 5000"),
        ([s, "--threshold", "speed=1"], "METRIC one of rmse"),
        ([s, "--threshold", "relmse=-1"], "--threshold relmse: value '-1'"),
        ([s, "--reference", str(tmp_path / "none.exr")], "reference image not found"),
        ([s, "--reference", str(small)], "4x4 pixels, but the scene renders 16x16"),
        ([s, "--reference-spp", "1"], "--reference-spp must be >= 2"),
        ([s, "--integrator", "lowalbedo"], "lowalbedo's sigmoid mode renders only particlemap"),
        ([s, "--integrator", "nosuch"], "--integrator 'nosuch'"),
        ([s, "--integrator", "volpath:max_depth"], "is not key=value"),
        # (the last one silently won)
        ([s, "--integrator", "volpath:max_depth=2,max_depth=8"], "'max_depth' is given twice"),
        ([s, "--reference", str(black)], "the given reference is black (no pixel above 0)"),
        ([s, "--seed", "-2"], "--seed must be an integer in [0, 2147483646]"),
        ([str(nogas)], "needs exactly one particlemap medium"),
        ([str(tmp_path / "empty" / "tiny.xml")], "its particlemap medium holds no particles: nothing to compare"),
        ([str(tmp_path / "none.xml")], "scene file not found"),
    ]
    for argv, words in cases:
        assert compare.main(argv + ["-o", str(tmp_path / "o"), "-q"]) == 2, argv
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "o" / "runs").exists() or not any((tmp_path / "o" / "runs").rglob("*.exr"))
    # A given reference with NaN or Inf pixels: exit 3 (non-finite), before anything renders (it
    # rendered everything, then failed in a TypeError writing the diff's header).
    for value in (np.nan, np.inf):
        bad = np.asarray(read_exr(full[0] / "reference.exr")[0][..., :3], np.float32).copy()
        bad[3, 5, 1] = value
        write_exr(tmp_path / "bad.exr", bad)
        assert compare.main([s, "--reference", str(tmp_path / "bad.exr"), "-o", str(tmp_path / "b"), "-q"]) == 3
        err = capsys.readouterr().err
        assert "bad.exr: 1 non-finite pixel values in the given reference" in err and "Traceback" not in err
        assert not (tmp_path / "b" / "runs").exists() or not any((tmp_path / "b" / "runs").rglob("*.exr"))
    # Two particlemap media: the voxeliser's refusal, as a usage error (it was a traceback, exit 1).
    assert compare.main([str(two), "--resolutions", "8", "--spp-list", "2", "-o", str(tmp_path / "t"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "exactly one particlemap medium" in err and "Traceback" not in err
    # An output folder that cannot be made (under a file): named, no traceback.
    assert compare.main([s, "-o", str(small / "o"), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"-o {small / 'o'}: cannot make the folder (Not a directory)" in err and "Traceback" not in err
    # lowalbedo is fine where no grid is rendered (regression mode).
    assert (
        compare.main(
            [
                s,
                "--integrator",
                "lowalbedo:attenuation=beer",
                "--reference",
                str(full[0] / "reference.exr"),
                "--threshold",
                "flip=1",
                "-o",
                str(tmp_path / "la"),
                "-q",
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "la" / "results.json").read_text())
    assert res["integrator"].startswith("LowAlbedoIntegrator[attenuation = beer")
    # Its beer mode renders grids too, so it compares them.
    assert (
        compare.main(
            [
                s,
                "--integrator",
                "lowalbedo:attenuation=beer,steps=16",
                "--resolutions",
                "8",
                "--spp-list",
                "2",
                "--reference-spp",
                "4",
                "-o",
                str(tmp_path / "lag"),
                "-q",
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "lag" / "results.json").read_text())
    grid = [c for c in res["configurations"] if c["method"] == "grid8"]
    assert len(grid) == 1 and np.isfinite(grid[0]["metrics"]["rmse"]["value"])
    # The grid's gas is rendered: its error is the particle map's order (measured 0.017 against
    # 0.020, both noise at 2 spp), where a grid scene without its gas would be off by the gas.
    pm = [c for c in res["configurations"] if c["method"] == "particlemap"][0]
    assert grid[0]["metrics"]["rmse"]["value"] < 2.0 * pm["metrics"]["rmse"]["value"]
