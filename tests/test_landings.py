"""The inlet that resamples (or replays) a measured landing set: statistics, mirroring, files, refusals."""

import json
import math

import numpy as np
import pytest

from spreader_mj.machine import frames
from spreader_mj.cli import main
from spreader_mj.config.derived import parcel_mass_kg
from spreader_mj.sim.feeding import RELEASE_ALTERNATIVES, plan_feed
from spreader_mj.config.landings import LandingSet, read_landings, write_landings
from spreader_mj.config.params import Config, ParameterError, load_config

TILT = math.radians(75.0)
SPACING = 0.32
CLASSES_M = np.array([1.25, 3.75, 7.5, 12.5, 25.0]) / 1000


def synthetic_set(n=3000, *, seed=5, discs=(1,), heavy_share=0.0):
    """States spread over an arc (φ 60–120°, r 0.10–0.14 m) 9 cm above the face, falling down it.

    With ``heavy_share`` > 0 the states of the upper half of the arc (φ < 90°) carry
    ``1 + heavy_share`` times the mass of the others.
    """
    rng = np.random.default_rng(seed)
    phi = np.radians(rng.uniform(60, 120, n))
    r = rng.uniform(0.10, 0.14, n)
    # in disc axes: x' height, y' = -r sin φ (φ from z' toward -y'), z' = r cos φ
    pos = np.column_stack([np.full(n, 0.09), -r * np.sin(phi), r * np.cos(phi)])
    vel = np.column_stack([rng.normal(-0.65, 0.1, n), rng.normal(0.2, 0.1, n), rng.normal(-2.4, 0.3, n)])
    mass = np.where(phi < math.radians(90), 0.003 * (1 + heavy_share), 0.003)
    return LandingSet(pos_disc_m=pos, vel_disc_mps=vel, disc=np.resize(np.asarray(discs), n),
                      diameter_m=rng.choice(CLASSES_M[:3], n), mass_kg=mass, time_s=np.sort(rng.uniform(0, 1, n)),
                      window_s=np.array([0.2, 0.8]))


def _config(path, *, scene="dual", duration=0.5, **feed):
    return Config().replace(run={"scene": scene, "duration_s": duration}, feed={"landings_file": str(path), **feed})


def _local(plan, side):
    """Planned release states of disc ``side`` in its axes: (pos (n, 3) from its centre, vel (n, 3))."""
    rows = plan.disc == side
    axes = frames.disc_axes(side=side, tilt_rad=TILT)
    centre = frames.disc_centre(side=side, spacing_m=SPACING)
    return (plan.pos_m[rows] - centre) @ axes.T, plan.vel_mps[rows] @ axes.T


def _face_stats(pos, vel, weights):
    """Weighted circular mean φ (deg), mean radius, mean in-plane velocity (y', z') of states in disc axes."""
    phi = np.arctan2(-pos[:, 1], pos[:, 2])
    w = weights / weights.sum()
    return (math.degrees(math.atan2(np.sum(w * np.sin(phi)), np.sum(w * np.cos(phi)))),
            float(np.sum(w * np.hypot(pos[:, 1], pos[:, 2]))), (w[:, None] * vel[:, 1:]).sum(axis=0))


def test_resampled_releases_reproduce_the_sets_statistics(tmp_path):
    landings = synthetic_set(heavy_share=1.0)  # mass-weighted: the upper arc counts double
    landings.time_s[:] += 0.05  # the first arrival 50 ms after the measured run's spreading start
    path = tmp_path / "set.npz"
    write_landings(path, landings)
    plan = plan_feed(_config(path, duration=3.0), duration_s=3.0, seed=2)
    pos, vel = _local(plan, 1)
    n = len(pos)
    assert n == pytest.approx(1000 * (3.0 - landings.time_s.min()), abs=1)  # the rate from the first arrival on
    steady = landings.steady()
    phi_set, r_set, v_set = _face_stats(steady.pos_disc_m, steady.vel_disc_mps, steady.mass_kg)
    phi, r, v = _face_stats(pos, vel, np.ones(n))
    # Sampling error of a mean of n draws: σ/√n (the resampled states are the set's, so σ is the set's).
    w = steady.mass_kg / steady.mass_kg.sum()
    sd = lambda x: math.sqrt(np.sum(w * (x - np.sum(w * x)) ** 2))  # noqa: E731
    phi_sd = sd(np.degrees(np.arctan2(-steady.pos_disc_m[:, 1], steady.pos_disc_m[:, 2])))
    assert phi_set < 88.0  # the weighting pulls the mean up the arc (unweighted: 90°)
    assert abs(phi - phi_set) < 4 * phi_sd / math.sqrt(n)
    assert abs(r - r_set) < 4 * sd(np.hypot(steady.pos_disc_m[:, 1], steady.pos_disc_m[:, 2])) / math.sqrt(n)
    for k in (1, 2):
        assert abs(v[k - 1] - v_set[k - 1]) < 4 * sd(steady.vel_disc_mps[:, k]) / math.sqrt(n)
    # Each release is one measured state, position, velocity and size together.
    key = np.round(np.column_stack([steady.pos_disc_m, steady.vel_disc_mps]), 9)
    drawn = np.round(np.column_stack([pos, vel]), 9)
    match = (drawn[:, None, :] == key[None, :200, :]).all(axis=2)
    rows, cols = np.nonzero(match)
    assert len(rows) > 50
    assert np.allclose(CLASSES_M[plan.size_class[plan.disc == 1][rows]], steady.diameter_m[cols])
    # Only the steady window's states are drawn, from the first measured arrival on (t = 0 is the
    # measured run's spreading start).
    assert np.all(np.isin(drawn[:, 1], np.round(steady.pos_disc_m[:, 1], 9)))
    assert plan.time_s.min() >= landings.time_s.min()


