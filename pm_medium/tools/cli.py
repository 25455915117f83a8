"""``pm-render``: render a Mitsuba scene that uses pm_medium's plugins, like ``mitsuba`` does.

    pm-render SCENE.xml [-o OUT.exr] [-m VARIANT] [-D key=value ...] [--spp N] [--seed S]
              [--passes N|auto] [-q]

Writes OpenEXR (linear float32, the film's channels under the film's names, the render settings
in the header: see ``render_attributes``) and a tone-mapped sRGB PNG beside it.

Progress: a JIT render is one kernel and prints nothing while it runs, so the samples are
rendered in passes (``pm_medium.tools.render.render_passes``: independent seeds, averaged into
one estimate, the same in expectation as one render) under a tqdm bar with an ETA. The default,
``--passes auto``, keeps a render of about a second as one pass and splits a longer one into
passes of about 3 s (timed on a small first pass); ``--passes N`` gives exactly N passes and the
same image on every run (``--passes 1`` is one ``mi.render``).
"""

from __future__ import annotations

import argparse
import functools
import numbers
import os
import re
import sys
import time
import warnings
from pathlib import Path

from .exr import write_exr
from .render import film_output, film_problem, nonfinite_hint, render_passes

__all__ = [
    "default_variant",
    "film_output",
    "main",
    "parse_defines",
    "parse_passes",
    "preview",
    "render_attributes",
]


def default_variant() -> str:
    """cuda_ad_rgb where a CUDA device is usable, else llvm_ad_rgb."""
    try:
        import drjit as dr

        cuda = dr.has_backend(dr.JitBackend.CUDA)
    except Exception:  # noqa: BLE001 -- no CUDA driver at all
        cuda = False
    return "cuda_ad_rgb" if cuda else "llvm_ad_rgb"


def description(doc: str) -> str:
    """The first paragraph of a module docstring as plain text for ``--help`` (no reST literals)."""
    return " ".join(doc.split("\n\n")[0].replace("``", "").split())


def parse_defines(items, prog: str = "pm-render") -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"{prog}: -D expects key=value, got {item!r}")
        out[key] = value
    return out


def load_error(e: BaseException) -> str:
    """The text of a scene-loading error without the Python traceback Mitsuba's parser embeds
    when a Python plugin raised: its location line(s), then the exception itself."""
    text = str(e)
    if "Traceback (most recent call last):" not in text:
        return text
    head, tail = text.split("Traceback (most recent call last):", 1)
    lines = tail.strip().splitlines()
    # The exception starts at the last unindented "SomeError: ..." line; its message may go on.
    starts = [i for i, ln in enumerate(lines) if re.match(r"[A-Za-z_][\w.]*(Error|Exception)\b", ln)]
    return (head.rstrip() + "\n" + "\n".join(lines[starts[-1] :] if starts else lines)).strip()


def render_error(e: BaseException) -> str:
    """The error under a failed render: Dr.Jit wraps an exception raised while a Python
    integrator traces (its checks of the scene) in ones that say only "see above"."""
    while e.__cause__ is not None:
        e = e.__cause__
    return f"{type(e).__name__}: {e}"


def plain_warnings(prog: str):
    """Decorator for a command's ``main``: while it runs, a warning prints as one line,
    ``PROG: warning: message``, instead of Python's file, line number and source line of the
    pm_medium code that raised it, which tell a user nothing. Restored afterwards (tests call
    ``main`` in their own process); ``warnings.catch_warnings(record=True)`` inside still
    records."""

    def wrap(main):
        @functools.wraps(main)
        def run(*args, **kwargs):
            old = warnings.showwarning

            def show(message, category, filename, lineno, file=None, line=None):
                print(f"{prog}: warning: {message}", file=file or sys.stderr)

            warnings.showwarning = show
            try:
                return main(*args, **kwargs)
            finally:
                warnings.showwarning = old

        return run

    return wrap


