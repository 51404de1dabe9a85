"""The full machine's hopper: geometry, fill and settling, outlet flow, mass accounting, measured feed.

The figures these tests hold are measured (docs/full_machine.md); the CI tests
use small fills so the whole file stays well under a minute, the ``slow`` ones
the study's setting.
"""

import json
import math

import mujoco
import numpy as np
import pytest

from spreader_mj.sim import events as ev
from spreader_mj.cli import main
from spreader_mj.machine import frames
from spreader_mj.machine.hopper import build_hopper_model, check_hopper, hopper_layout
from spreader_mj.sim.hopper import HopperRun, baffle_schedule, feed_settings, landing_stats
from spreader_mj.config.landings import read_landings
from spreader_mj.machine.model import build_model
from spreader_mj.config.params import Config, ParameterError, load_config
from stream_checks import assert_same_elevation, assert_same_exit_speed, assert_same_fan_edges

SETTLED_KE_J = 1e-3
"""A settled pile: kinetic energy below this (the fill brings ~2 J of falling parcels)."""

# A coarse unit step for the CI tests (the default 5e-5 s doubles their cost; the
# friction time constant follows the step as params requires).
COARSE = {"solver": {"timestep_s": 1e-4}, "contact": {"friction_timeconst_s": 3.5e-4}}


def _full(hopper, duration, **sections):
    return Config().replace(run={"scene": "full", "duration_s": duration}, hopper=hopper, **sections)


def test_layout_mass_and_outlet_geometry():
    config = _full({}, 6.5)
    lay = hopper_layout(config)
    # 6 kg/s for 2 s in parcels of k unit parcels each; the sphere carries exactly that mass.
    assert lay.generated * lay.parcel_mass_kg == pytest.approx(12.0, abs=lay.parcel_mass_kg)
    assert lay.parcel_mass_kg == pytest.approx(lay.fine_per_parcel * lay.unit_parcel_mass_kg)
    assert 800 * math.pi / 6 * lay.parcel_diameter_m ** 3 == pytest.approx(lay.parcel_mass_kg, rel=1e-9)
    coarse = hopper_layout(config.replace(hopper={"parcel_diameter_m": 0.03}))
    assert coarse.fine_per_parcel == 4 and coarse.generated == lay.generated * lay.fine_per_parcel // 4
    # The full scene: twin slots over the discs' faces, the baffle under both.
    model, _, _ = build_model(config.replace(feed={"pool_size": 10}))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mid = model.geom("hopper_floor_mid").id
    h = config.hopper
    assert data.geom_xpos[mid][0] == pytest.approx(0.0)
    assert model.geom_size[mid][0] == pytest.approx(h.outlet_offset_m - h.outlet_width_m / 2)
    assert model.geom_size[model.geom("baffle_plate").id][0] >= h.outlet_offset_m + h.outlet_width_m / 2
    # The hopper's own model holds the same walls and one body per hopper parcel, no steel pairs.
    hm, hl = build_hopper_model(config.replace(run={"duration_s": 0.1}))
    assert hm.npair == 0 and hm.nbody == model.body("baffle").id - model.body("hopper").id + 2 + hl.generated
    assert hm.geom("hopper_floor_mid").id >= 0 and hm.opt.timestep == h.timestep_s


@pytest.mark.parametrize("hopper, needle", [
    ({"baffle_opening_m": 0.3}, "baffle_opening_m"),
    ({"outlet_offset_m": 0.12}, "outlet_offset_m"),
    ({"outlet_offset_m": 0.03}, "outlet_offset_m"),
    ({"contact_timeconst_s": 5e-4}, "contact_timeconst_s"),
    ({"parcel_diameter_m": 0.15}, "parcel_diameter_m"),
])
def test_bad_hopper_parameters_are_refused(hopper, needle):
    with pytest.raises(ParameterError, match=needle):
        check_hopper(_full(hopper, 1.0))


def test_baffle_schedule():
    config = _full({"baffle_open_time_s": 1.0, "baffle_opening_m": 0.1, "baffle_open_duration_s": 0.05}, 2.0)
    assert baffle_schedule(config, 0.99) == (0.0, 0.0)
    q, v = baffle_schedule(config, 1.025)
    assert q == pytest.approx(0.05) and v == pytest.approx(2.0)
    assert baffle_schedule(config, 1.2) == (pytest.approx(0.1), 0.0)


