"""What is fed: size classes by mass fraction, equal-mass parcels, release points."""

import math

import numpy as np
import pytest

from spreader_mj.machine import frames
from spreader_mj.sim import events as ev
from spreader_mj.config.derived import class_probabilities, parcel_mass_kg
from spreader_mj.sim.feeders import feeder_for
from spreader_mj.sim.feeding import RELEASE_ALTERNATIVES, FeedPlan, plan_feed, release_times
from spreader_mj.sim.hopper import HopperRun
from spreader_mj.config.params import Config, ParameterError

BOX = Config().replace(feed={"landings_file": ""})
"""The release box, which these tests measure (the default feed is the shipped landing set)."""


def test_mass_fractions_hold_within_sampling_error():
    config = BOX.replace(run={"scene": "dual"})
    plan = plan_feed(config, duration_s=10.0, seed=3)
    n = plan.size
    assert n == pytest.approx(2 * 10.0 * 1000, rel=1e-3)
    # Parcels carry equal mass, so the fed mass fraction of a class is its share of parcels.
    counts = np.bincount(plan.size_class, minlength=5)
    p = class_probabilities(config)
    sigma = np.sqrt(p * (1 - p) / n)
    z = (counts / n - p) / sigma
    assert np.all(np.abs(z) < 4.0), z  # each class within 4 standard errors
    chi2 = float(np.sum((counts - n * p) ** 2 / (n * p)))
    assert chi2 < 18.47  # 4 degrees of freedom, p = 0.001
    assert np.allclose(p, np.array([41.60, 26.15, 15.15, 14.40, 2.70]) / 100.0)


def test_parcel_mass_and_rate():
    config = BOX
    # 6 kg/s for both discs, 1000 parcels/s per disc -> 3 g per parcel.
    assert parcel_mass_kg(config) == pytest.approx(0.003)
    t = release_times(config, duration_s=2.0, rng=np.random.default_rng(0))
    assert len(t) == 2000 and np.all(np.diff(t) > 0) and t.max() < 2.0


def test_pulsed_feed_releases_at_the_set_blade_phase():
    # Blade k stands at φ = 90°·k at t = 0 and φ falls at ω: at time t the last blade
    # to pass the feed point φ_f = 95° is (95° + ω t) mod 90° past it.
    omega = 700 * math.pi / 30
    period = 2 * math.pi / (4 * omega)
    for phase_deg, duty in ((45.0, 0.2), (10.0, 0.5), (80.0, 0.0)):
        config = BOX.replace(feed={"pulsed": True, "pulse_blade_phase_deg": phase_deg, "pulse_duty": duty})
        t = release_times(config, duration_s=1.0, rng=np.random.default_rng(0))
        past = np.degrees(math.radians(95.0) + omega * t) % 90.0
        lag = (past - phase_deg + 1e-6) % 90.0 - 1e-6  # blade turn since the pulse started (rounding at 0)
        assert np.all(lag <= 90.0 * duty + 1e-6), (phase_deg, duty, lag.max())
        assert len(np.unique(np.floor((t - t.min()) / period + 1e-9))) >= 20  # a pulse every blade passing
        # the rate's parcels, give or take the one pulse the run's end cuts
        assert abs(len(t) - 1000) <= 1000 * period + 1 and t.max() < 1.0


def test_release_points_lie_on_the_far_side_and_do_not_overlap():
    config = BOX.replace(run={"scene": "single"})
    plan = plan_feed(config, duration_s=0.5, seed=1)
    assert np.all(plan.disc == 1)
    # Far side (-y) near mid-height, inlet_gap_m off the face along x'.
    assert np.all(plan.pos_m[:, 1] < -0.03)
    assert np.all(np.abs(plan.pos_m[:, 2]) < 0.06)
    radii = np.asarray(config.material.size_classes_mm)[plan.size_class] / 2000
    for i in range(1, plan.size):
        j = slice(max(0, i - 30), i)
        later = plan.pos_m[j] + plan.vel_mps[j] * (plan.time_s[i] - plan.time_s[j])[:, None]
        assert np.all(np.linalg.norm(later - plan.pos_m[i], axis=1) >= radii[j] + radii[i]), i


