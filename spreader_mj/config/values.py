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
      ParameterError: naming ``name``, the offending text or value and the
        allowed range, for malformed text, a non-positive step, stop < start,
        more than 10000 values, or a value out of range.
    """
    allowed = bounds.text()
    raw = str(text).strip()
    try:
        if ":" in raw:
            parts = [float(p) for p in raw.split(":")]
            if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
                raise ValueError
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise ParameterError(f"{name} = {raw!r}: a range start:stop:step needs start <= stop "
                                     f"and step > 0; allowed values: {allowed}")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            if count > _MAX_VALUES:
                raise ParameterError(f"{name} = {raw!r} gives {count} values; at most {_MAX_VALUES}")
            values = [round(start + i * step, 10) for i in range(count)]
        else:
            values = [float(p) for p in raw.split(",") if p.strip()]
            if not values:
                raise ValueError
    except ValueError:
        raise ParameterError(f"{name} = {raw!r} is not a number, a list (a,b,c) or a range "
                             f"(start:stop:step); allowed values: {allowed}") from None
    for v in values:
        if not bounds.contains(v):
            raise out_of_range(name, v, allowed)
    return values
