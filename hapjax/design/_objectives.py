"""Differentiable design objectives over a set of workspace samples (docs/design.md#objectives).

Every objective is a function of ``(mechanism, nominals (M, n), x (s, n))`` plus static
settings, for any mechanism of the protocol (:class:`hapjax.Mechanism`), jit-able and
differentiable in the mechanism's leaves and in the nominals. A pose uses the nominal nearest
it in the Theorem's metric, :meth:`hapjax.Mechanism.distance` (for the stylus
``max(|p - p0_j|, |q - q0_j|)``, :func:`hapjax.nearest_nominal`); that assignment is piecewise
constant, so it carries no gradient (the optimisers re-assign at every step). ``σ(E)`` is
taken in the mechanism's error norm ``|W e|`` (``Mechanism.error_weights``; ``W = I`` when it
declares none): ``σ(W E W^{-1})``, as :func:`hapjax.bounds.sigma_e` takes it.

The worst case over the samples is smoothed by :class:`Smooth`: a log-mean-exp with
temperature ``T`` (``T log mean_i exp(v_i / T)``, between the mean and the max, tending to the
max as ``T -> 0``) or a CVaR at level ``β`` (the mean of the largest ``(1 - β) n`` values).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .._errors import InputError
from ..theory import _bounds
from ..estimator import _native
from ..estimator._contraction import roundoff_floor
from ..mechanisms._base import Mechanism, safe_norm
from ..mechanisms._stylus import Geometry
from ..mechanisms._workspace import nearest_nominal


# ----------------------------------------------------------------------------- the mechanism


def is_stylus(mechanism) -> bool:
    """Whether ``mechanism`` is the stylus (its own code paths keep its results bit for bit)."""
    return isinstance(mechanism, Geometry)


def nearest(mechanism, x, nominals) -> tuple[jax.Array, jax.Array]:
    """``(index (...) int32, r (...) mm)``: the nominal nearest each pose ``x (..., n)`` among
    ``nominals (M, n)`` in the mechanism's metric (:meth:`hapjax.Mechanism.distance`), and that
    distance; ties go to the lowest index. The stylus uses :func:`hapjax.nearest_nominal`."""
    if is_stylus(mechanism):
        return nearest_nominal(x, nominals)
    r = mechanism.distance(jnp.asarray(x)[..., None, :], jnp.asarray(nominals))
    idx = jnp.argmin(r, axis=-1).astype(jnp.int32)
    return idx, jnp.take_along_axis(r, idx[..., None], axis=-1)[..., 0]


def metric(mechanism, x, y) -> jax.Array:
    """The Theorem's metric between broadcasting poses ``x`` and ``y`` (mm), with a finite
    gradient where they coincide: the largest attachment-point displacement, each through
    :func:`safe_norm` (a mechanism that overrides ``distance`` is used as it is)."""
    if is_stylus(mechanism):
        d = x - y
        return jnp.maximum(safe_norm(d[..., :3]), safe_norm(d[..., 3:]))
    if type(mechanism).distance is Mechanism.distance:
        return jnp.max(safe_norm(mechanism.attachment_points(x) - mechanism.attachment_points(y)), axis=-1)
    return mechanism.distance(x, y)


def weights(mechanism, dtype):
    """The error norm's weights ``w (n,)`` (``Mechanism.error_weights``) in ``dtype``, or ``None``."""
    w = getattr(mechanism, "error_weights", None)
    return None if w is None else jnp.asarray(w, dtype)


def weigh(mechanism, e: jax.Array) -> jax.Array:
    """``W e W^{-1}`` of ``(..., n, n)`` matrices (``e`` itself without error weights)."""
    w = weights(mechanism, e.dtype)
    return e if w is None else e * (w[:, None] / w[None, :])


