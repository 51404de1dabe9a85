"""Headless renders of the study's view, and the scattering angles measured on them.

The study photographed the stream in the air 1 s after spreading started,
from the throw side looking along -y (SPEC §4.3): image vertical = world z,
image right = world -x. :func:`render_snapshot` draws that view of a run's
snapshot with ``mujoco.Renderer``; :func:`render_run` also measures the
image with :mod:`spreader_mj.image_analysis` and, through the same camera,
the projected particles, so the two are compared in one projection.

What is drawn, and why (the measurement must see the stream and nothing else):

* only parcels **airborne at the snapshot** (left the unit at or before the
  snapshot time): those MuJoCo still holds are drawn by MuJoCo from the
  snapshot's qpos; those the flight model carries (their bodies parked at
  z = 50 m) are added to the scene as visual spheres at their snapshot
  positions. Parked pool bodies and parcels still on the unit are hidden
  (geom group off), so neither a parking slot nor the material on the
  blades (which the study's ejection chamber hides) becomes "stream";
* every particle is flat white (ambient-only headlight, other lights off) on
  a black background: the image pipeline thresholds brightness, and shading
  or a lit disc, ground or horizon would put foreground pixels that are not
  stream next to the outlet, where the edges are fitted. The discs and the
  ground are hidden in the measured image (``show_machine=True`` draws them,
  dim, for a picture that is not measured);
* particles keep their true diameter but are drawn at least
  ``camera.min_dot_px`` pixels across: at 4 m a 1.25 mm sphere covers 0.2 px
  and, without multisampling, would fall between pixel centres and vanish.

GL backend: ``MUJOCO_GL`` if the user set it; else EGL (the GPU if there is
one, Mesa's software EGL otherwise), else OSMesa; :class:`RenderingUnavailable`
names the missing system library when neither loads. ``import mujoco``
already picks a GL context class from ``MUJOCO_GL`` (GLFW when unset, which
fails headless), so :func:`select_backend` installs the chosen backend's
context class for ``mujoco.Renderer`` before the first render.
"""

from __future__ import annotations

import copy
import ctypes
import math
import os
import threading
from pathlib import Path

import cv2
import mujoco
import numpy as np

from . import image_analysis as ia
from . import metrics
from .model import PARK_HEIGHT_M, scene_sides
from .params import Config

__all__ = ["RenderingUnavailable", "select_backend", "choose_backend", "camera_matrix", "project_points",
           "visible", "render_snapshot", "render_points", "render_run", "particle_projected_angles",
           "NEAR_M", "FAR_M"]

NEAR_M = 0.05
"""Near clipping distance of the render camera (points closer are not drawn)."""
FAR_M = 1000.0
"""Far clipping distance of the render camera."""

SPHERE_SLICES, SPHERE_STACKS = 6, 4
"""Sphere tessellation of the render (capped; the model's may be finer)."""

_HIDDEN_GROUP = 5
_MACHINE_GROUP = 1
_STREAM_GROUP = 0
_MACHINE_RGBA = (0.22, 0.22, 0.25, 1.0)
_BLADE_RGBA = (0.3, 0.14, 0.06, 1.0)
_GROUND_RGBA = (0.07, 0.06, 0.05, 1.0)

# backend -> (shared-library names tried, library as named to users, Debian package)
_BACKENDS = {
    "egl": (("libEGL.so.1", "libEGL.so"), "libEGL", "libegl1"),
    "osmesa": (("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"), "libOSMesa", "libosmesa6"),
}
_DISABLED = ("disable", "disabled", "off", "false", "0")


class RenderingUnavailable(RuntimeError):
    """No OpenGL backend can render headless here; the message says which library is missing."""


# ----------------------------------------------------------------------------
# GL backend
# ----------------------------------------------------------------------------


def _library_loads(names) -> bool:
    """Whether one of the shared libraries ``names`` can be loaded."""
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def _missing(backend: str) -> str:
    _, lib, pkg = _BACKENDS[backend]
    return f"{lib} (Debian/Ubuntu package {pkg})"