FREE_FALL = {"inlet_velocity_mps": (0.17, -0.28, -2.50), "inlet_height_m": 0.03}
"""The full scene's measured free fall through a 3 cm box (docs/parameters.md)."""


def test_release_and_alternative_points_fill_the_release_box():
    config = BOX.replace(run={"scene": "dual"}, feed=FREE_FALL)
    f, g = config.feed, config.geometry
    plan = plan_feed(config, duration_s=0.2, seed=2)
    assert plan.alt_pos_m.shape == (plan.size, RELEASE_ALTERNATIVES, 3)
    tilt = math.radians(g.disc_tilt_deg)
    radii = np.asarray(config.material.size_classes_mm)[plan.size_class] / 2000
    for side in (1, -1):
        rows = plan.disc == side
        axes = frames.disc_axes(side=side, tilt_rad=tilt)
        radial = frames.face_direction(side=side, tilt_rad=tilt, phi_rad=math.radians(f.feed_phi_deg))
        feed_point = frames.disc_centre(side=side, spacing_m=g.disc_spacing_m) + radial * f.feed_radius_m
        for points in (plan.pos_m[rows][:, None, :], plan.alt_pos_m[rows]):
            rel = points - feed_point
            # sphere surfaces from inlet_gap_m to inlet_gap_m + inlet_height_m off the face, inside the square
            gap = rel @ axes[0] - radii[rows][:, None]
            assert gap.min() >= f.inlet_gap_m - 1e-12 and gap.max() <= f.inlet_gap_m + f.inlet_height_m + 1e-12
            u, v = rel @ radial, rel @ np.cross(axes[0], radial)
            assert np.abs(u).max() <= f.feed_spread_m and np.abs(v).max() <= f.feed_spread_m
        assert np.std(u) == pytest.approx(f.feed_spread_m / math.sqrt(3), rel=0.1)
        assert np.std(gap) == pytest.approx(f.inlet_height_m / math.sqrt(12), rel=0.1)
        # the -x disc's inlet velocity is the +x disc's mirrored through x = 0
        vx, vy, vz = f.inlet_velocity_mps
        np.testing.assert_array_equal(plan.vel_mps[rows], np.tile([side * vx, vy, vz], (rows.sum(), 1)))


def test_a_plane_patch_moving_along_its_normal_is_the_old_patch():
    # inlet_height_m = 0 and a velocity along −x′ of the +x disc: every release point lies
    # inlet_gap_m off the face and moves toward it, on both discs (the mirror image of −x′ is
    # the −x disc's −x′).
    a = math.radians(75)
    config = BOX.replace(run={"scene": "dual"}, feed={"inlet_height_m": 0.0,
                                                          "inlet_velocity_mps": (2.5 * math.sin(a), 0.0, -2.5 * math.cos(a))})
    plan = plan_feed(config, duration_s=0.1, seed=1)
    radii = np.asarray(config.material.size_classes_mm)[plan.size_class] / 2000
    for side in (1, -1):
        rows = plan.disc == side
        x1 = frames.disc_axes(side=side, tilt_rad=a)[0]
        centre = frames.disc_centre(side=side, spacing_m=config.geometry.disc_spacing_m)
        np.testing.assert_allclose((plan.pos_m[rows] - centre) @ x1 - radii[rows], 0.03, atol=1e-12)
        np.testing.assert_allclose(plan.vel_mps[rows], np.tile(-2.5 * x1, (rows.sum(), 1)), atol=1e-12)


PEER_INLET = {"size_classes_mm": (5.0,), "mass_fractions": (1.0,)}
"""The LIGGGHTS peer's feed: mono 5 mm spheres."""


def _overlaps(plan, radii) -> int:
    """Pairs of parcels that overlap at a later one's release, moving on at their release velocity."""
    bad = 0
    for i in range(1, plan.size):
        j = slice(max(0, i - 200), i)
        later = plan.pos_m[j] + plan.vel_mps[j] * (plan.time_s[i] - plan.time_s[j])[:, None]
        bad += int(np.sum(np.linalg.norm(later - plan.pos_m[i], axis=1) < radii[j] + radii[i]))
    return bad


