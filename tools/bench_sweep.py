#!/usr/bin/env python
"""Benchmark a sweep grid over τ = 65…90 × 500/700/900 rpm: the study's (``--preset study``) or the two-disc one.

Runs the sweep as the command line does (a fresh directory, the local process
pool, plots included) and prints the total wall time, the per-run time and, if
the run was shrunk with ``--duration`` or ``--repeats``, a linear extrapolation
to the whole grid (6 τ × 3 speeds × 3 repeats × 2.0 s). The project's goals:
the whole study grid, and the whole two-disc grid (``--dual``: ``sweep --scene
dual`` with the default preset, drag on, both discs simulated), each in under
10 minutes on a 2-core machine.

    python tools/bench_sweep.py                      # the whole study
    python tools/bench_sweep.py --duration 0.5 --repeats 1
    python tools/bench_sweep.py --dual --duration 0.5 --repeats 1
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STUDY_DURATION_S, STUDY_REPEATS, STUDY_POINTS = 2.0, 3, 18
GOAL_S = 600.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=STUDY_DURATION_S, help="simulated s per run (study: 2.0)")
    p.add_argument("--repeats", type=int, default=STUDY_REPEATS, help="repeats per point (study: 3)")
    p.add_argument("--tau", default="65:90:5")
    p.add_argument("--rpm", default="500,700,900")
    p.add_argument("--jobs", type=int, default=os.cpu_count())
    p.add_argument("--dual", action="store_true",
                   help="the two-disc grid: --preset default --scene dual (else --preset study)")
    p.add_argument("--set", action="append", default=[], help="extra --set for the sweep")
    p.add_argument("--out", help="keep the sweep here (default: a temporary directory, deleted)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)

    tmp = None
    if args.out:
        out = Path(args.out)
        if out.exists():
            p.error(f"--out {out} exists; the benchmark needs a fresh sweep")
    else:
        tmp = tempfile.mkdtemp(prefix="bench_sweep_")
        out = Path(tmp) / "sweep"
    grid = ["--preset", "default", "--scene", "dual"] if args.dual else ["--preset", "study"]
    cmd = [sys.executable, "-m", "spreader_mj.cli", "sweep", *grid, "--tau", args.tau,
           "--rpm", args.rpm, "--repeats", str(args.repeats), "--duration", str(args.duration),
           "--jobs", str(args.jobs), "--out", str(out)]
    for s in args.set:
        cmd += ["--set", s]
    print("running:", " ".join(cmd[1:]), file=sys.stderr)
    t0 = time.perf_counter()
    # with --json, stdout is the figures alone: the sweep's own report goes to stderr
    rc = subprocess.call(cmd, cwd=ROOT, stdout=sys.stderr if args.json else None)
    total = time.perf_counter() - t0
    if not (out / "summary.csv").is_file():
        print(f"the sweep wrote no summary.csv (exit code {rc}); nothing to report", file=sys.stderr)
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
        return rc or 1
    try:
        rows = list(csv.DictReader(open(out / "summary.csv", newline="")))
        meta = json.loads((out / "sweep.json").read_text())
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    # The worker's own clock around each run (failed runs included; they stop early).
    walls = [float(r["worker_wall_s"]) for r in rows if r.get("worker_wall_s")]
    ok_walls = [float(r["worker_wall_s"]) for r in rows if r.get("worker_wall_s") and r["status"] == "ok"]
    ok = sum(r["status"] == "ok" for r in rows)
    failed = [r for r in rows if r["status"] == "failed"]
    runs = len(rows)
    # Parcels the guards removed (summary.csv removals.*), per run that had any
    removed = {r["run"]: {"count": int(float(r["removals.count"])),
                          "fraction_of_fed_mass": float(r["removals.fraction_of_fed_mass"] or 0.0),
                          **{k.rpartition(".")[2]: int(float(v)) for k, v in r.items()
                             if k.startswith("removals.by_reason.") and v and float(v)}}
               for r in rows if r.get("removals.count") and float(r["removals.count"])}
    # Runs whose default pool ran dry and was regrown (restarted): the time the restarts took
    regrew = {r["run"]: float(r["timings_s.pool_regrowth_s"]) for r in rows
              if r.get("timings_s.pool_regrowth_s") and float(r["timings_s.pool_regrowth_s"]) > 0}
    busy = sum(walls)
    cpus = [float(r["worker_cpu_s"]) for r in rows if r.get("worker_cpu_s")]
    ok_cpus = [float(r["worker_cpu_s"]) for r in rows if r.get("worker_cpu_s") and r["status"] == "ok"]
    figures = {
        "machine": {"cpus": os.cpu_count(), "jobs": args.jobs, "load_avg_1min_after": os.getloadavg()[0]},
        "sweep": {"grid": "dual" if args.dual else "study",
                  "tau": args.tau, "rpm": args.rpm, "repeats": args.repeats, "duration_s": args.duration,
                  "runs": runs, "ok": ok, "failed": len(failed), "exit_code": rc,
                  "failure_reasons": sorted({r["reason"] for r in failed}),
                  "runs_with_removals": removed,
                  "max_removed_fraction": max((v["fraction_of_fed_mass"] for v in removed.values()), default=0.0),
                  "runs_with_pool_regrown_s": regrew},
        "total_wall_s": total,
        "sweep_wall_s": meta.get("wall_time_s"),
        "per_run_wall_s": {"mean": statistics.fmean(walls) if walls else None,
                           "median": statistics.median(walls) if walls else None,
                           "max": max(walls) if walls else None},
        "per_ok_run_wall_s": statistics.fmean(ok_walls) if ok_walls else None,
        "per_run_cpu_s": statistics.fmean(cpus) if cpus else None,
        "per_ok_run_cpu_s": statistics.fmean(ok_cpus) if ok_cpus else None,
        "cpu_bound_sweep_s": sum(cpus) / min(args.jobs, runs) if cpus else None,
        "sim_s_per_wall_s_per_worker": (args.duration * len(ok_walls) / sum(ok_walls)) if ok_walls else None,
        "parallel_efficiency": busy / (total * min(args.jobs, runs)) if total and runs else None,
    }
    # Linear extrapolation to the whole study: the fixed cost (start-up, plots) stays,
    # the busy time scales with simulated seconds and with the number of runs.
    scale = (STUDY_DURATION_S / args.duration) * (STUDY_POINTS * STUDY_REPEATS) / max(runs, 1)
    fixed = max(total - (meta.get("wall_time_s") or total), 0.0)
    if abs(scale - 1.0) > 1e-9:
        figures["extrapolated_study_wall_s"] = fixed + (total - fixed) * scale
        figures["extrapolation"] = (f"linear in simulated time and run count from {runs} runs of "
                                    f"{args.duration:g} s to 54 runs of 2.0 s (x{scale:.2f} on the sweep's own time)")
    if ok_walls and figures["parallel_efficiency"]:
        # Failed runs stop early and cost less; this is the time had every run gone to the end.
        per = statistics.fmean(ok_walls) * STUDY_DURATION_S / args.duration
        figures["study_wall_s_if_all_complete"] = fixed + per * STUDY_POINTS * STUDY_REPEATS / (
            min(args.jobs, STUDY_POINTS * STUDY_REPEATS) * figures["parallel_efficiency"])
    if ok_cpus:
        # What an otherwise idle machine would take: the workers' CPU time, spread over the cores.
        per = statistics.fmean(ok_cpus) * STUDY_DURATION_S / args.duration
        figures["study_wall_s_idle_machine_estimate"] = fixed + per * STUDY_POINTS * STUDY_REPEATS / min(
            args.jobs, os.cpu_count() or 1)
    study = figures.get("extrapolated_study_wall_s", total)
    if failed and "study_wall_s_if_all_complete" in figures:
        study = figures["study_wall_s_if_all_complete"]  # failed runs stopped early: they flatter the total
    figures["goal"] = {"limit_s": GOAL_S, "study_wall_s": study, "met": study < GOAL_S and not failed,
                       "note": "" if not failed else f"{len(failed)} of {runs} runs failed; "
                               "judged on the time had every run gone to the end"}
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    pr = figures["per_run_wall_s"]
    print(f"{'two-disc' if args.dual else 'study'} sweep on {os.cpu_count()} CPUs, {args.jobs} workers: {runs} runs "
          f"({ok} ok, {len(failed)} failed{': ' + ', '.join(figures['sweep']['failure_reasons']) if failed else ''}) "
          f"of {args.duration:g} s simulated")
    print(f"  removals: {len(removed)} of {ok} ok runs removed parcels; most removed "
          f"{100 * figures['sweep']['max_removed_fraction']:.3f} % of the fed mass"
          + "".join(f"\n    {name}: {v['count']} ({', '.join(f'{k} {n}' for k, n in v.items() if k not in ('count', 'fraction_of_fed_mass'))}; "
                    f"{100 * v['fraction_of_fed_mass']:.3f} %)" for name, v in removed.items()))
    print(f"  pool regrown (run restarted) in {len(regrew)} of {runs} runs"
          + (f": {', '.join(f'{name} {t:.1f} s' for name, t in regrew.items())} spent on restarts" if regrew else ""))
    print(f"  total wall {total:.1f} s (sweep itself {figures['sweep_wall_s'] or float('nan'):.1f} s); per run "
          f"mean {pr['mean'] or float('nan'):.2f} s, median {pr['median'] or float('nan'):.2f} s, max {pr['max'] or float('nan'):.2f} s")
    if figures["sim_s_per_wall_s_per_worker"]:
        print(f"  {figures['sim_s_per_wall_s_per_worker']:.3f} simulated s per wall s per worker; "
              f"parallel efficiency {figures['parallel_efficiency']:.0%}")
    if "extrapolated_study_wall_s" in figures:
        print(f"  whole grid (54 runs x 2.0 s) extrapolated: {figures['extrapolated_study_wall_s']:.0f} s "
              f"({figures['extrapolation']})")
    if figures["per_run_cpu_s"]:
        print(f"  worker CPU per run: mean {figures['per_run_cpu_s']:.2f} s (ok runs {figures['per_ok_run_cpu_s'] or float('nan'):.2f} s); "
              f"CPU-bound sweep time {figures['cpu_bound_sweep_s']:.1f} s on {min(args.jobs, runs)} workers")
    if "study_wall_s_if_all_complete" in figures:
        print(f"  whole grid had every run gone to the end (mean ok run {figures['per_ok_run_wall_s']:.2f} s, "
              f"scaled to 2.0 s): {figures['study_wall_s_if_all_complete']:.0f} s")
    if "study_wall_s_idle_machine_estimate" in figures:
        print(f"  whole grid on an otherwise idle machine (workers' CPU time of ok runs, scaled, over "
              f"{min(args.jobs, os.cpu_count() or 1)} cores): {figures['study_wall_s_idle_machine_estimate']:.0f} s")
    print(f"  load average (1 min) after the sweep: {figures['machine']['load_avg_1min_after']:.2f} "
          f"on {os.cpu_count()} CPUs (other work on the machine slows the figures)")
    verdict = "met" if figures["goal"]["met"] else "NOT met"
    note = f"; {figures['goal']['note']}" if figures["goal"]["note"] else ""
    print(f"  goal: the whole grid < {GOAL_S:.0f} s: {verdict} ({study:.0f} s{note})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
