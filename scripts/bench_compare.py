#!/usr/bin/env python3
"""Benchmark: the particle map against gridvolume voxelisations, speed against accuracy (pm-compare).

A benchmark, not a test: issue 9's "our answer". For each case (``scenes/spiral.xml``;
``scenes/smoke_trails.xml`` at k2 = 100 and at k2 = 30; ``scenes/eg99.xml``;
``scenes/steam_cup.xml``, steam from a cup on a table beside a glass marble with a homogeneous
interior), each framing (``usual``: the scene's camera; ``closeup``: the same camera origin, a
``CLOSEUP_FOV``-degree field of view aimed at a detailed part of the gas, through the scenes'
``fov`` and ``target`` defaults, where grid voxels are larger than the pixel footprint) and each
integrator (``volpath`` and ``pmvolpath`` with max_depth 16, multiple scattering; ``lowalbedo``
with ``attenuation=beer``, single scattering), it runs ``pm-compare`` in this process: the
particle map and its voxelisations at ``--resolutions`` (default 32, 64, 128 cells along the
box's longest axis), each at every spp of ``--spp-list`` with two seeds, against a particle-map
reference of ``--reference-spp`` samples made in two halves. From each run's results.json it
keeps every figure (RMSE, relMSE and FLIP, each split into noise and bias with standard errors;
voxelisation, load and render seconds; memory) and reads the Pareto answers twice: against
render time (the cost that grows with pixels and samples) and against total time (pm-compare's
default: scene load, plus voxelising and the grid scene's load for grids, plus render; at these
small images the set-up dominates it). The readings, all in relMSE: at equal time which method
is more accurate, at equal error which is faster, and the coarsest grid whose bias is below its
noise at each spp. Where a grid's measured runs do not span the time (or error) in question,
pm-compare's reading has no value; this script adds one from the grid's measured noise and
bias (noise ~ 1/spp, render time affine in spp, bias fixed), marked '*' in the table and kept
apart in the JSON (``*_model``). A second reading of "grid needed": the coarsest grid whose
relMSE bias is not significant at the highest spp (z = bias / standard error < 2).

Cache: every pm-compare run keeps its output folder under ``--cache`` (default
out/bench_compare/, git-ignored): CASE/FRAMING/ holds the grids and renders of all three
integrators (pm-compare's keys keep them apart); each integrator's report (results.json,
chart.png, reference, images/, diff/) is moved into CASE/FRAMING/INTEGRATOR/ after its run, with
the run's log. pm-compare resumes per render, so an interrupted benchmark rerun with the same
flags does only what is missing (Ctrl-C stops after the current render; exit status 130).

Writes ``--out``/bench_compare.json (settings, machine, every cell's figures, the readings, the
memory table, the printed summary), one chart per case ``bench_compare_CASE.png`` (relMSE of one
render against render seconds, log-log, one line per method, the Pareto front circled; a panel
per framing x integrator) and ``bench_compare_memory.png`` (memory against grid resolution:
grids as resolution^3 x 4 bytes and as voxelised, the particle maps as lines at their bytes;
and the maps' bytes against particle count), and prints a summary table. Every reading names a
winner only beyond pm-compare's tie band (``compare.TIE_Z`` = 2 standard errors of relMSE,
``compare.TIME_TOLERANCE`` = 10% of time), the modelled figures included (their standard error
the relative one of the run they scale from); the tallies count, at the map's highest spp and
over every spp, the readings a grid wins, the map wins and the ties, and the "GRID WINS" and
"MAP WINS" lists say where. ``--reread JSON`` renders nothing: it reads a run's kept figures
again with this code's readings and rewrites its JSON (with a ``reread`` entry), table and
charts.

Size and time (2 shared cores): the full run is 30 pm-compare runs, each 4 methods x 3 spp x 2
seeds plus a 256-spp reference at 64x64; measured from an empty cache: 7.8 min on a Zen 3 EPYC
(12.8 min before lowalbedo's beer march took its points from the majorant), 14.1 min on a
first-generation one (``znver1``). A rerun over a full cache (nothing to
render) takes about 15 s per run, and reads the cached renders whatever the code: clear
``--cache`` after changing the renderer. ``--quick`` takes about 10 s.

JSON layout: ``machine`` (harness.machine_info), ``settings`` (res, spp_list, reference_spp,
resolutions, cases with their defines and close-up targets, framings, integrators, time axes),
``runtime_seconds``; ``cells``: one per (case, framing, integrator) with its pm-compare command,
status, wall seconds, camera, ``pixel_footprint``, ``voxel_size`` and ``voxel_over_pixel`` per
grid, ``reference``, ``methods`` (load / voxelise seconds, memory bytes: the map's tree, bound
grid and tables; the grids' cells), ``configurations`` (per method and spp: render seconds of
both seeds, set-up and total seconds, rmse / relmse / flip with value, noise, bias and standard
errors, bias_below_noise, relmse_bias_z), ``readings`` (per time axis: the Pareto front and the
coarsest grid within noise per spp) and ``summary`` (per time axis the equal-time and
equal-error rows, measured and modelled, the winners, the grid needed, bias z-scores, memory);
``memory``: per case the map's bytes (tree, bound grid + tables), particles, the resolution
whose cube grid takes as much, and the grids' bytes against resolution^3 x 4; ``summary``: the
printed table's rows, the legend and the GRID WINS lines.

Usage::

    python scripts/bench_compare.py [--quick] [--res 64] [--spp-list 4,16,64]
        [--reference-spp 256] [--resolutions 32,64,128] [--cases ...] [--framings ...]
        [--integrators ...] [--cache out/bench_compare] [--out docs] [--variant llvm_ad_rgb]
        [-v]

``--quick``: spiral, close-up, pmvolpath, 32x32, spp 2 and 8, reference 32 spp, grids 32 and
64; output under CACHE/quick/ (its docs in CACHE/quick/docs unless --out is given). An
interrupted run (Ctrl-C) writes no docs: rerun the same command to resume.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import harness

PM = "particlemap"
CLOSEUP_FOV = 9.0


@dataclass
class Case:
    scene: str  # file under scenes/
    defines: dict = field(default_factory=dict)
    target: str = ""  # the close-up's look-at target (world units)
    what: str = ""


#: Close-up targets: the median position of the particles seen near a chosen image point of the
#: usual framing (edges and thin parts: the spiral's upper arm bending, the top of the middle
#: smoke trail where it breaks up, the right '9' of EG 99, the steam plume's middle).
CASES = {
    "spiral": Case("spiral.xml", {}, "-0.405,0.221,-0.426", "20k particles, k2 = 30"),
    "smoke_k100": Case("smoke_trails.xml", {"k2": "100"}, "-0.021,0.618,0.305", "100k particles, k2 = 100"),
    "smoke_k30": Case("smoke_trails.xml", {"k2": "30"}, "-0.021,0.618,0.305", "100k particles, k2 = 30"),
    "eg99": Case("eg99.xml", {}, "0.696,-0.022,0.004", "8200 particles, k2 = 30"),
    "steam_cup": Case(
        "steam_cup.xml",
        {},
        "-0.085,0.98,0.024",
        "60k particles, k2 = 80; cup, table, glass marble (homogeneous medium)",
    ),
}
FRAMINGS = ("usual", "closeup")
INTEGRATORS = {
    "volpath": "volpath:max_depth=16",
    "lowalbedo_beer": "lowalbedo:attenuation=beer",
    "pmvolpath": "pmvolpath:max_depth=16",
}
INTEGRATOR_LABEL = {
    "volpath": "volpath (multiple scattering)",
    "lowalbedo_beer": "lowalbedo beer (single scattering)",
    "pmvolpath": "pmvolpath (multiple scattering)",
}
#: What pm-compare writes per call into its output folder (the rest, grids/ runs/ reference/,
#: is keyed by settings and shared).
REPORT_FILES = ("results.json", "chart.png", "reference.exr", "reference.png", "images", "diff")
FULL = {"res": 64, "spp_list": "4,16,64", "reference_spp": 256, "resolutions": "32,64,128"}
QUICK = {
    "res": 32,
    "spp_list": "2,8",
    "reference_spp": 32,
    "resolutions": "32,64",
    "cases": ["spiral"],
    "framings": ["closeup"],
    "integrators": ["pmvolpath"],
}


def short(method: str) -> str:
    return "map" if method == PM else method.replace("grid", "g")


# -- running pm-compare ------------------------------------------------------------------------


class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self.streams = streams

    def write(self, s):
        for st in self.streams:
            st.write(s)
        return len(s)

    def flush(self):
        for st in self.streams:
            st.flush()


def run_cell(cfg, case_name, framing, integ, verbose) -> dict:
    """One pm-compare run (resuming what is cached); returns its results.json with our extras."""
    from pm_medium.tools import compare

    case = CASES[case_name]
    defines = {**case.defines, "res": str(cfg["res"])}
    if framing == "closeup":
        defines.update(fov=f"{CLOSEUP_FOV:g}", target=case.target)
    shared = cfg["cache"] / case_name / framing
    report = shared / integ
    argv = [
        str(harness.SCENES / case.scene),
        "-o",
        str(shared),
        "-m",
        cfg["variant"],
        "-q",
        "--integrator",
        INTEGRATORS[integ],
        "--resolutions",
        cfg["resolutions"],
        "--spp-list",
        cfg["spp_list"],
        "--reference-spp",
        str(cfg["reference_spp"]),
        "--metric",
        "relmse",
    ]
    for k, v in defines.items():
        argv += ["-D", f"{k}={v}"]
    shared.mkdir(parents=True, exist_ok=True)
    for name in REPORT_FILES:  # never read another integrator's report
        p = shared / name
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    cell = {
        "case": case_name,
        "framing": framing,
        "integrator": integ,
        "integrator_spec": INTEGRATORS[integ],
        "scene": f"scenes/{case.scene}",
        "defines": defines,
        "output": _rel(report),
        "pm_compare": "pm-compare " + " ".join(_rel(a) if a.startswith("/") else a for a in argv),
    }
    log = io.StringIO()
    t0 = time.perf_counter()
    out = _Tee(log, sys.stdout) if verbose else log
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            rc = compare.main(argv)
        except KeyboardInterrupt:
            rc = 130
        except Exception as e:  # noqa: BLE001 -- one failed cell must not stop the others
            print(f"bench_compare: pm-compare raised {type(e).__name__}: {e}")
            rc = -1
    wall = time.perf_counter() - t0
    report.mkdir(parents=True, exist_ok=True)
    (report / "pm-compare.log").write_text(log.getvalue())
    for name in REPORT_FILES:
        src, dst = shared / name, report / name
        if src.exists():
            if dst.is_dir():
                shutil.rmtree(dst)
            src.replace(dst)
    history_path = report / "wall_seconds.json"
    history = _read_json(history_path) or []
    history.append(wall)
    history_path.write_text(json.dumps(history))
    cell.update(rc=rc, wall_seconds=wall, wall_seconds_history=history)
    if rc == 130:
        raise KeyboardInterrupt
    res = _read_json(report / "results.json") if rc == 0 else None
    if res is None:
        tail = "\n".join(log.getvalue().strip().splitlines()[-5:])
        cell["status"] = f"failed (pm-compare exit {rc}): {tail}"
        return cell
    cell["status"] = "ok"
    return digest(cell, res)


# -- what we keep from a results.json ------------------------------------------------------------


def _rel(p) -> str:
    p = Path(p)
    try:
        return str(p.resolve().relative_to(harness.ROOT))
    except ValueError:
        return str(p)


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _vol_box(path) -> list | None:
    """The (min, max) box in a .vol file's header."""
    try:
        with open(path, "rb") as f:
            head = f.read(48)
        box = np.frombuffer(head[24:48], "<f4").astype(float)
        return [box[:3].tolist(), box[3:].tolist()]
    except (OSError, ValueError):
        return None


