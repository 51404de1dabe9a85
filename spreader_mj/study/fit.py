"""Fitting parameters to a real machine's measurements: noise-aware χ² minimisation with optuna.

Measurements (:func:`read_measurements`) are a CSV with the columns
``tau_deg, speed_rpm, metric, value, uncertainty``, one row per measured
figure:

* ``metric`` is a summary.json dotted name, e.g. ``fan_particles.inner_edge_deg``
  or ``throw_distance_m.p95``. **Units rule**: a figure's unit is the one in its
  name (``_deg`` degrees, ``_m`` metres, ``_mps`` m/s, ``_s`` seconds, ``_kg``
  kilograms, …; in ``throw_distance_m.p95`` the ``_m`` of the group), and
  ``value`` and ``uncertainty`` are in that unit. A name without a unit is
  refused.
* ``uncertainty`` is the measurement's standard uncertainty (1σ, > 0).
* ``value`` may instead be ``@FILE.json``: the number is read from that file,
  e.g. the output of ``spreader-mj angle PHOTO --json > FILE.json`` on a
  photograph of the machine at that τ and speed; the key is the metric's
  path in the file, or the path less its first component
  (``fan_particles.inner_edge_deg`` reads ``inner_edge_deg``,
  ``fan_particles.mirrored.overall_scattering_angle_deg`` reads
  ``mirrored.overall_scattering_angle_deg``). A relative path is relative to
  the CSV's folder.

The fit minimises χ²(θ) = Σ (sim_i(θ) − value_i)² / (uncertainty_i² + se_i²)
over the ``--vary`` box, where se_i is the simulation's own standard error of
that figure when summary.json reports one (``*_se`` keys): the simulator is
noisy, so neither side is trusted beyond its spread. Each trial simulates
every measured (τ, speed) once, all with the same seed (common random
numbers). Trials come from optuna's TPE sampler (seeded, the range centre
first). The fitted values are **not the luckiest trial**: each measured
figure gets a least-squares response surface over the trials (a quadratic in
the parameters; :func:`fit_surface`), whose residual scatter measures the
simulator's noise, and the fit is the weighted least-squares minimum on those
smooth surfaces. The uncertainty is **from the curvature of χ² on the
surfaces**: cov = (JᵀWJ)⁻¹ with J their Jacobian at the fit and W = 1 /
(uncertainty² + simulation noise²), scaled by χ²/dof when that exceeds 1.

After the trials, one run per measured condition at the fitted values gives
the residuals, and one per condition in ``predict`` the predictions there.
``budget`` (simulations) pays for all: trials × conditions + those final runs.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from spreader_mj.config.files import atomic_path, write_atomic, write_json
from spreader_mj.config.params import ParameterError
from spreader_mj.study.evaluate import Factor, Point, metric_value
from spreader_mj.study.sweep import RPM, TAU, csv_text, format_value

COLUMNS = ("tau_deg", "speed_rpm", "metric", "value", "uncertainty")
UNIT_SUFFIXES = ("_deg", "_m", "_mps", "_s", "_kg", "_kgps", "_rpm", "_radps", "_mps2", "_kgpm3", "_px")
"""A metric name carries its unit: some component of it ends with one of these."""


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One measured figure at one condition; ``value`` and ``uncertainty`` in the unit of ``metric``'s name."""

    tau_deg: float
    speed_rpm: float
    metric: str
    value: float
    uncertainty: float

    @property
    def condition(self) -> tuple[float, float]:
        return (self.tau_deg, self.speed_rpm)


def has_unit(metric: str) -> bool:
    return any(part.endswith(UNIT_SUFFIXES) for part in metric.split("."))


