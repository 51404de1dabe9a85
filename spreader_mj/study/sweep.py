"""Parameter sweeps: a grid of runs → run directories, ``summary.csv``, ``curves.csv``, plots.

Layout of ``sweeps/NAME/``:

=================  ==========================================================
``sweep.json``     the grid, the preset and what it simulates, the base configuration, the run names,
                   complete runs of an earlier grid left in ``runs/`` (``runs_outside_grid``)
``runs/RUN/``      one ordinary run directory per run (:mod:`spreader_mj.study.jobs`),
                   named ``tau80_rpm700_r0`` (grid values, then the repeat)
``summary.csv``    one row per run: the varied parameters, every numeric
                   figure of its summary.json (dotted names: ``removals.count``,
                   ``removals.fraction_of_fed_mass``, ``removals.by_reason.*``
                   count the parcels a guard removed), status (ok, failed, interrupted,
                   pending) and reason,
                   and the worker's wall and CPU time for runs made this time
``curves.csv``     one row per grid point: ``METRIC.mean``, ``.std``, ``.n``
                   over the repeats and ``.numerical_error`` when measured
``failures.json``  every failed run with its reason (an empty list if none)
``plots/*.png``    the study's figures against τ; points whose runs had removals
                   are ringed in red
=================  ==========================================================

Safety: each run directory appears only when complete (``summary.json`` last,
staged and renamed by :func:`~spreader_mj.study.jobs.run_job`), so a sweep killed at
any moment loses at most its runs in flight; running the same sweep again
skips complete runs and redoes the rest, after deleting their stale staging
directories. The CSV and JSON files are replaced atomically after every
finished run and at the end. A lock file keeps two sweeps out of one directory.

Runs execute in worker processes (:func:`execute_run`, a plain top-level
function): locally in a :class:`concurrent.futures.ProcessPoolExecutor`
(forkserver, else spawn), or on a Dask distributed cluster, whose workers
write in place where they see the client's disk and otherwise return each run
directory packed (:mod:`spreader_mj.study.transfer`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import os
import re
import shutil
import signal
import statistics
import sys
import textwrap
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from spreader_mj.config.values import parse_values
from spreader_mj.config.params import (INLET_SCENES, SCENES, Config, ParameterError, Run, from_dict, inlet_landings,
                                       load_config, merge_tables, to_dict, validate)
from spreader_mj.config.rules import Bounds, field_bounds, out_of_range
from spreader_mj.config.files import TEMP_SUFFIX, atomic_path, write_atomic, write_json
from spreader_mj.config.shipped import FULL_FEED, STUDY_DEM, shipped_tables
from spreader_mj.config.landings import landings_digest
from spreader_mj.measure.pattern import DRIVINGS, driving_key, limit_key
from spreader_mj.study.rundir import COMPLETE_MARKER, is_complete

TAU = "geometry.tau_deg"
RPM = "operation.speed_rpm"
AXIS_LABELS = {TAU: "tau", RPM: "rpm"}
"""Short names of the two study axes in run names; other axes use their field name."""
AXIS_COLUMNS = {TAU: "tau_deg", RPM: "speed_rpm"}
"""CSV column of each axis; other axes use their dotted ``section.field`` name."""

_DEFAULT_PRESET = {"run": {"scene": "dual"}, "flight": {"drag": True}}
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "default": _DEFAULT_PRESET,
    "study": {"run": {"scene": "single"}, "flight": {"drag": False}, "camera": {"snapshot_after_s": 1.0},
              "feed": {"landings_file": ""}},
    "study-dem": merge_tables(merge_tables({}, _DEFAULT_PRESET), shipped_tables(STUDY_DEM)),
    "full-feed": merge_tables(merge_tables({}, _DEFAULT_PRESET), shipped_tables(FULL_FEED)),
}
"""Sweep presets, applied under the config file, ``--set`` and the flags.

``default``: the most faithful physics, air drag on, both discs simulated
together and fed as the full machine feeds them (the default feed, the
shipped landing set). ``study``: the study's conditions, no drag, one disc
mirrored in x = 0 for the two-disc angles, the snapshot 1 s after spreading
starts, fed through the release box at the study's feed point.
``study-dem``: ``default`` with the study's DEM contact table, the shipped
``configs/study_dem.toml`` (for the study's conditions with it: ``--preset
study --config configs/study_dem.toml``). ``full-feed``: ``default`` at the
full run's measured feed rate too (5.78 kg/s, ``configs/full_feed.toml``).
"""

PRESET_NOTES = {
    "default": "drag on; both discs simulated together (two-disc angles direct); fed from the landing set "
               "measured on the full machine",
    "study": "no drag; one disc, mirrored in x = 0 for the two-disc angles; snapshot 1 s after spreading starts; "
             "fed through the release box at the study's feed point",
    "study-dem": "as default, with the study's DEM contact table (configs/study_dem.toml: steel friction 0.70, "
                 "rolling friction 0.11 / 0.10 / 0.18 with steel / particles / soil)",
    "full-feed": "as default, at the full run's measured feed rate (configs/full_feed.toml: 5.78 kg/s)",
}

SUMMARY_CSV, CURVES_CSV, SWEEP_JSON, FAILURES_JSON = "summary.csv", "curves.csv", "sweep.json", "failures.json"
LOCK_FILE = ".sweep.lock"
PLOTS_DIR = "plots"

_SKIP_SUMMARY_KEYS = {"scene", "tau_deg", "speed_rpm", "seed", "definitions", "stopped", "numerical_error"}
"""Top-level summary.json keys that are not metrics (parameters, texts, or reported elsewhere)."""
_TIMING_PREFIXES = ("wall_time_s", "timings_s.")
WORKER_COLUMNS = {"worker_wall_s": "wall_time_s", "worker_cpu_s": "cpu_time_s"}
"""summary.csv columns measured around each run by its worker process in this invocation
(empty for runs completed earlier, failed runs included); ``wall_time_s`` is summary.json's."""