@pytest.fixture(scope="module")
def settled():
    """1.5 kg of hopper parcels (250 at the default 6 g) generated over 0.25 s behind a baffle closed
    until 1 s; the hopper alone to 0.95 s."""
    config = _full({"fill_time_s": 0.25, "baffle_open_time_s": 1.0}, 1.0)
    run = HopperRun(config)
    return run, run.run_alone(0.95)


def test_pile_settles_and_stays_put(settled):
    run, m = settled
    assert m["generated_kg"] == pytest.approx(1.5) and run.n_generated == round(1.5 / run.layout.parcel_mass_kg)
    # Nothing leaves while the baffle is closed ...
    assert m["settle"]["left_while_closed"] == 0 and m["escaped_kg"] == 0 and m["through_outlet_kg"] == 0
    assert m["in_hopper_kg"] == pytest.approx(m["generated_kg"])
    # ... every parcel rests inside the hopper, on or above the floor and baffle ...
    pos = run.data.qpos[run.qadr[:, None] + np.arange(3)]
    h, lay = run.config.hopper, run.layout
    r = lay.parcel_diameter_m / 2
    assert np.all(np.abs(pos[:, 0]) < h.width_m / 2) and np.all(np.abs(pos[:, 1]) < h.depth_m / 2)
    baffle_top = lay.floor_z_m - 2 * h.wall_thickness_m
    assert pos[:, 2].min() > baffle_top + 0.9 * r
    # ... and the kinetic energy decays from the fill's to below the set level.
    t = np.asarray(m["hopper_records"]["time_s"])
    ke = np.asarray(m["hopper_records"]["kinetic_energy_J"])
    assert ke.max() > 1.0
    assert ke[t > 0.85].max() < SETTLED_KE_J
    assert ke[-1] < 1e-3 * ke.max()


def test_conveyor_belt_drags_a_parcel_toward_the_opening():
    # One parcel set on the floor's middle plate: belt friction μ_steel·g accelerates it
    # toward -y up to the belt speed, and no faster.
    config = _full({"fill_time_s": 0.0006, "baffle_open_time_s": 5.0, "conveyor_speed_mps": 0.2}, 1.0)
    run = HopperRun(config)
    run.run_alone(0.001)
    i = int(np.flatnonzero(run.in_hopper)[0])
    r = run.layout.parcel_diameter_m / 2
    q, v = run.qadr[i], run.vadr[i]
    run.data.qpos[q:q + 3] = (0.0, 0.05, run.layout.floor_z_m + r)
    run.data.qvel[v:v + 6] = 0.0
    run.run_alone(0.101)
    vy = run.data.qvel[v + 1]
    mu_g = config.contact.steel_friction * config.material.gravity_mps2
    assert vy == pytest.approx(-mu_g * 0.1, rel=0.25)
    run.run_alone(0.5)
    assert run.data.qvel[v + 1] == pytest.approx(-0.2, abs=0.02)


def test_outlet_flow_settles_to_a_steady_value():
    # A narrow hopper (the opening spans most of its depth) fed at 6 kg/s, opened at 0.5 s:
    # after the first burst the flow holds at the outlet's capacity while the pile lasts.
    config = _full({"depth_m": 0.12, "parcel_diameter_m": 0.025, "fill_time_s": 1.3,
                    "baffle_open_time_s": 0.5}, 1.3)
    run = HopperRun(config)
    m = run.run_alone(1.3)
    steady = m["steady"]
    assert steady["start_s"] == pytest.approx(0.75) and steady["bins"] >= 10
    mean = steady["flow_kgps_mean"]
    assert steady["flow_kgps_std"] < 0.2 * mean
    assert steady["flow_kgps_first_half"] == pytest.approx(steady["flow_kgps_second_half"], rel=0.15)
    # Of the order of Beverloo's estimate (docs/full_machine.md, "Measured figures").
    assert 0.5 * m["expected_outlet_flow_kgps_beverloo"] < mean < 2.0 * m["expected_outlet_flow_kgps_beverloo"]
    # Every kilogram generated is in the hopper or went through the outlet.
    assert m["in_hopper_kg"] + m["through_outlet_kg"] + m["escaped_kg"] == pytest.approx(m["generated_kg"])
    assert m["escaped_kg"] == 0 and m["settle"]["left_while_closed"] == 0


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """A short full-scene run through the command line: 0.15 s of fill, open at 0.15 s, to 0.45 s."""
    out = tmp_path_factory.mktemp("full") / "run"
    argv = ["run", "--scene", "full", "--duration", "0.45", "--out", str(out),
            "--set", "hopper.fill_time_s=0.15", "--set", "hopper.baffle_open_time_s=0.15",
            "--set", "solver.timestep_s=1e-4", "--set", "contact.friction_timeconst_s=3.5e-4"]
    assert main(argv) == 0
    return out


