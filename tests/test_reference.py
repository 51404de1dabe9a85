"""The single-particle reference (SPEC §4.1): conservation, analytic limits, the
inertial frame, convergence of DOP853 and of the study's Euler scheme, SPEC §5
sanity numbers, the sphere's rolling and slipping, and the ``reference`` command."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from spreader_mj.machine import frames
from spreader_mj.cli import reference as cmd
from spreader_mj.config.params import ParameterError, load_config
from spreader_mj.config.rules import Bounds
from spreader_mj.study.reference import (EXIT_REASONS, STATE_NAMES, BladeProblem, constraint_residual,
                                   jacobi_integral, solve_euler, solve_reference)

SPEC_START = dict(r0_m=0.08, height0_m=0.02, phi0_deg=95.0)
KEYS = {"t_s", "exit_reason", "v_rel_blade_mps", "v_abs_world_mps", "v_abs_speed_mps",
        "radius_m", "height_m"}
OMEGA_700 = 2 * math.pi * 700 / 60


def _blade_world(problem: BladeProblem, phi0_deg: float, t: float):
    """x″, y″, z″, n, u of the blade at time t, world axes, straight from frames.py."""
    ax = frames.blade_axes(side=1, tilt_rad=math.radians(problem.tilt_deg),
                           phi_rad=math.radians(phi0_deg) - problem.omega_radps * t)
    tau = math.radians(problem.tau_deg)
    return ax[0], ax[1], ax[2], ax.T @ frames.blade_normal(tau), ax.T @ frames.blade_up(tau)


# --- conservation and constraints ------------------------------------------------

@pytest.mark.parametrize("tau", [65.0, 90.0, 110.0])
def test_jacobi_integral_constant_without_friction_and_gravity(tau):
    problem = BladeProblem(tau_deg=tau, friction=0.0, gravity_mps2=0.0)
    start = dict(SPEC_START, height0_m=0.02 if tau <= 90 else 0.0)
    result = solve_reference(problem, t_end_s=0.05, **start)
    assert result.exit_reason in ("tip", "top_edge")
    J = jacobi_integral(result)
    assert np.ptp(J) / np.max(np.abs(J)) < 1e-8


def test_constraint_residual_in_the_world_frame():
    """The world trajectory lies on the blade that frames.blade_axes(φ0 - ωt) puts there."""
    problem = BladeProblem(tau_deg=75.0)
    result = solve_reference(problem, t_end_s=0.05, **SPEC_START)
    assert np.max(np.abs(constraint_residual(result))) < 1e-9
    pos, _ = result.world_kinematics()
    for t, p, y in zip(result.t, pos, result.state):
        _, _, z2, n, u = _blade_world(problem, SPEC_START["phi0_deg"], t)
        assert abs(z2 @ p - y[0]) < 1e-9 and abs(u @ p - y[1]) < 1e-9 and abs(n @ p) < 1e-9


def test_newton_in_the_inertial_frame():
    """Finite-difference world acceleration minus gravity = N n + friction, with friction
    μN against the relative velocity: checks the centrifugal and Coriolis terms."""
    problem = BladeProblem(tau_deg=75.0, friction=0.11)
    result = solve_reference(problem, t_end_s=0.05, **SPEC_START)
    spin = frames.spin_vector(side=1, tilt_rad=math.radians(75.0), omega_radps=problem.omega_radps)
    h = 1e-5
    for t in (0.003, 0.01, 0.018):
        _, v = result.world_kinematics([t - h, t + h])
        pos, vel = result.world_kinematics([t])
        force = (v[1] - v[0]) / (2 * h) - np.array([0.0, 0.0, -9.81])
        _, _, _, n, _ = _blade_world(problem, SPEC_START["phi0_deg"], t)
        normal = force @ n
        tangential = force - normal * n
        v_rel = vel[0] - np.cross(spin, pos[0])
        assert normal > 0
        assert abs(v_rel @ n) < 1e-9
        assert np.linalg.norm(tangential) / normal == pytest.approx(0.11, rel=1e-4)
        cos = -(tangential @ v_rel) / (np.linalg.norm(tangential) * np.linalg.norm(v_rel))
        assert cos > 1 - 1e-9


# --- analytic limits ---------------------------------------------------------------

def test_radial_frictionless_blade_is_cosh():
    problem = BladeProblem(tau_deg=90.0, friction=0.0, gravity_mps2=0.0)
    r0 = 0.08
    result = solve_reference(problem, r0_m=r0, height0_m=0.02, phi0_deg=95.0, t_end_s=0.05)
    w = problem.omega_radps
    assert result.exit_reason == "tip"
    assert result.t_s == pytest.approx(math.acosh(0.25 / r0) / w, rel=1e-8)
    times = np.linspace(0.0, result.t_s, 40)
    r = result.sample(times)[:, 0]
    assert np.max(np.abs(r / (r0 * np.cosh(w * times)) - 1.0)) < 1e-8
    assert result.height_m == pytest.approx(0.02, abs=1e-12)


def test_frictionless_exit_speed_close_to_tip_speed():
    problem = BladeProblem(tau_deg=90.0, friction=0.0, gravity_mps2=0.0, blade_root_radius_m=0.0)
    r0 = 0.005
    result = solve_reference(problem, r0_m=r0, height0_m=0.02, phi0_deg=95.0, t_end_s=0.1)
    w, R = problem.omega_radps, problem.radius_m
    v_radial = result.v_rel_blade_mps[2]
    assert v_radial == pytest.approx(w * math.sqrt(R**2 - r0**2), rel=1e-8)
    assert v_radial == pytest.approx(w * R, rel=1e-3)  # 18.3 m/s at 700 rpm (SPEC §5)
    assert w * R == pytest.approx(18.3, abs=0.05)
    assert abs(result.v_rel_blade_mps[0]) < 1e-9 and abs(result.v_rel_blade_mps[1]) < 1e-9


# --- convergence ---------------------------------------------------------------------

def test_dop853_converges_with_tolerance():
    problem = BladeProblem(tau_deg=80.0)
    best = solve_reference(problem, t_end_s=0.05, rtol=1e-13, atol=1e-15, **SPEC_START)
    err = {}
    for rtol in (1e-8, 1e-11):
        r = solve_reference(problem, t_end_s=0.05, rtol=rtol, atol=rtol * 1e-2, **SPEC_START)
        assert r.exit_reason == best.exit_reason == "tip"
        err[rtol] = max(np.max(np.abs(r.v_abs_world_mps - best.v_abs_world_mps)), abs(r.t_s - best.t_s))
    assert err[1e-11] < 1e-8
    assert err[1e-11] < err[1e-8]


def test_study_euler_scheme_converges_at_first_order():
    problem = BladeProblem(tau_deg=80.0)
    ref = solve_reference(problem, t_end_s=0.02, **SPEC_START)  # before any exit
    dts = np.array([2e-5, 1e-5, 5e-6])
    errs = []
    for dt in dts:
        e = solve_euler(problem, t_end_s=0.02, dt_s=dt, **SPEC_START)
        assert e.exit_reason == "t_end" and e.t_s == pytest.approx(0.02)
        errs.append(np.linalg.norm(e.v_abs_world_mps - ref.v_abs_world_mps))
    errs = np.array(errs)
    order = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert order == pytest.approx(1.0, abs=0.05)
    assert np.all(np.abs(errs[:-1] / errs[1:] - 2.0) < 0.1)  # the error halves as dt halves


def test_euler_exit_matches_reference():
    problem = BladeProblem(tau_deg=65.0)
    ref = solve_reference(problem, t_end_s=0.05, **SPEC_START)
    e = solve_euler(problem, t_end_s=0.05, dt_s=1e-5, **SPEC_START)
    assert e.exit_reason == ref.exit_reason == "top_edge"
    assert e.height_m == pytest.approx(0.06, abs=1e-12)
    assert abs(e.t_s - ref.t_s) < 2e-5 and abs(e.v_abs_speed_mps - ref.v_abs_speed_mps) < 5e-3


# --- SPEC §5 sanity ----------------------------------------------------------------------

@pytest.mark.parametrize("tau", [80.0, 85.0, 90.0])
def test_spec_sanity_exit_speed_and_time(tau):
    """SPEC §5: τ = 80–90°, 700 rpm, 0.08 m out, 0.02 m up, μ = 0.11 -> rim at ≈ 24 m/s
    after ≈ 26 ms, about 105° of rotation (measured: 24.06–24.16 m/s, 26.2–26.6 ms)."""
    result = solve_reference(BladeProblem(tau_deg=tau), t_end_s=0.05, **SPEC_START)
    assert result.exit_reason == "tip"
    assert 22.0 <= result.v_abs_speed_mps <= 26.0
    assert 0.022 <= result.t_s <= 0.030
    assert 95.0 <= math.degrees(OMEGA_700 * result.t_s) <= 115.0


def test_spec_launch_elevation_and_direction():
    """SPEC §5: landing at φ ≈ 60° launches slightly downward, 90° at ≈ 20°, 120° at ≈ 50°,
    150° nearly straight up, toward +y; a τ = 90° blade throws in the disc plane, leaning away
    from the central plane (+x for the +x disc), smaller τ tilts the stream toward it."""
    def launch(tau, phi0):
        r = solve_reference(BladeProblem(tau_deg=tau), r0_m=0.08, height0_m=0.02, phi0_deg=phi0,
                            t_end_s=0.05)
        v = r.v_abs_world_mps
        return r, math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))
    elevations = {phi0: launch(90.0, phi0)[1] for phi0 in (60.0, 90.0, 120.0, 150.0)}
    assert -20.0 < elevations[60.0] < 0.0
    assert 10.0 < elevations[90.0] < 30.0
    assert 40.0 < elevations[120.0] < 60.0
    assert elevations[150.0] > 65.0
    r90, _ = launch(90.0, 90.0)
    r80, _ = launch(80.0, 90.0)
    assert r90.v_abs_world_mps[1] > 20.0 and r80.v_abs_world_mps[1] > 20.0
    assert r90.v_abs_world_mps[0] > 0.0 > r80.v_abs_world_mps[0]
    x_axis = frames.disc_axes(side=1, tilt_rad=math.radians(75.0))[0]
    assert abs(r90.v_abs_world_mps @ x_axis) < 0.1  # in the disc plane (gravity's small share)


def test_small_tau_climbs_and_leaves_over_the_free_edge_slower():
    at90 = solve_reference(BladeProblem(tau_deg=90.0), t_end_s=0.05, **SPEC_START)
    for tau in (65.0, 70.0, 75.0):
        r = solve_reference(BladeProblem(tau_deg=tau), t_end_s=0.05, **SPEC_START)
        assert r.exit_reason == "top_edge" and r.height_m == pytest.approx(0.06, abs=1e-12)
        assert r.v_abs_speed_mps < at90.v_abs_speed_mps
        assert r.v_rel_blade_mps[0] > 0  # moving away from the face, toward the other disc


def test_face_contact_point_mass_slides_in_the_corner():
    """τ = 120°: Coriolis presses a particle on the face into the corner; it stays there."""
    problem = BladeProblem(tau_deg=120.0)
    result = solve_reference(problem, r0_m=0.08, height0_m=0.0, phi0_deg=95.0, t_end_s=0.05)
    assert result.exit_reason == "tip"
    assert result.mode_changes == ((0.0, "blade slip, face slip"),)
    assert np.all(result.state[:, 1] == 0.0)
    free = solve_reference(BladeProblem(tau_deg=120.0, friction=0.0), r0_m=0.08, height0_m=0.0,
                           phi0_deg=95.0, t_end_s=0.05)
    assert result.t_s > free.t_s  # the face's friction slows it down


@pytest.mark.parametrize("rho", [0.0, 0.003])
def test_sliding_down_onto_the_face(rho):
    """100 rpm, τ = 90°: gravity pulls the particle down the blade onto the face (a plastic hit),
    then it slides in the corner to the tip; the study's Euler scheme does the same."""
    problem = BladeProblem(tau_deg=90.0, speed_rpm=100.0, particle_radius_m=rho)
    start = dict(r0_m=0.08, height0_m=0.005, phi0_deg=95.0, t_end_s=0.3)
    result = solve_reference(problem, **start)
    assert [what for _, what in result.mode_changes] == ["blade slip", "blade slip, face slip"]
    hit = result.mode_changes[1][0]
    after = result.t > hit  # (the sample at the hit itself is the state just before it)
    assert np.all(result.state[after, 1] == rho) and np.all(result.state[after, 4] == 0.0)
    assert result.exit_reason == "tip" and result.height_m == rho
    euler = solve_euler(problem, dt_s=1e-4, **start)
    assert [what for _, what in euler.mode_changes] == ["blade slip", "blade slip, face slip"]
    assert abs(euler.mode_changes[1][0] - hit) < 2e-4
    assert abs(euler.t_s - result.t_s) < 2e-4 and abs(euler.v_abs_speed_mps - result.v_abs_speed_mps) < 1e-3


