"""Where ``mj_step`` spends its time, by MuJoCo's own timers, and what cheap cuts to it buy.

    python tools/profile_step.py [--scene [single dual]] [--duration 2.0] [--variant SETTINGS ...]
                                 [--rss] [--full-duration 1.5] [--parked-probe] [--probe-scene single|dual]

Every run is a fresh subprocess running ``simulate`` (what ``spreader-mj run``
does before the metrics), so each figure, the peak RSS included, is that run's
alone. Per run it prints:

* ``mj_step``'s split by ``MjData.timer`` (µs per step and % of ``mj_step``):
  forward, position (kinematics, inertia, collision: broad- and
  narrow-phase, which holds the mid-phase of meshes (the scene has none),
  make and project constraints), velocity, actuation, constraint solver,
  integration (advance). MuJoCo's profiler clock is wall time inside
  ``mj_step``; the timers run without ``mjcb_time`` in MuJoCo 4.0.
* the stepping phase's wall time and the Python overhead over ``mj_step`` (the
  stepping wall less the core's own clock around ``mj_step``: both are wall
  time of the same loop, so the machine's load falls on both);
* the whole ``simulate`` as CPU time (``time.process_time``): the machine is
  shared, and wall time there says more about the neighbours than the code;
* the peak RSS of each ``simulate`` process (``ru_maxrss``: imports, the
  model, the stepping, the flight);
* with ``--rss`` the whole ``spreader-mj run`` command (simulate, metrics, the
  run directory written) for each scene, the default ``single`` and ``dual``
  of ``--duration`` s and a ``full`` of ``--full-duration`` s (fill for its
  first third, the baffle open after): peak RSS, CPU and wall time of that
  child alone (``os.wait4``);
* per disc and size class, the pool's bodies against the most parcels live at
  once (fed, not yet handed off or removed): how much of the pool the run used;
* for each ``--variant`` whether its events are bit-identical to the
  unchanged run of the same scene, and else how far the mean exit speed and the
  number of exits moved.

A variant is a comma-separated list of settings applied to that run only:
``disable=NAME`` / ``enable=NAME`` / ``noenable=NAME`` set or clear an
``mjtDisableBit`` / ``mjtEnableBit`` (``NAME`` without the ``mjDSBL_`` /
``mjENBL_`` prefix), ``opt.FIELD=VALUE`` sets ``MjModel.opt.FIELD`` after the
build (e.g. ``opt.tolerance=1e-6``, ``opt.ls_iterations=10``), and
``SECTION.FIELD=VALUE`` overrides a parameter (e.g. ``solver.timestep_s=1e-4``;
the contacts are rebuilt for it).

``--parked-probe`` loads the default unit (``--probe-scene``) for 2 ms (nearly empty: the
floor of a step) and for 1 s (the jet running), then steps copies of that
model and state in a bare ``mj_step`` loop, interleaved: as the core leaves
them, with the parked pool geoms' contype/conaffinity set to 0 (what excluding
parked bodies from the broad-phase would save), and with each ``--variant``
that edits only the model (``disable=``, ``enable=``, ``noenable=``,
``opt.``); with ``--probe-scene dual`` also with each live body's pairs with
the other disc's steel pointed at a parked body. Same state, alternating
cases: the precise A/B of a model edit on a shared machine, where whole runs
differ by more than a small cut.

The figures measured and what they mean: docs/performance.md.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import types

import mujoco
import numpy as np

TIMERS = ("STEP", "FORWARD", "POSITION", "POS_KINEMATICS", "POS_INERTIA", "POS_COLLISION", "COL_BROAD",
          "COL_NARROW", "POS_MAKE", "POS_PROJECT", "VELOCITY", "ACTUATION", "CONSTRAINT", "ADVANCE")
_INDENT = {"FORWARD": 1, "POSITION": 2, "POS_KINEMATICS": 3, "POS_INERTIA": 3, "POS_COLLISION": 3,
           "COL_BROAD": 4, "COL_NARROW": 4, "POS_MAKE": 3, "POS_PROJECT": 3, "VELOCITY": 2, "ACTUATION": 2,
           "CONSTRAINT": 2, "ADVANCE": 1}
_LABEL = {"STEP": "mj_step", "CONSTRAINT": "CONSTRAINT (solver)", "ADVANCE": "ADVANCE (integration)",
          "COL_NARROW": "COL_NARROW (mid + narrow)", "POS_MAKE": "POS_MAKE (make constraints)"}


def _value(text: str):
    """A parameter value as TOML-like text: 40 an int, 1e-4 a float, true/false a bool, else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _parse_variant(text: str):
    """(config overrides {section: {field: value}}, model edits [(kind, name, value)]) of a variant string."""
    overrides, edits = {}, []
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, _, value = item.partition("=")
        if key in ("disable", "enable", "noenable"):
            bits = mujoco.mjtDisableBit if key == "disable" else mujoco.mjtEnableBit
            prefix = "mjDSBL_" if key == "disable" else "mjENBL_"
            if not hasattr(bits, prefix + value):
                raise ValueError(f"--variant {item!r}: no {prefix}{value} in this MuJoCo")
            edits.append((key, value, int(getattr(bits, prefix + value))))
        elif key.startswith("opt."):
            edits.append(("opt", key[4:], float(value)))
        elif "." in key:
            section, field = key.split(".", 1)
            overrides.setdefault(section, {})[field] = _value(value)
        else:
            raise ValueError(f"--variant {item!r}: expected disable=, enable=, noenable=, opt.FIELD= or SECTION.FIELD=")
    return overrides, edits


