"""Cost of the measured free-fall feed (falling stream through the release box) against the patch: interleaved A/B.

    PYTHONPATH=. python tools/bench_inlet.py [--scene single] [--duration 1.0] [--rounds 3]

A is the default patch: the plane (``feed.inlet_height_m = 0``) releasing
along −x′ at 2.5 m/s (``feed.inlet_velocity_mps`` = (2.415, 0, −0.647)). B is
the full scene's measured free fall (0.17, −0.28, −2.50) m/s through a box
0.03 m high. Everything else is the default run. Each round simulates A then B
(``spreader_mj.sim.simulation.simulate``: feed planning and stepping), so slow
spells of a shared machine fall on both. Timed in CPU time of the calling
thread and in wall time; printed: the medians over rounds of each, and of the
rounds' paired ratios B / A with their range.
"""

from __future__ import annotations

import argparse
import statistics
import time

from spreader_mj.config.params import Config
from spreader_mj.sim.simulation import simulate

FREE_FALL = {"inlet_height_m": 0.03, "inlet_velocity_mps": (0.17, -0.28, -2.50)}


def _timed(config: Config) -> tuple[float, float]:
    c0, w0 = time.thread_time(), time.perf_counter()
    simulate(config)
    return time.thread_time() - c0, time.perf_counter() - w0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual"])
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per run (default 1.0)")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    run = {"scene": args.scene, "duration_s": args.duration}
    a, b = Config().replace(run=run), Config().replace(run=run, feed=FREE_FALL)
    cpu = {"A": [], "B": []}
    wall = {"A": [], "B": []}
    for k in range(args.rounds):
        for name, config in (("A", a), ("B", b)):
            c, w = _timed(config)
            cpu[name].append(c)
            wall[name].append(w)
        print(f"round {k + 1}: A {cpu['A'][-1]:.2f} s CPU ({wall['A'][-1]:.2f} s wall), "
              f"B {cpu['B'][-1]:.2f} s CPU ({wall['B'][-1]:.2f} s wall), B/A x{cpu['B'][-1] / cpu['A'][-1]:.3f}")
    for label, t in (("CPU", cpu), ("wall", wall)):
        ratios = [y / x for x, y in zip(t["A"], t["B"])]
        print(f"{label}: A (patch) median {statistics.median(t['A']):.2f} s, B (free fall) median "
              f"{statistics.median(t['B']):.2f} s; B/A median x{statistics.median(ratios):.3f} "
              f"({min(ratios):.3f}-{max(ratios):.3f}, {args.rounds} rounds, {args.scene}, {args.duration:g} s)")


if __name__ == "__main__":
    main()
