"""A real run end to end, the flight hand-off, and the run command."""

import json

import mujoco
import numpy as np
import pytest

from spreader_mj.sim import events as ev
from spreader_mj.measure import metrics
from spreader_mj.cli import main
from spreader_mj.sim.events import load_events
from spreader_mj.sim.flight import FlightModel, fly_to_ground
from spreader_mj.machine.model import build_model
from spreader_mj.config.landings import landings_digest, read_landings
from spreader_mj.config.params import Config, load_config
from spreader_mj.sim.feeding import plan_feed
from spreader_mj.sim.simulation import simulate
from spreader_mj.sim.stepping import Stepper

SHORT = {"run": {"scene": "single", "duration_s": 0.35}}
BOX = {"feed": {"landings_file": ""}}
"""The release box: the exit-speed and hand-off bounds below were derived on its stream."""
ONSET_S = float(read_landings(Config().feed.landings_file).time_s.min())
"""When the default feed (the shipped landing set) starts: its first measured arrival (0.14 s)."""


@pytest.fixture(scope="module")
def short_run():
    return simulate(Config().replace(**SHORT))


@pytest.fixture(scope="module")
def box_run():
    return simulate(Config().replace(**SHORT, **BOX))


def test_every_particle_is_accounted_for(short_run):
    e = short_run.events
    assert short_run.stopped is None
    released = e.state != ev.PENDING
    # The default feed releases 1000 parcels/s from its onset on (Poisson: 3 sigma is ~15 %).
    assert released.sum() > 0.85 * 1000 * (0.35 - ONSET_S)
    assert not np.any(e.state == ev.LOST)
    balance = metrics.mass_balance(e.subset(np.flatnonzero(released)), end_time_s=short_run.end_time_s)
    assert balance["lost"] == 0.0 and balance["airborne"] == 0.0
    assert balance["fed"] == pytest.approx(balance["on_unit"] + balance["landed_by_end"]
                                           + balance["airborne_at_end_flown_on"])
    assert balance["airborne_at_end_flown_on"] > 0  # a 0.35 s run ends with most of its stream in the air
    assert short_run.stats["disc_speed_max_rel_error"] < 0.005


def test_all_thrown_mass_has_a_landing_point(short_run):
    e = short_run.events
    left = np.isfinite(e.exit_time_s)  # left the unit, thrown or not
    # Most of what was fed more than a residence (<= 0.06 s at 700 rpm) before the end has left.
    assert left.sum() > 0.5 * np.sum(e.state != ev.PENDING)
    assert np.all(np.isfinite(e.land_pos_m[left])) and np.all(e.state[left] == ev.LANDED)
    assert np.all(e.land_pos_m[left, 2] == FlightModel.from_config(short_run.config).ground_z_m)
    assert np.all(e.land_time_s[left] > e.exit_time_s[left])
    late = e.land_time_s[left] > short_run.end_time_s
    assert late.sum() > 0 and short_run.stats["airborne_at_end_flown_on"] > 0
    # What had not left the unit is reported there, not in the air; what never touched it (the
    # falling stream brings some parcels past the disc) landed without an exit record.
    stayed = ~left & (e.state != ev.PENDING)
    touched = np.isfinite(e.first_contact_time_s)
    assert np.all(e.state[stayed & touched] == ev.ON_UNIT)
    assert np.all(np.isin(e.state[stayed & ~touched], (ev.ON_UNIT, ev.LANDED)))  # still falling to it, or past it
    assert np.any(e.state[stayed & ~touched] == ev.LANDED)


@pytest.mark.slow
def test_throw_distance_does_not_depend_on_when_the_run_stops():
    """A run stopped at 1.2 s and one at 3 s, same seed, feed the same parcels for their first 1.2 s
    (the feed plan's streams are drawn parcel by parcel, ``sim/feeding.py``), so the parcels thrown
    in the first 1.2 s leave the unit identically and land where they land in the longer run: only
    those still near the unit at 1.2 s are flown on by the flight model instead of MuJoCo. Target:
    the same throwing distance, p50/p90/p95 within 1 cm (before every parcel was landed, the 1.2 s
    run's p95 was half the 3 s run's)."""
    runs = [simulate(Config().replace(run={"scene": "single", "duration_s": d, "seed": 1})).events for d in (1.2, 3.0)]
    short, long = runs[0], runs[1].subset(np.arange(len(runs[0])))
    assert np.array_equal(short.diameter_m, long.diameter_m)
    thrown = [np.isfinite(e.exit_time_s) & np.isfinite(e.first_contact_time_s) & (e.exit_time_s <= 1.2)
              for e in (short, long)]
    # Most of the first 1.2 s's parcels were thrown by then (a fifth of the default feed falls past
    # the unit; the last ~0.07 s's were still on it).
    assert np.array_equal(thrown[0], thrown[1]) and thrown[0].sum() > 0.6 * np.sum(short.state != ev.PENDING)
    t = thrown[0]
    assert np.array_equal(short.exit_vel_mps[t], long.exit_vel_mps[t])
    assert np.all(np.isfinite(short.land_pos_m[t]))
    assert np.max(np.abs(short.land_pos_m[t] - long.land_pos_m[t])) < 0.05
    a, b = (metrics.throw_distance(e.land_pos_m[t, 1], e.mass_kg[t]) for e in (short, long))
    for q in ("p50", "p90", "p95"):
        assert abs(a[q] - b[q]) < 0.01, (q, a, b)


