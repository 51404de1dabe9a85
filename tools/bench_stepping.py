"""Cost of the stepping core against a bare ``mj_step`` loop of the same model and state, or against another checkout.

    python tools/bench_stepping.py [--scene single] [--warmup 0.3] [--measure 0.3] [--repeat 3] [--every 3]
    python tools/bench_stepping.py --ab BASE [--scene single] [--measure 0.3] [--pairs 6]

Feeds the default single disc at 700 rpm for ``--warmup`` seconds so the unit
is loaded, then runs the core (feed, guards, bookkeeping, hand-off) for
``--measure`` seconds, timing its ``mj_step`` calls apart from everything else
(and each round's): the core's own overhead is the rest of its wall time over
the ``mj_step`` time. The run is deterministic, so it is repeated ``--repeat``
times from the start: noise only ever adds time, and the figures are the
median and the least of the repeats.

That only counts if ``mj_step`` costs inside the core what it costs alone. A
second, identical run (same plan and seed: runs are deterministic) copies the
model and state at the start of every ``--every``-th round of the measured
stretch, just before the core steps it, and a bare ``mj_step`` loop steps each
copy through that round's steps: the same model (parked
bodies' pairs as the core points them), state and steps as the first run's
round; the median over rounds of mj_step's time inside the core over the bare
loop's tells whether the overhead above is the overhead against a bare loop.
Copying disturbs the second run's caches, not the first's. For reference each copy is also
stepped with every particle-steel pair live (the model as compiled).

Run it on an idle machine and read the ratios: timings on shared machines vary
by 10-20 % from run to run.

``--ab BASE`` compares the stepping core of this tree (B) with that of the
checkout BASE (A; e.g. ``git worktree add --detach /tmp/ab_base d9aa85b``, the
core before its split into pool, guards and bookkeeping). Each trial is a fresh
process that runs ``simulate`` on one tree for ``--measure`` simulated seconds
and reports the stepping phase's wall time and its ``mj_step`` share; trials
alternate A B, B A, ... so drift in the machine's load falls on both sides
alike. Per pair it prints B/A of the stepping wall time and of the core's own
time (stepping less ``mj_step``), then their medians with the least and the
greatest pair: the spread says how far apart two equal trees would read, and
the difference of the two sides' overhead over their own ``mj_step`` time,
which cancels most of a shared machine's load. Both
sides must report the same number of steps and hand-offs (the same work).

What the overhead is made of, and the figures measured so far:
docs/performance_notes.md.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from spreader_mj.sim.feeding import plan_feed
from spreader_mj.machine.model import build_model
from spreader_mj.config.params import Config
from spreader_mj.sim.stepping import Stepper


def _loaded(config, warmup_s):
    model, _, pool = build_model(config)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    plan = plan_feed(config, duration_s=config.run.duration_s, seed=1)
    stepper = Stepper(model, data, pool, config, plan, events=plan.event_table(config))
    stepper.run_until(warmup_s)
    return stepper


_TRIAL = """
import json
from spreader_mj.config.params import Config
from spreader_mj.sim.simulation import simulate
r = simulate(Config().replace(run={{"scene": {scene!r}, "duration_s": {duration!r}}}, geometry={{"tau_deg": {tau!r}}}))
print(json.dumps({{"package": __import__("spreader_mj").__file__, "stepping_s": r.timings_s["stepping_s"],
                  "mujoco_s": r.timings_s["mujoco_s"], "steps": r.stats["mujoco_steps"],
                  "handoffs": r.stats["handoffs"]}}))
"""


def _trial(tree: Path, code: str) -> dict:
    """One run of ``code`` in a fresh process importing the package of checkout ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True, check=True)
    trial = json.loads(out.stdout.strip().splitlines()[-1])
    if not Path(trial["package"]).resolve().is_relative_to(tree.resolve()):
        raise RuntimeError(f"the trial in {tree} imported {trial['package']}")
    return trial


