"""pm-compare: the noise/bias split of its metrics on synthetic images (numpy, known truth), and
the tool end to end on a tiny scene (files, JSON, chart, resume, regression exit codes)."""
from __future__ import annotations

import numpy as np
import pytest

from pm_medium.tools import metrics as M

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
    return sum(p[i:i + h, j:j + w] for i in range(3) for j in range(3)) / 3.0


def test_split_recovers_known_noise_and_bias():
    """300 synthetic pairs X = R + b + N(0, s^2): the estimates average to the truth, and their
    standard errors describe their spread (z-scores with sd near 1; measured 0.87-0.97 for
    these three, the bias^2 one conservative where b varies over the image)."""
    rng = np.random.default_rng(1)
    ref, b = _truth()
    s = 0.1
    truth = {"noise": s * s, "bias2": float(np.mean(b * b)), "mse": s * s + float(np.mean(b * b)),
             "reference": 0.0}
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
    assert np.mean(v) == pytest.approx(0.06 ** 2 / 2, rel=0.05)
    assert abs(np.mean(b2) - true_b2) < 4 * np.std(b2) / np.sqrt(len(b2))
    assert np.mean(b2_single) - true_b2 == pytest.approx(0.06 ** 2 / 2, rel=0.1)


def test_relmse_weights_by_the_reference():
    rng = np.random.default_rng(3)
    ref, b = _truth()
    x1 = ref + b + rng.normal(0, 0.1, ref.shape)
    x2 = ref + b + rng.normal(0, 0.1, ref.shape)
    out = M.split(x1, x2, ref, flip=False)
    w = 1.0 / (ref ** 2 + M.REL_EPS)
    d1, d2 = x1 - ref, x2 - ref
    assert out["relmse"]["value"] == pytest.approx(np.mean(w * 0.5 * (d1 ** 2 + d2 ** 2)))
    assert out["relmse"]["noise"] == pytest.approx(np.mean(w * 0.5 * (x1 - x2) ** 2))
    assert out["relmse"]["bias"] == pytest.approx(np.mean(w * d1 * d2))
    assert out["rmse"]["value"] ** 2 == pytest.approx(out["rmse"]["noise"] ** 2
                                                      + out["rmse"]["bias2"])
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