def test_exit_speeds_are_physical_at_700_rpm(box_run):
    e = box_run.events
    thrown = np.isfinite(e.exit_time_s) & np.isfinite(e.first_contact_time_s)
    v = np.linalg.norm(e.exit_vel_mps[thrown], axis=1)
    assert len(v) > 100
    # Nothing leaves faster than the machine can throw (twice the tip speed), and the stream is
    # blade-driven: at most 1 % leave slower than a quarter of the tip speed (grazed, not thrown).
    assert v.max() < 40, v.max()
    assert np.mean(v < 18.3 / 4) <= 0.01, np.sort(v)[:5]
    # A particle leaving the rim moves with the blade tip (ωR = 18.3 m/s) plus its slide.
    assert 18.3 < np.median(v) < 30


def test_same_seed_same_numbers(short_run):
    again = simulate(Config().replace(**SHORT))
    for field in ("exit_time_s", "exit_vel_mps", "land_pos_m", "feed_time_s", "state"):
        assert np.array_equal(getattr(again.events, field), getattr(short_run.events, field), equal_nan=True)


def test_handoff_changes_landing_and_fan_angles_less_than_stated(box_run):
    """The first 80 hand-offs of the short run, carried on inside MuJoCo to the ground, against the flight model."""
    short_run = box_run
    config = short_run.config
    parcel, t0, pos, vel, angvel = (x[:80] for x in short_run.handoff)
    diam = short_run.events.diameter_m[parcel]
    snapshot = float(np.round(t0.max() + 0.1, 3))
    lift = np.column_stack([np.zeros((len(t0), 2)), diam / 2])
    flight = fly_to_ground(FlightModel.from_config(config), pos - lift, vel, diam, 800.0, t0=t0, dt=2e-3,
                           snapshot_times=[snapshot])
    in_mujoco, snap = _keep_in_mujoco(config, t0, pos, vel, angvel, diam, snapshot=snapshot)
    assert np.all(in_mujoco.state == ev.LANDED) and np.all(np.isfinite(flight.land_time_s))
    rel = np.abs(flight.land_pos_m[:, 1] - in_mujoco.land_pos_m[:, 1]) / np.abs(in_mujoco.land_pos_m[:, 1])
    assert rel.max() < 0.005, rel.max()
    apex = metrics.outlet_point(short_run.events.exit_pos_m, 1)
    a = metrics.fan_angles(flight.snapshots[snapshot] + lift, disc=1, apex=apex)
    b = metrics.fan_angles(snap, disc=1, apex=apex)
    for key in ("inner_edge_deg", "outer_edge_deg"):
        assert abs(a[key] - b[key]) < 0.2, (key, a[key], b[key])


def _keep_in_mujoco(config, t0, pos, vel, angvel, diam, *, snapshot):
    """The stepping core with hand-off off: the given states fly and land inside MuJoCo."""
    # drag re-evaluated every 0.5 ms (held per round): the reference flight inside MuJoCo
    kept = config.replace(flight={"handoff": False}, feed={"pool_size": 3 * len(t0)},
                          solver={"guard_interval_steps": 10})
    model, _, pool = build_model(kept)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    events = ev.Events.allocate(len(t0))
    events.disc[:] = 1
    events.diameter_m[:] = diam
    stepper = Stepper(model, data, pool, kept, plan_feed(kept, duration_s=0.0, seed=1), events=events,
                      frame_times=[snapshot])
    classes = np.searchsorted(np.asarray(config.material.size_classes_mm) / 1000, diam - 1e-9)
    for when in np.unique(t0):
        stepper.run_until(float(when))
        for k in np.flatnonzero(t0 == when):
            stepper.adopt(int(k), pos=pos[k], vel=vel[k], angvel=angvel[k], size_class=int(classes[k]),
                          feed_time_s=float(when))
    while np.any(stepper.events.state != ev.LANDED) and data.time < t0.max() + 4.0:
        stepper.run_until(data.time + 0.1)
    frame = stepper.frames[0]
    snap = np.full((len(t0), 3), np.nan)
    snap[frame.parcel] = frame.pos_m
    return stepper.events, snap


