"""One frame of an animation: the scene's particle map, its new particles, the render.

What ``pm-animate`` (``pm_medium.tools.animate``) hands each frame to, in this process or as a
Dask task on a worker (``render_task``): ``FrameRenderer`` loads the scene once, then per frame
gives its ``particlemap`` medium the frame's particles in place (``mi.traverse``'s
``positions`` and ``params.update()``: ``update_positions``), or, for a medium that exposes no
``positions``, reloads a copy of the scene that reads them from a file (``write_reload_scene``,
``load_scene_with_particles``), and renders. ``TableTrial`` times frames with and without
candidate tables and keeps the cheaper (``--tables auto``).
"""

from __future__ import annotations

import atexit
import hashlib
import json
import os
import shutil
import tempfile
import time
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..media import describe_media, particlemap_media
from ..media.particlemap import AUTO_CANDIDATES
from . import render as _render
from .cli import load_error

__all__ = [
    "AnimateError",
    "FrameRenderer",
    "RenderSpec",
    "TableTrial",
    "find_particlemap",
    "load_scene_with_particles",
    "positions_key",
    "render_task",
    "update_positions",
]

#: The define the fallback's scene copy reads the particle file from.
PARTICLES_DEFINE = "pm_animate_particles"


class AnimateError(Exception):
    """A bad input or state that the command reports in one line (exit status 2)."""


# -- the scene's particle map ----------------------------------------------------------------


def find_particlemap(scene, medium_id=None, where="scene"):
    """The scene's ``particlemap`` medium (the one with id ``medium_id`` when given).

    AnimateError naming the media the scene has when there is none, or several and no id."""
    media = particlemap_media(scene)
    if medium_id is not None:
        for m in media:
            if m.id() == medium_id:
                return m
        raise AnimateError(
            f"{where}: no particlemap medium with id {medium_id!r} (particlemap "
            f"media: {', '.join(repr(m.id()) for m in media) or 'none'})"
        )
    if not media:
        raise AnimateError(f"{where}: no particlemap medium to animate (the scene's media: {describe_media(scene)})")
    if len(media) > 1:
        raise AnimateError(
            f"{where}: {len(media)} particlemap media "
            f"({', '.join(repr(m.id()) for m in media)}): choose one with --medium ID"
        )
    return media[0]


def initial_positions(medium) -> np.ndarray:
    """The medium's particles as (N, 3) float32, in their own coordinates (before ``to_world``)
    and order: its particle file's, read anew (the file's own values, which the medium's float32
    copy equals), or, where that file is gone or the medium was given ``positions``, the copy it
    holds."""
    from ..particles import load_particles

    src = getattr(medium, "source", "positions")
    if src != "positions" and Path(src).is_file():
        return load_particles(src, allow_empty=True)
    return np.array(medium.positions, np.float32).reshape(-1, 3)


def _from_world(medium):
    """(4, 4) float64: the inverse of ``medium``'s ``to_world``, from world coordinates to its
    particles' (the identity without one); None for a ``to_world`` that flattens space."""
    m = getattr(medium, "to_world", None)
    if m is None:
        return np.eye(4)
    try:
        return np.linalg.inv(np.asarray(m, np.float64))
    except np.linalg.LinAlgError:
        return None


def medium_bounds(scene, medium):
    """The box of the shapes whose interior is ``medium`` (lower, upper corner), or None: in the
    particles' own coordinates, as the simulation moves them (the box around the world box's
    corners taken back through the medium's ``to_world``; None where that has no inverse)."""
    boxes = [
        s.bbox() for s in scene.shapes() if s.interior_medium() is not None and s.interior_medium().id() == medium.id()
    ]
    inv = _from_world(medium)
    if not boxes or inv is None:
        return None
    lo = np.min([np.array(b.min) for b in boxes], axis=0)
    hi = np.max([np.array(b.max) for b in boxes], axis=0)
    corners = np.array([[(lo, hi)[(i >> a) & 1][a] for a in range(3)] for i in range(8)], np.float64)
    own = corners @ inv[:3, :3].T + inv[:3, 3]
    return [[float(v) for v in own.min(axis=0)], [float(v) for v in own.max(axis=0)]]


