"""Loading and validating particle positions for particle-map media.

A particle set is an ``(N, 3)`` array of float32 world-space positions (scene units, y up), one row
per particle. :func:`load_particles` reads one from a file, chosen by extension (case-insensitive):

========  ==========================================================================
``.npy``  a single ``(N, 3)`` array
``.npz``  an archive holding an ``(N, 3)`` array named ``positions``
``.ply``  a ``vertex`` element with scalar ``x``, ``y``, ``z`` properties (ascii or binary)
``.csv``  comma-separated ``x,y,z`` rows, optionally preceded by one header line
========  ==========================================================================

:func:`validate_positions` applies the same checks to an in-memory array. Bad input is never
repaired: no row is dropped and no value is clamped. Every problem raises ``ValueError`` (or
``FileNotFoundError`` for a missing file) with a message that names the source and says exactly
what is wrong, because a silently damaged particle map only shows up later as a wrong image.
"""

from __future__ import annotations

import errno
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

__all__ = ["SUPPORTED_EXTENSIONS", "column_bounds", "load_particles", "validate_positions"]

SUPPORTED_EXTENSIONS = (".csv", ".npy", ".npz", ".ply")

# Errors numpy / plyfile raise for unreadable or corrupt files; re-raised as ValueError naming the file.
_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, UnicodeDecodeError, zlib.error)


def _fmt_row(row: np.ndarray) -> str:
    # str() of a numpy scalar prints its shortest round-trip form ('0.1', 'nan', 'inf').
    return "(" + ", ".join(str(v) for v in row) + ")"


def _sum_is_finite(a: np.ndarray) -> bool:
    """True when ``a`` holds no NaN or Inf: one float64 sum (they propagate), no temporary per
    value; it cannot overflow from float32 data. Only when it is False need rows be scanned."""
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf: NaN, as wanted
        return bool(np.isfinite(a.sum(dtype=np.float64)))


