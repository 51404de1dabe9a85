"""Cost of the stepping core against a bare ``mj_step`` loop of the same model and state.

    python tools/bench_stepping.py [--scene single] [--warmup 0.3] [--measure 0.3]

Feeds the default single disc at 700 rpm for ``--warmup`` seconds so the unit
is loaded, then runs the core (feed, guards, bookkeeping, hand-off) for
``--measure`` seconds, timing its ``mj_step`` calls apart from everything else:
the core's own overhead is the rest of its wall time over the ``mj_step`` time.
Bare ``mj_step`` loops from copies of the loaded state, over the first
``--bare`` seconds (they receive no feed, so they are only comparable over a
short stretch): one of the model as the core runs it, which checks that
``mj_step`` costs inside the core what it costs alone, and one of the model as
compiled, every particle-steel pair live (the core points parked bodies'
pairs away, which MuJoCo then skips).
"""

from __future__ import annotations

import argparse
import copy
import time

import mujoco

from spreader_mj.feeding import plan_feed
from spreader_mj.model import build_model
from spreader_mj.params import Config
from spreader_mj.stepping import Stepper


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="single", choices=["single", "dual"])
    p.add_argument("--warmup", type=float, default=0.3)
    p.add_argument("--measure", type=float, default=0.3)
    p.add_argument("--bare", type=float, default=0.02)
    p.add_argument("--tau", type=float, default=80.0)
    args = p.parse_args()
    config = Config().replace(run={"scene": args.scene, "duration_s": args.warmup + args.measure},
                              geometry={"tau_deg": args.tau})
    model, _, pool = build_model(config)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    plan = plan_feed(config, duration_s=config.run.duration_s, seed=1)
    stepper = Stepper(model, data, pool, config, plan)
    stepper.run_until(args.warmup)
    n_bare = int(round(args.bare / model.opt.timestep))

    def bare_loop(m) -> float:
        d = copy.copy(data)
        w0 = time.perf_counter()
        for _ in range(n_bare):
            mujoco.mj_step(m, d)
        return time.perf_counter() - w0

    bare = bare_loop(copy.copy(model))
    compiled = copy.copy(model)
    compiled.pair_geom1[:], compiled.pair_geom2[:] = stepper._pair_built[:, 0], stepper._pair_built[:, 1]
    bare_compiled = bare_loop(compiled)

    steps0, mj0 = stepper.steps, stepper.wall_mujoco_s
    mj_first = None
    w0 = time.perf_counter()
    stepper.run_until(args.warmup + args.bare)
    mj_first = (stepper.wall_mujoco_s - mj0) / (stepper.steps - steps0)
    stepper.run_until(args.warmup + args.measure)
    core = time.perf_counter() - w0
    steps = stepper.steps - steps0
    mj = stepper.wall_mujoco_s - mj0
    active = len(stepper.active_slots())
    print(f"scene {args.scene}, tau {args.tau:g}, dt {model.opt.timestep:g} s, {active} particles in MuJoCo "
          f"at the end, pool {pool.size}")
    print(f"bare mj_step loop, first {args.bare:g} s : {1e6 * bare / n_bare:8.1f} us/step "
          f"(mj_step inside the core over the same stretch: {1e6 * mj_first:.1f} us/step)")
    print(f"  same, model as compiled      : {1e6 * bare_compiled / n_bare:8.1f} us/step "
          f"(every particle-steel pair live)")
    print(f"mj_step inside the core      : {1e6 * mj / steps:8.1f} us/step  {mj / args.measure:6.2f} s wall per sim s")
    print(f"stepping core in all         : {1e6 * core / steps:8.1f} us/step  {core / args.measure:6.2f} s wall per sim s")
    print(f"core overhead                : {100 * (core - mj) / mj:+.1f} %  over its own mj_step time (target < 10 %)")
    print(f"core against the bare loop   : {100 * (core / steps) / (bare_compiled / n_bare) - 100:+.1f} %  "
          f"of the model as compiled, per step")


if __name__ == "__main__":
    main()
