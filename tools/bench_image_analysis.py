"""Benchmark of the scattering-angle image pipeline on synthetic 640x480 fans.

Prints the analysis time per image (mean / median of measure_fan, image
generation not included) and the accuracy (mean / max absolute error of the
inner edge, outer edge and scattering angle against the generator's known
edges) for the final result and for the two earlier stages: the study's
contour fit and the quantile refinement.

    python tools/bench_image_analysis.py [--n 20] [--seed 2024] [--repeat 3] [--json]
    python tools/bench_image_analysis.py --photos [--n 24] [--json]

``--photos`` measures the photo-like pictures of ``tools/photo_fans.py``
instead (the machine in the frame, uneven light, noise, stray dots, px / nx
/ dual, and pictures that must be refused) as ``spreader-mj angle`` does,
refusals included, and prints how many fans were measured, their mean and
worst edge errors against the targets (mean <= 1 deg, worst <= 2.5 deg) and
how many refusals were due and given.

The cases are drawn at random (fixed seed) over: widths 15-60 deg, edges
leaning both ways, px and nx, 1500-8000 dots, density falloff 0.4-1.4, noise
0-20 grey levels, blur 0-1.5 px, lighting gradient 0-0.6, 0-120 stray dots,
dot radius 1.5-3 px, a quarter of them dark particles on a bright sky.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spreader_mj.measure import image_analysis as ia  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import photo_fans  # noqa: E402

MEAN_TARGET_DEG, WORST_TARGET_DEG = 1.0, 2.5


def measure_photo(image, disc: str) -> dict:
    """{disc: FanMeasurement} as ``spreader-mj angle --disc`` measures; ImageAnalysisError on refusal."""
    if disc == "dual":
        m = ia.measure_dual(image)
        return {"px": m.px, "nx": m.nx}
    return {disc: ia.measure_fan(image, disc=disc)}


def photo_benchmark(n: int) -> dict:
    """Every picture of ``photo_fans.benchmark_cases(n)`` measured: errors, refusals, wrong numbers."""
    rows, times = [], []
    for case in photo_fans.benchmark_cases(n):
        img, truth = photo_fans.photo_fan(case)
        t0 = time.perf_counter()
        try:
            fans = measure_photo(img, case.disc)
            outcome = None
        except ia.ImageAnalysisError as exc:
            fans, outcome = {}, str(exc)
        times.append(time.perf_counter() - t0)
        row = {"name": case.name, "must_refuse": case.must_refuse, "refused": outcome}
        if fans and not case.must_refuse:
            row["errors_deg"] = {d: [m.inner_edge_deg - truth["edges"][d]["inner_edge_deg"],
                                     m.outer_edge_deg - truth["edges"][d]["outer_edge_deg"]]
                                 for d, m in fans.items()}
            row["confidence"] = {d: m.confidence for d, m in fans.items()}
        rows.append(row)
    fans_due = [r for r in rows if not r["must_refuse"]]
    measured = [r for r in fans_due if r["refused"] is None]
    err = np.abs([e for r in measured for pair in r["errors_deg"].values() for e in pair])
    refusals_due = [r for r in rows if r["must_refuse"]]
    return {
        "pictures": len(rows),
        "fans": len(fans_due),
        "fans_measured": len(measured),
        "fans_refused": [f"{r['name']}: {r['refused']}" for r in fans_due if r["refused"] is not None],
        "edges_measured": int(err.size),
        "edge_error_deg": {"mean_abs": float(err.mean()), "max_abs": float(err.max())} if err.size else None,
        "refusals_due": len(refusals_due),
        "refusals_given": sum(r["refused"] is not None for r in refusals_due),
        "wrong_numbers": [r["name"] for r in refusals_due if r["refused"] is None],
        "time_s": {"mean": statistics.fmean(times), "max": max(times)},
        "rows": rows,
    }


def print_photo_benchmark(s: dict) -> bool:
    """Print the figures; True when every target is met."""
    e = s["edge_error_deg"]
    ok = (e is not None and e["mean_abs"] <= MEAN_TARGET_DEG and e["max_abs"] <= WORST_TARGET_DEG
          and not s["wrong_numbers"] and s["fans_measured"] == s["fans"])
    print(f"photo-like pictures: {s['pictures']} ({s['fans']} with fans, {s['refusals_due']} to be refused); "
          f"time per picture mean {s['time_s']['mean']:.2f} s, max {s['time_s']['max']:.2f} s")
    print(f"fans measured: {s['fans_measured']} of {s['fans']} ({s['edges_measured']} edges)")
    if e is not None:
        print(f"edge error: mean |err| {e['mean_abs']:.2f} deg (target <= {MEAN_TARGET_DEG}), "
              f"worst {e['max_abs']:.2f} deg (target <= {WORST_TARGET_DEG})")
    print(f"refusals due: {s['refusals_due']}, given: {s['refusals_given']}; wrong numbers given: "
          f"{len(s['wrong_numbers'])} {s['wrong_numbers'] or ''}")
    for f in s["fans_refused"]:
        print(f"fan refused: {f}")
    print("targets met" if ok else "targets NOT met")
    return ok


def make_cases(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    cases = []
    for i in range(n):
        width = float(rng.uniform(15, 60))
        inner = float(rng.uniform(-35, 20))
        outer = min(inner + width, 65.0)
        inner = outer - width
        cases.append(dict(
            inner_deg=inner, outer_deg=outer, disc=str(rng.choice(["px", "nx"])),
            n_dots=int(rng.integers(1500, 8000)), density_falloff=float(rng.uniform(0.4, 1.4)),
            noise_sigma=float(rng.uniform(0, 20)), blur_sigma=float(rng.uniform(0, 1.5)),
            lighting_gradient=float(rng.uniform(0, 0.6)), stray_dots=int(rng.choice([0, 30, 60, 120])),
            dot_radius_px=float(rng.uniform(1.5, 3.0)), dark_dots=bool(rng.random() < 0.25),
            apex=(int(rng.integers(270, 370)), int(rng.integers(400, 450))), seed=seed * 1000 + i))
    return cases


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="number of synthetic images (default 20)")
    ap.add_argument("--seed", type=int, default=2024, help="seed of the case draw (default 2024)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per image; the fastest counts (default 3)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--photos", action="store_true", help="the photo-like pictures of tools/photo_fans.py")
    args = ap.parse_args(argv)
    if args.n < 1 or args.repeat < 1:
        ap.error("--n and --repeat must be >= 1")
    if args.photos:
        s = photo_benchmark(args.n if args.n != 20 else 24)
        if args.json:
            print(json.dumps(s, indent=2))
            return 0
        return 0 if print_photo_benchmark(s) else 1

    times, errors, failures = [], {"final": [], "quantile": [], "contour": []}, []
    for c in make_cases(args.n, args.seed):
        img = ia.synthetic_fan(**c)
        best = float("inf")
        try:
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                m = ia.measure_fan(img, disc=c["disc"])
                best = min(best, time.perf_counter() - t0)
        except ia.ImageAnalysisError as exc:
            failures.append(f"{c}: {exc}")
            continue
        times.append(best)
        width = c["outer_deg"] - c["inner_deg"]
        for stage, (i, o) in {
            "final": (m.inner_edge_deg, m.outer_edge_deg),
            "quantile": (m.quantile_inner_edge_deg, m.quantile_outer_edge_deg),
            "contour": (m.contour_inner_edge_deg, m.contour_outer_edge_deg),
        }.items():
            errors[stage].append((i - c["inner_deg"], o - c["outer_deg"], (o - i) - width))

    summary = {
        "images": args.n,
        "measured": len(times),
        "failures": failures,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}",
        "time_ms": {"mean": 1e3 * statistics.fmean(times), "median": 1e3 * statistics.median(times)}
        if times else None,
        "accuracy_deg": {},
    }
    for stage, rows in errors.items():
        if not rows:
            continue
        a = np.abs(np.array(rows, dtype=float))
        s = np.array(rows, dtype=float).mean(axis=0)
        summary["accuracy_deg"][stage] = {
            name: {"mean_abs": float(a[:, k].mean()), "max_abs": float(a[:, k].max()), "mean_signed": float(s[k])}
            for k, name in enumerate(("inner", "outer", "scattering"))}

    if args.json:
        print(json.dumps(summary, indent=2))
        return 0 if not failures else 1
    print(f"scattering-angle pipeline on {args.n} synthetic 640x480 fans ({summary['machine']})")
    if times:
        print(f"analysis time per image: mean {summary['time_ms']['mean']:.0f} ms, "
              f"median {summary['time_ms']['median']:.0f} ms (fastest of {args.repeat} runs each)")
    print(f"{'stage':10s} {'edge':11s} {'mean |err|':>10s} {'max |err|':>10s} {'mean err':>9s}  (deg)")
    for stage, d in summary["accuracy_deg"].items():
        for name, v in d.items():
            print(f"{stage:10s} {name:11s} {v['mean_abs']:10.2f} {v['max_abs']:10.2f} {v['mean_signed']:+9.2f}")
    for f in failures:
        print(f"FAILED: {f}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
