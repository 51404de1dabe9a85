"""Global sensitivity of summary.json metrics to parameters: SALib designs and indices.

Two methods, both SALib's own sampling and analysis (nothing re-derived here):

* ``morris``: elementary effects on r trajectories of k + 1 points each
  (4 levels). Per parameter and metric: ``mu_star`` (μ*), the mean absolute
  change of the metric when the parameter moves over its *whole range* (metric
  units: SALib scales the inputs to [0, 1]), its bootstrap 95 % confidence
  half-width ``mu_star_ci95``, ``mu`` (signed mean) and ``sigma`` (spread of the
  effects: interaction or non-linearity). Needs r ≥ 2.
* ``sobol``: Saltelli's design of N·(k + 2) points (first and total order, no
  second order; N a power of two, as Sobol' sequences require) and
  first-/total-order indices ``S1``, ``ST`` with bootstrap 95 % half-widths.
  Needs N ≥ :data:`SOBOL_MIN_N`.

``--budget`` is the number of evaluations (simulations); the design uses the
largest r or N that fits it. Evaluations that failed or whose metric is null
are dropped with their whole trajectory (Morris) or Saltelli block (Sobol'),
which keeps the estimators' structure; ``n_used`` says how many were left.

The design is deterministic (``seed``), so rerunning the same study names
the same points and the simulator evaluator skips every complete run.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from spreader_mj.config.files import atomic_path, write_atomic, write_json
from spreader_mj.config.params import ParameterError
from spreader_mj.study.evaluate import Factor, Point
from spreader_mj.study.sweep import csv_text

METHODS = ("morris", "sobol")
MORRIS_LEVELS = 4
MORRIS_MIN_TRAJECTORIES = 2
SOBOL_MIN_N = 8
"""Fewest base samples of a Sobol' design. At N = 8 the bootstrap 95 % half-widths of S1/ST on the
Ishigami function are already 0.17-0.65 (measured) for indices that lie in [0, 1]; fewer leaves no
usable interval."""
CONF_LEVEL = 0.95
RESAMPLES = 1000


def problem(factors: Sequence[Factor]) -> dict:
    """SALib's problem dictionary."""
    return {"num_vars": len(factors), "names": [f.key for f in factors], "bounds": [[f.lo, f.hi] for f in factors]}


def group_size(method: str, k: int) -> int:
    """Points per Morris trajectory (k + 1) or per Saltelli block (k + 2)."""
    return k + 1 if method == "morris" else k + 2


def min_budget(method: str, k: int) -> int:
    """The smallest ``--budget`` the method accepts for ``k`` parameters."""
    return group_size(method, k) * (MORRIS_MIN_TRAJECTORIES if method == "morris" else SOBOL_MIN_N)


def design_size(method: str, k: int, budget: int) -> int:
    """Morris trajectories r, or the Sobol' base size N (a power of two), that fit ``budget`` evaluations.

    Raises:
      ParameterError: unknown method, or a budget below :func:`min_budget` (named in the message).
    """
    if method not in METHODS:
        raise ParameterError(f"--method {method!r}; allowed: {', '.join(METHODS)}")
    if budget < min_budget(method, k):
        need = ("2 trajectories of k + 1" if method == "morris" else f"N·(k + 2) with N >= {SOBOL_MIN_N}")
        raise ParameterError(f"--budget {budget} is too small for {method} with {k} parameters ({need} "
                             f"points): the smallest allowed budget is {min_budget(method, k)}")
    groups = budget // group_size(method, k)
    return groups if method == "morris" else 2 ** int(math.floor(math.log2(groups)))


def design(method: str, factors: Sequence[Factor], budget: int, *, seed: int) -> np.ndarray:
    """The (n, k) parameter values to evaluate, n <= ``budget``, in the factors' own units."""
    k = len(factors)
    size = design_size(method, k, budget)
    if method == "morris":
        from SALib.sample import morris
        return morris.sample(problem(factors), size, num_levels=MORRIS_LEVELS, seed=seed)
    from SALib.sample import sobol
    return sobol.sample(problem(factors), size, calc_second_order=False, scramble=True, seed=seed)


def points(factors: Sequence[Factor], X: np.ndarray) -> list[Point]:
    """Design rows as named points ``e0000``, ``e0001``, … (the run directories' names)."""
    return [(f"e{i:04d}", {f.key: float(x) for f, x in zip(factors, row)}) for i, row in enumerate(X)]


