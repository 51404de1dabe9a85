"""Metrics on hand-made event sets with known answers, and the event table itself."""

import math

import numpy as np
import pytest
from scipy.special import erfinv

from spreader_mj.sim import events as ev
from spreader_mj.sim.events import Events, load_events, mirror_events, save_events
from spreader_mj.sim.flight import FlightModel, fly_to_ground
from spreader_mj.measure.metrics import (DEFINITIONS, density_edges, dual_fan_angles, exit_speed_stats,
                                 fan_angles, fan_edge_spread, mass_balance, mirrored_fan_angles, outlet_point, removals,
                                 stream_fan_angles, throw_distance, weighted_percentile)

# ---------------------------------------------------------------- event table


def _table(n=6, seed=0):
    rng = np.random.default_rng(seed)
    e = Events.allocate(n)
    e.disc[:] = 1
    e.diameter_m[:] = 5e-3
    e.mass_kg[:] = rng.uniform(0.001, 0.01, n)
    e.count[:] = e.mass_kg / 4e-4
    e.feed_time_s[:] = np.arange(n) * 0.01
    e.exit_time_s[:3] = 0.5
    e.exit_pos_m[:3] = rng.normal(size=(3, 3))
    e.exit_vel_mps[:3] = rng.normal(size=(3, 3))
    e.exit_vel_blade_mps[:3] = rng.normal(size=(3, 3))
    e.land_pos_m[:2] = rng.normal(size=(2, 3))
    e.land_time_s[:2] = 1.5
    e.state[:] = [ev.LANDED, ev.LANDED, ev.AIRBORNE, ev.ON_UNIT, ev.PENDING, ev.LOST]
    return e


def test_allocate_empty_and_concatenate():
    e = Events.allocate(4)
    assert len(e) == 4 and e.exit_pos_m.shape == (4, 3) and np.isnan(e.land_time_s).all()
    assert e.disc.dtype == np.int8 and e.state.dtype == np.int8 and (e.state == ev.PENDING).all()
    assert len(Events.empty()) == 0 and Events.empty().land_pos_m.shape == (0, 3)
    both = Events.concatenate([_table(), Events.empty(), _table(seed=1)])
    assert len(both) == 12 and np.array_equal(both.mass_kg[6:], _table(seed=1).mass_kg)
    assert len(ev.concatenate([])) == 0
    with pytest.raises(ValueError):
        Events(**{**Events.allocate(3).as_dict(), "exit_pos_m": np.zeros((2, 3))})


def test_state_codes_are_distinct():
    codes = [ev.PENDING, ev.ON_UNIT, ev.AIRBORNE, ev.LANDED, ev.LOST, ev.REMOVED]
    assert codes == [0, 1, 2, 3, 4, 5] and set(ev.STATE_NAMES) == set(codes)


def test_save_load_roundtrip_is_atomic(tmp_path):
    e = _table()
    path = save_events(tmp_path / "sub" / "events.npz", e)
    assert path.exists() and [p.name for p in path.parent.iterdir()] == ["events.npz"]
    back = load_events(path)
    for name in ev.field_names():
        a, b = getattr(e, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), name
    save_events(path, Events.empty())  # replaces
    assert len(load_events(path)) == 0


def test_load_fills_optional_and_rejects_missing(tmp_path):
    cols = _table().as_dict()
    cols.pop("exit_angvel_radps")
    np.savez(tmp_path / "old.npz", **cols)
    assert np.isnan(load_events(tmp_path / "old.npz").exit_angvel_radps).all()
    cols.pop("mass_kg")
    np.savez(tmp_path / "bad.npz", **cols)
    with pytest.raises(ValueError, match="mass_kg"):
        load_events(tmp_path / "bad.npz")


