"""OpenEXR files in and out: renders with their settings in the header, references, differences.

Every EXR the project writes or reads goes through the ``OpenEXR`` package (>= 3.2, its
``OpenEXR.File`` API), so pixels stay float32 bit for bit, channels keep their names, and the
header carries the settings a render was made with. Mitsuba's ``Bitmap`` stays for what it does
inside a render (film development, the tone-mapped PNG preview).

- ``write_exr(path, image, channels=None, attributes=None)``: (H, W, C) pixels to a float32,
  ZIP-compressed (lossless) scanline file, written atomically.
- ``read_exr(path) -> (image, channels, header)``: the pixels as (H, W, C) float32, the channel
  names, and the header; a ValueError that names the file when it cannot be read.

Channel order. An EXR file stores its channels sorted by name (B, G, R), so the order is
restored on reading, the way Mitsuba's ``Bitmap`` does it: within each layer (the part of a name
before its last '.'), R, G, B, X, Y, Z, A come in that order, ahead of other names, and layers
sort by name (R, G, B, A, albedo.R, albedo.G, albedo.B, nn.X, ...). A file written by
``write_exr`` in any other order carries that order in its ``pm_medium.channel_order`` attribute
(a JSON list), and ``read_exr`` returns it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import OpenEXR

from .._io import atomic_path

#: The header attribute that keeps a channel order other than the canonical one.
ORDER_ATTRIBUTE = "pm_medium.channel_order"

#: Header attributes that describe the image itself; ``attributes`` must not set them.
RESERVED = frozenset(
    {
        "channels",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "tiles",
        "type",
        "name",
        "version",
        "chunkCount",
        "view",
        "multiView",
        "preview",
        ORDER_ATTRIBUTE,
    }
)

_MAGIC = b"\x76\x2f\x31\x01"  # the first four bytes of every OpenEXR file
_INT32 = (-(2**31), 2**31 - 1)
# Mitsuba's colour classes of a channel name's last component (bitmap.cpp, read_exr).
_CLASS = {"r": 1, "g": 2, "b": 3, "x": 4, "y": 5, "z": 6, "a": 7, "ry": 8, "by": 9}


def default_channels(count: int) -> list[str]:
    """Channel names for ``count`` channels when none are given: Y, YA, RGB or RGBA.

    These are the names Mitsuba's ``Bitmap`` gives such images. Other counts have no default
    (ValueError): pass the film's channel names.
    """
    names = {1: ["Y"], 2: ["Y", "A"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}
    if count not in names:
        raise ValueError(f"no default channel names for {count} channels: pass channels=[...]")
    return list(names[count])


def canonical_order(names) -> list[str]:
    """``names`` in the order Mitsuba's ``Bitmap`` reads an EXR's channels (see module doc)."""

    def key(name: str) -> str:
        layer, dot, last = name.rpartition(".")
        cls = _CLASS.get(last.lower())
        if cls is None:
            return name
        return f"{layer}.{cls}" if dot else str(cls)

    return sorted(sorted(names), key=key)


def write_exr(path, image, channels=None, attributes=None) -> Path:
    """Write ``image`` to the OpenEXR file ``path`` as float32 channels; return the path.

    image: (H, W, C) or (H, W) array (a numpy array, or anything ``np.asarray`` takes, such as an
        ``mi.TensorXf``) of real numbers, stored as float32 (float32 input bit for bit; float64
        is rounded to float32). H, W, C >= 1.
    channels: C distinct, non-empty names in the order of the last axis, e.g. the film's names
        from Mitsuba; default ``default_channels(C)`` (Y, YA, RGB, RGBA).
    attributes: dict of header attributes, str -> str, int (stored as a 32-bit int: values out
        of that range are an error) or float (stored as a 32-bit EXR float, so it reads back as
        the nearest float32 value); for example the render settings. Names the header itself
        uses (``RESERVED``) are refused.

    The file is written to a temporary file in the same folder (``.NAME.PID.RANDOM.tmp``),
    flushed to disk, then renamed over ``path`` (``os.replace``): a process killed part way never
    leaves a half-written EXR at ``path`` (at worst that hidden temporary file, which an error
    or interrupt removes), and an existing file at ``path`` stays whole until the new one
    replaces it. The folder must exist. Bad arguments raise ValueError (TypeError for a value of the wrong type) before
    anything is written; a failed write raises OSError naming the file.
    """
    path = Path(os.fspath(path))
    pixels = _as_pixels(image)
    names = _channel_names(channels, pixels.shape[2])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(_header_attributes(attributes))
    if names != canonical_order(names):
        header[ORDER_ATTRIBUTE] = json.dumps(names)
    # OpenEXR.File replaces the values of the dict it is given with Channel objects: a fresh one.
    planes = {n: np.ascontiguousarray(pixels[:, :, i]) for i, n in enumerate(names)}

    with atomic_path(path) as tmp:
        # O_EXCL: never reuse someone else's file; mode 0o666 lets the umask decide, as open() does.
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        try:
            with OpenEXR.File(header, planes) as f:
                f.write(str(tmp))
        except (RuntimeError, ValueError, TypeError) as e:  # OpenEXR's errors carry no path
            raise OSError(f"{path}: writing the OpenEXR file failed: {e}") from e
    return path


def read_exr(path):
    """Read the OpenEXR file ``path``: return ``(image, channels, header)``.

    image: (H, W, C) float32 numpy array of the data window, channels in the order of
        ``channels`` (half channels are widened to float32 exactly).
    channels: list of the C channel names: the order ``write_exr`` was given, else Mitsuba's
        canonical order (module doc), which is how ``mi.Bitmap(path)`` orders them.
    header: dict of the header attributes as the OpenEXR package gives them (str, int, float,
        numpy arrays for windows, OpenEXR enums for compression and line order), without
        ``channels``.

    Raises ValueError naming the file when it is missing, not an OpenEXR file, truncated or
    corrupt, or holds what this function does not read: several parts, deep data, uint32 or
    sub-sampled channels.
    """
    path = Path(os.fspath(path))
    if not path.is_file():
        raise ValueError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    with open(path, "rb") as fh:
        if fh.read(4) != _MAGIC:
            raise ValueError(f"{path}: not an OpenEXR file (no EXR magic number at its start)")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            if len(f.parts) == 0:  # what OpenEXR makes of a truncated or corrupt file
                raise ValueError("no readable image part (truncated or corrupt)")
            if len(f.parts) > 1:
                raise ValueError(f"{len(f.parts)} parts; only single-part files are read")
            header = dict(f.header())
            kind = header.get("type")
            if kind in (OpenEXR.deepscanline, OpenEXR.deeptile):
                raise ValueError(f"deep data ({kind}); only flat images are read")
            planes = dict(f.channels())
    except ValueError as e:
        raise ValueError(f"{path}: cannot read as OpenEXR: {e}") from e
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"{path}: cannot read as OpenEXR (corrupt?): {e}") from e
    if not planes:
        raise ValueError(f"{path}: the EXR file has no channels")
    header.pop("channels", None)

    names = _stored_order(header.get(ORDER_ATTRIBUTE), planes) or canonical_order(planes)
    layers = []
    for name in names:
        ch = planes[name]
        if ch.xSampling != 1 or ch.ySampling != 1:
            raise ValueError(
                f"{path}: channel {name!r} is sub-sampled "
                f"({ch.xSampling}x{ch.ySampling}); only full-resolution channels are read"
            )
        px = np.asarray(ch.pixels)
        if px.dtype == np.float16:
            px = px.astype(np.float32)
        elif px.dtype != np.float32:
            raise ValueError(
                f"{path}: channel {name!r} holds {px.dtype} values; only float32 "
                "and half channels are read (uint32 would not fit float32 exactly)"
            )
        layers.append(px)
    shapes = {px.shape for px in layers}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"{path}: channels of different or unexpected shapes {sorted(shapes)}")
    return np.stack(layers, axis=-1), names, header


def _as_pixels(image) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or min(arr.shape) < 1:
        raise ValueError(f"image must be (H, W, C) or (H, W) with H, W, C >= 1, got shape {arr.shape}")
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"image must hold real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float32, copy=False)


def _channel_names(channels, count: int) -> list[str]:
    if channels is None:
        return default_channels(count)
    if isinstance(channels, str):
        raise TypeError(f"channels must be a list of names, got the string {channels!r}")
    names = list(channels)
    if len(names) != count:
        raise ValueError(f"{len(names)} channel names {names} for an image of {count} channels")
    for n in names:
        if not isinstance(n, str) or not n:
            raise ValueError(f"channel names must be non-empty strings, got {n!r}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate channel names {dup}")
    return names


def _header_attributes(attributes) -> dict:
    out = {}
    for key, value in (attributes or {}).items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"header attribute names must be non-empty strings, got {key!r}")
        if key in RESERVED:
            raise ValueError(f"header attribute {key!r} is set by write_exr itself")
        if isinstance(value, (bool, np.bool_)):
            raise TypeError(f"header attribute {key!r}: bool is not an EXR type; pass an int or a str")
        if isinstance(value, (int, np.integer)):
            value = int(value)
            if not _INT32[0] <= value <= _INT32[1]:
                raise ValueError(
                    f"header attribute {key!r} = {value} does not fit the 32-bit int of EXR headers; pass it as a str"
                )
        elif isinstance(value, (float, np.floating)):
            value = float(value)
        elif not isinstance(value, str):
            raise TypeError(f"header attribute {key!r} must be a str, int or float, got {type(value).__name__}")
        out[key] = value
    return out


def _stored_order(value, planes) -> list[str] | None:
    """The order kept in ORDER_ATTRIBUTE, when it names exactly the file's channels."""
    if not isinstance(value, str):
        return None
    try:
        names = json.loads(value)
    except ValueError:
        return None
    if (
        isinstance(names, list)
        and all(isinstance(n, str) for n in names)
        and len(names) == len(planes)
        and set(names) == set(planes)
    ):
        return names
    return None
