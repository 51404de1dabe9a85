"""Scattering angles of a spreader stream measured from an image.

The study measured the scattering angle on photographs of the stream in the
air with OpenCV: (1) grayscale, (2) preprocessing, (3) Canny, (4) contours,
(5) straight-line fits of the stream's two edges, (6) angles.  This module
does the same, on our own renders or on photographs, and adds the refinements
that the measurements in ``shared/RERUN_OPENCV_NOTES.md`` showed were needed
to get within a degree of the truth:

* preprocessing decides accuracy: a robust large-scale background surface is
  subtracted (uneven lighting), the residual is blurred and thresholded at a
  noise-based level (median + k * MAD, never Otsu, which fails on sparse noisy
  frames), isolated stray dots are removed, and the dots are closed into one
  region with a kernel scaled to the *measured* gaps between dots (a fixed
  kernel fails on sparse far fields);
* the contour edges are fitted with ``cv2.fitLine(DIST_HUBER)`` (robust fits
  beat least squares by ~0.8 degrees);
* because the closed outline of a sparse stream sits inside the true edges,
  each edge is then refined with extreme quantiles (1 % / 99 %) of
  foreground-pixel angles about the apex, taken in radial bands, turned back
  into edge points and fitted by a line again; the apex is re-estimated as
  the two lines' intersection.
* that still leaves the edges rotated toward the axis by about half a degree
  each: where the stream is dense the outermost pixels reach a full dot
  radius beyond the edge, where it is sparse much less, and the density falls
  along the stream.  A last step models the envelope of overlapping dots
  (random centres inside the edge, a Boolean model) in thin slices across
  each edge and solves for the edge and the local density together, which
  removes most of that drift (see ``_envelope_edge_offsets``).
* the final edges come from the stream's angular coverage profile, ring by
  ring about the outlet (``_profile_edge_points``): the crossing of each
  edge, refined by fitting the Boolean model's density ramp where the mask
  is not saturated (``_ramp_model_edge``), one point per ring, and a robust
  line through the points.  Solid shapes (the machine, a glare), the image
  border and, in a two-disc image, the other fan are left out of the
  profile, and the scatter of the points gives each edge's standard error,
  from which the confidence is taken: a fan whose edges cannot be measured
  with confidence is refused (:class:`ImageAnalysisError`), never reported.

Two background hypotheses.  Behind a photographed stream there is a scene
(the machine's hopper, the ground): subtracting the local scene
(:func:`local_background`, a grey-level opening) measures the granules
against it, and without it the hopper becomes stream.  But the opening
cannot tell a scene from a merged stream core wider than its disc, which it
subtracts too: the rest of the stream is then two thin sheets, the edges are
refused (standard errors of 9-30 deg, honestly) or, in a milder case, pulled
toward the axis by a degree with no rise in the standard error.  So each
image is measured with the smooth surface as the only background and, where
that fit is refused or not sure, with the local scene subtracted as well;
the local-scene fit is kept only when it is clearly more confident
(``_best_hypothesis``), and the image is refused only when both are.

Every stage's angles are kept in the result (``contour_*``, ``quantile_*``)
so the study-style numbers can still be compared.

Conventions (SPEC section 2 and 4.3): the camera on the throw side looks along
-y; image vertical is world z (up in the image is up in the world) and image
RIGHT is world -x.  The stream rises from an apex (the outlet) and fans
upward.  For one disc the *inner* edge is the edge nearer the central plane
x = 0.  Each edge's angle is measured from the image vertical and is POSITIVE
when the edge leans away from the central plane.  For the ``px`` (+x) disc the
central plane is to the image right of its stream, so leaning away means
leaning toward image left; ``nx`` is the mirror case.  The scattering angle is
outer - inner.  Pixel coordinates are (x, y) = (column, row), y grows downward.

Internally an "image angle" theta is measured from image-up, positive toward
image right: theta = atan2(dx, -dy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = [
    "ImageAnalysisError",
    "MIN_CONFIDENCE",
    "EdgeLine",
    "FanMeasurement",
    "DualMeasurement",
    "Preprocessed",
    "load_image",
    "to_gray",
    "estimate_background",
    "remove_background",
    "noise_threshold",
    "threshold_foreground",
    "remove_stray_components",
    "estimate_dot_spacing",
    "close_stream",
    "stream_contour_points",
    "local_background",
    "solid_regions",
    "preprocess",
    "fit_edge_line",
    "edge_angles_from_points",
    "measure_fan",
    "measure_dual",
    "mirror_single",
    "draw_overlay",
    "synthetic_fan",
    "synthetic_dual",
]

DISCS = ("px", "nx")

# Below this many stream pixels the quantiles and line fits are dominated by a
# handful of dots; the study's photographs have tens of thousands.
MIN_FOREGROUND_PX = 200
# A region narrower than this cannot hold a fan plus the closing kernel.
MIN_REGION_SIDE_PX = 16
# Least share of the wedge between the fitted edges (within the fitted radii)
# that the closed stream must cover.
MIN_WEDGE_FILL = 0.5
# Below this confidence (see FanMeasurement) a fan is refused, not reported.
MIN_CONFIDENCE = math.exp(-1.5)
# Edge-angle standard error at which the confidence is 1/e.
CONFIDENCE_SE_DEG = 0.5
# At or above this confidence (edge SE <= 0.25 deg) the smooth-background fit
# is kept without measuring the local-scene hypothesis (see _best_hypothesis).
SURE_CONFIDENCE = math.exp(-0.5)
# How many times smaller the local-scene fit's standard error must be to be
# kept over the smooth-background fit.
SCENE_SE_FACTOR = 2.0
# Fewest rings about the outlet in which an edge must be found.
MIN_EDGE_POINTS = 5
# Rings this many times thinner, from nearer the outlet, for an edge hidden farther out.
NEAR_RING_FACTOR = 3
# Least ratio of the stream's dot density to its surroundings' (stray dots, noise).
MIN_CONTRAST = 4.0
# Quantile levels of the slice envelopes matched to the envelope model.
ENVELOPE_QUANTILES = (0.2, 0.7)


class ImageAnalysisError(ValueError):
    """The image cannot be measured: no stream, too few pixels, bad region or file."""


# ----------------------------------------------------------------------------
# result types
# ----------------------------------------------------------------------------


def _json_float(v: float) -> float | None:
    # NaN is not JSON; a stage that could not run is reported as null.
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class EdgeLine:
    """A fitted edge: a point on it and a unit direction pointing up the stream (pixels)."""

    point: tuple[float, float]
    direction: tuple[float, float]

    def to_dict(self) -> dict[str, list[float]]:
        return {"point": [float(v) for v in self.point], "direction": [float(v) for v in self.direction]}


@dataclass(frozen=True)
class FanMeasurement:
    """The two edges of one disc's stream and the angles derived from them.

    ``confidence`` in [0, 1] is ``exp(-SE / CONFIDENCE_SE_DEG)`` (0.5 deg),
    SE the larger, over the two edges, of the standard error of the final
    edge line's angle, from the scatter of its edge points (one per ring
    about the outlet) about the fitted line.  An edge that is hidden, cut or
    confused with something else gives scattered points (or too few: the fan
    is refused outright).  :func:`measure_fan` and :func:`measure_dual`
    refuse a fan below ``min_confidence`` (default :data:`MIN_CONFIDENCE` =
    exp(-1.5) = 0.22, i.e. SE > 0.75 deg): on the photo-like benchmark
    (``tools/bench_image_analysis.py --photos``) every fan measured at or
    above it was within 1.5 deg of the truth, while the fits refused below it
    were off by up to 7 deg.

    ``contour_inner_edge_deg`` / ``contour_outer_edge_deg`` are the
    study-style values (Canny -> contours -> Huber line fits),
    ``quantile_*`` those after the quantile refinement (NaN, null in JSON,
    where a stage could not run); the headline angles are the final ones.
    ``*_fit_residual_px`` are RMS perpendicular distances of the edge points
    of the last stage from the final edge lines.  ``dot_spacing_px`` is the
    measured centre-to-centre dot spacing, ``fan_length_px`` the 95th
    percentile distance of stream pixels from the apex.
    """

    disc: str
    inner_edge_deg: float
    outer_edge_deg: float
    scattering_angle_deg: float
    apex_px: tuple[float, float]
    inner_line: EdgeLine
    outer_line: EdgeLine
    inner_fit_residual_px: float
    outer_fit_residual_px: float
    confidence: float
    n_foreground_px: int
    contour_inner_edge_deg: float
    contour_outer_edge_deg: float
    quantile_inner_edge_deg: float
    quantile_outer_edge_deg: float
    fan_length_px: float
    dot_spacing_px: float

    @property
    def fit_residual_px(self) -> dict[str, float]:
        return {"inner": self.inner_fit_residual_px, "outer": self.outer_fit_residual_px}

    def to_dict(self) -> dict[str, Any]:
        return {
            "disc": self.disc,
            "inner_edge_deg": float(self.inner_edge_deg),
            "outer_edge_deg": float(self.outer_edge_deg),
            "scattering_angle_deg": float(self.scattering_angle_deg),
            "apex_px": [float(v) for v in self.apex_px],
            "inner_line": self.inner_line.to_dict(),
            "outer_line": self.outer_line.to_dict(),
            "fit_residual_px": {k: float(v) for k, v in self.fit_residual_px.items()},
            "confidence": float(self.confidence),
            "n_foreground_px": int(self.n_foreground_px),
            "contour_inner_edge_deg": _json_float(self.contour_inner_edge_deg),
            "contour_outer_edge_deg": _json_float(self.contour_outer_edge_deg),
            "quantile_inner_edge_deg": _json_float(self.quantile_inner_edge_deg),
            "quantile_outer_edge_deg": _json_float(self.quantile_outer_edge_deg),
            "fan_length_px": float(self.fan_length_px),
            "dot_spacing_px": float(self.dot_spacing_px),
        }


@dataclass(frozen=True)
class DualMeasurement:
    """Both discs' fans from one image, and the combined angles.

    overall_scattering_angle_deg = outer_px + outer_nx (angle between the two
    outer edges); overlap_separation_deg = inner_px + inner_nx (negative: the
    streams overlap by that angle, positive: they separate).
    """

    px: FanMeasurement
    nx: FanMeasurement
    overall_scattering_angle_deg: float
    overlap_separation_deg: float
    split_x: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "overall_scattering_angle_deg": float(self.overall_scattering_angle_deg),
            "overlap_separation_deg": float(self.overlap_separation_deg),
            "split_x": float(self.split_x),
            "px": self.px.to_dict(),
            "nx": self.nx.to_dict(),
        }


@dataclass(frozen=True)
class Preprocessed:
    """Intermediate products of :func:`preprocess` (all in region coordinates)."""

    gray: np.ndarray  # float32, 0..255 scale
    residual: np.ndarray  # float32, background removed, stream positive, blurred
    threshold: float
    foreground: np.ndarray  # bool, thresholded and cleaned of stray dots
    spacing_px: float  # centre-to-centre dot spacing
    dot_diameter_px: float
    closed: np.ndarray  # bool, foreground closed with a kernel scaled to the dot gaps
    excluded: np.ndarray  # bool, solid shapes (machine, glare, merged core) and their margin: not measured


# ----------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------


def _check_disc(disc: str) -> str:
    if disc not in DISCS:
        raise ValueError(f"disc must be one of {DISCS}, got {disc!r}")
    return disc


def _image_theta_deg(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(dx, -dy))


def _theta_direction(theta_deg: float) -> np.ndarray:
    t = math.radians(theta_deg)
    return np.array([math.sin(t), -math.cos(t)])


def _edges_to_disc_angles(theta_left: float, theta_right: float, disc: str) -> tuple[float, float]:
    """(inner, outer) edge angles from the image angles of the left and right edges."""
    if disc == "px":
        # Central plane on the image right: the right edge is inner, and
        # leaning away (toward image left) is negative theta.
        return -theta_right, -theta_left
    return theta_left, theta_right


def _disc_to_image_thetas(inner_deg: float, outer_deg: float, disc: str) -> tuple[float, float]:
    """(theta_left, theta_right) in image angles for given edge angles."""
    if disc == "px":
        return -outer_deg, -inner_deg
    return inner_deg, outer_deg


def _intersect(p1, d1, p2, d2, *, min_angle_deg: float = 2.0) -> np.ndarray | None:
    p1, d1, p2, d2 = (np.asarray(v, float) for v in (p1, d1, p2, d2))
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    # Nearly parallel edges give an intersection anywhere along them.
    if abs(cross) < math.sin(math.radians(min_angle_deg)):
        return None
    diff = p2 - p1
    t = (diff[0] * d2[1] - diff[1] * d2[0]) / cross
    return p1 + t * d1


def _check_fit_args(image, radial_range, n_bands, edge_quantile) -> np.ndarray:
    if len(radial_range) != 2 or not (0.0 <= radial_range[0] < radial_range[1] <= 1.0):
        raise ValueError(f"radial_range must satisfy 0 <= lo < hi <= 1, got {radial_range}")
    if not (0.0 < edge_quantile < 0.2):
        raise ValueError(f"edge_quantile must be in (0, 0.2), got {edge_quantile}")
    if n_bands < 3:
        raise ValueError("n_bands must be >= 3")
    arr = np.asarray(image)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise ValueError(f"image must be HxW or HxWxC, got shape {arr.shape}")
    return arr


def _validate_roi(roi, shape) -> tuple[int, int, int, int]:
    h, w = shape[:2]
    if roi is None:
        return 0, 0, w, h
    try:
        x0, y0, x1, y1 = (int(round(float(v))) for v in roi)
    except (TypeError, ValueError) as exc:
        raise ImageAnalysisError(f"roi must be four numbers (x0, y0, x1, y1), got {roi!r}") from exc
    if x1 <= x0 or y1 <= y0:
        raise ImageAnalysisError(f"roi {roi!r} is empty: need x1 > x0 and y1 > y0")
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        raise ImageAnalysisError(f"roi {roi!r} lies outside the {w}x{h} image")
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        raise ImageAnalysisError(f"roi {roi!r} reaches beyond the {w}x{h} image: it must lie within "
                                 f"0 <= x0 < x1 <= {w} and 0 <= y0 < y1 <= {h}")
    if x1 - x0 < MIN_REGION_SIDE_PX or y1 - y0 < MIN_REGION_SIDE_PX:
        raise ImageAnalysisError(
            f"roi {roi!r} is too small to hold a stream (sides must be >= {MIN_REGION_SIDE_PX} px)"
        )
    return x0, y0, x1, y1


# ----------------------------------------------------------------------------
# (1) loading and grayscale
# ----------------------------------------------------------------------------


def load_image(path) -> np.ndarray:
    """Read an image file as cv2 does (BGR uint8, or grayscale); ImageAnalysisError if unreadable."""
    p = Path(path)
    if not p.is_file():
        raise ImageAnalysisError(f"cannot read image {str(p)!r}: "
                                 f"{'not a regular file' if p.exists() else 'no such file'}")
    # IMREAD_UNCHANGED keeps 16-bit photographs at full depth.
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ImageAnalysisError(f"cannot read image {str(p)!r}: not an image format OpenCV can decode")
    return img


def to_gray(image) -> np.ndarray:
    """Grayscale float32 on a 0..255 scale from HxW, HxWx3 (BGR) or HxWx4 (BGRA) input.

    Float images whose maximum is <= 1 are taken to be on a 0..1 scale, so the
    noise and contrast floors below mean the same thing for every input type.
    """
    a = np.asarray(image)
    if a.ndim not in (2, 3) or a.size == 0:
        raise ValueError(f"image must be HxW or HxWxC, got shape {a.shape}")
    if a.ndim == 3:
        if a.shape[2] == 1:
            a = a[:, :, 0]
        elif a.shape[2] in (3, 4):
            a = a[:, :, :3]
        else:
            raise ValueError(f"image must have 1, 3 or 4 channels, got {a.shape[2]}")
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    if a.dtype == np.uint8:
        scale = 1.0
    elif a.dtype == np.uint16:
        scale = 255.0 / 65535.0
    elif np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer):
        af = a.astype(np.float32)
        if not np.all(np.isfinite(af)):
            raise ValueError("image contains NaN or infinite values")
        scale = 255.0 if float(af.max(initial=0.0)) <= 1.0 else 1.0
        a = af
    else:
        raise ValueError(f"unsupported image dtype {a.dtype}")
    a = a.astype(np.float32)
    if a.ndim == 3:
        # BGR weights as cv2.cvtColor uses them.
        a = 0.114 * a[:, :, 0] + 0.587 * a[:, :, 1] + 0.299 * a[:, :, 2]
    return np.ascontiguousarray(a * np.float32(scale), dtype=np.float32)


# ----------------------------------------------------------------------------
# (2) preprocessing
# ----------------------------------------------------------------------------


def _poly_terms(degree: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(degree + 1) for j in range(degree + 1 - i)]


def estimate_background(gray: np.ndarray, *, degree: int = 2, stride: int = 4, n_iter: int = 6,
                        clip_sigma: float = 2.5) -> np.ndarray:
    """Large-scale illumination as a low-order polynomial surface, fitted robustly.

    A median or opening filter would need a kernel larger than the dense core
    of the stream and then cannot follow a gradient; a smooth surface fitted
    with iterative sigma clipping ignores the stream (bright or dark) however
    large it is, as long as it covers less than about half the frame.
    """
    g = np.asarray(gray, dtype=np.float32)
    if g.ndim != 2:
        raise ValueError("gray must be a 2-D array")
    if degree < 0 or stride < 1 or n_iter < 1:
        raise ValueError("degree must be >= 0, stride and n_iter >= 1")
    h, w = g.shape
    terms = _poly_terms(degree)
    xn_full = np.linspace(-1.0, 1.0, w) if w > 1 else np.zeros(1)
    yn_full = np.linspace(-1.0, 1.0, h) if h > 1 else np.zeros(1)
    xs, ys = xn_full[::stride], yn_full[::stride]
    sub = g[::stride, ::stride].astype(np.float64)
    X, Y = np.meshgrid(xs, ys)
    A = np.stack([(X**i * Y**j).ravel() for i, j in terms], axis=-1)
    v = sub.ravel()
    keep = np.ones(v.size, bool)
    coef = np.zeros(len(terms))
    for _ in range(n_iter):
        if keep.sum() < len(terms) * 4:
            break
        Ak = A[keep]
        # Normal equations: 6 unknowns, well conditioned on [-1, 1] coordinates.
        coef = np.linalg.solve(Ak.T @ Ak + 1e-9 * np.eye(len(terms)), Ak.T @ v[keep])
        res = v - A @ coef
        med = np.median(res[keep])
        # Floor of half a grey level: a noiseless render has MAD = 0.
        sigma = max(1.4826 * np.median(np.abs(res[keep] - med)), 0.5)
        keep = np.abs(res - med) < clip_sigma * sigma
    # Separable evaluation on the full grid: sum_i x^i * (sum_j c_ij y^j).
    full = np.zeros((h, w), np.float32)
    xp = {i: (xn_full**i).astype(np.float32) for i in range(degree + 1)}
    for i in range(degree + 1):
        col = sum(c * yn_full**jj for c, (ii, jj) in zip(coef, terms) if ii == i)
        full += np.asarray(col, np.float32)[:, None] * xp[i][None, :]
    return full


def _robust_center_sigma(values: np.ndarray, *, n_iter: int = 4, clip: float = 3.0) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64).ravel()
    # A regular subsample is plenty for a median and keeps this cheap.
    if v.size > 60_000:
        v = v[:: v.size // 60_000 + 1]
    keep = np.ones(v.size, bool)
    med, sigma = 0.0, 0.0
    for _ in range(n_iter):
        med = float(np.median(v[keep]))
        sigma = float(1.4826 * np.median(np.abs(v[keep] - med)))
        if sigma <= 0:
            break
        keep = np.abs(v - med) < clip * sigma
    return med, sigma


def remove_background(gray: np.ndarray, *, polarity: str = "auto", degree: int = 2,
                      k: float = 4.0) -> np.ndarray:
    """Gray minus its background surface, signed so that the stream is positive.

    polarity: "bright" (stream brighter than background, like our renders),
    "dark" (dark particles against sky) or "auto", which takes the sign whose
    tail beyond k noise sigmas carries more signal.
    """
    if polarity not in ("auto", "bright", "dark"):
        raise ValueError(f"polarity must be 'auto', 'bright' or 'dark', got {polarity!r}")
    g = np.asarray(gray, dtype=np.float32)
    res = g - estimate_background(g, degree=degree)
    if polarity == "dark":
        return -res
    if polarity == "bright":
        return res
    med, sigma = _robust_center_sigma(res)
    t = k * max(sigma, 0.5)
    up = np.clip(res - med - t, 0, None).sum()
    down = np.clip(med - res - t, 0, None).sum()
    return res if up >= down else -res


def noise_threshold(residual: np.ndarray, *, k: float = 4.0, min_contrast: float = 8.0) -> float:
    """median + k * (1.4826 * MAD) of the residual, sigma-clipped so the stream does not inflate it.

    ``min_contrast`` (grey levels on the 0..255 scale) keeps a noiseless
    render from being thresholded at the quantisation level, where blur tails
    and background-fit ripples would become foreground.
    """
    if k <= 0:
        raise ValueError("k must be positive")
    med, sigma = _robust_center_sigma(residual)
    return float(max(med + k * sigma, med + min_contrast))


def threshold_foreground(residual: np.ndarray, *, k: float = 4.0, blur_sigma: float = 1.0,
                         min_contrast: float = 8.0) -> tuple[np.ndarray, float, np.ndarray]:
    """Blur the residual (averages pixel noise over a dot) and threshold it at a noise-based level.

    Returns (mask, threshold, blurred residual).
    """
    r = np.asarray(residual, dtype=np.float32)
    if blur_sigma > 0:
        r = cv2.GaussianBlur(r, (0, 0), blur_sigma)
    t = noise_threshold(r, k=k, min_contrast=min_contrast)
    return r > t, t, r


def _component_gaps(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Label the mask's components and measure each one's gap to its nearest neighbour.

    Returns (labels, areas, gaps) with label 0 the background and
    areas[i] / gaps[i] for label i (index 0 unused).  The gap is found from
    the Voronoi partition of the distance transform: where two components'
    cells touch, the two distances add up to the edge-to-edge gap.  Unlike
    centroid distances it sees the merged dense core as a neighbour.
    """
    m = np.asarray(mask, dtype=bool)
    inv = (~m).astype(np.uint8)
    dist, vor = cv2.distanceTransformWithLabels(inv, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_CCOMP)
    n = int(vor.max()) + 1
    areas = np.bincount(vor[m], minlength=n).astype(np.int64)
    gaps = np.full(n, np.inf)
    for a, b, da, db in (
        (vor[:, :-1], vor[:, 1:], dist[:, :-1], dist[:, 1:]),
        (vor[:-1, :], vor[1:, :], dist[:-1, :], dist[1:, :]),
    ):
        diff = a != b
        g = (da[diff] + db[diff]).astype(np.float64)
        np.minimum.at(gaps, a[diff], g)
        np.minimum.at(gaps, b[diff], g)
    labels = np.where(m, vor, 0)
    return labels, areas, gaps


