"""Parameter files that ship with the package (``spreader_mj/configs/``).

A checkout links ``configs/`` to that folder, so ``--config
configs/study_dem.toml`` names a real file there; an installed wheel has no
such folder, so a ``--config`` that names no file but a shipped one's name
(``study_dem.toml``, alone or under ``configs/``) reads the shipped file.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "configs"
"""Where the shipped parameter files are, in a checkout and in an installed package alike."""

STUDY_DEM = "study_dem.toml"
"""The study's DEM contact table (sweep preset ``study-dem``)."""
FULL_FEED = "full_feed.toml"
"""The single/dual scenes' ``[feed]`` measured once on the ``full`` scene (sweep preset ``full-feed``):
the inlets draw from its landing set, ``full_feed_landings.npz`` beside it; how and
what it reproduces: ``full_feed_measured.json`` beside it and docs/full_machine.md."""


def shipped_names() -> list[str]:
    """File names of the shipped parameter files."""
    return sorted(p.name for p in SHIPPED_DIR.glob("*.toml"))


def resolve_config_path(path: str | Path) -> Path:
    """``path`` itself if it exists; else the shipped file it names (``configs/NAME.toml`` or
    ``NAME.toml``); else ``path`` unchanged, for the caller's "does not exist" message."""
    p = Path(path)
    if p.exists() or p.parent not in (Path("."), Path("configs")):
        return p
    shipped = SHIPPED_DIR / p.name
    return shipped if shipped.is_file() else p


def shipped_tables(name: str) -> dict[str, Any]:
    """The ``{section: {field: value}}`` tables of shipped file ``name`` (not validated).

    A relative ``feed.landings_file`` names a file beside it, as :func:`~spreader_mj.config.params.load_config`
    reads it.
    """
    return landings_beside(tomllib.loads((SHIPPED_DIR / name).read_text()), SHIPPED_DIR)


def landings_beside(tables: dict[str, Any], directory: Path) -> dict[str, Any]:
    """``tables`` read from a file in ``directory``, with its ``feed.landings_file`` (if any) taken
    relative to that directory: a file a config names lives beside it (a run directory's
    config.toml and its landing set, a shipped feed and its set). Changes ``tables`` in place."""
    feed = tables.get("feed")
    value = feed.get("landings_file") if isinstance(feed, dict) else None
    if isinstance(value, str) and value and not _names_shipped(value, directory):
        feed["landings_file"] = str(directory / value)
    return tables


def resolve_landings_path(value: str | Path) -> Path:
    """The landing set file ``value`` names: ``value`` itself if it exists; else, for
    ``configs/NAME``, the shipped ``NAME`` (as the default ``feed.landings_file`` names the shipped
    set in a checkout and an installed package alike); else ``value`` unchanged, for the reader's
    "does not exist" message."""
    p = Path(value)
    if p.exists() or p.parent != Path("configs"):
        return p
    shipped = SHIPPED_DIR / p.name
    return shipped if shipped.is_file() else p


def _names_shipped(value: str, directory: Path) -> bool:
    """Whether ``value``, found in a file in ``directory``, names a shipped landing set
    (``configs/NAME``) and no file beside that file: the default ``feed.landings_file`` written
    into any TOML keeps naming the shipped set."""
    return not (directory / value).exists() and resolve_landings_path(value).resolve().parent == SHIPPED_DIR
