"""The Rerun recording: written from a real short run, read back, verified by the rerun CLI."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from spreader_mj.sim import events as ev
from spreader_mj.config.params import Config
from spreader_mj.measure.recording import edge_lines, geom_mesh, write_recording
from spreader_mj.sim.simulation import simulate

RATE_HZ = 50


def _rerun_cli() -> list[str]:
    exe = shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun"]


def _verify(path) -> subprocess.CompletedProcess:
    return subprocess.run([*_rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)


def _chunks(path, entity, component=None, *, static=None):
    from rerun.chunk import RrdReader

    kw = {"content": entity}
    if component is not None:
        kw["components"] = component
    if static is not None:
        kw["is_static"] = static
    return [c for c in RrdReader(str(path)).stream().filter(**kw).to_chunks() if c.entity_path == entity]


def _rows(path, entity, columns, *, static=False):
    """{column: list of rows} of an entity's chunks, with ``sim_time`` in integer nanoseconds."""
    out = {c: [] for c in columns}
    if not static:
        out["sim_time"] = []
    for chunk in _chunks(path, entity, static=static):
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if not all(c in names for c in columns):
            continue
        if not static:
            out["sim_time"] += batch.column("sim_time").cast("int64").to_pylist()
        for c in columns:
            out[c] += batch.column(c).to_pylist()
    if not static and out["sim_time"]:
        order = np.argsort(out["sim_time"], kind="stable")
        out = {k: [v[i] for i in order] for k, v in out.items()}
    return out


def _ns(t: float) -> int:
    return int(round(t * 1e9))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    config = Config().replace(run={"scene": "single", "duration_s": 0.3})
    result = simulate(config, frame_rate_hz=RATE_HZ)
    assert result.stopped is None, result.stopped
    path = tmp_path_factory.mktemp("rec") / "recording.rrd"
    write_recording(result, path)
    return result, path


def test_file_is_complete_and_verified(run):
    result, path = run
    assert path.is_file() and path.stat().st_size > 10_000
    assert not list(path.parent.glob("*.tmp")), "the temporary file was left behind"
    proc = _verify(path)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_static_geometry_in_body_frames(run):
    result, path = run
    model = result.model
    for name in ["disc_px_plate"] + [f"disc_px_blade{k}" for k in range(4)]:
        rows = _rows(path, f"/world/disc_px/{name}", ["Mesh3D:vertex_positions", "Mesh3D:triangle_indices"],
                     static=True)
        assert len(rows["Mesh3D:vertex_positions"]) == 1, name
        v = np.array(rows["Mesh3D:vertex_positions"][0])
        assert len(rows["Mesh3D:triangle_indices"][0]) >= 12
        g = model.geom(name).id
        # body-frame vertices: the bounding box centre is the geom's position in its body
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        np.testing.assert_allclose(centre, model.geom_pos[g], atol=1e-4)
        if name.endswith("plate"):
            radial = np.hypot(v[:, 1], v[:, 2])  # the plate's axis is the body's x
            assert radial.max() == pytest.approx(model.geom_size[g][0], rel=1e-3)
            assert np.ptp(v[:, 0]) == pytest.approx(2 * model.geom_size[g][1], rel=1e-3)
    ground = np.array(_rows(path, "/world/ground", ["Mesh3D:vertex_positions"], static=True)
                      ["Mesh3D:vertex_positions"][0])
    assert np.allclose(ground[:, 2], -result.config.geometry.disc_height_m, atol=1e-6)
    assert np.ptp(ground[:, 1]) >= 20.0


def _check_outward(mesh, centre):
    v, f, n = mesh.vertices, mesh.faces, mesh.normals
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.linalg.norm(cross, axis=1) > 0)
    assert np.all(np.einsum("ij,ij->i", cross, n[f].sum(axis=1)) > 0), "winding disagrees with the normals"
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    # closed convex solids: every face looks away from the centre
    assert np.all(np.einsum("ij,ij->i", cross, v[f].mean(axis=1) - centre) > 0)