def choose_backend(requested: str | None = None) -> str:
    """The GL backend to render with: ``requested`` (a user's ``MUJOCO_GL``), else EGL, else OSMesa.

    A requested ``egl`` or ``osmesa`` whose library does not load, a disabled
    backend, or (nothing requested) neither library loading raises
    :class:`RenderingUnavailable` naming the library and its package.
    Other requested values (``glfw``, ``glx``) are taken as they are.
    """
    req = (requested or "").strip().lower()
    if req in _DISABLED:
        raise RenderingUnavailable(f"rendering is disabled: MUJOCO_GL={requested!r}")
    if req:
        if req in _BACKENDS and not _library_loads(_BACKENDS[req][0]):
            raise RenderingUnavailable(
                f"MUJOCO_GL={req} was requested but {_missing(req)} cannot be loaded; install it, "
                f"or unset MUJOCO_GL to let spreader-mj pick EGL or OSMesa")
        return req
    for backend in ("egl", "osmesa"):
        if _library_loads(_BACKENDS[backend][0]):
            return backend
    raise RenderingUnavailable(
        "headless rendering needs EGL or OSMesa and neither loads: install "
        f"{_missing('egl')} (GPU or Mesa's software EGL) or {_missing('osmesa')}")


_selected: str | None = None


def select_backend() -> str:
    """Choose the backend (:func:`choose_backend` of ``MUJOCO_GL``) and install it for ``mujoco.Renderer``.

    Sets ``MUJOCO_GL`` when the user did not, so child processes agree. Cached
    after the first success.
    """
    global _selected
    if _selected is not None:
        return _selected
    backend = choose_backend(os.environ.get("MUJOCO_GL"))
    os.environ.setdefault("MUJOCO_GL", backend)
    from mujoco.rendering.classic import gl_context
    current = getattr(gl_context, "_MUJOCO_GL", None)
    cls = getattr(gl_context, "GLContext", None)
    if current != backend or cls is None or cls.__name__.startswith("_Missing"):
        try:
            if backend == "egl":
                from mujoco.egl import GLContext as cls
            elif backend == "osmesa":
                from mujoco.osmesa import GLContext as cls
            else:
                from mujoco.glfw import GLContext as cls
        except (ImportError, OSError, AttributeError) as exc:
            lib = _missing(backend) if backend in _BACKENDS else f"the {backend} OpenGL backend"
            raise RenderingUnavailable(f"cannot load {lib} for MUJOCO_GL={backend}: {exc}") from exc
        gl_context.GLContext = cls
    _selected = backend
    return backend


_local = threading.local()  # GL contexts belong to a thread: one cached renderer per thread


def _renderer(model: mujoco.MjModel, render_model: mujoco.MjModel, width: int, height: int,
              max_geom: int) -> mujoco.Renderer:
    """A Renderer for ``model``, kept for the last model and size (context creation is the dear part).

    It is built from ``render_model`` (a :func:`_prepare_model` copy): the GL
    context takes its sphere tessellation and multisampling from the model
    it is made with.
    """
    cache = _local.__dict__.setdefault("cache", {})
    key = (id(model), width, height)
    r = cache.get("renderer")
    if r is not None and cache.get("key") == key and r.scene.maxgeom >= max_geom:
        return r
    backend = select_backend()
    if r is not None:
        r.close()
        cache.clear()
    try:
        r = mujoco.Renderer(render_model, height=height, width=width, max_geom=max_geom)
    except ValueError:
        raise
    except Exception as exc:  # context creation: EGL without a device, OSMesa without its library, ...
        hint = (f"; set MUJOCO_GL=osmesa to try OSMesa ({_missing('osmesa')})" if backend == "egl" else "")
        raise RenderingUnavailable(f"cannot create an OpenGL context with MUJOCO_GL={backend}: {exc}{hint}") from exc
    cache.update(renderer=r, key=key, model=model)  # keep the model alive with its id
    return r


# ----------------------------------------------------------------------------
# camera and projection
# ----------------------------------------------------------------------------


def _view_height_m(config: Config) -> float:
    c = config.camera
    return 2.0 * c.distance_m * math.tan(math.radians(c.fovy_deg) / 2)


