"""``pm-voxelize``: a particle map voxelised into Mitsuba's ``gridvolume`` (.vol) and its XML.

    pm-voxelize PARTICLES_OR_SCENE [--resolution 128 | X,Y,Z] [-o OUT.vol] [--xml OUT.xml]
                [-m VARIANT] [-D key=value ...] [--id gas] [--no-shape] [-q]

A scene file (``.xml``) with one ``particlemap`` medium: writes OUT.vol and OUT.xml, the whole
scene with that medium replaced by a ``heterogeneous`` medium over the grid, with the same scale,
albedo, phase function and box (``voxelize_scene``); ``-D`` are the scene's parameters, as for
``mitsuba`` and ``pm-render``, and become the written scene's defaults.

A particle file (``.npy .npz .ply .csv``): the particles become a ``particlemap`` medium with the
parameters given as ``-D`` (``neighbors``, ``k2``, ``w1``, ``scale``, ``albedo`` as one value or
r,g,b, ``g`` for a Henyey-Greenstein phase function (isotropic without), and the plugin's other
parameters); writes OUT.vol and OUT.xml, a ``<scene>`` holding the ``heterogeneous`` medium (id
``--id``) and a null cube over its box with the medium inside (``--no-shape``: the medium alone),
to ``<include filename="OUT.xml"/>`` in a scene (Mitsuba resolves the .vol's name against the
including scene's folder: keep them side by side).

Default OUT: the input's name with ``_grid<resolution>`` in the input's folder. Prints the grid's
size, the time taken and the memory of both representations.
"""

from __future__ import annotations

import argparse
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from .cli import add_variant_defines, load_error, output_problem, parse_defines, path_arg, plain_warnings, use_variant

PROG = "pm-voxelize"
#: -D parameters for a particle file, and how each is read; the rest of the particlemap plugin's.
_PARTICLE_PARAMS = {
    "neighbors": int,
    "k2": float,
    "w1": float,
    "scale": float,
    "albedo": "albedo",
    "g": float,
    "majorant_resolution": int,
    "candidates": int,
    "lookup": str,
}


class _Fail(Exception):
    def __init__(self, msg, code=2):
        super().__init__(msg)
        self.code = code


def parse_resolution(text: str):
    """``--resolution``: N (cells along the longest axis) or X,Y,Z."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expects N or X,Y,Z (positive integers), got {text!r}") from None
    if len(vals) not in (1, 3) or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"expects N or X,Y,Z (positive integers), got {text!r}")
    return vals[0] if len(vals) == 1 else tuple(vals)


def _particle_medium(path: Path, defines: dict):
    """The particlemap medium of ``path`` with -D parameters; (medium, phase element or None)."""
    import pm_medium

    d = {"type": "particlemap", "filename": str(path.resolve())}
    phase = None
    for k, v in defines.items():
        kind = _PARTICLE_PARAMS.get(k)
        if kind is None:
            raise _Fail(
                f"-D {k}={v}: {k!r} is not a parameter for a particle file (accepted: {', '.join(_PARTICLE_PARAMS)})"
            )
        try:
            if kind == "albedo":
                vals = [float(x) for x in v.split(",")]
                if len(vals) not in (1, 3):
                    raise ValueError
                val = vals[0] if len(vals) == 1 else {"type": "rgb", "value": vals}
            else:
                val = kind(v)
        except ValueError:
            what = {int: "an integer", float: "a number", "albedo": "a number or r,g,b"}[kind]
            raise _Fail(f"-D {k}={v}: {k} must be {what}") from None
        if k == "g":
            if not -1.0 < val < 1.0:
                raise _Fail(f"-D g={v}: the Henyey-Greenstein g must lie in (-1, 1)")
            d["phase"] = {"type": "hg", "g": val}
            phase = ET.Element("phase", type="hg")
            ET.SubElement(phase, "float", name="g", value=repr(val))
        else:
            d[k] = val
    try:
        medium = pm_medium.load_dict(d)
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        raise _Fail(f"{path}: {plugin_message(e)}") from None
    return medium, phase


def plugin_message(e: Exception) -> str:
    """The message of an error a Python plugin raised inside Mitsuba's loader: Mitsuba wraps it
    in a RuntimeError holding the whole traceback; its last line is the plugin's own message."""
    text = str(e).strip()
    if "Traceback (most recent call last)" not in text:
        return text
    last = text.splitlines()[-1].strip()
    name, sep, msg = last.partition(": ")
    return msg if sep and name.endswith(("Error", "Exception")) else last


