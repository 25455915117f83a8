"""``pm-animate``: the paper's time-step loop as a command: simulate, update the scene, render.

    pm-animate SCENE.xml --frames N --dt DT -o FRAMES/ [--sim FILE.json|.toml] [--source X,Y,Z]
               [-m VARIANT] [-D key=value ...] [--spp N] [--seed S] [--medium ID]
               [--workers N | --local | --scheduler ADDRESS] [--tables auto|scene]
               [--no-preview] [-q]

The scene's ``particlemap`` medium (``--medium ID`` when it has several) is the gas. Its
particles are the initial state, moved by ``pm_medium.dynamics`` with defaults for steam rising
from them (``default_settings``); or, with ``--source X,Y,Z``, the gas starts empty and an
emitter there feeds it (after a pre-roll of one particle lifetime, so frame 0 shows a plume).
``--sim FILE`` (JSON or TOML) overrides any of the settings: the ``Dynamics`` fields (seed,
emitters, wind, buoyancy, buoyancy_decay, drag, lifetime, bounds, turbulence) and ``initial``
("scene" or "none"), ``initial_ages`` ("uniform" or "zero"), ``preroll`` (seconds), ``substeps``
(simulation steps per frame). Coordinates are those of the medium's particle file (the world's,
unless the medium has a ``to_world``; the defaults' bounds, its null shape's box, and their
up, the world's +y, are taken back through it).

Frame f shows the state at time ``preroll + f * dt``, rendered with seed ``--seed + f`` and
``--spp`` samples in one pass (more only where pixels x spp exceeds 2^31, see
``pm_medium.tools.render``). FRAMES/ gets ``frame_00000.exr`` (linear float32, the render
settings, the frame, its time, the particle count and the dynamics settings in the header) and
``frame_00000.png`` per frame, ``states/state_00000.npz`` per frame (``pm_medium.dynamics.State``:
inspect, re-render or resume from it), ``run.json`` (the settings of the run), ``frames.log``
(one JSON line per frame written) and, once every frame is there, ``preview.gif`` (at most
``PREVIEW_SIZE``, 512, pixels on a side). Each EXR's header also holds the frame's step, update
and render seconds; at the end the command prints their medians and the map update's share of
the frame (``timing_summary``).

Interrupted (Ctrl-C, a kill), the same command resumes: the simulation continues from the last
saved state (bit for bit the uninterrupted run) and only missing frames are rendered. Every file
is written to a temporary name and renamed, so a frame's EXR appears only when complete; a frame
whose EXR exists is never rendered or written again. A run with other settings in the same
folder is refused (``--frames`` may grow), and so is a second run while one is writing there
(``lock_folder``).

Rendering: by default on a Dask ``LocalCluster`` with one single-threaded worker process per
core (``--workers N`` to choose; each worker loads the scene once and takes the particles of a
frame per task); ``--scheduler ADDRESS`` uses an existing cluster (its workers must see the
scene at the same path); ``--workers 0`` or ``--local`` renders in this process. The simulation
runs here, frame by frame (it is sequential); the workers return images and this process writes
the files, so a task that Dask retries after a worker died writes nothing twice.

Updating the scene: ``params = mi.traverse(scene); params["<medium id>.positions"] =
mi.TensorXf(positions); params.update()`` (``update_positions``), when the medium exposes
``positions``; with a medium that does not, each frame reloads the scene with the particles
written to a file (``load_scene_with_particles``), with a warning. The count may fall below the
medium's ``neighbors`` (eq. 4 then takes the missing ones as infinitely far) and to none: a
frame without particles (a gas not yet emitted, or died away) is an empty gas, which the medium
renders as no gas at all. A scene whose gas holds no particles is sized by its null shape's
box, and needs an emitter with a rate (``--sim``).

Candidate tables (``--tables``): whether the medium's tables repay their build depends on the
frame (the 100k chimney's take 0.15-0.2 s a frame here, save about 2 s of a 960x960, 16-spp
frame, and cost more than they save at 128x128, 8 spp), and the images are the same bit for
bit with and without them (with a box filter, which repeatable frames need anyway: a Gaussian
filter's splats add up in a thread-dependent order). So by default (``auto``), where the scene
leaves the medium's ``candidates`` at its default and the medium builds tables, each renderer
times its second frame with tables and its third (if faster even while compiling) or fourth
without, keeps the cheaper, and
times both again when the particle count has moved by a quarter since (``TableTrial``); runs
of fewer than ``TABLE_TRIAL_MIN_FRAMES`` frames, and ``--tables scene``, keep what the scene
says.
"""

from __future__ import annotations

import argparse
import errno
import gc
import hashlib
import json
import math
import os
import statistics
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._io import atomic_path
from ..dynamics import Dynamics, Simulation, State, check_dt
from . import render as _render
from .cli import (
    add_variant_defines,
    description,
    folder_problem,
    load_error,
    os_error_text,
    path_arg,
    plain_warnings,
    seed_problem,
)
from .frames import (  # (the frame's pieces, re-exported: pm_medium.tools.animate's API before they moved)
    AnimateError,
    FrameRenderer,
    RenderSpec,
    find_particlemap,
    initial_positions,
    load_scene_with_particles,
    medium_bounds,
    positions_key,
    render_task,
    update_positions,
    world_up,
)

