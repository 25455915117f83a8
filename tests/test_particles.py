"""Tests for pm_medium.particles: format round trips, and a precise error for every kind of bad input.

* Round trips: files written by tools we did not write (numpy's ``save``/``savez``/``savetxt``,
  ``plyfile`` in binary and ASCII) must load back bit for bit as (N, 3) float32.
* Errors: each message names the file (or the in-memory source) and what is wrong with it.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from plyfile import PlyData, PlyElement

from pm_medium.particles import SUPPORTED_EXTENSIONS, column_bounds, load_particles, validate_positions

# A small set with awkward values: negatives, -0, tiny, large, and ones not exact in binary.
POINTS = np.array(
    [[0.0, 1.0, -2.5], [0.1, -0.0, 3.0e-7], [-123.456, 7.0e5, 1.0 / 3.0], [1.0e30, -1.0e-30, 2.0]], dtype=np.float32
)


# -- writers: each puts an (N, 3) array into a file the way a user's tool would -----------------------


def write_npy(path, a):
    np.save(path, a)


def write_npz(path, a):
    np.savez(path, positions=a, colors=np.zeros_like(a))


def write_ply(path, a, text=False, byte_order="<", props=("x", "y", "z"), element="vertex"):
    v = np.empty(len(a), dtype=[(p, "f4") for p in props])
    for i, p in enumerate(props):
        v[p] = a[:, i]
    PlyData([PlyElement.describe(v, element)], text=text, byte_order=byte_order).write(str(path))


def write_csv(path, a, header=True):
    # '%.9g' is enough digits for any float32 to round-trip exactly.
    np.savetxt(path, a, fmt="%.9g", delimiter=",", header="x,y,z" if header else "", comments="")


WRITERS = {
    "npy": (".npy", write_npy),
    "npz": (".npz", write_npz),
    "ply-binary-le": (".ply", lambda p, a: write_ply(p, a, text=False, byte_order="<")),
    "ply-binary-be": (".ply", lambda p, a: write_ply(p, a, text=False, byte_order=">")),
    "ply-ascii": (".ply", lambda p, a: write_ply(p, a, text=True)),
    "csv-header": (".csv", lambda p, a: write_csv(p, a, header=True)),
    "csv-plain": (".csv", lambda p, a: write_csv(p, a, header=False)),
}


def assert_bits_equal(got, want):
    """Exact comparison, bit for bit (so -0.0 vs 0.0 counts), plus the promised layout."""
    assert got.dtype == np.float32
    assert got.shape == want.shape
    assert got.flags.c_contiguous
    np.testing.assert_array_equal(got.view(np.uint32), np.asarray(want, np.float32).view(np.uint32))


def message(excinfo) -> str:
    return str(excinfo.value)


def load_error(path) -> str:
    """The message of the ValueError that ``load_particles(path)`` must raise."""
    with pytest.raises(ValueError) as e:
        load_particles(path)
    return message(e)


def text_file_error(tmp_path, name, text):
    """(path, message of load_particles' ValueError) for a file ``name`` holding ``text``."""
    path = tmp_path / name
    path.write_text(text)
    return path, load_error(path)


# -- round trips ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_round_trip(tmp_path, fmt):
    ext, write = WRITERS[fmt]
    path = tmp_path / f"points{ext}"
    write(path, POINTS)
    assert_bits_equal(load_particles(path), POINTS)


@given(
    a=arrays(
        np.float32,
        st.tuples(st.integers(1, 40), st.just(3)),
        elements=st.floats(width=32, allow_nan=False, allow_infinity=False),
    )
)
@settings(max_examples=60, deadline=None)
def test_round_trip_property(tmp_path_factory, a):
    d = tmp_path_factory.mktemp("prop")
    for fmt, (ext, write) in WRITERS.items():
        path = d / f"{fmt}{ext}"
        write(path, a)
        assert_bits_equal(load_particles(path), a)


def test_str_path_and_uppercase_extension(tmp_path):
    path = tmp_path / "POINTS.NPY"
    with open(path, "wb") as f:  # np.save(path) would append a lower-case ".npy"
        np.save(f, POINTS)
    assert_bits_equal(load_particles(str(path)), POINTS)


def test_float64_converted_to_float32(tmp_path):
    path = tmp_path / "double.npy"
    a64 = np.array([[0.1, 0.2, 0.3], [3.0e38, -3.0e38, 1e-300]], dtype=np.float64)
    np.save(path, a64)
    got = load_particles(path)
    assert_bits_equal(got, a64.astype(np.float32))
    assert got[1, 2] == 0.0  # underflow to zero is rounding, not an error


def test_fortran_order_and_integer_input():
    a = np.asfortranarray(np.arange(12, dtype=np.int64).reshape(4, 3))
    got = validate_positions(a)
    assert_bits_equal(got, np.arange(12, dtype=np.float32).reshape(4, 3))


def test_validate_returns_a_copy():
    a = POINTS.copy()
    got = validate_positions(a)
    got[0, 0] = 42.0
    assert a[0, 0] == 0.0


def test_validate_without_copy_passes_float32_through_and_still_checks():
    """copy=False (the kd-tree build's reading): a C-contiguous float32 array comes back as
    itself; anything else is converted as with copy=True; bad values still raise."""
    a = POINTS.astype(np.float32)
    assert validate_positions(a, copy=False) is a
    for other in (POINTS.astype(np.float64), np.asfortranarray(a), a[::2]):
        got = validate_positions(other, copy=False)
        assert got is not other and got.dtype == np.float32 and got.flags.c_contiguous
        assert_bits_equal(got, other.astype(np.float32))
    bad = a.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="row 1"):
        validate_positions(bad, copy=False)
    with pytest.raises(ValueError, match="too large for float32"):
        validate_positions(np.full((2, 3), 1e39), copy=False)


