"""Inverse kinematics of the stylus mechanism and its closed-form Jacobian (MATH.md §1).

Array-level functions of ``(base_points (5, 3), stylus_length (), x (..., 6))``; they
broadcast over leading dimensions and are NaN-safe under ``grad`` (a zero distance has a
zero gradient instead of a NaN).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._checks import as_poses


def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient is finite (zero) at ``v = 0``."""
    s = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    positive = s > 0
    # Guard the sqrt's input too, or its gradient at 0 is inf and poisons grad through where.
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, s, 1.0)), 0.0)


def _rod_vectors(base_points: jax.Array, stylus_length: jax.Array, x: jax.Array) -> jax.Array:
    """``(..., 6, 3)`` rod vectors: ``p - q``, ``p - c_2``, ``p - c_3``, ``q - c_4..6``."""
    p, q = x[..., None, :3], x[..., None, 3:]
    return jnp.concatenate([p - q, p - base_points[:2], q - base_points[2:]], axis=-2)


def lengths(base_points: jax.Array, stylus_length: jax.Array, x: jax.Array) -> jax.Array:
    """``l(x) = (|p - q|, |p - c_2|, |p - c_3|, |q - c_4|, |q - c_5|, |q - c_6|)``, mm.

    ``x`` is ``(..., 6)``; the result ``(..., 6)``. ``stylus_length`` is unused (the first
    entry is measured, so that a pose off the constraint shows its stylus residual) but kept
    in the signature for mechanisms whose lengths depend on it.
    """
    del stylus_length
    return safe_norm(_rod_vectors(base_points, None, x))


def jacobian(base_points: jax.Array, stylus_length: jax.Array, x: jax.Array) -> jax.Array:
    """Closed-form ``J(x) = ∂l/∂x``, ``(..., 6, 6)``, dimensionless (MATH.md §1).

    Rows are unit vectors: row 1 ``[u, -u]`` with ``u = (p - q)/|p - q|``; rows 2, 3
    ``[a_i, 0]`` with ``a_i = (p - c_i)/|p - c_i|``; rows 4-6 ``[0, b_i]`` likewise for ``q``.
    """
    v = _rod_vectors(base_points, stylus_length, x)
    n = safe_norm(v, keepdims=True)
    u = v / jnp.where(n > 0, n, 1.0)  # a zero rod has a zero row rather than NaNs
    zero = jnp.zeros_like(u[..., :1, :])
    row1 = jnp.concatenate([u[..., :1, :], -u[..., :1, :]], axis=-1)
    rows_p = jnp.concatenate([u[..., 1:3, :], jnp.broadcast_to(zero, u[..., 1:3, :].shape)], axis=-1)
    rows_q = jnp.concatenate([jnp.broadcast_to(zero, u[..., 3:, :].shape), u[..., 3:, :]], axis=-1)
    return jnp.concatenate([row1, rows_p, rows_q], axis=-2)


def rod_lengths(geometry, x) -> jax.Array:
    """Inverse kinematics: rod lengths ``l(x)`` of poses ``x``.

    Args:
        geometry: a :class:`hapjax.Geometry` (or any mechanism with ``lengths``).
        x: ``(..., 6)`` poses ``(p, q)``, mm.

    Returns:
        ``(..., 6)`` mm: the stylus ``|p - q|`` then rods 2..6, in the dtype of ``x``.
    """
    x = as_poses("x", x)
    return geometry.astype(x.dtype).lengths(x)


def rod_jacobian(geometry, x) -> jax.Array:
    """Closed-form Jacobian ``J(x) = ∂l/∂x`` of :func:`rod_lengths`, ``(..., 6, 6)``."""
    x = as_poses("x", x)
    return geometry.astype(x.dtype).jacobian(x)
