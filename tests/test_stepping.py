"""The stepping core: guards that fire on cases built to trip them, pool reuse, no tunnelling."""

import math

import mujoco
import numpy as np
import pytest

from spreader_mj.sim import events as ev
from spreader_mj.machine import frames
from spreader_mj.sim.feeding import FeedPlan
from spreader_mj.machine.model import build_model
from spreader_mj.config.params import Config
from spreader_mj.sim import simulation
from spreader_mj.sim.simulation import simulate
from spreader_mj.sim.feeding import plan_feed
from spreader_mj.sim.guards import GuardError
from spreader_mj.sim.stepping import Stepper


def _hand_fed(config, parcels=1):
    """A stepper with an empty plan and ``parcels`` event rows for parcels placed by hand."""
    model, _, pool = build_model(config)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    events = ev.Events.allocate(parcels)
    events.disc[:] = 1
    events.diameter_m[:] = pool.diameter_m[0]
    return Stepper(model, data, pool, config, FeedPlan.empty(), events=events), model, data


def _planned(config, plan):
    """A stepper of ``config``'s scene releasing ``plan``."""
    model, _, pool = build_model(config)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    return Stepper(model, data, pool, config, plan, events=plan.event_table(config)), model, data


def _shoot_at_blade(config, speed):
    """Fire the particle straight at blade 0's working face, from 2 cm in front of it."""
    stepper, model, data = _hand_fed(config)
    mujoco.mj_forward(model, data)
    g = model.geom("disc_px_blade0").id
    rot = data.geom_xmat[g].reshape(3, 3)
    normal = rot[:, 2]
    centre = data.geom_xpos[g]
    start = centre + normal * 0.02
    stepper.adopt(0, pos=start, vel=-normal * speed, size_class=0, feed_time_s=0.0)
    return stepper


@pytest.mark.parametrize("interval", [80, 5])  # the run in one round; in five 2 ms rounds
def test_tunnelling_guard_fires_for_a_thin_blade_without_speculative_contacts(interval):
    config = Config().replace(run={"scene": "particle"}, operation={"speed_rpm": 1.0},
                              geometry={"blade_thickness_m": 0.0005},
                              material={"reference_particle_mass_kg": 1e-6},
                              contact={"speculative": False, "friction_timeconst_s": 8e-4},
                              solver={"timestep_s": 4e-4, "guard_interval_steps": interval})
    stepper = _shoot_at_blade(config, 60.0)
    with pytest.raises(GuardError) as info:
        stepper.run_until(0.01)
    assert info.value.guard == "tunnelling" and "disc_px_blade0" in str(info.value)
    assert "turn on contact.speculative" in str(info.value)  # it is off
    # The lone parcel is the whole feed: its removal passes the limit. 2 cm at 60 m/s: the
    # crossing's time, within the first step.
    assert info.value.time_s == pytest.approx(0.02 / 60.0, rel=1e-3)


@pytest.mark.parametrize("plate, x, y, through", [
    ("disc_px_plate", 0.9, 0.0, True), ("disc_px_plate", 0.75, 0.75, False),  # inside the circle / its square only
    ("disc_px_blade2", 0.9, -0.5, True), ("disc_px_blade2", 1.2, 0.0, False),  # inside the box / past its end
])
def test_the_chord_test_tells_a_crossing_through_a_plate_from_one_beside_it(plate, x, y, through):
    # Two looks of one centre, on either side of a plate's mid-plane at (x, y) times the
    # plate's half extents in its own axes, the disc turned 1 rad.
    config = Config().replace(run={"scene": "single", "duration_s": 0.05})
    stepper, model, data = _hand_fed(config)
    data.qpos[stepper.spin_qpos] = 1.0
    mujoco.mj_kinematics(model, data)
    g = model.geom(plate).id
    half = model.geom_size[g, :2] if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX else model.geom_size[g, [0, 0]]
    local = np.array([[x * half[0], y * half[1], 0.001], [x * half[0], y * half[1], -0.001]])
    ends = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
    looks = np.column_stack([np.full(2, 1.0), ends])  # (2 looks, disc angle + one centre)
    slot_parcel = np.full(len(stepper.slot_parcel), -1)
    slot_parcel[0] = 7
    failure = stepper.tunnelling.check_looks(looks, np.array([0]), clock=(0.0, 1, 1), slot_parcel=slot_parcel,
                                             m=model)
    if through:
        assert failure.guard == "tunnelling" and plate in failure.detail and "particle 7" in failure.detail
        assert failure.slots.tolist() == [0]
        assert failure.time_s == pytest.approx([stepper.dt / 2])  # halfway between the looks: the crossing
        assert failure.pos_m == pytest.approx(ends.mean(axis=0)[None])
    else:
        assert failure is None
    slot_parcel[0] = -1  # parked during the round (removed by another guard): not checked
    assert stepper.tunnelling.check_looks(looks, np.array([0]), clock=(0.0, 1, 1), slot_parcel=slot_parcel,
                                          m=model) is None


