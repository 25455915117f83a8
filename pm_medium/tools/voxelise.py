"""Voxelise a particle-map density into Mitsuba's ``heterogeneous`` + ``gridvolume`` medium.

This is the texture-based approach the paper compares against (its Figure 1, left), and the
reference our renders are checked against: the same eq. 4 density sampled on a grid.
"""
from __future__ import annotations

import time

import mitsuba as mi
import numpy as np

from ..density import ParticleDensity


def voxelise(density: ParticleDensity, resolution: int, bbox=None, chunk: int = 1 << 20):
    """Eq. 4 sampled at the centres of a grid over ``bbox`` (default: the density's box).

    Args:
        density: the ``ParticleDensity`` to sample.
        resolution: cells along the box's longest axis (others in proportion, >= 1).
        bbox: ``mi.ScalarBoundingBox3f`` to cover, world units.
        chunk: query points per kernel launch (bounds memory).

    Returns:
        (grid, bbox, seconds): grid is numpy (z, y, x) float32 of rho in [0, 1], the layout
        ``mi.VolumeGrid`` takes; cell centres sit where Mitsuba's trilinear lookup puts samples.
    """
    t0 = time.perf_counter()
    bbox = bbox or density.bbox
    lo = np.asarray(bbox.min, np.float64)
    ext = np.asarray(bbox.extents(), np.float64)
    res = np.maximum(1, np.ceil(resolution * ext / ext.max()).astype(int))
    rx, ry, rz = (int(v) for v in res)
    n = rx * ry * rz
    out = np.empty(n, np.float32)
    for s in range(0, n, chunk):  # one kernel per chunk, not per voxel
        i = np.arange(s, min(n, s + chunk))
        x, y, z = i % rx, (i // rx) % ry, i // (rx * ry)
        p = lo + (np.stack([x, y, z], 1) + 0.5) * (ext / res)
        p = p.astype(np.float32)
        out[s:s + len(i)] = np.asarray(density.eval(mi.Point3f(p[:, 0], p[:, 1], p[:, 2])))
    return out.reshape(rz, ry, rx), bbox, time.perf_counter() - t0


def grid_medium_dict(grid: np.ndarray, bbox, scale: float, albedo=0.75, phase=None,
                     filter_type: str = "trilinear") -> dict:
    """A ``heterogeneous`` medium dict whose ``gridvolume`` holds ``grid`` over ``bbox``."""
    lo = mi.ScalarPoint3f(bbox.min)
    to_world = mi.ScalarTransform4f().translate(lo).scale(mi.ScalarVector3f(bbox.extents()))
    d = {"type": "heterogeneous", "scale": float(scale),
         "albedo": albedo if isinstance(albedo, (int, float)) else {"type": "rgb", "value": list(albedo)},
         "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(np.ascontiguousarray(grid)[..., None]),
                     "to_world": to_world, "filter_type": filter_type}}
    if phase is not None:
        d["phase"] = phase
    return d


def write_vol(path, grid: np.ndarray, bbox) -> None:
    """Write ``grid`` ((z, y, x) float32) as a Mitsuba .vol file (version 3, float32, 1 channel)."""
    rz, ry, rx = grid.shape
    header = (b"VOL" + bytes([3]) + np.array([1, rx, ry, rz, 1], "<i4").tobytes()
              + np.array(list(bbox.min) + list(bbox.max), "<f4").tobytes())
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(grid, "<f4").tobytes())