def test_result_dict_and_trajectory():
    result = solve_reference(BladeProblem(), **SPEC_START)
    d = result.to_dict()
    assert set(d) == KEYS
    assert json.loads(json.dumps(d)) == d
    assert d["exit_reason"] in EXIT_REASONS and d["exit_reason"] == "t_end" and d["t_s"] == 0.025
    assert result.state.shape == (len(result.t), len(STATE_NAMES))
    assert np.all(np.diff(result.t) > 0) and result.t[0] == 0.0 and result.t[-1] == result.t_s
    assert result.v_abs_speed_mps == pytest.approx(np.linalg.norm(result.v_abs_world_mps))


def test_from_config_and_validation():
    config = load_config(overrides={"geometry": {"tau_deg": 70.0}, "operation": {"speed_rpm": 500.0}})
    problem = BladeProblem.from_config(config, particle_radius_m=0.001)
    assert (problem.tau_deg, problem.speed_rpm, problem.friction, problem.radius_m) == (70.0, 500.0, 0.11, 0.25)
    assert (problem.tilt_deg, problem.blade_height_m, problem.particle_radius_m) == (75.0, 0.06, 0.001)
    with pytest.raises(ParameterError, match="unknown"):
        BladeProblem.from_config(config, spin=3)
    with pytest.raises(ParameterError, match="tau_deg"):
        BladeProblem(tau_deg=180.0)
    with pytest.raises(ParameterError, match="r0_m"):
        solve_reference(problem, r0_m=0.25, height0_m=0.02, phi0_deg=95.0)
    with pytest.raises(ParameterError, match="height0_m"):
        solve_reference(problem, r0_m=0.1, height0_m=0.06, phi0_deg=95.0)
    with pytest.raises(ParameterError, match="height0_m"):  # a sphere cannot sink into the face
        solve_reference(problem, r0_m=0.1, height0_m=0.0, phi0_deg=95.0)


