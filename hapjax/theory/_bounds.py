"""The paper's convergence bounds (MATH.md §4): Lemma 1, Lemma 2 and the Theorem.

Every function is a plain, jit-able and differentiable function of a geometry, radii and a
nominal pose (default: the geometry's). ``nominal`` may be ``(6,)`` or ``(..., 6)``; radii
broadcast against its batch shape. Units: mm for ``r`` and ``d``, 1/mm for ``γ``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete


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


# --- design rules (MATH.md §5) -------------------------------------------------------------

#: Bisection steps of :func:`r_star`: the bracket ``[0, min l_i0)`` shrinks by 2^-80.
R_STAR_BISECTIONS = 80


def n_step_factor(rho_, iters) -> jax.Array:
    """The Theorem's factor over one sensor interval, ``ρ^N`` (``|e_N| <= ρ^N |e_0|``).

    Args:
        rho_: ``(...)`` per-iteration contraction factor, ``0 <= ρ < 1`` for a guarantee.
        iters: ``N >= 1`` iterations per interval.
    """
    if is_concrete(iters) and (np.any(np.asarray(iters) < 1) or not np.all(np.asarray(iters) % 1 == 0)):
        raise ValueError(f"iters must be a positive integer, got {iters!r}")
    rho_ = jnp.asarray(rho_)
    return rho_ ** jnp.asarray(iters, rho_.dtype)


def time_constant(rho_, T, iters) -> jax.Array:
    """The estimator's low-pass time constant ``τ = -T / (N ln ρ)`` (MATH.md §4), seconds.

    The error after ``t = jT`` (``j`` intervals of ``N`` iterations) is at most
    ``ρ^{jN} |e_0| = exp(-t/τ) |e_0|``. Needs ``0 <= ρ < 1`` (``ρ = 0`` gives ``τ = 0``):
    with ``ρ >= 1`` nothing contracts and there is no time constant (``ValueError``).

    Args:
        rho_: ``(...)`` per-iteration factor; T: sensor interval, s; iters: ``N >= 1``.
    """
    if is_concrete(rho_):
        r_np = np.asarray(rho_)
        if not np.all(np.isfinite(r_np)) or np.any(r_np < 0) or np.any(r_np >= 1):
            raise ValueError(f"a time constant needs 0 <= rho < 1 (a contraction), got {rho_!r}")
    if is_concrete(T) and not (np.all(np.isfinite(np.asarray(T))) and np.all(np.asarray(T) > 0)):
        raise ValueError(f"T must be a positive time in seconds, got {T!r}")
    rho_ = jnp.asarray(rho_)
    logn = jnp.log(rho_) * jnp.asarray(iters, rho_.dtype)
    # ρ = 0 contracts in one step: τ = 0 (guard the division so its gradient stays finite).
    return jnp.where(rho_ > 0, -jnp.asarray(T, rho_.dtype) / jnp.where(rho_ > 0, logn, -1.0), 0.0)


def initial_error(v, T) -> jax.Array:
    """The design rule's initial error per interval ``d = 2 v T`` (MATH.md §5), mm.

    ``v``: greatest rod (end-point) speed, mm/s; ``T``: sensor interval, s. The paper's
    ``v = 2000 mm/s``, ``T = 0.25e-3 s`` give ``d = 1 mm``.
    """
    for name, val in (("v", v), ("T", T)):
        if is_concrete(val) and not (np.all(np.isfinite(np.asarray(val))) and np.all(np.asarray(val) > 0)):
            raise ValueError(f"{name} must be positive and finite, got {val!r}")
    v = jnp.asarray(v)
    return 2.0 * v * jnp.asarray(T, v.dtype)


def refresh_intervals(r_star_, v, T) -> jax.Array:
    """``K = floor(r* / (v T))``: sensor intervals between Jacobian refreshes (MATH.md §5).

    An end point moves at most ``v T`` per interval, so after ``K`` intervals it is still
    within ``r*`` of where the Jacobian was taken. Returns ``int32`` (not differentiable).
    """
    initial_error(v, T)  # the same checks on v and T
    r_star_ = jnp.asarray(r_star_)
    step = jnp.asarray(v, r_star_.dtype) * jnp.asarray(T, r_star_.dtype)
    return jnp.floor(r_star_ / step).astype(jnp.int32)


def _rate_gap(geometry, nominal, rho_target, d, alpha, r):
    """``ρ(α; r, d) - ρ*``: increasing in ``r``, its root is ``r*``."""
    return rho(geometry, r, d, alpha, nominal) - rho_target


def _bisect(geometry, nominal, rho_target, d, alpha):
    lmin = jnp.min(nominal_rod_lengths(geometry, nominal), axis=-1)
    shape = jnp.broadcast_shapes(jnp.shape(lmin), jnp.shape(rho_target), jnp.shape(d))
    lo = jnp.zeros(shape, lmin.dtype)
    hi = jnp.broadcast_to(lmin, shape)  # ε -> ∞ as r -> min l_i0: the root lies below

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        below = _rate_gap(geometry, nominal, rho_target, d, alpha, mid) <= 0
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, _ = jax.lax.fori_loop(0, R_STAR_BISECTIONS, body, (lo, hi))
    return lo


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _r_star_root(geometry, nominal, rho_target, d, alpha):
    return _bisect(geometry, nominal, rho_target, d, alpha)


def _r_star_jvp(alpha, primals, tangents):
    # Implicit function theorem on f(r, θ) = ρ(r; θ) - ρ* = 0:  dr = -(∂f/∂θ · dθ) / (∂f/∂r).
    geometry, nominal, rho_target, d = primals
    r = _bisect(geometry, nominal, rho_target, d, alpha)
    _, df_theta = jax.jvp(lambda g, n, t, dd: _rate_gap(g, n, t, dd, alpha, r), primals, tangents)
    _, df_r = jax.jvp(lambda rr: _rate_gap(geometry, nominal, rho_target, d, alpha, rr), (r,), (jnp.ones_like(r),))
    return r, -df_theta / df_r


_r_star_root.defjvp(_r_star_jvp)
_r_star = jax.jit(_r_star_root, static_argnums=4)


def r_star(geometry, rho_target, d, alpha=1.0, nominal=None) -> jax.Array:
    """``r*(ρ*, d)``: the largest radius whose guaranteed rate is ``ρ(α; r, d) <= ρ*`` (MATH.md §5),

        r* = max { r : |1 - α| + α (γ(r) r + ε(r, d)) <= ρ* },   mm.

    ``ρ`` is continuous and strictly increasing in ``r`` on ``[0, min l_i0)`` (and tends to
    infinity there), so the root is unique and found by bisection to machine precision in
    jnp (jit-able, vmap-able). Its gradient with respect to the geometry, nominal, ``ρ*``
    and ``d`` comes from the implicit function theorem (``dr = -f_θ dθ / f_r``), not from
    differentiating the bisection.

    Args:
        geometry: a :class:`~hapjax.Geometry`.
        rho_target: ``ρ*``, the desired per-iteration contraction, ``0 < ρ* < 1``.
        d: initial error bound, mm (``2 v T`` by the design rule).
        alpha: step size ``α > 0`` (a Python float, not differentiated).
        nominal: ``(6,)`` nominal pose; default the geometry's.

    Raises:
        ValueError: (when concrete) ``ρ*`` outside ``(0, 1)``, ``d < 0``, or ``ρ*`` unattainable,
            i.e. ``ρ(α; 0, d) = |1 - α| + α ε(0, d) > ρ*`` even at ``r = 0``.
    """
    nominal_ = _nominal(geometry, nominal)
    if is_concrete(rho_target):
        t = np.asarray(rho_target)
        if not np.all(np.isfinite(t)) or np.any(t <= 0) or np.any(t >= 1):
            raise ValueError(f"rho_target must lie in (0, 1), got {rho_target!r}")
    if is_concrete(rho_target, d, alpha, geometry, nominal_):
        floor = np.asarray(rho(geometry, 0.0, d, alpha, nominal_))
        if np.any(floor > np.asarray(rho_target)):
            raise ValueError(
                f"rho_target = {rho_target!r} is unattainable: even at r = 0 the guaranteed rate is "
                f"{np.max(floor):.6g} (linearisation error ε(0, d) at d = {d!r} mm, alpha = {alpha!r})"
            )
    dtype = geometry.stylus_length.dtype
    return _r_star(geometry, nominal_, jnp.asarray(rho_target, dtype), jnp.asarray(d, dtype), float(alpha))
