"""Headless renders of the study's view, and the fan measured on them.

The study photographed the stream in the air 1 s after spreading started,
from the throw side looking along -y (SPEC §4.3): image vertical = world z,
image right = world -x. :func:`render_snapshot` draws that view of a run's
snapshot with ``mujoco.Renderer``; :func:`render_run` measures on the image
the fan that summary.json's ``fan_particles`` reports
(:func:`spreader_mj.measure.metrics.fan_angles`: the near-outlet band, the angular
density's half-peak edges) and, through the same camera, the same fan of the
projected particles, so the two are compared in one projection; the study's
own edge-line method (:mod:`spreader_mj.measure.image_analysis`) is reported too.

The default camera (``params.Camera``) is orthographic, 50 m out along +y
(beyond every parcel of a 1-2 s run, so the whole stream is in front of it),
2.6 m tall and 1280 x 960 px, with the outlet 0.3 m above the frame's bottom:
the band 0.5-2 m from the outlet fills the frame, undistorted, and the
projected angles are the world x-z angles.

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
* every parcel is drawn as a dot ``camera.min_dot_px`` (3) pixels across
  (``camera.equal_dots``): parcels carry equal mass, so the image's
  brightness follows mass density, as the particles' fan counts them; true
  sizes (``equal_dots = false``, at least ``min_dot_px``) would give the few
  25 mm parcels ~20 times the pixels of the others. A 1.25 mm sphere would
  also cover well under a pixel and vanish without multisampling.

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

from spreader_mj.measure import image_analysis as ia
from spreader_mj.measure import metrics
from spreader_mj.machine.model import scene_sides
from spreader_mj.machine.parts import PARK_HEIGHT_M
from spreader_mj.config.params import Config

__all__ = ["RenderingUnavailable", "select_backend", "choose_backend", "camera_matrix", "project_points",
           "visible", "render_snapshot", "render_points", "render_composite", "render_photo", "render_run", "fan_caption", "particle_projected_angles",
           "image_band_angles", "image_combined_fan", "foreground_pixels", "central_column", "NEAR_M", "FAR_M"]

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
    """Height of an orthographic view (``camera.view_height_m``)."""
    return float(config.camera.view_height_m)


def camera_matrix(config: Config) -> tuple[np.ndarray, np.ndarray, float]:
    """(cam_pos (3,), cam_xmat (3,3), fovy) of the study's camera.

    The camera stands at (``camera.lateral_m``, ``camera.distance_m``,
    ``camera.height_m``) — on the throw side, ``distance_m`` along +y from the
    discs — and looks along -y with no pitch, so image vertical = world z
    and image right = world -x. ``cam_xmat`` has MuJoCo's camera axes as
    columns (right, up, backward). ``fovy`` is in degrees for a perspective
    camera; for an orthographic one it is the view's height in metres,
    ``camera.view_height_m`` (MuJoCo's convention for orthographic fovy).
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
    """Drawn radius: ``camera.min_dot_px`` pixels across (``equal_dots``), else the true radius but at least that."""
    xc = _camera_coords(config, points_world)
    s = _pixels_per_metre(config, np.maximum(-xc[:, 2], NEAR_M))
    r = np.broadcast_to(np.asarray(radius_m, float).reshape(-1), s.shape)
    dot = 0.5 * config.camera.min_dot_px / s
    return dot.copy() if config.camera.equal_dots else np.maximum(r, dot)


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


COMPOSITE_PEAK_QUANTILE = 0.999
"""The composite's exposure: the sightings per pixel at this quantile of the band's lit pixels map to
full white (a few brighter pixels clip), so brightness is linear in sightings over the band."""


def composite_sightings(result, window_s) -> tuple[np.ndarray, np.ndarray]:
    """(parcel (K,), pos_m (K, 3)): every sighting of the steady window's parcels at the exposure's
    instants, the sightings summary.json's long-exposure ``fan_particles`` rests on."""
    rows = metrics.in_window(result.events.feed_time_s, window_s)
    return metrics.exposure_samples(result.exposure, rows)


def render_composite(config: Config, pos_m, *, apexes=(), project=None) -> np.ndarray:
    """The long exposure: every sighting ``pos_m`` (K, 3) drawn as a dot through the study's camera,
    summed. (H, W, 3) uint8 RGB, white on black.

    Each sighting adds one count on its pixel, spread over a disc
    ``camera.min_dot_px`` across (a 3 px dot, as the snapshot draws a
    parcel); brightness is linear in the count, scaled so that
    :data:`COMPOSITE_PEAK_QUANTILE` of the lit pixels 0.5-2 m from the
    ``apexes`` (world points; all lit pixels when none) stay below full white. A
    pixel's brightness is then the number of sightings on it, as a long
    exposure of the stream records them: an image of the same angular
    density as the particles' (the band's pixels weighted by brightness
    give the particles' fan, :func:`image_band_angles`). ``project``: world
    points (M, 3) -> pixels (M, 2) of another orthographic view of the same
    size and scale (the photo's, :func:`render_photo`); default the study's
    camera, :func:`project_points`.
    """
    c = config.camera
    project = project or (lambda q: project_points(config, q))
    acc = np.zeros(c.height_px * c.width_px)
    p = np.asarray(pos_m, float).reshape(-1, 3)
    uv = project(p)
    with np.errstate(invalid="ignore"):
        seen = ((uv[:, 0] >= -0.5) & (uv[:, 0] < c.width_px - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < c.height_px - 0.5))
    if np.any(seen):
        uv = np.rint(uv[seen]).astype(np.int64)
        acc = np.bincount(uv[:, 1] * c.width_px + uv[:, 0], minlength=acc.size).astype(float)
    acc = acc.reshape(c.height_px, c.width_px)
    d = max(1, int(round(c.min_dot_px)))
    yy, xx = np.mgrid[:d, :d] - (d - 1) / 2
    kernel = ((xx ** 2 + yy ** 2) <= (d / 2) ** 2 + 1e-9).astype(np.float32)
    dots = cv2.filter2D(acc.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
    lit = dots > 0
    if len(apexes):
        v, u = np.mgrid[:c.height_px, :c.width_px]
        near = np.zeros(lit.shape, bool)
        for a in apexes:
            auv = project(np.asarray(a, float).reshape(1, 3))[0]
            r = np.hypot(u - auv[0], v - auv[1]) / _apex_scale(config, a)
            near |= (r >= metrics.FAN_BAND_M[0]) & (r <= metrics.FAN_BAND_M[1])
        lit &= near
    peak = float(np.quantile(dots[lit], COMPOSITE_PEAK_QUANTILE)) if np.any(lit) else 1.0
    grey = np.clip(np.rint(255.0 * dots / max(peak, 1e-9)), 0, 255).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


PHOTO_BACKGROUND_RGB = (38, 42, 48)
"""The photo's background: a dull overcast grey, darker than the lit steel and the stream."""
_PHOTO_STEEL_RGBA = (0.62, 0.64, 0.68, 1.0)
_PHOTO_BLADE_RGBA = (0.85, 0.42, 0.10, 1.0)
_PHOTO_HOPPER_RGBA = (0.20, 0.36, 0.22, 1.0)


def _hopper_boxes(config: Config) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), half sizes (3,)) of the hopper's walls as ``hopper`` places them over the gap:
    drawn in the photo of every scene (single and dual runs feed the discs directly, without a
    hopper in the physics, but a spreader has one)."""
    h, t = config.hopper, config.hopper.wall_thickness_m
    z0, hx, hy, hz = h.outlet_height_m, h.width_m / 2, h.depth_m / 2, h.height_m / 2
    zc = z0 + hz
    return [(np.array([0.0, 0.0, z0 - t / 2]), np.array([hx + t, hy + t, t / 2])),  # floor
            (np.array([0.0, hy + t / 2, zc]), np.array([hx + t, t / 2, hz])),  # walls: front, back, ends
            (np.array([0.0, -hy - t / 2, zc]), np.array([hx + t, t / 2, hz])),
            (np.array([hx + t / 2, 0.0, zc]), np.array([t / 2, hy, hz])),
            (np.array([-hx - t / 2, 0.0, zc]), np.array([t / 2, hy, hz]))]


PHOTO_TURN_DEG = (6.0, -10.0)
"""The photo's view turned from the study's (azimuth, elevation, degrees): a little to the side
and from above, so the discs, blades and hopper show as solids, not edge-on."""
PHOTO_BELOW_M = 0.6
"""How much lower than the measured image the photo's frame reaches: the discs (0.25 m in
radius about the outlet's height) come into it whole."""


