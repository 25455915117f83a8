"""Voxelise a particle-map density into Mitsuba's ``heterogeneous`` + ``gridvolume`` medium.

This is the texture-based approach the paper compares against (its Figure 1, left), and the
reference our renders are checked against: the same eq. 4 density sampled on a grid.

- ``voxelize(medium_or_particles, resolution, ...) -> Voxelization`` (also
  ``pm_medium.voxelize``): eq. 4 at the cell centres of a grid over the medium's box, with the
  grid, its box, the time it took and the memory figures of both representations.
- ``write_vol`` / ``read_vol``: Mitsuba's binary ``.vol`` format (version 3, float32), which
  ``mi.VolumeGrid(path)`` and the ``gridvolume`` plugin load back unchanged.
- ``grid_medium_dict``: a ``heterogeneous`` medium dict for ``mi.load_dict``.
- ``write_medium_xml``: an XML file with that medium (and a null box holding it) to
  ``<include>`` in a scene; ``write_grid_scene`` / ``voxelize_scene``: a scene file with its
  ``particlemap`` medium replaced by the voxelised one.
- ``voxelise(density, resolution, bbox)``: the older, lower-level call (a ``ParticleDensity`` in,
  ``(grid, bbox, seconds)`` out), kept for its callers.

Grid convention (Mitsuba's ``gridvolume``): a grid of (x, y, z) = (rx, ry, rz) cells spans the
unit cube of the volume's local space, which ``to_world`` maps onto the box; sample (i, j, k)
sits at the cell centre ((i + 0.5) / rx, (j + 0.5) / ry, (k + 0.5) / rz), where the trilinear
lookup returns it exactly. The numpy array is indexed [k, j, i] ((z, y, x)), the layout
``mi.VolumeGrid`` takes.
"""

from __future__ import annotations

import math
import os
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mitsuba as mi
import numpy as np

from .._io import atomic_open, atomic_path
from ..density import ParticleDensity
from ..geometry import as_point3f
from ..media import class_name, describe_media, particlemap_media

#: eq. 4's parameters of the ``particlemap`` plugin, and its defaults (for messages).
MEDIUM_DEFAULTS = {"neighbors": 8, "k2": 30.0, "w1": 0.5}
#: Cells per axis above which a resolution is refused (4096^3 float32 would be 256 GiB).
MAX_AXIS = 4096
_VOL_MAGIC = b"VOL\x03"
_VOL_HEADER = 48  # 'VOL' + version byte + 5 int32 + 6 float32
#: Smallest value a voxelised cell holds. Mitsuba 3.9's volpath weights a real collision by
#: sigma_s / sigma_t, and its stratified and multijitter samplers can draw exactly 1.0, which
#: takes a real collision where sigma_t = 0: 0/0, a NaN pixel (measured: 1-2 pixels in 96 seeds of a
#: 16x16, 1024-spp render; tests/test_voxelize.py). 1e-20 of eq. 4's peak is far below the 1e-4
#: lookups neglect, and leaves every decision where sigma_t > 0 as it was.
FLOOR = 1e-20


# -- the voxeliser ---------------------------------------------------------------------------