def world_up(medium):
    """The world's up (+y) as a unit direction in ``medium``'s particle coordinates: y itself,
    unless its ``to_world`` turns or shears them (then the direction it maps to +y); None where
    the ``to_world`` has no inverse."""
    inv = _from_world(medium)
    if inv is None:
        return None
    v = inv[:3, 1] / np.linalg.norm(inv[:3, 1])  # (the inverse's linear part applied to +y)
    return tuple(float(c) for c in v)


def positions_key(params, medium):
    """The ``mi.traverse`` key of ``medium``'s ``positions``, or None when it has none."""
    exact = f"{medium.id()}.positions"
    if exact in params:
        return exact
    for k in params.keys():
        if k.endswith(".positions") or k == "positions":
            try:
                node = params.properties[k][2]
            except (AttributeError, KeyError, IndexError, TypeError):
                continue
            if node is medium or getattr(node, "id", lambda: None)() == medium.id():
                return k
    return None


def update_positions(scene, medium, positions, params=None):
    """Give ``medium`` (a particlemap of ``scene``) new particles in place: ``mi.traverse``, its
    ``positions`` key, ``params.update()`` (the medium rebuilds its tree, bound grid and tables).

    positions: (N, 3) float32-convertible; N may differ from the current count. ``params``: a
    ``mi.traverse(scene)`` to reuse. Returns the params. AnimateError when the medium has no
    ``positions`` parameter."""
    import mitsuba as mi

    params = mi.traverse(scene) if params is None else params
    key = positions_key(params, medium)
    if key is None:
        raise AnimateError(
            f"particlemap medium {medium.id()!r} exposes no 'positions' parameter "
            "to mi.traverse (use load_scene_with_particles instead)"
        )
    params[key] = mi.TensorXf(np.ascontiguousarray(positions, dtype=np.float32))
    params.update()
    return params


def _medium_element(scene_xml: Path, medium_id, why: str):
    """(tree, the particlemap element of ``medium_id``) of ``scene_xml``, parsed for a copy;
    AnimateError saying ``why`` the copy is needed where Python's parser or the search fails."""
    try:
        tree = ET.parse(scene_xml)
    except ET.ParseError as e:  # stricter than Mitsuba's parser: '--' inside a comment, say
        raise AnimateError(
            f"{scene_xml}: {why} needs well-formed XML, which Python's parser does not find here: {e}"
        ) from None
    elems = [e for e in tree.getroot().iter("medium") if e.get("type") == "particlemap"]
    pick = [e for e in elems if e.get("id") == medium_id] or (elems if len(elems) == 1 else [])
    if len(pick) != 1:
        raise AnimateError(
            f"{scene_xml}: cannot find the particlemap element of medium "
            f"{medium_id!r} in the XML (found {len(elems)} particlemap elements)"
        )
    return tree, pick[0]


def _write_copy(tree, scene_xml: Path, out_xml: Path) -> Path:
    # Relative paths of the copy still resolve against the original scene's folder.
    tree.getroot().insert(0, ET.Element("path", value=str(scene_xml.resolve().parent)))
    out_xml.parent.mkdir(parents=True, exist_ok=True)
    tree.write(out_xml, encoding="utf-8", xml_declaration=True)
    return out_xml


def write_reload_scene(scene_xml, medium_id, out_xml) -> Path:
    """A copy of ``scene_xml`` (for ``load_scene_with_particles``) whose particlemap medium
    ``medium_id`` reads its particles from the file named by the define ``pm_animate_particles``;
    relative paths still resolve against the original scene's folder."""
    scene_xml, out_xml = Path(scene_xml), Path(out_xml)
    tree, el = _medium_element(scene_xml, medium_id, "reloading the scene per frame")
    for child in list(el):
        if child.get("name") in ("filename", "positions"):
            el.remove(child)
    el.insert(0, ET.Element("string", name="filename", value=f"${PARTICLES_DEFINE}"))
    return _write_copy(tree, scene_xml, out_xml)


