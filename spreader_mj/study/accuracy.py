r"""Numerical error of the MuJoCo scenes against the reference, and against run time.

Two measurements (issue 4; the study is ``spreader-mj accuracy``, the write-up
``docs/accuracy.md``):

1. **One particle on one blade** (scene ``particle``) against the reference
   solution of :mod:`spreader_mj.study.reference`: the same start, at rest relative to
   blade 0 of the +x disc, and the same figures at exit — time, reason, absolute
   velocity (world), speed, and velocity relative to the blade in the blade axes
   x″ y″ z″.
2. **A small single-disc jet** (scene ``single``, :func:`spreader_mj.sim.simulation.simulate`)
   against the most refined setting of the study: exit speed mean/p5/p95, exit
   direction (elevation, azimuth) percentiles and the fan edge angles.

The particle and the reference's point
--------------------------------------
The reference's point mass moves *in* the blade plane, which contains the root
line through the disc centre. MuJoCo's blade is a 4 mm box centred on that
plane, so its working face is ``t/2`` ahead of it, and the particle's centre is
one radius ρ ahead of the face: ``ρ + t/2 = 6.9 mm`` for the 9.8 mm sphere of
0.4 g. That offset is geometry, not numerical error — the centre's absolute
velocity has an extra ``Ω × (ρ + t/2) n = −ω (ρ + t/2) sin τ z″`` (0.5 m/s,
radially *inward*) at any step size, which lowers the exit speed by ~1.3 % and
turns the direction by ~0.9°. :func:`run_particle` therefore offers three
placements of the blades (``align``):

``"none"``    the model as built (what the simulator throws with);
``"plane"``   every blade moved back along −n by ``ρ + t/2``, so that the
              particle's centre slides in the reference's blade plane: a
              non-rotating (slide-joint) sphere is then dynamically the
              reference's point mass, and every difference is MuJoCo's;
``"face"``    moved back by ``t/2`` only, so that the working face is the
              reference's plane: the free sphere is then the reference's
              sphere of radius ρ (``BladeProblem(particle_radius_m=ρ)``).

The comparison of the numerical error uses ``plane`` (point mass) and ``face``
(free sphere); ``none`` is reported to show the size of the offset.

Start: the reference's contact point at radius ``r0`` along the root line and
``height0`` up the blade plane, at face angle ``phi0``; MuJoCo's centre is at
``r0 z″ + height0 u + (ρ + t/2 − shift) n`` (u up the blade plane, n the
working-side normal), moving with the blade, ``v = Ω × p`` (and spinning with
it, ``ω_s = Ω``, if free). The disc hinge starts at ``θ = −phi0``.

What "exit" means on each side
------------------------------
The reference exits when its contact point reaches the rim (``tip``, r = R) or
the blade's free edge (``top_edge``, s = h_b). For MuJoCo the same crossing is
found on the recorded trajectory (the centre's r and s in the rotating blade
axes, linear between steps): that gives the exit time and the position. The
exit *velocity* is the particle's ballistic velocity after its last contact
with the blade, carried back to the exit time with gravity (drag is off: the
reference has no air). This is what the throw depends on, and it is not the
velocity at the crossing step: MuJoCo's stiff friction makes a sliding sphere
hop along the blade (``docs/contact_calibration.md``), so the last contact may
come millimetres before the tip. The stepper's own exit event (the centre
leaving the sphere of radius R about the disc centre, seen every
``guard_interval_steps``) is reported beside it as ``recorded``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from spreader_mj.sim import events as ev
from spreader_mj.machine import frames
from spreader_mj.sim.feeding import FeedPlan
from spreader_mj.machine.model import build_spec
from spreader_mj.config.files import write_json
from spreader_mj.config.params import Config, to_dict
from spreader_mj.study.reference import BladeProblem, BladeResult, solve_reference
from spreader_mj.sim.guards import GuardError
from spreader_mj.sim.stepping import Stepper
from spreader_mj.study.summary import FRICTION_TIMECONST_STEPS, contact_fingerprint, numerical_error_key

REFERENCE_START = {"r0_m": 0.08, "height0_m": 0.02, "phi0_deg": 95.0}
"""SPEC §5's start: 0.08 m out, 0.02 m up the blade, at the default feed angle."""

SPEED_TOL = 0.01
"""Target of the study: relative exit-speed error."""
ANGLE_TOL_DEG = 0.5
"""Target of the study: exit-direction error (degrees)."""

ALIGNMENTS = ("none", "plane", "face")


@dataclass(frozen=True)
class Setting:
    """One point of the solver study.

    The first five fields make ``summary.numerical_error``'s key. ``friction_steps``
    is the friction time constant in steps (``contact.friction_timeconst_s =
    friction_steps · timestep_s``): 3.5, the calibrated rule, unless the study
    says otherwise (the soft-friction variant, module ``docs/accuracy.md``).
    """

    timestep_s: float = 1e-4
    integrator: str = "implicitfast"
    cone: str = "elliptic"
    solver: str = "Newton"
    speculative: bool = True
    friction_steps: float = FRICTION_TIMECONST_STEPS

    @classmethod
    def of(cls, config: Config) -> "Setting":
        s, c = config.solver, config.contact
        return cls(s.timestep_s, s.integrator, c.cone, s.solver, c.speculative,
                   round(c.friction_timeconst_s / s.timestep_s, 6))

    def key(self) -> str:
        """``summary.numerical_error``'s key for these settings (friction at the calibrated rule)."""
        return numerical_error_key(timestep_s=self.timestep_s, integrator=self.integrator, cone=self.cone,
                                   solver=self.solver, speculative=self.speculative,
                                   friction_steps=self.friction_steps)

    def apply(self, config: Config) -> Config:
        """``config`` with these settings; ``contact.friction_timeconst_s = friction_steps · dt``.

        The bookkeeping round (``guard_interval_steps`` steps: feed, exits, drag
        updates, hand-off) is held at the base config's duration (4 ms by
        default), so that the study varies the integration step and not the
        bookkeeping: 80 steps at 4e-4 s would be a 32 ms round, in which the
        feed and hand-off happen every 32 ms and the drag is held that long.
        """
        s = config.solver
        round_s = s.guard_interval_steps * s.timestep_s
        interval = max(1, int(round(round_s / self.timestep_s)))
        return config.replace(
            solver={"timestep_s": self.timestep_s, "integrator": self.integrator, "solver": self.solver,
                    "guard_interval_steps": interval},
            contact={"cone": self.cone, "speculative": self.speculative,
                     "friction_timeconst_s": self.friction_steps * self.timestep_s})

    def label(self) -> str:
        text = (f"dt {self.timestep_s:g} {self.integrator} {self.cone} {self.solver} "
                f"spec {'on' if self.speculative else 'off'}")
        if not math.isclose(self.friction_steps, FRICTION_TIMECONST_STEPS):
            text += f" tc {self.friction_steps:g}dt"
        return text

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def particle_config(config: Config) -> Config:
    """The single-particle comparison's configuration: scene ``particle``, no air."""
    return config.replace(run={"scene": "particle"}, flight={"drag": False, "magnus": False})


