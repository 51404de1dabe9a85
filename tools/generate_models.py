"""Regenerate the committed models: the machine alone (scene ``full`` without its pool) for every τ of the study.

    python tools/generate_models.py

Writes ``models/spreader_full_nopool_tau<τ>.xml`` for τ = 65…90° in steps of
5° at the default parameters: both discs with their blades, the hopper with
its outlet and feed baffle, the ground, and no particle pool (so none of the
pool's particle–steel pairs). ``tests/test_model.py`` checks the committed
files' structure and angles; ``spreader-mj model`` writes any scene, with its
pool, on demand.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from spreader_mj.config.params import Config
from spreader_mj.machine.model import build_spec, model_filename, write_model

STUDY_TAUS_DEG = (65, 70, 75, 80, 85, 90)
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


def main() -> int:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    for tau in STUDY_TAUS_DEG:
        config = Config().replace(geometry={"tau_deg": tau}, run={"scene": "full"})
        spec, _ = build_spec(config, pool=False)
        print(f"wrote {write_model(spec, MODELS_DIR / model_filename('full', tau, pool=False))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
