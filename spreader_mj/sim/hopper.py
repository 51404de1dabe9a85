"""The full machine's hopper: fill, baffle, outlet, and the feed it delivers (scene ``full``).

The study's DEM (SPEC §4.2) generated particles in the hopper at 6 kg/s behind
a closed baffle for 2 s, let them settle, then opened the baffle: material fell
onto the spinning discs and was thrown (2–6.5 s). :class:`HopperRun` does the
same next to a :class:`~spreader_mj.sim.stepping.Stepper` of the ``full`` scene and
measures the feed the hopper delivers, so that the cheap ``single``/``dual``
scenes can be fed like the full machine (``spreader-mj feed``).

Two models, one clock
---------------------
* The **hopper model** (:func:`spreader_mj.machine.hopper.build_hopper_model`) holds the hopper's walls,
  floor and baffle (the full scene's own geometry, from
  :func:`spreader_mj.machine.hopper.add_hopper`) and one coarse *hopper parcel* body
  per parcel of the whole fill. It is stepped at ``hopper.timestep_s``
  (5e-4 s), ten times the blades' step: the pile moves at a few m/s and its
  spheres are ~20 mm. Its contacts are only the pile's: parcel–parcel and
  parcel–steel (walls, floor, baffle, as priority geoms); no steel pairs, no
  discs, no ground. Contacts are soft and critically damped
  (``hopper.contact_timeconst_s``) and the CG solver stops at
  ``hopper.solver_tolerance``: the one-step damper of the unit's contacts
  makes the pile's constraint problem too stiff for CG (docs/full_machine.md,
  "Measurements behind the hopper's settings"). Settled islands sleep (MuJoCo sleeping,
  ``hopper.sleep_tolerance_mps``).
* The **full scene** (:func:`spreader_mj.machine.model.build_model`) holds the discs,
  the hopper's shell, the ground and a pool of the unit's parcels (SPEC size
  classes), stepped by the Stepper at ``solver.timestep_s``.

They meet only at the outlet. A hopper parcel carries ``k`` unit parcels'
mass (``k = round(ρ·πd³/6 / parcel mass)``, at least 1; its diameter is
rounded to make the mass exact). When its centre falls below the
*conversion plane*, one radius under the baffle, it leaves the hopper model
and becomes ``k`` unit parcels with size classes drawn by mass fraction (as
:mod:`spreader_mj.sim.feeding` does), at its position (for k > 1 side by side
across its fall, a hopper-parcel radius apart; nudged apart where two would
overlap) and with its velocity. These
fall ballistically (gravity and the flight model's drag, no contacts: the
falling stream is dilute) until they come within :data:`INSERT_MARGIN_M` of a
disc's bladed volume, and only then enter MuJoCo (``Stepper.adopt``), so
the unit's model carries only the parcels near the discs. Parcels that never come near a disc land on the ground ballistically.

The baffle of both models follows the same schedule (closed until
``baffle_open_time_s``, then sliding ``baffle_opening_m`` along +y in
``baffle_open_duration_s``): prescribed position and speed in the hopper
model, the position servo in the full scene. The conveyor (``conveyor_speed_mps``
> 0) is a moving floor: the floor plates and the baffle lose their own
friction and drag each parcel on them along −y, toward the end the baffle
opens, with belt friction μ_steel·N (regularised below :data:`BELT_SLIP_MPS`),
using the previous step's contact forces; the pile above follows by its own
friction, so the conveyor, not the opening, meters a steady flow. With 0 there
is no conveyor: the outlet drains what lies above it by gravity and the flow
falls as the pile's slope recedes from the opening (docs/full_machine.md).

Measured feed
-------------
:meth:`HopperRun.measurement` (written as ``feed_measured.json``):

* the outlet's mass flow in :data:`FLOW_BIN_S` bins and its steady value
  (:func:`steady_window`);
* where and how the material lands on each disc: at its first contact with
  the unit, the state one bookkeeping round before it (≤ 1 ms, a few mm):
  landing angle φ on the face (from z′ toward −y, SPEC §5), radius on the
  face, height above it, velocity (world and disc axes);
* the hopper's kinetic energy, contacts and sleeping over time, and whether
  anything left it while the baffle was closed;
* the mass balance: generated = in hopper + falling + on unit + thrown +
  missed the unit + lost;
* the wall time of each model, split into fill and throw;
* the state of every unit parcel as it entered the unit's model
  (:meth:`HopperRun.arrivals`, written as ``feed_landings.npz``: the landing
  set the cheap scenes' inlets draw from, ``feed.landings_file``).

:func:`resampled_feed_settings` (the landing set) and :func:`feed_settings`
(the square patch's summary) turn it into the ``[feed]`` section of the
``single`` and ``dual`` scenes; :func:`feed_summary` is the ``feed_measured``
entry of summary.json.
"""

from __future__ import annotations

import dataclasses
import math
import time

import mujoco
import numpy as np
import tomli_w

from spreader_mj.sim import events as ev
from spreader_mj.sim import fill_cache
from spreader_mj.machine import frames
from spreader_mj.config.derived import class_probabilities, sphere_mass_kg, spreading_start_s
from spreader_mj.sim.flight import FlightModel, step as flight_step
from spreader_mj.config.landings import LandingSet
from spreader_mj.machine.hopper import build_hopper_spec, expected_outlet_flow_kgps
from spreader_mj.sim.feeding import FeedOutputs, FeedPlan
from spreader_mj.sim.guards import GuardError
from spreader_mj.config.files import json_clean
from spreader_mj.config.params import Config, ParameterError

GENERATION_SPEED_MPS = 1.0
"""Downward speed of a freshly generated hopper parcel (the DEM's particle factory)."""
FLOW_BIN_S = 0.05
"""Width of the bins of the measured outlet flow."""
RECORD_INTERVAL_S = 0.01
"""Interval of the hopper's kinetic-energy and cost records."""
STEADY_DELAY_S = 0.2
"""The steady window starts this long after the baffle is fully open."""
STEADY_MIN_HOLD = 0.15
"""...and ends when the hopper holds less than this fraction of its fullest mass."""
INSERT_MARGIN_M = 0.03
"""A falling unit parcel enters MuJoCo this close to a disc's bladed volume."""
ARRIVALS_FILE = "feed_landings.npz"
"""The full run's arrival states at the unit (a landing set, :mod:`spreader_mj.config.landings`), in its run directory."""
BELT_SLIP_MPS = 0.05
"""Slip speed below which the conveyor's belt friction is proportional to the slip."""
MAX_GENERATION_DELAY_S = 0.05
"""A parcel that finds no free place in the generation layer for this long: the hopper is full."""




def baffle_schedule(config: Config, t: float) -> tuple[float, float]:
    """Baffle slide (m along +y) and its speed at time ``t``."""
    h = config.hopper
    if t <= h.baffle_open_time_s:
        return 0.0, 0.0
    if h.baffle_open_duration_s <= 0 or t >= h.baffle_open_time_s + h.baffle_open_duration_s:
        return h.baffle_opening_m, 0.0
    speed = h.baffle_opening_m / h.baffle_open_duration_s
    return speed * (t - h.baffle_open_time_s), speed




# -- statistics -----------------------------------------------------------------