def nonempty(text: str) -> str:
    """An ``-o`` path as given (argparse type): an empty one (``-o ""``, ``-o "$UNSET"``) is
    refused, not taken as the working directory."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is an empty path")
    return text


def path_arg(text: str) -> Path:
    """``nonempty``, as a Path."""
    return Path(nonempty(text))


def render_output(scene: Path, output: str | None) -> Path:
    """pm-render's .exr for ``-o output``: ``output`` with its extension made .exr, as Mitsuba
    does; in ``output`` as SCENE.exr when it is a folder (one that exists, or a path ending in a
    separator, ``.`` and ``..`` included: Mitsuba would write ``folder.exr`` beside it). Without
    ``-o``, SCENE.exr beside the scene."""
    if output is None:
        return scene.with_suffix(".exr")
    path = Path(output)
    if output.endswith(("/", os.sep)) or path.name in ("", ".", "..") or path.is_dir():
        return path / scene.with_suffix(".exr").name
    return path.with_suffix(".exr")


def output_problem(out: Path) -> str | None:
    """Why ``out`` (an .exr) cannot take a render, or None; makes its folder."""
    if out.is_dir():
        return "is a folder"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return f"cannot make its folder {out.parent}: {e.strerror or e}"
    return None


def folder_problem(folder: Path) -> str | None:
    """Why the output folder ``folder`` (``-o``) cannot be made, or None; makes it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return f"-o {folder}: cannot make the folder ({e.strerror or e})"
    return None


def os_error_text(e: OSError) -> str:
    """An OSError met while writing (a full disk) as one line: its file, if it names one, and why."""
    return f"{e.filename}: {e.strerror or e}" if e.filename else str(e.strerror or e)


def parse_passes(text: str):
    """``--passes``: a positive integer, or ``auto`` (returned as None)."""
    if text == "auto":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expects a positive integer or 'auto', got {text!r}")
    return n


SEED_MAX = 2**31 - 1  # Mitsuba's seeds are 32-bit unsigned, the EXR header's ints signed


def seed_problem(seed, count: int = 1, name: str = "--seed"):
    """None, or why the renders' seeds ``seed`` .. ``seed + count - 1`` cannot all be used: each
    must be an integer in [0, ``SEED_MAX``] (Mitsuba refuses negative seeds with a bare
    TypeError, and a frame's header could not hold one above)."""
    top = SEED_MAX - (int(count) - 1)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed <= top:
        more = f" (its {count} renders take {name} + 0 to + {count - 1})" if count > 1 else ""
        return f"{name} must be an integer in [0, {top}]{more}, got {seed!r}"
    return None


def render_attributes(scene_file, variant, spp, seed, integrator, defines, seconds, pass_spp=None) -> dict:
    """The EXR header attributes of a render: how to make it again.

    scene (absolute path), variant, spp (samples per pixel used), seed, integrator (its
    ``to_string`` on one line), defines (the -D values, space separated, may be empty),
    pm_medium_version, mitsuba_version, render_seconds (float32 in the file); with ``pass_spp``
    (each pass's samples per pixel, from ``render_passes``) also passes (their count) and
    pass_spp (comma separated: ``--passes`` with that count remakes an equal split exactly).
    """
    import mitsuba as mi

    import pm_medium

    attrs = {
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
    if pass_spp is not None:
        attrs["passes"] = len(pass_spp)
        attrs["pass_spp"] = ",".join(str(int(n)) for n in pass_spp)
    return attrs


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
            return mi.Bitmap(sel, pixel_format=fmt).convert(pf.RGB, mi.Struct.Type.UInt8, srgb_gamma=True)
    return None


def add_variant_defines(ap, defines_help="scene parameter, as in mitsuba's -D (repeatable)"):
    """The flags every pm-* command shares with Mitsuba's own ``mitsuba``: ``-m`` and ``-D``."""
    ap.add_argument(
        "-m", "--variant", default=None, help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb)"
    )
    ap.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE", help=defines_help)


def use_variant(variant, error=RuntimeError) -> str:
    """Select ``variant`` (None: ``default_variant()``) and register the plugins for it.

    Returns the variant; a variant Mitsuba does not have, or an environment the plugins cannot
    run in (no vectorised variant, an old libLLVM), raises ``error`` with the reason."""
    import mitsuba as mi

    variant = variant or default_variant()
    try:
        mi.set_variant(variant)
    except Exception as e:  # noqa: BLE001 -- Mitsuba raises several types for unknown variants
        hint = ""
        if variant.startswith("cuda_") and default_variant() != "cuda_ad_rgb":
            hint = f" (no usable CUDA device or driver here: use {variant.replace('cuda_', 'llvm_', 1)}, the CPU)"
        raise error(f"cannot use variant {variant!r}{hint}: {e}") from None
    import pm_medium

    try:
        pm_medium.register()
    except RuntimeError as e:
        raise error(str(e)) from None
    return variant