def read_measurements(path: str | Path) -> list[Measurement]:
    """The measured CSV (module docstring) → measurements, in file order.

    Raises:
      ParameterError: unreadable file, missing columns, a metric without a unit,
        a value or uncertainty that is not a finite number (uncertainty > 0),
        an ``@FILE.json`` without the metric, or the same figure twice.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(f"--measured {path}: cannot read it ({exc.strerror})") from None
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ParameterError(f"--measured {path}: missing column(s) {', '.join(missing)}; the columns are "
                             f"{', '.join(COLUMNS)} (units: those in each metric's name)")
    out: list[Measurement] = []
    seen = set()
    for line, raw in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in raw.items()}
        where = f"--measured {path} line {line}"
        metric = row["metric"]
        if not metric:
            raise ParameterError(f"{where}: empty metric")
        if not has_unit(metric):
            raise ParameterError(f"{where}: metric {metric!r} has no unit in its name (units rule: a summary.json "
                                 f"dotted name whose unit is in it, e.g. fan_particles.inner_edge_deg, "
                                 f"throw_distance_m.p95; unit suffixes {', '.join(UNIT_SUFFIXES)})")
        numbers = {}
        for column in ("tau_deg", "speed_rpm", "uncertainty"):
            numbers[column] = _number(row[column], where=where, column=column)
        if numbers["uncertainty"] <= 0:
            raise ParameterError(f"{where}: uncertainty = {row['uncertainty']} is out of range; allowed: > 0 "
                                 f"(1σ, in the unit of {metric})")
        value = (_from_json(row["value"][1:], path.parent, metric, where=where) if row["value"].startswith("@")
                 else _number(row["value"], where=where, column="value"))
        m = Measurement(numbers["tau_deg"], numbers["speed_rpm"], metric, value, numbers["uncertainty"])
        key = (m.tau_deg, m.speed_rpm, metric)
        if key in seen:
            raise ParameterError(f"{where}: {metric} at τ {m.tau_deg:g}°, {m.speed_rpm:g} rpm is measured twice")
        seen.add(key)
        out.append(m)
    if not out:
        raise ParameterError(f"--measured {path}: no measurements")
    return out


def _number(text: str, *, where: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ParameterError(f"{where}: {column} = {text!r} is not a finite number")
    return value


def _from_json(name: str, folder: Path, metric: str, *, where: str) -> float:
    path = Path(name) if Path(name).is_absolute() else folder / name
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ParameterError(f"{where}: value @{name}: not a readable JSON file ({exc})") from None
    tail = metric.partition(".")[2]
    for key in (metric, tail):
        try:
            value = metric_value(data, key) if key else math.nan
        except KeyError:
            continue
        if math.isfinite(value):
            return value
    raise ParameterError(f"{where}: value @{name}: the file has no number at {metric!r} or {tail!r}")


# ---------------------------------------------------------------------- fit

def min_trials(k: int) -> int:
    """Fewest trials for ``k`` parameters: the quadratic surface's (k+1)(k+2)/2 coefficients, plus k."""
    return (k + 1) * (k + 2) // 2 + k


def conditions_of(measurements: Sequence[Measurement]) -> list[tuple[float, float]]:
    return list(dict.fromkeys(m.condition for m in measurements))


def prediction_conditions(measurements: Sequence[Measurement], *, taus: Sequence[float] = (),
                          rpms: Sequence[float] = ()) -> list[tuple[float, float]]:
    """(measured τ ∪ ``taus``) × (measured speeds ∪ ``rpms``), less the measured conditions."""
    measured = conditions_of(measurements)
    all_tau = list(dict.fromkeys([c[0] for c in measured] + list(taus)))
    all_rpm = list(dict.fromkeys([c[1] for c in measured] + list(rpms)))
    return [c for c in itertools.product(all_tau, all_rpm) if c not in measured]


def trial_count(*, k: int, conditions: int, predictions: int, budget: int) -> int:
    """Trials that ``budget`` simulations pay for after the final runs.

    Raises:
      ParameterError: fewer than :func:`min_trials`; the message names the smallest budget.
    """
    final = conditions + predictions
    trials = (budget - final) // conditions
    if trials < min_trials(k):
        need = min_trials(k) * conditions + final
        raise ParameterError(f"--budget {budget} is too small for a {k}-parameter fit on {conditions} measured "
                             f"condition(s) and {predictions} prediction(s): {min_trials(k)} trials × {conditions} + "
                             f"{final} final runs; the smallest allowed budget is {need}")
    return trials


@dataclasses.dataclass
class FitResult:
    """The fit: values, uncertainties, trials, residuals and predictions (see :func:`fit`)."""

    factors: list[Factor]
    values: dict[str, float]
    uncertainties: dict[str, float]
    surface: "Surface"
    chi2_min: float
    """χ² of the final runs at the fitted values (each measurement's term as in the trials)."""
    dof: int
    trials: list[dict[str, Any]]
    residuals: list[dict[str, Any]]
    predictions: list[dict[str, Any]]
    budget: int
    simulations: int


