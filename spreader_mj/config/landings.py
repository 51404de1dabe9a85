"""Measured landing sets: the states in which a full machine's feed arrives at each disc.

A *landing set* is what the resampling inlet of the ``single``/``dual`` scenes
draws from (``feed.landings_file``, :func:`spreader_mj.sim.feeding.plan_feed`).
The ``full`` scene writes one (``feed_landings.npz`` in its run directory):
every unit parcel's position and velocity at the moment the full scene hands
it from its ballistic fall to MuJoCo, within ``hopper.INSERT_MARGIN_M`` (3 cm)
of a disc's bladed volume. That is the full scene's own inlet: below it both
scenes simulate the same physics, so releasing resampled states there feeds a
cheap scene as the hopper feeds the unit. (The state one round before the
first contact, ``landing_records`` in ``feed_measured.json``, would not do:
it is taken where a blade is about to strike, so it carries the blades' phase
at that moment, which a release at an arbitrary time does not have.)

States are stored in the axes of the disc they arrived at (SPEC §2,
:func:`spreader_mj.machine.frames.disc_axes`), relative to its centre: the −x disc's
axes are the +x disc's mirror image, so a state measured on one disc, put in
the other's axes, is its mirror image — a set measured on ``px`` feeds
``nx`` too.

File format (``numpy.savez_compressed``), N states:

=================  ======  ====================================================
``pos_disc_m``     (N, 3)  position (x′ height above the face, y′, z′) from the disc centre
``vel_disc_mps``   (N, 3)  velocity in x′, y′, z′
``disc``           (N,)    +1 (``disc_px``) or −1 (``disc_nx``): where it was measured
``diameter_m``     (N,)    sphere diameter (one of the run's size classes)
``mass_kg``        (N,)    real mass it stands for (the resampling weight)
``time_s``         (N,)    when it arrived, after the measured run's spreading start (the baffle's opening)
``window_s``       (2,)    [start, end) of the steady feed, same clock: the states the steady inlet resamples
``version``        ()      :data:`FORMAT_VERSION`
=================  ======  ====================================================

A full run's set holds every arrival of the run; the inlet either resamples
the steady window's states at a constant rate, or replays every state at its
measured time (``feed.landings_timing``).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from spreader_mj.config.files import atomic_path
from spreader_mj.config.shipped import resolve_landings_path

FORMAT_VERSION = 1
RUN_COPY = "landings.npz"
"""Name of the copy of the landing set a run resampled in its run directory (its config.toml names it)."""
DEFAULT_LANDINGS = "configs/full_feed_landings.npz"
"""The default ``feed.landings_file``: the set shipped in ``spreader_mj/configs/``, which this name
finds wherever no such file exists (``shipped.resolve_landings_path``)."""
FIELDS = {"pos_disc_m": 2, "vel_disc_mps": 2, "disc": 1, "diameter_m": 1, "mass_kg": 1, "time_s": 1}
"""Array name -> number of dimensions."""


@dataclasses.dataclass(frozen=True)
class LandingSet:
    """A landing set in memory (attributes as the file's arrays, see the module docstring)."""

    pos_disc_m: np.ndarray
    vel_disc_mps: np.ndarray
    disc: np.ndarray
    diameter_m: np.ndarray
    mass_kg: np.ndarray
    time_s: np.ndarray
    window_s: np.ndarray

    @property
    def size(self) -> int:
        return len(self.disc)

    def for_disc(self, side: int) -> "LandingSet":
        """The states measured on disc ``side``, or, if it has none, the other disc's (mirrored by the axes)."""
        rows = self.disc == side
        return self.subset(rows if rows.any() else np.ones(self.size, bool))

    def steady(self) -> "LandingSet":
        """The states that arrived inside the steady window."""
        return self.subset((self.time_s >= self.window_s[0]) & (self.time_s < self.window_s[1]))

    def subset(self, rows) -> "LandingSet":
        return LandingSet(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)
                             if f.name != "window_s"}, window_s=self.window_s)