def steady_window(t_bins: np.ndarray, flow: np.ndarray, hold_kg: np.ndarray, config: Config) -> tuple[float, float]:
    """Window [start, end) of steady outlet flow.

    Starts :data:`STEADY_DELAY_S` after the baffle is fully open; ends at the
    end of the record or at the first bin where the hopper holds less than
    :data:`STEADY_MIN_HOLD` of its fullest mass (it is running empty).
    """
    h = config.hopper
    start = h.baffle_open_time_s + h.baffle_open_duration_s + STEADY_DELAY_S
    end = float(t_bins[-1] + FLOW_BIN_S / 2) if len(t_bins) else start
    if len(hold_kg) and hold_kg.max() > 0:
        low = np.flatnonzero((t_bins > start) & (hold_kg < STEADY_MIN_HOLD * hold_kg.max()))
        if len(low):
            end = float(t_bins[low[0]] - FLOW_BIN_S / 2)
    return start, max(end, start)


def _circular_mean_deg(angles_deg: np.ndarray, w: np.ndarray) -> float:
    a = np.radians(angles_deg)
    return float(np.degrees(np.arctan2(np.sum(w * np.sin(a)), np.sum(w * np.cos(a)))) % 360.0)


def landing_stats(rec: dict, rows: np.ndarray) -> dict | None:
    """Mass-weighted statistics of landing records ``rec`` restricted to ``rows`` (indices into rec).

    The landing point is the circular mean φ_m of φ and the mean radius r_m
    (the material lands along an arc, whose centroid lies inside it); the
    spreads are standard deviations of the radius and of the arc length
    r_m·(φ − φ_m) about it. The centroid in the face plane is reported too.
    """
    if not len(rows):
        return None
    a = rec["face_zprime_m"][rows]
    b = rec["face_negyprime_m"][rows]
    w = rec["mass_kg"][rows]
    W = w.sum()

    def wmean(x):
        return float(np.sum(w * x) / W)

    def wstd(x):
        return float(math.sqrt(max(np.sum(w * (x - wmean(x)) ** 2) / W, 0.0)))

    ca, cb = wmean(a), wmean(b)
    phi = rec["phi_deg"][rows]
    radius = rec["radius_m"][rows]
    phi_m = _circular_mean_deg(phi, w)
    r_m = wmean(radius)
    arc = r_m * np.radians((phi - phi_m + 180.0) % 360.0 - 180.0)
    vn = rec["vel_disc_mps"][rows, 0]
    speed = np.linalg.norm(rec["vel_mps"][rows], axis=1)
    return {
        "parcels": int(len(rows)), "mass_kg": float(W),
        "phi_deg_mean": phi_m, "radius_m_mean": r_m,
        "phi_deg_p10_p50_p90": [float(v) for v in np.percentile(phi, [10, 50, 90])],
        "radius_m_p10_p50_p90": [float(v) for v in np.percentile(radius, [10, 50, 90])],
        "spread_radial_m_std": wstd(radius), "spread_tangential_m_std": wstd(arc),
        "phi_deg_centroid": math.degrees(math.atan2(cb, ca)) % 360.0, "radius_m_centroid": math.hypot(ca, cb),
        "height_above_face_m_median": float(np.median(rec["height_m"][rows])),
        "gap_to_face_m_median": float(np.median(rec["height_m"][rows] - rec["diameter_m"][rows] / 2)),
        "speed_mps_mean": wmean(speed), "speed_mps_std": wstd(speed),
        "normal_speed_mps_mean": wmean(-vn), "normal_speed_mps_std": wstd(-vn),
        "vel_disc_mps_mean": [wmean(rec["vel_disc_mps"][rows, k]) for k in range(3)],
    }


# -- the driver -------------------------------------------------------------------

def _arena_error(exc: ValueError, *, arena_bytes: int, bodies: int) -> str | None:
    """What to say of MuJoCo engine error ``exc`` if it is the hopper model's arena running out
    (``machine.hopper.hopper_arena_bytes``), else None."""
    if "out of memory" not in str(exc) and "Could not allocate memory" not in str(exc):
        return None
    return (f"the hopper model's {arena_bytes / 2**20:.1f} MiB arena (machine.hopper.ARENA_BYTES_PER_BODY_PAIR "
            f"per pair of its {bodies} bodies) is too small: {str(exc).splitlines()[0]}; raise "
            f"hopper.parcel_diameter_m (fewer, larger pile parcels)")