def _edit_model(model: mujoco.MjModel, edits: list) -> None:
    """Apply a variant's model edits (:func:`_parse_variant`) to ``model`` in place."""
    for kind, name, value in edits:
        if kind == "disable":
            model.opt.disableflags |= value
        elif kind == "enable":
            model.opt.enableflags |= value
        elif kind == "noenable":
            model.opt.enableflags &= ~value
        else:
            old = getattr(model.opt, name)
            setattr(model.opt, name, type(old)(value))


def _capturing_mujoco(*, captured: list, edits: list) -> types.ModuleType:
    """``mujoco`` as ``simulate`` sees it, whose ``MjData`` applies the variant's model edits and keeps the data.

    ``simulate`` keeps its model and data to itself; the timers live in the data."""
    proxy = types.ModuleType("mujoco")
    proxy.__dict__.update(mujoco.__dict__)

    def make_data(model):
        _edit_model(model, edits)
        data = mujoco.MjData(model)
        captured.append(data)
        return data

    proxy.MjData = make_data
    return proxy


def _events_digest(events) -> tuple[str, dict]:
    """(sha256 of every event array, {exits, mean exit speed m/s}) of a run's events."""
    h = hashlib.sha256()
    for name in sorted(vars(events)):
        a = np.asarray(getattr(events, name))
        h.update(name.encode())
        h.update(a.tobytes())
    out = np.isfinite(events.exit_time_s)
    speed = np.linalg.norm(events.exit_vel_mps[out], axis=1)
    return h.hexdigest(), {"exits": int(out.sum()), "mean_exit_speed_mps": float(speed.mean()) if len(speed) else None}


def worker(*, scene: str, duration_s: float, variant: str) -> dict:
    """One run in this process: the figures as a dict."""
    from spreader_mj.config.params import Config
    from spreader_mj.sim import simulation

    overrides, edits = _parse_variant(variant)
    config = Config().replace(run={"scene": scene, "duration_s": duration_s}, **overrides)
    captured: list = []
    simulation.mujoco = _capturing_mujoco(captured=captured, edits=edits)
    c0 = time.process_time()
    result = simulation.simulate(config)
    cpu = time.process_time() - c0
    data = captured[-1]  # the unit's (the full scene's hopper builds its own in sim/hopper.py)
    steps = result.stats["mujoco_steps"]
    timers = {name: data.timer[getattr(mujoco.mjtTimer, "mjTIMER_" + name)].duration / max(steps, 1) * 1e6
              for name in TIMERS}
    digest, figures = _events_digest(result.events)
    t = result.timings_s
    return {"scene": scene, "duration_s": duration_s, "variant": variant, "steps": steps,
            "timestep_s": config.solver.timestep_s, "timers_us_per_step": timers,
            "stepping_wall_s": t["stepping_s"], "mj_step_wall_s": t["mujoco_s"], "build_wall_s": t["build_s"],
            "flight_wall_s": t["flight_s"], "cpu_s": cpu, "peak_rss_mib": resource.getrusage(
                resource.RUSAGE_SELF).ru_maxrss / 1024, "events_sha256": digest, **figures,
            "stopped": result.stopped, "pool_vs_peak_live": _pool_vs_peak_live(result)}