def test_mirror_events():
    e = _table()
    e.exit_angvel_radps[:3] = [[1.0, 2.0, 3.0]] * 3
    m = mirror_events(e)
    assert np.array_equal(m.disc, -e.disc)
    for name in ("exit_pos_m", "exit_vel_mps", "land_pos_m"):
        a, b = getattr(e, name), getattr(m, name)
        assert np.array_equal(b[:, 0], -a[:, 0], equal_nan=True)
        assert np.array_equal(b[:, 1:], a[:, 1:], equal_nan=True)
    assert np.array_equal(m.exit_vel_blade_mps, e.exit_vel_blade_mps, equal_nan=True)
    assert np.array_equal(m.exit_angvel_radps[0], [1.0, -2.0, -3.0])  # axial vector
    assert np.array_equal(m.state, e.state) and np.array_equal(m.mass_kg, e.mass_kg)
    assert np.array_equal(mirror_events(m).exit_pos_m, e.exit_pos_m, equal_nan=True)
    assert e.disc[0] == 1  # input untouched


# --------------------------------------------------------------- percentiles


def test_weighted_percentile_equal_masses():
    y = np.arange(1.0, 101.0)
    rng = np.random.default_rng(1)
    shuffled = rng.permutation(y)
    assert weighted_percentile(shuffled, 1.0, 50) == 50.0
    assert weighted_percentile(shuffled, 1.0, 90) == 90.0
    assert weighted_percentile(shuffled, 1.0, 95) == 95.0
    assert weighted_percentile(shuffled, 1.0, 0) == 1.0 and weighted_percentile(shuffled, 1.0, 100) == 100.0
    assert weighted_percentile(shuffled, 1.0, 50.5) == 51.0  # steps, no interpolation


def test_weighted_percentile_unequal_masses_and_numpy_agrees():
    y = np.array([10.0, 20.0, 30.0, 40.0])
    m = np.array([0.5, 0.2, 0.2, 0.1])  # cumulative 0.5, 0.7, 0.9, 1.0
    assert weighted_percentile(y, m, 50) == 10.0
    assert weighted_percentile(y, m, 50.01) == 20.0
    assert weighted_percentile(y, m, 90) == 30.0
    assert weighted_percentile(y, m, 95) == 40.0
    rng = np.random.default_rng(2)
    x, w = rng.normal(size=200), rng.uniform(0.1, 2.0, 200)
    for p in (5, 37.5, 50, 90, 95):
        assert weighted_percentile(x, w, p) == np.percentile(x, p, weights=w, method="inverted_cdf")
    with pytest.raises(ValueError):
        weighted_percentile([np.nan], [1.0], 50)


def test_throw_distance_known_landings():
    # 10 kg at 5 m, 5 kg at 12 m, 3 kg at 20 m, 2 kg at 30 m; one parcel still in the air
    y = np.array([20.0, 5.0, np.nan, 30.0, 12.0])
    m = np.array([3.0, 10.0, 7.0, 2.0, 5.0])
    td = throw_distance(y, m)
    # cumulative fraction of the 20 kg landed: 0.5 at 5, 0.75 at 12, 0.9 at 20, 1.0 at 30
    assert (td["p50"], td["p90"], td["p95"]) == (5.0, 20.0, 30.0)
    assert td["parcels"] == 4 and td["mass_kg"] == 20.0
    with pytest.raises(ValueError):
        throw_distance([np.nan, np.nan], 1.0)


def test_exit_speed_stats_unweighted():
    speeds = np.arange(1.0, 22.0)  # 21 parcels, 1..21 m/s
    dirs = np.random.default_rng(3).normal(size=(21, 3))
    v = speeds[:, None] * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    v = np.vstack([v, [[np.nan] * 3]])
    s = exit_speed_stats(v)
    assert s["mean"] == pytest.approx(11.0) and s["parcels"] == 21
    assert s["p5"] == pytest.approx(2.0) and s["p95"] == pytest.approx(20.0)  # linear interpolation


# ---------------------------------------------------------------- fan angles