# --------------------------------------------------------------------- grid

@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a grid point, a repeat, its seed and its directory name."""

    name: str
    point: tuple[tuple[str, Any], ...]
    """``((section.field, value), ...)`` in axis order."""
    repeat: int
    seed: int

    def overrides(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for key, value in self.point:
            section, _, name = key.partition(".")
            out.setdefault(section, {})[name] = value
        out.setdefault("run", {})["seed"] = self.seed
        return out


def format_value(value: Any) -> str:
    """A grid value as it appears in run names: ``80``, ``82.5``, ``0.001``, ``true``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    return re.sub(r"[^A-Za-z0-9.+-]", "-", str(value))


def axis_label(key: str) -> str:
    return AXIS_LABELS.get(key, key.partition(".")[2] or key)


def axis_column(key: str) -> str:
    return AXIS_COLUMNS.get(key, key)


def run_name(point: Sequence[tuple[str, Any]], repeat: int) -> str:
    """``tau80_rpm700_r0``: each axis's short label and value, then the repeat (always last)."""
    return "_".join([f"{axis_label(k)}{format_value(v)}" for k, v in point] + [f"r{repeat}"])


def expand_grid(axes: Mapping[str, Sequence[Any]], *, repeats: int, base_seed: int) -> list[RunSpec]:
    """Every combination of the axis values (first axis slowest), each repeated.

    Repeat ``r`` of every point uses seed ``base_seed + r``: distinct per repeat,
    deterministic, and common to all points so that curves compare like with like.
    Duplicate values of an axis are dropped (first kept).
    """
    counts = Bounds(1, math.inf, hi_inclusive=False)
    if not counts.contains(repeats):
        raise out_of_range("--repeats", repeats, counts.text())
    seeds = field_bounds(Run, "seed")
    if not seeds.contains(base_seed + repeats - 1):
        raise ParameterError(f"run.seed = {base_seed} leaves no room for {repeats} repeats "
                             f"(seeds in {seeds.text()})")
    keys = list(axes)
    values = [list(dict.fromkeys(axes[k])) for k in keys]
    for k, v in zip(keys, values):
        if not v:
            raise ParameterError(f"sweep axis {k} has no values")
    runs = []
    for combo in itertools.product(*values):
        point = tuple(zip(keys, combo))
        for r in range(repeats):
            runs.append(RunSpec(run_name(point, r), point, r, base_seed + r))
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ParameterError("two grid points format to the same run name; use values that differ at 6 digits")
    return runs


