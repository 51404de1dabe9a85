"""Files appear whole or not at all; JSON of numpy values and NaN is strict JSON."""

import json
import math

import numpy as np
import pytest

from spreader_mj.config.files import atomic_path, json_clean, write_atomic, write_json


def _entries(directory):
    return sorted(p.name for p in directory.iterdir())


def test_write_atomic_replaces_the_file_and_leaves_nothing_else(tmp_path):
    path = tmp_path / "sub" / "a.txt"
    write_atomic(path, "first")
    write_atomic(path, "ünïcode second")
    assert path.read_text(encoding="utf-8") == "ünïcode second"
    write_atomic(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert _entries(path.parent) == ["a.txt"]


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_an_error_while_writing_leaves_the_old_file_and_no_partial_one(tmp_path, error):
    path = tmp_path / "summary.json"
    path.write_text("old")
    with pytest.raises(type(error)):
        with atomic_path(path) as tmp:
            tmp.write_text("half of the new")
            raise error
    assert path.read_text() == "old"
    assert _entries(tmp_path) == ["summary.json"]


def test_an_error_before_the_first_write_creates_nothing(tmp_path):
    with pytest.raises(TypeError):
        write_json(tmp_path / "x.json", {"a": object()})  # not JSON
    assert _entries(tmp_path) == []


def test_events_saved_by_a_failing_writer_leave_the_old_table(tmp_path, monkeypatch):
    from spreader_mj.sim import events as ev

    table = ev.Events.allocate(3)
    path = tmp_path / "events.npz"
    ev.save_events(path, table)
    before = path.read_bytes()

    def broken(fh, **arrays):
        fh.write(b"PK half an archive")
        raise OSError("no space left on device")

    monkeypatch.setattr(ev.np, "savez", broken)
    with pytest.raises(OSError):
        ev.save_events(path, table)
    assert path.read_bytes() == before
    assert _entries(tmp_path) == ["events.npz"]


def test_json_clean_gives_plain_json_types():
    value = {"a": np.float32(0.5), "b": np.int64(3), "c": np.bool_(True), "d": (1, np.nan),
             "e": np.array([[1.0, np.inf], [-np.inf, 2.0]]), "f": [math.nan, "text", None]}
    clean = json_clean(value)
    assert clean == {"a": 0.5, "b": 3, "c": True, "d": [1, None], "e": [[1.0, None], [None, 2.0]],
                     "f": [None, "text", None]}
    assert type(clean["a"]) is float and type(clean["b"]) is int and type(clean["c"]) is bool
    json.dumps(clean, allow_nan=False)


def test_write_json_reads_back(tmp_path):
    path = write_json(tmp_path / "s.json", {"x": np.float64(1.25), "y": [np.nan]}, indent=1)
    assert json.loads(path.read_text()) == {"x": 1.25, "y": [None]}
    assert path.read_text().startswith('{\n "x"')


def test_an_atomic_file_gets_the_modes_of_a_plain_open_under_the_umask(tmp_path):
    import os
    old = os.umask(0o027)
    try:
        write_atomic(tmp_path / "a.txt", "x")
        (tmp_path / "plain.txt").write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640  # 0666 less 027, not mkstemp's 0600
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == (tmp_path / "plain.txt").stat().st_mode & 0o777