__all__ = [
    "AnimateError",
    "FrameRenderer",
    "RenderSpec",
    "animate",
    "default_settings",
    "find_particlemap",
    "load_scene_with_particles",
    "main",
    "positions_key",
    "read_sim_file",
    "render_task",
    "resolve_settings",
    "update_positions",
]

PROG = "pm-animate"
CONNECT_TIMEOUT = "20s"  # how long --scheduler ADDRESS may take to answer
# More frames than any animation needs (11.6 hours at 24 per second); a count like 1e11 would
# spend hours looking for the frame files of a previous run before the first frame.
MAX_FRAMES = 1_000_000
MAX_SUBSTEPS = 10_000  # simulation steps per frame
MAX_PREROLL_STEPS = 100_000  # steps of the pre-roll (the chimney's takes 120)
# Peak memory per particle of a frame in one process (the simulation's step and the particle
# map's update): 563 and 540 bytes measured on the plume at 2M and 6M particles.
BYTES_PER_PARTICLE = 550
SIMULATION_BYTES_PER_PARTICLE = 330  # the step alone (326 and 318 bytes): the client of a cluster
# What each worker of a LocalCluster adds: its scene's map, rebuilt in place per task (peak over
# the worker's imports, 341 and 331 bytes at 2M and 6M particles, with 36 bytes of inputs held).
WORKER_BYTES_PER_PARTICLE = 300
#: Settings of the run besides the ``Dynamics`` fields.
RUN_KEYS = ("initial", "initial_ages", "preroll", "substeps")
#: ``--tables`` choices: try frames with and without candidate tables, or keep the scene's.
TABLE_MODES = ("auto", "scene")
#: Runs shorter than this keep the scene's tables: the trial takes three or four frames.
TABLE_TRIAL_MIN_FRAMES = 8


# -- settings --------------------------------------------------------------------------------


def default_settings(positions, bounds=None, source=None, up=(0.0, 1.0, 0.0)) -> dict:
    """Settings for steam rising from ``positions`` (or, with ``source``, from that point).

    Sized by the gas's height H (its extent along ``up``, the world's up in the particles'
    coordinates: y, unless the medium's ``to_world`` turns them): it rises at H / 4 per second
    (drag 2/s, buoyancy twice that), particles live 4 s, turbulence of half the rise speed at
    wavelengths up to H / 2, the emitter a disk at the gas's base (the middle of its lowest
    tenth, radius their RMS distance from that middle) rising at the same speed, at the rate
    N / lifetime that keeps the count steady, seed 0. The initial particles get ages uniform
    in [0, lifetime), so the gas renews itself gradually. ``bounds``: the null shape's box
    (particles leaving it are removed). With ``source`` (x, y, z): the same speeds and rate,
    the emitter disk there (radius H / 20), no initial particles, one lifetime of pre-roll.
    An empty gas is sized by ``bounds`` instead, and its emitter's rate is 0.
    """
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    n = len(p)
    if not n:  # an empty gas: sized by its null shape's box, its corners as the gas
        if bounds is None:
            raise AnimateError("the scene's gas has no particles, and no shape holds it: nothing sizes the defaults")
        p = np.asarray(bounds, np.float64)
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    # Heights along u (for u = y, exactly the y column: the other terms are exact zeros).
    h = p[:, 0] * u[0] + p[:, 1] * u[1] + p[:, 2] * u[2]
    low = float(h.min())
    height = float(h.max() - low) or float(np.max(p.max(axis=0) - p.min(axis=0))) or 1.0
    rise = height / 4.0
    lifetime = 4.0
    drag = 2.0
    base = p[h <= low + 0.1 * height]
    centre = base.mean(axis=0)
    d = base - centre
    d -= (d[:, 0] * u[0] + d[:, 1] * u[1] + d[:, 2] * u[2])[:, None] * u  # across u only
    radius = float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)))
    radius = radius or 0.05 * height
    centre = centre - float(centre @ u) * u + low * u  # moved down to the lowest height
    along = [float(v) for v in u]
    initial, preroll = "scene", 0.0
    if source is not None:
        centre, radius, initial, preroll = np.asarray(source, np.float64), height / 20.0, "none", lifetime
    emitter = {
        "shape": "disk",
        "center": [float(v) for v in centre],
        "size": radius,
        "normal": along,
        "rate": n / lifetime,  # (0 for an empty gas)
        "velocity": [rise * v for v in along],
        "jitter": 0.1 * rise,
    }
    return {
        "seed": 0,
        "emitters": [emitter],
        "wind": [0.0, 0.0, 0.0],
        "buoyancy": [rise * drag * v for v in along],
        "buoyancy_decay": 0.0,
        "drag": drag,
        "lifetime": lifetime,
        "bounds": bounds,
        "turbulence": {"amplitude": 0.5 * rise, "scale": height / 2.0, "modes": 8, "frequency": rise / height},
        "initial": initial,
        "initial_ages": "uniform",
        "preroll": preroll,
        "substeps": 1,
    }


