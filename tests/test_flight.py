"""Flight after the throwing unit: accuracy against closed form and a DOP853 reference."""

import math

import numpy as np
import pytest

from spreader_mj.config import params
from spreader_mj.sim.flight import (FlightModel, acceleration, fly_to_ground, reference_trajectory,
                                step, vacuum_landing)

G = 9.81
GROUND = -1.0
RHO = 800.0


def launch(speed, elev_deg, azim_deg=0.0, z0=0.25):
    e, a = math.radians(elev_deg), math.radians(azim_deg)
    return (np.array([0.1, 0.0, z0]),
            speed * np.array([math.sin(a) * math.cos(e), math.cos(a) * math.cos(e), math.sin(e)]))


def test_from_config_uses_ground_and_material():
    cfg = params.Config().replace(geometry={"disc_height_m": 1.3}, flight={"drag_coefficient": 0.5})
    m = FlightModel.from_config(cfg)
    assert m.ground_z_m == -1.3 and m.drag_coefficient == 0.5
    assert m.gravity_mps2 == 9.81 and m.air_density_kgpm3 == 1.2 and m.drag and not m.magnus


def test_drag_deceleration_at_20_mps_is_about_40():
    m = FlightModel()
    a = acceleration(m, [[0.0, 20.0, 0.0]], 0.005, RHO)[0]
    expected = 3 * 1.2 * 0.44 * 20.0**2 / (4 * RHO * 0.005)
    assert expected == pytest.approx(39.6)
    assert -a[1] == pytest.approx(expected, rel=1e-12)
    assert a[0] == 0.0 and a[2] == pytest.approx(-G)
    # drag off: gravity only
    a0 = acceleration(FlightModel(drag=False), [[3.0, 20.0, -4.0]], 0.005, RHO)[0]
    assert np.array_equal(a0, [0.0, 0.0, -G])


def test_drag_opposes_relative_velocity_in_moving_air():
    m = FlightModel(air_velocity_mps=(3.6, 0.0, 0.0))
    a = acceleration(m, [[3.6, 0.0, 0.0]], 0.005, RHO)[0]  # at rest in the air
    assert np.allclose(a, [0.0, 0.0, -G])


def test_magnus_is_rubinow_keller_and_needs_omega():
    m = FlightModel(drag=False, magnus=True)
    with pytest.raises(ValueError):
        acceleration(m, [[0.0, 20.0, 0.0]], 0.005, RHO)
    w = np.array([[100.0, 0.0, 0.0]])  # spin about +x, flying +y: lift along +z
    a = acceleration(m, [[0.0, 20.0, 0.0]], 0.005, RHO, omega=w)[0]
    assert a[2] + G == pytest.approx(3 * 1.2 / (4 * RHO) * 100.0 * 20.0)


def test_step_is_fourth_order():
    m = FlightModel()
    p0, v0 = launch(25.0, 30.0)
    ref = reference_trajectory(m, p0, v0, 0.002, RHO).solution.sol
    errs = []
    for h in (0.02, 0.01):
        p, v = p0[None], v0[None]
        for _ in range(int(round(0.2 / h))):
            p, v = step(m, p, v, 0.002, RHO, h)
        errs.append(np.linalg.norm(p[0] - ref(0.2)[:3]))
    assert 12 < errs[0] / errs[1] < 20  # 2^4 = 16


@pytest.mark.parametrize("elev", [-20.0, 0.0, 25.0, 60.0, 85.0])
def test_vacuum_landing_matches_closed_form(elev):
    m = FlightModel(drag=False, ground_z_m=GROUND)
    p0, v0 = launch(25.0, elev, azim_deg=10.0)
    t_ref, land_ref = vacuum_landing(p0, v0, G, GROUND)
    res = fly_to_ground(m, p0[None], v0[None], 0.005, RHO, t0=0.3217, dt=1e-3)
    assert np.linalg.norm(res.land_pos_m[0] - land_ref) < 1e-6  # requirement: 1 mm
    assert res.land_time_s[0] - 0.3217 == pytest.approx(t_ref, abs=1e-9)
    assert res.land_pos_m[0, 2] == GROUND


def test_closed_form_itself():
    t, land = vacuum_landing([0.0, 0.0, 0.0], [0.0, 10.0, 0.0], G, -G / 2)  # falls g/2 in 1 s
    assert t == pytest.approx(1.0) and np.allclose(land, [0.0, 10.0, -G / 2])


@pytest.mark.parametrize("d", [1.25e-3, 5e-3, 25e-3])
@pytest.mark.parametrize("elev", [0.0, 30.0, 70.0])
def test_drag_landing_matches_reference(d, elev):
    m = FlightModel(ground_z_m=GROUND)
    p0, v0 = launch(25.0, elev, azim_deg=-8.0)
    ref = reference_trajectory(m, p0, v0, d, RHO)
    res = fly_to_ground(m, p0[None], v0[None], d, RHO, t0=1.23456, dt=1e-3)
    assert np.linalg.norm(res.land_pos_m[0] - ref.pos_m) < 1e-6  # requirement: 1 mm
    assert res.land_time_s[0] - 1.23456 == pytest.approx(ref.time_s, abs=1e-9)
    assert np.allclose(res.land_vel_mps[0], ref.vel_mps, atol=1e-6)