def _fan(side, apex, inner, outer, n=1200, seed=0, fringe=0):
    """A fan of uniform density: n particles evenly spread in angle over [inner, outer] and in x-z
    distance over the band, at random depths; ``fringe`` sparse extra ones at any angle in the band;
    and rows the band leaves out."""
    rng = np.random.default_rng(seed)
    theta = np.radians(np.r_[np.linspace(inner, outer, n), rng.uniform(-85.0, 85.0, fringe)])
    r = rng.uniform(0.5, 2.0, theta.size)
    p = np.c_[apex[0] + side * r * np.sin(theta), apex[1] + rng.uniform(0.5, 8.0, theta.size),
              apex[2] + r * np.cos(theta)]
    out = rng.uniform(-80.0, 80.0, 40)  # at angles far outside the fan, but outside the band
    junk = np.r_[np.c_[apex[0] + side * 0.3 * np.sin(np.radians(out[:20])), np.full(20, 4.0),
                       apex[2] + 0.3 * np.cos(np.radians(out[:20]))],    # nearer than 0.5 m
                 np.c_[apex[0] + side * 3.0 * np.sin(np.radians(out[20:])), np.full(20, 4.0),
                       apex[2] + 3.0 * np.cos(np.radians(out[20:]))],    # farther than 2 m
                 [[apex[0] + side * 1.0, 4.0, apex[2] - 0.5],            # below the apex
                  [np.nan, np.nan, np.nan]]]                             # not airborne
    return rng.permutation(np.vstack([p, junk]))


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("inner,outer", [(5.0, 30.0), (-12.0, 18.0), (-25.0, -5.0)])
def test_fan_angles_known_edges(side, inner, outer):
    # A uniform fan wide next to the kernel: its half-density edges are its true edges.
    apex = np.array([side * 0.2, 0.15, 0.3])
    f = fan_angles(_fan(side, apex, inner, outer), disc=side, apex=apex)
    assert f["inner_edge_deg"] == pytest.approx(inner, abs=0.1)
    assert f["outer_edge_deg"] == pytest.approx(outer, abs=0.1)
    assert f["scattering_angle_deg"] == pytest.approx(outer - inner, abs=0.2)
    assert f["particles"] == 1200  # the band's only
    assert f["band_m"] == [0.5, 2.0] and f["edge_fraction"] == 0.5 and f["bandwidth_deg"] == 3.0


def test_fan_edges_ignore_a_sparse_fringe():
    # 8 % of the particles spread thinly over every angle (slowed or scattered parcels): the edges of
    # the dense stream stay where they are, where 2 % / 98 % quantiles would sit in the fringe.
    apex = np.array([0.2, 0.0, 0.3])
    f = fan_angles(_fan(1, apex, -10.0, 15.0, fringe=100), disc=1, apex=apex)
    assert f["inner_edge_deg"] == pytest.approx(-10.0, abs=0.5)
    assert f["outer_edge_deg"] == pytest.approx(15.0, abs=0.5)
    assert f["particles"] == 1300


def test_density_edges_of_a_peaked_fan():
    # A Gaussian fan (sigma 5 deg) smoothed by the 3 deg kernel: half maximum at 1.1774 * sqrt(5^2 + 3^2).
    theta = 4.0 + 5.0 * math.sqrt(2.0) * erfinv(np.linspace(-0.9998, 0.9998, 20001))
    e = density_edges(theta)
    half = 1.1774 * math.hypot(5.0, 3.0)
    assert e["axis_deg"] == pytest.approx(4.0, abs=0.05)
    assert e["inner_edge_deg"] == pytest.approx(4.0 - half, abs=0.05)
    assert e["outer_edge_deg"] == pytest.approx(4.0 + half, abs=0.05)
    with pytest.raises(ValueError):
        density_edges([np.nan, 120.0])


def test_fan_angle_sign_convention():
    # disc_px: particles above the apex at larger x lean away (+); as disc_nx's they lean across (-).
    apex = np.array([0.16, 0.0, 0.3])
    up_right = np.tile([0.16 + 1.0, 2.0, 1.3], (30, 1))
    f_px, f_nx = fan_angles(up_right, disc=1, apex=apex), fan_angles(up_right, disc=-1, apex=apex)
    assert f_px["axis_deg"] == pytest.approx(45.0, abs=0.03)
    assert f_nx["axis_deg"] == pytest.approx(-45.0, abs=0.03)
    assert fan_angles(up_right, disc="px", apex=apex)["axis_deg"] == f_px["axis_deg"]
    # One ray: the edges are the kernel's half width about it.
    assert f_px["outer_edge_deg"] - 45.0 == pytest.approx(1.1774 * 3.0, abs=0.05)
    assert 45.0 - f_px["inner_edge_deg"] == pytest.approx(1.1774 * 3.0, abs=0.05)


