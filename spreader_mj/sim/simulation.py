"""One simulated run: model → feed → stepping → flight → events and snapshots.

:func:`simulate` composes the pieces and returns a :class:`SimulationResult`;
it writes nothing. Metrics, images and recordings are made from the result by
the modules downstream.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import mujoco
import numpy as np

from spreader_mj.sim import events as ev
from spreader_mj.sim.bookkeeping import Frame
from spreader_mj.sim.feeders import feeder_for
from spreader_mj.sim.feeding import Feeder
from spreader_mj.sim.flight import FlightModel, fly_to_ground
from spreader_mj.sim.guards import GuardError, PoolRanDry
from spreader_mj.machine.model import Pool, build_model, default_pool_sizes
from spreader_mj.config.derived import spreading_start_s
from spreader_mj.config.params import Config
from spreader_mj.sim.stepping import Stepper

FLIGHT_DT_S = 2e-3
"""Flight step: RK4 at 2 ms lands within 1e-8 m of DOP853 for 25 m/s launches."""
FLIGHT_TIME_LIMIT_S = 30.0
"""Longest flight the flight model follows (s): a 40 m/s throw 45 deg up in vacuum lands within 6 s,
so a parcel still in the air after this is reported airborne (it never is in a sane run)."""


def exposure_times_s(config: Config) -> np.ndarray:
    """Instants of the long exposure (s): from the steady window's start to the run's end at
    ``measure.exposure_rate_hz`` (none when the window starts after the run ends).

    They run past the window's end so that the parcels fed late in it are seen
    all the way through the fan's band."""
    start = spreading_start_s(config) + config.measure.steady_start_s
    step = 1.0 / config.measure.exposure_rate_hz
    return np.arange(start, config.run.duration_s + 1e-9, step)


def snapshot_time_s(config: Config, feeder: Feeder) -> float:
    """The study's photograph: ``camera.snapshot_after_s`` after ``feeder`` starts spreading."""
    return feeder.spreading_start_s + config.camera.snapshot_after_s


@dataclasses.dataclass
class SimulationResult:
    """What one run produced.

    Attributes:
      config: the parameters it ran with.
      events: one row per fed parcel.
      snapshot_time_s: the photograph time (may exceed the run: then no snapshot).
      snapshot_pos_m: (N, 3) positions of airborne parcels at the snapshot, NaN
        for the rest; None when the run ended before the snapshot.
      frames: recorded frames; each holds every airborne or on-unit parcel,
        whether inside MuJoCo or carried by the flight model.
      exposure: frames at :func:`exposure_times_s`, each holding only the
        parcels that had left the unit by then (the long exposure's instants).
      snapshot_qpos: MuJoCo's qpos at the snapshot (for renders), or None.
      model, spec, pool: the compiled scene, the spec it was compiled from, its pool layout.
      timings_s: wall time of each phase.
      stats: disc speed error, deepest penetration, steps, hand-offs.
      handoff: (parcel, time_s, pos_m, vel_mps, angvel_radps) of every hand-off
        to the flight model, in the order they happened, then those airborne
        inside MuJoCo at the end, handed over at ``end_time_s``.
      feeder: what fed the unit (:class:`~spreader_mj.sim.feeding.Feeder`); its
        ``outputs()`` are the files and summary entries it adds to a run directory.
      stopped: None for a complete run; else {"reason": "guard"|"interrupted",
        "guard", "time_s", "message"} — the result then holds what happened
        up to that time.
      end_time_s: the simulated time at which stepping ended. Every parcel
        that left the unit has been flown to the ground (``land_time_s`` may
        exceed it: it was still in the air then).
    """

    config: Config
    events: ev.Events
    snapshot_time_s: float
    snapshot_pos_m: np.ndarray | None
    frames: list[Frame]
    snapshot_qpos: np.ndarray | None
    model: mujoco.MjModel
    spec: mujoco.MjSpec
    pool: Pool
    timings_s: dict
    stats: dict
    handoff: tuple = ()
    stopped: dict | None = None
    end_time_s: float = math.nan
    exposure: list[Frame] = dataclasses.field(default_factory=list)
    feeder: Feeder | None = None


