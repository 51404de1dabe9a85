"""A headless Rerun recording of one run, written after the fact from its :class:`SimulationResult`.

:func:`write_recording` only reads the result (the physics is finished when
it runs) and writes one ``.rrd`` file, to a temporary name renamed into place
when the stream is closed. ``spreader-mj replay RUN_DIR`` opens it.

Entity tree (world frame of SPEC §2: x rear, y throw side, z up; metres; the
``sim_time`` timeline is the run's clock, a duration in seconds):

- ``/world``: static view coordinates (right-handed, z up).
- ``/world/<body>``: each body's pose, nested as in the model
  (``/world/hopper/baffle``): discs on ``sim_time`` from each frame's hinge
  angle, other bodies static at their initial pose (the baffle stays closed:
  frames carry no qpos to move it).
- ``/world/<body>/<geom>``: static ``Mesh3D`` of each geom in its body's frame
  (plates, blades, hopper walls, baffle, housing); world geoms under
  ``/world`` itself, e.g. ``/world/ground``, a finite quad covering the
  landings. Pool particles are not geometry.
- ``/world/particles``: ``Points3D`` of every parcel on the unit or in the air,
  one row per frame: positions, radii in UI points by size class
  (:data:`PARTICLE_RADIUS_UI`: visible at any zoom, larger for larger
  spheres), colour and class id by size class, and a ``parcel`` column with
  each point's row in the event table (its true diameter is there).
- ``/world/tracks/<parcel>``: ``LineStrips3D``, a tagged parcel's path so far
  (frame positions, exit point, landing point).
- ``/world/landings``: ``Points3D``, every landing so far (cumulative per frame).
- ``/world/deposit``: ``Points3D``, the deposit building up on the ground: every
  landing so far where it lies on the field, carried toward +x (rear) at
  ``operation.travel_speed_mps`` since it landed, as the machine drives on
  toward -x (:mod:`spreader_mj.measure.pattern`).
- ``/scalars/particles/{on_unit,airborne}``: parcels on the unit / in the air.
- ``/scalars/mass_kg/{fed,on_unit,airborne,landed,unaccounted}``: mass balance so far.
- ``/scalars/exit_speed_mean_mps``: mean exit speed of the parcels that left so far.
- ``/scalars/disc_speed_rpm/<disc>``: disc speed from the hinge angle between frames.
- ``/scalars/wall_per_step_us``: wall time per MuJoCo step, the run's mean
  (stepping keeps no per-interval timings).
- ``/image``: the rendered snapshot (PNG) at the snapshot time, with
  ``/image/edges`` (the image measurement's edge lines, labelled with their
  angles), ``/image/particle_edges`` (the same edges from the projected
  particles) and ``/image/apex``.
- ``/status``: ``TextLog``, the run's settings (and the colour legend) at
  t = 0, then "complete", or the guard / interruption message at the stop time.
- ``/config``: static ``TextDocument``, the run's config.toml.

A default blueprint lays out the 3-D view beside tabs of time series, the
snapshot and the status log.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from pathlib import Path

import mujoco
import numpy as np

from spreader_mj.config.files import atomic_path
from spreader_mj.sim.events import LANDED
from spreader_mj.machine.model import scene_sides, side_name
from spreader_mj.machine.parts import CLASS_RGBA

TIMELINE = "sim_time"
PARTICLES = "/world/particles"
LANDINGS = "/world/landings"
DEPOSIT = "/world/deposit"
DEPOSIT_RGB = (150, 105, 60)
TRACKS = "/world/tracks"
STATUS = "/status"
IMAGE = "/image"
LANDING_RADIUS_UI = -3.0
"""Landing dots are drawn 3 UI points wide (negative radius), visible at field scale."""
PARTICLE_RADIUS_UI = (2.0, 5.0)
"""On-screen radius in UI points of the smallest and the largest size class (linear in
diameter between them): true radii of 0.6-6 mm are 1-3 px dots from the default camera."""


# ----------------------------------------------------------------------------- geometry


def _quat_wxyz_to_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def _xyzw(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _body_path(model: mujoco.MjModel, body: int) -> str:
    names = []
    while body != 0:
        names.append(model.body(body).name or f"body{body}")
        body = int(model.body_parentid[body])
    return "/".join(["/world", *reversed(names)])


def _is_particle_body(model: mujoco.MjModel, body: int) -> bool:
    while body != 0:
        if (model.body(body).name or "").startswith("particle"):
            return True
        body = int(model.body_parentid[body])
    return False


@dataclasses.dataclass
class Mesh:
    """A triangle mesh: (V, 3) vertices, (F, 3) counter-clockwise faces, (V, 3) unit normals."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Mesh":
        return Mesh(self.vertices @ rotation.T + translation, self.faces, self.normals @ rotation.T)


