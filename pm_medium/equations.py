"""The paper's formulas as small pure functions (Adabala & Manohar 1999, section 2).

Each works on Python floats, numpy arrays and Dr.Jit arrays alike, so tests can evaluate them by
hand and kernels can inline them.
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np


def _exp(x):
    return (
        np.exp(x)
        if isinstance(x, (np.ndarray, np.generic))
        else (math.exp(x) if isinstance(x, (int, float)) else dr.exp(x))
    )


def logistic(x, k1):
    """Eq. 3: f(x) = 2 / (1 + exp(-k1 x)) - 1, mapping a particle count x >= 0 to [0, 1)."""
    return 2.0 / (1.0 + _exp(-k1 * x)) - 1.0


def density(d_nearest, d_farthest, k2, w1):
    """Eq. 4: rho = w1 exp(-k2 d_nearest) + w2 exp(-k2 d_farthest), w2 = 1 - w1; in [0, 1].

    Distances in world units, ``k2`` in inverse world units; infinite distances give 0.
    """
    return w1 * _exp(-k2 * d_nearest) + (1.0 - w1) * _exp(-k2 * d_farthest)


def negligible_radius(k2: float, eps: float) -> float:
    """Distance beyond which both terms of eq. 4 are below ``eps`` of its peak (1): ln(1/eps)/k2."""
    return math.log(1.0 / eps) / k2