def ab(base: Path, *, scene: str, duration_s: float, tau_deg: float, pairs: int) -> None:
    """Interleaved A/B of the stepping core: checkout ``base`` (A) against this tree (B)."""
    here = Path(__file__).resolve().parents[1]
    code = _TRIAL.format(scene=scene, duration=duration_s, tau=tau_deg)
    total, own, extra = [], [], []
    print(f"A = {base}, B = {here}: scene {scene}, tau {tau_deg:g}, {duration_s:g} s simulated per trial")
    for k in range(pairs):
        order = ("A", "B") if k % 2 == 0 else ("B", "A")
        trial = {side: _trial(base if side == "A" else here, code) for side in order}
        a, b = trial["A"], trial["B"]
        if (a["steps"], a["handoffs"]) != (b["steps"], b["handoffs"]):
            raise RuntimeError(f"A and B did different work: {a} against {b}")
        total.append(b["stepping_s"] / a["stepping_s"])
        own.append((b["stepping_s"] - b["mujoco_s"]) / (a["stepping_s"] - a["mujoco_s"]))
        over = [100 * (x["stepping_s"] - x["mujoco_s"]) / x["mujoco_s"] for x in (a, b)]
        extra.append(over[1] - over[0])
        print(f"  pair {k + 1} ({order[0]} first): stepping A {a['stepping_s']:.2f} s, B {b['stepping_s']:.2f} s "
              f"(mj_step {a['mujoco_s']:.2f}, {b['mujoco_s']:.2f}); B/A {total[-1]:.3f}, core's own {own[-1]:.3f}; "
              f"overhead over mj_step A {over[0]:+.1f} %, B {over[1]:+.1f} %")
    for label, r in (("stepping wall", total), ("core's own (less mj_step)", own)):
        print(f"B/A {label:26s}: median {np.median(r):.3f}  (least {min(r):.3f}, greatest {max(r):.3f}, "
              f"{pairs} pairs, {a['steps']} steps each)")
    # The overhead over each trial's own mj_step time cancels most of the machine's load.
    print(f"B - A overhead over mj_step  : median {np.median(extra):+.1f} points  (least {min(extra):+.1f}, "
          f"greatest {max(extra):+.1f})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual"])
    p.add_argument("--warmup", type=float, default=0.3)
    p.add_argument("--measure", type=float, default=0.3)
    p.add_argument("--repeat", type=int, default=3, help="measured runs (each from the start)")
    p.add_argument("--every", type=int, default=3, help="copy every this many rounds for the bare loop")
    p.add_argument("--tau", type=float, default=80.0)
    p.add_argument("--ab", type=Path, default=None, metavar="BASE",
                   help="interleaved A/B against the checkout BASE instead (runs of --measure seconds)")
    p.add_argument("--pairs", type=int, default=6, help="A/B pairs of trials")
    args = p.parse_args()
    if min(args.warmup, args.measure) <= 0 or args.every < 1 or args.repeat < 1 or args.pairs < 1:
        p.error("--warmup and --measure must be > 0 s, --every, --repeat and --pairs >= 1")
    if args.ab is not None:
        if not (args.ab / "spreader_mj" / "sim" / "simulation.py").is_file():
            p.error(f"--ab {args.ab}: not a checkout of this project (no spreader_mj/sim/simulation.py)")
        ab(args.ab, scene=args.scene, duration_s=args.measure, tau_deg=args.tau, pairs=args.pairs)
        return
    config = Config().replace(geometry={"tau_deg": args.tau},
                              run={"scene": args.scene, "duration_s": args.warmup + args.measure})
    t_end = args.warmup + args.measure

    runs = []  # (core wall, mj_step wall, steps) of each repeat
    for _ in range(args.repeat):
        stepper = _loaded(config, args.warmup)
        rounds = [(stepper.wall_mujoco_s, stepper.steps)]  # mj_step wall time and steps at each round's end
        steps0, mj0 = stepper.steps, stepper.wall_mujoco_s
        w0 = time.perf_counter()
        stepper.run_until(t_end, progress=lambda t: rounds.append((stepper.wall_mujoco_s, stepper.steps)))
        runs.append((time.perf_counter() - w0, stepper.wall_mujoco_s - mj0, stepper.steps - steps0))
    overhead = np.array([(core - mj) / mj for core, mj, _ in runs])
    core, mj, steps = runs[int(np.argsort(overhead)[len(runs) // 2])]  # the median repeat
    model, pool = stepper.m, stepper.pool

    # The same rounds again, copied where each round's steps begin.
    twin = _loaded(config, args.warmup)
    copies = []
    round_look = twin.tunnelling.begin_round  # a round's last call before its steps

    def copy_then_look(qpos, watch):
        m = twin.m  # of the model the core changes only where parked bodies' pairs point, and gravcomp
        copies.append((m.pair_geom1.copy(), m.pair_geom2.copy(), m.body_gravcomp.copy(), copy.copy(twin.d))
                      if len(copies) % args.every == 0 else None)
        round_look(qpos, watch)

    twin.tunnelling.begin_round = copy_then_look
    twin.run_until(t_end)
    if twin.steps != stepper.steps:
        raise RuntimeError("the twin run did not repeat the measured one")

    # One model and one MjData for all bare loops, so they step warm memory as the core
    # does; one loop per round, as the core stepped it once, and the median over rounds
    # (a preempted round says nothing).
    bare_m, bare_d = copy.copy(model), mujoco.MjData(model)
    inside, bare, live = [], [], []
    for k, snapshot in enumerate(copies):
        if snapshot is None:
            continue
        (wall0, step0), (wall1, step1) = rounds[k], rounds[k + 1]
        n = step1 - step0
        inside.append((wall1 - wall0) / n)
        pair1, pair2, gravcomp, d = snapshot
        bare_m.body_gravcomp[:] = gravcomp
        for geom1, geom2, out in ((pair1, pair2, bare),
                                  (stepper.bodies.built_pairs[:, 0], stepper.bodies.built_pairs[:, 1], live)):
            bare_m.pair_geom1[:], bare_m.pair_geom2[:] = geom1, geom2
            mujoco.mj_copyData(bare_d, bare_m, d)
            w0 = time.perf_counter()
            mujoco.mj_step(bare_m, bare_d, nstep=n)
            out.append((time.perf_counter() - w0) / n)
        copies[k] = None
    inside, bare, live = np.array(inside), np.array(bare), np.array(live)
    ratio = float(np.median(inside / bare))

    us = 1e6
    active = len(stepper.active_slots())
    print(f"scene {args.scene}, tau {args.tau:g}, dt {model.opt.timestep:g} s, {active} particles in MuJoCo "
          f"at the end, pool {pool.size}")
    print(f"mj_step inside the core      : {us * mj / steps:8.1f} us/step  {mj / args.measure:6.2f} s wall per sim s")
    print(f"stepping core in all         : {us * core / steps:8.1f} us/step  {core / args.measure:6.2f} s wall per sim s")
    print(f"core overhead                : {100 * (core - mj) / mj:+.1f} %  over its own mj_step time (target < 10 %); "
          f"median of {len(runs)} repeats, least {100 * overhead.min():+.1f} %")
    print(f"{len(bare)} rounds (1 in {args.every}) of the stretch, the same model and state, median per round:")
    print(f"  mj_step inside the core    : {us * np.median(inside):8.1f} us/step")
    print(f"  bare mj_step loop          : {us * np.median(bare):8.1f} us/step  "
          f"(inside the core / bare: {ratio:.3f})")
    print(f"  same, every pair live      : {us * np.median(live):8.1f} us/step  (the model as compiled)")
    print(f"core against the bare loop   : {100 * (core / mj * ratio - 1):+.1f} %  "
          f"(its overhead, times what mj_step costs inside it over alone)")


if __name__ == "__main__":
    main()