# --------------------------------------------------------------------------- the particle

@dataclass
class ParticleRun:
    """MuJoCo's single particle at exit (world axes with the +x disc centre at the origin,
    as the reference's; velocities relative to the blade in blade axes x″ y″ z″)."""

    exit_reason: str
    """``tip``, ``top_edge``, ``t_end`` (still on the blade) or ``guard:NAME``."""
    t_s: float
    v_abs_world_mps: np.ndarray
    v_rel_blade_mps: np.ndarray
    radius_m: float
    height_m: float
    position_world_m: np.ndarray
    recorded: dict
    """The stepper's own exit event: ``t_s``, ``v_abs_world_mps``, ``v_rel_blade_mps`` (NaN if none)."""
    cpu_s: float
    """Thread CPU time of the whole stepping loop (MuJoCo, guards, bookkeeping)."""
    mujoco_wall_s: float
    steps: int
    contacts: int
    """Steps at whose start the particle touched a blade."""
    max_gap_m: float
    """Largest distance of the centre from its resting distance in front of the blade while on it."""
    max_penetration_ratio: float
    message: str = ""
    trajectory: np.ndarray | None = field(default=None, repr=False)
    """(steps, 9): t, position (3), velocity (3), blade contact flag, disc hinge angle."""

    @property
    def v_abs_speed_mps(self) -> float:
        return float(np.linalg.norm(self.v_abs_world_mps))

    @property
    def ok(self) -> bool:
        return self.exit_reason in ("tip", "top_edge")



def _disc_body_axes(tilt: float) -> np.ndarray:
    da = frames.disc_axes(side=1, tilt_rad=tilt)
    return np.column_stack([da[0], np.cross(da[2], da[0]), da[2]])


def blade_shift_m(config: Config, align: str, radius_m: float) -> float:
    """How far the blades are moved back along −n for an alignment (module notes)."""
    t = config.geometry.blade_thickness_m
    return {"none": 0.0, "plane": radius_m + t / 2, "face": t / 2}[align]


def build_particle_scene(config: Config, *, point_mass: bool, align: str):
    """The ``particle`` scene with its blades moved back by :func:`blade_shift_m`; (model, pool, shift)."""
    if align not in ALIGNMENTS:
        raise ValueError(f"align = {align!r}; allowed: {', '.join(ALIGNMENTS)}")
    spec, pool = build_spec(config, scene="particle", point_mass=point_mass)
    g = config.geometry
    tilt, tau = math.radians(g.disc_tilt_deg), math.radians(g.tau_deg)
    shift = blade_shift_m(config, align, float(pool.diameter_m[0]) / 2)
    if shift:
        to_local = _disc_body_axes(tilt).T
        for k in range(g.blades_per_disc):
            ax = frames.blade_axes(side=1, tilt_rad=tilt, phi_rad=2 * math.pi * k / g.blades_per_disc)
            geom = spec.geom(f"disc_px_blade{k}")
            geom.pos = (np.asarray(geom.pos) - shift * (to_local @ (ax.T @ frames.blade_normal(tau)))).tolist()
    return spec.compile(), pool, shift


def _blade_coordinates(config: Config, phi: np.ndarray):
    """World z″, u, n and y″ of blade 0 at face angles ``phi`` (rad): arrays (N, 3)."""
    g = config.geometry
    tilt, tau = math.radians(g.disc_tilt_deg), math.radians(g.tau_deg)
    ax = frames.disc_axes(side=1, tilt_rad=tilt)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    z2 = c * ax[2] - s * ax[1]
    y2 = s * ax[2] + c * ax[1]
    x2 = np.broadcast_to(ax[0], z2.shape)
    n = math.cos(tau) * x2 + math.sin(tau) * y2
    u = math.sin(tau) * x2 - math.cos(tau) * y2
    return x2, y2, z2, u, n


