"""Vectorised flight of many particles after they leave the throwing unit.

Forces per unit mass on a sphere of diameter d and density ρ_p moving at
velocity v through still air of density ρ_a (air velocity ``u``, zero by default):

- gravity ``(0, 0, -g)``;
- quadratic drag ``a_D = -(3 ρ_a C_D / (4 ρ_p d)) |v - u| (v - u)`` with a
  constant drag coefficient (default 0.44, the Newton regime of a sphere,
  10³ ≲ Re ≲ 2·10⁵; slower, smaller particles really have a larger C_D, which
  this model does not follow). ``drag=False`` flies in vacuum;
- optional Magnus lift, the Rubinow–Keller sphere force
  ``F_M = (π/8) ρ_a d³ ω × (v - u)``, i.e. ``a_M = (3 ρ_a / (4 ρ_p)) ω × (v - u)``
  (independent of d; equivalent to a lift coefficient C_L = 2·(d/2)|ω|/|v|
  for ω ⊥ v). The spin ω is held constant in flight (no spin decay); it must be
  given per particle when ``magnus=True``.

The ground is the plane z = ``ground_z_m`` (= -H). A particle lands the first
time it crosses it downward; the crossing inside a step is found exactly (to
integration accuracy) by Newton iteration on the RK4 sub-step length. There is
no bounce: a landed particle stays where it landed.

Integration is classical RK4 with a fixed step on a common clock: the clock
ticks at the absolute times k·dt (k integer), a particle launched at t0 is
first stepped from t0 to the next tick and then with the others, so a
particle's trajectory does not depend on which other particles fly with it.

Accuracy (:func:`accuracy_table`, ``python -m spreader_mj.sim.flight``): worst
landing-position error against :func:`reference_trajectory` (DOP853, rtol
1e-12) over 25 m/s launches toward +y at -20°…80° elevation from 1 m above
the ground, drag on (C_D 0.44, ρ_p 800 kg/m³), d = 1.25…25 mm, launch time
off the clock grid:

====== ===============
dt (s) landing error
====== ===============
1e-1   4.3e-2 m
5e-2   1.6e-3 m
3e-2   2.8e-4 m
2e-2   4.7e-5 m
1e-2   2.7e-6 m
5e-3   1.8e-7 m
2e-3   4.4e-9 m
1e-3   2.7e-10 m
====== ===============

(fourth order, as RK4 should be). The default dt = 1e-3 s is six orders
inside the 1 mm requirement; dt <= 3e-2 s still meets it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MAGNUS_MODEL = "Rubinow-Keller sphere lift: F = (pi/8) rho_air d^3 omega x v_rel, spin constant in flight"
"""One-line statement of the Magnus model, for run summaries."""


@dataclass(frozen=True)
class FlightModel:
    """Physical constants of the flight (SI).

    ``air_velocity_mps`` is the air's velocity in the frame the particles are
    integrated in: zero for the study's fixed machine; (+v_m, 0, 0) in a frame
    riding with a machine that travels toward -x at v_m through still air.
    """

    gravity_mps2: float = 9.81
    air_density_kgpm3: float = 1.2
    drag_coefficient: float = 0.44
    drag: bool = True
    magnus: bool = False
    ground_z_m: float = -1.0
    air_velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_config(cls, config, *, air_velocity_mps=(0.0, 0.0, 0.0)) -> "FlightModel":
        """The model of a :class:`spreader_mj.config.params.Config`: ground at z = -H."""
        return cls(gravity_mps2=float(config.material.gravity_mps2),
                   air_density_kgpm3=float(config.material.air_density_kgpm3),
                   drag_coefficient=float(config.flight.drag_coefficient),
                   drag=bool(config.flight.drag),
                   magnus=bool(config.flight.magnus),
                   ground_z_m=-float(config.geometry.disc_height_m),
                   air_velocity_mps=tuple(float(v) for v in air_velocity_mps))

    def drag_factor(self, diameter, density) -> np.ndarray:
        """k = 3 ρ_a C_D / (4 ρ_p d) in 1/m, so that |a_D| = k |v|²; 0 when drag is off."""
        d = np.asarray(diameter, dtype=float)
        rho = np.asarray(density, dtype=float)
        if not self.drag:
            return np.zeros(np.broadcast(d, rho).shape)
        return 3.0 * self.air_density_kgpm3 * self.drag_coefficient / (4.0 * rho * d)

    def magnus_factor(self, density) -> np.ndarray:
        """c = 3 ρ_a / (4 ρ_p), so that a_M = c ω × v_rel; 0 when Magnus is off."""
        rho = np.asarray(density, dtype=float)
        if not self.magnus:
            return np.zeros(rho.shape)
        return 3.0 * self.air_density_kgpm3 / (4.0 * rho)


def _col(x, n: int) -> np.ndarray:
    """Per-particle scalar(s) as an (n, 1) column."""
    a = np.asarray(x, dtype=float)
    return np.broadcast_to(a.reshape(-1, 1) if a.ndim else a, (n, 1))


def _check_omega(model: FlightModel, omega, n: int):
    if not model.magnus:
        return None
    if omega is None:
        raise ValueError("Magnus lift needs the particles' angular velocity (omega)")
    w = np.asarray(omega, dtype=float)
    w = np.broadcast_to(w, (n, 3))
    if not np.all(np.isfinite(w)):
        raise ValueError("Magnus lift needs finite angular velocities")
    return w


def air_acceleration_from_factors(model: FlightModel, vel: np.ndarray, k: np.ndarray, c: np.ndarray,
                                  omega: np.ndarray | None) -> np.ndarray:
    """The air's part (drag and Magnus lift) of the acceleration (n, 3), with precomputed
    factors: ``k``, ``c`` (n, 1) columns of :meth:`FlightModel.drag_factor` and
    :meth:`FlightModel.magnus_factor`, for callers that evaluate the same particles
    many times (``c`` is not read without Magnus lift, ``omega`` (n, 3) only with it)."""
    # Whole (n, 3) arrays rather than components: fewer array calls, which is
    # what costs for the few particles the stepper holds each round.
    rel = vel - model.air_velocity_mps
    if model.drag:
        a = (-k[:, 0] * np.sqrt((rel * rel).sum(axis=1)))[:, None] * rel
    else:
        a = np.zeros_like(vel)
    if model.magnus and omega is not None:
        # omega x rel, row-wise
        a += c * (omega[:, [1, 2, 0]] * rel[:, [2, 0, 1]] - omega[:, [2, 0, 1]] * rel[:, [1, 2, 0]])
    return a


def acceleration_from_factors(model: FlightModel, vel: np.ndarray, k: np.ndarray, c: np.ndarray,
                              omega: np.ndarray | None) -> np.ndarray:
    """Acceleration (n, 3), gravity and air, with precomputed factors as
    :func:`air_acceleration_from_factors`."""
    a = air_acceleration_from_factors(model, vel, k, c, omega)
    a[:, 2] -= model.gravity_mps2
    return a


def acceleration(model: FlightModel, vel, diameter, density, omega=None) -> np.ndarray:
    """Acceleration (N,3) of particles with velocities ``vel`` (N,3).

    ``diameter`` and ``density`` are scalars or (N,) arrays; ``omega`` (N,3) is
    required when ``model.magnus`` and ignored otherwise.
    """
    v = np.atleast_2d(np.asarray(vel, dtype=float))
    n = v.shape[0]
    k = _col(model.drag_factor(diameter, density), n)
    c = _col(model.magnus_factor(density), n)
    return acceleration_from_factors(model, v, k, c, _check_omega(model, omega, n))


def _rk4(model, pos, vel, h, k, c, omega):
    """One RK4 step of length h ((n,1) column or scalar)."""
    a1 = acceleration_from_factors(model, vel, k, c, omega)
    v2 = vel + 0.5 * h * a1
    a2 = acceleration_from_factors(model, v2, k, c, omega)
    v3 = vel + 0.5 * h * a2
    a3 = acceleration_from_factors(model, v3, k, c, omega)
    v4 = vel + h * a3
    a4 = acceleration_from_factors(model, v4, k, c, omega)
    new_pos = pos + h * (vel + 2.0 * v2 + 2.0 * v3 + v4) / 6.0
    new_vel = vel + h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0
    return new_pos, new_vel


def step(model: FlightModel, pos, vel, diameter, density, dt, omega=None):
    """One classical RK4 step of every particle: returns new ``(pos, vel)``, each (N,3).

    ``dt`` is a scalar or an (N,) array of per-particle step lengths. The
    ground is not looked at here (see :func:`fly_to_ground`).
    """
    p = np.atleast_2d(np.asarray(pos, dtype=float))
    v = np.atleast_2d(np.asarray(vel, dtype=float))
    n = v.shape[0]
    k = _col(model.drag_factor(diameter, density), n)
    c = _col(model.magnus_factor(density), n)
    return _rk4(model, p, v, _col(dt, n), k, c, _check_omega(model, omega, n))


@dataclass
class FlightResult:
    """Outcome of :func:`fly_to_ground` for N particles (input order).

    ``land_time_s`` (N,) absolute time of landing, ``land_pos_m`` (N,3) (z is
    exactly the ground), ``land_vel_mps`` (N,3): NaN for particles that had
    not landed ``t_max`` after launch; ``final_time_s``, ``final_pos_m``,
    ``final_vel_mps``: where each particle was when its integration stopped
    (its landing, or its time-out). ``snapshots[t]`` (N,3): positions at time
    t, NaN for particles not yet launched (t < t0) or already landed
    (t >= land time) or timed out; ``snapshot_velocities[t]`` likewise.
    """

    land_time_s: np.ndarray
    land_pos_m: np.ndarray
    land_vel_mps: np.ndarray
    final_time_s: np.ndarray
    final_pos_m: np.ndarray
    final_vel_mps: np.ndarray
    snapshots: dict[float, np.ndarray] = field(default_factory=dict)
    snapshot_velocities: dict[float, np.ndarray] = field(default_factory=dict)
    steps: int = 0
    dt: float = 0.0

    @property
    def landed(self) -> np.ndarray:
        return np.isfinite(self.land_time_s)


def _land_within(model, pos, vel, k, c, omega, h_full, iters: int = 8):
    """For particles whose step of length h_full crosses the ground, find the crossing.

    Initial guess from the cubic Hermite interpolant of z over the step, then
    Newton on the RK4 sub-step length h: h <- h - (z(h) - z_g) / v_z(h).
    Returns (h, pos, vel) at the crossing; z is set to the ground exactly.
    """
    zg = model.ground_z_m
    n = pos.shape[0]
    h_full = np.broadcast_to(np.asarray(h_full, dtype=float).reshape(-1), (n,)).copy()
    # Linear guess refined by Newton; start from the secant of z over the step.
    p1, v1 = _rk4(model, pos, vel, h_full[:, None], k, c, omega)
    z0, z1 = pos[:, 2], p1[:, 2]
    frac = np.clip((z0 - zg) / np.where(z0 - z1 > 0, z0 - z1, 1.0), 0.0, 1.0)
    h = frac * h_full
    for _ in range(iters):
        p, v = _rk4(model, pos, vel, h[:, None], k, c, omega)
        vz = np.where(v[:, 2] < 0, v[:, 2], -1e-12)
        dh = -(p[:, 2] - zg) / vz
        h = np.clip(h + dh, 0.0, h_full)
        if np.all(np.abs(dh) < 1e-15 + 1e-13 * h_full):
            break
    p, v = _rk4(model, pos, vel, h[:, None], k, c, omega)
    p[:, 2] = zg
    return h, p, v


def fly_to_ground(model: FlightModel, pos, vel, diameter, density, *, t0, dt: float = 1e-3,
                  t_max: float = 10.0, snapshot_times=None, omega=None) -> FlightResult:
    """Fly N particles from their launch states until they land.

    ``pos``, ``vel`` (N,3) at launch times ``t0`` (scalar or (N,)); ``diameter``,
    ``density`` scalars or (N,). The clock ticks at k·dt; each particle enters
    at its own t0 with a partial first step to the next tick (module docstring).
    A particle is given up (NaN landing, its state in ``final_*``) once it has
    flown ``t_max`` seconds (checked at ticks) without landing. Particles
    launched at or below the ground land at once, where they are.

    ``snapshot_times``: absolute times at which to record every particle's
    position (and velocity), each evaluated exactly by an RK4 sub-step from the
    last tick (or the launch) before it.
    """
    if not dt > 0:
        raise ValueError("dt must be positive")
    P = np.atleast_2d(np.asarray(pos, dtype=float))
    V = np.atleast_2d(np.asarray(vel, dtype=float))
    n = P.shape[0]
    if P.shape != (n, 3) or V.shape != (n, 3):
        raise ValueError("pos and vel must both be (N, 3)")
    T0 = np.broadcast_to(np.asarray(t0, dtype=float), (n,)).copy()
    K = _col(model.drag_factor(diameter, density), n).copy()
    C = _col(model.magnus_factor(density), n).copy()
    W = _check_omega(model, omega, n)
    W = None if W is None else np.array(W)
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(V)) and np.all(np.isfinite(T0))):
        raise ValueError("launch positions, velocities and times must be finite")

    zg = model.ground_z_m
    land_t = np.full(n, np.nan)
    land_p = np.full((n, 3), np.nan)
    land_v = np.full((n, 3), np.nan)
    fin_t = T0.copy()
    fin_p = P.copy()
    fin_v = V.copy()
    snaps_t = sorted(float(t) for t in (snapshot_times or ()))
    snaps = {t: np.full((n, 3), np.nan) for t in snaps_t}
    snapv = {t: np.full((n, 3), np.nan) for t in snaps_t}

    # Particles starting at or below the ground land at launch.
    below = P[:, 2] <= zg
    land_t[below] = T0[below]
    land_p[below] = P[below]
    land_v[below] = V[below]

    order = np.argsort(T0, kind="stable")
    order = order[~below[order]]
    tick = np.floor(T0[order] / dt).astype(np.int64)  # interval each one enters in
    nxt = 0  # next entry in `order` to launch
    si = 0  # next snapshot to take
    # active set
    a_idx = np.empty(0, dtype=np.int64)
    a_p = np.empty((0, 3))
    a_v = np.empty((0, 3))
    a_t = np.empty(0)
    steps = 0
    k = int(tick[0]) if len(order) else 0
    while nxt < len(order) or len(a_idx):
        if not len(a_idx) and tick[nxt] > k:
            k = int(tick[nxt])  # skip idle clock intervals
        t_k1 = (k + 1) * dt
        # enter everything launched in [k dt, (k+1) dt)
        j = nxt
        while j < len(order) and tick[j] <= k:
            j += 1
        if j > nxt:
            new = order[nxt:j]
            a_idx = np.concatenate([a_idx, new])
            a_p = np.concatenate([a_p, P[new]])
            a_v = np.concatenate([a_v, V[new]])
            a_t = np.concatenate([a_t, T0[new]])
            nxt = j
        ak, ac = K[a_idx], C[a_idx]
        aw = None if W is None else W[a_idx]
        h = np.maximum(t_k1 - a_t, 0.0)
        new_p, new_v = _rk4(model, a_p, a_v, h[:, None], ak, ac, aw)
        steps += 1
        # landings in this interval
        hit = new_p[:, 2] <= zg
        lt = np.full(len(a_idx), np.inf)
        if np.any(hit):
            hw = None if aw is None else aw[hit]
            hh, hp, hv = _land_within(model, a_p[hit], a_v[hit], ak[hit], ac[hit], hw, h[hit])
            gi = a_idx[hit]
            lt[hit] = a_t[hit] + hh
            land_t[gi] = lt[hit]
            land_p[gi] = hp
            land_v[gi] = hv
            fin_t[gi] = lt[hit]
            fin_p[gi] = hp
            fin_v[gi] = hv
        # snapshots in [a_t, t_k1): sub-step from each particle's current state
        while si < len(snaps_t) and snaps_t[si] < t_k1:
            ts = snaps_t[si]
            m = (a_t <= ts) & (ts < lt)
            if np.any(m):
                sw = None if aw is None else aw[m]
                sp, sv = _rk4(model, a_p[m], a_v[m], (ts - a_t[m])[:, None], ak[m], ac[m], sw)
                snaps[ts][a_idx[m]] = sp
                snapv[ts][a_idx[m]] = sv
            si += 1
        # advance, drop landed and timed-out
        keep = ~hit & (t_k1 - T0[a_idx] < t_max)
        out = ~hit & ~keep
        if np.any(out):
            gi = a_idx[out]
            fin_t[gi] = t_k1
            fin_p[gi] = new_p[out]
            fin_v[gi] = new_v[out]
        a_idx, a_p, a_v = a_idx[keep], new_p[keep], new_v[keep]
        a_t = np.full(len(a_idx), t_k1)
        k += 1
    return FlightResult(land_time_s=land_t, land_pos_m=land_p, land_vel_mps=land_v,
                        final_time_s=fin_t, final_pos_m=fin_p, final_vel_mps=fin_v,
                        snapshots=snaps, snapshot_velocities=snapv, steps=steps, dt=dt)


@dataclass
class ReferenceLanding:
    """High-accuracy landing of one particle: flight time, landing state, the solution."""

    time_s: float
    pos_m: np.ndarray
    vel_mps: np.ndarray
    solution: object


def reference_trajectory(model: FlightModel, pos0, vel0, diameter, density, *, omega=None,
                         t_max: float = 60.0, rtol: float = 1e-12, atol: float = 1e-13) -> ReferenceLanding:
    """One particle integrated by scipy's DOP853 (rtol 1e-12) to the ground event.

    ``time_s`` is the flight time from launch (not an absolute time). The
    solution carries a dense output (``solution.sol``) for checking
    intermediate positions. Raises ``RuntimeError`` if it does not land
    within ``t_max``.
    """
    from scipy.integrate import solve_ivp

    k = _col(model.drag_factor(diameter, density), 1)
    c = _col(model.magnus_factor(density), 1)
    w = _check_omega(model, None if omega is None else np.reshape(omega, (1, 3)), 1)
    zg = model.ground_z_m

    def rhs(_t, y):
        a = acceleration_from_factors(model, y[3:].reshape(1, 3), k, c, w)[0]
        return np.concatenate([y[3:], a])

    def ground(_t, y):
        return y[2] - zg

    ground.terminal = True
    ground.direction = -1
    y0 = np.concatenate([np.asarray(pos0, dtype=float).reshape(3), np.asarray(vel0, dtype=float).reshape(3)])
    sol = solve_ivp(rhs, (0.0, t_max), y0, method="DOP853", rtol=rtol, atol=atol,
                    events=ground, dense_output=True)
    if not sol.t_events[0].size:
        raise RuntimeError("reference trajectory did not reach the ground within t_max")
    y = sol.y_events[0][0]
    p = y[:3].copy()
    p[2] = zg
    return ReferenceLanding(time_s=float(sol.t_events[0][0]), pos_m=p, vel_mps=y[3:].copy(), solution=sol)


def vacuum_landing(pos0, vel0, g: float, ground_z: float):
    """Closed-form projectile landing in vacuum: ``(flight_time, land_pos)``.

    Solves z0 + v_z t - g t²/2 = ground_z for its later root
    t = (v_z + sqrt(v_z² + 2 g (z0 - ground_z))) / g. Vectorised over leading
    axes; inf / NaN where the particle never reaches the ground (g = 0 and
    v_z >= 0) or starts below it and rises forever.
    """
    p = np.asarray(pos0, dtype=float)
    v = np.asarray(vel0, dtype=float)
    z0, vz = p[..., 2], v[..., 2]
    if g > 0:
        disc = vz * vz + 2.0 * g * (z0 - ground_z)
        t = (vz + np.sqrt(np.where(disc >= 0, disc, np.nan))) / g
    elif g == 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(vz < 0, (ground_z - z0) / vz, np.inf)
    else:
        raise ValueError("gravity must be >= 0 (it points down, -z)")
    t = np.asarray(t, dtype=float)
    land = p + v * t[..., None]
    land[..., 2] = np.where(np.isfinite(t), ground_z, np.nan)
    return t, land


def accuracy_table(dts=(1e-1, 5e-2, 3e-2, 2e-2, 1e-2, 5e-3, 2e-3, 1e-3), *, speed_mps: float = 25.0,
                   diameters_m=(1.25e-3, 3.75e-3, 7.5e-3, 12.5e-3, 25e-3),
                   elevations_deg=(-20.0, 0.0, 20.0, 40.0, 60.0, 80.0), density: float = 800.0,
                   model: FlightModel | None = None) -> dict[float, float]:
    """Worst landing-position error (m) of :func:`fly_to_ground` per dt, against the reference.

    Launches at ``speed_mps`` toward +y from (0, 0, 0) with the given
    elevations, one row per (diameter, elevation), each with a launch time
    off the clock grid so the partial first step is exercised.
    """
    model = model or FlightModel()
    rows = [(d, e) for d in diameters_m for e in elevations_deg]
    pos = np.zeros((len(rows), 3))
    vel = np.array([[0.0, speed_mps * math.cos(math.radians(e)), speed_mps * math.sin(math.radians(e))]
                    for _, e in rows])
    diam = np.array([d for d, _ in rows])
    ref = np.array([reference_trajectory(model, pos[i], vel[i], diam[i], density).pos_m
                    for i in range(len(rows))])
    t0 = 0.123456789
    out = {}
    for dt in dts:
        res = fly_to_ground(model, pos, vel, diam, density, t0=t0, dt=dt)
        out[float(dt)] = float(np.max(np.linalg.norm(res.land_pos_m - ref, axis=1)))
    return out


if __name__ == "__main__":  # python -m spreader_mj.sim.flight: print the dt / error table
    for dt, err in accuracy_table().items():
        print(f"dt = {dt:7.4f} s   worst landing error = {err:.3e} m")
