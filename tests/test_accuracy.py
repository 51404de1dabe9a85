"""MuJoCo's single particle against the reference, the study's bookkeeping, and the command.

The particle runs here take ~0.02–0.05 s each (three starts along the blade);
the whole module runs in ~15 s. ``docs/accuracy.md`` has the measured tables.
"""

import json
import math

import numpy as np
import pytest

from spreader_mj.study import accuracy as A
from spreader_mj.machine import frames
from spreader_mj.cli import main
from spreader_mj.config.params import Config
from spreader_mj.study.summary import NUMERICAL_ERROR_FILE, numerical_error
from spreader_mj.study.sweep import numerical_errors

SOFT = 100.0  # friction time constant in steps that removes the hop (docs/accuracy.md)


def _defaults(**setting) -> A.Setting:
    import dataclasses
    return dataclasses.replace(A.Setting.of(Config()), **setting)


# ----------------------------------------------------------------------------- the comparison


def test_point_mass_matches_the_reference_at_the_default_settings():
    config = Config()
    row = A.particle_study(config, A.Setting.of(config), A.STARTS_QUICK)
    assert row["completed"] == len(A.STARTS_QUICK), row["failed"]
    assert row["speed_rel_max"] <= A.SPEED_TOL
    assert row["direction_deg_max"] <= A.ANGLE_TOL_DEG


def test_point_mass_matches_the_reference_when_the_friction_does_not_hop():
    # The same settings with a friction time constant of 100 steps: the particle
    # slides as the reference's point mass does, within the study's targets.
    row = A.particle_study(Config(), _defaults(friction_steps=SOFT), A.STARTS_QUICK)
    assert row["completed"] == len(A.STARTS_QUICK), row["failed"]
    assert row["speed_rel_max"] <= A.SPEED_TOL
    assert row["direction_deg_max"] <= A.ANGLE_TOL_DEG
    assert row["v_rel_blade_rel_max"] <= A.SPEED_TOL
    assert row["t_s_max"] < 2e-4  # exit time within 0.2 ms of 26 ms


def test_the_steel_layer_is_what_stops_the_hop():
    config = A.particle_config(Config())
    layered = A.run_particle(A.Setting.of(config).apply(config))
    bare_config = config.replace(contact={"steel_layer_impedance": config.contact.impedance})
    bare = A.run_particle(A.Setting.of(bare_config).apply(bare_config))
    assert layered.ok and bare.ok
    on_blade = lambda run: run.t_s / config.solver.timestep_s  # noqa: E731
    # without the layer: airborne most of the way, bouncing up to ~1 mm off the blade
    assert bare.contacts < 0.2 * on_blade(bare) and bare.max_gap_m > 0.4e-3
    # with it (the default): in contact nearly every step, within 0.2 mm of the blade
    assert layered.contacts > 0.8 * on_blade(layered) and layered.max_gap_m < 0.2e-3


def test_free_sphere_matches_the_reference_sphere_when_the_friction_does_not_hop():
    row = A.particle_study(Config(), _defaults(friction_steps=SOFT), A.STARTS_QUICK, point_mass=False)
    assert row["align"] == "face" and row["completed"] == len(A.STARTS_QUICK)
    assert row["speed_rel_max"] <= A.SPEED_TOL
    assert row["direction_deg_max"] <= A.ANGLE_TOL_DEG


def test_the_blade_offset_is_geometry_and_shows_in_the_absolute_velocity():
    # The real blade holds the centre rho + t/2 ahead of the plane through the
    # disc axis: carried round, the centre has an extra -omega (rho + t/2) sin(tau)
    # along z'' (0.5 m/s inward) that a point on the plane lacks. (The offset also
    # pushes the particle off the blade a little, so the measured part is smaller.)
    config = _defaults(friction_steps=SOFT).apply(A.particle_config(Config()))
    aligned = A.run_particle(config, align="plane")
    real = A.run_particle(config, align="none")
    g = config.geometry
    omega = config.operation.omega_radps
    offset = A.particle_radius_m(config) + g.blade_thickness_m / 2
    z2 = frames.blade_axes(side=1, tilt_rad=math.radians(g.disc_tilt_deg),
                           phi_rad=math.radians(A.REFERENCE_START["phi0_deg"]) - omega * aligned.t_s)[2]
    inward = -(real.v_abs_world_mps - aligned.v_abs_world_mps) @ z2
    assert 0.4 * omega * offset * math.sin(math.radians(g.tau_deg)) < inward < 0.5 + 0.1
    assert -0.02 < real.v_abs_speed_mps / aligned.v_abs_speed_mps - 1 < -0.005


def test_the_recorded_exit_speed_is_the_ballistic_one():
    run = A.run_particle(_defaults(friction_steps=SOFT).apply(A.particle_config(Config())))
    rec = run.recorded
    assert np.linalg.norm(rec["v_abs_world_mps"]) == pytest.approx(run.v_abs_speed_mps, rel=2e-3)
    assert A._angle_deg(rec["v_abs_world_mps"], run.v_abs_world_mps) < 0.1