def test_fan_angles_too_few_particles():
    apex = np.zeros(3)
    p = np.tile([0.1, 1.0, 1.0], (19, 1))
    with pytest.raises(ValueError, match="only 19 particles"):
        fan_angles(p, disc=1, apex=apex)
    assert fan_angles(p, disc=1, apex=apex, min_particles=19)["particles"] == 19
    with pytest.raises(ValueError):
        fan_angles(np.tile([0.1, 1.0, -0.5], (50, 1)), disc=1, apex=apex)  # all below the apex
    with pytest.raises(ValueError):
        fan_angles(np.tile([0.1, 1.0, 5.0], (50, 1)), disc=1, apex=apex)  # all beyond the band


def test_fan_angles_mass_weighted():
    # Two rays: by count the first is the axis, by mass the second.
    apex = np.zeros(3)
    th = np.radians(np.r_[np.zeros(30), np.full(20, 20.0)])
    p = np.c_[np.sin(th), np.ones(50), np.cos(th)]
    w = np.r_[np.ones(30), np.full(20, 10.0)]
    assert fan_angles(p, disc=1, apex=apex)["axis_deg"] == pytest.approx(0.0, abs=0.03)
    assert fan_angles(p, disc=1, apex=apex, weights=w)["axis_deg"] == pytest.approx(20.0, abs=0.03)


def _stream_events(side, inner, outer, n=1500, seed=0):
    """One disc's parcels leaving one apex with velocities evenly spread over chosen fan angles (no gravity)."""
    rng = np.random.default_rng(seed)
    apex = np.array([side * 0.25, 0.2, 0.35])
    e = Events.allocate(n)
    e.disc[:] = side
    e.diameter_m[:] = 5e-3
    e.mass_kg[:] = 1e-3
    e.count[:] = 2.5
    e.exit_time_s[:] = rng.uniform(0.0, 0.4, n)
    e.exit_pos_m[:] = apex
    theta = np.radians(rng.permutation(np.linspace(inner, outer, n)))
    speed, climb = rng.uniform(10, 20, n), np.radians(rng.uniform(20, 60, n))
    vxz = speed * np.sin(climb)  # component in the x-z plane
    e.exit_vel_mps[:] = np.c_[side * vxz * np.sin(theta), speed * np.cos(climb), vxz * np.cos(theta)]
    e.state[:] = ev.AIRBORNE
    return e


WIDE_BAND = (0.0, 100.0)  # every flown parcel: the test fans are straight lines from one point


@pytest.mark.parametrize("side", [1, -1])
def test_fan_angles_from_flown_velocities(side):
    e = _stream_events(side, -8.0, 22.0)
    model = FlightModel(gravity_mps2=0.0, drag=False, ground_z_m=-1.0)  # straight lines
    res = fly_to_ground(model, e.exit_pos_m, e.exit_vel_mps, e.diameter_m, 800.0,
                        t0=e.exit_time_s, t_max=0.5, snapshot_times=[0.45])
    f = stream_fan_angles(e, res.snapshots[0.45], side=side, band_m=WIDE_BAND)
    assert f["inner_edge_deg"] == pytest.approx(-8.0, abs=0.15)
    assert f["outer_edge_deg"] == pytest.approx(22.0, abs=0.15)
    assert f["particles"] == len(e)
    assert np.allclose(f["apex_m"], e.exit_pos_m[0])
    near = stream_fan_angles(e, res.snapshots[0.45], side=side)  # the default band: fewer, same fan
    assert 50 < near["particles"] < len(e)
    assert near["inner_edge_deg"] == pytest.approx(-8.0, abs=1.5)
    assert near["outer_edge_deg"] == pytest.approx(22.0, abs=1.5)


