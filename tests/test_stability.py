"""Stability on stiff and extreme cases (``tools/stability.py``): the CI subset and, marked slow, every case.

Each case either completes holding its invariants — mass balance lost exactly 0,
disc speed within 0.5 %, finite events, no energy made on the frictionless blade —
or stops with a named guard and a diagnosis. ``docs/stability.md`` has the table.
The CI subset runs 0.12 s of each quick case (~1 s CPU each).
"""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from spreader_mj.sim import events as ev

_PATH = Path(__file__).resolve().parent.parent / "tools" / "stability.py"
_spec = importlib.util.spec_from_file_location("stability_tool", _PATH)
stability = importlib.util.module_from_spec(_spec)
sys.modules["stability_tool"] = stability
_spec.loader.exec_module(stability)

QUICK = [c for c in stability.CASES if c.quick]
ALL = list(stability.CASES)


def _check(row, case):
    assert row["verdict"] != "FAIL", row
    assert row["outcome"] in ("completed", "stopped")
    assert row["finite"], row["finite_note"]
    assert row["mass_lost_kg"] == 0.0
    assert math.isfinite(row["max_penetration_ratio"]) and math.isfinite(row["max_squeeze_ratio"])
    for label in ("small", "large"):
        drift = row[f"energy_drift_{label}"]
        assert not drift > stability.ENERGY_DRIFT_TOL, (label, drift)
        if not math.isfinite(drift):  # the probe itself stopped: by a named guard, never silently
            assert row[f"energy_probe_{label}"].startswith("guard:"), row[f"energy_probe_{label}"]
    if row["outcome"] == "completed":
        # The penetration guard watches these overlaps: a run it let finish stayed within its limits.
        solver = stability.case_config(case).solver
        assert row["max_penetration_ratio"] <= solver.max_penetration_ratio
        assert row["max_squeeze_ratio"] <= solver.max_squeeze_ratio
        assert row["disc_speed_max_rel_error"] <= stability.DISC_SPEED_TOL
        assert row["exited"] > 0
        assert row["exit_speed_peak_over_guard"] <= 1.0
    else:
        assert row["guard"] and row["message"].startswith(f"guard '{row['guard']}'")


@pytest.mark.parametrize("case", QUICK, ids=[c.name for c in QUICK])
def test_quick_case_holds_its_invariants_or_stops_with_a_diagnosis(case):
    _check(stability.run_case(case, duration_s=stability.QUICK_DURATION_S), case)


def test_a_non_finite_event_is_caught():
    e = ev.Events.allocate(3)
    assert stability._finite_events(e) == (True, "")
    e.exit_vel_mps[1] = [np.inf, 0.0, 0.0]
    ok, why = stability._finite_events(e)
    assert not ok and "exit_vel_mps" in why


def test_a_parcel_that_left_without_an_exit_record_is_caught():
    e = ev.Events.allocate(2)
    e.state[:] = ev.AIRBORNE
    e.first_contact_time_s[:] = 0.01
    e.exit_vel_mps[0] = e.exit_pos_m[0] = [1.0, 2.0, 3.0]
    ok, why = stability._finite_events(e)
    assert not ok and "1 parcels" in why


def test_the_stiff_cases_use_the_smallest_allowed_constants():
    stiff = {c.name: stability.case_config(c) for c in ALL if c.name.startswith("stiff")}
    f = stiff["stiff_friction"]
    assert f.contact.friction_timeconst_s == pytest.approx(2 * f.solver.timestep_s)
    r = stiff["stiff_recovery"]
    assert r.contact.recovery_timeconst_s == pytest.approx(5 * r.solver.timestep_s)
    big = stability.case_config(next(c for c in ALL if c.name == "sizes8000"))
    assert (max(big.material.size_classes_mm) / min(big.material.size_classes_mm)) ** 3 == pytest.approx(8000)


@pytest.mark.slow
@pytest.mark.parametrize("case", ALL, ids=[c.name for c in ALL])
def test_every_case_holds_its_invariants_or_stops_with_a_diagnosis(case):
    _check(stability.run_case(case), case)