def test_same_shot_with_speculative_contacts_bounces():
    config = Config().replace(run={"scene": "particle"}, operation={"speed_rpm": 1.0},
                              geometry={"blade_thickness_m": 0.0005},
                              material={"reference_particle_mass_kg": 1e-6}, solver={"timestep_s": 4e-4},
                              contact={"friction_timeconst_s": 8e-4})
    stepper = _shoot_at_blade(config, 60.0)
    model, data = stepper.m, stepper.d
    normal = data.geom_xmat[model.geom("disc_px_blade0").id].reshape(3, 3)[:, 2]
    stepper.run_until(0.002)
    rebound = float(stepper.velocities(np.array([0]))[0] @ normal)
    assert rebound == pytest.approx(0.6 * 60.0, rel=0.1)


def test_energy_guard_fires_on_a_particle_faster_than_the_machine_can_make_it():
    config = Config().replace(run={"scene": "particle"})
    stepper, model, data = _hand_fed(config)
    slot = stepper.adopt(0, pos=[0.16, 0.0, 0.6], vel=[0.0, 0.0, 1.0], size_class=0, feed_time_s=0.0)
    dof = model.jnt_dofadr[model.body_jntadr[model.body(f"particle_{slot}").id]]
    data.qvel[dof + 2] = 200.0  # energy from nowhere
    with pytest.raises(GuardError) as info:  # the lone parcel: its removal passes the limit
        stepper.run_until(0.005)
    assert info.value.guard == "energy" and "m/s" in str(info.value)
    assert stepper.events.state[0] == ev.REMOVED


def test_non_finite_guard_fires():
    config = Config().replace(run={"scene": "particle"})
    stepper, model, data = _hand_fed(config)
    stepper.adopt(0, pos=[0.16, 0.0, 0.6], vel=[np.nan, 0.0, 0.0], size_class=0, feed_time_s=0.0)
    with pytest.raises(GuardError) as info:
        stepper.run_until(0.005)
    assert info.value.guard == "non_finite"


@pytest.mark.parametrize("limit, other", [("max_penetration_ratio", "disc_px_"), ("max_squeeze_ratio", "particle_")])
def test_penetration_guard_fires_when_set_tight(limit, other):
    # Each limit on its own: steel (or ground) overlaps, then particle-particle ones.
    config = Config().replace(run={"scene": "single", "duration_s": 0.3}, solver={limit: 0.02})
    result = simulate(config)
    assert result.stopped["guard"] == "penetration"
    message = result.stopped["message"]
    assert "of its radius" in message and f"solver.{limit} = 0.02" in message and f"into {other}" in message
    # one parcel of the 0.3 s feed is more than 0.1 % of it: the first removal stops the run
    assert "solver.max_removed_mass_fraction = 0.001" in message
    assert np.count_nonzero(result.events.state == ev.REMOVED) == 1


def test_pool_guard_fires_when_the_pool_is_too_small():
    config = Config().replace(run={"scene": "single", "duration_s": 0.2}, feed={"pool_size": 5},
                              flight={"handoff": False})
    result = simulate(config)
    assert result.stopped["guard"] == "pool" and "feed.pool_size" in result.stopped["message"]
    assert result.stats["pool_regrown"] == []  # a pool the user set is not regrown