def camera_matrix(config: Config) -> tuple[np.ndarray, np.ndarray, float]:
    """(cam_pos (3,), cam_xmat (3,3), fovy) of the study's camera.

    The camera stands at (``camera.lateral_m``, ``camera.distance_m``,
    ``camera.height_m``) — on the throw side, ``distance_m`` along +y from the
    discs — and looks along -y with no pitch, so image vertical = world z
    and image right = world -x. ``cam_xmat`` has MuJoCo's camera axes as
    columns (right, up, backward). ``fovy`` is in degrees for a perspective
    camera; for an orthographic one it is the view's height in metres,
    2·distance·tan(fovy_deg/2) (MuJoCo's convention for orthographic fovy),
    so both framings cover the same height at the discs' plane.
    """
    c = config.camera
    pos = np.array([c.lateral_m, c.distance_m, c.height_m], float)
    right, up, forward = np.array([-1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0])
    xmat = np.column_stack([right, up, -forward])
    fovy = _view_height_m(config) if c.orthographic else float(c.fovy_deg)
    return pos, xmat, fovy


def _mjv_camera(config: Config) -> mujoco.MjvCamera:
    c = config.camera
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (c.lateral_m, 0.0, c.height_m)
    cam.distance = c.distance_m
    cam.azimuth = -90.0  # forward = (cos az, sin az, 0) = -y
    cam.elevation = 0.0
    cam.orthographic = int(bool(c.orthographic))
    return cam


def _camera_coords(config: Config, points_world) -> np.ndarray:
    p = np.asarray(points_world, float).reshape(-1, 3)
    pos, xmat, _ = camera_matrix(config)
    return (p - pos) @ xmat


def _pixels_per_metre(config: Config, depth: np.ndarray) -> np.ndarray:
    """Image scale (px per metre across the view) at each camera depth."""
    c = config.camera
    if c.orthographic:
        return np.full_like(depth, c.height_px / _view_height_m(config))
    f = 0.5 * c.height_px / math.tan(math.radians(c.fovy_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return f / depth


def project_points(config: Config, points_world) -> np.ndarray:
    """(M, 2) pixel coordinates (u = column, v = row, pixel centres at integers) of world points.

    Perspective: ``f = 0.5*H/tan(fovy/2)``, ``Xc = (X - cam_pos) @ cam_xmat``,
    ``u = W/2 + f*Xc[:,0]/-Xc[:,2] - 0.5``, ``v = H/2 - f*Xc[:,1]/-Xc[:,2] - 0.5``;
    orthographic: the same with ``f/-Xc[:,2]`` replaced by H / view height.
    Points nearer than :data:`NEAR_M` or beyond :data:`FAR_M` (behind the
    camera included), which the render clips, get NaN; points outside the
    frame keep their coordinates (see :func:`visible`).
    """
    c = config.camera
    xc = _camera_coords(config, points_world)
    depth = -xc[:, 2]
    s = _pixels_per_metre(config, depth)
    u = c.width_px / 2 + s * xc[:, 0] - 0.5
    v = c.height_px / 2 - s * xc[:, 1] - 0.5
    uv = np.column_stack([u, v])
    uv[~((depth > NEAR_M) & (depth < FAR_M))] = np.nan
    return uv


def visible(config: Config, points_world) -> np.ndarray:
    """(M,) bool: the point projects inside the frame and lies between the clipping planes."""
    c = config.camera
    uv = project_points(config, points_world)
    with np.errstate(invalid="ignore"):
        return ((uv[:, 0] >= -0.5) & (uv[:, 0] < c.width_px - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < c.height_px - 0.5))


def _drawn_radius(config: Config, points_world, radius_m) -> np.ndarray:
    """True radius, or the radius that spans ``camera.min_dot_px`` pixels, whichever is larger."""
    xc = _camera_coords(config, points_world)
    s = _pixels_per_metre(config, np.maximum(-xc[:, 2], NEAR_M))
    r = np.asarray(radius_m, float).reshape(-1)
    return np.maximum(r, 0.5 * config.camera.min_dot_px / s)


# ----------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------


def _prepare_model(model: mujoco.MjModel, config: Config, *, show_machine: bool) -> mujoco.MjModel:
    """A render copy of ``model``: flat ambient light, clipping planes, free-camera fovy, all geoms hidden.

    Callers put the geoms they want drawn back into the stream group.
    """
    m = copy.copy(model)
    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), config.camera.width_px)
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), config.camera.height_px)
    m.vis.global_.fovy = camera_matrix(config)[2]
    m.vis.global_.orthographic = int(bool(config.camera.orthographic))
    m.vis.map.znear = NEAR_M / m.stat.extent
    m.vis.map.zfar = FAR_M / m.stat.extent
    m.vis.quality.offsamples = 0
    m.vis.quality.shadowsize = 0
    # Particles span a few pixels: a 6 x 4 sphere is round enough there and
    # renders ~3x faster than 12 x 8 under Mesa's llvmpipe (tools/bench_rendering.py).
    m.vis.quality.numslices = min(int(m.vis.quality.numslices), SPHERE_SLICES)
    m.vis.quality.numstacks = min(int(m.vis.quality.numstacks), SPHERE_STACKS)
    # Flat colour: the headlight's ambient term only, every other light off.
    m.vis.headlight.active = 1
    m.vis.headlight.ambient[:] = 1.0
    m.vis.headlight.diffuse[:] = 0.0
    m.vis.headlight.specular[:] = 0.0
    m.light_active[:] = 0
    m.geom_group[:] = _HIDDEN_GROUP
    if show_machine:
        # Dim, flat and distinct: ground, steel, blades.
        for i in range(m.ngeom):
            name = model.geom(i).name
            if not name.startswith("particle_"):
                m.geom_group[i] = _MACHINE_GROUP
                m.geom_rgba[i] = (_GROUND_RGBA if name == "ground"
                                  else _BLADE_RGBA if "_blade" in name else _MACHINE_RGBA)
    m.site_group[:] = _HIDDEN_GROUP
    return m


