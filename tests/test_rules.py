"""Allowed values live on the fields: validation, the reference problem and the command line read them."""

import dataclasses
import math

import pytest

from spreader_mj.cli import main
from spreader_mj.config.params import Config, Geometry, Operation, ParameterError, Solver, validate
from spreader_mj.config.rules import RULE, Bounds, allowed, bounded, check_fields, field_bounds, one_of
from spreader_mj.study.reference import BladeProblem


def _numeric_fields():
    for section in dataclasses.fields(Config):
        part = getattr(Config(), section.name)
        for f in dataclasses.fields(part):
            if isinstance(f.metadata.get(RULE), Bounds):
                yield section.name, f.name, part


def _step(value, toward, integral):
    """The nearest value on the side of ``toward``: the next float, or the next integer."""
    if integral:
        return value + (1 if toward > value else -1)
    return math.nextafter(value, toward)


def _edges(bounds: Bounds, integral: bool):
    """(value, allowed) pairs just inside and just outside each finite end."""
    out = []
    for end, inclusive, outward in ((bounds.lo, bounds.lo_inclusive, -math.inf),
                                    (bounds.hi, bounds.hi_inclusive, math.inf)):
        if not math.isfinite(end):
            continue
        inward = -outward
        if inclusive:
            out += [(end, True), (_step(end, outward, integral), False)]
        else:
            out += [(end, False), (_step(end, inward, integral), True)]
    return out


FIELDS = list(_numeric_fields())


def test_every_numeric_field_but_the_flags_and_texts_has_a_range():
    assert len(FIELDS) >= 70
    unruled = {f"{s.name}.{f.name}" for s in dataclasses.fields(Config)
               for f in dataclasses.fields(getattr(Config(), s.name)) if RULE not in f.metadata}
    for key in unruled:
        section, _, name = key.partition(".")
        value = getattr(getattr(Config(), section), name)
        assert isinstance(value, (bool, tuple)) or name == "landings_file", key


@pytest.mark.parametrize("section, name, part", FIELDS, ids=[f"{s}.{n}" for s, n, _ in FIELDS])
def test_each_bound_of_each_field_is_enforced_at_its_edge(section, name, part):
    bounds = field_bounds(part, name)
    integral = isinstance(getattr(part, name), int)
    for value, ok in _edges(bounds, integral):
        candidate = dataclasses.replace(part, **{name: value})
        if ok:
            check_fields(candidate)  # the field's own range lets it through
        else:
            with pytest.raises(ParameterError) as err:
                validate(dataclasses.replace(Config(), **{section: candidate}))
            assert str(err.value).startswith(f"{section}.{name} = ")
            assert str(err.value).endswith(f"allowed: {allowed(part, name)}")


def test_non_finite_values_are_refused():
    for value in (math.nan, math.inf, -math.inf):
        with pytest.raises(ParameterError, match="geometry.disc_height_m"):
            validate(dataclasses.replace(Config(), geometry=Geometry(disc_height_m=value)))


def test_choices_are_enforced_and_quoted():
    with pytest.raises(ParameterError, match=r"solver.integrator = 'rk4' is out of range; "
                                             r"allowed: one of Euler, implicitfast, implicit, RK4"):
        Config().replace(solver={"integrator": "rk4"})


def test_bounds_text_marks_open_and_closed_ends():
    assert Bounds(0, 180, lo_inclusive=False, hi_inclusive=False).text() == "(0, 180)"
    assert Bounds(1e-6, 4e-4).text() == "[1e-06, 0.0004]"
    assert Bounds(0, 2**32 - 1).text() == "[0, 4294967295]"
    assert Bounds(0.0, 0.25, hi_inclusive=False, hi_name="depth_m").text() == "[0, depth_m = 0.25)"
    assert Bounds(0.0, 0.1234567891).text() == "[0, 0.1234567891]"  # no digits lost


def test_a_dataclass_of_its_own_reads_the_same_rules():
    @dataclasses.dataclass(frozen=True)
    class Probe:
        x_m: float = bounded(1.0, 0.0, 2.0, hi_inclusive=False)
        mode: str = one_of("a", ("a", "b"))

    check_fields(Probe(x_m=0.0))
    with pytest.raises(ParameterError, match=r"x_m = 2 is out of range; allowed: \[0, 2\)"):
        check_fields(Probe(x_m=2.0))
    with pytest.raises(ParameterError, match="mode = 'c'"):
        check_fields(Probe(mode="c"))


def test_the_reference_problem_reads_the_config_fields_ranges():
    assert allowed(BladeProblem, "tau_deg") == allowed(Geometry, "tau_deg") == "(0, 180)"
    with pytest.raises(ParameterError, match=r"tau_deg = 180 is out of range; allowed: \(0, 180\)"):
        BladeProblem(tau_deg=180.0)
    BladeProblem(tau_deg=math.nextafter(180.0, 0.0))
    # A still disc is allowed here (a run's speed must be > 0): the one widened end.
    assert field_bounds(BladeProblem, "speed_rpm") == field_bounds(Operation, "speed_rpm").replace(lo_inclusive=True)
    BladeProblem(speed_rpm=0.0)
    with pytest.raises(ParameterError, match=r"speed_rpm = -1e-300 is out of range; allowed: \[0, 5000\]"):
        BladeProblem(speed_rpm=-1e-300)
    with pytest.raises(ParameterError, match="blade_root_radius_m = 0.3 .* allowed: \\[0, radius_m = 0.25\\)"):
        BladeProblem(blade_root_radius_m=0.3)


@pytest.mark.parametrize("argv, value, owner, name", [
    (["sweep", "--tau", "0"], "0", Geometry, "tau_deg"),
    (["sweep", "--tau", "65,180"], "180", Geometry, "tau_deg"),
    (["sweep", "--rpm", "0"], "0", Operation, "speed_rpm"),
    (["run", "--tau", "180"], "180", Geometry, "tau_deg"),
    (["run", "--rpm", "5001"], "5001", Operation, "speed_rpm"),
    (["model", "--tau", "0"], "0", Geometry, "tau_deg"),
    (["reference", "--tau", "180"], "180", Geometry, "tau_deg"),
    (["reference", "--rpm", "0"], "0", Operation, "speed_rpm"),
    (["accuracy", "--timesteps", "1e-3"], "0.001", Solver, "timestep_s"),
])
def test_command_line_messages_quote_the_fields_range(tmp_path, capsys, argv, value, owner, name):
    out = [] if argv[0] == "reference" else ["--out", str(tmp_path / "out")]
    assert main(argv + out) == 2
    err = capsys.readouterr().err
    assert f" = {value} is out of range; allowed: {allowed(owner, name)}" in err
    assert not (tmp_path / "out").exists()


def test_sweep_accepts_what_it_quotes(tmp_path):
    """``--tau`` values just inside (0, 180) pass the command line and the config alike."""
    from spreader_mj.cli.common import parse_field_values

    inside = [math.nextafter(0.0, 1.0), math.nextafter(180.0, 0.0)]
    values = parse_field_values(",".join(repr(v) for v in inside), flag="--tau", key="geometry.tau_deg")
    for tau in values:
        Config().replace(geometry={"tau_deg": tau})
