"""Image error split into Monte Carlo noise and bias, with uncertainties (numpy; FLIP optional).

The setting: a method (a renderer, a medium) renders the same image twice with independent seeds,
X1 and X2, and is compared with a reference R. Per pixel and channel, with b = E[X] - E[R] the
method's bias, s^2 = Var[X] its noise and v = Var[R] the reference's own noise:

    E[(X1 - R)^2]            = b^2 + s^2 + v          (the error of one render: MSE)
    E[(X1 - X2)^2] / 2       = s^2                    (the noise of one render)
    E[(X1 - R)(X2 - R)]      = b^2 + v                (the bias, plus the reference's noise)

averaged over the pixels and channels. When the reference was itself rendered as two
independent halves Ra, Rb (R their mean), v is estimated by (Ra - Rb)^2 / 4 and taken off; for a
reference given as one image v is unknown and counted as 0 (so a noisy reference shows up as
bias). All three estimators are unbiased, and MSE = noise + bias^2 + reference noise holds for
the estimates exactly (not only in expectation); the bias^2 estimate can come out negative when
the bias is small against the noise: it is reported signed, with its standard error.

relMSE is the same with each pixel and channel weighted by 1 / (R^2 + 0.01), as is usual for
renders (Rousselle et al. 2011 and after): errors relative to the reference's brightness.

Uncertainty: every quantity above is a mean over pixels of a per-pixel term, and pixel noise is
correlated over a few pixels (reconstruction filters spread a sample over neighbours, a bias is
smooth), so standard errors come from blocks of pixels: the image is cut into b x b blocks (8,
or smaller so there are at least 16), and the standard error of the mean is the cluster-robust
one, sqrt(K / (K - 1) sum_k (S_k - n_k m)^2) / N for K blocks of n_k pixels with term sums S_k,
N pixels and mean m: the large-sample limit of a block bootstrap of the mean, without its
resampling noise. RMSE figures are square roots of those means; their standard errors follow by
the delta method, se(sqrt(m)) = se(m) / (2 sqrt(m)). Checked on synthetic images with known
noise and bias (tests/test_compare.py): the estimates average to the truth and their z-scores
have sd 0.87-0.97 with independent pixel noise (the bias^2 error is a little conservative where
the bias varies over the image: that variation counts as spread); with noise correlated over 3
pixels the 8x8 blocks gave sd 1.23, where per-pixel errors would give 2.1.

FLIP (NVIDIA's perceptual difference, the ``flip-evaluator`` package, HDR mode on linear RGB, the
exposure range taken from the reference and kept for every comparison) is not a squared error
and does not add up, so its split is a reading, not an identity:

    flip        mean of FLIP(R, X1) and FLIP(R, X2): what one render looks like next to the
                reference;
    flip_noise  FLIP(X1, X2): how different two renders look from noise alone, the level at which
                a render is "within noise";
    flip_bias   FLIP(R, (X1 + X2) / 2): the seed-averaged image against the reference. Averaging
                halves the noise variance, so this is still partly noise; a bias that matters
                shows as flip_bias near or above flip_noise.

Each FLIP figure is a mean of a per-pixel error map, with a block standard error as above.
"""

from __future__ import annotations

import math

import numpy as np

#: The relMSE regulariser: weight 1 / (R^2 + REL_EPS).
REL_EPS = 1e-2
#: Default block side, pixels; and the fewest blocks wanted.
BLOCK = 8
MIN_BLOCKS = 16

#: Metric names the thresholds and readings accept, and where they are in ``split``'s result.
METRICS = {
    "rmse": ("rmse", "value"),
    "rmse_noise": ("rmse", "noise"),
    "rmse_bias": ("rmse", "bias"),
    "relmse": ("relmse", "value"),
    "relmse_noise": ("relmse", "noise"),
    "relmse_bias": ("relmse", "bias"),
    "flip": ("flip", "value"),
    "flip_noise": ("flip", "noise"),
    "flip_bias": ("flip", "bias"),
}


def metric_value(result: dict, name: str) -> float:
    """The figure ``name`` (a key of ``METRICS``) from a ``split`` result."""
    group, key = METRICS[name]
    return float(result[group][key])


def block_size(height: int, width: int, block: int = BLOCK, min_blocks: int = MIN_BLOCKS) -> int:
    """The block side for an image: ``block``, halved until there are ``min_blocks`` blocks (or
    the block is one pixel)."""
    b = max(1, int(block))
    while b > 1 and math.ceil(height / b) * math.ceil(width / b) < min_blocks:
        b //= 2
    return b


