"""Render the paper's three figures as Mitsuba scenes, and the README gallery images under docs/.

    scripts/dev.sh bench render_figures [--res 400] [--spp 16] [--out docs]

- Figure 1 (spiral): the same particles as Mitsuba's heterogeneous + gridvolume voxelised at a
  coarse 32^3 (the "texture based approach"), as the particlemap medium, both under Mitsuba's
  volpath limited to single scattering, and under the paper's lowalbedo integrator.
- Figure 2 (smoke trails): lowalbedo at k2 = 100 and k2 = 30.
- Figure 3 ("EG 99", 8200 particles): lowalbedo.
Each panel is written as EXR to --exr-dir (not committed) and the figures as PNG strips to --out.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


def render(scene_file: Path, defines: dict, spp: int, integrator=None):
    """Render ``scene_file`` with ``defines``; returns (linear RGB numpy, seconds)."""
    import mitsuba as mi

    scene = mi.load_file(str(scene_file), **{k: str(v) for k, v in defines.items()})
    t0 = time.perf_counter()
    img = mi.render(scene, spp=spp, integrator=integrator)
    arr = np.asarray(img)
    if not np.isfinite(arr).all():
        raise RuntimeError(f"{scene_file.name}: non-finite pixels")
    return arr, time.perf_counter() - t0


def voxelised_spiral_scene(res_grid: int, defines: dict):
    """The spiral scene with its particlemap replaced by a gridvolume voxelisation (dict scene)."""
    import mitsuba as mi

    from pm_medium.tools.voxelise import grid_medium_dict, voxelise

    scene = mi.load_file(str(SCENES / "spiral.xml"), **{k: str(v) for k, v in defines.items()})
    medium = next(s.interior_medium() for s in scene.shapes() if s.interior_medium() is not None)
    grid, bbox, _ = voxelise(medium.density, res_grid)
    albedo = [float(a) for a in np.asarray(medium.albedo).ravel()[:3]]
    gdict = grid_medium_dict(grid, bbox, float(medium.scale[0]), albedo,
                             phase={"type": "hg", "g": 0.3})
    return gdict


def to_png(arr: np.ndarray) -> np.ndarray:
    """sRGB 8-bit of linear RGB (clipped), as Mitsuba's Bitmap does for PNG."""
    a = np.clip(arr, 0.0, 1.0)
    a = np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055)
    return (a * 255 + 0.5).astype(np.uint8)


def strip(panels, captions, path: Path, title: str):
    """Side-by-side panels with captions, saved with matplotlib."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.6), dpi=110)
    axes = np.atleast_1d(axes)
    for ax, img, cap in zip(axes, panels, captions):
        ax.imshow(to_png(img))
        ax.set_title(cap, fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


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

    mi.set_variant(args.variant)
    import pm_medium
    pm_medium.register()
    args.out.mkdir(parents=True, exist_ok=True)
    args.exr_dir.mkdir(parents=True, exist_ok=True)
    single = mi.load_dict({"type": "volpath", "max_depth": 2})
    base = {"res": args.res}
    jobs = {
        "spiral_grid32": lambda: render_grid(base, args.spp, single),
        "spiral_volpath": lambda: render(SCENES / "spiral.xml", base, args.spp, single),
        "spiral_lowalbedo": lambda: render(SCENES / "spiral.xml", {**base, "integrator": "lowalbedo",
                                                                    "scale": 8}, args.spp),
        "smoke_k2_100": lambda: render(SCENES / "smoke_trails.xml", {**base, "k2": 100}, args.spp),
        "smoke_k2_30": lambda: render(SCENES / "smoke_trails.xml", {**base, "k2": 30}, args.spp),
        "eg99": lambda: render(SCENES / "eg99.xml", base, args.spp),
    }
    images, seconds = {}, {}
    for name, job in tqdm(jobs.items(), desc="figures"):
        images[name], seconds[name] = job()
        mi.Bitmap(images[name]).write(str(args.exr_dir / f"{name}.exr"))
    strip([images["spiral_grid32"], images["spiral_volpath"], images["spiral_lowalbedo"]],
          ["gridvolume 32^3 (texture based), volpath 1-scatter", "particlemap, volpath 1-scatter",
           "particlemap, lowalbedo (the paper)"], args.out / "fig1_spiral.png",
          "Figure 1: spiral-shaped gas, voxelised grid vs particle map (k2 = 30)")
    strip([images["smoke_k2_100"], images["smoke_k2_30"]], ["k2 = 100", "k2 = 30"],
          args.out / "fig2_smoke_trails.png", "Figure 2: trails of smoke, lowalbedo (100k particles)")
    strip([images["eg99"]], ['"EG 99", 8200 particles'], args.out / "fig3_eg99.png",
          "Figure 3: lowalbedo")
    for name, s in seconds.items():
        print(f"{name:18s} {s:7.2f} s  ({args.res}x{args.res}, {args.spp} spp)")


def render_grid(base, spp, integrator):
    import mitsuba as mi

    # XML scenes cannot swap a medium, so the grid version is the same scene written as a dict.
    gdict = voxelised_spiral_scene(32, base)
    sd = scene_to_dict(base["res"], gdict)
    t0 = time.perf_counter()
    arr = np.asarray(mi.render(mi.load_dict(sd), spp=spp, integrator=integrator))
    return arr, time.perf_counter() - t0


def scene_to_dict(res: int, medium_dict):
    """The spiral scene as a dict with ``medium_dict`` as the gas (mirrors scenes/spiral.xml)."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 38,
                   "to_world": T().look_at(origin=[0, 1.2, 5.2], target=[0, -0.1, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "gaussian"}}},
        "gas_box": {"type": "cube", "to_world": T().scale(1.3), "bsdf": {"type": "null"},
                    "interior": medium_dict},
        "floor": {"type": "rectangle", "to_world": T().translate([0, -1.31, 0]).scale(6).rotate([1, 0, 0], -90),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.45, 0.42, 0.38]}}},
        "light": {"type": "rectangle", "to_world": T().translate([-1.5, 3.5, 1.5]).scale(1.2).rotate([1, 0, 0], 90),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [30, 28, 26]}}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.25, 0.3, 0.4]}},
    }


if __name__ == "__main__":
    main()