def _box(half: np.ndarray) -> Mesh:
    """Flat-shaded box of half extents ``half`` (3,): four vertices per face, outward normals."""
    verts, normals, faces = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            u, v = np.eye(3)[(axis + 1) % 3], np.eye(3)[(axis + 2) % 3]
            if sign < 0:
                u, v = v, u  # keep the winding counter-clockwise seen from outside
            centre = n * half
            corners = [centre + (a * u + b * v) * half for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            k = len(verts)
            verts += corners
            normals += [n] * 4
            faces += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    return Mesh(np.array(verts), np.array(faces, np.int64), np.array(normals))


def _cylinder(radius: float, half_height: float, sections: int = 64) -> Mesh:
    """Cylinder along z: smooth side (radial normals), flat caps."""
    phi = 2 * np.pi * np.arange(sections) / sections
    ring = np.column_stack([radius * np.cos(phi), radius * np.sin(phi), np.zeros(sections)])
    radial = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(sections)])
    lo, hi = ring - [0, 0, half_height], ring + [0, 0, half_height]
    i, j = np.arange(sections), (np.arange(sections) + 1) % sections
    side = np.concatenate([np.column_stack([i, j, sections + j]), np.column_stack([i, sections + j, sections + i])])
    # caps: a centre vertex and their own ring, so their normals are flat
    c0, c1 = 2 * sections, 2 * sections + 1 + sections
    bottom = np.column_stack([np.full(sections, c0), c0 + 1 + j, c0 + 1 + i])
    top = np.column_stack([np.full(sections, c1), c1 + 1 + i, c1 + 1 + j])
    verts = np.concatenate([lo, hi, [[0, 0, -half_height]], lo, [[0, 0, half_height]], hi])
    up = np.tile([0.0, 0.0, 1.0], (sections + 1, 1))
    normals = np.concatenate([radial, radial, -up, up])
    return Mesh(verts, np.concatenate([side, bottom, top]).astype(np.int64), normals)


def _primitive(model: mujoco.MjModel, geom: int, plane_half_m) -> Mesh | None:
    """The mesh of one geom in its own frame, or None for a type it cannot draw.

    Boxes, cylinders and planes (all a spreader scene holds) are built here;
    other types with trimesh, whose import takes about a second.
    """
    t, s = model.geom_type[geom], model.geom_size[geom]
    G = mujoco.mjtGeom
    if t == G.mjGEOM_BOX:
        return _box(np.asarray(s[:3], float))
    if t == G.mjGEOM_CYLINDER:
        return _cylinder(float(s[0]), float(s[1]))
    if t == G.mjGEOM_PLANE:
        hx, hy = (s[0] if s[0] > 0 else plane_half_m[0]), (s[1] if s[1] > 0 else plane_half_m[1])
        return Mesh(np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], float),
                    np.array([[0, 1, 2], [0, 2, 3]], np.int64), np.tile([0.0, 0.0, 1.0], (4, 1)))
    import trimesh

    if t == G.mjGEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=2, radius=s[0])
    elif t == G.mjGEOM_CAPSULE:
        m = trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[24, 24])
    elif t == G.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        m.apply_scale(s[:3])
    elif t == G.mjGEOM_MESH:
        k = int(model.geom_dataid[geom])
        va, vn = model.mesh_vertadr[k], model.mesh_vertnum[k]
        fa, fn = model.mesh_faceadr[k], model.mesh_facenum[k]
        m = trimesh.Trimesh(vertices=model.mesh_vert[va:va + vn], faces=model.mesh_face[fa:fa + fn])
    else:
        return None
    m = m.smooth_shaded
    return Mesh(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64), np.asarray(m.vertex_normals, float))


def geom_mesh(model: mujoco.MjModel, geom: int, *, plane_half_m=(10.0, 10.0)) -> Mesh | None:
    """The mesh of one geom in its body's frame (None for a type it cannot draw).

    A plane becomes a finite quad of its own size or, when MuJoCo's plane is
    infinite (size 0), of ``plane_half_m`` half extents. Vertices are split at
    sharp edges so boxes and cylinder caps shade flat.
    """
    mesh = _primitive(model, geom, plane_half_m)
    if mesh is None:
        return None
    return mesh.transformed(_quat_wxyz_to_mat(model.geom_quat[geom]), np.asarray(model.geom_pos[geom], float))


