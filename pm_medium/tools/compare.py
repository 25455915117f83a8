"""``pm-compare``: the particle map against Mitsuba's gridvolume, speed against accuracy.

    pm-compare SCENE.xml [-o OUT] [-m VARIANT] [-D key=value ...]
               [--resolutions 32,64,128] [--spp-list 16,64,256 | --spp N]
               [--reference REF.exr | --reference-spp N] [--integrator NAME[:key=value,...]]
               [--threshold METRIC=VALUE ...] [--metric relmse] [--seed S] [--passes N|auto]
               [--time total|render] [--force] [-q]

Renders SCENE's ``particlemap`` medium and its voxelisations into ``heterogeneous`` +
``gridvolume`` media (``voxelize_scene``: same density at the cell centres, same scale, albedo,
phase and box) at each resolution, at each sample count, twice (independent seeds), all with the
same integrator: the scene's, or ``--integrator`` (``volpath``, ``pmvolpath``,
``lowalbedo:attenuation=beer``, ...; ``lowalbedo``'s sigmoid mode sees only particlemap media,
so it cannot render the grids, while its beer mode renders both). Each image is measured
against a reference: ``--reference REF.exr``, or a particle-map render of ``--reference-spp``
samples (default 4x the largest spp) made in two independent halves and cached under
OUT/reference/, keyed by the scene file, the particle file, the defines, the integrator, the
settings and pm_medium's source (``_env.source_digest``: a changed renderer renders afresh),
and reused by later runs.

Metrics (``pm_medium.tools.metrics``): RMSE, relMSE and FLIP, each split into noise (two seeds)
and bias (what is left), with block standard errors. Times are reported apart: voxelisation,
scene load, render (the faster of the two seeds: the other includes compiling the kernel), and
memory (grid bytes; particle-map tree, bound grid and tables).

Output, in OUT (default SCENE_compare/ in the working directory):
    results.json        settings, methods (times, memory), every configuration's metrics,
                        the readings below, thresholds
    chart.png           error against time, log-log, one line per method, the Pareto front
    reference.exr/.png  the reference used
    images/             each configuration's seed-averaged render (EXR, with its settings in
                        the header) and PNG preview
    diff/               the seed-average minus the reference (R, G, B signed, and the FLIP
                        map), EXR and a PNG of the FLIP map
    runs/, grids/       every render (EXR + JSON record) and voxelisation, keyed by settings:
                        a rerun (after an interrupt, or with more spp) does only what is missing
Readings, printed and in the JSON: at equal time which method is more accurate, at equal error
which is faster (or a tie, where the difference is within 2 standard errors and 10% of time:
``readings``), and the coarsest grid whose bias is below its noise at each spp.

Regression mode (``--threshold relmse=0.01``, repeatable, any of ``metrics.METRICS``): renders
only the particle map (unless ``--resolutions`` is given) at the scene's spp (or ``--spp``), and
exits 1 when any named metric of the particle map exceeds its threshold, printing the metric, its
value and the difference image; 0 when all pass. Bad flags or inputs exit 2, non-finite pixels 3,
an interrupt 130 (everything finished so far is kept).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from .._env import source_digest
from .._io import atomic_open, atomic_path
from . import metrics as M
from .cli import (
    add_variant_defines,
    folder_problem,
    load_error,
    os_error_text,
    parse_defines,
    parse_passes,
    path_arg,
    plain_warnings,
    preview,
    render_error,
    seed_problem,
    use_variant,
)
from .exr import read_exr, write_exr
from .render import nonfinite_hint, render_passes

PROG = "pm-compare"
#: Seeds of the made reference's two halves: apart from the small seeds of the test renders and
#: below the range of later passes' seeds (render.pass_seed).
REFERENCE_SEEDS = (900_001, 900_002)
PM = "particlemap"


class UsageError(Exception):
    """A bad flag or input: printed as ``pm-compare: ...``, exit status 2."""


# -- small parsers --------------------------------------------------------------------------


def _int_list(text: str, flag: str, lo: int = 1, hi: int | None = None) -> list[int]:
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            v = int(part)
        except ValueError:
            raise UsageError(f"{flag} expects comma-separated integers, got {text!r} ({part!r} is not one)") from None
        if v < lo or (hi is not None and v > hi):
            raise UsageError(f"{flag}: {v} is out of range [{lo}, {hi or 'inf'}] (in {text!r})")
        out.append(v)
    if not out:
        raise UsageError(f"{flag}: no values in {text!r}")
    return sorted(set(out))


def parse_resolutions(text) -> list[int]:
    if text is None:
        return []
    if str(text).strip().lower() in ("", "none", "0"):
        return []
    from .voxelise import MAX_AXIS

    return _int_list(text, "--resolutions", 1, MAX_AXIS)


def parse_thresholds(items) -> dict:
    out = {}
    for item in items or []:
        for part in str(item).split(","):
            name, sep, value = part.strip().partition("=")
            name = name.strip().lower()
            if not sep or name not in M.METRICS:
                raise UsageError(
                    f"--threshold expects METRIC=VALUE with METRIC one of {', '.join(M.METRICS)}; got {part.strip()!r}"
                )
            try:
                v = float(value)
            except ValueError:
                v = math.nan
            if not (math.isfinite(v) and v >= 0):
                raise UsageError(f"--threshold {name}: value {value!r} must be a finite number >= 0")
            out[name] = v
    return out


def _typed(value: str):
    low = value.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def parse_integrator(spec):
    """``NAME[:key=value,...]`` -> a Mitsuba integrator dict (values as int, float, bool or
    str), or None for None."""
    if spec is None:
        return None
    name, _, rest = str(spec).partition(":")
    name = name.strip()
    if not name:
        raise UsageError(f"--integrator expects NAME[:key=value,...], got {spec!r}")
    d = {"type": name}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        k, sep, v = part.partition("=")
        if not sep or not k.strip():
            raise UsageError(f"--integrator {spec!r}: {part!r} is not key=value")
        if k.strip() in d:  # (the last one silently won)
            raise UsageError(f"--integrator {spec!r}: {k.strip()!r} is given twice")
        d[k.strip()] = _typed(v.strip())
    return d


# -- files ----------------------------------------------------------------------------------


def _write_json(path: Path, data) -> None:
    """Write JSON atomically (temporary file + rename): a record is whole or absent."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def _file_id(path) -> dict:
    """What identifies an input file's content: size, mtime and (small files) its hash."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return {"path": str(p), "missing": True}
    d = {"path": str(p.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if st.st_size <= 1 << 20:
        d["sha256"] = hashlib.sha256(p.read_bytes()).hexdigest()
    return d


def _png(path: Path, pixels, names) -> None:
    bmp = preview(pixels, names)
    if bmp is not None:
        bmp.write(str(path))


def _flip_png(path: Path, fmap) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(str(path), np.clip(fmap, 0, 1), cmap="magma", vmin=0.0, vmax=1.0)


# -- interpolation and readings --------------------------------------------------------------


def _loglog(xs, ys, x):
    """y at x on the log-log polyline through (xs, ys) (sorted by xs); None outside it."""
    pts = sorted((a, b) for a, b in zip(xs, ys) if a > 0 and b is not None and b > 0)
    if not pts or x <= 0:
        return None
    if len(pts) == 1:
        return pts[0][1] if math.isclose(pts[0][0], x, rel_tol=1e-9) else None
    for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
        if x0 <= x <= x1:
            if x1 == x0:
                return y0
            t = (math.log(x) - math.log(x0)) / (math.log(x1) - math.log(x0))
            return math.exp(math.log(y0) + t * (math.log(y1) - math.log(y0)))
    return None


def _time_to_reach(times, errors, target):
    """The first time on the log-log polyline (in time order) where the error falls to
    ``target``; None if it never does within the measured points."""
    pts = sorted((t, e) for t, e in zip(times, errors) if t > 0 and e is not None and e > 0)
    if not pts or target <= 0:
        return None
    if pts[0][1] <= target:
        return pts[0][0]
    for (t0, e0), (t1, e1) in zip(pts, pts[1:]):
        if e1 <= target < e0:
            s = (math.log(target) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return math.exp(math.log(t0) + s * (math.log(t1) - math.log(t0)))
    return None


def pareto(points):
    """Indices of the (time, error) points that no other point beats in both."""
    out = []
    for i, (t, e) in enumerate(points):
        if e is None:
            continue
        if not any(
            (t2 <= t and e2 <= e and (t2 < t or e2 < e))
            for j, (t2, e2) in enumerate(points)
            if j != i and e2 is not None
        ):
            out.append(i)
    return sorted(out, key=lambda i: points[i][0])


#: Readings call two methods a tie unless they differ by more than TIE_Z standard errors of the
#: difference of their errors (block standard errors, as the metrics report them) ...
TIE_Z = 2.0
#: ... with a grid's time off from the map's by this factor: each configuration's time is one
#: render, and repeated timings in one run spread by about this much on the shared machines here
#: (bench_tree's paired rounds: quartiles 0.94-1.07). A fresh session found the map read "most
#: accurate" at 8 spp over a grid whose own 8-spp run was 0.04 s slower and less noisy.
TIME_TOLERANCE = 1.10


def _se_key(key: str) -> str:
    """The key of a metric figure's standard error in ``metrics.split``'s groups."""
    return "se" if key == "value" else f"{key}_se"


def _along(points, x):
    """(y, se) at x on the log-log polyline through ``points`` ((x, y, se) tuples), x clamped
    into their range; se the larger relative standard error of the two points around x, times
    y (None where one is unknown). (None, None) without points."""
    pts = sorted(p for p in points if p[0] > 0 and p[1] is not None and p[1] > 0)
    if not pts:
        return None, None
    x = min(max(x, pts[0][0]), pts[-1][0])
    y = _loglog([p[0] for p in pts], [p[1] for p in pts], x)
    near = [p for p in pts if p[0] <= x][-1:] + [p for p in pts if p[0] >= x][:1]
    rel = [p[2] / p[1] if p[2] is not None else None for p in near]
    return y, (None if None in rel else max(rel) * y)


def _envelope(points):
    """A method's runs ((t, e, se) tuples) in time order, less those a quicker run of its own
    beats in error: what it reaches within time T can only fall with T, and a slower run with
    more error (fewer spp timed slower, where set-up swamps the renders) is timing noise."""
    out = []
    for p in sorted(p for p in points if p[0] > 0 and p[1] is not None and p[1] > 0):
        if not out or p[1] <= out[-1][1]:
            out.append(p)
    return out


def _window(points, lo, hi):
    """The (y, se) a method's line takes over the times [lo, hi] where its runs span them: at
    both ends of that overlap and at every run inside it (the polyline's extremes lie there,
    whichever way timing noise bends it); [] where its runs lie wholly outside [lo, hi]."""
    pts = sorted(p for p in points if p[0] > 0 and p[1] is not None and p[1] > 0)
    if not pts:
        return []
    a, b = max(lo, pts[0][0]), min(hi, pts[-1][0])
    if a > b:
        return []
    return [_along(pts, a), _along(pts, b)] + [(p[1], p[2]) for p in pts if a <= p[0] <= b]


def _noise_split(cs, time_key: str, group: str, key: str, run=max):
    """A method's run of the most spp (``run=min``: the fewest; ``readings`` passes the one run
    at an end of a grid's line) as (noise, floor, set-up s, render s, relative se), for reading
    it past its runs: the noise part falls as 1 / spp, the floor (its bias and the reference's
    noise) stays, render time grows in proportion to spp (an overestimate of the time where a
    fixed cost is in it), set-up stays. Noise and floor in relMSE units (RMSE squared for
    rmse). None for metrics without that split (FLIP; noise or bias alone)."""
    if key != "value" or group not in ("relmse", "rmse") or not cs:
        return None
    top = run(cs, key=lambda c: c["spp"])  # (``run=min``: the run of the fewest spp)
    m = top["metrics"][group]
    if m.get("noise") is None or not m.get("value"):
        return None
    if group == "relmse":  # relMSE = noise + bias^2 + the reference's noise
        noise, floor = m["noise"], max(m.get("bias") or 0.0, 0.0) + (m.get("reference") or 0.0)
    else:  # RMSE^2 = noise^2 + bias^2 + reference^2
        noise, floor = m["noise"] ** 2, max(m.get("bias2") or 0.0, 0.0) + (m.get("reference") or 0.0) ** 2
    render = top.get("render_seconds", top.get(time_key))
    setup = top.get(time_key, 0.0) - render if time_key != "render_seconds" else 0.0
    rel = m["se"] / m["value"] if m.get("se") is not None else None
    return noise, floor, setup, render, rel


def _spp_factor(split, target, group: str):
    """The factor on a run's spp that takes its error to ``target`` (``_noise_split``'s
    ``split``): noise / (target - floor), in relMSE units; None where the floor is at or above
    ``target`` or there is no split."""
    if split is None or target <= 0:
        return None
    noise, floor = split[0], split[1]
    room = (target if group == "relmse" else target**2) - floor
    return noise / room if noise > 0 and room > 0 else None


def _past_runs(cs, target, time_key: str, group: str, key: str):
    """Seconds a method would take to reach error ``target`` below its runs, from its run of
    the most spp (``_noise_split``); None where its floor is at or above ``target``."""
    split = _noise_split(cs, time_key, group, key)
    k = _spp_factor(split, target, group)
    return None if k is None else split[2] + split[3] * max(k, 1.0)


def _before_runs(cs, target, time_key: str, group: str, key: str):
    """Seconds a method might take to reach error ``target`` above what its first run (of the
    fewest spp in ``cs``) reached, by that run's noise: fewer spp, at least one. Render time
    is affine in spp through that run and the next of ``cs`` with more spp where they give a
    rising line with a fixed part >= 0 (the per-render overhead fewer spp do not save), else
    proportional. The quickest a rival could be, for the tie band; None without a split."""
    split = _noise_split(cs, time_key, group, key, run=min)
    k = _spp_factor(split, target, group)
    if k is None:
        return None
    first = min(cs, key=lambda c: c["spp"])
    spp = first["spp"]
    n = min(max(k * spp, 1.0), spp)  # the spp that would do
    render = split[3]
    more = [c for c in cs if c["spp"] > spp]
    if more:
        nxt = min(more, key=lambda c: c["spp"])
        r2 = nxt.get("render_seconds", render)
        slope = (r2 - render) / (nxt["spp"] - spp)
        if slope > 0 and render - slope * spp >= 0:
            return split[2] + render - slope * (spp - n)
    return split[2] + render * n / spp


def _error_past_runs(cs, seconds, time_key: str, group: str, key: str):
    """(error, se) a method would reach in ``seconds``, past its last run (``_noise_split``; se
    the run's relative one); (None, None) before that run's time or without a split."""
    split = _noise_split(cs, time_key, group, key)
    if split is None:
        return None, None
    noise, floor, setup, render, rel = split
    k = (seconds - setup) / render if render > 0 else 0.0
    if k < 1.0:
        return None, None
    v = floor + noise / k
    v = v if group == "relmse" else math.sqrt(v)
    return v, (None if rel is None else rel * v)


def _z_apart(a, b):
    """Whether error ``a`` is below error ``b`` by more than TIE_Z standard errors of the
    difference; ``a``, ``b``: (error, se) with se None when unknown (then the errors alone)."""
    (ea, sa), (eb, sb) = a, b
    if ea is None or eb is None:
        return eb is None and ea is not None
    spread = math.hypot(sa or 0.0, sb or 0.0)
    return eb - ea > TIE_Z * spread


def _decide(point, beats, names):
    """(winner, tied): the candidate with the best point estimate (``point``: name -> figure,
    lower is better), kept as the winner only if ``beats(winner, other)`` holds for every other;
    else None and the tie: the point winner first, then every candidate that no other beats
    (a point winner that can beat no one, its error at its floor, say, does not keep in the tie
    a rival that the others beat by far)."""
    best = min(names, key=lambda k: point[k])
    if all(beats(best, o) for o in names if o != best):
        return best, []
    tied = [best] + [o for o in names if o != best and not any(beats(w, o) for w in names if w != o)]
    return None, tied


def readings(configs, methods, metric: str, time_key: str) -> dict:
    """The printed answers: equal time, equal error, coarsest grid within noise, Pareto front.

    At equal time and at equal error a method is named only where it wins by more than noise
    and timing allow (``TIE_Z``, ``TIME_TOLERANCE``). The map's run sets the reading's time and
    error; each grid's time may be off from it by the factor TIME_TOLERANCE = f, one render's
    timing spread, on the part of the time not every run shares (on the total axis, less the
    scene's load: ``shared_seconds``; the band and the lines work on that part). A grid's
    line runs through its runs in time order, less any that a quicker run of its own beats
    (``_envelope``), and goes on past its last run only by its own noise
    (``_noise_split``: noise ~ 1 / spp, its bias and the reference's noise a floor, render time
    ~ spp), never by extending a segment whose slope may be timing noise. At equal time (the
    map's t) each grid is read over the times [t / f, t f] (``_window``, ``_error_past_runs``;
    a grid whose runs all start after t f is not compared, and one whose runs start within the
    band reads its first where t comes before it): the winner's highest error there must be
    below each other's lowest by TIE_Z standard errors of the difference. At equal error (the
    map's e) the winner's time to an error TIE_Z standard errors below e, times f, must be
    shorter than each other's to one TIE_Z above, over f (``_past_runs`` past the runs).
    Otherwise the row names the tie (``tied``, the point estimates' winner first) and
    ``most_accurate`` / ``fastest`` are None; ``grids_past_runs`` holds the figures read past
    a grid's runs, apart from the measured ``grids``.
    """
    group, key = M.METRICS[metric]
    sek = _se_key(key)

    def err(c):
        v = c["metrics"][group][key]
        return None if v is None else max(float(v), 0.0) or None

    def se(c):
        v = c["metrics"][group].get(sek)
        return None if v is None else float(v)

    by_method = {}
    for c in configs:
        by_method.setdefault(c["method"], []).append(c)
    grids = [m for m in methods if m != PM]
    out = {
        "metric": metric,
        "time": time_key,
        "tie": {"z": TIE_Z, "time_factor": TIME_TOLERANCE},
        "equal_time": [],
        "equal_error": [],
        "coarsest_grid_within_noise": {},
        "pareto_front": [],
    }
    tk = f"{time_key}_seconds"
    pts = [(c[tk], err(c)) for c in configs]
    out["pareto_front"] = [
        {"method": configs[i]["method"], "spp": configs[i]["spp"], "seconds": pts[i][0], metric: pts[i][1]}
        for i in pareto(pts)
    ]
    # The band and the lines work on times less the seconds every run shares: the scene's load,
    # measured once and in every total (each grid's set-up starts from it). Timing noise is in
    # the rest, so the factor applies to that, and a load that swamps tiny renders does not
    # widen the band over them. Times stored and printed are the axis's own.
    shift = float((methods.get(PM) or {}).get("load_seconds") or 0.0) if time_key == "total" else 0.0
    shift = shift if configs and all(c[tk] - shift > 0 for c in configs) else 0.0
    out["shared_seconds"] = shift

    def T(c):  # a run's time less the shared seconds
        return c[tk] - shift

    # Per method, its slowest run's time over its quickest: within the band squared, set-up
    # (or overhead) swamps its renders and its readings can hardly be more than ties
    # (print_readings says so).
    out["time_spread"] = {
        m: max(T(c) for c in cs) / min(T(c) for c in cs) for m, cs in by_method.items() if len(cs) > 1
    }
    # (t, error, se, index of the run): the index finds the runs at the line's two ends, which
    # anchor its noise model past them (not the run of the most spp, which the line may drop).
    lines = {g: _envelope([(T(x), err(x), se(x), i) for i, x in enumerate(by_method.get(g, []))]) for g in grids}
    f = TIME_TOLERANCE

    def end_run(m, end):  # [the run at the line's point ``end`` (0, 1: first, second; -1: last)], or []
        ln = lines[m]
        return [by_method[m][ln[end][3]]] if len(ln) > end >= -len(ln) else []

    def error_past(m, seconds):  # (error, se) of grid m at (shifted) ``seconds`` past its last run
        return _error_past_runs(end_run(m, -1), seconds + shift, tk, group, key)

    for c in sorted(by_method.get(PM, []), key=lambda c: c["spp"]):
        t, e = T(c), err(c)
        # Equal time: each grid's error at the map's time t, read along its runs; a grid whose
        # runs start past t but within the band reads its first, one whose runs end before t
        # reads on past its last by its noise (``_error_past_runs``).
        row = {"spp": c["spp"], "seconds": c[tk], PM: e, "grids": {}, "grid_seconds": {}, "grid_nearest_run": {}}
        row["grids_past_runs"] = {}

        def reads(m, t=t):  # m's (error, se) readings over the band's times [t / f, t f]
            ln = lines[m]
            rs = _window(ln, t / f, t * f)
            if ln and t * f > ln[-1][0]:  # the band runs on past its last run
                rs += [v for v in (error_past(m, max(t / f, ln[-1][0])), error_past(m, t * f)) if v[0] is not None]
            return rs

        for g in grids:
            gc, ln = by_method.get(g, []), lines[g]
            v = _loglog([p[0] for p in ln], [p[1] for p in ln], t)
            past = error_past(g, t)[0] if v is None and ln and t > ln[-1][0] else None
            if past is not None:
                row["grids_past_runs"][g] = past
            elif v is None and _window(ln, t / f, t * f):
                near = min(ln, key=lambda p: abs(math.log(p[0] / t)))
                v, row["grid_nearest_run"][g] = near[1], near[0] + shift
            row["grids"][g] = v
            row["grid_seconds"][g] = [min(x[tk] for x in gc), max(x[tk] for x in gc)] if gc else None
        cands = {PM: e, **{g: v for g, v in row["grids"].items() if v is not None}, **row["grids_past_runs"]}
        row["most_accurate"], row["tied"] = None, []
        if e is not None and len(cands) > 1:  # (None: no grid has an image in the band's times)
            # Each candidate's highest and lowest (error, se) over the band's times; the map's own.
            rs = {m: [(e, se(c))] if m == PM else reads(m) for m in cands}
            worst = {m: max(v, key=lambda ys: ys[0]) for m, v in rs.items()}
            best = {m: min(v, key=lambda ys: ys[0]) for m, v in rs.items()}
            row["most_accurate"], row["tied"] = _decide(
                cands, lambda w, o, worst=worst, best=best: _z_apart(worst[w], best[o]), cands
            )
        out["equal_time"].append(row)
        # Equal error: each grid's time to the map's error e along its runs, or past its last
        # run by its noise (``_past_runs``) where its runs stop above e.
        row2 = {"spp": c["spp"], metric: e, PM: c[tk], "grids": {}, "grids_past_runs": {}}

        def time_to(m, target):  # (shifted seconds or None, whether read past its runs)
            ln = lines[m]
            r = _time_to_reach([p[0] for p in ln], [p[1] for p in ln], target)
            if r is not None:
                return r, False
            r = _past_runs(end_run(m, -1), target, tk, group, key)
            return (None if r is None else r - shift), True

        reached = {}
        for g in grids:
            v, past = (None, False) if e is None else time_to(g, e)
            row2["grids"][g] = None if past or v is None else v + shift
            if past and v is not None:
                row2["grids_past_runs"][g] = v + shift
            if v is not None:
                reached[g] = v
        cands = {PM: t, **reached}
        row2["fastest"], row2["tied"] = min(cands, key=lambda k: cands[k]), []
        if e is not None and len(cands) > 1:
            s_pm = se(c) or 0.0

            def reach(m, sign, factor, t=t, e=e, s_pm=s_pm, cands=cands):
                # m's time to an error TIE_Z standard errors (the map's and m's there) above
                # (sign +1: easier, sooner) or below (-1) the map's, times ``factor``; None: never.
                if m == PM:
                    return t  # (the reading's time: the other methods' move against it)
                y, s = _along(lines[m], cands[m])  # (clamped: past its runs, its last run's)
                s_m = s / y * e if s is not None and y else 0.0  # (its relative se, at e)
                target = e + sign * TIE_Z * math.hypot(s_pm, s_m)
                r, _ = time_to(m, target) if target > 0 else (None, False)
                if sign > 0 and r is not None and lines[m] and target >= lines[m][0][1]:
                    # Reached by its first run already: its runs only bound the time from above;
                    # fewer spp would do, as its noise says (a rival's quickest).
                    b = _before_runs(end_run(m, 0) + end_run(m, 1), target, tk, group, key)
                    r = r if b is None else min(r, b - shift)
                return None if r is None else r * factor

            slowest = {m: reach(m, -1, f) for m in cands}  # (a winner's least favourable time)
            quickest = {m: reach(m, +1, 1 / f) for m in cands}  # (a rival's most favourable)

            def quicker(w, o, slowest=slowest, quickest=quickest):  # w's slowest beats o's quickest
                tw, to = slowest[w], quickest[o]
                return tw is not None and (to is None or tw < to)

            row2["fastest"], row2["tied"] = _decide(cands, quicker, cands)
        out["equal_error"].append(row2)
    for spp in sorted({c["spp"] for c in configs}):
        ok = None
        for g in sorted(grids, key=lambda g: methods[g]["resolution_arg"]):
            c = next((x for x in by_method.get(g, []) if x["spp"] == spp), None)
            if c is not None and M.bias_below_noise(c["metrics"], group):
                ok = g
                break
        if grids:
            out["coarsest_grid_within_noise"][str(spp)] = ok
    return out


def band(r=None) -> dict:
    """The tie band of readings ``r`` (``{"z", "time_factor"}``; this module's without)."""
    return (r or {}).get("tie") or {"z": TIE_Z, "time_factor": TIME_TOLERANCE}


def band_text(r=None) -> str:
    """The tie band in words: '2 standard errors and 10% of time'."""
    tie = band(r)
    return f"{tie['z']:g} standard errors and {100 * (tie['time_factor'] - 1):.0f}% of time"


def _tie_text(tied, r) -> str:
    text = f"a tie within {band_text(r)}: {', '.join(tied)} (the point estimates favour {tied[0]})"
    # Grids tied among themselves have each beaten the map beyond the band: say so, or the
    # line would read as no winner over the map.
    return text if PM in tied else f"{text}; each beats the {PM} beyond it"


def print_readings(r: dict, methods: dict, out=None) -> None:
    metric, unit = r["metric"], "s"
    out = sys.stdout if out is None else out

    def f(v):
        return "-" if v is None else f"{v:.3g}"

    if not any(m != PM for m in methods):
        return
    fac = band(r)["time_factor"]
    pct = f"{100 * (fac - 1):.0f}%"
    print(f"\nAt equal time ({r['time']} seconds; {metric} interpolated log-log along each grid's line):", file=out)
    for row in r["equal_time"]:
        near = row.get("grid_nearest_run", {})

        def one(g, v, row=row, near=near):
            if v is not None:
                return f"{g} {f(v)}" + (f" (its run at {f(near[g])} s)" if g in near else "")
            if g in row.get("grids_past_runs", {}):
                return f"{g} {f(row['grids_past_runs'][g])} past its runs (its noise ~ 1/spp)"
            span = row["grid_seconds"].get(g)
            return f"{g} - (its runs take {f(span[0])}-{f(span[1])} s)" if span else f"{g} -"

        gs = ", ".join(one(g, v) for g, v in row["grids"].items())
        print(
            f"  {f(row['seconds'])} {unit} (particle map at {row['spp']} spp): particle map "
            f"{f(row[PM])}; {gs} -> "
            + (
                f"most accurate: {row['most_accurate']}"
                if row["most_accurate"]
                else _tie_text(row["tied"], r)
                if row.get("tied")
                else f"no grid has a run within {pct} of this time"
            ),
            file=out,
        )
    print(f"At equal error (time for each grid to reach the particle map's {metric}):", file=out)
    for row in r["equal_error"]:
        past = row.get("grids_past_runs", {})
        gs = ", ".join(
            f"{g} {f(v)} s"
            if v is not None
            else f"{g} {f(past[g])} s past its runs (its noise ~ 1/spp)"
            if g in past
            else f"{g} never (its bias stays above)"
            for g, v in row["grids"].items()
        )
        print(
            f"  {metric} {f(row[metric])} (particle map {row['spp']} spp, {f(row[PM])} s): "
            f"{gs} -> " + (f"fastest: {row['fastest']}" if row["fastest"] else _tie_text(row["tied"], r)),
            file=out,
        )
    swamped = [m for m, v in (r.get("time_spread") or {}).items() if v < fac * fac]
    if swamped:
        print(
            f"  note: {', '.join(swamped)}: all runs, whatever their spp, within {pct} or so of each other's "
            f"{r['time']} time: set-up swamps the renders, and this time axis is mostly timing noise"
            + ("; --time render reads the renders alone" if r["time"] == "total" else "; use more spp or pixels"),
            file=out,
        )
    print(f"Coarsest grid whose bias is below its noise ({M.METRICS[metric][0]}):", file=out)
    for spp, g in r["coarsest_grid_within_noise"].items():
        print(f"  {spp} spp: {g or 'none of the grids (use the particle map or a finer grid)'}", file=out)
    front = ", ".join(f"{p['method']}@{p['spp']}" for p in r["pareto_front"])
    print(f"Pareto front ({r['time']} time vs {metric}): {front}", file=out)


def chart(path: Path, configs, methods, time_key: str, title: str) -> None:
    """Error against time, log-log, one line per method, the Pareto front marked; one panel per
    metric (RMSE, relMSE, FLIP), each point labelled with its spp."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("rmse", "RMSE"), ("relmse", "relMSE"), ("flip", "FLIP")]
    panels = [p for p in panels if all(c["metrics"].get(p[0]) for c in configs)]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.4), squeeze=False)
    order = [PM] + sorted((m for m in methods if m != PM), key=lambda m: methods[m]["resolution_arg"])
    colours = plt.get_cmap("viridis")
    for ax, (key, label) in zip(axes[0], panels):
        pts, who = [], []
        for k, m in enumerate(order):
            cs = sorted((c for c in configs if c["method"] == m), key=lambda c: c["spp"])
            if not cs:
                continue
            xs = [c[f"{time_key}_seconds"] for c in cs]
            ys = [max(c["metrics"][key]["value"] or 0, 1e-12) for c in cs]
            style = (
                {"color": "C3", "marker": "o", "lw": 2}
                if m == PM
                else {"color": colours(0.15 + 0.7 * (k - 1) / max(1, len(order) - 2)), "marker": "s", "lw": 1.3}
            )
            ax.plot(xs, ys, label=m if m == PM else f"grid {methods[m]['resolution_label']}", **style)
            for x, y, c in zip(xs, ys, cs):
                ax.annotate(
                    str(c["spp"]), (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7, color=style["color"]
                )
            pts += list(zip(xs, ys))
            who += cs
        front = pareto(pts)
        if front:
            fx, fy = [pts[i][0] for i in front], [pts[i][1] for i in front]
            ax.step(fx, fy, where="post", color="k", lw=0.8, ls="--", alpha=0.6)
            ax.scatter(fx, fy, s=110, facecolors="none", edgecolors="k", lw=1.2, label="Pareto front", zorder=5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        _log_ticks(ax.xaxis, [p[0] for p in pts])
        _log_ticks(ax.yaxis, [p[1] for p in pts])
        ax.set_xlabel(f"{time_key} time (s)")
        ax.set_ylabel(f"{label} (one render vs reference)")
        ax.grid(True, which="both", alpha=0.25)
        ax.set_title(label)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _log_ticks(axis, values):
    """Readable log ticks: 1-2-5 labels, and a few plain ones where the data spans less than
    a decade (matplotlib would otherwise label every minor tick, overlapping)."""
    from matplotlib import ticker

    axis.set_minor_formatter(ticker.NullFormatter())
    vals = [v for v in values if v and v > 0]
    if vals and max(vals) / min(vals) < 10:
        axis.set_major_locator(ticker.FixedLocator(np.geomspace(min(vals), max(vals), 4)))
        axis.set_major_formatter(ticker.FormatStrFormatter("%.3g"))
    else:
        axis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(ticker.LogFormatterSciNotation(labelOnlyBase=False))


def _size(n) -> str:
    for unit, k in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= k:
            return f"{n / k:.3g} {unit}"
    return f"{int(n)} B"


# -- the run --------------------------------------------------------------------------------


def _colour(pixels, names):
    """The colour channels of a render (R, G, B; else Y; else all) and their names."""
    for want in (["R", "G", "B"], ["Y"]):
        if all(n in names for n in want):
            return pixels[:, :, [names.index(n) for n in want]], want
    return pixels, list(names)


@plain_warnings(PROG)
def main(argv=None) -> int:
    try:
        return _main(argv)
    except UsageError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    except _NonFinite as e:  # (a given reference's; renders' are caught where they run)
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 3
    except OSError as e:  # writing a result (a full disk): the file and why, not a traceback
        print(f"{PROG}: {os_error_text(e)}; run the same command again to resume", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # outside the renders (loading, voxelising, the charts)
        print(f"\n{PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


def _parser():
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Compare a scene's particle map with "
        "gridvolume voxelisations of it: error (noise and bias) against "
        "time, against a reference.",
    )
    ap.add_argument("scene", type=Path, help="Mitsuba scene file (.xml) with a particlemap medium")
    ap.add_argument(
        "-o",
        "--output",
        type=path_arg,
        default=None,
        help="output folder (default: SCENE_compare in the working directory)",
    )
    add_variant_defines(ap)
    ap.add_argument(
        "--resolutions",
        default=None,
        metavar="R1,R2,...",
        help="grid resolutions (cells along the box's longest axis), or 'none' (or 0) "
        "(default 32,64,128; none in regression mode)",
    )
    ap.add_argument(
        "--spp-list",
        default=None,
        metavar="N1,N2,...",
        help="samples per pixel to compare at (default 16,64,256; the scene's in regression mode)",
    )
    ap.add_argument("--spp", type=int, default=None, help="one sample count (as --spp-list N)")
    ap.add_argument(
        "--reference",
        type=Path,
        default=None,
        metavar="REF.exr",
        help="reference image (default: a particle-map render, cached)",
    )
    ap.add_argument(
        "--reference-spp",
        type=int,
        default=None,
        help="samples per pixel of the made reference (default 4x the largest spp)",
    )
    ap.add_argument(
        "--integrator",
        default=None,
        metavar="NAME[:key=value,...]",
        help="integrator for every render (default: the scene's), e.g. volpath, "
        "pmvolpath:max_depth=16, lowalbedo:attenuation=beer",
    )
    ap.add_argument(
        "--threshold",
        action="append",
        default=None,
        metavar="METRIC=VALUE",
        help="regression mode: exit 1 when the particle map's METRIC exceeds VALUE "
        f"(repeatable; METRIC one of {', '.join(M.METRICS)})",
    )
    ap.add_argument(
        "--metric",
        default="relmse",
        choices=["rmse", "relmse", "flip"],
        help="the metric of the printed readings (default relmse)",
    )
    ap.add_argument(
        "--seed", type=int, default=0, help="seed of the first of each configuration's two renders (the second: +1)"
    )
    ap.add_argument(
        "--passes",
        type=parse_passes,
        default=None,
        metavar="N|auto",
        help="passes per render (progress; see pm-render --passes)",
    )
    ap.add_argument(
        "--time",
        dest="time_key",
        choices=["total", "render"],
        default="total",
        help="time axis of the chart and readings: total = scene load (+ voxelise + "
        "grid load) + render, or render alone (default total)",
    )
    ap.add_argument("--force", action="store_true", help="render again what is already done")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    return ap


def _main(argv=None) -> int:
    args = _parser().parse_args(argv)
    thresholds = parse_thresholds(args.threshold)
    regression = bool(thresholds)
    if args.spp is not None and args.spp_list is not None:
        raise UsageError("give --spp or --spp-list, not both")
    if args.spp is not None and args.spp < 1:
        raise UsageError(f"--spp must be >= 1, got {args.spp}")
    spp_list = _int_list(args.spp_list, "--spp-list") if args.spp_list else ([args.spp] if args.spp else None)
    resolutions = parse_resolutions(
        args.resolutions if args.resolutions is not None else (None if regression else "32,64,128")
    )
    if args.reference_spp is not None and args.reference_spp < 2:
        raise UsageError(f"--reference-spp must be >= 2 (two halves), got {args.reference_spp}")
    if args.reference is not None and not args.reference.is_file():
        raise UsageError(f"reference image not found: {args.reference}")
    if not args.scene.is_file():
        raise UsageError(f"scene file not found: {args.scene}")
    integ_dict = parse_integrator(args.integrator)
    defines = parse_defines(args.defines, PROG)

    import mitsuba as mi

    use_variant(args.variant, UsageError)
    import pm_medium

    from ..media import particlemap_media
    from .voxelise import voxelize_scene

    t0 = time.perf_counter()
    try:
        scene = mi.load_file(str(args.scene), **defines)
    except Exception as e:  # noqa: BLE001 -- the parser's or a plugin's message
        print(f"{PROG}: failed to load {args.scene}:\n{load_error(e)}", file=sys.stderr)
        return 2
    pm_load = time.perf_counter() - t0
    media = particlemap_media(scene)
    if len(media) != 1:
        raise UsageError(f"{args.scene}: needs exactly one particlemap medium to compare, found {len(media)}")
    medium = media[0]
    if not medium.n_particles:
        raise UsageError(f"{args.scene}: its particlemap medium holds no particles: nothing to compare")
    if integ_dict is not None:
        try:
            integrator = mi.load_dict(integ_dict)
        except Exception as e:  # noqa: BLE001
            raise UsageError(f"--integrator {args.integrator!r}: {load_error(e)}") from None
    else:
        integrator = scene.integrator()
    from ..integrators.lowalbedo import integrator_class as lowalbedo_class

    if resolutions and isinstance(integrator, lowalbedo_class()) and integrator.mode != "beer":
        raise UsageError(
            "lowalbedo's sigmoid mode renders only particlemap media, so the "
            "gridvolume scenes would show no gas: use attenuation=beer "
            "(--integrator lowalbedo:attenuation=beer), --integrator volpath or "
            "pmvolpath, or --resolutions none"
        )
    integ_text = " ".join(str(integrator).split())
    sensor = scene.sensors()[0]
    width, height = (int(v) for v in sensor.film().crop_size())
    sensor.film().prepare(integrator.aov_names())  # as a render does: the film's channel names
    film_names = [f.name for f in sensor.film().bitmap().struct_()]
    if spp_list is None:
        spp_list = [int(sensor.sampler().sample_count())] if regression else [16, 64, 256]
    ref_spp = args.reference_spp or 4 * max(spp_list)
    problem = seed_problem(args.seed, 2)
    if problem:
        raise UsageError(problem)
    seeds = (args.seed, args.seed + 1)
    if set(seeds) & set(REFERENCE_SEEDS):
        raise UsageError(f"--seed {args.seed} collides with the reference's seeds {REFERENCE_SEEDS}")
    out = args.output or Path(f"{args.scene.stem}_compare")
    problem = folder_problem(out)
    if problem:
        raise UsageError(problem)

    settings = {
        "scene": _file_id(args.scene),
        "particles": _file_id(medium.source) if os.path.exists(str(medium.source)) else str(medium.source),
        "defines": defines,
        "variant": mi.variant(),
        "integrator": integ_text,
        "mitsuba": mi.__version__,
        "pm_medium": pm_medium.__version__,
        "pm_medium_source": source_digest(),  # any code change re-renders (the version does not move)
        "film": [width, height],
        "passes": args.passes,
    }
    key = _digest(settings)
    quiet = args.quiet

    # -- a given reference: checked before anything is rendered ---------------------------------
    if args.reference is not None:
        try:
            img, names, _ = read_exr(args.reference)
        except ValueError as e:
            raise UsageError(str(e)) from None
        ref, ref_names = _colour(img, names)
        ref_h = None
        ref_info = {
            "source": "given",
            "path": str(args.reference.resolve()),
            "note": "reference noise unknown: counted as 0 (it shows up as bias)",
        }
        if ref.shape[:2] != (height, width):
            raise UsageError(
                f"{args.reference}: {ref.shape[1]}x{ref.shape[0]} pixels, but the "
                f"scene renders {width}x{height}: render the reference with the same "
                "film (the same -D values)"
            )
        want = _colour(np.zeros((1, 1, len(film_names))), film_names)[1]
        if ref_names != want:
            raise UsageError(
                f"{args.reference}: channels {', '.join(ref_names)}, but the scene renders {', '.join(want)}"
            )
        # (it rendered everything, then failed writing the diff header)
        _check_finite(ref, "the given reference", where=f"{args.reference}: ")
        _check_lit(ref, f"{args.reference}: the given reference")

    # The scene's load (the particle map's build) is every method's setup. A resumed run takes
    # its renders' times from the cache, so it takes the load time from the run that rendered
    # them too: measured again, it moved every equal-time figure (1.08 s of setup read 0.54 s).
    setup_path = out / "runs" / f"setup_{key}.json"  # (beside the runs folder: its files are the runs)
    stored = None if args.force else _read_json(setup_path)
    if stored and isinstance(stored.get("pm_load_seconds"), (int, float)):
        pm_load = float(stored["pm_load_seconds"])
    else:
        _write_json(setup_path, {"pm_load_seconds": pm_load})

    # -- the methods: the particle map and one voxelised scene per resolution ---------------
    methods = {
        PM: {
            "kind": PM,
            "scene": str(args.scene.resolve()),
            "load_seconds": pm_load,
            "particles": int(medium.particle_map.n),
            "memory_bytes": int(medium.nbytes),
            "particle_map_bytes": int(medium.particle_map.nbytes),
            "density_bytes": int(medium.density.nbytes),
            "positions_bytes": int(medium.positions_nbytes),
            "setup_seconds": pm_load,
            "resolution_arg": 0,
        }
    }
    grid_dir = (
        out
        / "grids"
        / _digest(
            {k: settings[k] for k in ("scene", "particles", "defines", "variant", "pm_medium", "pm_medium_source")}
        )
    )
    for res in resolutions:
        name = f"grid{res}"
        xml = grid_dir / f"{name}.xml"
        rec_path = grid_dir / f"{name}.json"
        rec = None if args.force else _read_json(rec_path)
        if rec is None or not xml.is_file() or not Path(rec.get("vol", "")).is_file():
            try:
                vox = voxelize_scene(
                    args.scene, xml, res, defines=defines, scene=scene, progress=None if not quiet else False
                )
            except ValueError as e:  # (the scene's own refusal: two particlemap media, say)
                raise UsageError(str(e)) from None
            rec = {
                "xml": str(xml),
                "vol": str(xml.with_suffix(".vol")),
                "resolution": list(vox.resolution),
                "cells": vox.cells,
                "voxelize_seconds": vox.seconds,
                "memory_bytes": vox.nbytes,
            }
            _write_json(rec_path, rec)
        methods[name] = {
            "kind": "grid",
            "scene": rec["xml"],
            "resolution_arg": res,
            "resolution": rec["resolution"],
            "resolution_label": "x".join(map(str, rec["resolution"])),
            "memory_bytes": rec["memory_bytes"],
            "voxelize_seconds": rec["voxelize_seconds"],
            "load_seconds": rec.get("load_seconds"),
        }

    # -- the plan: the reference halves (if made) and every (method, spp, seed) ---------------
    run_dir = out / "runs" / key
    plan = []
    ref_path = None
    if args.reference is None:
        ref_key = _digest({**settings, "reference_spp": ref_spp, "seeds": REFERENCE_SEEDS})
        ref_path = out / "reference" / f"reference_{ref_key}.exr"
        if args.force or not ref_path.is_file():
            plan.append(("reference", ref_spp // 2, REFERENCE_SEEDS[0]))
            plan.append(("reference", ref_spp - ref_spp // 2, REFERENCE_SEEDS[1]))
    runs = [(m, spp, s) for m in methods for spp in spp_list for s in seeds]

    def run_path(m, spp, s):
        return run_dir / f"{m}_spp{spp}_seed{s}"

    todo = [r for r in runs if args.force or _read_json(run_path(*r).with_suffix(".json")) is None]
    total = len(plan) + len(runs)
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            initial=total - len(plan) - len(todo),
            desc=PROG,
            unit="render",
            position=0,
            file=sys.stderr,
            dynamic_ncols=True,
        )
    loaded = {PM: scene}
    ref_halves = []
    try:
        for _kind, n, s in plan:  # the reference halves (not recorded apart: both or neither)
            if bar is not None:
                bar.set_postfix_str(f"reference {n} spp seed {s}")
            r = render_passes(
                scene,
                n,
                passes=_passes(args.passes, n),
                seed=s,
                integrator=integrator,
                progress=not quiet,
                leave=False,
                position=1,
                desc="reference",
            )
            _check_finite(r.pixels, f"the reference render (seed {s})", scene)
            ref_halves.append(r)
            if bar is not None:
                bar.update(1)
        if ref_halves:
            (a, names), (b, _) = (_colour(h.pixels, h.channels) for h in ref_halves)
            mean = (a.astype(np.float64) * ref_halves[0].spp + b.astype(np.float64) * ref_halves[1].spp) / ref_spp
            ch = names + [f"a.{c}" for c in names] + [f"b.{c}" for c in names]
            ref_path.parent.mkdir(parents=True, exist_ok=True)
            write_exr(
                ref_path,
                np.concatenate([mean.astype(np.float32), a, b], axis=2),
                ch,
                {
                    **_attrs(args, settings, ref_spp, REFERENCE_SEEDS[0]),
                    "reference_seeds": ",".join(map(str, REFERENCE_SEEDS)),
                    "reference_half_spp": ",".join(str(h.spp) for h in ref_halves),
                    "render_seconds": float(sum(h.seconds for h in ref_halves)),
                },
            )
        for m, spp, s in todo:
            if m not in loaded:
                t0 = time.perf_counter()
                loaded[m] = mi.load_file(methods[m]["scene"])
                methods[m]["load_seconds"] = time.perf_counter() - t0
                rec_path = grid_dir / f"{m}.json"
                rec = _read_json(rec_path) or {}
                rec["load_seconds"] = methods[m]["load_seconds"]
                _write_json(rec_path, rec)
            if bar is not None:
                bar.set_postfix_str(f"{m} {spp} spp seed {s}")
            r = render_passes(
                loaded[m],
                spp,
                passes=_passes(args.passes, spp),
                seed=s,
                integrator=integrator,
                progress=not quiet,
                leave=False,
                position=1,
                desc=f"{m} {spp} spp",
            )
            _check_finite(r.pixels, f"{m} at {spp} spp (seed {s})", loaded[m])
            px, names = _colour(r.pixels, r.channels)
            p = run_path(m, spp, s)
            p.parent.mkdir(parents=True, exist_ok=True)
            write_exr(
                p.with_suffix(".exr"),
                px,
                names,
                {
                    **_attrs(args, settings, spp, s),
                    "method": m,
                    "render_seconds": r.seconds,
                    "passes": r.passes,
                    "pass_spp": ",".join(map(str, r.pass_spp)),
                },
            )
            _write_json(
                p.with_suffix(".json"),
                {
                    "method": m,
                    "spp": spp,
                    "seed": s,
                    "exr": str(p.with_suffix(".exr")),
                    "render_seconds": r.seconds,
                    "pass_spp": r.pass_spp,
                    "pass_seconds": r.pass_seconds,
                    "settings_key": key,
                },
            )
            if bar is not None:
                bar.update(1)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print(
            f"\n{PROG}: interrupted; what finished is kept in {out}: run the same command again to resume",
            file=sys.stderr,
        )
        return 130
    except _NonFinite as e:
        if bar is not None:
            bar.close()
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 3
    except (ValueError, RuntimeError) as e:  # an integrator's check of the scene, or Mitsuba's
        if bar is not None:
            bar.close()
        print(f"{PROG}: {args.scene}: render failed:\n{render_error(e)}", file=sys.stderr)
        return 1
    if bar is not None:
        bar.close()
    if ref_halves and not quiet:
        print(
            f"{PROG}: reference rendered ({ref_spp} spp in two halves, "
            f"{sum(h.seconds for h in ref_halves):.1f} s), cached as {ref_path}"
        )

    # -- the reference ------------------------------------------------------------------------
    if args.reference is None:
        img, names, header = read_exr(ref_path)
        k = len(names) // 3
        ref, ref_names = img[:, :, :k], names[:k]
        ref_h = (img[:, :, k : 2 * k], img[:, :, 2 * k : 3 * k])
        ref_info = {
            "source": "made",
            "path": str(ref_path),
            "spp": ref_spp,
            "seeds": list(REFERENCE_SEEDS),
            "render_seconds": float(header.get("render_seconds", math.nan)),
        }
    write_exr(out / "reference.exr", ref, ref_names, {"source": ref_info["path"]})
    _png(out / "reference.png", ref, ref_names)

    # -- metrics per configuration ----------------------------------------------------------------
    configs = []
    if args.reference is None:
        _check_lit(ref, f"{args.scene}: its reference render ({ref_path})")
    flip_params = M.flip_parameters(_rgbish(ref))
    for m, mt in methods.items():
        for spp in spp_list:
            recs = [_read_json(run_path(m, spp, s).with_suffix(".json")) for s in seeds]
            imgs = []
            for rec in recs:
                img, names, _ = read_exr(rec["exr"])
                if names != ref_names:
                    raise UsageError(f"{rec['exr']}: channels {names} differ from the reference's {ref_names}")
                imgs.append(img)
            x1, x2 = imgs
            met = M.split(x1, x2, ref, ref_h, flip=False)
            f = M.flip_split(_rgbish(x1), _rgbish(x2), _rgbish(ref), met["block"], flip_params)
            fmap = f.pop("map")
            met["flip"] = M._finite_or_none(f)
            mean = (0.5 * (x1.astype(np.float64) + x2)).astype(np.float32)
            render_s = min(rec["render_seconds"] for rec in recs)
            setup = pm_load + (0.0 if m == PM else mt["voxelize_seconds"] + (mt.get("load_seconds") or 0.0))
            stem = f"{m}_spp{spp}"
            attrs = {**_attrs(args, settings, spp, seeds[0]), "method": m, "seeds": ",".join(map(str, seeds))}
            (out / "images").mkdir(exist_ok=True)
            (out / "diff").mkdir(exist_ok=True)
            write_exr(out / "images" / f"{stem}.exr", mean, ref_names, attrs)
            _png(out / "images" / f"{stem}.png", mean, ref_names)
            diff_path = out / "diff" / f"{stem}.exr"
            write_exr(
                diff_path,
                np.concatenate([mean - ref, fmap[:, :, None].astype(np.float32)], axis=2),
                [*ref_names, "flip"],
                {
                    **attrs,
                    "what": "seed-averaged render minus reference; flip: its FLIP map",
                    "relmse": float(met["relmse"]["value"]),
                    "rmse": float(met["rmse"]["value"]),
                    "flip": float(met["flip"]["value"]),
                },
            )
            _flip_png(out / "diff" / f"{stem}_flip.png", fmap)
            configs.append(
                {
                    "method": m,
                    "spp": spp,
                    "seeds": list(seeds),
                    "render_seconds": render_s,
                    "render_seconds_seeds": [rec["render_seconds"] for rec in recs],
                    "setup_seconds": setup,
                    "total_seconds": setup + render_s,
                    "metrics": met,
                    "bias_below_noise": {g: M.bias_below_noise(met, g) for g in ("rmse", "relmse", "flip")},
                    "image": str(out / "images" / f"{stem}.exr"),
                    "diff": str(diff_path),
                    "runs": [rec["exr"] for rec in recs],
                }
            )

    read = readings(configs, methods, args.metric, args.time_key)
    _print_table(configs, methods, pm_load)
    print_readings(read, methods)

    failed = []
    for c in configs:
        if c["method"] != PM:
            continue
        for name, limit in thresholds.items():
            v = M.metric_value(c["metrics"], name)
            if v is None or not v <= limit:
                failed.append((name, v, limit, c))
    results = {
        "scene": str(args.scene.resolve()),
        "defines": defines,
        "variant": mi.variant(),
        "integrator": integ_text,
        "film": [width, height],
        "spp_list": spp_list,
        "resolutions": resolutions,
        "seeds": list(seeds),
        "settings_key": key,
        "reference": ref_info,
        "methods": methods,
        "configurations": configs,
        "readings": read,
        "thresholds": thresholds,
        "passed": (not failed) if thresholds else None,
        "notes": {
            "render_seconds": "the faster of the two seeds (the other compiles the kernel)",
            "setup_seconds": "particle map: scene load (tree, bound grid, tables); grid: that "
            "load + voxelisation + the grid scene's load",
            "metrics": M.__doc__.strip().split("\n\n")[0],
            "rmse": "value^2 = noise^2 + bias2 + reference^2; bias = sqrt(max(bias2, 0))",
            "relmse": "value = noise + bias + reference (squared units; bias may be < 0)",
            "flip": "value: FLIP of one render; noise: FLIP between the two seeds; bias: FLIP "
            "of the seed average (still half the noise variance)",
            "uncertainty": "standard errors from pixel blocks (cluster-robust), delta method for square roots",
        },
    }
    _write_json(out / "results.json", results)
    if len(configs) > 1 or len(methods) > 1:
        chart(
            out / "chart.png",
            configs,
            methods,
            args.time_key,
            f"{args.scene.name}: {integ_text.split('[')[0]} ({width}x{height}; reference {ref_info['source']})",
        )
    print(
        f"\n{PROG}: wrote {out / 'results.json'}" + (f", {out / 'chart.png'}" if (out / "chart.png").exists() else "")
    )
    if thresholds:
        for name, v, limit, c in failed:
            vs = "not finite" if v is None else f"{v:.6g}"
            print(
                f"{PROG}: FAIL {name} = {vs} > {limit:g} ({c['method']}, {c['spp']} spp); difference image: {c['diff']}"
            )
        if failed:
            return 1
        worst = ", ".join(
            f"{n} = {M.metric_value(c['metrics'], n):.6g} <= {lim:g}"
            for n, lim in thresholds.items()
            for c in configs
            if c["method"] == PM
        )
        print(f"{PROG}: PASS {worst}")
    return 0


class _NonFinite(Exception):
    pass


def _check_lit(ref, what):
    """UsageError unless ``ref`` has a pixel above 0: relative errors divide by it, and HDR-FLIP
    aborts the process on an image with no light ("Start exposure must be smaller than stop
    exposure!", a core dump)."""
    if not np.nanmax(ref, initial=0.0) > 0.0:
        raise UsageError(f"{what} is black (no pixel above 0): there is nothing to compare against")


def _check_finite(pixels, what, scene=None, where=""):
    """_NonFinite naming ``what`` (after ``where``, a file) where ``pixels`` hold NaN or Inf; a
    ``scene`` that rendered them adds the hint on its media (a file given by the user has none)."""
    bad = int(np.count_nonzero(~np.isfinite(pixels)))
    if bad:
        hint = "" if scene is None else nonfinite_hint(scene)
        raise _NonFinite(f"{where}{bad} non-finite pixel values in {what}{hint}")


def _passes(passes, spp):
    return None if passes is None else min(passes, spp)


def _rgbish(img):
    img = np.asarray(img)
    return img if img.shape[2] in (1, 3) else img[:, :, :1]


def _attrs(args, settings, spp, seed) -> dict:
    return {
        "scene": str(args.scene.resolve()),
        "variant": settings["variant"],
        "spp": int(spp),
        "seed": int(seed),
        "integrator": settings["integrator"],
        "defines": " ".join(f"{k}={v}" for k, v in settings["defines"].items()),
        "pm_medium_version": settings["pm_medium"],
        "pm_medium_source": settings["pm_medium_source"],
        "mitsuba_version": settings["mitsuba"],
    }


def _print_table(configs, methods, pm_load) -> None:
    def f(v, spec=".3g"):
        return "-" if v is None else format(v, spec)

    print(
        f"\n{'method':<12} {'spp':>5} {'render s':>9} {'setup s':>8} {'RMSE':>9} "
        f"{'relMSE':>10} {'(noise':>9} {'bias)':>10} {'FLIP':>7} {'memory':>10}  bias<noise"
    )
    for c in configs:
        m = c["metrics"]
        mem = _size(methods[c["method"]]["memory_bytes"])
        print(
            f"{c['method']:<12} {c['spp']:>5} {c['render_seconds']:>9.2f} "
            f"{c['setup_seconds']:>8.2f} {f(m['rmse']['value']):>9} "
            f"{f(m['relmse']['value']):>10} {f(m['relmse']['noise']):>9} "
            f"{f(m['relmse']['bias'], '.2e'):>10} {f(m['flip']['value']):>7} "
            f"{mem:>10}  {'yes' if c['bias_below_noise']['relmse'] else 'no'}"
        )
    pm = methods[PM]
    line = (
        f"(particle map: {pm['particles']:,} particles, tree {_size(pm['particle_map_bytes'])}"
        f" + bound grid/tables {_size(pm['density_bytes'])} + positions {_size(pm['positions_bytes'])}"
        f"; scene load {pm_load:.2f} s"
    )
    grids = [f"{k} {v['voxelize_seconds']:.2f} s" for k, v in methods.items() if k != PM]
    print(line + (f"; voxelise {', '.join(grids)})" if grids else ")"))


if __name__ == "__main__":
    sys.exit(main())
