"""Render the paper's three figures as Mitsuba scenes, and the README gallery images under docs/.

    scripts/dev.sh bench render_figures [--res 400] [--spp 16] [--out docs]

Every panel is a scene file from scenes/ (the one source of truth for cameras, lights and media):

- Figure 1 (spiral): ``scenes/spiral.xml`` with its particles voxelised into Mitsuba's
  heterogeneous + gridvolume at a coarse 32^3 (the "texture based approach"; the rewritten scene
  and its .vol are written by ``pm_medium.tools.voxelise.write_grid_scene`` next to the EXRs),
  the particlemap medium itself, both under Mitsuba's volpath limited to single scattering, and
  the paper's lowalbedo integrator.
- Figure 2 (smoke trails): ``scenes/smoke_trails.xml``, lowalbedo at k2 = 100 and k2 = 30.
- Figure 3 ("EG 99", 8200 particles): ``scenes/eg99.xml``, lowalbedo.
Each panel is written as EXR to --exr-dir (not committed) and the figures as PNG strips to --out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import harness
from harness import ROOT, SCENES


def render(scene_file: Path, defines: dict, spp: int, integrator=None):
    """Render ``scene_file`` with ``defines``; returns (linear RGB numpy, render seconds)."""
    import mitsuba as mi

    scene = mi.load_file(str(scene_file), **{k: str(v) for k, v in defines.items()})
    secs, arr, _ = harness.render(scene, spp, integrator=integrator)
    if not np.isfinite(arr).all():
        raise RuntimeError(f"{scene_file.name}: non-finite pixels")
    return arr, secs


def render_grid(scene_file: Path, grid_res: int, out_xml: Path, defines: dict, spp: int, integrator):
    """``scene_file`` with its particlemap voxelised at ``grid_res`` (written to ``out_xml``), rendered."""
    from pm_medium.tools.voxelise import write_grid_scene

    write_grid_scene(scene_file, out_xml, grid_res, defines=defines)
    return render(out_xml, defines, spp, integrator)


def to_png(arr: np.ndarray) -> np.ndarray:
    """sRGB 8-bit of linear RGB (clipped), as Mitsuba's Bitmap does for PNG."""
    return (harness.srgb(arr) * 255 + 0.5).astype(np.uint8)


def strip(panels, captions, path: Path, title: str):
    """Side-by-side panels with captions, saved with matplotlib."""
    plt = harness.pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.6), dpi=110)
    axes = np.atleast_1d(axes)
    for ax, img, cap in zip(axes, panels, captions):
        ax.imshow(to_png(img))
        ax.set_title(cap, fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    harness.save_figure(fig, path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=int, default=400)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--exr-dir", type=Path, default=ROOT / "out" / "figures")
    ap.add_argument("-m", "--variant", default="llvm_ad_rgb")
    args = ap.parse_args(argv)
    import mitsuba as mi
    from tqdm import tqdm

    harness.setup(args.variant)
    args.out.mkdir(parents=True, exist_ok=True)
    args.exr_dir.mkdir(parents=True, exist_ok=True)
    single = mi.load_dict({"type": "volpath", "max_depth": 2})
    base = {"res": args.res}
    spiral = SCENES / "spiral.xml"
    jobs = {
        "spiral_grid32": lambda: render_grid(spiral, 32, args.exr_dir / "spiral_grid32.xml", base, args.spp, single),
        "spiral_volpath": lambda: render(spiral, base, args.spp, single),
        "spiral_lowalbedo": lambda: render(spiral, {**base, "integrator": "lowalbedo", "scale": 8}, args.spp),
        "smoke_k2_100": lambda: render(SCENES / "smoke_trails.xml", {**base, "k2": 100}, args.spp),
        "smoke_k2_30": lambda: render(SCENES / "smoke_trails.xml", {**base, "k2": 30}, args.spp),
        "eg99": lambda: render(SCENES / "eg99.xml", base, args.spp),
    }
    images, seconds = {}, {}
    for name, job in tqdm(jobs.items(), desc="figures"):
        images[name], seconds[name] = job()
        mi.Bitmap(images[name]).write(str(args.exr_dir / f"{name}.exr"))
    strip(
        [images["spiral_grid32"], images["spiral_volpath"], images["spiral_lowalbedo"]],
        [
            "gridvolume 32^3 (texture based), volpath 1-scatter",
            "particlemap, volpath 1-scatter",
            "particlemap, lowalbedo (the paper)",
        ],
        args.out / "fig1_spiral.png",
        "Figure 1: spiral-shaped gas, voxelised grid vs particle map (k2 = 30)",
    )
    strip(
        [images["smoke_k2_100"], images["smoke_k2_30"]],
        ["k2 = 100", "k2 = 30"],
        args.out / "fig2_smoke_trails.png",
        "Figure 2: trails of smoke, lowalbedo (100k particles)",
    )
    strip([images["eg99"]], ['"EG 99", 8200 particles'], args.out / "fig3_eg99.png", "Figure 3: lowalbedo")
    for name, s in seconds.items():
        print(f"{name:18s} {s:7.2f} s  ({args.res}x{args.res}, {args.spp} spp)")


if __name__ == "__main__":
    main()