# --- the sphere -------------------------------------------------------------------------

def _exit_gap(a, b):
    return max(np.max(np.abs(a.v_abs_world_mps - b.v_abs_world_mps)), abs(a.t_s - b.t_s) * 1e3)


def test_tiny_sphere_converges_to_the_point_mass():
    """Without friction the sphere tends to the point mass at O(ρ). With μ = 0.11 it slips all
    along the blade and tends, at O(ρ), to a limit within 2e-3 m/s of the point mass: the spin
    that friction gives it (ρ w stays finite as ρ -> 0) turns its slip direction slightly."""
    for mu in (0.0, 0.11):
        point = solve_reference(BladeProblem(tau_deg=80.0, friction=mu), t_end_s=0.05, **SPEC_START)
        spheres = []
        for rho in (1e-4, 1e-5, 1e-6):
            s = solve_reference(BladeProblem(tau_deg=80.0, friction=mu, particle_radius_m=rho),
                                t_end_s=0.05, **SPEC_START)
            assert s.exit_reason == "tip"
            assert [what for _, what in s.mode_changes] == ["blade slip"]
            spheres.append(s)
        if mu == 0.0:
            gaps = [_exit_gap(s, point) for s in spheres]
        else:
            gaps = [_exit_gap(a, b) for a, b in zip(spheres, spheres[1:])]
            assert _exit_gap(spheres[-1], point) < 2e-3
        assert gaps[-1] < 1e-3
        assert gaps[0] / gaps[1] == pytest.approx(10.0, rel=0.1)


