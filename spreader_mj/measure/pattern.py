"""The spread pattern on the field: deposit, transverse distribution, CV against working width.

The simulation runs in the machine's frame (SPEC §2: x rear, y throw side).
On the field the machine travels toward -x at ``v = operation.travel_speed_mps``;
its origin is at field x = -v·t at time t. A parcel that lands at the machine
point (x, y) at time t therefore lies at the field point (x - v·t, y): its
landing shifted by the distance the machine covered before it landed. The
flight itself is the simulated one, in air at rest relative to the machine
(the head wind of travel, v next to throws of 20-30 m/s, is not modelled).

Steady stream. The parcels fed in a steady window of feed times
[t0, t1) (length T) stand for the machine spreading steadily: the mass M they
put on the ground spreads along a track of length L = v·T, so

- the **deposit map** is their mass per m² on the field (kg/m²);
- the **transverse distribution** is d(y) = dM/dy / L, the mass per metre of
  track per metre across it, in kg/m² (×10⁴: kg/ha), the deposit of a steady
  stream of mass rate Q = M/T; ∫ d dy = Q / v;
- **trays** collect ``tray_length_m`` × ``tray_width_m`` of it each, in a row
  across the track at ``tray_spacing_m`` (default a continuous row of 0.5 m
  trays, the test-hall layout of ISO 5690-1 and EN 13739-2).

Both discs' parcels count; parcels that have not landed (still on the unit,
or lost) are counted apart and left out.

Overlapped bouts. Bouts W apart superpose the transverse distribution. The
machine throws to its right only (+y while it travels toward -x):

- **racetrack**: every bout is driven in the same direction, tramlines W
  apart, F(y) = Σ_k d(y - kW), which repeats every W;
- **to-and-fro**: after each headland turn the machine comes back the other
  way, and its pattern is the mirror image in its track, thrown to -y. A
  one-side machine then covers the field evenly only when each tramline is
  driven both ways: out with the pattern on the +y side, back with its mirror
  image on the -y side. So the bout offsets are 0 (the return bout on the same
  tramline, mirrored) and 2W (the next tramline), each bout accounting for W
  of field width: F(y) = Σ_k [d(y - 2kW) + d(2kW - y)]. F repeats every 2W and
  is symmetric about every tramline and every line midway between them, so
  one bout's width [0, W] holds each of its values. (Driving tramlines only W
  apart, alternately out and back, would lay the return pattern over the
  outgoing one and leave bare strips for a one-side machine.)

CV(W) is the coefficient of variation, in %, of the tray readings over one
bout's width [0, W] of the overlapped field (tramline at y = 0): n =
round(W / tray_spacing_m) trays, as in the test hall's overlapping of its tray
row; when W is not a multiple of the spacing the trays are spaced W/n. The
standard deviation is the sample one (n - 1), as ISO 5690-1 and EN 13739-2
compute it. Each reading sums whole parcels, so CV carries a sampling part
that a real stream of millions of particles does not: ``cv_sampling_pct``
estimates it (the parcels' own counting noise, √(Σ m²) per tray over the mean
reading); read a CV not well above it as an upper bound. The working width at
a limit is the largest W examined whose CV is at most the limit; the mean
application rate there is Q / (v·W).

Every function takes arrays and returns arrays or plain records; nothing here
reads or writes files.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from spreader_mj.config.params import Config, ParameterError, Pattern
from spreader_mj.sim.events import Events

TO_AND_FRO, RACETRACK = "to-and-fro", "racetrack"
DRIVINGS = (TO_AND_FRO, RACETRACK)
KG_PER_M2_TO_KG_PER_HA = 1e4

DEFINITIONS = {
    "spread_pattern": (
        "The pattern on the field of the parcels fed in the steady window (both discs), the machine "
        "travelling toward -x at operation.travel_speed_mps: a landing (x, y) at time t lies at field "
        "(x - v t, y). The transverse distribution is their landed mass per metre across per metre of "
        "track (track length v T for a window of length T). CV(W): sample CV of the tray readings "
        "(pattern.tray_*; default a continuous row of 0.5 m trays) over one bout's width of the overlapped "
        "field; racetrack: all bouts in one direction, tramlines W apart; to-and-fro: each tramline "
        "driven out and back, the return bout's pattern mirrored in the track, tramlines 2W apart. "
        "working_width_m: the largest W examined with CV <= the limit (limited_by_range: it is the "
        "largest W examined); application_rate_kgpha: landed mass rate / (W v) there; cv_sampling_pct: "
        "the part of the CV that the finite number of parcels alone gives."),
}


def driving_key(driving: str) -> str:
    """Record key of a driving: ``to_and_fro``, ``racetrack``."""
    return driving.replace("-", "_")


def limit_key(limit_pct: float) -> str:
    """Record key of a CV limit: 15 → ``cv_15pct``, 12.5 → ``cv_12_5pct``."""
    return f"cv_{limit_pct:g}pct".replace(".", "_")


def field_positions_m(*, land_pos_m: np.ndarray, land_time_s: np.ndarray, travel_speed_mps: float) -> np.ndarray:
    """(N, 2) field x, y of landings at machine points ``land_pos_m`` (N, 2 or 3) at times ``land_time_s`` (N,).

    The machine travels toward -x at ``travel_speed_mps`` from the field origin at t = 0.
    """
    xy = np.array(np.asarray(land_pos_m, float)[:, :2], copy=True)
    xy[:, 0] -= travel_speed_mps * np.asarray(land_time_s, float)
    return xy


def _edges(lo: float, hi: float, step: float) -> np.ndarray:
    """Edges at multiples of ``step`` covering [lo, hi] (the last edge strictly above hi)."""
    first = math.floor(lo / step)
    last = math.floor(hi / step) + 1
    return np.round(step * np.arange(first, last + 1, dtype=float), 9)


def transverse_distribution(*, y_m: np.ndarray, mass_kg: np.ndarray, track_length_m: float,
                            bin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Mass per metre across per metre of track of landings at ``y_m`` (N,), in strips of ``bin_m``.

    Returns (edges (B + 1,) m, deposit (B,) kg/m²); strip edges are multiples
    of ``bin_m``; ``sum(deposit) * bin_m * track_length_m`` is the total mass.
    """
    edges = _edges(float(np.min(y_m)), float(np.max(y_m)), bin_m)
    mass, _ = np.histogram(y_m, bins=edges, weights=mass_kg)
    return edges, mass / (bin_m * track_length_m)