def _weighted_percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    order = np.argsort(values)
    v, w = values[order], weights[order].astype(np.float64)
    c = np.cumsum(w)
    return float(v[min(np.searchsorted(c, q / 100.0 * c[-1]), v.size - 1)])


def _dot_stats(mask: np.ndarray, *, min_area: int):
    """Components (area >= min_area) with their gaps; merged cores (many dots' area) get gap 0.

    Returns (labels, areas, ids, gaps_of_ids, big_of_ids, dot_diameter).
    """
    labels, areas, gaps = _component_gaps(mask)
    ids = np.flatnonzero(areas >= min_area)
    ids = ids[ids > 0]
    if ids.size == 0:
        return labels, areas, ids, np.zeros(0), np.zeros(0, bool), 3.0
    # Dot size from the typical component (the smallest when there are only a
    # few, which may be merged fans); a "dot" larger than a twentieth of the
    # frame is a merged stream, and a small default stands in.
    typical_area = float(np.median(areas[ids])) if ids.size >= 5 else float(areas[ids].min())
    d_eq = 2.0 * math.sqrt(typical_area / math.pi)
    if d_eq > min(mask.shape) / 20.0:
        d_eq = 3.0
    big = areas[ids] > 20 * (math.pi * d_eq**2 / 4.0)
    g = np.where(np.isfinite(gaps[ids]), gaps[ids], float(max(mask.shape)))
    # A merged core is dense stream with no gaps inside, whatever its
    # distance to the next blob.
    g = np.where(big, 0.0, g)
    return labels, areas, ids, g, big, d_eq