def test_geom_meshes_are_closed_outward_solids():
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="b", pos=[0.3, 0, 0], quat=[0.9, 0.1, 0.3, 0.2])
    G = mujoco.mjtGeom
    shapes = {"box": (G.mjGEOM_BOX, [0.1, 0.02, 0.3]), "cyl": (G.mjGEOM_CYLINDER, [0.25, 0.01, 0]),
              "sphere": (G.mjGEOM_SPHERE, [0.05, 0, 0]), "capsule": (G.mjGEOM_CAPSULE, [0.03, 0.1, 0]),
              "ellipsoid": (G.mjGEOM_ELLIPSOID, [0.1, 0.05, 0.02])}
    for name, (kind, size) in shapes.items():
        body.add_geom(name=name, type=kind, size=size, pos=[0.01, 0.02, 0.03], quat=[0.7, 0.7, 0.1, 0.0])
    spec.worldbody.add_geom(name="floor", type=G.mjGEOM_PLANE, size=[0, 0, 1])
    model = spec.compile()
    for name in shapes:
        g = model.geom(name).id
        mesh = geom_mesh(model, g)
        _check_outward(mesh, model.geom_pos[g])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        local = (mesh.vertices - model.geom_pos[g]) @ rot.reshape(3, 3)  # back in the geom's own frame
        if name == "box":
            np.testing.assert_allclose(np.abs(local), np.broadcast_to([0.1, 0.02, 0.3], local.shape), atol=1e-12)
        if name == "cyl":
            assert np.hypot(local[:, 0], local[:, 1]).max() == pytest.approx(0.25)
            assert np.abs(local[:, 2]).max() == pytest.approx(0.01)
    floor = geom_mesh(model, model.geom("floor").id, plane_half_m=(3.0, 4.0))
    assert np.ptp(floor.vertices, axis=0).tolist() == [6.0, 8.0, 0.0] and np.all(floor.normals[:, 2] == 1)


def test_disc_pose_follows_the_hinge_angle(run):
    result, path = run
    rows = _rows(path, "/world/disc_px", ["Transform3D:quaternion", "Transform3D:translation"])
    times = [_ns(f.time_s) for f in result.frames]
    assert rows["sim_time"] == times
    model = result.model
    data = mujoco.MjData(model)
    adr = model.jnt_qposadr[model.joint("disc_px_spin").id]
    body = model.body("disc_px").id
    for f, q_xyzw, t in zip(result.frames, rows["Transform3D:quaternion"], rows["Transform3D:translation"]):
        data.qpos[adr] = f.disc_angle_rad[0]
        mujoco.mj_kinematics(model, data)
        expect = np.zeros(9)
        mujoco.mju_quat2Mat(expect, data.xquat[body])
        q = np.array(q_xyzw).reshape(4)
        got = np.zeros(9)
        mujoco.mju_quat2Mat(got, np.array([q[3], q[0], q[1], q[2]]))
        np.testing.assert_allclose(got, expect, atol=1e-6)
        np.testing.assert_allclose(np.array(t).reshape(3), data.xpos[body], atol=1e-6)
    angles = np.array([f.disc_angle_rad[0] for f in result.frames])
    assert np.ptp(angles) > 10.0  # the disc really turned over the run


def test_particle_positions_are_the_simulators(run):
    result, path = run
    rows = _rows(path, "/world/particles", ["Points3D:positions", "Points3D:radii", "Points3D:colors", "parcel"])
    frames = result.frames
    assert rows["sim_time"] == [_ns(f.time_s) for f in frames]
    for f, pos, ids in zip(frames, rows["Points3D:positions"], rows["parcel"]):
        assert list(ids) == [int(i) for i in f.parcel]
        np.testing.assert_allclose(np.array(pos).reshape(-1, 3), f.pos_m, rtol=1e-6, atol=2e-6)
    # one parcel followed over time: the logged positions are the frames' for the same times
    counts = {}
    for f in frames:
        for i in f.parcel:
            counts[int(i)] = counts.get(int(i), 0) + 1
    parcel = max(counts, key=counts.get)
    assert counts[parcel] >= 5
    logged = {t: np.array(pos)[list(ids).index(parcel)]
              for t, pos, ids in zip(rows["sim_time"], rows["Points3D:positions"], rows["parcel"]) if parcel in ids}
    sim = {_ns(f.time_s): f.pos_m[list(f.parcel).index(parcel)] for f in frames if parcel in f.parcel}
    assert logged.keys() == sim.keys()
    for t in sim:
        np.testing.assert_allclose(logged[t], sim[t], atol=2e-6)
    # radii are UI points (negative), 2 for the smallest size class to 5 for the largest, and
    # grow with the diameter; colours follow the size class
    last_ids = np.array(rows["parcel"][-1])
    d = result.events.diameter_m[last_ids]
    radii = np.array(rows["Points3D:radii"][-1])
    assert np.all(radii < 0) and np.all((-radii >= 2.0) & (-radii <= 5.0))
    classes = np.array(result.config.material.size_classes_mm) / 1000.0
    expected = -(2.0 + 3.0 * (d - classes.min()) / (classes.max() - classes.min()))
    np.testing.assert_allclose(radii, expected, rtol=1e-5)
    colors = np.array(rows["Points3D:colors"][-1])
    for size in np.unique(d):
        assert len(np.unique(colors[d == size])) == 1
    assert len(np.unique(colors)) == len(np.unique(d))


