"""Assertions that two runs threw the same stream, within the spreads their summaries state.

Shared by the tests that hold a cheap scene to the ``full`` machine it was fed
from. Tolerances are set so that two estimates of one stream fail with a
probability of ~0.3 %:

* exit speed: 3 combined standard errors of the two means, each from the
  parcels' p5..p95 span (≈ 3.3 standard deviations) over the square root of
  their count, plus 0.5 m/s because parcels thrown by one blade pass are not
  independent;
* exit elevation: 3 combined block-bootstrap standard errors of the means
  (``exit_elevation_deg.mean_se``) plus 2°, for the same reason;
* fan edges: 3 combined bootstrap standard errors of each edge
  (``fan_particles.*_edge_se_deg``), for both discs.
"""

from __future__ import annotations

import math


def assert_same_exit_speed(full: dict, cheap: dict) -> None:
    a, b = full["exit_speed_mps"], cheap["exit_speed_mps"]
    se = math.hypot((a["p95"] - a["p5"]) / 3.3 / math.sqrt(a["parcels"]),
                    (b["p95"] - b["p5"]) / 3.3 / math.sqrt(b["parcels"]))
    assert abs(a["mean"] - b["mean"]) < 3 * se + 0.5, (a, b)


def assert_same_elevation(full: dict, cheap: dict) -> None:
    a, b = full["exit_elevation_deg"], cheap["exit_elevation_deg"]
    assert abs(a["mean"] - b["mean"]) < 3 * math.hypot(a["mean_se"], b["mean_se"]) + 2.0, (a, b)


def assert_same_fan_edges(full: dict, cheap: dict, *, discs: tuple[str, ...] = ("px", "nx")) -> None:
    for disc in discs:
        f = full["fan_particles"] if disc == "px" else full["fan_particles"]["nx"]
        d = cheap["fan_particles"] if disc == "px" else cheap["fan_particles"]["nx"]
        for key in ("inner_edge", "outer_edge"):
            spread = math.hypot(f[f"{key}_se_deg"], d[f"{key}_se_deg"])
            assert abs(f[f"{key}_deg"] - d[f"{key}_deg"]) < 3 * spread, (disc, key, f, d)