def test_csv_header_in_other_order_is_honoured(tmp_path):
    path = tmp_path / "zyx.csv"
    np.savetxt(path, POINTS[:, ::-1], fmt="%.9g", delimiter=",", header="z,y,x", comments="")
    assert_bits_equal(load_particles(path), POINTS)


def test_csv_blank_lines_and_spaces(tmp_path):
    path = tmp_path / "loose.csv"
    path.write_text("x, y, z\n\n 1, 2 ,3\n4,5,6\n\n")
    assert_bits_equal(load_particles(path), np.array([[1, 2, 3], [4, 5, 6]], np.float32))


# -- errors --------------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.npy"
    with pytest.raises(FileNotFoundError) as e:
        load_particles(path)
    assert str(path) in message(e)


def test_directory(tmp_path):
    d = tmp_path / "adir.npy"
    d.mkdir()
    with pytest.raises(ValueError, match="is a directory"):
        load_particles(d)


@pytest.mark.parametrize("fname,problem", [("points.txt", "'.txt'"), ("points", "no file extension")])
def test_unknown_extension(tmp_path, fname, problem):
    path = tmp_path / fname
    path.write_text("1,2,3\n")
    msg = load_error(path)
    assert str(path) in msg and problem in msg
    for ext in SUPPORTED_EXTENSIONS:
        assert ext in msg
    assert set(SUPPORTED_EXTENSIONS) == {".npy", ".npz", ".ply", ".csv"}


@pytest.mark.parametrize("shape", [(5, 4), (7,), (2, 3, 3), (3, 5)])
def test_wrong_shape_npy(tmp_path, shape):
    path = tmp_path / "shape.npy"
    np.save(path, np.zeros(shape, np.float32))
    msg = load_error(path)
    assert str(path) in msg and str(shape) in msg and "(N, 3)" in msg


def test_transposed_hint():
    with pytest.raises(ValueError, match=r"found shape \(3, 5\) \(transposed"):
        validate_positions(np.zeros((3, 5)), source="mine")


def test_wrong_shape_csv(tmp_path):
    path, msg = text_file_error(tmp_path, "four.csv", "1,2,3,4\n5,6,7,8\n")
    assert str(path) in msg and "(2, 4)" in msg and "(N, 3)" in msg


@pytest.mark.parametrize("fmt", ["npy", "npz", "ply-binary-le", "ply-ascii", "csv-header"])
def test_zero_particles(tmp_path, fmt):
    ext, write = WRITERS[fmt]
    path = tmp_path / f"empty{ext}"
    write(path, np.zeros((0, 3), np.float32))
    msg = load_error(path)
    assert str(path) in msg and "zero particles" in msg


