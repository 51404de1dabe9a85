"""Evaluating metrics at parameter points: the simulator through the sweep, or any function.

Shared by :mod:`spreader_mj.study.sensitivity` and :mod:`spreader_mj.study.fit`:

* :class:`Factor` and :func:`parse_ranges`: ``--vary SECTION.FIELD=LO:HI``,
  both bounds checked by :func:`spreader_mj.config.params.validate`;
* :func:`metric_value`: a summary.json figure by its dotted name
  (``fan_particles.inner_edge_deg``, ``throw_distance_m.p95``), any path to a
  number, so keys added to summary.json work without code changes;
  :func:`metric_se`: its ``*_se`` companion when summary.json has one;
* evaluators, objects with ``evaluate(points, metrics) -> list[dict]``,
  ``probe(point, metrics)`` and ``standard_errors(name, metrics)``: :class:`SimulatorEvaluator` runs every point as
  a run directory of a sweep (local processes or Dask, resumable, through
  :func:`spreader_mj.study.sweep.run_sweep`), :class:`FunctionEvaluator`
  calls a plain ``f(params: dict) -> dict[metric, value]`` in this process
  (tests: analytic functions in place of the simulator).

A point is ``(name, {section.field: value})``; the name is its run
directory's, so the same point asked again (a rerun of the same command) is
found complete and not simulated again. Every point of one study uses the same
seed (``run.seed``): common random numbers, so differences between points are
the parameters' effect and not a new draw of the feed.
"""

from __future__ import annotations

import dataclasses
import difflib
import io
import json
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TextIO

from spreader_mj.config.params import Config, ParameterError, to_dict
from spreader_mj.study.rundir import COMPLETE_MARKER
from spreader_mj.study.sweep import (RPM, TAU, RunSpec, Sweep, execute_run, run_sweep, summary_metrics)

Point = tuple[str, dict[str, Any]]
"""``(name, {"section.field": value, ...})``: one evaluation and the name of its run directory."""

EVALUATIONS_DIR = "evaluations"
"""The sweep directory of a study's simulations (``OUT/evaluations/runs/NAME/``)."""


# ------------------------------------------------------------------ factors

@dataclasses.dataclass(frozen=True)
class Factor:
    """One varied parameter ``section.field`` over ``[lo, hi]`` (its own units)."""

    key: str
    lo: float
    hi: float

    @property
    def width(self) -> float:
        return self.hi - self.lo


def parse_ranges(items: Sequence[str], base: Config) -> list[Factor]:
    """``--vary SECTION.FIELD=LO:HI`` → factors, each bound checked on ``base``.

    Raises:
      ParameterError: malformed text, LO >= HI, a name given twice, τ/speed
        varied (they are the measurement conditions), or a bound outside the
        parameter's allowed values (the message of
        :func:`~spreader_mj.config.params.validate`, naming the range).
    """
    if not items:
        raise ParameterError("give at least one --vary SECTION.FIELD=LO:HI")
    factors: list[Factor] = []
    known = to_dict(base)
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        section, _, name = key.partition(".")
        parts = text.split(":")
        try:
            lo, hi = (float(p) for p in parts) if len(parts) == 2 else (math.nan, math.nan)
        except ValueError:
            lo = hi = math.nan
        if not sep or not name or not (math.isfinite(lo) and math.isfinite(hi)):
            raise ParameterError(f"--vary {item!r}: expected SECTION.FIELD=LO:HI, e.g. feed.feed_phi_deg=85:105")
        if section not in known or name not in known[section]:
            raise ParameterError(f"--vary {key}: unknown parameter (`spreader-mj params` lists them)")
        if isinstance(known[section][name], (bool, str, list)):
            raise ParameterError(f"--vary {key}: only numeric parameters have a range")
        if key in (TAU, RPM):
            raise ParameterError(f"--vary {key}: τ and speed are the run conditions (--tau, --rpm), not factors")
        if not lo < hi:
            raise ParameterError(f"--vary {key}={text}: needs LO < HI")
        if any(f.key == key for f in factors):
            raise ParameterError(f"--vary {key} given twice")
        for bound in (lo, hi):
            try:
                base.replace(**{section: {name: bound}})
            except ParameterError as exc:
                raise ParameterError(f"--vary {key}={text}: {exc}") from None
        factors.append(Factor(key, lo, hi))
    return factors


