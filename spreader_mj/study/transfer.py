"""Run directories across a cluster with no shared disk: made on the worker, packed, checked, unpacked.

A Dask worker on a cloud cluster does not see the client's ``--out``; what it
wrote there would stay on the worker. The client therefore leaves a marker
file with a random token in its ``runs/`` directory (:func:`visibility_marker`).
A worker that finds the marker with its token writes the run directory in
place, as on one machine or an NFS cluster. One that does not makes the run
in a scratch directory of its own, packs what it produced (the complete
directory or ``NAME.failed``) as a tar archive with its SHA-256, and returns
it in the run's record (:func:`execute_anywhere`); the client checks the sum
and unpacks it under its ``runs/`` (:func:`unpack_run`) through
:func:`~spreader_mj.study.rundir.staged_directory`, so a run directory still
appears only when whole.
"""

from __future__ import annotations

import hashlib
import io
import re
import secrets
import shutil
import tarfile
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping

from spreader_mj.study.rundir import FAILED_SUFFIX, staged_directory

MARKER_PREFIX = ".client-visible."
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


def visibility_marker(runs_dir: Path) -> tuple[Path, str]:
    """Write ``runs_dir/.client-visible.<token>`` holding the token; returns (path, token).

    Markers of earlier, killed sweeps are removed first.
    """
    for stale in runs_dir.glob(MARKER_PREFIX + "*"):
        stale.unlink(missing_ok=True)
    token = secrets.token_hex(16)
    path = runs_dir / f"{MARKER_PREFIX}{token}"
    path.write_text(token)
    return path, token


def sees_client_disk(marker: str | Path, token: str) -> bool:
    """Whether this process sees the client's marker file with the client's token."""
    try:
        return Path(marker).read_text() == token
    except OSError:
        return False


def pack_run(path: Path) -> dict[str, Any]:
    """``{"name", "sha256", "data", "files"}``: the directory ``path`` as an uncompressed tar
    (its large files, events.npz and recording.rrd, are compressed already)."""
    buf = io.BytesIO()
    files = 0
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for item in sorted(path.rglob("*")):
            tar.add(item, arcname=str(item.relative_to(path)), recursive=False)
            files += item.is_file()
    data = buf.getvalue()
    return {"name": path.name, "sha256": hashlib.sha256(data).hexdigest(), "data": data, "files": files}


def unpack_run(packed: Mapping[str, Any], runs_dir: Path) -> Path:
    """Check a :func:`pack_run` archive and unpack it as ``runs_dir/<name>``; returns that path.

    Raises:
      ValueError: the checksum does not match, the name is not a run
        directory's, or a member would land outside the directory.
    """
    data, name = packed["data"], str(packed["name"])
    if hashlib.sha256(data).hexdigest() != packed["sha256"]:
        raise ValueError(f"run {name}: the packed directory's SHA-256 does not match; it was damaged in transit")
    if not _NAME.match(name):
        raise ValueError(f"packed run name {name!r} is not a run directory's name")
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        with staged_directory(runs_dir / name) as tmp:
            tar.extractall(tmp, filter="data")  # "data": no absolute paths, links out or devices
    if name.endswith(FAILED_SUFFIX):  # a failed run never leaves a complete-looking directory beside it
        shutil.rmtree(runs_dir / name.removesuffix(FAILED_SUFFIX), ignore_errors=True)
    return runs_dir / name


def execute_anywhere(task: Mapping[str, Any], *, execute_run: Callable[[Mapping[str, Any]], dict]) -> dict:
    """Worker entry point for a cluster: ``execute_run`` (the sweep's,
    :func:`~spreader_mj.study.sweep.execute_run`, passed in so that this module does not import
    the sweep that imports it) in place when this worker sees the client's disk, else in a
    scratch directory, returned packed.

    ``task`` is execute_run's plus ``"marker"`` and ``"token"`` (:func:`visibility_marker`).
    The record then carries ``"packed"`` (:func:`pack_run`) and names the client's paths.
    """
    if sees_client_disk(task["marker"], task["token"]):
        return execute_run(task)
    client_out = Path(task["out"])
    with tempfile.TemporaryDirectory(prefix="spreader-mj-worker-") as scratch:
        local = Path(scratch) / client_out.name
        record = execute_run({**task, "out": str(local)})
        for made in (local, local.with_name(local.name + FAILED_SUFFIX)):
            if made.is_dir():
                record["packed"] = pack_run(made)
                break
        for key in ("message", "failed_dir", "traceback"):  # say where the client will find it
            if isinstance(record.get(key), str):
                record[key] = record[key].replace(str(local), str(client_out))
    return record