def _incline(problem, phi0_deg):
    _, _, _, n, u = _blade_world(problem, phi0_deg, 0.0)
    return math.acos(n[2]), -9.81 * u[2]  # incline angle, gravity along +u


@pytest.mark.parametrize("mu, rolls", [(0.11, True), (0.05, False)])
def test_sphere_on_a_resting_inclined_blade_rolls_or_slips(mu, rolls):
    """ω = 0, τ = 90°, φ0 = 90°: the blade is a plane inclined at 90° - α = 15°. A sphere rolls
    down it at 5/7 g sin θ when μ ≥ (2/7) tan θ (= 0.077), else slips at g (sin θ - μ cos θ)."""
    problem = BladeProblem(tau_deg=90.0, speed_rpm=0.0, friction=mu, particle_radius_m=0.005)
    theta, g_u = _incline(problem, 90.0)
    assert math.degrees(theta) == pytest.approx(15.0)
    assert g_u == pytest.approx(-9.81 * math.sin(theta))
    result = solve_reference(problem, r0_m=0.1, height0_m=0.05, phi0_deg=90.0, t_end_s=0.05)
    assert result.exit_reason == "t_end"
    assert result.mode_changes == ((0.0, "blade stick" if rolls else "blade slip"),)
    a = 9.81 * (5 / 7 * math.sin(theta) if rolls else math.sin(theta) - mu * math.cos(theta))
    times = np.linspace(0.0, 0.05, 11)
    traj = result.sample(times)
    assert np.allclose(traj[:, 1], 0.05 - 0.5 * a * times**2, rtol=0, atol=1e-12)
    assert np.allclose(traj[:, 0], 0.1, atol=1e-12)
    spin = traj[:, 8]  # about z″, the axis it rolls about
    if rolls:  # rolling: slip = ṡ u - ρ w × n = 0, and z″ × n = u in the true cross product
        assert np.allclose(spin * 0.005, traj[:, 4], atol=1e-12)
    else:
        assert np.all(np.abs(spin * 0.005) < np.abs(traj[:, 4]) + 1e-15)


