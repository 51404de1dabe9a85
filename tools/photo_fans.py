"""Photo-like test images of spreader streams with known edges, and images that must be refused.

The images imitate a photograph taken from the throw side looking along -y
(SPEC §4.3): image vertical = world z, image right = world -x, so the px
(+x) disc is on the image left and its central plane to its image right.
Each picture holds:

* uneven light: a sky gradient, a vignette and a soft bright patch;
* the machine near the apex: each disc seen nearly edge-on as a shaded grey
  ellipse with darker blades, the hopper as a grey trapezoid above the discs
  (behind the stream, which passes in front of it), a chassis post and the
  ground at the bottom;
* the stream: dots whose directions are spread *uniformly* between the two
  known edges, so that its envelope and its angular density's half-peak
  edges both lie on them (one truth for either definition), with a density
  that falls with distance from the apex (``falloff``: areal density
  ~ r**-falloff); bright granules on a dark scene or dark ones against a
  bright sky;
* stray dots (dust, the ground's granules) over the whole frame, a slight
  optical blur and Gaussian sensor noise.

The truth is in the study's convention: each edge's angle from the
vertical, positive when it leans away from the central plane.
:func:`photo_fan` draws one picture; :func:`benchmark_cases` is the set the
benchmark (``tools/bench_image_analysis.py``) and the tests measure: fans
10-60 deg wide leaning either way, sparse and dense, for ``px``, ``nx`` and
``dual``, and the pictures that must be refused (no stream, pure noise, a
blob of light at the outlet, a stream whose density fades out with no edge).

    python tools/photo_fans.py OUT_DIR      # writes the benchmark set as PNGs with truth.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

WIDTH_PX, HEIGHT_PX = 960, 720
KINDS = ("fan", "empty", "noise", "blob", "fuzzy")
# A fuzzy stream's directions: normal about the middle, this share of the nominal width as sigma.
FUZZY_SIGMA_SHARE = 0.4


@dataclass(frozen=True)
class PhotoCase:
    """One picture: what is in it and how it is taken.

    ``edges``: {disc: (inner_deg, outer_deg)} for each stream in the
    picture ("px", "nx" or both); ``disc``: what ``angle --disc`` measures
    ("px", "nx" or "dual").  ``n_dots`` per stream; ``falloff`` in [0, 2);
    ``noise_sigma`` in grey levels; ``dark_dots``: dark granules against a
    bright sky.  ``kind``: "fan" (must be measured), "empty" (the machine,
    no stream), "noise" (pure noise and stray dots, no machine), "blob"
    (a smooth glare at the outlet) or "fuzzy" (a stream plain to see but
    with no edges: its directions spread normally about the middle of
    ``edges``, sigma FUZZY_SIGMA_SHARE of its width, so that its density
    fades out instead of stopping): all but "fan" must be refused.
    """

    name: str
    disc: str
    edges: dict = field(default_factory=dict)
    kind: str = "fan"
    n_dots: int = 4000
    falloff: float = 1.0
    noise_sigma: float = 10.0
    stray_dots: int = 120
    dark_dots: bool = False
    seed: int = 0

    @property
    def must_refuse(self) -> bool:
        return self.kind != "fan"


def _apexes(disc: str) -> dict:
    """Outlet pixel of each disc: 0.15 of the height above the bottom, 60 px either side of the centre."""
    y = int(HEIGHT_PX * 0.85)
    c = WIDTH_PX // 2
    if disc == "dual":
        return {"px": (c - 60.0, y), "nx": (c + 60.0, y)}
    # One disc: the central plane lies 60 px toward its image-inner side.
    return {"px": (c - 60.0, y)} if disc == "px" else {"nx": (c + 60.0, y)}


def _lighting(rng, dark_sky: bool) -> np.ndarray:
    yy, xx = np.mgrid[0:HEIGHT_PX, 0:WIDTH_PX].astype(np.float32)
    X, Y = xx / WIDTH_PX * 2 - 1, yy / HEIGHT_PX * 2 - 1
    gx, gy = rng.uniform(-1, 1, 2)
    base = 175.0 if dark_sky else 45.0
    img = base + 30.0 * (gx * X + gy * Y)
    img *= 1.0 - 0.25 * (X**2 + Y**2)  # vignette
    cx, cy, s = rng.uniform(-0.7, 0.7), rng.uniform(-0.8, 0.2), rng.uniform(0.3, 0.6)
    img += 30.0 * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))  # a soft bright patch
    return img.astype(np.float32)


def _draw_machine(img: np.ndarray, apexes: dict, rng, dark_sky: bool) -> None:
    """Ground, chassis, hopper and discs, shaded flat greys (drawn in place)."""
    grey = 120.0 if dark_sky else 95.0
    y_apex = next(iter(apexes.values()))[1]
    c = WIDTH_PX / 2
    # Ground: a darker band with soft texture, below the discs.
    gy = int(y_apex + 55)
    tex = cv2.GaussianBlur(rng.normal(0, 6, (HEIGHT_PX - gy, WIDTH_PX)).astype(np.float32), (0, 0), 3)
    img[gy:] = 0.6 * img[gy:] + 20.0 + tex
    # Chassis post from the discs to the ground.
    cv2.rectangle(img, (int(c - 12), int(y_apex + 10)), (int(c + 12), gy + 20), grey - 35, -1, cv2.LINE_AA)
    # Hopper behind the stream: a trapezoid, wide at the top, its bottom just above the discs.
    top, bot = y_apex - 0.32 * HEIGHT_PX, y_apex - 25
    pts = np.array([[c - 230, top], [c + 230, top], [c + 80, bot], [c - 80, bot]], np.float32)
    hop = np.zeros_like(img)
    cv2.fillPoly(hop, [np.round(pts * 16).astype(np.int32)], 1.0, cv2.LINE_AA, 4)
    # Shaded: lighter on one side, as lit from the side.
    yy, xx = np.mgrid[0:HEIGHT_PX, 0:WIDTH_PX].astype(np.float32)
    shade = grey + 25.0 * (xx - c) / 230.0
    img[:] = img * (1 - hop) + shade * hop
    cv2.rectangle(img, (int(c - 232), int(top - 6)), (int(c + 232), int(top + 4)), grey + 30, -1, cv2.LINE_AA)
    for d, (ax, ay) in apexes.items():
        # The disc, seen nearly edge-on, tilted down toward the central plane; the outlet on its outer rim.
        toward = 1.0 if d == "px" else -1.0
        centre = (ax - toward * 66.0, ay + 12.0)
        tilt = toward * 8.0
        cv2.ellipse(img, (int(centre[0] * 16), int(centre[1] * 16)), (int(80 * 16), int(14 * 16)), tilt, 0, 360,
                    grey + 20, -1, cv2.LINE_AA, 4)
        cv2.ellipse(img, (int(centre[0] * 16), int(centre[1] * 16)), (int(80 * 16), int(14 * 16)), tilt, 0, 180,
                    grey - 25, -1, cv2.LINE_AA, 4)
        for k in range(4):  # blades standing on the disc
            bx = centre[0] + 60.0 * math.cos(rng.uniform(0, 2 * math.pi))
            cv2.rectangle(img, (int(bx - 7), int(centre[1] - 18)), (int(bx + 7), int(centre[1] - 2)),
                          grey - 45, -1, cv2.LINE_AA)


def _stream_dots(rng, apex, inner_deg: float, outer_deg: float, disc: str, n: int, falloff: float,
                 fuzzy: bool = False) -> np.ndarray:
    """(n, 2) dot centres spread uniformly in angle between the edges, areal density ~ r**-falloff.

    ``fuzzy``: spread normally about the middle instead (no edges).
    """
    # Image angle from image-up, positive to the right; the px disc leans away toward the image left.
    lo, hi = (-outer_deg, -inner_deg) if disc == "px" else (inner_deg, outer_deg)
    th = np.radians(rng.normal(0.5 * (lo + hi), FUZZY_SIGMA_SHARE * (hi - lo), n) if fuzzy
                    else rng.uniform(lo, hi, n))
    length = 0.8 * apex[1]
    p = 2.0 - falloff
    r0 = 0.02 * length
    r = (r0**p + rng.random(n) * (length**p - r0**p)) ** (1.0 / p)
    return np.column_stack([apex[0] + r * np.sin(th), apex[1] - r * np.cos(th)])


def _dots_layer(rng, xy: np.ndarray) -> np.ndarray:
    layer = np.zeros((HEIGHT_PX, WIDTH_PX), np.float32)
    for (x, y), rad, lev in zip(xy, rng.uniform(1.4, 2.6, len(xy)), rng.uniform(0.6, 1.0, len(xy))):
        if -5 < x < WIDTH_PX + 5 and -5 < y < HEIGHT_PX + 5:
            cv2.circle(layer, (int(round(x * 16)), int(round(y * 16))), int(round(rad * 16)), float(lev), -1,
                       cv2.LINE_AA, 4)
    return np.minimum(layer, 1.0)


def photo_fan(case: PhotoCase) -> tuple[np.ndarray, dict]:
    """(BGR uint8 HEIGHT_PX x WIDTH_PX image, truth) for ``case``.

    truth: {"edges": {disc: {"inner_edge_deg", "outer_edge_deg"}}, "apex_px": {disc: [x, y]},
    "must_refuse": bool}.
    """
    if case.kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {case.kind!r}")
    if case.disc not in ("px", "nx", "dual"):
        raise ValueError(f"disc must be px, nx or dual, got {case.disc!r}")
    if not 0.0 <= case.falloff < 2.0 or case.noise_sigma < 0 or case.n_dots < 0 or case.stray_dots < 0:
        raise ValueError("need 0 <= falloff < 2 and noise_sigma, n_dots, stray_dots >= 0")
    rng = np.random.default_rng(case.seed)
    apexes = _apexes(case.disc)
    img = _lighting(rng, case.dark_dots)
    if case.kind != "noise":
        _draw_machine(img, apexes, rng, case.dark_dots)
    dots = [rng.uniform((0, 0), (WIDTH_PX, HEIGHT_PX), (case.stray_dots, 2))]
    if case.kind in ("fan", "fuzzy"):
        for d, (i, o) in case.edges.items():
            if not -80.0 < i < o < 80.0:
                raise ValueError(f"edges of {d} must satisfy -80 < inner < outer < 80, got {i}, {o}")
            dots.append(_stream_dots(rng, apexes[d], i, o, d, case.n_dots, case.falloff,
                                     fuzzy=case.kind == "fuzzy"))
    layer = _dots_layer(rng, np.vstack(dots))
    if case.kind == "blob":
        # Glare at the outlet: a large smooth bright patch, no granules in it.
        ax, ay = next(iter(apexes.values()))
        yy, xx = np.mgrid[0:HEIGHT_PX, 0:WIDTH_PX].astype(np.float32)
        layer = np.maximum(layer, 0.9 * np.exp(-((xx - ax) ** 2 + (yy - ay + 120) ** 2) / (2 * 70.0**2)))
    # Granules catch the light: bright on a dark scene, dark against the sky.
    img = img * (1 - layer) + (30.0 if case.dark_dots else 235.0) * layer
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    img = img + rng.normal(0.0, case.noise_sigma, img.shape).astype(np.float32)
    g8 = np.clip(np.round(img), 0, 255).astype(np.uint8)
    truth = {"edges": {d: {"inner_edge_deg": float(i), "outer_edge_deg": float(o)} for d, (i, o) in case.edges.items()}
             if case.kind == "fan" else {},
             "apex_px": {d: [float(v) for v in a] for d, a in apexes.items()},
             "must_refuse": case.must_refuse}
    return cv2.cvtColor(g8, cv2.COLOR_GRAY2BGR), truth


def benchmark_cases(n: int = 24, *, seed: int = 2026) -> list[PhotoCase]:
    """``n`` fans drawn at random (fixed seed) plus the ten pictures that must be refused.

    Fans: widths 10-60 deg, the inner edge -35..+15 deg (leaning toward or
    away from the central plane), px / nx / dual in turn, 1500-9000 dots per
    stream (sparse to dense), falloff 0.5-1.4, noise 2-14 grey levels,
    60-150 stray dots, a quarter dark granules against a bright sky.
    """
    rng = np.random.default_rng(seed)
    cases = []
    for i in range(n):
        disc = ("px", "nx", "dual")[i % 3]
        width = float(rng.uniform(10, 60))
        inner = float(rng.uniform(-35, 15))
        edges = {"px": (inner, inner + width), "nx": (inner, inner + width)}
        if disc == "dual":
            # The two streams need not be mirror images.
            inner2 = float(np.clip(inner + rng.uniform(-5, 5), -35, 15))
            edges["nx"] = (inner2, inner2 + float(np.clip(width + rng.uniform(-5, 5), 10, 60)))
        else:
            edges = {disc: edges[disc]}
        cases.append(PhotoCase(
            name=f"fan{i:02d}_{disc}", disc=disc, edges=edges, n_dots=int(rng.integers(1500, 9000)),
            falloff=float(rng.uniform(0.5, 1.4)), noise_sigma=float(rng.uniform(2, 14)),
            stray_dots=int(rng.integers(60, 151)), dark_dots=bool(rng.random() < 0.25), seed=seed + i))
    for j, (kind, disc) in enumerate([("empty", "px"), ("empty", "dual"), ("noise", "px"), ("noise", "dual"),
                                      ("blob", "px"), ("blob", "nx"), ("empty", "nx"), ("noise", "nx")]):
        cases.append(PhotoCase(name=f"refuse{j}_{kind}_{disc}", disc=disc, kind=kind, noise_sigma=14.0,
                               stray_dots=120, dark_dots=j % 2 == 1, seed=seed + 100 + j))
    for j, (disc, edges) in enumerate([("px", {"px": (-5.0, 30.0)}), ("nx", {"nx": (0.0, 45.0)})], start=8):
        cases.append(PhotoCase(name=f"refuse{j}_fuzzy_{disc}", disc=disc, kind="fuzzy", edges=edges,
                               noise_sigma=8.0, seed=seed + 100 + j))
    return cases


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write the benchmark's photo-like fan pictures and their truth.json.")
    parser.add_argument("out_dir", metavar="OUT_DIR", help="directory for the pictures (made if missing)")
    out = Path(parser.parse_args(argv).out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth = {}
    for case in benchmark_cases():
        img, t = photo_fan(case)
        cv2.imwrite(str(out / f"{case.name}.png"), img)
        truth[case.name] = {**t, "case": asdict(case)}
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    print(f"{len(truth)} pictures and truth.json written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
