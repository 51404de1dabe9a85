"""Wall time and peak memory of a ``full`` run with its fill computed against the same run with the fill from the cache.

    PYTHONPATH=. python tools/bench_fill_cache.py [--fill 2.0] [--open 2.0] [--end 3.0] [--set S.F=V ...] [--out DIR]

Runs the same ``full`` configuration twice through :func:`spreader_mj.study.jobs.run_job`,
each in a fresh process (so that each peak RSS is its own), with a fresh, empty
cache directory (``SPREADER_MJ_CACHE``, so the user's cache is untouched): the
first computes and stores the fill, the second continues from the stored entry.
Prints for each the wall and CPU time (the process's own, which the
neighbours' load does not inflate as it does the wall), its fill and throw phases (loop wall, hopper and
unit MuJoCo wall, hopper steps: where the time goes) and the peak RSS, and whether
the two runs' ``events.npz`` are identical. The defaults are the study's fill
(0–2 s) with 1 s of the throw; the study throws to 6.5 s (``--end 6.5``);
``--set`` changes any other parameter (the coarse hopper of docs/full_machine.md:
``--set hopper.parcel_diameter_m=0.025 --set hopper.timestep_s=1e-3``). The
figures depend on the machine and its load (``os.getloadavg`` is printed).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from spreader_mj.cli.common import config_from_args
from spreader_mj.config.params import Config
from spreader_mj.sim.fill_cache import ENV_VAR
from spreader_mj.study.jobs import run_job


def _timed_run(config: Config, out: Path, cache: Path) -> dict:
    """One run in this (fresh) process: wall time (s), the summary's ``fill``, the cost phases, peak RSS (MiB)."""
    os.environ[ENV_VAR] = str(cache)
    w0, c0 = time.perf_counter(), time.process_time()
    summary = run_job(config, out)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    measured = json.loads((out / "feed_measured.json").read_text())
    # Linux reports ru_maxrss in KiB
    return {"wall_s": wall, "cpu_s": cpu, "fill": summary["fill"], "phases": measured["cost"]["phases"],
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _in_fresh_process(config: Config, out: Path, cache: Path) -> dict:
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_timed_run, config, out, cache).result()


def _same_events(a: Path, b: Path) -> bool:
    with np.load(a / "events.npz") as x, np.load(b / "events.npz") as y:
        return x.files == y.files and all(x[k].tobytes() == y[k].tobytes() for k in x.files)


def _phase(p: dict | None) -> str:
    if p is None:
        return "-"
    return (f"{p['loop_wall_s']:.1f} s (hopper MuJoCo {p['hopper_mujoco_wall_s']:.1f} s in {p['hopper_steps']} steps, "
            f"unit MuJoCo {p['unit_mujoco_wall_s']:.1f} s in {p['unit_steps']} steps)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fill", type=float, default=2.0, help="hopper.fill_time_s (s)")
    p.add_argument("--open", type=float, default=2.0, help="hopper.baffle_open_time_s (s)")
    p.add_argument("--end", type=float, default=3.0, help="run.duration_s (s)")
    p.add_argument("--set", action="append", default=[], metavar="S.F=V", help="any other parameter (repeatable)")
    p.add_argument("--out", default=None, help="directory for the runs and the cache (default: a temporary one)")
    args = p.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_fill_cache_"))
    config = config_from_args(args, run={"scene": "full", "duration_s": args.end},
                              hopper={"fill_time_s": args.fill, "baffle_open_time_s": args.open})
    print(f"full run, fill 0-{args.fill} s, open at {args.open} s, end {args.end} s {' '.join(args.set)}; "
          f"load {os.getloadavg()[0]:.1f}", flush=True)
    runs = {}
    for label in ("fresh", "cached"):
        r = runs[label] = _in_fresh_process(config, out / label, out / "cache")
        print(f"  {label:6s} (fill cached: {r['fill']['cached']}): {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU, "
              f"peak RSS {r['peak_rss_mib']:.0f} MiB; load {os.getloadavg()[0]:.1f}", flush=True)
        print(f"         fill  {_phase(r['phases'].get('fill'))}", flush=True)
        print(f"         throw {_phase(r['phases'].get('throw'))}", flush=True)
    print(f"  events.npz identical: {_same_events(out / 'fresh', out / 'cached')}; runs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