def test_tracks_scalars_and_status(run):
    result, path = run
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(str(path)).stream().to_chunks()}
    tracks = sorted(e for e in entities if e.startswith("/world/tracks/"))
    assert len(tracks) == 5
    strips = _rows(path, tracks[0], ["LineStrips3D:strips"])["LineStrips3D:strips"]
    drawn = [s for s in strips if s]
    assert drawn and len(drawn[-1][0]) >= len(drawn[0][0]) >= 2  # the track grows
    for name in ("/scalars/particles/on_unit", "/scalars/particles/airborne", "/scalars/mass_kg/fed",
                 "/scalars/exit_speed_mean_mps", "/scalars/disc_speed_rpm/disc_px", "/scalars/wall_per_step_us"):
        assert name in entities, name
    on = _rows(path, "/scalars/particles/on_unit", ["Scalars:scalars"])
    air = _rows(path, "/scalars/particles/airborne", ["Scalars:scalars"])
    total = np.ravel(on["Scalars:scalars"]) + np.ravel(air["Scalars:scalars"])
    assert list(total) == [len(f.parcel) for f in result.frames]
    rpm = np.ravel(_rows(path, "/scalars/disc_speed_rpm/disc_px", ["Scalars:scalars"])["Scalars:scalars"])
    np.testing.assert_allclose(rpm, result.config.operation.speed_rpm, rtol=0.02)
    fed = np.ravel(_rows(path, "/scalars/mass_kg/fed", ["Scalars:scalars"])["Scalars:scalars"])
    assert fed[-1] == pytest.approx(result.events.mass_kg[np.isfinite(result.events.feed_time_s)].sum())
    status = _rows(path, "/status", ["TextLog:text", "TextLog:level"])
    assert status["TextLog:level"][-1] == ["INFO"] and "complete" in status["TextLog:text"][-1][0]


def test_landings_accumulate(run):
    result, path = run
    e = result.events.copy()
    # give four parcels that left the unit and landed after the run's end landings within it, to see
    # them accumulate (whatever the short run itself landed stays)
    ids = np.flatnonzero(np.isfinite(e.exit_time_s) & (e.land_time_s > result.end_time_s))[:4]
    e.land_time_s[ids] = [0.05, 0.05, 0.15, 0.25]
    e.land_pos_m[ids] = [[0, 5, -1], [1, 6, -1], [0, 7, -1], [2, 8, -1]]
    e.state[ids] = ev.LANDED
    out = path.with_name("landings.rrd")
    write_recording(dataclasses.replace(result, events=e), out, tagged=0)
    rows = _rows(out, "/world/landings", ["Points3D:positions", "parcel"])
    assert rows["sim_time"] == [_ns(f.time_s) for f in result.frames]
    landed = np.flatnonzero(np.isfinite(e.land_time_s))
    for t, parcels, pos in zip(rows["sim_time"], rows["parcel"], rows["Points3D:positions"]):
        expect = landed[e.land_time_s[landed] <= t / 1e9 + 1e-9]
        assert sorted(parcels) == sorted(expect.tolist()), t
        np.testing.assert_allclose(np.array(pos).reshape(-1, 3), e.land_pos_m[parcels], atol=1e-5)
    by_time = dict(zip(rows["sim_time"], rows["parcel"]))
    assert set(ids[:2]) <= set(by_time[_ns(0.06)]) and not set(ids[2:]) & set(by_time[_ns(0.06)])
    assert set(ids) <= set(by_time[_ns(0.3)])
    assert _verify(out).returncode == 0