def _pool_of(monkeypatch, sizes):
    """Make the default pool ``sizes`` (per class and disc) for the runs that follow."""
    monkeypatch.setattr(simulation, "default_pool_sizes", lambda config: np.array(sizes))


def test_a_default_pool_that_runs_dry_is_regrown_and_the_run_is_that_of_the_larger_pool(monkeypatch):
    # Two bodies a class run dry within the first blade passings of the dual scene's
    # 1000 parcels/s a disc; each class is doubled when it does and the run starts over.
    config = Config().replace(run={"scene": "dual", "duration_s": 0.25})
    _pool_of(monkeypatch, [2] * 5)
    small = simulate(config)
    regrown = small.stats["pool_regrown"]
    assert small.stopped is None and regrown
    sizes = np.full(5, 2)
    for step in regrown:  # each doubles what the class had then
        assert step["bodies_per_disc"] == sizes[step["size_class"]] and step["regrown_to"] == 2 * step["bodies_per_disc"]
        assert 0 < step["time_s"] <= 0.25
        sizes[step["size_class"]] *= 2
    assert small.pool.size == 2 * sizes.sum() and small.timings_s["pool_regrowth_s"] > 0
    _pool_of(monkeypatch, sizes * 3)  # a pool that never runs dry
    large = simulate(config)
    assert large.stopped is None and large.stats["pool_regrown"] == []
    for name in ("state", "feed_time_s", "exit_time_s", "exit_pos_m", "exit_vel_mps", "land_pos_m"):
        a, b = getattr(small.events, name), getattr(large.events, name)
        assert a.tobytes() == b.tobytes(), name  # bit-identical: a parked body touches nothing
    assert [f.pos_m.tobytes() for f in small.exposure] == [f.pos_m.tobytes() for f in large.exposure]


def test_a_pool_that_stays_dry_after_its_regrowths_stops_the_run(monkeypatch):
    config = Config().replace(run={"scene": "single", "duration_s": 0.2})
    _pool_of(monkeypatch, [1] * 5)
    monkeypatch.setattr(simulation, "POOL_REGROWTHS", 1)
    result = simulate(config)
    dry = result.stopped["size_class"]
    assert result.stopped["guard"] == "pool" and "size class" in result.stopped["message"]
    assert [r["size_class"] for r in result.stats["pool_regrown"]].count(dry) == 1  # once, then it stops


def test_feed_guard_fires_when_the_inlet_stays_blocked():
    # Every release point of the first parcel put at the centre of disc 0's plate (a
    # cylinder about the spin axis: it stays there as the disc turns): the parcel, and
    # every one after it, waits; once it has waited longer than the guard allows, the
    # release stops the run naming the feed parameters to move.
    config = Config().replace(run={"scene": "single", "duration_s": 0.5})
    plan = plan_feed(config, duration_s=0.5, seed=3)
    model = build_model(config)[0]
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    plate = data.geom_xpos[model.geom("disc_px_plate").id]
    plan.pos_m[0] = plate
    plan.alt_pos_m[0] = plate
    stepper, model, data = _planned(config, plan)
    t0, limit, round_s = float(plan.time_s[0]), stepper.max_release_delay_allowed_s, stepper.interval * stepper.dt
    stepper.run_until(t0 + limit / 2)  # blocked: it waits
    assert np.all(stepper.events.state == ev.PENDING)
    assert limit / 2 - round_s <= stepper.max_release_delay_s <= limit / 2
    with pytest.raises(GuardError) as info:
        stepper.run_until(t0 + limit + 3 * round_s)
    assert info.value.guard == "feed" and "parcel 0" in str(info.value) and "feed.inlet_gap_m" in str(info.value)
    assert t0 + limit < info.value.time_s <= t0 + limit + round_s + 1e-9  # the first round past the limit


