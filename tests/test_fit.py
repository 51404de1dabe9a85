"""``spreader-mj fit``: measurements, budgets, recovery of known parameters (a model and the simulator)."""

import csv
import json

import numpy as np
import pytest

from spreader_mj.cli import main
from spreader_mj.config.params import Config, ParameterError
from spreader_mj.study import fit as fitting
from spreader_mj.study.evaluate import Factor, FunctionEvaluator

HEADER = "tau_deg,speed_rpm,metric,value,uncertainty\n"
PHI, RADIUS = "feed.feed_phi_deg", "feed.feed_radius_m"
FACTORS = [Factor(PHI, 80.0, 120.0), Factor(RADIUS, 0.05, 0.12)]
CONDITIONS = [(70.0, 700.0), (80.0, 700.0), (70.0, 900.0), (80.0, 900.0)]
JACOBIAN = {"fan.inner_deg": (0.5, -100.0), "fan.outer_deg": (0.2, 300.0)}
"""A linear stand-in for the simulator: ∂metric/∂(φ_f, r_f)."""


def linear_model(p):
    phi, r, tau, rpm = p[PHI], p[RADIUS], p["geometry.tau_deg"], p["operation.speed_rpm"]
    return {"fan.inner_deg": 0.5 * phi - 100 * r + 0.1 * tau,
            "fan.outer_deg": 0.2 * phi + 300 * r - 0.05 * tau + rpm / 100}


def _measure(model, hidden, sigma):
    out = []
    for tau, rpm in CONDITIONS:
        for metric, value in model({**hidden, "geometry.tau_deg": tau, "operation.speed_rpm": rpm}).items():
            out.append(fitting.Measurement(tau, rpm, metric, value, sigma))
    return out


def test_linear_model_recovers_the_hidden_values_with_the_least_squares_covariance():
    hidden = {PHI: 100.0, RADIUS: 0.09}
    measurements = _measure(linear_model, hidden, 0.5)
    result = fitting.fit(measurements=measurements, factors=FACTORS, budget=4 * 8 + 6,
                         evaluator=FunctionEvaluator(linear_model), predict=[(90.0, 700.0), (90.0, 900.0)])
    assert result.values[PHI] == pytest.approx(100.0, abs=1e-4)
    assert result.values[RADIUS] == pytest.approx(0.09, abs=1e-7)
    # Noise-free and linear: the covariance is the analytic (JᵀWJ)⁻¹ of linear least squares.
    J = np.array([JACOBIAN[m.metric] for m in measurements])
    expected = np.sqrt(np.diag(np.linalg.inv(J.T @ J / 0.5 ** 2)))
    assert [result.uncertainties[PHI], result.uncertainties[RADIUS]] == pytest.approx(expected, rel=1e-6)
    assert result.simulations == 4 * 8 + 6 and len(result.trials) == 8
    assert all(abs(r["pull"]) < 1e-4 for r in result.residuals)
    inner_90 = next(p for p in result.predictions if p["metric"] == "fan.inner_deg" and p["tau_deg"] == 90.0)
    assert inner_90["simulated"] == pytest.approx(linear_model({**hidden, "geometry.tau_deg": 90.0,
                                                                "operation.speed_rpm": 700.0})["fan.inner_deg"])


def test_noisy_model_is_fitted_within_its_uncertainty_and_the_noise_is_measured():
    """The model's figures carry a deterministic pseudo-random error of 1σ = 0.8 (as the simulator's seed noise)."""
    hidden = {PHI: 95.0, RADIUS: 0.1}
    noise_sd = 0.8

    def noisy(p):
        clean = linear_model(p)
        key = hash((round(p[PHI], 9), round(p[RADIUS], 12), p["geometry.tau_deg"], p["operation.speed_rpm"]))
        rng = np.random.default_rng(abs(key) % 2**32)
        return {m: v + noise_sd * rng.standard_normal() for m, v in clean.items()}

    measurements = _measure(linear_model, hidden, 0.3)
    result = fitting.fit(measurements=measurements, factors=FACTORS, budget=4 * 30 + 4,
                         evaluator=FunctionEvaluator(noisy), seed=2)
    # The surfaces' scatter is the model's noise (sd 0.8; the estimate over ~30 trials within 25 %).
    assert np.median(result.surface.noise) == pytest.approx(noise_sd, rel=0.25)
    for f in FACTORS:
        assert abs(result.values[f.key] - hidden[f.key]) <= 2 * result.uncertainties[f.key]
        assert result.uncertainties[f.key] < 0.1 * f.width