def error_matrix_rows(mechanism, table: jax.Array, idx: jax.Array, jx: jax.Array) -> jax.Array:
    """``W (I - table[idx] J(x)) W^{-1}`` ``(s, n, n)`` from a table of inverse nominal
    Jacobians ``(T, n, n)``, each pose's row ``idx (s,)`` and ``jx = J(x) (s, n, n)``: values
    only, for the figures and screens that take no derivative. The native kernel forms it
    where its bits are XLA's batched dot's (:func:`hapjax.estimator._native.error_matrix`),
    without the dot's cost; elsewhere the dot."""
    name = _native.error_matrix_target(jx.dtype, jx.shape[-1])
    if name is None:
        e = jnp.eye(jx.shape[-1], dtype=jx.dtype) - table[idx] @ jx
    else:
        e = _native.error_matrix(name, table, idx, jx)
    return weigh(mechanism, e)


def error_sigma(mechanism, jinv: jax.Array, jx: jax.Array) -> jax.Array:
    """``σ(W (I - J0^-1 J(x)) W^{-1})`` from rows of ``J0^-1`` and ``J(x)`` (``(..., n, n)``,
    broadcast against each other): the largest singular value of the error matrix in the
    error norm (:func:`top_singular_value`, differentiable)."""
    return top_singular_value(weigh(mechanism, jnp.eye(jx.shape[-1], dtype=jx.dtype) - jinv @ jx))


def error_norm(mechanism, e: jax.Array, keepdims: bool = False) -> jax.Array:
    """``|W e|`` of chart vectors ``e (..., n)``, with a finite gradient at 0."""
    w = weights(mechanism, e.dtype)
    return safe_norm(e if w is None else w * e, keepdims=keepdims)


@dataclasses.dataclass(frozen=True)
class Smooth:
    """How a worst case over samples is smoothed (hashable, a static argument of jit).

    Attributes:
        kind: ``"lse"`` (log-mean-exp) or ``"cvar"``.
        parameter: the temperature ``T`` (units of the value) for ``"lse"``, the level ``β``
            in ``[0, 1)`` for ``"cvar"``.
    """

    kind: str = "lse"
    parameter: float = 0.01

    def __post_init__(self):
        if self.kind not in ("lse", "cvar"):
            raise InputError(f"Smooth.kind must be 'lse' or 'cvar', got {self.kind!r}")
        p = float(self.parameter)
        if self.kind == "lse" and not p > 0:
            raise InputError(f"the log-sum-exp temperature must be positive, got {p}")
        if self.kind == "cvar" and not 0 <= p < 1:
            raise InputError(f"the CVaR level must lie in [0, 1), got {p}")
        object.__setattr__(self, "parameter", p)


def smooth_max(v: jax.Array, smooth: Smooth, temperature=None) -> jax.Array:
    """Smooth worst case of ``v (n,)``; see :class:`Smooth`. Never above ``max v``.

    ``temperature`` (may be traced, for annealing without recompiling) overrides the
    log-sum-exp temperature; it is ignored by the CVaR.
    """
    if smooth.kind == "lse":
        t = smooth.parameter if temperature is None else temperature
        return t * (jax.nn.logsumexp(v / t) - jnp.log(jnp.asarray(v.shape[0], v.dtype)))
    k = max(1, int(round((1.0 - smooth.parameter) * v.shape[0])))
    return jnp.mean(jax.lax.top_k(v, k)[0])


def smooth_min(v: jax.Array, smooth: Smooth) -> jax.Array:
    """``-smooth_max(-v)``: a smooth best case, never below ``min v``."""
    return -smooth_max(-v, smooth)


def assigned_nominals(x: jax.Array, nominals: jax.Array, mechanism=None) -> jax.Array:
    """``(s, n)``: for each pose its nearest nominal (Theorem metric of ``mechanism``; the
    stylus's without one); gradient flows to the chosen nominal, not through the (piecewise
    constant) choice."""
    x, nominals = jax.lax.stop_gradient(x), jax.lax.stop_gradient(nominals)
    idx, _ = nearest_nominal(x, nominals) if mechanism is None else nearest(mechanism, x, nominals)
    return nominals[idx]