def test_pool_reuse_loses_nothing():
    config = Config().replace(run={"scene": "single", "duration_s": 0.6}, feed={"pool_size": 100, "landings_file": ""})
    result = simulate(config)
    assert result.stopped is None
    e = result.events
    released = e.state != ev.PENDING
    fed = released.sum()
    assert result.pool.size <= 105 and fed > 4 * result.pool.size  # every body served several parcels
    assert not np.any(e.state == ev.LOST)
    assert e.mass_kg[released].sum() == pytest.approx(
        sum(e.mass_kg[e.state == k].sum() for k in (ev.ON_UNIT, ev.AIRBORNE, ev.LANDED)))
    # Every released parcel is either still on the unit or has left it with an exit record.
    left = np.isin(e.state, (ev.AIRBORNE, ev.LANDED))
    assert np.all(np.isfinite(e.exit_time_s[left]) | np.isnan(e.first_contact_time_s[left]))
    assert result.stats["disc_speed_max_rel_error"] < 0.005


def test_mujoco_contact_dist_never_exceeds_the_true_signed_distance():
    # The penetration guard measures overlaps from the geometry only for
    # contacts whose -dist is deep enough; that is sound only if dist is never
    # above the true signed distance. Check it on every step of a crowded dual
    # run (particle-particle, blades, plates, ground) with small spheres in it.
    config = Config().replace(run={"scene": "dual", "duration_s": 0.25}, feed={"landings_file": ""})  # from t = 0
    stepper, model, data = _planned(config, plan_feed(config, duration_s=0.25, seed=3))
    worst, checked, deepest = [-np.inf], [0], {True: 0.0, False: 0.0}

    def check(s, t):
        n = data.ncon
        geom = data.contact.geom[:n]
        s0, s1 = s.bodies.geom_to_slot[geom[:, 0]], s.bodies.geom_to_slot[geom[:, 1]]
        particle = np.maximum(s0, s1) >= 0
        if particle.any():
            depth, ratio, _, _ = s.penetration.overlaps(geom[particle])
            worst[0] = max(worst[0], float(np.max(data.contact.dist[:n][particle] + depth)))
            squeeze = ((s0 >= 0) & (s1 >= 0))[particle]
            for kind in (True, False):
                if (squeeze == kind).any():
                    deepest[kind] = max(deepest[kind], float(ratio[squeeze == kind].max()))
            checked[0] += int(particle.sum())

    stepper.add_step_hook(check)
    stepper.run_until(0.25)
    assert checked[0] > 1000 and min(deepest.values()) > 0.05  # real, overlapping contacts of both kinds
    assert worst[0] <= 1e-9  # dist <= -(true overlap) on every one
    # the guard's records are exact
    assert stepper.max_squeeze_ratio == pytest.approx(deepest[True], rel=1e-9)
    assert stepper.max_penetration_ratio == pytest.approx(deepest[False], rel=1e-9)


@pytest.mark.parametrize("dt", [1e-4, 2e-4, 3e-4])
def test_no_tunnelling_of_the_smallest_spheres_at_900_rpm_up_to_the_largest_step_crowds_survive(dt):
    # At 4e-4 s crowds of 1.25 mm spheres sink more than 3 radii (the penetration
    # guard's default) into the blades (measured), so 3e-4 s is the largest step this
    # sweep can run through. The tunnelling guard looks every 0.1 ms or every step, so
    # a completed run had none. The friction time constant is kept at 3.5 steps, as
    # calibrated.
    config = Config().replace(run={"scene": "single", "duration_s": 0.12}, operation={"speed_rpm": 900},
                              material={"size_classes_mm": [1.25], "mass_fractions": [1.0]},
                              solver={"timestep_s": dt, "guard_interval_steps": 10},
                              feed={"parcels_per_second": 2000, "landings_file": ""},
                              contact={"friction_timeconst_s": 3.5 * dt})
    result = simulate(config)
    assert result.stopped is None, result.stopped
    assert result.stats["handoffs"] > 100  # the blades really threw them