def _log_geometry(rec, rr, model: mujoco.MjModel, plane_half_m) -> list[str]:
    """Static meshes under ``/world/<body>/<geom>``; returns the paths logged."""
    paths = []
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if _is_particle_body(model, body):
            continue
        mesh = geom_mesh(model, g, plane_half_m=plane_half_m)
        if mesh is None:
            continue
        name = model.geom(g).name or f"geom{g}"
        path = f"{_body_path(model, body)}/{name}"
        rgba = np.clip(np.round(np.asarray(model.geom_rgba[g]) * 255), 0, 255).astype(np.uint8)
        rec.log(path, rr.Mesh3D(vertex_positions=np.asarray(mesh.vertices, np.float32),
                                triangle_indices=np.asarray(mesh.faces, np.uint32),
                                vertex_normals=np.asarray(mesh.normals, np.float32),
                                albedo_factor=rgba), static=True)
        paths.append(path)
    return paths


def _hinge_of(model: mujoco.MjModel, body: int) -> int | None:
    for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            return j
    return None


def _log_bodies(rec, rr, result, times: np.ndarray) -> dict[str, str]:
    """Body poses: discs on ``sim_time`` from each frame's hinge angle, the rest static."""
    model = result.model
    spin_index = {side_name(s): k for k, s in enumerate(scene_sides(result.config.run.scene))}
    angles = (np.array([f.disc_angle_rad for f in result.frames], float).reshape(len(result.frames), -1)
              if result.frames else np.zeros((0, 0)))
    logged = {}
    for b in range(1, model.nbody):
        if _is_particle_body(model, b):
            continue
        name = model.body(b).name
        path = _body_path(model, b)
        pos, quat = np.asarray(model.body_pos[b], float), np.asarray(model.body_quat[b], float)
        j = _hinge_of(model, b)
        if j is not None and name in spin_index and len(times) and angles.shape[1] > spin_index[name]:
            theta = angles[:, spin_index[name]] - model.qpos0[model.jnt_qposadr[j]]
            axis, anchor = np.asarray(model.jnt_axis[j], float), np.asarray(model.jnt_pos[j], float)
            q = np.zeros((len(theta), 4))
            t = np.zeros((len(theta), 3))
            qh = np.zeros(4)
            R = _quat_wxyz_to_mat(quat)
            for i, th in enumerate(theta):
                mujoco.mju_axisAngle2Quat(qh, axis, float(th))
                mujoco.mju_mulQuat(q[i], quat, qh)
                # rotation about the hinge anchor (the body origin for the discs)
                t[i] = pos + R @ (anchor - _quat_wxyz_to_mat(qh) @ anchor)
            rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
                             columns=rr.Transform3D.columns(translation=t, quaternion=_xyzw(q)))
            logged[path] = "temporal"
        else:
            rec.log(path, rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=_xyzw(quat))), static=True)
            logged[path] = "static"
    return logged


# ----------------------------------------------------------------------------- particles


def size_class_of(result) -> np.ndarray:
    """Index into ``material.size_classes_mm`` of each parcel (nearest diameter)."""
    classes = np.asarray(result.config.material.size_classes_mm, float) / 1000.0
    d = np.asarray(result.events.diameter_m, float)
    if not len(d):
        return np.zeros(0, int)
    return np.argmin(np.abs(d[:, None] - classes[None, :]), axis=1)


def particle_radii_ui(size_classes_mm) -> np.ndarray:
    """On-screen radius (UI points, positive) of each size class: :data:`PARTICLE_RADIUS_UI`
    from the smallest diameter to the largest, linear in between."""
    d = np.asarray(size_classes_mm, float)
    lo, hi = PARTICLE_RADIUS_UI
    span = float(d.max() - d.min()) if d.size else 0.0
    frac = (d - d.min()) / span if span > 0 else np.zeros_like(d)
    return (lo + (hi - lo) * frac).astype(np.float32)


def _class_colors(n_classes: int) -> np.ndarray:
    rgba = [CLASS_RGBA[k % len(CLASS_RGBA)] for k in range(n_classes)]
    return np.round(np.asarray(rgba) * 255).astype(np.uint8)


def _log_particles(rec, rr, result, times, cls, colors) -> None:
    frames = result.frames
    lengths = np.array([len(f.parcel) for f in frames], int)
    ids = np.concatenate([np.asarray(f.parcel, int) for f in frames]) if frames else np.zeros(0, int)
    pos = (np.concatenate([np.asarray(f.pos_m, float).reshape(-1, 3) for f in frames])
           if frames else np.zeros((0, 3)))
    c = cls[ids]
    radii = -particle_radii_ui(result.config.material.size_classes_mm)[c]  # negative: UI points
    rec.send_columns(
        PARTICLES, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
        columns=[*rr.Points3D.columns(positions=pos.astype(np.float32), radii=radii, colors=colors[c],
                                      class_ids=c.astype(np.uint16)).partition(lengths),
                 *rr.AnyValues.columns(parcel=ids.astype(np.int64)).partition(lengths)])


