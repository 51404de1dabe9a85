"""The per-parcel event table: what the simulation produces, what everything downstream reads.

One row per fed parcel. A parcel stands for ``count`` real particles of one
diameter and carries their whole mass ``mass_kg``. Times are seconds on the
run's clock; positions and velocities are world-frame (SPEC §2: x rear,
y throw side, z up, origin midway between the disc centres, ground z = -H),
except ``exit_vel_blade_mps``, which is the velocity *relative to the blade*
in the blade axes x″ y″ z″ of the blade the parcel left. Every float is NaN
where its event has not happened (yet); ``state`` says where the parcel is now.

State codes (``state``, int8):

==========  =====  =================================================
PENDING       0    fed but not yet released (in the pool / hopper)
ON_UNIT       1    released, on or about the throwing unit
AIRBORNE      2    left the unit, in flight
LANDED        3    on the ground; ``land_*`` set
LOST          4    gone without landing (left the domain)
REMOVED       5    taken out by a guard whose failure was its own (a squeezed,
                   sunk, too fast or tunnelled parcel); ``removal_*`` set
==========  =====  =================================================

Removal reasons (``removal_reason``, int8; :data:`REMOVAL_REASONS`): 0 none,
1 ``squeeze`` (deeper into another particle than ``solver.max_squeeze_ratio``),
2 ``penetration`` (deeper into steel or the ground than
``solver.max_penetration_ratio``), 3 ``energy`` (faster than the machine can
make it), 4 ``tunnelling`` (its centre crossed a blade or disc plate; the
removal's time and place are the crossing's).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from spreader_mj.config.files import atomic_path

PENDING = 0
ON_UNIT = 1
AIRBORNE = 2
LANDED = 3
LOST = 4
REMOVED = 5
STATE_NAMES = {PENDING: "pending", ON_UNIT: "on_unit", AIRBORNE: "airborne",
               LANDED: "landed", LOST: "lost", REMOVED: "removed"}
REMOVAL_REASONS = ("", "squeeze", "penetration", "energy", "tunnelling")
"""Names of the ``removal_reason`` codes (index = code; 0: not removed)."""

FORMAT_VERSION = 1

# name -> (dtype, trailing shape); the order is the on-disk and repr order.
_FIELDS: dict[str, tuple[type, tuple[int, ...]]] = {
    "disc": (np.int8, ()),
    "diameter_m": (np.float64, ()),
    "mass_kg": (np.float64, ()),
    "count": (np.float64, ()),
    "feed_time_s": (np.float64, ()),
    "first_contact_time_s": (np.float64, ()),
    "exit_time_s": (np.float64, ()),
    "exit_pos_m": (np.float64, (3,)),
    "exit_vel_mps": (np.float64, (3,)),
    "exit_vel_blade_mps": (np.float64, (3,)),
    "exit_angvel_radps": (np.float64, (3,)),
    "land_time_s": (np.float64, ()),
    "land_pos_m": (np.float64, (3,)),
    "state": (np.int8, ()),
    "removal_reason": (np.int8, ()),
    "removal_time_s": (np.float64, ()),
    "removal_pos_m": (np.float64, (3,)),
    "removal_speed_mps": (np.float64, ()),
}
# Fields a file written before they existed may lack; load_events fills them
# with their "not happened" value.
_OPTIONAL = ("exit_angvel_radps", "removal_reason", "removal_time_s", "removal_pos_m", "removal_speed_mps")


@dataclass
class Events:
    """Event table of N parcels: parallel numpy arrays, one row per parcel.

    Fields (N rows; "(N,3)" are world vectors unless said otherwise):

    - ``disc`` int8: +1 fed to disc_px (x = +Lp/2), -1 to disc_nx; 0 unassigned.
    - ``diameter_m``: sphere diameter of the parcel's particles.
    - ``mass_kg``: parcel mass, i.e. the real mass it stands for.
    - ``count``: number of real particles it stands for (float).
    - ``feed_time_s``: when it was fed (released toward the unit).
    - ``first_contact_time_s``: first contact with the throwing unit.
    - ``exit_time_s``, ``exit_pos_m`` (N,3), ``exit_vel_mps`` (N,3): when, where
      and how fast it left the unit (handed to the flight model).
    - ``exit_vel_blade_mps`` (N,3): velocity relative to the blade at exit, in
      blade axes x″ y″ z″.
    - ``exit_angvel_radps`` (N,3): angular velocity at exit (for Magnus lift);
      optional, NaN when not recorded.
    - ``land_time_s``, ``land_pos_m`` (N,3): when and where it hit the ground.
    - ``state`` int8: one of the module's state codes.
    - ``removal_reason`` int8, ``removal_time_s``, ``removal_pos_m`` (N,3),
      ``removal_speed_mps``: why (a :data:`REMOVAL_REASONS` code, 0 none), when,
      where and at what speed a guard removed the parcel (state REMOVED); optional.
    """

    disc: np.ndarray
    diameter_m: np.ndarray
    mass_kg: np.ndarray
    count: np.ndarray
    feed_time_s: np.ndarray
    first_contact_time_s: np.ndarray
    exit_time_s: np.ndarray
    exit_pos_m: np.ndarray
    exit_vel_mps: np.ndarray
    exit_vel_blade_mps: np.ndarray
    exit_angvel_radps: np.ndarray
    land_time_s: np.ndarray
    land_pos_m: np.ndarray
    state: np.ndarray
    removal_reason: np.ndarray
    removal_time_s: np.ndarray
    removal_pos_m: np.ndarray
    removal_speed_mps: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for name, (dtype, tail) in _FIELDS.items():
            a = np.asarray(getattr(self, name))
            if a.dtype != dtype:
                if np.issubdtype(dtype, np.integer) and a.size and not np.all(np.isfinite(a)):
                    raise ValueError(f"Events.{name} must be integer codes")
                a = a.astype(dtype)
            if n is None:
                n = a.shape[0] if a.ndim else -1
            if a.shape != (n, *tail):
                raise ValueError(f"Events.{name} has shape {a.shape}, expected {(n, *tail)}")
            setattr(self, name, a)

    def __len__(self) -> int:
        return int(self.disc.shape[0])

    @classmethod
    def allocate(cls, n: int) -> "Events":
        """N rows with nothing happened: floats NaN, ``disc`` 0, ``state`` PENDING."""
        if n < 0:
            raise ValueError(f"cannot allocate {n} rows")
        cols = {}
        for name, (dtype, tail) in _FIELDS.items():
            if np.issubdtype(dtype, np.integer):
                cols[name] = np.zeros((n, *tail), dtype=dtype)
            else:
                cols[name] = np.full((n, *tail), np.nan, dtype=dtype)
        cols["state"][:] = PENDING
        return cls(**cols)

    @classmethod
    def empty(cls) -> "Events":
        """A table with no rows."""
        return cls.allocate(0)

    @classmethod
    def concatenate(cls, parts: Iterable["Events"]) -> "Events":
        """Rows of ``parts`` one after the other (a new table; inputs untouched)."""
        parts = list(parts)
        if not parts:
            return cls.empty()
        return cls(**{name: np.concatenate([getattr(p, name) for p in parts])
                      for name in _FIELDS})

    def subset(self, index) -> "Events":
        """Rows selected by a boolean mask or integer index array (copies)."""
        index = np.asarray(index)
        if index.ndim != 1:
            raise ValueError("index must be one-dimensional")
        return Events(**{name: getattr(self, name)[index].copy() for name in _FIELDS})

    def copy(self) -> "Events":
        return Events(**{name: getattr(self, name).copy() for name in _FIELDS})

    def as_dict(self) -> dict[str, np.ndarray]:
        """``{field: array}`` in the table's field order (the arrays, not copies)."""
        return {name: getattr(self, name) for name in _FIELDS}

    def state_counts(self) -> dict[str, int]:
        """Number of parcels per state name."""
        return {label: int(np.count_nonzero(self.state == code))
                for code, label in STATE_NAMES.items()}


