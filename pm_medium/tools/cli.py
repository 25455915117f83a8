"""``pm-render``: render a Mitsuba scene that uses pm_medium's plugins, like ``mitsuba`` does.

    pm-render SCENE.xml [-o OUT.exr] [-m VARIANT] [-D key=value ...] [--spp N] [--seed S]

Writes OpenEXR (linear, the film's channels) and a tone-mapped sRGB PNG beside it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def default_variant() -> str:
    """cuda_ad_rgb where a CUDA device is usable, else llvm_ad_rgb."""
    try:
        import drjit as dr
        if dr.has_backend(dr.JitBackend.CUDA):
            return "cuda_ad_rgb"
    except Exception:  # noqa: BLE001 -- no CUDA driver at all
        pass
    return "llvm_ad_rgb"


def parse_defines(items) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"pm-render: -D expects key=value, got {item!r}")
        out[key] = value
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pm-render", description=__doc__.split("\n")[1])
    ap.add_argument("scene", type=Path, help="Mitsuba scene file (.xml)")
    ap.add_argument("-o", "--output", type=Path, help="output .exr (default: SCENE.exr)")
    ap.add_argument("-m", "--variant", default=None, help="Mitsuba variant (default: "
                    "cuda_ad_rgb with a GPU, else llvm_ad_rgb)")
    ap.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE",
                    help="scene parameter, as in mitsuba's -D (repeatable)")
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel (overrides the scene)")
    ap.add_argument("--seed", type=int, default=0, help="sampler seed")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    args = ap.parse_args(argv)

    import mitsuba as mi
    variant = args.variant or default_variant()
    try:
        mi.set_variant(variant)
    except Exception as e:  # noqa: BLE001
        print(f"pm-render: cannot use variant {variant!r}: {e}", file=sys.stderr)
        return 2
    import numpy as np

    import pm_medium
    try:
        pm_medium.register()
    except RuntimeError as e:
        print(str(e), file=sys.stderr)
        return 2
    if not args.quiet:
        mi.set_log_level(mi.LogLevel.Info)  # Mitsuba's own progress bar
    if not args.scene.is_file():
        print(f"pm-render: scene file not found: {args.scene}", file=sys.stderr)
        return 2
    try:
        t0 = time.perf_counter()
        scene = mi.load_file(str(args.scene), **parse_defines(args.defines))
        t_load = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 -- Mitsuba raises RuntimeError with the parser's text
        print(f"pm-render: failed to load {args.scene}:\n{e}", file=sys.stderr)
        return 1
    if args.spp is not None and args.spp < 1:
        print(f"pm-render: --spp must be >= 1, got {args.spp}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    img = mi.render(scene, spp=args.spp or 0, seed=args.seed)
    arr = np.asarray(img)
    t_render = time.perf_counter() - t0
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:  # never hand a user NaN pixels silently
        print(f"pm-render: error: {bad} non-finite pixel values in the render", file=sys.stderr)
        return 3
    out = args.output or args.scene.with_suffix(".exr")
    out.parent.mkdir(parents=True, exist_ok=True)
    bmp = mi.Bitmap(img)
    bmp.write(str(out))
    png = out.with_suffix(".png")
    bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True).write(str(png))
    print(f"pm-render: {args.scene.name}: loaded in {t_load:.2f} s, rendered in {t_render:.2f} s "
          f"({mi.variant()}); wrote {out} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
