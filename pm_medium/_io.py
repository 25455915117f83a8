"""Atomic file writes: a file appears under its name only once it is whole.

Every file the package writes (EXR frames and references, .vol grids, scene XML, JSON records,
simulation states, charts) goes through here, so a killed process leaves either the old file
or the new one, never half of one, and at most a hidden temporary file beside it.
"""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path


def temporary_name(path) -> Path:
    """A hidden, unique name beside ``path``: ``.STEM.PID.RANDOM.tmp.SUFFIX`` (the suffix last,
    since some writers choose the format by it)."""
    path = Path(os.fspath(path))
    return path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")


@contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path`` to write the file at; when the block succeeds the
    file is flushed to disk and renamed onto ``path``; on any error or interrupt it is removed."""
    path = Path(os.fspath(path))
    tmp = temporary_name(path)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        # A failed write or flush names no file, a failed open the temporary one: name the
        # file the caller asked for.
        if e.errno is not None and e.filename in (None, str(tmp), tmp):
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_open(path, mode="wb", **kwargs):
    """``open`` for writing, atomically (see ``atomic_path``): yields the open file."""
    with atomic_path(path) as tmp, open(tmp, "x" + mode.replace("w", "").replace("x", ""), **kwargs) as fh:
        yield fh
        fh.flush()
