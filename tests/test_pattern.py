"""The spread pattern on the field, against answers known without the simulator, and on a real run."""

from __future__ import annotations

import csv
import json
import math
import shutil

import cv2
import numpy as np
import pytest
from scipy.stats import norm

from spreader_mj.cli import main
from spreader_mj.config.params import Config, ParameterError, to_toml
from spreader_mj.measure.pattern import (KG_PER_M2_TO_KG_PER_HA, RACETRACK, TO_AND_FRO, cv_against_width,
                                         limit_key, spread_pattern)
from spreader_mj.sim import events as ev
from spreader_mj.study.jobs import run_job
from spreader_mj.study.pattern_files import PATTERN_JSON, PATTERN_PNG, TRANSVERSE_CSV, run_window
from spreader_mj.study.sweep import summary_metrics

V = 3.6
WINDOW = (1.0, 2.0)


def _quantiles(n: int) -> np.ndarray:
    return (np.arange(n) + 0.5) / n


def _events(y, *, x=None, feed=None, flight_s=0.8, mass=0.003, tmp_path=None) -> ev.Events:
    """Parcels fed evenly over WINDOW landing at (x, y) after ``flight_s``, written and read back."""
    n = len(y)
    e = ev.Events.allocate(n)
    e.disc[:] = np.where(np.arange(n) % 2, 1, -1)
    e.diameter_m[:] = 0.00375
    e.mass_kg[:] = mass
    e.count[:] = 1.0
    e.feed_time_s[:] = WINDOW[0] + (WINDOW[1] - WINDOW[0]) * _quantiles(n) if feed is None else feed
    e.first_contact_time_s[:] = e.feed_time_s + 0.01
    e.exit_time_s[:] = e.feed_time_s + 0.05
    e.land_time_s[:] = e.exit_time_s + flight_s
    e.land_pos_m[:, 0] = 0.0 if x is None else x
    e.land_pos_m[:, 1] = y
    e.land_pos_m[:, 2] = -1.0
    e.state[:] = ev.LANDED
    if tmp_path is None:
        return e
    return ev.load_events(ev.save_events(tmp_path / "events.npz", e))


def _config(**pattern) -> Config:
    return Config().replace(operation={"travel_speed_mps": V}, pattern=pattern)


def _cv(y, width, driving, tray=0.5):
    cv, _ = cv_against_width(y_m=y, mass_kg=np.ones_like(y), widths_m=np.array([width]), driving=driving,
                             tray_width_m=tray, tray_spacing_m=tray)
    return float(cv[0])


# ------------------------------------------------------------- known answers

def test_rectangle_at_its_width_gives_cv_zero(tmp_path):
    base = 10.0
    e = _events(base * _quantiles(20_000), tmp_path=tmp_path)
    sp = spread_pattern(e, window_s=WINDOW, config=_config(), widths_m=np.array([7.0, 10.0, 13.0]))
    assert sp.cv_pct[RACETRACK][1] == pytest.approx(0.0, abs=1e-9)
    # out and back on one tramline: the rectangle and its mirror image tile 2W with W = the base
    assert sp.cv_pct[TO_AND_FRO][1] == pytest.approx(0.0, abs=1e-9)
    # narrower: strips of double cover; wider: bare strips (a CV of exactly known size, racetrack)
    # W = 7: 6 of 14 trays hold 2 units, 8 hold 1; W = 13: 20 of 26 hold 1, 6 are bare.
    for k, (w, high, low, n_high) in enumerate([(7.0, 2.0, 1.0, 6), (13.0, 1.0, 0.0, 20)]):
        trays = np.r_[np.full(n_high, high), np.full(int(2 * w) - n_high, low)]
        expect = 100 * trays.std(ddof=1) / trays.mean()
        assert sp.cv_pct[RACETRACK][2 * k] == pytest.approx(expect, rel=1e-9)


