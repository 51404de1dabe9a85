"""Files that appear whole or not at all, and JSON of numpy values.

Every file the package writes outside a staged run directory goes through
:func:`atomic_path`: the content is written to a temporary file beside the
target (``.NAME.XXXXXX.tmp``, so a sweep can sweep up leftovers of a killed
process), flushed to disk, then renamed over the target (``os.replace``,
atomic on POSIX and Windows). A reader sees the old file or the new one,
never a part; on an error the temporary file is removed and the target is
untouched.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

TEMP_SUFFIX = ".tmp"


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write; on success it replaces ``path``.

    For writers that want a file name (``savefig``, a Rerun recording, ``np.savez``
    through an open handle). The parent directory is created if needed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        # mkstemp makes the file 0600; the finished file gets the modes of an
        # ordinary open() under the user's umask, like every other file.
        tmp.chmod(0o666 & ~current_umask())
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # the data is on disk before the name points at it
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def json_clean(value: Any) -> Any:
    """``value`` as plain JSON types: numpy scalars and arrays become Python numbers and lists,
    tuples lists, and NaN or ±inf ``None`` (JSON has no such numbers)."""
    if isinstance(value, dict):
        return {k: json_clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_clean(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_json(path: str | Path, data: Any, *, indent: int = 2) -> Path:
    """Write ``json_clean(data)`` as JSON to ``path`` atomically (strict JSON: no NaN); returns the path."""
    return write_atomic(path, json.dumps(json_clean(data), indent=indent, allow_nan=False) + "\n")