# ------------------------------------------------------------------ metrics

def metric_value(summary: Mapping[str, Any], name: str) -> float:
    """The number at dotted ``name`` in a summary, nested or flat (NaN where it is null).

    Raises:
      KeyError: the path does not exist or does not end at a number.
    """
    node: Any = summary
    if name in summary:  # a flat mapping keyed by dotted names (a function evaluator's result)
        node = summary[name]
    for part in ([] if name in summary else name.split(".")):
        if isinstance(node, Mapping) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            raise KeyError(name)
    if node is None:
        return math.nan
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        raise KeyError(name)
    return float(node)


def se_names(name: str) -> list[str]:
    """Where summary.json keeps the standard error of ``name``, most specific first.

    ``fan_particles.inner_edge_deg`` → ``fan_particles.inner_edge_se_deg`` (the
    unit stays last, as summary.json writes it), then ``…inner_edge_deg_se``;
    ``exit_speed_mps.mean`` → ``exit_speed_mps.mean_se``.
    """
    head, _, last = name.rpartition(".")
    prefix = f"{head}." if head else ""
    stem, underscore, unit = last.rpartition("_")
    out = [f"{prefix}{stem}_se_{unit}"] if underscore and stem else []
    return out + [f"{prefix}{last}_se"]


def metric_se(summary: Mapping[str, Any], name: str) -> float:
    """The simulation's own standard error of metric ``name`` when summary.json has one, else NaN."""
    for candidate in se_names(name):
        try:
            return metric_value(summary, candidate)
        except KeyError:
            continue
    return math.nan


