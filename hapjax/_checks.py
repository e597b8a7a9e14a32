"""Argument checks shared by the public functions: run before tracing, raise ``ValueError``."""

from __future__ import annotations

import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import InputError
from ._strict import real_array

FLOAT_DTYPES = (jnp.float32, jnp.float64)


def count(name: str, value, *, minimum: int = 0) -> int:
    """``value`` as a Python ``int >= minimum`` (a count: Python or NumPy integers, not
    ``bool``), or an ``InputError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        what = {0: "a non-negative integer", 1: "a positive integer"}.get(minimum, f"an integer >= {minimum}")
        raise InputError(f"{name} must be {what}, got {value!r}")
    return int(value)


def _as_float(value) -> float | None:
    """A real scalar (not ``bool``, complex or text) as a Python ``float``, else ``None``."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or np.iscomplexobj(value) or np.ndim(value) != 0:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def real_scalar(name: str, value) -> float:
    """``value`` as a Python ``float`` (any real scalar, NaN included), or an ``InputError``."""
    v = _as_float(value)
    if v is None:
        raise InputError(f"{name} must be a real number, got {value!r}")
    return v


def prng_key(key, name: str = "key"):
    """``key`` unchanged if it is one ``jax.random`` key (``jax.random.key(seed)``, or a
    legacy ``uint32`` key of ``jax.random.PRNGKey``), else an ``InputError`` naming ``name``
    (JAX's own error for an integer seed or a batch of keys is raised deep in a sampler)."""
    try:
        data = jax.random.key_data(key)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a jax.random key (jax.random.key(seed)), got {type(key).__name__}"
                         + (f" {key!r}" if isinstance(key, (int, float, str)) else "")) from None
    if np.ndim(data) != 1:
        raise InputError(f"{name} must be one jax.random key, got a batch of shape {tuple(np.shape(data)[:-1])}")
    return key


def condition_limit(name: str, value, *, finite: bool = True) -> float:
    """``value`` as a Python ``float`` usable as a bound on a condition number (``>= 1``;
    ``inf`` too unless ``finite``), or an ``InputError`` naming ``name``."""
    v = _as_float(value)
    if v is None or math.isnan(v) or v < 1 or (finite and math.isinf(v)):
        raise InputError(f"{name} must be a {'finite ' if finite else ''}condition number >= 1, got {value!r}")
    return v


def positive(name: str, value, *, below: float | None = None, unit: str = "") -> float:
    """``value`` as a finite positive Python ``float`` (a real scalar: not ``bool``, not
    complex), less than ``below`` where given, or an ``InputError`` naming ``name``."""
    v = _as_float(value)
    if v is None or not (math.isfinite(v) and v > 0 and (below is None or v < below)):
        span = "positive number" if below is None else f"number in (0, {below:g})"
        raise InputError(f"{name} must be a finite {span}{unit}, got {value!r}")
    return v


def non_negative(name: str, value, *, unit: str = "") -> float:
    """``value`` as a finite Python ``float >= 0`` (a real scalar), or an ``InputError``."""
    v = _as_float(value)
    if v is None or not (math.isfinite(v) and v >= 0):
        raise InputError(f"{name} must be a finite non-negative number{unit}, got {value!r}")
    return v


def float_dtype(*arrays, name: str = "input") -> np.dtype:
    """The floating dtype that results follow: that of the first array, ints promoted.
    Python sequences are arrays; complex and boolean input is a ``ValueError``."""
    dtype = jnp.result_type(real_array(name, arrays[0]))
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    if dtype not in FLOAT_DTYPES:
        raise InputError(f"hapjax computes in float32 or float64, got {dtype}")
    return np.dtype(dtype)


def as_poses(name: str, x, dtype=None, width: int = 6) -> jax.Array:
    """``x`` as a ``(..., width)`` floating array, or a ``ValueError`` naming ``name``."""
    x = real_array(name, x)
    if dtype is None:
        dtype = float_dtype(x)
    try:
        x = jnp.asarray(x, dtype)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a numeric array, got {type(x).__name__}") from err
    if x.ndim == 0 or x.shape[-1] != width:
        raise InputError(f"{name} must have shape (..., {width}), got {tuple(x.shape)}")
    return x


def is_concrete(*arrays) -> bool:
    """True when none of ``arrays`` is traced, so their values can be checked."""
    return not any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(arrays))


def batch_shape(*named: tuple[str, tuple[int, ...]]) -> tuple[int, ...]:
    """Broadcast the leading shapes ``(name, shape)``; a ``ValueError`` names the clash."""
    try:
        return tuple(np.broadcast_shapes(*(s for _, s in named)))
    except ValueError as err:
        desc = ", ".join(f"{n} {s}" for n, s in named)
        raise InputError(f"batch shapes do not broadcast: {desc}") from err