def photo_config(config: Config) -> Config:
    """The photo's camera: the study's, its frame reaching :data:`PHOTO_BELOW_M` lower (same scale
    and centre line), so the machine stands under the stream as a person would frame it."""
    c = config.camera
    return config.replace(camera={"height_m": c.height_m - PHOTO_BELOW_M / 2,
                                  "view_height_m": c.view_height_m + PHOTO_BELOW_M,
                                  "height_px": int(round(c.height_px * (1 + PHOTO_BELOW_M / c.view_height_m)))})


def render_photo(result, sightings_pos_m, *, apexes=()) -> np.ndarray:
    """A picture like a photograph of the machine at work: (H, W, 3) uint8 RGB, not measured.

    The discs and blades at the snapshot's pose (the spinning keyframe's
    when the run has none) and the hopper (:func:`_hopper_boxes`), shaded by
    a headlight and the model's lights on a grey background, with the
    long exposure of ``sightings_pos_m`` (K, 3) (:func:`render_composite`)
    laid over them as the stream (screen blend: the stream lightens what is
    behind it). The camera is :func:`photo_config`'s.
    """
    model = result.model
    config = photo_config(result.config)
    data = mujoco.MjData(model)
    if result.snapshot_qpos is not None:
        data.qpos[:] = result.snapshot_qpos
    else:
        mujoco.mj_resetDataKeyframe(model, data, model.key("spinning").id)
    mujoco.mj_forward(model, data)
    rm = _prepare_model(model, config, show_machine=True)
    for i in range(model.ngeom):
        name = model.geom(i).name
        if name == "ground" or name.startswith("particle_"):
            rm.geom_group[i] = _HIDDEN_GROUP
        else:
            rm.geom_rgba[i] = _PHOTO_BLADE_RGBA if "_blade" in name else _PHOTO_STEEL_RGBA
    rm.light_active[:] = 1
    rm.vis.global_.fovy = config.camera.view_height_m
    rm.vis.headlight.ambient[:] = 0.25
    rm.vis.headlight.diffuse[:] = 0.65
    rm.vis.headlight.specular[:] = 0.25
    c = config.camera
    renderer = _renderer(model, rm, c.width_px, c.height_px, max_geom=model.ngeom + 16)
    scene = renderer.scene
    cam = _mjv_camera(config)
    cam.azimuth += PHOTO_TURN_DEG[0]
    cam.elevation = PHOTO_TURN_DEG[1]
    mujoco.mjv_updateScene(rm, data, _option(True), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
    _set_flags(scene)
    eye = np.eye(3).reshape(-1)
    for centre, half in _hopper_boxes(config):
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_BOX, half, centre, eye, np.asarray(_PHOTO_HOPPER_RGBA, np.float32))
        g.category = mujoco.mjtCatBit.mjCAT_STATIC
        scene.ngeom += 1
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
    machine = renderer.render().astype(float)
    # MuJoCo clears to black: where nothing was drawn, the background.
    empty = machine.max(axis=2) == 0
    machine[empty] = PHOTO_BACKGROUND_RGB
    az, el = np.radians(cam.azimuth), np.radians(cam.elevation)
    forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    right = np.cross(forward, up)
    scale = c.height_px / c.view_height_m
    lookat = np.array(cam.lookat)

    def project(q):  # MuJoCo's orthographic free camera, as project_points for the unturned one
        d = np.asarray(q, float).reshape(-1, 3) - lookat
        return np.column_stack([c.width_px / 2 + scale * (d @ right) - 0.5, c.height_px / 2 - scale * (d @ up) - 0.5])

    stream = render_composite(config, sightings_pos_m, apexes=apexes, project=project).astype(float)
    return np.clip(np.rint(255.0 - (255.0 - machine) * (255.0 - stream) / 255.0), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------
# measurement
# ----------------------------------------------------------------------------

RADIAL_RANGE = (0.12, 0.75)
"""Part of the fan (fractions of its length in the image) whose edge lines the study's method fits (``edge_fit``)."""
EDGE_QUANTILE = 0.01
"""Edge quantile of the study's method's refinement (``edge_fit``)."""

MIN_BAND_INNER_PX = 75.0
"""Least image distance of the band's inner limit from the apex: a dot (3 px, grown by the threshold's
blur) reaches ~2 px beyond its particle, which widens each edge by about atan(2 px / r); on uniform
synthetic fans the image's edges were 1-1.5 deg wide of the particles' at 40 px, 0.2-0.5 deg at 80 px."""

_DISC = {1: "px", -1: "nx"}


def _apex_scale(config: Config, apex_world) -> float:
    """Pixels per metre in the image plane at the apex's depth (exact everywhere for an orthographic view)."""
    depth = -_camera_coords(config, np.asarray(apex_world, float).reshape(1, 3))[:, 2]
    return float(_pixels_per_metre(config, depth)[0])


def central_column(config: Config) -> float:
    """Image column u of the central plane x = 0 at the discs' depth (where a dual image is split)."""
    return float(project_points(config, np.array([[0.0, 0.0, config.camera.height_m]]))[0, 0])


def _band_angles(uv, apex_uv, scale, *, side: int, band_m, split_u=None, what: str, weights=None) -> dict:
    """The fan (``metrics.DEFINITIONS``) of image points ``uv`` (N, 2) about ``apex_uv``.

    Distances are image-plane metres (pixels / ``scale``); an angle is
    atan2(side·Δx, Δz) with Δx = -Δu (image right is world -x) and Δz = -Δv,
    so for an orthographic view this is exactly :func:`metrics.fan_angles`
    of the world points. ``split_u``: keep only points on ``side``'s side of
    that column (a dual image, where the discs' streams cannot be told apart).
    ``weights`` (N,): each point's weight (a pixel's brightness), else 1.
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    wp = np.ones(len(uv)) if weights is None else np.asarray(weights, float).reshape(-1)
    du, dv = uv[:, 0] - apex_uv[0], uv[:, 1] - apex_uv[1]
    dx, dz = -side * du / scale, -dv / scale
    keep = dz > 0
    if split_u is not None:
        keep &= -side * (uv[:, 0] - split_u) > 0
    r = np.hypot(dx, dz)
    lo, hi = band_m
    n = int(np.count_nonzero(keep & (r >= lo) & (r <= hi)))
    if n < metrics.MIN_FAN_PARTICLES:
        raise ValueError(f"only {n} {what} in the band {lo:g}-{hi:g} m from the apex")
    w = metrics.band_weights(r[keep], band_m) * wp[keep]
    e = metrics.density_edges(np.degrees(np.arctan2(dx[keep][w > 0], dz[keep][w > 0])), w[w > 0])
    return {"inner_edge_deg": e["inner_edge_deg"], "outer_edge_deg": e["outer_edge_deg"],
            "scattering_angle_deg": e["outer_edge_deg"] - e["inner_edge_deg"], "axis_deg": e["axis_deg"],
            what: n, "band_m": [float(lo), float(hi)], "bandwidth_deg": metrics.FAN_BANDWIDTH_DEG,
            "edge_fraction": metrics.FAN_EDGE_FRACTION, "apex_px": [float(v) for v in apex_uv],
            "px_per_m": float(scale)}


def particle_projected_angles(config: Config, points_world, apex_world, *, side: int,
                              band_m=metrics.FAN_BAND_M, split_u=None) -> dict:
    """The fan of ``points_world`` as the render camera sees it: projected, then the fan's definition.

    Only particles in the frame (and between the clipping planes) count;
    they are projected and measured in the image plane (:func:`_band_angles`):
    the near-outlet band ``band_m`` about the projected apex, the angular
    density's half-peak edges. With an orthographic camera this equals
    :func:`spreader_mj.measure.metrics.fan_angles` of the same particles wherever the
    band is in the frame; under perspective, distances and angles are those
    of the image scaled at the apex's depth. Raises ValueError with fewer
    than ``metrics.MIN_FAN_PARTICLES`` in the band, or an apex out of view.
    """
    p = np.asarray(points_world, float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    apex = np.asarray(apex_world, float).reshape(3)
    apex_uv = project_points(config, apex.reshape(1, 3))[0]
    if not np.all(np.isfinite(apex_uv)):
        raise ValueError("the apex is behind the camera")
    seen = visible(config, p)
    out = _band_angles(project_points(config, p[seen]), apex_uv, _apex_scale(config, apex), side=side,
                       band_m=band_m, split_u=split_u, what="particles")
    out["in_view"] = int(seen.sum())
    return out


RENDER_FLOOR_GREY = 2.0
"""Least brightness (0..255 grey levels) of a stream pixel in a render: renders
are noise-free, so every pixel a dot lights counts with its brightness (the study's noise threshold,
8 grey levels after a blur, would drop the long exposure's single sightings far from the apex, where
the density per pixel is lowest, and narrow its fan)."""


def foreground_pixels(image_bgr) -> tuple[np.ndarray, np.ndarray]:
    """The stream's pixels of a render: image_analysis's grayscale, every pixel brighter than
    :data:`RENDER_FLOOR_GREY`.

    Returns ((N, 2) (u, v), (N,) brightness). A render's background is
    black by construction, so no background is fitted (on a long exposure
    whose faint fringe lights much of the frame, a fitted background
    surface rises under the fringe and takes the faint outer sightings
    away). Isolated dots are kept (the stray-dot removal of the study's
    method would drop the sparse fringe that the particles keep).
    """
    residual = np.asarray(ia.to_gray(image_bgr), float)
    v, u = np.nonzero(residual > RENDER_FLOOR_GREY)
    return np.column_stack([u, v]).astype(float), residual[v, u]


def image_band_angles(image_bgr, config: Config, apex_world, *, side: int, band_m=metrics.FAN_BAND_M,
                      split_u=None, pixels=None) -> dict:
    """The fan measured on an image: the definition of :func:`metrics.fan_angles` on its stream pixels.

    Every foreground pixel (:func:`foreground_pixels`) counts with its
    brightness, as the particles count with their sightings: on a snapshot
    of equal dots that is once per pixel; on the long-exposure composite a
    pixel's brightness is the number of sightings on it. Band about the
    projected apex, angular density, edges at half its peak. ``pixels``: the
    (uv, brightness) of :func:`foreground_pixels`, if already found. Raises
    ValueError (an apex out of view, too few pixels, a band too small in the
    image: :data:`MIN_BAND_INNER_PX`).
    """
    apex = np.asarray(apex_world, float).reshape(3)
    apex_uv = project_points(config, apex.reshape(1, 3))[0]
    if not np.all(np.isfinite(apex_uv)):
        raise ValueError("the apex is behind the camera")
    scale = _apex_scale(config, apex)
    if band_m[0] * scale < MIN_BAND_INNER_PX:
        raise ValueError(f"the band's inner limit is only {band_m[0] * scale:.0f} px from the apex (at least "
                         f"{MIN_BAND_INNER_PX:g} px needed: the dots' own size would widen the edges)")
    uv, brightness = foreground_pixels(image_bgr) if pixels is None else pixels
    return _band_angles(uv, apex_uv, scale, side=side, band_m=band_m, split_u=split_u, what="pixels",
                        weights=brightness)


def _apexes(result, sides, rows) -> dict:
    """Each disc's apex from the parcels ``rows`` (the steady window's, as ``fan_particles``)."""
    out = {}
    for s in sides:
        try:
            out[s] = metrics.outlet_point(result.events.exit_pos_m[rows], result.events.disc[rows], side=s)
        except ValueError:
            out[s] = None
    return out


def _particle_projected(config, sides, apexes, split_u, parcel, pos, disc) -> dict:
    """The fan of the composite's sightings through the camera, per disc: one disc its own
    parcels; two discs every sighting on that disc's side of the split, as the image shows them."""
    out = {}
    for s in sides:
        rows = disc[parcel] == s if len(sides) == 1 else np.ones(len(parcel), bool)
        try:
            if apexes[s] is None:
                raise ValueError("no parcel of that disc has left the unit")
            out[_DISC[s]] = particle_projected_angles(config, pos[rows], apexes[s], side=s, split_u=split_u)
            band, _, _, inside = metrics.band_points(pos[rows], side=s, apex=apexes[s])
            out[_DISC[s]]["parcels"] = int(len(np.unique(parcel[rows][band][inside])))
        except ValueError as exc:
            out[_DISC[s]] = {"error": str(exc)}
    if len(sides) == 1:
        return out[_DISC[sides[0]]]
    if "error" not in out["px"] and "error" not in out["nx"]:
        out.update(metrics.dual_fan_angles(out["px"], out["nx"]))
    return out