def _camera_origin(scene_file: Path) -> np.ndarray:
    m = re.search(r'<lookat\s+origin="([^"]+)"', scene_file.read_text())
    return np.array([float(v) for v in re.split(r"[,\s]+", m.group(1).strip())])


def digest(cell: dict, res: dict) -> dict:
    from pm_medium.tools import compare

    methods = res["methods"]
    configs = res["configurations"]
    kept = []
    for c in configs:
        met = {k: v for k, v in c["metrics"].items()}
        met["flip"] = {k: v for k, v in (met.get("flip") or {}).items() if k != "parameters"}
        rel = met["relmse"]
        z = (rel["bias"] / rel["bias_se"]) if rel.get("bias_se") else None
        kept.append(
            {
                "method": c["method"],
                "spp": c["spp"],
                "render_seconds": c["render_seconds"],
                "render_seconds_seeds": c["render_seconds_seeds"],
                "setup_seconds": c["setup_seconds"],
                "total_seconds": c["total_seconds"],
                "metrics": met,
                "bias_below_noise": c["bias_below_noise"],
                "relmse_bias_z": z,
            }
        )
    # Voxels against the pixel footprint at the close-up target (or the scene's look-at point).
    scene_file = harness.ROOT / cell["scene"]
    origin = _camera_origin(scene_file)
    tgt = cell["defines"].get("target")
    if tgt is None:
        m = re.search(r'<default\s+name="target"\s+value="([^"]+)"', scene_file.read_text())
        tgt = m.group(1)
    target = np.array([float(v) for v in re.split(r"[,\s]+", tgt.strip())])
    fov = float(
        cell["defines"].get("fov")
        or re.search(r'<default\s+name="fov"\s+value="([^"]+)"', scene_file.read_text()).group(1)
    )
    dist = float(np.linalg.norm(target - origin))
    footprint = 2 * dist * math.tan(math.radians(fov) / 2) / float(cell["defines"]["res"])
    voxel = {}
    for name, m in methods.items():
        if m.get("kind") == "grid":
            vol = Path(m["scene"]).with_suffix(".vol")
            box = _vol_box(vol)
            if box:
                ext = np.subtract(box[1], box[0])
                voxel[name] = float(np.max(ext / np.asarray(m["resolution"], float)))
    cell.update(
        {
            "film": res["film"],
            "spp_list": res["spp_list"],
            "resolutions": res["resolutions"],
            "seeds": res["seeds"],
            "reference": res["reference"],
            "camera": {"origin": origin.tolist(), "target": target.tolist(), "fov_degrees": fov, "distance": dist},
            "pixel_footprint": footprint,
            "voxel_size": voxel,
            "voxel_over_pixel": {k: v / footprint for k, v in voxel.items()},
            "methods": {
                k: {kk: (_rel(vv) if kk == "scene" else vv) for kk, vv in m.items()} for k, m in methods.items()
            },
            "configurations": kept,
            "readings": {"render": compare.readings(configs, methods, "relmse", "render"), "total": res["readings"]},
        }
    )
    cell["summary"] = summarise(cell)
    # pm-compare's equal-time / equal-error rows are in the summary (with the model's figures)
    cell["readings"] = {
        tk: {k: v for k, v in r.items() if k not in ("equal_time", "equal_error")} for tk, r in cell["readings"].items()
    }
    return cell