def _option(show_machine: bool) -> mujoco.MjvOption:
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[_STREAM_GROUP] = 1
    if show_machine:
        opt.geomgroup[_MACHINE_GROUP] = 1
    opt.sitegroup[:] = 0
    return opt


def _set_flags(scene: mujoco.MjvScene) -> None:
    for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE"):
        scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0


def _add_spheres(scene: mujoco.MjvScene, pos: np.ndarray, radius: np.ndarray, rgba=(1.0, 1.0, 1.0, 1.0)) -> None:
    """Append visual spheres to an updated scene."""
    n = len(pos)
    if scene.ngeom + n > scene.maxgeom:
        raise RuntimeError(f"scene holds {scene.maxgeom} geoms, {scene.ngeom + n} needed")
    eye = np.eye(3).reshape(-1)
    rgba = np.asarray(rgba, np.float32)
    for p, r in zip(pos, radius):
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([r, r, r]), p, eye, rgba)
        g.category = mujoco.mjtCatBit.mjCAT_DYNAMIC
        scene.ngeom += 1


def _render(config: Config, model: mujoco.MjModel, render_model: mujoco.MjModel, data: mujoco.MjData,
            extra_pos: np.ndarray, extra_radius: np.ndarray, *, show_machine: bool) -> np.ndarray:
    c = config.camera
    renderer = _renderer(model, render_model, c.width_px, c.height_px,
                         max_geom=model.ngeom + len(extra_pos) + 64)
    scene = renderer.scene
    mujoco.mjv_updateScene(render_model, data, _option(show_machine), None, _mjv_camera(config),
                           mujoco.mjtCatBit.mjCAT_ALL, scene)
    _set_flags(scene)
    _add_spheres(scene, extra_pos, extra_radius)
    return renderer.render().copy()


def render_points(config: Config, model: mujoco.MjModel, points_world, diameters_m, *,
                  data: mujoco.MjData | None = None, show_machine: bool = False) -> np.ndarray:
    """Render white spheres at ``points_world`` (and, with ``show_machine``, the model's geoms) through the study camera.

    ``data`` (default: a fresh ``MjData`` after ``mj_forward``) poses the
    model. Returns (H, W, 3) uint8 RGB.
    """
    p = np.asarray(points_world, float).reshape(-1, 3)
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    rm = _prepare_model(model, config, show_machine=show_machine)
    r = _drawn_radius(config, p, np.asarray(diameters_m, float).reshape(-1) / 2) if len(p) else np.zeros(0)
    return _render(config, model, rm, data, p, r, show_machine=show_machine)