def _name(prefix: str, condition: tuple[float, float]) -> str:
    return f"{prefix}_tau{format_value(condition[0])}_rpm{format_value(condition[1])}"


def _points(prefix: str, params: Mapping[str, float], conditions) -> list[Point]:
    return [(_name(prefix, c), {**params, TAU: c[0], RPM: c[1]}) for c in conditions]


def chi2_terms(measurements: Sequence[Measurement], simulated: Mapping[tuple, float],
               se: Mapping[tuple, float]) -> list[float]:
    """Each measurement's (sim − value)² / (uncertainty² + se²); ``simulated`` keyed by (τ, rpm, metric)."""
    out = []
    for m in measurements:
        key = (m.tau_deg, m.speed_rpm, m.metric)
        s = se.get(key, math.nan)
        var = m.uncertainty ** 2 + (s ** 2 if math.isfinite(s) else 0.0)
        out.append((simulated[key] - m.value) ** 2 / var)
    return out


def fit(*, measurements: Sequence[Measurement], factors: Sequence[Factor], budget: int, evaluator,
        predict: Sequence[tuple[float, float]] = (), seed: int = 1, batch: int = 1,
        progress: Callable[[str], None] | None = None) -> FitResult:
    """Fit ``factors`` to ``measurements`` with at most ``budget`` evaluations (module docstring).

    ``evaluator``: see :func:`spreader_mj.study.sensitivity.run_study`; its
    points carry ``geometry.tau_deg`` and ``operation.speed_rpm`` besides the
    factors. ``batch`` trials are asked and evaluated together (their runs in
    parallel). Raises ParameterError for a budget too small or an unknown metric
    before anything is evaluated.
    """
    import optuna

    factors = list(factors)
    k = len(factors)
    conditions = conditions_of(measurements)
    predict = [c for c in dict.fromkeys(predict) if c not in conditions]
    trials = trial_count(k=k, conditions=len(conditions), predictions=len(predict), budget=budget)
    metrics = list(dict.fromkeys(m.metric for m in measurements))
    centre = {f.key: 0.5 * (f.lo + f.hi) for f in factors}
    evaluator.probe(_points("t0000", centre, conditions)[0], metrics)

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=max(k + 2, trials // 3),
                                             multivariate=True)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    study.enqueue_trial(centre)
    distributions = {f.key: optuna.distributions.FloatDistribution(f.lo, f.hi) for f in factors}
    rows: list[dict[str, Any]] = []
    simulated: list[list[float]] = []  # per trial, one value per measurement
    sim_se: list[list[float]] = []
    while len(rows) < trials:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            asked = [study.ask(distributions) for _ in range(min(batch, trials - len(rows)))]
        pts = [p for t in asked for p in _points(f"t{t.number:04d}", t.params, conditions)]
        values = evaluator.evaluate(pts, metrics)
        for t in asked:
            sim, se = _collect(evaluator, f"t{t.number:04d}", conditions, metrics, pts, values)
            chi2 = math.fsum(chi2_terms(measurements, sim, se))
            if math.isfinite(chi2):
                study.tell(t, chi2)
            else:  # a run failed or a figure is null: the sampler learns to avoid the place
                study.tell(t, state=optuna.trial.TrialState.FAIL)
            rows.append({"trial": t.number, **t.params, "chi2": chi2})
            simulated.append([sim[(m.tau_deg, m.speed_rpm, m.metric)] for m in measurements])
            sim_se.append([se[(m.tau_deg, m.speed_rpm, m.metric)] for m in measurements])
            if progress:
                progress(f"trial {t.number + 1}/{trials}: " + ", ".join(f"{k_}={v:.4g}" for k_, v in t.params.items())
                         + f" → χ² {chi2:.4g}")

    U = np.array([[(r[f.key] - f.lo) / f.width for f in factors] for r in rows])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: no standard error reported
        se_median = np.nanmedian(np.array(sim_se, float), axis=0)
    surface = fit_surface(U, np.array(simulated, float), np.array([r["chi2"] for r in rows]),
                          values=np.array([m.value for m in measurements]),
                          uncertainty=np.array([m.uncertainty for m in measurements]), sim_se=se_median)
    fitted = {f.key: float(f.lo + f.width * u) for f, u in zip(factors, surface.u)}
    sigma = {f.key: float(f.width * s) for f, s in zip(factors, surface.sigma_u)}

    final = _points("fit", fitted, conditions + predict)
    final_values = evaluator.evaluate(final, metrics)
    sim, se = _collect(evaluator, "fit", conditions + predict, metrics, final, final_values)
    terms = chi2_terms(measurements, sim, se)
    residuals = []
    for m, term in zip(measurements, terms):
        key = (m.tau_deg, m.speed_rpm, m.metric)
        s = se.get(key, math.nan)
        total = math.hypot(m.uncertainty, s if math.isfinite(s) else 0.0)
        residuals.append({"kind": "measured", "tau_deg": m.tau_deg, "speed_rpm": m.speed_rpm, "metric": m.metric,
                          "measured": m.value, "uncertainty": m.uncertainty, "simulated": sim[key],
                          "simulated_se": s, "residual": sim[key] - m.value, "pull": (sim[key] - m.value) / total})
    predictions = [{"kind": "predicted", "tau_deg": c[0], "speed_rpm": c[1], "metric": metric,
                    "simulated": sim[(c[0], c[1], metric)], "simulated_se": se[(c[0], c[1], metric)]}
                   for c in predict for metric in metrics]
    return FitResult(factors, fitted, sigma, surface, math.fsum(terms), len(measurements) - k, rows, residuals,
                     predictions, budget, len(rows) * len(conditions) + len(final))