def test_one_sided_triangle_to_and_fro_at_half_its_base_gives_cv_zero():
    base = 12.0
    y = base * (1 - np.sqrt(1 - _quantiles(120_000)))  # density ∝ 1 - y/base on [0, base]: apex at the track
    assert _cv(y, base / 2, TO_AND_FRO) < 0.05
    # Racetrack at half the base leaves a sawtooth of period W/2 rising 1.5 → 0.5 of its mean... read in
    # n = 12 trays: the sample CV of a linear ramp of n tray means is √((n + 1) / (12 n)).
    n = 12
    assert _cv(y, base / 2, RACETRACK) == pytest.approx(100 * math.sqrt((n + 1) / (12 * n)), abs=0.02)


def test_symmetric_triangle_racetrack_at_half_its_base_gives_cv_zero():
    base = 16.0
    u = _quantiles(160_000)
    y = np.where(u < 0.5, base / 2 * np.sqrt(2 * u), base - base / 2 * np.sqrt(2 * (1 - u)))
    assert _cv(y, base / 2, RACETRACK) < 0.05


def _gaussian_cv(width, sigma, mu, driving, n):
    """Closed form (Poisson summation) of the sample CV over n trays of one bout's width.

    Racetrack: F/mean = 1 + 2 Σ q_k cos(2πk(y - μ)/W), q_k = exp(-2π²k²σ²/W²); to-and-fro
    (period 2W, symmetric about the tramline): F/mean = 1 + 2 Σ p_k cos(πkμ/W) cos(πky/W),
    p_k = exp(-π²k²σ²/2W²). A tray of W/n averages a harmonic of wavenumber κ by sinc(κW/2n);
    the n tray means of distinct harmonics below the tray count are orthogonal.
    """
    k = np.arange(1, n)
    if driving == RACETRACK:
        amp = 2 * np.exp(-2 * np.pi ** 2 * k ** 2 * sigma ** 2 / width ** 2) * np.sinc(k / n)
    else:
        amp = (2 * np.exp(-np.pi ** 2 * k ** 2 * sigma ** 2 / (2 * width ** 2)) * np.cos(np.pi * k * mu / width)
               * np.sinc(k / (2 * n)))
    return 100 * math.sqrt(0.5 * np.sum(amp ** 2) * n / (n - 1))


@pytest.mark.parametrize("driving", [RACETRACK, TO_AND_FRO])
def test_gaussian_cv_against_width_matches_the_closed_form(driving):
    sigma, mu = 3.0, 3.0  # to-and-fro overlaps evenly near W = 2μ, racetrack from W ≈ 2σ on
    y = norm.ppf(_quantiles(400_000), loc=mu, scale=sigma)
    widths = np.arange(5.0, 16.0, 1.0)
    cv, sampling = cv_against_width(y_m=y, mass_kg=np.ones_like(y), widths_m=widths, driving=driving,
                                    tray_width_m=0.5, tray_spacing_m=0.5)
    expect = [_gaussian_cv(w, sigma, mu, driving, int(round(w / 0.5))) for w in widths]
    np.testing.assert_allclose(cv, expect, atol=0.02)
    assert max(expect) > 10.0 and min(expect) < 2.0  # the range spans good and poor overlaps
    # 400 000 unit parcels in ≤ 30 trays: the counting noise is below 1 %
    assert np.all(sampling < 1.0)


def test_sampling_part_of_the_cv_is_the_counting_noise_of_the_parcels():
    rng = np.random.default_rng(3)
    y = rng.uniform(0.0, 10.0, 4000)  # uniform: every CV at W = 10 is sampling
    cv, sampling = cv_against_width(y_m=y, mass_kg=np.ones_like(y), widths_m=np.array([10.0]), driving=RACETRACK,
                                    tray_width_m=0.5, tray_spacing_m=0.5)
    assert sampling[0] == pytest.approx(100 / math.sqrt(4000 / 20), rel=1e-9)  # 1/√(parcels per tray)
    assert cv[0] == pytest.approx(sampling[0], rel=0.35)  # one draw of a χ² with 19 degrees of freedom


