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
from spreader_mj.config.params import Config


def test_mass_fractions_hold_within_sampling_error():
    config = Config().replace(run={"scene": "dual"})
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
    config = Config()
    # 6 kg/s for both discs, 1000 parcels/s per disc -> 3 g per parcel.
    assert parcel_mass_kg(config) == pytest.approx(0.003)
    t = release_times(config, duration_s=2.0, rng=np.random.default_rng(0))
    assert len(t) == 2000 and np.all(np.diff(t) > 0) and t.max() < 2.0


def test_pulsed_feed_releases_in_step_with_the_blades():
    config = Config().replace(feed={"pulsed": True})
    t = release_times(config, duration_s=1.0, rng=np.random.default_rng(0))
    period = 2 * math.pi / (4 * 700 * math.pi / 30)
    phase = (t % period) / period
    assert len(t) == 1000 and phase.max() < 0.2 + 1e-9


def test_release_points_lie_on_the_far_side_and_do_not_overlap():
    config = Config().replace(run={"scene": "single"})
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


def test_alternative_release_points_cover_the_same_patch_at_the_same_height():
    config = Config().replace(run={"scene": "dual"})
    f, g = config.feed, config.geometry
    plan = plan_feed(config, duration_s=0.2, seed=2)
    assert plan.alt_pos_m.shape == (plan.size, RELEASE_ALTERNATIVES, 3)
    tilt = math.radians(g.disc_tilt_deg)
    for side in (1, -1):
        rows = plan.disc == side
        axes = frames.disc_axes(side=side, tilt_rad=tilt)
        radial = frames.face_direction(side=side, tilt_rad=tilt, phi_rad=math.radians(f.feed_phi_deg))
        feed_point = frames.disc_centre(side=side, spacing_m=g.disc_spacing_m) + radial * f.feed_radius_m
        rel = plan.alt_pos_m[rows] - feed_point
        # same height off the face as the planned point, inside the square patch, and spread over it
        assert np.allclose(rel @ axes[0], ((plan.pos_m[rows] - feed_point) @ axes[0])[:, None], atol=1e-12)
        u, v = rel @ radial, rel @ np.cross(axes[0], radial)
        assert np.abs(u).max() <= f.feed_spread_m and np.abs(v).max() <= f.feed_spread_m
        assert np.std(u) == pytest.approx(f.feed_spread_m / math.sqrt(3), rel=0.1)


def test_nothing_is_fed_at_inlets_in_the_full_scene():
    assert plan_feed(Config().replace(run={"scene": "full"}), duration_s=1.0, seed=1).size == 0


def test_a_plans_event_table_has_a_row_per_parcel_with_its_size_mass_and_count():
    # The inlets' feeder gives the stepper its event table: each planned parcel's disc and
    # size class diameter, the common parcel mass, and the real particles that mass makes.
    config = Config().replace(run={"scene": "dual"})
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
    single = feeder_for(Config().replace(run={"scene": "single", "duration_s": 0.3}))
    assert isinstance(single, FeedPlan) and single.size > 0 and single.spreading_start_s == 0.0
    config = Config().replace(run={"scene": "full", "duration_s": 0.3},
                              hopper={"fill_time_s": 0.1, "baffle_open_time_s": 0.15})
    full = feeder_for(config)
    assert isinstance(full, HopperRun) and full.releases().size == 0 and full.spreading_start_s == 0.15
    assert len(full.event_table(config)) == full.layout.rows > 0