def _time_model(cs):
    """Render seconds as a + b spp, from a method's two highest-spp runs (b > 0; else through
    the origin from the highest), and that run (its noise is what scales)."""
    cs = sorted(cs, key=lambda c: c["spp"])
    top = cs[-1]
    b = top["render_seconds"] / top["spp"]
    a = 0.0
    if len(cs) > 1:
        lo = cs[-2]
        slope = (top["render_seconds"] - lo["render_seconds"]) / (top["spp"] - lo["spp"])
        if slope > 0:
            b, a = slope, max(0.0, top["render_seconds"] - slope * top["spp"])
    return a, b, top


def _model_error(cs, seconds, tk):
    """relMSE a grid would reach in ``seconds`` (time axis ``tk``) by a model of its measured
    runs: its bias and the reference's noise stay, its noise falls as 1/spp, and its render
    time is affine in spp (``_time_model``; the set-up is fixed). None where the time does not
    allow one sample."""
    a, b, top = _time_model(cs)
    setup = top["setup_seconds"] if tk == "total" else 0.0
    spp = (seconds - setup - a) / b
    if spp < 1:
        return None
    r = top["metrics"]["relmse"]
    return max(r["bias"], 0.0) + (r["reference"] or 0.0) + r["noise"] * top["spp"] / spp


def _model_time(cs, error, tk):
    """Time (axis ``tk``) a grid would take to reach relMSE ``error`` by the same model; None
    where its bias (plus the reference's noise) is above that error."""
    a, b, top = _time_model(cs)
    r = top["metrics"]["relmse"]
    room = error - max(r["bias"], 0.0) - (r["reference"] or 0.0)
    if room <= 0:
        return None
    spp = max(1.0, r["noise"] * top["spp"] / room)
    return (top["setup_seconds"] if tk == "total" else 0.0) + a + b * spp


class _Grid:
    """One grid's error and time on a time axis: measured (pm-compare's log-log line through
    its runs) where its runs span the time or error in question, else the noise/bias model of
    ``_model_error`` / ``_model_time``; with standard errors, for the tie band."""

    def __init__(self, cs, tk):
        from pm_medium.tools import compare

        self.c, self.cs, self.tk = compare, cs, tk
        key = f"{tk}_seconds"
        self.line = [(c[key], c["metrics"]["relmse"]["value"], c["metrics"]["relmse"]["se"]) for c in cs]
        top = max(cs, key=lambda c: c["spp"])["metrics"]["relmse"]
        # the model's figures take the relative standard error of the run they scale from
        self.rel_se = (top["se"] / top["value"]) if top["value"] and top["se"] is not None else None
        ts = [p[0] for p in self.line]
        self.span = (min(ts), max(ts))

    def error_at(self, seconds):
        """(relMSE, standard error) at ``seconds``; (None, None) where not even the model has one."""
        if self.span[0] <= seconds <= self.span[1]:
            return self.c._along(self.line, seconds)
        v = _model_error(self.cs, seconds, self.tk)
        return (None, None) if v is None else (v, None if self.rel_se is None else self.rel_se * v)

    def se_at_error(self, error):
        """Standard error of this grid's relMSE where it reaches ``error``."""
        t = self.time_to(error)
        if t is not None and self.span[0] <= t <= self.span[1]:
            return self.c._along(self.line, t)[1]
        return None if self.rel_se is None else self.rel_se * error

    def time_to(self, error):
        """Seconds to reach relMSE ``error``: measured, else modelled; None where it never does."""
        t = self.c._time_to_reach([p[0] for p in self.line], [p[1] for p in self.line], error)
        return t if t is not None else _model_time(self.cs, error, self.tk)


def _decide_time(e, se_pm, t, grids, cands, shared=0.0):
    """(winner, tied) at equal time, as pm-compare decides it (compare.TIE_Z,
    compare.TIME_TOLERANCE): the map's run (relMSE ``e`` +- ``se_pm`` at ``t`` seconds) is the
    anchor, each grid's error read at the time moved against the winner by the factor, on the
    part of ``t`` past the ``shared`` seconds (the scene's load, on the total axis)."""
    from pm_medium.tools import compare

    f = compare.TIME_TOLERANCE

    def at(m, factor):
        return (e, se_pm) if m == PM else grids[m].error_at(shared + (t - shared) * factor)

    return compare._decide(cands, lambda w, o: compare._z_apart(at(w, 1 / f), at(o, f)), cands)


def _decide_error(e, se_pm, t, grids, cands, shared=0.0):
    """(winner, tied) at equal error (relMSE ``e`` +- ``se_pm``, the map's, reached in ``t``
    seconds): the winner's time to an error TIE_Z standard errors below ``e`` must beat each
    other's to one TIE_Z above, each time moved by TIME_TOLERANCE against the winner."""
    from pm_medium.tools import compare

    f = compare.TIME_TOLERANCE

    def reach(m, sign, factor):
        if m == PM:
            return t
        g = grids[m]
        target = e + sign * compare.TIE_Z * math.hypot(se_pm or 0.0, g.se_at_error(e) or 0.0)
        r = g.time_to(target) if target > 0 else None
        if sign > 0 and r is not None and target >= min(g.line)[1]:  # (min: its quickest run)
            # Reached by its first run already: its runs only bound the time from above; the
            # model's fewer spp (a rival's quickest, as pm-compare's _before_runs).
            m_t = _model_time(g.cs, target, g.tk)
            r = r if m_t is None else min(r, m_t)
        return None if r is None else shared + (r - shared) * factor

    def quicker(w, o):
        tw, to = reach(w, -1, f), reach(o, +1, 1 / f)
        return tw is not None and (to is None or tw < to)

    return compare._decide(cands, quicker, cands)