def test_exit_state_is_the_state_at_the_rim_not_at_the_round_that_saw_it():
    # A small sphere (strong drag) thrown off a blade: the exit is seen up to a
    # round after it left the rim; the recorded exit velocity and position are
    # those of the step-by-step trajectory at the exit time, not at the round
    # (taking the round's velocity was off by 0.12 m/s here).
    config = Config().replace(run={"scene": "particle"}, material={"reference_particle_mass_kg": 8e-7})
    stepper, model, data = _hand_fed(config)
    phi0 = math.radians(135)
    data.qpos[model.jnt_qposadr[model.joint("disc_px_spin").id]] = -phi0
    mujoco.mj_forward(model, data)
    ax = frames.blade_axes(side=1, tilt_rad=math.radians(75), phi_rad=phi0)
    centre = frames.disc_centre(side=1, spacing_m=0.32)
    omega = 700 * math.pi / 30
    p = centre + ax[2] * 0.08 + ax[0] * 0.03 + ax[1] * (stepper.radius[0] + 0.002 + 1e-4)
    vel = np.cross(frames.spin_vector(side=1, tilt_rad=math.radians(75), omega_radps=omega), p - centre)
    stepper.adopt(0, pos=p, vel=vel, size_class=0, feed_time_s=0.0)
    track = []
    stepper.add_step_hook(lambda s, t: track.append((t, *s.positions(np.array([0]))[0],
                                                     *s.velocities(np.array([0]))[0])))
    stepper.run_until(0.06)
    e = stepper.events
    t_exit = float(e.exit_time_s[0])
    track = np.array(track)
    k = int(np.searchsorted(track[:, 0], t_exit))
    assert 0 < k < len(track) and track[-1, 0] - t_exit > 1e-3  # seen later than the crossing
    f = (t_exit - track[k - 1, 0]) / (track[k, 0] - track[k - 1, 0])
    at_exit = track[k - 1, 1:] + f * (track[k, 1:] - track[k - 1, 1:])
    speed = np.linalg.norm(at_exit[3:])
    assert speed > 10 and 2 * stepper.radius[0] < 0.0016  # a fast, small sphere
    assert np.linalg.norm(e.exit_vel_mps[0] - at_exit[3:]) < 2e-4 * speed
    assert np.linalg.norm(e.exit_pos_m[0] - at_exit[:3]) < 2e-4


def test_blade_frame_velocity_of_a_frictionless_radial_slide():
    # τ = 90°, no friction, no gravity: the particle slides out along the blade;
    # at the rim its velocity relative to the blade is radial, ω·sqrt(R² - r0²).
    config = Config().replace(run={"scene": "particle"}, geometry={"tau_deg": 90.0},
                              contact={"steel_friction": 0.0}, material={"gravity_mps2": 0.0})
    stepper, model, data = _hand_fed(config)
    omega = 700 * math.pi / 30
    tilt = math.radians(75)
    phi0 = math.radians(135)
    data.qpos[model.jnt_qposadr[model.joint("disc_px_spin").id]] = -phi0
    mujoco.mj_forward(model, data)
    ax = frames.blade_axes(side=1, tilt_rad=tilt, phi_rad=phi0)
    centre = frames.disc_centre(side=1, spacing_m=0.32)
    r = stepper.radius[0]
    p = centre + ax[2] * 0.08 + ax[0] * 0.03 + ax[1] * (r + 0.002 + 1e-4)
    vel = np.cross(frames.spin_vector(side=1, tilt_rad=tilt, omega_radps=omega), p - centre)
    stepper.adopt(0, pos=p, vel=vel, size_class=0, feed_time_s=0.0)
    stepper.run_until(0.05)
    v = stepper.events.exit_vel_blade_mps[0]
    radial = omega * math.sqrt(0.25 ** 2 - 0.08 ** 2)
    assert v[2] == pytest.approx(radial, rel=0.02)
    assert abs(v[1]) < 0.03 * radial and abs(v[0]) < 0.03 * radial


