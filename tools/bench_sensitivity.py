#!/usr/bin/env python
"""Benchmark ``spreader-mj sensitivity`` (the default study of docs/sensitivity.md) and ``spreader-mj fit``.

1. The documented default Morris study over the SPEC's assumptions (:data:`DEFAULT_VARY`,
   :data:`DEFAULT_METRICS`), run as the command line runs it in a fresh directory; prints its wall
   time, the CPU time of its simulations and its result table (Markdown, for docs/sensitivity.md).
2. A 2-parameter fit (feed φ_f, r_f) on 4 measured points: the "machine" is the simulator itself at
   hidden values (φ_f = 100°, r_f = 0.095 m) with another seed; prints the time of the measurement
   runs and of ``spreader-mj fit``, and the fitted values against the hidden ones.

    python tools/bench_sensitivity.py                                 # as measured for the docs
    python tools/bench_sensitivity.py --budget 18 --duration 0.6 --skip-fit
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DEFAULT_VARY = ["feed.feed_phi_deg=80:110", "feed.feed_radius_m=0.06:0.10", "feed.feed_spread_m=0.02:0.05",
                "geometry.blade_height_m=0.04:0.08", "contact.steel_friction=0.11:0.70",
                "contact.steel_restitution=0.3:0.8", "contact.particle_restitution=0.3:0.8",
                "geometry.disc_height_m=0.8:1.2"]
"""The SPEC's assumptions and their ranges (docs/sensitivity.md says why each)."""
DEFAULT_METRICS = ["fan_particles.inner_edge_deg", "fan_particles.outer_edge_deg", "exit_speed_mps.mean",
                   "throw_distance_m.p95"]
HIDDEN = {"feed.feed_phi_deg": 100.0, "feed.feed_radius_m": 0.095}
BOX = ["--set", "feed.landings_file="]
"""The release box: the study varies, and the fit recovers, its feed point (the default landing set fixes it)."""
FIT_CONDITIONS = [(70.0, 700.0), (85.0, 700.0), (70.0, 900.0), (85.0, 900.0)]