def _image_fan(bgr, config, sides, apexes, split_u, pp) -> dict:
    """The image's fan per disc, or why it is not measured (too few parcels in the band included)."""
    pixels = foreground_pixels(bgr)
    out = {}
    for s in sides:
        ppi = pp if len(sides) == 1 else pp[_DISC[s]]
        n = ppi.get("parcels", 0)
        if "error" in ppi:
            out[_DISC[s]] = {"error": f"no fan: {ppi['error']}"}
        elif n < metrics.RELIABLE_FAN_PARTICLES:
            out[_DISC[s]] = {"error": (
                f"only {n} parcels in the band {metrics.FAN_BAND_M[0]:g}-{metrics.FAN_BAND_M[1]:g} m from the "
                f"apex; the image measurement needs at least {metrics.RELIABLE_FAN_PARTICLES} "
                "(metrics.RELIABLE_FAN_PARTICLES): with fewer its edges and the particles' can differ by "
                "more than 1.5 deg"), "parcels": n}
        else:
            try:
                out[_DISC[s]] = image_band_angles(bgr, config, apexes[s], side=s, split_u=split_u, pixels=pixels)
                out[_DISC[s]]["parcels"] = n
            except ValueError as exc:
                out[_DISC[s]] = {"error": str(exc), "parcels": n}
    if len(sides) == 1:
        return out[_DISC[sides[0]]]
    if "error" not in out["px"] and "error" not in out["nx"]:
        out.update(metrics.dual_fan_angles(out["px"], out["nx"]))
        out["parcels"] = out["px"]["parcels"] + out["nx"]["parcels"]
        try:
            out["combined_fan"] = image_combined_fan(bgr, config, metrics.common_apex(apexes), pixels=pixels)
        except ValueError as exc:
            out["combined_fan"] = {"error": str(exc)}
    return out