def test_run_command_writes_a_complete_directory(tmp_path):
    out = tmp_path / "runs" / "short"
    assert main(["run", "--scene", "single", "--duration", "0.2", "--out", str(out), "--json"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "events.npz", "landings.npz", "model.xml",
                                                     "summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    # The default feed is the shipped landing set; the directory keeps a copy, which its config names.
    shipped = Config().feed.landings_file
    assert summary["feed_landings"]["sha256"] == landings_digest(shipped) == landings_digest(out / "landings.npz")
    for key in ("throw_distance_m", "exit_speed_mps", "fan_particles", "fan_snapshot", "mass_balance_kg",
                "particles_simulated", "wall_time_s", "sim_time_s", "numerical_error", "on_unit_at_end"):
        assert key in summary
    # 0.2 s is shorter than the steady window's start-up and end margin: no stream metric, said so.
    assert summary["steady_window_s"]["start"] == 0.2 and summary["steady_window_s"]["end"] < 0.2
    assert summary["throw_distance_m"]["p95"] is None and summary["fan_particles"]["inner_edge_deg"] is None
    assert set(summary["mass_balance_kg"]) == {"fed", "landed_by_end", "airborne_at_end_flown_on", "airborne",
                                               "on_unit", "removed", "lost"}
    assert summary["removals"]["count"] == 0 and summary["mass_balance_kg"]["removed"] == 0.0
    assert summary["mass_balance_kg"]["lost"] == 0.0
    events = load_events(out / "events.npz")
    assert (events.state != ev.PENDING).sum() == summary["particles_simulated"]
    # config.toml repeats the run exactly.
    assert load_config(out / "config.toml") == Config().replace(run={"scene": "single", "duration_s": 0.2},
                                                                feed={"landings_file": str(out / "landings.npz")})
    again = tmp_path / "again"
    assert main(["run", "--config", str(out / "config.toml"), "--out", str(again)]) == 0
    assert load_events(again / "events.npz").exit_vel_mps.tobytes() == events.exit_vel_mps.tobytes()
    assert not list(tmp_path.glob("runs/.*"))  # no staging left behind


def test_run_refuses_bad_input_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bad"
    assert main(["run", "--rpm", "-700", "--out", str(out)]) == 2
    assert "operation.speed_rpm" in capsys.readouterr().err
    assert main(["run", "--duration", "0", "--out", str(out)]) == 2
    assert not out.exists() and not list(tmp_path.iterdir())


def test_run_refuses_an_inlet_that_cannot_deliver_its_feed_and_writes_nothing(tmp_path, capsys):
    # A stream falling at 0.3 m/s cannot carry 1000 parcels/s of 5 mm spheres out of a
    # 15 mm box; a velocity component beyond 20 m/s is out of its range.
    out = tmp_path / "slow_inlet"
    assert main(["run", "--duration", "0.2", "--out", str(out), "--set", "feed.landings_file=",
                 "--set", "material.size_classes_mm=5",
                 "--set", "material.mass_fractions=1", "--set", "feed.feed_spread_m=0.0075",
                 "--set", "feed.inlet_height_m=0.015", "--set", "feed.inlet_velocity_mps=0,0,-0.3"]) == 2
    err = capsys.readouterr().err
    assert "feed.inlet_velocity_mps = (0, 0, -0.3)" in err and "allowed: at most 0.12" in err
    assert main(["run", "--out", str(out), "--set", "feed.inlet_velocity_mps=0,0,-25"]) == 2
    assert "allowed: 3 components, each in [-20, 20]" in capsys.readouterr().err
    assert main(["run", "--out", str(out), "--set", "feed.inlet_velocity_mps=0,-2"]) == 2
    assert not out.exists() and not list(tmp_path.iterdir())


def test_run_stopped_by_a_guard_leaves_no_complete_directory(tmp_path, capsys):
    out = tmp_path / "tight"
    code = main(["run", "--duration", "0.2", "--out", str(out), "--set", "solver.max_penetration_ratio=0.02"])
    assert code == 3
    assert not out.exists()
    error = json.loads((tmp_path / "tight.failed" / "error.json").read_text())
    assert error["guard"] == "penetration"
    assert "penetration" in capsys.readouterr().err


def test_run_takes_lists_of_tau_and_speed_like_every_command(tmp_path):
    out = tmp_path / "grid"
    assert main(["run", "--tau", "70,90", "--rpm", "700", "--duration", "0.05", "--out", str(out),
                 "--set", "feed.parcels_per_second=200"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["tau70_rpm700", "tau90_rpm700"]
    assert all((out / name / "summary.json").is_file() for name in ("tau70_rpm700", "tau90_rpm700"))


@pytest.mark.slow
def test_stream_metrics_of_a_2s_and_a_4s_run_agree_within_their_errors():
    """Exit speed and throwing distance over the steady window: a 2 s and a 4 s run, same seed,
    agree within 3 combined block-bootstrap SEs (the window leaves out the start-up and the parcels
    fed too late to be thrown, and every thrown parcel is landed)."""
    from spreader_mj.study.summary import build_summary

    runs = [build_summary(simulate(Config().replace(run={"scene": "single", "duration_s": d, "seed": 1})),
                          wall_time_s=0.0) for d in (2.0, 4.0)]
    for metric, keys in (("exit_speed_mps", ("mean", "p5", "p95")), ("throw_distance_m", ("p50", "p90", "p95"))):
        a, b = (r[metric] for r in runs)
        for k in keys:
            assert abs(a[k] - b[k]) < 3 * np.hypot(a[f"{k}_se"], b[f"{k}_se"]), (metric, k, a, b)
    assert runs[1]["throw_distance_m"]["parcels"] > 2 * runs[0]["throw_distance_m"]["parcels"]
    assert all(r["on_unit_at_end"]["in_steady_window"] == 0 for r in runs)


def test_run_command_says_when_the_pool_was_regrown(tmp_path, capsys, monkeypatch):
    from spreader_mj.sim import simulation
    monkeypatch.setattr(simulation, "default_pool_sizes", lambda config: np.full(5, 2))
    out = tmp_path / "run"
    assert main(["run", "--scene", "single", "--duration", "0.2", "--out", str(out)]) == 0
    regrown = json.loads((out / "summary.json").read_text())["solver_checks"]["pool_regrown"]
    assert regrown and all(g["regrown_to"] == 2 * g["bodies_per_disc"] for g in regrown)
    said = capsys.readouterr().out
    assert "pool regrown and the run restarted" in said
    assert f"size class {regrown[0]['size_class']} at {regrown[0]['time_s']:.3f} s: 2 → 4" in said


def test_a_run_too_short_for_a_steady_window_says_so_on_its_first_line(tmp_path, capsys):
    assert main(["run", "--duration", "0.1", "--out", str(tmp_path / "short")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.endswith("no steady window (the run is too short: see below)"), first


def test_parcels_that_fall_past_the_unit_are_reported_not_thrown(tmp_path, capsys):
    # The default landing set's stream falls nearly along the steep face (the full machine's
    # hopper): part of it passes the rim before it comes down to the blades. Those parcels never
    # touch the unit, so they are counted apart, in no stream metric.
    states = read_landings(Config().feed.landings_file).steady()
    above, toward = states.pos_disc_m[:, 0], -states.vel_disc_mps[:, 0]  # x′: the face normal
    along = np.hypot(states.vel_disc_mps[:, 1], states.vel_disc_mps[:, 2])
    assert np.median(above) > Config().geometry.blade_height_m and np.median(toward) < np.median(along) / 2
    out = tmp_path / "run"
    assert main(["run", "--scene", "single", "--duration", "0.6", "--set", "measure.steady_end_margin_s=0.1",
                 "--out", str(out)]) == 0
    said = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    e = load_events(out / "events.npz")
    window = summary["steady_window_s"]["start"], summary["steady_window_s"]["end"]
    fed = (e.state != ev.PENDING) & metrics.in_window(e.feed_time_s, window)
    past = fed & np.isnan(e.first_contact_time_s) & np.isin(e.state, (ev.AIRBORNE, ev.LANDED))
    missed = summary["missed_unit"]
    assert missed["parcels"] == past.sum() > 0
    assert missed["fraction_of_fed_mass"] == pytest.approx(e.mass_kg[past].sum() / e.mass_kg[fed].sum())
    assert summary["exit_speed_mps"]["parcels"] == np.sum(fed & np.isfinite(e.first_contact_time_s)
                                                          & np.all(np.isfinite(e.exit_vel_mps), axis=1))
    assert f"fell past the unit without touching it: {missed['parcels']} parcels" in said