class HopperRun:
    """Fill, baffle and outlet of the full machine, driven alongside the full scene's Stepper.

    The full scene's feeder (:class:`~spreader_mj.sim.feeding.Feeder`;
    :func:`~spreader_mj.sim.simulation.simulate` makes one and keeps it as the
    result's ``feeder``): after the run, :meth:`measurement` holds what was
    measured and :meth:`outputs` the files it adds to the run directory. One
    instance serves one run; :meth:`run_alone` runs the hopper without the unit.
    """

    def __init__(self, config: Config, *, cache_dir=None):
        if config.run.scene != "full":
            raise ParameterError(f"the hopper drives scene 'full', not {config.run.scene!r}")
        self.config = config
        spec, self.layout = build_hopper_spec(config)
        try:
            self.model = spec.compile()
            self.data = mujoco.MjData(self.model)
            mujoco.mj_forward(self.model, self.data)
        except ValueError as exc:  # before anything ran: the configuration's pile does not fit
            why = _arena_error(exc, arena_bytes=spec.memory, bodies=len(spec.bodies))
            if why is None:
                raise
            raise ParameterError(why) from None
        lay, g = self.layout, config.geometry
        m = self.model
        self.rng = np.random.default_rng([config.run.seed, 8])
        n = lay.generated
        self.body = np.array([m.body(f"hopper_parcel_{i}").id for i in range(n)], int)
        jnt = m.body_jntadr[self.body] if n else np.zeros(0, int)
        self.qadr = m.jnt_qposadr[jnt] if n else np.zeros(0, int)
        self.vadr = m.jnt_dofadr[jnt] if n else np.zeros(0, int)
        self.park = np.array([m.body_pos[b] for b in self.body]).reshape(n, 3)
        self.r_h = lay.parcel_diameter_m / 2
        self.inertia = 0.4 * lay.parcel_mass_kg * self.r_h ** 2
        self.gen_time = np.arange(n) / lay.generation_rate_per_s if n else np.zeros(0)
        self.n_generated = 0
        self.in_hopper = np.zeros(n, bool)
        self.slide_q = m.jnt_qposadr[m.joint("baffle_slide").id]
        self.slide_v = m.jnt_dofadr[m.joint("baffle_slide").id]
        self.baffle_act = m.actuator("baffle_motor").id
        self.baffle_body = m.body("baffle").id
        floor = [i for i in range(m.ngeom) if (m.geom(i).name or "").startswith(("hopper_floor", "baffle_plate"))]
        self.floor_geom = np.zeros(m.ngeom, bool)
        self.floor_geom[floor] = True
        self.geom_to_parcel = np.full(m.ngeom, -1, int)
        for i, b in enumerate(self.body):
            self.geom_to_parcel[m.body_geomadr[b]] = i
        # Unit parcels: one event row per k-th of a hopper parcel, classes drawn by mass.
        probs = class_probabilities(config)
        self.row_class = self.rng.choice(len(probs), size=lay.rows, p=probs) if lay.rows else np.zeros(0, int)
        self.row_diameter = np.asarray(config.material.size_classes_mm, float)[self.row_class] / 1000
        self.flight = FlightModel.from_config(config)
        self.tilt = math.radians(g.disc_tilt_deg)
        self.sides = (1, -1)
        self.centres = np.array([frames.disc_centre(side=s, spacing_m=g.disc_spacing_m) for s in self.sides])
        self.axes = np.stack([frames.disc_axes(side=s, tilt_rad=self.tilt) for s in self.sides])
        self.h_b = g.blade_height_m
        self.ground_z = -g.disc_height_m
        # Falling unit parcels outside MuJoCo.
        self.fall_row = np.zeros(0, int)
        self.fall_pos = np.zeros((0, 3))
        self.fall_vel = np.zeros((0, 3))
        # Records.
        self.conversion_time = np.full(n, np.nan)
        self.escaped = np.zeros(n, bool)
        self.left_while_closed = 0
        self.landing: dict[str, list] = {k: [] for k in ("row", "time_s", "disc", "pos_m", "vel_mps")}
        self.arrival: dict[str, list] = {k: [] for k in ("row", "time_s", "pos_m", "vel_mps")}
        self.landed_row = np.zeros(lay.rows, bool)
        self.prev_rows = np.zeros(0, int)
        self.prev_pos = np.zeros((0, 3))
        self.prev_vel = np.zeros((0, 3))
        self.records: dict[str, list] = {k: [] for k in (
            "time_s", "kinetic_energy_J", "max_speed_mps", "in_hopper", "mass_in_hopper_kg",
            "awake_trees", "contacts", "hopper_wall_s", "unit_wall_s", "unit_active")}
        self._next_record = 0.0
        self._next_gen_try = 0
        self.wall = {"hopper_step_s": 0.0, "hopper_other_s": 0.0}
        self.phase_marks: dict = {}
        self.hopper_steps = 0
        self.max_insert_nudge_m = 0.0
        self.insert_overlaps = 0
        self.stepper = None
        self._skipped = False
        self.skipped_s = 0.0
        self.cache_dir = fill_cache.cache_dir(cache_dir)
        self.fill: dict | None = None
        """summary.json's ``fill``: whether the fill came from the cache, and its key (None: no cache)."""

    # -- wiring ----------------------------------------------------------------

    @property
    def spreading_start_s(self) -> float:
        """Material reaches the discs once the baffle opens."""
        return spreading_start_s(self.config)

    def releases(self) -> FeedPlan:
        """Nothing for the stepper to release: the hopper places its parcels itself."""
        return FeedPlan.empty()

    def event_table(self, config: Config) -> ev.Events:
        """One row per unit parcel the whole fill stands for (``config`` is the hopper's own)."""
        lay, E = self.layout, ev.Events.allocate(self.layout.rows)
        E.diameter_m[:] = self.row_diameter
        E.mass_kg[:] = lay.unit_parcel_mass_kg
        E.count[:] = E.mass_kg / sphere_mass_kg(E.diameter_m, self.config.material.particle_density_kgpm3)
        return E

    def start(self, stepper) -> None:
        """Take over the feed of the full scene's ``stepper``: drive fill, baffle and outlet every round."""
        if stepper.plan.size:
            raise ParameterError("the full scene is fed by its hopper; its feed plan must be empty")
        self.stepper = stepper
        h = self.config.hopper
        # the hopper's shell, with 3 cm above its walls
        half_diag = math.sqrt((h.width_m / 2) ** 2 + (h.depth_m / 2) ** 2 + (h.height_m / 2 + 0.03) ** 2)
        stepper.keep_near(np.array([0.0, 0.0, h.outlet_height_m + h.height_m / 2]), half_diag)
        self.main_baffle_act = stepper.m.actuator("baffle_motor").id
        self.phase_marks["start"] = self._marks()
        stepper.add_round_hook(self._round)

    def outputs(self) -> FeedOutputs:
        """``feed_measured.json`` (:meth:`measurement`), ``feed_landings.npz`` (:meth:`arrivals`)
        and summary.json's ``feed_measured`` entry (:func:`feed_summary`) and ``fill`` entry
        (:attr:`fill`; absent when the cache is off)."""
        measured = self.measurement()
        summary = {"feed_measured": feed_summary(measured)}
        if self.fill is not None:
            summary["fill"] = self.fill
        return FeedOutputs(json_files={"feed_measured.json": measured}, landing_files={ARRIVALS_FILE: self.arrivals()},
                           summary=summary)

    def _marks(self) -> dict:
        s = self.stepper
        return {"perf_s": time.perf_counter(), "unit_mujoco_s": s.wall_mujoco_s, "unit_steps": s.steps,
                "hopper_step_s": self.wall["hopper_step_s"], "hopper_other_s": self.wall["hopper_other_s"],
                "hopper_steps": self.hopper_steps}

    # -- one round ----------------------------------------------------------------

    def _round(self, s, t: float) -> None:
        """Round hook of the full scene's stepper ``s`` at time ``t``."""
        if not self._skipped:
            self._skipped = True
            t = self._fill_alone(t)
        if "open" not in self.phase_marks and t >= self.config.hopper.baffle_open_time_s - 1e-9:
            self.phase_marks["open"] = self._marks()
        self._detect_landings(t)
        w0 = time.perf_counter()
        self._advance_hopper(t)
        w1 = time.perf_counter()
        self._outlet(t)
        self._fall(t)
        s.d.ctrl[self.main_baffle_act] = baffle_schedule(self.config, t)[0]
        slots = s.active_slots()
        self.prev_rows = s.slot_parcel[slots].copy()
        self.prev_pos = s.positions(slots).copy()
        self.prev_vel = s.velocities(slots).copy()
        if t >= self._next_record - 1e-12:
            self._record(t)
            self._next_record += RECORD_INTERVAL_S
        self.wall["hopper_step_s"] += w1 - w0
        self.wall["hopper_other_s"] += time.perf_counter() - w1
        self.phase_marks["end"] = self._marks()

    def _fill_alone(self, t: float) -> float:
        """Run the hopper alone while its baffle is closed, then move the unit's clock on.

        Nothing reaches the unit while the baffle is closed (a parcel that
        leaves is a guard error), so the unit's model would only spin its
        empty discs: the hopper model runs by itself up to the opening and the
        full scene's clock jumps there, its discs turned on by ω·Δt.
        Returns the new time.
        """
        s, h = self.stepper, self.config.hopper
        t_open = min(h.baffle_open_time_s, self.config.run.duration_s)
        rounds = int(math.floor((t_open - t) / (s.interval * s.dt) + 1e-6))
        if rounds <= 0:
            return t
        t_new = t + rounds * s.interval * s.dt
        if self.cache_dir is None:
            self._fill_until(t, t_new, s.interval * s.dt)
        else:
            key, _ = fill_cache.fill_key(self.config, start_s=t, round_s=s.interval * s.dt, end_s=t_new)
            state = fill_cache.load(self.cache_dir, key)
            cached = state is not None
            if not cached:
                with fill_cache.locked(self.cache_dir, key):
                    state = fill_cache.load(self.cache_dir, key)  # another worker may have just made it
                    cached = state is not None
                    if not cached:
                        self._fill_until(t, t_new, s.interval * s.dt)
                        fill_cache.store(self.cache_dir, key, self._fill_state())
            if cached:
                self._restore_fill(state)
            self.fill = {"cached": cached, "key": key, "dir": str(self.cache_dir)}
        self.skipped_s = t_new - s.d.time
        s.skip_to(t_new)
        return t_new

    def _fill_until(self, t: float, t_new: float, round_s: float) -> None:
        """Step the hopper alone from ``t`` to ``t_new`` in rounds of ``round_s`` (s), baffle closed."""
        next_record = t
        while self.data.time < t_new - 0.5 * self.model.opt.timestep:
            t_h = min(self.data.time + max(round_s, self.model.opt.timestep), t_new)
            w0 = time.perf_counter()
            self._advance_hopper(t_h)
            self.wall["hopper_step_s"] += time.perf_counter() - w0
            self._outlet(t_h)
            if self.left_while_closed:
                raise GuardError("hopper_leak", t_h, f"{self.left_while_closed} hopper parcel(s) left the hopper "
                                 f"while the baffle was closed")
            if t_h >= next_record - 1e-12:
                self._record(t_h)
                next_record += RECORD_INTERVAL_S
        self._next_record = next_record

    # Everything the fill changes: the hopper's MjData whole (with its contacts and sleep
    # state, which the next step and the belt read), the gravity compensation of parked
    # parcels, the draws' state and the bookkeeping. Not ``wall`` and ``hopper_steps``: a
    # run's cost is what it spent, so a cached fill's phase costs ~0 (its hopper_records'
    # rows keep the wall times of the run that computed it).
    _FILL_FIELDS = ("n_generated", "in_hopper", "conversion_time", "escaped", "left_while_closed",
                    "records", "_next_record")

    def _fill_state(self) -> dict:
        """The filled hopper's state, for :mod:`spreader_mj.sim.fill_cache`."""
        return {"data": fill_cache.freeze_data(self.data), "body_gravcomp": self.model.body_gravcomp.copy(),
                "rng": self.rng.bit_generator.state, **{k: getattr(self, k) for k in self._FILL_FIELDS}}

    def _restore_fill(self, state: dict) -> None:
        """Continue from a cached :meth:`_fill_state` (the model is rebuilt from the same key)."""
        self.data = fill_cache.thaw_data(state["data"])
        self.model.body_gravcomp[:] = state["body_gravcomp"]
        self.rng.bit_generator.state = state["rng"]
        for k in self._FILL_FIELDS:
            setattr(self, k, state[k])

    def _advance_hopper(self, t: float) -> None:
        m, d, h = self.model, self.data, self.config.hopper
        dt = m.opt.timestep
        while d.time < t - 0.5 * dt:
            self._generate(d.time)
            q, v = baffle_schedule(self.config, d.time)
            d.ctrl[self.baffle_act] = q
            if v > 0:  # prescribed while opening (this also wakes the pile)
                d.qpos[self.slide_q], d.qvel[self.slide_v] = q, v
            if h.conveyor_speed_mps > 0:
                self._belt()
            try:
                mujoco.mj_step(m, d)
            except ValueError as exc:  # MuJoCo's engine errors; only the arena's is expected
                why = _arena_error(exc, arena_bytes=m.narena, bodies=m.nbody)
                if why is None:
                    raise
                raise GuardError("hopper_memory", float(d.time), why) from None
            self.hopper_steps += 1
        for warning in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                        mujoco.mjtWarning.mjWARN_BADQACC):
            if d.warning[warning].number:
                raise GuardError("non_finite", t, f"the hopper model went unstable ({warning.name}); "
                                 f"lower hopper.timestep_s or raise hopper.contact_timeconst_s")

    def _generate(self, t: float) -> None:
        lay, h = self.layout, self.config.hopper
        if self.n_generated >= lay.generated or self.gen_time[self.n_generated] > t:
            return
        d, r = self.data, self.r_h
        wx, wy = h.width_m / 2 - r - 1e-3, h.depth_m / 2 - r - 1e-3
        top = lay.top_z_m
        active = np.flatnonzero(self.in_hopper)
        pos = d.qpos[self.qadr[active, None] + np.arange(3)]
        near = pos[pos[:, 2] > top - 6 * r]
        while self.n_generated < lay.generated and self.gen_time[self.n_generated] <= t:
            i = self.n_generated
            for _ in range(30):
                p = np.array([self.rng.uniform(-wx, wx), self.rng.uniform(-wy, wy),
                              self.rng.uniform(top - 3 * r, top - r)])
                if not len(near) or np.min(np.sum((near - p) ** 2, axis=1)) > (2 * r + 1e-3) ** 2:
                    break
            else:
                if t - self.gen_time[i] > MAX_GENERATION_DELAY_S:
                    raise GuardError("hopper_full", t, f"no free place for hopper parcel {i} in the "
                                     f"generation layer for {t - self.gen_time[i]:.3f} s: the hopper is full; "
                                     f"enlarge it (hopper.height_m, width_m, depth_m) or fill less")
                return
            b = self.body[i]
            self.model.body_gravcomp[b] = 0.0
            d.qpos[self.qadr[i]:self.qadr[i] + 7] = (*p, 1.0, 0.0, 0.0, 0.0)
            d.qvel[self.vadr[i]:self.vadr[i] + 6] = (0.0, 0.0, -GENERATION_SPEED_MPS, 0.0, 0.0, 0.0)
            self.in_hopper[i] = True
            near = np.vstack([near, p])
            self.n_generated += 1

    def _belt(self) -> None:
        """Conveyor: belt friction μ·N along −y (toward the baffle's open end) on parcels on the floor or baffle."""
        d, h = self.data, self.config.hopper
        d.xfrc_applied[self.body, :2] = 0.0
        n = d.ncon
        if not n:
            return
        geom = d.contact.geom[:n]
        on_floor = self.floor_geom[geom[:, 0]] | self.floor_geom[geom[:, 1]]
        part = np.maximum(self.geom_to_parcel[geom[:, 0]], self.geom_to_parcel[geom[:, 1]])
        sel = np.flatnonzero(on_floor & (part >= 0) & (d.contact.efc_address[:n] >= 0))
        if not len(sel):
            return
        i = part[sel]
        fn = np.maximum(d.efc_force[d.contact.efc_address[:n][sel]], 0.0)
        v_belt = np.array([0.0, -h.conveyor_speed_mps])
        slip = v_belt - d.qvel[self.vadr[i, None] + np.arange(2)]
        mag = np.maximum(np.linalg.norm(slip, axis=1), BELT_SLIP_MPS)
        force = (self.config.contact.steel_friction * fn / mag)[:, None] * slip
        np.add.at(d.xfrc_applied, (self.body[i][:, None], np.arange(2)[None, :]), force)

    def _outlet(self, t: float) -> None:
        """Hopper parcels below the conversion plane become falling unit parcels; escapes are lost."""
        lay, h, d = self.layout, self.config.hopper, self.data
        active = np.flatnonzero(self.in_hopper)
        if not len(active):
            return
        pos = d.qpos[self.qadr[active, None] + np.arange(3)]
        out = pos[:, 2] < lay.conversion_z_m
        wx, wy = h.width_m / 2 + 0.05, h.depth_m / 2 + 0.05
        escaped = ~out & ((np.abs(pos[:, 0]) > wx) | (np.abs(pos[:, 1]) > wy) | (pos[:, 2] > lay.top_z_m + 1.0))
        if t < h.baffle_open_time_s:
            self.left_while_closed += int(out.sum() + escaped.sum())
        if escaped.any():
            ids = active[escaped]
            self.escaped[ids] = True
            if self.stepper is not None:
                for i in ids:
                    self.stepper.events.state[self._rows(i)] = ev.LOST
            self._park(ids)
        if out.any():
            ids = active[out]
            vel = d.qvel[self.vadr[ids, None] + np.arange(3)]
            self.conversion_time[ids] = t
            if self.stepper is not None:
                self._convert(t, ids, pos[out], vel)
            self._park(ids)

    def _rows(self, i: int) -> np.ndarray:
        k = self.layout.fine_per_parcel
        return np.arange(i * k, (i + 1) * k)

    def _park(self, ids: np.ndarray) -> None:
        d = self.data
        self.in_hopper[ids] = False
        for i in ids:
            q, v = self.qadr[i], self.vadr[i]
            d.qpos[q:q + 7] = (*self.park[i], 1.0, 0.0, 0.0, 0.0)
            d.qvel[v:v + 6] = 0.0
        self.model.body_gravcomp[self.body[ids]] = 1.0
        d.xfrc_applied[self.body[ids]] = 0.0

    def _convert(self, t: float, ids: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> None:
        E = self.stepper.events
        new_rows, new_pos, new_vel = [], [], []
        for i, p, v in zip(ids, pos, vel):
            rows = self._rows(i)
            # k > 1: the siblings side by side across the fall, just clear of each other (along
            # it, drag that differs with size would drive one into the other while no contact acts)
            speed = np.linalg.norm(v)
            fall = v / speed if speed > 1e-9 else np.array([0.0, 0.0, -1.0])
            side = np.cross(fall, self.rng.normal(size=3))
            side /= max(np.linalg.norm(side), 1e-12)
            radii = self.row_diameter[rows] / 2
            # (a parcel radius apart: touching siblings of very different sizes entered MuJoCo in
            # contact and flung the small one off at 60-90 m/s, measured)
            across = np.concatenate([[0.0], np.cumsum(radii[:-1] + radii[1:] + self.r_h)])
            across -= across.mean()
            for j, row in enumerate(rows):
                new_rows.append(row)
                new_pos.append(p + side * across[j])
                new_vel.append(v)
        rows = np.asarray(new_rows, int)
        p = np.asarray(new_pos, float).reshape(-1, 3)
        r = self.row_diameter[rows] / 2
        others = np.vstack([self.fall_pos, p])
        others_r = np.concatenate([self.row_diameter[self.fall_row] / 2, r])
        for a in range(len(rows)):  # nudge new ones clear of every falling parcel (best effort)
            me = len(self.fall_row) + a
            p[a], _ = self._clear(p[a], r[a], np.delete(others, me, axis=0), np.delete(others_r, me))
            others[me] = p[a]
        E.state[rows] = ev.ON_UNIT
        E.feed_time_s[rows] = t
        self.fall_row = np.concatenate([self.fall_row, rows])
        self.fall_pos = np.vstack([self.fall_pos, p])
        self.fall_vel = np.vstack([self.fall_vel, np.asarray(new_vel, float).reshape(-1, 3)])

    @staticmethod
    def _clear(p: np.ndarray, r: float, others: np.ndarray, others_r: np.ndarray,
               iters: int = 8) -> tuple[np.ndarray, bool]:
        """``p`` moved (by the least overlap, repeatedly) until the sphere overlaps none of ``others``.

        Returns (position, cleared); ``cleared`` is False when ``iters`` moves did not suffice.
        """
        for _ in range(iters):
            if not len(others):
                return p, True
            gap = np.linalg.norm(others - p, axis=1) - (others_r + r + 2e-4)
            j = int(np.argmin(gap))
            if gap[j] >= 0:
                return p, True
            away = p - others[j]
            norm = np.linalg.norm(away)
            away = away / norm if norm > 1e-12 else np.array([0.0, 1.0, 0.0])
            p = p + away * (-gap[j] + 1e-4)
        if not len(others):
            return p, True
        return p, bool(np.all(np.linalg.norm(others - p, axis=1) >= others_r + r))

    def _distance_to_unit(self, pos: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Distance from each sphere to the nearer disc's bladed volume (a cylinder R × blade height)."""
        out = np.full(len(pos), np.inf)
        R, t_d = self.config.geometry.disc_radius_m, self.config.geometry.disc_thickness_m
        for c, ax in zip(self.centres, self.axes):
            rel = pos - c
            a = rel @ ax[0]
            rho = np.linalg.norm(rel - a[:, None] * ax[0], axis=1)
            d_rad = np.maximum(rho - R, 0.0)
            d_ax = np.maximum(np.maximum(a - self.h_b, -t_d - a), 0.0)
            out = np.minimum(out, np.hypot(d_rad, d_ax) - radius)
        return out

    def _fall(self, t: float) -> None:
        """Carry falling unit parcels to ``t``; insert those near a disc into MuJoCo, land the rest."""
        if not len(self.fall_row):
            return
        s, E = self.stepper, self.stepper.events
        dt = s.interval * s.dt
        diam = self.row_diameter[self.fall_row]
        omega = np.zeros_like(self.fall_vel) if self.flight.magnus else None
        # Parcels converted this round are at time t already; the rest move one round.
        moving = E.feed_time_s[self.fall_row] < t - 1e-12
        if moving.any():
            p, v = flight_step(self.flight, self.fall_pos[moving], self.fall_vel[moving], diam[moving],
                               self.config.material.particle_density_kgpm3, dt,
                               omega[moving] if omega is not None else None)
            self.fall_pos[moving], self.fall_vel[moving] = p, v
        r = diam / 2
        dist = self._distance_to_unit(self.fall_pos, r)
        near = dist < INSERT_MARGIN_M
        down = (self.fall_pos[:, 2] - r <= self.ground_z) & ~near
        if down.any():
            rows = self.fall_row[down]
            E.land_time_s[rows] = t
            E.land_pos_m[rows] = self.fall_pos[down]
            E.land_pos_m[rows, 2] = self.ground_z
            E.state[rows] = ev.LANDED
        if near.any():
            active = s.active_slots()
            others = s.positions(active)
            others_r = s.radius[active]
            for a in np.flatnonzero(near):
                row = int(self.fall_row[a])
                p0 = self.fall_pos[a]
                p, cleared = self._clear(p0, r[a], others, others_r)
                if not cleared:
                    if dist[a] > INSERT_MARGIN_M / 3:
                        near[a] = False  # no room yet: fall on one more round outside MuJoCo
                        continue
                    self.insert_overlaps += 1  # about to reach the unit: in it goes, overlapping
                self.max_insert_nudge_m = max(self.max_insert_nudge_m, float(np.linalg.norm(p - p0)))
                # fed when it left the hopper
                s.adopt(row, pos=p, vel=self.fall_vel[a], size_class=int(self.row_class[row]),
                        feed_time_s=E.feed_time_s[row])
                for key, value in zip(self.arrival, (row, t, p.tolist(), self.fall_vel[a].tolist())):
                    self.arrival[key].append(value)
                others = np.vstack([others, p])
                others_r = np.append(others_r, r[a])
        keep = ~(near | down)
        self.fall_row, self.fall_pos, self.fall_vel = self.fall_row[keep], self.fall_pos[keep], self.fall_vel[keep]

    def _detect_landings(self, t: float) -> None:
        """First contacts with the unit since the last round, recorded with the state before them.

        The Stepper sets ``first_contact_time_s`` (from MuJoCo's contacts at a
        round, or from a kick within the unit's reach between rounds); this
        records where and how fast each parcel was one round before it.
        """
        if not len(self.prev_rows):
            return
        E = self.stepper.events
        rows = self.prev_rows
        fresh = np.isfinite(E.first_contact_time_s[rows]) & ~self.landed_row[rows]
        if not fresh.any():
            return
        rows = rows[fresh]
        pos, vel = self.prev_pos[fresh], self.prev_vel[fresh]
        disc = np.where(np.linalg.norm(pos - self.centres[0], axis=1)
                        <= np.linalg.norm(pos - self.centres[1], axis=1), 1, -1)
        self.landed_row[rows] = True
        L = self.landing
        L["row"].extend(rows.tolist())
        L["time_s"].extend(E.first_contact_time_s[rows].tolist())
        L["disc"].extend(disc.tolist())
        L["pos_m"].extend(pos.tolist())
        L["vel_mps"].extend(vel.tolist())

    def _record(self, t: float) -> None:
        d, lay = self.data, self.layout
        active = np.flatnonzero(self.in_hopper)
        v = d.qvel[self.vadr[active, None] + np.arange(6)] if len(active) else np.zeros((0, 6))
        ke = 0.5 * lay.parcel_mass_kg * float(np.sum(v[:, :3] ** 2)) + 0.5 * self.inertia * float(np.sum(v[:, 3:] ** 2))
        R = self.records
        R["time_s"].append(t)
        R["kinetic_energy_J"].append(ke)
        R["max_speed_mps"].append(float(np.linalg.norm(v[:, :3], axis=1).max()) if len(active) else 0.0)
        R["in_hopper"].append(int(len(active)))
        R["mass_in_hopper_kg"].append(len(active) * lay.parcel_mass_kg)
        R["awake_trees"].append(int(d.ntree_awake))
        R["contacts"].append(int(d.ncon))
        R["hopper_wall_s"].append(self.wall["hopper_step_s"] + self.wall["hopper_other_s"])
        R["unit_wall_s"].append(self.stepper.wall_mujoco_s if self.stepper is not None else 0.0)
        R["unit_active"].append(int(len(self.stepper.active_slots())) if self.stepper is not None else 0)

    # -- results ------------------------------------------------------------------

    def landing_records(self) -> dict:
        """Landing records as arrays, with face coordinates in each landing disc's axes."""
        L = self.landing
        n = len(L["row"])
        rec = {"row": np.asarray(L["row"], int), "time_s": np.asarray(L["time_s"], float),
               "disc": np.asarray(L["disc"], int), "pos_m": np.asarray(L["pos_m"], float).reshape(n, 3),
               "vel_mps": np.asarray(L["vel_mps"], float).reshape(n, 3)}
        which = (rec["disc"] == -1).astype(int)
        rel = rec["pos_m"] - self.centres[which]
        ax = self.axes[which]
        x, y, z = (np.einsum("ij,ij->i", rel, ax[:, k]) for k in range(3))
        rec["height_m"] = x
        rec["face_zprime_m"] = z
        rec["face_negyprime_m"] = -y
        rec["radius_m"] = np.hypot(z, y)
        rec["phi_deg"] = np.degrees(np.arctan2(-y, z)) % 360.0
        rec["vel_disc_mps"] = np.einsum("aij,aj->ai", ax, rec["vel_mps"]).reshape(n, 3)
        rec["diameter_m"] = self.row_diameter[rec["row"]]
        rec["mass_kg"] = np.full(n, self.layout.unit_parcel_mass_kg)
        return rec

    def flow_series(self, t_end: float) -> dict:
        """Outlet mass flow per :data:`FLOW_BIN_S` bin from t = 0 to ``t_end``, and the hopper's hold."""
        n_bins = max(int(math.ceil(t_end / FLOW_BIN_S - 1e-9)), 1)
        edges = np.arange(n_bins + 1) * FLOW_BIN_S
        done = np.isfinite(self.conversion_time)
        counts, _ = np.histogram(self.conversion_time[done], bins=edges)
        flow = counts * self.layout.parcel_mass_kg / FLOW_BIN_S
        centres = edges[:-1] + FLOW_BIN_S / 2
        rt = np.asarray(self.records["time_s"])
        hold = np.asarray(self.records["mass_in_hopper_kg"])
        hold_at = np.interp(centres, rt, hold) if len(rt) else np.zeros(n_bins)
        return {"time_s": centres, "flow_kgps": flow, "hold_kg": hold_at}

    def mass_balance(self) -> dict:
        """Where the generated mass is (kg), from the event rows; the parts sum to ``generated``."""
        E = self.stepper.events
        m = self.layout.unit_parcel_mass_kg
        k = self.layout.fine_per_parcel
        generated_rows = np.zeros(len(E), bool)
        generated_rows[: self.n_generated * k] = True
        st = E.state
        touched = np.isfinite(E.first_contact_time_s)
        thrown = np.isfinite(E.exit_time_s) & touched  # as summary.py: left the rim after touching the unit
        parts = {
            "in_hopper": generated_rows & (st == ev.PENDING),
            "falling": (st == ev.ON_UNIT) & ~touched,
            "on_unit": (st == ev.ON_UNIT) & touched & ~thrown,
            "thrown": thrown & (st != ev.LOST) & (st != ev.REMOVED),
            "missed_unit": ~touched & ((st == ev.AIRBORNE) | (st == ev.LANDED)),
            "dropped_off_unit": touched & ~thrown & ((st == ev.AIRBORNE) | (st == ev.LANDED)),
            "removed": st == ev.REMOVED,
            "lost": st == ev.LOST,
        }
        out = {"generated": float(generated_rows.sum() * m)}
        out.update({key: float(mask.sum() * m) for key, mask in parts.items()})
        out["accounted"] = float(sum(out[key] for key in parts))
        out["landed_on_ground"] = float(((st == ev.LANDED)).sum() * m)
        return out

    def run_alone(self, t_end: float, *, round_s: float = 1e-3) -> dict:
        """Run the hopper by itself (no unit) until ``t_end``: fill, settle, open, discharge.

        Parcels that leave through the outlet are counted and removed. Returns
        :meth:`hopper_measurement`. For tests and benchmarks of the pile alone.
        """
        if self.stepper is not None:
            raise RuntimeError("this hopper is attached to a full-scene run")
        t = float(self.data.time)
        while t < t_end - 1e-12:
            t = min(t + round_s, t_end)
            w0 = time.perf_counter()
            self._advance_hopper(t)
            w1 = time.perf_counter()
            self._outlet(t)
            self.wall["hopper_step_s"] += w1 - w0
            self.wall["hopper_other_s"] += time.perf_counter() - w1
            if t >= self._next_record - 1e-12:
                self._record(t)
                self._next_record += RECORD_INTERVAL_S
        return json_clean(self.hopper_measurement(t_end))

    def hopper_measurement(self, t_end: float) -> dict:
        """The hopper's part of the measurement: outlet flow, steady window, settling, cost."""
        cfg, lay, h = self.config, self.layout, self.config.hopper
        flow = self.flow_series(t_end)
        start, end = steady_window(flow["time_s"], flow["flow_kgps"], flow["hold_kg"], cfg)
        inside = (flow["time_s"] - FLOW_BIN_S / 2 >= start - 1e-9) & (flow["time_s"] + FLOW_BIN_S / 2 <= end + 1e-9)
        f = flow["flow_kgps"][inside]
        steady = {"start_s": start, "end_s": end, "bins": int(inside.sum()),
                  "flow_kgps_mean": float(f.mean()) if len(f) else None,
                  "flow_kgps_std": float(f.std()) if len(f) else None,
                  "flow_kgps_first_half": float(f[: len(f) // 2].mean()) if len(f) >= 2 else None,
                  "flow_kgps_second_half": float(f[len(f) // 2:].mean()) if len(f) >= 2 else None}
        rt = np.asarray(self.records["time_s"])
        ke = np.asarray(self.records["kinetic_energy_J"])
        closed = rt < h.baffle_open_time_s
        settle = {
            "left_while_closed": int(self.left_while_closed),
            "escaped": int(self.escaped.sum()),
            "kinetic_energy_J_at_opening": float(ke[closed][-1]) if closed.any() else None,
            "max_speed_mps_at_opening": float(np.asarray(self.records["max_speed_mps"])[closed][-1]) if closed.any() else None,
            "awake_trees_at_opening": int(np.asarray(self.records["awake_trees"])[closed][-1]) if closed.any() else None,
        }
        out = {
            "definitions": DEFINITIONS,
            "hopper": dataclasses.asdict(h),
            "layout": dataclasses.asdict(lay),
            "expected_outlet_flow_kgps_beverloo": expected_outlet_flow_kgps(cfg),
            "outlet_flow": {"bin_s": FLOW_BIN_S, "time_s": flow["time_s"].tolist(),
                            "flow_kgps": flow["flow_kgps"].tolist(), "hold_kg": flow["hold_kg"].tolist()},
            "steady": steady,
            "settle": settle,
            "hopper_records": {k: list(v) for k, v in self.records.items()},
            "generated_kg": self.n_generated * lay.parcel_mass_kg,
            "through_outlet_kg": float(np.isfinite(self.conversion_time).sum() * lay.parcel_mass_kg),
            "in_hopper_kg": float(self.in_hopper.sum() * lay.parcel_mass_kg),
            "escaped_kg": float(self.escaped.sum() * lay.parcel_mass_kg),
            "cost": {"hopper_steps": self.hopper_steps, "hopper_step_wall_s": self.wall["hopper_step_s"],
                     "hopper_other_wall_s": self.wall["hopper_other_s"], "phases": {}},
        }
        return out

    def _window(self, times: np.ndarray, start: float, end: float, t_end: float) -> tuple[np.ndarray, str, float]:
        """Records of the steady window [start, end), or all when it holds fewer than 20.

        Returns (mask over ``times``, "steady" or "all", the window's length in seconds).
        """
        inside = (times >= start) & (times < end)
        if inside.sum() >= 20:
            return inside, "steady", end - start
        return np.ones(len(times), bool), "all", max(t_end - self.config.hopper.baffle_open_time_s, 1e-9)

    def arrivals(self) -> LandingSet:
        """The feed's arrival states at the unit (a landing set, :mod:`spreader_mj.config.landings`).

        Each is a unit parcel's state when it entered MuJoCo from its ballistic
        fall (within :data:`INSERT_MARGIN_M` of a disc's bladed volume), in the
        axes of the nearer disc, timed from the baffle's opening (spreading
        start). Every arrival of the run; ``window_s`` is the window of the
        landing statistics (the steady window, or the whole run when that
        holds fewer than 20), on the same clock.
        """
        t_end = float(self.stepper.d.time)
        steady = self.hopper_measurement(t_end)["steady"]
        A = self.arrival
        n = len(A["row"])
        row = np.asarray(A["row"], int)
        time_s = np.asarray(A["time_s"], float)
        pos = np.asarray(A["pos_m"], float).reshape(n, 3)
        vel = np.asarray(A["vel_mps"], float).reshape(n, 3)
        which = np.argmin(np.linalg.norm(pos[:, None] - self.centres[None], axis=2), axis=1) if n else row
        ax = self.axes[which]
        t0 = self.config.hopper.baffle_open_time_s
        label = self._window(time_s, steady["start_s"], steady["end_s"], t_end)[1]
        window = np.array([steady["start_s"], steady["end_s"]] if label == "steady" else [t0, t_end]) - t0
        return LandingSet(pos_disc_m=np.einsum("aij,aj->ai", ax, pos - self.centres[which]).reshape(n, 3),
                          vel_disc_mps=np.einsum("aij,aj->ai", ax, vel).reshape(n, 3),
                          disc=np.asarray(self.sides)[which].astype(int), diameter_m=self.row_diameter[row],
                          mass_kg=np.full(n, self.layout.unit_parcel_mass_kg), time_s=time_s - t0,
                          window_s=window)

    def measurement(self) -> dict:
        """Everything measured, as plain JSON-ready values (``feed_measured.json``)."""
        cfg, lay = self.config, self.layout
        s = self.stepper
        t_end = float(s.d.time)
        out = self.hopper_measurement(t_end)
        start, end = out["steady"]["start_s"], out["steady"]["end_s"]
        rec = self.landing_records()
        use, window, window_s = self._window(rec["time_s"], start, end, t_end)
        per_disc = {}
        for side, name in ((1, "px"), (-1, "nx")):
            rows = np.flatnonzero(use & (rec["disc"] == side))
            per_disc[name] = landing_stats(rec, rows)
        pooled = landing_stats(rec, np.flatnonzero(use))
        onto_unit_kgps = float(use.sum() * lay.unit_parcel_mass_kg / window_s)
        arrivals = self.arrivals()
        steady_arrivals = arrivals.steady()
        marks = self.phase_marks
        cost = out["cost"]
        if "start" in marks and "end" in marks:
            bounds = [("fill", "start", "open" if "open" in marks else "end")]
            if "open" in marks:
                bounds.append(("throw", "open", "end"))
            for label, a, b in bounds:
                A, B = marks[a], marks[b]
                cost["phases"][label] = {
                    "loop_wall_s": B["perf_s"] - A["perf_s"],
                    "unit_mujoco_wall_s": B["unit_mujoco_s"] - A["unit_mujoco_s"],
                    "unit_steps": B["unit_steps"] - A["unit_steps"],
                    "hopper_mujoco_wall_s": B["hopper_step_s"] - A["hopper_step_s"],
                    "hopper_other_wall_s": B["hopper_other_s"] - A["hopper_other_s"],
                    "hopper_steps": B["hopper_steps"] - A["hopper_steps"]}
        out.update({
            "onto_unit_kgps": onto_unit_kgps,
            "landing": {"window": window, "both": pooled, **per_disc},
            "arrivals": {"file": ARRIVALS_FILE, "states": arrivals.size,
                         "window_after_opening_s": arrivals.window_s.tolist(), "window_states": steady_arrivals.size,
                         "window_per_disc": {name: int(np.sum(steady_arrivals.disc == side))
                                             for side, name in ((1, "px"), (-1, "nx"))},
                         "window_kgps": float(steady_arrivals.mass_kg.sum() / np.diff(arrivals.window_s)[0])},
            "landing_records": {k: np.asarray(v).tolist() for k, v in rec.items()},
            "mass_balance_kg": self.mass_balance(),
            "max_insert_nudge_m": self.max_insert_nudge_m,
            "insert_overlaps": self.insert_overlaps,
            "unit_idle_skipped_s": self.skipped_s,
        })
        try:
            out["feed_settings"] = feed_settings(out, cfg)
        except ValueError:
            out["feed_settings"] = None
        return json_clean(out)


DEFINITIONS = {
    "outlet_flow": ("Mass of hopper parcels crossing the conversion plane (one parcel radius, or the largest "
                    "unit parcel's radius, below the baffle) per bin, divided by the bin width."),
    "steady": ("Outlet flow over whole bins inside [start_s, end_s): from 0.2 s after the baffle is fully open "
               "until the end of the run or until the hopper holds less than 15 % of its fullest mass."),
    "onto_unit_kgps": "Mass reaching the unit (first contact) per second inside the steady window, both discs.",
    "landing": ("Each unit parcel's state one bookkeeping round (<= guard_interval_steps steps) before its first "
                "contact with the unit, in the axes of the nearer disc: phi from z' toward -y on the face (SPEC "
                "§5), radius and centroid in the face plane, height of the centre above the face (x'), velocity "
                "(world and x' y' z'; normal speed = -v.x'); the landing point is the circular mean phi and mean "
                "radius. Mass-weighted. Inside the steady window when it "
                "holds >= 20 landings, else all."),
    "mass_balance_kg": ("generated = in_hopper + falling (left the hopper, not yet touched the unit) + on_unit "
                        "(touched, not yet exited) + thrown (exited the rim) + missed_unit (never exited: fell "
                        "past or off the discs) + removed (taken out by a guard: summary.json's "
                        "removals) + lost (left the hopper other than through the outlet)."),
    "settle": ("left_while_closed counts hopper parcels that crossed the conversion plane or escaped before the "
               "baffle opened; kinetic energy is translational + rotational of all hopper parcels."),
}


# -- the feed of the cheap scenes -------------------------------------------------

def feed_settings(measured: dict, config: Config | None = None, *, disc: str = "both") -> dict:
    """``[feed]`` values that make an inlet of the ``single``/``dual`` scenes feed like the measurement.

    From the landing statistics (``disc`` = "both", "px" or "nx"):
    ``feed_phi_deg``, ``feed_radius_m`` = the mean landing angle and radius;
    ``feed_spread_m`` = √3 × the rms of the radial and tangential (arc)
    standard deviations (the inlet's square patch of that half-width has the
    same spread; it cannot take the landings' arc shape), at most what keeps
    the patch on the face (inside the rim less the largest sphere's radius,
    not across the centre); ``inlet_gap_m`` = median gap between sphere and face at landing,
    ``inlet_height_m`` = 0 (the plane at that gap, which the statistics describe);
    ``inlet_velocity_mps`` = the mean landing velocity (``vel_disc_mps_mean``)
    in world axes as on the +x disc (the inlet mirrors it onto the −x disc);
    ``feed_rate_kgps`` = the mass reaching the unit per second (both discs);
    ``parcels_per_second`` such that a parcel carries the full run's parcel mass;
    ``landings_file`` = "" (the release box, not the default landing set).
    """
    stats = (measured.get("landing") or {}).get(disc)
    if not stats:
        raise ValueError(f"no landings on disc '{disc}' in the measurement: nothing reached the unit")
    unit_mass = measured["layout"]["unit_parcel_mass_kg"]
    rate = measured.get("onto_unit_kgps") or 0.0
    if disc != "both":
        both = measured["landing"]["both"]
        rate = 2 * rate * stats["mass_kg"] / both["mass_kg"]
    spread = math.sqrt(3.0) * math.sqrt((stats["spread_radial_m_std"] ** 2 + stats["spread_tangential_m_std"] ** 2) / 2)
    blade = config.geometry.blade_height_m if config is not None else 0.06
    rim = config.geometry.disc_radius_m if config is not None else 0.25
    tilt = math.radians(config.geometry.disc_tilt_deg if config is not None else 75.0)
    # rows of the axes are x′, y′, z′ in world: local @ axes is the world vector (+x disc)
    velocity = np.asarray(stats["vel_disc_mps_mean"], float) @ frames.disc_axes(side=1, tilt_rad=tilt)
    largest = max(config.material.size_classes_mm) / 2000 if config is not None else 0.0125
    # keep the square patch on the face: no release beyond the rim or across the centre
    spread = min(spread, rim - stats["radius_m_mean"] - largest, stats["radius_m_mean"])
    out = {
        "landings_file": "",
        "feed_phi_deg": round(stats["phi_deg_mean"], 3),
        "feed_radius_m": round(stats["radius_m_mean"], 5),
        "feed_spread_m": round(spread, 5),
        "inlet_gap_m": round(float(np.clip(stats["gap_to_face_m_median"], 0.001, blade)), 5),
        "inlet_height_m": 0.0,
        "inlet_velocity_mps": [round(float(v), 4) for v in velocity],
    }
    if rate > 0:
        out["feed_rate_kgps"] = round(rate, 5)
        out["parcels_per_second"] = round(rate / 2 / unit_mass, 3)
    return out


def resampled_feed_settings(measured: dict, landings_file: str, *, disc: str = "both",
                            timing: str = "steady") -> dict:
    """``[feed]`` values of an inlet that resamples the measured arrival states (``feed.landings_file``).

    ``feed_rate_kgps`` is the mass arriving at the unit per second (both
    discs; the arrival states' steady window, :meth:`HopperRun.arrivals`) —
    the mass entering the unit's model, including what then falls past the
    discs, as the resampled inlet releases it there; ``disc`` = "px" or "nx"
    doubles that disc's share (its states then feed both discs).
    ``parcels_per_second`` keeps the full run's parcel mass; ``timing`` is
    ``feed.landings_timing`` ("measured" replays the set: the rate then only
    sets that mass).
    """
    arrivals = measured.get("arrivals") or {}
    states = arrivals.get("window_states") or 0
    if not states or (disc != "both" and not arrivals["window_per_disc"][disc]):
        raise ValueError(f"no arrival states on disc '{disc}' in the measurement: nothing reached the unit")
    rate = arrivals["window_kgps"]
    if disc != "both":
        rate = 2 * rate * arrivals["window_per_disc"][disc] / states
    unit_mass = measured["layout"]["unit_parcel_mass_kg"]
    return {"landings_file": landings_file, "landings_timing": timing, "feed_rate_kgps": round(rate, 5),
            "parcels_per_second": round(rate / 2 / unit_mass, 6)}


def feed_summary(measured: dict) -> dict:
    """The ``feed_measured`` entry of summary.json: the headline figures of a measurement."""
    landing = measured.get("landing") or {}

    def brief(stats):
        if not stats:
            return None
        return {k: stats[k] for k in ("parcels", "mass_kg", "phi_deg_mean", "radius_m_mean",
                                      "phi_deg_p10_p50_p90", "spread_radial_m_std", "spread_tangential_m_std",
                                      "speed_mps_mean", "normal_speed_mps_mean")}

    return {
        "steady_outlet_flow_kgps": measured["steady"]["flow_kgps_mean"],
        "steady_outlet_flow_std_kgps": measured["steady"]["flow_kgps_std"],
        "steady_window_s": [measured["steady"]["start_s"], measured["steady"]["end_s"]],
        "onto_unit_kgps": measured.get("onto_unit_kgps"),
        "landing": {k: brief(landing.get(k)) for k in ("both", "px", "nx")},
        "settle": measured["settle"],
        "mass_balance_kg": measured["mass_balance_kg"],
        "feed_settings": measured.get("feed_settings"),
        "cost": measured["cost"],
        "file": "feed_measured.json",
        "definitions": {k: DEFINITIONS[k] for k in ("steady", "landing", "mass_balance_kg")},
    }


def feed_settings_toml(settings: dict, *, source: str = "") -> str:
    """TOML text of a ``[feed]`` section."""
    header = ("# [feed] of the single/dual scenes, measured on the full machine" + (f" ({source})" if source else "")
              + "\n# `spreader-mj run --scene dual --config THIS_FILE` feeds the cheap scene like it\n\n")
    return header + tomli_w.dumps({"feed": json_clean(settings)})