@dataclass
class Voxelization:
    """A voxelised particle-map density, as ``voxelize`` returns it.

    Attributes:
        grid: numpy (z, y, x) float32, rho of eq. 4 in [0, 1] at the cell centres (at least
            ``FLOOR``, so that Mitsuba's volpath never divides by a zero sigma_t).
        bbox: ``mi.ScalarBoundingBox3f`` the grid spans (world units).
        seconds: wall time of the sampling (kernels included), without building the map.
        particles: number of particles.
        particle_map_nbytes: device bytes of the kd-tree (the particle map itself).
        density_nbytes: device bytes of the density's acceleration (bound grid and candidate
            tables) as built; a ``particlemap`` medium holds both: ``medium_nbytes``.
        neighbors, k2, w1: eq. 4's parameters used.
        build_seconds: wall time of building the particle map and its density, when
            ``voxelize`` built them (0 for a medium or density passed in).
        scale, albedo: the medium's (sigma_t = scale * rho, single-scattering albedo as
            (r, g, b)), when a medium was voxelised; else None.
    """

    grid: np.ndarray
    bbox: object
    seconds: float
    particles: int
    particle_map_nbytes: int
    density_nbytes: int
    neighbors: int
    k2: float
    w1: float
    build_seconds: float = 0.0
    scale: float | None = None
    albedo: tuple | None = None
    source: str = field(default="", repr=False)

    @property
    def resolution(self) -> tuple[int, int, int]:
        """Cells along (x, y, z)."""
        rz, ry, rx = self.grid.shape
        return (rx, ry, rz)

    @property
    def cells(self) -> int:
        return int(self.grid.size)

    @property
    def nbytes(self) -> int:
        """Bytes of the grid (float32, one channel): what a ``gridvolume`` holds for it."""
        return int(self.grid.nbytes)

    @property
    def medium_nbytes(self) -> int:
        """Device bytes of a ``particlemap`` medium of these particles: tree + bound grid +
        tables (12 per particle more once ``mi.traverse`` has exposed its ``positions``)."""
        return self.particle_map_nbytes + self.density_nbytes

    def volume_grid(self):
        """The grid as an ``mi.VolumeGrid`` (one channel)."""
        return mi.VolumeGrid(np.ascontiguousarray(self.grid)[..., None])

    def write(self, path) -> Path:
        """Write the grid as a Mitsuba ``.vol`` file (``write_vol``); return the path."""
        return write_vol(path, self.grid, self.bbox)

    def medium_dict(self, scale=None, albedo=None, phase=None, filter_type="trilinear") -> dict:
        """A ``heterogeneous`` medium dict holding the grid (``grid_medium_dict``); ``scale``
        and ``albedo`` default to the voxelised medium's (1 and 0.75 without one)."""
        scale = self.scale if scale is None else scale
        albedo = self.albedo if albedo is None else albedo
        return grid_medium_dict(
            self.grid,
            self.bbox,
            1.0 if scale is None else scale,
            0.75 if albedo is None else albedo,
            phase=phase,
            filter_type=filter_type,
        )

    def summary(self) -> str:
        """One line: resolution, time and the memory of both representations."""
        rx, ry, rz = self.resolution
        return (
            f"{rx}x{ry}x{rz} cells ({self.cells:,}) in {self.seconds:.2f} s; grid "
            f"{_mib(self.nbytes)}, particle map {_mib(self.particle_map_nbytes)} (tree, "
            f"{self.particles:,} particles) + {_mib(self.density_nbytes)} (bound grid and "
            f"tables)"
        )


def _mib(n: int) -> str:
    return f"{n / 2**20:.2f} MiB"


def grid_resolution(resolution, bbox) -> tuple[int, int, int]:
    """Cells (x, y, z) for ``resolution`` over ``bbox``.

    An int is the cell count along the box's longest axis, the others in proportion (rounded
    up, at least 1), so cells are close to cubes; an (x, y, z) triple is taken as it is. Each
    count must be an integer in [1, MAX_AXIS]; anything else raises ValueError naming the value.
    """

    def ok(v):
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 1 <= v <= MAX_AXIS

    if isinstance(resolution, (int, np.integer)) and not isinstance(resolution, bool):
        if not ok(resolution):
            raise ValueError(f"resolution={resolution!r} must be an integer in [1, {MAX_AXIS}]")
        ext = np.asarray(bbox.extents(), np.float64)
        if not np.all(ext > 0):
            raise ValueError(f"cannot voxelise an empty box (extents {ext.tolist()})")
        res = np.maximum(1, np.ceil(int(resolution) * ext / ext.max()).astype(int))
        return tuple(int(v) for v in res)
    try:
        res = tuple(resolution)
    except TypeError:
        raise ValueError(f"resolution={resolution!r} must be an int or an (x, y, z) triple of ints") from None
    if len(res) != 3 or not all(ok(v) for v in res):
        raise ValueError(
            f"resolution={resolution!r} must be an int or an (x, y, z) triple of integers in [1, {MAX_AXIS}]"
        )
    return tuple(int(v) for v in res)


