"""``spreader-mj sweep``: grid, files, resuming after a kill, failures, and the Dask executor.

Every sweep here is tiny (0.2 s simulated at 200 parcels/s) so the module runs in well under a minute.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from spreader_mj.cli import main
from spreader_mj.config.params import Config, ParameterError
from spreader_mj.study.rundir import is_complete
from spreader_mj.study.sweep import (RPM, TAU, Sweep, base_config, execute_run, expand_grid, stale_staging_dirs,
                               summary_metrics)

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--tau", "70,90", "--rpm", "700", "--repeats", "2", "--duration", "0.2", "--preset", "study",
        "--set", "feed.parcels_per_second=200", "--set", "measure.steady_start_s=0.05",
        "--set", "measure.steady_end_margin_s=0.05"]
RUNS = ["tau70_rpm700_r0", "tau70_rpm700_r1", "tau90_rpm700_r0", "tau90_rpm700_r1"]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _results(out: Path) -> list[dict]:
    """summary.csv without the wall-clock columns: what must not depend on how the sweep ran."""
    return [{k: v for k, v in r.items() if k not in ("wall_time_s", "worker_wall_s", "worker_cpu_s")
             and not k.startswith("timings_s.")}
            for r in _rows(out / "summary.csv")]


def _run_dirs(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "runs").iterdir())


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny sweep run once, uninterrupted, on the local executor."""
    out = tmp_path_factory.mktemp("reference") / "sweep"
    rc = main(["sweep", *TINY, "--jobs", "2", "--out", str(out)])
    return out, rc


def test_grid_names_and_seeds():
    runs = expand_grid({TAU: [65.0, 82.5], RPM: [500.0, 700.0]}, repeats=3, base_seed=10)
    assert len(runs) == 12 and len({r.name for r in runs}) == 12
    assert runs[0].name == "tau65_rpm500_r0" and runs[4].name == "tau65_rpm700_r1"
    assert runs[-1].name == "tau82.5_rpm700_r2"
    assert [r.seed for r in runs[:3]] == [10, 11, 12]  # distinct per repeat, common to every point
    assert runs[5].overrides() == {"geometry": {"tau_deg": 65.0}, "operation": {"speed_rpm": 700.0},
                                   "run": {"seed": 12}}
    with pytest.raises(ParameterError):
        expand_grid({TAU: [80.0]}, repeats=0, base_seed=1)


def test_presets_and_precedence(tmp_path):
    study = base_config("study", None, {})
    assert (study.run.scene, study.flight.drag, study.camera.snapshot_after_s) == ("single", False, 1.0)
    default = base_config("default", None, {})
    assert (default.run.scene, default.flight.drag) == ("dual", True)
    # The study set its feed point (the release box); the default feeds as the full machine does.
    assert study.feed.landings_file == "" and default.feed.landings_file == "configs/full_feed_landings.npz"
    # Explicit settings beat the preset: a config file, then --set / flags.
    toml = tmp_path / "c.toml"
    toml.write_text("[flight]\ndrag = true\n[run]\nscene = \"dual\"\n")
    c = base_config("study", toml, {"run": {"scene": "full"}})
    assert (c.run.scene, c.flight.drag, c.camera.snapshot_after_s) == ("full", True, 1.0)
    # Every run's configuration is the base plus its grid point and seed.
    sweep = Sweep.plan(tmp_path / "s", study, {TAU: [65.0, 90.0]}, repeats=2, preset="study")
    assert sweep.axes == {TAU: [65.0, 90.0], RPM: [700.0]}
    cfg = sweep.configs["tau90_rpm700_r1"]
    assert cfg == Config().replace(geometry={"tau_deg": 90.0}, run={"scene": "single", "seed": 2},
                                   flight={"drag": False}, feed={"landings_file": ""})


@pytest.mark.parametrize("argv", [
    ["--tau", "200"], ["--tau", "90:65:5"], ["--repeats", "0"], ["--jobs", "0"],
    ["--set", "flight.drag=maybe"], ["--vary", "run.seed=1,2"], ["--vary", "geometry.nope=1,2"],
    ["--executor", "dask"], ["--set", "run.scene=particle"],
])
def test_bad_parameters_exit_2(tmp_path, argv):
    assert main(["sweep", "--out", str(tmp_path / "s"), "--duration", "0.05", *argv]) == 2
    assert not (tmp_path / "s" / "runs").exists()


