"""The built wheel carries the package data every run summary reads, and runs from it."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE = "spreader_mj/study/numerical_error.json"
DEM_TABLE = "spreader_mj/configs/study_dem.toml"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """(names in the wheel, the folder it is unpacked in), built once for the module."""
    tmp = tmp_path_factory.mktemp("wheel")
    # No build isolation: build with this environment's setuptools (the test extra), no download.
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp / "dist"), str(ROOT)], check=True, capture_output=True, text=True)
    (path,) = (tmp / "dist").glob("spreader_mj-*.whl")
    site = tmp / "site"
    with zipfile.ZipFile(path) as zf:
        zf.extractall(site)
        return zf.namelist(), site


def _in_wheel(site: Path, code: str, *, cwd: Path) -> None:
    """Run Python ``code`` with the unpacked wheel ``site`` alone on the path (sys.argv[1] is ``site``)
    from ``cwd``, a directory without the checkout's configs/; fails the test if it fails."""
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    subprocess.run([sys.executable, "-c", code, str(site)], check=True, cwd=cwd, env=env,
                   capture_output=True, text=True)


def test_wheel_holds_the_numerical_error_table_and_its_summaries_use_it(wheel, tmp_path):
    names, site = wheel
    assert TABLE in names
    assert json.loads((site / TABLE).read_text())["settings"]
    # Run from the unpacked wheel only: its directory comes first on the path,
    # and the working directory is not the checkout.
    out = tmp_path / "run"
    code = ("import sys, spreader_mj; assert spreader_mj.__file__.startswith(sys.argv[1]), spreader_mj.__file__;"
            "from spreader_mj.cli import main; sys.exit(main(sys.argv[2:]))")
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    subprocess.run([sys.executable, "-c", code, str(site), "run", "--scene", "single", "--duration", "0.05",
                    "--out", str(out)], check=True, cwd=tmp_path, env=env, capture_output=True, text=True)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["numerical_error"] is not None
    assert "single_particle" in summary["numerical_error"]


def test_wheel_ships_the_study_dem_table_for_run_config_and_the_preset(wheel, tmp_path):
    names, site = wheel
    assert DEM_TABLE in names
    # From a directory without configs/: the names resolve to the wheel's file.
    code = ("import sys, spreader_mj; assert spreader_mj.__file__.startswith(sys.argv[1]), spreader_mj.__file__;"
            "from spreader_mj.config.params import load_config; from spreader_mj.study.sweep import base_config;"
            "c = load_config('configs/study_dem.toml'); assert c.contact.steel_rolling_friction == 0.11, c;"
            "assert base_config('study-dem', None, {}).contact == c.contact")
    _in_wheel(site, code, cwd=tmp_path)


def test_wheel_ships_the_full_machine_feed_with_its_landing_set(wheel, tmp_path):
    names, site = wheel
    for name in ("full_feed.toml", "full_feed_landings.npz", "full_feed_measured.json"):
        assert f"spreader_mj/configs/{name}" in names
    # From a directory without configs/: the config and the preset name the wheel's landing set, which reads.
    code = ("import sys, spreader_mj; assert spreader_mj.__file__.startswith(sys.argv[1]), spreader_mj.__file__;"
            "from spreader_mj.config.params import load_config; from spreader_mj.study.sweep import base_config;"
            "from spreader_mj.config.landings import read_landings;"
            "c = load_config('configs/full_feed.toml'); assert c.feed.landings_file.startswith(sys.argv[1]), c.feed;"
            "assert read_landings(c.feed.landings_file).size > 1000;"
            "assert base_config('full-feed', None, {}).feed == c.feed;"
            # the default feed names the wheel's set too, and a run's plan draws from it
            "from spreader_mj.config.params import Config, inlet_landings; from spreader_mj.sim.feeding import plan_feed;"
            "p = inlet_landings(Config()); assert str(p.resolve()).startswith(sys.argv[1]), p;"
            "assert plan_feed(Config(), duration_s=0.3, seed=1).size > 100")
    _in_wheel(site, code, cwd=tmp_path)