def test_deposit_builds_up_on_the_ground_carried_rearward_at_the_travel_speed(run):
    result, path = run
    e = result.events.copy()
    # Two thrown parcels that had not landed by the run's end (every thrown parcel is flown to the
    # ground, so they land after it) are made to land during the run.
    with np.errstate(invalid="ignore"):
        ids = np.flatnonzero(np.isfinite(e.exit_time_s) & ~(e.land_time_s <= result.end_time_s))[:2]
    e.land_time_s[ids] = [0.05, 0.15]
    e.land_pos_m[ids] = [[0, 5, -1], [1, 6, -1]]
    e.state[ids] = ev.LANDED
    out = path.with_name("deposit.rrd")
    write_recording(dataclasses.replace(result, events=e), out, tagged=0)
    rows = _rows(out, "/world/deposit", ["Points3D:positions", "parcel"])
    v = result.config.operation.travel_speed_mps
    landed = np.flatnonzero(np.isfinite(e.land_time_s))
    for t, parcels, pos in zip(rows["sim_time"], rows["parcel"], rows["Points3D:positions"]):
        t_s = t / 1e9
        assert sorted(parcels) == sorted(landed[e.land_time_s[landed] <= t_s + 1e-9].tolist()), t
        # where it lies on the field, which has moved v (t - t_land) toward +x since it landed
        expect = e.land_pos_m[parcels] + np.outer(v * (t_s - e.land_time_s[parcels]), [1.0, 0.0, 0.0])
        np.testing.assert_allclose(np.array(pos).reshape(-1, 3), expect, atol=1e-5)
    last = dict(zip(rows["parcel"][-1], np.array(rows["Points3D:positions"][-1]).reshape(-1, 3)))
    t_end = rows["sim_time"][-1] / 1e9
    assert last[ids[0]][0] == pytest.approx(v * (t_end - 0.05), abs=1e-5)  # 3.6 m/s × 0.25 s = 0.9 m rearward
    assert _verify(out).returncode == 0


def test_image_with_edge_lines(run, tmp_path):
    result, _ = run
    image = np.full((120, 160, 3), 30, np.uint8)
    image[40:80, 60:100] = 220
    fan = {"disc": "px", "inner_edge_deg": -3.0, "outer_edge_deg": 12.0, "apex_px": [80.0, 110.0],
           "fan_length_px": 60.0,
           "inner_line": {"point": [80.0, 110.0], "direction": [0.0, -1.0]},
           "outer_line": {"point": [80.0, 110.0], "direction": [-0.6, -0.8]},
           "particle_projected": {"inner_edge_deg": -2.0, "outer_edge_deg": 11.0, "apex_px": [80.0, 110.0],
                                  "radial_range_px": [10.0, 50.0]}}
    path = tmp_path / "image.rrd"
    write_recording(result, path, image=image, fan_image=fan, tagged=0)
    assert _verify(path).returncode == 0
    img = _rows(path, "/image", ["EncodedImage:blob"])
    assert img["sim_time"] == [_ns(result.snapshot_time_s)]
    import cv2
    blob = np.array(img["EncodedImage:blob"][0][0], np.uint8)
    np.testing.assert_array_equal(cv2.imdecode(blob, cv2.IMREAD_COLOR)[..., ::-1], image)
    edges = _rows(path, "/image/edges", ["LineStrips2D:strips", "LineStrips2D:labels"])
    strips = [np.array(s) for s in edges["LineStrips2D:strips"][0]]
    np.testing.assert_allclose(strips[0], [[80, 110], [80, 50]], atol=1e-4)
    np.testing.assert_allclose(strips[1], [[80, 110], [44, 62]], atol=1e-4)
    assert any("+12.0°" in label for label in edges["LineStrips2D:labels"][0])
    assert len(_rows(path, "/image/particle_edges", ["LineStrips2D:strips"])["LineStrips2D:strips"][0]) == 2
    # a dual measurement: each disc's lines, endpoints given directly
    dual = {"px": {"inner_line": {"p0": [0, 0], "p1": [5, 5]}}, "nx": {"outer_line": [[1, 1], [2, 3]]}}
    assert [lab for lab, _ in edge_lines(dual, image.shape)] == ["px inner edge", "nx outer edge"]


