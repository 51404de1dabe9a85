"""The command line as a new user meets it (issue 21): exit codes, messages, nothing partial left behind.

Every case gives the exact command, its exit code and its message; runs are 0.05–0.2 s.
"""

import json
from pathlib import Path

import pytest

from spreader_mj.cli import main

TINY_RUN = ["--duration", "0.05", "--set", "feed.parcels_per_second=200"]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# ------------------------------------------------------------------ item 1

@pytest.mark.parametrize("command", ["run", "sweep"])
def test_out_that_is_a_file_is_refused_before_simulating(tmp_path, capsys, command):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    code = main([command, "--out", str(afile), *(["--force"] if command == "run" else []), *TINY_RUN])
    assert code == 2
    assert f"--out {afile} is a file, not a directory" in capsys.readouterr().err
    assert _tree(tmp_path) == ["afile"] and afile.read_text() == "keep me"


@pytest.mark.parametrize("out", ["/proc/x", "/proc/x/y"])
def test_out_where_no_directory_can_be_made_is_refused(out, capsys):
    assert main(["run", "--out", out, *TINY_RUN]) == 2
    assert f"--out {out}: cannot create a directory in /proc" in capsys.readouterr().err


def test_out_under_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert main(["run", "--out", str(tmp_path / "afile" / "run"), *TINY_RUN]) == 2
    assert "is a file, so no directory can be made under it" in capsys.readouterr().err
    assert _tree(tmp_path) == ["afile"]