def test_a_set_measured_on_one_disc_feeds_the_other_mirrored(tmp_path):
    path = tmp_path / "px.npz"
    write_landings(path, synthetic_set(discs=(1,)))
    plan = plan_feed(_config(path, duration=0.5), duration_s=0.5, seed=4)
    px, nx = plan.disc == 1, plan.disc == -1
    assert px.sum() > 400 and nx.sum() > 400
    # In its own axes the -x disc gets the +x disc's states: its world states are their mirror images.
    mirror = np.array([-1.0, 1.0, 1.0])
    px_states = {tuple(np.round(np.concatenate([p, v]), 9)) for p, v in zip(plan.pos_m[px], plan.vel_mps[px])}
    set_states = synthetic_set(discs=(1,)).steady()
    axes = frames.disc_axes(side=1, tilt_rad=TILT)
    world = {tuple(np.round(np.concatenate([frames.disc_centre(side=1, spacing_m=SPACING) + p @ axes, v @ axes]), 9))
             for p, v in zip(set_states.pos_disc_m, set_states.vel_disc_mps)}
    assert px_states <= world
    mirrored = {tuple(np.round(np.concatenate([p * mirror, v * mirror]), 9))
                for p, v in zip(plan.pos_m[nx], plan.vel_mps[nx])}
    assert mirrored <= world
    # The -x disc's releases lie over its own face (x < 0), on the far side, falling toward it.
    assert np.all(plan.pos_m[nx, 0] < 0) and np.all(plan.pos_m[nx, 1] < 0)
    assert np.all(plan.vel_mps[nx] @ frames.disc_axes(side=-1, tilt_rad=TILT)[0] < 0)


def test_a_set_of_both_discs_feeds_each_disc_its_own(tmp_path):
    landings = synthetic_set(discs=(1, -1))
    # mark the -x disc's states: 2 cm higher over the face
    landings.pos_disc_m[landings.disc == -1, 0] += 0.02
    path = tmp_path / "both.npz"
    write_landings(path, landings)
    plan = plan_feed(_config(path, duration=0.3), duration_s=0.3, seed=1)
    for side, height in ((1, 0.09), (-1, 0.11)):
        pos, _ = _local(plan, side)
        assert np.allclose(pos[:, 0], height)


def test_resampled_releases_do_not_overlap_and_have_alternatives(tmp_path):
    path = tmp_path / "set.npz"
    write_landings(path, synthetic_set())
    config = _config(path, duration=0.4)
    plan = plan_feed(config, duration_s=0.4, seed=3)
    radii = CLASSES_M[plan.size_class] / 2
    for i in range(1, plan.size):  # against every parcel released in the 0.1 s before
        j = np.flatnonzero((plan.time_s < plan.time_s[i]) & (plan.time_s > plan.time_s[i] - 0.1))
        later = plan.pos_m[j] + plan.vel_mps[j] * (plan.time_s[i] - plan.time_s[j])[:, None]
        assert np.all(np.linalg.norm(later - plan.pos_m[i], axis=1) >= radii[j] + radii[i]), i
    assert plan.alt_pos_m.shape == (plan.size, RELEASE_ALTERNATIVES, 3)
    # alternatives are other measured positions of the parcel's disc
    for side in (1, -1):
        alt = plan.alt_pos_m[plan.disc == side].reshape(-1, 3)
        axes = frames.disc_axes(side=side, tilt_rad=TILT)
        local = (alt - frames.disc_centre(side=side, spacing_m=SPACING)) @ axes.T
        assert np.allclose(local[:, 0], 0.09)
        assert np.all(np.hypot(local[:, 1], local[:, 2]) < 0.14 + 1e-9)


def test_measured_timing_replays_every_state_at_its_time(tmp_path):
    landings = synthetic_set(n=400, discs=(1, -1))
    path = tmp_path / "set.npz"
    write_landings(path, landings)
    mass = 0.003
    config = _config(path, duration=0.7, landings_timing="measured", feed_rate_kgps=6.0,
                     parcels_per_second=6.0 / 2 / mass)
    plan = plan_feed(config, duration_s=0.7, seed=1)
    assert parcel_mass_kg(config) == pytest.approx(mass)
    for side in (1, -1):
        own = landings.subset((landings.disc == side) & (landings.time_s < 0.7))
        rows = plan.disc == side
        assert np.allclose(plan.time_s[rows], own.time_s)
        pos, vel = _local(plan, side)
        assert np.allclose(pos, own.pos_disc_m) and np.allclose(vel, own.vel_disc_mps)
    # A replayed set keeps its parcels' mass: a rate that gives another is refused, naming it.
    with pytest.raises(ParameterError, match="feed.parcels_per_second"):
        _config(path, landings_timing="measured", feed_rate_kgps=6.0, parcels_per_second=500.0)