def test_snapshot_panel_says_why_it_shows_no_edge(run, tmp_path):
    """A dual measurement whose every part failed (nested errors, as summary.json's fan_image has them)."""
    from spreader_mj.measure.recording import default_blueprint, fit_errors
    result, _ = run
    image = np.full((120, 160, 3), 30, np.uint8)
    fan = {"px": {"error": "only 50 particles in the band"}, "nx": {"error": "only 49 particles in the band"},
           "edge_fit": {"error": "dual image: too few foreground pixels"}}
    assert fit_errors(fan) == [("px disc's image angles", "only 50 particles in the band"),
                               ("nx disc's image angles", "only 49 particles in the band"),
                               ("edge-line fit", "dual image: too few foreground pixels")]
    path = tmp_path / "failed_fit.rrd"
    write_recording(result, path, image=image, fan_image=fan, tagged=0)
    assert _verify(path).returncode == 0
    why = _rows(path, "/image/why_no_edges", ["Points2D:labels"])
    assert why["sim_time"] == [_ns(result.snapshot_time_s)]
    assert why["Points2D:labels"][0] == ["no px disc's image angles: only 50 particles in the band",
                                         "no nx disc's image angles: only 49 particles in the band",
                                         "no edge-line fit: dual image: too few foreground pixels"]
    status = " ".join(sum(_rows(path, "/status", ["TextLog:text"])["TextLog:text"], []))
    assert "snapshot: edge-line fit not measured: dual image: too few foreground pixels" in status
    assert not _chunks(path, "/image/edges")
    # the panel's name says it too, and the viewer opens paused at the first frame
    blueprint = default_blueprint(result, has_image=True, image_note=" (none fitted: see Status)")
    names = []

    def walk(item):
        names.append(getattr(item, "name", None))
        for child in getattr(item, "contents", None) or []:
            walk(child)

    walk(blueprint.root_container)
    assert "Snapshot and fitted edges (none fitted: see Status)" in names
    assert str(blueprint.time_panel.play_state).lower().endswith("paused")


