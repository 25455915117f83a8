"""The main job's demo: particle maps of the scene particle sets, then a render of the spiral.

    python -m pm_medium.tools.demo [FILES...] [-m VARIANT] [--no-render] [--spp N] [-o OUT]

With no files, every particle set in the repository's ``scenes/`` is described (count, bounds,
build time, memory), then ``scenes/spiral.xml`` is rendered to ``out/spiral.exr`` and ``.png``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

SCENES = Path(__file__).resolve().parents[2] / "scenes"


def describe(path: Path) -> str:
    """Load one particle file, build its map, and return a one-paragraph report."""
    import numpy as np

    from ..kdtree import ParticleMap
    from ..particles import load_particles

    t0 = time.perf_counter()
    pts = load_particles(path)
    t_load = time.perf_counter() - t0
    pm = ParticleMap(pts, source=str(path))
    lo, hi = np.asarray(pm.bbox.min), np.asarray(pm.bbox.max)
    spacing = pm.spacing()  # the median nearest-neighbour distance (lowalbedo's default radius)
    return (
        f"{path.name}: {pm.n} particles\n"
        f"  bounds     [{lo[0]:+.3f}, {lo[1]:+.3f}, {lo[2]:+.3f}] .. "
        f"[{hi[0]:+.3f}, {hi[1]:+.3f}, {hi[2]:+.3f}]\n"
        f"  load       {t_load * 1e3:.1f} ms\n"
        f"  build      {pm.build_seconds * 1e3:.1f} ms (kd-tree + upload)\n"
        f"  memory     {pm.nbytes / 2**20:.2f} MiB on the device ({pm.nbytes // pm.n} B/particle)\n"
        f"  spacing    {spacing:.4f} (median distance to the nearest other particle)"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pm-demo", description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="*", type=Path, help="particle files (.npy .npz .ply .csv)")
    ap.add_argument(
        "-m", "--variant", default=None, help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb)"
    )
    ap.add_argument("--no-render", action="store_true", help="only describe the particle maps")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel of the demo render")
    ap.add_argument(
        "-o", "--output", type=Path, default=Path("out/spiral.exr"), help="output .exr (default: out/spiral.exr)"
    )
    args = ap.parse_args(argv)
    from .cli import default_variant
    from .cli import main as render_main

    args.variant = args.variant or default_variant()
    import mitsuba as mi

    mi.set_variant(args.variant)
    from .._env import require_variant

    require_variant()
    files = args.files or sorted(SCENES.glob("*.npy"))
    if not files:
        print(f"no particle files given and none in {SCENES}", file=sys.stderr)
        return 2
    print(f"pm_medium demo, variant {mi.variant()}")
    for f in files:
        try:
            print(describe(f))
        except (ValueError, FileNotFoundError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    if args.no_render or args.files:
        return 0
    print(f"rendering {SCENES / 'spiral.xml'} ({args.spp} spp) ...", flush=True)
    return render_main([str(SCENES / "spiral.xml"), "-o", str(args.output), "-m", args.variant, "--spp", str(args.spp)])


if __name__ == "__main__":
    sys.exit(main())
