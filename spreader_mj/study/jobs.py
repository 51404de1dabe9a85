"""One job = one run directory: simulate, measure, and write every file, atomically.

Layout of ``runs/NAME/`` (it appears only when complete):

================  ==========================================================
``summary.json``  every metric with its definition (written last)
``events.npz``    one row per parcel (:mod:`spreader_mj.sim.events`)
``config.toml``   all parameters: ``spreader-mj run --config`` repeats the run
``landings.npz``  with ``feed.landings_file``: the landing set the inlets
                  resampled (config.toml names this copy)
``model.xml``     the compiled scene's MJCF
``composite.png`` with ``--render``: the long exposure of the steady window
                  (the measured image, summary.json's ``fan_image``), and
                  ``composite_angles.png`` with the measured edges;
                  ``photo.png``: a picture of the machine (shaded discs,
                  blades, hopper) with the stream; ``snapshot.png``: the
                  study's one instant
``recording.rrd`` with ``--rerun``: the Rerun recording
================  ==========================================================

The run's feeder adds the files and summary entries it names
(:meth:`~spreader_mj.sim.feeding.Feeder.outputs`): scene ``full``'s hopper adds
``feed_measured.json``, its outlet flow and where the feed lands on the discs
(:mod:`spreader_mj.sim.hopper`), and ``feed_landings.npz``, the states in which
the feed arrived at the unit (a landing set, :mod:`spreader_mj.config.landings`,
which ``feed.landings_file`` resamples).

A run stopped by a guard or interrupted leaves ``runs/NAME.failed/`` with
``error.json`` (and the recording, if asked for) and never ``runs/NAME``.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path
from typing import Callable

from spreader_mj.sim.events import save_events
from spreader_mj.config.landings import RUN_COPY, landing_record, write_landings
from spreader_mj.config.params import Config, inlet_landings, to_toml
from spreader_mj.config.files import current_umask, write_json
from spreader_mj.study.rundir import staged_directory
from spreader_mj.sim.simulation import simulate
from spreader_mj.study.summary import build_summary

RECORDING_RATE_HZ = 50.0
"""Default rate of recorded frames (recordings only; renders need only the snapshot)."""


class RunFailed(RuntimeError):
    """The simulation stopped early; ``info`` is its ``stopped`` record, ``path`` the .failed directory."""

    def __init__(self, info: dict, path: Path):
        super().__init__(f"{info['message']} (details in {path})")
        self.info, self.path = info, path


def run_job(config: Config, out: str | Path, *, render: bool = False, rerun: bool = False,
            recording_rate_hz: float = RECORDING_RATE_HZ,
            progress: Callable[[float], None] | None = None) -> dict:
    """Simulate ``config`` and write its run directory at ``out``; returns the summary.

    Raises:
      RunFailed: a guard stopped the run or it was interrupted; ``out`` is not
        created, ``out.failed`` holds ``error.json``.
    """
    out = Path(out)
    t0 = time.perf_counter()
    with staged_directory(out) as tmp:
        try:
            return _write_run(config, out, tmp, t0=t0, render=render, rerun=rerun,
                              recording_rate_hz=recording_rate_hz, progress=progress)
        finally:  # complete or .failed, the directory is readable as the user's umask says
            _permissions_by_umask(tmp)


def _permissions_by_umask(directory: Path) -> None:
    """Give ``directory`` and its files the modes a plain mkdir/open would (0777/0666 less the
    umask): the staging directory is made 0700 (``mkdtemp``)."""
    umask = current_umask()
    directory.chmod(0o777 & ~umask)
    for path in directory.rglob("*"):
        if path.is_file():
            path.chmod(0o666 & ~umask)
        elif path.is_dir():
            path.chmod(0o777 & ~umask)


def _write_run(config: Config, out: Path, tmp: Path, *, t0: float, render: bool, rerun: bool,
               recording_rate_hz: float, progress) -> dict:
    """The body of :func:`run_job`: simulate and write every file into the staging directory ``tmp``."""
    result = simulate(config, frame_rate_hz=recording_rate_hz if rerun else 0.0,
                      keep_snapshot_qpos=render, progress=progress)
    fed = result.feeder.outputs()
    for name, document in fed.json_files.items():
        write_json(tmp / name, document)
    for name, landing_set in fed.landing_files.items():
        write_landings(tmp / name, landing_set)
    landings = None
    set_path = inlet_landings(config)
    if set_path is not None:  # the run directory keeps the landing set its inlets resampled
        landings = landing_record(set_path, source=config.feed.landings_file)
        shutil.copyfile(set_path, tmp / RUN_COPY)
        repeat = dataclasses.replace(config, feed=dataclasses.replace(config.feed, landings_file=RUN_COPY))
        (tmp / "config.toml").write_text(to_toml(repeat))
    else:
        (tmp / "config.toml").write_text(to_toml(config))
    (tmp / "model.xml").write_text(result.spec.to_xml())
    save_events(tmp / "events.npz", result.events)
    fan_image = image = None
    if render and result.stopped is None:
        from spreader_mj.measure.rendering import render_run
        fan_image, image = render_run(result, tmp)
    if rerun:
        from spreader_mj.measure.recording import write_recording
        write_recording(result, tmp / "recording.rrd", image=image, fan_image=fan_image)
    if result.stopped is not None:
        write_json(tmp / "error.json", result.stopped)
        raise RunFailed(result.stopped, out.with_name(out.name + ".failed"))
    summary = build_summary(result, wall_time_s=time.perf_counter() - t0)
    if render:
        summary["fan_image"] = fan_image
    summary.update(fed.summary)
    if landings is not None:
        summary["feed_landings"] = landings
    write_json(tmp / "summary.json", summary)
    return summary
