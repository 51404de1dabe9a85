"""Scattering angles from images (SPEC 4.3): accuracy on synthetic fans with known
edges, the sign conventions, two-disc images, the particle cross-check, failures
and the ``angle`` command."""

from __future__ import annotations

import argparse
import json
import math

import cv2
import numpy as np
import pytest

from spreader_mj.measure import image_analysis as ia
from spreader_mj.cli import angle as angle_cmd
from spreader_mj.cli import main

# ---------------------------------------------------------------------------
# accuracy over a varied set of synthetic fans
# ---------------------------------------------------------------------------

# (disc, inner, outer, extra synthetic_fan arguments).  Widths 15-60 degrees,
# edges leaning away, across and both ways, both discs, density falling with
# distance at different rates, noise, blur, uneven lighting, stray dots, dark
# particles on a bright sky.  Each case has its own seed.
ACCURACY_CASES = [
    ("px", -10, 25, {}),
    ("nx", -10, 25, {"noise_sigma": 10}),
    ("px", 5, 50, {"blur_sigma": 1.0, "noise_sigma": 5}),
    ("nx", 5, 50, {"lighting_gradient": 0.5}),
    ("px", -30, -10, {"stray_dots": 40}),
    ("nx", -30, -10, {"noise_sigma": 15, "blur_sigma": 0.8}),
    ("px", 0, 15, {"n_dots": 6000}),
    ("nx", -20, 40, {"n_dots": 2500, "density_falloff": 1.3}),
    ("px", -5, 55, {"lighting_gradient": 0.4, "stray_dots": 60, "noise_sigma": 8}),
    ("nx", 10, 30, {"density_falloff": 0.5}),
    ("px", -25, 5, {"dot_radius_px": 3, "blur_sigma": 1.2}),
    ("nx", 20, 45, {"noise_sigma": 20, "n_dots": 5000}),
    ("px", -15, 15, {"stray_dots": 100, "lighting_gradient": 0.3}),
    ("nx", 2, 62, {"n_dots": 7000}),
    ("px", 15, 35, {"apex": (300, 440)}),
    ("nx", -35, 0, {"noise_sigma": 12, "lighting_gradient": 0.5, "blur_sigma": 0.5}),
    ("px", -12, 36, {"n_dots": 2000, "noise_sigma": 5, "stray_dots": 30}),
    ("nx", -8, 42, {"dot_radius_px": 1.6, "noise_sigma": 6, "blur_sigma": 1.0, "density_falloff": 1.2}),
    ("px", 8, 28, {"dark_dots": True, "lighting_gradient": 0.3}),
    ("nx", -18, 22, {"dark_dots": True, "noise_sigma": 10, "stray_dots": 30}),
]


@pytest.fixture(scope="module")
def accuracy_results():
    # min_confidence=0: every fit is kept, so that the accuracy of the fits and
    # the confidence gate can be judged apart (test_the_confidence_gate_...).
    rows = []
    for i, (disc, inner, outer, extra) in enumerate(ACCURACY_CASES):
        img = ia.synthetic_fan(inner_deg=inner, outer_deg=outer, disc=disc, seed=100 + i, **extra)
        m = ia.measure_fan(img, disc=disc, min_confidence=0.0)
        rows.append((m.inner_edge_deg - inner, m.outer_edge_deg - outer,
                     m.scattering_angle_deg - (outer - inner), m))
    return rows


def _reported(rows):
    return [r for r in rows if r[3].confidence >= ia.MIN_CONFIDENCE]


def test_the_confidence_gate_passes_most_fits_and_only_good_ones(accuracy_results):
    # What the gate lets through is within the worst-case target; most of the set passes it.
    for r in _reported(accuracy_results):
        assert max(abs(r[0]), abs(r[1])) <= 2.5, r[3].to_dict()
    assert len(_reported(accuracy_results)) >= 0.9 * len(accuracy_results)


@pytest.mark.parametrize("column,name", [(0, "inner edge"), (1, "outer edge"), (2, "scattering angle")])
def test_accuracy_mean_within_1_deg_worst_within_2_5_deg(accuracy_results, column, name):
    err = np.abs([r[column] for r in _reported(accuracy_results)])
    assert err.mean() <= 1.0, f"{name}: mean abs error {err.mean():.2f} deg"
    assert err.max() <= 2.5, f"{name}: worst abs error {err.max():.2f} deg (case {int(err.argmax())})"