def test_spaced_trays_read_only_what_falls_in_them():
    y = 10.0 * _quantiles(10_000)
    # trays 0.25 m wide every 0.5 m catch half the uniform deposit; the readings stay even
    sp = spread_pattern(_events(y), window_s=WINDOW, config=_config(tray_width_m=0.25),
                        widths_m=np.array([5.0, 10.0]))
    assert sp.trays.mass_kg.sum() == pytest.approx(0.5 * sp.deposited_kg * 0.5 / sp.track_length_m, rel=1e-9)
    np.testing.assert_allclose(sp.cv_pct[RACETRACK], 0.0, atol=1e-9)


# ------------------------------------------------------- mass and speeds

def test_deposit_integrates_to_the_thrown_mass_and_the_rate_is_feed_over_width_and_speed(tmp_path):
    rng = np.random.default_rng(7)
    n_window, rate = 3000, 3000  # parcels fed evenly at 3000 /s over the 1 s window
    feed = np.r_[np.linspace(0.0, 1.0, 500, endpoint=False), WINDOW[0] + np.arange(n_window) / rate,
                 np.linspace(2.0, 3.0, 500, endpoint=False)]
    n = len(feed)
    e = _events(rng.gamma(3.0, 2.5, n) - 1.0, x=rng.normal(0.0, 1.5, n), feed=feed, tmp_path=tmp_path)
    e.land_time_s[:] = e.exit_time_s + rng.uniform(0.3, 2.5, n)
    set_rate = n_window * 0.003 / (WINDOW[1] - WINDOW[0])
    config = _config().replace(feed={"feed_rate_kgps": set_rate})
    sp = spread_pattern(e, window_s=WINDOW, config=config)
    thrown = n_window * 0.003
    assert sp.parcels == n_window and sp.fed_kg == pytest.approx(thrown, rel=1e-12)
    track = V * (WINDOW[1] - WINDOW[0])
    strips = np.diff(sp.bin_edges_m)
    # deposit map and transverse distribution: per unit of track length × track length = thrown mass
    assert sp.map_kgpm2.sum() * config.pattern.map_cell_m ** 2 == pytest.approx(thrown, rel=1e-3)
    assert np.sum(sp.transverse_kgpm2 * strips) * track == pytest.approx(thrown, rel=1e-3)
    assert sp.trays.mass_kg.sum() * track / config.pattern.tray_length_m == pytest.approx(thrown, rel=1e-3)
    for w in (6.0, 12.5):
        assert sp.application_rate_kgpha(w) == pytest.approx(set_rate / (w * V) * KG_PER_M2_TO_KG_PER_HA,
                                                             rel=1e-9)
    for driving in (TO_AND_FRO, RACETRACK):
        at = sp.at_limits(driving)[limit_key(25.0)]
        if at["working_width_m"] is not None:
            w = at["working_width_m"]
            assert at["application_rate_kgpha"] == pytest.approx(set_rate / (w * V) * 1e4, rel=1e-9)


def test_parcels_that_did_not_land_are_left_out_and_counted(tmp_path):
    e = _events(10.0 * _quantiles(1000))
    e.land_time_s[:100] = np.nan
    e.land_pos_m[:100] = np.nan
    e.state[:100] = ev.LOST
    sp = spread_pattern(e, window_s=WINDOW, config=_config(), widths_m=np.array([5.0]))
    assert sp.parcels == 900 and sp.not_landed_kg == pytest.approx(100 * 0.003)
    assert sp.deposited_kg == pytest.approx(900 * 0.003)