def _pool_vs_peak_live(result) -> dict:
    """{disc: [(pool bodies, most live at once) per size class]}: how much of the pool a run used.

    A parcel holds its body from its feed until its hand-off or removal (or
    the run's end); counted on a 1 ms grid."""
    ev, pool = result.events, result.pool
    end = np.full(len(ev), result.end_time_s)
    end[result.handoff[0]] = result.handoff[1]
    removed = np.isfinite(ev.removal_time_s)
    end[removed] = np.minimum(end[removed], ev.removal_time_s[removed])
    fed = np.isfinite(ev.feed_time_s)
    size_class = dict(zip(np.round(pool.diameter_m, 9).tolist(), pool.size_class.tolist()))
    parcel_class = np.array([size_class.get(d, -1) for d in np.round(ev.diameter_m, 9).tolist()])
    grid = np.arange(0.0, result.end_time_s, 1e-3)
    out = {}
    for disc in np.unique(pool.disc).tolist():
        rows = []
        for k in range(int(pool.size_class.max()) + 1):
            mine = fed & (parcel_class == k) & ((ev.disc == disc) | (disc == 0))
            live = (np.searchsorted(np.sort(ev.feed_time_s[mine]), grid, side="right")
                    - np.searchsorted(np.sort(end[mine]), grid, side="right"))
            rows.append((int(((pool.disc == disc) & (pool.size_class == k)).sum()), int(live.max(initial=0))))
        out[str(disc)] = rows
    return out


def _run_fresh(*, scene: str, duration_s: float, variant: str) -> dict:
    """:func:`worker`'s figures from a fresh process."""
    job = {"scene": scene, "duration_s": duration_s, "variant": variant}
    cmd = [sys.executable, __file__, "--worker", json.dumps(job)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=_env())
    return json.loads(out.stdout.strip().splitlines()[-1])


def _env() -> dict:
    """The environment of a child: this checkout first on its path."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [os.getcwd(), os.environ.get("PYTHONPATH")]))}


def _run_command(*, scene: str, duration_s: float, sets: list[str]) -> tuple[float, float, float]:
    """(peak RSS MiB, CPU s, wall s) of one ``spreader-mj run`` in a child process, that child's alone."""
    with tempfile.TemporaryDirectory(prefix="profile_step_") as tmp:
        cmd = [sys.executable, "-m", "spreader_mj.cli", "run", "--scene", scene, "--duration", f"{duration_s:g}",
               "--out", os.path.join(tmp, "run")] + [a for s in sets for a in ("--set", s)]
        t0 = time.perf_counter()
        child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, env=_env())
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - t0
        child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise RuntimeError(f"{' '.join(cmd[1:])} exited with {child.returncode}")
    return usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime, wall


