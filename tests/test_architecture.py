"""docs/architecture.md shows the code's layers and module graph (``tools/import_graph.py``)."""

import importlib.util
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("import_graph_tool", ROOT / "tools" / "import_graph.py")
import_graph = importlib.util.module_from_spec(_spec)
sys.modules["import_graph_tool"] = import_graph
_spec.loader.exec_module(import_graph)


def test_the_page_draws_the_layers_of_the_import_linter_contract():
    contract = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]
    assert contract["type"] == "layers"
    assert [layer.removeprefix("spreader_mj.") for layer in reversed(contract["layers"])] == list(import_graph.LAYERS)
    assert " < ".join(import_graph.LAYERS) in import_graph.PAGE.read_text()


def test_every_module_lives_in_a_layer():
    package = ROOT / "spreader_mj"
    loose = [p.name for p in package.glob("*.py") if p.name not in ("__init__.py", "__main__.py")]
    assert not loose, f"modules outside the layers, unchecked by the contract: {loose}"
    assert {p.name for p in package.iterdir() if p.is_dir() and (p / "__init__.py").exists()} == set(import_graph.LAYERS)


def test_the_page_shows_the_import_graph_of_the_code():
    block = import_graph.page_block(import_graph.PAGE.read_text())
    assert block is not None, "the generated block's markers are missing from docs/architecture.md"
    assert block == import_graph.render(import_graph.import_graph()), \
        "docs/architecture.md is not the code's graph: run python tools/import_graph.py --write"