def run_particle(config: Config, *, point_mass: bool = True, align: str = "plane",
                 r0_m: float = REFERENCE_START["r0_m"], height0_m: float = REFERENCE_START["height0_m"],
                 phi0_deg: float = REFERENCE_START["phi0_deg"], t_end_s: float = 0.1,
                 after_exit_s: float = 2e-3, keep_trajectory: bool = False) -> ParticleRun:
    """One particle from rest on blade 0 through the stepper, to ``after_exit_s`` past its exit.

    ``config`` is used as given except for the scene (``particle``); use
    :func:`particle_config` to switch the air off as the reference has none.
    Returns the exit figures of the module notes; a guard stops the run with
    ``exit_reason = "guard:NAME"``.
    """
    config = config.replace(run={"scene": "particle"})
    g = config.geometry
    tilt = math.radians(g.disc_tilt_deg)
    model, pool, shift = build_particle_scene(config, point_mass=point_mass, align=align)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("spinning").id)
    events = ev.Events.allocate(1)
    events.disc[:] = 1
    events.diameter_m[:] = pool.diameter_m[0]
    stepper = Stepper(model, data, pool, config, FeedPlan.empty(), events=events)
    spin_q = model.jnt_qposadr[model.joint("disc_px_spin").id]
    data.qpos[spin_q] = -math.radians(phi0_deg)
    mujoco.mj_forward(model, data)

    omega = config.operation.omega_radps
    rho = float(pool.diameter_m[0]) / 2
    rest = rho + g.blade_thickness_m / 2 - shift  # the centre's distance in front of the blade plane
    _, _, z0, u0, n0 = (a[0] for a in _blade_coordinates(config, np.array([math.radians(phi0_deg)])))
    centre = frames.disc_centre(side=1, spacing_m=g.disc_spacing_m)
    spin = frames.spin_vector(side=1, tilt_rad=tilt, omega_radps=omega)
    p0 = r0_m * z0 + height0_m * u0 + rest * n0
    slot = np.array([stepper.adopt(0, pos=centre + p0, vel=np.cross(spin, p0),
                                   angvel=spin if not point_mass else (0.0, 0.0, 0.0), size_class=0, feed_time_s=0.0)])

    blades = {model.geom(f"disc_px_blade{k}").id for k in range(g.blades_per_disc)}
    pgeom = model.geom(f"particle_{slot[0]}").id
    rows: list[tuple] = []

    def record(s: Stepper, t: float) -> None:  # runs after every mj_step
        d = s.d
        n = d.ncon
        touch = False
        if n:
            gg = d.contact.geom[:n]
            other = np.where(gg[:, 0] == pgeom, gg[:, 1], np.where(gg[:, 1] == pgeom, gg[:, 0], -1))
            adr = d.contact.efc_address[:n]
            force = np.where(adr >= 0, d.efc_force[np.maximum(adr, 0)], 0.0)
            touch = bool(np.any(np.isin(other, list(blades)) & (force > 0)))
        inside = s.slot_parcel[slot[0]] >= 0
        p = s.positions(slot)[0] if inside else np.full(3, np.nan)
        v = s.velocities(slot)[0] if inside else np.full(3, np.nan)
        rows.append((t, *p, *v, float(touch), float(d.qpos[spin_q])))

    stepper.add_step_hook(record)
    message, stopped = "", None
    chunk = 2e-3
    c0, w0 = time.thread_time(), stepper.wall_mujoco_s
    exit_t = None
    try:
        while data.time < t_end_s - 0.5 * stepper.dt:
            stepper.run_until(min(t_end_s, data.time + chunk))
            if exit_t is None:
                exit_t = _find_exit(config, rows, centre)
            if exit_t is not None and data.time >= exit_t[0] + after_exit_s:
                break
    except GuardError as exc:
        stopped, message = exc.guard, str(exc)
    cpu = time.thread_time() - c0
    traj = np.array(rows, float).reshape(-1, 9)
    if stopped is None and len(traj) != stepper.steps:
        raise RuntimeError(f"recorded {len(traj)} of {stepper.steps} steps: the stepper no longer calls "
                           "its step hooks after every step; update run_particle's recorder")
    rec_t = float(stepper.events.exit_time_s[0])
    recorded = {"t_s": rec_t, "v_abs_world_mps": stepper.events.exit_vel_mps[0].copy(),
                "v_rel_blade_mps": stepper.events.exit_vel_blade_mps[0].copy()}
    common = dict(recorded=recorded, cpu_s=cpu, mujoco_wall_s=stepper.wall_mujoco_s - w0, steps=stepper.steps,
                  contacts=int(traj[:, 7].sum()) if len(traj) else 0,
                  max_penetration_ratio=stepper.max_penetration_ratio, message=message,
                  trajectory=traj if keep_trajectory else None)
    nan3 = np.full(3, np.nan)
    if exit_t is None:
        exit_t = _find_exit(config, rows, centre)
    if stopped is not None or exit_t is None:
        reason = f"guard:{stopped}" if stopped else "t_end"
        return ParticleRun(reason, math.nan, nan3, nan3, math.nan, math.nan, nan3, max_gap_m=math.nan, **common)
    t_x, k, frac, reason = exit_t
    # the ballistic velocity after the last blade contact, carried back to the exit time
    gvec = np.array([0.0, 0.0, -config.material.gravity_mps2])
    contact_steps = np.flatnonzero(traj[:, 7] > 0)
    last = int(contact_steps[-1]) if len(contact_steps) else 0
    j = max(last, k)
    if j >= len(traj) or np.isnan(traj[j, 4]):
        j = len(traj) - 1
        while j > 0 and np.isnan(traj[j, 4]):
            j -= 1
    v_exit = traj[j, 4:7] - gvec * (traj[j, 0] - t_x)
    pos = traj[k - 1, 1:4] + frac * (traj[k, 1:4] - traj[k - 1, 1:4]) - centre
    theta = traj[k - 1, 8] + frac * (traj[k, 8] - traj[k - 1, 8])
    phi = np.array([-theta])
    x2, y2, z2, u, n = (a[0] for a in _blade_coordinates(config, phi))
    omega_now = omega  # the motor holds the speed (stats: disc_speed_max_rel_error)
    v_rel = v_exit - np.cross(frames.spin_vector(side=1, tilt_rad=tilt, omega_radps=omega_now), pos)
    on = traj[: k, :]
    ph = -on[:, 8]
    _, _, _, _, nn = _blade_coordinates(config, ph)
    gap = np.einsum("ij,ij->i", on[:, 1:4] - centre, nn) - rest
    return ParticleRun(reason, float(t_x), v_exit, np.array([v_rel @ x2, v_rel @ y2, v_rel @ z2]),
                       float(pos @ z2), float(pos @ u), pos, max_gap_m=float(np.nanmax(np.abs(gap))), **common)


def _find_exit(config: Config, rows: list, centre: np.ndarray):
    """First crossing of the rim (r = R) or the free edge (s = h_b) by the centre: (t, k, frac, reason)."""
    if len(rows) < 2:
        return None
    traj = np.asarray(rows, float)
    g = config.geometry
    ok = ~np.isnan(traj[:, 1])
    _, _, z2, u, _ = _blade_coordinates(config, -traj[:, 8])
    rel = traj[:, 1:4] - centre
    r = np.where(ok, np.einsum("ij,ij->i", rel, z2), np.inf)
    s = np.where(ok, np.einsum("ij,ij->i", rel, u), np.inf)
    over_r = np.flatnonzero(r >= g.disc_radius_m)
    over_s = np.flatnonzero(s >= g.blade_height_m)
    cands = []
    if len(over_r) and over_r[0] > 0:
        k = int(over_r[0])
        cands.append((k, (g.disc_radius_m - r[k - 1]) / (r[k] - r[k - 1]), "tip"))
    if len(over_s) and over_s[0] > 0:
        k = int(over_s[0])
        cands.append((k, (g.blade_height_m - s[k - 1]) / (s[k] - s[k - 1]), "top_edge"))
    if not cands:
        return None
    k, frac, reason = min(cands, key=lambda c: c[0] - 1 + c[1])
    t = traj[k - 1, 0] + frac * (traj[k, 0] - traj[k - 1, 0])
    return float(t), k, float(frac), reason


# --------------------------------------------------------------------------- comparison