def test_a_falling_stream_through_the_peers_inlet_box_delivers_the_set_rate_without_overlaps():
    # 1000 parcels/s of 5 mm spheres falling straight down at 2.5 m/s through a box of
    # half-width 7.5 mm and 15 mm high: all 1000 fed in the second, none overlapping.
    config = BOX.replace(run={"scene": "single"}, material=PEER_INLET,
                              feed={"parcels_per_second": 1000.0, "feed_spread_m": 0.0075, "inlet_height_m": 0.015,
                                    "inlet_velocity_mps": (0.0, 0.0, -2.5)})
    plan = plan_feed(config, duration_s=1.0, seed=4)
    assert plan.size == 1000 and plan.time_s.max() < 1.0
    assert np.all(np.diff(plan.time_s) > 0)
    np.testing.assert_array_equal(plan.vel_mps, np.tile([0.0, 0.0, -2.5], (1000, 1)))
    assert _overlaps(plan, np.full(plan.size, 0.0025)) == 0
    # the box is 3-D: releases spread over its height, not one plane
    x1 = frames.disc_axes(side=1, tilt_rad=math.radians(75))[0]
    heights = (plan.pos_m - frames.disc_centre(side=1, spacing_m=config.geometry.disc_spacing_m)) @ x1
    assert np.ptp(heights) > 0.013


def test_an_inlet_too_slow_or_too_thin_for_its_feed_is_refused_naming_its_parameters():
    # The same falling stream through the plane patch (height 0) or at 0.3 m/s would fill
    # more of the box than random releases can clear.
    for feed in ({"inlet_height_m": 0.0}, {"inlet_velocity_mps": (0.0, 0.0, -0.3)}):
        config = BOX.replace(run={"scene": "single"}, material=PEER_INLET,
                                  feed={"feed_spread_m": 0.0075, "inlet_height_m": 0.015,
                                        "inlet_velocity_mps": (0.0, 0.0, -2.5), **feed})
        with pytest.raises(ParameterError, match=r"feed\.inlet_velocity_mps = .*feed\.inlet_height_m = .*allowed: at most"):
            plan_feed(config, duration_s=0.5, seed=1)


def test_nothing_is_fed_at_inlets_in_the_full_scene():
    assert plan_feed(Config().replace(run={"scene": "full"}), duration_s=1.0, seed=1).size == 0


def test_a_plans_event_table_has_a_row_per_parcel_with_its_size_mass_and_count():
    # The inlets' feeder gives the stepper its event table: each planned parcel's disc and
    # size class diameter, the common parcel mass, and the real particles that mass makes.
    config = BOX.replace(run={"scene": "dual"})
    plan = plan_feed(config, duration_s=0.2, seed=2)
    e = plan.event_table(config)
    assert len(e) == plan.size > 100 and set(e.disc.tolist()) == {1, -1}
    np.testing.assert_array_equal(e.disc, plan.disc)
    sizes_m = np.array(config.material.size_classes_mm) / 1000
    np.testing.assert_array_equal(e.diameter_m, sizes_m[plan.size_class])
    assert np.all(e.mass_kg == parcel_mass_kg(config))
    rho = config.material.particle_density_kgpm3
    np.testing.assert_allclose(e.count * rho * math.pi / 6 * e.diameter_m ** 3, e.mass_kg, rtol=1e-12)
    assert np.all(e.state == ev.PENDING) and np.all(np.isnan(e.feed_time_s))
    fed = plan.outputs()  # the stepper releases the plan itself; the inlets add no files
    assert plan.releases() is plan and not (fed.json_files or fed.landing_files or fed.summary)


def test_each_scene_gets_its_feeder_and_spreading_starts_when_that_feeder_reaches_the_discs():
    single = feeder_for(BOX.replace(run={"scene": "single", "duration_s": 0.3}))
    assert isinstance(single, FeedPlan) and single.size > 0 and single.spreading_start_s == 0.0
    config = Config().replace(run={"scene": "full", "duration_s": 0.3},
                              hopper={"fill_time_s": 0.1, "baffle_open_time_s": 0.15})
    full = feeder_for(config)
    assert isinstance(full, HopperRun) and full.releases().size == 0 and full.spreading_start_s == 0.15
    assert len(full.event_table(config)) == full.layout.rows > 0