def airborne_at_snapshot(result) -> np.ndarray:
    """(N,) bool: parcels in the air at the snapshot (left the unit by then, position known)."""
    ev = result.events
    pos = result.snapshot_pos_m
    if pos is None:
        return np.zeros(len(ev), bool)
    with np.errstate(invalid="ignore"):
        left = ev.exit_time_s <= result.snapshot_time_s + 1e-9
    return left & np.all(np.isfinite(pos), axis=1)


def _pool_geoms(model: mujoco.MjModel) -> np.ndarray:
    ids = []
    i = 0
    while True:
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"particle_{i}")
        if gid < 0:
            return np.asarray(ids, int)
        ids.append(gid)
        i += 1


def snapshot_particles(result) -> dict:
    """Who is drawn at the snapshot, and by whom.

    Returns ``{"airborne": rows, "held": bool per airborne row, "geom": pool
    geom id per airborne row (-1 when carried by the flight model),
    "on_unit_geoms": pool geoms MuJoCo holds that are not airborne}``.
    A pool body that is not parked and sits exactly at an airborne parcel's
    snapshot position is that parcel (the snapshot positions of MuJoCo-held
    parcels are read from the same qpos); the other unparked bodies hold
    parcels still on the unit.
    """
    model = result.model
    air = np.flatnonzero(airborne_at_snapshot(result))
    air_pos = result.snapshot_pos_m[air]
    data = mujoco.MjData(model)
    data.qpos[:] = result.snapshot_qpos
    mujoco.mj_kinematics(model, data)
    geoms = _pool_geoms(model)
    gpos = data.geom_xpos[geoms]
    active = geoms[gpos[:, 2] < PARK_HEIGHT_M - 1.0]
    geom_of = np.full(len(air), -1, int)
    on_unit = active
    if len(air) and len(active):
        from scipy.spatial import cKDTree
        dist, idx = cKDTree(air_pos).query(data.geom_xpos[active], distance_upper_bound=1e-6)
        hit = np.isfinite(dist)
        geom_of[idx[hit]] = active[hit]
        on_unit = active[~hit]
    return {"airborne": air, "held": geom_of >= 0, "geom": geom_of, "on_unit_geoms": on_unit}


def render_snapshot(result, *, show_machine: bool = False) -> np.ndarray:
    """The study's view of a run at its snapshot: (H, W, 3) uint8 RGB.

    Needs ``result.snapshot_qpos`` (``simulate(..., keep_snapshot_qpos=True)``).
    Draws the parcels airborne at the snapshot (see the module docstring):
    MuJoCo draws those it still holds, from the snapshot's qpos after
    ``mj_forward`` in a fresh ``MjData``; the flight model's are added as
    visual spheres. ``show_machine`` adds the discs, blades and ground, dim
    — not for measurement.
    """
    if result.snapshot_qpos is None or result.snapshot_pos_m is None:
        raise ValueError("the result has no snapshot (the run ended before it, or keep_snapshot_qpos was off)")
    config, model, ev = result.config, result.model, result.events
    data = mujoco.MjData(model)
    data.qpos[:] = result.snapshot_qpos
    mujoco.mj_forward(model, data)
    rm = _prepare_model(model, config, show_machine=show_machine)
    who = snapshot_particles(result)
    air, held = who["airborne"], who["held"]
    g_show = who["geom"][held]
    if len(g_show):
        rm.geom_group[g_show] = _STREAM_GROUP
        rm.geom_rgba[g_show] = (1.0, 1.0, 1.0, 1.0)
        rm.geom_size[g_show, 0] = _drawn_radius(config, data.geom_xpos[g_show], model.geom_size[g_show, 0])
    fly = air[~held]
    fpos = result.snapshot_pos_m[fly]
    frad = _drawn_radius(config, fpos, ev.diameter_m[fly] / 2) if len(fly) else np.zeros(0)
    return _render(config, model, rm, data, fpos, frad, show_machine=show_machine)


