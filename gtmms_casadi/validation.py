"""Checks of user-supplied numbers, each raising :class:`InputError` naming the parameter.

These run on numbers only; a CasADi symbol passes through unchecked (its value is not known
when the graph is built).  No check ever clamps: a bad value is an error, never corrected.

Where a number is checked: a configuration's numbers when it is read (:mod:`gtmms_casadi.
config`, errors naming the key path), a number given later where it enters (an input
override, a parameter value, a state).  The sub-model functions (discharge, transport,
energy, power, appearance, units) check their arguments for a caller with numbers; the
model's build calls them with ``checked=False`` (their values were checked when the
configuration was read), so no check runs inside the symbolic build
(tests/test_flowsheet_model.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .backend import is_casadi
from .errors import InputError


def _numeric(value: Any, name: str) -> np.ndarray | None:
    """The value as a float array, or None if it is a CasADi expression."""
    if is_casadi(value):
        return None
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a number or an array of numbers, got {value!r}") from exc
    return arr


def finite(value: Any, name: str):
    """Raise if ``value`` holds NaN or infinity; return it unchanged."""
    arr = _numeric(value, name)
    if arr is not None and not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr.ravel()))
        raise InputError(f"{name} must be finite; entry {int(bad[0])} is {arr.ravel()[bad[0]]}")
    return value


def positive(value: Any, name: str, unit: str = ""):
    """Raise unless every entry is finite and > 0."""
    finite(value, name)
    arr = _numeric(value, name)
    if arr is not None and np.any(arr <= 0):
        i = int(np.flatnonzero(arr.ravel() <= 0)[0])
        u = f" {unit}" if unit else ""
        raise InputError(f"{name} must be > 0{u}; entry {i} is {arr.ravel()[i]}")
    return value


def non_negative(value: Any, name: str, unit: str = ""):
    """Raise unless every entry is finite and >= 0."""
    finite(value, name)
    arr = _numeric(value, name)
    if arr is not None and np.any(arr < 0):
        i = int(np.flatnonzero(arr.ravel() < 0)[0])
        u = f" {unit}" if unit else ""
        raise InputError(f"{name} must be >= 0{u}; entry {i} is {arr.ravel()[i]}")
    return value


def in_range(value: Any, name: str, low: float, high: float, *, open_low: bool = False,
             open_high: bool = False, tol: float = 0.0):
    """Raise unless every entry lies in [low, high] (or the open ends asked for).

    ``tol`` admits rounding error at closed ends (e.g. 1 + 2e-16 for a fraction).
    """
    finite(value, name)
    arr = _numeric(value, name)
    if arr is None:
        return value
    bad_low = arr <= low if open_low else arr < low - tol
    bad_high = arr >= high if open_high else arr > high + tol
    bad = (bad_low | bad_high).ravel()
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        lo = "(" if open_low else "["
        hi = ")" if open_high else "]"
        raise InputError(f"{name} must lie in {lo}{low}, {high}{hi}; entry {i} is {arr.ravel()[i]}")
    return value


def fraction(value: Any, name: str, tol: float = 0.0):
    """Raise unless every entry lies in [0, 1] (within ``tol`` for rounding)."""
    return in_range(value, name, 0.0, 1.0, tol=tol)


def fractions_sum_to_one(value: Any, name: str, tol: float = 1e-9):
    """Raise unless entries are in [0, 1] and sum to 1 within ``tol``."""
    fraction(value, name)
    arr = _numeric(value, name)
    if arr is not None and abs(float(np.sum(arr)) - 1.0) > tol:
        raise InputError(f"{name} must sum to 1 (within {tol:g}); they sum to {float(np.sum(arr))!r}")
    return value


def strictly_decreasing(value: Any, name: str):
    """Raise unless a numeric vector is strictly decreasing (coarsest first)."""
    arr = _numeric(value, name)
    if arr is None:
        raise InputError(f"{name} must be numbers, not a CasADi expression")
    arr = arr.ravel()
    d = np.diff(arr)
    if np.any(d >= 0):
        i = int(np.flatnonzero(d >= 0)[0])
        raise InputError(
            f"{name} must be strictly decreasing (coarsest first); entry {i + 1} ({arr[i + 1]}) "
            f"is not below entry {i} ({arr[i]})"
        )
    return value