def column_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): (3,) float64 numpy, the per-axis minimum and maximum of (N, 3) ``points``.

    Column by column: numpy's ``min(axis=0)`` over (N, 3) rows runs a 3-wide inner loop per row,
    9x slower (39 against 4 ms at 1M particles, part of every rebuild)."""
    cols = range(points.shape[1])
    return (
        np.array([points[:, a].min() for a in cols], np.float64),
        np.array([points[:, a].max() for a in cols], np.float64),
    )


def validate_positions(array, source: str = "positions", copy: bool = True, allow_empty: bool = False) -> np.ndarray:
    """Check particle positions and return them as a new C-contiguous float32 array.

    Parameters
    ----------
    array:
        Array-like of shape ``(N, 3)``, N >= 1 (0 with ``allow_empty``): x, y, z positions in
        scene units. Any real numeric dtype (float16/32/64, integers) is accepted and converted
        to float32.
    source:
        Where the data came from (a file path, a variable name); it starts every error message.
    copy:
        False: return ``array`` itself where it already is a C-contiguous float32 numpy array
        (for callers that only read it, such as the kd-tree build: 12 bytes per particle less
        to write).
    allow_empty:
        True: N = 0 is valid (an empty gas, as the ``particlemap`` medium takes one).

    Returns
    -------
    numpy.ndarray
        Shape ``(N, 3)``, dtype float32, C-contiguous, never a view of ``array`` unless ``copy``
        is False.

    Raises
    ------
    ValueError
        If the data is not numeric, is not ``(N, 3)``, has zero rows, contains NaN or Inf, or holds
        finite values too large for float32 (they would turn into inf on conversion).
    """
    try:
        arr = np.asarray(array)
    except ValueError as exc:  # e.g. a ragged nested list
        raise ValueError(f"{source}: cannot be read as an (N, 3) array: {exc}") from None
    if arr.dtype.kind not in "fiu":
        raise ValueError(
            f"{source}: positions must be real numbers, found dtype {arr.dtype}; expected an (N, 3) array of floats"
        )
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = " (transposed? rows must be particles)" if arr.ndim == 2 and arr.shape[0] == 3 else ""
        raise ValueError(f"{source}: expected an array of shape (N, 3), found shape {arr.shape}{hint}")
    n = arr.shape[0]
    if n == 0:
        if allow_empty:
            return np.zeros((0, 3), np.float32)
        raise ValueError(f"{source}: contains zero particles (shape {arr.shape}); at least one is needed")

    bad = None if _sum_is_finite(arr) else ~np.isfinite(arr).all(axis=1)
    if bad is not None and bad.any():
        first = int(np.argmax(bad))
        raise ValueError(
            f"{source}: {int(bad.sum())} of {n} rows contain NaN or Inf; the first is "
            f"row {first}: {_fmt_row(arr[first])}"
        )

    if not copy and arr.dtype == np.float32 and arr.flags.c_contiguous:
        return arr  # finite float32 values: nothing can overflow
    with np.errstate(over="ignore"):  # overflow is detected below, with a better message
        out = np.array(arr, dtype=np.float32, order="C", copy=True)
    # Input was all finite, so any inf now is a float64 (or wider) value beyond float32's range.
    over = None if _sum_is_finite(out) else np.isinf(out).any(axis=1)
    if over is not None and over.any():
        first = int(np.argmax(over))
        raise ValueError(
            f"{source}: {int(over.sum())} of {n} rows hold values too large for float32 "
            f"(|v| > {np.finfo(np.float32).max}; they would become inf); the first is "
            f"row {first}: {_fmt_row(arr[first])}"
        )
    return out


def load_particles(path: str | os.PathLike, allow_empty: bool = False) -> np.ndarray:
    """Read particle positions from a ``.npy``, ``.npz``, ``.ply`` or ``.csv`` file.

    Parameters
    ----------
    path:
        File path (``str`` or ``os.PathLike``); the format is chosen by its extension,
        case-insensitively. See the module docstring for what each format must contain.
    allow_empty:
        True: a file of zero particles (an array of shape (0, 3), a PLY of no vertices, a CSV
        with a header line and no rows) gives shape (0, 3); a CSV with nothing in it at all
        stays an error (it may be a file whose writing failed).

    Returns
    -------
    numpy.ndarray
        Shape ``(N, 3)``, dtype float32, C-contiguous: positions in scene units.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the extension is unsupported, the file cannot be parsed, or its contents fail the
        checks of :func:`validate_positions`; the message names the file and the problem.
    """
    name = os.fsdecode(os.fspath(path))
    p = Path(name)
    if not p.exists():
        raise FileNotFoundError(errno.ENOENT, "particle file not found", name)
    if p.is_dir():
        raise ValueError(f"{name}: is a directory, not a particle file")
    ext = p.suffix.lower()
    readers = {".npy": _read_npy, ".npz": _read_npz, ".ply": _read_ply, ".csv": _read_csv}
    if ext not in readers:
        what = f"unknown extension {p.suffix!r}" if ext else "no file extension"
        raise ValueError(f"{name}: {what}; supported particle formats: {', '.join(SUPPORTED_EXTENSIONS)}")
    data = readers[ext](p, name)
    if ext == ".csv" and len(data) == 0 and not allow_empty:
        raise ValueError(f"{name}: contains zero particles (the CSV has a header line but no data rows)")
    return validate_positions(data, source=name, allow_empty=allow_empty)


def _read_npy(p: Path, name: str) -> np.ndarray:
    try:
        data = np.load(p, allow_pickle=False)  # no pickles: untrusted files must not run code
    except _READ_ERRORS as exc:
        raise ValueError(f"{name}: cannot read as .npy: {exc}") from None
    if not isinstance(data, np.ndarray):  # np.load sniffs the content, so a zip gives an NpzFile
        data.close()
        raise ValueError(f"{name}: is an .npz archive, not a single .npy array")
    return data


def _read_npz(p: Path, name: str) -> np.ndarray:
    try:
        data = np.load(p, allow_pickle=False)
    except _READ_ERRORS as exc:
        raise ValueError(f"{name}: cannot read as .npz: {exc}") from None
    if isinstance(data, np.ndarray):
        raise ValueError(f"{name}: is a single .npy array, not an .npz archive")
    with data:
        if "positions" not in data.files:
            found = ", ".join(repr(k) for k in data.files) or "none"
            raise ValueError(f"{name}: .npz has no array named 'positions'; arrays found: {found}")
        try:
            return data["positions"]
        except _READ_ERRORS as exc:
            raise ValueError(f"{name}: cannot read array 'positions': {exc}") from None


def _read_ply(p: Path, name: str) -> np.ndarray:
    from plyfile import PlyData, PlyListProperty, PlyParseError

    try:
        ply = PlyData.read(str(p))
    except (PlyParseError, *_READ_ERRORS) as exc:
        raise ValueError(f"{name}: cannot parse PLY: {exc}") from None
    elements = [e.name for e in ply.elements]
    if "vertex" not in elements:
        raise ValueError(
            f"{name}: PLY has no 'vertex' element; elements found: {', '.join(map(repr, elements)) or 'none'}"
        )
    vertex = ply["vertex"]
    props = {prop.name: prop for prop in vertex.properties}
    missing = [c for c in "xyz" if c not in props]
    if missing:
        raise ValueError(
            f"{name}: PLY 'vertex' element lacks propert{'y' if len(missing) == 1 else 'ies'} "
            f"{', '.join(missing)}; properties found: {', '.join(props) or 'none'}"
        )
    lists = [c for c in "xyz" if isinstance(props[c], PlyListProperty)]
    if lists:
        raise ValueError(
            f"{name}: PLY vertex propert{'y' if len(lists) == 1 else 'ies'} "
            f"{', '.join(lists)} must be scalar, not list properties"
        )
    extra = _ply_rows_beyond(p, ply)
    if extra:
        raise ValueError(
            f"{name}: PLY holds {extra} beyond the {', '.join(f'{e.count} {e.name}' for e in ply.elements)} "
            "its header declares: the count in 'element vertex N' does not match the data"
        )
    data = vertex.data
    # Stack as float64 so mixed property types (e.g. double x, float y) are all kept exactly.
    return np.stack([np.asarray(data[c], dtype=np.float64) for c in "xyz"], axis=1)


def _ply_rows_beyond(p: Path, ply) -> str | None:
    """What a PLY file holds after the rows its header declares ("3 more rows", "12 more
    bytes"), or None: plyfile reads the declared counts and drops the rest unseen (trailing
    whitespace aside). Binary files with list properties (faces) are not checked."""
    from plyfile import PlyListProperty

    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
        end = head.find(b"end_header")
        if end < 0:
            return None
        body = end + head[end:].find(b"\n") + 1
        size = os.fstat(fh.fileno()).st_size
        if ply.text:
            fh.seek(body)
            rows = sum(1 for line in fh if line.strip())
            declared = sum(e.count for e in ply.elements)
            return f"{rows - declared} more row{'s' if rows - declared > 1 else ''}" if rows > declared else None
        if any(isinstance(q, PlyListProperty) for e in ply.elements for q in e.properties):
            return None
        expected = body + sum(e.count * sum(np.dtype(q.dtype()).itemsize for q in e.properties) for e in ply.elements)
        if size <= expected:
            return None
        fh.seek(expected)
        rest = fh.read(min(size - expected, 1 << 16))
        return None if not rest.strip() and size - expected <= len(rest) else f"{size - expected} more bytes"


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _spaced_numbers(field: str) -> bool:
    """Whether ``field`` is several numbers separated by whitespace ("1 2 3": a row written
    with spaces, not commas, which must be neither a header nor a silent misread)."""
    parts = field.split()
    return len(parts) > 1 and all(_is_number(x) for x in parts)


def _read_csv(p: Path, name: str) -> np.ndarray:
    try:
        text = p.read_text(encoding="utf-8-sig")  # -sig: a spreadsheet's BOM would break line 1
    except _READ_ERRORS as exc:
        raise ValueError(f"{name}: cannot read as UTF-8 text: {exc}") from None
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is None:
        raise ValueError(f"{name}: contains zero particles (the CSV file is empty)")
    # A header is a first line with no numeric field at all; "1,2,oops" is a bad data row instead,
    # so a typo in row 1 is reported rather than silently skipped as a "header".
    header = [f.strip().strip("\"'").lower() for f in lines[first].split(",")]
    has_header = not any(_is_number(f) or _spaced_numbers(f) for f in header)
    start = first + 1 if has_header else first
    body = lines[start:]
    if not any(line.strip() for line in body):
        return np.zeros((0, 3))  # (load_particles says whether zero particles will do)
    try:
        data = np.loadtxt(body, delimiter=",", comments=None, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{name}: {_diagnose_csv(lines, start, exc)}") from None
    if has_header and data.shape[1] == 3 and sorted(header) == ["x", "y", "z"]:
        # Honour a header that names the columns in another order rather than swap axes silently.
        data = data[:, [header.index(c) for c in "xyz"]]
    return data


def _diagnose_csv(lines: list[str], start: int, exc: Exception) -> str:
    """Say which line (1-based, as an editor counts) of a CSV numpy could not parse, and why."""
    ncols = None
    for i in range(start, len(lines)):  # error path only, so a plain Python scan is fine
        line = lines[i]
        if not line.strip():
            continue
        fields = line.split(",")
        if ncols is None:
            ncols = len(fields)
        for j, field in enumerate(fields, 1):
            if not _is_number(field):
                hint = "; CSV fields are separated by commas, these by spaces" if _spaced_numbers(field) else ""
                return f"line {i + 1}, column {j}: {field.strip()!r} is not a number{hint} (line: {line!r})"
        if len(fields) != ncols:
            return f"line {i + 1} has {len(fields)} columns, but earlier rows have {ncols} (line: {line!r})"
    return f"cannot parse CSV: {exc}"