def check_metrics(summary: Mapping[str, Any], metrics: Sequence[str], *, source: str) -> None:
    """Every name in ``metrics`` is a number (or null) in ``summary``, else ParameterError listing the known ones."""
    known = sorted(k for k in summary_metrics(summary))
    for name in metrics:
        try:
            metric_value(summary, name)
        except KeyError:
            close = difflib.get_close_matches(name, known, n=4, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ParameterError(f"--metric {name}: unknown metric, not a number in {source}{hint} "
                                 f"(known: {', '.join(known)})") from None


# --------------------------------------------------------------- evaluators

class FunctionEvaluator:
    """Evaluate a plain function ``fn(params) -> {metric: value}`` in this process, one point at a time.

    ``params`` maps ``section.field`` to its value; values the function does not
    return are NaN. Nothing is written: it is for analytic test functions and
    cheap models.
    """

    def __init__(self, fn: Callable[[dict[str, Any]], Mapping[str, float]]):
        self.fn = fn

    def probe(self, point: Point, metrics: Sequence[str]) -> None:
        check_metrics(dict(self.fn(dict(point[1]))), metrics, source="the function's result")

    def evaluate(self, points: Sequence[Point], metrics: Sequence[str]) -> list[dict[str, float]]:
        out = []
        for _, params in points:
            result = self.fn(dict(params))
            out.append({m: metric_value(result, m) for m in metrics})
        return out

    def standard_errors(self, name: str, metrics: Sequence[str]) -> dict[str, float]:
        """None known: NaN for every metric (a function's noise shows in the fit's response surfaces)."""
        return {m: math.nan for m in metrics}


class SimulatorEvaluator:
    """Each point is a run directory of the sweep ``out`` (``OUT/evaluations``), run through the sweep's executors.

    The sweep grows with every :meth:`evaluate` call (its ``summary.csv``
    lists every evaluation so far); complete runs are never run again.
    A failed run (a guard stopped it) gives NaN for every metric, and is
    listed in the sweep's ``failures.json``.
    """

    def __init__(self, *, base: Config, out: str | Path, preset: str = "default", executor: str = "local",
                 jobs: int | None = None, scheduler: str | None = None, render: bool = False,
                 stream: TextIO | None = None, arguments: Mapping[str, Any] | None = None):
        self.base, self.out, self.preset = base, Path(out), preset
        self.executor, self.jobs, self.scheduler, self.render = executor, jobs, scheduler, render
        self.stream, self.arguments = stream, dict(arguments or {})
        self.specs: dict[str, RunSpec] = {}
        self.summaries: dict[str, dict] = {}
        self.failures: dict[str, dict] = {}

    def _spec(self, point: Point) -> RunSpec:
        name, params = point
        values = {TAU: self.base.geometry.tau_deg, RPM: self.base.operation.speed_rpm, **params}
        return RunSpec(name, tuple(values.items()), 0, self.base.run.seed)

    def _sweep(self, specs: Sequence[RunSpec]) -> Sweep:
        keys = [k for k, _ in specs[0].point]
        if any([k for k, _ in s.point] != keys for s in specs):
            raise ValueError("every point of one evaluator must set the same parameters")
        axes = {k: sorted({v for s in specs for kk, v in s.point if kk == k}) for k in keys}
        sweep = Sweep(self.out, self.base, axes, 1, self.preset, list(specs), self.render)
        sweep.configs = {s.name: self.base.replace(**s.overrides()) for s in specs}
        return sweep

    def probe(self, point: Point, metrics: Sequence[str]) -> None:
        """Check ``metrics`` against a summary.json before the study writes anything.

        A complete run already in ``out`` (a rerun) is read; otherwise ``point``
        is simulated in a temporary directory beside ``out`` and, if every
        metric is known, moved into place as that point's run (no simulation
        is wasted).

        Raises:
          ParameterError: an unknown metric, or the probe run failed; then
            nothing is left behind.
        """
        runs = self.out / "runs"
        done = sorted(runs.glob(f"*/{COMPLETE_MARKER}")) if runs.is_dir() else []
        if done:
            check_metrics(_read(done[0]), metrics, source=str(done[0]))
            return
        spec = self._spec(point)
        config = self._sweep([spec]).configs[spec.name]
        scratch = Path(tempfile.mkdtemp(prefix=".spreader-mj-probe."))  # outside out: nothing there yet
        try:
            record = execute_run({"name": spec.name, "out": str(scratch / spec.name), "config": to_dict(config),
                                  "render": self.render, "rerun": False})
            if record["status"] != "ok":
                raise ParameterError(f"the first evaluation ({spec.name}) failed, so the metrics cannot be "
                                     f"checked: {record['reason']}: {record['message']}")
            summary_path = scratch / spec.name / COMPLETE_MARKER
            check_metrics(_read(summary_path), metrics, source="the summary.json of the first evaluation")
            runs.mkdir(parents=True, exist_ok=True)
            shutil.move(str(scratch / spec.name), str(runs / spec.name))
        finally:
            shutil.rmtree(scratch, ignore_errors=True)

    def evaluate(self, points: Sequence[Point], metrics: Sequence[str]) -> list[dict[str, float]]:
        """Run every point not run yet (in parallel) and return its metrics, NaN where null or failed."""
        for point in points:
            spec = self._spec(point)
            if self.specs.get(spec.name, spec) != spec:
                raise ValueError(f"point {spec.name} asked twice with different parameters")
            self.specs[spec.name] = spec
        sweep = self._sweep(list(self.specs.values()))
        results = run_sweep(sweep, executor=self.executor, jobs=self.jobs, scheduler=self.scheduler, plots=False,
                            stream=self.stream or io.StringIO(), arguments=self.arguments)
        self.summaries.update(results.summaries)
        self.failures = {f["run"]: f for f in results.failures()}
        out = []
        for name, _ in points:
            summary = self.summaries.get(name)
            row = {}
            for m in metrics:
                value = math.nan
                if summary is not None:
                    try:
                        value = metric_value(summary, m)
                    except KeyError:  # the key is missing from this run's summary (e.g. no fan in it)
                        pass
                row[m] = value
            out.append(row)
        return out

    def standard_errors(self, name: str, metrics: Sequence[str]) -> dict[str, float]:
        """The simulation's own standard error of each metric of run ``name`` (NaN where summary.json has none)."""
        summary = self.summaries.get(name)
        return {m: metric_se(summary, m) if summary is not None else math.nan for m in metrics}


def _read(path: Path) -> dict:
    return json.loads(Path(path).read_text())
