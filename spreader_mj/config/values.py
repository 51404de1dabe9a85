"""Values as users type them: one number, a list ``65,80`` or a range ``65:90:5`` (stop inclusive)."""

from __future__ import annotations

import math

from spreader_mj.config.rules import Bounds, ParameterError, out_of_range

_MAX_VALUES = 10_000


def parse_values(text: str, *, name: str, bounds: Bounds = Bounds()) -> list[float]:
    """Parse ``"80"``, a list ``"65,80"`` or a range ``"65:90:5"`` (start:stop:step, stop inclusive).

    Every value must lie in ``bounds``; a flag that sets a parameter passes
    that field's (``rules.field_bounds(Geometry, "tau_deg")`` for ``--tau``).

    Raises:
      ParameterError: naming ``name``, the offending text or value and what
        is wrong with it: not a number, not finite (nan, inf), a range with
        other than three parts, a step <= 0, stop < start, more than 10000
        values, or a value out of range (with the range, where one is given).
    """
    bounded = math.isfinite(bounds.lo) or math.isfinite(bounds.hi)
    allowed = f"; allowed: {bounds.text()}" if bounded else ""  # no "[-inf, inf]": it says nothing
    raw = str(text).strip()
    if ":" in raw:
        parts = [_number(p, name=name, text=raw, allowed=allowed) for p in raw.split(":")]
        if len(parts) != 3:
            raise ParameterError(f"{name} = {raw!r}: a range has three parts, start:stop:step "
                                 f"(stop inclusive), e.g. 65:90:5{allowed}")
        start, stop, step = parts
        if step <= 0:
            raise ParameterError(f"{name} = {raw!r}: the step of start:stop:step must be > 0, not {step:g}{allowed}")
        if stop < start:
            raise ParameterError(f"{name} = {raw!r}: the range runs from start {start:g} up to stop {stop:g}, "
                                 f"so stop must be >= start; for {stop:g} … {start:g} write {stop:g}:{start:g}:{step:g}{allowed}")
        count = int(math.floor((stop - start) / step + 1e-9)) + 1
        if count > _MAX_VALUES:
            raise ParameterError(f"{name} = {raw!r} gives {count} values; at most {_MAX_VALUES}")
        values = [round(start + i * step, 10) for i in range(count)]
    else:
        values = [_number(p, name=name, text=raw, allowed=allowed) for p in raw.split(",") if p.strip()]
        if not values:
            raise ParameterError(f"{name} = {raw!r}: expected a number, a list (a,b,c) or a range "
                                 f"(start:stop:step){allowed}")
    for v in values:
        if not bounds.contains(v):
            raise out_of_range(name, v, bounds.text())
    return values


def _number(part: str, *, name: str, text: str, allowed: str) -> float:
    """One finite number of ``text``; the error names ``name``, the part, the whole text and ``allowed``."""
    try:
        value = float(part)
    except ValueError:
        where = "" if part.strip() == text else f" in {text!r}"
        raise ParameterError(f"{name}: {part.strip()!r}{where} is not a number; expected a number, "
                             f"a list (a,b,c) or a range (start:stop:step){allowed}") from None
    if not math.isfinite(value):
        raise ParameterError(f"{name} = {part.strip()!r}: values must be finite numbers{allowed}")
    return value