@dataclasses.dataclass
class Indices:
    """Indices of one metric: ``rows`` one dict per parameter; ``n_used`` evaluations of ``n``."""

    metric: str
    rows: list[dict[str, Any]]
    n_used: int
    n: int


def analyze(method: str, factors: Sequence[Factor], X: np.ndarray, y: np.ndarray, *, metric: str,
            seed: int) -> Indices:
    """SALib's indices of ``y`` (n,) on the design ``X`` (n, k), dropping incomplete groups (NaN)."""
    k = len(factors)
    size = group_size(method, k)
    groups = np.isfinite(np.asarray(y, float)).reshape(-1, size).all(axis=1)
    keep = np.repeat(groups, size)
    X, y = X[keep], np.asarray(y, float)[keep]
    n_groups = int(groups.sum())
    rows = [{"metric": metric, "parameter": f.key, "lo": f.lo, "hi": f.hi} for f in factors]
    enough = n_groups >= (MORRIS_MIN_TRAJECTORIES if method == "morris" else 2)
    if method == "morris":
        if enough:
            from SALib.analyze import morris
            res = morris.analyze(problem(factors), X, y, num_resamples=RESAMPLES, conf_level=CONF_LEVEL,
                                 num_levels=MORRIS_LEVELS, seed=seed)
        for i, row in enumerate(rows):
            row.update({key: float(res[src][i]) if enough else math.nan for key, src in
                        (("mu_star", "mu_star"), ("mu_star_ci95", "mu_star_conf"), ("mu", "mu"), ("sigma", "sigma"))})
            row["trajectories"] = n_groups
    else:
        if enough:
            from SALib.analyze import sobol
            res = sobol.analyze(problem(factors), y, calc_second_order=False, num_resamples=RESAMPLES,
                                conf_level=CONF_LEVEL, seed=seed)
        for i, row in enumerate(rows):
            row.update({key: float(res[src][i]) if enough else math.nan for key, src in
                        (("S1", "S1"), ("S1_ci95", "S1_conf"), ("ST", "ST"), ("ST_ci95", "ST_conf"))})
            row["base_samples"] = n_groups
    return Indices(metric, rows, int(keep.sum()), len(keep))


COLUMNS = {"morris": ["metric", "parameter", "lo", "hi", "mu_star", "mu_star_ci95", "mu", "sigma", "trajectories"],
           "sobol": ["metric", "parameter", "lo", "hi", "S1", "S1_ci95", "ST", "ST_ci95", "base_samples"]}
"""Columns of ``sensitivity.csv`` per method."""


@dataclasses.dataclass
class Study:
    """A finished study: the design, its evaluations and the indices per metric."""

    method: str
    factors: list[Factor]
    metrics: list[str]
    X: np.ndarray
    Y: dict[str, np.ndarray]
    indices: list[Indices]
    budget: int


def run_study(*, method: str, factors: Sequence[Factor], metrics: Sequence[str], budget: int, evaluator,
              seed: int = 1) -> Study:
    """Design, evaluate (``evaluator.probe`` first, then every point) and analyse.

    ``evaluator``: a :class:`~spreader_mj.study.evaluate.SimulatorEvaluator`,
    a :class:`~spreader_mj.study.evaluate.FunctionEvaluator`, or anything with
    their ``probe``/``evaluate`` methods. Raises ParameterError for a bad
    method, budget or metric before anything is evaluated.
    """
    if not metrics:
        raise ParameterError("give at least one --metric NAME (a dotted summary.json name)")
    factors, metrics = list(factors), list(dict.fromkeys(metrics))
    X = design(method, factors, budget, seed=seed)
    pts = points(factors, X)
    evaluator.probe(pts[0], metrics)
    values = evaluator.evaluate(pts, metrics)
    Y = {m: np.array([v[m] for v in values], float) for m in metrics}
    indices = [analyze(method, factors, X, Y[m], metric=m, seed=seed) for m in metrics]
    return Study(method, factors, metrics, X, Y, indices, budget)


def table(study: Study) -> tuple[list[str], list[dict]]:
    """``sensitivity.csv``: one row per metric and parameter."""
    return COLUMNS[study.method], [row for ind in study.indices for row in ind.rows]