def test_refinement_beats_the_plain_contour_fit(accuracy_results):
    # The study's contour fit is kept for reference; the refined edges must be better on average.
    rows = _reported(accuracy_results)
    refined = np.mean([abs(r[0]) + abs(r[1]) for r in rows])
    contour = np.mean([abs(r[3].contour_inner_edge_deg - (r[3].inner_edge_deg - r[0]))
                       + abs(r[3].contour_outer_edge_deg - (r[3].outer_edge_deg - r[1]))
                       for r in rows])
    assert refined < contour


def test_measurement_fields_and_json(accuracy_results):
    m = accuracy_results[0][3]
    assert m.scattering_angle_deg == pytest.approx(m.outer_edge_deg - m.inner_edge_deg)
    assert 0.0 <= m.confidence <= 1.0
    assert m.n_foreground_px > 1000
    for line in (m.inner_line, m.outer_line):
        assert math.hypot(*line.direction) == pytest.approx(1.0, abs=1e-6)
        assert line.direction[1] < 0  # points up the stream
    assert set(m.fit_residual_px) == {"inner", "outer"}
    d = json.loads(json.dumps(m.to_dict()))
    assert d["inner_edge_deg"] == pytest.approx(m.inner_edge_deg)
    assert d["apex_px"] == pytest.approx(list(m.apex_px))
    with pytest.raises(Exception):
        m.inner_edge_deg = 0.0  # frozen


def test_apex_is_found_near_the_outlet(accuracy_results):
    for (disc, inner, outer, extra), r in zip(ACCURACY_CASES, accuracy_results):
        if r[3].confidence < ia.MIN_CONFIDENCE:
            continue
        ax, ay = extra.get("apex", (320, 420))
        mx, my = r[3].apex_px
        assert math.hypot(mx - ax, my - ay) < 25, (disc, inner, outer, r[3].apex_px)


# ---------------------------------------------------------------------------
# conventions
# ---------------------------------------------------------------------------


def test_px_edges_leaning_to_image_left_are_positive():
    # px: the central plane is to the image right, so leaning left is leaning away.
    img = ia.synthetic_fan(inner_deg=10, outer_deg=40, disc="px", seed=3)
    m = ia.measure_fan(img, disc="px")
    assert m.inner_edge_deg > 5 and m.outer_edge_deg > 35
    # Both edges lean toward image left: their direction vectors point left.
    assert m.inner_line.direction[0] < 0 and m.outer_line.direction[0] < 0
    # The inner edge is the one nearer the central plane (image right).
    assert m.inner_line.direction[0] > m.outer_line.direction[0]


def test_disc_choice_only_relabels_the_same_edges():
    img = ia.synthetic_fan(inner_deg=-10, outer_deg=25, disc="px", seed=4, noise_sigma=5)
    px = ia.measure_fan(img, disc="px")
    nx = ia.measure_fan(img, disc="nx")
    # Same image lines; for nx the left edge is inner and angles flip sign.
    assert nx.inner_edge_deg == pytest.approx(-px.outer_edge_deg, abs=1e-9)
    assert nx.outer_edge_deg == pytest.approx(-px.inner_edge_deg, abs=1e-9)


def test_mirrored_image_of_px_fan_measures_the_same_as_nx():
    img = ia.synthetic_fan(inner_deg=-5, outer_deg=35, disc="px", seed=5, noise_sigma=5)
    px = ia.measure_fan(img, disc="px")
    nx = ia.measure_fan(np.ascontiguousarray(img[:, ::-1]), disc="nx")
    assert nx.inner_edge_deg == pytest.approx(px.inner_edge_deg, abs=0.5)
    assert nx.outer_edge_deg == pytest.approx(px.outer_edge_deg, abs=0.5)