def test_sphere_rolling_on_the_spinning_blade_conserves_the_jacobi_integral():
    """μ = 1, no gravity: the sphere slips first, then rolls; rolling does no work."""
    problem = BladeProblem(tau_deg=80.0, friction=1.0, gravity_mps2=0.0, particle_radius_m=0.002)
    result = solve_reference(problem, t_end_s=0.05, **SPEC_START)
    sticks = [t for t, what in result.mode_changes if what == "blade stick"]
    assert result.exit_reason == "tip" and len(sticks) == 1
    J = jacobi_integral(result)
    rolling = result.t >= sticks[0]
    assert np.ptp(J[rolling]) / np.max(np.abs(J[rolling])) < 1e-8
    assert J[0] - J[rolling][0] > 0.1  # slipping dissipated energy first


def test_finite_sphere_is_pushed_off_and_comes_back():
    """At rest, a sphere's centre sits ρ ahead of the blade plane, so the centrifugal force pushes
    it off a τ = 90° blade: "exit" stops at once, "fly" lets it fly and land back on the blade."""
    problem = BladeProblem(tau_deg=90.0, particle_radius_m=0.00625)
    assert solve_reference(problem, **SPEC_START).exit_reason == "normal_force"
    flying = BladeProblem(tau_deg=90.0, particle_radius_m=0.00625, detach="fly")
    result = solve_reference(flying, t_end_s=0.05, **SPEC_START)
    assert [what for _, what in result.mode_changes] == ["free flight", "blade slip"]
    assert 0.0 < result.mode_changes[1][0] < 0.003
    assert result.exit_reason == "tip"
    assert np.max(result.state[:, 2]) > 0 and result.state[-1, 2] == 0.0
    point = solve_reference(BladeProblem(tau_deg=90.0), t_end_s=0.05, **SPEC_START)
    assert abs(result.v_abs_speed_mps - point.v_abs_speed_mps) < 0.5