def _collect(evaluator, prefix, conditions, metrics, pts, values):
    """Simulated values and their standard errors by (τ, rpm, metric) for the runs named ``prefix_…``."""
    by_name = {p[0]: v for p, v in zip(pts, values)}
    sim, se = {}, {}
    for c in conditions:
        name = _name(prefix, c)
        errors = evaluator.standard_errors(name, metrics)
        for metric in metrics:
            sim[(c[0], c[1], metric)] = by_name[name][metric]
            se[(c[0], c[1], metric)] = errors[metric]
    return sim, se


@dataclasses.dataclass
class Surface:
    """Response surfaces of every measured figure over the scaled box [0, 1]^k, and the fit on them.

    ``u`` (k,): the fitted point; ``sigma_u`` (k,): its 1σ (NaN where the
    measurements do not constrain it); ``degree`` 2 (quadratic) or 1;
    ``trials_used``; ``noise`` (m,): each figure's scatter about its surface
    (the simulator's noise, misfit included); ``chi2``: the surfaces' χ² at ``u``;
    ``scale``: the factor sqrt(max(1, χ²/dof)) applied to the uncertainties.
    """

    u: np.ndarray
    sigma_u: np.ndarray
    degree: int
    trials_used: int
    noise: np.ndarray
    chi2: float
    scale: float


