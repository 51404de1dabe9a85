"""The compiled model's geometry, measured from geom frames (not from the parameters)."""

import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from spreader_mj.cli import main
from spreader_mj.machine import frames
from spreader_mj.machine.model import build_model, build_spec, model_filename, write_model
from spreader_mj.config.params import Config

STUDY_TAUS = (65, 70, 75, 80, 85, 90)
ROOT = Path(__file__).resolve().parent.parent


def _forward(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("spinning").id)
    mujoco.mj_forward(model, data)
    return data


def _disc_frame(model, data, side):
    """Spin axis (cylinder axis pointing out of the face) and centre of a disc, from its plate geom."""
    name = "disc_px" if side > 0 else "disc_nx"
    g = model.geom(f"{name}_plate").id
    axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
    face_centre = data.geom_xpos[g] + axis * model.geom_size[g, 1]
    return axis, face_centre


@pytest.fixture(scope="module", params=STUDY_TAUS)
def dual(request):
    config = Config().replace(geometry={"tau_deg": request.param}, run={"scene": "dual"},
                              feed={"pool_size": 10})
    model, spec, pool = build_model(config)
    return request.param, model, _forward(model)


def test_tilt_and_blade_angles(dual):
    tau, model, data = dual
    for side, name in ((1, "disc_px"), (-1, "disc_nx")):
        axis, centre = _disc_frame(model, data, side)
        # The face normal points into the gap (toward x = 0) and up.
        assert np.sign(axis[0]) == -side and axis[2] > 0
        tilt = math.degrees(math.acos(abs(axis[2])))  # face normal from vertical = disc from horizontal
        assert abs(tilt - 75.0) < 0.05
        radials = []
        for k in range(4):
            g = model.geom(f"{name}_blade{k}").id
            rot = data.geom_xmat[g].reshape(3, 3)
            radial, up = rot[:, 0], rot[:, 1]
            assert abs(np.dot(radial, axis)) < 1e-9  # the root line lies in the disc plane
            # τ: from the face, on the side toward which the blade moves, to the blade plane.
            motion = _motion(model, data, name, radial)
            angle = math.degrees(math.atan2(np.dot(up, axis), -np.dot(up, motion)))
            assert abs(angle - tau) < 0.05, (name, k, angle)
            # Root line through the disc centre: the blade's radial edge, extended, passes the centre.
            half = model.geom_size[g]
            root_mid = data.geom_xpos[g] - up * half[1]
            offset = (root_mid - centre) - np.dot(root_mid - centre, radial) * radial
            assert np.linalg.norm(offset) < 1e-9
            radials.append(radial)
        for k in range(4):
            gap = math.degrees(math.acos(np.clip(np.dot(radials[k], radials[(k + 1) % 4]), -1, 1)))
            assert abs(gap - 90.0) < 0.05


def _motion(model, data, name, radial):
    """Direction in which the blade root line moves at the keyframe's spin velocity."""
    body = model.body(name).id
    omega = data.cvel[body][:3]  # angular velocity (world) of the disc body
    v = np.cross(omega, radial)
    return v / np.linalg.norm(v)


def test_mirror_images(dual):
    tau, model, data = dual
    mirror = np.diag([-1.0, 1.0, 1.0])
    for geom in ["plate"] + [f"blade{k}" for k in range(4)]:
        a = model.geom(f"disc_px_{geom}").id
        b = model.geom(f"disc_nx_{geom}").id
        assert np.allclose(mirror @ data.geom_xpos[a], data.geom_xpos[b], atol=1e-12)
        # A mirrored frame equals the other's up to the sign of its axes.
        ra, rb = data.geom_xmat[a].reshape(3, 3), data.geom_xmat[b].reshape(3, 3)
        assert np.allclose(np.abs(mirror @ ra), np.abs(rb), atol=1e-9)
        assert np.allclose(model.geom_size[a], model.geom_size[b])


def test_discs_counter_rotate_blades_up_far_side(dual):
    tau, model, data = dual
    for _ in range(200):
        mujoco.mj_step(model, data)
    omega_set = 700 * 2 * math.pi / 60
    spins = []
    for name in ("disc_px", "disc_nx"):
        body = model.body(name).id
        omega = data.cvel[body][:3]
        assert abs(np.linalg.norm(omega) - omega_set) / omega_set < 0.005
        spins.append(omega)
        # A point on the far side (-y) of the face moves upward.
        axis, centre = _disc_frame(model, data, 1 if name == "disc_px" else -1)
        far = np.cross(axis, np.cross([0, -1, 0], axis))
        far /= np.linalg.norm(far)
        assert np.cross(omega, far)[2] > 0
    # Mirror images spinning in opposite senses: the angular velocity is a
    # pseudo-vector, so the mirror of ω_px is (ωx, -ωy, -ωz).
    assert np.allclose(spins[1], [spins[0][0], -spins[0][1], -spins[0][2]], atol=1e-6)