def write_landings(path: str | Path, landings: LandingSet) -> None:
    """Write ``landings`` to ``path`` (npz, compressed), atomically."""
    # A file handle: savez would append ".npz" to a temporary name without it.
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, version=np.int64(FORMAT_VERSION),
                            **{f.name: getattr(landings, f.name) for f in dataclasses.fields(landings)})


def read_landings(path: str | Path) -> LandingSet:
    """Read and check a landing set.

    Raises:
      ValueError: the file is missing, unreadable, of another format version,
        lacks an array, has arrays of inconsistent shapes, non-finite values,
        a disc other than ±1, non-positive diameters or masses, or no states.
    """
    p = resolve_landings_path(path)
    if not p.is_file():
        raise ValueError(f"{p} does not exist")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # a corrupt zip, not an npz, ...
        raise ValueError(f"{p} is not a landing set (.npz): {exc}") from None
    version = arrays.get("version")
    if version is None or version.shape != () or int(version) != FORMAT_VERSION:
        raise ValueError(f"{p} is not a landing set of format version {FORMAT_VERSION}")
    missing = [k for k in FIELDS if k not in arrays]
    if missing:
        raise ValueError(f"{p} lacks the arrays {', '.join(missing)}")
    n = len(arrays["disc"]) if arrays["disc"].ndim == 1 else -1
    for name, ndim in FIELDS.items():
        a = arrays[name]
        shape_ok = a.ndim == ndim and len(a) == n and (ndim == 1 or a.shape[1] == 3)
        if not shape_ok:
            raise ValueError(f"{p}: {name} has shape {a.shape}; expected ({n}{', 3' if ndim == 2 else ''})")
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise ValueError(f"{p}: {name} holds non-finite or non-numeric values")
    if n < 1:
        raise ValueError(f"{p} holds no states")
    window = arrays.get("window_s")
    if window is None or window.shape != (2,) or not np.all(np.isfinite(window)) or not window[0] < window[1]:
        raise ValueError(f"{p}: window_s must be [start, end) with start < end")
    if not np.any((arrays["time_s"] >= window[0]) & (arrays["time_s"] < window[1])):
        raise ValueError(f"{p}: no state arrived inside window_s")
    if not np.all(np.isin(arrays["disc"], (1, -1))):
        raise ValueError(f"{p}: disc must be +1 (disc_px) or -1 (disc_nx)")
    for name in ("diameter_m", "mass_kg"):
        if np.any(arrays[name] <= 0):
            raise ValueError(f"{p}: {name} must be positive")
    return LandingSet(pos_disc_m=arrays["pos_disc_m"].astype(float), vel_disc_mps=arrays["vel_disc_mps"].astype(float),
                      disc=arrays["disc"].astype(int), diameter_m=arrays["diameter_m"].astype(float),
                      mass_kg=arrays["mass_kg"].astype(float), time_s=arrays["time_s"].astype(float),
                      window_s=window.astype(float))


def landings_digest(path: str | Path) -> str:
    """The sha256 of a landing set file's bytes: what identifies the set wherever a copy of it lies."""
    return hashlib.sha256(resolve_landings_path(path).read_bytes()).hexdigest()


def landing_record(path: str | Path, *, source: str | None = None) -> dict:
    """summary.json's ``feed_landings``: which landing set a run resampled, with its content hash;
    ``source`` is how the configuration named it (default: ``path``)."""
    landings = read_landings(path)
    return {"source": str(path) if source is None else source, "file": RUN_COPY, "sha256": landings_digest(path),
            "states": landings.size,
            "states_per_disc": {"px": int(np.sum(landings.disc == 1)), "nx": int(np.sum(landings.disc == -1))},
            "definition": ("The measured arrival states (spreader_mj.config.landings) the inlets resampled; file is the "
                           "copy in this run directory, sha256 the hash of its bytes.")}