def top_singular_value(a: jax.Array) -> jax.Array:
    """``σ(a)`` of ``(..., k, k)`` matrices with a finite gradient everywhere.

    ``σ = |a v|`` with ``v`` the top right singular vector held constant: the value is exact
    and, by the envelope theorem, so is the gradient ``u^T da v`` wherever ``σ`` is simple (at
    a repeated or zero ``σ`` it is a subgradient, never NaN, unlike ``svd``'s own rule).
    ``v`` is the top eigenvector of ``a^T a`` (half the cost of an SVD; squaring the matrix
    costs no accuracy at the top of the spectrum).
    """
    return safe_norm(jnp.einsum("...ij,...j->...i", a, held_top_vector(a)))


def held_top_vector(a: jax.Array) -> jax.Array:
    """:func:`top_right_singular_vector` of ``a`` held constant, from the native kernel's
    vectorised Jacobi sweeps where it runs (:func:`hapjax.estimator._native.top_vector`: a
    batched ``eigh`` on the CPU costs one LAPACK call per matrix), else from ``eigh``. The
    sign is fixed (the entry of largest magnitude is positive), so both paths give the same
    vector to round-off."""
    a = jax.lax.stop_gradient(a)
    name = _native.top_vector_target(a.dtype, a.shape[-1]) if a.ndim > 2 else None
    v = top_right_singular_vector(a) if name is None else _native.top_vector(name, a)
    lead = jnp.take_along_axis(v, jnp.argmax(jnp.abs(v), axis=-1)[..., None], axis=-1)
    return jnp.where(lead < 0, -v, v)


def top_right_singular_vector(a: jax.Array) -> jax.Array:
    """``(..., k)`` unit top right singular vector of ``(..., k, k)`` matrices (sign arbitrary)."""
    return jnp.linalg.eigh(jnp.swapaxes(a, -1, -2) @ a)[1][..., :, -1]


def bottom_singular_value(a: jax.Array) -> jax.Array:
    """Smallest singular value of ``(..., k, k)`` matrices, finite gradient (see above)."""
    _, _, vt = jnp.linalg.svd(jax.lax.stop_gradient(a))
    return safe_norm(jnp.einsum("...ij,...j->...i", a, vt[..., -1, :]))


def jacobian_error_assigned(geometry, nominals: jax.Array, x: jax.Array) -> jax.Array:
    """``E(x) = I - J(x0_j)^{-1} J(x)`` with ``x0_j`` the nearest nominal, ``(s, n, n)``."""
    jinv = jnp.linalg.inv(geometry.jacobian(nominals))  # (M, n, n), one inverse per nominal
    idx, _ = nearest(geometry, jax.lax.stop_gradient(x), jax.lax.stop_gradient(nominals))
    return jnp.eye(x.shape[-1], dtype=x.dtype) - jinv[idx] @ geometry.jacobian(x)


@jax.jit  # one program per shape, not one per primitive
def error_matrix_assigned(geometry, nominals: jax.Array, x: jax.Array) -> jax.Array:
    """``W E(x) W^{-1}`` (:func:`jacobian_error_assigned` in the error norm), ``(s, n, n)``."""
    return weigh(geometry, jacobian_error_assigned(geometry, nominals, x))


def sigma_e_assigned(geometry, nominals: jax.Array, x: jax.Array) -> jax.Array:
    """``σ(E(x))`` of each pose with its nearest nominal, in the error norm, ``(s,)``,
    differentiable."""
    return top_singular_value(error_matrix_assigned(geometry, nominals, x))


def sigma_objective(geometry, nominals, x, smooth: Smooth = Smooth()) -> jax.Array:
    """(a) Smooth worst case over ``x`` of ``σ(E(x))``, each pose with its nominal."""
    return smooth_max(sigma_e_assigned(geometry, nominals, x), smooth)