def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if not (na > 0 and nb > 0 and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return math.nan
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def particle_errors(run: ParticleRun, ref: BladeResult) -> dict[str, float]:
    """MuJoCo's exit against the reference's.

    ``speed_rel``: (|v| − |v_ref|)/|v_ref|; ``direction_deg``: angle between the
    absolute velocities; ``v_rel_blade_rel``: |Δv_rel| / |v_rel,ref| (blade axes);
    ``v_rel_blade_mps``: |Δv_rel|; ``t_s``: exit-time difference; the same with
    the prefix ``recorded_`` for the stepper's own exit event.
    """
    v_ref = np.asarray(ref.v_abs_world_mps)
    w_ref = np.asarray(ref.v_rel_blade_mps)
    out = {}
    for prefix, t, v, w in (("", run.t_s, run.v_abs_world_mps, run.v_rel_blade_mps),
                            ("recorded_", run.recorded["t_s"], run.recorded["v_abs_world_mps"],
                             run.recorded["v_rel_blade_mps"])):
        v, w = np.asarray(v, float), np.asarray(w, float)
        out[prefix + "speed_rel"] = float(np.linalg.norm(v) / ref.v_abs_speed_mps - 1.0)
        out[prefix + "direction_deg"] = _angle_deg(v, v_ref)
        out[prefix + "v_rel_blade_mps"] = float(np.linalg.norm(w - w_ref))
        out[prefix + "v_rel_blade_rel"] = float(np.linalg.norm(w - w_ref) / np.linalg.norm(w_ref))
        out[prefix + "t_s"] = float(t - ref.t_s)
    return out


def reference_for(config: Config, start: dict, *, point_mass: bool = True, radius_m: float | None = None,
                  t_end_s: float = 0.1) -> BladeResult:
    """The reference solution MuJoCo's particle is compared with.

    Point mass: the study's problem. Free sphere: the reference's sphere of the
    particle's radius, ``detach="fly"`` (MuJoCo's sphere is never held to the blade).
    """
    if point_mass:
        problem = BladeProblem.from_config(config)
    else:
        problem = BladeProblem.from_config(config, particle_radius_m=radius_m, detach="fly")
    return solve_reference(problem, t_end_s=t_end_s, **start)


def particle_radius_m(config: Config) -> float:
    m = config.material
    return float((6 * m.reference_particle_mass_kg / (math.pi * m.particle_density_kgpm3)) ** (1 / 3)) / 2


STARTS_QUICK = tuple({"r0_m": r0, "height0_m": 0.02, "phi0_deg": 95.0} for r0 in (0.07, 0.08, 0.09))
"""Three starts along the blade; all leave at the tip at τ = 80° (the default)."""
STARTS_FULL = tuple({"r0_m": r0, "height0_m": 0.02, "phi0_deg": phi}
                    for r0 in (0.07, 0.08, 0.09) for phi in (80.0, 95.0, 110.0))
"""Nine starts: r0 × φ0. The spread over starts is how the hop's phase at the tip shows."""


def particle_study(config: Config, setting: Setting, starts=STARTS_QUICK, *, point_mass: bool = True,
                   align: str | None = None, refs: dict | None = None) -> dict[str, Any]:
    """Errors of one setting over ``starts``: worst (max |·|) and mean, plus CPU time.

    ``config`` is the base (air switched off here); ``align`` defaults to ``plane``
    for the point mass and ``face`` for the free sphere. ``refs`` caches
    reference solutions between settings.
    """
    align = align or ("plane" if point_mass else "face")
    cfg = setting.apply(particle_config(config))
    radius = particle_radius_m(cfg)
    refs = {} if refs is None else refs
    errors, cpu, steps, failed, contacts = [], [], [], [], []
    for start in starts:
        key = (tuple(sorted(start.items())), point_mass, cfg.geometry, cfg.operation, cfg.contact.steel_friction)
        if key not in refs:
            refs[key] = reference_for(cfg, start, point_mass=point_mass, radius_m=radius)
        ref = refs[key]
        run = run_particle(cfg, point_mass=point_mass, align=align, **start)
        cpu.append(run.cpu_s)
        steps.append(run.steps)
        contacts.append(run.contacts)
        if not run.ok:
            failed.append(f"{start}: {run.exit_reason} {run.message}".strip())
            continue
        errors.append(particle_errors(run, ref))
    row: dict[str, Any] = {**setting.as_dict(), "key": setting.key(), "label": setting.label(),
                           "point_mass": point_mass, "align": align, "starts": len(starts),
                           "completed": len(errors), "failed": "; ".join(failed),
                           "cpu_s_per_run": float(np.mean(cpu)), "steps_per_run": float(np.mean(steps)),
                           "blade_contact_steps": float(np.mean(contacts))}
    names = ("speed_rel", "direction_deg", "v_rel_blade_rel", "v_rel_blade_mps", "t_s")
    for prefix in ("", "recorded_"):
        for name in names:
            values = np.array([e[prefix + name] for e in errors], float)
            ok = values[np.isfinite(values)]
            row[f"{prefix}{name}_max"] = float(np.max(np.abs(ok))) if len(ok) else math.nan
            row[f"{prefix}{name}_mean"] = float(np.mean(ok)) if len(ok) else math.nan
    row["meets"] = bool(not failed and row["speed_rel_max"] <= SPEED_TOL
                        and row["direction_deg_max"] <= ANGLE_TOL_DEG
                        and row["v_rel_blade_rel_max"] <= SPEED_TOL)
    return row


# --------------------------------------------------------------------------- the jet

JET_DURATION_S = 0.3
JET_SNAPSHOT_S = 0.25
"""Fan angles from the airborne parcels 0.25 s after the feed starts (the run is too short for 1 s)."""


def jet_config(config: Config, *, duration_s: float = JET_DURATION_S, seed: int = 1) -> Config:
    """Scene ``single`` for ``duration_s`` with the snapshot inside the run, fed through the
    configured release box: it feeds from t = 0, where a landing set's stream would arrive
    0.14 s into a 0.3 s jet (the accuracy figures are the solver's, measured on this jet)."""
    return config.replace(run={"scene": "single", "duration_s": duration_s, "seed": seed},
                          camera={"snapshot_after_s": min(JET_SNAPSHOT_S, duration_s)},
                          feed={"landings_file": ""})


JET_METRICS = ("exit_speed_mean_mps", "exit_speed_p5_mps", "exit_speed_p95_mps",
               "elevation_p50_deg", "elevation_p5_deg", "elevation_p95_deg",
               "azimuth_p50_deg", "azimuth_p5_deg", "azimuth_p95_deg",
               "inner_edge_deg", "outer_edge_deg", "scattering_angle_deg")
"""Jet figures: exit speed mean/p5/p95 (summary's ``exit_speed_mps``), exit direction
percentiles (elevation above the horizontal, azimuth from +y toward +x; medians rather than
means, which a few parcels bounced backwards would drag) and the fan edges at the snapshot
(``fan_particles``)."""


def jet_metrics(result) -> dict[str, Any]:
    """The :data:`JET_METRICS` of a :class:`~spreader_mj.sim.simulation.SimulationResult` (NaN where undefined)."""
    from spreader_mj.measure import metrics

    e = result.events
    v = e.exit_vel_mps[np.all(np.isfinite(e.exit_vel_mps), axis=1)]
    out: dict[str, Any] = {k: math.nan for k in JET_METRICS}
    out["exited"] = int(len(v))
    if len(v):
        speed = np.linalg.norm(v, axis=1)
        elev = np.degrees(np.arcsin(np.clip(v[:, 2] / speed, -1, 1)))
        azim = np.degrees(np.arctan2(v[:, 0], v[:, 1]))
        out["exit_speed_mean_mps"] = float(speed.mean())
        out["exit_speed_p5_mps"], out["exit_speed_p95_mps"] = (float(q) for q in np.percentile(speed, [5, 95]))
        for name, x in (("elevation", elev), ("azimuth", azim)):
            for q, value in zip((5, 50, 95), np.percentile(x, [5, 50, 95])):
                out[f"{name}_p{q}_deg"] = float(value)
    if result.snapshot_pos_m is not None:
        try:
            fan = metrics.stream_fan_angles(e, result.snapshot_pos_m, side=1)
            out.update({k: fan[k] for k in ("inner_edge_deg", "outer_edge_deg", "scattering_angle_deg")})
            out["fan_particles"] = fan["particles"]
        except ValueError:
            pass
    return out


def run_jet(config: Config, setting: Setting, seed: int, *, duration_s: float = JET_DURATION_S) -> dict[str, Any]:
    """One small jet (:func:`simulate` of ``single``): its :data:`JET_METRICS`, CPU and wall time, guard."""
    from spreader_mj.sim.simulation import simulate

    cfg = setting.apply(jet_config(config, duration_s=duration_s, seed=seed))
    c0, w0 = time.thread_time(), time.perf_counter()
    result = simulate(cfg)
    row = {**setting.as_dict(), "key": setting.key(), "label": setting.label(), "seed": seed,
           "cpu_s": time.thread_time() - c0, "wall_s": time.perf_counter() - w0,
           "stopped": (result.stopped or {}).get("guard") or "",
           "stop_message": (result.stopped or {}).get("message", ""),
           "max_penetration_ratio": result.stats["max_penetration_ratio"],
           "mujoco_steps": result.stats["mujoco_steps"], **jet_metrics(result)}
    row["cpu_s_per_sim_s"] = row["cpu_s"] / duration_s
    return row


def jet_summary(rows: list[dict]) -> dict[str, Any]:
    """Mean over seeds of one setting's jet figures (only runs that completed), with their count."""
    ok = [r for r in rows if not r["stopped"]]
    out = {k: (float(np.nanmean([r[k] for r in ok])) if ok and any(np.isfinite(r[k]) for r in ok) else math.nan)
           for k in JET_METRICS}
    out["seeds"] = len(ok)
    out["stopped"] = ";".join(sorted({r["stopped"] for r in rows if r["stopped"]}))
    out["cpu_s_per_sim_s"] = float(np.mean([r["cpu_s_per_sim_s"] for r in rows]))
    return out


def seed_noise(rows: list[dict]) -> dict[str, float]:
    """Standard deviation between seeds of each jet figure (sample std of completed runs)."""
    ok = [r for r in rows if not r["stopped"]]
    return {k: (float(np.nanstd([r[k] for r in ok], ddof=1)) if len(ok) >= 2 else math.nan) for k in JET_METRICS}


# --------------------------------------------------------------------------- the study

TIMESTEPS_S = (4e-4, 2e-4, 1e-4, 5e-5, 2.5e-5)
INTEGRATORS = ("Euler", "implicitfast", "RK4")
CONES = ("elliptic", "pyramidal")
SOLVERS = ("CG", "PGS", "Newton")
FRICTION_STEPS = (FRICTION_TIMECONST_STEPS, 100.0)
"""The calibrated friction time constant and a soft one (100 steps) that removes the hop."""
REFINED = Setting(1.25e-5, "implicitfast")
"""The jet's yardstick: half the finest step of the sweep, with the default integrator (RK4 is
no yardstick: with the one-step damper its impacts are plastic, docs/accuracy.md)."""


def particle_grid(quick: bool) -> list[Setting]:
    """Full: every combination; quick: dt × integrator, and cone/solver/speculative one at a time at 1e-4."""
    if quick:
        base = [Setting(dt, integ) for dt in TIMESTEPS_S for integ in INTEGRATORS]
        base += [Setting(1e-4, cone="pyramidal"), Setting(1e-4, solver="CG"), Setting(1e-4, solver="PGS"),
                 Setting(1e-4, speculative=False)]
    else:
        base = [Setting(dt, integ, cone, solver, spec) for dt in TIMESTEPS_S for integ in INTEGRATORS
                for cone in CONES for solver in SOLVERS for spec in (True, False)]
    out = []
    for s in base:
        for k in FRICTION_STEPS:
            if s.cone == "pyramidal" and k != FRICTION_TIMECONST_STEPS:
                continue  # pyramidal cones ignore solreffriction
            out.append(dataclasses.replace(s, friction_steps=k))
    return out


def jet_grid(quick: bool) -> list[Setting]:
    """Settings of the jet runs (calibrated friction)."""
    if quick:
        return ([Setting(dt) for dt in TIMESTEPS_S] + [Setting(1e-4, "Euler"), Setting(1e-4, "RK4"),
                                                       Setting(1e-4, speculative=False)])
    out = [Setting(dt, integ) for dt in TIMESTEPS_S for integ in INTEGRATORS]
    for dt in (1e-4, 5e-5):
        out += [Setting(dt, cone="pyramidal"), Setting(dt, solver="CG"), Setting(dt, solver="PGS"),
                Setting(dt, speculative=False)]
    return out


def jet_errors(summary: dict, refined: dict, noise: dict, n_refined: int) -> dict[str, Any]:
    """|Δ| of every jet figure against the refined run, its 1σ resolution, and whether it is within target.

    The resolution of a difference of means over n and n_ref seeds is
    σ_seed·√(1/n + 1/n_ref); a figure is within target when |Δ| is at most
    the target (1 % of the refined value for speeds, 0.5° for angles) or not
    resolved from noise (|Δ| ≤ 2σ).
    """
    out: dict[str, Any] = {}
    within = True
    n = max(summary.get("seeds", 0), 1)
    for k in JET_METRICS:
        d = abs(summary[k] - refined[k])
        sigma = noise.get(k, math.nan) * math.sqrt(1 / n + 1 / max(n_refined, 1))
        tol = SPEED_TOL * abs(refined[k]) if k.endswith("mps") else ANGLE_TOL_DEG
        out[f"{k}_err"] = d
        out[f"{k}_sigma"] = sigma
        ok = bool(np.isfinite(d) and (d <= tol or (np.isfinite(sigma) and d <= 2 * sigma)))
        out[f"{k}_ok"] = ok
        within &= ok
    out["jet_within"] = bool(within and not summary.get("stopped"))
    return out


COST_TIE = 0.2
"""Relative CPU-time difference below which two settings count as equally cheap."""


def choose_default(particle_rows: list[dict], jet_rows: dict[str, dict], *,
                   friction_steps: float = FRICTION_TIMECONST_STEPS) -> dict | None:
    """The cheapest jet setting (CPU per simulated second) that meets both targets.

    Single particle: the point mass within 1 % speed, 0.5° direction and 1 % of
    the blade-frame velocity at every start, measured with ``friction_steps``;
    jet: every figure within target or unresolved (:func:`jet_errors`). None if
    no setting qualifies.
    """
    qualifying = []
    for key, jet in jet_rows.items():
        s = jet["setting"]
        p = next((r for r in particle_rows if r["point_mass"] and r["timestep_s"] == s.timestep_s
                  and r["integrator"] == s.integrator and r["cone"] == s.cone and r["solver"] == s.solver
                  and r["speculative"] == s.speculative and math.isclose(r["friction_steps"], friction_steps)),
                 None)
        if p is None or not p["meets"] or not jet.get("jet_within") or s == REFINED:
            continue
        qualifying.append({"setting": s, "key": key, "cpu_s_per_sim_s": jet["cpu_s_per_sim_s"],
                           "particle": p, "jet": jet})
    if not qualifying:
        return None
    # CPU times within COST_TIE of the cheapest are a tie on this shared machine: the tie goes
    # to the setting with the most of the present defaults' choices (then the cheaper).
    cheapest = min(q["cpu_s_per_sim_s"] for q in qualifying)
    ties = [q for q in qualifying if q["cpu_s_per_sim_s"] <= (1 + COST_TIE) * cheapest]
    default = Setting()

    def familiarity(q):
        s = q["setting"]
        return -sum((s.integrator == default.integrator, s.cone == default.cone, s.solver == default.solver,
                     s.speculative == default.speculative))

    return min(ties, key=lambda q: (familiarity(q), q["cpu_s_per_sim_s"]))


@dataclass
class Study:
    """Everything one accuracy study measured."""

    particle: list[dict]
    sphere: list[dict]
    jet_runs: list[dict]
    jet: dict[str, dict]
    """Per setting key: the seed-mean figures, their errors against the refined run, the setting."""
    refined_key: str
    noise: dict[str, float]
    n_refined: int
    chosen: dict | None
    chosen_soft: dict | None
    quick: bool
    config: Config
    cpu_s: float
    jet_duration_s: float = JET_DURATION_S


def _keep(settings, timesteps, integrators):
    return [s for s in settings if (timesteps is None or any(math.isclose(s.timestep_s, t) for t in timesteps))
            and (integrators is None or s.integrator in integrators)]


def run_study(config: Config | None = None, *, quick: bool = False, jet: bool = True, progress=None,
              timesteps=None, integrators=None, jet_duration_s: float = JET_DURATION_S) -> Study:
    """Run the particle (point mass and free sphere) and jet studies; see the module notes.

    ``timesteps`` / ``integrators`` restrict the grids (the refined jet run is always made).
    """
    config = config or Config()
    say = progress or (lambda text: None)
    c0 = time.thread_time()
    starts = STARTS_QUICK if quick else STARTS_FULL
    refs: dict = {}
    particle, sphere = [], []
    grid = _keep(particle_grid(quick), timesteps, integrators)
    for i, s in enumerate(grid):
        particle.append(particle_study(config, s, starts, refs=refs))
        say(f"particle {i + 1}/{len(grid)} {s.label()}: speed {100 * particle[-1]['speed_rel_max']:.2f} %, "
            f"direction {particle[-1]['direction_deg_max']:.2f} deg")
    sphere_grid = [dataclasses.replace(s, friction_steps=k) for s in
                   ([Setting(dt) for dt in TIMESTEPS_S] if quick else
                    [Setting(dt, integ) for dt in TIMESTEPS_S for integ in INTEGRATORS])
                   for k in FRICTION_STEPS]
    for s in _keep(sphere_grid, timesteps, integrators):
        sphere.append(particle_study(config, s, starts, point_mass=False, refs=refs))
        say(f"sphere {s.label()}: speed {100 * sphere[-1]['speed_rel_max']:.2f} %")
    jet_runs: list[dict] = []
    jets: dict[str, dict] = {}
    noise: dict[str, float] = {}
    n_ref = 0
    if jet:
        seeds = (1,) if quick else (1, 2)
        ref_seeds = (1, 2) if quick else (1, 2, 3, 4)
        grid = _keep(jet_grid(quick), timesteps, integrators)
        if REFINED not in grid:
            grid.append(REFINED)
        by_key: dict[str, list[dict]] = {}
        for s in grid:
            for seed in (ref_seeds if s == REFINED else seeds):
                row = run_jet(config, s, seed, duration_s=jet_duration_s)
                jet_runs.append(row)
                by_key.setdefault(s.key(), []).append(row)
                say(f"jet {s.label()} seed {seed}: {row['cpu_s']:.1f} s CPU, mean speed "
                    f"{row['exit_speed_mean_mps']:.2f} m/s {row['stopped']}")
        refined_rows = by_key[REFINED.key()]
        noise = seed_noise(refined_rows)
        n_ref = len([r for r in refined_rows if not r["stopped"]])
        refined = jet_summary(refined_rows)
        for s in grid:
            rows = by_key[s.key()]
            summary = jet_summary(rows)
            jets[s.key()] = {"setting": s, **summary, **jet_errors(summary, refined, noise, n_ref)}
    chosen = choose_default(particle, jets) if jets else None
    chosen_soft = choose_default(particle, jets, friction_steps=FRICTION_STEPS[1]) if jets else None
    return Study(particle=particle, sphere=sphere, jet_runs=jet_runs, jet=jets, refined_key=REFINED.key(),
                 noise=noise, n_refined=n_ref, chosen=chosen, chosen_soft=chosen_soft, quick=quick,
                 config=config, cpu_s=time.thread_time() - c0, jet_duration_s=jet_duration_s)


# --------------------------------------------------------------------------- outputs

def _csv(path, rows: list[dict]) -> None:
    import csv

    if not rows:
        path.write_text("")
        return
    header = list(dict.fromkeys(k for r in rows for k in r if k != "setting"))
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items() if k != "setting"})