def load_scene_with_particles(scene_xml, positions, medium_id, workdir, defines=None):
    """THE RELOAD FALLBACK (and the fresh-load reference of the tests): load ``scene_xml`` anew
    with ``medium_id``'s particles replaced by ``positions``, written to ``workdir``/particles.npy
    (the scene copy ``workdir``/scene.xml is written once)."""
    import mitsuba as mi

    workdir = Path(workdir)
    xml = workdir / "scene.xml"
    if not xml.exists():
        write_reload_scene(scene_xml, medium_id, xml)
    npy = workdir / "particles.npy"
    np.save(npy, np.ascontiguousarray(positions, dtype=np.float32))
    return mi.load_file(str(xml), **{PARTICLES_DEFINE: str(npy)}, **(defines or {}))


# -- rendering a frame -----------------------------------------------------------------------


@dataclass(frozen=True)
class RenderSpec:
    """What a renderer (in this process or on a Dask worker) needs to make frames.

    scene: absolute path of the scene file; defines: ((key, value), ...); variant; medium: the
    particlemap medium's id; spp: samples per pixel (None: the scene's); update: ``auto``
    (in place when the medium exposes ``positions``, else reload), ``inplace`` or ``reload``;
    drjit_threads: Dr.Jit's thread count in the renderer's process (None: on a Dask worker the
    worker's own thread count, its share of the machine's cores; elsewhere Dr.Jit's default);
    tables: ``auto`` (a ``TableTrial`` per renderer) or ``scene`` (the scene's tables as they are).
    """

    scene: str
    defines: tuple = ()
    variant: str = "llvm_ad_rgb"
    medium: str | None = None
    spp: int | None = None
    update: str = "auto"
    drjit_threads: int | None = None
    tables: str = "scene"

    def key(self) -> str:
        return hashlib.sha256(
            json.dumps(
                [self.scene, list(self.defines), self.variant, self.medium, self.spp, self.update, self.tables]
            ).encode()
        ).hexdigest()[:16]


def candidates_key(params, medium):
    """The ``mi.traverse`` key of ``medium``'s ``candidates``, or None when it has none."""
    key = positions_key(params, medium)
    if key is None:
        return None
    key = key[: -len("positions")] + "candidates"
    return key if key in params else None


