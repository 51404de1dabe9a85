"""Run directories that appear only when complete: write under a temporary name, then rename."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from spreader_mj.config.rules import ParameterError

COMPLETE_MARKER = "summary.json"
FAILED_SUFFIX = ".failed"


def is_complete(path: str | Path) -> bool:
    """A run directory is complete when its summary exists (it is written last, atomically)."""
    return (Path(path) / COMPLETE_MARKER).is_file()


@contextlib.contextmanager
def staged_directory(final: str | Path):
    """Yield a temporary directory beside ``final``; rename it to ``final`` on success.

    On an exception the staged files go to ``<final>.failed`` (replacing an
    older one) so the reason can be read, and ``final`` is never created; bad
    input found while the run sets up (a :class:`ParameterError`, such as an
    inlet that cannot deliver its feed) leaves nothing: there was no run.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        yield tmp
    except ParameterError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except BaseException:
        failed = final.with_name(final.name + FAILED_SUFFIX)
        shutil.rmtree(failed, ignore_errors=True)
        os.replace(tmp, failed)
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    shutil.rmtree(final.with_name(final.name + FAILED_SUFFIX), ignore_errors=True)

