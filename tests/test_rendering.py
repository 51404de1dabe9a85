"""Headless renders of the study's view: projection, what is drawn, PNGs, and image vs particle angles."""

import dataclasses
import json
import math

import cv2
import mujoco
import numpy as np
import pytest

from spreader_mj.sim import events as ev
from spreader_mj.measure import metrics
from spreader_mj.measure import rendering as R
from spreader_mj.measure import image_analysis as ia
from spreader_mj.config.params import Config
from spreader_mj.sim.simulation import simulate
from spreader_mj.study.summary import fan_particles
from spreader_mj.cli.run import _print_image_fan

# A wider orthographic view than the default (6 m tall): the synthetic 3 m fans whole.
ORTHO_CAMERA = {"orthographic": True, "distance_m": 20.0, "height_m": 2.0, "view_height_m": 6.0}
PERSPECTIVE = {"orthographic": False, "distance_m": 4.0, "height_m": 0.6, "fovy_deg": 40.0}


def _tiny_model() -> mujoco.MjModel:
    spec = mujoco.MjSpec()
    spec.stat.extent = 3.0
    spec.visual.global_.offwidth, spec.visual.global_.offheight = 640, 480
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1], pos=[0, 0, -1])
    return spec.compile()


def _centroid(gray: np.ndarray, uv, radius_px: float = 25.0):
    ys, xs = np.mgrid[0:gray.shape[0], 0:gray.shape[1]]
    w = gray * (np.hypot(xs - uv[0], ys - uv[1]) < radius_px)
    return (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()


# ---------------------------------------------------------------- camera, projection


def test_camera_looks_along_minus_y_from_the_throw_side():
    cfg = Config().replace(camera={"orthographic": False, "distance_m": 6.0, "height_m": 0.8, "lateral_m": 0.3})
    pos, xmat, fovy = R.camera_matrix(cfg)
    np.testing.assert_allclose(pos, [0.3, 6.0, 0.8])
    np.testing.assert_allclose(xmat[:, 0], [-1, 0, 0])  # image right = world -x
    np.testing.assert_allclose(xmat[:, 1], [0, 0, 1])  # image up = world z
    np.testing.assert_allclose(-xmat[:, 2], [0, -1, 0])  # looking along -y
    assert fovy == 40.0
    ortho = Config().replace(camera={"orthographic": True, "distance_m": 6.0, "view_height_m": 3.5})
    assert R.camera_matrix(ortho)[2] == 3.5  # MuJoCo's orthographic fovy: the view's height in metres
    # Behind the camera: not projected.
    assert np.isnan(R.project_points(cfg, [[0.0, 7.0, 0.0]])).all()


def test_default_camera_frames_the_fan_band_undistorted():
    """Orthographic, beyond the whole stream, the band 0.5-2 m above the outlet in the frame."""
    cfg = Config()
    c = cfg.camera
    assert c.orthographic and c.distance_m >= 40.0
    apex = np.array([0.16, -0.03, 0.23])
    band = np.array([apex + r * np.array([math.sin(a), 0.0, math.cos(a)])
                     for r in metrics.FAN_BAND_M for a in np.radians(np.linspace(-50, 50, 11))])
    assert R.visible(cfg, band).all()
    # Undistorted: the same scale at any depth, so the image angles are the world x-z angles.
    near, far = R.project_points(cfg, [[0.0, 10.0, 1.0], [0.0, -5.0, 1.0]])
    np.testing.assert_allclose(near, far)
    uv = R.project_points(cfg, [apex, apex + [0.0, 0.0, 1.0]])
    assert uv[0, 1] - uv[1, 1] == pytest.approx(c.height_px / c.view_height_m)


@pytest.mark.parametrize("orthographic, size", [(False, (640, 480)), (True, (640, 480)), (False, (800, 500))])
def test_projection_matches_rendered_spheres(orthographic, size):
    cfg = Config().replace(camera={**PERSPECTIVE, "orthographic": orthographic, "lateral_m": 0.3, "min_dot_px": 0,
                                   "equal_dots": False, "view_height_m": 2 * 4.0 * math.tan(math.radians(20.0)),
                                   "width_px": size[0], "height_px": size[1]})
    pts = np.array([[0.4, 0.5, 1.0], [-0.5, -1.0, 0.2], [0.16, 0.0, 0.24]])
    img = R.render_points(cfg, _tiny_model(), pts, [0.04, 0.04, 0.03])
    assert img.shape == (size[1], size[0], 3)
    gray = img.max(axis=2).astype(float)
    uv = R.project_points(cfg, pts)
    for p in uv:
        assert gray[int(round(p[1])), int(round(p[0]))] == 255
        np.testing.assert_allclose(_centroid(gray, p), p, atol=0.5)


# ---------------------------------------------------------------- GL backend


def test_missing_backend_names_the_library(monkeypatch):
    monkeypatch.setattr(R, "_library_loads", lambda names: False)
    with pytest.raises(R.RenderingUnavailable) as e:
        R.choose_backend(None)
    msg = str(e.value)
    for word in ("libEGL", "libegl1", "libOSMesa", "libosmesa6"):
        assert word in msg
    with pytest.raises(R.RenderingUnavailable, match="libOSMesa.*libosmesa6"):
        R.choose_backend("osmesa")
    with pytest.raises(R.RenderingUnavailable, match="libEGL.*libegl1"):
        R.choose_backend("egl")
    with pytest.raises(R.RenderingUnavailable, match="disabled"):
        R.choose_backend("off")
    # EGL missing, OSMesa present: the fallback; a user's choice is kept.
    monkeypatch.setattr(R, "_library_loads", lambda names: "libOSMesa.so" in names)
    assert R.choose_backend(None) == "osmesa"
    assert R.choose_backend("glfw") == "glfw"


# ---------------------------------------------------------------- a real short run


@pytest.fixture(scope="module")
def result():
    r = simulate(Config().replace(run={"scene": "single", "duration_s": 1.05}), keep_snapshot_qpos=True)
    if r.stopped is not None:
        pytest.fail(f"the test run did not complete: {r.stopped['message']}")
    assert r.snapshot_qpos is not None and r.snapshot_pos_m is not None
    return r


def test_snapshot_draws_every_airborne_parcel_where_projected(result):
    img = R.render_snapshot(result)
    cfg = result.config
    assert img.shape == (cfg.camera.height_px, cfg.camera.width_px, 3) and img.dtype == np.uint8
    lit = img.max(axis=2) > 128
    assert lit.any()
    who = R.snapshot_particles(result)
    rows = who["airborne"]
    pos = result.snapshot_pos_m[rows]
    seen = R.visible(cfg, pos)
    uv = R.project_points(cfg, pos[seen])
    held = who["held"][seen]
    # Both kinds are in view: parcels MuJoCo still holds (drawn by MuJoCo)
    # and the flight model's (their bodies parked; drawn as added spheres).
    assert held.any() and (~held).sum() >= 20
    ij = np.round(uv).astype(int)
    assert lit[ij[:, 1], ij[:, 0]].all(), "an airborne parcel is missing from the render"
    # Nothing else is drawn: every lit pixel lies on a projected airborne parcel
    # (those just outside the frame included: their dots can reach into it).
    drawn = np.zeros(lit.shape, np.uint8)
    ahead = np.all(np.isfinite(R.project_points(cfg, pos)), axis=1)
    r_px = R._drawn_radius(cfg, pos[ahead], result.events.diameter_m[rows][ahead] / 2) \
        * R._pixels_per_metre(cfg, -R._camera_coords(cfg, pos[ahead])[:, 2])
    for (u, v), rad in zip(R.project_points(cfg, pos[ahead]), r_px):
        if abs(u) < 1e5 and abs(v) < 1e5:
            cv2.circle(drawn, (int(round(u)), int(round(v))), int(math.ceil(rad + 1.5)), 1, -1)
    assert not (lit & (drawn == 0)).any(), "something other than the airborne parcels is drawn"


def test_parcels_on_the_unit_and_parked_bodies_are_not_drawn(result):
    who = R.snapshot_particles(result)
    data = mujoco.MjData(result.model)
    data.qpos[:] = result.snapshot_qpos
    mujoco.mj_kinematics(result.model, data)
    views = {
        # The parking slots (z = 50 m) in a very wide view from beyond the stream (a parcel
        # passing through the near clipping plane would be drawn as a huge disc).
        "parked": ({"orthographic": False, "distance_m": 30.0, "height_m": 0.6, "fovy_deg": 170.0,
                    "min_dot_px": 3.0, "width_px": 640, "height_px": 480}, result.pool.park_pos_m),
        # The unit close up: a 1 m tall orthographic view of the disc.
        "on-unit": ({"orthographic": True, "distance_m": 20.0, "height_m": 0.0, "lateral_m": 0.16,
                     "view_height_m": 1.0, "width_px": 640, "height_px": 480}, data.geom_xpos[who["on_unit_geoms"]]),
    }
    for name, (camera, pts) in views.items():
        cfg = result.config.replace(camera=camera)
        lit = R.render_snapshot(dataclasses.replace(result, config=cfg)).max(axis=2) > 0
        air = R.project_points(cfg, result.snapshot_pos_m[who["airborne"]])
        air = air[np.all(np.isfinite(air), axis=1)]
        uv = R.project_points(cfg, pts)
        ok = R.visible(cfg, pts)
        if len(air):  # away from any airborne parcel's dot
            ok &= np.min(np.hypot(*(uv[:, None, :] - air[None]).transpose(2, 0, 1)), axis=1) > 4
        assert ok.sum() >= 5, f"too few {name} bodies in view to test"
        ij = np.round(uv[ok]).astype(int)
        assert not lit[ij[:, 1], ij[:, 0]].any(), f"{name} bodies are drawn"


def test_show_machine_adds_the_unit_and_ground_dim(result):
    cfg = result.config.replace(camera={**PERSPECTIVE, "distance_m": 2.0, "height_m": 0.3, "lateral_m": 0.16,
                                        "width_px": 640, "height_px": 480})
    r = dataclasses.replace(result, config=cfg)
    stream, machine = R.render_snapshot(r), R.render_snapshot(r, show_machine=True)
    assert (machine.max(axis=2) > 0).sum() > 10 * (stream.max(axis=2) > 0).sum()
    # Dim: the machine never reaches the particles' brightness.
    assert machine[stream.max(axis=2) == 0].max() < 100


def test_render_run_writes_the_composite_and_reports_both_measurements(result, tmp_path):
    fan, image = R.render_run(result, tmp_path)
    cfg = result.config
    for name in ("composite.png", "composite_angles.png", "snapshot.png"):
        png = cv2.imread(str(tmp_path / name))
        assert png is not None and png.shape == (cfg.camera.height_px, cfg.camera.width_px, 3)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "composite.png"))[:, :, ::-1], image)
    assert "error" not in fan, fan.get("error")
    keys = {"inner_edge_deg", "outer_edge_deg", "scattering_angle_deg", "axis_deg", "band_m"}
    assert keys | {"pixels", "parcels"} <= fan.keys() and fan["image"] == "composite.png"
    pp = fan["particle_projected"]
    assert keys | {"particles", "parcels", "in_view"} <= pp.keys()
    assert fan["parcels"] == pp["parcels"] >= metrics.RELIABLE_FAN_PARTICLES
    assert pp["particles"] > 5 * pp["parcels"]  # sightings: each parcel seen at several instants
    assert fan["camera"]["pos_m"] == [0.0, cfg.camera.distance_m, cfg.camera.height_m]
    json.dumps(fan, allow_nan=False)  # goes into summary.json as it is