def _typical_gap(areas: np.ndarray, gaps: np.ndarray, percentile: float) -> float:
    # Pixel-weighted: stray dots are a minority of the foreground pixels even
    # when they outnumber the stream's separate dots (dense core merged).
    if gaps.size == 0:
        return 0.0
    return _weighted_percentile(gaps, areas, percentile)


def remove_stray_components(mask: np.ndarray, *, min_area: int = 3, isolation_factor: float = 4.0) -> np.ndarray:
    """Drop specks smaller than ``min_area`` and dots that stand isolated from the rest.

    A dot is isolated when the gap to its nearest neighbour exceeds
    ``isolation_factor`` times max(typical gap, dot diameter), the typical gap
    being the pixel-weighted median.  Stray dots in a photograph are the same
    size as stream dots, so area alone cannot separate them; the stream's dots
    have close neighbours even in the sparse far field.
    """
    m = np.asarray(mask, dtype=bool)
    labels, areas, ids, gaps, big, d_eq = _dot_stats(m, min_area=min_area)
    keep = np.zeros(areas.size, bool)
    keep[ids] = True
    typical = _typical_gap(areas[ids], gaps, 50.0)
    keep[ids[(gaps > isolation_factor * max(typical, d_eq)) & ~big]] = False
    keep[0] = False
    return keep[labels]


def estimate_dot_spacing(mask: np.ndarray, *, percentile: float = 50.0, min_area: int = 3) -> tuple[float, float]:
    """(centre-to-centre dot spacing, dot diameter) of the stream in pixels.

    The spacing is a dot diameter plus the pixel-weighted ``percentile`` of
    the gaps between neighbouring dots, merged cores counting as gap 0.  The
    weighting keeps stray dots (a small share of the foreground pixels) from
    inflating it into a closing kernel that would swallow them.
    """
    m = np.asarray(mask, dtype=bool)
    labels, areas, ids, gaps, big, d_eq = _dot_stats(m, min_area=min_area)
    if ids.size < 3:
        return float(d_eq), float(d_eq)
    return float(d_eq + _typical_gap(areas[ids], gaps, percentile)), float(d_eq)


