"""Cost of rolling friction (condim 6) on the default run, against condim 3: interleaved A/B.

    python tools/bench_rolling.py [--scene single] [--duration 2.0] [--rounds 3] [--whole-table]

A is the default configuration (every contact condim 3). B is the same with
the study's rolling coefficients (``contact.*_rolling_friction`` from
``configs/study_dem.toml``: 0.11 steel, 0.10 particles, 0.18 soil), so that
only the contacts' dimension differs; ``--whole-table`` makes B the whole DEM
table instead (steel friction 0.70 too, which also changes what the particles
do). Each round simulates A then B (``spreader_mj.sim.simulation.simulate``,
what a run does before its metrics and files), so slow spells of a shared
machine fall on both. Timed in CPU time of the calling thread (MuJoCo steps in
it; waiting for a shared core does not count, sharing its caches does) and in
wall time; the figures are the medians over rounds of each, and of the
rounds' paired ratios B / A, with their range.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from spreader_mj.config.params import Config, load_config
from spreader_mj.config.shipped import STUDY_DEM
from spreader_mj.sim.simulation import simulate

ROLLING = ("steel_rolling_friction", "particle_rolling_friction", "soil_rolling_friction")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual", "full"])
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds per run (default 2.0)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--whole-table", action="store_true", help="B is the whole DEM table, not its rolling friction only")
    args = p.parse_args()
    a = Config().replace(run={"scene": args.scene, "duration_s": args.duration})
    table = load_config(f"configs/{STUDY_DEM}", overrides={"run": {"scene": args.scene, "duration_s": args.duration}})
    b = table if args.whole_table else a.replace(contact={k: getattr(table.contact, k) for k in ROLLING})
    runs = {"A": [], "B": []}
    for r in range(args.rounds):
        for label, config in (("A", a), ("B", b)):
            w0, c0 = time.perf_counter(), time.thread_time()
            result = simulate(config)
            runs[label].append((time.thread_time() - c0, time.perf_counter() - w0))
            print(f"round {r}: {label} {runs[label][-1][0]:7.1f} s CPU, {runs[label][-1][1]:7.1f} s wall, "
                  f"{len(result.events.diameter_m)} parcels", flush=True)
    print(f"\n{args.scene} run, {args.duration:g} s simulated, {args.rounds} rounds, {os.cpu_count()} cores; "
          f"B = {'the whole DEM table' if args.whole_table else 'defaults + the DEM rolling friction'}")
    for k, name in ((0, "CPU"), (1, "wall")):
        a_s, b_s = [x[k] for x in runs["A"]], [x[k] for x in runs["B"]]
        ratios = [y / x for x, y in zip(a_s, b_s)]
        print(f"{name:4s}: A condim 3 {statistics.median(a_s):6.1f} s, B condim 6 {statistics.median(b_s):6.1f} s "
              f"(medians); ratio B / A {statistics.median(ratios):.3f} (rounds {min(ratios):.3f}-{max(ratios):.3f})")


if __name__ == "__main__":
    main()