def test_composite_fan_is_the_long_exposure_fan_particles(result, tmp_path):
    """The composite is drawn from the sightings fan_particles rests on: through the default
    (orthographic) camera its particles' fan is fan_particles, and the image's agrees within 1 deg."""
    fan, _ = R.render_run(result, tmp_path)
    fp = fan_particles(result, metrics.steady_window_s(result.config))
    pp = fan["particle_projected"]
    for key in ("inner_edge_deg", "outer_edge_deg", "axis_deg"):
        assert pp[key] == pytest.approx(fp[key], abs=1e-6)
    for key in ("inner_edge_deg", "outer_edge_deg"):
        assert fan[key] == pytest.approx(fp[key], abs=1.0)


def test_edge_fit_reports_the_composite_fan_or_why_not(result, tmp_path):
    """The study's edge-line method on the composite is a report, not the run's angle: it gives
    straight edges with their confidence, or the reason it found none. It does not find the fan
    reliably (4 of 12 default single runs, seeds 1-6 at 1.05 s and 2 s, all at confidence
    <= 0.03: the long exposure's inner edge turns by ~15 deg across the band, docs/measurements.md),
    so only the report's form is asserted."""
    fan, _ = R.render_run(result, tmp_path)
    fit = fan["edge_fit"]
    if "error" in fit:
        assert isinstance(fit["error"], str) and fit["error"]
    else:
        assert fit["inner_edge_deg"] < fit["outer_edge_deg"]
        assert 0.0 <= fit["confidence"] <= 1.0