def _run(cmd: list[str]) -> float:
    print("running:", " ".join(cmd[3:]), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    rc = subprocess.call(cmd, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if rc not in (0, 1):
        raise SystemExit(f"command failed with exit code {rc}")
    return wall


def _run_time(evaluations: Path) -> float:
    """Sum of the runs' own wall times (summary.json ``wall_time_s``): summary.csv's worker columns are
    filled only for the runs of its last sweep call, and the fit makes one call per trial."""
    return sum(json.loads(p.read_text())["wall_time_s"] for p in (evaluations / "runs").glob("*/summary.json"))


def study(out: Path, *, budget: int, duration: float, jobs: int) -> dict:
    cmd = [sys.executable, "-m", "spreader_mj.cli", "sensitivity", "--method", "morris", "--budget", str(budget),
           "--duration", str(duration), "--scene", "single", "--jobs", str(jobs), "--out", str(out), *BOX]
    for v in DEFAULT_VARY:
        cmd += ["--vary", v]
    for m in DEFAULT_METRICS:
        cmd += ["--metric", m]
    wall = _run(cmd)
    with open(out / "sensitivity.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {"wall_s": wall, "run_s": _run_time(out / "evaluations"), "rows": rows,
            "info": json.loads((out / "sensitivity.json").read_text())}


FIT_END_MARGIN_S = 0.05
"""measure.steady_end_margin_s of the fit's short runs: their window 0.2 s .. end - 0.05 s spans
the block bootstrap's blocks that the fan SEs, the measured uncertainties, need (the default
margin leaves a 0.5 s run one block, and no SE)."""


def fit(out: Path, *, budget: int, duration: float, snapshot: float, jobs: int) -> dict:
    from spreader_mj.config.params import Config
    from spreader_mj.study.jobs import run_job

    t0 = time.perf_counter()
    rows = []
    feed = {**{k.partition(".")[2]: v for k, v in HIDDEN.items()}, "landings_file": ""}
    for tau, rpm in FIT_CONDITIONS:
        config = Config().replace(run={"duration_s": duration, "seed": 7}, camera={"snapshot_after_s": snapshot},
                                  geometry={"tau_deg": tau}, operation={"speed_rpm": rpm}, feed=feed,
                                  measure={"steady_end_margin_s": FIT_END_MARGIN_S})
        s = run_job(config, out / "machine" / f"tau{tau:g}_rpm{rpm:g}")
        fan = s["fan_particles"]
        rows += [(tau, rpm, "fan_particles.inner_edge_deg", fan["inner_edge_deg"], fan["inner_edge_se_deg"]),
                 (tau, rpm, "fan_particles.outer_edge_deg", fan["outer_edge_deg"], fan["outer_edge_se_deg"]),
                 (tau, rpm, "exit_speed_mps.mean", s["exit_speed_mps"]["mean"], 0.3)]
    measure_s = time.perf_counter() - t0
    measured = out / "measured.csv"
    with open(measured, "w", newline="") as f:
        csv.writer(f).writerows([["tau_deg", "speed_rpm", "metric", "value", "uncertainty"], *rows])
    cmd = [sys.executable, "-m", "spreader_mj.cli", "fit", "--measured", str(measured), "--budget", str(budget),
           "--vary", "feed.feed_phi_deg=80:120", "--vary", "feed.feed_radius_m=0.05:0.12", *BOX,
           "--duration", str(duration), "--set", f"camera.snapshot_after_s={snapshot}",
           "--set", f"measure.steady_end_margin_s={FIT_END_MARGIN_S}", "--jobs", str(jobs),
           "--out", str(out / "fit")]
    wall = _run(cmd)
    result = json.loads((out / "fit" / "fit.json").read_text())
    return {"measure_s": measure_s, "wall_s": wall, "run_s": _run_time(out / "fit" / "evaluations"),
            "result": result}


def _table(rows: list[dict]) -> str:
    params = list(dict.fromkeys(r["parameter"] for r in rows))
    metrics = list(dict.fromkeys(r["metric"] for r in rows))
    by = {(r["metric"], r["parameter"]): r for r in rows}
    lines = ["| parameter (range) | " + " | ".join(metrics) + " |", "|---|" + "---|" * len(metrics)]
    for p in params:
        first = by[(metrics[0], p)]
        cells = []
        for m in metrics:
            r = by[(m, p)]
            cells.append(f"{float(r['mu_star']):.3g} ± {float(r['mu_star_ci95']):.2g} (σ {float(r['sigma']):.2g})"
                         if r["mu_star"] else "—")
        lines.append(f"| `{p}` ({float(first['lo']):g}–{float(first['hi']):g}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budget", type=int, default=72, help="simulations of the study (default 72: 8 trajectories)")
    p.add_argument("--duration", type=float, default=1.5, help="simulated s per study run (default 1.5)")
    p.add_argument("--fit-budget", type=int, default=68, help="simulations of the fit (default 68: 16 trials)")
    p.add_argument("--fit-duration", type=float, default=0.5, help="simulated s per fit run (default 0.5)")
    p.add_argument("--fit-snapshot", type=float, default=0.4, help="camera.snapshot_after_s of the fit's runs")
    p.add_argument("--jobs", type=int, default=os.cpu_count())
    p.add_argument("--skip-study", action="store_true")
    p.add_argument("--skip-fit", action="store_true")
    p.add_argument("--out", help="keep the studies here (default: a temporary directory, deleted)")
    args = p.parse_args(argv)

    tmp = None if args.out else tempfile.mkdtemp(prefix="bench_sensitivity_")
    out = Path(args.out or tmp)
    try:
        if not args.skip_study:
            s = study(out / "study", budget=args.budget, duration=args.duration, jobs=args.jobs)
            print(f"default sensitivity study: {s['info']['evaluations']} simulations of {args.duration:g} s "
                  f"(budget {args.budget}, {len(DEFAULT_VARY)} parameters, Morris) on {args.jobs} worker(s): "
                  f"{s['wall_s']:.0f} s wall, the runs' own wall times sum to {s['run_s']:.0f} s; failed runs: "
                  f"{s['info']['failed_runs'] or 'none'}")
            print(_table(s["rows"]))
        if not args.skip_fit:
            f = fit(out / "fitting", budget=args.fit_budget, duration=args.fit_duration, snapshot=args.fit_snapshot,
                    jobs=args.jobs)
            r = f["result"]
            print(f"2-parameter fit on {len(FIT_CONDITIONS)} measured points ({r['simulations']} simulations of "
                  f"{args.fit_duration:g} s, {r['trials']} trials): {f['wall_s']:.0f} s wall, the runs' own wall "
                  f"times sum to {f['run_s']:.0f} s (the 4 'measured' runs: {f['measure_s']:.0f} s more)")
            for key, hidden in HIDDEN.items():
                q = r["parameters"][key]
                print(f"  {key}: fitted {q['value']:.4g} ± {q['uncertainty']:.2g}, hidden {hidden:g} "
                      f"({abs(q['value'] - hidden) / q['uncertainty']:.1f}σ)")
            print(f"  χ² = {r['chi2']:.3g} for {r['dof']} dof")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
