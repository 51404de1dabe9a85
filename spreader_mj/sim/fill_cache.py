"""A cache of filled hoppers: the full scene's fill computed once per hopper and material.

The ``full`` scene fills its hopper behind the closed baffle before anything
reaches the discs (:meth:`~spreader_mj.sim.hopper.HopperRun._fill_alone`);
that fill does not depend on τ, the disc speed or anything else of the unit,
yet it is most of a short full run's cost. Its end state is kept here,
content-addressed by exactly what the fill depends on (:func:`fill_key`), and
every run or sweep point with the same key continues from it bit for bit.

Where: ``$SPREADER_MJ_CACHE/fills`` when the environment variable is set,
else ``~/.cache/spreader-mj/fills``; ``SPREADER_MJ_CACHE=off`` turns the cache
off (every run fills afresh). A ``cache_dir`` argument overrides both.

An entry ``KEY.fill`` is one header line of JSON (format, key, SHA-256 and
length of the payload) and the payload, a pickle of the state. It is written
to a temporary file and renamed (:func:`~spreader_mj.config.files.atomic_path`),
so a reader never sees part of one; a lock file (``KEY.lock``, ``flock``)
makes concurrent sweep workers that need the same fill compute it once (where
there is no ``flock`` they compute it twice, each writing a whole entry). An
entry whose header, key, format, length or checksum does not match, or that
does not unpickle, is not used: the fill is computed again and the entry
replaced. The payload is a pickle: the cache directory must be the user's own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import pickle
from pathlib import Path
from typing import Any, Iterator

import mujoco
import numpy as np

import spreader_mj
from spreader_mj.config.files import atomic_path
from spreader_mj.config.params import Config

FORMAT_VERSION = 2
"""Bump when the cached state's content or meaning changes: older entries then miss."""
ENV_VAR = "SPREADER_MJ_CACHE"
"""Environment variable naming the cache root (``off``: no cache)."""
OFF = "off"
SUFFIX = ".fill"

try:
    import fcntl
except ImportError:  # no flock (Windows): concurrent workers compute the fill twice, safely
    fcntl = None


def cache_dir(cache_dir: str | Path | None = None) -> Path | None:
    """The directory of fill entries, or None when the cache is off (see the module's docstring)."""
    if cache_dir is not None:
        return Path(cache_dir)
    root = os.environ.get(ENV_VAR)
    if root is not None and root.strip().lower() == OFF:
        return None
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "spreader-mj"
    return base / "fills"


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of this package's Python sources (hex).

    The package's version is not bumped with every change, so an entry made by
    other code would otherwise be trusted: any change to a ``.py`` file of the
    package makes every entry stale.
    """
    root = Path(spreader_mj.__file__).parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode("utf-8") + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def fill_key(config: Config, *, start_s: float, round_s: float, end_s: float) -> tuple[str, dict]:
    """Content address of the fill of ``config`` from ``start_s`` to ``end_s`` in rounds of ``round_s`` (s).

    What the fill depends on: the hopper, material and contact sections whole
    (the pile's model, its contacts and the conveyor's belt friction), the
    feed's rate and parcel count per second (the parcels' mass, via the
    layout), the seed (the generation's and the size classes' draws), the
    duration as far as it cuts the fill short, the unit's round (the fill's
    outlet checks and records fall on round boundaries), the package's version
    and sources (:func:`code_digest`), the entry's format and MuJoCo's
    version. Not τ, the disc speed,
    the flight model, camera, pattern or measurement. Returns (hex SHA-256,
    the keyed values).
    """
    parts = {
        "format": FORMAT_VERSION, "package": spreader_mj.__version__, "code": code_digest(),
        "mujoco": mujoco.__version__,
        "hopper": dataclasses.asdict(config.hopper), "material": dataclasses.asdict(config.material),
        "contact": dataclasses.asdict(config.contact),
        "feed": {"feed_rate_kgps": config.feed.feed_rate_kgps, "parcels_per_second": config.feed.parcels_per_second},
        "fill_s": min(config.hopper.fill_time_s, config.run.duration_s),
        "seed": config.run.seed, "start_s": start_s, "round_s": round_s, "end_s": end_s,
    }
    # repr keeps every float's bits; sorted keys make the text independent of field order
    text = json.dumps(parts, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode("utf-8")).hexdigest(), parts


def entry_path(directory: Path, key: str) -> Path:
    return directory / f"{key}{SUFFIX}"


def load(directory: Path, key: str) -> Any | None:
    """The state stored under ``key``, or None when it is missing, stale or corrupt (never trusted)."""
    path = entry_path(directory, key)
    try:
        with open(path, "rb") as f:
            header = json.loads(f.readline())
            payload = f.read()
        if (header.get("format") != FORMAT_VERSION or header.get("key") != key
                or header.get("bytes") != len(payload)
                or header.get("sha256") != hashlib.sha256(payload).hexdigest()):
            return None
        return pickle.loads(payload)
    except (OSError, ValueError, pickle.UnpicklingError, EOFError, AttributeError, TypeError, ImportError):
        return None


def store(directory: Path, key: str, state: Any) -> Path:
    """Write ``state`` under ``key`` atomically; returns the entry's path."""
    payload = pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)
    header = {"format": FORMAT_VERSION, "key": key, "bytes": len(payload),
              "sha256": hashlib.sha256(payload).hexdigest()}
    path = entry_path(directory, key)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(json.dumps(header).encode("utf-8") + b"\n")
            f.write(payload)
    return path


def _public_values(d: mujoco.MjData) -> dict[str, Any]:
    """Every public array and number of ``d`` (copies)."""
    out = {}
    for name in dir(d):
        if name.startswith("_"):
            continue
        value = getattr(d, name)
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
        elif isinstance(value, (int, float)):  # bool too: the flg_* flags
            out[name] = value
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


def freeze_data(d: mujoco.MjData) -> dict:
    """``d`` as picklable values that :func:`thaw_data` turns back into an identical MjData.

    MuJoCo's own pickle of an MjData drops some numbers (4.0.1: the awake counts
    ``ntree_awake``, ``nbody_awake``, ``nv_awake`` of sleeping); a pile that
    sleeps then never wakes when the baffle opens. Whatever public array or
    number the pickle does not bring back is kept beside it ("extras", found by
    comparing a trial unpickle), so a later MuJoCo that drops other numbers is
    covered too. The contact, solver, timer and warning lists are not arrays:
    they ride in the pickle (checked by the tests for the contacts).
    """
    blob = pickle.dumps(d, protocol=pickle.HIGHEST_PROTOCOL)
    trial = pickle.loads(blob)
    have, back = _public_values(d), _public_values(trial)
    extras = {}
    for name, value in have.items():
        if not _same(value, back.get(name)):
            try:
                _put(trial, name, value)
            except AttributeError:  # read-only: not state (``signature``, the model's checksum)
                continue
            extras[name] = value
    return {"mjdata": blob, "extras": extras}


def _put(d: mujoco.MjData, name: str, value: Any) -> None:
    if isinstance(value, np.ndarray):
        getattr(d, name)[...] = value
    else:
        setattr(d, name, value)


def thaw_data(frozen: dict) -> mujoco.MjData:
    """The MjData of :func:`freeze_data`."""
    d = pickle.loads(frozen["mjdata"])
    for name, value in frozen["extras"].items():
        _put(d, name, value)
    return d


@contextlib.contextmanager
def locked(directory: Path, key: str) -> Iterator[None]:
    """Hold ``KEY.lock`` exclusively (blocking) while the fill of ``key`` is computed and stored."""
    directory.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield
        return
    with open(directory / f"{key}.lock", "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
