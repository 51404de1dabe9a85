"""Which feeder feeds a scene (:class:`~spreader_mj.sim.feeding.Feeder`).

The one place that knows scene ``full`` is fed by its hopper
(:class:`~spreader_mj.sim.hopper.HopperRun`) and every other scene by its
inlets' plan (:func:`~spreader_mj.sim.feeding.plan_feed`); everything downstream
(:func:`~spreader_mj.sim.simulation.simulate`, :mod:`spreader_mj.study.jobs`)
talks to the protocol.
"""

from __future__ import annotations

from spreader_mj.config.params import Config
from spreader_mj.sim.feeding import Feeder, plan_feed
from spreader_mj.sim.hopper import HopperRun


def feeder_for(config: Config) -> Feeder:
    """The feeder of ``config.run.scene``: the hopper in scene ``full``, else the inlets' plan
    over ``run.duration_s`` drawn with ``run.seed``."""
    if config.run.scene == "full":
        return HopperRun(config)
    return plan_feed(config, duration_s=config.run.duration_s, seed=config.run.seed)