def parse_vary(items: Iterable[str]) -> dict[str, list[Any]]:
    """``--vary SECTION.FIELD=VALUES``: numbers as a list or range (as ``--tau``), else a comma list."""
    out: dict[str, list[Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        section, dot, name = key.partition(".")
        if not sep or not dot or not name or not text.strip():
            raise ParameterError(f"--vary {item!r}: expected SECTION.FIELD=VALUES, e.g. contact.steel_friction=0.1,0.2")
        if key == "run.seed":
            raise ParameterError("--vary run.seed: seeds come from --repeats (seed = run.seed + repeat)")
        if key in out:
            raise ParameterError(f"--vary {key} given twice")
        try:
            values: list[Any] = parse_values(text, name=f"--vary {key}")
        except ParameterError:
            if ":" in text:
                raise
            values = [v.strip() for v in text.split(",") if v.strip()]
        out[key] = values
    return out


# ------------------------------------------------------------------- config

def base_config(preset: str, config_path: str | Path | None,
                overrides: Mapping[str, Mapping[str, Any]]) -> Config:
    """Defaults ← ``preset`` ← the TOML file ← ``overrides`` (``--set``, then the flags); validated."""
    if preset not in PRESETS:
        raise ParameterError(f"--preset {preset!r}; allowed: {', '.join(PRESETS)}")
    config = load_config(config_path, preset=PRESETS[preset], overrides=overrides)
    if config.run.scene == "particle":
        raise ParameterError(f"run.scene = 'particle' cannot be swept here; allowed: {', '.join(SCENES[1:])}")
    return config


def conditions_note(config: Config) -> str:
    """What a sweep on ``config`` simulates, in the words of :data:`PRESET_NOTES`, from the
    configuration itself: a flag or ``--set`` may have changed what the preset chose."""
    parts = ["drag on" if config.flight.drag else "no drag",
             "both discs simulated together (two-disc angles direct)" if config.run.scene in ("dual", "full")
             else "one disc, mirrored in x = 0 for the two-disc angles",
             f"snapshot {config.camera.snapshot_after_s:g} s after spreading starts",
             "fed from a landing set" if inlet_landings(config) is not None else
             ("fed through the release box" if config.run.scene in INLET_SCENES else "fed by the hopper")]
    return "; ".join(parts)


def _same_parameters(made: Config, wanted: Config) -> bool:
    """Whether a finished run's config ``made`` (its config.toml) is the sweep's ``wanted`` one.

    A run directory keeps a copy of the landing set its inlets drew from and
    names that copy (``feed.landings_file``), so two landing sets are the same
    when their bytes are, wherever they lie."""
    return _without_landings_path(made) == _without_landings_path(wanted)


def _without_landings_path(config: Config) -> Config:
    """``config`` with ``feed.landings_file`` replaced by its set's content hash (unchanged if empty)."""
    path = config.feed.landings_file
    if not path:
        return config
    try:
        digest = landings_digest(path)
    except OSError:
        digest = f"unreadable: {path}"
    return dataclasses.replace(config, feed=dataclasses.replace(config.feed, landings_file=f"sha256:{digest}"))


def _diff(a: Config, b: Config) -> str:
    da, db = to_dict(_without_landings_path(a)), to_dict(_without_landings_path(b))
    for section in da:
        for name in da[section]:
            if da[section][name] != db[section][name]:
                return f"{section}.{name}: {da[section][name]!r} there, {db[section][name]!r} now"
    return "no difference"


# -------------------------------------------------------------------- sweep

@dataclasses.dataclass
class Sweep:
    """A planned sweep: where it goes, its base configuration, its axes and runs."""

    out: Path
    base: Config
    axes: dict[str, list[Any]]
    repeats: int
    preset: str
    runs: list[RunSpec]
    render: bool = False
    rerun: bool = False
    configs: dict[str, Config] = dataclasses.field(default_factory=dict)

    @classmethod
    def plan(cls, out: str | Path, base: Config, axes: Mapping[str, Sequence[Any]], *, repeats: int,
             preset: str, render: bool = False, rerun: bool = False) -> "Sweep":
        """Expand the grid and validate every run's configuration before anything runs."""
        axes = {k: list(v) for k, v in axes.items()}
        for key in (TAU, RPM):  # the study's axes are always columns, varied or not
            if key not in axes:
                section, _, name = key.partition(".")
                axes[key] = [getattr(getattr(base, section), name)]
        axes = {TAU: axes.pop(TAU), RPM: axes.pop(RPM), **axes}
        runs = expand_grid(axes, repeats=repeats, base_seed=base.run.seed)
        sweep = cls(Path(out), base, axes, repeats, preset, runs, render, rerun)
        for spec in runs:
            sweep.configs[spec.name] = base.replace(**spec.overrides())
        return sweep

    @property
    def runs_dir(self) -> Path:
        return self.out / "runs"

    def run_dir(self, spec: RunSpec) -> Path:
        return self.runs_dir / spec.name

    def description(self) -> dict:
        return {"preset": self.preset, "preset_note": conditions_note(self.base),
                "axes": self.axes, "repeats": self.repeats, "base_seed": self.base.run.seed,
                "seeds": "seed = base_seed + repeat", "render": self.render, "rerun": self.rerun,
                "runs": [s.name for s in self.runs], "config": to_dict(self.base)}


def stale_staging_dirs(runs_dir: Path, name: str) -> list[Path]:
    """Staging directories ``.NAME.XXXX.tmp`` left by killed runs of ``name``."""
    pattern = re.compile(rf"^\.{re.escape(name)}\.[A-Za-z0-9_]+\.tmp$")
    if not runs_dir.is_dir():
        return []
    return [p for p in runs_dir.iterdir() if pattern.match(p.name) and p.is_dir()]


_STOP = None
"""In a local worker process: the pool's stop event, set by the client when the sweep is interrupted."""


def _init_worker(stop) -> None:
    """Local worker set-up: Ctrl-C reaches the client alone, which stops the workers through ``stop``.

    Were the workers to take SIGINT themselves, an idle one would die and a busy
    one would go on to the next queued run; through the event a busy worker stops
    its run (``interrupted``) and starts no other.
    """
    global _STOP
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _STOP = stop


def _stop_check(_t: float) -> None:
    if _STOP is not None and _STOP.is_set():
        raise KeyboardInterrupt


def execute_run(task: Mapping[str, Any]) -> dict:
    """Worker entry point: run one job, never raise; returns a small status record.

    ``task``: ``{"name", "out", "config": to_dict(config), "render", "rerun"}``.
    Status ``ok``, ``failed``, ``interrupted`` (stopped by an interrupt of the
    sweep; its ``.failed`` directory says where) or ``pending`` (not started
    because the sweep was interrupted first).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    record: dict[str, Any] = {"name": task["name"], "status": "ok", "reason": "", "message": ""}
    if _STOP is not None and _STOP.is_set():
        return dict(record, status="pending", message="not started: the sweep was interrupted")
    try:
        from spreader_mj.study.jobs import RunFailed, run_job

        config = validate(from_dict(task["config"]))
        try:
            summary = run_job(config, task["out"], render=bool(task.get("render")), rerun=bool(task.get("rerun")),
                              progress=_stop_check if _STOP is not None else None)
            removals = summary.get("removals") or {}
            record["removed"] = {"count": removals.get("count", 0),
                                 **{k: n for k, n in (removals.get("by_reason") or {}).items() if n}}
        except RunFailed as exc:
            info = exc.info
            record.update(status="interrupted" if info.get("reason") == "interrupted" else "failed",
                          reason=f"{info.get('reason', 'stopped')}:{info.get('guard') or ''}".rstrip(":"),
                          message=str(info.get("message", exc)), guard=info.get("guard"),
                          time_s=info.get("time_s"), failed_dir=str(exc.path))
    except Exception as exc:  # any error in the worker is this run's failure, not the sweep's
        record.update(status="failed", reason=f"exception:{type(exc).__name__}", message=str(exc),
                      traceback=traceback.format_exc())
    record["wall_time_s"] = time.perf_counter() - t0
    record["cpu_time_s"] = time.process_time() - c0
    return record


class SweepProgress:
    """Overall progress on stderr: a line per finished run (done/failed/total, elapsed, ETA) and,
    on a terminal, a ``tqdm`` bar of the runs below the lines."""

    def __init__(self, total: int, skipped: int, *, stream=None):
        self.total, self.skipped, self.stream = total, skipped, stream or sys.stderr
        self.done = self.failed = 0
        self.start = time.perf_counter()
        self.bar = None

    def begin(self, to_run: int, workers: str) -> None:
        from tqdm import tqdm

        self.stream.write(f"sweep: {self.total} runs, {self.skipped} already complete (skipped), "
                          f"{to_run} to run on {workers}\n")
        self.stream.flush()
        isatty = getattr(self.stream, "isatty", lambda: False)
        self.bar = tqdm(total=self.total, initial=self.skipped, unit="run", file=self.stream,
                        disable=not to_run or not isatty(), leave=False, dynamic_ncols=True)

    def __call__(self, record: Mapping[str, Any]) -> None:
        status = {"ok": "ok", "interrupted": "interrupted", "pending": "not started"}.get(
            record["status"], f"FAILED ({record['reason']})")
        stopped = record["status"] in ("interrupted", "pending")  # the sweep is stopping: not done, no ETA
        if not stopped:
            self.done += 1
            self.failed += record["status"] == "failed"
        finished = self.skipped + self.done
        removed = dict(record.get("removed") or {})
        if removed.get("count"):
            n = removed.pop("count")
            status += f", {n} parcel(s) removed ({', '.join(f'{k} {v}' for k, v in removed.items())})"
        line = f"[{finished:>{len(str(self.total))}}/{self.total} done, {self.failed} failed] {record['name']} {status}"
        if not stopped:
            elapsed = time.perf_counter() - self.start
            eta = elapsed / self.done * (self.total - finished)
            line += (f" in {record.get('wall_time_s', 0.0):.1f} s; "
                     f"elapsed {_duration(elapsed)}, eta {_duration(eta)}")
        if self.bar is None:
            self.stream.write(line + "\n")
            self.stream.flush()
            return
        self.bar.write(line, file=self.stream)
        if not stopped:
            self.bar.update(1)
            self.bar.set_postfix(failed=self.failed, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


# ---------------------------------------------------------------- executors

def _mp_context():
    import multiprocessing as mp
    return mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")


def run_local(tasks: list[dict], on_result: Callable[[dict], None], *, jobs: int,
              fn: Callable[[Mapping[str, Any]], dict] = execute_run) -> None:
    """Run ``fn(task)`` (:func:`execute_run`) for every task in a process pool of ``jobs`` workers,
    calling ``on_result`` with each record as it finishes.

    A worker that dies (a crash, out of memory) breaks the pool and every run in
    flight or queued: those runs are retried once, one at a time in a fresh
    single-worker pool, so only the culprit is recorded as failed.

    On Ctrl-C (KeyboardInterrupt here; the workers ignore SIGINT) no run starts
    any more: the runs in flight stop as ``interrupted``, the queued ones come
    back ``pending``, each is passed to ``on_result``, and KeyboardInterrupt is
    raised again. A second Ctrl-C abandons the workers at once.
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    # One thread per worker: the workers already fill the cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    context = _mp_context()
    stop = context.Event()
    new_pool = lambda n: ProcessPoolExecutor(max_workers=n, mp_context=context,  # noqa: E731
                                             initializer=_init_worker, initargs=(stop,))
    broken: list[dict] = []
    pool = new_pool(max(1, min(jobs, len(tasks))))
    futures = {}

    def collect(fut) -> None:
        try:
            record = fut.result()
        except BrokenProcessPool:
            broken.append(futures[fut])
            return
        except Exception as exc:  # e.g. the task could not be sent to the worker
            record = _executor_failure(futures[fut], exc)
        on_result(record)

    try:
        futures = {pool.submit(fn, t): t for t in tasks}
        left = set(futures)
        try:
            for fut in as_completed(futures):
                left.discard(fut)
                collect(fut)
        except KeyboardInterrupt:
            stop.set()
            for fut in left:  # those never handed to a worker stay pending, with nothing to report
                fut.cancel()
            for fut in as_completed([f for f in left if not f.cancelled()]):
                collect(fut)
            raise
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    # Runs caught in a broken pool: again, one at a time, so a crash is pinned on its own run.
    pool = None
    try:
        for task in sorted(broken, key=lambda t: tasks.index(t)):
            pool = pool or new_pool(1)
            try:
                record = pool.submit(fn, task).result()
            except BrokenProcessPool:
                pool.shutdown(wait=True)
                pool = None
                record = {"name": task["name"], "status": "failed", "reason": "worker-died",
                          "message": "the worker process died (a crash, or killed for memory)"}
            except Exception as exc:
                record = _executor_failure(task, exc)
            on_result(record)
    finally:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


def _executor_failure(task: Mapping[str, Any], exc: BaseException) -> dict:
    return {"name": task["name"], "status": "failed", "reason": f"executor:{type(exc).__name__}",
            "message": str(exc)}


def dask_client(scheduler: str):
    """A ``dask.distributed.Client`` of the scheduler at ``tcp://HOST:PORT``.

    A refused or unreachable address fails within seconds (a plain TCP
    connection is tried first; the Client alone would retry for its 20 s).

    Raises:
      ParameterError: dask is not installed or no scheduler answers there.
    """
    import socket
    from urllib.parse import urlsplit

    try:
        from dask.distributed import Client
    except ImportError:
        raise ParameterError("--executor dask needs dask[distributed]: pip install 'spreader-mj[dask]'") from None
    where = urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
    try:
        if where.scheme == "tcp" and where.hostname and where.port:
            socket.create_connection((where.hostname, where.port), timeout=5).close()
        return Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ParameterError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler ({exc})") from None


def run_dask(tasks: list[dict], on_result: Callable[[dict], None], *, client, runs_dir: Path) -> None:
    """Run ``tasks`` on the Dask cluster of ``client`` (:func:`dask_client`; the caller closes it).

    A worker that sees ``runs_dir`` writes there; one that does not (no shared
    disk) returns each run directory packed, which is checked and unpacked
    into ``runs_dir`` here (:mod:`spreader_mj.study.transfer`).
    """
    from dask.distributed import as_completed

    from spreader_mj.study.transfer import execute_anywhere, unpack_run, visibility_marker

    marker, token = visibility_marker(runs_dir)
    futures = []
    try:
        tag = f"{os.getpid()}-{time.time_ns()}"
        futures = [client.submit(execute_anywhere, {**t, "marker": str(marker.resolve()), "token": token},
                                 execute_run=execute_run, key=f"spreader-mj-{t['name']}-{tag}", pure=False)
                   for t in tasks]
        by_key = {f.key: t for f, t in zip(futures, tasks)}
        for fut in as_completed(futures):
            task = by_key[fut.key]
            try:
                record = fut.result()
                packed = record.pop("packed", None)
                if packed is not None:
                    unpack_run(packed, runs_dir)
            except Exception as exc:  # KilledWorker, lost connection, a damaged transfer...
                record = _executor_failure(task, exc)
            on_result(record)
    except BaseException:
        if futures:
            client.cancel(futures)
        raise
    finally:
        marker.unlink(missing_ok=True)


# ------------------------------------------------------------------ results

def flatten_numbers(data: Mapping[str, Any], prefix: str = "") -> dict[str, float | int | None]:
    """Numeric leaves of nested dicts (and lists) under dotted names; null stays (as None), texts go."""
    out: dict[str, float | int | None] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_numbers(value, name + "."))
        elif isinstance(value, (list, tuple)):
            if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                out.update({f"{name}.{i}": v for i, v in enumerate(value)})
        elif isinstance(value, bool) or isinstance(value, str):
            continue
        elif value is None or isinstance(value, (int, float)):
            out[name] = value
    return out


def summary_metrics(summary: Mapping[str, Any]) -> dict[str, float | int | None]:
    """Every numeric figure of a summary.json, flattened, less the parameters and the texts."""
    return flatten_numbers({k: v for k, v in summary.items() if k not in _SKIP_SUMMARY_KEYS})


def _order_metrics(names: Iterable[str]) -> list[str]:
    names = list(names)
    timing = [n for n in names if n.startswith(_TIMING_PREFIXES)]
    return [n for n in names if n not in timing] + timing


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def csv_text(header: list[str], rows: list[Mapping[str, Any]]) -> str:
    """CSV of ``rows`` in ``header``'s column order; null and non-finite numbers as empty cells."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([_cell(row.get(h)) for h in header])
    return buf.getvalue()


class Results:
    """What is known of every run of a sweep; writes the CSV and JSON files from it."""

    def __init__(self, sweep: Sweep):
        self.sweep = sweep
        self.summaries: dict[str, dict] = {}
        self.records: dict[str, dict] = {}

    def load_complete(self, spec: RunSpec, record: Mapping[str, Any] | None = None) -> None:
        summary = json.loads((self.sweep.run_dir(spec) / COMPLETE_MARKER).read_text())
        self.summaries[spec.name] = summary
        self.records[spec.name] = {"name": spec.name, "status": "ok", "reason": "", "message": ""}
        for key in ("wall_time_s", "cpu_time_s"):
            if record and key in record:
                self.records[spec.name][key] = record[key]

    def add(self, record: dict) -> None:
        spec = next(s for s in self.sweep.runs if s.name == record["name"])
        if record["status"] == "ok":
            try:
                self.load_complete(spec, record)
                return
            except (OSError, ValueError) as exc:  # the worker said ok but the run is not there
                record = dict(record, status="failed", reason="missing-output",
                              message=f"the run reported success but {self.sweep.run_dir(spec)} is not complete: {exc}")
        self.summaries.pop(spec.name, None)
        self.records[spec.name] = record

    # -- tables
    def _params(self, spec: RunSpec) -> dict[str, Any]:
        row = {axis_column(k): v for k, v in spec.point}
        row.update(repeat=spec.repeat, seed=spec.seed)
        return row

    def metric_names(self) -> list[str]:
        names: dict[str, None] = {}
        for spec in self.sweep.runs:
            if spec.name in self.summaries:
                names.update(dict.fromkeys(summary_metrics(self.summaries[spec.name])))
        return _order_metrics(names)

    def summary_rows(self) -> tuple[list[str], list[dict]]:
        metrics = self.metric_names()
        params = [axis_column(k) for k in self.sweep.axes] + ["repeat", "seed"]
        header = ["run", "status", "reason"] + params + metrics + list(WORKER_COLUMNS) + ["message"]
        rows = []
        for spec in self.sweep.runs:
            rec = self.records.get(spec.name, {"status": "pending", "reason": "", "message": ""})
            row = {"run": spec.name, "status": rec["status"], "reason": rec.get("reason", ""),
                   "message": rec.get("message", ""), **self._params(spec)}
            if spec.name in self.summaries:
                row.update(summary_metrics(self.summaries[spec.name]))
            for column, key in WORKER_COLUMNS.items():
                row[column] = rec.get(key)
            rows.append(row)
        return header, rows

    def curve_rows(self) -> tuple[list[str], list[dict]]:
        """Per grid point and metric: mean, sample std over repeats (n >= 2), n, the runs' own
        standard error (root mean square of their ``*_se``, where they state one), the numerical
        error, and the error bar of the mean (:func:`error_bar`) with the source it came from."""
        metrics = [m for m in self.metric_names() if not is_se_name(m)]
        names = set(self.metric_names())
        params = [axis_column(k) for k in self.sweep.axes]
        header = params + ["runs", "ok", "failed"]
        for m in metrics:
            header += [f"{m}.mean", f"{m}.std", f"{m}.n", f"{m}.se", f"{m}.numerical_error", f"{m}.error_bar",
                       f"{m}.error_bar_source"]
        rows = []
        for point, group in itertools.groupby(self.sweep.runs, key=lambda s: s.point):
            group = list(group)
            row: dict[str, Any] = {axis_column(k): v for k, v in point}
            ok = [self.summaries[s.name] for s in group if s.name in self.summaries]
            row.update(runs=len(group), ok=len(ok),
                       failed=sum(self.records.get(s.name, {}).get("status") == "failed" for s in group))
            flat = [summary_metrics(s) for s in ok]
            errors = numerical_errors(ok[0].get("numerical_error")) if ok else {}
            for m in metrics:
                values = [float(f[m]) for f in flat if f.get(m) is not None]
                se_key = se_name(m)
                ses = [float(f[se_key]) for f in flat if se_key in names and f.get(se_key) is not None]
                row[f"{m}.n"] = len(values)
                row[f"{m}.mean"] = math.fsum(values) / len(values) if values else None
                row[f"{m}.std"] = statistics.stdev(values) if len(values) >= 2 else None
                row[f"{m}.se"] = math.sqrt(math.fsum(v * v for v in ses) / len(ses)) if ses else None
                row[f"{m}.numerical_error"] = _lookup_error(errors, m)
                row[f"{m}.error_bar"], row[f"{m}.error_bar_source"] = error_bar(
                    std=row[f"{m}.std"], se=row[f"{m}.se"], n=len(values), numerical=row[f"{m}.numerical_error"])
            rows.append(row)
        return header, rows

    def failures(self) -> list[dict]:
        out = []
        for spec in self.sweep.runs:
            rec = self.records.get(spec.name)
            if rec and rec["status"] == "failed":
                entry = {"run": spec.name, **self._params(spec)}
                entry.update({k: v for k, v in rec.items() if k not in ("name", "status")})
                out.append(entry)
        return out

    def counts(self) -> dict[str, int]:
        states = [self.records.get(s.name, {}).get("status", "pending") for s in self.sweep.runs]
        return {k: states.count(k) for k in ("ok", "failed", "interrupted", "pending")}

    def write(self) -> None:
        """Replace summary.csv, curves.csv and failures.json atomically."""
        out = self.sweep.out
        write_atomic(out / SUMMARY_CSV, csv_text(*self.summary_rows()))
        write_atomic(out / CURVES_CSV, csv_text(*self.curve_rows()))
        write_json(out / FAILURES_JSON, self.failures())


def numerical_errors(entry: Any) -> dict[str, float]:
    """summary.json's ``numerical_error`` as ``{dotted metric name: error}``.

    The entry's keys may be the dotted names of summary.csv
    (``throw_distance_m.p95``), the same with underscores
    (``throw_distance_m_p95``), or nested tables, the error itself or under ``abs``/``error``/
    ``abs_error`` (:func:`_lookup_error`); non-numeric entries (notes) are ignored.
    """
    if not isinstance(entry, Mapping):
        return {}
    out: dict[str, float] = {}
    for key, value in flatten_numbers(entry).items():
        if value is None:
            continue
        out[key] = float(value)
    return out


_ERROR_SUFFIXES = ("", ".abs", ".error", ".abs_error")


def se_name(metric: str) -> str:
    """The dotted name under which a run states ``metric``'s standard error: ``…_deg`` →
    ``…_se_deg`` (``fan_particles.inner_edge_se_deg``), else ``…_se`` (``throw_distance_m.p95_se``)."""
    return metric[:-len("_deg")] + "_se_deg" if metric.endswith("_deg") else metric + "_se"


def is_se_name(metric: str) -> bool:
    return metric.endswith(("_se", "_se_deg"))


def error_bar(*, std: float | None, se: float | None, n: int, numerical: float | None) -> tuple[float | None, str]:
    """Error bar of a grid point's mean over ``n`` repeats, and where it came from.

    The spread of one run's value is the larger of the repeats' sample
    standard deviation ``std`` and the runs' own standard error ``se`` (a few
    repeats can agree by chance; one run's SE says how far it could be
    off); the mean's is that over √n, combined in quadrature with the
    measured ``numerical`` error (which repeats do not average away).
    Returns (error bar or None when nothing is known, "repeats" | "run_se",
    with "+numerical" when the numerical error is included, or "").
    """
    spread = [(v, name) for v, name in ((std, "repeats"), (se, "run_se")) if v is not None]
    if not spread or n < 1:
        return (numerical, "numerical") if numerical is not None else (None, "")
    value, source = max(spread)
    bar = value / math.sqrt(n)
    if numerical is not None:
        return math.hypot(bar, numerical), source + "+numerical"
    return bar, source


def _lookup_error(errors: Mapping[str, float], metric: str) -> float | None:
    """The error of ``metric``: keyed by its dotted or underscored name, bare or as ``.abs``/``.error``."""
    for name in (metric, metric.replace(".", "_")):
        for suffix in _ERROR_SUFFIXES:
            if name + suffix in errors:
                return errors[name + suffix]
    return None


# -------------------------------------------------------------------- plots

PLOT_FILES = {"single": "single_disc_angles.png", "dual": "two_disc_angles.png",
              "throw": "throw_distance.png", "speed": "exit_speed.png",
              "width": "working_width.png", "cv": "spread_cv.png"}
ERRORBAR_NOTE = ("error bars: max(std over repeats, runs' own SE)/√n ⊕ numerical error "
                 "(curves.csv error_bar_source says which)")


REMOVALS_COLUMN = "removals.count.mean"
"""curves.csv column that says a grid point's runs had parcels removed by a guard (ringed on the plots)."""