def test_full_run_accounts_for_every_kilogram(full_run):
    measured = json.loads((full_run / "feed_measured.json").read_text())
    summary = json.loads((full_run / "summary.json").read_text())
    b = measured["mass_balance_kg"]
    parts = ("in_hopper", "falling", "on_unit", "thrown", "missed_unit", "dropped_off_unit", "removed", "lost")
    assert b["generated"] == pytest.approx(0.15 * 6.0, abs=0.003)
    assert sum(b[k] for k in parts) == pytest.approx(b["generated"], abs=1e-9)
    assert b["lost"] == 0 and b["thrown"] > 0.1 and b["in_hopper"] > 0
    # The event table agrees: one row per unit parcel the fill stands for, released ones left the outlet.
    events = ev.load_events(full_run / "events.npz")
    lay = measured["layout"]
    assert len(events) == lay["generated"] * lay["fine_per_parcel"]
    left = np.sum(events.state != ev.PENDING) * lay["unit_parcel_mass_kg"]
    assert left == pytest.approx(b["generated"] - b["in_hopper"])
    assert summary["feed_measured"]["mass_balance_kg"] == b
    assert measured["settle"]["left_while_closed"] == 0
    # Landings were measured on both discs, on the bladed face, falling.
    for disc in ("px", "nx"):
        stats = measured["landing"][disc]
        assert stats["parcels"] >= 10
        assert 0 < stats["radius_m_mean"] < 0.25 and 0 <= stats["phi_deg_mean"] < 360
        assert stats["vel_disc_mps_mean"][2] < 0  # moving down the face
    # The unit idles through the fill: at most the one round that straddles the opening.
    assert measured["cost"]["phases"]["fill"]["unit_steps"] <= Config().solver.guard_interval_steps


def test_feed_command_writes_the_landing_set_inlet(full_run, tmp_path):
    measured = json.loads((full_run / "feed_measured.json").read_text())
    arrivals = read_landings(full_run / "feed_landings.npz")
    # Every parcel that entered the unit's model, in its disc's axes: over the face, falling toward it.
    assert arrivals.size == measured["arrivals"]["states"] >= measured["landing"]["both"]["parcels"]
    assert np.all(arrivals.time_s >= 0) and np.all(arrivals.vel_disc_mps[:, 2] < 0)
    assert arrivals.steady().size == measured["arrivals"]["window_states"]
    out = tmp_path / "feed.toml"
    assert main(["feed", str(full_run), "--out", str(out)]) == 0
    config = load_config(out, overrides={"run": {"scene": "dual"}})
    assert config.feed.landings_file == str(tmp_path / "feed_landings.npz")
    assert (tmp_path / "feed_landings.npz").read_bytes() == (full_run / "feed_landings.npz").read_bytes()
    assert config.feed.feed_rate_kgps == pytest.approx(measured["arrivals"]["window_kgps"], rel=1e-4)
    parcel = config.feed.feed_rate_kgps / 2 / config.feed.parcels_per_second
    assert parcel == pytest.approx(measured["layout"]["unit_parcel_mass_kg"], rel=1e-6)
    # One disc's states feed both (the other mirrored); replaying them keeps the measured times.
    one = tmp_path / "px.toml"
    assert main(["feed", str(full_run), "--out", str(one), "--disc", "px", "--timing", "measured"]) == 0
    config = load_config(one, overrides={"run": {"scene": "dual"}})
    assert config.feed.landings_timing == "measured"
    assert np.all(read_landings(config.feed.landings_file).disc == 1)
    assert main(["feed", str(full_run), "--disc", "px"]) == 2  # printing only: nowhere to write the states