def fit_surface(U: np.ndarray, S: np.ndarray, chi2: np.ndarray, *, values: np.ndarray, uncertainty: np.ndarray,
                sim_se: np.ndarray) -> Surface:
    """Least-squares response surfaces and the weighted least-squares fit on them.

    ``U`` (n, k): trial points scaled to [0, 1]; ``S`` (n, m): simulated value
    of each measurement per trial; ``chi2`` (n,); ``values``, ``uncertainty``,
    ``sim_se`` (m,): the measurements, their 1σ and the simulation's median
    own standard error (NaN: none reported).

    Each figure gets a quadratic in u (linear with too few trials) fitted to
    the trials: all of them while they are few, the best half by χ² once
    there are more than 6 per coefficient (the surface is then local). Its
    residual scatter r_j is the simulator's noise, so a figure is weighted by
    1 / (uncertainty_j² + max(r_j, se_j)²): the simulated side is as noisy as
    its scatter or its own standard error, whichever is larger. The fitted
    point minimises Σ (surface_j(u) − value_j)² · weight_j in the box; its
    covariance is (JᵀWJ)⁻¹ with J the surfaces' Jacobian there, scaled by
    max(1, χ²/dof) (dof = m − k; the measurements scatter more than their
    uncertainties say).
    """
    from scipy.optimize import minimize

    n, k = U.shape
    ok = np.all(np.isfinite(S), axis=1) & np.isfinite(chi2)
    order = np.flatnonzero(ok)[np.argsort(chi2[ok])]
    n_quad = (k + 1) * (k + 2) // 2
    use = order if len(order) <= 6 * n_quad else order[:max(6 * n_quad, len(order) // 2)]
    degree = 2 if len(use) >= n_quad + k else 1
    if len(use) < k + 2:
        raise ParameterError(f"only {len(use)} trial(s) gave every measured figure (see evaluations/failures.json):"
                             f" at least {k + 2} are needed for a {k}-parameter fit")
    F = _features(U[use], degree)
    coef, *_ = np.linalg.lstsq(F, S[use], rcond=None)  # (p, m)
    resid = S[use] - F @ coef
    noise = np.sqrt((resid ** 2).sum(axis=0) / max(len(use) - F.shape[1], 1))
    sim = np.where(np.isfinite(sim_se), np.maximum(noise, np.nan_to_num(sim_se)), noise)
    weight = 1.0 / (uncertainty ** 2 + sim ** 2)

    def objective(u):
        r = _features(u[None, :], degree)[0] @ coef - values
        return float((weight * r * r).sum())

    starts = [U[order[0]], np.full(k, 0.5)]
    best = min((minimize(objective, x0, bounds=[(0.0, 1.0)] * k, method="L-BFGS-B") for x0 in starts),
               key=lambda res: res.fun)
    u = np.clip(best.x, 0.0, 1.0)
    J = _jacobian(u, coef, degree)  # (m, k)
    info = J.T @ (weight[:, None] * J)
    dof = len(values) - k
    chi2_u = objective(u)
    scale = math.sqrt(max(1.0, chi2_u / dof)) if dof > 0 else 1.0
    try:
        cov = np.linalg.inv(info)
        sigma_u = np.sqrt(np.where(np.diag(cov) > 0, np.diag(cov), np.nan)) * scale
    except np.linalg.LinAlgError:
        sigma_u = np.full(k, np.nan)
    if np.linalg.cond(info) > 1e12:  # a direction the measurements do not see
        sigma_u = np.full(k, np.nan)
    return Surface(u, sigma_u, degree, int(len(use)), noise, chi2_u, scale)


def _features(u: np.ndarray, degree: int) -> np.ndarray:
    """Polynomial features of (n, k) scaled points: 1, u_i and, for degree 2, u_i·u_j (i <= j)."""
    n, k = u.shape
    cols = [np.ones(n)] + [u[:, i] for i in range(k)]
    if degree == 2:
        cols += [u[:, i] * u[:, j] for i in range(k) for j in range(i, k)]
    return np.stack(cols, axis=1)


def _jacobian(u: np.ndarray, coef: np.ndarray, degree: int) -> np.ndarray:
    """∂surface_j/∂u_i at ``u``: (m, k)."""
    k = len(u)
    d = np.zeros((coef.shape[0], k))
    d[1 + np.arange(k), np.arange(k)] = 1.0
    if degree == 2:
        row = 1 + k
        for i in range(k):
            for j in range(i, k):
                d[row, i] += u[j]
                d[row, j] += u[i]
                row += 1
    return coef.T @ d


# ------------------------------------------------------------------- output

FIT_JSON, FIT_CSV, TRIALS_CSV, FIT_PNG = "fit.json", "fit.csv", "trials.csv", "fit.png"
UNCERTAINTY_NOTE = ("1σ = sqrt(diag((JᵀWJ)⁻¹)) · scale, J the Jacobian of each measured figure's response surface "
                    "(least-squares polynomial over the trials) at the fitted values, W = 1 / (uncertainty² + "
                    "simulation noise²); scale = sqrt(max(1, χ²/dof)). null: the measurements do not constrain it.")
FIT_COLUMNS = ["kind", "tau_deg", "speed_rpm", "metric", "measured", "uncertainty", "simulated", "simulated_se",
               "residual", "pull"]


def write_fit(result: FitResult, out: str | Path, *, description: Mapping[str, Any]) -> list[Path]:
    """``fit.json`` (values, uncertainties, χ², residuals, predictions), ``fit.csv``, ``trials.csv``, ``fit.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    info = {"parameters": {f.key: {"value": result.values[f.key], "uncertainty": result.uncertainties[f.key],
                                   "lo": f.lo, "hi": f.hi} for f in result.factors},
            "uncertainty_method": "surrogate_jacobian",
            "uncertainty_note": UNCERTAINTY_NOTE,
            "surface": {"degree": result.surface.degree, "trials_used": result.surface.trials_used,
                        "chi2": result.surface.chi2, "scale": result.surface.scale,
                        "noise": {f"{m['metric']} @ tau {m['tau_deg']:g}, {m['speed_rpm']:g} rpm": float(x)
                                  for m, x in zip(result.residuals, result.surface.noise)}},
            "chi2": result.chi2_min, "dof": result.dof, "trials": len(result.trials),
            "budget": result.budget, "simulations": result.simulations,
            "residuals": result.residuals, "predictions": result.predictions, **description}
    write_json(out / FIT_JSON, info)
    write_atomic(out / FIT_CSV, csv_text(FIT_COLUMNS, result.residuals + result.predictions))
    keys = [f.key for f in result.factors]
    write_atomic(out / TRIALS_CSV, csv_text(["trial", *keys, "chi2"], result.trials))
    png = out / FIT_PNG
    with atomic_path(png) as tmp:
        plot_fit(result, tmp)
    return [out / FIT_JSON, out / FIT_CSV, out / TRIALS_CSV, png]


def plot_fit(result: FitResult, path) -> None:
    """Top: each metric measured (±1σ) and simulated at the fitted values against τ, per speed.
    Bottom: χ² of every trial against each parameter, with the fitted value ±1σ."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = list(dict.fromkeys(r["metric"] for r in result.residuals))
    cols = max(len(metrics), len(result.factors))
    fig, axes = plt.subplots(2, cols, figsize=(4.6 * cols, 7.6), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    rpms = sorted({r["speed_rpm"] for r in result.residuals + result.predictions})
    for ax, metric in zip(axes[0], metrics):
        for i, rpm in enumerate(rpms):
            colour = colours[i % len(colours)]
            meas = sorted((r for r in result.residuals if r["metric"] == metric and r["speed_rpm"] == rpm),
                          key=lambda r: r["tau_deg"])
            sim = sorted((r for r in result.residuals + result.predictions
                          if r["metric"] == metric and r["speed_rpm"] == rpm), key=lambda r: r["tau_deg"])
            if meas:
                ax.errorbar([r["tau_deg"] for r in meas], [r["measured"] for r in meas],
                            yerr=[r["uncertainty"] for r in meas], fmt="o", capsize=3, color=colour,
                            label=f"measured, {rpm:g} rpm")
            if sim:
                ax.plot([r["tau_deg"] for r in sim], [r["simulated"] for r in sim], "x--", color=colour,
                        label=f"fitted simulation, {rpm:g} rpm")
        ax.set_xlabel("τ (deg)")
        ax.set_title(metric, fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    for ax, f in zip(axes[1], result.factors):
        xs = [r[f.key] for r in result.trials if math.isfinite(r["chi2"])]
        ys = [r["chi2"] for r in result.trials if math.isfinite(r["chi2"])]
        ax.semilogy(xs, ys, ".", color="grey", label="trials")
        v, s = result.values[f.key], result.uncertainties[f.key]
        ax.axvline(v, color="C3", label=f"fit {v:.4g} ± {s:.2g}")
        if math.isfinite(s):
            ax.axvspan(v - s, v + s, color="C3", alpha=0.15)
        ax.set_xlim(f.lo, f.hi)
        ax.set_xlabel(f.key)
        ax.set_ylabel("χ²")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes[0][len(metrics):]) + list(axes[1][len(result.factors):]):
        ax.set_visible(False)
    fig.suptitle(f"fit: χ² = {result.chi2_min:.3g} for {result.dof} dof at the fitted values; 1σ from the response "
                 f"surfaces' Jacobian ({result.surface.trials_used} trials, degree {result.surface.degree})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=110)
    plt.close(fig)