def test_budget_too_small_names_the_smallest():
    with pytest.raises(ParameterError, match="smallest allowed budget is 38$"):
        fitting.trial_count(k=2, conditions=4, predictions=2, budget=37)
    assert fitting.trial_count(k=2, conditions=4, predictions=2, budget=38) == 8


def test_prediction_conditions_are_the_grid_not_measured():
    ms = [fitting.Measurement(70.0, 700.0, "a_deg", 1.0, 1.0), fitting.Measurement(80.0, 900.0, "a_deg", 1.0, 1.0)]
    assert fitting.prediction_conditions(ms) == [(70.0, 900.0), (80.0, 700.0)]
    assert (90.0, 700.0) in fitting.prediction_conditions(ms, taus=[90.0])


def test_measurements_csv_and_angle_json(tmp_path):
    angles = {"inner_edge_deg": -12.5, "outer_edge_deg": 14.0, "mirrored": {"overall_scattering_angle_deg": 28.0}}
    (tmp_path / "photo80.json").write_text(json.dumps(angles))  # as `spreader-mj angle photo.png --json` writes
    path = tmp_path / "m.csv"
    path.write_text(HEADER + "80,700,fan_particles.inner_edge_deg,@photo80.json,1.5\n"
                    "80,700,fan_particles.mirrored.overall_scattering_angle_deg,@photo80.json,2\n"
                    "80,700,throw_distance_m.p95,11.2,0.4\n")
    ms = fitting.read_measurements(path)
    assert [(m.metric, m.value, m.uncertainty) for m in ms] == [
        ("fan_particles.inner_edge_deg", -12.5, 1.5), ("fan_particles.mirrored.overall_scattering_angle_deg", 28.0, 2.0),
        ("throw_distance_m.p95", 11.2, 0.4)]


def test_measurement_read_from_the_angle_command_on_a_photograph(tmp_path, capsys):
    """A synthetic fan photograph (inner edge 10°, outer 40°) through `spreader-mj angle PHOTO --json`."""
    import cv2
    from spreader_mj.measure.image_analysis import synthetic_fan

    photo = tmp_path / "photos" / "tau80_rpm700.png"
    photo.parent.mkdir()
    cv2.imwrite(str(photo), synthetic_fan(inner_deg=10, outer_deg=40, disc="px", seed=3))
    capsys.readouterr()
    assert main(["angle", str(photo), "--json"]) == 0
    angles = json.loads(capsys.readouterr().out)
    (photo.parent / "tau80_rpm700.json").write_text(json.dumps(angles))
    path = tmp_path / "m.csv"
    path.write_text(HEADER + "80,700,fan_particles.inner_edge_deg,@photos/tau80_rpm700.json,1.5\n"
                    "80,700,fan_particles.outer_edge_deg,@photos/tau80_rpm700.json,1.5\n")
    inner, outer = fitting.read_measurements(path)
    assert (inner.value, outer.value) == (angles["inner_edge_deg"], angles["outer_edge_deg"])
    assert inner.value == pytest.approx(10, abs=1.5) and outer.value == pytest.approx(40, abs=1.5)