def summarise(cell: dict) -> dict:
    """The answers for the table, from pm-compare's readings (relMSE), each reading in two
    versions: ``measured`` (pm-compare's: interpolated along each grid's measured runs, None
    outside them) and ``model`` (where a grid's measured runs do not span the time or error in
    question: the noise/bias model of ``_model_error`` / ``_model_time``). Both name a winner
    only beyond pm-compare's tie band (``compare.TIE_Z`` standard errors, ``TIME_TOLERANCE``
    of time); else the winner is None and ``tied*`` lists the tie, the point estimate first."""
    out = {}
    by = {}
    for c in cell["configurations"]:
        by.setdefault(c["method"], []).append(c)
    pm_runs = {c["spp"]: c for c in by.get(PM, [])}
    for tk, r in cell["readings"].items():
        grids = {g: _Grid(cs, tk) for g, cs in by.items() if g != PM}
        shared = float(r.get("shared_seconds") or 0.0)  # (pm-compare's: the load, on the total axis)
        rows = []
        for row in r["equal_time"]:
            model = {g: _model_error(by[g], row["seconds"], tk) for g, v in row["grids"].items() if v is None}
            cands = {k: v for k, v in {PM: row[PM], **row["grids"], **model}.items() if v is not None}
            se_pm = pm_runs[row["spp"]]["metrics"]["relmse"]["se"]
            win, tied = (
                _decide_time(row[PM], se_pm, row["seconds"], grids, cands, shared)
                if row[PM] is not None and len(cands) > 1
                else (min(cands, key=cands.get) if cands else None, [])
            )
            rows.append(
                {
                    "spp": row["spp"],
                    "seconds": row["seconds"],
                    "map_relmse": row[PM],
                    "map_relmse_se": se_pm,
                    "grids_relmse": row["grids"],
                    "grids_relmse_model": model,
                    "most_accurate": row["most_accurate"],
                    "tied": row.get("tied", []),
                    "most_accurate_model": win,
                    "tied_model": tied,
                    "model_used": bool(model),
                }
            )
        out[f"equal_time_{tk}"] = rows
        rows = []
        for row in r["equal_error"]:
            model = {g: _model_time(by[g], row["relmse"], tk) for g, v in row["grids"].items() if v is None}
            cands = {k: v for k, v in {PM: row[PM], **row["grids"], **model}.items() if v is not None}
            se_pm = pm_runs[row["spp"]]["metrics"]["relmse"]["se"]
            win, tied = (
                _decide_error(row["relmse"], se_pm, row[PM], grids, cands, shared)
                if row["relmse"] is not None and len(cands) > 1
                else (min(cands, key=cands.get) if cands else None, [])
            )
            rows.append(
                {
                    "spp": row["spp"],
                    "map_relmse": row["relmse"],
                    "map_relmse_se": se_pm,
                    "map_seconds": row[PM],
                    "grids_seconds": row["grids"],
                    "grids_seconds_model": model,
                    "fastest": row["fastest"],
                    "tied": row.get("tied", []),
                    "fastest_model": win,
                    "tied_model": tied,
                    "model_used": bool(model),
                }
            )
        out[f"equal_error_{tk}"] = rows
        out[f"pareto_front_{tk}"] = [f"{short(p['method'])}@{p['spp']}" for p in r["pareto_front"]]
        out[f"shared_seconds_{tk}"] = shared
    within = cell["readings"]["render"]["coarsest_grid_within_noise"]
    out["coarsest_grid_within_noise"] = within
    top = str(max(int(s) for s in within)) if within else None
    out["grid_needed"] = within.get(top) if top else None
    out["grid_needed_at_spp"] = int(top) if top else None
    grids = sorted((m for m in cell["methods"] if m != PM), key=lambda m: cell["methods"][m]["resolution_arg"])
    # relMSE bias z-scores at the highest spp: a grid's (significant above 2), the map's (a
    # check of the reference: about 0).
    out["relmse_bias_z_at_top_spp"] = {
        c["method"]: c["relmse_bias_z"] for c in cell["configurations"] if str(c["spp"]) == top
    }
    z = out["relmse_bias_z_at_top_spp"]
    out["grid_unbiased"] = next((g for g in grids if z.get(g) is not None and z[g] < 2), None)
    out["memory_bytes"] = {m: cell["methods"][m]["memory_bytes"] for m in [PM, *grids]}
    return out


# -- report ----------------------------------------------------------------------------------------


def _winners(rows, key) -> str:
    """Per row the winner ('X'; where grids tie among themselves but beat the map beyond the
    band, the point estimates' choice of them), '~X' where the map is within the band of the
    others (X the point estimates' choice), '-' for none; '*': the model gave a grid's figure."""

    def one(r):
        v = verdict(r, key)
        name = "-" if v is None else ("~" if v == "tie" else "") + short(winner(r, key))
        return name + ("*" if r["model_used"] else "")

    return ",".join(one(r) for r in rows)


def winner(row: dict, key: str) -> str | None:
    """The row's winner, or its point estimates' choice where it is a tie."""
    return row[key] or (row.get("tied_model") or [None])[0]


def verdict(row: dict, key: str) -> str | None:
    """'grid', 'map' or 'tie' for one summary row (``key``: most_accurate_model or
    fastest_model): 'grid' where a grid beats the map beyond the tie band (grids may tie among
    themselves), 'tie' where the map is within it; None where nothing was compared."""
    if row[key]:
        return "map" if row[key] == PM else "grid"
    tied = row.get("tied_model") or []
    if not tied:
        return None
    return "tie" if PM in tied else "grid"


def tally(cells) -> dict:
    """Counts of the readings (cell x time axis x equal time / equal error) at the map's
    highest spp and over every spp: how many a grid wins beyond the tie band, the map wins,
    or tie."""
    out = {}
    for scope in ("top_spp", "all_spp"):
        for tk in ("render", "total"):
            n = {"grid": 0, "map": 0, "tie": 0}
            for c in cells:
                if c.get("status") != "ok":
                    continue
                s = c["summary"]
                for part, key in (("equal_time", "most_accurate_model"), ("equal_error", "fastest_model")):
                    rows = s[f"{part}_{tk}"]
                    for r in rows[-1:] if scope == "top_spp" else rows:
                        v = verdict(r, key)
                        if v:
                            n[v] += 1
            out.setdefault(scope, {})[tk] = n
    return out


