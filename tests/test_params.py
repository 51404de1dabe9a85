"""Parameters: TOML round trip, overrides, value lists and ranges."""

import dataclasses
import math
import tomllib

import pytest

from spreader_mj.cli import main
from spreader_mj.config.rules import RULE, Bounds
from spreader_mj.config.values import parse_values
from spreader_mj.config.params import BOX_FIELDS, Config, ParameterError, load_config, to_toml


def test_params_command_prints_toml_that_reads_back(tmp_path, capsys):
    assert main(["params", "--set", "geometry.tau_deg=65", "--set", "flight.drag=false"]) == 0
    path = tmp_path / "p.toml"
    path.write_text(capsys.readouterr().out)
    config = load_config(path)
    assert config == Config().replace(geometry={"tau_deg": 65.0}, flight={"drag": False})
    assert load_config(path) == load_config(None, overrides={"geometry": {"tau_deg": 65}, "flight": {"drag": False}})


def test_to_toml_round_trips_every_field(tmp_path):
    config = Config().replace(material={"size_classes_mm": [2.0, 4.0], "mass_fractions": [0.5, 0.5]},
                              run={"scene": "dual", "seed": 7}, feed={"landings_file": ""})
    path = tmp_path / "c.toml"
    path.write_text(to_toml(config))
    assert load_config(path) == config


@pytest.mark.parametrize("text, values", [("80", [80.0]), ("65,80", [65.0, 80.0]),
                                          ("65:90:5", [65.0, 70.0, 75.0, 80.0, 85.0, 90.0]),
                                          ("500:900:200", [500.0, 700.0, 900.0])])
def test_lists_and_ranges(text, values):
    assert parse_values(text, name="tau") == values


@pytest.mark.parametrize("text", ["", "a,b", "90:65:5", "65:90:0", "65:90", "200"])
def test_bad_lists_and_ranges_name_the_parameter(text):
    with pytest.raises(ParameterError, match="tau"):
        parse_values(text, name="tau", bounds=Bounds(0, 180))


def test_wrong_types_are_refused():
    with pytest.raises(ParameterError, match="geometry.blades_per_disc"):
        load_config(None, overrides={"geometry": {"blades_per_disc": 2.5}})
    with pytest.raises(ParameterError, match="flight.drag"):
        load_config(None, overrides={"flight": {"drag": "maybe"}})


_OFF_EDGE = {"recovery_timeconst_s": 1e-3, "tray_spacing_m": 0.75}
"""Defaults at the edge of a rule across fields: 0 (off), and the next float up is below 5 steps;
trays side by side, and the next float down would make them overlap."""


def _nearby(part, f):
    """A valid value of field ``f`` next to its default: one float step, one integer, the other choice."""
    if f.name in _OFF_EDGE:
        return _OFF_EDGE[f.name]
    value = getattr(part, f.name)
    rule = f.metadata.get(RULE)
    if isinstance(value, bool):
        return not value
    if isinstance(rule, tuple):
        return next(c for c in rule if c != value)
    if isinstance(value, tuple):
        return tuple(math.nextafter(v, 0.0) for v in value)
    toward = rule.lo if rule.lo < value else rule.hi
    if isinstance(value, int):
        return value + (1 if toward > value else -1)
    if isinstance(value, float):
        return math.nextafter(value, toward)
    return None


_EVERY_FIELD = [(s.name, f) for s in dataclasses.fields(Config)
                for f in dataclasses.fields(getattr(Config(), s.name)) if f.name != "landings_file"]


@pytest.mark.parametrize("section, f", _EVERY_FIELD, ids=[f"{s}.{f.name}" for s, f in _EVERY_FIELD])
def test_to_toml_round_trips_each_field_bit_for_bit(tmp_path, section, f):
    value = _nearby(getattr(Config(), section), f)
    box = {"landings_file": ""} if section == "feed" and f.name in BOX_FIELDS else {}  # the landing set reads none
    config = Config().replace(**{section: {f.name: value, **box}})
    assert getattr(getattr(config, section), f.name) == value != getattr(getattr(Config(), section), f.name)
    path = tmp_path / "c.toml"
    path.write_text(to_toml(config))
    assert load_config(path) == config


def test_feed_settings_toml_reads_back_strings_that_repr_garbles():
    """``repr`` wrote 'C:\\runs' as a TOML literal string, which keeps both backslashes."""
    from spreader_mj.sim.hopper import feed_settings_toml

    settings = {"feed_phi_deg": 0.1 + 0.2, "landings_file": 'C:\\runs\\"a"\\it\'s.npz', "landings_timing": "steady"}
    assert tomllib.loads(feed_settings_toml(settings, source='run "x"')) == {"feed": settings}