def close_stream(mask: np.ndarray, *, spacing_px: float, dot_diameter_px: float, factor: float = 1.5) -> np.ndarray:
    """Morphological closing whose elliptical kernel bridges ``factor`` times the gap between dots.

    The gap (spacing - diameter) is what the closing must span; a kernel
    scaled to the centre spacing would also bridge the (smaller) gaps
    between large stray dots.
    """
    m = np.asarray(mask, dtype=bool)
    if spacing_px <= 0 or dot_diameter_px <= 0:
        raise ValueError("spacing_px and dot_diameter_px must be positive")
    gap = max(spacing_px - dot_diameter_px, 0.0)
    ksize = int(round(factor * gap + 3)) | 1
    ksize = int(np.clip(ksize, 3, max(3, (min(m.shape) // 4) | 1)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (ksize, ksize))
    # Pad so the erosion half of the closing does not eat the region at the border.
    pad = ksize
    padded = cv2.copyMakeBorder(m.astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    closed = cv2.morphologyEx(padded, cv2.MORPH_CLOSE, kernel)
    return closed[pad:-pad, pad:-pad].astype(bool)


def local_background(residual: np.ndarray, *, size_px: int) -> np.ndarray:
    """The scene behind the granules: a grey-level opening of the (noise-blurred) residual.

    An opening with a disc of ``size_px`` removes every bright feature
    narrower than the disc (granules, and the gaps between them in all but a
    merged core) and keeps larger shapes at their own level: the machine's
    hopper and chassis, the ground, a sky edge.  Subtracting it measures the
    granules that pass in front of the machine against the machine, which a
    smooth surface cannot (a photograph's hopper is a sharp-edged grey shape
    right behind the stream).  It is taken on the unblurred residual: a blur
    would fill the narrow gaps of a dense core, which would then be kept as
    background.  The sensor noise lowers it by about two noise sigmas
    everywhere alike, which the median-based threshold absorbs.
    """
    r = np.asarray(residual, dtype=np.float32)
    if size_px < 3:
        raise ValueError(f"size_px must be >= 3, got {size_px}")
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size_px | 1, size_px | 1))
    pad = size_px
    padded = cv2.copyMakeBorder(r, pad, pad, pad, pad, cv2.BORDER_REFLECT)
    return cv2.morphologyEx(padded, cv2.MORPH_OPEN, kernel)[pad:-pad, pad:-pad]


def solid_regions(residual: np.ndarray, mask: np.ndarray, *, level: np.ndarray, window_px: int = 5,
                  min_area_px: int = 80, margin_px: int = 4) -> np.ndarray:
    """Foreground that is smooth, not granular, and not as bright as the granules: the machine, a glare.

    Granules have texture at their own scale (dots of different brightness
    with gaps between them); a disc, a blade, a frame bar or a glare is flat
    up to the sensor noise.  A foreground pixel is smooth where the
    residual's standard deviation over a ``window_px`` square is below twice
    the image's noise sigma (plus 2 grey levels for noiseless renders).  A
    stream so dense that its dots merged is smooth too, but it keeps the
    granules' own brightness: a smooth pixel is stream when its ``level``
    (the image above the smooth lighting, stream positive; averaged over the
    window) reaches three quarters of the granular pixels' 90th percentile.
    Judged pixel by pixel, a machine part that touches the merged core is
    not taken for stream with it.  The other smooth patches of
    ``min_area_px`` or more are returned, grown by ``margin_px`` so that the
    edge points next to them are dropped with the region boundary
    (``_away_from_boundary``).
    """
    r = np.asarray(residual, dtype=np.float32)
    m = np.asarray(mask, dtype=bool)
    _, sigma = _robust_center_sigma(r)
    mean = cv2.boxFilter(r, -1, (window_px, window_px))
    var = cv2.boxFilter(r * r, -1, (window_px, window_px)) - mean * mean
    flat = m & (var < (2.0 * sigma + 2.0) ** 2)
    granular_px = m & ~flat
    lv = cv2.boxFilter(np.asarray(level, dtype=np.float32), -1, (window_px, window_px))
    peak = float(np.percentile(lv[granular_px], 90)) if granular_px.any() else float("inf")
    dim = flat & (lv < 0.75 * peak)
    # A 3 x 3 opening drops the odd flat pixel inside a dot.
    dim = cv2.morphologyEx(dim.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dim, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_area_px)
    big = big[big > 0]
    if big.size == 0:
        return np.zeros(m.shape, bool)
    return cv2.dilate(np.isin(labels, big).astype(np.uint8), grow).astype(bool)


def preprocess(image, *, polarity: str = "auto", k: float = 4.0, blur_sigma: float = 1.0,
               min_contrast: float = 8.0, background_degree: int = 2, local_scene: bool = True) -> Preprocessed:
    """Steps (1)-(2): grayscale, background removal, blur, noise threshold, solids, stray removal, closing.

    The background is the smooth surface (uneven light) and then, with
    ``local_scene``, the local scene (:func:`local_background`, a disc of a
    tenth of the smaller image side); solid shapes (:func:`solid_regions`)
    are taken out of the foreground and marked ``excluded``, so that neither
    the machine nor a glare is measured as stream.  ``local_scene=False`` is
    the other background hypothesis of :func:`measure_fan`: nothing but the
    smooth surface behind the stream, so that a merged core wider than the
    disc is kept as stream.
    """
    gray = to_gray(image)
    lit = remove_background(gray, polarity=polarity, degree=background_degree, k=k)
    residual = lit - local_background(lit, size_px=max(15, min(gray.shape) // 10)) if local_scene else lit
    raw, t, blurred = threshold_foreground(residual, k=k, blur_sigma=blur_sigma, min_contrast=min_contrast)
    excluded = solid_regions(residual, raw, level=lit)
    fg = remove_stray_components(raw & ~excluded)
    spacing, diameter = estimate_dot_spacing(fg)
    closed = close_stream(fg, spacing_px=spacing, dot_diameter_px=diameter) if fg.any() else fg.copy()
    return Preprocessed(gray=gray, residual=blurred, threshold=t, foreground=fg,
                        spacing_px=spacing, dot_diameter_px=diameter, closed=closed, excluded=excluded)


# ----------------------------------------------------------------------------
# (3)-(5) Canny, contours, line fits
# ----------------------------------------------------------------------------


def stream_contour_points(region_mask: np.ndarray) -> np.ndarray:
    """Canny edges of the closed stream mask, then cv2.findContours; all contour points as (N, 2) x, y."""
    m = np.asarray(region_mask, dtype=bool).astype(np.uint8) * 255
    # On a clean binary mask the thresholds barely matter (the notes); Canny
    # is kept because it is the study's step.
    edges = cv2.Canny(m, 50, 150)
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), float)
    return np.concatenate([c.reshape(-1, 2) for c in contours]).astype(float)


def fit_edge_line(points_xy) -> tuple[np.ndarray, np.ndarray, float]:
    """cv2.fitLine with DIST_HUBER; returns (point, unit direction pointing up the image, RMS residual px)."""
    p = np.asarray(points_xy, dtype=np.float32).reshape(-1, 2)
    if p.shape[0] < 2:
        raise ValueError("need at least two points to fit a line")
    vx, vy, x0, y0 = cv2.fitLine(p, cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
    d = np.array([vx, vy], float)
    d /= np.linalg.norm(d)
    if d[1] > 0:  # point up the stream (toward smaller y)
        d = -d
    c = np.array([x0, y0], float)
    rel = p - c
    resid = rel[:, 0] * d[1] - rel[:, 1] * d[0]
    return c, d, float(np.sqrt(np.mean(resid**2)))


# ----------------------------------------------------------------------------
# (6) angles
# ----------------------------------------------------------------------------


def edge_angles_from_points(points_xy, *, apex_xy, disc: str, lower_q: float = 0.01,
                            upper_q: float = 0.99) -> tuple[float, float]:
    """(inner_deg, outer_deg) from point positions (u, v) in pixels about an apex pixel.

    The edges are the ``lower_q`` / ``upper_q`` quantiles of the points' angles
    about the apex (measured from image-up; v grows downward), converted with
    the same sign convention as :func:`measure_fan`.  Meant for projected
    simulated particles, where quantiles of exact positions need no image
    processing.  Points at the apex itself have no direction and are ignored.
    """
    _check_disc(disc)
    if not (0.0 <= lower_q < upper_q <= 1.0):
        raise ValueError(f"need 0 <= lower_q < upper_q <= 1, got {lower_q}, {upper_q}")
    p = np.asarray(points_xy, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points_xy must be (N, 2), got shape {p.shape}")
    a = np.asarray(apex_xy, dtype=float).reshape(2)
    d = p - a
    d = d[np.hypot(d[:, 0], d[:, 1]) > 1e-9]
    if d.shape[0] < 2:
        raise ValueError("need at least two points away from the apex")
    th = _image_theta_deg(d[:, 0], d[:, 1])
    lo, hi = np.quantile(th, [lower_q, upper_q])
    return _edges_to_disc_angles(float(lo), float(hi), disc)


def _polar(xy: np.ndarray, apex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = xy - apex
    return np.hypot(d[:, 0], d[:, 1]), _image_theta_deg(d[:, 0], d[:, 1])


def _quantile_edge_points(fg_xy, apex, *, r_lo, r_hi, n_bands, q, theta_window, min_px=30, q_inner=0.3):
    """Per radial band about the apex, the q / 1-q angle quantiles of the stream pixels, as edge points.

    The q-quantile of a uniform angular spread lies q * width inside the edge;
    extrapolating the CDF from the q_inner quantile back to 0 removes that
    (exact for a uniform spread, a partial correction for a tapering one).
    Returns (left points, right points), each (n, 2).
    """
    r, th = _polar(fg_xy, apex)
    sel = (r >= r_lo) & (r <= r_hi) & (th >= theta_window[0]) & (th <= theta_window[1])
    r, th = r[sel], th[sel]
    left, right = [], []
    edges = np.linspace(r_lo, r_hi, n_bands + 1)
    band = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, n_bands - 1)
    for b in range(n_bands):
        in_b = band == b
        if np.count_nonzero(in_b) < min_px:
            continue
        tb = th[in_b]
        ql, ql2, qh2, qh = np.quantile(tb, [q, q_inner, 1.0 - q_inner, 1.0 - q])
        ql -= q * (ql2 - ql) / (q_inner - q)
        qh += q * (qh - qh2) / (q_inner - q)
        rm = float(np.median(r[in_b]))
        left.append(apex + rm * _theta_direction(ql))
        right.append(apex + rm * _theta_direction(qh))
    return np.array(left).reshape(-1, 2), np.array(right).reshape(-1, 2)


def _unit_cover_area(y: np.ndarray) -> np.ndarray:
    """Area (unit dot radius) of the dot centres whose dots would reach beyond height y in a slice.

    Centres fill the half-plane below the edge (height 0).  Above the edge
    (0 < y < 1) only a disc segment of centres reaches; below it (y <= 0)
    a strip 2 wide from y up to the edge plus a half disc.
    """
    y = np.asarray(y, dtype=float)
    yc = np.clip(y, 0.0, 1.0)
    seg = np.arccos(yc) - yc * np.sqrt(1.0 - yc * yc)
    return np.where(y <= 0.0, np.pi / 2.0 - 2.0 * y, seg)


def _envelope_edge_offsets(xa: np.ndarray, xb: np.ndarray, *, a: float, b: float, rho: float) -> np.ndarray:
    """Edge positions from the a- and b-quantiles (a < b) of the slice envelopes.

    Boolean model: dots of radius rho with Poisson centres inside the edge.
    The outermost stream pixel X of a thin slice across the edge then has
    P(X <= x) = exp(-lambda rho^2 S((x - e) / rho)), S = _unit_cover_area.
    Two quantiles fix both the unknown density lambda and the edge e, so the
    estimate does not drift outward where the stream is dense (the envelope
    of many dots reaches a full dot radius beyond the edge) and inward where
    it is sparse, which is what rotates the fitted edges toward the axis.
    """
    ratio = math.log(1.0 / a) / math.log(1.0 / b)
    gap = (np.asarray(xb, float) - np.asarray(xa, float)) / rho
    lo = np.full(gap.shape, -60.0)
    hi = np.ones(gap.shape)
    # S(y - gap) / S(y) rises monotonically from 1 (y -> -inf) to inf (y -> 1).
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        r = _unit_cover_area(mid - gap) / np.maximum(_unit_cover_area(mid), 1e-12)
        up = r > ratio
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    return np.asarray(xb, float) - rho * 0.5 * (lo + hi)


def _envelope_edge_points(fg_xy, *, origin, direction, outward, t_lo, t_hi, n_bands, rho, reach,
                          q_a=None, q_b=None, min_slices=6):
    """Edge points of one edge from the envelope of the stream pixels in 1-px slices across it.

    origin / direction: the current estimate of the edge line (direction up
    the stream), outward: its unit normal pointing out of the stream.
    Pixels more than ``reach`` outside the current line are ignored (stray
    dots attached to the stream).  Slices without any pixel are censored.
    """
    q_a, q_b = ENVELOPE_QUANTILES if q_a is None else (q_a, q_b)
    rel = fg_xy - origin
    t = rel @ direction
    u = rel @ outward
    sel = (t >= t_lo) & (t < t_hi) & (u < reach)
    t, u = t[sel], u[sel]
    n_sl = int(math.ceil(t_hi - t_lo))
    if n_sl < n_bands * min_slices or t.size == 0:
        return np.zeros((0, 2))
    si = np.minimum((t - t_lo).astype(int), n_sl - 1)
    env = np.full(n_sl, -np.inf)
    np.maximum.at(env, si, u)
    band = np.arange(n_sl) * n_bands // n_sl
    xa, xb, tm = [], [], []
    for b in range(n_bands):
        e = env[band == b]
        if e.size < min_slices:
            continue
        va, vb = np.quantile(np.where(np.isfinite(e), e, -1e9), [q_a, q_b])
        # Too many empty slices: the band is too sparse for the model.
        if va < -1e8:
            continue
        xa.append(va)
        xb.append(vb)
        tm.append(t_lo + (np.flatnonzero(band == b).mean() + 0.5))
    if not xa:
        return np.zeros((0, 2))
    e = _envelope_edge_offsets(np.array(xa), np.array(xb), a=q_a, b=q_b, rho=rho)
    tm = np.array(tm)
    return origin + tm[:, None] * direction + e[:, None] * outward


PROFILE_BIN_DEG = 0.25
# A crossing counts once the profile stays below the level for this long outward.
PROFILE_HOLD_DEG = 3.0


def _profile_edge_points(fg: np.ndarray, valid: np.ndarray, apex: np.ndarray, *, theta_l: float, theta_r: float,
                         r_lo: float, r_hi: float, n_bands: int, rho: float):
    """Edge points from the angular coverage profile of the stream, ring by ring about the apex.

    In each of ``n_bands`` rings the share p(theta) of valid pixels that are
    stream is turned into a dot density d = -ln(1 - p) (the Boolean model of
    overlapping dots: coverage saturates, density adds up), which near an
    edge is the centres' step smoothed by one dot.  Its half-way point
    between the inside level (median between the current edges) and the
    outside floor (stray dots, 5-15 deg outside) locates the edge roughly
    (exactly only where the inside coverage does not saturate).  Pixels outside ``valid`` (image border, the split of a
    dual image, solid shapes such as the machine) count neither as stream
    nor as gap; a ring whose crossing lies where under 90 % of the pixels
    are valid gives no point.  The crossing is the first, going outward from
    the middle, after which the profile stays below the level for
    PROFILE_HOLD_DEG (a gap between sparse dots does not), and is then
    refined from the shape of the ramp around it (:func:`_ramp_model_edge`).

    Returns (left points, right points, contrast): points (n, 2) in pixels,
    contrast the median ratio of inside density to outside floor.
    """
    h, w = fg.shape
    if not (math.isfinite(theta_l) and math.isfinite(theta_r) and theta_l < theta_r and r_lo < r_hi):
        return np.zeros((0, 2)), np.zeros((0, 2)), 0.0
    yy, xx = np.mgrid[0:h, 0:w]
    dx, dy = xx - apex[0], yy - apex[1]
    r = np.hypot(dx, dy)
    th = np.degrees(np.arctan2(dx, -dy))
    lo_t, hi_t = theta_l - 20.0, theta_r + 20.0
    sel = (r >= r_lo) & (r < r_hi) & (th >= lo_t) & (th < hi_t)
    ring = ((r[sel] - r_lo) / (r_hi - r_lo) * n_bands).astype(int)
    n_bins = int(math.ceil((hi_t - lo_t) / PROFILE_BIN_DEG))
    b = np.minimum(((th[sel] - lo_t) / PROFILE_BIN_DEG).astype(int), n_bins - 1)
    idx = ring * n_bins + b
    size = n_bands * n_bins
    total = np.bincount(idx, minlength=size).reshape(n_bands, n_bins).astype(np.float32)
    val = np.bincount(idx, weights=valid[sel], minlength=size).reshape(n_bands, n_bins).astype(np.float32)
    hit = np.bincount(idx, weights=fg[sel] & valid[sel], minlength=size).reshape(n_bands, n_bins).astype(np.float32)
    centres = lo_t + PROFILE_BIN_DEG * (np.arange(n_bins) + 0.5)
    hold = int(round(PROFILE_HOLD_DEG / PROFILE_BIN_DEG))
    left, right, contrast = [], [], []
    for k in range(n_bands):
        r_mid = r_lo + (k + 0.5) * (r_hi - r_lo) / n_bands
        # Smooth over about a dot's angular size (at least 0.5 deg): the ratio of smoothed counts.
        sig = max(0.5, math.degrees(rho / r_mid)) / PROFILE_BIN_DEG
        vs = cv2.GaussianBlur(val[k].reshape(1, -1), (0, 0), sig).ravel()
        hs = cv2.GaussianBlur(hit[k].reshape(1, -1), (0, 0), sig).ravel()
        ts = cv2.GaussianBlur(total[k].reshape(1, -1), (0, 0), sig).ravel()
        with np.errstate(invalid="ignore", divide="ignore"):
            p = np.where(vs > 0.5, hs / vs, np.nan)
            okv = np.where(ts > 0, vs / ts, 0.0) >= 0.9
        d = -np.log1p(-np.clip(p, 0.0, 0.98))
        inside = (centres > theta_l + 0.2 * (theta_r - theta_l)) & (centres < theta_r - 0.2 * (theta_r - theta_l))
        outside = ((centres > theta_l - 15) & (centres < theta_l - 5)) | ((centres > theta_r + 5) & (centres < theta_r + 15))
        d_in = np.nanmedian(d[inside]) if np.any(inside & np.isfinite(d)) else np.nan
        d_out = np.nanmedian(d[outside]) if np.any(outside & np.isfinite(d)) else 0.0
        if not np.isfinite(d_in) or d_in <= 0:
            continue
        d_out = float(d_out) if np.isfinite(d_out) else 0.0
        contrast.append(d_in / max(d_out, 1e-3 * d_in))
        level = d_out + 0.5 * (d_in - d_out)
        mid = int(np.clip(np.searchsorted(centres, 0.5 * (theta_l + theta_r)), 1, n_bins - 2))
        for step, out in ((-1, left), (1, right)):
            below = np.where(np.isfinite(d), d < level, False)
            i = mid
            found = None
            while 0 < i < n_bins - 1:
                j = i + step
                stop = j + step * hold
                if not 0 <= stop < n_bins:
                    break
                run = below[j:stop:step] if step > 0 else below[stop + 1:j + 1][::-1]
                if below[j] and not below[i] and run.mean() >= 0.8:
                    found = (i, j)
                    break
                i = j
            if found is None:
                continue
            i, j = found
            if not (okv[i] and okv[j] and np.isfinite(d[i]) and np.isfinite(d[j])):
                continue
            t = centres[i] + (centres[j] - centres[i]) * (d[i] - level) / max(d[i] - d[j], 1e-9)
            t = _ramp_model_edge(hit[k], val[k], total[k], centres, t, step=step, d_out=d_out, r_mid=r_mid,
                                 rho=rho)
            if t is None:
                continue
            out.append(apex + r_mid * _theta_direction(float(t)))
    c = float(np.median(contrast)) if contrast else 0.0
    return np.array(left).reshape(-1, 2), np.array(right).reshape(-1, 2), c


def _seg_area(y: np.ndarray) -> np.ndarray:
    """Area of a unit disc on the far side of a line at signed distance y from its centre, for any y.

    pi where the line lies a radius or more outside (y <= -1), pi / 2 at the
    centre, 0 beyond +1: the share of a dot's possible centres, inside an
    edge, that cover a point y dot radii outside it.
    """
    y = np.clip(y, -1.0, 1.0)
    return np.arccos(y) - y * np.sqrt(1.0 - y * y)


def _ramp_model_edge(hit, val, total, centres, t, *, step, d_out, r_mid, rho, p_max=0.9):
    """One ring's edge from the shape of its density ramp: the Boolean model fitted where it is not saturated.

    hit / val / total: (n_bins,) stream, valid and all pixel counts per
    angular bin of width PROFILE_BIN_DEG centred at ``centres`` (deg); t:
    the half-way crossing (deg), ``step`` +1 for an edge at larger angles,
    -1 for one at smaller; d_out: the outside density floor; r_mid: the
    ring's radius and rho the dot radius (px).  Within 4 rho of t the dot
    density is modelled as d(x) = d_out + L * _seg_area((x - e) / rho)
    (centres uniform up to the edge e, x px outward) and (L, e) are fitted
    by least squares to the bins whose coverage is below ``p_max``.  The
    half-way level needs the inside density, which a thresholded dense
    stream cannot show (its mask is all but solid, coverage saturates): the
    half-way crossing then lies outside the edge where the stream is dense
    and inside it where sparse, which rotates the fitted edges toward the
    axis.  The ramp's unsaturated flank fixes both L and e; an error in rho
    moves e alike in every ring, which shifts the edge line but does not
    turn it.  Returns the edge angle (deg), or None where too few bins fit.
    """
    x = (centres - t) * step * math.radians(1.0) * r_mid  # px, outward positive
    sel = (np.abs(x) <= 4.0 * rho) & (val > 0) & (val >= 0.9 * total)
    if np.count_nonzero(sel) < 6:
        return None
    p = hit[sel] / val[sel]
    x = x[sel]
    keep = p < p_max
    if np.count_nonzero(keep) < 4:
        return None
    x, dd = x[keep], -np.log1p(-p[keep]) - d_out
    e = np.arange(-3.0 * rho, 3.0 * rho, 0.05)
    a = _seg_area((x[None, :] - e[:, None]) / rho)
    aa = np.einsum("ij,ij->i", a, a)
    lam = (a @ dd) / np.maximum(aa, 1e-12)
    err = np.where((aa > 0) & (lam > 0), np.sum((dd[None, :] - lam[:, None] * a) ** 2, axis=1), np.inf)
    if not np.isfinite(err).any():
        return None
    return t + step * math.degrees(float(e[int(np.argmin(err))]) / r_mid)


def _robust_edge_fit(points: np.ndarray):
    """Huber line fit, points farther than 3 robust sigmas (at least 2 px) dropped, refitted.

    Returns (point, direction, RMS residual px, kept points, standard error
    of the direction in degrees from the kept points' perpendicular scatter).
    A ring whose crossing fell into a gap between sparse dots, or onto a
    stray dot, gives a point far off the edge: it is dropped, and does not
    count toward the standard error.
    """
    c, d, _ = fit_edge_line(points)
    rel = points - c
    res = rel[:, 0] * d[1] - rel[:, 1] * d[0]
    mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    kept = points[np.abs(res) <= max(3.0 * mad, 2.0)]
    if kept.shape[0] < 3:
        return c, d, float(np.sqrt(np.mean(res**2))), kept, float("inf")
    c, d, rms = fit_edge_line(kept)
    rel = kept - c
    t = rel @ d
    res = rel[:, 0] * d[1] - rel[:, 1] * d[0]
    spread = math.sqrt(float(np.sum((t - t.mean()) ** 2)))
    dof = max(kept.shape[0] - 2, 1)
    se = math.degrees(math.sqrt(float(np.sum(res**2)) / dof) / spread) if spread > 0 else float("inf")
    return c, d, rms, kept, se


def _away_from_boundary(points: np.ndarray, boundary_dist: np.ndarray, margin: float) -> np.ndarray:
    """Keep points farther than margin from the analysed region's boundary.

    Where the fan runs into the image border (or the split between two fans)
    its extreme pixels mark the boundary, not the edge.
    """
    if points.shape[0] == 0:
        return points
    h, w = boundary_dist.shape
    xi = np.clip(np.round(points[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(points[:, 1]).astype(int), 0, h - 1)
    inside = (points[:, 0] >= 0) & (points[:, 0] <= w - 1) & (points[:, 1] >= 0) & (points[:, 1] <= h - 1)
    return points[inside & (boundary_dist[yi, xi] > margin)]


def _line_theta(d: np.ndarray) -> float:
    return float(_image_theta_deg(d[0], d[1]))


def _lowest_dense_point(region: np.ndarray, spacing: float) -> np.ndarray:
    ys, xs = np.nonzero(region)
    y_bot = ys.max()
    near = ys >= y_bot - max(3.0, spacing)
    return np.array([float(np.median(xs[near])), float(y_bot)])


def _hull_apex(region: np.ndarray, spacing: float) -> np.ndarray:
    """First apex guess: where the fan's two long hull sides meet, else its lowest dense point.

    A fan's convex hull is a wedge: its longest side on either side of the
    lowest vertex runs along an edge.  Extending the two meets at the outlet
    even where the stream's lower part is hidden (a merged core or a machine
    part in front of it, both excluded), where the lowest stream pixel is
    far above the outlet.
    """
    ys, xs = np.nonzero(region)
    hull = cv2.convexHull(np.column_stack([xs, ys]).astype(np.int32)).reshape(-1, 2).astype(float)
    low = _lowest_dense_point(region, spacing)
    if hull.shape[0] < 4:
        return low
    seg = np.roll(hull, -1, axis=0) - hull
    length = np.hypot(seg[:, 0], seg[:, 1])
    # A side, not the top: within 80 deg of the vertical.
    steep = np.abs(seg[:, 1]) > np.cos(np.radians(80.0)) * length
    mid_x = hull[:, 0] + 0.5 * seg[:, 0]
    cx = float(np.median(xs))
    sides = []
    for on_side in (mid_x < cx, mid_x >= cx):
        cand = np.flatnonzero(steep & on_side)
        if cand.size == 0:
            return low
        sides.append(int(cand[np.argmax(length[cand])]))
    (i, j) = sides
    x = _intersect(hull[i], seg[i] / length[i], hull[j], seg[j] / length[j])
    # The sides must meet below the stream's middle and not far below its lowest pixel.
    if x is None or not (np.median(ys) < x[1] < ys.max() + (ys.max() - ys.min())):
        return low
    return x


@dataclass
class _Edges:
    """Working state of the two edge fits (region coordinates)."""

    left: tuple[np.ndarray, np.ndarray]  # (point, direction)
    right: tuple[np.ndarray, np.ndarray]
    res_left: float = 0.0
    res_right: float = 0.0
    n_left: int = 0
    n_right: int = 0

    @property
    def thetas(self) -> tuple[float, float]:
        return _line_theta(self.left[1]), _line_theta(self.right[1])


def _measure_region(pre: Preprocessed, valid: np.ndarray, *, disc: str, apex, offset,
                    radial_range: tuple[float, float], n_bands: int, edge_quantile: float,
                    min_confidence: float) -> FanMeasurement:
    """Measure one fan inside the boolean ``valid`` part of a preprocessed region."""
    ox, oy = offset
    spacing = pre.spacing_px
    # Apparent dot radius for the envelope model; when the dots all merged
    # and none could be measured, 2 px stands in (the result is insensitive
    # to it within about a factor of two).
    rho = max(pre.dot_diameter_px / 2.0, 2.0)
    # Solid shapes are boundaries like the image border: no edge point next to them.
    valid = valid & ~pre.excluded
    closed = pre.closed & valid
    n, labels, stats, _ = cv2.connectedComponentsWithStats(closed.astype(np.uint8), connectivity=8)
    if n <= 1:
        raise ImageAnalysisError("no stream found: nothing stands out of the background noise")
    # A machine part in front of the stream (a frame bar, excluded as solid)
    # cuts it in pieces: every piece of at least a sixth of the largest counts.
    areas = stats[:, cv2.CC_STAT_AREA].copy()
    areas[0] = 0
    region = np.isin(labels, np.flatnonzero(areas >= areas.max() / 6.0))
    fg = pre.foreground & region
    n_fg = int(np.count_nonzero(fg))
    if n_fg < MIN_FOREGROUND_PX:
        raise ImageAnalysisError(
            f"too few foreground pixels in the region ({n_fg} < {MIN_FOREGROUND_PX}): no measurable stream")
    n_all = int(np.count_nonzero(pre.foreground & valid))
    if n_fg < 0.25 * n_all:
        raise ImageAnalysisError(
            f"no stream found: the foreground is scattered over the frame (the largest region holds "
            f"{100.0 * n_fg / n_all:.0f}% of it)")
    # A stream is many dots close together; specks scattered over the frame
    # (pure noise) only close into a region with a kernel as large as the frame.
    if spacing > min(valid.shape) / 8:
        raise ImageAnalysisError(
            f"no stream found: foreground is scattered specks (dot spacing {spacing:.0f} px)")

    ys, xs = np.nonzero(fg)
    fg_xy = np.column_stack([xs, ys]).astype(float)
    contour = stream_contour_points(region)

    # Distance of every pixel to the analysed region's boundary (image border,
    # roi border, split between fans).
    vpad = cv2.copyMakeBorder(valid.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    bdist = cv2.distanceTransform(vpad, cv2.DIST_L2, 3)[1:-1, 1:-1]
    margin = max(3.0, 1.5 * spacing, 2.0 * rho)

    apex_fixed = apex is not None
    a = np.asarray(apex, float).reshape(2) - (ox, oy) if apex_fixed else _hull_apex(region, spacing)

    def extent(a_):
        r_, _ = _polar(fg_xy, a_)
        return float(np.percentile(r_, 95))

    def radii(length_):
        return max(radial_range[0] * length_, 2.0 * spacing, 4.0 * rho), radial_range[1] * length_

    def update_apex(a_, edges: _Edges):
        if apex_fixed:
            return a_, False
        x = _intersect(edges.left[0], edges.left[1], edges.right[0], edges.right[1])
        if x is None or np.hypot(*(x - a_)) > 0.3 * length:
            return a_, False
        return x, True

    length = extent(a)
    if length < 10 * max(1.0, spacing / 4):
        raise ImageAnalysisError(f"no fan-shaped stream found: the foreground spans only {length:.0f} px")
    r_lo, r_hi = radii(length)
    if r_hi - r_lo < 10:
        raise ImageAnalysisError(f"no fan-shaped stream found: the foreground spans only {length:.0f} px")

    # Start: extreme angle quantiles about the first apex guess.
    r, th = _polar(fg_xy, a)
    s = (r >= r_lo) & (r <= r_hi)
    if np.count_nonzero(s) < 50:
        raise ImageAnalysisError("no fan-shaped stream found: too few pixels away from the outlet")
    th_l, th_r = (float(v) for v in np.quantile(th[s], [edge_quantile, 1 - edge_quantile]))

    # (4)-(5) the study's method: contour points near each edge, Huber line fits.
    contour_edges = None
    for _ in range(2):
        tol = max(4.0, 0.2 * (th_r - th_l))
        cr, cth = _polar(contour, a)
        cs = (cr >= r_lo) & (cr <= r_hi)
        pl = _away_from_boundary(contour[cs & (np.abs(cth - th_l) < tol)], bdist, margin)
        pr = _away_from_boundary(contour[cs & (np.abs(cth - th_r) < tol)], bdist, margin)
        if pl.shape[0] < 5 or pr.shape[0] < 5:
            break
        cl, dl, rl = fit_edge_line(pl)
        cr_, dr, rr = fit_edge_line(pr)
        contour_edges = _Edges((cl, dl), (cr_, dr), rl, rr, pl.shape[0], pr.shape[0])
        th_l, th_r = contour_edges.thetas
        a, moved = update_apex(a, contour_edges)
        if moved:
            length = extent(a)
            r_lo, r_hi = radii(length)

    # Refinement 1 (the notes): extreme quantiles of pixel angles about the apex.
    quantile_edges = None
    for _ in range(3):
        window = (th_l - 15.0, th_r + 15.0)
        pl, pr = _quantile_edge_points(fg_xy, a, r_lo=r_lo, r_hi=r_hi, n_bands=n_bands, q=edge_quantile,
                                       theta_window=window)
        pl = _away_from_boundary(pl, bdist, margin)
        pr = _away_from_boundary(pr, bdist, margin)
        if pl.shape[0] < 3 or pr.shape[0] < 3:
            break
        cl, dl, rl = fit_edge_line(pl)
        cr_, dr, rr = fit_edge_line(pr)
        quantile_edges = _Edges((cl, dl), (cr_, dr), rl, rr, pl.shape[0], pr.shape[0])
        th_l, th_r = quantile_edges.thetas
        a_new, moved = update_apex(a, quantile_edges)
        if not moved:
            break
        step = float(np.hypot(*(a_new - a)))
        a = a_new
        length = extent(a)
        r_lo, r_hi = radii(length)
        if step < 0.25:
            break

    # Refinement 2: the envelope model, which removes the density-dependent
    # offset of the outermost pixels that the quantiles leave.
    start = quantile_edges or contour_edges
    if start is None:
        raise ImageAnalysisError("could not fit the stream's edges: too few edge points away from the borders")
    final = start
    reach = max(4.0 * rho, 6.0)
    for _ in range(3):
        pts = []
        for (c0, d0), sign in ((final.left, -1.0), (final.right, 1.0)):
            # Outward normal: image-right of the direction for the right edge.
            nrm = sign * np.array([-d0[1], d0[0]])
            org = c0 + float(np.dot(a - c0, d0)) * d0  # foot of the apex on the line
            p = _envelope_edge_points(fg_xy, origin=org, direction=d0, outward=nrm, t_lo=r_lo, t_hi=r_hi,
                                      n_bands=n_bands, rho=rho, reach=reach)
            pts.append(_away_from_boundary(p, bdist, margin))
        pl, pr = pts
        if pl.shape[0] < 3 or pr.shape[0] < 3:
            break
        cl, dl, rl = fit_edge_line(pl)
        cr_, dr, rr = fit_edge_line(pr)
        final = _Edges((cl, dl), (cr_, dr), rl, rr, pl.shape[0], pr.shape[0])
        a, _ = update_apex(a, final)
    envelope_edges = final

    # Final stage: the angular coverage profile, ring by ring; it sees the
    # stream's dots wherever they are valid, not only the closed region's.
    fg_all = pre.foreground & valid
    profile = None
    se = (float("inf"), float("inf"))
    contrast = 0.0
    n_rings = max(n_bands, 12)
    for _ in range(3):
        th_l, th_r = final.thetas
        pl, pr, contrast = _profile_edge_points(fg_all, valid, a, theta_l=th_l, theta_r=th_r, r_lo=r_lo,
                                                r_hi=r_hi, n_bands=n_rings, rho=rho)
        pl = _away_from_boundary(pl, bdist, margin)
        pr = _away_from_boundary(pr, bdist, margin)
        if min(pl.shape[0], pr.shape[0]) < MIN_EDGE_POINTS:
            # An edge hidden beyond a short way from the outlet (the other
            # disc's stream crossing it): thinner rings from nearer the
            # outlet, for that edge only; its standard error judges the
            # shorter baseline.
            r_near = max(2.0 * spacing, 4.0 * rho, 0.03 * length)
            fl, fr, _ = _profile_edge_points(fg_all, valid, a, theta_l=th_l, theta_r=th_r, r_lo=r_near,
                                             r_hi=r_hi, n_bands=NEAR_RING_FACTOR * n_rings, rho=rho)
            if pl.shape[0] < MIN_EDGE_POINTS:
                pl = _away_from_boundary(fl, bdist, margin)
            if pr.shape[0] < MIN_EDGE_POINTS:
                pr = _away_from_boundary(fr, bdist, margin)
        if pl.shape[0] < MIN_EDGE_POINTS or pr.shape[0] < MIN_EDGE_POINTS:
            profile = None
            break
        ll, lr = _robust_edge_fit(pl), _robust_edge_fit(pr)
        if ll[3].shape[0] < MIN_EDGE_POINTS or lr[3].shape[0] < MIN_EDGE_POINTS:
            profile = None
            break
        profile = _Edges(ll[:2], lr[:2], ll[2], lr[2], ll[3].shape[0], lr[3].shape[0])
        se = (ll[4], lr[4])
        final = profile
        a_new, moved = update_apex(a, profile)
        if not moved or float(np.hypot(*(a_new - a))) < 0.5:
            a = a_new
            break
        a = a_new
        length = extent(a)
        r_lo, r_hi = radii(length)
    if profile is None:
        raise ImageAnalysisError(
            f"edges not measured with confidence: an edge was found in fewer than {MIN_EDGE_POINTS} rings about "
            "the outlet (hidden, cut by the frame or the machine, or no edge stands out)")

    th_l, th_r = final.thetas
    if th_r - th_l < 0.5:
        raise ImageAnalysisError("no fan-shaped stream found: the two edges coincide")

    def disc_angles(edges):
        if edges is None:
            return float("nan"), float("nan")
        return _edges_to_disc_angles(*edges.thetas, disc)

    inner, outer = disc_angles(final)
    c_inner, c_outer = disc_angles(contour_edges)
    q_inner, q_outer = disc_angles(quantile_edges)
    if disc == "px":
        inner_line, outer_line = final.right, final.left
        inner_res, outer_res = final.res_right, final.res_left
    else:
        inner_line, outer_line = final.left, final.right
        inner_res, outer_res = final.res_left, final.res_right

    e_inner, e_outer = disc_angles(envelope_edges)
    se_worst = max(se)
    confidence = float(math.exp(-se_worst / CONFIDENCE_SE_DEG)) if math.isfinite(se_worst) else 0.0
    if contrast < MIN_CONTRAST:
        raise ImageAnalysisError(
            f"no stream stands out: its dot density is only {contrast:.1f} times the surroundings' "
            f"(at least {MIN_CONTRAST:g} needed)")

    # A fan fills the wedge between its edges: the closed stream covers most
    # of it.  A chain of specks that happens to give two straight "edges"
    # covers a sliver.
    # Only the valid part of the wedge counts: the machine, the frame or
    # another fan may hide the rest.
    vy, vx = np.nonzero(valid)
    rr, tt = _polar(np.column_stack([vx, vy]).astype(float), a)
    inside = (rr >= r_lo) & (rr <= r_hi) & (tt >= th_l) & (tt <= th_r)
    fill = float(np.count_nonzero(region[vy[inside], vx[inside]])) / max(float(np.count_nonzero(inside)), 1.0)
    if fill < MIN_WEDGE_FILL:
        raise ImageAnalysisError(
            f"no fan-shaped stream found: the stream covers {100 * fill:.0f}% of the wedge between the fitted "
            f"edges (at least {100 * MIN_WEDGE_FILL:.0f}% needed)")
    if confidence < min_confidence:
        raise ImageAnalysisError(
            f"edges not measured with confidence: confidence {confidence:.2f} < {min_confidence:.2f} (an edge's "
            f"angle has a standard error of {se_worst:.2f} deg from the scatter of its edge points)")

    def to_image(line):
        c, d = line
        return EdgeLine(point=(float(c[0] + ox), float(c[1] + oy)), direction=(float(d[0]), float(d[1])))

    return FanMeasurement(
        disc=disc,
        inner_edge_deg=float(inner),
        outer_edge_deg=float(outer),
        scattering_angle_deg=float(outer - inner),
        apex_px=(float(a[0] + ox), float(a[1] + oy)),
        inner_line=to_image(inner_line),
        outer_line=to_image(outer_line),
        inner_fit_residual_px=float(inner_res),
        outer_fit_residual_px=float(outer_res),
        confidence=confidence,
        n_foreground_px=n_fg,
        contour_inner_edge_deg=float(c_inner),
        contour_outer_edge_deg=float(c_outer),
        quantile_inner_edge_deg=float(q_inner),
        quantile_outer_edge_deg=float(q_outer),
        fan_length_px=float(length),
        dot_spacing_px=float(spacing),
    )


def measure_fan(image, *, disc: str = "px", roi=None, apex=None, polarity: str = "auto",
                radial_range: tuple[float, float] = (0.12, 0.75), n_bands: int = 10,
                edge_quantile: float = 0.01, min_confidence: float = MIN_CONFIDENCE) -> FanMeasurement:
    """Measure one disc's stream: inner and outer edge angles and the scattering angle.

    image: HxW or HxWx3 (BGR) uint8 / uint16 / float.  roi: (x0, y0, x1, y1)
    pixel box to analyse.  apex: (x, y) of the outlet in full-image pixels, or
    None to estimate it as the intersection of the two fitted edges (started
    where the stream's hull sides meet, :func:`_hull_apex`).  With a given apex the edge
    lines are still fitted freely (a dot-radius offset must not rotate them);
    the apex only anchors the radial bands.  radial_range: the part of the
    stream, as fractions of its length from the apex, whose edges are fitted
    ("near the outlet", before gravity bends the trajectories).  polarity:
    "bright" stream on a dark background (renders), "dark" particles against
    the sky, or "auto".  edge_quantile: the extreme angle quantile of the
    refinement (0.01 = the 1 % / 99 % of the notes); n_bands: radial bands
    per edge; min_confidence: the fan is refused below it (see
    :class:`FanMeasurement`; 0 reports every fit that could be made).

    Raises:
      ImageAnalysisError: no stream stands out, too few stream pixels in the
        region, no fan shape (the edges cannot be fitted or coincide), a
        confidence below ``min_confidence``, or a roi that is empty, too
        small or outside the image.
      ValueError: malformed arguments (disc, image shape, ranges).
    """
    _check_disc(disc)
    arr = _check_fit_args(image, radial_range, n_bands, edge_quantile)
    x0, y0, x1, y1 = _validate_roi(roi, arr.shape)

    def measure(pre: Preprocessed) -> FanMeasurement:
        if not pre.foreground.any():
            raise ImageAnalysisError("no stream found: nothing stands out of the background noise")
        valid = np.ones(pre.foreground.shape, bool)
        return _measure_region(pre, valid, disc=disc, apex=apex, offset=(x0, y0), radial_range=radial_range,
                               n_bands=n_bands, edge_quantile=edge_quantile, min_confidence=min_confidence)

    return _best_hypothesis(arr[y0:y1, x0:x1], polarity=polarity, measure=measure,
                            confidence=lambda m: m.confidence)


def _best_hypothesis(image: np.ndarray, *, polarity: str, measure, confidence):
    """``measure(preprocessed)`` under the two background hypotheses (see the module notes).

    The smooth surface alone is tried first; where that fit is refused or
    below :data:`SURE_CONFIDENCE`, the local scene is subtracted too and
    measured again.  Of two fits the local-scene one is kept only when its
    edge standard error is under 1 / :data:`SCENE_SE_FACTOR` of the other's:
    subtracting the scene can only take stream away, from the edges inward,
    a bias that does not show in the scatter of the edge points.  Raises the
    local-scene hypothesis's :class:`ImageAnalysisError` when both are
    refused.
    """
    def se_deg(m) -> float:
        c = confidence(m)
        return -CONFIDENCE_SE_DEG * math.log(c) if c > 0 else math.inf

    try:
        smooth = measure(preprocess(image, polarity=polarity, local_scene=False))
    except ImageAnalysisError:
        smooth = None
    if smooth is not None and confidence(smooth) >= SURE_CONFIDENCE:
        return smooth
    try:
        scene = measure(preprocess(image, polarity=polarity, local_scene=True))
    except ImageAnalysisError:
        if smooth is None:
            raise
        return smooth
    if smooth is None or SCENE_SE_FACTOR * se_deg(scene) < se_deg(smooth):
        return scene
    return smooth


def _split_column(fg: np.ndarray, spacing: float) -> float:
    """Column between the two fans: the valley of the column histogram near the outlets.

    Above the outlets the fans may overlap, so only the lowest quarter of the
    stream's height is used, where they are still apart.
    """
    ys, xs = np.nonzero(fg)
    y_bot, y_top = ys.max(), ys.min()
    low = ys >= y_bot - 0.25 * (y_bot - y_top)
    hist = np.bincount(xs[low], minlength=fg.shape[1]).astype(np.float32)
    hist = cv2.GaussianBlur(hist.reshape(1, -1), (0, 0), max(2.0, spacing)).ravel()
    x_lo, x_hi = np.percentile(xs[low], [2, 98])
    mid = float(np.median(xs[low]))
    left = int(np.argmax(np.where(np.arange(hist.size) < mid, hist, -1)))
    right = int(np.argmax(np.where(np.arange(hist.size) >= mid, hist, -1)))
    if right - left < 2 or not (x_lo <= left < right <= x_hi + 1):
        return mid
    seg = hist[left:right + 1]
    # The valley is often a flat empty gap: take its middle, not its first column.
    low_cols = np.flatnonzero(seg <= seg.min() + 0.05 * (seg.max() - seg.min()))
    return float(left + 0.5 * (low_cols[0] + low_cols[-1]))


def measure_dual(image, *, roi=None, apex_px=None, apex_nx=None, split_x=None,
                 polarity: str = "auto", radial_range: tuple[float, float] = (0.12, 0.75),
                 n_bands: int = 10, edge_quantile: float = 0.01,
                 min_confidence: float = MIN_CONFIDENCE) -> DualMeasurement:
    """Measure both discs' fans in one image (px fan on the image left, nx on the right).

    The image is split at ``split_x`` (full-image column) or, if None, at the
    midpoint of the two given apexes, or at the valley of the column
    foreground histogram near the outlets.  Edge points that touch the split
    are dropped, so where the streams overlap higher up only the part of each
    inner edge below the crossing is fitted.  apex_px / apex_nx: outlet
    points (full-image pixels) or None; other arguments as in
    :func:`measure_fan`.

    Raises:
      ImageAnalysisError: as :func:`measure_fan`, for either fan, or a split
        column that leaves no room for one of them.
    """
    arr = _check_fit_args(image, radial_range, n_bands, edge_quantile)
    x0, y0, x1, y1 = _validate_roi(roi, arr.shape)
    apexes = {"px": apex_px, "nx": apex_nx}

    def measure(pre: Preprocessed) -> DualMeasurement:
        return _measure_dual_pre(pre, offset=(x0, y0), apexes=apexes, split_x=split_x, radial_range=radial_range,
                                 n_bands=n_bands, edge_quantile=edge_quantile, min_confidence=min_confidence)

    return _best_hypothesis(arr[y0:y1, x0:x1], polarity=polarity, measure=measure,
                            confidence=lambda m: min(m.px.confidence, m.nx.confidence))


def _measure_dual_pre(pre: Preprocessed, *, offset, apexes, split_x, radial_range, n_bands, edge_quantile,
                      min_confidence) -> DualMeasurement:
    """:func:`measure_dual` on one preprocessed image (one background hypothesis)."""
    x0, y0 = offset
    if np.count_nonzero(pre.foreground) < 2 * MIN_FOREGROUND_PX:
        raise ImageAnalysisError("no stream found: too few foreground pixels for two fans")
    if split_x is not None:
        sx = float(split_x) - x0
    elif apexes["px"] is not None and apexes["nx"] is not None:
        sx = 0.5 * (float(apexes["px"][0]) + float(apexes["nx"][0])) - x0
    else:
        sx = _split_column(pre.foreground, pre.spacing_px)
    w = pre.foreground.shape[1]
    if not (MIN_REGION_SIDE_PX <= sx <= w - MIN_REGION_SIDE_PX):
        raise ImageAnalysisError(f"split column {sx + x0:.0f} leaves no room for one of the fans")
    cols = np.arange(w)[None, :]
    valid_px = np.broadcast_to(cols < sx, pre.foreground.shape)
    valid_nx = np.broadcast_to(cols >= sx, pre.foreground.shape)
    kw = dict(offset=(x0, y0), radial_range=radial_range, n_bands=n_bands, edge_quantile=edge_quantile)
    split = {"px": valid_px, "nx": valid_nx}
    # First look: each fan on its side of the split, kept if confident.
    first = {}
    for d in DISCS:
        try:
            m = _measure_region(pre, split[d], disc=d, apex=apexes[d], min_confidence=0.0, **kw)
        except ImageAnalysisError as exc:
            first[d] = exc
            continue
        first[d] = m if m.confidence >= min_confidence else None
    # Streams that cross: above the crossing each fan's side of the split
    # holds the other's stream too, and an edge of one may run inside the
    # other.  The other fan's wedge, where it was measured, is then left out
    # like the machine, and the fan is measured again.
    fans = {}
    try:
        for d, other in (("px", "nx"), ("nx", "px")):
            o = first[other]
            wedge = _fan_wedge(pre.foreground.shape, o, (x0, y0), pad_px=2.0 * pre.dot_diameter_px) \
                if isinstance(o, FanMeasurement) else None
            own = pre.foreground & split[d]
            if wedge is not None and np.count_nonzero(own & wedge) > 0.01 * max(np.count_nonzero(own), 1):
                fans[d] = _measure_region(pre, split[d] & ~wedge, disc=d, apex=apexes[d],
                                          min_confidence=min_confidence, **kw)
            elif isinstance(first[d], Exception):
                raise first[d]
            else:
                fans[d] = _measure_region(pre, split[d], disc=d, apex=apexes[d], min_confidence=min_confidence,
                                          **kw) if first[d] is None else first[d]
    except ImageAnalysisError as exc:
        raise ImageAnalysisError(f"dual image: {exc}") from exc
    m_px, m_nx = fans["px"], fans["nx"]
    return DualMeasurement(
        px=m_px,
        nx=m_nx,
        overall_scattering_angle_deg=m_px.outer_edge_deg + m_nx.outer_edge_deg,
        overlap_separation_deg=m_px.inner_edge_deg + m_nx.inner_edge_deg,
        split_x=float(sx + x0),
    )


def _fan_wedge(shape, m: FanMeasurement, offset, *, pad_px: float) -> np.ndarray:
    """(H, W) bool: the pixels between a measured fan's two edge lines, above its apex, grown by ``pad_px``."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    x = xx + np.float32(offset[0]) - np.float32(m.apex_px[0])
    y = yy + np.float32(offset[1]) - np.float32(m.apex_px[1])
    d_in, d_out = np.array(m.inner_line.direction), np.array(m.outer_line.direction)
    axis = d_in + d_out
    inside = (x * axis[0] + y * axis[1]) > 0
    for line in (m.inner_line, m.outer_line):
        (cx, cy), (dx, dy) = line.point, line.direction
        nx_, ny_ = -dy, dx
        # Signed distance from the edge line, positive toward the fan's axis.
        sign = 1.0 if (axis[0] * nx_ + axis[1] * ny_) > 0 else -1.0
        dist = sign * ((xx + offset[0] - cx) * nx_ + (yy + offset[1] - cy) * ny_)
        inside &= dist > -pad_px
    return inside


def mirror_single(m: FanMeasurement) -> dict[str, float]:
    """Two-disc angles by mirroring one disc's stream in the central plane, as the study did."""
    return {
        "overall_scattering_angle_deg": 2.0 * float(m.outer_edge_deg),
        "overlap_separation_deg": 2.0 * float(m.inner_edge_deg),
    }


# ----------------------------------------------------------------------------
# overlay
# ----------------------------------------------------------------------------


def _to_bgr8(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] in (3, 4):
        return np.ascontiguousarray(a[:, :, :3]).copy()
    # Anything else is drawn on its grey version, on the same 0..255 scale.
    g8 = np.clip(np.round(to_gray(image)), 0, 255).astype(np.uint8)
    return cv2.cvtColor(g8, cv2.COLOR_GRAY2BGR)


def _draw_fan(out: np.ndarray, m: FanMeasurement, text_origin: tuple[int, int]) -> None:
    apex = np.array(m.apex_px)
    length = max(m.fan_length_px, 20.0)
    for line, colour in ((m.inner_line, (0, 200, 255)), (m.outer_line, (255, 120, 0))):
        c, d = np.array(line.point), np.array(line.direction)
        # Draw from the apex's projection onto the line out to the fan length.
        t0 = float(np.dot(apex - c, d))
        p0 = c + t0 * d
        p1 = c + (t0 + length) * d
        cv2.line(out, tuple(int(round(v)) for v in p0), tuple(int(round(v)) for v in p1), colour, 2, cv2.LINE_AA)
    cv2.circle(out, tuple(int(round(v)) for v in apex), 5, (0, 0, 255), 2, cv2.LINE_AA)
    x, y = text_origin
    lines = [
        f"{m.disc}: inner {m.inner_edge_deg:+.1f} deg",
        f"{m.disc}: outer {m.outer_edge_deg:+.1f} deg",
        f"{m.disc}: scattering {m.scattering_angle_deg:.1f} deg (conf {m.confidence:.2f})",
    ]
    for i, s in enumerate(lines):
        cv2.putText(out, s, (x, y + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 0), 1, cv2.LINE_AA)


def draw_overlay(image, measurement) -> np.ndarray:
    """A BGR uint8 copy of the image with the fitted edges, apex and angles drawn on it."""
    out = _to_bgr8(image)
    if isinstance(measurement, FanMeasurement):
        _draw_fan(out, measurement, (10, 20))
    elif isinstance(measurement, DualMeasurement):
        _draw_fan(out, measurement.px, (10, 20))
        _draw_fan(out, measurement.nx, (10, 80))
        s = (f"overall {measurement.overall_scattering_angle_deg:.1f} deg, "
             f"overlap/separation {measurement.overlap_separation_deg:+.1f} deg")
        cv2.putText(out, s, (10, 140), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 0), 1, cv2.LINE_AA)
        x = int(round(measurement.split_x))
        cv2.line(out, (x, 0), (x, out.shape[0] - 1), (128, 128, 128), 1)
    else:
        raise ValueError(f"measurement must be a FanMeasurement or DualMeasurement, got {type(measurement)}")
    return out


# ----------------------------------------------------------------------------
# synthetic images
# ----------------------------------------------------------------------------


def _fan_dots(rng, *, apex, theta_left, theta_right, n_dots, length, density_falloff, profile):
    if profile == "uniform":
        t = rng.random(n_dots)
    elif profile == "peaked":
        # Denser in the middle, half as dense at the edges (rejection sampling).
        t = np.empty(0)
        while t.size < n_dots:
            c = rng.random(2 * n_dots)
            c = c[rng.random(c.size) < 0.5 + 0.5 * np.sin(np.pi * c)]
            t = np.concatenate([t, c])
        t = t[:n_dots]
    else:
        raise ValueError(f"profile must be 'uniform' or 'peaked', got {profile!r}")
    th = np.radians(theta_left + t * (theta_right - theta_left))
    # Areal density ~ r**-falloff, i.e. radial pdf ~ r**(1 - falloff).
    p = 2.0 - density_falloff
    r0 = 0.01 * length
    r = (r0**p + rng.random(n_dots) * (length**p - r0**p)) ** (1.0 / p)
    return np.column_stack([apex[0] + r * np.sin(th), apex[1] - r * np.cos(th)])


def _render(width, height, dots_xy, *, rng, dot_radius_px, noise_sigma, blur_sigma, lighting_gradient,
            dark_dots) -> np.ndarray:
    canvas = np.zeros((height, width), np.uint8)
    n = dots_xy.shape[0]
    radii = dot_radius_px * rng.uniform(0.7, 1.3, n)
    levels = rng.uniform(0.7, 1.0, n) * 255
    # Sub-pixel centres (shift=4) and anti-aliasing, so dots are not snapped to the grid.
    for (x, y), rad, lev in zip(dots_xy, radii, levels):
        if -10 < x < width + 10 and -10 < y < height + 10:
            cv2.circle(canvas, (int(round(x * 16)), int(round(y * 16))), max(8, int(round(rad * 16))),
                       int(lev), -1, cv2.LINE_AA, 4)
    dots = canvas.astype(np.float32) / 255.0
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    X = xx / max(width - 1, 1) * 2 - 1
    Y = yy / max(height - 1, 1) * 2 - 1
    g = float(lighting_gradient)
    # Multiplicative illumination (light falls off across the frame) plus a
    # brighter sky toward the top.
    illum = 1.0 + g * (0.6 * X + 0.3 * Y)
    sky = g * 50.0 * (-Y) + g * 20.0 * X * Y
    if dark_dots:
        img = (200.0 + sky) * illum - 150.0 * dots * illum
    else:
        img = 30.0 + sky + 180.0 * dots * illum
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return cv2.cvtColor(np.clip(np.round(img), 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def _check_synthetic_args(width, height, inner_deg, outer_deg, n_dots, dot_radius_px, density_falloff,
                          noise_sigma, blur_sigma, lighting_gradient, stray_dots):
    if width < MIN_REGION_SIDE_PX or height < MIN_REGION_SIDE_PX:
        raise ValueError("width and height must be >= 16")
    if not (-85.0 < inner_deg < outer_deg < 85.0):
        raise ValueError(f"need -85 < inner_deg < outer_deg < 85, got {inner_deg}, {outer_deg}")
    if n_dots < 1 or dot_radius_px <= 0 or stray_dots < 0:
        raise ValueError("n_dots must be >= 1, dot_radius_px > 0, stray_dots >= 0")
    if not (0.0 <= density_falloff < 2.0):
        raise ValueError("density_falloff must be in [0, 2)")
    if noise_sigma < 0 or blur_sigma < 0 or not (0.0 <= lighting_gradient < 1.0):
        raise ValueError("noise_sigma, blur_sigma must be >= 0 and lighting_gradient in [0, 1)")


def synthetic_fan(*, width: int = 640, height: int = 480, apex=(320, 420), inner_deg: float,
                  outer_deg: float, disc: str = "px", n_dots: int = 4000, dot_radius_px: float = 2,
                  density_falloff: float = 1.0, noise_sigma: float = 0, blur_sigma: float = 0,
                  lighting_gradient: float = 0, stray_dots: int = 0, seed: int = 0,
                  length_px: float | None = None, profile: str = "uniform",
                  dark_dots: bool = False) -> np.ndarray:
    """A BGR uint8 image of one disc's stream with known edges (for tests and benchmarks).

    Dot directions are spread uniformly ("uniform") or denser in the middle
    ("peaked") between the two edges, whose angles follow the measurement
    convention for ``disc``.  The areal dot density falls as
    r**-density_falloff with distance r from the apex (1: uniform in r, a
    sparse far field).  ``length_px`` is the stream's length from the apex
    (default 0.8 * the apex height).  ``lighting_gradient`` in [0, 1) adds a
    multiplicative illumination ramp and a brighter sky; ``stray_dots``
    scatters dots over the whole frame; ``dark_dots`` draws dark particles on
    a bright background, like a photograph against the sky.
    """
    _check_disc(disc)
    _check_synthetic_args(width, height, inner_deg, outer_deg, n_dots, dot_radius_px, density_falloff,
                          noise_sigma, blur_sigma, lighting_gradient, stray_dots)
    rng = np.random.default_rng(seed)
    length = 0.8 * float(apex[1]) if length_px is None else float(length_px)
    th_l, th_r = _disc_to_image_thetas(inner_deg, outer_deg, disc)
    dots = _fan_dots(rng, apex=apex, theta_left=th_l, theta_right=th_r, n_dots=n_dots, length=length,
                     density_falloff=density_falloff, profile=profile)
    if stray_dots:
        dots = np.vstack([dots, rng.uniform((0, 0), (width, height), (stray_dots, 2))])
    return _render(width, height, dots, rng=rng, dot_radius_px=dot_radius_px, noise_sigma=noise_sigma,
                   blur_sigma=blur_sigma, lighting_gradient=lighting_gradient, dark_dots=dark_dots)


def synthetic_dual(*, width: int = 640, height: int = 480, apex_px=(270, 420), apex_nx=(370, 420),
                   inner_deg: float, outer_deg: float, inner_nx_deg: float | None = None,
                   outer_nx_deg: float | None = None, n_dots: int = 4000, dot_radius_px: float = 2,
                   density_falloff: float = 1.0, noise_sigma: float = 0, blur_sigma: float = 0,
                   lighting_gradient: float = 0, stray_dots: int = 0, seed: int = 0,
                   length_px: float | None = None) -> np.ndarray:
    """Two discs' streams in one image: the px fan on the left, the nx fan on the right.

    ``inner_deg`` / ``outer_deg`` are the px disc's edges; the nx disc's
    default to the mirror image (same values).  ``n_dots`` is per fan.
    """
    inner_nx = inner_deg if inner_nx_deg is None else inner_nx_deg
    outer_nx = outer_deg if outer_nx_deg is None else outer_nx_deg
    for i, o in ((inner_deg, outer_deg), (inner_nx, outer_nx)):
        _check_synthetic_args(width, height, i, o, n_dots, dot_radius_px, density_falloff, noise_sigma,
                              blur_sigma, lighting_gradient, stray_dots)
    rng = np.random.default_rng(seed)
    parts = []
    for apex, i, o, disc in ((apex_px, inner_deg, outer_deg, "px"), (apex_nx, inner_nx, outer_nx, "nx")):
        length = 0.8 * float(apex[1]) if length_px is None else float(length_px)
        th_l, th_r = _disc_to_image_thetas(i, o, disc)
        parts.append(_fan_dots(rng, apex=apex, theta_left=th_l, theta_right=th_r, n_dots=n_dots,
                               length=length, density_falloff=density_falloff, profile="uniform"))
    if stray_dots:
        parts.append(rng.uniform((0, 0), (width, height), (stray_dots, 2)))
    return _render(width, height, np.vstack(parts), rng=rng, dot_radius_px=dot_radius_px,
                   noise_sigma=noise_sigma, blur_sigma=blur_sigma, lighting_gradient=lighting_gradient,
                   dark_dots=False)
