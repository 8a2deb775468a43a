"""Errors and the checks that raise them: the lowest floor, imported by every layer.

Every invalid input is reported as a :class:`ConfigError` (a run configuration) or an
:class:`AssemblyError` (an assembly definition) whose message names the key or field, the bad
value (bounded by :func:`short_repr`) and what was expected.
"""

from __future__ import annotations

import math
import reprlib
from typing import Any

# Bounds on times (minutes). Below MIN_MINUTES a duration vanishes next to a float32 clock of
# minutes; above MAX_MINUTES (about a week per task) sums of durations lose all precision in
# float32 and derived quantities (lognormal parameters, rewards) overflow to inf/NaN.
MIN_MINUTES = 1e-6
MAX_MINUTES = 1e4


class AssemblyError(ValueError):
    """An assembly definition is invalid; the message names the field and the value."""


class ConfigError(ValueError):
    """A run configuration is invalid; the message names the key, the value and what was expected."""


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 3, 8, 8, 8
_REPR.maxset, _REPR.maxstring, _REPR.maxother, _REPR.maxlong = 8, 80, 80, 40


def short_repr(value: Any) -> str:
    """``repr`` bounded in length and depth, for error messages about arbitrary (hostile) input:
    huge, deeply nested or self-referencing values never make the message itself fail or hang."""
    try:
        return _REPR.repr(value)
    except Exception:  # e.g. an int beyond the int->str conversion limit
        if isinstance(value, int):
            return f"<int of {value.bit_length()} bits>"
        return f"<{type(value).__name__}>"


def check_number(
    where: str,
    value: Any,
    *,
    positive: bool = False,
    nonneg: bool = False,
    unit: bool = False,
    maximum: float | None = None,
    error: type[ValueError] = ConfigError,
) -> float:
    """Return ``value`` as float, or raise ``error`` naming ``where``, the value and the expectation.

    ``positive``: > 0; ``nonneg``: >= 0; ``unit``: in [0, 1]; ``maximum``: <= maximum. NaN and inf
    (and ints too large for a float) are always rejected.
    """
    if not _is_number(value):
        raise error(f"{where}: expected a number, got {short_repr(value)} "
                    f"({type(value).__name__})")
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise error(f"{where}: expected a finite number, got {short_repr(value)}")
    if positive and v <= 0:
        raise error(f"{where}: expected a positive number, got {value!r}")
    if nonneg and v < 0:
        raise error(f"{where}: expected a non-negative number, got {value!r}")
    if unit and not 0.0 <= v <= 1.0:
        raise error(f"{where}: expected a probability in [0, 1], got {value!r}")
    if maximum is not None and v > maximum:
        raise error(f"{where}: expected a number <= {maximum:g}, got {value!r}")
    return v


def check_minutes(where: str, value: Any, *, allow_zero: bool = False,
                  error: type[ValueError] = ConfigError) -> float:
    """A duration in minutes: finite, in ``[MIN_MINUTES, MAX_MINUTES]`` (or exactly 0 if
    ``allow_zero``, for standard deviations)."""
    v = check_number(where, value, positive=not allow_zero, nonneg=allow_zero,
                     maximum=MAX_MINUTES, error=error)
    if v < MIN_MINUTES and not (allow_zero and v == 0.0):
        raise error(f"{where}: expected {'0 or ' if allow_zero else ''}at least {MIN_MINUTES:g} "
                    f"minutes, got {value!r}")
    return v


def check_int(where: str, value: Any, *, minimum: int | None = None, maximum: int | None = None,
              error: type[ValueError] = ConfigError) -> int:
    """Return ``value`` as int (bools refused), or raise ``error`` naming ``where`` and the range."""
    lo = "-inf" if minimum is None else minimum
    hi = "inf" if maximum is None else maximum
    if (not isinstance(value, int) or isinstance(value, bool)
            or (minimum is not None and value < minimum)
            or (maximum is not None and value > maximum)):
        raise error(f"{where}: expected an integer in [{lo}, {hi}], got {short_repr(value)}")
    return int(value)


def check_bool(where: str, value: Any, *, error: type[ValueError] = ConfigError) -> bool:
    if not isinstance(value, bool):
        raise error(f"{where}: expected true or false, got {short_repr(value)}")
    return value


def check_choice(where: str, value: Any, options, *, error: type[ValueError] = ConfigError):
    """``value`` if it is one of ``options`` (any iterable of hashables), else ``error``."""
    options = list(options)
    try:
        ok = value in options
    except TypeError:  # unhashable / incomparable
        ok = False
    if not ok:
        raise error(f"{where}: expected one of {options}, got {short_repr(value)}")
    return value
