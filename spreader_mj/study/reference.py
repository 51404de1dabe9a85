r"""The reference yardstick: one particle on one blade of the tilted, spinning +x disc.

This is the study's single-particle problem (SPEC §4.1), derived afresh from the
SPEC's frames (§2) and integrated to tight tolerances, so that the MuJoCo scenes
and the study's own explicit-Euler scheme can be measured against it.

World frame and placement
-------------------------
The world frame is the SPEC's O-xyz (x rear, y throw side, z up, gravity
(0, 0, -g)) **translated so that the +x disc's centre is the origin**: add
``frames.disc_centre(side=+1, spacing_m=Lp)`` (x = +Lp/2 = +0.16 m by default) to
``position_world_m`` to get machine-frame positions. Directions and velocities
need no change. The disc face is the plane through the origin normal to x′.

Frames (all from :mod:`spreader_mj.machine.frames`)
-------------------------------------------
Disc axes of the +x disc: x′ = (-sin α, 0, cos α), y′ = (0, 1, 0),
z′ = (cos α, 0, sin α). Blade axes at face angle φ:
z″ = cos φ z′ - sin φ y′, y″ = sin φ z′ + cos φ y′, x″ = x′. The spin vector
is Ω = +ω x′ (``frames.spin_vector``); with it dz″/dt = Ω × z″ = ω y″, i.e.
the blade moves along y″ and φ(t) = φ0 - ω t. Both triples are left-handed, so
no cross product is ever taken in their components: every vector is held in
a right-handed frame instead (below).

Rotating frame B
----------------
B is the world frame carried along by the disc: a vector with B-components
w_B has world components R(t) w_B, where R(t) is the proper rotation by the
angle ω t about x′ (Rodrigues), R(0) = 1. In B the blade is fixed: its axes
are the world vectors of ``frames.blade_axes(φ0)`` for all t (checked against
``blade_axes(φ0 - ωt)`` in the tests). Blade unit vectors in B: the root line
z = z″(φ0), the working-side normal n = (cos τ, sin τ, 0)″, the up-the-blade
direction u = (sin τ, -cos τ, 0)″, the face normal x = x″ = sin τ u + cos τ n;
(z, u, n) is orthonormal.

Coordinates
-----------
The contact point of the particle with the blade is  r z + s u  (r along the
root line from the disc centre, s ≥ 0 up the blade plane from the face). A
point mass sits at the contact point; a sphere of radius ρ has its centre at

    p = r z + s u + (ρ + d) n,

d ≥ 0 being the gap to the blade (d = 0 while on it). Touching the face means
x·p = ρ; on the blade that is s = s_f = ρ tan(τ/2) (s_f = 0 for the point mass),
so the blade region off the face is s > s_f. The blade constraint is built
into the coordinates (minimal coordinates: d ≡ 0 while attached), so there is
no constraint drift to control. Because z, u, n are constant in B the relative
velocity and acceleration are  v = ṙ z + ṡ u + ḋ n  and  r̈ z + s̈ u + d̈ n.

Equations of motion (per unit mass)
-----------------------------------
Newton in the rotating frame (Ω constant):

    r̈ z + s̈ u + d̈ n = g_B(t) - 2 Ω × v - Ω × (Ω × p) + N_b n + F_b + N_f x + F_f,

g_B(t) = R(t)ᵀ (0, 0, -g) (gravity turns in B), N_b, F_b the blade's normal
and friction force, N_f, F_f the face's (each zero where there is no contact).
Projected on z, u and n this is the familiar planar form; for the point mass
on the blade, in blade components (a, b, c) = (s sin τ, -s cos τ, r) the
fictitious terms are  f = (0, ω² b - 2ω ċ, ω² c + 2ω ḃ)  (Ω = ω x″ and
dz″/dt = ω y″, dy″/dt = -ω z″), giving

    r̈ = g·z + ω² r - 2ω cos τ ṡ + F_b·z + F_f·z,
    s̈ = g·u + ω² cos²τ s + 2ω cos τ ṙ + F_b·u + N_f sin τ,
    N_b = -g·n + ω² sin τ cos τ s + 2ω sin τ ṙ - N_f cos τ.

For τ < 90° the Coriolis term 2ω cos τ ṙ drives the particle up the blade
(it leaves over the free edge); at τ = 90° it presses only on the blade.
The tests check these against Newton in the inertial frame (finite
differences of the world-frame velocity).

The sphere's rotation: I = (2/5) m ρ², absolute spin ω_s = Ω + w (w is the
spin relative to the disc, in B). Euler's equation I dω_s/dt = T with
dω_s/dt = dw/dt|_B + Ω × w gives

    (2/5) ρ² (ẇ + Ω × w) = -ρ n × F_b - ρ x × F_f

(the contact points are at -ρ n and -ρ x from the centre; normal forces pass
through the centre and exert no torque). No rolling resistance is modelled.

A sphere at rest against the blade is pushed off it: its centre lies ρ ahead
of the root line's plane, so the centrifugal force has a component
ω² (ρ sin²τ - s sin τ cos τ) along +n. ``detach="exit"`` (the default, the
study's rule) stops with ``normal_force`` then; ``detach="fly"`` lets it fly
free (d > 0, same equations without the blade's forces) until it comes back
to the blade (Coriolis brings it back within about a millisecond) and
re-attaches in a plastic, frictionless impact.

Contacts: unilateral, with Coulomb friction (one coefficient μ = k_f for the
blade and the face by default; a separate static coefficient is optional)
---------------------------------------------------------------------------
Slip velocities (contact material point relative to the surface, at rest in
B):  c_b = v - ρ w × n,  c_f = v - ρ w × x  (= v for the point mass).
Each active contact is in one of two states:

* slipping: F = -μ N ĉ, ĉ = c/|c| (kinetic friction against the slip; for a
  contact starting from rest ĉ is taken opposite to the force the contact
  would need to stick, exact for a single contact, whose tangential
  response is isotropic: 1/m for the point mass, 7/(2m) for the sphere);
* sticking (rolling, for the sphere): dc/dt = 0 with whatever tangential
  force that takes, valid while |F| ≤ μ_s N.

Given the state and the contact states the unknowns (r̈, s̈, d̈, ẇ, N_b, N_f,
F_b, F_f) follow from one 12×12 linear system (Newton, Euler, d̈ = 0 or
N_b = 0, x·a = 0 or N_f = 0, and the two friction laws). The corner states
(on blade and face and sticking at one of them) are over-determined: the split
of friction between the two contacts is statically indeterminate; they are
solved in least squares, i.e. with the minimum-norm split — a stated
simplification. A contact set is accepted when every active normal force
pushes (N ≥ 0) and no inactive candidate contact would be penetrated.

Hybrid events (DOP853 with event location; every event ends a segment):

* exits: N_b falls to 0 (``normal_force``: the blade would have to pull;
  only with ``detach="exit"``), s reaches h_b (``top_edge``: over the free
  edge, judged by the contact point), r reaches R (``tip``), r falls to the
  blade root (``root``, only for unusual parameters), or t reaches t_end
  (``t_end``);
* mode changes: the face is hit (plastic, frictionless impact: the velocity
  component into the face, and into the blade if attached, is removed; w
  unchanged), N_f falls to 0 (lifts off the face), with ``detach="fly"`` N_b
  falls to 0 or the blade is hit again (d = 0, same impact rule), |F| reaches
  μ_s N (stick → slip), |c| falls below 1e-8 m/s (slip → stick; the residual
  slip, under 1e-8 m/s, is kept rather than projected away).

A slip that dies away in two dimensions is stiff: the friction direction ĉ
turns at a rate ~ μ N / (m |c|), which blows up as |c| → 0 and stalls an
explicit integrator just before the stick. While a slowing slip is below
``EPS_NEAR`` = 1e-3 m/s the segment is therefore integrated with the implicit
Radau IIA method (order 5, same tolerances) instead of DOP853; it is a few
microseconds of simulated time.

The sphere does not simply tend to the point mass as ρ → 0: a rolling
sphere's translational inertia is 7/5 m at any size, and even a slipping one
keeps the rolling velocity ρ w × n that friction gives it (ρ ẇ is independent
of ρ), which turns its slip direction c away from v. Without friction it
tends to the point mass at O(ρ). On the spinning blade at μ = 0.11 it slips
throughout (rolling would need |F| = 2/7 of the driving force, ≈ 0.29 ω² r,
against μ N ≈ 0.22 ω² r), and tends at O(ρ) to a limit within about 1e-3 m/s
of the point mass (τ = 80°, SPEC §5 start); the tests show both.

Jacobi integral (conservation check)
------------------------------------
J = ½|v|² + ⅕ ρ² |w|² - ½|Ω × p|²  (per unit mass) obeys
dJ/dt = g_B·v + F_b·c_b + F_f·c_f (impacts aside): it is constant without
gravity and friction (and while rolling without gravity), and decreases by
the friction work.

The study's scheme
------------------
:func:`solve_euler` integrates the same right-hand side with a fixed-step
explicit Euler step (the study integrated explicitly for 0.025 s). Exits are
placed by linear interpolation inside the step where an exit function changes
sign; mode changes happen at step ends. It converges at first order.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.integrate import solve_ivp

from spreader_mj.machine import frames
from spreader_mj.config.params import Config, Contact, Geometry, Material, Operation, ParameterError, rpm_to_radps
from spreader_mj.config.rules import NONNEGATIVE, Bounds, bounded, check_fields, field_bounds, one_of, out_of_range

EXIT_REASONS = ("normal_force", "top_edge", "tip", "root", "t_end")
DETACH_RULES = ("exit", "fly")
STATE_NAMES = ("r_m", "s_m", "d_m", "rdot_mps", "sdot_mps", "ddot_mps",
               "w_x2_radps", "w_y2_radps", "w_z2_radps")
"""Columns of ``BladeResult.state``: contact-point radius r and height s, gap d to the
blade, their rates, and the sphere's spin relative to the disc projected on x″, y″, z″
(zero for a point mass)."""

EPS_STICK = 1e-8
"""Slip speed (m/s) below which a slipping contact switches to sticking/rolling."""
EPS_NEAR = 1e-3
"""Slip speed (m/s) below which a slowing slip is integrated with Radau (see below)."""
_EPS_SELECT = 2e-8
_TOL = 1e-12

PHI0_BOUNDS = Bounds(-360.0, 360.0)
"""Allowed face angle φ0 of the blade at t = 0, degrees."""
T_END_BOUNDS = Bounds(0.0, 10.0, lo_inclusive=False)
"""Allowed end time of an integration, seconds."""


def euler_dt_bounds(t_end_s: float) -> Bounds:
    """Allowed fixed step of :func:`solve_euler`, seconds: at least 1e-8 (2.5 million steps in the
    study's 25 ms), at most the whole ``t_end_s``."""
    return Bounds(1e-8, t_end_s, hi_name="t_end_s")


def particle_radius_bounds(blade_height_m: float) -> Bounds:
    """Allowed sphere radius, metres: 0 (a point mass) up to, not including, the blade's height."""
    return NONNEGATIVE.replace(hi=blade_height_m, hi_name="blade_height_m")


@dataclass(frozen=True)
class BladeProblem:
    """The single-particle problem on the +x disc (SPEC §4.1). Units in the names."""

    tau_deg: float = bounded(80.0, field_bounds(Geometry, "tau_deg"))
    speed_rpm: float = bounded(700.0, field_bounds(Operation, "speed_rpm").replace(lo_inclusive=True))
    """0 rpm too, unlike a run: a still disc tests the rolling and slipping under gravity alone."""
    friction: float = bounded(0.11, field_bounds(Contact, "steel_friction"))
    """Coulomb coefficient k_f of blade and face (kinetic; also static unless set)."""
    radius_m: float = bounded(0.25, field_bounds(Geometry, "disc_radius_m"))
    """Disc radius R (the blade ends at the rim)."""
    tilt_deg: float = bounded(75.0, field_bounds(Geometry, "disc_tilt_deg"))
    blade_root_radius_m: float = bounded(0.04, field_bounds(Geometry, "blade_root_radius_m"))
    """Below ``radius_m`` too (checked across the fields)."""
    blade_height_m: float = bounded(0.06, field_bounds(Geometry, "blade_height_m"))
    gravity_mps2: float = bounded(9.81, field_bounds(Material, "gravity_mps2"))
    particle_radius_m: float = bounded(0.0, NONNEGATIVE)
    """0 is the study's point mass; > 0 a uniform sphere that may roll or slip
    (below ``blade_height_m``: :func:`particle_radius_bounds`)."""
    static_friction: float | None = bounded(None, field_bounds(Contact, "steel_friction"))
    """Static coefficient for sticking/rolling; None uses ``friction``."""
    detach: str = one_of("exit", DETACH_RULES)
    """When the blade would have to pull: "exit" (stop, ``normal_force``) or "fly"."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.blade_root_radius_m >= self.radius_m:
            inside = NONNEGATIVE.replace(hi=self.radius_m, hi_name="radius_m")
            raise out_of_range("blade_root_radius_m", self.blade_root_radius_m, inside.text())
        sphere = particle_radius_bounds(self.blade_height_m)
        if not sphere.contains(self.particle_radius_m):
            raise out_of_range("particle_radius_m", self.particle_radius_m, sphere.text())

    @classmethod
    def from_config(cls, config: Config, **overrides: Any) -> "BladeProblem":
        """The problem of ``config`` (τ, speed, steel friction, geometry, g), fields overridable."""
        g = config.geometry
        values = dict(tau_deg=g.tau_deg, speed_rpm=config.operation.speed_rpm,
                      friction=config.contact.steel_friction, radius_m=g.disc_radius_m,
                      tilt_deg=g.disc_tilt_deg, blade_root_radius_m=g.blade_root_radius_m,
                      blade_height_m=g.blade_height_m, gravity_mps2=config.material.gravity_mps2)
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ParameterError(f"unknown BladeProblem field(s): {', '.join(sorted(unknown))}")
        values.update(overrides)
        return cls(**values)

    @property
    def omega_radps(self) -> float:
        """Disc speed in rad/s."""
        return rpm_to_radps(self.speed_rpm)

    def start_bounds(self) -> dict[str, Bounds]:
        """Allowed start on the blade: ``r0_m`` along the root line, ``height0_m`` up the blade plane
        (a sphere's centre at least its radius off the face: on the face or above)."""
        s_face = self.particle_radius_m * math.tan(math.radians(self.tau_deg) / 2.0)
        return {"r0_m": Bounds(self.blade_root_radius_m, self.radius_m, hi_inclusive=False,
                               lo_name="blade_root_radius_m", hi_name="radius_m"),
                "height0_m": Bounds(s_face, self.blade_height_m, hi_inclusive=False,
                                    lo_name="on the face", hi_name="blade_height_m")}


@dataclass(frozen=True, eq=False)
class BladeResult:
    """State at exit (or at t_end) and the trajectory that led there."""

    t_s: float
    exit_reason: str
    v_rel_blade_mps: np.ndarray
    """Velocity relative to the blade, components along x″, y″, z″ (blade axes at exit)."""
    v_abs_world_mps: np.ndarray
    """Absolute (inertial) velocity, world frame."""
    v_abs_speed_mps: float
    radius_m: float
    """Radius r of the blade contact point along the root line."""
    height_m: float
    """Height s of the blade contact point up the blade plane."""
    position_world_m: np.ndarray
    """Particle (sphere centre) position, world axes, +x disc centre at the origin."""
    t: np.ndarray
    """Times of the trajectory samples (integrator steps, segments joined)."""
    state: np.ndarray
    """Trajectory, shape (len(t), 9), columns :data:`STATE_NAMES`."""
    problem: BladeProblem
    phi0_deg: float
    method: str = "DOP853"
    """"DOP853", "DOP853+Radau" (a slip came to rest, see the module notes) or "Euler"."""
    mode_changes: tuple = ()
    """(t, description) of the initial contact mode and of every change."""
    n_rhs: int = 0
    """Right-hand-side (contact solve) evaluations."""
    _sample: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "t_s": float(self.t_s),
            "exit_reason": self.exit_reason,
            "v_rel_blade_mps": [float(v) for v in self.v_rel_blade_mps],
            "v_abs_world_mps": [float(v) for v in self.v_abs_world_mps],
            "v_abs_speed_mps": float(self.v_abs_speed_mps),
            "radius_m": float(self.radius_m),
            "height_m": float(self.height_m),
        }

    def sample(self, times) -> np.ndarray:
        """State (columns :data:`STATE_NAMES`) at ``times`` from the dense output, shape (N, 9)."""
        if self._sample is None:
            raise ValueError("this result has no dense output (explicit Euler)")
        return self._sample(np.atleast_1d(np.asarray(times, dtype=float)))

    def world_kinematics(self, times=None) -> tuple[np.ndarray, np.ndarray]:
        """World positions and absolute velocities, each (N, 3), at ``times`` (default: ``t``)."""
        if times is None:
            times, state = self.t, self.state
        else:
            times = np.atleast_1d(np.asarray(times, dtype=float))
            state = self.sample(times)
        sys = _System(self.problem, self.phi0_deg)
        pos, vel = zip(*(sys.world_kinematics(ti, sys.state_from_blade(yi))
                         for ti, yi in zip(times, state)))
        return np.array(pos), np.array(vel)


def _cross(a, b) -> np.ndarray:
    """Right-handed cross product of two 3-vectors (np.cross is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) * math.cos(angle) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * np.outer(k, k)


@dataclass(frozen=True)
class _Mode:
    blade: bool
    face: bool
    stick_b: bool = False
    stick_f: bool = False
    dir_b: tuple | None = None
    dir_f: tuple | None = None

    def describe(self) -> str:
        parts = []
        if self.blade:
            parts.append("blade " + ("stick" if self.stick_b else "slip"))
        if self.face:
            parts.append("face " + ("stick" if self.stick_f else "slip"))
        return ", ".join(parts) or "free flight"


@dataclass
class _Forces:
    acc: np.ndarray  # (rdd, sdd, ddd, wd0, wd1, wd2), wd in B
    nb: float
    nf: float
    fb: np.ndarray
    ff: np.ndarray


class _System:
    """Geometry in the rotating frame B, the contact solve and the event functions.

    Internal state y (B components for w): [r, s, d, ṙ, ṡ, ḋ, w0, w1, w2].
    """

    def __init__(self, problem: BladeProblem, phi0_deg: float):
        self.problem = problem
        self.omega = problem.omega_radps
        alpha = math.radians(problem.tilt_deg)
        tau = math.radians(problem.tau_deg)
        self.rho = float(problem.particle_radius_m)
        self.kappa = 0.4 * self.rho**2  # I / m
        self.mu = float(problem.friction)
        self.mu_s = float(problem.friction if problem.static_friction is None else problem.static_friction)
        self.axis = frames.disc_axes(side=1, tilt_rad=alpha)[0]
        self.Omega = frames.spin_vector(side=1, tilt_rad=alpha, omega_radps=self.omega)
        self.g_world = np.array([0.0, 0.0, -problem.gravity_mps2])
        self._k_x_g = _cross(self.axis, self.g_world)
        self._k_k_g = self.axis * (self.axis @ self.g_world)
        X0 = frames.blade_axes(side=1, tilt_rad=alpha, phi_rad=math.radians(phi0_deg))
        self.X0 = X0
        self.x, self.y2, self.z = X0[0], X0[1], X0[2]
        self.n = X0.T @ frames.blade_normal(tau)
        self.u = X0.T @ frames.blade_up(tau)
        self.sin_tau, self.cos_tau = math.sin(tau), math.cos(tau)
        self.s_face = self.rho * math.tan(tau / 2.0)
        rho = self.rho
        self.c_bz = rho * _cross(self.n, self.z)
        self.c_bu = rho * _cross(self.n, self.u)
        self.c_fz = rho * _cross(self.x, self.z)
        self.c_fy = rho * _cross(self.x, self.y2)
        self.nrhs = 0
        self._cache_key = None
        self._cache_val = None

    # --- frames -----------------------------------------------------------
    def rotation(self, t: float) -> np.ndarray:
        return _rodrigues(self.axis, self.omega * t) if self.omega else np.eye(3)

    def gravity_B(self, t: float) -> np.ndarray:
        # R(t)ᵀ g: g turned by -ωt about the spin axis k (Rodrigues)
        if not self.omega:
            return self.g_world
        c, s = math.cos(self.omega * t), math.sin(self.omega * t)
        return c * self.g_world - s * self._k_x_g + (1.0 - c) * self._k_k_g

    def position_B(self, y: np.ndarray) -> np.ndarray:
        return y[0] * self.z + y[1] * self.u + (self.rho + y[2]) * self.n

    def velocity_B(self, y: np.ndarray) -> np.ndarray:
        return y[3] * self.z + y[4] * self.u + y[5] * self.n

    def face_gap(self, y: np.ndarray) -> float:
        return y[1] * self.sin_tau + (self.rho + y[2]) * self.cos_tau - self.rho

    def world_kinematics(self, t: float, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = self.rotation(t)
        p = self.position_B(y)
        return R @ p, R @ (self.velocity_B(y) + _cross(self.Omega, p))

    def state_to_blade(self, y: np.ndarray) -> np.ndarray:
        out = np.array(y, dtype=float, copy=True)
        out[6:9] = self.X0 @ y[6:9]
        return out

    def state_from_blade(self, yb: np.ndarray) -> np.ndarray:
        out = np.array(yb, dtype=float, copy=True)
        out[6:9] = self.X0.T @ yb[6:9]
        return out

    def jacobi(self, y: np.ndarray) -> float:
        v = self.velocity_B(y)
        p = self.position_B(y)
        return 0.5 * v @ v + 0.5 * self.kappa * (y[6:9] @ y[6:9]) - 0.5 * np.sum(_cross(self.Omega, p) ** 2)

    def slips(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = self.velocity_B(y)
        w = y[6:9]
        return v - self.rho * _cross(w, self.n), v - self.rho * _cross(w, self.x)

    # --- contact solve ----------------------------------------------------
    @staticmethod
    def _dir(slip: np.ndarray, stored: tuple | None) -> np.ndarray:
        speed = float(np.linalg.norm(slip))
        if stored is not None and speed < _EPS_SELECT:
            return np.asarray(stored)
        if speed > 0.0:
            return slip / speed
        return np.zeros(3) if stored is None else np.asarray(stored)

    def forces(self, t: float, y: np.ndarray, mode: _Mode) -> _Forces:
        key = (t, y.tobytes(), mode)
        if key == self._cache_key:
            return self._cache_val
        self.nrhs += 1
        z, u, n, x, y2 = self.z, self.u, self.n, self.x, self.y2
        p = self.position_B(y)
        v = self.velocity_B(y)
        w = y[6:9]
        Om = self.Omega
        slip_b, slip_f = self.slips(y)
        A = np.zeros((12, 12))
        b = np.zeros(12)
        # unknowns X = [rdd, sdd, ddd, wd0, wd1, wd2, nb, nf, fbz, fbu, ffz, ffy] (per unit mass)
        A[0:3, 0], A[0:3, 1], A[0:3, 2] = z, u, n
        A[0:3, 6], A[0:3, 7] = -n, -x
        A[0:3, 8], A[0:3, 9], A[0:3, 10], A[0:3, 11] = -z, -u, -z, -y2
        b[0:3] = self.gravity_B(t) - 2.0 * _cross(Om, v) - _cross(Om, _cross(Om, p))
        if self.rho > 0.0:
            A[3:6, 3:6] = self.kappa * np.eye(3)
            A[3:6, 8], A[3:6, 9], A[3:6, 10], A[3:6, 11] = self.c_bz, self.c_bu, self.c_fz, self.c_fy
            b[3:6] = -self.kappa * _cross(Om, w)
        else:
            A[3:6, 3:6] = np.eye(3)
        if mode.blade:
            A[6, 2] = 1.0                       # d̈ = 0
        else:
            A[6, 6] = 1.0                       # N_b = 0
        if mode.face:
            A[7, 1], A[7, 2] = self.sin_tau, self.cos_tau  # x·a = 0
        else:
            A[7, 7] = 1.0                       # N_f = 0
        if not mode.blade:
            A[8, 8] = A[9, 9] = 1.0
        elif mode.stick_b:  # d(c_b)/dt = a - ρ ẇ × n = 0 along z and u
            A[8, 0], A[8, 3:6] = 1.0, -self.c_bz
            A[9, 1], A[9, 3:6] = 1.0, -self.c_bu
        else:
            d = self._dir(slip_b, mode.dir_b)
            A[8, 8], A[8, 6] = 1.0, self.mu * (d @ z)
            A[9, 9], A[9, 6] = 1.0, self.mu * (d @ u)
        if not mode.face:
            A[10, 10] = A[11, 11] = 1.0
        elif mode.stick_f:  # d(c_f)/dt = a - ρ ẇ × x = 0 along z and y″
            A[10, 0], A[10, 3:6] = 1.0, -self.c_fz
            A[11, 1], A[11, 2], A[11, 3:6] = u @ y2, n @ y2, -self.c_fy
        else:
            d = self._dir(slip_f, mode.dir_f)
            A[10, 10], A[10, 7] = 1.0, self.mu * (d @ z)
            A[11, 11], A[11, 7] = 1.0, self.mu * (d @ y2)
        if mode.blade and mode.face and (mode.stick_b or mode.stick_f):
            X = np.linalg.lstsq(A, b, rcond=1e-12)[0]  # statically indeterminate friction split
        else:
            X = np.linalg.solve(A, b)
        if mode.blade:  # exact zeros, no round-off drift off the constraints
            X[2] = 0.0
            if mode.face:
                X[1] = 0.0
        out = _Forces(acc=X[0:6], nb=float(X[6]), nf=float(X[7]),
                      fb=X[8] * z + X[9] * u, ff=X[10] * z + X[11] * y2)
        self._cache_key, self._cache_val = key, out
        return out

    def rhs(self, t: float, y: np.ndarray, mode: _Mode) -> np.ndarray:
        f = self.forces(t, y, mode)
        dy = np.empty(9)
        dy[0:3] = y[3:6]
        dy[3:9] = f.acc
        return dy

    # --- events -----------------------------------------------------------
    def exit_functions(self, mode: _Mode) -> list[tuple[str, int, Callable]]:
        p = self.problem
        out = [
            ("tip", 1, lambda t, y: y[0] - p.radius_m),
            ("top_edge", 1, lambda t, y: y[1] - p.blade_height_m),
            ("root", -1, lambda t, y: y[0] - p.blade_root_radius_m),
        ]
        if mode.blade and p.detach == "exit":
            out.append(("normal_force", -1, lambda t, y: self.forces(t, y, mode).nb))
        return out

    def mode_functions(self, mode: _Mode, stiff: bool = False) -> list[tuple[str, int, Callable]]:
        out = []
        if mode.blade:
            if self.problem.detach == "fly":
                out.append(("blade_lift", -1, lambda t, y: self.forces(t, y, mode).nb))
        else:
            out.append(("blade_hit", -1, lambda t, y: y[2]))
        if mode.face:
            out.append(("face_lift", -1, lambda t, y: self.forces(t, y, mode).nf))
        else:
            out.append(("face_hit", -1, lambda t, y: self.face_gap(y)))

        def stick_margin(which):
            def g(t, y):
                f = self.forces(t, y, mode)
                if which == "b":
                    return self.mu_s * f.nb - np.linalg.norm(f.fb)
                return self.mu_s * f.nf - np.linalg.norm(f.ff)
            return g

        def slip_speed(which):
            def g(t, y):
                return np.linalg.norm(self.slips(y)[0 if which == "b" else 1]) - EPS_STICK
            return g

        def near_speed(which, level):
            def g(t, y):
                return np.linalg.norm(self.slips(y)[0 if which == "b" else 1]) - level
            return g

        for which, on, stuck in (("b", mode.blade, mode.stick_b), ("f", mode.face, mode.stick_f)):
            if on:
                out.append((f"slip_{which}" if stuck else f"stick_{which}", -1,
                            stick_margin(which) if stuck else slip_speed(which)))
                if not stuck and stiff:
                    out.append((f"far_{which}", 1, near_speed(which, 2.0 * EPS_NEAR)))
                elif not stuck:
                    out.append((f"near_{which}", -1, near_speed(which, EPS_NEAR)))
        return out

    def near_stick(self, t: float, y: np.ndarray, mode: _Mode) -> bool:
        """Whether a slipping contact is slowing down within ``EPS_NEAR`` of sticking."""
        f = self.forces(t, y, mode)
        wd = f.acc[3:6]
        a = f.acc[0] * self.z + f.acc[1] * self.u + f.acc[2] * self.n
        slip_b, slip_f = self.slips(y)
        for on, stuck, slip, normal in ((mode.blade, mode.stick_b, slip_b, self.n),
                                        (mode.face, mode.stick_f, slip_f, self.x)):
            if on and not stuck and np.linalg.norm(slip) <= EPS_NEAR:
                rate = a - self.rho * _cross(wd, normal)
                if slip @ rate < 0.0:
                    return True
        return False

    # --- contact-set and friction selection -------------------------------
    def snap(self, y: np.ndarray, blade: bool, face: bool) -> np.ndarray:
        """Put the particle exactly on the given contacts; plastic, frictionless impact."""
        y = np.array(y, dtype=float, copy=True)
        if blade:
            y[2] = 0.0
        if face:
            y[1] = (self.rho - (self.rho + y[2]) * self.cos_tau) / self.sin_tau
        normals = [c for c, on in ((self.n, blade), (self.x, face)) if on]
        if normals:
            v = self.velocity_B(y)
            Nm = np.array(normals).T
            v = v - Nm @ np.linalg.lstsq(Nm, v, rcond=None)[0]
            y[3], y[4], y[5] = v @ self.z, v @ self.u, v @ self.n
            if blade:
                y[5] = 0.0  # exactly, not to round-off
                if face:
                    y[4] = 0.0
        return y

    def _friction_modes(self, t, y, blade, face):
        """Friction states for a contact set, sticking preferred where consistent."""
        slip_b, slip_f = self.slips(y)
        contacts = [c for c, on in (("b", blade), ("f", face)) if on]
        free = [c for c in contacts
                if np.linalg.norm(slip_b if c == "b" else slip_f) <= _EPS_SELECT]
        ft = self.forces(t, y, _Mode(blade, face, "b" in free, "f" in free)) if free else None
        for stuck in itertools.product((True, False), repeat=len(free)):
            flags = dict(zip(free, stuck))
            dirs = {}
            for c in free:
                if not flags[c]:  # starts to slip: against the force sticking would need
                    fc = ft.fb if c == "b" else ft.ff
                    norm = np.linalg.norm(fc)
                    dirs[c] = tuple(-fc / norm) if norm > 0 else tuple(self.z)
            m = _Mode(blade, face, flags.get("b", False), flags.get("f", False),
                      dirs.get("b"), dirs.get("f"))
            f = self.forces(t, y, m)
            ok = True
            for c in free:
                if flags[c]:
                    fc, nc = (f.fb, f.nb) if c == "b" else (f.ff, f.nf)
                    ok = ok and np.linalg.norm(fc) <= self.mu_s * max(nc, 0.0) * (1 + 1e-12) + 1e-14
            if ok:
                return m
        raise AssertionError("the all-slip mode is always accepted")

    def choose_mode(self, t: float, y: np.ndarray, blade: bool, face: bool) -> tuple[_Mode, np.ndarray]:
        """The consistent contact set and friction states at (t, y), given candidate contacts.

        A candidate contact is dropped when it would have to pull; an inactive
        candidate must not be penetrated. Returns the mode and the snapped state.
        """
        y = self.snap(y, blade, face)
        subsets = [(b_, f_) for b_ in ((True, False) if blade else (False,))
                   for f_ in ((True, False) if face else (False,))]
        fallback = None
        for b_, f_ in subsets:
            m = self._friction_modes(t, y, b_, f_)
            f = self.forces(t, y, m)
            pushes = (not b_ or f.nb >= 0.0) and (not f_ or f.nf >= 0.0)
            if not pushes:
                continue
            fallback = fallback or m
            a = f.acc
            ok = (b_ or not blade or a[2] >= -_TOL) and \
                 (f_ or not face or self.sin_tau * a[1] + self.cos_tau * a[2] >= -_TOL)
            if ok:
                return m, y
        if fallback is None:
            fallback = self._friction_modes(t, y, False, False)
        return fallback, y


def check_start(problem: BladeProblem, *, r0_m: float, height0_m: float, phi0_deg: float, t_end_s: float,
                labels: dict[str, str] | None = None) -> None:
    """Raise :class:`ParameterError` for a start outside :meth:`BladeProblem.start_bounds`,
    :data:`PHI0_BOUNDS` or :data:`T_END_BOUNDS`; ``labels`` renames the arguments in the
    message (the command line's flags)."""
    labels = labels or {}
    start = problem.start_bounds()
    checks = [("r0_m", r0_m, start["r0_m"], start["r0_m"]),
              # a start a rounding error below the face is on it
              ("height0_m", height0_m, start["height0_m"].replace(lo=start["height0_m"].lo - _TOL), start["height0_m"]),
              ("phi0_deg", phi0_deg, PHI0_BOUNDS, PHI0_BOUNDS),
              ("t_end_s", t_end_s, T_END_BOUNDS, T_END_BOUNDS)]
    for name, value, bounds, shown in checks:
        if not bounds.contains(value):
            raise out_of_range(labels.get(name, name), value, shown.text())


def _initial(problem, r0_m, height0_m, phi0_deg, t_end_s):
    sys = _System(problem, phi0_deg)
    check_start(problem, r0_m=r0_m, height0_m=height0_m, phi0_deg=phi0_deg, t_end_s=t_end_s)
    y0 = np.zeros(9)
    y0[0], y0[1] = r0_m, max(height0_m, sys.s_face)
    return sys, y0, bool(y0[1] <= sys.s_face + 1e-12)


def _finish(sys: _System, phi0_deg: float, t: float, y: np.ndarray, reason: str,
            ts, ys, method: str, changes: list, sample=None) -> BladeResult:
    pos, vel = sys.world_kinematics(t, y)
    v_rel = sys.X0 @ sys.velocity_B(y)  # blade axes are fixed in B
    return BladeResult(
        t_s=float(t), exit_reason=reason, v_rel_blade_mps=v_rel, v_abs_world_mps=vel,
        v_abs_speed_mps=float(np.linalg.norm(vel)), radius_m=float(y[0]), height_m=float(y[1]),
        position_world_m=pos, t=np.asarray(ts, dtype=float), state=np.asarray(ys, dtype=float),
        problem=sys.problem, phi0_deg=float(phi0_deg), method=method,
        mode_changes=tuple(changes), n_rhs=sys.nrhs, _sample=sample)


_HINTS = {"face_hit": ("face", True), "face_lift": ("face", False),
          "blade_hit": ("blade", True), "blade_lift": ("blade", False)}


def solve_reference(problem: BladeProblem, *, r0_m: float, height0_m: float, phi0_deg: float,
                    t_end_s: float = 0.025, rtol: float = 1e-11, atol: float = 1e-13,
                    max_segments: int = 1000) -> BladeResult:
    """Integrate from rest relative to the blade with DOP853 and event location.

    ``r0_m``: contact-point radius along the root line; ``height0_m``: its height up
    the blade plane from the face (a sphere must start at or above ρ tan(τ/2),
    where it touches the face); ``phi0_deg``: face angle of the blade at t = 0
    (φ(t) = φ0 - ω t). Stops at the first exit or at ``t_end_s``.
    """
    sys, y, face = _initial(problem, r0_m, height0_m, phi0_deg, t_end_s)
    contacts = {"blade": True, "face": face}
    t = 0.0
    ts, ys, sols, changes = [np.array([0.0])], [sys.state_to_blade(y)[None, :]], [], []
    disabled_until: dict[str, float] = {}
    last_mode, used = None, set()
    for _ in range(max_segments):
        mode, y = sys.choose_mode(t, y, contacts["blade"], contacts["face"])
        contacts = {"blade": mode.blade, "face": mode.face}
        if last_mode is None or mode.describe() != last_mode.describe():
            changes.append((t, mode.describe()))
        last_mode = mode
        if not mode.blade and problem.detach == "exit":
            reason = "normal_force"
            break
        stiff = sys.near_stick(t, y, mode)
        exits = sys.exit_functions(mode)
        active = exits + [e for e in sys.mode_functions(mode, stiff)
                          if disabled_until.get(e[0], -1.0) <= t]
        t_stop = min([t_end_s] + [v for v in disabled_until.values() if v > t])
        fns = []
        for _name, direction, g in active:
            def ev(tt, yy, g=g):
                return g(tt, yy)
            ev.terminal, ev.direction = True, direction
            fns.append(ev)
        used.add("Radau" if stiff else "DOP853")
        sol = solve_ivp(lambda tt, yy, m=mode: sys.rhs(tt, yy, m), (t, t_stop), y,
                        method="Radau" if stiff else "DOP853",
                        rtol=rtol, atol=atol, events=fns, dense_output=True)
        if sol.status < 0:
            raise RuntimeError(f"integration failed at t = {sol.t[-1]}: {sol.message}")
        sols.append(sol.sol)
        ts.append(sol.t[1:])
        ys.append(np.array([sys.state_to_blade(col) for col in sol.y.T[1:]]).reshape(-1, 9))
        t0, t, y = t, float(sol.t[-1]), sol.y[:, -1].copy()
        if sol.status == 0:
            if t >= t_end_s:
                reason = "t_end"
                break
            continue  # end of a window with a held switch
        fired = [i for i, te in enumerate(sol.t_events) if len(te)]
        name = active[min(fired, key=lambda k: sol.t_events[k][0])][0]
        if name in EXIT_REASONS:
            reason = name
            break
        if t - t0 <= 1e-13 * max(1.0, t):
            # a switch at the very start of a segment (its function started at zero,
            # the mode was chosen consistently): hold that switch for 1 ns
            disabled_until[name] = t + 1e-9
            continue
        if name in _HINTS:
            key, value = _HINTS[name]
            contacts[key] = value
    else:
        raise RuntimeError(f"more than {max_segments} contact-mode changes (chattering?)")

    def sample(times, sols=tuple(sols), sys=sys):
        out = np.empty((len(times), 9))
        for k, tk in enumerate(times):
            for s in sols:
                if s.t_min - 1e-15 <= tk <= s.t_max + 1e-15:
                    out[k] = sys.state_to_blade(s(tk))
                    break
            else:
                raise ValueError(f"t = {tk} outside the trajectory")
        return out

    return _finish(sys, phi0_deg, t, y, reason, np.concatenate(ts), np.concatenate(ys),
                   "+".join(sorted(used, reverse=True)) or "DOP853", changes, sample if sols else None)


def solve_euler(problem: BladeProblem, *, r0_m: float, height0_m: float, phi0_deg: float,
                t_end_s: float = 0.025, dt_s: float) -> BladeResult:
    """The study's scheme: explicit Euler with a fixed step on the same equations.

    Exits are located by linear interpolation inside the step where an exit
    function changes sign (first-order consistent); contact-mode changes
    happen at step ends: a contact is reached when its gap turns negative
    (then snapped onto it, plastic impact), left when its normal force turns
    negative; a slip that reverses within a step, or falls below 1e-8 m/s,
    is stopped by the contact impulse and the friction states are re-chosen.
    """
    if not euler_dt_bounds(t_end_s).contains(dt_s):
        raise out_of_range("dt_s", dt_s, euler_dt_bounds(t_end_s).text())
    sys, y, face = _initial(problem, r0_m, height0_m, phi0_deg, t_end_s)
    nsteps = max(1, int(round(t_end_s / dt_s)))
    mode, y = sys.choose_mode(0.0, y, True, face)
    ts, ys, changes = [0.0], [sys.state_to_blade(y)], [(0.0, mode.describe())]
    t, reason = 0.0, "t_end"
    if not mode.blade and problem.detach == "exit":
        reason, nsteps = "normal_force", 0
    for k in range(nsteps):
        t_new = t_end_s if k == nsteps - 1 else (k + 1) * dt_s
        exits = sys.exit_functions(mode)
        g_old = [g(t, y) for _, _, g in exits]
        y_new = y + (t_new - t) * sys.rhs(t, y, mode)
        g_new = [g(t_new, y_new) for _, _, g in exits]
        hit = None
        for (name, direction, _), a, b in zip(exits, g_old, g_new):
            if (direction > 0 and a < 0 <= b) or (direction < 0 and a > 0 >= b):
                frac = a / (a - b)
                if hit is None or frac < hit[1]:
                    hit = (name, frac)
        if hit is not None:
            name, frac = hit
            t, y, reason = t + frac * (t_new - t), y + frac * (y_new - y), name
            ts.append(t)
            ys.append(sys.state_to_blade(y))
            break
        slips_old = sys.slips(y)
        t, y = t_new, y_new
        blade, face, reselect = mode.blade, mode.face, False
        if not mode.blade and y[2] <= 0.0:
            blade = reselect = True
        if not mode.face and sys.face_gap(y) <= 0.0:
            face = reselect = True
        f = sys.forces(t, y, mode)
        if (mode.blade and f.nb < 0.0) or (mode.face and f.nf < 0.0):
            reselect = True
        for on, stuck, i, fc, nc in ((mode.blade, mode.stick_b, 0, f.fb, f.nb),
                                     (mode.face, mode.stick_f, 1, f.ff, f.nf)):
            if not on:
                continue
            s_new = sys.slips(y)[i]
            if stuck and np.linalg.norm(fc) > sys.mu_s * nc:
                reselect = True
            if not stuck and (slips_old[i] @ s_new < 0.0 or np.linalg.norm(s_new) < EPS_STICK):
                y = _stop_slip(sys, y, i, mode)
                reselect = True
        if reselect:
            new_mode, y = sys.choose_mode(t, y, blade, face)
            if new_mode.describe() != mode.describe():
                changes.append((t, new_mode.describe()))
            mode = new_mode
            if not mode.blade and problem.detach == "exit":
                reason = "normal_force"
                ts.append(t)
                ys.append(sys.state_to_blade(y))
                break
        ts.append(t)
        ys.append(sys.state_to_blade(y))
    return _finish(sys, phi0_deg, t, y, reason, ts, ys, "Euler", changes)


def _stop_slip(sys: _System, y: np.ndarray, which: int, mode: _Mode) -> np.ndarray:
    """Remove a contact's slip with a tangential impulse P (Euler scheme only).

    Δv = P, Δw = -(ρ/κ) c × P (c the contact normal), so the slip changes by
    (1 + ρ²/κ) P = 7/2 P for the sphere, P for the point mass. On the face in
    the corner only the z component of Δv is kept (the normals take the rest).
    """
    y = np.array(y, copy=True)
    slip = sys.slips(y)[which]
    normal = sys.n if which == 0 else sys.x
    gain = 1.0 + (sys.rho**2 / sys.kappa if sys.rho > 0 else 0.0)
    P = -slip / gain
    dv = P if not (mode.blade and mode.face) else (P @ sys.z) * sys.z
    v = sys.velocity_B(y) + dv
    y[3], y[4], y[5] = v @ sys.z, v @ sys.u, v @ sys.n
    if sys.rho > 0:
        y[6:9] += -(sys.rho / sys.kappa) * _cross(normal, P)
    return y


def jacobi_integral(result: BladeResult) -> np.ndarray:
    """J = ½|v|² + ⅕ρ²|w|² - ½|Ω × p|² (J/kg) at each sample of ``result``.

    Constant when neither gravity nor friction does work (frictionless and
    g = 0, or rolling without slip and g = 0).
    """
    sys = _System(result.problem, result.phi0_deg)
    return np.array([sys.jacobi(sys.state_from_blade(y)) for y in result.state])


def constraint_residual(result: BladeResult) -> np.ndarray:
    """Blade-constraint residual (m) at each sample, from the world-frame trajectory.

    n(t)·p(t) - ρ - d with n(t) from ``frames.blade_axes(φ0 - ωt)`` directly and
    p(t) the world position (disc centre at the origin): independent of the
    rotating frame the equations are integrated in.
    """
    prob = result.problem
    pos, _ = result.world_kinematics()
    tau = math.radians(prob.tau_deg)
    out = []
    for ti, pi, yi in zip(result.t, pos, result.state):
        ax = frames.blade_axes(side=1, tilt_rad=math.radians(prob.tilt_deg),
                               phi_rad=math.radians(result.phi0_deg) - prob.omega_radps * ti)
        out.append(float((ax.T @ frames.blade_normal(tau)) @ pi) - prob.particle_radius_m - yi[2])
    return np.array(out)