def summary_rows(cells) -> tuple[list, list, list]:
    rows, wins, map_wins = [], [], []
    for c in cells:
        if c.get("status") != "ok":
            rows.append([c["case"], c["framing"], c["integrator"], c.get("status", "")[:60]])
            continue
        s = c["summary"]
        spps = ",".join(str(r["spp"]) for r in s["equal_time_render"])
        order = sorted(c["voxel_over_pixel"], key=lambda m: c["methods"][m]["resolution_arg"])
        vpp = "/".join(f"{c['voxel_over_pixel'][m]:.1f}" for m in order)
        within = ",".join(short(g) if g else "none" for g in s["coarsest_grid_within_noise"].values())
        need = s["grid_needed"]
        mem = s["memory_bytes"]
        need_txt = short(need) if need else (f">{short(order[-1])}" if order else "-")
        mem_txt = f"{_size(mem[PM])} vs {_size(mem[need]) if need else '-'}"
        unb = s["grid_unbiased"]
        unb_txt = short(unb) if unb else (f">{short(order[-1])}" if order else "-")
        rows.append(
            [
                c["case"],
                c["framing"],
                c["integrator"],
                spps,
                vpp,
                _winners(s["equal_time_render"], "most_accurate_model"),
                _winners(s["equal_error_render"], "fastest_model"),
                _winners(s["equal_time_total"], "most_accurate_model"),
                _winners(s["equal_error_total"], "fastest_model"),
                within,
                need_txt,
                unb_txt,
                mem_txt,
            ]
        )
        where = f"{c['case']} {c['framing']} {c['integrator']}"
        for tk in ("render", "total"):
            line = grid_wins(s, tk)
            if line:
                wins.append(f"{where}, {tk} time: {line}")
            line = grid_wins(s, tk, side="map")
            if line:
                map_wins.append(f"{where}, {tk} time: {line}")
    return rows, wins, map_wins


def grid_wins(s: dict, tk: str, side: str = "grid") -> str:
    """Where a grid (``side`` 'grid') or the map ('map') wins on time axis ``tk`` beyond the
    tie band, in one line ('' where it never does): the spp of the map's readings it wins, and
    the figures at the highest of them (against the best of the others by point estimate)."""
    parts = []
    et = [r for r in s[f"equal_time_{tk}"] if verdict(r, "most_accurate_model") == side]
    if et:
        r = et[-1]
        vals = {g: (v if v is not None else r["grids_relmse_model"].get(g)) for g, v in r["grids_relmse"].items()}
        vals = {g: v for g, v in vals.items() if v is not None}
        g = winner(r, "most_accurate_model") if side == "grid" else (min(vals, key=vals.get) if vals else None)
        star = "" if r["grids_relmse"].get(g) is not None else "*"
        v = vals.get(g)
        if g is None:
            parts.append(
                f"at equal time the map is more accurate at {','.join(str(x['spp']) for x in et)} spp "
                "(no grid has an image in its time)"
            )
        elif side == "grid":
            parts.append(
                f"at equal time a grid is more accurate at {','.join(str(x['spp']) for x in et)}"
                f" spp of the map (at {r['spp']}: {short(g)}{star} relMSE {v:.3g} vs the "
                f"map's {r['map_relmse']:.3g}, {r['map_relmse'] / v:.2f}x lower)"
            )
        else:
            parts.append(
                f"at equal time the map is more accurate at {','.join(str(x['spp']) for x in et)}"
                f" spp (at {r['spp']}: relMSE {r['map_relmse']:.3g} vs {short(g)}{star}'s "
                f"{v:.3g}, {v / r['map_relmse']:.2f}x lower)"
            )
    ee = [r for r in s[f"equal_error_{tk}"] if verdict(r, "fastest_model") == side]
    if ee:
        r = ee[-1]
        vals = {g: (v if v is not None else r["grids_seconds_model"].get(g)) for g, v in r["grids_seconds"].items()}
        vals = {g: v for g, v in vals.items() if v is not None}
        g = winner(r, "fastest_model") if side == "grid" else (min(vals, key=vals.get) if vals else None)
        if g is None:
            parts.append(
                f"at equal error the map is faster at {','.join(str(x['spp']) for x in ee)} spp "
                "(no grid reaches its error)"
            )
        else:
            star = "" if r["grids_seconds"].get(g) is not None else "*"
            v = vals[g]
            sh = s.get(f"shared_seconds_{tk}") or 0.0
            mine, theirs = (v, r["map_seconds"]) if side == "grid" else (r["map_seconds"], v)
            ratio = f"{theirs / mine:.2f}x"
            if sh and mine > sh and theirs > sh:  # the band's own ratio: past the shared load
                past = (theirs - sh) / (mine - sh)
                ratio += f"; {mine - sh:.3g} s vs {theirs - sh:.3g} s past the {sh:.3g} s load all share, {past:.2f}x"
            if side == "grid":
                parts.append(
                    f"at equal error a grid is faster at {','.join(str(x['spp']) for x in ee)}"
                    f" spp of the map (at {r['spp']}: {short(g)}{star} {v:.3g} s vs the map's "
                    f"{r['map_seconds']:.3g} s, {ratio})"
                )
            else:
                parts.append(
                    f"at equal error the map is faster at {','.join(str(x['spp']) for x in ee)}"
                    f" spp (at {r['spp']}: {r['map_seconds']:.3g} s vs {short(g)}{star}'s "
                    f"{v:.3g} s, {ratio})"
                )
    return "; ".join(parts)


def _err_at(cell, method, spp):
    for c in cell["configurations"]:
        if c["method"] == method and c["spp"] == spp:
            return c["metrics"]["relmse"]["value"]
    return math.nan


def _size(n) -> str:
    for unit, k in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= k:
            return f"{n / k:.3g} {unit}"
    return f"{int(n)} B"


SUMMARY_COLUMNS = [
    ("case", -10),
    ("framing", -7),
    ("integrator", -14),
    ("map spp", -8),
    ("vox/px", -13),
    ("eqT rend", -12),
    ("eqE rend", -12),
    ("eqT total", -12),
    ("eqE total", -12),
    ("within noise", -15),
    ("needs", -6),
    ("z<2", -6),
    ("memory map vs grid", -20),
]


