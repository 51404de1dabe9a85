"""Cost of the stepping core against a bare ``mj_step`` loop of the same model and state.

    python tools/bench_stepping.py [--scene single] [--warmup 0.3] [--measure 0.3] [--repeat 3] [--every 3]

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

What the overhead is made of, and the figures measured so far:
docs/performance_notes.md.
"""

from __future__ import annotations

import argparse
import copy
import time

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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual"])
    p.add_argument("--warmup", type=float, default=0.3)
    p.add_argument("--measure", type=float, default=0.3)
    p.add_argument("--repeat", type=int, default=3, help="measured runs (each from the start)")
    p.add_argument("--every", type=int, default=3, help="copy every this many rounds for the bare loop")
    p.add_argument("--tau", type=float, default=80.0)
    args = p.parse_args()
    if min(args.warmup, args.measure) <= 0 or args.every < 1 or args.repeat < 1:
        p.error("--warmup and --measure must be > 0 s, --every and --repeat >= 1")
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