def test_the_recorded_blade_frame_velocity_matches():
    run = A.run_particle(_defaults(friction_steps=SOFT).apply(A.particle_config(Config())))
    d = np.linalg.norm(run.recorded["v_rel_blade_mps"] - run.v_rel_blade_mps)
    assert d <= A.SPEED_TOL * np.linalg.norm(run.v_rel_blade_mps)


# ----------------------------------------------------------------------------- bookkeeping


def test_setting_key_is_the_summary_key():
    config = Config()
    key = A.Setting.of(config).key()
    s, c = config.solver, config.contact
    assert key == (f"dt={s.timestep_s:g},integrator={s.integrator},cone={c.cone},solver={s.solver},"
                   f"speculative={c.speculative}")
    soft = _defaults(friction_steps=SOFT).apply(config)
    assert A.Setting.of(soft).key() == key + ",friction_timeconst_steps=100"


@pytest.mark.parametrize("solver, contact", [
    ({}, {}),
    ({"timestep_s": 2.5e-5, "integrator": "RK4", "solver": "CG"}, {"friction_timeconst_s": 8.75e-5}),
    ({"timestep_s": 1e-4}, {"cone": "pyramidal", "speculative": False, "friction_timeconst_s": 1e-2}),
    ({"timestep_s": 3e-5}, {"friction_timeconst_s": 3e-5 * 7.25}),
])
def test_a_summary_looks_up_the_key_the_study_writes(monkeypatch, solver, contact):
    """The writer (``Setting.key``) and the reader (``summary.numerical_error``) share one key function."""
    from spreader_mj.study import summary

    config = Config().replace(solver=solver, contact=contact)
    key = A.Setting.of(config).key()
    monkeypatch.setattr(summary, "numerical_error_table", lambda: {
        "contact": summary.contact_fingerprint(config), "settings": {key: {"found": key}}})
    assert numerical_error(config) == {"found": key}


def test_the_package_table_serves_run_summaries():
    table = json.loads(NUMERICAL_ERROR_FILE.read_text())
    assert table["source"] and table["settings"]
    entry = numerical_error(Config())
    assert "single_particle" in entry, entry
    assert entry["friction_timeconst_steps"] == pytest.approx(3.5)
    soft = numerical_error(_defaults(friction_steps=SOFT).apply(Config()))
    assert "single_particle" in soft and soft["friction_timeconst_steps"] == SOFT
    # jet entries reach the sweep's error bars under summary.csv's names
    jets = [e for e in table["settings"].values() if "exit_speed_mps" in e and not e["jet_stopped"]]
    assert jets and "exit_speed_mps" in entry  # the defaults are part of the jet study
    flat = numerical_errors(entry)
    assert "exit_speed_mps.mean" in flat and "fan_particles.inner_edge_deg" in flat


def test_jet_errors_count_unresolved_differences_as_within():
    refined = {k: 10.0 for k in A.JET_METRICS}
    noise = {k: 1.0 for k in A.JET_METRICS}
    close = {**refined, "seeds": 2, "stopped": ""}
    close["exit_speed_mean_mps"] = 11.5  # 15 % off, but < 2 sigma = 2.45
    assert A.jet_errors(close, refined, noise, 4)["jet_within"]
    far = {**close, "inner_edge_deg": 14.0}  # 4 deg > 2 sigma
    out = A.jet_errors(far, refined, noise, 4)
    assert not out["jet_within"] and not out["inner_edge_deg_ok"] and out["exit_speed_mean_mps_ok"]
    assert not A.jet_errors({**close, "stopped": "tunnelling"}, refined, noise, 4)["jet_within"]


def test_a_small_jet_gives_finite_figures():
    # the default step: at 1e-4 s a 1.25 mm sphere may sink past the penetration guard (2.2 r seen)
    row = A.run_jet(Config(), A.Setting(5e-5), seed=1, duration_s=0.15)
    assert row["stopped"] == "", row["stop_message"]
    assert row["exited"] > 50
    for k in ("exit_speed_mean_mps", "exit_speed_p5_mps", "exit_speed_p95_mps", "elevation_p50_deg"):
        assert np.isfinite(row[k])
    assert 5.0 < row["exit_speed_mean_mps"] < 30.0
    assert row["cpu_s"] > 0


def test_command_writes_the_tables_plot_and_json(tmp_path, capsys):
    out = tmp_path / "acc"
    rc = main(["accuracy", "--quick", "--no-jet", "--timesteps", "1e-4", "--integrators", "implicitfast",
               "--out", str(out)])
    assert rc == 0
    for name in ("particle.csv", "sphere.csv", "accuracy.png", "accuracy.md", "numerical_error.json", "study.json"):
        assert (out / name).stat().st_size > 0, name
    table = json.loads((out / "numerical_error.json").read_text())
    assert A.Setting(1e-4).key() in table["settings"]
    assert "| 0.0001 implicitfast elliptic Newton spec | 3.5·dt |" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["--timesteps", "1e-3"], ["--integrators", "leapfrog"],
                                  ["--jet-duration", "0"]])
def test_command_rejects_bad_arguments(tmp_path, args, capsys):
    assert main(["accuracy", "--no-jet", "--out", str(tmp_path), *args]) == 2
    assert "error" in capsys.readouterr().err