def image_combined_fan(image_bgr, config: Config, apex_world, *, band_m=metrics.FAN_BAND_M, pixels=None) -> dict:
    """The combined fan of both discs measured on a whole image (``metrics.combined_fan_edges``):
    every stream pixel weighted by brightness about the common apex ``apex_world`` (3,), with no
    split between the discs, so streams that cross are measured as the particles' combined fan is
    (the per-disc image fans, split at x = 0, cannot see an inner edge that crosses the plane).
    Returns ``overall_scattering_angle_deg``, ``px_outer_edge_deg``, ``nx_outer_edge_deg``."""
    apex_uv = project_points(config, np.asarray(apex_world, float).reshape(1, 3))[0]
    scale = _apex_scale(config, apex_world)
    uv, brightness = foreground_pixels(image_bgr) if pixels is None else pixels
    dx, dz = -(uv[:, 0] - apex_uv[0]) / scale, -(uv[:, 1] - apex_uv[1]) / scale  # image right = world -x
    keep = dz > 0
    w = metrics.band_weights(np.hypot(dx[keep], dz[keep]), band_m) * brightness[keep]
    if np.count_nonzero(w) < metrics.MIN_FAN_PARTICLES:
        raise ValueError("too few pixels in the band about the common apex")
    theta = np.degrees(np.arctan2(dx[keep][w > 0], dz[keep][w > 0]))
    overall, px, nx = metrics.combined_fan_edges(theta, w[w > 0])
    if not np.isfinite(overall):
        raise ValueError("the image holds a stream on one side of the common apex only")
    return {"overall_scattering_angle_deg": overall, "px_outer_edge_deg": px, "nx_outer_edge_deg": nx,
            "apex_m": [float(v) for v in apex_world]}


