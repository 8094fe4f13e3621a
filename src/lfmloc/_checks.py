"""Argument checks of the public Python functions: one-line :class:`InputError` messages.

A call with an argument of the wrong kind (a path where a loaded record is
expected, arguments swapped, ``None``) fails here, before any work, with a
message that says what was expected, what was given and what to do, instead
of an ``AttributeError`` or a NumPy ``TypeError`` deep inside the library.
"""

from __future__ import annotations

import numbers
import os
from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["describe", "require_type", "require_array", "require_real"]


def describe(value: Any, limit: int = 40) -> str:
    """Short description of ``value`` for an error message: its type and, for short
    values, its repr (``str 'grid.json'``, ``ndarray (448, 448) float64``, ``None``)."""
    if value is None:
        return "None"
    if isinstance(value, np.ndarray):
        return f"ndarray {value.shape} {value.dtype}"
    name = type(value).__name__
    text = repr(value)
    if len(text) > limit:
        return name
    return f"{name} {text}"


def _names(types: type | tuple[type, ...]) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    return " or ".join(t.__name__ for t in ts)


def require_type(value: Any, types: type | tuple[type, ...], name: str, hint: str = "") -> Any:
    """Return ``value`` if it is an instance of ``types``, else raise :class:`InputError`.

    Parameters
    ----------
    value : object
        The argument.
    types : type or tuple of types
        What it must be.
    name : str
        The argument's name, as the caller wrote it.
    hint : str
        What to do, appended after a colon (e.g. ``"load it with
        LensletGrid.from_json(path)"``).

    Examples
    --------
    >>> require_type(3, int, "n")
    3
    >>> require_type("grid.json", dict, "grid", "load it first")
    Traceback (most recent call last):
    ...
    lfmloc.errors.InputError: grid must be a dict (got str 'grid.json'): load it first
    """
    if isinstance(value, types):
        return value
    msg = f"{name} must be a {_names(types)} (got {describe(value)})"
    raise InputError(f"{msg}: {hint}" if hint else msg)


def require_array(value: Any, name: str, *, ndim: int | None = None, hint: str = "") -> np.ndarray:
    """``value`` as an ndarray of real numbers (integer or floating) with ``ndim`` axes.

    Raises :class:`InputError` for anything that is not already an array-like of
    numbers (a path, ``None``, a string, objects) or has another number of axes.
    Lists and tuples of numbers are accepted and converted.
    """
    what = f"a {ndim}-D array" if ndim else "an array"
    if value is None or isinstance(value, (str, bytes, dict, os.PathLike)):
        msg = f"{name} must be {what} of numbers (got {describe(value)})"
        raise InputError(f"{msg}: {hint}" if hint else msg)
    try:
        arr = np.asarray(value)
    except ValueError:  # ragged nested sequences
        arr = np.asarray(value, dtype=object)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        msg = f"{name} must be {what} of numbers (got {describe(value)}, dtype {arr.dtype})"
        raise InputError(f"{msg}: {hint}" if hint else msg)
    if ndim is not None and arr.ndim != ndim:
        msg = f"{name} must be a {ndim}-D array (got shape {arr.shape})"
        raise InputError(f"{msg}: {hint}" if hint else msg)
    return arr


def require_real(value: Any, name: str, hint: str = "") -> float:
    """``value`` as a float if it is a real number (not bool, not a string), else
    :class:`InputError`."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, np.floating, np.integer)):
        msg = f"{name} must be a number (got {describe(value)})"
        raise InputError(f"{msg}: {hint}" if hint else msg)
    return float(value)