def choose_tagged(result, n: int) -> np.ndarray:
    """Up to ``n`` parcels to draw tracks of: ones that left the unit (landed ones first),
    taken in turn from each size class, each the median-fed of those left in its class."""
    if n <= 0 or not result.frames:
        return np.zeros(0, int)
    e = result.events
    seen = np.zeros(len(e), bool)
    for f in result.frames:
        seen[np.asarray(f.parcel, int)] = True
    exited = seen & np.isfinite(e.exit_time_s)
    pool = np.flatnonzero(exited & (e.state == LANDED))
    if len(pool) < n:
        pool = np.concatenate([pool, np.flatnonzero(exited & (e.state != LANDED))])
    if len(pool) < n:
        pool = np.concatenate([pool, np.flatnonzero(seen & ~exited)])
    cls = size_class_of(result)
    by_class = {}
    for k in np.unique(cls[pool]) if len(pool) else []:
        members = pool[cls[pool] == k]
        by_class[int(k)] = list(members[np.argsort(e.feed_time_s[members], kind="stable")])
    chosen = []
    while len(chosen) < n and any(by_class.values()):
        for k in sorted(by_class):
            members = by_class[k]
            if members and len(chosen) < n:
                chosen.append(int(members.pop(len(members) // 2)))
    return np.array(chosen, int)


def _log_tracks(rec, rr, result, times, tagged, colors, cls) -> list[str]:
    if not len(tagged):
        return []
    e = result.events
    index = np.full(len(e), -1, int)
    index[tagged] = np.arange(len(tagged))
    pts: list[list[tuple[float, np.ndarray]]] = [[] for _ in tagged]
    for f in result.frames:
        ids = np.asarray(f.parcel, int)
        k = index[ids]
        for row in np.flatnonzero(k >= 0):
            pts[k[row]].append((f.time_s, np.asarray(f.pos_m[row], float)))
    paths = []
    for k, p in enumerate(tagged):
        samples = pts[k]
        if np.isfinite(e.exit_time_s[p]):
            samples.append((float(e.exit_time_s[p]), e.exit_pos_m[p].astype(float)))
        if np.isfinite(e.land_time_s[p]):
            samples.append((float(e.land_time_s[p]), e.land_pos_m[p].astype(float)))
        samples.sort(key=lambda s: s[0])
        st = np.array([s[0] for s in samples])
        sp = np.array([s[1] for s in samples]).reshape(-1, 3)
        strips, lengths = [], []
        for t in times:
            n = int(np.searchsorted(st, t + 1e-9, side="right"))
            if n >= 2:
                strips.append(sp[:n].astype(np.float32))
                lengths.append(1)
            else:
                lengths.append(0)
        path = f"{TRACKS}/{int(p)}"
        label = f"parcel {int(p)}, d = {1e3 * e.diameter_m[p]:g} mm"
        rec.log(path, rr.LineStrips3D.from_fields(colors=colors[cls[p]], labels=label,
                                                  radii=rr.Radius.ui_points(1.5)), static=True)
        if strips:
            rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
                             columns=rr.LineStrips3D.columns(strips=strips).partition(lengths))
        paths.append(path)
    return paths


def _log_landings(rec, rr, result, times, cls, colors) -> None:
    e = result.events
    landed = np.flatnonzero(np.isfinite(e.land_time_s))
    if not len(landed) or not len(times):
        return
    order = landed[np.argsort(e.land_time_s[landed], kind="stable")]
    counts = np.searchsorted(e.land_time_s[order], np.asarray(times) + 1e-9, side="right")
    if counts[-1] == 0:
        return
    idx = np.concatenate([order[:n] for n in counts])
    pos = e.land_pos_m[idx].astype(np.float32)
    rec.send_columns(LANDINGS, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
                     columns=[*rr.Points3D.columns(positions=pos, colors=colors[cls[idx]],
                                                   class_ids=cls[idx].astype(np.uint16)).partition(counts),
                              *rr.AnyValues.columns(parcel=idx.astype(np.int64)).partition(counts)])
    rec.log(LANDINGS, rr.Points3D.from_fields(radii=LANDING_RADIUS_UI), static=True)
    # The same landings on the field, which moves past the machine at the travel speed.
    t_frame = np.repeat(np.asarray(times, float), counts)
    field = pos.astype(float)
    field[:, 0] += result.config.operation.travel_speed_mps * (t_frame - e.land_time_s[idx])
    rec.send_columns(DEPOSIT, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
                     columns=[*rr.Points3D.columns(positions=field.astype(np.float32)).partition(counts),
                              *rr.AnyValues.columns(parcel=idx.astype(np.int64)).partition(counts)])
    rec.log(DEPOSIT, rr.Points3D.from_fields(radii=LANDING_RADIUS_UI, colors=DEPOSIT_RGB), static=True)


# ----------------------------------------------------------------------------- scalars


def _cumulative(event_t: np.ndarray, values: np.ndarray, times: np.ndarray) -> np.ndarray:
    ok = np.isfinite(event_t)
    t, v = event_t[ok], values[ok]
    order = np.argsort(t, kind="stable")
    csum = np.concatenate([[0.0], np.cumsum(v[order])])
    return csum[np.searchsorted(t[order], np.asarray(times) + 1e-9, side="right")]


def _scalar(rec, rr, path: str, times, values, name: str, color=None) -> None:
    values = np.asarray(values, float)
    keep = np.isfinite(values)
    if not keep.any():
        return
    rec.log(path, rr.SeriesLines(names=name, colors=color), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times)[keep])],
                     columns=rr.Scalars.columns(scalars=values[keep]))