def _finite(x) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def numerical_error_table(study: Study) -> dict[str, Any]:
    """``numerical_error.json``: per setting key the errors a run summary carries.

    Keys under ``settings`` are :meth:`Setting.key`. Each entry holds
    ``exit_speed_mps.{mean,p5,p95}`` and ``fan_particles.{inner,outer}_edge_deg``,
    ``scattering_angle_deg`` (jet, |Δ| against the refined run; only for
    settings of the jet study), ``exit_direction_deg`` (elevation/azimuth
    percentiles, jet) and ``single_particle`` (worst over the starts against the
    reference), plus ``friction_timeconst_steps`` — the entry holds only for
    ``contact.friction_timeconst_s`` = that many steps.
    """
    settings: dict[str, Any] = {}
    for p in study.particle:
        if not p["point_mass"]:
            continue
        entry = settings.setdefault(p["key"], {"friction_timeconst_steps": p["friction_steps"]})
        entry["single_particle"] = {
            "exit_speed_rel": _finite(p["speed_rel_max"]), "exit_direction_deg": _finite(p["direction_deg_max"]),
            "v_rel_blade_mps": _finite(p["v_rel_blade_mps_max"]), "exit_time_s": _finite(p["t_s_max"]),
            "recorded_v_rel_blade_mps": _finite(p["recorded_v_rel_blade_mps_max"]),
            "starts": p["starts"], "completed": p["completed"], "meets_target": p["meets"]}
    for key, j in study.jet.items():
        entry = settings.setdefault(key, {"friction_timeconst_steps": j["setting"].friction_steps})
        entry["exit_speed_mps"] = {q: _finite(j[f"exit_speed_{q}_mps_err"]) for q in ("mean", "p5", "p95")}
        entry["fan_particles"] = {k: _finite(j[f"{k}_err"]) for k in
                                  ("inner_edge_deg", "outer_edge_deg", "scattering_angle_deg")}
        entry["exit_direction_deg"] = {f"{a}_{q}": _finite(j[f"{a}_{q}_deg_err"])
                                       for a in ("elevation", "azimuth") for q in ("p5", "p50", "p95")}
        entry["jet_resolution_1sigma"] = {
            "exit_speed_mps.mean": _finite(j["exit_speed_mean_mps_sigma"]),
            "fan_particles.inner_edge_deg": _finite(j["inner_edge_deg_sigma"]),
            "fan_particles.outer_edge_deg": _finite(j["outer_edge_deg_sigma"])}
        entry["jet_within_target_or_noise"] = j["jet_within"]
        entry["jet_stopped"] = j["stopped"] or None
        entry["cpu_s_per_sim_s"] = _finite(j["cpu_s_per_sim_s"])
    return {
        "source": ("spreader-mj accuracy" + (" --quick" if study.quick else "")
                   + "; docs/accuracy.md. Jet errors: |difference| of seed means against "
                   + study.refined_key + f" over a {study.jet_duration_s:g} s single-disc jet (noise-limited; see "
                   "jet_resolution_1sigma); single_particle: worst over the starts against the reference "
                   "solution (point mass, blades aligned with its plane)."),
        "friction_timeconst_rule": "contact.friction_timeconst_s = friction_timeconst_steps * solver.timestep_s",
        "chosen_default": study.chosen["key"] if study.chosen else None,
        "chosen_default_soft_friction": study.chosen_soft["key"] if study.chosen_soft else None,
        "contact": contact_fingerprint(study.config),
        "settings": settings,
    }