class TableTrial:
    """``--tables auto`` in one renderer: frames with the medium's default tables, then
    without, timed (the map's update plus the render), and the cheaper kept.

    Frame 0 builds tables as the scene says, and compiles; if it built none there is nothing to
    try. Frame 1 is timed with them (t1). Frame 2 renders without them, compiling its own
    kernels (t2): if even t2 beats t1, that decides; else frame 3, timed without them, does
    (frame 0's compile excess is no measure of frame 2's: a 64x64, 2-spp chimney frame without
    tables took 1.0 s compiling against 0.38 s with them, and a rule that subtracted that
    excess kept tables that made the run 1.31x as long). The cheaper stays until the particle
    count moves by ``RETRY`` of what it was at the decision (a gas that grows or thins may
    cross over): then one frame each way is timed again (without compiling, where both ways
    have run before). The images are the same either way, so the choice changes only the time.
    """

    RETRY = 0.25

    def __init__(self):
        self.kept = None  # "with" or "without" once decided
        self.active = True  # False between decisions, and while there is nothing to try
        self._pending = None  # the 'candidates' value for the next frame's update
        self._phase = "first"  # what the next frame is: first, with(_compile), without, or idle
        self._compiled = {"with": False, "without": False}  # whose kernels have run
        self._with = None  # the timed frame with tables
        self._frames_without = 0  # frames without tables in the current try
        self._particles = None  # the count at the last decision (or "nothing to try")

    def before(self):
        """The ``candidates`` value to set before the next frame's update, or None."""
        value, self._pending = self._pending, None
        return value

    def after(self, seconds: float, table_cells: int, particles: int = 0) -> dict | None:
        """Record a frame (its update + render seconds, the cells with a table, the particle
        count); returns the decision, ``{"kept", "with", "without", "frames_without", "compiled",
        "particles"}`` (seconds), on the frame that made it."""
        seconds = float(seconds)
        phase = self._phase
        if phase in ("first", "with_compile"):  # the default tables, compiling their kernels
            self._compiled["with" if table_cells else "without"] = True
            self._phase = "with" if table_cells else self._idle(particles)
        elif phase == "with":
            if not table_cells:  # the default built none: nothing to try
                self._compiled["without"] = True
                self._phase = self._idle(particles)
                return None
            self._with, self._frames_without = seconds, 0
            self._pending, self._phase = 0, "without"
        elif phase == "without":
            self._frames_without += 1
            first = not self._compiled["without"]
            self._compiled["without"] = True
            if first:  # it compiled: only a frame faster even so decides
                if seconds < self._with:
                    return self._decide("without", seconds, particles, True)
                return None  # the next frame, without tables too, decides
            return self._decide("without" if seconds < self._with else "with", seconds, particles, False)
        elif self._particles is not None and abs(particles - self._particles) > self.RETRY * self._particles:
            self.active = True  # idle, and the gas has changed: try again
            if self.kept == "without":
                self._pending = AUTO_CANDIDATES
            self._phase = "with" if self._compiled["with"] else "with_compile"
        return None

    def _idle(self, particles: int) -> str:
        self.active, self._particles = False, int(particles)
        return "idle"

    def _decide(self, kept: str, without: float, particles: int, compiled: bool) -> dict:
        self.kept, self._phase = kept, self._idle(particles)
        if kept == "with":
            self._pending = AUTO_CANDIDATES
        return {
            "kept": kept,
            "with": self._with,
            "without": without,
            "frames_without": self._frames_without,
            "compiled": compiled,  # the deciding frame without tables compiled their kernels
            "particles": int(particles),
        }


