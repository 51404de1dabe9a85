"""The full scene's cached fill: bit-identical continuation, stale and corrupt entries rebuilt,
concurrent workers never read a half-written entry."""

import json
import multiprocessing
from pathlib import Path

import numpy as np
import pytest

from spreader_mj.config.params import Config
from spreader_mj.sim import fill_cache
from spreader_mj.study.jobs import run_job

# A tiny fill (0.1 s of generation, open at 0.1 s) and a short throw on a coarse unit step.
TINY = {"run": {"scene": "full", "duration_s": 0.25},
        "hopper": {"fill_time_s": 0.1, "baffle_open_time_s": 0.1},
        "solver": {"timestep_s": 1e-4}, "contact": {"friction_timeconst_s": 3.5e-4}}


def _config(**changes) -> Config:
    sections = {k: {**v, **changes.get(k, {})} for k, v in TINY.items()}
    return Config().replace(**sections, **{k: v for k, v in changes.items() if k not in sections})


def _run(out: Path, cache: Path, config: Config | None = None, monkeypatch=None) -> dict:
    monkeypatch.setenv(fill_cache.ENV_VAR, str(cache))
    return run_job(config or _config(), out)


def _events(run_dir: Path) -> dict[str, bytes]:
    with np.load(run_dir / "events.npz") as z:
        return {k: z[k].tobytes() + str(z[k].dtype).encode() + str(z[k].shape).encode() for k in z.files}


def _entries(cache: Path) -> list[Path]:
    return sorted((cache / "fills").glob("*.fill"))


def test_a_cached_fill_continues_bit_for_bit_like_a_fresh_one(tmp_path, monkeypatch):
    """Opened at 0.3 s, when the pile lies in contact (the belt reads the contacts), then 0.3 s
    of throw, so that parcels reach the discs and leave them."""
    config = _config(run={"duration_s": 0.6}, hopper={"baffle_open_time_s": 0.3})
    fresh = _run(tmp_path / "fresh", tmp_path / "cache", config, monkeypatch=monkeypatch)
    cached = _run(tmp_path / "cached", tmp_path / "cache", config, monkeypatch=monkeypatch)
    assert fresh["fill"]["cached"] is False and cached["fill"]["cached"] is True
    assert fresh["fill"]["key"] == cached["fill"]["key"]
    assert len(_entries(tmp_path / "cache")) == 1
    assert _events(tmp_path / "fresh") == _events(tmp_path / "cached")
    measured = json.loads((tmp_path / "cached" / "feed_measured.json").read_text())
    # the comparison covers the throw, not only an empty table
    assert measured["mass_balance_kg"]["thrown"] > 0
    assert measured["hopper_records"]["contacts"][-1] > 0
    # a run's cost is what it spent: the cached run stepped the hopper only after the opening
    fresh_measured = json.loads((tmp_path / "fresh" / "feed_measured.json").read_text())
    assert fresh_measured["cost"]["phases"]["fill"]["hopper_steps"] > 0
    assert measured["cost"]["phases"]["fill"]["hopper_steps"] == 0
    assert measured["cost"]["hopper_steps"] == measured["cost"]["phases"]["throw"]["hopper_steps"]


def test_the_hoppers_mjdata_comes_back_whole_with_its_sleeping_state_and_contacts():
    """MuJoCo 4.0.1's pickle of an MjData loses the awake counts: a filled pile that came back
    so never woke when the baffle opened (measured: nothing left the hopper)."""
    import pickle
    from spreader_mj.sim.hopper import HopperRun
    hopper = HopperRun(_config(run={"duration_s": 0.6}, hopper={"baffle_open_time_s": 0.3}))
    hopper.run_alone(0.3)
    d = hopper.data
    assert d.ntree_awake > 1 and d.ncon > 0  # sleeping is on, the pile is awake and in contact
    back = fill_cache.thaw_data(pickle.loads(pickle.dumps(fill_cache.freeze_data(d))))
    have, got = fill_cache._public_values(d), fill_cache._public_values(back)
    # signature is the model's checksum, read-only and not the data's state
    assert [k for k in have if not fill_cache._same(have[k], got.get(k))] == ["signature"]
    for field in ("geom", "pos", "frame", "dist", "efc_address", "dim", "friction", "solref", "solimp"):
        assert np.array_equal(getattr(back.contact, field), getattr(d.contact, field)), field


def test_the_cache_directory_and_off(tmp_path, monkeypatch):
    monkeypatch.setenv(fill_cache.ENV_VAR, str(tmp_path))
    assert fill_cache.cache_dir() == tmp_path / "fills"
    assert fill_cache.cache_dir(tmp_path / "mine") == tmp_path / "mine"
    monkeypatch.setenv(fill_cache.ENV_VAR, "off")
    assert fill_cache.cache_dir() is None
    monkeypatch.delenv(fill_cache.ENV_VAR)
    assert fill_cache.cache_dir() == Path.home() / ".cache" / "spreader-mj" / "fills"


