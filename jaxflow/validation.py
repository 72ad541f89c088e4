"""Input checks with one-line messages naming the parameter, its value and the valid range.

Every check raises ``ValueError``; the command line turns that into exit code 2.
"""

from __future__ import annotations

import math

import jax


def is_concrete(x) -> bool:
    """True when ``x`` holds a value (not a tracer inside ``jit``/``grad``)."""
    return not isinstance(x, jax.core.Tracer)


def if_concrete(name, value, *args, **kwargs):
    """:func:`check_range` of a value that holds one; None (unchecked) for a tracer."""
    if is_concrete(value):
        return check_range(name, value, *args, **kwargs)
    return None


def degrees(angle):
    """An angle [rad] in degrees, or the tracer itself."""
    return math.degrees(float(angle)) if is_concrete(angle) else angle


def check_range(name, value, low=-math.inf, high=math.inf, *, low_open=False, high_open=False,
                unit=""):
    """Raise ValueError unless ``value`` is a finite number in the given interval."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} is not a number") from None
    lo = "(" if low_open or low == -math.inf else "["
    hi = ")" if high_open or high == math.inf else "]"
    interval = f"{lo}{_fmt(low)}, {_fmt(high)}{hi}" + (f" {unit}" if unit else "")
    if not math.isfinite(v):
        raise ValueError(f"{name} = {_fmt(v)} is not finite; valid range {interval}")
    too_low = v <= low if low_open else v < low
    too_high = v >= high if high_open else v > high
    if too_low or too_high:
        raise ValueError(f"{name} = {_fmt(v)} is out of range; valid range {interval}")
    return v


def check_int(name, value, low, high=None):
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} = {value!r} must be an integer >= {low}")
    if value < low or (high is not None and value > high):
        rng = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise ValueError(f"{name} = {value} is out of range; valid range {rng}")
    return value


def check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name} = {value!r} is not one of: {', '.join(map(str, choices))}")
    return value


def _fmt(x) -> str:
    if x == math.inf:
        return "inf"
    if x == -math.inf:
        return "-inf"
    return f"{x:g}"