def cell_centres(bbox, res, start: int = 0, stop: int | None = None) -> np.ndarray:
    """World positions (M, 3) float32 of cells ``start:stop`` (flat (z, y, x) order) of a grid of
    ``res`` = (x, y, z) cells over ``bbox``: the points ``gridvolume`` puts its samples at."""
    rx, ry, rz = res
    stop = rx * ry * rz if stop is None else stop
    i = np.arange(start, stop)
    lo = np.asarray(bbox.min, np.float64)
    ext = np.asarray(bbox.extents(), np.float64)
    idx = np.stack([i % rx, (i // rx) % ry, i // (rx * ry)], 1)
    return (lo + (idx + 0.5) * (ext / np.array(res, np.float64))).astype(np.float32)


def _as_bbox(bbox):
    if isinstance(bbox, mi.ScalarBoundingBox3f):
        return bbox
    try:
        lo, hi = (np.asarray(v, np.float64).reshape(3) for v in bbox)
    except (TypeError, ValueError):
        raise ValueError(f"bbox={bbox!r} must be an mi.ScalarBoundingBox3f or a (min, max) pair of 3-vectors") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError(f"bbox=({lo.tolist()}, {hi.tolist()}) must be finite with max > min on every axis")
    return mi.ScalarBoundingBox3f(mi.ScalarPoint3f(lo.tolist()), mi.ScalarPoint3f(hi.tolist()))


def _sample(density, bbox, res, chunk: int, progress, desc: str) -> np.ndarray:
    """Eq. 4 at the cell centres, one kernel per ``chunk`` cells, with an optional tqdm bar."""
    rx, ry, rz = res
    n = rx * ry * rz
    if chunk < 1:
        raise ValueError(f"chunk={chunk!r} must be >= 1")
    out = np.empty(n, np.float32)
    starts = range(0, n, chunk)
    if progress is None:  # a bar where it helps: several chunks, and someone watching
        progress = len(starts) > 4 and sys.stderr.isatty()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=desc, unit="cell", unit_scale=True, leave=False, file=sys.stderr)
    try:
        for s in starts:
            e = min(n, s + chunk)
            p = cell_centres(bbox, res, s, e)
            # as_point3f: aligned copies (numpy's alignment is chance, and each is a kernel of its own)
            out[s:e] = np.asarray(density.eval(as_point3f(p)))
            if bar is not None:
                bar.update(e - s)
        if bar is not None:
            bar.refresh()  # show 100% before the bar is cleared
    finally:
        if bar is not None:
            bar.close()
    return out.reshape(rz, ry, rx)


def voxelize(
    source, resolution, *, bbox=None, neighbors=None, k2=None, w1=None, progress=None, chunk: int = 1 << 20
) -> Voxelization:
    """Sample eq. 4's density at the cell centres of a grid over the medium's box.

    Args:
        source: a loaded ``particlemap`` medium (from a scene, ``mi.load_dict`` or
            ``pm_medium.load_dict``), a ``ParticleDensity``, or particles: an (N, 3) array or
            a particle file path (``.npy .npz .ply .csv``), in world units.
        resolution: cells along the box's longest axis (an int; the other axes in proportion),
            or (x, y, z) cells.
        bbox: the box to cover (``mi.ScalarBoundingBox3f`` or a (min, max) pair); default the
            medium's box (the particles' bounds padded where eq. 4 falls below 1e-4 of its peak),
            the box the medium itself renders.
        neighbors, k2, w1: eq. 4's parameters, required for particles (the ``particlemap``
            plugin's defaults are neighbors=8, k2=30, w1=0.5: pass the values your scene uses);
            a medium or density brings its own, and giving them too is an error.
        progress: a tqdm bar on stderr (True / False; None: when the grid takes more than four
            chunks and stderr is a terminal).
        chunk: cells per kernel launch (bounds memory; one bar step each).

    Returns:
        A ``Voxelization``: ``grid`` (z, y, x) float32 in [FLOOR, 1], ``bbox``, ``seconds``,
        ``nbytes`` (the grid's bytes), ``particle_map_nbytes`` (the tree's), ``density_nbytes``
        and ``medium_nbytes`` (tree + bound grid + tables), and the parameters.

    The values are the density's exact lookups (``ParticleDensity.eval``): eq. 4 to within 1e-4
    of its peak (an absolute error, never an overestimate), whatever the medium's ``lookup``
    mode, and never below ``FLOOR`` (see there).
    """
    params = {"neighbors": neighbors, "k2": k2, "w1": w1}
    given = [k for k, v in params.items() if v is not None]
    scale = albedo = None
    build_seconds = 0.0
    density = getattr(source, "density", None)
    if isinstance(source, ParticleDensity) or isinstance(density, ParticleDensity):
        if given:
            raise ValueError(
                f"voxelize: {', '.join(given)} given, but the medium brings its own "
                "eq. 4 parameters; pass particles to use others"
            )
        if density is None:
            density = source
        else:
            if getattr(source, "n_particles", 1) == 0:  # (its density is a stand-in's)
                where = f" {source.id()!r}" if source.id() else ""
                raise ValueError(f"voxelize: the particlemap medium{where} holds no particles: nothing to voxelise")
            scale = float(np.asarray(source.scale).ravel()[0])
            albedo = tuple(float(a) for a in np.asarray(source.albedo, np.float64).ravel())
            albedo = albedo * 3 if len(albedo) == 1 else albedo
        name = str(getattr(source, "source", "") or "")
    elif isinstance(source, mi.Object) or hasattr(source, "eval"):
        raise TypeError(
            f"voxelize: expects a particlemap medium, a ParticleDensity or particles, got {class_name(source)}"
        )
    else:
        missing = [k for k, v in params.items() if v is None]
        if missing:
            raise ValueError(
                "voxelize: particles need eq. 4's parameters as keyword arguments: "
                f"missing {', '.join(missing)} (the particlemap plugin's defaults "
                f"are {', '.join(f'{k}={v}' for k, v in MEDIUM_DEFAULTS.items())})"
            )
        from ..kdtree import ParticleMap
        from ..particles import load_particles, validate_positions

        if isinstance(source, (str, os.PathLike)):
            name, pts = str(source), load_particles(source)
        else:
            name, pts = "particles", validate_positions(np.asarray(source), source="particles")
        t0 = time.perf_counter()
        pmap = ParticleMap(pts, source=name)
        _check_params(pmap.n, neighbors, k2, w1)
        # Wide direct lookups walk the tree (Morton order): candidate tables would not be used.
        density = ParticleDensity(pmap, neighbors=int(neighbors), k2=float(k2), w1=float(w1), candidates=0)
        build_seconds = time.perf_counter() - t0
    bbox = density.bbox if bbox is None else _as_bbox(bbox)
    res = grid_resolution(resolution, bbox)
    t0 = time.perf_counter()
    grid = np.maximum(_sample(density, bbox, res, chunk, progress, desc="voxelize"), np.float32(FLOOR))
    seconds = time.perf_counter() - t0
    return Voxelization(
        grid=grid,
        bbox=bbox,
        seconds=seconds,
        particles=int(density.pmap.n),
        particle_map_nbytes=int(density.pmap.nbytes),
        density_nbytes=int(density.nbytes),
        neighbors=int(density.neighbors),
        k2=float(density.k2),
        w1=float(density.w1),
        build_seconds=build_seconds,
        scale=scale,
        albedo=albedo,
        source=name,
    )


def _check_params(n, neighbors, k2, w1):
    """The plugin's checks of eq. 4's parameters, with the same wording."""
    from ..kdtree import MAX_K

    if (
        isinstance(neighbors, bool)
        or not isinstance(neighbors, (int, np.integer))
        or not 1 <= neighbors <= min(MAX_K, n)
    ):
        raise ValueError(
            f"voxelize: parameter 'neighbors' = {neighbors!r} must be an integer in "
            f"[1, {min(MAX_K, n)}] (particle count {n}, max {MAX_K})"
        )
    if isinstance(k2, bool) or not isinstance(k2, (int, float, np.number)) or not (math.isfinite(k2) and k2 > 0):
        raise ValueError(f"voxelize: parameter 'k2' = {k2!r} must be finite and > 0")
    if isinstance(w1, bool) or not isinstance(w1, (int, float, np.number)) or not 0 <= w1 <= 1:
        raise ValueError(f"voxelize: parameter 'w1' = {w1!r} must lie in [0, 1]")


def voxelise(density: ParticleDensity, resolution, bbox=None, chunk: int = 1 << 20):
    """Eq. 4 sampled at the centres of a grid over ``bbox`` (default: the density's box).

    The lower-level call behind ``voxelize``, kept for its callers.

    Args:
        density: the ``ParticleDensity`` to sample.
        resolution: cells along the box's longest axis (others in proportion, >= 1), or
            (x, y, z) cells.
        bbox: ``mi.ScalarBoundingBox3f`` to cover, world units.
        chunk: query points per kernel launch (bounds memory).

    Returns:
        (grid, bbox, seconds): grid is numpy (z, y, x) float32 of rho in [0, 1], the layout
        ``mi.VolumeGrid`` takes; cell centres sit where Mitsuba's trilinear lookup puts samples.
    """
    v = voxelize(density, resolution, bbox=bbox, chunk=chunk, progress=False)
    return v.grid, v.bbox, v.seconds


def grid_medium_dict(
    grid: np.ndarray, bbox, scale: float, albedo=0.75, phase=None, filter_type: str = "trilinear"
) -> dict:
    """A ``heterogeneous`` medium dict whose ``gridvolume`` holds ``grid`` over ``bbox``."""
    lo = mi.ScalarPoint3f(bbox.min)
    to_world = mi.ScalarTransform4f().translate(lo).scale(mi.ScalarVector3f(bbox.extents()))
    d = {
        "type": "heterogeneous",
        "scale": float(scale),
        "albedo": albedo if isinstance(albedo, (int, float)) else {"type": "rgb", "value": list(albedo)},
        "sigma_t": {
            "type": "gridvolume",
            "grid": mi.VolumeGrid(np.ascontiguousarray(grid)[..., None]),
            "to_world": to_world,
            "filter_type": filter_type,
        },
    }
    if phase is not None:
        d["phase"] = phase
    return d


# -- the .vol format -------------------------------------------------------------------------


def write_vol(path, grid: np.ndarray, bbox) -> Path:
    """Write ``grid`` as a Mitsuba .vol file (version 3, float32); return the path.

    Args:
        path: file to write; its folder must exist. Written to a temporary file in the same
            folder and renamed over ``path``, so a killed process never leaves half a grid.
        grid: (z, y, x) or (z, y, x, channels) array of finite real numbers (stored float32).
        bbox: ``mi.ScalarBoundingBox3f`` or a (min, max) pair, stored in the header. Mitsuba's
            ``gridvolume`` ignores it unless ``use_grid_bbox`` is set: place the grid with
            ``to_world`` (as ``grid_medium_dict`` and the XML writers do).

    Layout: 'VOL', version byte 3, int32 encoding (1 = float32), int32 x, y, z resolution,
    int32 channels, 6 float32 (min xyz, max xyz), then float32 data in
    ((z * ry + y) * rx + x) * channels + c order, little-endian: exactly ``grid``'s C order.
    """
    path = Path(os.fspath(path))
    a = np.asarray(grid)
    if a.ndim == 3:
        a = a[..., None]
    if a.ndim != 4 or min(a.shape) < 1:
        raise ValueError(
            f"{path}: grid of shape {np.shape(grid)} must be (z, y, x) or (z, y, x, channels), every size >= 1"
        )
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"{path}: grid of dtype {a.dtype} must hold real numbers")
    a = np.ascontiguousarray(a, "<f4")
    if not np.all(np.isfinite(a)):
        raise ValueError(
            f"{path}: grid holds {int(np.count_nonzero(~np.isfinite(a)))} non-finite "
            "values (NaN or inf after conversion to float32)"
        )
    b = _as_bbox(bbox)
    rz, ry, rx, ch = a.shape
    header = (
        _VOL_MAGIC
        + np.array([1, rx, ry, rz, ch], "<i4").tobytes()
        + np.array(list(b.min) + list(b.max), "<f4").tobytes()
    )
    with atomic_open(path, "wb") as f:
        f.write(header)
        f.write(a.tobytes())
    return path


def read_vol(path):
    """Read a Mitsuba .vol file (version 3, float32): return ``(grid, (min, max))``.

    grid: (z, y, x) float32 for one channel, else (z, y, x, channels); min, max: float32 (3,)
    arrays from the header. Raises ValueError naming the file when it is not such a file.
    """
    path = Path(os.fspath(path))
    data = path.read_bytes()
    if len(data) < _VOL_HEADER or data[:3] != b"VOL":
        raise ValueError(f"{path}: not a Mitsuba .vol file (no 'VOL' magic)")
    if data[3] != 3:
        raise ValueError(f"{path}: .vol version {data[3]}; only version 3 is read")
    enc, rx, ry, rz, ch = (int(v) for v in np.frombuffer(data[4:24], "<i4"))
    if enc != 1:
        raise ValueError(f"{path}: .vol encoding {enc}; only 1 (float32) is read")
    n = rx * ry * rz * ch
    if min(rx, ry, rz, ch) < 1 or len(data) != _VOL_HEADER + 4 * n:
        raise ValueError(
            f"{path}: header says {rx}x{ry}x{rz}x{ch} float32 values, the file "
            f"holds {len(data) - _VOL_HEADER} bytes of data"
        )
    box = np.frombuffer(data[24:48], "<f4")
    grid = np.frombuffer(data, "<f4", n, _VOL_HEADER).astype(np.float32).reshape(rz, ry, rx, ch)
    return (grid[..., 0] if ch == 1 else grid), (box[:3].copy(), box[3:].copy())


# -- XML: a medium to include, or a whole scene -----------------------------------------------


def _num(v) -> str:
    """A float32 value as the shortest text that reads back as the same float32."""
    return str(np.float32(v))


def _heterogeneous_element(vol_rel: str, bbox, scale: float, albedo, extra=(), attrs=None) -> ET.Element:
    """``<medium type="heterogeneous">`` over ``vol_rel`` (a file name as the scene resolves it),
    placed on ``bbox`` by the gridvolume's ``to_world``; ``extra``: elements to append (phase)."""
    new = ET.Element("medium", {"type": "heterogeneous", **(attrs or {})})
    ET.SubElement(new, "float", name="scale", value=_num(scale))
    albedo = [float(a) for a in np.asarray(albedo, np.float64).ravel()]
    if len(albedo) == 3 and "rgb" in mi.variant():
        ET.SubElement(new, "rgb", name="albedo", value=", ".join(map(_num, albedo)))
    else:
        ET.SubElement(new, "float", name="albedo", value=_num(np.mean(albedo)))
    vol = ET.SubElement(new, "volume", name="sigma_t", type="gridvolume")
    ET.SubElement(vol, "string", name="filename", value=vol_rel)
    _box_transform(vol, bbox)
    for child in extra:
        new.append(child)
    return new


def _box_transform(parent, bbox, half: bool = False):
    """``<transform name="to_world">`` mapping the unit cube (``half``: Mitsuba's [-1, 1]^3
    cube) onto ``bbox``: scale by its extents, then translate to its corner (or centre)."""
    xyz = ("x", "y", "z")
    xf = ET.SubElement(parent, "transform", name="to_world")
    ext = np.asarray(bbox.extents(), np.float64) * (0.5 if half else 1.0)
    ET.SubElement(xf, "scale", {a: _num(v) for a, v in zip(xyz, ext)})
    at = bbox.center() if half else bbox.min
    ET.SubElement(xf, "translate", {a: _num(v) for a, v in zip(xyz, at)})
    return xf


def _relative(path: Path, start: Path) -> str:
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def write_medium_xml(
    path,
    vol_path,
    vox: Voxelization,
    *,
    scale=None,
    albedo=None,
    phase=None,
    medium_id: str = "gas",
    shape: bool = True,
) -> Path:
    """Write an XML file holding a ``heterogeneous`` medium over ``vol_path``; return its path.

    The file is a ``<scene>`` with the medium (id ``medium_id``) and, with ``shape``, a null
    ``cube`` exactly over the grid's box with the medium as its interior: ``<include
    filename="..."/>`` it in a scene (or copy its elements) and the gas is there, with the same
    scale, albedo, phase function and box as the particle map it came from.

    Args:
        vol_path: the grid file; written into the XML relative to the XML's folder. Mitsuba
            resolves file names in an included file against the including scene's folder (and
            its ``<path>`` elements), so keep the three files side by side or add a ``<path>``.
        vox: the ``Voxelization`` (its box; its scale and albedo unless given).
        scale, albedo: override the medium's (defaults 1 and 0.75 when ``vox`` has none).
        phase: an ``ET.Element`` ``<phase ...>`` to nest (default: none, Mitsuba's isotropic).
    """
    path, vol_path = Path(path), Path(vol_path)
    scale = vox.scale if scale is None else scale
    albedo = vox.albedo if albedo is None else albedo
    root = ET.Element("scene", version="3.0.0")
    rx, ry, rz = vox.resolution
    root.append(
        ET.Comment(
            f" written by pm-voxelize (pm_medium.tools.voxelise): {vox.source or 'particles'} "
            f"voxelised at {rx}x{ry}x{rz} cells in {vol_path.name}; eq. 4 with "
            f"neighbors={vox.neighbors}, k2={vox.k2!r}, w1={vox.w1!r} "
        )
    )
    med = _heterogeneous_element(
        _relative(vol_path, path.parent),
        vox.bbox,
        1.0 if scale is None else scale,
        0.75 if albedo is None else albedo,
        [phase] if phase is not None else (),
        {"id": medium_id},
    )
    root.append(med)
    if shape:
        root.append(
            ET.Comment(
                " the box the gas fills (an invisible null cube): delete it to put the medium in your own shape"
                " (but Mitsuba 3.9's volpath renders a dense grid, scale times its largest value about 400 or more,"
                " too dark or black in a shape larger than the grid's box: keep this one for such grids) "
            )
        )
        cube = ET.SubElement(root, "shape", type="cube", id=f"{medium_id}_box")
        _box_transform(cube, vox.bbox, half=True)
        ET.SubElement(cube, "bsdf", type="null")
        ET.SubElement(cube, "ref", name="interior", id=medium_id)
    ET.indent(root, space="    ")
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_xml_atomic(ET.ElementTree(root), path)
    return path


def _write_xml_atomic(tree: ET.ElementTree, path: Path):
    with atomic_path(path) as tmp:
        tree.write(tmp, encoding="utf-8", xml_declaration=True)


def voxelize_scene(
    scene_xml, out_xml, resolution, *, vol_path=None, defines=None, scene=None, progress=None
) -> Voxelization:
    """``write_grid_scene``, returning the whole ``Voxelization`` (times and memory too).

    ``scene``: the scene already loaded from ``scene_xml`` with ``defines`` (saves loading it
    again; its particlemap medium is the one voxelised). See ``write_grid_scene``.
    """
    scene_xml, out_xml = Path(scene_xml), Path(out_xml)
    vol_path = out_xml.with_suffix(".vol") if vol_path is None else Path(vol_path)
    defines = {k: str(v) for k, v in (defines or {}).items()}

    tree = ET.parse(scene_xml, ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    root = tree.getroot()
    parent = {child: p for p in root.iter() for child in p}
    elems = [e for e in root.iter("medium") if e.get("type") == "particlemap"]
    if scene is None:
        scene = mi.load_file(str(scene_xml), **defines)
    media = particlemap_media(scene)
    if not elems and not media:
        raise ValueError(f"{scene_xml}: no particlemap medium to voxelise (the scene's media: {describe_media(scene)})")
    if len(elems) != 1 or len(media) != 1:
        raise ValueError(
            f"{scene_xml}: voxelising a scene needs exactly one particlemap medium "
            f"(found {len(elems)} in the XML, {len(media)} loaded)"
        )
    old, medium = elems[0], media[0]
    if not medium.n_particles:
        raise ValueError(f"{scene_xml}: its particlemap medium holds no particles: nothing to voxelise")

    vox = voxelize(medium, resolution, progress=progress)
    vox.source = str(scene_xml)
    vol_path.parent.mkdir(parents=True, exist_ok=True)
    vox.write(vol_path)

    extra = [c for c in old if c.tag == "phase" or c.get("name") in ("phase", "sample_emitters")]
    new = _heterogeneous_element(
        _relative(vol_path, out_xml.parent),
        vox.bbox,
        vox.scale,
        vox.albedo,
        extra,
        {k: old.get(k) for k in ("id", "name") if old.get(k) is not None},
    )
    up = parent[old]
    i = list(up).index(old)
    up.remove(old)
    up.insert(i, new)

    defaults = {e.get("name"): e for e in root.findall("default")}
    for k, v in reversed(list(defines.items())):
        if k in defaults:
            defaults[k].set("value", v)
        else:
            root.insert(0, ET.Element("default", name=k, value=v))
    if out_xml.resolve().parent != scene_xml.resolve().parent:
        root.insert(0, ET.Element("path", value=str(scene_xml.resolve().parent)))
    rx, ry, rz = vox.resolution
    root.insert(
        0,
        ET.Comment(
            f" {scene_xml.name} with its particlemap medium voxelised by "
            f"pm_medium.tools.voxelise: {rx}x{ry}x{rz} cells in {vol_path.name} "
        ),
    )
    ET.indent(root, space="    ")
    out_xml.parent.mkdir(parents=True, exist_ok=True)
    _write_xml_atomic(tree, out_xml)
    return vox


def write_grid_scene(scene_xml, out_xml, resolution, *, vol_path=None, defines=None):
    """Write a copy of a scene file whose ``particlemap`` medium is voxelised into ``gridvolume``.

    Loads ``scene_xml`` with Mitsuba (current variant, ``pm_medium.register()`` done) and
    ``defines``, samples its particlemap medium's density with ``voxelize(medium,
    resolution)``, writes that grid with ``write_vol`` and writes ``out_xml``: the same scene with
    the ``<medium type="particlemap">`` element replaced in place by

    .. code-block:: xml

        <medium type="heterogeneous" id="(same id)">
            <float name="scale" value="(the loaded medium's scale)"/>
            <rgb name="albedo" value="(its albedo)"/>
            <volume name="sigma_t" type="gridvolume">
                <string name="filename" value="(vol_path, relative to out_xml)"/>
                <transform name="to_world"> (unit cube -> density box) </transform>
            </volume>
            (the particlemap's nested phase function and sample_emitters, copied)
        </medium>

    Mitsuba's gridvolume always spans the unit cube in its local space and ignores the bounding
    box stored in a .vol file unless ``use_grid_bbox`` is set, so the grid is placed by
    ``to_world`` alone: scale by the box's extents, then translate to its minimum corner (as
    ``grid_medium_dict`` does). The .vol header carries the same box, for other readers.

    The density is baked in: eq. 4's parameters (``k2``, ``neighbors``, ``w1``, the particles and
    their ``to_world``) no longer act on the written scene. So ``defines`` become the written
    scene's ``<default>`` values (added where the scene has none): ``out_xml`` loaded without
    parameters is the configuration that was voxelised, and other values (``res``, ``spp``,
    ``integrator``) can still be passed at load time; passing one that only the particlemap used
    (``k2``, say) is an error there (Mitsuba reports unused parameters), not silently ignored.
    When ``out_xml`` sits in another directory, a ``<path>`` to ``scene_xml``'s directory is added
    so its other relative file names resolve.

    Units: ``scale`` stays the extinction per unit density (sigma_t = scale * rho, inverse world
    units); the grid holds rho, dimensionless in [0, 1]; the box and the transform are in world
    units.

    Args:
        scene_xml: path of the Mitsuba scene file; it must hold exactly one particlemap medium.
        out_xml: path of the scene file to write (parent directories are created).
        resolution: grid cells along the density box's longest axis (others in proportion), or
            (x, y, z) cells.
        vol_path: path of the grid file; default ``out_xml`` with the suffix ``.vol``.
        defines: scene parameters, name -> value (``str()`` is applied), as ``mi.load_file``
            takes them; default none.

    Returns:
        ``(grid, bbox)``: grid is numpy (z, y, x) float32 of rho in [0, 1], exactly as written to
        ``vol_path``; bbox is the ``mi.ScalarBoundingBox3f`` (world units) the grid spans.
        ``voxelize_scene`` returns the whole ``Voxelization`` instead.
    """
    vox = voxelize_scene(scene_xml, out_xml, resolution, vol_path=vol_path, defines=defines, progress=False)
    return vox.grid, vox.bbox
