"""The built wheel carries the package data every run summary reads, and runs from it."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TABLE = "spreader_mj/study/numerical_error.json"


def test_wheel_holds_the_numerical_error_table_and_its_summaries_use_it(tmp_path):
    # No build isolation: build with this environment's setuptools (the test extra), no download.
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path / "dist"), str(ROOT)], check=True, capture_output=True, text=True)
    (wheel,) = (tmp_path / "dist").glob("spreader_mj-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        assert TABLE in zf.namelist()
        assert json.loads(zf.read(TABLE))["settings"]
        site = tmp_path / "site"
        zf.extractall(site)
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