def test_tiny_sweep_writes_every_file(reference):
    out, rc = reference
    assert rc == 0
    assert _run_dirs(out) == RUNS and all(is_complete(out / "runs" / r) for r in RUNS)
    rows = _rows(out / "summary.csv")
    assert [r["run"] for r in rows] == RUNS
    assert {r["status"] for r in rows} == {"ok"}
    assert [(r["tau_deg"], r["speed_rpm"], r["repeat"], r["seed"]) for r in rows] == [
        ("70.0", "700.0", "0", "1"), ("70.0", "700.0", "1", "2"), ("90.0", "700.0", "0", "1"),
        ("90.0", "700.0", "1", "2")]
    for name, row in zip(RUNS, rows):  # the CSV carries the run's own summary.json figures
        summary = json.loads((out / "runs" / name / "summary.json").read_text())
        flat = summary_metrics(summary)
        assert float(row["exit_speed_mps.mean"]) == flat["exit_speed_mps.mean"]
        assert float(row["mass_balance_kg.fed"]) == flat["mass_balance_kg.fed"]
        assert float(row["wall_time_s"]) == summary["wall_time_s"]
        assert float(row["worker_wall_s"]) >= summary["wall_time_s"] and float(row["worker_cpu_s"]) > 0
        assert "fan_particles.mirrored.study_2x_outer_edge_deg" in row or \
            summary["fan_particles"].get("mirrored") is None
    # Repeats differ (distinct seeds); the curves average them.
    assert rows[0]["exit_speed_mps.mean"] != rows[1]["exit_speed_mps.mean"]
    curves = _rows(out / "curves.csv")
    assert [(c["tau_deg"], c["speed_rpm"], c["runs"], c["ok"]) for c in curves] == [
        ("70.0", "700.0", "2", "2"), ("90.0", "700.0", "2", "2")]
    v = [float(r["exit_speed_mps.mean"]) for r in rows[:2]]
    assert float(curves[0]["exit_speed_mps.mean.mean"]) == pytest.approx(sum(v) / 2)
    assert float(curves[0]["exit_speed_mps.mean.std"]) == pytest.approx(abs(v[0] - v[1]) / 2 ** 0.5)
    assert curves[0]["exit_speed_mps.mean.n"] == "2"
    assert "exit_speed_mps.mean.numerical_error" in curves[0]
    # The error bar of the mean: the larger of the repeats' spread and the runs' own SE, over sqrt(n).
    se = [float(r["exit_speed_mps.mean_se"]) for r in rows[:2]]
    assert float(curves[0]["exit_speed_mps.mean.se"]) == pytest.approx(((se[0] ** 2 + se[1] ** 2) / 2) ** 0.5)
    std, run_se = float(curves[0]["exit_speed_mps.mean.std"]), float(curves[0]["exit_speed_mps.mean.se"])
    numerical = curves[0]["exit_speed_mps.mean.numerical_error"]
    bar = max(std, run_se) / 2 ** 0.5
    bar = (bar ** 2 + float(numerical) ** 2) ** 0.5 if numerical else bar
    assert float(curves[0]["exit_speed_mps.mean.error_bar"]) == pytest.approx(bar)
    assert curves[0]["exit_speed_mps.mean.error_bar_source"].split("+")[0] == ("repeats" if std > run_se else "run_se")
    assert "exit_speed_mps.mean_se.mean" not in curves[0]  # SEs feed the error bars, not curves of their own
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["preset"] == "study" and meta["repeats"] == 2 and meta["runs"] == RUNS
    assert meta["axes"] == {TAU: [70.0, 90.0], RPM: [700.0]}
    assert meta["config"]["flight"]["drag"] is False and meta["counts"] == {"ok": 4, "failed": 0, "interrupted": 0, "pending": 0}
    assert json.loads((out / "failures.json").read_text()) == []
    for png in ("single_disc_angles", "two_disc_angles", "throw_distance", "exit_speed", "working_width", "spread_cv"):
        assert (out / "plots" / f"{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rerun_of_a_finished_sweep_runs_nothing(reference, capsys):
    out, _ = reference
    before = {r: (out / "runs" / r / "summary.json").stat().st_mtime_ns for r in RUNS}
    assert main(["sweep", *TINY, "--out", str(out), "--no-plots"]) == 0
    assert "4 already complete (skipped), 0 to run" in capsys.readouterr().err
    assert before == {r: (out / "runs" / r / "summary.json").stat().st_mtime_ns for r in RUNS}
    # Other parameters in the same directory would mix results: refused.
    assert main(["sweep", *TINY, "--out", str(out), "--no-plots", "--set", "contact.steel_friction=0.2"]) == 2


def test_killed_sweep_resumes_to_the_same_results(reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "spreader_mj.cli", "sweep", *TINY, "--jobs", "1", "--no-plots", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not any(is_complete(out / "runs" / r) for r in RUNS):
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    done = [r for r in RUNS if is_complete(out / "runs" / r)]
    assert 1 <= len(done) < len(RUNS)
    # Nothing left behind looks complete without being so: only whole runs or hidden staging dirs.
    for p in (out / "runs").iterdir():
        assert p.name.startswith(".") or p.name.endswith(".failed") or is_complete(p), p
    stamps = {r: (out / "runs" / r / "summary.json").stat().st_mtime_ns for r in done}

    assert main(["sweep", *TINY, "--jobs", "2", "--no-plots", "--out", str(out)]) == 0
    assert _run_dirs(out) == RUNS  # no duplicate, no stale staging directory
    assert all(not stale_staging_dirs(out / "runs", r) for r in RUNS)
    assert stamps == {r: (out / "runs" / r / "summary.json").stat().st_mtime_ns for r in done}  # not redone
    assert _results(out) == _results(ref)


def test_failed_run_is_reported_and_the_rest_go_on(tmp_path):
    out = tmp_path / "fail"
    # A guard that any contact trips (a physical failure), next to the default that passes.
    rc = main(["sweep", "--preset", "study", "--tau", "80", "--duration", "0.2", "--set",
               "feed.parcels_per_second=200", "--set", "measure.steady_start_s=0.05", "--set",
               "measure.steady_end_margin_s=0.05", "--vary", "solver.max_penetration_ratio=0.001,0.9",
               "--no-plots", "--out", str(out)])
    assert rc == 1
    bad, good = "tau80_rpm700_max_penetration_ratio0.001_r0", "tau80_rpm700_max_penetration_ratio0.9_r0"
    rows = {r["run"]: r for r in _rows(out / "summary.csv")}
    assert rows[bad]["status"] == "failed" and rows[bad]["reason"] == "guard:penetration"
    assert "penetration" in rows[bad]["message"] and rows[bad]["solver.max_penetration_ratio"] == "0.001"
    assert rows[good]["status"] == "ok" and rows[good]["exit_speed_mps.mean"]
    failures = json.loads((out / "failures.json").read_text())
    assert [f["run"] for f in failures] == [bad] and failures[0]["guard"] == "penetration"
    assert is_complete(out / "runs" / good) and not (out / "runs" / bad).exists()
    assert (out / "runs" / f"{bad}.failed" / "error.json").is_file()
    curves = {c["solver.max_penetration_ratio"]: c for c in _rows(out / "curves.csv")}
    assert (curves["0.001"]["ok"], curves["0.001"]["failed"], curves["0.9"]["ok"]) == ("0", "1", "1")


def test_any_worker_exception_is_a_failed_run(tmp_path):
    record = execute_run({"name": "x", "out": str(tmp_path / "x"), "config": {"geometry": {"tau_deg": 500}}})
    assert record["status"] == "failed" and record["reason"] == "exception:ParameterError"
    assert "tau_deg" in record["message"] and "Traceback" in record["traceback"]


def test_dask_executor_gives_the_same_results(reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    ref, _ = reference
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        rc = main(["sweep", *TINY, "--executor", "dask", "--scheduler", cluster.scheduler_address,
                   "--no-plots", "--out", str(out)])
    assert rc == 0
    assert _run_dirs(out) == RUNS
    assert _results(out) == _results(ref)


def test_error_bar_is_the_larger_spread_of_the_mean():
    from spreader_mj.study.sweep import error_bar
    assert error_bar(std=0.4, se=0.2, n=4, numerical=None) == (pytest.approx(0.2), "repeats")
    assert error_bar(std=0.1, se=0.3, n=1, numerical=None) == (pytest.approx(0.3), "run_se")
    assert error_bar(std=None, se=0.3, n=1, numerical=0.4) == (pytest.approx(0.5), "run_se+numerical")
    assert error_bar(std=None, se=None, n=1, numerical=None) == (None, "")


def test_throwing_distance_is_effective_only_where_converged():
    from spreader_mj.study.sweep import converged
    assert converged({"throw_distance_m.unconverged_parcels.mean": 0})
    assert not converged({"throw_distance_m.unconverged_parcels.mean": 0.5})
    assert not converged({})  # no parcels counted: nothing converged


def test_numerical_error_lookup():
    from spreader_mj.study.sweep import _lookup_error, numerical_errors
    errors = numerical_errors({"throw_distance_m": {"p95": 0.3}, "exit_speed_mps_mean": 0.05,
                               "fan_particles.inner_edge_deg": {"abs": 1.5, "rel": 0.1}, "note": "text"})
    assert _lookup_error(errors, "throw_distance_m.p95") == 0.3
    assert _lookup_error(errors, "exit_speed_mps.mean") == 0.05
    assert _lookup_error(errors, "fan_particles.inner_edge_deg") == 1.5
    assert _lookup_error(errors, "throw_distance_m.p50") is None
    assert numerical_errors(None) == {} and numerical_errors({"note": "not studied"}) == {}
    # The shape `spreader-mj accuracy` writes: tables like summary.json's, plus bookkeeping.
    accuracy = numerical_errors({"friction_timeconst_steps": 3.5, "exit_speed_mps": {"mean": 0.2, "p5": 0.4},
                                 "jet_resolution_1sigma": {"exit_speed_mps.mean": 0.1}, "jet_stopped": None})
    assert _lookup_error(accuracy, "exit_speed_mps.mean") == 0.2


def _crash_or_succeed(task):
    """A worker function for the pool test: the task named 'crash' kills its worker process."""
    if task["name"] == "crash":
        os._exit(3)
    time.sleep(0.2)
    return {"name": task["name"], "status": "ok", "reason": "", "message": ""}


def test_a_dead_worker_fails_only_its_own_run():
    from spreader_mj.study.sweep import run_local
    records = []
    run_local([{"name": n} for n in ("a", "crash", "b", "c")], records.append, jobs=2, fn=_crash_or_succeed)
    status = {r["name"]: (r["status"], r["reason"]) for r in records}
    assert len(records) == 4
    assert status == {"a": ("ok", ""), "b": ("ok", ""), "c": ("ok", ""), "crash": ("failed", "worker-died")}


def test_a_sweep_fed_from_a_landing_set_reruns_nothing_and_refuses_another_set(tmp_path, capsys):
    # Each run directory keeps its own copy of the landing set (landings.npz) and its
    # config.toml names that copy: the same set is recognised by its bytes, not its path.
    from spreader_mj.config.shipped import SHIPPED_DIR
    args = ["sweep", "--preset", "full-feed", "--tau", "80", "--rpm", "700", "--repeats", "1",
            "--duration", "0.05", "--no-plots", "--out", str(tmp_path / "sweep")]
    assert main(args) == 0
    assert main(args) == 0
    assert "1 already complete (skipped), 0 to run" in capsys.readouterr().err
    other = tmp_path / "other.npz"  # the same states, one arrival fewer: another set
    with np.load(SHIPPED_DIR / "full_feed_landings.npz") as z:
        np.savez(other, **{k: z[k][:-1] if z[k].ndim and len(z[k]) == len(z["disc"]) else z[k] for k in z.files})
    assert main([*args, "--set", f"feed.landings_file={other}"]) == 2
    assert "made with other parameters (feed.landings_file: 'sha256:" in capsys.readouterr().err