@plain_warnings(PROG)
def main(argv=None) -> int:
    try:
        return _main(argv)
    except _Fail as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:  # Ctrl-C: a line, not a traceback
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Voxelise a particle map into Mitsuba's gridvolume (.vol) with the XML of a heterogeneous medium.",
    )
    ap.add_argument("input", type=Path, help="particle file (.npy .npz .ply .csv) or scene (.xml)")
    ap.add_argument(
        "--resolution",
        type=parse_resolution,
        default=128,
        metavar="N|X,Y,Z",
        help="cells along the box's longest axis (others in proportion), or X,Y,Z (default 128)",
    )
    ap.add_argument(
        "-o",
        "--output",
        type=path_arg,
        default=None,
        metavar="OUT.vol",
        help="grid file (default: INPUT_grid<res>.vol beside the input)",
    )
    ap.add_argument("--xml", type=Path, default=None, help="XML file (default: the grid file's name with .xml)")
    add_variant_defines(ap, "scene parameter (a scene) or particlemap parameter (a particle file); repeatable")
    ap.add_argument("--id", default="gas", help="medium id in the XML of a particle file")
    ap.add_argument(
        "--no-shape", action="store_true", help="particle file: write the medium alone, without the null cube"
    )
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    defines = parse_defines(args.defines, PROG)

    src = args.input
    if not src.is_file():
        raise _Fail(f"file not found: {src}")
    is_scene = src.suffix.lower() == ".xml"
    res = args.resolution
    tag = res if isinstance(res, int) else "x".join(map(str, res))
    vol = args.output or src.with_name(f"{src.stem}_grid{tag}.vol")
    if vol.suffix.lower() != ".vol":
        raise _Fail(f"-o {vol}: the grid file must end in .vol (Mitsuba's gridvolume format)")
    if not args.id or any(c.isspace() for c in args.id):  # (the XML would not load)
        raise _Fail(f"--id {args.id!r}: a medium id must be a non-empty name without spaces")
    xml = args.xml or vol.with_suffix(".xml")
    if xml.resolve() == src.resolve():
        raise _Fail(f"--xml {xml} would overwrite the input: choose another -o or --xml")
    for f in (vol, xml):  # before the work, not after it
        problem = output_problem(f)
        if problem:
            raise _Fail(f"{f}: {problem}")

    use_variant(args.variant, _Fail)

    progress = False if args.quiet else None
    t0 = time.perf_counter()
    new_vol = not vol.exists()
    try:
        return _voxelise(args, src, is_scene, res, vol, xml, defines, progress, t0)
    except OSError as e:  # a full disk, a folder that takes no files: named, and no half result left
        if new_vol:
            vol.unlink(missing_ok=True)  # (a grid this run wrote, whose XML it could not write)
        raise _Fail(f"cannot write {e.filename or vol}: {e.strerror or e}", code=1) from None


def _voxelise(args, src, is_scene, res, vol, xml, defines, progress, t0) -> int:
    import mitsuba as mi

    from .voxelise import voxelize, voxelize_scene, write_medium_xml

    if is_scene:
        try:
            scene = mi.load_file(str(src), **defines)
        except Exception as e:  # noqa: BLE001 -- the parser's or a plugin's message
            raise _Fail(f"failed to load {src}:\n{load_error(e)}", code=1) from None
        t_load = time.perf_counter() - t0
        try:
            vox = voxelize_scene(src, xml, res, vol_path=vol, defines=defines, scene=scene, progress=progress)
        except ValueError as e:
            raise _Fail(str(e)) from None
        what = "scene with the particlemap medium replaced"
    else:
        medium, phase = _particle_medium(src, defines)
        t_load = time.perf_counter() - t0
        if not medium.n_particles:
            raise _Fail(f"{src}: contains zero particles: an empty gas has nothing to voxelise")
        try:
            vox = voxelize(medium, res, progress=progress)
        except ValueError as e:
            raise _Fail(f"--resolution: {e}") from None
        vol.parent.mkdir(parents=True, exist_ok=True)
        vox.write(vol)
        write_medium_xml(xml, vol, vox, phase=phase, medium_id=args.id, shape=not args.no_shape)
        what = "heterogeneous medium" + ("" if args.no_shape else " in a null cube")
    print(
        f"{PROG}: {src.name}: loaded in {t_load:.2f} s (particle map built); voxelised "
        f"{vox.summary()}; wrote {vol} and {xml} ({what})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