class FrameRenderer:
    """Loads the scene once; ``render(positions, seed)`` updates its gas and renders a frame."""

    def __init__(self, spec: RenderSpec):
        import drjit as dr
        import mitsuba as mi

        import pm_medium

        self.spec = spec
        mi.set_variant(spec.variant)
        threads = spec.drjit_threads or _dask_worker_threads()
        if threads:
            dr.set_thread_count(int(threads))
        pm_medium.register()
        self.defines = dict(spec.defines)
        t0 = time.perf_counter()
        try:
            self.scene = mi.load_file(spec.scene, **self.defines)
        except Exception as e:  # noqa: BLE001 -- Mitsuba raises RuntimeError with the parser's text
            raise AnimateError(f"{spec.scene}: failed to load:\n{load_error(e)}") from None
        self.load_seconds = time.perf_counter() - t0
        self.medium = find_particlemap(self.scene, spec.medium, where=spec.scene)
        self.medium_id = self.medium.id()
        self.params = mi.traverse(self.scene)
        has = positions_key(self.params, self.medium) is not None
        if spec.update == "inplace" and not has:
            raise AnimateError(
                f"particlemap medium {self.medium_id!r} exposes no 'positions' "
                "parameter: in-place updates need it (use update='reload')"
            )
        self.mode = "inplace" if (spec.update == "inplace" or (spec.update == "auto" and has)) else "reload"
        self._workdir = None
        # --tables auto: only where frames update in place and the scene leaves the default.
        self.tables_key = candidates_key(self.params, self.medium) if self.mode == "inplace" else None
        self.trial = None
        if spec.tables == "auto" and self.tables_key is not None:
            if int(np.asarray(self.params[self.tables_key]).ravel()[0]) == AUTO_CANDIDATES:
                self.trial = TableTrial()
        if self.mode == "reload" and spec.update == "auto":
            warnings.warn(
                f"particlemap medium {self.medium_id!r} exposes no 'positions' parameter "
                "yet: every frame reloads the scene (slower)",
                RuntimeWarning,
                stacklevel=2,
            )

    @property
    def workdir(self) -> Path:
        """The reload fallback's folder (scene copy and particle file), removed at exit."""
        if self._workdir is None:
            self._workdir = Path(tempfile.mkdtemp(prefix="pm-animate-"))
            atexit.register(shutil.rmtree, self._workdir, True)
        return self._workdir

    def set_positions(self, positions) -> float:
        """Give the gas ``positions``; returns the seconds it took (the map's rebuild)."""
        import drjit as dr

        t0 = time.perf_counter()
        if self.mode == "inplace":
            update_positions(self.scene, self.medium, positions, self.params)
        else:
            self.scene = load_scene_with_particles(
                self.spec.scene, positions, self.medium_id, self.workdir, self.defines
            )
            self.medium = find_particlemap(self.scene, self.medium_id)
            self.params = None
        dr.sync_thread()
        return time.perf_counter() - t0

    def render(self, positions, seed: int) -> dict:
        """A frame: pixels (H, W, C) float32, channels, integrator, update and render seconds.

        A frame without particles (a gas that has not started or has died away) is an empty
        gas, which the medium renders as no gas at all; the trial leaves it out. (Fewer than
        ``neighbors`` is eq. 4's business: the missing ones are infinitely far.)
        """
        n = int(np.asarray(positions).shape[0])
        trial = self.trial if n else None
        if trial is not None:
            value = trial.before()
            if value is not None:  # set with the positions: one rebuild for both
                self.params[self.tables_key] = value
        t_update = self.set_positions(positions)
        scene, mode = self.scene, self.mode
        r = _render.render_passes(scene, self.spec.spp, passes=1, seed=int(seed), progress=False)
        bad = int(np.count_nonzero(~np.isfinite(r.pixels)))
        if bad:  # never a frame file with NaN or Inf in it, as pm-render writes none
            hint = _render.nonfinite_hint(scene)
            raise AnimateError(f"{bad} non-finite pixel values in the render{hint}; nothing written")
        cells = int(self.medium.density.table_cells) if n else 0
        return {
            "pixels": r.pixels,
            "channels": r.channels,
            "spp": r.spp,
            "integrator": " ".join(str(scene.integrator()).split()),
            "update_seconds": t_update,
            "render_seconds": r.seconds,
            "mode": mode,
            "particles": n,
            "pid": os.getpid(),
            "table_cells": cells,
            "tables_trial": None if trial is None else trial.after(t_update + r.seconds, cells, n),
        }


_RENDERERS: dict = {}


def _dask_worker_threads() -> int | None:
    """The thread count of the Dask worker this runs in, or None outside one.

    Dr.Jit's default is one thread per core of the machine, so two single-threaded workers on
    two cores ran four (measured, 100k plume, 128x128, 8 spp: 0.56 s per frame against 0.52 s
    in one process); a worker's threads are what Dask gives it of the machine.
    """
    try:
        from distributed import get_worker

        return int(get_worker().state.nthreads)
    except (ImportError, ValueError, AttributeError):
        return None


def render_task(spec: RenderSpec, frame: int, positions, seed: int) -> dict:
    """A frame rendered by this process's renderer of ``spec`` (made on first use): the Dask task.
    Idempotent: the same arguments give the same image, whoever runs it and how often."""
    r = _RENDERERS.get(spec.key())
    if r is None:
        r = _RENDERERS[spec.key()] = FrameRenderer(spec)
    out = r.render(positions, seed)
    out["frame"] = int(frame)
    return out