def converged(row: Mapping[str, Any]) -> bool:
    """A grid point's throwing distance is converged: every repeat counted every parcel of its
    steady window (``throw_distance_m.unconverged_parcels`` zero)."""
    return row.get("throw_distance_m.unconverged_parcels.mean") == 0


def _series(header: list[str], rows: list[dict], sweep: Sweep, metric: str, keep=lambda row: True):
    """Curves against τ: one per combination of the other axes → (label, τ, mean, error bar, n,
    whether the point's runs had removals), over the grid points ``keep`` accepts."""
    others = [k for k in sweep.axes if k != TAU]
    key = lambda r: tuple(r[axis_column(k)] for k in others)  # noqa: E731
    out = []
    for combo, group in itertools.groupby(sorted(rows, key=lambda r: (key(r), r["tau_deg"])), key=key):
        group = list(group)
        xs, ys, es, removed = [], [], [], []
        for r in group:
            mean = r.get(f"{metric}.mean")
            if mean is None or not keep(r):
                continue
            xs.append(r["tau_deg"]), ys.append(mean), es.append(r.get(f"{metric}.error_bar") or 0.0)
            removed.append(bool(r.get(REMOVALS_COLUMN)))
        parts = []
        for k, v in zip(others, combo):
            parts.append(f"{format_value(v)} rpm" if k == RPM else f"{axis_label(k)} = {format_value(v)}")
        ns = [r.get(f"{metric}.n", 0) for r in group if r.get(f"{metric}.n")]
        n = "" if not ns else f"n = {min(ns)}" if min(ns) == max(ns) else f"n = {min(ns)}–{max(ns)}"
        out.append((", ".join(parts), xs, ys, es, n, removed))
    return out