def _log_scalars(rec, rr, result, times) -> list[str]:
    e = result.events
    frames = result.frames
    t = np.asarray(times, float)
    on_unit = np.zeros(len(t))
    airborne = np.zeros(len(t))
    m_unit = np.zeros(len(t))
    m_air = np.zeros(len(t))
    for i, f in enumerate(frames):
        ids = np.asarray(f.parcel, int)
        out = e.exit_time_s[ids] <= f.time_s + 1e-9  # NaN compares False: still on the unit
        airborne[i], on_unit[i] = out.sum(), (~out).sum()
        m_air[i], m_unit[i] = e.mass_kg[ids][out].sum(), e.mass_kg[ids][~out].sum()
    fed = _cumulative(e.feed_time_s, e.mass_kg, t)
    landed = _cumulative(e.land_time_s, e.mass_kg, t)
    speed = np.linalg.norm(e.exit_vel_mps, axis=1)
    n_exit = _cumulative(e.exit_time_s, np.isfinite(speed).astype(float), t)
    s_exit = _cumulative(e.exit_time_s, np.nan_to_num(speed), t)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_speed = np.where(n_exit > 0, s_exit / np.maximum(n_exit, 1), np.nan)
    paths = []

    def add(path, values, name, color=None):
        _scalar(rec, rr, path, t, values, name, color)
        paths.append(path)

    add("/scalars/particles/on_unit", on_unit, "parcels on the unit", (230, 140, 40))
    add("/scalars/particles/airborne", airborne, "parcels in the air", (60, 140, 230))
    add("/scalars/mass_kg/fed", fed, "fed (kg)", (120, 120, 120))
    add("/scalars/mass_kg/on_unit", m_unit, "on the unit (kg)", (230, 140, 40))
    add("/scalars/mass_kg/airborne", m_air, "in the air (kg)", (60, 140, 230))
    add("/scalars/mass_kg/landed", landed, "landed (kg)", (110, 80, 50))
    add("/scalars/mass_kg/unaccounted", fed - m_unit - m_air - landed,
        "fed − on unit − in air − landed (kg; lost parcels)", (220, 40, 40))
    add("/scalars/exit_speed_mean_mps", mean_speed, "mean exit speed so far (m/s)", (40, 160, 90))
    sides = scene_sides(result.config.run.scene)
    if len(frames) >= 2:
        ang = np.array([f.disc_angle_rad for f in frames], float).reshape(len(frames), -1)
        dt = np.diff(t)
        for k, s in enumerate(sides[:ang.shape[1]]):
            with np.errstate(invalid="ignore", divide="ignore"):
                rpm = s * np.diff(ang[:, k]) / dt * 60 / (2 * math.pi)
            rpm = np.concatenate([[np.nan], np.where(dt > 1e-9, rpm, np.nan)])
            add(f"/scalars/disc_speed_rpm/{side_name(s)}", rpm, f"{side_name(s)} speed (rpm, between frames)")
    steps = result.stats.get("mujoco_steps") if result.stats else None
    wall = result.timings_s.get("mujoco_s") if result.timings_s else None
    if steps and wall is not None and len(t):
        add("/scalars/wall_per_step_us", np.full(len(t), 1e6 * wall / steps),
            "wall time per MuJoCo step (µs, run mean)", (150, 80, 200))
    return paths


# ----------------------------------------------------------------------------- image


def _ray_to_border(p, d, shape) -> float:
    """Distance along unit ``d`` from ``p`` to the image border (0 if outside)."""
    h, w = shape[:2]
    ts = []
    for k, lim in ((0, w), (1, h)):
        if abs(d[k]) > 1e-12:
            ts += [(0 - p[k]) / d[k], (lim - p[k]) / d[k]]
    fwd = [x for x in ts if x > 0]
    return min(fwd) if fwd else 0.0


