"""The short default run is bit-identical to the stored golden run (tools/golden_run.py).

A refactor must not move a bit of a result. A change meant to alter results
rewrites the golden files (``python tools/golden_run.py --write``) in its own
commit, which says why.
"""

import importlib.util
import json
from pathlib import Path

import numpy as np

_spec = importlib.util.spec_from_file_location(
    "golden_run", Path(__file__).resolve().parents[1] / "tools" / "golden_run.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)


def test_default_run_is_bit_identical_to_the_golden_run(tmp_path):
    run = golden.golden_run(tmp_path / "run")
    stored = np.load(golden.GOLDEN_DIR / "events.npz")
    fresh = np.load(run / "events.npz")
    assert sorted(fresh.files) == sorted(stored.files)
    for name in stored.files:
        a, b = fresh[name], stored[name]
        assert a.dtype == b.dtype and a.shape == b.shape, name
        # Bit-identical, NaNs included: compare the raw bytes.
        assert a.tobytes() == b.tobytes(), f"events.npz[{name}] differs from the golden run"
    summary = golden.stable_summary(run / "summary.json")
    expected = json.loads((golden.GOLDEN_DIR / "summary.json").read_text())
    assert summary == expected