def test_synthetic_nx_fan_is_the_mirror_of_px():
    a = ia.synthetic_fan(inner_deg=-10, outer_deg=20, disc="px", seed=6, apex=(320, 420))
    b = ia.synthetic_fan(inner_deg=-10, outer_deg=20, disc="nx", seed=6, apex=(320, 420))
    # Statistically the mirror image about the apex column (background level 30 removed).
    ga, gb = ia.to_gray(a) - 30.0, ia.to_gray(b) - 30.0
    left_a = ga[:, :320].sum()
    right_b = gb[:, 320:].sum()
    assert right_b == pytest.approx(left_a, rel=0.05)
    assert ga[:, 320:].sum() < 0.7 * left_a  # the px fan (outer 20, inner -10) lies mostly left


def test_given_apex_is_kept_and_angles_stay_accurate():
    img = ia.synthetic_fan(inner_deg=-10, outer_deg=30, disc="nx", seed=7, noise_sigma=8)
    m = ia.measure_fan(img, disc="nx", apex=(320, 420))
    assert m.apex_px == (320.0, 420.0)
    assert abs(m.inner_edge_deg + 10) < 1.0 and abs(m.outer_edge_deg - 30) < 1.0


def test_roi_gives_full_image_coordinates():
    img = ia.synthetic_fan(inner_deg=-10, outer_deg=25, disc="px", seed=8, stray_dots=40)
    full = ia.measure_fan(img, disc="px")
    part = ia.measure_fan(img, disc="px", roi=(120, 40, 520, 470))
    assert part.apex_px[0] == pytest.approx(full.apex_px[0], abs=3)
    assert part.apex_px[1] == pytest.approx(full.apex_px[1], abs=3)
    assert part.inner_edge_deg == pytest.approx(full.inner_edge_deg, abs=0.6)
    assert part.outer_edge_deg == pytest.approx(full.outer_edge_deg, abs=0.6)


def test_grayscale_and_float_inputs_give_the_same_angles():
    img = ia.synthetic_fan(inner_deg=0, outer_deg=30, disc="px", seed=9, noise_sigma=5)
    ref = ia.measure_fan(img, disc="px")
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    for variant in (gray, gray.astype(np.float64) / 255.0):
        m = ia.measure_fan(variant, disc="px")
        assert m.inner_edge_deg == pytest.approx(ref.inner_edge_deg, abs=0.3)
        assert m.outer_edge_deg == pytest.approx(ref.outer_edge_deg, abs=0.3)


# ---------------------------------------------------------------------------
# two discs
# ---------------------------------------------------------------------------

DUAL_CASES = [
    # px inner, px outer, nx inner, nx outer, extras
    (5, 40, 5, 40, {}),                                   # streams separate
    (-8, 30, -8, 30, {"noise_sigma": 8}),                 # streams overlap
    (10, 45, 0, 35, {"stray_dots": 30, "lighting_gradient": 0.3}),  # asymmetric
    (-15, 25, -10, 30, {"apex_px": (250, 420), "apex_nx": (390, 420), "blur_sigma": 0.8}),
]


@pytest.mark.parametrize("case", range(len(DUAL_CASES)))
def test_dual_overall_and_overlap_angles(case):
    ip, op, inx, onx, extra = DUAL_CASES[case]
    img = ia.synthetic_dual(inner_deg=ip, outer_deg=op, inner_nx_deg=inx, outer_nx_deg=onx, seed=200 + case, **extra)
    m = ia.measure_dual(img)
    assert m.overall_scattering_angle_deg == pytest.approx(op + onx, abs=1.5)
    assert m.overlap_separation_deg == pytest.approx(ip + inx, abs=1.5)
    assert m.px.inner_edge_deg == pytest.approx(ip, abs=1.5)
    assert m.nx.inner_edge_deg == pytest.approx(inx, abs=1.5)
    assert m.px.outer_edge_deg == pytest.approx(op, abs=1.5)
    assert m.nx.outer_edge_deg == pytest.approx(onx, abs=1.5)
    # the px fan is on the image left
    assert m.px.apex_px[0] < m.split_x < m.nx.apex_px[0]
    assert m.overall_scattering_angle_deg == pytest.approx(m.px.outer_edge_deg + m.nx.outer_edge_deg)
    json.dumps(m.to_dict())