def _write_bad(path, kind):
    good = synthetic_set(n=50)
    arrays = {f: getattr(good, f) for f in ("pos_disc_m", "vel_disc_mps", "disc", "diameter_m", "mass_kg",
                                             "time_s", "window_s")}
    arrays["version"] = np.int64(1)
    if kind == "text":
        path.write_text("not a landing set\n")
        return
    if kind == "missing_array":
        del arrays["vel_disc_mps"]
    elif kind == "shape":
        arrays["vel_disc_mps"] = arrays["vel_disc_mps"][:10]
    elif kind == "nan":
        arrays["pos_disc_m"] = arrays["pos_disc_m"].copy()
        arrays["pos_disc_m"][3, 1] = np.nan
    elif kind == "disc":
        arrays["disc"] = np.full(50, 2)
    elif kind == "size":
        arrays["diameter_m"] = np.full(50, 0.005)
    elif kind == "window":
        arrays["window_s"] = np.array([5.0, 6.0])
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.mark.parametrize("kind", ["absent", "text", "missing_array", "shape", "nan", "disc", "size", "window"])
def test_a_bad_landing_set_is_refused_naming_the_parameter(tmp_path, kind):
    path = tmp_path / "bad.npz"
    if kind != "absent":
        _write_bad(path, kind)
    with pytest.raises(ParameterError, match="feed.landings_file"):
        _config(path)


def test_a_landing_set_only_feeds_inlets():
    with pytest.raises(ParameterError, match="feed.landings_file"):
        Config().replace(run={"scene": "full"}, feed={"landings_file": "x.npz"})


def test_run_refuses_a_bad_landing_set_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    (tmp_path / "bad.npz").write_text("junk")
    rc = main(["run", "--scene", "dual", "--duration", "0.05", "--out", str(out),
               "--set", f"feed.landings_file={tmp_path / 'bad.npz'}"])
    assert rc == 2 and "feed.landings_file" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "run.failed").exists()


def test_a_config_names_its_set_relative_to_itself_and_a_run_keeps_a_copy(tmp_path):
    feed_dir = tmp_path / "feed"
    feed_dir.mkdir()
    write_landings(feed_dir / "set.npz", synthetic_set(n=200))
    (feed_dir / "feed.toml").write_text('[feed]\nlandings_file = "set.npz"\n')
    config = load_config(feed_dir / "feed.toml", overrides={"run": {"scene": "dual"}})
    assert config.feed.landings_file == str(feed_dir / "set.npz")
    out = tmp_path / "run"
    assert main(["run", "--scene", "dual", "--duration", "0.06", "--out", str(out),
                 "--config", str(feed_dir / "feed.toml")]) == 0
    summary = json.loads((out / "summary.json").read_text())
    record = summary["feed_landings"]
    import hashlib
    assert record["sha256"] == hashlib.sha256((feed_dir / "set.npz").read_bytes()).hexdigest()
    assert (out / record["file"]).read_bytes() == (feed_dir / "set.npz").read_bytes()
    # The run directory repeats itself: its config names the copy beside it, and the copy is the set.
    again = load_config(out / "config.toml")
    assert again.feed.landings_file == str(out / "landings.npz")
    assert read_landings(again.feed.landings_file).size == 200


def test_a_sweep_reads_a_config_file_the_way_every_command_does(tmp_path, monkeypatch):
    """``sweep.base_config`` goes through ``load_config``: a relative landing set is beside the file."""
    from spreader_mj.study.sweep import PRESETS, base_config

    feed_dir = tmp_path / "feed"
    feed_dir.mkdir()
    write_landings(feed_dir / "set.npz", synthetic_set(n=200))
    (feed_dir / "feed.toml").write_text('[feed]\nlandings_file = "set.npz"\n')
    monkeypatch.chdir(tmp_path)  # the set is not in the working directory
    config = base_config("study", feed_dir / "feed.toml", {"run": {"duration_s": 0.5}})
    assert config.feed.landings_file == str(feed_dir / "set.npz")
    assert config == load_config(feed_dir / "feed.toml", preset=PRESETS["study"],
                                 overrides={"run": {"duration_s": 0.5}})
    assert config.flight.drag is False and config.run.scene == "single"  # the preset, beneath the file


def test_to_toml_round_trips_a_landing_file_name_with_quotes_and_backslashes(tmp_path):
    from spreader_mj.config.params import to_toml

    path = tmp_path / 'it\'s a "set" \\ here.npz'
    write_landings(path, synthetic_set(n=200))
    config = _config(path, scene="single")
    toml = tmp_path / "elsewhere" / "c.toml"
    toml.parent.mkdir()
    toml.write_text(to_toml(config))
    assert load_config(toml) == config