def _pattern_figures(limits_pct) -> list[tuple]:
    """Working width at each CV limit, and CV there, for both drivings (summary.json ``spread_pattern``),
    with the width of the least CV and that CV, which exist even where no width meets a limit."""
    styles = dict(zip(DRIVINGS, (("-", "-.", ":"), ("--", ":", "-."))))  # a line style per driving and limit
    keys = [(f"spread_pattern.{driving_key(d)}.{limit_key(limit)}", d, limit, styles[d][i % 2])
            for d in DRIVINGS for i, limit in enumerate(limits_pct)]
    least = [(f"spread_pattern.{driving_key(d)}", d, styles[d][2]) for d in DRIVINGS]
    caption = "W at a limit: the largest W examined whose overlapped tray CV meets it; least CV: the W of the smallest"
    return [
        ("width", "Working width at each CV limit", "working width (m)",
         [(f"{k}.working_width_m", f"{d}, CV ≤ {limit:g} %", style) for k, d, limit, style in keys]
         + [(f"{k}.cv_min_width_m", f"{d}, least CV", style) for k, d, style in least], caption),
        ("cv", "CV of the overlapped bouts at that working width", "CV (%)",
         [(f"{k}.cv_pct", f"{d}, W at CV ≤ {limit:g} %", style) for k, d, limit, style in keys]
         + [(f"{k}.cv_min_pct", f"{d}, least CV", style) for k, d, style in least], caption),
    ]