def design_table(study: Study) -> tuple[list[str], list[dict]]:
    """``design.csv``: every evaluation's name, parameter values and metric values."""
    header = ["name"] + [f.key for f in study.factors] + study.metrics
    rows = []
    for i, (name, params) in enumerate(points(study.factors, study.X)):
        rows.append({"name": name, **params, **{m: float(study.Y[m][i]) for m in study.metrics}})
    return header, rows


def plot(study: Study, path, *, subtitle: str = "") -> None:
    """μ*–σ per metric (Morris) or S1/ST bars with their 95 % intervals (Sobol'), one panel per metric."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(study.indices)
    cols = min(n, 3)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 4.2 * nrows), squeeze=False)
    labels = [f.key.partition(".")[2] for f in study.factors]
    for ax, ind in zip(axes.flat, study.indices):
        if study.method == "morris":
            ms = np.array([r["mu_star"] for r in ind.rows])
            ci = np.array([r["mu_star_ci95"] for r in ind.rows])
            sg = np.array([r["sigma"] for r in ind.rows])
            ax.errorbar(ms, sg, xerr=ci, fmt="o", capsize=3)
            for x, y, label in zip(ms, sg, labels):
                if np.isfinite(x) and np.isfinite(y):
                    ax.annotate(label, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
            top = np.nanmax(np.concatenate([ms + ci, sg])) if np.isfinite(ms).any() else 1.0
            ax.plot([0, top], [0, top], ":", color="grey", lw=0.8, label="σ = μ*")
            ax.set_xlabel("μ* (metric change over the parameter's range)")
            ax.set_ylabel("σ of the elementary effects")
            ax.legend(fontsize=7)
        else:
            order = np.argsort([-(r["ST"] if np.isfinite(r["ST"]) else -1) for r in ind.rows])
            ypos = np.arange(len(order))
            for off, key, colour in ((-0.2, "S1", "C0"), (0.2, "ST", "C1")):
                vals = np.array([ind.rows[j][key] for j in order])
                errs = np.array([ind.rows[j][f"{key}_ci95"] for j in order])
                ax.barh(ypos + off, vals, height=0.4, xerr=errs, capsize=2, color=colour, label=key)
            ax.set_yticks(ypos, [labels[j] for j in order], fontsize=8)
            ax.invert_yaxis()
            ax.axvline(0, color="k", lw=0.6)
            ax.set_xlabel("Sobol' index (bars: 95 % interval)")
            ax.legend(fontsize=7)
        ax.set_title(f"{ind.metric}\n({ind.n_used} of {ind.n} evaluations used)", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle(f"{'Morris μ*–σ' if study.method == 'morris' else 'Sobol S1 / ST'}; {subtitle}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=110)
    plt.close(fig)


SENSITIVITY_CSV, DESIGN_CSV, SENSITIVITY_JSON, SENSITIVITY_PNG = (
    "sensitivity.csv", "design.csv", "sensitivity.json", "sensitivity.png")


def write_study(study: Study, out: str | Path, *, description: Mapping[str, Any], subtitle: str = "") -> list[Path]:
    """Write ``sensitivity.csv``, ``design.csv``, ``sensitivity.json`` and ``sensitivity.png`` into ``out``, atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / SENSITIVITY_CSV, csv_text(*table(study)))
    write_atomic(out / DESIGN_CSV, csv_text(*design_table(study)))
    info = {"method": study.method, "budget": study.budget, "evaluations": len(study.X),
            "factors": [dataclasses.asdict(f) for f in study.factors], "metrics": study.metrics,
            "confidence_level": CONF_LEVEL, "bootstrap_resamples": RESAMPLES,
            "units": ("mu_star, mu, sigma: metric units per the parameter's whole range [lo, hi]"
                      if study.method == "morris" else "S1, ST: fractions of the metric's variance"),
            "used": {ind.metric: ind.n_used for ind in study.indices}, **description}
    write_json(out / SENSITIVITY_JSON, info)
    png = out / SENSITIVITY_PNG
    with atomic_path(png) as tmp:
        plot(study, tmp, subtitle=subtitle)
    return [out / SENSITIVITY_CSV, out / DESIGN_CSV, out / SENSITIVITY_JSON, png]