def _as_pair(spec):
    if isinstance(spec, dict):
        for a, b in (("p0", "p1"), ("start", "end")):
            if a in spec and b in spec:
                return np.array([spec[a], spec[b]], float).reshape(2, 2)
        if "endpoints" in spec:
            return np.asarray(spec["endpoints"], float).reshape(2, 2)
        return None
    if isinstance(spec, (list, tuple)):
        arr = np.asarray(spec, float)
        return arr.reshape(2, 2) if arr.size == 4 else None
    return None


def edge_lines(fan: dict, shape) -> list[tuple[str, np.ndarray]]:
    """(label, (2, 2) pixel endpoints) of each fitted edge line in a fan-image dict.

    Reads the image measurement's ``to_dict()`` (``inner_line``/``outer_line``
    as point + unit direction up the stream, drawn from ``apex_px`` for
    ``fan_length_px`` or to the image border; or as endpoint pairs
    ``p0``/``p1``, ``start``/``end``, ``endpoints`` or a plain pair of
    points), in the dict itself and in its ``px``/``nx`` parts.
    """
    out = []

    def walk(d, prefix):
        if not isinstance(d, dict):
            return
        apex = d.get("apex_px")
        apex = np.asarray(apex, float) if apex is not None else None
        length = d.get("fan_length_px")
        for key, spec in d.items():
            if key in ("px", "nx"):
                walk(spec, f"{prefix}{key} ")
                continue
            if not key.endswith("_line") or spec is None:
                continue
            edge = key[:-len("_line")]
            pair = _as_pair(spec)
            if pair is None and isinstance(spec, dict) and "point" in spec and "direction" in spec:
                p, dvec = np.asarray(spec["point"], float), np.asarray(spec["direction"], float)
                dvec = dvec / max(float(np.linalg.norm(dvec)), 1e-12)
                start = apex if apex is not None and apex.shape == (2,) else p - dvec * _ray_to_border(p, -dvec, shape)
                reach = float(length) if isinstance(length, (int, float)) and length > 0 else _ray_to_border(start, dvec, shape)
                pair = np.array([start, start + dvec * reach])
            if pair is not None and np.all(np.isfinite(pair)):
                angle = d.get(f"{edge}_edge_deg")
                label = f"{prefix}{edge} edge"
                if isinstance(angle, (int, float)) and math.isfinite(angle):
                    label += f" {angle:+.1f}°"
                out.append((label, pair))

    walk(fan, "")
    return out


def particle_edge_lines(fan: dict) -> list[tuple[str, np.ndarray]]:
    """The same edges from the projected particles (``fan["particle_projected"]``), as segments.

    The image angle from image-up is ``-angle`` for the px disc and ``+angle``
    for nx (as the render overlay draws them); the segment runs from the
    apex to the outer end of the measured radial range.
    """
    pp = fan.get("particle_projected") if isinstance(fan, dict) else None
    if not isinstance(pp, dict):
        return []
    parts = [(pp, fan.get("disc", "px"), "")] if "apex_px" in pp else \
        [(pp[k], k, f"{k} ") for k in ("px", "nx") if isinstance(pp.get(k), dict)]
    out = []
    for d, disc, prefix in parts:
        if "error" in d or d.get("apex_px") is None:
            continue
        a = np.asarray(d["apex_px"], float)
        reach = float((d.get("radial_range_px") or [0, 0])[1])
        for edge in ("inner", "outer"):
            angle = d.get(f"{edge}_edge_deg")
            if not isinstance(angle, (int, float)) or not math.isfinite(angle) or reach <= 0:
                continue
            theta = math.radians(-angle if disc == "px" else angle)
            direction = np.array([math.sin(theta), -math.cos(theta)])
            out.append((f"{prefix}{edge} edge (particles) {angle:+.1f}°", np.array([a, a + reach * direction])))
    return out