def test_particle_scene_holds_only_what_it_needs():
    model, _, pool = build_model(Config(), scene="particle")
    names = {model.body(i).name for i in range(model.nbody)}
    assert "disc_px" in names and "disc_nx" not in names and "hopper" not in names
    assert all(model.geom(i).name != "ground" for i in range(model.ngeom))
    assert pool.size == 1
    full, _, _ = build_model(Config().replace(feed={"pool_size": 10}), scene="full")
    assert full.body("hopper").id > 0 and full.geom("ground").id >= 0 and full.body("disc_nx").id > 0


@pytest.mark.parametrize("scene", ["particle", "single", "dual", "full"])
def test_written_xml_gives_the_same_model(tmp_path, scene):
    config = Config().replace(feed={"pool_size": 10})
    spec, _ = build_spec(config, scene=scene)
    built = spec.compile()
    path = write_model(spec, tmp_path / model_filename(scene, 80))
    loaded = mujoco.MjModel.from_xml_path(str(path))
    for field in ("nbody", "ngeom", "njnt", "npair", "nu", "nkey"):
        assert getattr(loaded, field) == getattr(built, field)
    for field in ("geom_size", "geom_pos", "geom_quat", "body_mass", "pair_solref", "pair_friction",
                  "geom_solref", "key_qvel", "opt.timestep"):
        a, b = loaded, built
        for part in field.split("."):
            a, b = getattr(a, part), getattr(b, part)
        # MJCF prints 6 significant digits: the same model to that precision.
        assert np.allclose(a, b, rtol=1e-5, atol=1e-6), field


def test_model_command_writes_a_loadable_spinning_model(tmp_path):
    assert main(["model", "--tau", "80", "--scene", "dual", "--out", str(tmp_path),
                 "--set", "feed.pool_size=8"]) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "spreader_dual_tau80_pool_size8.xml"))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    for _ in range(500):
        mujoco.mj_step(model, data)
    px = data.qvel[model.jnt_dofadr[model.joint("disc_px_spin").id]]
    nx = data.qvel[model.jnt_dofadr[model.joint("disc_nx_spin").id]]
    omega = 700 * 2 * math.pi / 60
    assert px == pytest.approx(omega, rel=5e-3) and nx == pytest.approx(-omega, rel=5e-3)


@pytest.mark.parametrize("argv, needle", [
    (["model", "--tau", "200"], "geometry.tau_deg"),
    (["model", "--tau", "0"], "geometry.tau_deg"),
    (["model", "--rpm", "-5"], "operation.speed_rpm"),
    (["model", "--set", "geometry.blade_root_radius_m=0.3"], "blade_root_radius_m"),
    (["model", "--set", "solver.timestep_s=0.01"], "solver.timestep_s"),
    (["model", "--set", "contact.friction_timeconst_s=0.00005"], "friction_timeconst_s"),
    (["model", "--set", "nosuch.thing=1"], "unknown section"),
    (["model", "--set", "geometry.bogus=1"], "unknown parameter geometry.bogus"),
])
def test_bad_parameters_are_refused(tmp_path, capsys, argv, needle):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and ("allowed" in err or "unknown" in err)
    assert not list(tmp_path.iterdir())