def write_plots(results: Results) -> list[Path]:
    """The study's figures against τ, as PNG under ``plots/`` (matplotlib, Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sweep = results.sweep
    header, rows = results.curve_rows()
    directory = sweep.out / PLOTS_DIR
    directory.mkdir(parents=True, exist_ok=True)
    scene = sweep.base.run.scene
    drag = "drag on" if sweep.base.flight.drag else "no drag"
    reps = f"{sweep.repeats} repeat{'s' if sweep.repeats != 1 else ''}"
    # wrapped to the figure's width: one line of it ran off both sides
    subtitle = textwrap.fill(f"preset {sweep.preset}, scene {scene}, {drag}, {reps}; {ERRORBAR_NOTE}", 130)
    two_disc = ("direct two-disc simulation" if scene in ("dual", "full")
                else "one disc mirrored in x = 0 (as the study)")
    figures = [
        ("single", "Single disc: fan angles over the steady window (long exposure)", "angle (deg)",
         [("fan_particles.scattering_angle_deg", "scattering angle", "o-"),
          ("fan_particles.inner_edge_deg", "inner-edge angle", "o--")], ""),
        ("dual", f"Two discs ({two_disc})", "angle (deg)",
         [("fan_particles.overall_scattering_angle_deg", "overall scattering angle (combined fan)", "o-"),
          ("fan_particles.outer_px_plus_outer_nx_deg", "study's outer + outer", "s:"),
          ("fan_particles.overlap_separation_deg", "overlap (<0) / separation (>0)", "o--")]
         + ([("fan_particles.mirrored.study_2x_outer_edge_deg", "study's 2 x outer, mirrored disc_px", "^-."),
             ("fan_particles.mirrored.study_2x_inner_edge_deg", "study's 2 x inner, mirrored disc_px", "v:")]
            if scene in ("dual", "full") else []), ""),
        ("throw", "Effective throwing distance" if all(converged(r) for r in rows) else
         "Throwing distance p95 (open markers: not converged, not an effective throwing distance)",
         "p95 of landing y (m)",
         [("throw_distance_m.p95", "p95", "o-")],
         "effective throwing distance = mass-weighted 95th percentile of the landing y of the thrown parcels of "
         "the steady window, where every one of them was thrown and landed"),
        ("speed", "Exit speed from the throwing unit", "speed (m/s)",
         [("exit_speed_mps.mean", "mean", "o-")],
         "mean over parcels of the world-frame speed on leaving the unit"),
        *_pattern_figures(sweep.base.pattern.cv_limits_pct),
    ]
    written = []
    for tag, title, ylabel, metrics, caption in figures:
        fig, ax = plt.subplots(figsize=(10.0, 6.5))
        drawn = 0
        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        marked = False
        for mi, (metric, what, style) in enumerate(metrics):
            # Throwing distance: converged points as the curve, the others as open markers only.
            parts = ([(converged, style, ""), (lambda r: not converged(r), "o", "not converged, ")]
                     if tag == "throw" else [(lambda r: True, style, "")])
            for keep, fmt, prefix in parts:
                for si, (label, xs, ys, es, n, removed) in enumerate(_series(header, rows, sweep, metric, keep)):
                    if not xs:
                        continue
                    name = f"{what}, {label}" if len(metrics) > 1 else label
                    name = prefix + name + (f" ({n} per point)" if n else "")
                    ax.errorbar(xs, ys, yerr=es, fmt=fmt, capsize=3, color=colours[si % len(colours)],
                                label=name, mfc="none" if prefix else None)
                    if any(removed):
                        ax.scatter([x for x, r in zip(xs, removed) if r], [y for y, r in zip(ys, removed) if r],
                                   s=160, facecolors="none", edgecolors="red", linewidths=1.5, zorder=5,
                                   label=None if marked else "runs with parcels removed by a guard (removals.*)")
                        marked = True
                    drawn += 1
        if drawn == 0:
            ax.text(0.5, 0.5, "no data (no run produced this metric)", ha="center", va="center",
                    transform=ax.transAxes)
        else:
            # below the axes: inside, with six or more curves, it covered some of them
            ax.legend(fontsize=8, title="no error bar: a single run and no numerical error",
                      title_fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2)
        ax.set_xlabel("blade–disc angle τ (deg)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}\n{subtitle}", fontsize=9)
        ax.grid(alpha=0.3)
        if caption:
            fig.text(0.01, 0.01, textwrap.fill(caption, 190), fontsize=7, ha="left", va="bottom")
        fig.tight_layout(rect=(0, 0.05, 1, 1))
        path = directory / PLOT_FILES[tag]
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        plt.close(fig)
        written.append(path)
    return written


# ---------------------------------------------------------------------- run

class _Lock:
    """An exclusive, non-blocking lock on ``sweeps/NAME/.sweep.lock`` (released when the process dies)."""

    def __init__(self, directory: Path):
        self.path = directory / LOCK_FILE
        self.fd: int | None = None

    def __enter__(self):
        import fcntl
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise ParameterError(f"--out {self.path.parent}: another sweep is writing there now") from None
        return self

    def __exit__(self, *exc):
        os.close(self.fd)


def run_sweep(sweep: Sweep, *, executor: str = "local", jobs: int | None = None, scheduler: str | None = None,
              plots: bool = True, stream=None, arguments: Mapping[str, Any] | None = None) -> Results:
    """Run every incomplete run of ``sweep`` and write its files; returns the results.

    Raises:
      ParameterError: a complete run in ``sweep.out`` was made with other
        parameters, another sweep holds the directory, or the executor is unusable.
      KeyboardInterrupt: after Ctrl-C, once the runs in flight have stopped and
        the CSV and JSON files say what became of every run (plots are skipped).
    """
    stream = stream or sys.stderr
    if executor not in ("local", "dask"):
        raise ParameterError(f"--executor {executor!r}; allowed: local, dask")
    if executor == "dask" and not scheduler:
        raise ParameterError("--executor dask needs --scheduler tcp://HOST:PORT")
    client = dask_client(scheduler) if executor == "dask" else None  # before anything is written
    try:
        return _run_sweep(sweep, executor=executor, client=client, jobs=jobs, scheduler=scheduler,
                          plots=plots, stream=stream, arguments=arguments)
    finally:
        if client is not None:
            client.close()


def _run_sweep(sweep: Sweep, *, executor: str, client, jobs: int | None, scheduler: str | None,
               plots: bool, stream, arguments: Mapping[str, Any] | None) -> Results:
    sweep.out.mkdir(parents=True, exist_ok=True)
    sweep.runs_dir.mkdir(exist_ok=True)
    with _Lock(sweep.out):
        results = Results(sweep)
        todo = []
        for spec in sweep.runs:
            path = sweep.run_dir(spec)
            if is_complete(path):
                made = load_config(path / "config.toml")
                if not _same_parameters(made, sweep.configs[spec.name]):
                    raise ParameterError(
                        f"--out {sweep.out}: run {spec.name} there was made with other parameters "
                        f"({_diff(made, sweep.configs[spec.name])}); use another --out")
                results.load_complete(spec)
            else:
                todo.append(spec)
        for leftover in [*sweep.out.glob(f"*{TEMP_SUFFIX}"), *sweep.out.glob(f"{PLOTS_DIR}/.*{TEMP_SUFFIX}")]:
            if leftover.is_file():  # half-written CSV/JSON/PNG of a killed sweep
                leftover.unlink()
        for spec in todo:  # stale staging of killed runs; run_job replaces .failed itself
            for stale in stale_staging_dirs(sweep.runs_dir, spec.name):
                shutil.rmtree(stale, ignore_errors=True)
            if sweep.run_dir(spec).exists():  # a directory without its summary is not a run
                shutil.rmtree(sweep.run_dir(spec))
        names = {s.name for s in sweep.runs}
        outside = sorted(p.name for p in sweep.runs_dir.iterdir() if p.name not in names and is_complete(p))
        if outside:  # an earlier grid's runs stay on disk but are no rows of this grid's CSVs
            stream.write(f"sweep: {len(outside)} complete run(s) in {sweep.runs_dir} are not in this grid and "
                         f"not in {SUMMARY_CSV} (listed in {SWEEP_JSON} as runs_outside_grid): "
                         f"{', '.join(outside[:5])}{', …' if len(outside) > 5 else ''}\n")
        description = sweep.description()
        description.update(executor=executor, scheduler=scheduler, arguments=dict(arguments or {}),
                           started=time.strftime("%Y-%m-%dT%H:%M:%S%z"), finished=None,
                           runs_outside_grid=outside)
        write_json(sweep.out / SWEEP_JSON, description)
        results.write()

        progress = SweepProgress(len(sweep.runs), len(sweep.runs) - len(todo), stream=stream)
        out_root = sweep.runs_dir.resolve()
        tasks = [{"name": s.name, "out": str(out_root / s.name), "config": to_dict(sweep.configs[s.name]),
                  "render": sweep.render, "rerun": sweep.rerun} for s in todo]

        def on_result(record: dict) -> None:
            results.add(record)
            progress(results.records[record["name"]])
            results.write()

        try:
            if tasks:
                jobs = jobs or os.cpu_count() or 1
                where = (f"the Dask cluster at {scheduler}" if executor == "dask"
                         else f"{min(jobs, len(tasks))} local worker process(es)")
                progress.begin(len(tasks), where)
                if executor == "dask":
                    run_dask(tasks, on_result, client=client, runs_dir=sweep.runs_dir)
                else:
                    run_local(tasks, on_result, jobs=jobs)
            else:
                progress.begin(0, "no workers")
        except KeyboardInterrupt:
            counts = results.counts()
            stream.write(f"sweep interrupted: no new run started; {counts['ok']} ok, {counts['failed']} failed, "
                         f"{counts['interrupted']} interrupted, {counts['pending']} not started; "
                         f"{SUMMARY_CSV} and {CURVES_CSV} list them; the same command finishes the grid\n")
            raise
        finally:
            progress.close()
            results.write()
            counts = results.counts()
            description.update(finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), counts=counts,
                               wall_time_s=time.perf_counter() - progress.start)
            write_json(sweep.out / SWEEP_JSON, description)
        if plots:
            write_plots(results)
    return results
