"""Regenerate the committed models: scene ``full`` for every τ of the study.

    python tools/generate_models.py [--check]

``--check`` writes nothing and exits 1 when a committed file differs from what
the current code builds (the test suite runs it to catch stale models).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from spreader_mj.machine.model import build_spec, model_filename
from spreader_mj.config.files import write_atomic
from spreader_mj.config.params import Config

STUDY_TAUS_DEG = (65, 70, 75, 80, 85, 90)
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


def expected_models() -> dict[Path, str]:
    out = {}
    for tau in STUDY_TAUS_DEG:
        config = Config().replace(geometry={"tau_deg": tau}, run={"scene": "full"})
        spec, _ = build_spec(config)
        out[MODELS_DIR / model_filename("full", tau)] = spec.to_xml()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare with the committed files")
    args = parser.parse_args()
    stale = []
    for path, xml in expected_models().items():
        if args.check:
            if not path.exists() or path.read_text() != xml:
                stale.append(path.name)
        else:
            write_atomic(path, xml)
            print(f"wrote {path}")
    if stale:
        print("stale models (run python tools/generate_models.py): " + ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