def test_stopped_run_says_so(tmp_path):
    config = Config().replace(run={"scene": "single", "duration_s": 0.3}, solver={"max_penetration_ratio": 0.01})
    result = simulate(config, frame_rate_hz=RATE_HZ)
    assert result.stopped is not None and result.stopped["reason"] == "guard"
    path = tmp_path / "stopped.rrd"
    write_recording(result, path)
    proc = _verify(path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    status = _rows(path, "/status", ["TextLog:text", "TextLog:level"])
    assert status["sim_time"][-1] == _ns(result.stopped["time_s"])
    assert status["TextLog:level"][-1] == ["ERROR"]
    assert result.stopped["message"] in status["TextLog:text"][-1][0]
    # an interruption: the message at the stop time, as a warning
    interrupted = dataclasses.replace(result, stopped={"reason": "interrupted", "guard": None, "time_s": 0.01,
                                                       "message": "interrupted at t = 0.0100 s"})
    write_recording(interrupted, tmp_path / "interrupted.rrd")
    status = _rows(tmp_path / "interrupted.rrd", "/status", ["TextLog:text", "TextLog:level"])
    assert status["sim_time"][-1] == _ns(0.01) and status["TextLog:level"][-1] == ["WARN"]
    assert "interrupted at t = 0.0100 s" in status["TextLog:text"][-1][0]


def test_full_scene_geometry(tmp_path):
    """Hopper (with its baffle) and housing meshes, from a full-scene model with no frames."""
    from spreader_mj.machine.model import build_model
    from spreader_mj.sim.simulation import SimulationResult

    config = Config().replace(run={"scene": "full", "duration_s": 0.1}, geometry={"housing": True})
    model, spec, pool = build_model(config)
    result = SimulationResult(config=config, events=ev.Events.allocate(0), snapshot_time_s=3.0,
                              snapshot_pos_m=None, frames=[], snapshot_qpos=None, model=model, spec=spec, pool=pool,
                              timings_s={}, stats={})
    path = tmp_path / "full.rrd"
    write_recording(result, path)
    assert _verify(path).returncode == 0
    from rerun.chunk import RrdReader
    entities = {c.entity_path for c in RrdReader(str(path)).stream().to_chunks()}
    for name in ("/world/hopper/hopper_wall_px", "/world/hopper/baffle/baffle_plate", "/world/housing/housing_back",
                 "/world/disc_nx/disc_nx_blade3", "/world/ground"):
        assert name in entities, name
    assert not any(e.startswith("/world/particle_") or "/particle_" in e for e in entities)


def test_recording_does_not_change_the_physics(tmp_path):
    from spreader_mj.study.jobs import run_job

    config = Config().replace(run={"scene": "single", "duration_s": 0.3})
    plain = run_job(config, tmp_path / "plain")
    recorded = run_job(config, tmp_path / "recorded", rerun=True)
    assert (tmp_path / "recorded" / "recording.rrd").is_file()
    assert not (tmp_path / "plain" / "recording.rrd").exists()
    for s in (plain, recorded):
        s.pop("wall_time_s")
        s.pop("timings_s")
    assert json.dumps(plain, sort_keys=True) == json.dumps(recorded, sort_keys=True)
    on_disk = json.loads((tmp_path / "recorded" / "summary.json").read_text())
    assert on_disk["throw_distance_m"] == recorded["throw_distance_m"]
    a = ev.load_events(tmp_path / "plain" / "events.npz")
    b = ev.load_events(tmp_path / "recorded" / "events.npz")
    for name, col in a.as_dict().items():
        np.testing.assert_array_equal(col, b.as_dict()[name], err_msg=name)


# ------------------------------------------------------------------ replay


def test_replay_prints_the_command_without_a_display(run, tmp_path, monkeypatch, capsys):
    from spreader_mj.cli import main

    _, path = run
    run_dir = tmp_path / "runs" / "a"
    run_dir.mkdir(parents=True)
    shutil.copy(path, run_dir / "recording.rrd")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: pytest.fail("no viewer without a display"))
    assert main(["replay", str(run_dir)]) == 0
    out = capsys.readouterr().out.splitlines()
    target = str((run_dir / "recording.rrd").resolve())
    assert f"rerun {target}" in out and f"rerun --web-viewer {target}" in out
    # --web with no display: nothing is started (no detached server), nothing claims to be open
    assert main(["replay", str(run_dir), "--web"]) == 0
    captured = capsys.readouterr()
    assert "no display here (DISPLAY / WAYLAND_DISPLAY unset): nothing was opened" in captured.err
    assert "opened" not in captured.err.replace("nothing was opened", "")
    assert f"rerun --web-viewer {target}" in captured.out.splitlines()
    monkeypatch.setenv("DISPLAY", ":0")
    assert main(["replay", str(run_dir), "--print"]) == 0
    assert f"rerun {target}" in capsys.readouterr().out.splitlines()


def test_replay_spawns_the_viewer_with_a_display(run, tmp_path, monkeypatch):
    from spreader_mj.cli import main

    _, path = run
    monkeypatch.setenv("DISPLAY", ":0")
    calls = []

    class FakeViewer:
        pid = 4242

        def __init__(self, argv, **kwargs):
            calls.append(argv)

        def wait(self, timeout=None):
            raise subprocess.TimeoutExpired("rerun", timeout)

    monkeypatch.setattr(subprocess, "Popen", FakeViewer)
    assert main(["replay", str(path)]) == 0
    assert calls and calls[0][-1] == str(path) and "rerun" in " ".join(calls[0])


def test_replay_finds_the_recording_of_a_failed_run(run, tmp_path, monkeypatch, capsys):
    from spreader_mj.cli import main

    _, path = run
    failed = tmp_path / "runs" / "b.failed"
    failed.mkdir(parents=True)
    shutil.copy(path, failed / "recording.rrd")
    assert main(["replay", str(tmp_path / "runs" / "b"), "--print"]) == 0
    assert f"rerun {(failed / 'recording.rrd').resolve()}" in capsys.readouterr().out.splitlines()


def test_replay_missing_recording_is_an_error(tmp_path, capsys):
    from spreader_mj.cli import main

    assert main(["replay", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["replay", str(tmp_path / "empty")]) == 2
    assert "no recording.rrd" in capsys.readouterr().err
