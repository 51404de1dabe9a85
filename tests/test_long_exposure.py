"""The long-exposure fan, the combined fan of two streams and the stream metrics' standard errors,
on synthetic streams with known answers (straight paths from an apex, seen at many instants)."""

import numpy as np
import pytest

from spreader_mj.config.params import Config
from spreader_mj.measure import metrics
from spreader_mj.sim.bookkeeping import Frame

WINDOW_S = (0.2, 1.75)
RATE_HZ = 100.0


def _stream(rng, *, side, inner, outer, rate_hz=1000.0, apex=(0.4, 0.2, 0.0), first=0):
    """One disc's parcels fed at ``rate_hz`` over the window, each leaving ``apex`` 0.03 s later
    at 12-28 m/s on a straight line at a fan angle uniform in [inner, outer] (deg, positive away
    from the central plane). Returns feed times (n,), the path of each as (t0, a, speed, theta)."""
    n = int(rate_hz * (WINDOW_S[1] - WINDOW_S[0]))
    feed = np.sort(rng.uniform(*WINDOW_S, n))
    theta = np.radians(rng.uniform(inner, outer, n))
    speed = rng.uniform(12.0, 28.0, n)
    apex = np.array(apex, float) * (side, 1, 1)
    return {"side": side, "ids": first + np.arange(n), "feed": feed, "t0": feed + 0.03, "theta": theta,
            "speed": speed, "apex": apex}


def _frames(streams):
    """Exposure frames at RATE_HZ from the window's start to 2 s: every parcel in the air then."""
    frames = []
    for t in np.arange(WINDOW_S[0], 2.0 + 1e-9, 1 / RATE_HZ):
        ids, pos = [], []
        for s in streams:
            dt = t - s["t0"]
            air = dt >= 0
            r = s["speed"][air] * dt[air]
            p = np.tile(s["apex"], (int(air.sum()), 1))
            p[:, 0] += s["side"] * r * np.sin(s["theta"][air])
            p[:, 2] += r * np.cos(s["theta"][air])
            ids.append(s["ids"][air])
            pos.append(p)
        frames.append(Frame(time_s=t, parcel=np.concatenate(ids), pos_m=np.concatenate(pos),
                            disc_angle_rad=np.zeros(1)))
    return frames


def _feed_times(streams):
    return np.concatenate([s["feed"] for s in streams])


def _fan(seed, inner=-10.0, outer=12.0):
    s = _stream(np.random.default_rng(seed), side=1, inner=inner, outer=outer)
    parcel, pos = metrics.exposure_samples(_frames([s]), np.ones(len(s["ids"]), bool))
    return metrics.long_exposure_fan(parcel, pos, _feed_times([s]), side=1, apex=s["apex"])


def test_long_exposure_finds_known_edges_and_its_se_covers_the_seeds():
    fans = [_fan(seed) for seed in range(8)]
    for f in fans:
        assert f["inner_edge_deg"] == pytest.approx(-10.0, abs=0.5)
        assert f["outer_edge_deg"] == pytest.approx(12.0, abs=0.5)
        assert f["sightings"] > 5 * f["particles"]  # each parcel is seen at several instants
    for key in ("inner_edge", "outer_edge"):
        values = np.array([f[f"{key}_deg"] for f in fans])
        mean_se = np.mean([f[f"{key}_se_deg"] for f in fans])
        # The stated SE is the scatter over seeds: neither much smaller (instants counted as
        # independent would shrink it by ~sqrt(8)) nor much larger.
        assert np.std(values, ddof=1) <= 1.5 * mean_se
        assert mean_se <= 1.5 * np.std(values, ddof=1) + 0.05


def test_instants_of_one_parcel_are_not_counted_as_independent():
    # Twice the instants (each parcel seen twice as often) leave the SE as it was.
    s = _stream(np.random.default_rng(3), side=1, inner=-10.0, outer=12.0)
    frames = _frames([s])
    every = metrics.exposure_samples(frames, np.ones(len(s["ids"]), bool))
    half = metrics.exposure_samples(frames[::2], np.ones(len(s["ids"]), bool))
    se = [metrics.long_exposure_fan(*x, s["feed"], side=1, apex=s["apex"])["outer_edge_se_deg"] for x in (every, half)]
    assert se[0] == pytest.approx(se[1], rel=0.35)


