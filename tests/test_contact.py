"""The contact model, measured in probe scenes, against the targets at the defaults.

Targets (docs/contact_calibration.md): normal restitution 0.6 ± 0.05 at 2, 10
and 25 m/s on steel and between particles, 0.4 ± 0.05 on soil; a 45° impact on
steel keeps 0.82 ± 0.05 of its tangential velocity (Coulomb: 1 − μ(1+e) =
0.824); a sphere sliding on steel decelerates at μg ± 5 %, and under a blade's
load at μN ± 5 %; the hop of a sphere sliding at 5 m/s stays ≤ 3 mm. The hop
at 15 m/s has no target: one test, labelled characterisation, holds the
figures the document quotes.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from spreader_mj.study import calibration as cal
from spreader_mj.machine import parts
from spreader_mj.config.params import Config

DEFAULTS = Config()
PHASES = (0.1, 0.5, 0.9)
E_TOL = 0.05
HOP_TARGET_MM = 3.0
"""Largest hop of a sphere sliding on steel at 5 m/s (docs/contact_calibration.md, "Probes")."""


@pytest.mark.parametrize("diameter_mm", [1.25, 3.75])
@pytest.mark.parametrize("speed", [2, 10, 25])
@pytest.mark.parametrize("pair", ["steel", "particle"])
def test_normal_restitution(pair, speed, diameter_mm):
    target = DEFAULTS.contact.steel_restitution if pair == "steel" else DEFAULTS.contact.particle_restitution
    es = [cal.measure_normal_restitution(DEFAULTS, pair=pair, speed_mps=speed, diameter_m=diameter_mm / 1000,
                                         phase=p).restitution for p in PHASES]
    print(f"{pair} {diameter_mm} mm {speed} m/s: e = {min(es):.3f}–{max(es):.3f} (target {target})")
    assert all(abs(e - target) <= E_TOL for e in es), es


@pytest.mark.parametrize("speed", [2, 10])
def test_soil_restitution(speed):
    target = DEFAULTS.contact.soil_restitution
    es = [cal.measure_normal_restitution(DEFAULTS, pair="soil", speed_mps=speed, phase=p).restitution
          for p in PHASES]
    assert all(abs(e - target) <= E_TOL for e in es), es


@pytest.mark.parametrize("speed", [2, 10, 25])
def test_oblique_impact_keeps_coulomb_tangential_velocity(speed):
    theory = cal.oblique_theory(DEFAULTS, angle_deg=45)
    assert theory["sliding"] and theory["tangential_ratio"] == pytest.approx(0.824)
    imp = cal.measure_oblique_impact(DEFAULTS, speed_mps=speed, angle_deg=45)
    print(f"45° at {speed} m/s: kept {imp.tangential_ratio:.3f} (theory {theory['tangential_ratio']:.3f}), "
          f"e {imp.restitution:.3f}")
    assert abs(imp.tangential_ratio - 0.82) <= 0.05
    assert abs(imp.restitution - 0.6) <= E_TOL


@functools.lru_cache(maxsize=None)
def _slide(speed, load=None):
    return cal.measure_slide(DEFAULTS, speed_mps=speed, load_mps2=load)


@pytest.mark.parametrize("speed", [2, 5, 15])
def test_sliding_deceleration_is_mu_g(speed):
    s = _slide(speed)
    print(f"slide {speed} m/s: deceleration {s.deceleration_ratio:.3f} μg over {s.window_s:.2f} s")
    assert abs(s.deceleration_ratio - 1.0) <= 0.05


@pytest.mark.parametrize("speed", [2, 15])
def test_sliding_under_a_blade_load_is_mu_n(speed):
    # A particle on a spinning blade is pressed at ~1000 m/s²; soft friction
    # time constants (0.02 s) give only half of μN here at low slip speed.
    s = _slide(speed, 1000.0)
    assert abs(s.deceleration_ratio - 1.0) <= 0.05


def test_hop_target_at_5_mps():
    # Met by the thin soft layer of the steel contacts (contact.steel_layer_*).
    s = _slide(5)
    assert s.first_hop_mm <= HOP_TARGET_MM and s.hop_mm <= HOP_TARGET_MM


@pytest.mark.parametrize("speed, first_mm, highest_mm", [(5, 0.07, 0.11), (15, 0.6, 94.0)])
def test_characterisation_hops_are_the_documented_ones(speed, first_mm, highest_mm):
    """Characterisation, not a target: the defaults give the hops docs/contact_calibration.md quotes.

    The figures are the document's (first hop / highest in the window, "Update: a thin soft
    layer"), held to 10 %. Failing means the contact model changed what it does: remeasure
    (tools/calibrate_contact.py) and update the document, then these figures.
    """
    s = _slide(speed)
    print(f"hop at {speed} m/s: first {s.first_hop_mm:.3f} mm, highest {s.hop_mm:.3f} mm")
    assert s.first_hop_mm == pytest.approx(first_mm, rel=0.1)
    assert s.hop_mm == pytest.approx(highest_mm, rel=0.1)


def test_friction_time_constant_must_scale_with_the_timestep():
    ratio = DEFAULTS.contact.friction_timeconst_s / DEFAULTS.solver.timestep_s
    assert 2.0 <= ratio <= 5.0
    small = DEFAULTS.solver.timestep_s / 4
    scaled = DEFAULTS.replace(solver={"timestep_s": small}, contact={"friction_timeconst_s": ratio * small})
    fixed = DEFAULTS.replace(solver={"timestep_s": small})
    kept_scaled = cal.measure_oblique_impact(scaled, speed_mps=10).tangential_ratio
    kept_fixed = cal.measure_oblique_impact(fixed, speed_mps=10).tangential_ratio
    assert abs(kept_scaled - 0.82) <= 0.05
    assert kept_fixed > 0.9  # the unscaled constant is too soft for a one-step impact


@pytest.mark.parametrize("config", [DEFAULTS, DEFAULTS.replace(contact={"steel_rolling_friction": 0.11,
                                                                        "particle_rolling_friction": 0.1})],
                         ids=["defaults", "rolling"])
def test_probes_use_the_model_settings(config):
    m, _, _ = cal._surface_scene(config, "steel", 0.00375, 0.01)
    pair = parts.steel_pair_settings(config, radius_m=0.00375 / 2)
    assert m.npair == 1
    np.testing.assert_allclose(m.pair_solref[0], pair["solref"])
    np.testing.assert_allclose(m.pair_solreffriction[0], pair["solreffriction"])
    np.testing.assert_allclose(m.pair_solimp[0], pair["solimp"])
    np.testing.assert_allclose(m.pair_friction[0], pair["friction"])
    assert m.pair_dim[0] == pair["condim"]
    geom = parts.particle_geom_settings(config, radius_m=0.00375 / 2)
    g = m.geom("p0").id
    assert m.geom_condim[g] == geom["condim"]
    np.testing.assert_allclose(m.geom_solref[g], geom["solref"])
    np.testing.assert_allclose(m.geom_friction[g], geom["friction"])
    np.testing.assert_allclose(m.geom_solimp[g], geom["solimp"])
    assert m.opt.cone == getattr(mujoco.mjtCone, f"mjCONE_{config.contact.cone.upper()}")
    assert m.opt.timestep == config.solver.timestep_s
    assert m.opt.density == 0.0  # the contact alone: no air drag in the probes
