"""``spreader-mj sensitivity``: SALib's indices on analytic functions, budgets, bad input, a tiny simulator study."""

import csv
import json
import math

import numpy as np
import pytest

from spreader_mj.cli import main
from spreader_mj.config.params import Config, ParameterError
from spreader_mj.study import sensitivity as sens
from spreader_mj.study.evaluate import Factor, FunctionEvaluator, metric_se, metric_value, parse_ranges, se_names

PI = math.pi
ISHIGAMI = [Factor(f"x.x{i}", -PI, PI) for i in (1, 2, 3)]
ISHIGAMI_S1 = (0.3139, 0.4424, 0.0)
ISHIGAMI_ST = (0.5576, 0.4424, 0.2437)
"""Analytic first- and total-order indices of Ishigami (a = 7, b = 0.1): Saltelli et al., Global Sensitivity
Analysis: The Primer (2008), §4.10; the values SALib's own tests hold it to."""


def ishigami(p):
    x1, x2, x3 = p["x.x1"], p["x.x2"], p["x.x3"]
    return {"y_m": math.sin(x1) + 7 * math.sin(x2) ** 2 + 0.1 * x3 ** 4 * math.sin(x1)}


def test_sobol_on_ishigami_gives_the_known_indices_and_salibs_own_result():
    from SALib.analyze import sobol as sobol_analyze
    from SALib.test_functions import Ishigami

    study = sens.run_study(method="sobol", factors=ISHIGAMI, metrics=["y_m"], budget=1024 * 5,
                           evaluator=FunctionEvaluator(ishigami), seed=3)
    assert len(study.X) == 1024 * 5
    rows = study.indices[0].rows
    for row, s1, st in zip(rows, ISHIGAMI_S1, ISHIGAMI_ST):
        # Within the bootstrap 95 % interval, and within 0.06 of the analytic value whatever the interval.
        assert abs(row["S1"] - s1) <= max(row["S1_ci95"], 0.01) and abs(row["S1"] - s1) < 0.06
        assert abs(row["ST"] - st) <= max(row["ST_ci95"], 0.01) and abs(row["ST"] - st) < 0.06
    direct = sobol_analyze.analyze(sens.problem(ISHIGAMI), Ishigami.evaluate(study.X), calc_second_order=False,
                                   num_resamples=sens.RESAMPLES, conf_level=sens.CONF_LEVEL, seed=3)
    np.testing.assert_allclose([r["S1"] for r in rows], direct["S1"], rtol=1e-12)
    np.testing.assert_allclose([r["ST_ci95"] for r in rows], direct["ST_conf"], rtol=1e-12)


def test_morris_on_a_linear_function_gives_slope_times_range():
    factors = [Factor("a.x", 0.0, 10.0), Factor("b.y", -1.0, 1.0), Factor("c.z", 5.0, 6.0)]
    slopes = {"a.x": 3.0, "b.y": -5.0, "c.z": 0.0}
    f = lambda p: {"y_m": sum(slopes[k] * v for k, v in p.items())}  # noqa: E731
    study = sens.run_study(method="morris", factors=factors, metrics=["y_m"], budget=40,
                           evaluator=FunctionEvaluator(f))
    assert len(study.X) == 40  # 10 trajectories of k + 1 = 4 points
    for row, factor in zip(study.indices[0].rows, factors):
        effect = slopes[factor.key] * factor.width  # the metric's change over the whole range
        assert row["mu_star"] == pytest.approx(abs(effect), abs=1e-9)
        assert row["mu"] == pytest.approx(effect, abs=1e-9)
        assert row["sigma"] == pytest.approx(0.0, abs=1e-9)  # linear: every elementary effect is the same
        assert row["trajectories"] == 10


def test_failed_points_drop_their_whole_trajectory():
    factors = [Factor("a.x", 0.0, 1.0), Factor("b.y", 0.0, 1.0)]
    calls = []

    def f(p):
        calls.append(p)
        return {"y_m": math.nan if len(calls) == 5 else p["a.x"] + 2 * p["b.y"]}  # the 5th point fails

    study = sens.run_study(method="morris", factors=factors, metrics=["y_m"], budget=12,
                           evaluator=FunctionEvaluator(f))
    ind = study.indices[0]
    assert (ind.n, ind.n_used) == (12, 9)  # the 5th point's trajectory (points 4-6) is left out
    assert [r["trajectories"] for r in ind.rows] == [3, 3]
    assert [r["mu_star"] for r in ind.rows] == pytest.approx([1.0, 2.0])


@pytest.mark.parametrize("method, k, budget, smallest", [("morris", 3, 7, 8), ("sobol", 3, 39, 40),
                                                         ("sobol", 8, 79, 80)])
def test_a_budget_too_small_names_the_smallest(method, k, budget, smallest):
    factors = [Factor(f"s.f{i}", 0.0, 1.0) for i in range(k)]
    with pytest.raises(ParameterError, match=f"smallest allowed budget is {smallest}$"):
        sens.design(method, factors, budget, seed=1)
    assert len(sens.design(method, factors, smallest, seed=1)) == smallest


def test_sobol_uses_the_largest_power_of_two_that_fits():
    assert sens.design_size("sobol", 3, 100) == 16  # 100 // 5 = 20 → 16
    assert len(sens.design("sobol", ISHIGAMI, 100, seed=1)) == 80