def test_mirrored_single_equals_dual_of_symmetric_pair():
    px = _stream_events(1, -6.0, 19.0)
    nx = mirror_events(px)
    both = Events.concatenate([px, nx])
    model = FlightModel(gravity_mps2=0.0, drag=False)
    res = fly_to_ground(model, both.exit_pos_m, both.exit_vel_mps, both.diameter_m, 800.0,
                        t0=both.exit_time_s, t_max=0.5, snapshot_times=[0.45])
    snap = res.snapshots[0.45]
    f_px = stream_fan_angles(both, snap, side=1, band_m=WIDE_BAND)
    f_nx = stream_fan_angles(both, snap, side=-1, band_m=WIDE_BAND)
    for k in ("inner_edge_deg", "outer_edge_deg", "scattering_angle_deg"):
        assert f_nx[k] == pytest.approx(f_px[k], abs=1e-9)
    assert f_px["outer_edge_deg"] == pytest.approx(19.0, abs=0.15)
    mir = mirrored_fan_angles(f_px)
    dual = dual_fan_angles(f_px, f_nx)
    assert mir["study_2x_outer_edge_deg"] == pytest.approx(2 * f_px["outer_edge_deg"])
    assert mir["study_2x_inner_edge_deg"] == pytest.approx(2 * f_px["inner_edge_deg"])  # negative: overlap
    assert mir["study_2x_inner_edge_deg"] == pytest.approx(2 * -6.0, abs=0.3)
    assert dual["outer_px_plus_outer_nx_deg"] == pytest.approx(mir["study_2x_outer_edge_deg"])
    assert dual["overlap_separation_deg"] == pytest.approx(mir["study_2x_inner_edge_deg"])
    assert dual["particles"] == 2 * mir["particles"]


def test_dual_fan_angles_asymmetric():
    px = {"inner_edge_deg": 4.0, "outer_edge_deg": 25.0, "particles": 30}
    nx = {"inner_edge_deg": -1.0, "outer_edge_deg": 20.0, "particles": 40}
    d = dual_fan_angles(px, nx)
    assert d == {"outer_px_plus_outer_nx_deg": 45.0, "overlap_separation_deg": 3.0, "particles": 70}


def test_outlet_point_median_per_disc():
    p = np.array([[0.2, 0.1, 0.3], [0.3, 0.2, 0.4], [0.25, 0.15, 9.0],  # px, one outlier
                  [-0.2, 0.1, 0.3], [np.nan] * 3])
    disc = np.array([1, 1, 1, -1, -1])
    assert np.allclose(outlet_point(p, disc, side=1), [0.25, 0.15, 0.4])
    assert np.allclose(outlet_point(p, disc, side=-1), [-0.2, 0.1, 0.3])
    assert np.allclose(outlet_point(p[:3], 1), [0.25, 0.15, 0.4])
    with pytest.raises(ValueError):
        outlet_point(p, disc)  # both discs, no side
    with pytest.raises(ValueError):
        outlet_point(p[4:], -1)


# -------------------------------------------------------------- mass balance


def test_mass_balance_sums():
    e = Events.allocate(7)
    e.mass_kg[:] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    e.state[:] = [ev.LANDED, ev.LANDED, ev.AIRBORNE, ev.ON_UNIT, ev.REMOVED, ev.LOST, ev.LANDED]
    e.land_time_s[:] = [0.5, 1.0, np.nan, np.nan, np.nan, np.nan, 1.7]  # the last landed after the end
    mb = mass_balance(e, end_time_s=1.0)
    assert mb == {"fed": 28.0, "pending": 0.0, "on_unit": 4.0, "landed_by_end": 3.0,
                  "airborne_at_end_flown_on": 7.0, "airborne": 3.0, "removed": 5.0, "lost": 6.0}
    mb = mass_balance(e, end_time_s=1.0, fed_mass=32.0)  # 4 kg fed that the table does not hold
    assert mb["lost"] == pytest.approx(10.0)
    assert math.isclose(sum(v for k, v in mb.items() if k != "fed"), mb["fed"])
    assert mass_balance(Events.empty(), end_time_s=1.0) == {
        "fed": 0.0, "pending": 0.0, "on_unit": 0.0, "landed_by_end": 0.0, "airborne_at_end_flown_on": 0.0,
        "airborne": 0.0, "removed": 0.0, "lost": 0.0}


