"""What the steady-window measurements cost on the default run: the long exposure and landing everything.

    python tools/bench_measure.py [--scene single] [--duration 2.0] [--repeats 1]

Three costs, against the wall time of the whole default run (simulate +
build_summary, what ``spreader-mj run`` does without writing):

* the long exposure's instants: the run with ``measure.exposure_rate_hz`` at
  its default (100 Hz) against the same run at 1 Hz (one or two instants),
  the difference of the two wall times, simulation and summary (the
  block-bootstrap SEs of the long-exposure fan over every sighting) included;
* landing everything: flying every hand-off to the ground against flying it
  only to 1 s after the run's end (what runs did before), timed again alone
  with the flight model on the run's hand-offs;
* the composite, with ``--render`` only: ``render_run``'s long exposure,
  composite.png and photo.png.

Target (issue 20): the exposure and the landing together at most 10 % extra
wall time. Times are process CPU seconds (the project's 2 cores are shared,
so wall times there measure the neighbours; single-threaded, CPU time is
the wall time of a quiet machine); medians over ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np

from spreader_mj.config.params import Config
from spreader_mj.sim.flight import FlightModel, fly_to_ground
from spreader_mj.sim.simulation import FLIGHT_DT_S, FLIGHT_TIME_LIMIT_S, simulate
from spreader_mj.study.summary import build_summary


def _run(config: Config):
    """(CPU seconds, result) of simulate + build_summary: CPU time, as the machine is shared."""
    c0 = time.process_time()
    result = simulate(config)
    build_summary(result, wall_time_s=0.0)
    return time.process_time() - c0, result


def _flight_s(result, *, t_max: float, snapshot_times=()) -> float:
    """CPU time of flying every hand-off of ``result`` again with the flight model."""
    parcel, t_hand, pos, vel, angvel = result.handoff
    config = result.config
    d = result.events.diameter_m[parcel]
    lift = np.zeros((len(parcel), 3))
    lift[:, 2] = d / 2
    c0 = time.process_time()
    fly_to_ground(FlightModel.from_config(config), pos - lift, vel, d, config.material.particle_density_kgpm3,
                  t0=t_hand, dt=FLIGHT_DT_S, t_max=t_max, snapshot_times=list(snapshot_times),
                  omega=angvel if config.flight.magnus else None)
    return time.process_time() - c0


def _landing_s(result) -> float:
    """Landing everything: the flight to the ground (``FLIGHT_TIME_LIMIT_S``) against the flight the
    runs made before (to 1 s after the run's end, so parcels in the air then had no landing)."""
    until_end = max(result.end_time_s - float(result.handoff[1].min()), 0.0) + 1.0
    return _flight_s(result, t_max=FLIGHT_TIME_LIMIT_S) - _flight_s(result, t_max=until_end)


def _exposure_flight_s(result) -> float:
    """The flight model's share of the long exposure: positions at every exposure instant."""
    times = [f.time_s for f in result.exposure]
    return _flight_s(result, t_max=FLIGHT_TIME_LIMIT_S, snapshot_times=times) - _flight_s(
        result, t_max=FLIGHT_TIME_LIMIT_S)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual"])
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--render", action="store_true", help="also time render_run (the composite and photo.png)")
    args = p.parse_args()
    config = Config().replace(run={"scene": args.scene, "duration_s": args.duration})
    sparse = config.replace(measure={"exposure_rate_hz": 1.0})
    full, few, landing, flight_exposure = [], [], [], []
    result = None
    for _ in range(args.repeats):
        t, result = _run(config)
        full.append(t)
        few.append(_run(sparse)[0])
        landing.append(_landing_s(result))
        flight_exposure.append(_exposure_flight_s(result))
    whole, base, land, fexp = (statistics.median(v) for v in (full, few, landing, flight_exposure))
    exposure = whole - base
    n_end = int(result.stats["airborne_at_end_flown_on"])
    print(f"{args.scene} run, {args.duration:g} s simulated, {len(result.events)} parcels, "
          f"{len(result.exposure)} exposure instants, median of {args.repeats}")
    print(f"whole run (simulate + summary)      : {whole:7.2f} s CPU")
    print(f"  same run, exposure at 1 Hz        : {base:7.2f} s")
    print(f"  long exposure (difference)        : {exposure:+7.2f} s  ({100 * exposure / base:+.1f} %)")
    print(f"    of it the flight model's positions at the instants: {fexp:7.2f} s")
    print(f"  landing everything (flight to the ground, {n_end} handed over at the end): {land:+7.2f} s "
          f"({100 * land / base:+.1f} %)")
    extra = 100 * (exposure + land) / (base - land)
    print(f"together                            : {extra:+.1f} % of the run without them (target <= 10 %: "
          f"{'met' if extra <= 10 else 'NOT met'})")
    if args.render:
        from spreader_mj.measure.rendering import render_run
        r = simulate(config, keep_snapshot_qpos=True)
        with tempfile.TemporaryDirectory() as tmp:
            c0 = time.process_time()
            render_run(r, tmp)
            print(f"render_run (composite, photo, snapshot, measurement): {time.process_time() - c0:7.2f} s CPU")


if __name__ == "__main__":
    main()
