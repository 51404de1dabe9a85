"""Cost of ``spreader-mj pattern`` on a default dual run.

Makes a default dual run (2 s simulated, ``--duration``), then times the
command in fresh Python processes (imports, reading the run, the pattern,
the three files with the PNG), best of ``--repeat`` in CPU time of the
process (wall time is printed too but means little on a shared machine), and
the parts in one process: read, compute, files.

A run directory made before every thrown parcel lands lacks summary.json's
``steady_window_s`` and holds few landings in its window; the benchmark then
adds the stand-in window the run used (``spread_pattern.steady_window_s``)
and, with ``--fill`` (default), gives each parcel fed in the window that has
no landing the landing of a landed one drawn at random: the pattern is then
meaningless but its cost is that of a run whose every parcel landed.

Usage::

    python tools/bench_pattern.py                  # default dual run, 2 s
    python tools/bench_pattern.py --repeat 5 --no-fill

Target: the command < 2 s on a default dual run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TARGET_S = 2.0


def make_run(out: Path, *, duration_s: float, fill: bool) -> int:
    """A default dual run at ``out`` ready for ``pattern``; returns the parcels of its window."""
    from spreader_mj.config.params import Config
    from spreader_mj.sim.events import LANDED, load_events, save_events
    from spreader_mj.study.jobs import run_job

    summary = run_job(Config().replace(run={"scene": "dual", "duration_s": duration_s}), out)
    stored = json.loads((out / "summary.json").read_text())
    window = stored.setdefault("steady_window_s", dict(summary["spread_pattern"]["steady_window_s"],
                                                        definition="stand-in window of spread_pattern"))
    (out / "summary.json").write_text(json.dumps(stored))
    e = load_events(out / "events.npz")
    fed = (e.feed_time_s >= window["start"]) & (e.feed_time_s < window["end"])
    if fill:
        landed = np.flatnonzero(np.isfinite(e.land_time_s))
        missing = np.flatnonzero(fed & ~np.isfinite(e.land_time_s))
        donor = np.random.default_rng(1).choice(landed, len(missing))
        e.land_time_s[missing] = e.land_time_s[donor]
        e.land_pos_m[missing] = e.land_pos_m[donor]
        e.state[missing] = LANDED
        save_events(out / "events.npz", e)
    return int((fed & np.isfinite(e.land_time_s)).sum())


def time_parts(run: Path) -> dict:
    from spreader_mj.measure.pattern import spread_pattern
    from spreader_mj.study.pattern_files import read_run, write_pattern_files

    t0 = time.perf_counter()
    events, config, window = read_run(run)
    t1 = time.perf_counter()
    sp = spread_pattern(events, window_s=window, config=config)
    t2 = time.perf_counter()
    write_pattern_files(run, sp)
    t3 = time.perf_counter()
    return {"read_s": t1 - t0, "compute_s": t2 - t1, "files_s": t3 - t2, "parcels": sp.parcels,
            "widths": len(sp.widths_m)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="simulated seconds of the run (default 2)")
    parser.add_argument("--repeat", type=int, default=3, help="timed command runs (default 3)")
    parser.add_argument("--no-fill", dest="fill", action="store_false",
                        help="keep the run's own landings (a run made before every parcel lands)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        t = time.perf_counter()
        parcels = make_run(run, duration_s=args.duration, fill=args.fill)
        print(f"default dual run, {args.duration:g} s simulated, made in {time.perf_counter() - t:.1f} s; "
              f"{parcels} landed parcels in the window{' (filled)' if args.fill else ''}")
        walls, cpus = [], []
        for _ in range(args.repeat):
            t, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run([sys.executable, "-m", "spreader_mj", "pattern", str(run)], check=True, cwd=ROOT,
                           stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(ROOT)})
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            walls.append(time.perf_counter() - t)
            cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
        parts = time_parts(run)
    best = min(cpus)
    print(f"spreader-mj pattern, fresh process: best {best:.2f} s CPU of {args.repeat} "
          f"(all: {', '.join(f'{c:.2f}' for c in cpus)}; wall {', '.join(f'{w:.2f}' for w in walls)} s, "
          f"inflated on a shared machine); target < {TARGET_S:g} s: {'met' if best < TARGET_S else 'NOT met'}")
    print(f"  in one process (wall): read {parts['read_s']:.3f} s, compute {parts['compute_s']:.3f} s "
          f"({parts['parcels']} parcels × {parts['widths']} widths × 2 drivings), files {parts['files_s']:.3f} s "
          f"(pattern.png, transverse.csv, pattern.json)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