def test_feed_command_writes_inlet_settings(full_run, tmp_path, capsys):
    out = tmp_path / "feed.toml"
    assert main(["feed", str(full_run), "--out", str(out), "--inlet", "patch"]) == 0
    config = load_config(out, overrides={"run": {"scene": "dual"}})
    measured = json.loads((full_run / "feed_measured.json").read_text())
    both = measured["landing"]["both"]
    assert config.feed.feed_phi_deg == pytest.approx(both["phi_deg_mean"], abs=1e-3)
    assert config.feed.feed_radius_m == pytest.approx(both["radius_m_mean"], abs=1e-5)
    assert 0 < config.feed.feed_spread_m <= 0.25 - both["radius_m_mean"]
    tilt = math.radians(config.geometry.disc_tilt_deg)
    assert config.feed.inlet_velocity_mps @ frames.disc_axes(side=1, tilt_rad=tilt)[0] == pytest.approx(
        -both["normal_speed_mps_mean"], abs=1e-3)
    parcel = config.feed.feed_rate_kgps / 2 / config.feed.parcels_per_second
    assert parcel == pytest.approx(measured["layout"]["unit_parcel_mass_kg"], rel=1e-3)
    assert main(["feed", str(full_run), "--out", str(out), "--inlet", "patch"]) == 2  # no silent overwrite
    assert main(["feed", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_landing_statistics_of_a_known_arc():
    # Landings spread uniformly over phi in [60, 120] deg at r in [0.10, 0.14] m.
    rng = np.random.default_rng(3)
    n = 4000
    phi = rng.uniform(60, 120, n)
    r = rng.uniform(0.10, 0.14, n)
    rec = {"face_zprime_m": r * np.cos(np.radians(phi)), "face_negyprime_m": r * np.sin(np.radians(phi)),
           "phi_deg": phi, "radius_m": r, "mass_kg": np.full(n, 0.003), "height_m": np.full(n, 0.05),
           "diameter_m": np.full(n, 0.004), "vel_mps": np.tile([0.0, 0.0, -2.5], (n, 1)),
           "vel_disc_mps": np.tile([-0.65, 0.0, -2.4], (n, 1))}
    s = landing_stats(rec, np.arange(n))
    assert s["phi_deg_mean"] == pytest.approx(90, abs=1) and s["radius_m_mean"] == pytest.approx(0.12, abs=1e-3)
    assert s["spread_radial_m_std"] == pytest.approx(0.04 / math.sqrt(12), rel=0.05)
    assert s["spread_tangential_m_std"] == pytest.approx(0.12 * math.radians(60) / math.sqrt(12), rel=0.05)
    measured = {"landing": {"both": s}, "layout": {"unit_parcel_mass_kg": 0.003}, "onto_unit_kgps": 4.0}
    f = feed_settings(measured, Config())
    # A square patch with the same second moments: half-width √3 σ (rms of the two directions).
    assert f["feed_spread_m"] == pytest.approx(
        math.sqrt(3 * (s["spread_radial_m_std"] ** 2 + s["spread_tangential_m_std"] ** 2) / 2), rel=1e-3)
    # 0.65 m/s toward the +x disc's face (−x′) and 2.4 m/s down it (−z′), in world axes
    a = math.radians(75)
    assert f["inlet_velocity_mps"] == pytest.approx([0.65 * math.sin(a) - 2.4 * math.cos(a), 0.0,
                                                     -0.65 * math.cos(a) - 2.4 * math.sin(a)], abs=1e-4)
    assert f["inlet_height_m"] == 0.0 and f["parcels_per_second"] == pytest.approx(4.0 / 2 / 0.003)


def _short_full_run(out):
    """A 1.5 s full run with a small, quick fill: (base config, its config, summary, feed_measured.json)."""
    from spreader_mj.study.jobs import run_job

    base = Config().replace(camera={"snapshot_after_s": 0.6})
    full_cfg = base.replace(run={"scene": "full", "duration_s": 1.5},
                            hopper={"fill_time_s": 0.8, "baffle_open_time_s": 0.5, "depth_m": 0.12,
                                    "parcel_diameter_m": 0.025})
    full = run_job(full_cfg, out)
    return base, full_cfg, full, json.loads((out / "feed_measured.json").read_text())


@pytest.mark.slow
def test_dual_fed_from_the_measurement_reproduces_the_full_run(tmp_path):
    """A dual run fed from a full run's measured arrival states gives the full run's exit speed and fan.

    Two inlets are fed from the measurement: ``measured`` replays every arrival state at its
    measured time (the hopper's feed, rise and fall included), ``steady`` resamples the steady
    window's states at its rate. Both must give the full run's mean exit speed; only the
    replayed one is held to its fan edges, because the steady stream does not rise and fall
    like the full run's (docs/full_machine.md, "Reproduction"). Tolerances: ``stream_checks``.
    """
    from spreader_mj.sim.hopper import resampled_feed_settings
    from spreader_mj.study.jobs import run_job

    base, full_cfg, full, measured = _short_full_run(tmp_path / "full")
    landings = str(tmp_path / "full" / "feed_landings.npz")
    for timing in ("measured", "steady"):
        feed = resampled_feed_settings(measured, landings, timing=timing)
        dual = run_job(base.replace(run={"scene": "dual", "duration_s": 1.0}, feed=feed), tmp_path / timing)
        assert_same_exit_speed(full, dual)
        if timing == "measured":
            assert_same_fan_edges(full, dual)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "measured: the free fall through one box throws faster than the full machine (mean exit speed "
    "16.9 against 14.5 m/s): the hopper spreads its stream over an arc a box cannot hold; the shipped "
    "landing set reproduces it (test_shipped_feed.py, docs/full_machine.md 'The shipped feed')"))