def test_unknown_key_in_toml_is_refused(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text("[geometry]\ntau_deg = 70\nblade_lenght_m = 0.2\n")
    assert main(["model", "--config", str(cfg), "--out", str(tmp_path / "m")]) == 2
    assert "geometry.blade_lenght_m" in capsys.readouterr().err


MODELS = sorted((ROOT / "models").glob("*.xml"))

MJCF_ANGLE_TOL_RAD = 4e-6
"""How far an angle read back from MJCF can be off: the file prints 6 significant digits, so
each quaternion component is off by up to 5e-7 and a frame by up to 2·|δq| ≤ 2e-6 rad;
a blade's τ and a disc's α go through two of them (the disc body's and the geom's)."""


def _tau_of(path: Path) -> float:
    match = re.fullmatch(r"spreader_full_nopool_tau(\d+(?:\.\d+)?)\.xml", path.name)
    assert match, f"{path.name}: not a machine model name (spreader_full_nopool_tau<τ>.xml)"
    return float(match.group(1))


def test_models_holds_one_machine_model_per_study_tau():
    assert [_tau_of(p) for p in MODELS] == [65.0, 70.0, 75.0, 80.0, 85.0, 90.0]


def _names(model, kind: mujoco.mjtObj, count: int) -> set[str]:
    return {mujoco.mj_id2name(model, kind, i) for i in range(count)}


@pytest.mark.parametrize("path", MODELS, ids=[p.name for p in MODELS])
def test_committed_model_is_the_machine_alone(path):
    model = mujoco.MjModel.from_xml_path(str(path))  # plain MuJoCo, nothing of this package
    bodies = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    assert {"disc_px", "disc_nx", "hopper", "baffle"} <= bodies
    assert not [b for b in bodies if b.startswith("particle_")] and model.npair == 0  # no pool, no pool pairs
    hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
    for joint, kind in (("disc_px_spin", hinge), ("disc_nx_spin", hinge), ("baffle_slide", slide)):
        assert model.jnt_type[model.joint(joint).id] == kind, joint
    geoms = _names(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)
    blades = {f"{d}_blade{k}" for d in ("disc_px", "disc_nx") for k in range(4)}
    assert blades | {"disc_px_plate", "disc_nx_plate", "ground"} <= geoms


def _measured_angles(model) -> list[tuple[float, float, float]]:
    """(α, φ, τ) in rad of every blade, from the geoms' frames at the model's rest pose.

    α: the disc's tilt from its plate's cylinder axis (x′ = (−side sin α, 0, cos α));
    φ: the blade's root line (its box x axis) in the disc's axes (SPEC §2);
    τ: the blade plane's up direction (its box y axis) in the blade's axes, which is
    (sin τ, −cos τ, 0) (:func:`frames.blade_up`).
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out = []
    for side, name in ((1, "disc_px"), (-1, "disc_nx")):
        spin = data.geom_xmat[model.geom(f"{name}_plate").id].reshape(3, 3)[:, 2]
        alpha = math.atan2(-side * spin[0], spin[2])
        disc = frames.disc_axes(side=side, tilt_rad=alpha)
        for k in range(4):
            rot = data.geom_xmat[model.geom(f"{name}_blade{k}").id].reshape(3, 3)
            radial, up = rot[:, 0], rot[:, 1]
            assert abs(radial @ disc[0]) < 1e-6  # the root line lies in the disc plane
            phi = math.atan2(-radial @ disc[1], radial @ disc[2])
            u = frames.blade_axes(side=side, tilt_rad=alpha, phi_rad=phi) @ up
            assert abs(u[2]) < 1e-6  # the blade plane holds the root line
            out.append((alpha, phi, math.atan2(u[0], -u[1])))
    return out


@pytest.mark.parametrize("path", MODELS, ids=[p.name for p in MODELS])
def test_committed_model_has_the_tau_of_its_name_and_the_default_tilt(path):
    model = mujoco.MjModel.from_xml_path(str(path))
    tau, tilt = math.radians(_tau_of(path)), math.radians(Config().geometry.disc_tilt_deg)
    angles = _measured_angles(model)
    assert len(angles) == 8
    for alpha, phi, blade_tau in angles:
        assert abs(alpha - tilt) < MJCF_ANGLE_TOL_RAD and abs(blade_tau - tau) < MJCF_ANGLE_TOL_RAD, (alpha, blade_tau)
    # Four blades a quarter turn apart on each disc.
    for disc in (angles[:4], angles[4:]):
        for k, (_, phi, _) in enumerate(disc):
            assert abs(math.remainder(phi - k * math.pi / 2, 2 * math.pi)) < MJCF_ANGLE_TOL_RAD


@pytest.mark.parametrize("path", MODELS, ids=[p.name for p in MODELS])
def test_committed_model_keyframe_spins_the_discs_at_the_default_speed(path):
    model = mujoco.MjModel.from_xml_path(str(path))
    omega = Config().operation.speed_rpm * math.pi / 30
    key = model.key("spinning").id
    for name, sense in (("disc_px", 1), ("disc_nx", -1)):
        dof = model.jnt_dofadr[model.joint(f"{name}_spin").id]
        assert model.key_qvel[key, dof] == pytest.approx(sense * omega, rel=1e-6)
        assert model.key_ctrl[key, model.actuator(f"{name}_motor").id] == pytest.approx(sense * omega, rel=1e-6)


def test_model_command_writes_the_machine_alone_or_with_its_pool(tmp_path):
    args = ["model", "--tau", "70", "--scene", "full", "--out", str(tmp_path), "--set", "feed.pool_size=8"]
    assert main(args + ["--no-pool"]) == 0 and main(args) == 0
    alone = mujoco.MjModel.from_xml_path(str(tmp_path / "spreader_full_nopool_tau70.xml"))
    pooled = mujoco.MjModel.from_xml_path(str(tmp_path / "spreader_full_tau70_pool_size8.xml"))
    assert alone.npair == 0 and pooled.npair > 0
    assert [p for p in _names(pooled, mujoco.mjtObj.mjOBJ_BODY, pooled.nbody) if p.startswith("particle_")]
    # The pool is all that differs: the same machine, body for body.
    assert pooled.nbody - alone.nbody == len([i for i in range(pooled.nbody)
                                              if pooled.body(i).name.startswith("particle_")])
