"""``pm-render``: render a Mitsuba scene that uses pm_medium's plugins, like ``mitsuba`` does.

    pm-render SCENE.xml [-o OUT.exr] [-m VARIANT] [-D key=value ...] [--spp N] [--seed S]

Writes OpenEXR (linear float32, the film's channels under the film's names, the render settings
in the header: see ``render_attributes``) and a tone-mapped sRGB PNG beside it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .exr import write_exr


def default_variant() -> str:
    """cuda_ad_rgb where a CUDA device is usable, else llvm_ad_rgb."""
    try:
        import drjit as dr
        cuda = dr.has_backend(dr.JitBackend.CUDA)
    except Exception:  # noqa: BLE001 -- no CUDA driver at all
        cuda = False
    return "cuda_ad_rgb" if cuda else "llvm_ad_rgb"


def parse_defines(items) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"pm-render: -D expects key=value, got {item!r}")
        out[key] = value
    return out


def film_output(scene, img):
    """The render ``img`` (tensor or array) as (H, W, C) float32 pixels, and their C channel names.

    The names are those of the film's developed ``Bitmap`` (R, G, B for an RGB film; Y; X, Y, Z;
    with ``A``; and for the ``moment`` integrator or AOVs the layer names, such as nested.X).
    Where the film holds more channels than the render returned (Mitsuba 3.9's ``aov``
    integrator returns its AOVs without the nested integrator's own copy of its colour), the
    pixels are the film's ``develop()``, all its channels, the ones Mitsuba's ``Film.write``
    saves.
    """
    import numpy as np

    def hwc(a):
        a = np.asarray(a, dtype=np.float32)
        return a[:, :, None] if a.ndim == 2 else a

    pixels = hwc(img)
    film = scene.sensors()[0].film()
    names = [field.name for field in film.bitmap().struct_()]
    if len(names) != pixels.shape[2]:
        pixels = hwc(film.develop())
    if len(names) != pixels.shape[2]:  # never pair pixels with the wrong names
        names = [f"ch{i}" for i in range(pixels.shape[2])]
    return pixels, names


def render_attributes(scene_file, variant, spp, seed, integrator, defines, seconds) -> dict:
    """The EXR header attributes of a render: how to make it again.

    scene (absolute path), variant, spp (samples per pixel used), seed, integrator (its
    ``to_string`` on one line), defines (the -D values, space separated, may be empty),
    pm_medium_version, mitsuba_version, render_seconds (float32 in the file).
    """
    import mitsuba as mi

    import pm_medium
    return {
        "scene": str(Path(scene_file).resolve()),
        "variant": variant,
        "spp": int(spp),
        "seed": int(seed),
        "integrator": " ".join(str(integrator).split()),
        "defines": " ".join(f"{k}={v}" for k, v in defines.items()),
        "pm_medium_version": pm_medium.__version__,
        "mitsuba_version": mi.__version__,
        "render_seconds": float(seconds),
    }


def preview(pixels, names):
    """A tone-mapped sRGB 8-bit ``mi.Bitmap`` of the colour channels, or None if there are none.

    Takes the film's top-level R, G, B (else X, Y, Z, else Y) channels.
    """
    import mitsuba as mi
    import numpy as np

    pf = mi.Bitmap.PixelFormat
    for fmt, want in ((pf.RGB, ["R", "G", "B"]), (pf.XYZ, ["X", "Y", "Z"]), (pf.Y, ["Y"])):
        if all(n in names for n in want):
            sel = np.ascontiguousarray(pixels[:, :, [names.index(n) for n in want]])
            return mi.Bitmap(sel, pixel_format=fmt).convert(pf.RGB, mi.Struct.Type.UInt8,
                                                            srgb_gamma=True)
    return None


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
        defines = parse_defines(args.defines)
        scene = mi.load_file(str(args.scene), **defines)
        t_load = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 -- Mitsuba raises RuntimeError with the parser's text
        print(f"pm-render: failed to load {args.scene}:\n{e}", file=sys.stderr)
        return 1
    if args.spp is not None and args.spp < 1:
        print(f"pm-render: --spp must be >= 1, got {args.spp}", file=sys.stderr)
        return 2
    spp = args.spp or scene.sensors()[0].sampler().sample_count()
    t0 = time.perf_counter()
    img = mi.render(scene, spp=args.spp or 0, seed=args.seed)
    arr = np.asarray(img)  # waits for the render's kernels: t_render includes them
    t_render = time.perf_counter() - t0
    pixels, names = film_output(scene, arr)
    bad = int(np.count_nonzero(~np.isfinite(pixels)))
    if bad:  # never hand a user NaN pixels silently
        print(f"pm-render: error: {bad} non-finite pixel values in the render", file=sys.stderr)
        return 3
    out = args.output or args.scene.with_suffix(".exr")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_exr(out, pixels, names, render_attributes(args.scene, mi.variant(), spp, args.seed,
                                                    scene.integrator(), defines, t_render))
    png = out.with_suffix(".png")
    bmp = preview(pixels, names)
    if bmp is None:
        print(f"pm-render: no PNG preview: the film has no colour channels ({', '.join(names)})",
              file=sys.stderr)
        wrote = f"{out}"
    else:
        bmp.write(str(png))
        wrote = f"{out} and {png}"
    print(f"pm-render: {args.scene.name}: loaded in {t_load:.2f} s, rendered in {t_render:.2f} s "
          f"({mi.variant()}); wrote {wrote}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