def test_the_free_fall_inlet_at_the_full_runs_feed_point_reproduces_the_full_run(tmp_path):
    """A dual run fed by the measured free fall (feed.inlet_velocity_mps = (0.17, −0.28, −2.50) m/s)
    through a 3 cm release box (feed.inlet_height_m) at the full run's landing point and rate gives
    the full run's exit speed, exit elevation and fan edges.

    The feed point, patch, gap and rate come from the full run's landing statistics
    (``feed_settings``). The default feed point
    itself (SPEC's φ_f = 95°, r_f = 0.08 m) is not where the full machine's hopper drops the
    material (78.9°, 0.146 m in the study run), so the default Config alone is not compared.
    Tolerances: ``stream_checks``.
    """
    from spreader_mj.study.jobs import run_job

    base, full_cfg, full, measured = _short_full_run(tmp_path / "full")
    feed = {**feed_settings(measured, full_cfg), "inlet_velocity_mps": (0.17, -0.28, -2.50), "inlet_height_m": 0.03}
    dual = run_job(base.replace(run={"scene": "dual", "duration_s": 1.0}, feed=feed), tmp_path / "dual")
    assert_same_exit_speed(full, dual)
    assert_same_elevation(full, dual)
    assert_same_fan_edges(full, dual)


def test_the_shipped_hopper_configs_change_only_the_pile_and_coarse_is_the_default():
    # The default hopper is the one the shipped feed was measured with (coarse_hopper.toml, kept
    # for the commands that name it); fine_hopper.toml is the finer pile that was the default before.
    default = Config().replace(run={"scene": "full"})
    coarse = load_config("configs/coarse_hopper.toml").replace(run={"scene": "full"})
    fine = load_config("configs/fine_hopper.toml").replace(run={"scene": "full"})
    assert coarse == default and (default.hopper.parcel_diameter_m, default.hopper.timestep_s) == (0.025, 1e-3)
    assert (fine.hopper.parcel_diameter_m, fine.hopper.timestep_s) == (0.02, 5e-4)
    assert fine.replace(hopper={"parcel_diameter_m": 0.025, "timestep_s": 1e-3}) == default
    lay = hopper_layout(default)  # as the comments say: k = 2, 24.3 mm, 2000 pile parcels for 12 kg
    assert lay.fine_per_parcel == 2 and lay.generated == 2000
    assert lay.parcel_diameter_m == pytest.approx(0.0243, abs=5e-5)
    fine_lay = hopper_layout(fine)  # k = 1, 19.3 mm, 4000
    assert fine_lay.fine_per_parcel == 1 and fine_lay.generated == 4000
    assert fine_lay.parcel_diameter_m == pytest.approx(0.0193, abs=5e-5)
    assert lay.unit_parcel_mass_kg == fine_lay.unit_parcel_mass_kg  # the unit's parcels are the same
    check_hopper(fine)