SUMMARY_LEGEND = (
    "map spp: the particle map's spp of each reading; vox/px: grid voxel size over the pixel "
    "footprint at the gas, per resolution; eqT: the most accurate method at the time of the map "
    "at each spp, eqE: the fastest to reach the map's relMSE at each spp (render time, or "
    "total = load + voxelise + render); '*': a grid's runs did not span that time or error and "
    "its figure comes from its measured noise and bias (noise ~ 1/spp, render time affine in spp; the JSON "
    "keeps both readings); a grid is named where it beats the map beyond pm-compare's tie band (2 standard "
    "errors of relMSE, 10% of time; other grids may tie with it), '~X' where the map is within the band, X "
    "the point estimates' choice; within noise: coarsest "
    "grid whose relMSE bias is below its noise, per spp; needs: that at the highest spp; z<2: the "
    "coarsest grid whose relMSE bias is not significant at the highest spp (bias / its standard "
    "error below 2); memory: "
    "the map (tree + bound grid + tables) against that grid."
)


# -- charts ----------------------------------------------------------------------------------------


def _log_axis(axis, values) -> None:
    """Log ticks that do not overlap: 1-2-5 labels, plain numbers where the data span less than
    a decade."""
    from matplotlib import ticker

    vals = [v for v in values if v and v > 0]
    axis.set_minor_formatter(ticker.NullFormatter())
    if vals and max(vals) / min(vals) < 10:
        axis.set_major_locator(ticker.FixedLocator(np.geomspace(min(vals), max(vals), 4)))
        axis.set_major_formatter(ticker.FormatStrFormatter("%.2g"))
    else:
        axis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(ticker.FormatStrFormatter("%.2g"))


def chart_case(path: Path, case_name: str, cells, info, settings) -> None:
    from pm_medium.tools.compare import pareto

    plt = harness.pyplot()
    framings = [f for f in FRAMINGS if any(c["framing"] == f for c in cells)]
    integs = [i for i in INTEGRATORS if any(c["integrator"] == i for c in cells)]
    fig, axes = plt.subplots(
        len(framings),
        len(integs),
        squeeze=False,
        figsize=(max(6.0, 3.4 * len(integs) + 0.4), 2.9 * len(framings) + 1.3),
    )
    cmap = plt.get_cmap("viridis")
    handles = {}
    for i, fr in enumerate(framings):
        for j, integ in enumerate(integs):
            ax = axes[i][j]
            cell = next((c for c in cells if c["framing"] == fr and c["integrator"] == integ), None)
            title = f"{fr}, {INTEGRATOR_LABEL[integ]}"
            if cell is None or cell.get("status") != "ok":
                ax.set_title(title, fontsize=7.5)
                ax.text(0.5, 0.5, "not run" if cell is None else "failed", ha="center", transform=ax.transAxes)
                continue
            methods = cell["methods"]
            grids = sorted((m for m in methods if m != PM), key=lambda m: methods[m]["resolution_arg"])
            vpp = "/".join(f"{cell['voxel_over_pixel'][g]:.1f}" for g in grids if g in cell["voxel_over_pixel"])
            ax.set_title(f"{title}\nvoxel / pixel footprint {vpp}", fontsize=7.5)
            pts, floors = [], []
            for k, m in enumerate([PM, *grids]):
                cs = sorted((c for c in cell["configurations"] if c["method"] == m), key=lambda c: c["spp"])
                xs = [c["render_seconds"] for c in cs]
                ys = [max(c["metrics"]["relmse"]["value"] or 0, 1e-12) for c in cs]
                col = "C3" if m == PM else cmap(0.1 + 0.75 * (k - 1) / max(1, len(grids) - 1))
                lab = (
                    "particle map"
                    if m == PM
                    else f"grid {methods[m]['resolution_arg']} ({methods[m]['resolution_label']})"
                )
                (h,) = ax.plot(
                    xs, ys, marker="o" if m == PM else "s", ms=3.5, lw=1.6 if m == PM else 1.1, color=col, label=lab
                )
                handles.setdefault(lab, h)
                if m == PM:
                    for x, y, c in zip(xs, ys, cs):
                        ax.annotate(
                            str(c["spp"]), (x, y), textcoords="offset points", xytext=(3, 2), fontsize=6, color=col
                        )
                top = cs[-1] if cs else None  # a grid's significant bias: its error floor
                if m != PM and top and (top["relmse_bias_z"] or 0) > 2 and top["metrics"]["relmse"]["bias"] > 0:
                    h = ax.axhline(top["metrics"]["relmse"]["bias"], color=col, ls=":", lw=1)
                    handles.setdefault("a grid's significant relMSE bias (its floor)", h)
                    floors.append(top["metrics"]["relmse"]["bias"])
                pts += list(zip(xs, ys))
            front = pareto(pts)
            if front:
                h = ax.scatter(
                    [pts[q][0] for q in front],
                    [pts[q][1] for q in front],
                    s=55,
                    facecolors="none",
                    edgecolors="k",
                    lw=0.9,
                    zorder=5,
                )
                handles.setdefault("Pareto front (render time)", h)
            s_ = cell.get("summary") or {}
            if s_.get("equal_time_render"):  # the readings (render time), per map spp, in a corner
                ax.text(
                    0.98,
                    0.97,
                    f"eqT {_winners(s_['equal_time_render'], 'most_accurate_model')}\n"
                    f"eqE {_winners(s_['equal_error_render'], 'fastest_model')}",
                    transform=ax.transAxes,
                    fontsize=6,
                    family="monospace",
                    ha="right",
                    va="top",
                    color="0.2",
                    bbox={"facecolor": "white", "edgecolor": "0.8", "alpha": 0.85, "pad": 1.5},
                )
            ax.set_xscale("log")
            ax.set_yscale("log")
            _log_axis(ax.xaxis, [p[0] for p in pts])
            _log_axis(ax.yaxis, [p[1] for p in pts] + floors)
            ax.grid(True, which="both", alpha=0.2)
            ax.tick_params(labelsize=6.5)
            if i == len(framings) - 1:
                ax.set_xlabel("render seconds (the faster seed)", fontsize=7)
            if j == 0:
                ax.set_ylabel("relMSE of one render", fontsize=7)
    res = settings["res"]
    fig.suptitle(
        f"{case_name} ({CASES[case_name].what}): particle map against gridvolume; "
        f"{res}x{res}, spp {settings['spp_list']}, reference: particle map at "
        f"{settings['reference_spp']} spp\n{harness.describe(info, chart=True)}",
        fontsize=7.5,
    )
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower center",
        ncol=min(4, len(handles)),
        fontsize=6.5,
        frameon=False,
    )
    fig.text(
        0.01,
        0.005,
        "corner: the readings at the map's spp (render time), eqT most accurate at equal time, eqE fastest at "
        "equal error; X: beyond pm-compare's tie band, ~X: a tie with the map, *: from the noise/bias model",
        fontsize=5.5,
        color="0.3",
    )
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    harness.save_figure(fig, path, dpi=80)


