"""Local guard failures remove just the offending parcel; the run goes on, books it, and stops past the limit.

Each guard is provoked deterministically in a hand-fed single-disc scene: three
parcels, one made to trip the guard, two bystanders that must be left alone.
"""

import mujoco
import numpy as np
import pytest

from spreader_mj.config.params import Config
from spreader_mj.machine.model import build_model
from spreader_mj.measure import metrics
from spreader_mj.sim import events as ev
from spreader_mj.sim.feeding import FeedPlan
from spreader_mj.sim.guards import GuardError
from spreader_mj.sim.simulation import simulate
from spreader_mj.sim.stepping import Stepper

PARCEL_KG = 1e-4
BYSTANDERS = ([0.5, 0.3, 0.6], [0.5, -0.3, 0.6])  # in the air, far from the unit and each other (m)


def _scene(**sections):
    """A single-disc stepper with three event rows of PARCEL_KG each and an empty plan;
    ``sections`` override the config (removals allowed up to half the feed unless given; a
    small pool, which also spares sizing one for a slow disc)."""
    solver = {"max_removed_mass_fraction": 0.5, **sections.pop("solver", {})}
    config = Config().replace(run={"scene": "single", "duration_s": 0.05}, solver=solver,
                              feed={"pool_size": 20}, **sections)
    model, _, pool = build_model(config)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("spinning").id)
    events = ev.Events.allocate(3)
    events.disc[:] = 1
    events.mass_kg[:] = PARCEL_KG
    stepper = Stepper(model, data, pool, config, FeedPlan.empty(), events=events)
    mujoco.mj_forward(model, data)
    return stepper


def _adopt(stepper, parcel, pos, vel=(0.0, 0.0, 0.0), size_class=0):
    d = np.asarray(stepper.config.material.size_classes_mm)[size_class] / 1000
    stepper.events.diameter_m[parcel] = d
    return stepper.adopt(parcel, pos=pos, vel=vel, size_class=size_class, feed_time_s=0.0)


def _bystanders(stepper, first=1):
    for k, pos in enumerate(BYSTANDERS):
        _adopt(stepper, first + k, pos, size_class=2)


def _assert_only_parcel_0_removed(stepper, reason):
    e = stepper.events
    assert e.state[0] == ev.REMOVED and ev.REMOVAL_REASONS[e.removal_reason[0]] == reason
    assert np.all(e.state[1:] == ev.ON_UNIT) and np.all(e.removal_reason[1:] == 0)
    assert np.all(np.isnan(e.removal_time_s[1:]))
    assert stepper.slot_parcel.tolist().count(0) == 0  # its body is back in the pool
    assert sorted(stepper.slot_parcel[stepper.active_slots()].tolist()) == [1, 2]
    balance = metrics.mass_balance(e, end_time_s=stepper.d.time)
    assert balance["removed"] == pytest.approx(PARCEL_KG) and balance["on_unit"] == pytest.approx(2 * PARCEL_KG)
    assert balance["lost"] == 0.0
    r = metrics.removals(e)
    assert r["count"] == 1 and r["mass_kg"] == pytest.approx(PARCEL_KG)
    assert r["fraction_of_fed_mass"] == pytest.approx(1 / 3)
    assert r["by_reason"] == {name: int(name == reason) for name in ev.REMOVAL_REASONS if name}


def test_a_squeezed_particle_is_removed_and_the_other_of_the_pair_stays():
    # A 1.25 mm sphere put 1 mm deep into a 7.5 mm one (0.8 of the small radius) in the
    # air: beyond a 0.5 squeeze limit at the first look. The larger is parcel 1.
    stepper = _scene(solver={"max_squeeze_ratio": 0.5})
    _bystanders(stepper)
    big = np.array(BYSTANDERS[0])
    small = big + [0.0, 0.0, (7.5e-3 + 1.25e-3) / 2 - 1e-3]
    _adopt(stepper, 0, small, size_class=0)
    stepper.run_until(0.004)
    _assert_only_parcel_0_removed(stepper, "squeeze")
    e = stepper.events
    assert e.removal_time_s[0] == pytest.approx(stepper.dt * stepper.tunnel_every)  # the first look
    assert np.linalg.norm(e.removal_pos_m[0] - small) < 1e-3


def test_a_particle_sunk_into_the_ground_is_removed():
    stepper = _scene(solver={"max_penetration_ratio": 0.1})
    _bystanders(stepper)
    r = 1.25e-3 / 2
    sunk = [0.5, 0.0, stepper.ground_z + 0.5 * r]  # half a radius into the ground
    _adopt(stepper, 0, sunk, size_class=0)
    stepper.run_until(0.004)
    _assert_only_parcel_0_removed(stepper, "penetration")
    assert stepper.events.removal_pos_m[0, 2] < stepper.ground_z + r