def test_dual_with_given_split_column():
    img = ia.synthetic_dual(inner_deg=0, outer_deg=35, seed=210)
    m = ia.measure_dual(img, split_x=320)
    assert m.split_x == 320
    assert m.overlap_separation_deg == pytest.approx(0.0, abs=1.5)
    assert m.overall_scattering_angle_deg == pytest.approx(70.0, abs=1.5)


def test_mirrored_single_disc_matches_a_symmetric_dual_image():
    single = ia.measure_fan(ia.synthetic_fan(inner_deg=-6, outer_deg=32, disc="px", seed=220), disc="px")
    mirrored = ia.mirror_single(single)
    assert mirrored == {"overall_scattering_angle_deg": pytest.approx(2 * single.outer_edge_deg),
                        "overlap_separation_deg": pytest.approx(2 * single.inner_edge_deg)}
    dual = ia.measure_dual(ia.synthetic_dual(inner_deg=-6, outer_deg=32, seed=221))
    assert mirrored["overall_scattering_angle_deg"] == pytest.approx(dual.overall_scattering_angle_deg, abs=1.5)
    assert mirrored["overlap_separation_deg"] == pytest.approx(dual.overlap_separation_deg, abs=1.5)
    assert mirrored["overlap_separation_deg"] < 0  # the mirrored streams overlap


# ---------------------------------------------------------------------------
# particle cross-check
# ---------------------------------------------------------------------------


def _ray_points(apex, theta_deg, radii):
    t = np.radians(theta_deg)
    return np.column_stack([apex[0] + radii * np.sin(t), apex[1] - radii * np.cos(t)])


def test_edge_angles_from_points_exact_on_hand_made_points():
    apex = (100.0, 200.0)
    r = np.arange(1.0, 51.0)
    # image angles: left edge -25 deg, right edge +10 deg; interior dots between
    rng = np.random.default_rng(0)
    interior = _ray_points(apex, rng.uniform(-25, 10, 100), rng.uniform(5, 50, 100))
    pts = np.vstack([_ray_points(apex, -25.0, r), _ray_points(apex, 10.0, r), interior])
    inner, outer = ia.edge_angles_from_points(pts, apex_xy=apex, disc="px")
    # px: right edge (nearer the central plane) is inner, leaning left is positive
    assert inner == pytest.approx(-10.0, abs=1e-9)
    assert outer == pytest.approx(25.0, abs=1e-9)
    inner, outer = ia.edge_angles_from_points(pts, apex_xy=apex, disc="nx")
    assert inner == pytest.approx(-25.0, abs=1e-9)
    assert outer == pytest.approx(10.0, abs=1e-9)
    # min / max with q = 0 / 1, edges given by single extreme points only
    few = np.vstack([interior, _ray_points(apex, -30.0, np.array([20.0])), _ray_points(apex, 15.0, np.array([7.0]))])
    inner, outer = ia.edge_angles_from_points(few, apex_xy=apex, disc="px", lower_q=0.0, upper_q=1.0)
    assert (inner, outer) == (pytest.approx(-15.0, abs=1e-9), pytest.approx(30.0, abs=1e-9))


def test_edge_angles_from_points_v_grows_downward():
    # A point straight above the apex in the image has smaller v: angle 0.
    inner, outer = ia.edge_angles_from_points(np.array([[10.0, 0.0], [20.0, 0.0]]), apex_xy=(10.0, 10.0),
                                              disc="nx", lower_q=0.0, upper_q=1.0)
    assert inner == pytest.approx(0.0) and outer == pytest.approx(45.0)


def test_edge_angles_from_points_agree_with_the_image_pipeline():
    rng = np.random.default_rng(1)
    th = np.radians(rng.uniform(-30, 12, 5000))  # px: inner -12, outer 30
    r = rng.uniform(10, 300, 5000)
    pts = np.column_stack([320 + r * np.sin(th), 420 - r * np.cos(th)])
    inner, outer = ia.edge_angles_from_points(pts, apex_xy=(320, 420), disc="px")
    assert inner == pytest.approx(-12.0, abs=0.6) and outer == pytest.approx(30.0, abs=0.6)