def simulate(config: Config, *, frame_rate_hz: float = 0.0, keep_snapshot_qpos: bool = False,
             progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Run one simulation, fed by :func:`feeder_for`.

    The default pool (``feed.pool_size`` 0) is sized by the feed's expected
    demand (:func:`~spreader_mj.machine.model.default_pool_sizes`). Should a
    size class run dry, the run is started again from t = 0 with that class's
    pool doubled, up to :data:`POOL_REGROWTHS` times a class: a parked body touches
    nothing and slots are taken lowest first, so the result is that of a run
    built with the larger pool, with nothing lost. Each regrowth is recorded in
    ``stats["pool_regrown"]`` and its cost in ``timings_s["pool_regrowth_s"]``.
    A pool set by ``feed.pool_size`` is not regrown: running dry stops the run
    (guard ``pool``).

    Args:
      config: validated parameters (``run.scene``, ``run.duration_s``, ``run.seed``).
      frame_rate_hz: record frames of every parcel at this rate (0: none).
      keep_snapshot_qpos: keep MuJoCo's state at the snapshot for a render.
      progress: called with the simulated time as the run advances (from 0
        again after a regrowth).
    """
    growable = not config.feed.pool_size and config.run.scene != "particle"
    sizes = default_pool_sizes(config) if growable else None
    regrown, lost_s = [], 0.0
    while True:
        t0 = time.perf_counter()
        result = _simulate(config, pool_sizes=sizes, frame_rate_hz=frame_rate_hz,
                           keep_snapshot_qpos=keep_snapshot_qpos, progress=progress)
        dry = (result.stopped or {}).get("size_class")
        if sizes is None or dry is None or sum(r["size_class"] == dry for r in regrown) == POOL_REGROWTHS:
            break
        lost_s += time.perf_counter() - t0
        regrown.append({"time_s": result.stopped["time_s"], "size_class": int(dry),
                        "bodies_per_disc": int(sizes[dry]), "regrown_to": int(2 * sizes[dry])})
        sizes = sizes.copy()
        sizes[dry] *= 2
    result.stats["pool_regrown"] = regrown
    result.timings_s["pool_regrowth_s"] = lost_s
    return result


POOL_REGROWTHS = 4
"""Times :func:`simulate` doubles one size class's pool that ran dry before the guard ``pool`` stops
the run: a class that needs 16 times its expected demand holds parcels that are not leaving (a
clogged unit)."""


def _simulate(config: Config, *, pool_sizes, frame_rate_hz: float, keep_snapshot_qpos: bool,
              progress: Callable[[float], None] | None) -> SimulationResult:
    """One attempt of :func:`simulate` with the pool ``pool_sizes`` (None: as the config sets it)."""
    t0 = time.perf_counter()
    feeder = feeder_for(config)
    model, spec, pool = build_model(config, pool_sizes=pool_sizes)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("spinning").id)
    duration = config.run.duration_s
    plan = feeder.releases()
    t_snap = snapshot_time_s(config, feeder)
    frame_times = (list(np.arange(0.0, duration + 1e-9, 1.0 / frame_rate_hz)) if frame_rate_hz > 0 else [])
    has_snapshot = t_snap <= duration + 1e-9
    if has_snapshot:
        frame_times.append(t_snap)
    frame_times = {round(float(t), 9) for t in frame_times}
    exposure_times = {round(float(t), 9) for t in exposure_times_s(config)}
    stepper = Stepper(model, data, pool, config, plan, events=feeder.event_table(config),
                      frame_times=sorted(frame_times | exposure_times),
                      keep_qpos_at=[t_snap] if keep_snapshot_qpos and has_snapshot else [])
    feeder.start(stepper)
    t_build = time.perf_counter()
    stopped = None
    try:
        stepper.run_until(duration, progress=progress)
    except GuardError as exc:
        stopped = {"reason": "guard", "guard": exc.guard, "time_s": exc.time_s, "message": str(exc)}
        if isinstance(exc, PoolRanDry):
            stopped["size_class"] = exc.size_class
    except KeyboardInterrupt:
        stopped = {"reason": "interrupted", "guard": None, "time_s": float(data.time),
                   "message": f"interrupted at t = {data.time:.4f} s"}
    at_end = stepper.finish()
    t_step = time.perf_counter()

    events = stepper.events
    parcel, t_hand, pos, vel, angvel = stepper.handoff.arrays()
    n_run = len(parcel)
    # Every parcel that has left the unit is flown to the ground, also those
    # still in the air when the simulated time ends (inside MuJoCo, handed over
    # now; their rows are left out of the frames, which MuJoCo's last one holds).
    parcel, t_hand, pos, vel, angvel = (np.concatenate([a, b]) for a, b in zip((parcel, t_hand, pos, vel, angvel),
                                                                             at_end.arrays()))
    times = sorted({round(f.time_s, 9) for f in stepper.frames})
    flight = FlightModel.from_config(config)
    if len(parcel):
        # The flight model lands a point on z = -H; a sphere touches down when
        # its centre is r above that, as it does inside MuJoCo: fly the lowest
        # point of each sphere and add r back to positions in the air.
        lift = np.zeros((len(parcel), 3))
        lift[:, 2] = events.diameter_m[parcel] / 2
        result = fly_to_ground(flight, pos - lift, vel, events.diameter_m[parcel],
                               config.material.particle_density_kgpm3, t0=t_hand, dt=FLIGHT_DT_S,
                               t_max=FLIGHT_TIME_LIMIT_S, snapshot_times=times,
                               omega=angvel if config.flight.magnus else None)
        landed = result.landed
        ids = parcel[landed]
        events.land_time_s[ids] = result.land_time_s[landed]
        events.land_pos_m[ids] = result.land_pos_m[landed]
        events.state[ids] = ev.LANDED
        flying = {t: result.snapshots[t][:n_run] + lift[:n_run] for t in times}
    else:
        flying = {}
    t_flight = time.perf_counter()

    frames, exposure = [], []
    snapshot_pos = None
    snapshot_qpos = None
    for f in stepper.frames:
        key = round(f.time_s, 9)
        ids, p = f.parcel, f.pos_m
        if key in flying:
            ok = np.all(np.isfinite(flying[key]), axis=1)
            ids = np.concatenate([ids, parcel[:n_run][ok]])
            p = np.concatenate([p, flying[key][ok]])
        merged = Frame(time_s=f.time_s, parcel=ids, pos_m=p, disc_angle_rad=f.disc_angle_rad, qpos=f.qpos)
        if has_snapshot and math.isclose(f.time_s, t_snap, abs_tol=1e-9) and snapshot_pos is None:
            snapshot_pos = np.full((len(events), 3), np.nan)
            airborne = events.exit_time_s[ids] <= t_snap + 1e-12  # left the unit by the snapshot
            snapshot_pos[ids[airborne]] = p[airborne]
            snapshot_qpos = f.qpos
        if key in frame_times:
            frames.append(merged)
        if key in exposure_times:
            out = events.exit_time_s[ids] <= f.time_s + 1e-12
            exposure.append(Frame(time_s=f.time_s, parcel=ids[out], pos_m=p[out], disc_angle_rad=f.disc_angle_rad))
    stats = {"disc_speed_max_rel_error": stepper.disc_speed_error,
             "max_penetration_ratio": stepper.max_penetration_ratio,
             "max_squeeze_ratio": stepper.max_squeeze_ratio,
             "max_release_delay_s": stepper.max_release_delay_s,
             "mujoco_steps": stepper.steps, "handoffs": int(n_run),
             "airborne_at_end_flown_on": int(len(parcel) - n_run),
             "pool_size": pool.size}
    timings = {"build_s": t_build - t0, "stepping_s": t_step - t_build, "mujoco_s": stepper.wall_mujoco_s,
               "flight_s": t_flight - t_step}
    return SimulationResult(config=config, events=events, snapshot_time_s=t_snap, snapshot_pos_m=snapshot_pos,
                            frames=frames, exposure=exposure, snapshot_qpos=snapshot_qpos, model=model, spec=spec, pool=pool,
                            timings_s=timings, stats=stats, handoff=(parcel, t_hand, pos, vel, angvel),
                            stopped=stopped, end_time_s=float(data.time), feeder=feeder)
