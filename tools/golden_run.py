"""Write (or compare against) the golden short default run kept in ``tests/data/golden_run/``.

The golden run is the default configuration cut to ``GOLDEN_DURATION_S`` of
simulated time. ``tests/test_golden.py`` reruns it and asserts its
``events.npz`` arrays and ``summary.json`` (less wall times) are bit-identical
to the stored ones: a refactor must not change a single bit. A change that is
meant to alter results rewrites them with::

    python tools/golden_run.py --write

and says so in its commit message.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOLDEN_DIR = ROOT / "tests" / "data" / "golden_run"
GOLDEN_DURATION_S = 0.6
VOLATILE_KEYS = ("wall_time_s", "timings_s")
"""summary.json keys that measure the machine, not the physics."""


def golden_run(out: Path) -> Path:
    """Run the golden configuration into ``out`` (a run directory); return it."""
    from spreader_mj.config.params import Config
    from spreader_mj.study.jobs import run_job

    config = Config().replace(run={"duration_s": GOLDEN_DURATION_S})
    run_job(config, out)
    return out


def stable_summary(path: Path) -> dict:
    """summary.json without the keys that time the machine."""
    summary = json.loads(path.read_text())
    for key in VOLATILE_KEYS:
        summary.pop(key, None)
    return summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the stored golden files")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = golden_run(Path(tmp) / "run")
        if args.write:
            GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(run / "events.npz", GOLDEN_DIR / "events.npz")
            (GOLDEN_DIR / "summary.json").write_text(json.dumps(stable_summary(run / "summary.json"), indent=2) + "\n")
            print(f"wrote {GOLDEN_DIR}")
        else:
            same = stable_summary(run / "summary.json") == json.loads((GOLDEN_DIR / "summary.json").read_text())
            print("summary.json identical" if same else "summary.json DIFFERS")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