def deposit_map(*, field_xy_m: np.ndarray, mass_kg: np.ndarray, cell_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass per m² on the field of landings at ``field_xy_m`` (N, 2), in square cells of ``cell_m``.

    Returns (x edges (X + 1,), y edges (Y + 1,), deposit (X, Y) kg/m²).
    """
    xe = _edges(float(field_xy_m[:, 0].min()), float(field_xy_m[:, 0].max()), cell_m)
    ye = _edges(float(field_xy_m[:, 1].min()), float(field_xy_m[:, 1].max()), cell_m)
    mass, _, _ = np.histogram2d(field_xy_m[:, 0], field_xy_m[:, 1], bins=(xe, ye), weights=mass_kg)
    return xe, ye, mass / cell_m ** 2


@dataclasses.dataclass(frozen=True)
class Trays:
    """A row of trays across the track: (K,) arrays, one per tray.

    ``from_m``/``to_m``: the tray's edges across the track; ``mass_kg``: what
    it collects (``length_m`` along the track of a steady stream);
    ``deposit_kgpm2``: its mean deposit.
    """

    from_m: np.ndarray
    to_m: np.ndarray
    mass_kg: np.ndarray
    deposit_kgpm2: np.ndarray
    length_m: float

    @property
    def centre_m(self) -> np.ndarray:
        return 0.5 * (self.from_m + self.to_m)


def tray_row(*, y_m: np.ndarray, mass_kg: np.ndarray, track_length_m: float, tray_width_m: float,
             tray_spacing_m: float, tray_length_m: float) -> Trays:
    """The trays of one pass: tray i spans ``i·spacing + (spacing ∓ width)/2``, every i the landings reach.

    A tray of ``tray_length_m`` along the track collects ``tray_length_m /
    track_length_m`` of the mass landing across its width.
    """
    first = math.floor(float(np.min(y_m)) / tray_spacing_m)
    last = math.floor(float(np.max(y_m)) / tray_spacing_m)
    i = np.arange(first, last + 1, dtype=float)
    lo = i * tray_spacing_m + 0.5 * (tray_spacing_m - tray_width_m)
    hi = lo + tray_width_m
    order = np.argsort(y_m, kind="stable")
    cum = np.concatenate([[0.0], np.cumsum(np.asarray(mass_kg, float)[order])])
    ys = np.asarray(y_m, float)[order]
    caught = cum[np.searchsorted(ys, hi, side="left")] - cum[np.searchsorted(ys, lo, side="left")]
    per_track_m = caught / track_length_m
    return Trays(from_m=lo, to_m=hi, mass_kg=per_track_m * tray_length_m,
                 deposit_kgpm2=per_track_m / tray_width_m, length_m=tray_length_m)


def overlapped_readings(*, y_m: np.ndarray, weight: np.ndarray, width_m: float, driving: str,
                        tray_width_m: float, tray_spacing_m: float) -> np.ndarray:
    """Sum of ``weight`` (N,) that each tray over one bout's width [0, W] collects in the overlapped field.

    Bouts as in the module docstring. Racetrack folds each landing to y mod W;
    to-and-fro to u = y mod 2W, mirrored to 2W - u beyond W (the return bout's
    mirror image), so each landing is read once per bout width. The n =
    round(W / tray_spacing_m) trays sit at spacing W/n, each ``tray_width_m``
    scaled alike. Returns (n,) sums (mass weights: kg per metre of track × the
    track length).
    """
    n = max(int(round(width_m / tray_spacing_m)), 1)
    cell = width_m / n
    y = np.asarray(y_m, float)
    if driving == RACETRACK:
        u = np.mod(y, width_m)
    elif driving == TO_AND_FRO:
        u = np.mod(y, 2 * width_m)
        u = np.where(u > width_m, 2 * width_m - u, u)
    else:
        raise ValueError(f"driving {driving!r}; allowed: {', '.join(DRIVINGS)}")
    j = np.minimum((u // cell).astype(np.int64), n - 1)
    offset = u - j * cell
    inside = np.abs(offset - 0.5 * cell) <= 0.5 * tray_width_m * cell / tray_spacing_m
    return np.bincount(j[inside], weights=np.asarray(weight, float)[inside], minlength=n)


def cv_against_width(*, y_m: np.ndarray, mass_kg: np.ndarray, widths_m: np.ndarray, driving: str,
                     tray_width_m: float, tray_spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """CV(W) in % of the overlapped tray readings for each width of ``widths_m`` (K,).

    Returns (cv (K,), cv_sampling (K,)): the sample CV (n - 1) of the n tray
    readings, and the CV that the parcels' counting noise alone gives,
    √(mean over trays of Σ m²) / mean reading.
    """
    m = np.asarray(mass_kg, float)
    cv = np.empty(len(widths_m))
    noise = np.empty(len(widths_m))
    for k, w in enumerate(widths_m):
        args = dict(y_m=y_m, width_m=float(w), driving=driving, tray_width_m=tray_width_m,
                    tray_spacing_m=tray_spacing_m)
        reading = overlapped_readings(weight=m, **args)
        mean = reading.mean()
        cv[k] = 100 * reading.std(ddof=1) / mean if mean > 0 else math.inf
        noise[k] = 100 * math.sqrt(overlapped_readings(weight=m * m, **args).mean()) / mean if mean > 0 else math.inf
    return cv, noise


def working_width_index(*, cv_pct: np.ndarray, limit_pct: float) -> int | None:
    """Index of the largest width whose CV is at most ``limit_pct`` (widths ascending), or None."""
    ok = np.flatnonzero(np.asarray(cv_pct) <= limit_pct)
    return int(ok[-1]) if len(ok) else None


def widths_from(pattern: Pattern) -> np.ndarray:
    """The widths of ``pattern.width_min_m:width_max_m:width_step_m`` (stop inclusive)."""
    count = int(math.floor((pattern.width_max_m - pattern.width_min_m) / pattern.width_step_m + 1e-9)) + 1
    return np.round(pattern.width_min_m + pattern.width_step_m * np.arange(count), 10)


@dataclasses.dataclass(frozen=True)
class SpreadPattern:
    """The pattern of one run's steady window (module docstring).

    Attributes:
      window_s: (t0, t1) feed times of the steady window.
      travel_speed_mps, track_length_m: v and L = v (t1 - t0).
      field_xy_m: (N, 2) field positions of the deposited parcels; mass_kg (N,) theirs.
      fed_kg, deposited_kg, not_landed_kg: mass fed in the window, landed, not (yet) landed.
      parcels: number of deposited parcels.
      set_feed_rate_kgps: feed.feed_rate_kgps of the run.
      bin_edges_m, transverse_kgpm2: the transverse distribution.
      trays: the single pass's tray row.
      map_x_edges_m, map_y_edges_m, map_kgpm2: the deposit map.
      widths_m: (K,) working widths examined; cv_pct, cv_sampling_pct: {driving: (K,)}.
      limits_pct: the CV limits.
      pattern: the parameters used.
    """

    window_s: tuple[float, float]
    travel_speed_mps: float
    track_length_m: float
    field_xy_m: np.ndarray
    mass_kg: np.ndarray
    fed_kg: float
    deposited_kg: float
    not_landed_kg: float
    parcels: int
    set_feed_rate_kgps: float
    bin_edges_m: np.ndarray
    transverse_kgpm2: np.ndarray
    trays: Trays
    map_x_edges_m: np.ndarray
    map_y_edges_m: np.ndarray
    map_kgpm2: np.ndarray
    widths_m: np.ndarray
    cv_pct: dict
    cv_sampling_pct: dict
    limits_pct: tuple[float, ...]
    pattern: Pattern

    @property
    def mass_rate_kgps(self) -> float:
        """Q: the deposited mass per second of feed."""
        return self.deposited_kg / (self.window_s[1] - self.window_s[0])

    def application_rate_kgpha(self, width_m: float) -> float:
        """Mean application rate Q / (v W) of bouts ``width_m`` apart, in kg/ha."""
        return KG_PER_M2_TO_KG_PER_HA * self.mass_rate_kgps / (self.travel_speed_mps * width_m)

    def at_limits(self, driving: str) -> dict:
        """{limit key: working_width_m, cv_pct and cv_sampling_pct there, application_rate_kgpha, limited_by_range}."""
        cv, noise, widths = self.cv_pct[driving], self.cv_sampling_pct[driving], self.widths_m
        out = {}
        for limit in self.limits_pct:
            k = working_width_index(cv_pct=cv, limit_pct=limit)
            out[limit_key(limit)] = {
                "working_width_m": None if k is None else float(widths[k]),
                "cv_pct": None if k is None else float(cv[k]),
                "cv_sampling_pct": None if k is None else float(noise[k]),
                "application_rate_kgpha": None if k is None else self.application_rate_kgpha(float(widths[k])),
                "limited_by_range": k is not None and k == len(widths) - 1}
        best = int(np.argmin(cv))
        out["cv_min_pct"] = float(cv[best])
        out["cv_min_width_m"] = float(widths[best])
        return out

    def headline(self) -> dict:
        """The figures ``run`` puts in summary.json under ``spread_pattern``."""
        return {"steady_window_s": {"start": self.window_s[0], "end": self.window_s[1]},
                "travel_speed_mps": self.travel_speed_mps,
                "parcels": self.parcels,
                "deposited_kg": self.deposited_kg,
                "not_landed_kg": self.not_landed_kg,
                "deposited_rate_kgps": self.mass_rate_kgps,
                "widths_m": {"min": float(self.widths_m[0]), "max": float(self.widths_m[-1])},
                **{driving_key(d): self.at_limits(d) for d in self.cv_pct}}


def spread_pattern(events: Events, *, window_s: tuple[float, float], config: Config,
                   widths_m: np.ndarray | None = None, drivings: tuple[str, ...] = DRIVINGS) -> SpreadPattern:
    """The spread pattern of the parcels of ``events`` fed in ``window_s`` = [t0, t1).

    Args:
      events: a run's event table; parcels with a landing (finite ``land_time_s``) are deposited.
      window_s: the steady window of feed times, seconds.
      config: the run's parameters: ``operation.travel_speed_mps``,
        ``feed.feed_rate_kgps`` and the ``pattern`` section.
      widths_m: working widths to examine, m (default: the ``pattern`` range).
      drivings: any of :data:`DRIVINGS`.

    Raises:
      ParameterError: zero travel speed, an empty window, no landed parcel fed
        in it, widths under two tray spacings, or widths all at least as wide
        as the pattern (neighbouring bouts would not overlap).
    """
    p, v = config.pattern, float(config.operation.travel_speed_mps)
    if not v > 0:
        raise ParameterError(f"operation.travel_speed_mps = {v!r}: the spread pattern needs a moving machine; "
                             f"allowed: > 0")
    t0, t1 = (float(t) for t in window_s)
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise ParameterError(f"steady window [{t0:g}, {t1:g}) s is empty; it needs end > start")
    for d in drivings:
        if d not in DRIVINGS:
            raise ParameterError(f"driving {d!r}; allowed: {', '.join(DRIVINGS)}")
    widths = widths_from(p) if widths_m is None else np.asarray(widths_m, float)
    widths = np.unique(widths)
    if not len(widths) or widths[0] < 2 * p.tray_spacing_m:
        raise ParameterError(f"working widths from {widths[0] if len(widths) else float('nan'):g} m: allowed "
                             f">= 2 * pattern.tray_spacing_m = {2 * p.tray_spacing_m:g} m (two trays per bout)")
    fed = (events.feed_time_s >= t0) & (events.feed_time_s < t1)
    landed = fed & np.isfinite(events.land_time_s) & np.all(np.isfinite(events.land_pos_m[:, :2]), axis=1)
    if not landed.any():
        raise ParameterError(f"no parcel fed in the steady window [{t0:g}, {t1:g}) s has landed: "
                             f"there is no pattern ({int(fed.sum())} fed)")
    mass = events.mass_kg[landed].astype(float)
    xy = field_positions_m(land_pos_m=events.land_pos_m[landed], land_time_s=events.land_time_s[landed],
                           travel_speed_mps=v)
    y = xy[:, 1]
    extent = float(y.max() - y.min())
    if widths[0] >= extent:
        raise ParameterError(f"working widths {widths[0]:g}-{widths[-1]:g} m lie outside the pattern: its "
                             f"{int(landed.sum())} landings span {extent:.2f} m across the track, so neighbouring bouts would "
                             f"not overlap; allowed: widths starting below {extent:.2f} m")
    track = v * (t1 - t0)
    edges, transverse = transverse_distribution(y_m=y, mass_kg=mass, track_length_m=track, bin_m=p.bin_m)
    trays = tray_row(y_m=y, mass_kg=mass, track_length_m=track, tray_width_m=p.tray_width_m,
                     tray_spacing_m=p.tray_spacing_m, tray_length_m=p.tray_length_m)
    xe, ye, grid = deposit_map(field_xy_m=xy, mass_kg=mass, cell_m=p.map_cell_m)
    cv, noise = {}, {}
    for d in drivings:
        cv[d], noise[d] = cv_against_width(y_m=y, mass_kg=mass, widths_m=widths, driving=d,
                                           tray_width_m=p.tray_width_m, tray_spacing_m=p.tray_spacing_m)
    fed_kg = float(events.mass_kg[fed].sum())
    deposited = float(mass.sum())
    return SpreadPattern(window_s=(t0, t1), travel_speed_mps=v, track_length_m=track, field_xy_m=xy,
                         mass_kg=mass, fed_kg=fed_kg, deposited_kg=deposited, not_landed_kg=fed_kg - deposited,
                         parcels=int(landed.sum()), set_feed_rate_kgps=float(config.feed.feed_rate_kgps),
                         bin_edges_m=edges, transverse_kgpm2=transverse, trays=trays, map_x_edges_m=xe,
                         map_y_edges_m=ye, map_kgpm2=grid, widths_m=widths, cv_pct=cv, cv_sampling_pct=noise,
                         limits_pct=tuple(float(limit) for limit in p.cv_limits_pct), pattern=p)