def plot(study: Study, path) -> None:
    """Error against CPU time: single particle (speed, direction) and jet (mean speed, fan edges)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    colours = dict(zip(TIMESTEPS_S + (REFINED.timestep_s,),
                       ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple", "k")))
    markers = {"Euler": "s", "implicitfast": "o", "RK4": "^"}

    def scatter(ax, rows, x, y, scale=1.0):
        for r in rows:
            s = r["setting"] if "setting" in r else None
            dt = r["timestep_s"] if s is None else s.timestep_s
            integ = r["integrator"] if s is None else s.integrator
            soft = (r["friction_steps"] if s is None else s.friction_steps) != FRICTION_TIMECONST_STEPS
            val = r[y] * scale
            if not np.isfinite(val):
                continue
            colour = colours.get(dt, "k")
            ax.scatter(r[x], val, marker=markers.get(integ, "x"), s=40, alpha=0.8,
                       facecolors="none" if soft else colour, edgecolors=colour)

    pm = [r for r in study.particle if r["point_mass"]]
    scatter(axes[0, 0], pm, "cpu_s_per_run", "speed_rel_max", 100)
    axes[0, 0].axhline(100 * SPEED_TOL, color="k", ls="--", lw=0.8)
    axes[0, 0].set(xlabel="thread CPU time per particle run (s)", ylabel="worst |exit speed error| (%)",
                   title="single particle vs reference", xscale="log", yscale="log")
    scatter(axes[0, 1], pm, "cpu_s_per_run", "direction_deg_max")
    axes[0, 1].axhline(ANGLE_TOL_DEG, color="k", ls="--", lw=0.8)
    axes[0, 1].set(xlabel="thread CPU time per particle run (s)", ylabel="worst exit direction error (deg)",
                   title="single particle vs reference", xscale="log", yscale="log")
    jets = list(study.jet.values())
    scatter(axes[1, 0], jets, "cpu_s_per_sim_s", "exit_speed_mean_mps_err")
    if study.noise:
        sig = study.noise.get("exit_speed_mean_mps", math.nan)
        axes[1, 0].axhspan(0, 2 * sig * math.sqrt(1.5), color="0.9", zorder=0)
    axes[1, 0].set(xlabel="thread CPU s per simulated s (jet)", ylabel="|Δ mean exit speed| (m/s)",
                   title=f"jet vs {REFINED.label()} (grey: 2σ seed noise)", xscale="log")
    scatter(axes[1, 1], jets, "cpu_s_per_sim_s", "inner_edge_deg_err")
    axes[1, 1].set(xlabel="thread CPU s per simulated s (jet)", ylabel="|Δ inner fan edge| (deg)",
                   title="jet: inner fan edge", xscale="log")
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color=c, marker="o", ls="", label=f"dt {dt:g}") for dt, c in colours.items()]
    handles += [Line2D([], [], color="k", marker=m, ls="", label=i) for i, m in markers.items()]
    handles += [Line2D([], [], color="k", marker="o", mfc="none", ls="", label="soft friction (100 dt)")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(study: Study, out_dir) -> dict[str, Any]:
    """CSV files, the PNG plot, ``numerical_error.json`` and ``study.json`` under ``out_dir``."""
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _csv(out / "particle.csv", study.particle)
    _csv(out / "sphere.csv", study.sphere)
    _csv(out / "jet_runs.csv", study.jet_runs)
    _csv(out / "jet.csv", [{"key": k, **{kk: vv for kk, vv in v.items() if kk != "setting"},
                            **v["setting"].as_dict()} for k, v in study.jet.items()])
    plot(study, out / "accuracy.png")
    table = numerical_error_table(study)
    write_json(out / "numerical_error.json", table, indent=1)
    meta = {"quick": study.quick, "cpu_s": study.cpu_s, "refined": study.refined_key,
            "seed_noise_1sigma": study.noise, "refined_seeds": study.n_refined,
            "chosen_default": study.chosen["key"] if study.chosen else None,
            "chosen_default_soft_friction": study.chosen_soft["key"] if study.chosen_soft else None,
            "config": to_dict(study.config)}
    write_json(out / "study.json", meta, indent=1)
    return table


def markdown(study: Study) -> str:
    """The study's tables (Markdown), as ``docs/accuracy.md`` shows them."""
    def f(x, scale=1.0, digits=2):
        return "–" if x is None or not np.isfinite(x) else f"{x * scale:.{digits}f}"

    lines = ["### Single particle (point mass, blades aligned) against the reference",
             "",
             "Worst over the starts; speed and blade-frame velocity in % of the reference's, direction in degrees; "
             "CPU = thread CPU time per particle run; `rec` = the stepper's recorded exit event.",
             "",
             "| setting | tc | speed % | direction ° | v_rel % | rec v_rel m/s | exit Δt ms | blade contacts | CPU ms | meets |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in study.particle:
        lines.append(f"| {r['timestep_s']:g} {r['integrator']} {r['cone']} {r['solver']} "
                     f"{'spec' if r['speculative'] else 'nospec'} | {r['friction_steps']:g}·dt | "
                     f"{f(r['speed_rel_max'], 100)} | {f(r['direction_deg_max'])} | {f(r['v_rel_blade_rel_max'], 100)} | "
                     f"{f(r['recorded_v_rel_blade_mps_max'])} | {f(r['t_s_max'], 1e3, 3)} | {r['blade_contact_steps']:.0f} | "
                     f"{f(r['cpu_s_per_run'], 1e3, 1)} | {'✓' if r['meets'] else '✗'}{' ' + r['failed'][:60] if r['failed'] else ''} |")
    lines += ["", "### Free sphere (blades' working face on the reference's plane) against the reference sphere", "",
              "| setting | tc | speed % | direction ° | v_rel % | CPU ms |", "|---|---|---|---|---|---|"]
    for r in study.sphere:
        lines.append(f"| {r['timestep_s']:g} {r['integrator']} | {r['friction_steps']:g}·dt | "
                     f"{f(r['speed_rel_max'], 100)} | {f(r['direction_deg_max'])} | {f(r['v_rel_blade_rel_max'], 100)} | "
                     f"{f(r['cpu_s_per_run'], 1e3, 1)} |")
    if study.jet:
        ref = study.jet[study.refined_key]
        lines += ["", f"### Jet ({study.jet_duration_s:g} s, scene single) against {REFINED.label()}", "",
                  f"Refined ({ref['seeds']} seeds): mean exit speed {f(ref['exit_speed_mean_mps'])} m/s, "
                  f"p5 {f(ref['exit_speed_p5_mps'])}, p95 {f(ref['exit_speed_p95_mps'])}; elevation median "
                  f"{f(ref['elevation_p50_deg'], digits=1)}°, azimuth median {f(ref['azimuth_p50_deg'], digits=1)}°; fan inner {f(ref['inner_edge_deg'], digits=1)}°, outer "
                  f"{f(ref['outer_edge_deg'], digits=1)}°. Seed-to-seed 1σ: mean speed "
                  f"{f(study.noise.get('exit_speed_mean_mps'))} m/s, p5 {f(study.noise.get('exit_speed_p5_mps'))}, "
                  f"elevation median {f(study.noise.get('elevation_p50_deg'), digits=1)}°, azimuth median "
                  f"{f(study.noise.get('azimuth_p50_deg'), digits=1)}°, inner edge "
                  f"{f(study.noise.get('inner_edge_deg'), digits=1)}°, outer {f(study.noise.get('outer_edge_deg'), digits=1)}°.",
                  "",
                  "| setting | seeds | Δ mean m/s | Δ p5 | Δ p95 | Δ elev p50 ° | Δ azim p50 ° | Δ inner ° | Δ outer ° | "
                  "2σ(Δ mean) | within | CPU s / sim s | stopped |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for key, j in study.jet.items():
            s = j["setting"]
            lines.append(f"| {s.label()} | {j['seeds']} | {f(j['exit_speed_mean_mps_err'])} | {f(j['exit_speed_p5_mps_err'])} | "
                         f"{f(j['exit_speed_p95_mps_err'])} | {f(j['elevation_p50_deg_err'], digits=1)} | "
                         f"{f(j['azimuth_p50_deg_err'], digits=1)} | {f(j['inner_edge_deg_err'], digits=1)} | "
                         f"{f(j['outer_edge_deg_err'], digits=1)} | {f(2 * j['exit_speed_mean_mps_sigma'])} | "
                         f"{'✓' if j['jet_within'] else '✗'} | {f(j['cpu_s_per_sim_s'], digits=1)} | {j['stopped'] or ''} |")
    lines += ["", f"Chosen default (calibrated friction, 3.5·dt): {study.chosen['key'] if study.chosen else 'none qualifies'}",
              f"Chosen default with soft friction (100·dt) for the particle criterion: "
              f"{study.chosen_soft['key'] if study.chosen_soft else 'none qualifies'}"]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the same figures, side by side

def reference_comparison(config: Config, start: dict | None = None) -> list[dict[str, Any]]:
    """The reference's exit figures beside MuJoCo's at ``config``'s settings, SPEC §5's start.

    Rows: the reference point mass and sphere; MuJoCo's point mass with the
    blades aligned (``plane``) and as built (``none``); the free sphere aligned
    (``face``) and as built — each at the configured friction time constant and
    at the soft one (100 steps).
    """
    start = dict(start or REFERENCE_START)
    base = particle_config(config)
    radius = particle_radius_m(base)
    ref_point = reference_for(base, start)
    ref_sphere = reference_for(base, start, point_mass=False, radius_m=radius)
    rows = []

    def add(label, res, ref=None, run=None):
        row = {"model": label, "t_s": res.t_s, "exit_reason": res.exit_reason,
               "v_abs_world_mps": np.asarray(res.v_abs_world_mps, float),
               "v_abs_speed_mps": float(np.linalg.norm(res.v_abs_world_mps)),
               "v_rel_blade_mps": np.asarray(res.v_rel_blade_mps, float),
               "radius_m": res.radius_m, "height_m": res.height_m}
        if ref is not None:
            row.update({f"err_{k}": v for k, v in particle_errors(run, ref).items()})
        rows.append(row)

    add(f"reference point mass ({ref_point.method})", ref_point)
    add(f"reference sphere r = {1e3 * radius:.2f} mm, detach=fly", ref_sphere)
    own = Setting.of(base)
    for steps in (own.friction_steps, FRICTION_STEPS[1]):
        cfg = dataclasses.replace(own, friction_steps=steps).apply(base)
        for point_mass, align, ref in ((True, "plane", ref_point), (True, "none", ref_point),
                                       (False, "face", ref_sphere), (False, "none", ref_sphere)):
            run = run_particle(cfg, point_mass=point_mass, align=align, **start)
            what = "point mass" if point_mass else "free sphere"
            add(f"MuJoCo {what}, blades {align}, tc {steps:g}·dt", run, ref, run)
    return rows


def markdown_comparison(rows: list[dict], config: Config) -> str:
    s = Setting.of(config)
    lines = [f"### Exit figures at {s.label()} (SPEC §5 start: r0 = 0.08 m, height0 = 0.02 m, φ0 = 95°)", "",
             "World axes with the +x disc centre at the origin; v_rel along the blade axes x″ y″ z″; errors of "
             "MuJoCo rows against the reference on the same kind of particle (point mass / sphere).", "",
             "| model | exit | t (ms) | v_abs world (m/s) | speed (m/s) | v_rel x″ y″ z″ (m/s) | r (m) | s (m) | "
             "speed err % | direction ° | Δv_rel m/s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = ", ".join(f"{x:.3f}" for x in r["v_abs_world_mps"])
        w = ", ".join(f"{x:.3f}" for x in r["v_rel_blade_mps"])
        err = ("| {:.2f} | {:.2f} | {:.3f} |".format(100 * r["err_speed_rel"], r["err_direction_deg"],
                                                     r["err_v_rel_blade_mps"]) if "err_speed_rel" in r else "| | | |")
        lines.append(f"| {r['model']} | {r['exit_reason']} | {1e3 * r['t_s']:.3f} | {v} | {r['v_abs_speed_mps']:.3f} | "
                     f"{w} | {r['radius_m']:.4f} | {r['height_m']:.4f} {err}")
    return "\n".join(lines) + "\n"