def test_coarse_step_still_within_a_millimetre():
    m = FlightModel(ground_z_m=GROUND)
    p0, v0 = launch(25.0, 40.0)
    ref = reference_trajectory(m, p0, v0, 1.25e-3, RHO)
    res = fly_to_ground(m, p0[None], v0[None], 1.25e-3, RHO, t0=0.0005, dt=2e-2)
    assert np.linalg.norm(res.land_pos_m[0] - ref.pos_m) < 1e-3


def test_drag_shortens_the_throw():
    p0, v0 = launch(25.0, 30.0)
    vac = fly_to_ground(FlightModel(drag=False), p0[None], v0[None], 5e-3, RHO, t0=0.0)
    air = fly_to_ground(FlightModel(), p0[None], v0[None], 5e-3, RHO, t0=0.0)
    assert air.land_pos_m[0, 1] < 0.8 * vac.land_pos_m[0, 1]


def _batch(n, seed=3):
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), rng.uniform(0.1, 0.3, n)]
    sp, el = rng.uniform(10, 25, n), np.radians(rng.uniform(-10, 70, n))
    vel = np.c_[rng.normal(0, 3, n), sp * np.cos(el), sp * np.sin(el)]
    d = rng.choice([1.25e-3, 3.75e-3, 7.5e-3, 12.5e-3, 25e-3], n)
    t0 = rng.uniform(0.0, 0.5, n)
    return pos, vel, d, t0


def test_batch_with_staggered_launches_equals_one_at_a_time():
    m = FlightModel(ground_z_m=GROUND)
    pos, vel, d, t0 = _batch(40)
    snaps = [0.25, 0.5, 1.0]
    res = fly_to_ground(m, pos, vel, d, RHO, t0=t0, dt=2e-3, snapshot_times=snaps)
    assert res.landed.all()
    for i in range(len(d)):
        one = fly_to_ground(m, pos[i:i + 1], vel[i:i + 1], d[i], RHO, t0=t0[i], dt=2e-3,
                            snapshot_times=snaps)
        assert np.allclose(one.land_pos_m[0], res.land_pos_m[i], rtol=0, atol=1e-12)
        assert one.land_time_s[0] == pytest.approx(res.land_time_s[i], abs=1e-13)
        for t in snaps:
            assert np.allclose(one.snapshots[t][0], res.snapshots[t][i], rtol=0, atol=1e-12,
                               equal_nan=True)


def test_snapshots_are_exact_and_nan_outside_flight():
    m = FlightModel(ground_z_m=GROUND)
    pos, vel, d, t0 = _batch(12, seed=5)
    snaps = [0.0, 0.2, 0.3337, 0.6, 2.0, 8.0]
    res = fly_to_ground(m, pos, vel, d, RHO, t0=t0, dt=1e-3, snapshot_times=snaps)
    for i in range(len(d)):
        ref = reference_trajectory(m, pos[i], vel[i], d[i], RHO)
        for t in snaps:
            got = res.snapshots[t][i]
            if t < t0[i] or t >= res.land_time_s[i]:
                assert np.all(np.isnan(got))
            else:
                assert np.linalg.norm(got - ref.solution.sol(t - t0[i])[:3]) < 1e-8
                assert np.linalg.norm(res.snapshot_velocities[t][i]
                                      - ref.solution.sol(t - t0[i])[3:]) < 1e-7
    assert np.isnan(res.snapshots[8.0]).all()  # everything is down by then
    assert np.isfinite(res.snapshots[2.0]).any()


def test_start_below_ground_and_time_out():
    m = FlightModel(ground_z_m=GROUND)
    pos = np.array([[0.0, 0.0, -1.5], [0.0, 0.0, 0.0]])
    vel = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 30.0]])
    res = fly_to_ground(m, pos, vel, 5e-3, RHO, t0=[0.1, 0.2], t_max=0.5)
    assert res.land_time_s[0] == 0.1 and np.array_equal(res.land_pos_m[0], pos[0])
    assert np.isnan(res.land_time_s[1]) and np.all(np.isnan(res.land_pos_m[1]))
    assert res.final_time_s[1] == pytest.approx(0.7, abs=1.5e-3) and res.final_pos_m[1, 2] > 0


def test_magnus_flight_matches_reference():
    m = FlightModel(ground_z_m=GROUND, magnus=True)
    p0, v0 = launch(20.0, 20.0)
    w = np.array([50.0, 0.0, 30.0])
    ref = reference_trajectory(m, p0, v0, 7.5e-3, RHO, omega=w)
    res = fly_to_ground(m, p0[None], v0[None], 7.5e-3, RHO, t0=0.0, omega=w[None])
    assert np.linalg.norm(res.land_pos_m[0] - ref.pos_m) < 1e-6
    plain = fly_to_ground(FlightModel(ground_z_m=GROUND), p0[None], v0[None], 7.5e-3, RHO, t0=0.0)
    assert res.land_pos_m[0, 1] > plain.land_pos_m[0, 1]  # backspin-like lift carries it further
