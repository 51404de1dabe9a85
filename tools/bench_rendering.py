"""Render time per frame of the study's view, and image-analysis time per image.

    python tools/bench_rendering.py                 # a real 1.05 s single-disc run's snapshot
    python tools/bench_rendering.py --synthetic 3000 --frames 20

Prints the GL backend and renderer, the first render (context creation
included), then the median and spread of later renders, for the snapshot of
a real run (default) and for synthetic clouds of N spheres; then the time of
``measure_fan`` on the rendered images. The resolution is the config's
(640 x 480 by default) unless ``--width/--height`` say otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spreader_mj.measure import image_analysis as ia  # noqa: E402
from spreader_mj.measure import metrics  # noqa: E402
from spreader_mj.measure import rendering as R  # noqa: E402
from spreader_mj.machine.model import build_model  # noqa: E402
from spreader_mj.config.params import Config  # noqa: E402

ORTHO = {"orthographic": True, "distance_m": 20.0, "height_m": 2.0, "view_height_m": 6.0}


def _times(fn, frames: int) -> tuple[float, list[float]]:
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(frames):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return first, ts, out


def _report(label: str, first: float, ts: list[float]) -> None:
    q = np.percentile(ts, [10, 50, 90]) * 1e3
    print(f"  {label:<44s} first {first * 1e3:7.1f} ms   median {q[1]:7.1f} ms   "
          f"p10-p90 {q[0]:.1f}-{q[2]:.1f} ms   ({len(ts)} frames)")


def _gl_renderer() -> str:
    try:
        from OpenGL import GL
        return GL.glGetString(GL.GL_RENDERER).decode()
    except Exception as exc:  # informational only
        return f"unknown ({type(exc).__name__})"


def _analyse(image_rgb, apex_uv, frames: int) -> None:
    bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)

    def run():
        try:
            return ia.measure_fan(bgr, disc="px", apex=apex_uv, radial_range=R.RADIAL_RANGE,
                                  edge_quantile=R.EDGE_QUANTILE)
        except ia.ImageAnalysisError as exc:
            return exc

    first, ts, out = _times(run, frames)
    _report("measure_fan", first, ts)
    if isinstance(out, Exception):
        print(f"    (not measured: {out})")
    else:
        print(f"    inner {out.inner_edge_deg:+.2f} deg, outer {out.outer_edge_deg:+.2f} deg")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20, help="timed renders after the first (default 20)")
    ap.add_argument("--synthetic", type=int, nargs="*", default=[1000, 3000],
                    help="sphere counts of synthetic clouds (default 1000 3000)")
    ap.add_argument("--no-run", action="store_true", help="skip the real run's snapshot")
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    args = ap.parse_args(argv)
    size = {k: v for k, v in (("width_px", args.width), ("height_px", args.height)) if v}

    cfg = Config().replace(run={"scene": "single", "duration_s": 1.05}, camera=size)
    print(f"backend MUJOCO_GL={R.select_backend()}, mujoco {mujoco.__version__}, "
          f"{cfg.camera.width_px} x {cfg.camera.height_px} px, spheres {R.SPHERE_SLICES} x {R.SPHERE_STACKS}")

    model, _, _ = build_model(cfg)
    rng = np.random.default_rng(0)
    apex = np.array([0.16, 0.0, 0.24])
    for n in args.synthetic:
        # A 25 deg fan of n 4 mm spheres, 3 m long, in the orthographic study view.
        th = np.radians(rng.uniform(-5.0, 20.0, n))
        r = rng.uniform(0.06, 3.0, n)
        pts = np.column_stack([apex[0] + r * np.sin(th), rng.uniform(-0.3, 0.3, n), apex[2] + r * np.cos(th)])
        c = cfg.replace(camera={**ORTHO, **size})
        first, ts, img = _times(lambda: R.render_points(c, model, pts, np.full(n, 0.004)), args.frames)
        print(f"synthetic fan, {n} spheres (GL renderer: {_gl_renderer()})")
        _report("render_points", first, ts)
        _analyse(img, tuple(R.project_points(c, apex[None])[0]), max(3, args.frames // 4))

    if not args.no_run:
        from spreader_mj.sim.simulation import simulate
        t0 = time.perf_counter()
        result = simulate(cfg, keep_snapshot_qpos=True)
        print(f"real run: simulated 1.05 s in {time.perf_counter() - t0:.1f} s", end="")
        if result.stopped is not None:
            print(f"; stopped: {result.stopped['message']}")
            return 1
        air = R.airborne_at_snapshot(result)
        print(f"; {int(air.sum())} parcels airborne at the snapshot")
        import dataclasses
        for name, camera in (("default camera", size), ("orthographic 20 m", {**ORTHO, **size})):
            res = dataclasses.replace(result, config=cfg.replace(camera=camera))
            seen = int(R.visible(res.config, result.snapshot_pos_m[air]).sum())
            first, ts, img = _times(lambda: R.render_snapshot(res), args.frames)
            print(f"snapshot, {name} ({seen} parcels in view)")
            _report("render_snapshot", first, ts)
            a = metrics.outlet_point(result.events.exit_pos_m, result.events.disc, side=1)
            _analyse(img, tuple(R.project_points(res.config, a[None])[0]), max(3, args.frames // 4))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
