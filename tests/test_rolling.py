"""Rolling friction: its mapping onto MuJoCo, the analytic rolling sphere, the shipped DEM table, bad input.

The calibration compares probe scenes (a level surface and one sphere) with
:func:`spreader_mj.study.calibration.rolling_theory`, which derives what a
sphere does under MuJoCo's friction cone (sliding and rolling bounded
together) and under the DEM's independent rolling limit; the two differ by
a few per cent for the study's table, which is why the tolerances are
against MuJoCo's prediction. Tolerances: deceleration 2 %, onset angle 0.05°
(the bisection resolves 0.01°; measured 0.5 % / 0.02° at worst in these cases).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from spreader_mj.cli import main
from spreader_mj.config.params import Config, load_config
from spreader_mj.config.shipped import SHIPPED_DIR, STUDY_DEM
from spreader_mj.machine.model import build_model
from spreader_mj.study import calibration as cal
from spreader_mj.study.sweep import base_config

ROOT = Path(__file__).resolve().parents[1]
DEM = load_config(ROOT / "configs" / STUDY_DEM)
DECELERATION_TOL = 0.02
ONSET_TOL_DEG = 0.05


def test_the_study_table_is_the_shipped_file_and_the_spec():
    c, m = DEM.contact, DEM.material
    assert (c.steel_friction, c.steel_rolling_friction, c.steel_restitution) == (0.70, 0.11, 0.6)
    assert (c.particle_friction, c.particle_rolling_friction, c.particle_restitution) == (0.65, 0.10, 0.6)
    assert (c.soil_friction, c.soil_rolling_friction, c.soil_restitution) == (0.66, 0.18, 0.4)
    assert (m.particle_density_kgpm3, m.steel_density_kgpm3) == (800.0, 7900.0)
    assert (ROOT / "configs" / STUDY_DEM).resolve() == (SHIPPED_DIR / STUDY_DEM).resolve()
    # The project's friction 0.11 is the analytic model's k_f and stays the default; no rolling by default.
    d = Config().contact
    assert d.steel_friction == 0.11
    assert d.steel_rolling_friction == d.particle_rolling_friction == d.soil_rolling_friction == 0.0


def test_no_rolling_friction_keeps_every_contact_condim_3():
    model, _, pool = build_model(Config())
    assert (model.pair_dim == 3).all() and (model.geom_condim == 3).all()
    assert sum(model.geom(i).name.startswith("ground") for i in range(model.ngeom)) == 1


def test_rolling_friction_is_mu_r_times_each_spheres_radius():
    model, _, pool = build_model(DEM)
    c = DEM.contact
    geom = np.array([model.geom(f"particle_{i}").id for i in range(pool.size)])
    radius = model.geom_size[geom, 0]
    np.testing.assert_allclose(radius, pool.diameter_m / 2)
    # Particle geoms: condim 6, torsional and rolling μ_r·R (two particles take the larger one's).
    assert (model.geom_condim[geom] == 6).all()
    np.testing.assert_allclose(model.geom_friction[geom], np.column_stack(
        [np.full(pool.size, c.particle_friction), c.particle_rolling_friction * radius,
         c.particle_rolling_friction * radius]), rtol=1e-12)
    # Particle–steel pairs: condim 6, the pair's own sphere's radius.
    assert model.npair and (model.pair_dim == 6).all()
    owner = np.searchsorted(geom, model.pair_geom2)
    assert (geom[owner] == model.pair_geom2).all()
    expected = c.steel_rolling_friction * radius[owner]
    np.testing.assert_allclose(model.pair_friction[:, :2], c.steel_friction)
    for col in (2, 3, 4):
        np.testing.assert_allclose(model.pair_friction[:, col], expected, rtol=1e-12)
    # One ground plane per size class, each touched by that class alone.
    grounds = {k: model.geom("ground" if k == 0 else f"ground_{k}").id for k in range(len(DEM.material.size_classes_mm))}
    for k, g in grounds.items():
        assert model.geom_condim[g] == 6 and model.geom_priority[g] == 1
        r = DEM.material.size_classes_mm[k] / 2000
        np.testing.assert_allclose(model.geom_friction[g], [c.soil_friction, c.soil_rolling_friction * r,
                                                              c.soil_rolling_friction * r], rtol=1e-12)
        touches = (model.geom_contype[g] & model.geom_conaffinity[geom]) != 0
        assert (touches == (pool.size_class == k)).all()


@pytest.mark.parametrize("pair, diameter_mm", [("steel", 1.25), ("steel", 3.75), ("steel", 25.0),
                                               ("particle", 3.75), ("soil", 3.75)])
def test_a_rolling_sphere_decelerates_as_the_coefficient_predicts(pair, diameter_mm):
    theory = cal.rolling_theory(DEM, pair=pair)
    roll = cal.measure_rolling(DEM, pair=pair, diameter_m=diameter_mm / 1000)
    assert roll.deceleration_mps2 == pytest.approx(theory.deceleration_mps2, rel=DECELERATION_TOL)
    # It rolls: the contact point slips at under 5 % of the 1 m/s rolling speed.
    assert roll.max_slip_mps < 0.05
    # MuJoCo's and the DEM's predictions differ by under 2 % for the study's table.
    assert theory.deceleration_mps2 == pytest.approx(theory.deceleration_dem_mps2, rel=0.02)


@pytest.mark.parametrize("pair", ["steel", "particle", "soil"])
def test_a_sphere_on_an_incline_starts_to_roll_at_the_predicted_angle(pair):
    theory = cal.rolling_theory(DEM, pair=pair)
    assert abs(cal.measure_roll_onset_deg(DEM, pair=pair) - theory.onset_deg) <= ONSET_TOL_DEG
    mu, _, mu_r = cal.pair_coefficients(DEM, pair)
    assert math.tan(math.radians(theory.onset_deg)) == pytest.approx(1 / math.hypot(1 / mu, 1 / mu_r))


@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
def test_the_onset_follows_mujocos_cone_not_the_dems_limit(cone):
    # At the default steel friction 0.11 = μ_r the cone's coupling is large: MuJoCo predicts 4.45°
    # (elliptic) or 3.15° (pyramidal) where the DEM's tan θ = μ_r gives 6.28°.
    config = Config().replace(contact={"steel_rolling_friction": 0.11, "cone": cone})
    theory = cal.rolling_theory(config, pair="steel")
    assert theory.onset_dem_deg - theory.onset_deg > 1.5
    assert abs(cal.measure_roll_onset_deg(config, pair="steel") - theory.onset_deg) <= ONSET_TOL_DEG


def test_the_shipped_table_is_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert not Path("configs").exists()
    assert load_config("configs/study_dem.toml") == DEM
    assert load_config("study_dem.toml") == DEM
    # A file of the user's own with that path is theirs.
    Path("configs").mkdir()
    Path("configs/study_dem.toml").write_text("[contact]\nsteel_rolling_friction = 0.2\n")
    assert load_config("configs/study_dem.toml").contact.steel_rolling_friction == 0.2


def test_the_study_dem_preset_is_the_default_preset_with_the_table():
    base = base_config("study-dem", None, {})
    assert base.run.scene == "dual" and base.flight.drag
    assert base.contact == DEM.contact and base.material == DEM.material


def test_run_takes_the_shipped_config(tmp_path):
    out = tmp_path / "dem"
    assert main(["run", "--config", "configs/study_dem.toml", "--duration", "0.05", "--out", str(out)]) == 0
    assert load_config(out / "config.toml").contact == DEM.contact


@pytest.mark.parametrize("how, name, value", [("set", "steel", "1.5"), ("set", "soil", "-0.1"),
                                             ("file", "particle", "2.0")])
def test_a_rolling_coefficient_out_of_range_is_refused_and_nothing_written(tmp_path, capsys, how, name, value):
    key = f"{name}_rolling_friction"
    if how == "set":
        args = ["--set", f"contact.{key}={value}"]
    else:
        bad = tmp_path / "bad.toml"
        bad.write_text(f"[contact]\n{key} = {value}\n")
        args = ["--config", str(bad)]
    out = tmp_path / "run"
    assert main(["run", *args, "--duration", "0.05", "--out", str(out)]) == 2
    assert f"contact.{key} = {float(value):g} is out of range; allowed: [0, 1]" in capsys.readouterr().err
    assert not out.exists() and sorted(os.listdir(tmp_path)) == (["bad.toml"] if how == "file" else [])


def test_soil_rolling_friction_serves_at_most_30_size_classes():
    from spreader_mj.config.params import ParameterError
    classes = {"size_classes_mm": tuple(1.0 + 0.1 * k for k in range(31)), "mass_fractions": (1.0,) * 31}
    box = {"landings_file": ""}  # the shipped landing set holds the default classes only
    Config().replace(material=classes, feed=box)  # without soil rolling friction any number will do
    with pytest.raises(ParameterError, match=r"material.size_classes_mm = .* at most 30 classes"):
        Config().replace(material=classes, contact={"soil_rolling_friction": 0.18}, feed=box)