def memory_table(cells) -> list:
    out = {}
    for c in cells:
        if c.get("status") != "ok" or c["case"] in out:
            continue
        pm = c["methods"][PM]
        grids = {
            m: {
                "resolution": v["resolution"],
                "resolution_arg": v["resolution_arg"],
                "bytes": v["memory_bytes"],
                "cube_bytes": 4 * v["resolution_arg"] ** 3,
                "voxelize_seconds": v["voxelize_seconds"],
                "load_seconds": v["load_seconds"],
            }
            for m, v in c["methods"].items()
            if m != PM
        }
        out[c["case"]] = {
            "case": c["case"],
            "particles": pm["particles"],
            "map_bytes": pm["memory_bytes"],
            "tree_bytes": pm["particle_map_bytes"],
            "bound_grid_and_tables_bytes": pm["density_bytes"],
            "map_load_seconds": pm["load_seconds"],
            "break_even_resolution": (pm["memory_bytes"] / 4) ** (1 / 3),
            "grids": grids,
        }
    return list(out.values())


def chart_memory(path: Path, mem, info) -> None:
    from matplotlib import ticker

    plt = harness.pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.9), gridspec_kw={"width_ratios": [3, 2]})
    r = np.geomspace(16, 512, 60)
    a.plot(r, 4 * r**3, "k-", lw=1.2, label="grid: resolution$^3$ x 4 bytes")
    for k, m in enumerate(mem):
        col = f"C{k}"
        a.axhline(
            m["map_bytes"],
            color=col,
            ls="--",
            lw=1,
            label=f"{m['case']} map, {m['particles']:,} particles: "
            f"{_size(m['map_bytes'])} = a {m['break_even_resolution']:.0f}$^3$ grid",
        )
        gs = sorted(m["grids"].values(), key=lambda g: g["resolution_arg"])
        a.plot([g["resolution_arg"] for g in gs], [g["bytes"] for g in gs], "s", color=col, ms=4)
    a.set_xscale("log", base=2)
    a.set_yscale("log")
    a.xaxis.set_major_formatter(ticker.ScalarFormatter())
    a.yaxis.set_major_locator(ticker.FixedLocator([16.0**k for k in range(2, 9)]))
    a.yaxis.set_minor_locator(ticker.NullLocator())
    a.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: _size(v)))
    a.set_xlabel("grid resolution (cells along the longest axis)", fontsize=8)
    a.set_ylabel("memory", fontsize=8)
    a.set_title("memory against resolution (squares: the voxelised grids, box aspect included)", fontsize=8)
    a.grid(True, which="both", alpha=0.2)
    a.tick_params(labelsize=7)
    a.legend(fontsize=6, loc="lower right")
    mib = 2.0**20
    for k, m in enumerate(mem):
        b.bar(k, m["tree_bytes"] / mib, color=f"C{k}", alpha=0.5)
        b.bar(k, m["bound_grid_and_tables_bytes"] / mib, bottom=m["tree_bytes"] / mib, color=f"C{k}")
        b.annotate(
            f"{m['map_bytes'] / m['particles']:.0f} B/particle",
            (k, m["map_bytes"] / mib),
            ha="center",
            va="bottom",
            fontsize=6,
        )
    b.set_xticks(range(len(mem)))
    b.set_xticklabels([f"{m['case']}\n{m['particles']:,}" for m in mem], fontsize=6.5)
    b.set_ylabel("MiB", fontsize=8)
    b.tick_params(labelsize=7)
    b.set_title("particle map: tree (light) + bound grid and tables", fontsize=8)
    fig.suptitle(harness.describe(info, chart=True), fontsize=7)
    fig.tight_layout()
    harness.save_figure(fig, path, dpi=80)


def _rounded(x, digits: int = 4):
    """Floats to ``digits`` significant digits, recursively (the JSON's figures)."""
    if isinstance(x, float):
        return float(f"{x:.{digits}g}") if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v, digits) for v in x]
    return x


def _dumps(x, indent: int = 0) -> str:
    """JSON with a container of scalars on one line, others one item per line."""

    def flat(v):
        return not isinstance(v, (dict, list)) or (
            all(not isinstance(w, (dict, list)) for w in (v.values() if isinstance(v, dict) else v))
            and len(json.dumps(v)) < 160
        )

    if flat(x):
        return json.dumps(x)
    pad, inner = " " * indent, " " * (indent + 1)
    if isinstance(x, dict):
        items = [f"{inner}{json.dumps(k)}: {_dumps(v, indent + 1)}" for k, v in x.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    items = [f"{inner}{_dumps(v, indent + 1)}" for v in x]
    return "[\n" + ",\n".join(items) + f"\n{pad}]"


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_dumps(_rounded(obj)) + "\n")


# -- writing -----------------------------------------------------------------------------------------


def report(cells, info, settings, runtime, out_dir, command, cases, extra=None) -> None:
    """Print the summary table and the tallies, write bench_compare.json and the charts."""
    rows, wins, map_wins = summary_rows(cells)
    counts = tally(cells)
    mem = memory_table(cells)
    print()
    print(harness.table(SUMMARY_COLUMNS, rows))
    print(SUMMARY_LEGEND)
    print("\nMemory (particle map: tree + bound grid + tables; grid: cells x 4 bytes):")
    for m in mem:
        gs = ", ".join(
            f"{g} {_size(v['bytes'])}" for g, v in sorted(m["grids"].items(), key=lambda kv: kv[1]["resolution_arg"])
        )
        print(
            f"  {m['case']:<10} {m['particles']:>7,} particles: map {_size(m['map_bytes'])} "
            f"(tree {_size(m['tree_bytes'])}), equal to a {m['break_even_resolution']:.0f}^3 "
            f"grid; {gs}"
        )
    checks = [
        f"{c['case']} {c['framing']} {c['integrator']}: the map's own relMSE bias "
        f"z = {z:.1f} at the top spp (expected ~0: check the reference)"
        for c in cells
        if c.get("status") == "ok"
        for m, z in c["summary"]["relmse_bias_z_at_top_spp"].items()
        if m == PM and z is not None and z > 3
    ]
    for line in checks:
        print("warning: " + line)
    from pm_medium.tools import compare

    band = f"beyond {compare.band_text()}"
    for scope, what in (("top_spp", "at the map's highest spp"), ("all_spp", "over every spp")):
        n = counts[scope]
        print(
            f"\nReadings {what} (cell x time axis x equal time / equal error), {band}: "
            + "; ".join(
                f"{tk} time: a grid wins {v['grid']}, the map {v['map']}, ties {v['tie']}" for tk, v in n.items()
            )
        )
    for title, lines in (("GRID WINS", wins), ("MAP WINS", map_wins)):
        if lines:
            n = f"{len(lines)} of {2 * len(cells)} cell x time-axis readings"
            print(f"\n{title} ({n}; '*': from the noise/bias model):")
            for w in lines:
                print("  " + w)
        else:
            print(f"\n{title}: none beyond the tie band.")

    result = {
        "benchmark": "bench_compare",
        "command": command,
        "machine": info,
        "settings": settings,
        "runtime_seconds": runtime,
        "interrupted": False,
        **(extra or {}),
        "cells": cells,
        "memory": mem,
        "summary": {
            "columns": [t for t, _ in SUMMARY_COLUMNS],
            "rows": rows,
            "legend": SUMMARY_LEGEND,
            "grid_wins": wins,
            "map_wins": map_wins,
            "tally": counts,
            "warnings": checks,
        },
    }
    paths = [out_dir / "bench_compare.json"]
    write_json(paths[0], result)
    for case_name in cases:
        cc = [c for c in cells if c["case"] == case_name]
        if cc:
            p = out_dir / f"bench_compare_{case_name}.png"
            chart_case(p, case_name, cc, info, settings)
            paths.append(p)
    if mem:
        paths.append(out_dir / "bench_compare_memory.png")
        chart_memory(paths[-1], mem, info)
    harness.finish(runtime, paths)