def test_doubling_the_travel_speed_halves_the_deposit_and_shifts_the_landings():
    rng = np.random.default_rng(11)
    n = 2000
    e = _events(rng.gamma(3.0, 2.0, n), x=rng.normal(0.0, 1.0, n))
    e.land_time_s[:] = e.exit_time_s + rng.uniform(0.3, 2.5, n)
    slow = spread_pattern(e, window_s=WINDOW, config=_config())
    fast = spread_pattern(e, window_s=WINDOW, config=_config().replace(operation={"travel_speed_mps": 2 * V}))
    np.testing.assert_array_equal(fast.bin_edges_m, slow.bin_edges_m)
    np.testing.assert_allclose(fast.transverse_kgpm2, slow.transverse_kgpm2 / 2, rtol=1e-12)
    np.testing.assert_allclose(fast.trays.mass_kg, slow.trays.mass_kg / 2, rtol=1e-12)
    # each landing lies a further V · t_land toward -x: the machine covered that much more
    np.testing.assert_allclose(fast.field_xy_m[:, 0] - slow.field_xy_m[:, 0], -V * e.land_time_s, rtol=1e-12)
    np.testing.assert_array_equal(fast.field_xy_m[:, 1], slow.field_xy_m[:, 1])
    assert fast.map_kgpm2.sum() * (fast.pattern.map_cell_m ** 2) == pytest.approx(slow.deposited_kg)
    assert fast.application_rate_kgpha(10.0) == pytest.approx(slow.application_rate_kgpha(10.0) / 2)
    np.testing.assert_array_equal(fast.cv_pct[RACETRACK], slow.cv_pct[RACETRACK])  # CV depends on y only


def test_zero_travel_speed_and_bad_widths_are_refused():
    e = _events(10.0 * _quantiles(1000))
    with pytest.raises(ParameterError, match="travel_speed_mps"):
        spread_pattern(e, window_s=WINDOW, config=_config().replace(operation={"travel_speed_mps": 0.0}))
    with pytest.raises(ParameterError, match="outside the pattern"):
        spread_pattern(e, window_s=WINDOW, config=_config(), widths_m=np.array([12.0, 20.0]))
    with pytest.raises(ParameterError, match="two trays"):
        spread_pattern(e, window_s=WINDOW, config=_config(), widths_m=np.array([0.5, 4.0]))
    with pytest.raises(ParameterError, match="no parcel fed in the steady window"):
        spread_pattern(e, window_s=(5.0, 6.0), config=_config())
    with pytest.raises(ParameterError, match="pattern.tray_width_m"):
        _config(tray_width_m=0.6)
    with pytest.raises(ParameterError, match="pattern.cv_limits_pct"):
        _config(cv_limits_pct=[15.0, 0.0])


# ------------------------------------------------------------ the command

def _run_dir(path, events, *, window=WINDOW, config=None):
    path.mkdir()
    ev.save_events(path / "events.npz", events)
    (path / "config.toml").write_text(to_toml(config or _config()))
    summary = {"scene": "dual"}
    if window is not None:
        summary["steady_window_s"] = {"start": window[0], "end": window[1], "definition": "test window"}
    (path / "summary.json").write_text(json.dumps(summary))
    return path


def _files(path):
    return sorted(p.name for p in path.iterdir())