def test_photo_shows_the_shaded_machine_and_the_stream(result, tmp_path):
    """photo.png: the blades (orange), the steel and hopper shaded (several levels each, not flat),
    the stream (white dots) above the discs, on the grey background."""
    R.render_run(result, tmp_path)
    photo = cv2.imread(str(tmp_path / "photo.png"))[:, :, ::-1].astype(int)
    pc = R.photo_config(result.config).camera
    assert photo.shape == (pc.height_px, pc.width_px, 3)
    r, g, b = photo[..., 0], photo[..., 1], photo[..., 2]
    blade = (r > 120) & (r > g + 40) & (g > b + 20)
    hopper = (g > r + 15) & (g > b + 15)
    assert blade.sum() > 200 and hopper.sum() > 2000
    assert len(np.unique(g[hopper] // 8)) >= 3  # shaded faces, not one flat colour
    white = (photo.min(axis=2) > 150) & (np.ptp(photo, axis=2) < 30)
    rows = np.nonzero(white)[0]
    assert white.sum() > 2000 and np.median(rows) < np.median(np.nonzero(blade)[0])  # the stream rises above
    background = np.all(photo == R.PHOTO_BACKGROUND_RGB, axis=2)
    assert background.mean() > 0.3


def test_overlay_caption_quotes_the_reported_numbers(result, tmp_path):
    fan, _ = R.render_run(result, tmp_path)
    caption = R.fan_caption(fan, fan["particle_projected"], [1])
    image, particles = caption.split(": ", 1)[1].split(" | ")
    assert image == f"px {fan['inner_edge_deg']:+.1f}/{fan['outer_edge_deg']:+.1f}"
    pp = fan["particle_projected"]
    assert particles == f"{pp['inner_edge_deg']:+.1f}/{pp['outer_edge_deg']:+.1f}"


def _thinned(result, keep_every: int):
    """The run with only every ``keep_every``-th parcel in the exposure's frames."""
    frames = [dataclasses.replace(f, parcel=f.parcel[f.parcel % keep_every == 0],
                                  pos_m=f.pos_m[f.parcel % keep_every == 0]) for f in result.exposure]
    return dataclasses.replace(result, exposure=frames)


def test_render_run_reports_too_sparse_a_band_as_an_error(result, tmp_path):
    # Keep 1/8 of the parcels: the band then holds fewer than the image measurement needs.
    fan, image = R.render_run(_thinned(result, 8), tmp_path)
    assert image is not None
    assert "inner_edge_deg" not in fan and str(metrics.RELIABLE_FAN_PARTICLES) in fan["error"]
    assert 0 < fan["parcels"] < metrics.RELIABLE_FAN_PARTICLES
    assert "inner_edge_deg" in fan["particle_projected"]  # the particles' own fan is still reported
    json.dumps(fan, allow_nan=False)


def test_render_run_without_a_snapshot_still_renders_the_composite(result, tmp_path):
    fan, image = R.render_run(dataclasses.replace(result, snapshot_qpos=None, snapshot_pos_m=None), tmp_path)
    assert image is not None and "error" not in fan and not (tmp_path / "snapshot.png").exists()
    with pytest.raises(ValueError, match="no snapshot"):
        R.render_snapshot(dataclasses.replace(result, snapshot_qpos=None))
    fan, image = R.render_run(dataclasses.replace(result, exposure=[]), tmp_path / "none")
    assert image is None and set(fan) == {"error"} and "steady window" in fan["error"]


def test_render_run_of_a_dual_scene(result, tmp_path, capsys):
    # Two mirror-image streams from the one-disc run. The image is split at the central plane, and
    # so are the particles compared with it.
    n = len(result.events)
    events = ev.concatenate([result.events, ev.mirror_events(result.events)])
    exposure = [dataclasses.replace(f, parcel=np.concatenate([f.parcel, f.parcel + n]),
                                    pos_m=np.vstack([f.pos_m, f.pos_m * np.array([-1.0, 1.0, 1.0])]))
                for f in result.exposure]
    config = result.config.replace(run={"scene": "dual"})
    dual = dataclasses.replace(result, config=config, events=events, exposure=exposure, snapshot_qpos=None)
    fan, image = R.render_run(dual, tmp_path)
    assert (tmp_path / "composite_angles.png").is_file() and image.max() == 255
    pp = fan["particle_projected"]
    assert pp["px"]["particles"] == pp["nx"]["particles"]
    # The mirror image has the same angles, so the dual ones are twice the single ones.
    assert pp["px"]["inner_edge_deg"] == pytest.approx(pp["nx"]["inner_edge_deg"], abs=1e-6)
    assert pp["overlap_separation_deg"] == pytest.approx(2 * pp["px"]["inner_edge_deg"])
    assert "error" not in fan["px"] and "error" not in fan["nx"]
    for d in ("px", "nx"):
        for key in ("inner_edge_deg", "outer_edge_deg"):
            assert fan[d][key] == pytest.approx(pp[d][key], abs=1.0)
    assert fan["overlap_separation_deg"] == pytest.approx(fan["px"]["inner_edge_deg"] + fan["nx"]["inner_edge_deg"])
    caption = R.fan_caption(fan, pp, [1, -1])
    assert f"nx {fan['nx']['inner_edge_deg']:+.1f}/{fan['nx']['outer_edge_deg']:+.1f} | " in caption
    # The combined fan needs no split: the image's agrees with the particles' (both discs' sightings).
    window = metrics.steady_window_s(config)
    rows = metrics.in_window(events.feed_time_s, window)
    parcel, pos = metrics.exposure_samples(exposure, rows)
    apex = metrics.common_apex({s: metrics.outlet_point(events.exit_pos_m[rows], events.disc[rows], side=s)
                                for s in (1, -1)})
    particles = metrics.combined_fan(parcel, pos, events.feed_time_s, apex=apex, resamples=2)
    for key in ("overall_scattering_angle_deg", "px_outer_edge_deg", "nx_outer_edge_deg"):
        assert fan["combined_fan"][key] == pytest.approx(particles[key], abs=1.0)
    assert f"combined {fan['combined_fan']['overall_scattering_angle_deg']:.1f}" in caption
    # The console's lines quote the same numbers (issue 20: they once said n/a where summary.json had values).
    _print_image_fan(json.loads(json.dumps(fan, allow_nan=False)))
    out = capsys.readouterr().out
    for d in ("px", "nx"):
        assert (f"fan (image, {d}): inner {fan[d]['inner_edge_deg']:.2f}°, outer {fan[d]['outer_edge_deg']:.2f}°"
                in out), out
    assert f"overall (combined fan) {fan['combined_fan']['overall_scattering_angle_deg']:.2f}°" in out


# ---------------------------------------------------------------- image vs particles


def _world_fan(n, inner, outer, apex, length, depth, seed):
    rng = np.random.default_rng(seed)
    th = np.radians(rng.uniform(inner, outer, n))
    r = rng.uniform(0.02 * length, length, n)
    return np.column_stack([apex[0] + r * np.sin(th), apex[1] + rng.uniform(-depth, depth, n),
                            apex[2] + r * np.cos(th)])


@pytest.mark.parametrize("camera, depth_m", [
    (ORTHO_CAMERA, 0.3),
    ({"orthographic": False, "distance_m": 8.0, "height_m": 1.8, "fovy_deg": 30.0}, 0.0),
])
@pytest.mark.parametrize("inner, outer", [(-5.0, 20.0), (5.0, 35.0)])
def test_image_edges_agree_with_projected_particles_on_a_fan(camera, depth_m, inner, outer):
    """A uniform fan from a point, 3000 parcels: render, measure, compare in one projection.

    On a fan of uniform density the study's edge-line method, the band fan
    of the image and that of the particles all find the true edges.
    """
    cfg = Config().replace(camera=camera)
    apex = np.array([0.16, 0.0, 0.24])
    pts = _world_fan(3000, inner, outer, apex, 3.0, depth_m, seed=int(inner + 100))
    img = R.render_points(cfg, _tiny_model(), pts, np.full(len(pts), 0.004))
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    a = R.project_points(cfg, apex[None])[0]
    m = ia.measure_fan(bgr, disc="px", apex=tuple(a), radial_range=R.RADIAL_RANGE, edge_quantile=R.EDGE_QUANTILE)
    pp = R.particle_projected_angles(cfg, pts, apex, side=1)
    band = R.image_band_angles(bgr, cfg, apex, side=1)
    for key, true in (("inner_edge_deg", inner), ("outer_edge_deg", outer)):
        assert getattr(m, key) == pytest.approx(pp[key], abs=1.5)
        assert band[key] == pytest.approx(pp[key], abs=1.5)
        assert pp[key] == pytest.approx(true, abs=1.0)


def _image_vs_particles(run, tmp_path):
    fan, _ = R.render_run(run, tmp_path)
    assert "error" not in fan, fan.get("error")
    pp = fan["particle_projected"]
    assert fan["parcels"] == pp["parcels"] >= metrics.RELIABLE_FAN_PARTICLES
    assert fan["inner_edge_deg"] == pytest.approx(pp["inner_edge_deg"], abs=1.0)
    assert fan["outer_edge_deg"] == pytest.approx(pp["outer_edge_deg"], abs=1.0)
    return fan


def test_real_run_image_edges_agree_with_projected_particles(result, tmp_path):
    """The default run (tau 80, seed 1): the composite's fan and the particles' within 1 deg."""
    _image_vs_particles(result, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("tau", [65.0, 90.0])
@pytest.mark.parametrize("seed", [2, 3])
def test_real_runs_image_edges_agree_with_projected_particles(tau, seed, tmp_path):
    """Other blade angles and seeds (~15 s each on 2 cores)."""
    r = simulate(Config().replace(run={"scene": "single", "duration_s": 1.05, "seed": seed},
                                  geometry={"tau_deg": tau}), keep_snapshot_qpos=True)
    if r.stopped is not None:
        pytest.fail(f"the run did not complete: {r.stopped['message']}")
    _image_vs_particles(r, tmp_path)
