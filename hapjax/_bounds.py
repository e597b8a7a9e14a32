"""The paper's convergence bounds (MATH.md §4): Lemma 1, Lemma 2 and the Theorem.

Every function is a plain, jit-able and differentiable function of a geometry, radii and a
nominal pose (default: the geometry's). ``nominal`` may be ``(6,)`` or ``(..., 6)``; radii
broadcast against its batch shape. Units: mm for ``r`` and ``d``, 1/mm for ``γ``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import is_concrete


def _nominal(geometry, nominal):
    return geometry.nominal if nominal is None else jnp.asarray(nominal)


def sigma_jinv(geometry, nominal=None) -> jax.Array:
    """``σ(J_0^{-1}) = 1 / σ_min(J(x_0))``, the largest singular value of the inverse
    nominal Jacobian, ``(...)`` for ``(..., 6)`` nominals."""
    s = jnp.linalg.svd(geometry.jacobian(_nominal(geometry, nominal)), compute_uv=False)
    return 1.0 / s[..., -1]


def nominal_rod_lengths(geometry, nominal=None) -> jax.Array:
    """``(..., 5)`` nominal lengths ``l_i0`` of rods 2..6, mm."""
    return geometry.lengths(_nominal(geometry, nominal))[..., 1:]


def _check_radius(geometry, r, nominal, name="r"):
    """``ValueError`` unless ``0 <= r < min_i l_i0`` (the Lemmas' assumption), when concrete."""
    if not is_concrete(r, geometry, nominal):
        return
    r_np = np.asarray(r)
    if not np.all(np.isfinite(r_np)) or np.any(r_np < 0):
        raise ValueError(f"{name} must be finite and non-negative (mm), got {r!r}")
    lmin = float(np.min(np.asarray(nominal_rod_lengths(geometry, nominal))))
    if np.any(r_np >= lmin):
        raise ValueError(f"the bounds assume {name} < min nominal rod length = {lmin:.6g} mm, got max {np.max(r_np):.6g}")


def gamma(geometry, r, nominal=None) -> jax.Array:
    """Lemma 1's constant, 1/mm:

        γ(r) = σ(J_0^{-1}) sqrt( Σ_{i=2..6} 4/(2 l_i0 - r)^2 + 8/L^2 ).

    Assumes ``0 <= r < min_i l_i0``. Proof idea: ``σ(E) <= σ(J_0^{-1}) ‖J_0 - J(x)‖_F``;
    rods' rows are differences of unit vectors whose arguments differ by at most ``r``
    (Dunkl-Williams: ``<= 2r/(2 l_i0 - r)``); the stylus row's is at most ``2√2 r/L``.
    """
    _check_radius(geometry, r, _nominal(geometry, nominal))
    l0 = nominal_rod_lengths(geometry, nominal)
    r = jnp.asarray(r, l0.dtype)
    s = jnp.sum(4.0 / (2.0 * l0 - r[..., None]) ** 2, axis=-1) + 8.0 / geometry.stylus_length**2
    return sigma_jinv(geometry, nominal) * jnp.sqrt(s)


def delta(geometry, r, nominal=None) -> jax.Array:
    """Lemma 1: ``σ(E(x)) <= δ(r) = γ(r) r`` for poses with both end points within ``r``
    of the nominal's and ``|p - q| = L`` (dimensionless)."""
    return gamma(geometry, r, nominal) * jnp.asarray(r, geometry.stylus_length.dtype)


def epsilon(geometry, r, d, nominal=None) -> jax.Array:
    """Lemma 2, the linearisation error: ``|J_0^{-1} R(x, e)| <= ε |e|`` for ``|e| <= d``,

        ε(r, d) = σ(J_0^{-1}) d sqrt( max(A, B) + 1/L^2 ),
        A = Σ_{i=2,3} 1/(4 m_i^2),  B = Σ_{i=4..6} 1/(4 m_i^2),  m_i = l_i0 - r.

    Assumes ``0 <= r < min_i l_i0`` and ``d >= 0``. Proof idea: a distance's second-order
    remainder is at most ``|h|^2/(2ℓ)``; rods 2, 3 see ``e_p``, rods 4-6 ``e_q``, the stylus
    ``e_p - e_q``, and ``|e_p|^4 + |e_q|^4 <= |e|^4``.
    """
    nominal_ = _nominal(geometry, nominal)
    _check_radius(geometry, r, nominal_)
    if is_concrete(d) and (not np.all(np.isfinite(np.asarray(d))) or np.any(np.asarray(d) < 0)):
        raise ValueError(f"d must be finite and non-negative (mm), got {d!r}")
    l0 = nominal_rod_lengths(geometry, nominal)
    r = jnp.asarray(r, l0.dtype)
    m = l0 - r[..., None]
    quarter = 1.0 / (4.0 * m**2)
    worst = jnp.maximum(jnp.sum(quarter[..., :2], axis=-1), jnp.sum(quarter[..., 2:], axis=-1))
    return sigma_jinv(geometry, nominal) * jnp.asarray(d, l0.dtype) * jnp.sqrt(worst + 1.0 / geometry.stylus_length**2)


def rho(geometry, r, d, alpha=1.0, nominal=None) -> jax.Array:
    """The Theorem's guaranteed contraction factor per iteration,

        ρ(α) = |1 - α| + α (δ(r) + ε(r, d)),   α > 0.

    If ``ρ < 1`` and ``|e_0| <= d``, every iterate stays within ``d`` and
    ``|e_N| <= ρ^N |e_0|``. Smallest at ``α = 1`` (``ρ = δ + ε``).
    """
    if is_concrete(alpha) and not (np.all(np.asarray(alpha) > 0) and np.all(np.isfinite(np.asarray(alpha)))):
        raise ValueError(f"the Theorem needs alpha > 0, got {alpha!r}")
    alpha = jnp.asarray(alpha, geometry.stylus_length.dtype)
    return jnp.abs(1.0 - alpha) + alpha * (delta(geometry, r, nominal) + epsilon(geometry, r, d, nominal))


def jacobian_error(geometry, x, nominal=None) -> jax.Array:
    """``E(x) = I - J_0^{-1} J(x)``, ``(..., 6, 6)``."""
    nominal = _nominal(geometry, nominal)
    jinv = jnp.linalg.inv(geometry.jacobian(nominal))
    return jnp.eye(6, dtype=jinv.dtype) - jinv @ geometry.jacobian(jnp.asarray(x))


def sigma_e(geometry, x, nominal=None) -> jax.Array:
    """``σ(E(x))``, the local linear contraction of the estimator at ``α = 1``, ``(...)``."""
    return jnp.linalg.svd(jacobian_error(geometry, x, nominal), compute_uv=False)[..., 0]


def worst_linear_direction(geometry, x, d=1.0, nominal=None) -> jax.Array:
    """The top right singular vector of ``E(x)`` scaled to length ``d`` (MATH.md §7),
    ``(..., 6)`` mm: the initial error the linearised iteration shrinks least."""
    _, _, vt = jnp.linalg.svd(jacobian_error(geometry, x, nominal))
    return d * vt[..., 0, :]