def test_combined_fan_of_crossing_streams():
    # Each stream leans past the vertical toward the other disc (outer edges -6 deg): they cross.
    rng = np.random.default_rng(5)
    px = _stream(rng, side=1, inner=-30.0, outer=-6.0)
    nx = _stream(rng, side=-1, inner=-30.0, outer=-6.0, first=len(px["ids"]))
    streams = [px, nx]
    parcel, pos = metrics.exposure_samples(_frames(streams), np.ones(2 * len(px["ids"]), bool))
    feed = _feed_times(streams)
    study = metrics.dual_fan_angles(
        *(metrics.long_exposure_fan(parcel[m], pos[m], feed, side=s["side"], apex=s["apex"])
          for s, m in ((px, parcel < len(px["ids"])), (nx, parcel >= len(px["ids"])))))
    assert study["outer_px_plus_outer_nx_deg"] == pytest.approx(-12.0, abs=1.0)  # the study's formula: negative
    apex = np.array([0.0, 0.2, 0.0])
    c = metrics.combined_fan(parcel, pos, feed, apex=apex)
    # About the common apex 0.4 m from each outlet the streams' far edges (-30 deg, crossed to the
    # other side) bound the combined fan: the px stream's inner edge leans 30 deg toward -x.
    far = np.degrees(np.arctan2(-0.4 + 1.25 * np.sin(np.radians(30)), 1.25 * np.cos(np.radians(30))))
    assert c["overall_scattering_angle_deg"] > 0
    assert c["px_outer_edge_deg"] == pytest.approx(c["nx_outer_edge_deg"], abs=1.0)
    assert c["px_outer_edge_deg"] == pytest.approx(-far if far < 0 else far, abs=6.0)
    assert 0 < c["overall_scattering_angle_se_deg"] < 1.0


def test_combined_fan_of_one_apex_is_its_fan():
    # Both streams from the common apex itself, side by side (px leaning 0-20 deg toward +x, nx 0-15
    # toward -x): the combined fan spans px outer to nx outer exactly.
    rng = np.random.default_rng(6)
    px = _stream(rng, side=1, inner=0.0, outer=20.0, apex=(0.0, 0.2, 0.0))
    nx = _stream(rng, side=-1, inner=0.0, outer=15.0, apex=(0.0, 0.2, 0.0), first=len(px["ids"]))
    parcel, pos = metrics.exposure_samples(_frames([px, nx]), np.ones(2 * len(px["ids"]), bool))
    c = metrics.combined_fan(parcel, pos, _feed_times([px, nx]), apex=np.array([0.0, 0.2, 0.0]))
    assert c["px_outer_edge_deg"] == pytest.approx(20.0, abs=0.5)
    assert c["nx_outer_edge_deg"] == pytest.approx(15.0, abs=0.5)
    assert c["overall_scattering_angle_deg"] == pytest.approx(35.0, abs=0.7)


def test_steady_window_from_the_parameters():
    c = Config().replace(run={"duration_s": 2.0}, measure={"steady_start_s": 0.3, "steady_end_margin_s": 0.4})
    assert metrics.steady_window_s(c) == pytest.approx((0.3, 1.6))
    full = Config().replace(run={"scene": "full", "duration_s": 3.0})
    assert metrics.steady_window_s(full)[0] == pytest.approx(full.hopper.baffle_open_time_s + 0.2)


def test_block_bootstrap_se_of_the_mean_matches_the_analytic_one():
    rng = np.random.default_rng(0)
    feed = np.sort(rng.uniform(0, 1.5, 3000))
    v = np.zeros((3000, 3))
    v[:, 1] = rng.normal(20.0, 2.0, 3000)
    s = metrics.exit_speed_stats(v, feed_time_s=feed)
    assert s["mean_se"] == pytest.approx(2.0 / np.sqrt(3000), rel=0.25)
    t = metrics.throw_distance(rng.normal(10.0, 3.0, 3000), 1.0, feed_time_s=feed)
    # SE of a median of normal values: sqrt(pi/2) sigma / sqrt(n); a bootstrap SE of a quantile from
    # 200 resamples is itself uncertain by about a third
    assert t["p50_se"] == pytest.approx(np.sqrt(np.pi / 2) * 3.0 / np.sqrt(3000), rel=0.5)