def test_parked_bodies_pairs_point_away_from_the_steel_and_come_back_on_release():
    config = Config().replace(run={"scene": "single"})
    compiled = build_model(config)[0]  # the same scene, its pairs as built
    built = np.stack([compiled.pair_geom1, compiled.pair_geom2], axis=1)
    stepper, model, data = _hand_fed(config)
    blades = config.geometry.blades_per_disc
    steel = {model.geom(f"disc_px_{name}").id for name in ["plate"] + [f"blade{k}" for k in range(blades)]}
    now = np.stack([model.pair_geom1, model.pair_geom2], axis=1)
    assert not (set(now.ravel().tolist()) & steel)  # every pair of the parked pool points away
    # Placed 0.6 m off the disc centre and flying away: live pairs, then handed off and parked at the round's end
    centre = frames.disc_centre(side=1, spacing_m=config.geometry.disc_spacing_m)
    slot = stepper.adopt(0, pos=centre + [0.0, 0.6, 0.0], vel=[0.0, 5.0, 0.0], size_class=3, feed_time_s=0.0)
    assert config.material.size_classes_mm[3] / 1000 == stepper.radius[slot] * 2  # a body of the class asked for
    rows = stepper.bodies.pair_rows(slot)
    assert len(rows) == 1 + blades  # plate and blades of its disc
    assert set(built[rows].ravel().tolist()) - {model.geom(f"particle_{slot}").id} == steel
    np.testing.assert_array_equal(np.stack([model.pair_geom1, model.pair_geom2], axis=1)[rows], built[rows])
    stepper.run_until(stepper.interval * stepper.dt)
    assert stepper.events.state[0] == ev.AIRBORNE and len(stepper.active_slots()) == 0
    assert not (set(np.stack([model.pair_geom1, model.pair_geom2], axis=1)[rows].ravel().tolist()) & steel)
    # parked bodies' pairs never make a contact: 200 steps of the empty scene have none
    mujoco.mj_step(model, data, nstep=200)
    assert data.ncon == 0


@pytest.mark.parametrize("scene", ["single", "dual"])
def test_plate_frames_turned_with_the_disc_angle_match_mujoco(scene):
    # The tunnelling guard's looks keep only centres and disc angles; the plates'
    # frames are worked out from the angles. They must be MuJoCo's own.
    config = Config().replace(run={"scene": scene, "duration_s": 0.05}, geometry={"tau_deg": 70.0})
    stepper, model, data = _planned(config, plan_feed(config, duration_s=0.05, seed=3))
    stepper.run_until(0.037)  # the discs have turned ~2.7 rad
    mujoco.mj_kinematics(model, data)
    plates = stepper.plates
    assert len(plates.steel) == len(stepper.sides) * (1 + config.geometry.blades_per_disc)
    points = np.random.default_rng(0).uniform(-0.6, 0.6, (50, 3)) + data.geom_xpos[plates.steel[0]]
    disc = plates.in_disc(points[None], data.qpos[stepper.spin_qpos][None])[0]
    ours = plates.in_plates(disc)
    for j, g in enumerate(plates.steel):
        theirs = (points - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
        np.testing.assert_allclose(ours[:, j], theirs, atol=1e-12)
    np.testing.assert_allclose(plates.heights(disc),
                               np.stack([(points - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)[:, 2]
                                         for g in plates.steel], axis=1), atol=1e-12)


def test_skip_to_turns_the_discs_on_at_their_rate_and_refuses_while_parcels_are_in_the_scene():
    # The full scene's clock jumps over the hopper's fill: the empty discs turn by ω·Δt.
    config = Config().replace(run={"scene": "single"})
    stepper, model, data = _hand_fed(config)
    q, dof = stepper.spin_qpos[0], stepper.spin_dof[0]
    angle, rate = float(data.qpos[q]), float(data.qvel[dof])
    assert abs(rate) == pytest.approx(config.operation.omega_radps)  # keyframe 'spinning'
    stepper.skip_to(0.1)
    assert data.time == 0.1
    assert data.qpos[q] == pytest.approx(math.remainder(angle + rate * 0.1, 2 * math.pi), abs=1e-12)
    stepper.adopt(0, pos=[0.16, 0.0, 0.6], vel=[0.0, 0.0, 1.0], size_class=0, feed_time_s=0.1)
    with pytest.raises(ValueError, match="in the scene"):
        stepper.skip_to(0.2)