def test_pattern_command_writes_its_three_files(tmp_path, capsys):
    rng = np.random.default_rng(5)
    e = _events(rng.gamma(3.0, 2.5, 4000), x=rng.normal(0.0, 1.0, 4000))
    run = _run_dir(tmp_path / "run", e)
    assert main(["pattern", str(run), "--widths", "4:20:0.5", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert _files(run) == sorted(["config.toml", "events.npz", "summary.json", PATTERN_JSON, TRANSVERSE_CSV,
                                  PATTERN_PNG])
    record = json.loads((run / PATTERN_JSON).read_text())
    assert record == printed
    sp = spread_pattern(e, window_s=WINDOW, config=_config(), widths_m=np.arange(4.0, 20.01, 0.5))
    assert record["headline"] == json.loads(json.dumps(sp.headline()))
    assert record["cv_pct"]["to_and_fro"] == pytest.approx(sp.cv_pct[TO_AND_FRO].tolist())
    with open(run / TRANSVERSE_CSV, newline="") as f:
        rows = list(csv.DictReader(f))
    strips = [r for r in rows if r["kind"] == "strip"]
    trays = [r for r in rows if r["kind"] == "tray"]
    track = V * (WINDOW[1] - WINDOW[0])
    assert sum(float(r["kg_per_m_track"]) for r in strips) * track == pytest.approx(4000 * 0.003)
    assert sum(float(r["tray_mass_kg"]) for r in trays) == pytest.approx(4000 * 0.003 * 0.5 / track)
    assert all(float(r["kg_per_ha"]) == pytest.approx(1e4 * float(r["kg_per_m2"])) for r in rows)
    image = cv2.imread(str(run / PATTERN_PNG))
    assert image is not None and image.shape[0] > 500 and image.shape[1] > 800
    # one driving, other trays
    assert main(["pattern", str(run), "--driving", "racetrack", "--tray-m", "1.0", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert set(record["cv_pct"]) == {"racetrack"} and record["trays"]["width_m"] == 1.0


def test_the_window_is_the_runs_steady_window_else_the_one_its_spread_pattern_used():
    steady, stand_in = {"start": 0.3, "end": 1.5, "definition": "d"}, {"start": 0.2, "end": 1.8}
    assert run_window({"steady_window_s": steady, "spread_pattern": {"steady_window_s": stand_in}}) == (0.3, 1.5)
    assert run_window({"spread_pattern": {"steady_window_s": stand_in, "note": "n"}}) == (0.2, 1.8)
    assert run_window({"spread_pattern": {"note": "older"}}) is None
    assert run_window({}) is None


@pytest.mark.parametrize("case", ["no window", "no landings", "widths outside", "zero speed", "not a run"])
def test_pattern_command_refuses_bad_input_and_writes_nothing(tmp_path, capsys, case):
    e = _events(10.0 * _quantiles(1000))
    args = []
    if case == "no window":
        run = _run_dir(tmp_path / "run", e, window=None)
        message = "older version"
    elif case == "no landings":
        e.land_time_s[:] = np.nan
        e.state[:] = ev.AIRBORNE
        run = _run_dir(tmp_path / "run", e)
        message = "no landings"
    elif case == "widths outside":
        run = _run_dir(tmp_path / "run", e)
        args, message = ["--widths", "40:60:1"], "outside the pattern"
    elif case == "zero speed":
        run = _run_dir(tmp_path / "run", e, config=_config().replace(operation={"travel_speed_mps": 0.0}))
        message = "travel_speed_mps"
    else:
        run = tmp_path / "run"
        run.mkdir()
        message = "not a complete run"
    before = _files(run)
    assert main(["pattern", str(run), *args]) == 2
    assert message in capsys.readouterr().err
    assert _files(run) == before


# --------------------------------------------------------------- a real run

@pytest.fixture(scope="module")
def dual_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pattern") / "run"
    summary = run_job(Config().replace(run={"scene": "dual", "duration_s": 1.0}), out)
    return out, summary


def _window_landings(events, window):
    pick = (events.feed_time_s >= window["start"]) & (events.feed_time_s < window["end"]) \
        & np.isfinite(events.land_time_s)
    return pick, events.land_pos_m[pick, 1], events.mass_kg[pick]


def _explicit_cv(y, m, w, driving, tray=0.5):
    """CV of trays over [0, W] with every bout's copy of the landings placed explicitly (no folding)."""
    reach = math.ceil(np.abs(y).max() / w) + 2
    ks = np.arange(-reach, reach + 1)
    if driving == RACETRACK:  # tramlines W apart, all bouts one way
        copies = (y[None, :] + w * ks[:, None]).ravel()
        weights = np.tile(m, len(ks))
    else:  # tramlines 2W apart, each driven out (pattern at +y) and back (mirrored)
        copies = np.r_[(y[None, :] + 2 * w * ks[:, None]).ravel(), (2 * w * ks[:, None] - y[None, :]).ravel()]
        weights = np.tile(m, 2 * len(ks))
    trays, _ = np.histogram(copies, bins=np.linspace(0.0, w, int(round(w / tray)) + 1), weights=weights)
    return 100 * trays.std(ddof=1) / trays.mean()


WIDTHS = np.arange(4.0, 30.0 + 1e-9, 0.5)


def test_real_dual_run_spread_pattern_is_reproduced_from_events_npz(dual_run):
    out, summary = dual_run
    head = summary["spread_pattern"]
    e = ev.load_events(out / "events.npz")
    window = head["steady_window_s"]
    pick, y, m = _window_landings(e, window)
    assert head["parcels"] == int(pick.sum()) > 20
    assert {int(d) for d in e.disc[pick]} == {-1, 1}  # both discs count
    assert head["deposited_kg"] == pytest.approx(m.sum())
    fed = (e.feed_time_s >= window["start"]) & (e.feed_time_s < window["end"])
    assert head["not_landed_kg"] == pytest.approx(e.mass_kg[fed].sum() - m.sum())
    rate = m.sum() / (window["end"] - window["start"])
    for driving in (TO_AND_FRO, RACETRACK):
        mine = np.array([_explicit_cv(y, m, w, driving) for w in WIDTHS])
        got = head[driving.replace("-", "_")]
        assert got["cv_min_pct"] == pytest.approx(mine.min(), rel=1e-9)
        assert got["cv_min_width_m"] == WIDTHS[np.argmin(mine)]
        for limit in (15.0, 25.0):
            at = got[limit_key(limit)]
            ok = np.flatnonzero(mine <= limit)
            assert at["working_width_m"] == (WIDTHS[ok[-1]] if len(ok) else None)
            if len(ok):
                assert at["cv_pct"] == pytest.approx(mine[ok[-1]], rel=1e-9)
                assert at["application_rate_kgpha"] == pytest.approx(rate / (V * WIDTHS[ok[-1]]) * 1e4, rel=1e-9)
    flat = summary_metrics(summary)  # what sweep puts in summary.csv and curves.csv
    assert flat["spread_pattern.racetrack.cv_min_pct"] == head["racetrack"]["cv_min_pct"]


def test_pattern_command_on_a_real_run_agrees_with_its_summary_and_events(dual_run, tmp_path, capsys):
    out, summary = dual_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    # the run directory as run_job wrote it: the command finds the window spread_pattern used
    assert main(["pattern", str(run), "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["headline"] == {k: v for k, v in summary["spread_pattern"].items() if k != "note"}
    _, y, m = _window_landings(ev.load_events(run / "events.npz"), summary["spread_pattern"]["steady_window_s"])
    for driving in (TO_AND_FRO, RACETRACK):  # the whole CV(W) curve, not only the headline
        np.testing.assert_allclose(record["cv_pct"][driving.replace("-", "_")],
                                   [_explicit_cv(y, m, w, driving) for w in WIDTHS], rtol=1e-9)
    track = record["track_length_m"]
    assert record["deposit_map"]["mass_kg"] == pytest.approx(m.sum(), rel=1e-9)
    lo = np.asarray(record["trays"]["from_m"])
    caught = np.array([m[(y >= a) & (y < a + 0.5)].sum() for a in lo]) * 0.5 / track
    np.testing.assert_allclose(record["trays"]["mass_kg"], caught, rtol=1e-9, atol=1e-15)
    assert sum(record["trays"]["mass_kg"]) * track / record["trays"]["length_m"] == pytest.approx(m.sum())
    with open(run / TRANSVERSE_CSV, newline="") as f:
        strips = [r for r in csv.DictReader(f) if r["kind"] == "strip"]
    assert sum(float(r["kg_per_m_track"]) for r in strips) * track == pytest.approx(m.sum())
