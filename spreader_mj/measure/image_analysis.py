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

    ``confidence`` in [0, 1] is the product of four factors, each 1 when the
    measurement looks sound:

    * ``n_foreground_px / 2000`` capped at 1 (enough stream pixels);
    * the number of radial bands that produced an edge point on the worse edge,
      divided by 6, capped at 1 (the edge was seen over a useful length);
    * ``exp(-e / 1 deg)`` where ``e`` is the angle that the worse edge's RMS
      point-to-line residual subtends over the fitted radial span (straightness);
    * ``exp(-d / 3 deg)`` where ``d`` is the mean disagreement between the
      contour fit (the study's method) and the final edges (0.5 if the
      contour fit failed).

    On the synthetic test fans it falls below ~0.2 mainly for sparse, noisy
    streams, where errors of 1-3 degrees occur.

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


def preprocess(image, *, polarity: str = "auto", k: float = 4.0, blur_sigma: float = 1.0,
               min_contrast: float = 8.0, background_degree: int = 2) -> Preprocessed:
    """Steps (1)-(2): grayscale, background removal, blur, noise threshold, stray removal, closing."""
    gray = to_gray(image)
    residual = remove_background(gray, polarity=polarity, degree=background_degree, k=k)
    raw, t, blurred = threshold_foreground(residual, k=k, blur_sigma=blur_sigma, min_contrast=min_contrast)
    fg = remove_stray_components(raw)
    spacing, diameter = estimate_dot_spacing(fg)
    closed = close_stream(fg, spacing_px=spacing, dot_diameter_px=diameter) if fg.any() else fg.copy()
    return Preprocessed(gray=gray, residual=blurred, threshold=t, foreground=fg,
                        spacing_px=spacing, dot_diameter_px=diameter, closed=closed)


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
                    radial_range: tuple[float, float], n_bands: int, edge_quantile: float) -> FanMeasurement:
    """Measure one fan inside the boolean ``valid`` part of a preprocessed region."""
    ox, oy = offset
    spacing = pre.spacing_px
    # Apparent dot radius for the envelope model; when the dots all merged
    # and none could be measured, 2 px stands in (the result is insensitive
    # to it within about a factor of two).
    rho = max(pre.dot_diameter_px / 2.0, 2.0)
    closed = pre.closed & valid
    n, labels, stats, _ = cv2.connectedComponentsWithStats(closed.astype(np.uint8), connectivity=8)
    if n <= 1:
        raise ImageAnalysisError("no stream found: nothing stands out of the background noise")
    main = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = labels == main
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
    a = np.asarray(apex, float).reshape(2) - (ox, oy) if apex_fixed else _lowest_dense_point(region, spacing)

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

    span = max(r_hi - r_lo, 1.0)
    c_count = min(1.0, n_fg / 2000.0)
    c_points = min(1.0, min(final.n_left, final.n_right) / 6.0)
    c_straight = math.exp(-math.degrees(max(final.res_left, final.res_right) / span) / 1.0)
    if contour_edges is None:
        c_agree = 0.5
    else:
        c_agree = math.exp(-0.5 * (abs(c_inner - inner) + abs(c_outer - outer)) / 3.0)
    confidence = float(np.clip(c_count * c_points * c_straight * c_agree, 0.0, 1.0))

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
                edge_quantile: float = 0.01) -> FanMeasurement:
    """Measure one disc's stream: inner and outer edge angles and the scattering angle.

    image: HxW or HxWx3 (BGR) uint8 / uint16 / float.  roi: (x0, y0, x1, y1)
    pixel box to analyse.  apex: (x, y) of the outlet in full-image pixels, or
    None to estimate it as the intersection of the two fitted edges (started
    from the lowest dense point of the stream).  With a given apex the edge
    lines are still fitted freely (a dot-radius offset must not rotate them);
    the apex only anchors the radial bands.  radial_range: the part of the
    stream, as fractions of its length from the apex, whose edges are fitted
    ("near the outlet", before gravity bends the trajectories).  polarity:
    "bright" stream on a dark background (renders), "dark" particles against
    the sky, or "auto".  edge_quantile: the extreme angle quantile of the
    refinement (0.01 = the 1 % / 99 % of the notes); n_bands: radial bands
    per edge.

    Raises:
      ImageAnalysisError: no stream stands out, too few stream pixels in the
        region, no fan shape (the edges cannot be fitted or coincide), or a
        roi that is empty, too small or outside the image.
      ValueError: malformed arguments (disc, image shape, ranges).
    """
    _check_disc(disc)
    arr = _check_fit_args(image, radial_range, n_bands, edge_quantile)
    x0, y0, x1, y1 = _validate_roi(roi, arr.shape)
    pre = preprocess(arr[y0:y1, x0:x1], polarity=polarity)
    if not pre.foreground.any():
        raise ImageAnalysisError("no stream found: nothing stands out of the background noise")
    valid = np.ones(pre.foreground.shape, bool)
    return _measure_region(pre, valid, disc=disc, apex=apex, offset=(x0, y0), radial_range=radial_range,
                           n_bands=n_bands, edge_quantile=edge_quantile)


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
                 n_bands: int = 10, edge_quantile: float = 0.01) -> DualMeasurement:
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
    pre = preprocess(arr[y0:y1, x0:x1], polarity=polarity)
    if np.count_nonzero(pre.foreground) < 2 * MIN_FOREGROUND_PX:
        raise ImageAnalysisError("no stream found: too few foreground pixels for two fans")
    if split_x is not None:
        sx = float(split_x) - x0
    elif apex_px is not None and apex_nx is not None:
        sx = 0.5 * (float(apex_px[0]) + float(apex_nx[0])) - x0
    else:
        sx = _split_column(pre.foreground, pre.spacing_px)
    w = pre.foreground.shape[1]
    if not (MIN_REGION_SIDE_PX <= sx <= w - MIN_REGION_SIDE_PX):
        raise ImageAnalysisError(f"split column {sx + x0:.0f} leaves no room for one of the fans")
    cols = np.arange(w)[None, :]
    valid_px = np.broadcast_to(cols < sx, pre.foreground.shape)
    valid_nx = np.broadcast_to(cols >= sx, pre.foreground.shape)
    kw = dict(offset=(x0, y0), radial_range=radial_range, n_bands=n_bands, edge_quantile=edge_quantile)
    try:
        m_px = _measure_region(pre, valid_px, disc="px", apex=apex_px, **kw)
        m_nx = _measure_region(pre, valid_nx, disc="nx", apex=apex_nx, **kw)
    except ImageAnalysisError as exc:
        raise ImageAnalysisError(f"dual image: {exc}") from exc
    return DualMeasurement(
        px=m_px,
        nx=m_nx,
        overall_scattering_angle_deg=m_px.outer_edge_deg + m_nx.outer_edge_deg,
        overlap_separation_deg=m_px.inner_edge_deg + m_nx.inner_edge_deg,
        split_x=float(sx + x0),
    )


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
