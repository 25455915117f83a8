#!/usr/bin/env python3
"""Benchmark pm-animate's table trial: ``--tables auto`` against ``--tables scene``, wall time.

A benchmark, not a test. The chimney (``scenes/chimney.xml`` with ``scenes/chimney.toml``, 100k
particles a frame) animated by ``pm_medium.tools.animate.animate`` (``pm-animate``'s loop, files
and all, rendered in this process) at each ``--cases`` frame (width = height, spp, frames),
once with ``tables="scene"`` (the medium's default tables every frame) and once with
``tables="auto"`` (each renderer times a frame with tables and one without and keeps the
cheaper: ``TableTrial``), the order of the two swapped from case to case, in fresh output
folders. One untimed short run first fills Dr.Jit's kernel cache on disk for both. Per case:
the two wall times and their ratio, the per-frame medians of the map's update and the render
(frames after the first), what the trial kept and the two frames it timed, and whether every
frame of the two runs is the same bit for bit (the chimney's box filter makes renders
repeatable; the trial changes only the time).

Writes ``docs/bench_table_trial.json`` and ``docs/bench_table_trial.png`` and prints a table.

Usage::

    python scripts/bench_table_trial.py [--cases 128,8,16 256,16,16 960,16,10] [--quick]
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import harness

SCENE = harness.SCENES / "chimney.xml"
SIM = harness.SCENES / "chimney.toml"
DT = 1.0 / 24.0


def _case(text: str):
    try:
        res, spp, frames = (int(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"--cases: {text!r} is not RES,SPP,FRAMES") from None
    return res, spp, frames


def run(out: Path, res: int, spp: int, frames: int, tables: str, variant: str) -> dict:
    """One animation; its wall time, per-frame medians and trial."""
    from pm_medium.tools.animate import animate

    t0 = time.perf_counter()
    r = animate(
        SCENE,
        out,
        frames,
        DT,
        defines={"res": res},
        variant=variant,
        spp=spp,
        sim=SIM,
        workers=0,
        tables=tables,
        progress=False,
        preview=False,
    )
    wall = time.perf_counter() - t0
    later = [t for f, t in sorted(r.timings.items()) if f > 0]
    return {
        "wall": wall,
        "update": statistics.median(t["update"] for t in later),
        "render": statistics.median(t["render"] for t in later),
        "trials": r.table_trials,
    }


def same_frames(a: Path, b: Path, frames: int) -> bool:
    from pm_medium.tools.exr import read_exr

    return all(
        np.array_equal(read_exr(a / f"frame_{f:05d}.exr")[0], read_exr(b / f"frame_{f:05d}.exr")[0])
        for f in range(frames)
    )


def chart(rows, info, path: Path) -> None:
    plt = harness.pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 3.8))
    labels = [f"{r['res']}^2, {r['spp']} spp\n{r['frames']} frames" for r in rows]
    x = harness.grouped_bars(
        ax,
        [
            ("--tables scene", [r["scene"]["wall"] for r in rows], "tab:gray"),
            ("--tables auto", [r["auto"]["wall"] for r in rows], "tab:blue"),
        ],
        0.38,
        fmt="{:.1f}",
    )
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("wall time of the run, s")
    ax.legend(fontsize=8)
    ax.set_title("chimney, pm-animate in this process", fontsize=9)
    x = harness.grouped_bars(
        bx,
        [
            ("with tables", [r["trial"]["with"] if r["trial"] else None for r in rows], "tab:green"),
            ("without", [r["trial"]["without"] if r["trial"] else None for r in rows], "tab:orange"),
        ],
        0.38,
        fmt="{:.2f}",
    )
    bx.set_xticks(x, [f"{lab}\nkept {r['trial']['kept'] if r['trial'] else '-'}" for lab, r in zip(labels, rows)])
    bx.tick_params(axis="x", labelsize=8)
    bx.set_ylabel("the trial's timed frames, s")
    bx.set_title("update + render of the frames the trial compared", fontsize=9)
    fig.suptitle(harness.describe(info, chart=True), fontsize=9)
    fig.tight_layout()
    harness.save_figure(fig, path, 110)


def main(argv=None):
    ap = harness.arg_parser(__doc__)
    ap.add_argument("--cases", nargs="+", type=_case, default=None, help="RES,SPP,FRAMES (default 128,8,16 ...)")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 32x32 and 64x64 at 2 spp, 8 frames")
    args = ap.parse_args(argv)
    cases = args.cases or ([(32, 2, 8), (64, 2, 8)] if args.quick else [(128, 8, 16), (256, 16, 16), (960, 16, 10)])
    harness.setup(args.variant)
    info = harness.machine_info(args.variant)
    print(harness.describe(info), flush=True)
    t_run = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="bench_table_trial-"))
    rows = []
    try:
        run(tmp / "warm", 32, 1, 8, "auto", args.variant)  # both ways' kernels, compiled once
        for i, (res, spp, frames) in enumerate(cases):
            order = ("scene", "auto") if i % 2 == 0 else ("auto", "scene")
            got = {mode: run(tmp / f"{i}_{mode}", res, spp, frames, mode, args.variant) for mode in order}
            trial = got["auto"]["trials"][0] if got["auto"]["trials"] else None
            row = {
                "res": res,
                "spp": spp,
                "frames": frames,
                "order": list(order),
                "scene": got["scene"],
                "auto": got["auto"],
                "trial": trial,
                "ratio": got["auto"]["wall"] / got["scene"]["wall"],
                "same_frames": same_frames(tmp / f"{i}_scene", tmp / f"{i}_auto", frames),
            }
            rows.append(row)
            print(
                f"  {res}x{res}, {spp} spp, {frames} frames: scene {got['scene']['wall']:.2f} s, "
                f"auto {got['auto']['wall']:.2f} s ({row['ratio']:.2f}x); kept {trial['kept'] if trial else '-'}; "
                f"frames the same: {row['same_frames']}",
                flush=True,
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    cols = [
        ("frame", -18),
        ("scene s", 8),
        ("auto s", 8),
        ("auto/scene", 11),
        ("update s/f", 12),
        ("render s/f", 12),
        ("kept", 8),
        ("with s", 7),
        ("without s", 10),
        ("same", 5),
    ]
    table = []
    for r in rows:
        t = r["trial"]
        table.append(
            [
                f"{r['res']}^2 {r['spp']}spp x{r['frames']}",
                f"{r['scene']['wall']:.2f}",
                f"{r['auto']['wall']:.2f}",
                f"{r['ratio']:.2f}x",
                f"{r['scene']['update']:.3f}/{r['auto']['update']:.3f}",
                f"{r['scene']['render']:.2f}/{r['auto']['render']:.2f}",
                t["kept"] if t else "-",
                f"{t['with']:.3f}" if t else "-",
                f"{t['without']:.3f}" if t else "-",
                "yes" if r["same_frames"] else "NO",
            ]
        )
    print()
    print(harness.table(cols, table))
    print("(update and render: per-frame medians after the first frame, scene / auto)")
    runtime = time.perf_counter() - t_run
    out_json, out_png = args.out / "bench_table_trial.json", args.out / "bench_table_trial.png"
    harness.write_json(
        out_json,
        {
            "benchmark": "bench_table_trial",
            "command": harness.command_line(argv),
            "quick": args.quick,
            "machine": info,
            "cases": rows,
            "runtime_seconds": runtime,
        },
    )
    chart(rows, info, out_png)
    harness.finish(runtime, [out_json, out_png])
    if not all(r["same_frames"] for r in rows):
        raise SystemExit("bench_table_trial: frames differ between --tables auto and --tables scene")


if __name__ == "__main__":
    main()