def concatenate(parts: Iterable[Events]) -> Events:
    """Module-level alias of :meth:`Events.concatenate`."""
    return Events.concatenate(parts)


def field_names() -> tuple[str, ...]:
    """Names of the table's columns, in order."""
    return tuple(_FIELDS)


def save_events(path: str | Path, events: Events) -> Path:
    """Write ``events`` to ``path`` as an uncompressed NPZ, atomically.

    (:func:`~spreader_mj.config.files.atomic_path`: a reader never sees half
    a file). The file holds one array per field plus ``format_version``.
    Returns the path.
    """
    path = Path(path)
    # A file handle: savez would append ".npz" to a temporary name without it.
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, format_version=np.int64(FORMAT_VERSION), **events.as_dict())
    return path


def load_events(path: str | Path) -> Events:
    """Read a table written by :func:`save_events`.

    Optional columns missing from older files are filled with their "not happened"
    value (NaN, reason 0); a missing
    required column or a newer format version raises ``ValueError``.
    """
    with np.load(Path(path), allow_pickle=False) as data:
        version = int(data["format_version"]) if "format_version" in data.files else 0
        if version > FORMAT_VERSION:
            raise ValueError(f"{path}: event format {version} is newer than this reader ({FORMAT_VERSION})")
        n = int(data["disc"].shape[0]) if "disc" in data.files else None
        cols = {}
        for name, (dtype, tail) in _FIELDS.items():
            if name in data.files:
                cols[name] = np.array(data[name], dtype=dtype)
            elif name in _OPTIONAL and n is not None:
                cols[name] = np.full((n, *tail), 0 if np.issubdtype(dtype, np.integer) else np.nan, dtype=dtype)
            else:
                raise ValueError(f"{path}: event table lacks column {name!r}")
    return Events(**cols)


def mirror_events(events: Events) -> Events:
    """Mirror image of the table in the central plane x = 0 (a new table).

    World positions and velocities change the sign of x; the angular velocity,
    an axial vector, mirrors as (wx, -wy, -wz) (:func:`mirror_angular_velocity`;
    e.g. disc_px's spin vector maps onto disc_nx's). ``disc`` changes sign
    (disc_px <-> disc_nx). ``exit_vel_blade_mps`` is unchanged because the
    mirrored disc's blade axes are the mirror images of the original's (SPEC
    §2), so a mirrored vector has the same components in them. Times, sizes,
    masses, counts and states are copied.
    """
    out = events.copy()
    for name in ("exit_pos_m", "exit_vel_mps", "land_pos_m", "removal_pos_m"):
        getattr(out, name)[:, 0] *= -1.0
    out.exit_angvel_radps = mirror_angular_velocity(out.exit_angvel_radps)
    out.disc = (-out.disc).astype(np.int8)
    return out


def mirror_angular_velocity(omega: np.ndarray) -> np.ndarray:
    """Mirror of an angular velocity (axial vector) in the plane x = 0: (wx, -wy, -wz)."""
    w = np.array(omega, dtype=float, copy=True)
    w[..., 1:] *= -1.0
    return w