def test_ranges_are_checked_at_both_bounds():
    base = Config().replace(feed={"landings_file": ""})
    assert parse_ranges(["feed.feed_phi_deg=85:105"], base) == [Factor("feed.feed_phi_deg", 85.0, 105.0)]
    with pytest.raises(ParameterError, match=r"contact\.steel_friction = 6 is out of range; allowed: \[0, 5\]"):
        parse_ranges(["contact.steel_friction=0.11:6"], base)
    for bad, why in [("feed.feed_phi_deg=105:85", "LO < HI"), ("feed.nothing=1:2", "unknown parameter"),
                     ("feed.feed_phi_deg=85", "LO:HI"), ("geometry.tau_deg=70:90", "run conditions"),
                     ("flight.drag=0:1", "numeric")]:
        with pytest.raises(ParameterError, match=why):
            parse_ranges([bad], base)


def test_metric_names_resolve_any_dotted_path():
    summary = {"fan_particles": {"inner_edge_deg": -3.0, "inner_edge_se_deg": 1.5, "mirrored": {"x_deg": 2}},
               "exit_speed_mps": {"mean": 19.0, "mean_se": 0.2}, "throw_distance_m": {"p95": None}}
    assert metric_value(summary, "fan_particles.mirrored.x_deg") == 2.0
    assert math.isnan(metric_value(summary, "throw_distance_m.p95"))  # null is a known metric without a value
    with pytest.raises(KeyError):
        metric_value(summary, "fan_particles")  # a table, not a number
    assert se_names("fan_particles.inner_edge_deg") == ["fan_particles.inner_edge_se_deg",
                                                         "fan_particles.inner_edge_deg_se"]
    assert metric_se(summary, "fan_particles.inner_edge_deg") == 1.5
    assert metric_se(summary, "exit_speed_mps.mean") == 0.2
    assert math.isnan(metric_se(summary, "throw_distance_m.p95"))


TINY = ["--scene", "single", "--duration", "0.2",
        "--set", "feed.landings_file=",  # the release box, whose feed point these studies vary
        "--set", "camera.snapshot_after_s=0.15", "--jobs", "2",
        # a steady window that fits 0.2 s (the default one, 0.2 s to 0.25 s before the end, is empty)
        "--set", "measure.steady_start_s=0.02", "--set", "measure.steady_end_margin_s=0.05"]


def test_tiny_simulator_study_end_to_end_and_resumes(tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["sensitivity", "--vary", "feed.feed_phi_deg=85:105", "--metric", "exit_speed_mps.mean",
            "--metric", "fan_particles.inner_edge_deg", "--method", "morris", "--budget", "4", *TINY,
            "--out", str(out)]
    assert main(argv) == 0
    with open(out / "sensitivity.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["metric"], r["parameter"]) for r in rows] == [("exit_speed_mps.mean", "feed.feed_phi_deg"),
                                                            ("fan_particles.inner_edge_deg", "feed.feed_phi_deg")]
    assert float(rows[0]["mu_star"]) >= 0 and rows[0]["trajectories"] == "2"
    runs = sorted(p.name for p in (out / "evaluations" / "runs").iterdir())
    assert runs == ["e0000", "e0001", "e0002", "e0003"]
    with open(out / "design.csv", newline="") as f:
        design = list(csv.DictReader(f))
    for row in design:  # each design row is the run made at that value
        made = json.loads((out / "evaluations" / "runs" / row["name"] / "summary.json").read_text())
        assert float(row["exit_speed_mps.mean"]) == pytest.approx(made["exit_speed_mps"]["mean"], rel=1e-12)
        assert f"feed_phi_deg = {float(row['feed.feed_phi_deg'])!r}" in (
            out / "evaluations" / "runs" / row["name"] / "config.toml").read_text()
    info = json.loads((out / "sensitivity.json").read_text())
    assert info["evaluations"] == 4 and info["failed_runs"] == []
    assert (out / "sensitivity.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(argv) == 0  # the same command again: every run is complete, nothing is simulated
    assert "4 runs, 4 already complete (skipped), 0 to run" in capsys.readouterr().err


@pytest.mark.parametrize("change, message", [
    (["--vary", "feed.feed_phi_deg=85:400"], "feed.feed_phi_deg = 400 is out of range; allowed: [0, 360]"),
    (["--budget", "3"], "smallest allowed budget is 4"),
    (["--metric", "fan_particles.inner_edge"], "unknown metric"),
    (["--method", "sobol", "--budget", "23"], "smallest allowed budget is 24"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, change, message):
    out = tmp_path / "study"
    argv = ["sensitivity", "--vary", "feed.feed_radius_m=0.06:0.1", "--metric", "exit_speed_mps.mean",
            "--budget", "4", *TINY, "--out", str(out)]
    assert main(argv + change) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_varying_the_feed_point_of_the_default_landing_set_feed_is_refused(tmp_path, capsys):
    # The default feed draws every parcel's place from the shipped landing set: a study of
    # feed.feed_phi_deg there would vary nothing, so it is refused, saying how to get the box.
    out = tmp_path / "study"
    argv = ["sensitivity", "--vary", "feed.feed_phi_deg=85:105", "--metric", "exit_speed_mps.mean",
            "--budget", "4", "--scene", "single", "--duration", "0.2", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--vary feed.feed_phi_deg=85:105: feed.feed_phi_deg = 85 does nothing" in err
    assert "--set feed.landings_file=" in err
    assert not out.exists() and not list(tmp_path.iterdir())
