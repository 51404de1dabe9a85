"""``spreader-mj angle``: scattering angles of a stream measured from an image.

Runs :mod:`spreader_mj.measure.image_analysis` on a render or a photograph, prints the
angles (JSON with ``--json``) and writes an annotated copy next to the image
as ``<stem>_angles.png``.  An image without a measurable stream is an error
(exit status 2, the reason on stderr, nothing on stdout and no overlay),
never a number; so is a stream whose edges are not measured with
confidence: ``confidence`` = exp(-SE / 0.5 deg), SE the larger standard
error of the two edge lines' angles from the scatter of their edge points,
and a fan below ``image_analysis.MIN_CONFIDENCE`` (0.22, SE > 0.75 deg) is
refused (see :class:`spreader_mj.measure.image_analysis.FanMeasurement`).
With ``--disc dual`` both fans must pass.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from spreader_mj.measure.image_analysis import ImageAnalysisError, draw_overlay, load_image, measure_dual, measure_fan, mirror_single


def _numbers(text: str, n: int, name: str) -> tuple[float, ...]:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return values


def _roi(text: str) -> tuple[float, ...]:
    return _numbers(text, 4, "--roi x0,y0,x1,y1")


def _point(text: str) -> tuple[float, ...]:
    return _numbers(text, 2, "--apex x,y")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "angle", help="measure a stream's scattering angles from an image",
        description="Grayscale, preprocessing, Canny, contours, robust edge fits and angles (SPEC 4.3) on "
                    "an image taken from the throw side looking along -y. Edge angles are from the image "
                    "vertical, positive when the edge leans away from the central plane; scattering = "
                    "outer - inner. Writes <stem>_angles.png next to the image.")
    p.add_argument("image", metavar="IMAGE", help="image file (PNG, JPEG, ... as OpenCV reads it)")
    p.add_argument("--disc", choices=("px", "nx", "dual"), default="px",
                   help="px: the +x disc's stream (central plane to its image right); nx: the mirror; "
                        "dual: both fans in one image (px on the left)")
    p.add_argument("--roi", type=_roi, default=None, metavar="x0,y0,x1,y1", help="pixel box to analyse")
    p.add_argument("--apex", type=_point, default=None, metavar="x,y",
                   help="outlet point in pixels (single disc); estimated from the edges if omitted")
    p.add_argument("--json", action="store_true", help="print JSON instead of lines")
    p.set_defaults(func=run_angle)


def _fan_lines(prefix: str, d: dict) -> list[str]:
    return [
        f"{prefix}inner_edge_deg        {d['inner_edge_deg']:+.2f}",
        f"{prefix}outer_edge_deg        {d['outer_edge_deg']:+.2f}",
        f"{prefix}scattering_angle_deg  {d['scattering_angle_deg']:.2f}",
        f"{prefix}apex_px               {d['apex_px'][0]:.1f}, {d['apex_px'][1]:.1f}",
        f"{prefix}confidence            {d['confidence']:.2f}",
    ]


def run_angle(args: argparse.Namespace) -> int:
    path = Path(args.image)
    try:
        image = load_image(path)
        if args.disc == "dual":
            if args.apex is not None:
                raise ImageAnalysisError("--apex is for one disc; with --disc dual the apexes are estimated")
            m = measure_dual(image, roi=args.roi)
            out = m.to_dict()
            # The headline keys stay numbers in every mode: for two discs they
            # are the symmetric-equivalent single disc (mean of the two edges),
            # so that 2 * outer and 2 * inner are the overall and the
            # overlap/separation angles, and scattering_angle_deg is the
            # combined stream's.  Per-disc values are under "px" and "nx".
            out["inner_edge_deg"] = 0.5 * (m.px.inner_edge_deg + m.nx.inner_edge_deg)
            out["outer_edge_deg"] = 0.5 * (m.px.outer_edge_deg + m.nx.outer_edge_deg)
            out["scattering_angle_deg"] = m.overall_scattering_angle_deg
        else:
            m = measure_fan(image, disc=args.disc, roi=args.roi, apex=args.apex)
            out = m.to_dict()
            out["mirrored"] = mirror_single(m)
    except ValueError as exc:  # ImageAnalysisError and unsupported image layouts
        print(f"spreader-mj angle: error: {exc}", file=sys.stderr)
        return 2

    overlay_path = path.with_name(f"{path.stem}_angles.png")
    if not cv2.imwrite(str(overlay_path), draw_overlay(image, m)):
        print(f"spreader-mj angle: error: could not write the overlay {overlay_path}", file=sys.stderr)
        return 1
    out["image"] = str(path)
    out["overlay"] = str(overlay_path)

    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    if args.disc == "dual":
        lines = _fan_lines("px.", out["px"]) + _fan_lines("nx.", out["nx"]) + [
            f"scattering_angle_deg          {out['scattering_angle_deg']:.2f}  (combined stream)",
            f"overall_scattering_angle_deg  {out['overall_scattering_angle_deg']:.2f}",
            f"overlap_separation_deg        {out['overlap_separation_deg']:+.2f}"
            + ("  (overlap)" if out["overlap_separation_deg"] < 0 else "  (separation)"),
        ]
    else:
        lines = _fan_lines("", out) + [
            f"mirrored overall_scattering_angle_deg  {out['mirrored']['overall_scattering_angle_deg']:.2f}",
            f"mirrored overlap_separation_deg        {out['mirrored']['overlap_separation_deg']:+.2f}",
        ]
    lines.append(f"overlay               {overlay_path}")
    print("\n".join(lines))
    return 0
