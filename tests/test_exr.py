"""pm_medium.tools.exr: EXR files through the OpenEXR package, exact, and readable by Mitsuba."""

from __future__ import annotations

import os
import re

import mitsuba as mi
import numpy as np
import OpenEXR
import pytest

from pm_medium.tools import exr
from pm_medium.tools.exr import read_exr, write_exr

# A film's channels in the order Mitsuba reads them back (canonical), and the order of an `aov`
# film, which is not canonical (write_exr keeps it in the header).
FILM = ["R", "G", "B", "A", "albedo.R", "albedo.G", "albedo.B", "depth.T", "nn.X", "nn.Y", "nn.Z"]
AOV = ["R", "G", "B", "i.R", "i.G", "i.B", "i.A", "dd.y.T", "nn.X", "nn.Y", "nn.Z"]


def pixels(h, w, c, seed=0):
    """Random float32 pixels with the values a lossy path would lose: NaN, +-inf, a subnormal,
    -0, a huge and a tiny number."""
    a = np.random.default_rng(seed).normal(size=(h, w, c)).astype(np.float32)
    special = np.array([np.nan, np.inf, -np.inf, 1e-42, -0.0, 3e38, 1e-30], np.float32)
    a.reshape(-1)[: special.size] = special
    return a


def bits(a):
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def mitsuba_read(path):
    """Pixels (H, W, C) and channel names as Mitsuba's own Bitmap reads them."""
    bmp = mi.Bitmap(str(path))
    names = [f.name for f in bmp.struct_()]
    return np.asarray(bmp).reshape(bmp.height(), bmp.width(), len(names)), names


