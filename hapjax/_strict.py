"""Strict reading of user files and arrays: every message names the key and the value.

Used by every JSON reader (geometries, nominal sets, tables) and by the public functions
that take arrays, so that a typo, a string where a number belongs or a boolean is a
``ValueError`` that says what is wrong, never silently accepted.
"""

from __future__ import annotations

import difflib
import math
import numbers
from typing import Iterable

import numpy as np

from ._errors import InputError


def closest(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the known key nearest ``name``, or ``""``."""
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def check_keys(what: str, data, required: Iterable[str], optional: Iterable[str] = ()) -> dict:
    """``data`` must be a dict holding every ``required`` key and no key outside
    ``required + optional``; returns it, or ``ValueError`` naming the key."""
    required, optional = list(required), list(optional)
    if not isinstance(data, dict):
        raise InputError(f"{what} must be a JSON object, got {type(data).__name__}")
    known = required + optional
    for k in data:
        if k not in known:
            raise InputError(f"{what}: unknown key {k!r}{closest(str(k), known)}; known keys: {', '.join(known)}")
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(f"{what} lacks {', '.join(repr(k) for k in missing)} (expects {', '.join(required)})")
    return data


def _bad_leaf(value):
    """The first leaf of a nested list that is not a JSON number (bool is not), or None."""
    if isinstance(value, (list, tuple)):
        for v in value:
            bad = _bad_leaf(v)
            if bad is not None:
                return bad
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return (value,)
    return None


def number_array(key: str, value, shape: tuple[int, ...] | None = None, *, finite: bool = True) -> np.ndarray:
    """A JSON number or nested list of numbers as float64 of ``shape``, or ``ValueError``.

    Strings, booleans and ``null`` are refused (``"145"`` is not a length; ``true`` is not
    1 mm), as are non-finite values unless ``finite=False``.
    """
    bad = _bad_leaf(value)
    if bad is not None:
        raise InputError(f"{key} must hold JSON numbers, got {bad[0]!r} ({type(bad[0]).__name__})")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:  # ragged lists
        raise InputError(f"{key} must be a regular array of numbers, got {value!r}") from err
    except OverflowError:  # an integer beyond float64
        raise InputError(f"{key} holds a number too large for float64") from None
    if shape is not None and arr.shape != tuple(shape):
        raise InputError(f"{key} must have shape {tuple(shape)}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise InputError(f"{key} must be finite, got {arr.tolist()}")
    return arr


def positive_number(key: str, value) -> float:
    """A finite positive JSON number, or ``ValueError`` naming ``key``."""
    v = float(number_array(key, value, ()))
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{key} must be positive, got {v!r}")
    return v


def real_array(name: str, value, dtype=None) -> np.ndarray | object:
    """Refuse complex and boolean array input with a ``ValueError`` (JAX arrays and tracers
    pass through untouched; Python sequences become NumPy arrays)."""
    if hasattr(value, "dtype") and hasattr(value, "shape"):
        kind = np.dtype(value.dtype).kind
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as err:
            raise InputError(f"{name} must be an array of real numbers, got {value!r}") from err
        if arr.dtype == object:
            raise InputError(f"{name} must be a regular array of real numbers, got {value!r}")
        kind = arr.dtype.kind
        value = arr
    if kind == "c":
        raise InputError(f"{name} must be real, got a complex array")
    if kind == "b":
        raise InputError(f"{name} must hold numbers, got a boolean array")
    if kind not in "iuf":
        shown = repr(value.item()) if np.ndim(value) == 0 and hasattr(value, "item") else f"dtype {value.dtype}"
        raise InputError(f"{name} must hold real numbers, got {shown}")
    return value