def unrolled_contraction(geometry, nominals, x, e0, iters: int = 4) -> jax.Array:
    """``(s,)`` measured contraction ``ρ̂ = max_k |e_{k+1}| / |e_k|``
    (docs/theory.md#measured-contraction), with the estimator
    ``x̂_{k+1} = x̂_k + J0^{-1} (q(x) - q(x̂_k))`` (α = 1) unrolled ``iters`` times so that it
    differentiates; ``e0 (s, k, n)`` are ``k`` initial errors per pose (chart units, held
    fixed) and the worst over them is returned. Errors are measured in the error norm
    (:func:`error_norm`). Steps with ``|e_k|`` under the round-off floor ``1e3 eps max|x|`` are
    not counted (ratio 0), as in :mod:`hapjax.estimator._contraction`.
    """
    jinv = jnp.linalg.inv(geometry.jacobian(nominals))
    idx, _ = nearest(geometry, jax.lax.stop_gradient(x), jax.lax.stop_gradient(nominals))
    jinv = jinv[idx][:, None]  # (s, 1, n, n)
    lm = geometry.lengths(x)[:, None]  # (s, 1, n)
    floor = roundoff_floor(x.T)[:, None]
    xh = x[:, None] + e0
    e_prev = error_norm(geometry, e0)
    worst = jnp.zeros_like(e_prev)
    for _ in range(iters):
        xh = xh + jnp.einsum("...ij,...j->...i", jinv, lm - geometry.lengths(xh))
        e_next = error_norm(geometry, xh - x[:, None])
        use = e_prev > floor
        # Guard the divisor too, so the unused branch's gradient is not inf * 0 = NaN.
        worst = jnp.maximum(worst, jnp.where(use, e_next / jnp.where(use, e_prev, 1.0), 0.0))
        e_prev = e_next
    return jnp.max(worst, axis=-1)


def rho_objective(geometry, nominals, x, e0, smooth: Smooth = Smooth(), iters: int = 4) -> jax.Array:
    """(b) Smooth worst case over ``x`` of the unrolled measured ``ρ̂`` (see
    :func:`unrolled_contraction`; ``e0 (s, k, n)`` fixed initial errors of size ``d``)."""
    return smooth_max(unrolled_contraction(geometry, nominals, x, e0, iters), smooth)


def r_star(geometry, rho_target, d, nominal=None) -> jax.Array:
    """Guaranteed radius ``r*(ρ*, d)``: the largest ``r`` with ``γ(r) r + ε(r, d) <= ρ*``
    (docs/theory.md#r-star), mm, ``(...)`` for ``(..., 6)`` nominals; 0 where even ``ε(0, d) > ρ*``.

    The root and its implicit-function gradient are those of :func:`hapjax.bounds.r_star`
    (at ``α = 1``); unlike it, an unattainable target gives 0 instead of an error, so that an
    optimiser can pass through such a geometry. Needs the stylus's Lemma constants
    (``ValueError`` for another mechanism, whose ``r*`` is the host-side
    :func:`hapjax.bounds.r_star_lipschitz`, without a gradient).
    """
    _bounds.require_lemma_constants(geometry)
    nominal = geometry.nominal if nominal is None else nominal
    dtype = geometry.stylus_length.dtype
    rho_target, d = jnp.asarray(rho_target, dtype), jnp.asarray(d, dtype)
    r = _bounds._r_star(geometry, nominal, rho_target, d, 1.0)
    unattainable = jax.lax.stop_gradient(_bounds.rho(geometry, 0.0, d, 1.0, nominal)) > rho_target
    return jnp.where(unattainable, jnp.zeros_like(r), r)


def rstar_objective(geometry, nominals, rho_target=0.5, d=1.0, smooth: Smooth = Smooth("lse", 0.1)) -> jax.Array:
    """(c) ``-smooth min_j r*_j`` over the nominals (mm; lower is better, like the others)."""
    return -smooth_min(r_star(geometry, rho_target, d, nominals), smooth)


def sigma_min_jacobian(geometry, x) -> jax.Array:
    """``(n,)`` smallest singular value of ``J(x)``; 0 at a singular pose."""
    return bottom_singular_value(geometry.jacobian(x))


def conditioning_objective(geometry, nominals, x, smooth: Smooth = Smooth("lse", 0.002)) -> jax.Array:
    """(d) ``-smooth min`` over ``x`` of ``σ_min(J(x))`` (nominals unused; lower is better)."""
    del nominals
    return -smooth_min(sigma_min_jacobian(geometry, x), smooth)