def test_the_key_holds_what_the_fill_depends_on_and_nothing_else():
    base = fill_cache.fill_key(_config(), start_s=0.0, round_s=8e-3, end_s=0.096)[0]
    same = [_config(geometry={"tau_deg": 65.0}), _config(operation={"speed_rpm": 900.0}),
            _config(run={"duration_s": 0.5})]
    for config in same:
        assert fill_cache.fill_key(config, start_s=0.0, round_s=8e-3, end_s=0.096)[0] == base
    other = [_config(run={"seed": 2}), _config(hopper={"width_m": 0.31}),
             _config(material={"particle_density_kgpm3": 1100.0}), _config(contact={"particle_friction": 0.5}),
             _config(feed={"feed_rate_kgps": 5.0}), _config(run={"duration_s": 0.05})]
    for config in other:
        assert fill_cache.fill_key(config, start_s=0.0, round_s=8e-3, end_s=0.096)[0] != base
    assert fill_cache.fill_key(_config(), start_s=0.0, round_s=4e-3, end_s=0.096)[0] != base


def test_an_entry_made_by_other_code_is_stale(monkeypatch):
    """The package's version is not bumped with every change: its sources are in the key."""
    base = fill_cache.fill_key(_config(), start_s=0.0, round_s=8e-3, end_s=0.096)[0]
    assert fill_cache.code_digest() == fill_cache.code_digest.__wrapped__()  # read from the files
    monkeypatch.setattr(fill_cache, "code_digest", lambda: "0" * 64)
    assert fill_cache.fill_key(_config(), start_s=0.0, round_s=8e-3, end_s=0.096)[0] != base


@pytest.mark.parametrize("damage", ["flip_payload_byte", "truncate", "stale_format", "other_key", "garbage"])
def test_a_corrupt_or_stale_entry_is_rebuilt(tmp_path, monkeypatch, damage):
    cache = tmp_path / "cache"
    directory = cache / "fills"
    key, _ = fill_cache.fill_key(_config(), start_s=0.0, round_s=8e-3, end_s=0.096)
    state = {"numbers": list(range(1000))}
    path = fill_cache.store(directory, key, state)
    assert fill_cache.load(directory, key) == state
    raw = path.read_bytes()
    head, payload = raw.split(b"\n", 1)
    header = json.loads(head)
    if damage == "flip_payload_byte":
        raw = head + b"\n" + payload[:100] + bytes([payload[100] ^ 1]) + payload[101:]
    elif damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "stale_format":
        raw = json.dumps({**header, "format": fill_cache.FORMAT_VERSION - 1}).encode() + b"\n" + payload
    elif damage == "other_key":
        raw = json.dumps({**header, "key": "0" * 64}).encode() + b"\n" + payload
    else:
        raw = b"\x00\xff not a fill"
    path.write_bytes(raw)
    assert fill_cache.load(directory, key) is None


def test_a_damaged_entry_is_not_used_by_a_run_but_replaced(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    first = _run(tmp_path / "first", cache, monkeypatch=monkeypatch)
    (entry,) = _entries(cache)
    raw = bytearray(entry.read_bytes())
    raw[-10] ^= 0xFF
    entry.write_bytes(bytes(raw))
    again = _run(tmp_path / "again", cache, monkeypatch=monkeypatch)
    assert again["fill"] == {**first["fill"], "cached": False}
    assert fill_cache.load(cache / "fills", first["fill"]["key"]) is not None  # rebuilt whole
    assert _events(tmp_path / "first") == _events(tmp_path / "again")


def test_a_half_written_entry_is_never_read(tmp_path):
    """A worker killed mid-write leaves only its temporary file: the entry stays missing."""
    directory = tmp_path / "fills"
    with pytest.raises(KeyboardInterrupt):
        with fill_cache.atomic_path(fill_cache.entry_path(directory, "k")) as tmp:
            tmp.write_bytes(b'{"format": 1, "key": "k"')
            raise KeyboardInterrupt
    assert fill_cache.load(directory, "k") is None and not list(directory.iterdir())


def _worker(args):
    out, cache = args
    import os
    os.environ[fill_cache.ENV_VAR] = cache
    return run_job(_config(), out)["fill"]


def test_two_workers_needing_the_same_fill_compute_it_once(tmp_path):
    cache = str(tmp_path / "cache")
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as pool:
        fills = pool.map(_worker, [(str(tmp_path / "a"), cache), (str(tmp_path / "b"), cache)])
    assert sorted(f["cached"] for f in fills) == [False, True]  # the lock: one computed, one waited
    assert fills[0]["key"] == fills[1]["key"]
    assert _events(tmp_path / "a") == _events(tmp_path / "b")
    assert len(_entries(Path(cache))) == 1
    assert not list((Path(cache) / "fills").glob("*.tmp"))