def block_mean_se(term: np.ndarray, block: int) -> tuple[float, float]:
    """Mean of an (H, W) per-pixel ``term`` and its cluster-robust standard error over
    ``block`` x ``block`` blocks (edge blocks partial); see the module doc."""
    t = np.asarray(term, np.float64)
    h, w = t.shape
    n = t.size
    m = float(t.mean())
    bh, bw = math.ceil(h / block), math.ceil(w / block)
    pad = np.zeros((bh * block, bw * block))
    cnt = np.zeros_like(pad)
    pad[:h, :w] = t
    cnt[:h, :w] = 1.0
    sums = pad.reshape(bh, block, bw, block).sum((1, 3)).ravel()
    ns = cnt.reshape(bh, block, bw, block).sum((1, 3)).ravel()
    k = sums.size
    if k < 2:
        return m, math.nan
    se = math.sqrt(k / (k - 1) * float(np.sum((sums - ns * m) ** 2))) / n
    return m, se


def _sqrt_se(m: float, se: float) -> tuple[float, float]:
    """sqrt of a non-negative estimate and its delta-method standard error."""
    r = math.sqrt(max(m, 0.0))
    return r, (se / (2.0 * r) if r > 0 else math.nan)


def _as_hwc(a, name) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"{name}: image of shape {a.shape} must be (H, W) or (H, W, C)")
    return a


def squared_split(x1, x2, ref, ref_halves=None, weight=None, block=None) -> dict:
    """MSE of one render, its noise and bias^2 (see the module doc), with standard errors.

    x1, x2: (H, W, C) renders with independent seeds; ref: the reference; ref_halves: (Ra, Rb),
    two independent halves whose mean is ``ref``, or None; weight: (H, W, C) per-pixel weights
    (relMSE's), default 1; block: block side (default ``block_size``).

    Returns dict with mse, noise (s^2), bias2 (b^2, signed), reference (v), each with a ``_se``.
    """
    x1, x2, r = _as_hwc(x1, "x1"), _as_hwc(x2, "x2"), _as_hwc(ref, "reference")
    if not x1.shape == x2.shape == r.shape:
        raise ValueError(f"image shapes differ: {x1.shape}, {x2.shape}, reference {r.shape}")
    wgt = np.ones_like(r) if weight is None else _as_hwc(weight, "weight")
    block = block_size(*r.shape[:2]) if block is None else block
    d1, d2 = x1 - r, x2 - r
    terms = {"mse": 0.5 * (d1 * d1 + d2 * d2), "noise": 0.5 * (x1 - x2) ** 2}
    if ref_halves is not None:
        ra, rb = (_as_hwc(h, "reference half") for h in ref_halves)
        terms["reference"] = 0.25 * (ra - rb) ** 2
    else:
        terms["reference"] = np.zeros_like(r)
    terms["bias2"] = d1 * d2 - terms["reference"]
    out = {"block": int(block)}
    for key, t in terms.items():  # channel mean per pixel, then the block statistics
        out[key], out[key + "_se"] = block_mean_se((t * wgt).mean(axis=2), block)
    return out


def rel_weight(ref, eps: float = REL_EPS) -> np.ndarray:
    """relMSE's per-pixel weight 1 / (R^2 + eps)."""
    r = _as_hwc(ref, "reference")
    return 1.0 / (r * r + eps)


def _rgb(a) -> np.ndarray:
    a = _as_hwc(a, "image")
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    if a.shape[2] != 3:
        raise ValueError(f"FLIP needs 1 or 3 colour channels, got {a.shape[2]}")
    return np.ascontiguousarray(np.maximum(a, 0.0), np.float32)  # HDR-FLIP takes values >= 0


def flip_parameters(ref) -> dict:
    """HDR-FLIP's parameters (exposure range, tone mapper, 67 pixels per degree) as it picks
    them for ``ref``: used for every comparison against it, so the figures are comparable."""
    import flip_evaluator as flip

    r = _rgb(ref)
    _, _, params = flip.evaluate(r, r, "HDR", applyMagma=False, computeMeanError=False)
    return dict(params)