def reread(path: Path, out_dir: Path, argv, ap) -> int:
    """``--reread``: recompute every cell's readings and summary from the figures a run kept
    (configurations and methods; pm-compare's ``readings`` on both time axes) and report them
    as that run's, with ``reread`` naming this code's commit. Nothing renders."""
    from pm_medium.tools import compare

    try:
        d = json.loads(path.read_text())
        cells = d["cells"]
        settings, info = d["settings"], d["machine"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        ap.error(f"--reread {path}: not a bench_compare JSON ({e})")
    for cell in cells:
        if cell.get("status") != "ok":
            continue
        cell["readings"] = {
            tk: compare.readings(cell["configurations"], cell["methods"], "relmse", tk) for tk in ("render", "total")
        }
        cell["summary"] = summarise(cell)
        cell["readings"] = {
            tk: {k: v for k, v in r.items() if k not in ("equal_time", "equal_error")}
            for tk, r in cell["readings"].items()
        }
    cases = list(dict.fromkeys(c["case"] for c in cells))
    extra = {"reread": {"command": harness.command_line(argv), "git": harness.git_describe(), "from": _rel(path)}}
    print(f"bench_compare: {len(cells)} cells of {_rel(path)} (run at {info.get('git')}) read again")
    harness.setup(settings.get("variant", "llvm_ad_rgb"))
    report(cells, info, settings, d["runtime_seconds"], out_dir, d["command"], cases, extra)
    return 0


# -- main ------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = harness.arg_parser(__doc__)
    ap.set_defaults(out=None)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="one scene, framing and integrator, 32x32, spp 2,8 (a smoke run; its docs go under CACHE/quick/docs)",
    )
    ap.add_argument("--res", type=int, default=None, help="image width = height (default 64)")
    ap.add_argument("--spp-list", default=None, help="default 4,16,64")
    ap.add_argument("--reference-spp", type=int, default=None, help="default 256")
    ap.add_argument("--resolutions", default=None, help="default 32,64,128")
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=None)
    ap.add_argument("--framings", nargs="+", choices=list(FRAMINGS), default=None)
    ap.add_argument("--integrators", nargs="+", choices=list(INTEGRATORS), default=None)
    ap.add_argument("--cache", type=Path, default=harness.ROOT / "out" / "bench_compare")
    ap.add_argument("-v", "--verbose", action="store_true", help="show pm-compare's output")
    ap.add_argument(
        "--reread",
        type=Path,
        metavar="JSON",
        help="render nothing: read a bench_compare.json's measured figures again with this code's "
        "readings (tie band, noise/bias model), and rewrite its JSON, table and charts under --out",
    )
    args = ap.parse_args(argv)
    if args.reread is not None:
        return reread(args.reread, args.out or args.reread.parent, argv, ap)
    base = QUICK if args.quick else FULL
    cache = args.cache / "quick" if args.quick else args.cache
    cfg = {
        "res": args.res or base["res"],
        "spp_list": args.spp_list or base["spp_list"],
        "reference_spp": args.reference_spp or base["reference_spp"],
        "resolutions": args.resolutions or base["resolutions"],
        "variant": args.variant,
        "cache": cache,
    }
    cases = args.cases or base.get("cases") or list(CASES)
    framings = args.framings or base.get("framings") or list(FRAMINGS)
    integs = args.integrators or base.get("integrators") or list(INTEGRATORS)
    out_dir = args.out or (cache / "docs" if args.quick else harness.DOCS)

    harness.setup(args.variant)
    import drjit as dr

    dr.set_flag(dr.JitFlag.KernelHistory, False)  # harness turns it on; nothing here reads it
    info = harness.machine_info(args.variant, ("mitsuba", "drjit", "numpy", "matplotlib", "flip-evaluator"))
    plan = [(c, f, i) for c in cases for f in framings for i in integs]
    print(
        f"bench_compare: {len(plan)} pm-compare runs ({len(cases)} cases x {len(framings)} "
        f"framings x {len(integs)} integrators), {cfg['res']}x{cfg['res']}, spp "
        f"{cfg['spp_list']}, grids {cfg['resolutions']}, reference {cfg['reference_spp']} spp; "
        f"cache {_rel(cache)}"
    )
    t_start = time.perf_counter()
    cells = []
    interrupted = False
    for n, (c, f, i) in enumerate(plan):
        try:
            cell = run_cell(cfg, c, f, i, args.verbose)
        except KeyboardInterrupt:
            print("\nbench_compare: interrupted; rerun the same command to resume")
            interrupted = True
            break
        cells.append(cell)
        done = time.perf_counter() - t_start
        eta = done / (n + 1) * (len(plan) - n - 1)
        print(
            f"[{n + 1}/{len(plan)}] {c} {f} {i}: {cell['status'][:70]} "
            f"({cell['wall_seconds']:.0f} s; elapsed {done / 60:.1f} min, "
            f"about {eta / 60:.1f} min left)",
            flush=True,
        )
    runtime = time.perf_counter() - t_start
    if interrupted:  # keep the docs of the last whole run
        return 130

    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.items()}
    settings["cache"] = _rel(cache)
    settings.update(
        quick=args.quick,
        cases={k: CASES[k].__dict__ for k in cases},
        framings={
            "usual": "the scene's camera",
            "closeup": f"the scene's camera origin, fov {CLOSEUP_FOV:g} degrees, aimed at the case's target",
        },
        integrators={k: INTEGRATORS[k] for k in integs},
        metric="relmse",
        time_axes={
            "render": "render seconds, the faster of the two seeds",
            "total": "pm-compare's total: map load (+ voxelise + grid scene load) + render",
        },
    )
    report(cells, info, settings, runtime, out_dir, harness.command_line(argv), cases)
    return 0


if __name__ == "__main__":
    sys.exit(main())
