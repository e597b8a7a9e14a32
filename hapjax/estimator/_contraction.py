"""Measured contraction of the fixed-Jacobian estimator (docs/theory.md#measured-contraction).

For a true pose ``x`` and an initial estimate ``x̂_0 = x + e_0``, run ``N`` iterations and
track ``|e_k| = |x̂_k - x|``. A per-step ratio ``ρ_k = |e_{k+1}| / |e_k|`` is *counted* only
while ``|e_k|`` is above the round-off floor ``1e3 · eps · max|x|`` (about 1e-10 mm in
float64, 5e-2 mm in float32): below it the ratio measures round-off, not the estimator.
The metrics are computed inside the iteration loop (nothing per-step is stored), in the
structure-of-arrays layout of :mod:`hapjax.estimator._kernel`, elementwise per sample.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import _soa
from .._errors import InputError
from ..estimator import _kernel, _native

#: The round-off floor is ``FLOOR_FACTOR * eps * max|x|``.
FLOOR_FACTOR = 1e3
#: Default error (mm) for ``iters_to_tol``.
TOL = 1e-6
#: :func:`measure_contraction` pads its batch to a multiple of ``PAD_TO`` samples, and to at
#: least ``MIN_PADDED`` (below 512, XLA's code for the inverse kinematics rounds otherwise).
PAD_TO, MIN_PADDED = 256, 1024
#: Most iterations a measurement runs (the native loop's limit).
MAX_ITERS = 1 << 24


def roundoff_floor(x_true_soa: jax.Array) -> jax.Array:
    """``(n,)``: ``1e3 · eps · max_i |x_i|`` for SoA poses ``(m, n)``. NaN coordinates are
    skipped (``-inf`` where all are NaN), whatever the batch size and the backend; such a
    sample reads ``NONFINITE_INPUT`` whatever its floor."""
    eps = jnp.finfo(x_true_soa.dtype).eps
    a = jnp.abs(x_true_soa)
    # A select per row: XLA:CPU's reduction over the leading axis took ~30 ns per sample.
    biggest = jnp.full(a.shape[1:], -jnp.inf, a.dtype)
    for i in range(a.shape[0]):
        biggest = jnp.where(a[i] > biggest, a[i], biggest)
    return FLOOR_FACTOR * eps * biggest


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Contraction:
    """Per-sample contraction metrics, each ``(n,)`` for ``n`` samples (the batch shape
    ``(...)`` from :func:`measure_contraction`).

    Attributes:
        rho_max: ``ρ̂ = max_k ρ_k`` over counted steps (the quantity the Theorem bounds);
            0 where no step was counted (check ``counted``).
        rho_geo: geometric mean ``(Π_k ρ_k)^{1/counted}`` over counted steps; 0 likewise.
        counted: number of counted steps.
        e0: ``|e_0|``, mm.
        e_final: ``|e_N|``, mm.
        iters_to_tol: first ``k`` with ``|e_k| <= tol`` (``N + 1`` if never reached).
        diverged: the error grew over the iterations (``|e_N| > |e_0|``) or became non-finite.
    """

    rho_max: jax.Array
    rho_geo: jax.Array
    counted: jax.Array
    e0: jax.Array
    e_final: jax.Array
    iters_to_tol: jax.Array
    diverged: jax.Array


def _norm_soa(a: jax.Array, weights=None) -> jax.Array:
    """``|w ⊙ a|`` of SoA rows ``(n, B)``; ``weights`` ``None``: the Euclidean norm."""
    if weights is None:
        return jnp.sqrt(sum(a[i] * a[i] for i in range(a.shape[0])))
    w = jnp.asarray(weights, a.dtype)
    return jnp.sqrt(sum((w[i] * a[i]) ** 2 for i in range(a.shape[0])))


def contract(lengths_soa: Callable, xt, xi, jinv, alpha, iters: int, tol,
             weights=None) -> tuple[Contraction, jax.Array]:
    """Run the estimator on exact lengths of ``xt`` and measure its contraction, for one block
    ``(m, n)`` of SoA poses (``docs/theory.md#measured-contraction``): the one loop behind
    :func:`contraction_soa`, :func:`measure_contraction` and the maps.

    Each counted step (``e_{k-1}`` above the round-off floor, ``e_k`` finite) gives a ratio
    ``e_k / e_{k-1}``; ``ρ̂`` is their maximum and the geometric mean accumulates their
    product (rescaled by ``2^500``, float32 ``2^60``, when it gets small, the rescalings
    counted in an integer) with one logarithm at the end, which costs far less than a
    logarithm per step.

    Args:
        lengths_soa: the mechanism's SoA inverse kinematics.
        xt, xi: ``(m, n)`` true poses and initial estimates.
        jinv: ``(m, m)`` or ``(m, m, n)`` inverse nominal Jacobian(s).
        alpha: step size; iters: ``N`` (static); tol: error for ``iters_to_tol``.
        weights: the error norm's per-coordinate weights (``Mechanism.error_weights``).

    Returns:
        ``(contraction, residual)``: ``residual (n,)`` is ``max_i |q_i - q_i(x̂_N)|``, the
        actuator residual of the final estimate (actuator units), computed after the loop.
    """
    dtype = xt.dtype
    lm = jnp.stack(lengths_soa(xt))
    floor = roundoff_floor(xt)
    e0 = _norm_soa(xi - xt, weights)
    n = xt.shape[-1]
    big = 2.0 ** (500 if dtype == jnp.float64 else 60)

    def body(k, carry):
        x, e_prev, rmax, prod, rescales, count, first = carry
        x_next, _ = _kernel.soa_step(lengths_soa, lm, x, jinv, alpha)
        e_next = _norm_soa(x_next - xt, weights)
        use = (e_prev > floor) & jnp.isfinite(e_next)
        # Guard the division on uncounted steps so it never makes NaNs.
        ratio = jnp.where(use, e_next / jnp.where(use, e_prev, 1.0), 0.0)
        rmax = jnp.maximum(rmax, ratio)
        prod = prod * jnp.where(use & (ratio > 0), ratio, 1.0)
        small = prod < 1.0 / big
        prod = jnp.where(small, prod * big, prod)
        first = jnp.where((first > iters) & (e_next <= tol), k + 1, first)
        return x_next, e_next, rmax, prod, rescales + small.astype(jnp.int32), count + use.astype(jnp.int32), first

    zeros = jnp.zeros(n, dtype)
    first0 = jnp.where(e0 <= tol, 0, iters + 1).astype(jnp.int32)
    init = (xi, e0, zeros, jnp.ones(n, dtype), jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int32), first0)
    out = jax.lax.fori_loop(0, iters, body, init)
    # ``lm`` reaches the residual through a barrier: a plain second use of it changes how XLA
    # fuses (and rounds) the loop. One inverse kinematics more per sample, about 10 % of a map.
    (x_n, e_n, rmax, prod, rescales, count, first), lm_ = jax.lax.optimization_barrier((out, lm))
    res = _kernel.soa_residual(lengths_soa, lm_, x_n)
    return _assemble(rmax, prod, rescales, count, first, e0, e_n), res


def _assemble(rmax, prod, rescales, count, first, e0, e_n) -> Contraction:
    """The :class:`Contraction` of the loop's running quantities (one logarithm per sample)."""
    dtype = e0.dtype
    big = 2.0 ** (500 if dtype == jnp.float64 else 60)
    log_prod = jnp.log(prod) - rescales.astype(dtype) * jnp.asarray(np.log(big), dtype)
    geo = jnp.where(count > 0, jnp.exp(log_prod / jnp.maximum(count, 1).astype(dtype)), 0.0)
    diverged = ~jnp.isfinite(e_n) | (e_n > e0)
    return Contraction(rmax, geo, count, e0, e_n, first, diverged)


def contract_native(name: str, geometry, xt, xi, table, idx, alpha, iters: int, tol, weights=None, *,
                    parallel: bool = True) -> tuple[Contraction, jax.Array]:
    """:func:`contract` in the native library (target ``name`` of
    :func:`hapjax.estimator._native.contract_target`): the same loop in the same operations,
    equal to round-off but not bit for bit (the two loops contract multiply-adds
    differently, and the delta's native ``atan2`` is glibc's). ``table (T, m, m)`` and ``idx (n,)`` give each sample's
    inverse nominal Jacobian ``table[idx]``; ``parallel``: the library's threads (off
    where the caller runs one call per core). Differentiable: derivatives (``jax.jvp``,
    ``jax.grad``) are those of :func:`contract` on the same inputs."""
    return _contract_native(name, int(iters), bool(parallel), geometry, xt, xi, table, idx, alpha, tol, weights)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _contract_native(name, iters, parallel, geometry, xt, xi, table, idx, alpha, tol, weights):
    lm = jnp.stack(geometry.lengths_soa(xt))
    e0, e_n, rmax, prod, rescales, count, first, res = _native.contract(
        name, geometry, lm, xt, xi, table, idx, alpha, tol, weights, roundoff_floor(xt), iters, parallel=parallel)
    return _assemble(rmax, prod, rescales, count, first, e0, e_n), res


@_contract_native.defjvp
def _contract_native_jvp(name, iters, parallel, primals, tangents):
    """Values from the native loop, tangents from the JAX loop's (the same estimator), so
    that derivatives through the native path equal those of the JAX path."""

    def jax_path(geometry, xt, xi, table, idx, alpha, tol, weights):
        jinv = table[0] if table.shape[0] == 1 else jnp.moveaxis(table[idx], 0, -1)
        return contract(geometry.lengths_soa, xt, xi, jinv, alpha, iters, tol, weights)

    _, tangents_out = jax.jvp(jax_path, primals, tangents)
    return _contract_native(name, iters, parallel, *primals), tangents_out


def contraction_soa(
    lengths_soa: Callable, x_true, x_init, jinv, alpha, iters: int, *, tol=TOL, block: int = _kernel.BLOCK,
    weights=None, native=None,
) -> Contraction:
    """:func:`contract` over a batch of any size, in blocks of ``block`` samples; with
    ``native = (target, geometry)`` (:func:`hapjax.estimator._native.contract_target`) the
    native loop :func:`contract_native` over the whole batch instead.

    Args:
        lengths_soa: the mechanism's SoA inverse kinematics (``Geometry.lengths_soa``).
        x_true: ``(m, n)`` true poses in the mechanism's chart.
        x_init: ``(m, n)`` initial estimates.
        jinv: ``(m, m)`` or ``(m, m, n)`` inverse nominal Jacobian(s).
        alpha: step size.
        iters: ``N`` (static).
        tol: error (mm) for ``iters_to_tol``.
        weights: the error norm's per-coordinate weights (``Mechanism.error_weights``).

    Returns:
        A :class:`Contraction`.
    """
    per_sample = jinv.ndim == 3
    if native is not None:
        name, geometry = native
        n = x_true.shape[-1]
        table = jnp.moveaxis(jinv, -1, 0) if per_sample else jinv[None]
        idx = jnp.arange(n, dtype=jnp.int32) if per_sample else jnp.zeros(n, jnp.int32)
        return contract_native(name, geometry, x_true, x_init, table, idx, alpha, iters, tol, weights)[0]

    def run(xt, xi, *maybe_jinv):
        j = maybe_jinv[0] if per_sample else jinv
        return contract(lengths_soa, xt, xi, j, alpha, iters, tol, weights)[0]

    args = (x_true, x_init, jinv) if per_sample else (x_true, x_init)
    return _kernel.blocked(run, *args, block=block)


def measure_contraction(geometry, x_true, e0, nominal=None, alpha=1.0, iters: int = 8, *, tol=None) -> Contraction:
    """Measured contraction for poses ``x_true (..., n)`` and initial errors ``e0 (..., n)``
    of any mechanism.

    Convenience wrapper over :func:`contraction_soa` (which maps and design call directly):
    flattens the batch, forms ``J_0^{-1}`` at ``nominal`` (``(n,)`` or one per sample) and
    returns metrics of shape ``(...)``. Errors are measured in the mechanism's error norm
    (``Mechanism.error_weights``; Euclidean in the chart by default). Follows the dtype of
    ``x_true``. Runs the native loop (:func:`contract_native`) where the native estimator
    runs (``hapjax.kernel_info``), whose last bits may differ from the JAX loop's; its
    derivatives (``jax.grad``, ``jax.jvp``) are the JAX loop's on either path. A sample's
    figures do not depend on the batch it is measured in, bit for bit (the batch is padded
    to whole compiled blocks; inside the caller's ``jit`` or ``vmap`` it is not padded, and
    the bits are the caller's program's).

    ``tol`` (mm, the error norm's units) is the error that ``iters_to_tol`` counts down
    to; default ``None``: 1e-6 in float64 and 1e-3 in float32, whose round-off near poses
    of 100 mm is about 1e-5 mm (the solvers' ``DEFAULT_TOL_MM``).
    """
    from .._checks import as_poses, batch_shape, count, is_concrete
    from ..mechanisms._base import check_mechanism
    from ._solvers import _check_alpha, _check_nominal_jacobian, _default_tol

    check_mechanism(geometry)
    # The checks of hj.fk_fixed_jacobian (and the native loop's limit on iters).
    iters = count("iters", iters)
    if iters > MAX_ITERS:
        raise InputError(f"iters must be at most {MAX_ITERS}, got {iters}")
    _check_alpha(alpha)
    x_true = as_poses("x_true", x_true, width=geometry.n)
    tol = _default_tol(tol, x_true.dtype, " (the error norm's units, mm)")
    e0 = as_poses("e0", e0, x_true.dtype, width=geometry.n)
    named = [("x_true", x_true.shape[:-1]), ("e0", e0.shape[:-1])]
    if nominal is not None:
        nominal = as_poses("nominal", nominal, x_true.dtype, width=geometry.n)
        if nominal.ndim > 1:
            named.append(("nominal", nominal.shape[:-1]))
        elif is_concrete(nominal) and not bool(jnp.all(jnp.isfinite(nominal))):
            # One shared nominal: not finite, no sample could be measured (per-sample ones
            # only spoil their own samples, which then read as diverged).
            raise InputError(f"nominal must be finite, got {np.asarray(nominal).tolist()}")
        _check_nominal_jacobian(geometry, nominal)
    batch_shape(*named)
    native = _native.contract_target(geometry, x_true.dtype)
    # Padded only outside a trace: under the caller's vmap every mapped call would pad.
    return _measure_jit(geometry, x_true, e0, nominal, alpha, iters, tol, native, is_concrete(x_true, e0, nominal))


@functools.partial(jax.jit, static_argnames=("iters", "tol", "native", "pad_batch"))
def _measure_jit(geometry, x_true, e0, nominal, alpha, iters, tol, native, pad_batch=True):
    dtype = x_true.dtype
    g = geometry.astype(dtype)
    e0 = jnp.asarray(e0, dtype)
    shape = jnp.broadcast_shapes(x_true.shape, e0.shape)[:-1]
    nominal = g.nominal if nominal is None else jnp.asarray(nominal, dtype)
    m = g.n
    xt = jnp.broadcast_to(x_true, shape + (m,)).reshape(-1, m)
    xi = xt + jnp.broadcast_to(e0, shape + (m,)).reshape(-1, m)
    jinv = jnp.linalg.inv(g.jacobian(nominal))
    if nominal.ndim > 1:
        jinv = jnp.broadcast_to(jinv, shape + (m, m)).reshape(-1, m, m)
    # Padded (with the last sample) to a multiple of PAD_TO: XLA compiles other code for
    # other lengths, which rounds otherwise, so a sample's bits would follow the batch size.
    count = xt.shape[0]
    if pad_batch:
        size = max(count + -count % PAD_TO, MIN_PADDED)
        xt, xi = _soa.pad_rows(xt, size), _soa.pad_rows(xi, size)
        jinv = _soa.pad_rows(jinv, size) if nominal.ndim > 1 else jinv
    if nominal.ndim > 1:
        jinv = jnp.moveaxis(jinv, 0, -1)
    out = contraction_soa(g.lengths_soa, xt.T, xi.T, jinv, jnp.asarray(alpha, dtype), iters, tol=tol,
                          weights=g.error_weights, native=None if native is None else (native, g))
    return jax.tree_util.tree_map(lambda a: a[:count].reshape(shape), out)
