"""The spread pattern of a run directory: read it, and write ``pattern.json``, ``transverse.csv``, ``pattern.png``.

A run directory holds a pattern when its ``summary.json`` names the steady
window (``steady_window_s`` {start, end}, feed times in seconds, or the one
its ``spread_pattern`` used) and its ``events.npz`` has landings; a directory
from an older version has no window and is refused. Every check happens before anything is written; the
three files are each written under a temporary name and renamed into place,
``pattern.json`` last.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np

from spreader_mj.config.files import atomic_path
from spreader_mj.config.params import Config, ParameterError, load_config
from spreader_mj.measure.pattern import DEFINITIONS, KG_PER_M2_TO_KG_PER_HA as HA, SpreadPattern, driving_key
from spreader_mj.sim.events import Events, load_events
from spreader_mj.study.rundir import COMPLETE_MARKER

PATTERN_JSON, TRANSVERSE_CSV, PATTERN_PNG = "pattern.json", "transverse.csv", "pattern.png"
OLDER_VERSION = ("from an older version of spreader-mj, which landed only the parcels that reached the ground "
                 "before the run ended: rerun it")


def read_run(run_dir: str | Path, *, overrides: dict | None = None) -> tuple[Events, Config, tuple[float, float]]:
    """The event table, the parameters (config.toml ← ``overrides``) and the steady window of a run directory.

    Raises:
      ParameterError: the directory is not a complete run, or it has no steady
        window or no landings (an older version).
    """
    run = Path(run_dir)
    if not (run / COMPLETE_MARKER).is_file() or not (run / "events.npz").is_file():
        raise ParameterError(f"RUN_DIR {run} is not a complete run directory (no {COMPLETE_MARKER} or events.npz)")
    window = run_window(json.loads((run / COMPLETE_MARKER).read_text()))
    if window is None:
        raise ParameterError(f"RUN_DIR {run}: summary.json has no steady_window_s: the run is {OLDER_VERSION}")
    try:
        events = load_events(run / "events.npz")
    except ValueError as exc:
        raise ParameterError(f"RUN_DIR {run}: events.npz is unreadable ({exc})") from None
    if not np.isfinite(events.land_time_s).any():
        raise ParameterError(f"RUN_DIR {run}: events.npz has no landings: the run is {OLDER_VERSION}")
    config = load_config(run / "config.toml", overrides=overrides)
    return events, config, window


def run_window(summary: dict) -> tuple[float, float] | None:
    """The steady window (start, end) of feed times, s, of a run's summary.json, or None (an older version).

    summary.json's ``steady_window_s`` where the run wrote one (the window of
    every stream metric), else the window its ``spread_pattern`` used.
    """
    for window in (summary.get("steady_window_s"), (summary.get("spread_pattern") or {}).get("steady_window_s")):
        if isinstance(window, dict) and all(isinstance(window.get(k), (int, float)) for k in ("start", "end")):
            return float(window["start"]), float(window["end"])
    return None


def pattern_record(sp: SpreadPattern) -> dict:
    """``pattern.json``: the headline figures, CV(W) of each driving, the trays and the deposit map's extent."""
    p = sp.pattern
    t = sp.trays
    record = {
        "headline": sp.headline(),
        "steady_window_s": {"start": sp.window_s[0], "end": sp.window_s[1]},
        "travel_speed_mps": sp.travel_speed_mps,
        "track_length_m": sp.track_length_m,
        "mass_kg": {"fed_in_window": sp.fed_kg, "deposited": sp.deposited_kg, "not_landed": sp.not_landed_kg},
        "parcels": sp.parcels,
        "deposited_rate_kgps": sp.mass_rate_kgps,
        "set_feed_rate_kgps": sp.set_feed_rate_kgps,
        "transverse": {"file": TRANSVERSE_CSV, "bin_m": p.bin_m,
                       "peak_kgpha": float(sp.transverse_kgpm2.max() * HA),
                       "y_range_m": [float(sp.bin_edges_m[0]), float(sp.bin_edges_m[-1])]},
        "trays": {"width_m": p.tray_width_m, "spacing_m": p.tray_spacing_m, "length_m": p.tray_length_m,
                  "from_m": t.from_m.tolist(), "to_m": t.to_m.tolist(), "mass_kg": t.mass_kg.tolist(),
                  "deposit_kgpha": (t.deposit_kgpm2 * HA).tolist()},
        "deposit_map": {"cell_m": p.map_cell_m,
                        "x_range_m": [float(sp.map_x_edges_m[0]), float(sp.map_x_edges_m[-1])],
                        "y_range_m": [float(sp.map_y_edges_m[0]), float(sp.map_y_edges_m[-1])],
                        "peak_kgpha": float(sp.map_kgpm2.max() * HA),
                        "mass_kg": float(sp.map_kgpm2.sum() * p.map_cell_m ** 2)},
        "widths_m": sp.widths_m.tolist(),
        "cv_pct": {driving_key(d): [_finite(v) for v in cv] for d, cv in sp.cv_pct.items()},
        "cv_sampling_pct": {driving_key(d): [_finite(v) for v in cv] for d, cv in sp.cv_sampling_pct.items()},
        "pattern_parameters": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(p).items()},
        "definitions": DEFINITIONS,
    }
    return record


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def transverse_csv(sp: SpreadPattern) -> str:
    """``transverse.csv``: one row per strip (``kind`` = strip) and per tray (``kind`` = tray).

    Columns: y_from_m, y_to_m, kg_per_m_track (mass per metre of track),
    kg_per_m2 and kg_per_ha (deposit of one pass), tray_mass_kg (trays only).
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["kind", "y_from_m", "y_to_m", "kg_per_m_track", "kg_per_m2", "kg_per_ha", "tray_mass_kg"])
    e, d = sp.bin_edges_m, sp.transverse_kgpm2
    for lo, hi, dep in zip(e[:-1], e[1:], d):
        w.writerow(["strip", repr(float(lo)), repr(float(hi)), repr(float(dep * (hi - lo))), repr(float(dep)),
                    repr(float(dep * HA)), ""])
    t = sp.trays
    for lo, hi, dep, m in zip(t.from_m, t.to_m, t.deposit_kgpm2, t.mass_kg):
        w.writerow(["tray", repr(float(lo)), repr(float(hi)), repr(float(dep * (hi - lo))), repr(float(dep)),
                    repr(float(dep * HA)), repr(float(m))])
    return buf.getvalue()


def write_pattern_files(run_dir: str | Path, sp: SpreadPattern, *, title: str = "") -> dict:
    """Write the three files into ``run_dir``; returns pattern.json's record.

    Everything is made in memory first; each file then goes to a temporary
    name beside its final one (:func:`~spreader_mj.config.files.atomic_path`),
    and only when all three are written are they renamed, ``pattern.json``
    last (the first context entered is the last to leave).
    """
    from spreader_mj.measure.pattern_plot import pattern_png

    run = Path(run_dir)
    record = pattern_record(sp)
    contents = [(PATTERN_JSON, (json.dumps(record, indent=2, allow_nan=False) + "\n").encode()),
                (TRANSVERSE_CSV, transverse_csv(sp).encode()), (PATTERN_PNG, pattern_png(sp, title=title))]
    with contextlib.ExitStack() as stack:
        for name, data in contents:
            stack.enter_context(atomic_path(run / name)).write_bytes(data)
    return record