def test_removals_count_the_removed_parcels_by_reason():
    e = Events.allocate(5)
    e.mass_kg[:] = [1.0, 2.0, 3.0, 4.0, 10.0]
    e.state[:] = [ev.REMOVED, ev.REMOVED, ev.LANDED, ev.REMOVED, ev.PENDING]
    e.removal_reason[:] = [ev.REMOVAL_REASONS.index("squeeze"), ev.REMOVAL_REASONS.index("tunnelling"), 0,
                           ev.REMOVAL_REASONS.index("squeeze"), 0]
    assert removals(e) == {"count": 3, "mass_kg": 7.0, "fraction_of_fed_mass": 0.7,  # of 10 kg released
                           "by_reason": {"squeeze": 2, "penetration": 0, "energy": 0, "tunnelling": 1}}
    assert removals(Events.empty())["fraction_of_fed_mass"] is None


def test_definitions_cover_reported_metrics():
    for key in ("throw_distance_p95_m", "exit_speed_mean_mps", "inner_edge_deg", "outer_edge_deg",
                "scattering_angle_deg", "overall_scattering_angle_deg", "overlap_separation_deg",
                "outlet_point_m", "mass_lost_kg", "weighted_percentile", "fan_band", "fan_density",
                "axis_deg", "steady_window", "block_bootstrap_se", "long_exposure", "combined_fan",
                "outer_px_plus_outer_nx_deg", "mass_landed_by_end_kg", "mass_airborne_at_end_flown_on_kg"):
        assert isinstance(DEFINITIONS[key], str) and DEFINITIONS[key].endswith(".")


def test_fan_edge_spread_is_the_sampling_error_of_the_edges():
    # A uniform fan from -5 to +15 deg about an apex, in the band: its edges' bootstrap standard
    # error shrinks as 1/sqrt(n) and is of the order of the kernel's resolution at a few hundred.
    def fan(n, seed):
        rng = np.random.default_rng(seed)
        e = Events.allocate(n + 1)
        e.disc[:] = 1
        e.exit_pos_m[:] = 0.0  # apex at the origin
        theta, r = np.radians(rng.uniform(-5, 15, n)), rng.uniform(0.6, 1.9, n)
        pos = np.full((n + 1, 3), np.nan)
        pos[1:, 0], pos[1:, 2], pos[1:, 1] = r * np.sin(theta), r * np.cos(theta), 1.0
        return e, pos

    small, large = (fan_edge_spread(*fan(n, 1), side=1) for n in (100, 1600))
    assert small["resamples"] == 200
    for key in ("inner_edge_se_deg", "outer_edge_se_deg"):
        assert 0.1 < large[key] < small[key] < 3.0
        assert small[key] / large[key] == pytest.approx(4.0, rel=0.5)
    # Repeated runs of the same fan scatter by about the stated spread.
    edges = [stream_fan_angles(*fan(400, seed), side=1)["outer_edge_deg"] for seed in range(2, 32)]
    stated = fan_edge_spread(*fan(400, 2), side=1)["outer_edge_se_deg"]
    assert np.std(edges, ddof=1) == pytest.approx(stated, rel=0.5)


def test_a_window_of_one_block_has_no_standard_error():
    """One 0.05 s block: every block-bootstrap resample is the sample, so the SE would read 0 (a
    false certainty); it is NaN (null in summary.json). Two blocks give a finite, positive SE."""
    rng = np.random.default_rng(3)
    vel = rng.normal(size=(60, 3)) + [0.0, 20.0, 5.0]
    one_block = np.linspace(0.20, 0.249, 60)
    s = exit_speed_stats(vel, feed_time_s=one_block)
    assert np.isnan(s["mean_se"]) and np.isnan(s["p95_se"]) and np.isfinite(s["mean"])
    d = throw_distance(rng.uniform(5, 20, 60), 0.003, feed_time_s=one_block)
    assert np.isnan(d["p95_se"])
    two_blocks = np.linspace(0.20, 0.299, 60)
    assert exit_speed_stats(vel, feed_time_s=two_blocks)["mean_se"] > 0