def test_edge_angles_from_points_rejects_bad_input():
    pts = np.array([[0.0, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError):
        ia.edge_angles_from_points(pts, apex_xy=(5, 5), disc="up")
    with pytest.raises(ValueError):
        ia.edge_angles_from_points(pts, apex_xy=(5, 5), disc="px", lower_q=0.6, upper_q=0.4)
    with pytest.raises(ValueError):
        ia.edge_angles_from_points(np.zeros((3, 3)), apex_xy=(5, 5), disc="px")
    with pytest.raises(ValueError):
        ia.edge_angles_from_points(np.array([[5.0, 5.0]]), apex_xy=(5, 5), disc="px")


# ---------------------------------------------------------------------------
# failures
# ---------------------------------------------------------------------------


def _noise(kind):
    rng = np.random.default_rng(11)
    if kind == "gauss":
        return np.clip(rng.normal(128, 30, (480, 640)), 0, 255).astype(np.uint8)
    if kind == "uniform":
        return rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    if kind == "specks":
        return ((rng.random((480, 640)) < 0.01) * 255).astype(np.uint8)
    raise AssertionError(kind)


@pytest.mark.parametrize("image", [
    np.zeros((480, 640), np.uint8),
    np.full((480, 640, 3), 200, np.uint8),
    np.tile(np.linspace(0, 255, 640, dtype=np.float32), (480, 1)),  # lighting only
    "gauss", "uniform", "specks",
], ids=["black", "grey", "gradient", "gauss-noise", "uniform-noise", "scattered-specks"])
def test_no_stream_raises(image):
    img = _noise(image) if isinstance(image, str) else image
    with pytest.raises(ia.ImageAnalysisError):
        ia.measure_fan(img)
    with pytest.raises(ia.ImageAnalysisError):
        ia.measure_dual(img)


@pytest.fixture(scope="module")
def fan_image():
    return ia.synthetic_fan(inner_deg=-10, outer_deg=25, disc="px", seed=12, noise_sigma=5)


@pytest.mark.parametrize("roi,match", [
    ((300, 10, 330, 40), "no stream|too few"),      # a small empty corner of a good image
    ((250, 300, 290, 340), "too few foreground"),   # a small piece of the stream's edge
    ((310, 395, 335, 425), "no stream|too few"),    # inside the dense core: nothing stands out
    ((0, 0, 10, 10), "too small"),
    ((600, 0, 700, 100), "reaches beyond the 640x480 image"),  # partly outside
    ((-5, 0, 100, 100), "reaches beyond the 640x480 image"),
    ((700, 0, 800, 100), "lies outside the 640x480 image"),
    ((100, 100, 100, 200), "empty"),
])
def test_bad_regions_raise(fan_image, roi, match):
    with pytest.raises(ia.ImageAnalysisError, match=match):
        ia.measure_fan(fan_image, roi=roi)


def test_unreadable_files_raise(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"this is not a png")
    with pytest.raises(ia.ImageAnalysisError, match="cannot read"):
        ia.load_image(bad)
    with pytest.raises(ia.ImageAnalysisError, match="no such file"):
        ia.load_image(tmp_path / "missing.png")
    with pytest.raises(ia.ImageAnalysisError, match="not a regular file"):  # it exists: not "no such file"
        ia.load_image(tmp_path)


def test_bad_arguments_raise_value_error(fan_image):
    with pytest.raises(ValueError):
        ia.measure_fan(fan_image, disc="left")
    with pytest.raises(ValueError):
        ia.measure_fan(np.zeros((4, 4, 4, 4)))
    with pytest.raises(ValueError):
        ia.synthetic_fan(inner_deg=30, outer_deg=10)
    with pytest.raises(ValueError):
        ia.draw_overlay(fan_image, {"inner_edge_deg": 1})


# ---------------------------------------------------------------------------
# preprocessing pieces and overlay
# ---------------------------------------------------------------------------


def test_background_removal_flattens_uneven_lighting():
    img = ia.synthetic_fan(inner_deg=0, outer_deg=30, seed=13, lighting_gradient=0.6, n_dots=500)
    gray = ia.to_gray(img)
    res = ia.remove_background(gray)
    dots = ia.to_gray(ia.synthetic_fan(inner_deg=0, outer_deg=30, seed=13, n_dots=500)) > 60
    # Background corners differ by tens of grey levels before and by ~1 after.
    bg = ~cv2.dilate(dots.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.ptp([gray[:40, :40][bg[:40, :40]].mean(), gray[-40:, -40:][bg[-40:, -40:]].mean()]) > 20
    assert np.ptp([res[:40, :40][bg[:40, :40]].mean(), res[-40:, -40:][bg[-40:, -40:]].mean()]) < 3


def test_stray_dots_do_not_reach_the_stream_region():
    clean_img = ia.synthetic_fan(inner_deg=-10, outer_deg=25, seed=14)
    stray_img = ia.synthetic_fan(inner_deg=-10, outer_deg=25, seed=14, stray_dots=80)
    clean, noisy = ia.preprocess(clean_img), ia.preprocess(stray_img)
    raw = ia.threshold_foreground(ia.remove_background(noisy.gray))[0]
    outside = ~cv2.dilate(clean.closed.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert (raw & outside).sum() > 1000  # the strays were there
    assert (noisy.foreground & outside).sum() < 0.8 * (raw & outside).sum()  # isolated ones removed
    assert (noisy.foreground & clean.foreground).sum() > 0.98 * clean.foreground.sum()  # stream kept
    a, b = ia.measure_fan(clean_img), ia.measure_fan(stray_img)
    assert b.n_foreground_px == pytest.approx(a.n_foreground_px, rel=0.05)
    assert b.inner_edge_deg == pytest.approx(a.inner_edge_deg, abs=0.5)
    assert b.outer_edge_deg == pytest.approx(a.outer_edge_deg, abs=0.5)


# Cases 16 and 18 of tools/bench_image_analysis.py's make_cases(20, 2024): a
# dense, bright core wider than local_background's disc.  Subtracted as scene,
# the core left two thin sheets whose edges were 9 deg off (refused); the
# smooth-background hypothesis measures them.
DENSE_CORE_CASES = [
    dict(inner_deg=-2.2587552200682808, outer_deg=45.02493170133911, disc="nx", n_dots=4960,
         density_falloff=1.1426883948517361, noise_sigma=16.66913510815129, blur_sigma=0.0315276586987302,
         lighting_gradient=0.5382897085694569, stray_dots=0, dot_radius_px=2.814929872890745, dark_dots=False,
         apex=(330, 430), seed=2024016),
    dict(inner_deg=12.636939636667485, outer_deg=40.41255684121955, disc="nx", n_dots=3933,
         density_falloff=1.1710462459277347, noise_sigma=19.746687937984483, blur_sigma=1.2189592279962254,
         lighting_gradient=0.5922001975642978, stray_dots=120, dot_radius_px=2.927051774958122, dark_dots=True,
         apex=(318, 409), seed=2024018),
]


@pytest.mark.parametrize("case", DENSE_CORE_CASES, ids=["bench16", "bench18"])
def test_a_dense_core_wider_than_the_scene_disc_is_measured(case):
    m = ia.measure_fan(ia.synthetic_fan(**case), disc=case["disc"])
    assert m.inner_edge_deg == pytest.approx(case["inner_deg"], abs=1.5)
    assert m.outer_edge_deg == pytest.approx(case["outer_deg"], abs=1.5)


def test_dot_spacing_grows_with_sparser_dots():
    dense = ia.estimate_dot_spacing(ia.preprocess(ia.synthetic_fan(inner_deg=0, outer_deg=40, seed=15,
                                                                   n_dots=3000)).foreground)
    sparse = ia.estimate_dot_spacing(ia.preprocess(ia.synthetic_fan(inner_deg=0, outer_deg=40, seed=15,
                                                                    n_dots=400)).foreground)
    assert sparse[0] > dense[0]


def test_overlay_draws_on_a_copy(fan_image):
    m = ia.measure_fan(fan_image)
    out = ia.draw_overlay(fan_image, m)
    assert out.shape == fan_image.shape and out.dtype == np.uint8
    assert np.count_nonzero(np.any(out != fan_image, axis=2)) > 500
    assert np.array_equal(fan_image, ia.synthetic_fan(inner_deg=-10, outer_deg=25, disc="px", seed=12,
                                                      noise_sigma=5))
    gray_out = ia.draw_overlay(cv2.cvtColor(fan_image, cv2.COLOR_BGR2GRAY), m)
    assert gray_out.shape == fan_image.shape


# ---------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------


def _run(argv):
    parser = argparse.ArgumentParser(prog="spreader-mj")
    angle_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["angle", *argv])
    return args.func(args)


def test_command_json_and_overlay(tmp_path, capsys, fan_image):
    path = tmp_path / "stream.png"
    cv2.imwrite(str(path), fan_image)
    assert _run([str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["inner_edge_deg"] == pytest.approx(-10, abs=1.0)
    assert out["outer_edge_deg"] == pytest.approx(25, abs=1.0)
    assert out["scattering_angle_deg"] == pytest.approx(35, abs=1.5)
    overlay = tmp_path / "stream_angles.png"
    assert out["overlay"] == str(overlay)
    written = cv2.imread(str(overlay))
    assert written is not None and written.shape == fan_image.shape


def test_command_lines_roi_apex_and_nx(tmp_path, capsys):
    path = tmp_path / "nx.png"
    cv2.imwrite(str(path), ia.synthetic_fan(inner_deg=5, outer_deg=40, disc="nx", seed=16))
    assert _run([str(path), "--disc", "nx", "--roi", "100,20,640,480", "--apex", "320,420"]) == 0
    text = capsys.readouterr().out
    values = {line.split()[0]: line.split()[1] for line in text.splitlines() if line.split()}
    assert float(values["inner_edge_deg"]) == pytest.approx(5, abs=1.0)
    assert float(values["outer_edge_deg"]) == pytest.approx(40, abs=1.0)
    assert (tmp_path / "nx_angles.png").is_file()


def test_command_dual(tmp_path, capsys):
    path = tmp_path / "dual.png"
    cv2.imwrite(str(path), ia.synthetic_dual(inner_deg=-5, outer_deg=30, seed=17))
    assert _run([str(path), "--disc", "dual", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["overall_scattering_angle_deg"] == pytest.approx(60, abs=1.5)
    assert out["overlap_separation_deg"] == pytest.approx(-10, abs=1.5)
    assert out["px"]["outer_edge_deg"] == pytest.approx(30, abs=1.5)
    assert out["nx"]["inner_edge_deg"] == pytest.approx(-5, abs=1.5)
    assert isinstance(out["scattering_angle_deg"], float)


@pytest.mark.parametrize("kind", ["blank", "noise", "unreadable", "missing", "tiny-roi", "roi-outside"])
def test_command_errors_return_2_without_numbers(tmp_path, capsys, fan_image, kind):
    path = tmp_path / "img.png"
    extra = []
    if kind == "blank":
        cv2.imwrite(str(path), np.zeros((240, 320), np.uint8))
    elif kind == "noise":
        cv2.imwrite(str(path), _noise("gauss"))
    elif kind == "unreadable":
        path.write_bytes(b"\x89PNG garbage")
    elif kind == "missing":
        path = tmp_path / "nothing_here.png"
    else:
        cv2.imwrite(str(path), fan_image)
        extra = ["--roi", "300,10,330,40"] if kind == "tiny-roi" else ["--roi", "0,0,900,100"]
    assert _run([str(path), "--json", *extra]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "error" in captured.err
    assert not (tmp_path / "img_angles.png").exists()


def test_command_through_the_cli(tmp_path, capsys, fan_image):
    path = tmp_path / "cli.png"
    cv2.imwrite(str(path), fan_image)
    assert main(["angle", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["disc"] == "px"
    assert main(["angle", str(tmp_path / "missing.png")]) == 2


# ---------------------------------------------------------------------------
# photo-like pictures (tools/photo_fans.py): the machine in the frame, uneven
# light, sensor noise, stray dots
# ---------------------------------------------------------------------------

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import photo_fans  # noqa: E402

PHOTO_FANS = [
    photo_fans.PhotoCase(name="px_narrow_sparse", disc="px", edges={"px": (-3.0, 16.0)}, n_dots=4200,
                         noise_sigma=12.0, seed=2026),
    photo_fans.PhotoCase(name="nx_wide", disc="nx", edges={"nx": (-20.0, 25.0)}, n_dots=3000, falloff=1.2,
                         noise_sigma=14.0, seed=7),
    photo_fans.PhotoCase(name="dual_dense", disc="dual", edges={"px": (-4.7, 45.2), "nx": (-6.2, 48.1)},
                         n_dots=7460, falloff=0.8, noise_sigma=5.0, seed=2031),
    photo_fans.PhotoCase(name="nx_leaning_in", disc="nx", edges={"nx": (-25.0, -5.0)}, n_dots=5000,
                         noise_sigma=8.0, seed=11),
]
# From the benchmark set: the hopper's top bar touches the stream (a solid
# joined to its merged core), and two streams that cross above the outlets.
_BENCH = {c.name: c for c in photo_fans.benchmark_cases(24)}
PHOTO_FANS += [_BENCH["fan04_nx"], _BENCH["fan23_dual"]]
PHOTO_REFUSALS = [photo_fans.PhotoCase(name=f"{k}_{d}", disc=d, kind=k, noise_sigma=14.0, seed=50 + i)
                  for i, (k, d) in enumerate([("empty", "px"), ("noise", "nx"), ("blob", "px"), ("empty", "dual")])]


def _measure_photo(img, disc):
    if disc == "dual":
        m = ia.measure_dual(img)
        return {"px": m.px, "nx": m.nx}
    return {disc: ia.measure_fan(img, disc=disc)}


@pytest.mark.parametrize("case", PHOTO_FANS, ids=lambda c: c.name)
def test_photo_like_fans_are_measured_within_target(case):
    img, truth = photo_fans.photo_fan(case)
    fans = _measure_photo(img, case.disc)
    for d, m in fans.items():
        t = truth["edges"][d]
        # The benchmark's worst-case target (tools/bench_image_analysis.py --photos).
        assert m.inner_edge_deg == pytest.approx(t["inner_edge_deg"], abs=2.5), (d, m.to_dict())
        assert m.outer_edge_deg == pytest.approx(t["outer_edge_deg"], abs=2.5), (d, m.to_dict())
        assert m.confidence >= ia.MIN_CONFIDENCE


@pytest.mark.parametrize("case", PHOTO_REFUSALS, ids=lambda c: c.name)
def test_photo_like_pictures_without_a_stream_are_refused(case, tmp_path, capsys):
    img, _ = photo_fans.photo_fan(case)
    with pytest.raises(ia.ImageAnalysisError):
        _measure_photo(img, case.disc)
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), img)
    ns = argparse.Namespace(image=str(path), disc=case.disc, roi=None, apex=None, json=False)
    assert angle_cmd.run_angle(ns) == 2
    out, err = capsys.readouterr()
    assert out == "" and "error" in err
    assert not (tmp_path / "photo_angles.png").exists()


def test_photo_generator_truth_follows_the_convention():
    # px on the image left leaning away = toward image left: its dots lie left of the apex.
    case = photo_fans.PhotoCase(name="t", disc="px", edges={"px": (20.0, 40.0)}, n_dots=3000, noise_sigma=0.0,
                                stray_dots=0, seed=3)
    img, truth = photo_fans.photo_fan(case)
    ax, ay = truth["apex_px"]["px"]
    pre = ia.preprocess(img)
    ys, xs = np.nonzero(pre.foreground & (np.arange(img.shape[0])[:, None] < ay - 50))
    assert np.median(xs) < ax - 50


def test_a_low_confidence_image_exits_non_zero(tmp_path, capsys):
    # A stream plain to see whose density fades out instead of stopping: it
    # has no edges to measure, so every edge fit is uncertain.
    case = photo_fans.PhotoCase(name="fuzzy", disc="px", kind="fuzzy", edges={"px": (-5.0, 30.0)},
                                noise_sigma=8.0, seed=0)
    img, _ = photo_fans.photo_fan(case)
    assert ia.measure_fan(img, disc="px", min_confidence=0.0).confidence < ia.MIN_CONFIDENCE
    path = tmp_path / "fuzzy.png"
    cv2.imwrite(str(path), img)
    for extra in ([], ["--json"]):
        assert main(["angle", str(path), *extra]) == 2
        out, err = capsys.readouterr()
        assert out == ""
        assert "not measured with confidence" in err
        assert "edge_deg" not in err and "scattering" not in err
    assert not (tmp_path / "fuzzy_angles.png").exists()