def _log_image(rec, rr, image, fan_image, t_snap: float) -> None:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    rec.set_time(TIMELINE, duration=t_snap)
    try:
        import cv2
        ok, png = cv2.imencode(".png", img[..., ::-1] if img.ndim == 3 and img.shape[2] == 3 else img)
    except ImportError:  # pragma: no cover - opencv is a dependency
        ok = False
    if ok:  # PNG: a tenth of the raw size for a render of dots on a plain background
        rec.log(IMAGE, rr.EncodedImage(contents=png.tobytes(), media_type="image/png"))
    else:  # pragma: no cover
        rec.log(IMAGE, rr.Image(img))
    if isinstance(fan_image, dict):
        lines = edge_lines(fan_image, img.shape)
        if lines:
            rec.log(f"{IMAGE}/edges", rr.LineStrips2D(
                [seg for _, seg in lines], labels=[lab for lab, _ in lines],
                colors=[(255, 60, 60) if "inner" in lab else (60, 220, 255) for lab, _ in lines],
                radii=rr.Radius.ui_points(2.0), draw_order=10.0))
        plines = particle_edge_lines(fan_image)
        if plines:
            rec.log(f"{IMAGE}/particle_edges", rr.LineStrips2D(
                [seg for _, seg in plines], labels=[lab for lab, _ in plines], colors=(200, 200, 200),
                radii=rr.Radius.ui_points(1.0), draw_order=9.0))
        apexes = [np.asarray(d["apex_px"], float) for d in (fan_image, fan_image.get("px"), fan_image.get("nx"))
                  if isinstance(d, dict) and d.get("apex_px") is not None]
        if apexes:
            rec.log(f"{IMAGE}/apex", rr.Points2D(np.array(apexes).reshape(-1, 2), radii=rr.Radius.ui_points(4.0),
                                                 colors=(255, 255, 0), draw_order=11.0))
        errors = fit_errors(fan_image)
        for what, why in errors:
            rec.log(STATUS, rr.TextLog(f"snapshot: {what} not measured: {why}", level="WARN"))
        if errors and not lines:  # say in the panel itself why it shows no edge
            rec.log(f"{IMAGE}/why_no_edges", rr.Points2D(
                [[12.0, 24.0 + 22.0 * i] for i in range(len(errors))],
                labels=[f"no {what}: {why}" for what, why in errors], colors=(255, 200, 0),
                radii=rr.Radius.ui_points(3.0), show_labels=True, draw_order=12.0))
    rec.reset_time()


def fit_errors(fan_image) -> list[tuple[str, str]]:
    """(what, why) of every part of an image measurement that failed: the whole, a disc's
    (``px``/``nx``), the projected particles' or the study's edge-line fit (``edge_fit``)."""
    names = {"": "image fan angles", "px": "px disc's image angles", "nx": "nx disc's image angles",
             "particle_projected": "projected-particle angles", "edge_fit": "edge-line fit"}
    out = []

    def walk(d, where):
        if not isinstance(d, dict):
            return
        if d.get("error"):
            out.append((names.get(where, where), str(d["error"])))
        for key, value in d.items():
            if key in ("px", "nx", "particle_projected", "edge_fit"):
                walk(value, key if not where else f"{where}.{key}")

    walk(fan_image, "")
    return out


# ----------------------------------------------------------------------------- status and layout


def _describe(result) -> str:
    c = result.config
    n = int(np.count_nonzero(np.isfinite(result.events.feed_time_s)))
    names = ("yellow", "green", "blue", "purple", "red")
    legend = ", ".join(f"{d:g} mm {names[k % len(names)]}" for k, d in enumerate(c.material.size_classes_mm))
    return (f"spreader-mj run: scene {c.run.scene}, τ = {c.geometry.tau_deg:g}°, {c.operation.speed_rpm:g} rpm, "
            f"{c.run.duration_s:g} s simulated, seed {c.run.seed}, dt = {c.solver.timestep_s:g} s; "
            f"{n} parcels fed, {len(result.frames)} frames recorded; particle colours by diameter: {legend}")


def _log_status(rec, rr, result, times) -> None:
    rec.set_time(TIMELINE, duration=0.0)
    rec.log(STATUS, rr.TextLog(_describe(result), level="INFO"))
    stop = result.stopped
    if stop:
        t = stop.get("time_s")
        t = float(t) if t is not None else (float(times[-1]) if len(times) else 0.0)
        level = "ERROR" if stop.get("reason") == "guard" else "WARN"
        what = "run stopped by a guard" if stop.get("reason") == "guard" else "run interrupted"
        rec.set_time(TIMELINE, duration=t)
        rec.log(STATUS, rr.TextLog(f"{what}: {stop.get('message', '')}", level=level))
    else:
        t = float(result.config.run.duration_s)
        rec.set_time(TIMELINE, duration=t)
        counts = result.events.state_counts()
        rec.log(STATUS, rr.TextLog(f"run complete at t = {t:g} s: " +
                                   ", ".join(f"{k} {v}" for k, v in counts.items()), level="INFO"))
    rec.reset_time()