def _print_run(r: dict, *, base: dict | None) -> None:
    """Print one run's figures, and how it compares with ``base`` (the unchanged run), if given."""
    tm = r["timers_us_per_step"]
    step = tm["STEP"]
    over = r["stepping_wall_s"] - r["mj_step_wall_s"]
    name = r["variant"] or "as built"
    print(f"\n{r['scene']} {r['duration_s']:g} s, {name}: {r['steps']} steps of {r['timestep_s']:g} s, "
          f"CPU {r['cpu_s']:.2f} s (whole simulate), peak RSS {r['peak_rss_mib']:.0f} MiB; build "
          f"{r['build_wall_s']:.2f} s, flight {r['flight_wall_s']:.2f} s wall")
    print(f"  stepping {r['stepping_wall_s']:.2f} s wall, mj_step {r['mj_step_wall_s']:.2f} s wall "
          f"(timers {step * r['steps'] / 1e6:.2f} s); Python over mj_step {over:.2f} s = "
          f"{100 * over / r['mj_step_wall_s']:+.1f} %")
    for key in TIMERS:
        print(f"  {'  ' * _INDENT.get(key, 0)}{_LABEL.get(key, key):<{34 - 2 * _INDENT.get(key, 0)}} "
              f"{tm[key]:8.1f} µs {100 * tm[key] / step:6.1f} %")
    for disc, rows in r["pool_vs_peak_live"].items():
        print(f"  pool disc {disc}: bodies / most live at once per size class "
              + ", ".join(f"{n}/{live}" for n, live in rows))
    if r["stopped"]:
        print(f"  STOPPED: {r['stopped']['message']}")
    if base is not None and r is not base:
        same = r["events_sha256"] == base["events_sha256"]
        gain = base["timers_us_per_step"]["STEP"] / step
        print(f"  vs as built: mj_step x{gain:.3f} faster per step, stepping wall x"
              f"{base['stepping_wall_s'] / r['stepping_wall_s']:.3f}, CPU x{base['cpu_s'] / r['cpu_s']:.3f}; "
              + ("events BIT-IDENTICAL" if same else
                 f"events DIFFER: exits {base['exits']} -> {r['exits']}, mean exit speed "
                 f"{_speed(base)} -> {_speed(r)} m/s"))


def _speed(r: dict) -> str:
    return "none" if r["mean_exit_speed_mps"] is None else f"{r['mean_exit_speed_mps']:.3f}"


_PROBE_TIMERS = ("STEP", "POS_KINEMATICS", "COL_BROAD", "COL_NARROW", "CONSTRAINT", "ADVANCE")


def parked_probe(*, scene: str, variants: list[str], loads_s: tuple[float, ...] = (0.002, 1.0), steps: int = 80,
                 rounds: int = 5) -> None:
    """Bare ``mj_step`` loops on copies of one loaded unit's model and state: as the core leaves them,
    with the parked pool geoms' contype/conaffinity 0, with each model-only variant's edits, and in
    the dual scene with each live body's pairs with the other disc's steel pointed at a parked body.

    The cases alternate, ``rounds`` times each, from the same state: the
    figures are medians of CPU time per step, not disturbed by the run's own
    path diverging. ``loads_s``: simulated seconds of the default single run
    before the probe, the first nearly empty (what the scene costs with no
    particles: the floor of a step), the second with the jet running.
    ``scene``: the default run's scene, single or dual.
    """
    from spreader_mj.config.params import Config
    from spreader_mj.sim import simulation

    cases = {"as the core leaves them": []}
    cases.update({v: _parse_variant(v)[1] for v in variants if not _parse_variant(v)[0]})
    for load_s in loads_s:
        captured: list = []
        simulation.mujoco = _capturing_mujoco(captured=captured, edits=[])
        simulation.simulate(Config().replace(run={"scene": scene, "duration_s": load_s}))
        data = captured[-1]
        model = data.model
        pool_body = np.array([b for b in range(model.nbody) if model.body(b).name.startswith("particle_")])
        parked_body = pool_body[model.body_gravcomp[pool_body] > 0]
        parked_geom = np.flatnonzero(np.isin(model.geom_bodyid, parked_body))
        print(f"\nprobe: {scene} unit loaded for {load_s:g} s, {len(pool_body) - len(parked_body)} live and "
              f"{len(parked_body)} parked pool bodies, {data.nbody_awake} of {model.nbody} bodies awake, "
              f"{steps} bare steps a case, medians of {rounds} (µs per step; timers are wall time)")
        parked_out, own_disc = "parked geoms contype=conaffinity=0", "live bodies paired with their own disc only"
        rows = {label: [] for label in [*cases, parked_out] + ([own_disc] if scene == "dual" else [])}
        for _ in range(rounds):
            for label in rows:
                m, d = copy.deepcopy(model), copy.deepcopy(data)
                if label in cases:
                    _edit_model(m, cases[label])
                elif label == parked_out:
                    m.geom_contype[parked_geom] = 0
                    m.geom_conaffinity[parked_geom] = 0
                else:
                    _pair_own_disc_only(m, d, live_body=np.setdiff1d(pool_body, parked_body), far_geom=parked_geom[0])
                for k in range(len(d.timer)):
                    d.timer[k].duration, d.timer[k].number = 0.0, 0
                c0 = time.process_time()
                mujoco.mj_step(m, d, nstep=steps)
                cpu = time.process_time() - c0
                rows[label].append([cpu / steps * 1e6] + [
                    d.timer[getattr(mujoco.mjtTimer, "mjTIMER_" + n)].duration / steps * 1e6 for n in _PROBE_TIMERS])
        base_cpu = np.median(rows["as the core leaves them"], axis=0)[0]
        for label, values in rows.items():
            cpu, *timers = np.median(values, axis=0)
            print(f"  {label:<37} CPU {cpu:6.1f} (x{base_cpu / cpu:.3f}), "
                  + ", ".join(f"{_LABEL.get(n, n).split(' (')[0]} {t:5.1f}" for n, t in zip(_PROBE_TIMERS, timers)))


