"""Checks of the solver's arguments: one FrepdInputError sentence for each bad value."""

from __future__ import annotations

import math
import numbers

from frepd.errors import FrepdInputError


def positive_int(name: str, value, minimum: int = 1) -> int:
    """``value`` as an int >= minimum (Python or numpy integers; not bool, not float)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise FrepdInputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def time_step(dt) -> float:
    """``dt`` (s) as a positive finite float (Python or numpy real numbers)."""
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not math.isfinite(float(dt)) or dt <= 0:
        raise FrepdInputError(f"time step dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


def parameter(name: str, value) -> float | str:
    """ρ in [0, 1) or γ in (0, 2), or "auto"."""
    if isinstance(value, str) and value == "auto":
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FrepdInputError(f"solver parameter '{name}' must be 'auto' or a number, got {value!r}") from None
    lo, hi = (0.0, 1.0) if name == "rho" else (0.0, 2.0)
    if not (lo <= v < hi) or (name == "gamma" and v == 0):
        raise FrepdInputError(f"solver parameter '{name}' must lie in [{lo}, {hi}), got {v}")
    return v


def tolerance(value) -> float | None:
    """A relative gradient-norm tolerance in (0, 1), or None."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0.0 < float(value) < 1.0:
        raise FrepdInputError(f"tolerance must be a number in (0, 1) or None, got {value!r}")
    return float(value)