def flip_map(ref, test, params=None) -> np.ndarray:
    """HDR-FLIP's (H, W) error map of ``test`` against ``ref`` (linear RGB)."""
    import flip_evaluator as flip

    m, _, _ = flip.evaluate(
        _rgb(ref), _rgb(test), "HDR", applyMagma=False, computeMeanError=False, parameters=dict(params or {})
    )
    return np.asarray(m, np.float64).reshape(m.shape[0], m.shape[1])


def flip_split(x1, x2, ref, block=None, params=None) -> dict:
    """FLIP of one render, its noise level and the seed-average's FLIP (module doc), with
    standard errors; also the error map of the seed average (``map``, (H, W) in [0, 1])."""
    params = flip_parameters(ref) if params is None else params
    r = _as_hwc(ref, "reference")
    block = block_size(*r.shape[:2]) if block is None else block
    m1, m2 = flip_map(ref, x1, params), flip_map(ref, x2, params)
    mean_img = 0.5 * (_as_hwc(x1, "x1") + _as_hwc(x2, "x2"))
    mb = flip_map(ref, mean_img, params)
    value, value_se = block_mean_se(0.5 * (m1 + m2), block)
    noise, noise_se = block_mean_se(flip_map(x1, x2, params), block)
    bias, bias_se = block_mean_se(mb, block)
    return {
        "value": value,
        "se": value_se,
        "noise": noise,
        "noise_se": noise_se,
        "bias": bias,
        "bias_se": bias_se,
        "map": mb,
        "parameters": {k: (float(v) if isinstance(v, (int, float, np.number)) else v) for k, v in params.items()},
    }


def split(x1, x2, ref, ref_halves=None, flip: bool = True, block=None) -> dict:
    """RMSE, relMSE and FLIP of one render against ``ref``, each split into noise and bias.

    Args: as ``squared_split``; ``flip``: also the FLIP figures (needs ``flip-evaluator``).

    Returns a JSON-ready dict (``METRICS`` names its figures):

    - ``rmse``: value = sqrt(MSE) and se; noise = sqrt(noise variance); bias = sqrt(max(bias^2,
      0)); bias2 (signed) and bias2_se; reference = sqrt(reference noise variance); so
      value^2 = noise^2 + bias2 + reference^2.
    - ``relmse``: value (relMSE of one render), noise, bias (the signed bias^2 estimate),
      reference: squared units, value = noise + bias + reference; each with ``_se``.
    - ``flip``: value, noise, bias, each with ``_se`` (``flip_split``), and its parameters.
    - ``block``, ``pixels``.
    """
    sq = squared_split(x1, x2, ref, ref_halves, None, block)
    rel = squared_split(x1, x2, ref, ref_halves, rel_weight(ref), sq["block"])
    v, v_se = _sqrt_se(sq["mse"], sq["mse_se"])
    n, n_se = _sqrt_se(sq["noise"], sq["noise_se"])
    b, b_se = _sqrt_se(sq["bias2"], sq["bias2_se"])
    r, _ = _sqrt_se(sq["reference"], sq["reference_se"])
    h, w = np.shape(ref)[:2]
    out = {
        "rmse": {
            "value": v,
            "se": v_se,
            "noise": n,
            "noise_se": n_se,
            "bias": b,
            "bias_se": b_se,
            "bias2": sq["bias2"],
            "bias2_se": sq["bias2_se"],
            "reference": r,
        },
        "relmse": {
            "value": rel["mse"],
            "se": rel["mse_se"],
            "noise": rel["noise"],
            "noise_se": rel["noise_se"],
            "bias": rel["bias2"],
            "bias_se": rel["bias2_se"],
            "reference": rel["reference"],
            "reference_se": rel["reference_se"],
        },
        "block": sq["block"],
        "pixels": int(h * w),
    }
    if flip:
        f = flip_split(x1, x2, ref, sq["block"])
        f.pop("map")
        out["flip"] = f
    return _finite_or_none(out)


def bias_below_noise(result: dict, metric: str = "relmse") -> bool:
    """Whether the bias estimate of ``metric`` (rmse, relmse or flip) is below its noise: for the
    squared errors bias^2 < noise variance, for FLIP flip_bias < flip_noise."""
    g = result[metric]
    if metric == "rmse":
        return g["bias2"] < g["noise"] ** 2
    return g["bias"] < g["noise"]


def _finite_or_none(d):
    """NaN -> None, recursively, so the JSON is valid JSON."""
    if isinstance(d, dict):
        return {k: _finite_or_none(v) for k, v in d.items()}
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d