def _pair_own_disc_only(model: mujoco.MjModel, data: mujoco.MjData, *, live_body: np.ndarray, far_geom: int) -> None:
    """Point each live body's pairs with the other disc's steel (its disc: the side of x it is on) at ``far_geom``.

    What pairing a body only with the disc it was placed on would save; the
    pairs are still evaluated (the body is awake) but end at a bounding test."""
    disc_of_geom = {side: np.flatnonzero(model.geom_bodyid == model.body(f"disc_{side}").id) for side in ("px", "nx")}
    for body in live_body:
        other = disc_of_geom["nx" if data.xpos[body, 0] > 0 else "px"]
        geom = np.flatnonzero(model.geom_bodyid == body)
        for a, b in ((model.pair_geom1, model.pair_geom2), (model.pair_geom2, model.pair_geom1)):
            rows = np.isin(a, geom) & np.isin(b, other)
            b[rows] = far_geom


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", nargs="*", default=["single", "dual"], choices=["single", "dual", "full"],
                   help="scenes of the whole runs (none: only --rss or --parked-probe)")
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds of each run")
    p.add_argument("--variant", action="append", default=[], metavar="SETTINGS",
                   help="a run with these settings, compared with the unchanged run (repeatable)")
    p.add_argument("--rss", action="store_true", help="peak RSS of whole `spreader-mj run` commands: "
                   "single and dual (--duration), full (--full-duration)")
    p.add_argument("--full-duration", type=float, default=1.5,
                   help="simulated seconds of the --rss full run (fill the first third, throw after)")
    p.add_argument("--parked-probe", action="store_true",
                   help="bare-loop A/B on one loaded state: parked geoms out of the broad-phase, model-only variants")
    p.add_argument("--probe-scene", default="single", choices=["single", "dual"], help="the --parked-probe's scene")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(**json.loads(args.worker))))
        return
    for variant in args.variant:
        _parse_variant(variant)  # refuse a bad variant before any run
    print(f"mujoco {mujoco.__version__}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load {' '.join(f'{x:.1f}' for x in os.getloadavg())}; each run a fresh process")
    results = []
    for scene in args.scene:
        base = _run_fresh(scene=scene, duration_s=args.duration, variant="")
        _print_run(base, base=None)
        results.append(base)
        for variant in args.variant:
            r = _run_fresh(scene=scene, duration_s=args.duration, variant=variant)
            _print_run(r, base=base)
            results.append(r)
    if args.rss:
        print("\nthe whole `spreader-mj run` command, a fresh process each:")
        # the full run fills for its first third and throws after: both of its models are in memory
        third = args.full_duration / 3
        for scene, duration, sets in (("single", args.duration, []), ("dual", args.duration, []),
                                      ("full", args.full_duration, [f"hopper.fill_time_s={third:g}",
                                                                    f"hopper.baffle_open_time_s={third:g}"])):
            rss, cpu, wall = _run_command(scene=scene, duration_s=duration, sets=sets)
            print(f"  {scene} {duration:g} s{' (' + ', '.join(sets) + ')' if sets else ''}: peak RSS {rss:.0f} MiB, "
                  f"CPU {cpu:.1f} s, wall {wall:.1f} s")
    if args.parked_probe:
        parked_probe(scene=args.probe_scene, variants=args.variant)
    print(f"\nload at the end {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
