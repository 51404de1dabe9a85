"""Overhead of ``run --rerun``: run time with the recording over run time without.

Each variant runs ``spreader_mj.study.jobs.run_job`` in a fresh Python process (so
the recording's imports are counted), alternating, ``--repeat`` times; the
best of each is compared, in CPU time of the process (all its threads; wall
time is printed too but means little on a shared machine). The overhead has
three parts; the last two are measured separately in a further process:

* frames: simulating with frames at the logging rate (``simulate(...,
  frame_rate_hz=rate)``) instead of only the snapshot;
* imports: ``import rerun`` (and the recording module) in a process that
  already ran the simulator (trimesh is imported only for geom types the
  spreader does not use);
* writing: :func:`spreader_mj.measure.recording.write_recording` itself.

Usage::

    python tools/bench_recording.py                 # default single-disc run, 1.0 s, 50 Hz
    python tools/bench_recording.py --duration 2 --repeat 3 --scene dual

Target: overhead < 15 % of the run time at 50 Hz for the default single run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD_RUN = r"""
import json, sys, time
t0 = time.perf_counter()
from pathlib import Path
from spreader_mj.study.jobs import RunFailed, run_job
from spreader_mj.config.params import Config
a = json.loads(sys.argv[1])
config = Config().replace(run={"scene": a["scene"], "duration_s": a["duration"], "seed": a["seed"]})
stopped = None
try:
    run_job(config, Path(a["out"]), rerun=a["rerun"], recording_rate_hz=a["rate"])
except RunFailed as exc:
    stopped = exc.info["message"]
import resource
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"wall_s": time.perf_counter() - t0, "cpu_s": ru.ru_utime + ru.ru_stime, "stopped": stopped}))
"""

_CHILD_PARTS = r"""
import json, sys, time
from pathlib import Path
from spreader_mj.config.params import Config
from spreader_mj.sim.simulation import simulate
a = json.loads(sys.argv[1])
config = Config().replace(run={"scene": a["scene"], "duration_s": a["duration"], "seed": a["seed"]})
t = time.perf_counter(); simulate(config, frame_rate_hz=0.0); plain = time.perf_counter() - t
t = time.perf_counter(); result = simulate(config, frame_rate_hz=a["rate"]); framed = time.perf_counter() - t
t = time.perf_counter(); import rerun; from spreader_mj.measure.recording import write_recording; imports = time.perf_counter() - t
out = Path(a["out"])
t = time.perf_counter(); write_recording(result, out); write = time.perf_counter() - t
print(json.dumps({"imports_s": imports, "write_s": write,
                  "frames": len(result.frames), "points": sum(len(f.parcel) for f in result.frames),
                  "size_bytes": out.stat().st_size, "stopped": result.stopped and result.stopped["message"],
                  "trimesh_imported": "trimesh" in sys.modules}))
"""


def _child(code: str, args: dict) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(args)], cwd=ROOT, capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="single")
    p.add_argument("--duration", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rate", type=float, default=50.0, help="frames per second logged (default 50)")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--target", type=float, default=0.15)
    a = p.parse_args(argv)
    base = {"scene": a.scene, "duration": a.duration, "seed": a.seed, "rate": a.rate}
    walls = {False: [], True: []}
    cpus = {False: [], True: []}
    stopped = None
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeat):
            for rerun in (False, True):
                r = _child(_CHILD_RUN, dict(base, rerun=rerun, out=str(Path(tmp) / f"run{i}{int(rerun)}")))
                walls[rerun].append(r["wall_s"])
                cpus[rerun].append(r["cpu_s"])
                stopped = stopped or r["stopped"]
        parts = _child(_CHILD_PARTS, dict(base, out=str(Path(tmp) / "parts.rrd")))
    print(f"scene {a.scene}, {a.duration:g} s simulated, seed {a.seed}, frames at {a.rate:g} Hz, "
          f"best of {a.repeat} fresh processes each")
    if stopped:
        print(f"  note: the run stopped early: {stopped}")
    result = {}
    for label, table in (("CPU time", cpus), ("wall time", walls)):
        plain, recorded = min(table[False]), min(table[True])
        result[label] = (recorded - plain) / plain
        print(f"  {label}: without --rerun {plain:.2f} s, with {recorded:.2f} s, overhead "
              f"{recorded - plain:+.2f} s = {100 * result[label]:+.1f} %  "
              f"(runs: {', '.join(f'{w:.2f}' for w in table[False])} / {', '.join(f'{w:.2f}' for w in table[True])})")
    overhead = result["CPU time"]
    print(f"  overhead (CPU time, the figure that survives a shared machine): {100 * overhead:+.1f} % "
          f"(target < {100 * a.target:.0f} %)")
    print(f"  parts, CPU time in one further process: import rerun {parts['imports_s']:.2f} s, "
          f"write_recording {parts['write_s']:.2f} s{' (imported trimesh)' if parts['trimesh_imported'] else ''}; "
          f"the rest of the overhead is the frames (stepping copies and flight snapshots at {a.rate:g} Hz)")
    print(f"  recording: {parts['frames']} frames, {parts['points']} particle points, "
          f"{parts['size_bytes'] / 1e6:.2f} MB")
    return 0 if overhead < a.target else 1


if __name__ == "__main__":
    sys.exit(main())
