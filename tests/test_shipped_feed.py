"""The feed the cheap scenes ship with: a landing set measured once on the ``full`` scene.

``configs/full_feed.toml`` (sweep preset ``full-feed``) feeds the ``single`` and
``dual`` scenes from ``full_feed_landings.npz``, the arrival states of the full
run that ``tools/ship_full_feed.py`` ran; ``full_feed_measured.json`` holds what
that run threw. The tests check that the shipped files are one consistent
measurement, that a broken copy is refused before anything runs, and (slow)
that a dual run fed from the set throws what the full machine threw.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from spreader_mj.cli import main
from spreader_mj.config.landings import read_landings
from spreader_mj.config.params import inlet_landings, load_config
from spreader_mj.sim.feeding import plan_feed
from spreader_mj.config.shipped import FULL_FEED, SHIPPED_DIR
from spreader_mj.study.sweep import PRESETS, base_config
from stream_checks import assert_same_elevation, assert_same_exit_speed, assert_same_fan_edges

LANDINGS = SHIPPED_DIR / "full_feed_landings.npz"
MEASURED = json.loads((SHIPPED_DIR / "full_feed_measured.json").read_text())


def test_the_shipped_feed_is_the_full_runs_measurement(tmp_path):
    config = load_config(f"configs/{FULL_FEED}")
    assert Path(config.feed.landings_file).resolve() == LANDINGS.resolve()
    assert config.feed.landings_timing == "steady"
    landings = read_landings(LANDINGS)
    arrivals = MEASURED["arrivals"]
    assert landings.size == arrivals["states"]
    window = landings.steady()
    assert window.size == arrivals["window_states"]
    assert {int(s) for s in np.unique(window.disc)} == {1, -1}  # each disc fed from its own arrivals
    # the inlets release the steady window's states at the rate they arrived at
    assert config.feed.feed_rate_kgps == pytest.approx(arrivals["window_kgps"], rel=1e-9)
    span = float(np.diff(landings.window_s)[0])
    assert config.feed.feed_rate_kgps == pytest.approx(window.mass_kg.sum() / span, rel=1e-3)
    # measured on the full machine with the study's phase times, as the tool says
    (tmp_path / "full.toml").write_text(MEASURED["config_toml"])
    full = load_config(tmp_path / "full.toml")
    assert full.run.scene == "full" and full.run.duration_s == 6.5
    assert MEASURED["full_run"]["exit_speed_mps"]["parcels"] > 1000


def test_the_full_feed_preset_is_the_default_preset_fed_from_the_shipped_set():
    config = base_config("full-feed", None, {})
    default = base_config("default", None, {})
    assert config.feed.landings_file == str(LANDINGS)
    assert config.replace(feed=dataclasses.asdict(default.feed)) == default
    assert PRESETS["full-feed"]["run"] == {"scene": "dual"}


@pytest.mark.parametrize("damage", ["missing", "truncated", "wrong_sizes"])
def test_a_broken_copy_of_the_shipped_feed_is_refused_and_nothing_is_written(tmp_path, capsys, damage):
    shutil.copy(SHIPPED_DIR / FULL_FEED, tmp_path / FULL_FEED)
    copy = tmp_path / LANDINGS.name
    if damage == "truncated":
        copy.write_bytes(LANDINGS.read_bytes()[:200])
    elif damage == "wrong_sizes":
        with np.load(LANDINGS) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["diameter_m"] = np.full_like(arrays["diameter_m"], 0.0042)
        np.savez_compressed(copy, **arrays)
    out = tmp_path / "run"
    code = main(["run", "--scene", "dual", "--duration", "0.1", "--config", str(tmp_path / FULL_FEED),
                 "--out", str(out)])
    assert code == 2
    assert "feed.landings_file" in capsys.readouterr().err
    assert not out.exists()


def test_the_default_feed_of_the_cheap_scenes_is_the_shipped_set():
    config = load_config()
    assert config.feed.landings_file == "configs/full_feed_landings.npz"
    for scene in ("single", "dual"):
        assert inlet_landings(config.replace(run={"scene": scene})).resolve() == LANDINGS
    assert inlet_landings(config.replace(run={"scene": "full"})) is None  # the hopper feeds it
    plan = plan_feed(config, duration_s=0.4, seed=1)
    states = read_landings(LANDINGS)
    assert plan.time_s.min() >= states.time_s.min()  # from the first measured arrival on
    # Every release is a measured state, put in its disc's axes: its speed is one of the set's.
    measured = np.linalg.norm(states.vel_disc_mps, axis=1)
    released = np.linalg.norm(plan.vel_mps, axis=1)
    assert np.all(np.min(np.abs(released[:, None] - measured[None, :]), axis=1) < 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["dual", "single"])
def test_the_default_cheap_scenes_throw_what_the_full_machine_threw(tmp_path, scene):
    """The default feed's purpose: a default ``dual`` (or ``single``: its disc, disc_px) run of the
    full run's throw phase (4.5 s after the opening), fed from the shipped set at the default
    6 kg/s (the full run's steady flow was 5.78 kg/s), gives the full run's exit speed, exit
    elevation and fan edges (``full_feed_measured.json``), within the spreads of ``stream_checks``."""
    from spreader_mj.study.jobs import run_job

    full = MEASURED["full_run"]
    config = base_config("default", None, {"run": {"duration_s": 4.5, "scene": scene}})
    dual = run_job(config, tmp_path / scene)
    assert dual["removals"]["fraction_of_fed_mass"] <= 0.001
    assert_same_exit_speed(full, dual)
    assert_same_elevation(full, dual)
    assert_same_fan_edges(full, dual, discs=("px", "nx") if scene == "dual" else ("px",))


def test_a_default_run_without_the_shipped_set_is_refused_and_nothing_is_written(tmp_path, capsys, monkeypatch):
    # An install that lost its package data: the default feed names a set that is not there.
    from spreader_mj.config import shipped
    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path / "no_package_data")
    monkeypatch.chdir(tmp_path)  # no checkout's configs/ here either
    out = tmp_path / "run"
    assert main(["run", "--scene", "single", "--duration", "0.3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "feed.landings_file = 'configs/full_feed_landings.npz' is not a usable landing set" in err
    assert "does not exist" in err and sorted(p.name for p in tmp_path.iterdir()) == []