def _edge_fit(bgr, sides, apex_uv):
    """The study's method (:func:`image_analysis.measure_fan` / ``measure_dual``): (dict, measurement or None).

    Not gated by ``angle``'s confidence refusal (``min_confidence=0``): this is a report of what the
    study's method makes of the composite, given with its ``confidence``, never a figure compared
    or printed as the run's angle. On a long exposure the stream's inner edge turns by ~15 deg
    across the band (docs/measurements.md), which the gate rightly refuses as one straight edge."""
    try:
        if len(sides) == 1:
            if apex_uv[sides[0]] is None:
                raise ia.ImageAnalysisError("no outlet point in view to measure the fan about")
            m = ia.measure_fan(bgr, disc=_DISC[sides[0]], apex=apex_uv[sides[0]],
                               radial_range=RADIAL_RANGE, edge_quantile=EDGE_QUANTILE, min_confidence=0.0)
        else:
            m = ia.measure_dual(bgr, apex_px=apex_uv.get(1), apex_nx=apex_uv.get(-1),
                                radial_range=RADIAL_RANGE, edge_quantile=EDGE_QUANTILE, min_confidence=0.0)
        return m.to_dict(), m
    except ia.ImageAnalysisError as exc:
        return {"error": str(exc)}, None


def _draw_fan_edges(image_bgr: np.ndarray, fan: dict, disc: str, colour, dashed: bool) -> None:
    """The band's edges about the apex, solid (the image's) or dashed (the particles')."""
    if "error" in fan:
        return
    a = np.array(fan["apex_px"])
    lo, hi = (v * fan["px_per_m"] for v in fan["band_m"])
    for angle in (fan["inner_edge_deg"], fan["outer_edge_deg"]):
        theta = -angle if disc == "px" else angle  # image angle from image-up, positive to the right
        d = np.array([math.sin(math.radians(theta)), -math.cos(math.radians(theta))])
        step = 14.0 if dashed else hi - lo
        for t in np.arange(lo, hi, step):
            p0, p1 = a + t * d, a + min(t + (7.0 if dashed else step), hi) * d
            cv2.line(image_bgr, tuple(int(round(v)) for v in p0), tuple(int(round(v)) for v in p1),
                     colour, 1, cv2.LINE_AA)
    for r in (lo, hi):
        cv2.ellipse(image_bgr, tuple(int(round(v)) for v in a), (int(round(r)), int(round(r))), 0, 180, 360,
                    (90, 90, 90), 1, cv2.LINE_AA)