def default_blueprint(result, *, has_image: bool, image_note: str = ""):
    """3-D view beside the time series; snapshot and status log below them.

    ``image_note`` is added to the snapshot panel's name (why it shows no
    edge). The time panel is paused, so that every viewer opens the recording
    at its first frame rather than following it to the last.
    """
    import rerun.blueprint as rrb

    discs = [side_name(s) for s in scene_sides(result.config.run.scene)]
    series = rrb.Tabs(
        rrb.TimeSeriesView(origin="/scalars/particles", name="Parcels on the unit / in the air"),
        rrb.TimeSeriesView(origin="/scalars/mass_kg", name="Mass balance (kg)"),
        rrb.TimeSeriesView(origin="/scalars", contents=["/scalars/exit_speed_mean_mps"], name="Mean exit speed"),
        rrb.TimeSeriesView(origin="/scalars/disc_speed_rpm", name="Disc speed (rpm)"),
        rrb.TimeSeriesView(origin="/scalars", contents=["/scalars/wall_per_step_us"], name="Step time"),
        name="Time series")
    bottom = [rrb.TextLogView(origin=STATUS, name="Status")]
    if has_image:
        bottom.insert(0, rrb.Spatial2DView(origin=IMAGE, name=f"Snapshot and fitted edges{image_note}"))
    right = rrb.Vertical(series, rrb.Horizontal(*bottom) if len(bottom) > 1 else bottom[0], row_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(
            origin="/world", name=f"Spreader ({', '.join(discs)})",
            # from behind and beside the machine (x rear, y throw side): the unit and the stream
            eye_controls=rrb.EyeControls3D(position=[4.0, -3.0, 2.0], look_target=[0.0, 2.5, -0.5],
                                           eye_up=[0.0, 0.0, 1.0])),
            right, column_shares=[3, 2]),
        # Paused: a viewer then puts the cursor at the timeline's start; its default for a
        # file streamed to the web viewer is to follow the data, i.e. to sit at the last frame.
        rrb.TimePanel(timeline=TIMELINE, state="expanded", play_state="paused"),
        collapse_panels=False)


# ----------------------------------------------------------------------------- entry point


def frame_times_s(result) -> np.ndarray:
    return np.array([round(float(f.time_s), 9) for f in result.frames], float)


def write_recording(result, path, *, image=None, fan_image=None, tagged: int = 5) -> Path:
    """Write the Rerun recording of ``result`` to ``path`` (``.rrd``); returns the path.

    Reads ``result`` only. The stream is saved headless to a temporary file
    beside ``path``, disconnected in every case, and renamed into place once
    complete; on an error the temporary file is removed and nothing appears
    at ``path``.

    Args:
      result: a :class:`~spreader_mj.sim.simulation.SimulationResult`, complete or
        stopped (``result.stopped``: the stop is logged on ``/status``).
      image: the rendered snapshot (H, W, 3) uint8, or None.
      fan_image: the edge-angle measurement of that image (a dict as written
        to summary.json; lines as point + direction or endpoints), or None.
      tagged: how many parcels get their tracks drawn.
    """
    import rerun as rr

    run_id = uuid.uuid4()
    rec = rr.RecordingStream("spreader-mj", recording_id=str(run_id))
    with atomic_path(path) as tmp:
        try:
            c = result.config
            rec.set_log_time_enabled(False)  # one clock: the simulated time
            rec.set_log_tick_enabled(False)
            no_edges = image is not None and fit_errors(fan_image) and not edge_lines(fan_image, np.shape(image))
            rec.save(tmp, default_blueprint=default_blueprint(
                result, has_image=image is not None, image_note=" (none fitted: see Status)" if no_edges else ""))
            rec.send_recording_name(f"{c.run.scene} τ={c.geometry.tau_deg:g}° {c.operation.speed_rpm:g} rpm "
                                    f"seed {c.run.seed}" + (" (stopped)" if result.stopped else ""))
            times = frame_times_s(result)
            e = result.events
            cls = size_class_of(result)
            n_classes = len(c.material.size_classes_mm)
            colors = _class_colors(n_classes)

            rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            land = e.land_pos_m[np.isfinite(e.land_time_s)]
            reach = float(np.max(np.abs(land[:, :2]))) if len(land) else 0.0
            # the ground also holds the deposit carried rearward by the travel
            half = max(10.0, 1.15 * (reach + c.operation.travel_speed_mps * c.run.duration_s))
            _log_geometry(rec, rr, result.model, plane_half_m=(half, half))
            _log_bodies(rec, rr, result, times)

            # No AnnotationContext for the classes: building one imports pyarrow.compute
            # (~0.1 s, a fifth of the recording's cost); colours are explicit, the
            # legend is in the first /status entry.
            if len(times):
                _log_particles(rec, rr, result, times, cls, colors)
                _log_tracks(rec, rr, result, times, choose_tagged(result, tagged), colors, cls)
                _log_landings(rec, rr, result, times, cls, colors)
                _log_scalars(rec, rr, result, times)
            if image is not None:
                _log_image(rec, rr, image, fan_image, float(result.snapshot_time_s))
            _log_status(rec, rr, result, times)
            try:
                from spreader_mj.config.params import to_toml
                rec.log("/config", rr.TextDocument(to_toml(c), media_type="text/plain"), static=True)
            except Exception:  # pragma: no cover - the config is informative only
                pass
            rec.flush()
        finally:
            rec.disconnect()  # closes the file before it is renamed (or removed, on an error)
    return Path(path)