@pytest.mark.parametrize("names", [None, ["B", "G", "R"], FILM, AOV, ["Y"], ["zz", "A", "m.q"]])
def test_round_trip_is_exact(tmp_path, names):
    c = 3 if names is None else len(names)
    img = pixels(5, 7, c)
    attrs = {
        "scene": "scenes/eg99.xml",
        "note": "",
        "spp": 64,
        "seed": -3,
        "big": 2**31 - 1,
        "render_seconds": 1.25,
        "k2": 0.1,
    }
    path = tmp_path / "img.exr"
    assert write_exr(path, img, names, attrs) == path
    back, got, header = read_exr(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    assert np.array_equal(bits(back), bits(img))
    assert got == (names or ["R", "G", "B"])
    for key in ("scene", "note", "spp", "seed", "big", "render_seconds"):
        assert header[key] == attrs[key] and type(header[key]) is type(attrs[key])
    assert header["k2"] == float(np.float32(0.1))  # EXR float attributes are 32-bit
    assert "channels" not in header
    assert (exr.ORDER_ATTRIBUTE in header) == (got != exr.canonical_order(got))
    assert header["dataWindow"][1].tolist() == [6, 4]


def test_inputs_two_dim_float64_and_tensor(tmp_path):
    """(H, W) is one channel Y; float64 is rounded to float32; an mi.TensorXf is taken as is."""
    a = np.random.default_rng(1).random((4, 3))
    write_exr(tmp_path / "y.exr", a)
    back, names, _ = read_exr(tmp_path / "y.exr")
    assert names == ["Y"] and np.array_equal(back[:, :, 0], a.astype(np.float32))
    t = mi.TensorXf(pixels(3, 2, 4))
    write_exr(tmp_path / "t.exr", t)
    back, names, _ = read_exr(tmp_path / "t.exr")
    assert names == ["R", "G", "B", "A"] and np.array_equal(bits(back), bits(np.asarray(t)))


@pytest.mark.parametrize("names", [["R", "G", "B"], ["R", "G", "B", "A"], FILM, ["Y"], AOV])
def test_mitsuba_reads_what_we_write(tmp_path, names):
    """Mitsuba's reader gets the same pixels under the same names (in its canonical order)."""
    img = pixels(6, 5, len(names), seed=2)
    write_exr(tmp_path / "ours.exr", img, names)
    theirs, their_names = mitsuba_read(tmp_path / "ours.exr")
    assert their_names == exr.canonical_order(names)
    order = [names.index(n) for n in their_names]
    assert np.array_equal(bits(theirs), bits(img[:, :, order]))


@pytest.mark.parametrize("names", [None, ["R", "G", "B", "A"], FILM])
@pytest.mark.parametrize("half", [False, True])
def test_we_read_what_mitsuba_writes(tmp_path, names, half):
    img = pixels(4, 6, 3 if names is None else len(names), seed=3)
    if half:  # a half-float file: read_exr widens it to float32 exactly
        with np.errstate(over="ignore"):
            img = img.astype(np.float16)
    if names is None:
        bmp = mi.Bitmap(img)
    else:
        bmp = mi.Bitmap(img, pixel_format=mi.Bitmap.PixelFormat.MultiChannel, channel_names=names)
    assert bmp.component_format() == (mi.Struct.Type.Float16 if half else mi.Struct.Type.Float32)
    bmp.write(str(tmp_path / "mitsuba.exr"))
    ours, our_names, header = read_exr(tmp_path / "mitsuba.exr")
    theirs, their_names = mitsuba_read(tmp_path / "mitsuba.exr")
    assert our_names == their_names == (names or ["R", "G", "B"])
    assert ours.dtype == np.float32
    assert np.array_equal(bits(ours), bits(img.astype(np.float32)))
    assert np.array_equal(bits(ours), bits(theirs.astype(np.float32)))
    assert header["generatedBy"].startswith("Mitsuba")


def test_canonical_order_is_mitsubas(tmp_path):
    """A file from elsewhere (channels only sorted by name) comes back in the order mi.Bitmap
    gives."""
    names = [
        "zz",
        "nn.Z",
        "nn.X",
        "nn.Y",
        "A",
        "B",
        "G",
        "R",
        "albedo.b",
        "albedo.r",
        "albedo.g",
        "Q.A",
        "Q.R",
        "m",
        "x.depth",
        "Y.T",
    ]
    rng = np.random.default_rng(4)
    planes = {n: rng.random((2, 3), dtype=np.float32) for n in names}
    with OpenEXR.File({}, dict(planes)) as f:
        f.write(str(tmp_path / "other.exr"))
    ours, our_names, _ = read_exr(tmp_path / "other.exr")
    _, their_names = mitsuba_read(tmp_path / "other.exr")
    assert our_names == their_names == exr.canonical_order(names)
    for i, n in enumerate(our_names):
        assert np.array_equal(ours[:, :, i], planes[n])


def test_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.exr"
    with pytest.raises(ValueError, match=re.escape(f"{missing}: no such file")):
        read_exr(missing)
    text = tmp_path / "notes.exr"
    text.write_text("not an image\n")
    with pytest.raises(ValueError, match=re.escape(f"{text}: not an OpenEXR file")):
        read_exr(text)
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path}: not a file")):
        read_exr(tmp_path)
    good = write_exr(tmp_path / "good.exr", np.random.default_rng(5).random((64, 64, 3)))
    data = good.read_bytes()
    for n in (40, len(data) // 2):  # cut in the header, cut in the pixels
        cut = tmp_path / f"cut{n}.exr"
        cut.write_bytes(data[:n])
        with pytest.raises(ValueError, match=re.escape(f"{cut}: cannot read as OpenEXR")):
            read_exr(cut)


def test_unexpected_content_is_refused(tmp_path):
    z = np.zeros((3, 4), np.float32)
    with OpenEXR.File([OpenEXR.Part({}, {"Z": z}), OpenEXR.Part({}, {"Z": z})]) as f:
        f.write(str(tmp_path / "parts.exr"))
    with pytest.raises(ValueError, match=r"parts\.exr: .*2 parts"):
        read_exr(tmp_path / "parts.exr")
    with OpenEXR.File({}, {"id": np.arange(12, dtype=np.uint32).reshape(3, 4)}) as f:
        f.write(str(tmp_path / "ids.exr"))
    with pytest.raises(ValueError, match=r"ids\.exr: channel 'id' holds uint32"):
        read_exr(tmp_path / "ids.exr")


V, T = ValueError, TypeError


@pytest.mark.parametrize(
    "image, names, attrs, error, match",
    [
        (np.zeros((2, 2, 5)), None, None, V, "no default channel names for 5"),
        (np.zeros((2, 2, 3)), ["R", "G"], None, V, "2 channel names"),
        (np.zeros((2, 2, 2)), ["R", "R"], None, V, "duplicate channel names"),
        (np.zeros((2, 2, 1)), [""], None, V, "non-empty strings"),
        (np.zeros((2, 2, 3)), "RGB", None, T, "list of names"),
        (np.zeros((0, 2, 3)), None, None, V, "H, W, C >= 1"),
        (np.zeros((2, 2, 3, 1)), None, None, V, "shape"),
        (np.zeros((2, 2, 3), bool), None, None, V, "real numbers"),
        (np.zeros((2, 2, 3)), None, {"spp": 2**31}, V, "32-bit int"),
        (np.zeros((2, 2, 3)), None, {"ok": True}, T, "bool"),
        (np.zeros((2, 2, 3)), None, {"m": [1, 2]}, T, "str, int or float"),
        (np.zeros((2, 2, 3)), None, {"compression": "none"}, V, "set by write_exr"),
        (np.zeros((2, 2, 3)), None, {exr.ORDER_ATTRIBUTE: "[]"}, V, "set by write_exr"),
    ],
)
def test_bad_arguments_write_nothing(tmp_path, image, names, attrs, error, match):
    with pytest.raises(error, match=match):
        write_exr(tmp_path / "x.exr", image, names, attrs)
    assert os.listdir(tmp_path) == []


class _FailingFile:
    """Stands in for OpenEXR.File: writes half a file to the path it is given, then fails."""

    def __init__(self, error, header, channels):
        self.error = error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def write(self, path):
        with open(path, "wb") as fh:
            fh.write(b"\x76\x2f\x31\x01half")
        raise self.error


@pytest.mark.parametrize(
    "error, raised", [(RuntimeError("disk full"), OSError), (KeyboardInterrupt(), KeyboardInterrupt)]
)
def test_write_is_atomic(tmp_path, monkeypatch, error, raised):
    """A write that fails (or is interrupted) part way leaves the old file whole and no
    temporary file behind; a write that succeeds replaces the old file."""
    path = tmp_path / "render.exr"
    old = pixels(3, 3, 3, seed=6)
    write_exr(path, old, attributes={"run": 1})
    before = path.read_bytes()

    class Fake:
        ZIP_COMPRESSION = OpenEXR.ZIP_COMPRESSION
        scanlineimage = OpenEXR.scanlineimage

        @staticmethod
        def File(header, channels):
            return _FailingFile(error, header, channels)

    monkeypatch.setattr(exr, "OpenEXR", Fake)
    with pytest.raises(raised) as info:
        write_exr(path, pixels(3, 3, 3, seed=7), attributes={"run": 2})
    if raised is OSError:
        assert str(path) in str(info.value)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["render.exr"]
    monkeypatch.undo()

    new = pixels(3, 3, 3, seed=8)
    write_exr(path, new, attributes={"run": 3})
    back, _, header = read_exr(path)
    assert np.array_equal(bits(back), bits(new)) and header["run"] == 3
    assert sorted(os.listdir(tmp_path)) == ["render.exr"]


def test_new_file_follows_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        write_exr(tmp_path / "m.exr", np.zeros((1, 1, 3)))
    finally:
        os.umask(old)
    assert (tmp_path / "m.exr").stat().st_mode & 0o777 == 0o640


def test_a_failed_write_names_the_file_asked_for(tmp_path):
    """A write that fails part way (a full disk: write() and flush() name no file) or a
    temporary file that cannot be made (its folder is missing) raise OSError naming the file
    the caller asked for, not nothing or the hidden temporary name (pm-compare said only "No
    space left on device", pm-voxelize named '/proc/.a.1066....tmp.vol'), and leave nothing."""
    import errno

    from pm_medium._io import atomic_open

    path = tmp_path / "result.json"
    with pytest.raises(OSError) as info:
        with atomic_open(path, "w") as fh:
            fh.write("{}")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert (info.value.errno, info.value.filename) == (errno.ENOSPC, str(path))
    assert not list(tmp_path.iterdir())
    missing = tmp_path / "no" / "result.json"
    with pytest.raises(OSError) as info:
        with atomic_open(missing, "w"):
            pass
    assert (info.value.errno, info.value.filename) == (errno.ENOENT, str(missing))