# --- the command ------------------------------------------------------------------------

def _run(argv):
    parser = argparse.ArgumentParser()
    cmd.register(parser.add_subparsers())
    args = parser.parse_args(["reference", *argv])
    return args.func(args)


def test_command_json(capsys):
    rc = _run(["--tau", "65:90:5", "--rpm", "700", "--r0-m", "0.08", "--height0-m", "0.03",
               "--phi0-deg", "135", "--t-end", "0.025", "--json"])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    assert [row["tau_deg"] for row in rows] == [65.0, 70.0, 75.0, 80.0, 85.0, 90.0]
    for row in rows:
        assert set(row) == KEYS | {"tau_deg"}
        assert row["t_s"] <= 0.025 + 1e-12 and len(row["v_abs_world_mps"]) == 3
    direct = solve_reference(BladeProblem(tau_deg=80.0), r0_m=0.08, height0_m=0.03, phi0_deg=135.0)
    assert rows[3]["v_abs_speed_mps"] == pytest.approx(direct.v_abs_speed_mps, rel=1e-12)


def test_command_table_and_defaults(capsys):
    assert _run(["--tau", "80", "--t-end", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "tip" in out and "24.0" in out  # SPEC §5 start: the defaults are 0.08 m, 0.02 m, 95°


@pytest.mark.parametrize("argv, words", [
    (["--tau", "200"], ["--tau", "200", "(0, 180)"]),
    (["--tau", "0:90:5"], ["--tau", "0", "(0, 180)"]),
    (["--tau", "abc"], ["--tau", "abc"]),
    (["--rpm", "0"], ["--rpm", "0", "(0, 5000]"]),
    (["--r0-m", "0.3"], ["--r0-m", "0.3", "[blade_root_radius_m = 0.04, radius_m = 0.25)"]),
    (["--radius-m", "0.01", "--height0-m", "0.001"], ["--height0-m", "0.001"]),
])
def test_command_bad_values_exit_2(capsys, argv, words):
    assert _run(argv) == 2
    err = capsys.readouterr().err
    for word in words:
        assert word in err


def test_parse_values():
    assert cmd.parse_values("65,80", name="--tau") == [65.0, 80.0]
    assert cmd.parse_values("65:90:5", name="--tau") == [65.0, 70.0, 75.0, 80.0, 85.0, 90.0]
    assert cmd.parse_values("0.1:0.3:0.1", name="x") == [0.1, 0.2, 0.3]
    assert cmd.parse_values("80", name="--tau", bounds=Bounds(0, 180)) == [80.0]
    for bad in ("abc", "90:65:5", "65:90:0", "1:2", ""):
        with pytest.raises(ParameterError, match="--tau"):
            cmd.parse_values(bad, name="--tau", bounds=Bounds(0, 180))
    with pytest.raises(ParameterError, match=r"--tau = 180 is out of range; allowed: \(0, 180\)"):
        cmd.parse_values("180", name="--tau", bounds=Bounds(0, 180, lo_inclusive=False, hi_inclusive=False))
