"""Cost of the feeds against the patch: the default landing set and the free-fall box, interleaved.

    PYTHONPATH=. python tools/bench_inlet.py [--scene single] [--duration 1.0] [--rounds 3]

A is the release box's patch: the plane (``feed.inlet_height_m = 0``)
releasing along −x′ at 2.5 m/s (``feed.inlet_velocity_mps`` = (2.415, 0,
−0.647)), the default before the landing set. B is the full scene's measured
free fall (0.17, −0.28, −2.50) m/s through a box 0.03 m high. C is the default
feed, the shipped landing set (``feed.landings_file``), which starts releasing
at its first measured arrival (0.14 s). Everything else is the default run.
Each round simulates A, B then C (``spreader_mj.sim.simulation.simulate``:
feed planning and stepping), so slow spells of a shared machine fall on all.
Timed in CPU time of the calling thread and in wall time; printed: the medians
over rounds of each, and of the rounds' paired ratios to A with their range.
"""

from __future__ import annotations

import argparse
import statistics
import time

from spreader_mj.config.params import Config
from spreader_mj.sim.simulation import simulate

FEEDS = {"A (patch)": {"landings_file": ""},
         "B (free fall box)": {"landings_file": "", "inlet_height_m": 0.03, "inlet_velocity_mps": (0.17, -0.28, -2.50)},
         "C (landing set, default)": {}}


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
    configs = {name: Config().replace(run=run, feed=feed) for name, feed in FEEDS.items()}
    cpu: dict[str, list[float]] = {name: [] for name in FEEDS}
    wall: dict[str, list[float]] = {name: [] for name in FEEDS}
    for k in range(args.rounds):
        for name, config in configs.items():
            c, w = _timed(config)
            cpu[name].append(c)
            wall[name].append(w)
        print(f"round {k + 1}: " + ", ".join(f"{name} {cpu[name][-1]:.2f} s CPU ({wall[name][-1]:.2f} s wall)"
                                             for name in FEEDS))
    base = next(iter(FEEDS))
    for label, t in (("CPU", cpu), ("wall", wall)):
        parts = [f"{base} median {statistics.median(t[base]):.2f} s"]
        for name in list(FEEDS)[1:]:
            ratios = [y / x for x, y in zip(t[base], t[name])]
            parts.append(f"{name} median {statistics.median(t[name]):.2f} s, x{statistics.median(ratios):.3f} "
                         f"({min(ratios):.3f}-{max(ratios):.3f})")
        print(f"{label}: " + "; ".join(parts) + f"  [{args.rounds} rounds, {args.scene}, {args.duration:g} s]")


if __name__ == "__main__":
    main()