def fan_caption(fan_image: dict, particles: dict, sides) -> str:
    """One line for the overlay: the image's edges and the particles' (the same numbers as
    summary.json's ``fan_image`` and ``fan_image.particle_projected``)."""
    def part(f):
        return "n/a" if "error" in f else f"{f['inner_edge_deg']:+.1f}/{f['outer_edge_deg']:+.1f}"

    pairs = ([(_DISC[sides[0]], fan_image, particles)] if len(sides) == 1 else
             [(d, fan_image[d], particles[d]) for d in ("px", "nx")])
    text = "inner/outer deg, image (cyan) | particles (dashed): " + "; ".join(
        f"{d} {part(f)} | {part(p)}" for d, f, p in pairs)
    c = fan_image.get("combined_fan") if len(sides) == 2 else None
    if c and "error" not in c:
        text += f"; combined {c['overall_scattering_angle_deg']:.1f}"
    return text


def _put_caption(image: np.ndarray, text: str, colour) -> None:
    """``text`` at the bottom left of ``image`` (H, W, 3), wrapped at spaces to its width: a caption
    cut at the edge (as a dual run's was, mid-number) would misquote the figures it reports."""
    font, scale, room = cv2.FONT_HERSHEY_SIMPLEX, 0.5, image.shape[1] - 20
    lines = [""]
    for word in text.split(" "):
        trial = f"{lines[-1]} {word}".strip()
        if lines[-1] and cv2.getTextSize(trial, font, scale, 1)[0][0] > room:
            lines.append(word)
        else:
            lines[-1] = trial
    for k, line in enumerate(reversed(lines)):
        cv2.putText(image, line, (10, image.shape[0] - 12 - 18 * k), font, scale, colour, 1, cv2.LINE_AA)