@pytest.mark.parametrize("fmt", ["npy", "npz", "ply-binary-le", "ply-ascii", "csv-header"])
def test_zero_particles_allowed(tmp_path, fmt):
    """With allow_empty (the particlemap medium's: an empty gas), a file of no particles reads as
    shape (0, 3) float32; a CSV with nothing in it at all stays an error."""
    ext, write = WRITERS[fmt]
    path = tmp_path / f"empty{ext}"
    write(path, np.zeros((0, 3), np.float32))
    got = load_particles(path, allow_empty=True)
    assert got.shape == (0, 3) and got.dtype == np.float32
    blank = tmp_path / "blank.csv"
    blank.write_text("\n")
    with pytest.raises(ValueError, match=r"zero particles \(the CSV file is empty\)"):
        load_particles(blank, allow_empty=True)
    assert validate_positions(np.zeros((0, 3)), allow_empty=True).shape == (0, 3)
    with pytest.raises(ValueError, match=r"expected an array of shape \(N, 3\), found shape \(0, 2\)"):
        validate_positions(np.zeros((0, 2)), allow_empty=True)  # the shape is still checked


def test_zero_particles_empty_csv(tmp_path):
    path = tmp_path / "blank.csv"
    path.write_text("\n  \n")
    with pytest.raises(ValueError, match="zero particles") as e:
        load_particles(path)
    assert str(path) in message(e)


@pytest.mark.parametrize("fmt", ["npy", "npz", "ply-binary-le", "ply-ascii", "csv-header"])
def test_nan_and_inf(tmp_path, fmt):
    a = np.arange(30, dtype=np.float32).reshape(10, 3)
    a[3] = [1.5, np.nan, 2.0]
    a[7, 0] = np.inf
    a[9, 2] = -np.inf
    ext, write = WRITERS[fmt]
    path = tmp_path / f"bad{ext}"
    write(path, a)
    msg = load_error(path)
    assert str(path) in msg
    assert "3 of 10 rows contain NaN or Inf" in msg
    assert "row 3: (1.5, nan, 2.0)" in msg


def test_nan_in_memory_names_source():
    a = np.zeros((4, 3))
    a[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"^my_array: 1 of 4 rows .* row 2: \(0\.0, nan, 0\.0\)"):
        validate_positions(a, source="my_array")


def test_float64_overflowing_float32(tmp_path):
    path = tmp_path / "huge.npy"
    a = np.zeros((6, 3))
    a[4] = [1.0, -1.0e39, 2.0]
    a[5] = [1.0e300, 0.0, 0.0]
    np.save(path, a)
    msg = load_error(path)
    assert str(path) in msg and "too large for float32" in msg
    assert "2 of 6 rows" in msg and "row 4: (1.0, -1e+39, 2.0)" in msg


def test_non_numeric_csv(tmp_path):
    path, msg = text_file_error(tmp_path, "typo.csv", "x,y,z\n1,2,3\n4,abc,6\n7,8,9\n")
    assert str(path) in msg and "line 3, column 2" in msg and "'abc' is not a number" in msg


def test_non_numeric_first_line_is_not_taken_for_a_header(tmp_path):
    path, msg = text_file_error(tmp_path, "typo1.csv", "1,2,oops\n4,5,6\n")
    assert str(path) in msg and "line 1, column 3" in msg and "'oops'" in msg


def test_second_header_line_is_an_error(tmp_path):
    path, msg = text_file_error(tmp_path, "twoheaders.csv", "x,y,z\npx,py,pz\n1,2,3\n")
    assert str(path) in msg and "line 2, column 1" in msg and "'px'" in msg


def test_space_separated_csv_is_an_error_on_its_first_line(tmp_path):
    """Rows written with spaces are neither a header (line 1 was skipped as one, and a one-line
    file read as having a header but no data) nor numbers: the error says so at line 1."""
    for text in ("0 0 0\n1 1 1\n", "0.5 1 2\n"):
        path, msg = text_file_error(tmp_path, "spaces.csv", text)
        assert str(path) in msg and "line 1, column 1" in msg and "separated by commas, these by spaces" in msg


def test_csv_ragged_rows(tmp_path):
    path, msg = text_file_error(tmp_path, "ragged.csv", "1,2,3\n4,5,6\n7,8\n")
    assert str(path) in msg and "line 3 has 2 columns" in msg


def test_npz_without_positions(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, points=POINTS, colors=POINTS)
    msg = load_error(path)
    assert str(path) in msg and "'positions'" in msg and "'points'" in msg and "'colors'" in msg


