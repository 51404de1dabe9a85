"""Wall time of the default run and its split: model build, on-unit stepping, flight, metrics, I/O.

    python tools/bench_run.py [--scene single] [--duration 2.0] [--seed 1]

Runs ``spreader_mj.study.jobs.run_job`` once (what ``spreader-mj run`` does, without
the progress bar) into a temporary directory, then times the metrics and the
writing of the run directory again on the same result so their share can be
shown. Prints the figures; the target for the default single-disc 700 rpm
run (2 s simulated) is under 60 s on the project's 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from spreader_mj.sim.events import save_events
from spreader_mj.study.jobs import run_job
from spreader_mj.config.params import Config, to_toml
from spreader_mj.sim.simulation import simulate
from spreader_mj.study.summary import build_summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual", "full"])
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    config = Config().replace(run={"scene": args.scene, "duration_s": args.duration, "seed": args.seed})
    with tempfile.TemporaryDirectory() as tmp:
        w0 = time.perf_counter()
        summary = run_job(config, Path(tmp) / "run")
        whole = time.perf_counter() - w0

        w0 = time.perf_counter()
        result = simulate(config)
        sim = time.perf_counter() - w0
        w0 = time.perf_counter()
        build_summary(result, wall_time_s=0.0)
        metrics = time.perf_counter() - w0
        w0 = time.perf_counter()
        out = Path(tmp) / "io"
        out.mkdir()
        (out / "config.toml").write_text(to_toml(config))
        (out / "model.xml").write_text(result.spec.to_xml())
        save_events(out / "events.npz", result.events)
        io = time.perf_counter() - w0
    t = result.timings_s
    print(f"{args.scene} run, tau 80, 700 rpm, {args.duration:g} s simulated, {summary['particles_simulated']} parcels, "
          f"{os.cpu_count()} cores")
    print(f"whole run (run_job)     : {whole:7.1f} s wall   (target < 60 s)")
    print(f"second run, by phase    : {sim + metrics + io:7.1f} s")
    print(f"  model build           : {t['build_s']:7.2f} s")
    print(f"  on-unit stepping      : {t['stepping_s']:7.2f} s  (mj_step itself {t['mujoco_s']:.2f} s)")
    print(f"  flight                : {t['flight_s']:7.2f} s")
    print(f"  metrics               : {metrics:7.2f} s")
    print(f"  I/O (toml, xml, npz)  : {io:7.2f} s")
    print(f"wall per simulated second: {t['stepping_s'] / args.duration:.2f} s stepping, "
          f"{whole / args.duration:.2f} s in all")


if __name__ == "__main__":
    main()