def render_run(result, out_dir) -> tuple[dict, np.ndarray | None]:
    """Render the long exposure and the snapshot, measure the fan on the long exposure.

    Writes ``composite.png`` (:func:`render_composite` of the sightings
    summary.json's long-exposure ``fan_particles`` rests on: the steady
    window's parcels at every exposure instant), ``composite_angles.png``
    (its measured edges and the particles'), and ``snapshot.png`` (the
    study's one instant, :func:`render_snapshot`, a picture that is not
    measured) when the run reached the snapshot.

    Returns ``(fan_image, image)``: ``image`` the composite (RGB);
    ``fan_image`` the fan of :func:`metrics.fan_angles`' definition measured
    on the composite's pixels weighted by brightness
    (:func:`image_band_angles`), about the window's apexes, with
    ``"parcels"`` (the window's parcels seen in the band); per disc
    (``"px"``, ``"nx"``) and the study's two-disc formulas for dual scenes,
    whose image is split at the central plane (where the streams overlap
    each side then holds both discs' sightings). Alongside:

    * ``"particle_projected"``: the same definition on the projected
      sightings (:func:`particle_projected_angles`), split like the image;
      for the default orthographic camera and one disc it equals
      ``fan_particles``;
    * ``"edge_fit"``: the study's own method (Canny, contours, edge-line
      fits: :func:`image_analysis.measure_fan` / ``measure_dual``) on the
      composite. It fits the outline of every lit pixel, so on a long
      exposure it follows the sparse fringe of slowed parcels that a
      half-peak edge leaves out: it is reported, not compared;
    * ``"camera"``: the projection used.

    If the fan cannot be measured on the image, ``fan_image["error"]`` (per
    disc in dual scenes) says why and no image angle is reported.
    """
    out_dir = Path(out_dir)
    config = result.config
    sides = scene_sides(config.run.scene)
    window = metrics.steady_window_s(config)
    parcel, pos = composite_sightings(result, window)
    apexes = _apexes(result, sides, metrics.in_window(result.events.feed_time_s, window))
    found = [a for a in apexes.values() if a is not None]
    if not found or not len(pos):
        return {"error": f"no parcel fed in the steady window {window[0]:g}-{window[1]:g} s was seen in the air "
                         "at the exposure's instants"}, None
    image = render_composite(config, pos, apexes=found)
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(out_dir / "composite.png"), bgr)
    if result.snapshot_qpos is not None and result.snapshot_pos_m is not None:
        cv2.imwrite(str(out_dir / "snapshot.png"), cv2.cvtColor(render_snapshot(result), cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out_dir / "photo.png"), cv2.cvtColor(render_photo(result, pos, apexes=found), cv2.COLOR_RGB2BGR))

    cam_pos, xmat, fovy = camera_matrix(config)
    camera = {"pos_m": cam_pos.tolist(), "xmat": xmat.tolist(), "fovy": fovy,
              "orthographic": bool(config.camera.orthographic),
              "width_px": config.camera.width_px, "height_px": config.camera.height_px}
    apex_uv = {}
    for s in sides:
        uv = project_points(config, apexes[s].reshape(1, 3))[0] if apexes[s] is not None else None
        apex_uv[s] = tuple(float(v) for v in uv) if uv is not None and np.all(np.isfinite(uv)) else None
    split_u = central_column(config) if len(sides) == 2 else None
    pp = _particle_projected(config, sides, apexes, split_u, parcel, pos, result.events.disc)
    fan_image = _image_fan(bgr, config, sides, apexes, split_u, pp)
    edge_fit, m = _edge_fit(bgr, sides, apex_uv)

    overlay = ia.draw_overlay(bgr, m) if m is not None else bgr.copy()
    for s in sides:
        d = _DISC[s]
        img_fan = fan_image if len(sides) == 1 else fan_image[d]
        pp_fan = pp if len(sides) == 1 else pp[d]
        _draw_fan_edges(overlay, img_fan, d, (255, 255, 0), dashed=False)
        _draw_fan_edges(overlay, pp_fan, d, (200, 200, 200), dashed=True)
    errors = [f.get("error") for f in ([fan_image] if len(sides) == 1 else [fan_image["px"], fan_image["nx"]])]
    note = next((e for e in errors if e), None)
    text = f"not measured: {note}" if note else fan_caption(fan_image, pp, sides)
    _put_caption(overlay, text, (0, 0, 255) if note else (255, 255, 0))
    cv2.imwrite(str(out_dir / "composite_angles.png"), overlay)
    fan_image["particle_projected"] = pp
    fan_image["edge_fit"] = edge_fit
    fan_image["camera"] = camera
    fan_image["image"] = "composite.png"
    return fan_image, image