@pytest.mark.parametrize("text, message", [
    ("tau_deg,speed_rpm,metric,value\n80,700,exit_speed_mps.mean,20\n", "missing column(s) uncertainty"),
    (HEADER + "80,700,fan_particles.inner_edge,-3,1\n", "has no unit in its name"),
    (HEADER + "80,700,exit_speed_mps.mean,20,0\n", "uncertainty = 0 is out of range"),
    (HEADER + "80,700,exit_speed_mps.mean,fast,1\n", "value = 'fast' is not a finite number"),
    (HEADER + "80,700,exit_speed_mps.mean,20,1\n80,700,exit_speed_mps.mean,21,1\n", "measured twice"),
    (HEADER + "80,700,fan_particles.outer_edge_deg,@none.json,1\n", "not a readable JSON file"),
    (HEADER, "no measurements"),
])
def test_bad_measurements_are_refused(tmp_path, text, message):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(ParameterError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fitting.read_measurements(path)


TINY = ["--scene", "single", "--duration", "0.2", "--set", "camera.snapshot_after_s=0.15", "--jobs", "2",
        "--set", "feed.landings_file=",  # the release box, whose feed point these fits vary
        # a steady window that fits 0.2 s (the default one, 0.2 s to 0.25 s before the end, is empty)
        "--set", "measure.steady_start_s=0.02", "--set", "measure.steady_end_margin_s=0.05"]


@pytest.mark.parametrize("csv_text, extra, message", [
    ("tau_deg,speed_rpm,metric,value\n80,700,exit_speed_mps.mean,20\n", [], "missing column(s) uncertainty"),
    (HEADER + "80,700,exit_speed_mps.mean,20,0.5\n", ["--budget", "4"], "smallest allowed budget is 5"),
    (HEADER + "80,700,exit_speed_mps.mean,20,0.5\n", ["--vary", "feed.feed_radius_m=-0.1:0.1"],
     "feed.feed_radius_m = -0.1 is out of range; allowed: [0, inf)"),
    (HEADER + "80,700,exit_speed_mps.average_mps,20,0.5\n", [], "unknown metric"),
    (HEADER + "80,9000,exit_speed_mps.mean,20,0.5\n", [], "operation.speed_rpm = 9000 is out of range; allowed: (0, 5000]"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, csv_text, extra, message):
    measured = tmp_path / "m.csv"
    measured.write_text(csv_text)
    out = tmp_path / "fit"
    argv = ["fit", "--measured", str(measured), "--vary", "feed.feed_phi_deg=85:105", "--budget", "40", *TINY,
            "--out", str(out)]
    if "--vary" in extra:
        argv += extra
    else:
        argv[argv.index("--budget"):argv.index("--budget") + 2] = extra or ["--budget", "40"]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["m.csv"]


def test_tiny_simulator_fit_end_to_end_and_resumes(tmp_path, capsys):
    """One parameter, one measured condition, 0.2 s runs: the files, a prediction, and a rerun that simulates nothing."""
    measured = tmp_path / "m.csv"
    measured.write_text(HEADER + "80,700,exit_speed_mps.mean,19.5,0.5\n")
    out = tmp_path / "fit"
    argv = ["fit", "--measured", str(measured), "--vary", "feed.feed_phi_deg=85:105", "--budget", "6",
            "--rpm", "800", *TINY, "--out", str(out)]
    assert main(argv) == 0
    result = json.loads((out / "fit.json").read_text())
    assert result["trials"] == 4 and result["simulations"] == 6  # 4 trials + the fit and one prediction
    assert 85.0 <= result["parameters"][PHI]["value"] <= 105.0
    assert [(p["tau_deg"], p["speed_rpm"]) for p in result["predictions"]] == [(80.0, 800.0)]
    printed = capsys.readouterr().out
    made_800 = json.loads((out / "evaluations" / "runs" / "fit_tau80_rpm800" / "summary.json").read_text())
    assert f"predicted at τ 80° 800 rpm (not measured) exit_speed_mps.mean: {made_800['exit_speed_mps']['mean']:.4g}" \
        in printed
    runs = sorted(p.name for p in (out / "evaluations" / "runs").iterdir())
    assert runs == ["fit_tau80_rpm700", "fit_tau80_rpm800", "t0000_tau80_rpm700", "t0001_tau80_rpm700",
                    "t0002_tau80_rpm700", "t0003_tau80_rpm700"]
    with open(out / "fit.csv", newline="") as f:
        row = next(csv.DictReader(f))
    made = json.loads((out / "evaluations" / "runs" / "fit_tau80_rpm700" / "summary.json").read_text())
    assert float(row["simulated"]) == pytest.approx(made["exit_speed_mps"]["mean"], rel=1e-12)
    assert float(row["residual"]) == pytest.approx(made["exit_speed_mps"]["mean"] - 19.5, rel=1e-9)
    before = (out / "fit.json").read_text()
    capsys.readouterr()
    assert main(argv) == 0  # the same command again: the same trials, every run found complete
    counts = [line for line in capsys.readouterr().err.splitlines() if "already complete" in line]
    assert counts and all(", 0 to run" in line for line in counts)  # one line per batch of trials
    assert json.loads((out / "fit.json").read_text())["parameters"] == json.loads(before)["parameters"]


@pytest.mark.slow
def test_simulator_recovers_feed_point_from_its_own_measurements(tmp_path):
    """Measurements made by the simulator at hidden φ_f = 100°, r_f = 0.095 m (seed 7), fitted with seed 1.

    The seeds differ, so the "machine" and the model disagree by the simulator's own noise, as a real
    machine would; each value must lie within 2σ of its stated uncertainty (95 %), and the uncertainty
    must say something (1σ under a quarter of the range). The steady window, 0.2-0.45 s, spans the
    block bootstrap's fewest blocks for a standard error (the default one, 0.2-0.25 s, has none).
    About 2 minutes on 2 shared cores.
    """
    from spreader_mj.study.jobs import run_job

    hidden = {"feed_phi_deg": 100.0, "feed_radius_m": 0.095}
    rows = []
    for tau, rpm in [(70.0, 700.0), (85.0, 700.0), (70.0, 900.0), (85.0, 900.0)]:
        config = Config().replace(run={"duration_s": 0.5, "seed": 7}, camera={"snapshot_after_s": 0.4},
                                  geometry={"tau_deg": tau}, operation={"speed_rpm": rpm},
                                  feed={**hidden, "landings_file": ""},
                                  measure={"steady_end_margin_s": 0.05})
        s = run_job(config, tmp_path / f"machine_tau{tau:g}_rpm{rpm:g}")
        fan = s["fan_particles"]
        rows += [(tau, rpm, "fan_particles.inner_edge_deg", fan["inner_edge_deg"], fan["inner_edge_se_deg"]),
                 (tau, rpm, "fan_particles.outer_edge_deg", fan["outer_edge_deg"], fan["outer_edge_se_deg"]),
                 (tau, rpm, "exit_speed_mps.mean", s["exit_speed_mps"]["mean"], 0.3)]
    measured = tmp_path / "measured.csv"
    with open(measured, "w", newline="") as f:
        csv.writer(f).writerows([HEADER.strip().split(",")] + rows)
    out = tmp_path / "fit"
    assert main(["fit", "--measured", str(measured), "--vary", "feed.feed_phi_deg=80:120",
                 "--vary", "feed.feed_radius_m=0.05:0.12", "--budget", "68", "--duration", "0.5",
                 "--set", "camera.snapshot_after_s=0.4", "--set", "measure.steady_end_margin_s=0.05",
                 "--set", "feed.landings_file=", "--jobs", "2", "--out", str(out)]) == 0
    result = json.loads((out / "fit.json").read_text())
    for key, width in ((PHI, 40.0), (RADIUS, 0.07)):
        p = result["parameters"][key]
        assert abs(p["value"] - hidden[key.partition(".")[2]]) <= 2 * p["uncertainty"]
        assert p["uncertainty"] < 0.25 * width
    with open(out / "fit.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len([r for r in table if r["kind"] == "measured"]) == 12
    assert (out / "fit.png").is_file() and (out / "trials.csv").is_file()