def test_ply_without_vertex_element(tmp_path):
    path = tmp_path / "novertex.ply"
    write_ply(path, POINTS, element="point")
    msg = load_error(path)
    assert str(path) in msg and "no 'vertex' element" in msg and "'point'" in msg


def test_ply_vertex_without_z(tmp_path):
    path = tmp_path / "noz.ply"
    write_ply(path, POINTS, props=("x", "y", "w"))
    msg = load_error(path)
    assert str(path) in msg and "lacks property z" in msg and "x, y, w" in msg


@pytest.mark.parametrize("text, byte_order", [(True, "="), (False, "<"), (False, ">")])
def test_ply_with_more_rows_than_declared_is_an_error(tmp_path, text, byte_order):
    """A PLY whose data holds more vertices than 'element vertex N' says (a count not updated
    after an edit) is refused naming the file: plyfile read the first N and dropped the rest
    unseen. Trailing blank lines (ascii) or newlines (binary) are not data."""
    path = tmp_path / "more.ply"
    write_ply(path, POINTS, text=text, byte_order=byte_order)
    whole = path.read_bytes()
    path.write_bytes(whole + b"\n\n")
    np.testing.assert_array_equal(load_particles(path), POINTS)
    path.write_bytes(whole + (b"1 2 3\n4 5 6\n" if text else whole[-24:]))
    msg = load_error(path)
    more = "2 more rows" if text else "24 more bytes"
    assert str(path) in msg and f"PLY holds {more} beyond the {len(POINTS)} vertex its header declares" in msg


def test_ply_list_property(tmp_path):
    path = tmp_path / "list.ply"
    v = np.empty(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "O")])
    v["x"], v["y"] = 1.0, 2.0
    v["z"] = [np.array([1.0], "f4"), np.array([2.0, 3.0], "f4")]
    PlyData([PlyElement.describe(v, "vertex", val_types={"z": "f4"})]).write(str(path))
    msg = load_error(path)
    assert str(path) in msg and re.search(r"propert\w+ z must be scalar", msg)


@pytest.mark.parametrize("ext", [".npy", ".npz", ".ply"])
def test_corrupt_file(tmp_path, ext):
    path = tmp_path / f"garbage{ext}"
    path.write_bytes(b"this is not a particle file\x00\xff")
    msg = load_error(path)
    assert str(path) in msg and "cannot" in msg


def test_npz_with_a_corrupt_deflate_stream(tmp_path):
    """A compressed archive whose deflate data is damaged (zlib's own error, not a zip one)."""
    path = tmp_path / "damaged.npz"
    np.savez_compressed(path, positions=np.random.default_rng(0).random((400, 3)))
    data = bytearray(path.read_bytes())
    data[200:1200] = bytes(b ^ 0xFF for b in data[200:1200])
    path.write_bytes(bytes(data))
    msg = load_error(path)
    assert str(path) in msg and "cannot" in msg


def test_npz_named_npy(tmp_path):
    path = tmp_path / "archive.npy"
    with open(path, "wb") as f:
        np.savez(f, positions=POINTS)
    with pytest.raises(ValueError, match=r"\.npz archive, not a single \.npy") as e:
        load_particles(path)
    assert str(path) in message(e)


@pytest.mark.parametrize(
    "bad,problem",
    [
        (np.array([[True, False, True]]), "dtype bool"),
        (np.array([[1 + 2j, 0, 0]]), "dtype complex128"),
        (np.array([["1", "2", "3"]]), "dtype <U1"),
    ],
)
def test_non_numeric_dtype(bad, problem):
    with pytest.raises(ValueError) as e:
        validate_positions(bad, source="arr")
    assert message(e).startswith("arr: ") and problem in message(e)


def test_ragged_list():
    with pytest.raises(ValueError, match=r"^lst: cannot be read as an \(N, 3\) array"):
        validate_positions([[1, 2, 3], [4, 5]], source="lst")


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 300), st.just(3)), elements=st.floats(-1e6, 1e6, width=32)))
def test_column_bounds_equal_numpys(points):
    """The rebuild's column-by-column bounds equal numpy's ``min/max(axis=0)``, as float64."""
    lo, hi = column_bounds(points)
    assert lo.dtype == hi.dtype == np.float64
    np.testing.assert_array_equal(lo, points.min(axis=0).astype(np.float64))
    np.testing.assert_array_equal(hi, points.max(axis=0).astype(np.float64))