def read_sim_file(path) -> dict:
    """The settings table of a ``--sim`` file: JSON (``.json``) or TOML (``.toml``)."""
    path = Path(path)
    if not path.is_file():
        raise AnimateError(f"--sim {path}: {'a folder, not a settings file' if path.is_dir() else 'no such file'}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise AnimateError(f"--sim {path}: cannot read it as a text file ({e})") from None
    try:
        if path.suffix.lower() == ".toml":
            try:
                import tomllib
            except ImportError:  # Python < 3.11
                try:
                    import tomli as tomllib
                except ImportError:
                    raise AnimateError(
                        f"--sim {path}: reading TOML needs Python 3.11 or the tomli package; or give a .json file"
                    ) from None
            data = tomllib.loads(text)
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise AnimateError(f"--sim {path}: expected a .json or .toml file")
    except (ValueError, TypeError) as e:  # json.JSONDecodeError, tomllib.TOMLDecodeError
        raise AnimateError(f"--sim {path}: cannot parse: {e}") from None
    if not isinstance(data, dict):
        raise AnimateError(f"--sim {path}: expected a table of settings at the top")
    return data


def resolve_settings(defaults: dict, user: dict | None, where="--sim", emitters_from=None) -> dict:
    """``defaults`` overridden by ``user``: keys replace (``emitters`` as a whole list),
    ``turbulence`` merges field by field. Validated: AnimateError naming ``where`` and the
    parameter (``emitters_from``, when given, for the default emitters: ``--source X,Y,Z``)."""
    out = json.loads(json.dumps(defaults))
    user = user or {}
    known = set(Dynamics.__dataclass_fields__) | set(RUN_KEYS)
    extra = sorted(set(user) - known)
    if extra:
        raise AnimateError(
            f"{where}: unknown setting{'s' if len(extra) > 1 else ''} "
            f"{', '.join(repr(k) for k in extra)} (known: {', '.join(sorted(known))})"
        )
    for k, v in user.items():
        if k == "turbulence" and isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = {**out[k], **v}
        else:
            out[k] = v
    if out["initial"] not in ("scene", "none"):
        raise AnimateError(f"{where}: setting 'initial' = {out['initial']!r} must be 'scene' or 'none'")
    if out["initial_ages"] not in ("uniform", "zero"):
        raise AnimateError(f"{where}: setting 'initial_ages' = {out['initial_ages']!r} must be 'uniform' or 'zero'")
    pre = out["preroll"]
    if isinstance(pre, bool) or not isinstance(pre, (int, float)) or not (math.isfinite(pre) and pre >= 0):
        raise AnimateError(f"{where}: setting 'preroll' = {pre!r} must be a number >= 0 (seconds)")
    sub = out["substeps"]
    if isinstance(sub, bool) or not isinstance(sub, int) or not 1 <= sub <= MAX_SUBSTEPS:
        raise AnimateError(f"{where}: setting 'substeps' = {sub!r} must be an integer in [1, {MAX_SUBSTEPS}]")
    try:
        dyn = dynamics_of(out)
    except ValueError as e:
        own = emitters_from and "emitters" not in user and str(e).startswith("emitters[")
        raise AnimateError(f"{emitters_from if own else where}: {e}") from None
    out.update(json.loads(dyn.to_json()))  # normalised (vectors as lists, inf as "inf")
    return out


def dynamics_of(settings: dict) -> Dynamics:
    return Dynamics.from_dict({k: v for k, v in settings.items() if k not in RUN_KEYS})


# -- files -----------------------------------------------------------------------------------


def frame_name(f: int) -> str:
    return f"frame_{f:05d}"


def state_path(out: Path, f: int) -> Path:
    return out / "states" / f"state_{f:05d}.npz"


def _atomic(path: Path, write) -> Path:
    with atomic_path(path) as tmp:
        write(tmp)
    return path


def write_png(path: Path, pixels, names) -> bool:
    from .cli import preview

    bmp = preview(pixels, names)
    if bmp is None:
        return False
    _atomic(path, lambda p: bmp.write(str(p)))
    return True


def write_json_atomic(path: Path, obj) -> None:
    _atomic(path, lambda p: p.write_text(json.dumps(obj, indent=2, sort_keys=True)))


PREVIEW_SIZE = 512  # the preview's longest side at most (pixels): frames are averaged down


def _preview_frame(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 ``img`` averaged over f x f blocks, f the least integer that brings its
    longest side to ``PREVIEW_SIZE`` or below (1: as it is)."""
    h, w = img.shape[:2]
    f = -(-max(h, w) // PREVIEW_SIZE)
    if f <= 1:
        return img
    img = img[: h // f * f, : w // f * f].astype(np.float32)
    small = img.reshape(h // f, f, w // f, f, img.shape[2]).mean(axis=(1, 3))
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def write_preview(out: Path, frames: int, dt: float) -> Path | None:
    """``preview.gif`` of the frames' PNGs (imageio), at most ``PREVIEW_SIZE`` pixels on a side
    (a full 1920x1080 frame takes 6 MB in the stack, and the GIF grows with it), written
    atomically; None without PNGs."""
    import imageio.v3 as iio

    pngs = [out / f"{frame_name(f)}.png" for f in range(frames)]
    if not all(p.exists() for p in pngs):
        return None
    images = np.stack([_preview_frame(iio.imread(p)[..., :3]) for p in pngs])
    dest = out / "preview.gif"
    ms = max(20, round(1000 * dt / 10) * 10)  # GIF delays are in 1/100 s
    _atomic(dest, lambda p: iio.imwrite(p, images, duration=ms, loop=0))
    return dest


# -- the run ---------------------------------------------------------------------------------


@dataclass
class AnimationResult:
    """What ``animate`` did: frames rendered now, frames already there, where, and per frame
    (rendered now) the seconds of the step, the map's update and the render."""

    out: Path
    frames: int
    rendered: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    preview: Path | None = None
    mode: str = ""
    settings: dict = field(default_factory=dict)
    table_trials: list = field(default_factory=list)  # per renderer that tried: TableTrial's decision


def _identity(run: dict) -> dict:
    return {k: v for k, v in run.items() if k not in ("frames", "created")}


def _check_run(out: Path, run: dict) -> int:
    """The frame count of the run already in ``out`` (0 when there is none), after checking
    that it is this run (AnimateError naming what differs, or why it is not one)."""
    path = out / "run.json"
    if not path.exists():
        if any(out.glob("frame_*.exr")) or any((out / "states").glob("state_*.npz")):
            raise AnimateError(
                f"{out}: holds frames or states but no run.json: not a pm-animate folder of this run; use another -o"
            )
        return 0
    try:
        old = json.loads(path.read_text())
    except (ValueError, OSError) as e:  # (UnicodeDecodeError is a ValueError)
        raise AnimateError(f"{path}: unreadable ({e}); use another -o") from None
    frames = old.get("frames") if isinstance(old, dict) else None
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:  # (another tool's run.json)
        raise AnimateError(f"{path}: not a pm-animate run (no frame count in it); use another -o")
    a, b = _identity(old), _identity(run)
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise AnimateError(
            f"{out}: holds a run with other settings (differing: {', '.join(diff)}); "
            "use another -o to start a new animation"
        )
    return frames


LOCK_NAME = ".pm-animate.lock"


def lock_folder(out: Path):
    """An exclusive lock on ``out`` for this run (``out``/.pm-animate.lock, held until the
    returned file is closed; the system drops it when a killed process dies), or AnimateError
    naming the process that holds it. A run owns its folder: a second one would render the
    same frames and delete the first one's temporary files as stale. None where ``fcntl`` is
    missing (Windows)."""
    try:
        import fcntl
    except ImportError:
        return None
    fh = open(out / LOCK_NAME, "a+")  # held for the run: the caller closes it
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):  # a file system without
            fh.close()  # locks (some network mounts): run unlocked rather than refuse
            return None
        fh.seek(0)
        holder = fh.read().strip() or "unknown"
        fh.close()
        raise AnimateError(
            f"-o {out}: another pm-animate run (pid {holder}) is writing there; let it finish, or use another folder"
        ) from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def remove_stale_temporaries(out: Path) -> list:
    """Delete the hidden temporary files (``.NAME.PID.RANDOM.tmp...``) a killed run left in
    ``out`` and ``out/states``: a run owns its folder, so none of them is being written."""
    gone = []
    for d in (out, out / "states"):
        for p in d.glob(".*.tmp*"):
            if p.is_file() and (p.name.startswith((".frame_", ".state_", ".run.", ".preview."))):
                p.unlink(missing_ok=True)
                gone.append(p)
    return gone


def _contiguous_states(out: Path) -> int:
    """The last f such that states 0..f are all saved; -1 when none is."""
    f = -1
    while state_path(out, f + 1).exists():
        f += 1
    return f


def animate(
    scene,
    out,
    frames: int,
    dt: float,
    *,
    defines=None,
    variant=None,
    spp=None,
    seed: int = 0,
    sim=None,
    source=None,
    medium=None,
    workers=0,
    scheduler=None,
    client=None,
    update="auto",
    tables="auto",
    progress=True,
    preview=True,
) -> AnimationResult:
    """Run the loop; see the module doc. ``sim``: a dict of settings (``--sim``'s table) or a
    path; ``workers``: 0 renders here, N > 0 on a new LocalCluster of N processes; ``scheduler``
    an address, or ``client`` a ``dask.distributed.Client``, to render on an existing cluster;
    ``tables``: one of ``TABLE_MODES`` (``--tables``)."""
    import mitsuba as mi

    from .cli import render_attributes, use_variant

    scene = Path(scene)
    out = Path(out)
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or not 1 <= frames <= MAX_FRAMES:
        raise AnimateError(f"--frames must be an integer in [1, {MAX_FRAMES}], got {frames!r}")
    problem = seed_problem(seed, int(frames))  # frame f renders with seed + f
    if problem:
        raise AnimateError(problem)
    try:
        dt = check_dt(dt, "--dt")
    except ValueError as e:
        raise AnimateError(str(e).replace("dynamics: parameter '--dt'", "--dt")) from None
    if spp is not None and (isinstance(spp, bool) or not isinstance(spp, int) or spp < 1):
        raise AnimateError(f"--spp must be an integer >= 1, got {spp!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise AnimateError(f"--workers must be an integer >= 0, got {workers!r}")
    if tables not in TABLE_MODES:
        raise AnimateError(f"--tables must be one of {', '.join(TABLE_MODES)}, got {tables!r}")
    tables = tables if frames >= TABLE_TRIAL_MIN_FRAMES else "scene"  # too short to repay a trial
    if not scene.is_file():
        raise AnimateError(f"scene file not found: {scene}")
    defines = {k: str(v) for k, v in (defines or {}).items()}
    variant = use_variant(variant, AnimateError)
    user = read_sim_file(sim) if isinstance(sim, (str, os.PathLike)) else sim

    # The scene, here: its gas (the initial state and the defaults), and the local renderer.
    local = workers == 0 and scheduler is None and client is None
    spec = RenderSpec(str(scene.resolve()), tuple(sorted(defines.items())), variant, medium, spp, update, tables=tables)
    if local:
        renderer = FrameRenderer(spec)
        gas_scene, gas = renderer.scene, renderer.medium
    else:
        renderer = None
        try:
            gas_scene = mi.load_file(str(scene), **defines)
        except Exception as e:  # noqa: BLE001
            raise AnimateError(f"{scene}: failed to load:\n{load_error(e)}") from None
        gas = find_particlemap(gas_scene, medium, where=str(scene))
    spec = RenderSpec(spec.scene, spec.defines, variant, gas.id(), spp, update, tables=tables)
    start = initial_positions(gas)
    where = f"--sim {sim}" if isinstance(sim, (str, os.PathLike)) else "--sim"
    if sim is None:  # (errors in the defaults are the scene's, not a --sim the user never gave)
        where = f"{scene}: the dynamics drawn from its gas (no --sim given)"
    defaults = default_settings(start, medium_bounds(gas_scene, gas), source, world_up(gas) or (0.0, 1.0, 0.0))
    from_source = None if source is None else f"--source {','.join(f'{float(v):g}' for v in source)}"
    settings = resolve_settings(defaults, user, where, emitters_from=from_source)
    dyn = dynamics_of(settings)
    if (settings["initial"] == "none" or not len(start)) and not any(e.rate > 0 for e in dyn.emitters):
        advice = "--sim" if sim is None else where
        raise AnimateError(  # (every frame would be the same empty gas)
            f"{scene}: nothing to animate: the gas starts with no particles (the scene's hold none, or "
            f"setting 'initial' = 'none') and no emitter has a rate > 0; give one in {advice} (or --source X,Y,Z "
            "with particles in the scene to size it)"
        )
    step = dt / int(settings["substeps"])
    try:  # here, before the output folder is touched, not at the first step
        dyn.check_step(step)
    except ValueError as e:
        raise AnimateError(f"{where}: {e}") from None
    pre_steps = math.ceil(settings["preroll"] / step - 1e-9) if settings["preroll"] > 0 else 0
    if pre_steps > MAX_PREROLL_STEPS:  # (it would run for hours before frame 0, showing nothing)
        raise AnimateError(
            f"{where}: setting 'preroll' = {settings['preroll']:g} s in steps of --dt / substeps = {step:g} s "
            f"takes {pre_steps:.3g} steps, more than {MAX_PREROLL_STEPS}: use a larger --dt or a shorter pre-roll"
        )
    _check_memory(
        dyn,
        settings,
        len(start),
        frames,
        dt,
        where,
        *_bytes_per_particle(local, bool(scheduler) or client is not None, workers),
    )
    scene_spp = int(gas_scene.sensors()[0].sampler().sample_count())
    film = [int(v) for v in gas_scene.sensors()[0].film().crop_size()]
    problem = _render.film_problem(*film)
    if problem:  # here, not at frame 0's render
        raise AnimateError(f"{scene}: {problem}")
    if not local:
        del gas_scene, gas
    run = {
        "scene": spec.scene,
        "scene_sha256": hashlib.sha256(scene.read_bytes()).hexdigest(),
        "defines": defines,
        "variant": variant,
        "medium": spec.medium,
        "spp": spp or scene_spp,
        "seed": int(seed),
        "dt": dt,
        "film": film,
        "source": None if source is None else [float(v) for v in source],
        "settings": settings,
        "frames": int(frames),
    }
    # An existing cluster is reached before anything is written: a wrong address leaves no folder.
    own_client = lock = own_cluster = None

    def release():  # what this run opened, on any way out
        for held in (own_client, own_cluster, lock):
            if held is not None:
                held.close()

    if not local and client is None and scheduler:
        client = own_client = _connect(scheduler, workers)[0]
    try:
        problem = folder_problem(out) or folder_problem(out / "states")
        if problem:
            raise AnimateError(problem)
        lock = lock_folder(out)
        old_frames = _check_run(out, run)
        remove_stale_temporaries(out)
        write_json_atomic(out / "run.json", {**run, "frames": max(int(frames), old_frames)})

        done = {f for f in range(frames) if (out / f"{frame_name(f)}.exr").exists()}
        result = AnimationResult(out, int(frames), skipped=sorted(done), settings=settings)
        for f in sorted(done):  # an EXR whose PNG a kill left unwritten: the PNG from the EXR
            png = out / f"{frame_name(f)}.png"
            if not png.exists():
                from .exr import read_exr

                px, names, _ = read_exr(out / f"{frame_name(f)}.exr")
                write_png(png, px, names)
        settings_json = json.dumps(settings, sort_keys=True, separators=(",", ":"))
        substeps = int(settings["substeps"])
        log = out / "frames.log"
    except BaseException:
        release()
        raise

    def write_frame(f, r, st_time, t_step):
        attrs = render_attributes(scene, variant, r["spp"], seed + f, r["integrator"], defines, r["render_seconds"])
        attrs.update(
            {
                "frame": int(f),
                "frames": int(frames),
                "time": float(st_time),
                "dt": float(dt),
                "particles": int(r["particles"]),
                "medium": spec.medium,
                "dynamics": settings_json,
                "update": r["mode"],
                "update_seconds": float(r["update_seconds"]),
                "step_seconds": float(t_step),
                "state_seconds": float(state_seconds.get(f, 0.0)),
                "table_cells": int(r.get("table_cells", 0)),
            }
        )
        from .exr import write_exr

        exr_path = out / f"{frame_name(f)}.exr"
        write_exr(exr_path, r["pixels"], r["channels"], attrs)  # the frame exists from here on
        write_png(out / f"{frame_name(f)}.png", r["pixels"], r["channels"])
        with open(log, "a") as fh:
            fh.write(
                json.dumps(
                    {
                        "frame": int(f),
                        "pid": os.getpid(),
                        "worker_pid": r["pid"],
                        "time": float(st_time),
                        "particles": int(r["particles"]),
                        "written": time.time(),
                    }
                )
                + "\n"
            )
            fh.flush()
            os.fsync(fh.fileno())
        result.rendered.append(int(f))
        result.timings[int(f)] = {
            "step": t_step,
            "state": state_seconds.get(f, 0.0),
            "update": r["update_seconds"],
            "render": r["render_seconds"],
            "particles": r["particles"],
        }
        result.mode = r["mode"]
        if r.get("tables_trial"):
            result.table_trials.append({"worker_pid": r["pid"], **r["tables_trial"]})

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=frames, initial=len(done), unit="frame", desc=scene.name, file=sys.stderr, dynamic_ncols=True)

    try:
        if not local and client is None:
            client, own_cluster = _connect(scheduler, workers)
            if own_cluster is not None:
                spec = RenderSpec(
                    spec.scene,
                    spec.defines,
                    variant,
                    spec.medium,
                    spp,
                    update,
                    drjit_threads=max(1, (os.cpu_count() or 1) // workers),
                    tables=tables,
                )
        pending = {}  # future -> (frame, time, step seconds)
        ac = None
        if not local:
            from dask.distributed import as_completed

            ac = as_completed()
            max_pending = 2 * max(1, len(client.scheduler_info().get("workers", {})) or workers or 1) + 1
        run_key = hashlib.sha256(json.dumps(_identity(run), sort_keys=True).encode()).hexdigest()[:12]

        def harvest(block: bool):
            while pending and (block or len(pending) >= max_pending):
                fut = next(ac)
                f, st_time, t_step = pending.pop(fut)
                try:
                    r = fut.result()
                except AnimateError as e:
                    raise AnimateError(f"frame {f}: {e}") from None
                except Exception as e:
                    raise AnimateError(f"frame {f}: rendering failed on a worker: {type(e).__name__}: {e}") from e
                write_frame(f, r, st_time, t_step)
                if bar is not None:
                    bar.set_postfix_str(f"{r['particles']} particles", refresh=False)
                    bar.update(1)
                if not block:
                    return

        last = _contiguous_states(out)
        sim = None
        state_seconds = {}  # frame -> seconds writing its state (frames whose state was written)
        for f in range(frames):
            t0 = time.perf_counter()
            if f <= last:
                if f in done:
                    continue
                st = State.load(state_path(out, f))
            else:
                try:
                    if sim is None and last < 0:
                        sim = _start(dyn, settings, start, dt / substeps)
                    else:
                        if sim is None:
                            sim = Simulation.resume(dyn, state_path(out, last))
                        for _ in range(substeps):
                            sim.step(dt / substeps)
                except FloatingPointError as e:  # a runaway simulation: the frames before it stay
                    raise AnimateError(f"frame {f}: {e} ({where})") from None
                t1 = time.perf_counter()
                try:
                    sim.save(state_path(out, f))
                except OSError as e:  # (a full disk: a message naming the file, not a traceback)
                    raise AnimateError(
                        f"{state_path(out, f)}: cannot write the simulation's state ({e.strerror or e})"
                    ) from None
                # Timed apart from the step: at 1M particles the 56 MB file took 0.25 s here,
                # 3x the step, and read as the simulation's cost.
                state_seconds[f] = time.perf_counter() - t1
                st = sim.state
            t_step = (t1 if f in state_seconds else time.perf_counter()) - t0
            if f in done:
                continue
            try:
                pos = st.positions_f32()
            except FloatingPointError as e:
                raise AnimateError(f"frame {f}: {e} ({where})") from None
            if local:
                try:
                    r = renderer.render(pos, seed + f)
                except (AnimateError, ValueError) as e:  # (the medium's check of the new particles)
                    raise AnimateError(f"frame {f}: {e}") from None
                write_frame(f, r, st.time, t_step)
                if bar is not None:
                    bar.set_postfix_str(f"{r['particles']} particles", refresh=False)
                    bar.update(1)
            else:
                # The particles travel inside the task (not scattered to one worker, whose death
                # would lose them): the scheduler can rerun the task on any worker.
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=".*[Ll]arge graph")
                    fut = client.submit(
                        render_task,
                        spec,
                        f,
                        pos,
                        seed + f,
                        retries=2,
                        pure=False,
                        key=f"pm-animate-{run_key}-{frame_name(f)}",
                    )
                pending[fut] = (f, st.time, t_step)
                ac.add(fut)
                harvest(block=False)
        if not local:
            harvest(block=True)
        result.rendered.sort()
        if preview:
            result.preview = write_preview(out, frames, dt)
    finally:
        if bar is not None:
            bar.close()
        if own_cluster is not None:
            client.close()  # (the client of our own LocalCluster, before the cluster)
        release()
    return result


def _bytes_per_particle(local: bool, remote, workers: int):
    """(bytes, how): the memory a particle takes on this machine in a frame, and how that adds
    up. In this process, the step and the map's update (``BYTES_PER_PARTICLE``); with a cluster
    elsewhere (``remote``), the step alone (its workers' memory is theirs); with our own
    LocalCluster, the step here and the map in each of its ``workers`` processes."""
    if local:
        return BYTES_PER_PARTICLE, "in this process"
    if remote:
        return SIMULATION_BYTES_PER_PARTICLE, "for the simulation here"
    per = SIMULATION_BYTES_PER_PARTICLE + workers * WORKER_BYTES_PER_PARTICLE
    return per, (
        f"here: the simulation's {SIMULATION_BYTES_PER_PARTICLE} and {WORKER_BYTES_PER_PARTICLE} in each of "
        f"{workers} local Dask workers; fewer --workers, or --local, take less"
    )


def _check_memory(
    dyn: Dynamics, settings: dict, initial: int, frames: int, dt: float, where: str, per: int, how: str
) -> None:
    """AnimateError when the particles the run will hold at its most, expected from the
    emitters (their rates over the lifetime, or over the run where that is shorter) and the
    initial ones, need more than this machine's memory at ``per`` bytes each (``how``: where
    they are held, ``_bytes_per_particle``): the run would be killed by the system mid-way, not
    stopped with a message. Particles leaving the bounds only lower the count, so a run refused
    here could not have fitted."""
    memory = _render.physical_memory()
    rate = sum(float(e.rate) for e in dyn.emitters)
    if not memory or rate <= 0.0:
        return
    span = min(float(dyn.lifetime), float(settings["preroll"]) + frames * dt)
    count = (initial if settings["initial"] == "scene" else 0) + rate * span
    if count * per > memory:
        raise AnimateError(
            f"{where}: the emitters (rate {rate:g} particles/s in all, over {span:g} s: the lifetime, or the "
            f"run if shorter) make about {count:.3g} particles, about {count * per / 2**30:.3g} GiB "
            f"at {per} bytes a particle in a frame (measured; {how}), more "
            f"than this machine's {memory / 2**30:.3g} GiB: lower the rate or the lifetime"
        )


def _start(dyn: Dynamics, settings: dict, start, dt: float) -> Simulation:
    """The simulation at frame 0: the initial particles (or none), then the pre-roll."""
    initial = start if settings["initial"] == "scene" else None
    ages = "uniform" if settings["initial_ages"] == "uniform" else None
    sim = Simulation(dyn, initial=initial, initial_ages=ages if initial is not None else None)
    if settings["preroll"] > 0:
        sim.advance(settings["preroll"], dt)
    return sim


def _connect(scheduler, workers):
    """A Dask client: to ``scheduler``, or to a new LocalCluster of ``workers`` processes."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as e:
        raise AnimateError(f"rendering on Dask needs dask[distributed] ({e}); or use --local") from None
    if scheduler:
        from distributed.comm.addressing import parse_address, parse_host_port

        try:  # before any Client: one that fails to start is left to the garbage collector (below)
            scheme, location = parse_address(scheduler)
            if scheme in ("tcp", "tls", "ws", "wss"):
                parse_host_port(location)  # (these need a port)
        except ValueError as e:
            raise AnimateError(f"--scheduler {scheduler}: not a scheduler address ({e})") from None
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT), None
        except (OSError, TimeoutError, ValueError) as e:
            failure = f"--scheduler {scheduler}: cannot connect: {e}"
        # A Client that failed to start is garbage in a reference cycle. Collected later, inside
        # another Client's or cluster's start, its close() waits on a lock distributed's loop
        # runners share, which that start holds: the process hung (a LocalCluster after an
        # unparsable address, in the test suite). Collected here, no such lock is held.
        gc.collect()
        raise AnimateError(failure)
    import logging

    cluster = LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.WARNING
    )
    return Client(cluster), cluster


# -- the command line ------------------------------------------------------------------------


def _point(text: str):
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expects X,Y,Z (three finite numbers), got {text!r}")
    return v


def _seconds(text: str) -> float:
    """--dt's seconds: a number (0.04) or a fraction of two (1/24: exactly the float 1 / 24, as
    a rounded 0.0416667 is not; a run at that dt drifts from one at 1 / 24 by 1e-5 by frame 0)."""
    num, slash, den = text.partition("/")
    try:
        return float(num) / float(den) if slash else float(text)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds or a fraction such as 1/24") from None


def _parser():
    ap = argparse.ArgumentParser(prog=PROG, description=description(__doc__))
    ap.add_argument("scene", type=Path, help="Mitsuba scene file (.xml) with a particlemap medium")
    ap.add_argument("-o", "--output", type=path_arg, required=True, help="folder for the frames")
    ap.add_argument("--frames", type=int, required=True, help="number of frames (1 to 1000000)")
    ap.add_argument(
        "--dt", type=_seconds, required=True, help="seconds between frames (> 0): a number, or a fraction as 1/24"
    )
    ap.add_argument("--sim", type=Path, help="dynamics settings (.json or .toml)")
    ap.add_argument("--source", type=_point, metavar="X,Y,Z", help="start empty, with an emitter at this point")
    ap.add_argument("--medium", help="id of the particlemap medium (when the scene has several)")
    add_variant_defines(ap)
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel (overrides the scene)")
    ap.add_argument("--seed", type=int, default=0, help="frame f renders with seed SEED + f")
    g = ap.add_mutually_exclusive_group()
    g.add_argument(
        "--workers",
        type=int,
        default=None,
        help="Dask LocalCluster worker processes (default: the CPU count; 0: render here)",
    )
    g.add_argument("--local", action="store_true", help="render in this process (--workers 0)")
    g.add_argument("--scheduler", metavar="ADDRESS", help="render on this Dask cluster")
    ap.add_argument(
        "--update",
        choices=("auto", "inplace", "reload"),
        default="auto",
        help="how frames give the scene new particles (default: in place if the medium supports it)",
    )
    ap.add_argument(
        "--tables",
        choices=TABLE_MODES,
        default="auto",
        help="candidate tables: time frames with and without them and keep the cheaper "
        "(auto, the default; the images are the same) or as the scene says (scene)",
    )
    ap.add_argument("--no-preview", action="store_true", help="no preview.gif")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return ap


@plain_warnings(PROG)
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from .cli import parse_defines

    defines = parse_defines(args.defines, prog=PROG)
    workers = 0 if args.local else (args.workers if args.workers is not None else (os.cpu_count() or 1))
    if args.scheduler:
        workers = 0
    t0 = time.perf_counter()
    try:
        r = animate(
            args.scene,
            args.output,
            args.frames,
            args.dt,
            defines=defines,
            variant=args.variant,
            spp=args.spp,
            seed=args.seed,
            sim=args.sim,
            source=args.source,
            medium=args.medium,
            workers=workers,
            scheduler=args.scheduler,
            update=args.update,
            tables=args.tables,
            progress=not args.quiet,
            preview=not args.no_preview,
        )
    except (AnimateError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # writing a frame or a log (a full disk): the file and why, not a traceback
        print(f"{PROG}: error: {os_error_text(e)}; run the same command again to resume", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    secs = time.perf_counter() - t0
    where = (
        "in this process"
        if workers == 0 and not args.scheduler
        else f"on {args.scheduler}"
        if args.scheduler
        else f"on {workers} Dask worker{'' if workers == 1 else 's'}"
    )
    n, old = len(r.rendered), len(r.skipped)
    there = f" ({old} {'was' if old == 1 else 'were'} already there)" if old else ""
    msg = (
        f"{PROG}: {args.scene.name}: {n} frame{'' if n == 1 else 's'} rendered {where} in {secs:.1f} s{there}; "
        f"frames in {r.out}{f', preview {r.preview}' if r.preview else ''}"
    )
    print(msg)
    if r.timings:
        print(f"{PROG}: {timing_summary(r.timings)}")
    for t in r.table_trials:
        compiled = " (compiling its kernels)" if t["compiled"] else ""
        print(
            f"{PROG}: candidate tables: a frame took {t['with']:.3f} s with them, {t['without']:.3f} s "
            f"without{compiled}; kept {t['kept']} them at {t['particles']} particles (renderer {t['worker_pid']})"
        )
    return 0


def timing_summary(timings: dict) -> str:
    """One line of per-frame medians from ``AnimationResult.timings`` (seconds): the step, the
    map's update (its share of step + update + render: the paper's loop per frame), the
    render, and writing the state file (pm-animate's own cost, outside the paper's loop). The
    first frame this run rendered compiles the kernels, so it is left out where later frames
    exist."""
    rows = [t for f, t in sorted(timings.items()) if f > min(timings)] or list(timings.values())
    med = {k: statistics.median(float(t.get(k, 0.0)) for t in rows) for k in ("step", "update", "render", "state")}
    share = med["update"] / max(med["step"] + med["update"] + med["render"], 1e-12)
    return (
        f"per frame (median of {len(rows)}): step {med['step']:.3f} s, map update {med['update']:.3f} s "
        f"({100 * share:.1f}% of the frame), render {med['render']:.2f} s; state file {med['state']:.3f} s"
    )


if __name__ == "__main__":
    sys.exit(main())