@plain_warnings("pm-render")
def main(argv=None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C: a line, not a traceback
        print("\npm-render: interrupted", file=sys.stderr)
        return 130


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pm-render", description=description(__doc__))
    ap.add_argument("scene", type=Path, help="Mitsuba scene file (.xml)")
    ap.add_argument(
        "-o",
        "--output",
        type=nonempty,
        help="output .exr, the extension made .exr as Mitsuba does, or a folder (an existing one, or ending in /) "
        "to write SCENE.exr in (default: SCENE.exr beside the scene)",
    )
    add_variant_defines(ap)
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel (overrides the scene)")
    ap.add_argument("--seed", type=int, default=0, help="sampler seed")
    ap.add_argument(
        "--passes",
        type=parse_passes,
        default=None,
        metavar="N|auto",
        help="render the samples in N passes under a progress bar (default auto: "
        "one pass for about a second of work, else passes of about 3 s)",
    )
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    args = ap.parse_args(argv)

    problem = seed_problem(args.seed)
    if problem:
        print(f"pm-render: {problem}", file=sys.stderr)
        return 2
    # As Mitsuba's hdrfilm does: the file takes the format's extension (-o a.png writes a.exr,
    # and the PNG preview beside it).
    out = render_output(args.scene, args.output)
    problem = output_problem(out)
    if problem:  # before loading and rendering, not after
        print(f"pm-render: -o {out}: {problem}", file=sys.stderr)
        return 2

    import mitsuba as mi

    try:
        use_variant(args.variant)
    except RuntimeError as e:
        print(f"pm-render: {e}", file=sys.stderr)
        return 2
    import numpy as np

    if not args.scene.is_file():
        print(f"pm-render: scene file not found: {args.scene}", file=sys.stderr)
        return 2
    try:
        t0 = time.perf_counter()
        defines = parse_defines(args.defines)
        scene = mi.load_file(str(args.scene), **defines)
        t_load = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 -- Mitsuba raises RuntimeError with the parser's text
        print(f"pm-render: failed to load {args.scene}:\n{load_error(e)}", file=sys.stderr)
        return 1
    if args.spp is not None and args.spp < 1:
        print(f"pm-render: --spp must be >= 1, got {args.spp}", file=sys.stderr)
        return 2
    size = [int(v) for v in scene.sensors()[0].film().size()]
    problem = film_problem(*size)
    if problem:  # before Mitsuba allocates it
        print(f"pm-render: {args.scene}: {problem}", file=sys.stderr)
        return 2
    spp = args.spp or scene.sensors()[0].sampler().sample_count()
    if args.passes is not None and args.passes > spp:
        print(
            f"pm-render: --passes {args.passes} is more than the {spp} samples per pixel "
            "(each pass renders at least one)",
            file=sys.stderr,
        )
        return 2
    try:
        r = render_passes(scene, spp, passes=args.passes, seed=args.seed, progress=not args.quiet, desc=args.scene.name)
    except KeyboardInterrupt:
        print(f"\npm-render: interrupted; nothing written to {out}", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError) as e:  # an integrator's check of the scene, or Mitsuba's
        print(f"pm-render: {args.scene}: render failed:\n{render_error(e)}", file=sys.stderr)
        return 1
    pixels, names, t_render = r.pixels, r.channels, r.seconds
    bad = int(np.count_nonzero(~np.isfinite(pixels)))
    if bad:  # never hand a user NaN pixels silently
        print(f"pm-render: error: {bad} non-finite pixel values in the render{nonfinite_hint(scene)}", file=sys.stderr)
        return 3
    png = out.with_suffix(".png")
    try:
        write_exr(
            out,
            pixels,
            names,
            render_attributes(
                args.scene, mi.variant(), spp, args.seed, scene.integrator(), defines, t_render, r.pass_spp
            ),
        )
        bmp = preview(pixels, names)
        if bmp is None:
            print(f"pm-render: no PNG preview: the film has no colour channels ({', '.join(names)})", file=sys.stderr)
            wrote = f"{out}"
        else:
            bmp.write(str(png))
            wrote = f"{out} and {png}"
    except OSError as e:
        print(f"pm-render: cannot write {out}: {e.strerror or e}", file=sys.stderr)
        return 1
    npass = f" in {r.passes} passes" if r.passes > 1 else ""
    print(
        f"pm-render: {args.scene.name}: loaded in {t_load:.2f} s, rendered {spp} spp{npass} "
        f"in {t_render:.2f} s ({mi.variant()}); wrote {wrote}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