def test_a_particle_faster_than_the_machine_is_removed_with_its_speed():
    stepper = _scene()
    _bystanders(stepper)
    slot = _adopt(stepper, 0, [0.5, 0.0, 0.8])
    stepper.d.qvel[stepper.bodies.qvel_xyz[slot, 2]] = 300.0  # energy from nowhere
    stepper.run_until(0.01)
    _assert_only_parcel_0_removed(stepper, "energy")
    e = stepper.events
    assert e.removal_time_s[0] == pytest.approx(stepper.interval * stepper.dt)  # the first round's end
    assert e.removal_speed_mps[0] == pytest.approx(300.0, rel=0.01) and e.removal_speed_mps[0] > stepper.v_max


def _shoot_through_blade(stepper, speed):
    """Parcel 0 fired at blade 0's face from 2 cm before its mid-plane; returns (the blade's
    centre, its normal)."""
    g = stepper.m.geom("disc_px_blade0").id
    normal = stepper.d.geom_xmat[g].reshape(3, 3)[:, 2]
    centre = stepper.d.geom_xpos[g].copy()
    _adopt(stepper, 0, centre + 0.02 * normal, vel=-speed * normal, size_class=0)
    return centre, normal


THIN_BLADE = dict(operation={"speed_rpm": 1.0}, geometry={"blade_thickness_m": 0.0005},
                  contact={"speculative": False, "friction_timeconst_s": 8e-4})


def test_a_particle_through_a_blade_is_removed_at_the_crossing():
    stepper = _scene(solver={"timestep_s": 4e-4}, **THIN_BLADE)
    _bystanders(stepper)
    centre, normal = _shoot_through_blade(stepper, 60.0)
    stepper.run_until(0.01)
    _assert_only_parcel_0_removed(stepper, "tunnelling")
    e = stepper.events
    assert e.removal_time_s[0] == pytest.approx(0.02 / 60.0, rel=1e-3)  # 2 cm at 60 m/s, not the look after
    assert abs((e.removal_pos_m[0] - centre) @ normal) < 1e-4  # on the blade's mid-plane
    assert e.removal_speed_mps[0] == pytest.approx(60.0, rel=0.01)


@pytest.mark.parametrize("speculative", [True, False])
def test_the_tunnelling_advice_names_only_settings_not_already_on(speculative):
    stepper = _scene(solver={"max_removed_mass_fraction": 0.0, "timestep_s": 4e-4},
                     **dict(THIN_BLADE, contact={"speculative": speculative, "friction_timeconst_s": 8e-4}))
    assert ("contact.speculative" in stepper.tunnelling.advice) is (not speculative)
    assert "solver.timestep_s" in stepper.tunnelling.advice


def test_removals_past_the_limit_stop_the_run_with_the_guards_diagnosis():
    # One parcel of three is a third of the feed: over a limit of 0.2.
    stepper = _scene(solver={"max_removed_mass_fraction": 0.2, "timestep_s": 4e-4}, **THIN_BLADE)
    _bystanders(stepper)
    _shoot_through_blade(stepper, 60.0)
    with pytest.raises(GuardError) as info:
        stepper.run_until(0.01)
    message = str(info.value)
    assert info.value.guard == "tunnelling" and "disc_px_blade0" in message
    assert "solver.max_removed_mass_fraction = 0.2" in message and "lower solver.timestep_s" in message
    assert info.value.time_s == pytest.approx(0.02 / 60.0, rel=1e-3)
    assert stepper.events.state[0] == ev.REMOVED  # booked before the stop: nothing hidden


def test_a_non_local_failure_still_stops_the_run_whatever_the_limit():
    stepper = _scene(solver={"max_removed_mass_fraction": 1.0})
    _bystanders(stepper)
    _adopt(stepper, 0, [0.5, 0.0, 0.8], vel=[np.nan, 0.0, 0.0])
    with pytest.raises(GuardError) as info:
        stepper.run_until(0.01)
    assert info.value.guard == "non_finite"


def test_a_run_with_removals_goes_on_and_books_them_in_its_summary():
    # A squeeze limit no contact of a loaded disc meets: every local failure is removed
    # while they stay under the limit; the mass balance still closes.
    from spreader_mj.study.summary import build_summary

    config = Config().replace(run={"scene": "single", "duration_s": 0.3},
                              solver={"max_squeeze_ratio": 0.02, "max_removed_mass_fraction": 1.0})
    result = simulate(config)
    assert result.stopped is None
    summary = build_summary(result, wall_time_s=0.0)
    r, m = summary["removals"], summary["mass_balance_kg"]
    assert r["count"] >= 1 and r["by_reason"]["squeeze"] >= 1
    assert r["count"] == int(np.count_nonzero(result.events.state == ev.REMOVED))
    assert m["removed"] == pytest.approx(r["mass_kg"]) and m["lost"] == 0.0
    assert m["fed"] == pytest.approx(sum(v for k, v in m.items() if k != "fed"))
    e = result.events
    gone = e.state == ev.REMOVED
    assert np.all(np.isfinite(e.removal_time_s[gone])) and np.all(np.isfinite(e.removal_pos_m[gone]))
    assert np.all(np.isnan(e.removal_time_s[~gone]))