def test_the_hopper_model_reserves_an_arena_of_its_pile_not_of_mujocos_default():
    # Left to MuJoCo, the study's 4000-parcel pile reserved 22.6 GiB (and a 4800-parcel one
    # could not be allocated at all on a 23 GiB machine). Its peak use is 61.6 MiB.
    from spreader_mj.machine import hopper as machine_hopper
    study = load_config("configs/fine_hopper.toml").replace(run={"scene": "full"})
    model, lay = build_hopper_model(study)
    assert lay.generated == 4000
    assert model.narena == machine_hopper.hopper_arena_bytes(model.nbody) < 1 << 30
    assert model.narena >= 4.5 * 61.6 * 2**20  # the measured peak use, with a margin of about 5
    big = study.replace(hopper={"parcel_diameter_m": 0.0153}, feed={"parcels_per_second": 2000})
    assert build_hopper_model(big)[0].nbody == 8003  # compiles (MuJoCo's default arena could not be allocated)


def test_a_pile_too_large_for_its_arena_is_refused_before_anything_runs(monkeypatch):
    # With 1 byte a body pair, the 400-parcel pile cannot even be compiled (MuJoCo's forward
    # pass at compile time needs ~3): a configuration error, exit 2, nothing run.
    from spreader_mj.machine import hopper as machine_hopper
    from spreader_mj.sim.hopper import HopperRun
    monkeypatch.setattr(machine_hopper, "ARENA_MIN_BYTES", 1 << 16)
    monkeypatch.setattr(machine_hopper, "ARENA_BYTES_PER_BODY_PAIR", 1)
    config = Config().replace(run={"scene": "full", "duration_s": 0.5},
                              hopper={"fill_time_s": 0.2, "baffle_open_time_s": 0.1})
    with pytest.raises(ParameterError, match=r"arena .* is too small: .*raise hopper\.parcel_diameter_m"):
        HopperRun(config)


def test_an_arena_that_runs_out_while_the_pile_moves_stops_the_run_with_guard_hopper_memory(monkeypatch):
    # The pile's peak need (4 bytes a pair) is reached as it moves, past a compile that fits:
    # MuJoCo then raises its engine error from mj_step, here the one it raised for a
    # 1.9 MB arena, on the fifth step.
    import mujoco as mj
    from spreader_mj.sim import hopper as sim_hopper
    from spreader_mj.sim.simulation import simulate
    message = ("Error: engine error: mj_stackAlloc: out of memory, stack overflow at mj_broadphase, line 1848\n"
               "  max = 1934427, available = 604648, requested = 1284804, narena = 1934427")
    config = Config().replace(run={"scene": "full", "duration_s": 0.5},
                              hopper={"fill_time_s": 0.2, "baffle_open_time_s": 0.1})
    real_step, hopper_steps = mj.mj_step, []

    def step(m, d):
        if m.opt.timestep == config.hopper.timestep_s:  # the hopper's model, not the unit's
            hopper_steps.append(d.time)
            if len(hopper_steps) == 5:
                raise ValueError(message)
        real_step(m, d)

    monkeypatch.setattr(sim_hopper.mujoco, "mj_step", step)
    monkeypatch.setenv("SPREADER_MJ_CACHE", "off")
    result = simulate(config)
    assert len(hopper_steps) == 5
    assert result.stopped["guard"] == "hopper_memory"
    assert "arena" in result.stopped["message"] and "hopper.parcel_diameter_m" in result.stopped["message"]