# ----------------------------------------------------------------------------
# measurement
# ----------------------------------------------------------------------------

RADIAL_RANGE = (0.12, 0.75)
"""Part of the fan (fractions of its length from the apex) whose edges are measured, image and particles alike."""
EDGE_QUANTILE = 0.01
"""Edge quantile of the image pipeline and of the particle-based edges."""

_DISC = {1: "px", -1: "nx"}


def particle_projected_angles(config: Config, points_world, apex_world, *, side: int,
                              radial_range=RADIAL_RANGE, edge_quantile: float = EDGE_QUANTILE,
                              min_rise_m: float = metrics.DEFAULT_MIN_RISE_M) -> dict:
    """Edge angles of one disc's airborne particles projected through the render camera.

    The particles the camera sees (in the frame, between the clipping planes)
    are projected. The fan length L is the 95th percentile of their pixel
    distance from the projected apex (the image pipeline's definition, on
    its foreground pixels); of those at least ``min_rise_m`` above the apex
    in the world (:func:`spreader_mj.metrics.fan_angles`' cut) and above it in
    the image, the ones
    between ``radial_range[0]*L`` and ``radial_range[1]*L`` from the apex
    count — the part of the fan the image pipeline fits. The edges are the
    ``edge_quantile`` / ``1 - edge_quantile`` quantiles of their angles about
    the apex (:func:`spreader_mj.image_analysis.edge_angles_from_points`).

    These are angles *about the apex*; the image pipeline fits *edge lines*.
    The two agree for a fan from a point; for a stream from a wide outlet,
    or one with a few stray parcels, they measure different things.

    Raises ValueError with fewer than ``metrics.MIN_FAN_PARTICLES``.
    """
    p = np.asarray(points_world, float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    apex = np.asarray(apex_world, float).reshape(3)
    apex_uv = project_points(config, apex.reshape(1, 3))[0]
    if not np.all(np.isfinite(apex_uv)):
        raise ValueError("the apex is behind the camera")
    seen = visible(config, p)
    uv = project_points(config, p[seen])
    r = np.hypot(*(uv - apex_uv).T)
    if len(r) < metrics.MIN_FAN_PARTICLES:
        raise ValueError(f"only {len(r)} particles in view")
    length = float(np.percentile(r, 95))
    lo, hi = radial_range[0] * length, radial_range[1] * length
    # Above the apex in the world and in the image (under perspective a
    # parcel near the camera can rise in the world yet project below the apex).
    sel = (r >= lo) & (r <= hi) & (p[seen, 2] - apex[2] >= min_rise_m) & (uv[:, 1] < apex_uv[1])
    n = int(sel.sum())
    if n < metrics.MIN_FAN_PARTICLES:
        raise ValueError(f"only {n} particles in the measured part of the fan")
    inner, outer = ia.edge_angles_from_points(uv[sel], apex_xy=apex_uv, disc=_DISC[side],
                                              lower_q=edge_quantile, upper_q=1 - edge_quantile)
    return {"inner_edge_deg": float(inner), "outer_edge_deg": float(outer),
            "scattering_angle_deg": float(outer - inner), "particles": n, "in_view": int(seen.sum()),
            "apex_px": [float(v) for v in apex_uv], "radial_range_px": [lo, hi],
            "edge_quantile": edge_quantile, "min_rise_m": min_rise_m}


def _particle_projected(result, sides) -> dict:
    ev = result.events
    air = airborne_at_snapshot(result)
    out = {}
    for s in sides:
        rows = air & (ev.disc == s)
        try:
            apex = metrics.outlet_point(ev.exit_pos_m, ev.disc, side=s)
            out[_DISC[s]] = particle_projected_angles(result.config, result.snapshot_pos_m[rows], apex, side=s)
        except ValueError as exc:
            out[_DISC[s]] = {"error": str(exc)}
    if len(sides) == 1:
        return out[_DISC[sides[0]]]
    px, nx = out["px"], out["nx"]
    if "error" not in px and "error" not in nx:
        out.update(metrics.dual_fan_angles(px, nx))
    return out


def _draw_particle_edges(image_bgr: np.ndarray, pp: dict, disc: str) -> None:
    """Dashed grey lines of the particle-projected edges, for the overlay."""
    if "error" in pp:
        return
    a = np.array(pp["apex_px"])
    length = pp["radial_range_px"][1]
    for angle in (pp["inner_edge_deg"], pp["outer_edge_deg"]):
        theta = -angle if disc == "px" else angle  # image angle from image-up, positive to the right
        d = np.array([math.sin(math.radians(theta)), -math.cos(math.radians(theta))])
        for t in np.arange(0.0, length, 12.0):
            p0, p1 = a + t * d, a + min(t + 6.0, length) * d
            cv2.line(image_bgr, tuple(int(round(v)) for v in p0), tuple(int(round(v)) for v in p1),
                     (200, 200, 200), 1, cv2.LINE_AA)


def render_run(result, out_dir) -> tuple[dict, np.ndarray | None]:
    """Render the snapshot, write ``snapshot.png`` and ``snapshot_angles.png``, measure the angles.

    Returns ``(fan_image, image)``: ``image`` the RGB render (None when the
    run has no snapshot), ``fan_image`` the image measurement's ``to_dict()``
    (single scene: :func:`~spreader_mj.image_analysis.measure_fan` of the px
    stream with the apex fixed at the projected outlet point; dual scenes:
    :func:`~spreader_mj.image_analysis.measure_dual` with both apexes) plus
    ``"particle_projected"`` (:func:`particle_projected_angles`, the same
    angles from the projected particles, per disc for dual scenes) and
    ``"camera"`` (the projection used). If the image cannot be measured,
    ``fan_image["error"]`` says why and no image angle is reported.
    """
    out_dir = Path(out_dir)
    if result.snapshot_qpos is None or result.snapshot_pos_m is None:
        return {"error": f"no snapshot: the run ended before t = {result.snapshot_time_s:g} s"}, None
    config = result.config
    sides = scene_sides(config.run.scene)
    image = render_snapshot(result)
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(out_dir / "snapshot.png"), bgr)

    pos, xmat, fovy = camera_matrix(config)
    camera = {"pos_m": pos.tolist(), "xmat": xmat.tolist(), "fovy": fovy,
              "orthographic": bool(config.camera.orthographic),
              "width_px": config.camera.width_px, "height_px": config.camera.height_px}
    apex_uv = {}
    for s in sides:
        try:
            a = metrics.outlet_point(result.events.exit_pos_m, result.events.disc, side=s)
            uv = project_points(config, a.reshape(1, 3))[0]
            apex_uv[s] = tuple(float(v) for v in uv) if np.all(np.isfinite(uv)) else None
        except ValueError:
            apex_uv[s] = None
    pp = _particle_projected(result, sides)
    try:
        if len(sides) == 1:
            if apex_uv[sides[0]] is None:
                raise ia.ImageAnalysisError("no outlet point in view to measure the fan about")
            m = ia.measure_fan(bgr, disc=_DISC[sides[0]], apex=apex_uv[sides[0]],
                               radial_range=RADIAL_RANGE, edge_quantile=EDGE_QUANTILE)
        else:
            m = ia.measure_dual(bgr, apex_px=apex_uv.get(1), apex_nx=apex_uv.get(-1),
                                radial_range=RADIAL_RANGE, edge_quantile=EDGE_QUANTILE)
        fan_image = m.to_dict()
        overlay = ia.draw_overlay(bgr, m)
    except ia.ImageAnalysisError as exc:
        fan_image = {"error": str(exc)}
        overlay = bgr.copy()
        cv2.putText(overlay, f"not measured: {exc}"[:90], (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 255), 1, cv2.LINE_AA)
    if len(sides) == 1:
        _draw_particle_edges(overlay, pp, _DISC[sides[0]])
    else:
        for s in sides:
            _draw_particle_edges(overlay, pp[_DISC[s]], _DISC[s])
    cv2.imwrite(str(out_dir / "snapshot_angles.png"), overlay)
    fan_image["particle_projected"] = pp
    fan_image["camera"] = camera
    return fan_image, image
