"""Forward kinematics: the paper's fixed-Jacobian estimator, full Newton, and the closed form.

All three take any leading batch shape, follow the dtype of the lengths, and return a
:class:`Solution` whose ``status`` uses the one :class:`~hapjax.Status` table. Bad
arguments raise ``ValueError`` before tracing; bad samples get a status code and never
disturb the other samples of a batch.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import _as_float, as_poses, batch_shape, count, float_dtype, is_concrete, positive
from .._errors import InputError
from ..mechanisms._base import check_mechanism
from ..mechanisms._stylus import MAX_NOMINAL_CONDITION
from . import _kernel, _native
from ._status import STATUS_DTYPE, Status

#: Default length tolerance ``tol`` (mm) of the iterative solvers, by dtype.
DEFAULT_TOL_MM = {np.dtype(np.float32): 1e-3, np.dtype(np.float64): 1e-6}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of a forward-kinematics solve.

    Attributes:
        x: ``(..., n)`` estimated pose in the mechanism's chart (stylus: ``(p, q)`` mm).
        status: ``(...)`` ``int8`` codes of :class:`~hapjax.Status`.
        residual: ``(...)`` final actuator residual ``max_i |q_i - q_i(x)|`` (mm for rods,
            rad for motor angles).
        history: ``(..., iters + 1, n)`` iterates ``x̂_0 ... x̂_N`` when asked for with
            ``return_history=True``, else ``None``.
    """

    x: jax.Array
    status: jax.Array
    residual: jax.Array
    history: Optional[jax.Array] = None


def _check_alpha(alpha):
    if is_concrete(alpha):
        a = _as_float(alpha)  # None for text, None, bool, complex and non-scalars
        if a is None or not (math.isfinite(a) and a > 0):
            raise InputError(f"alpha must be a finite positive scalar, got {alpha!r}")
    return alpha


def _default_tol(tol, dtype, unit: str = " (actuator units)") -> float:
    if tol is None:
        return DEFAULT_TOL_MM[np.dtype(dtype)]
    return positive("tol", tol, unit=unit)


def _check_nominal_jacobian(geometry, nominal) -> None:
    """``ValueError`` if a concrete nominal has a singular or badly conditioned Jacobian."""
    if not is_concrete(geometry, nominal):
        return
    nom = np.asarray(nominal, np.float64).reshape(-1, geometry.n)
    nom = nom[np.all(np.isfinite(nom), axis=-1)]
    if nom.size == 0:
        return
    nom = np.unique(nom, axis=0)
    jac = np.asarray(geometry.nominal_jacobians(nom), np.float64)
    finite = np.all(np.isfinite(jac), axis=(-2, -1))
    if not finite.all():  # e.g. a pose out of the mechanism's reach (SVD cannot take NaNs)
        raise InputError(f"the Jacobian at nominal pose {nom[np.argmin(finite)].tolist()} is not finite: "
                         "the pose is out of the mechanism's reach")
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(jac)
    worst = int(np.argmax(np.where(np.isfinite(cond), cond, np.inf)))
    if not np.isfinite(cond[worst]) or cond[worst] > MAX_NOMINAL_CONDITION:
        raise InputError(
            f"the Jacobian at nominal pose {nom[worst].tolist()} is singular or badly conditioned "
            f"(condition number {cond[worst]:.3g} > {MAX_NOMINAL_CONDITION:.3g})"
        )


def _prepare(geometry, lengths, x_init, nominal=None, *, need_nominal=False):
    """Shared argument handling: dtype, shapes, casting, validation before tracing."""
    check_mechanism(geometry)
    dtype = float_dtype(lengths, name="lengths")
    n = geometry.n
    lengths = as_poses("lengths", lengths, dtype, width=n)
    x_init = as_poses("x_init", x_init, dtype, width=n)
    named = [("lengths", lengths.shape[:-1]), ("x_init", x_init.shape[:-1])]
    if need_nominal:
        nominal = geometry.nominal if nominal is None else nominal
        nominal = as_poses("nominal", nominal, dtype, width=n)
        if nominal.ndim > 1:
            named.append(("nominal", nominal.shape[:-1]))
        _check_nominal_jacobian(geometry, nominal)
    shape = batch_shape(*named)
    return geometry.astype(dtype), lengths, x_init, nominal, shape, dtype


def _finite_rows(a):
    return jnp.all(jnp.isfinite(a), axis=-1)


def _iterative_status(finite_input, residual0, residual, finite_iterates, feasible, tol):
    """The status table for iterative solvers, in priority order."""
    status = jnp.where(residual > residual0, Status.DIVERGED, Status.NOT_CONVERGED)
    status = jnp.where(finite_iterates, status, Status.DIVERGED)
    status = jnp.where(feasible, status, Status.INFEASIBLE)
    status = jnp.where(finite_iterates & (residual <= tol), Status.OK, status)
    status = jnp.where(finite_input, status, Status.NONFINITE_INPUT)
    return status.astype(STATUS_DTYPE)


def _feasible(geometry, lengths, reference):
    return geometry.feasible(lengths, jnp.broadcast_to(reference, lengths.shape))


def fk_fixed_jacobian(
    geometry,
    lengths,
    x_init,
    nominal=None,
    alpha=1.0,
    iters: int = 8,
    *,
    tol: Optional[float] = None,
    return_history: bool = False,
) -> Solution:
    """The paper's estimator (its eq. 2; docs/theory.md#estimator): Newton-Raphson with a fixed Jacobian,

        x̂_{k+1} = x̂_k + α J_0^{-1} (l_m - l(x̂_k)),   J_0 = J(x_0) at the nominal pose x_0.

    ``J_0^{-1}`` is formed once per call (once per sample for per-sample nominals) and
    reused by every iteration. With a shared nominal and no history, on the CPU, the
    iterations run in the native kernel where it was built at install time
    (docs/performance.md; :func:`hapjax.kernel_info` says which path runs,
    ``HAPJAX_KERNEL=jax`` forces the other); otherwise in the structure-of-arrays JAX kernel
    of :mod:`hapjax.estimator._kernel`, in blocks. Both give the same status codes and
    derivatives, and a sample's result does not depend on the batch it is solved in.

    Args:
        geometry: any mechanism (:func:`hapjax.default_geometry`, :func:`hapjax.load_geometry`);
            its leaves are cast to the lengths' dtype.
        lengths: ``(..., n)`` measured actuator coordinates ``q_m`` (stylus: ``|p - q|`` then
            rods 2..6, mm). float32 or float64 (analysis should enable x64:
            ``jax.config.update("jax_enable_x64", True)``). Python sequences are accepted.
        x_init: ``(..., n)`` initial estimates ``x̂_0`` in the mechanism's chart.
        nominal: ``(n,)`` or ``(..., n)`` (broadcasting against the batch) nominal poses;
            ``None`` for the geometry's nominal.
        alpha: step size ``α > 0``.
        iters: number of iterations ``N``.
        tol: residual tolerance (actuator units) for ``Status.OK``; default 1e-3 (float32),
            1e-6 (float64). In actuator units: mm for rods, rad for the delta's motors, whose
            default delta turns by about 0.01 rad per mm, so there the defaults allow pose
            errors of about 0.1 mm (float32) and 1e-4 mm (float64): pass ``tol`` in rad for
            a tighter ``OK`` (``1e-2 * tol_mm``).
        return_history: also return the iterates in ``Solution.history``.

    Returns:
        A :class:`Solution`; ``status`` follows :class:`~hapjax.Status`.

    Raises:
        ValueError: not a mechanism, trailing dimension other than ``n``, complex or boolean input, shapes that do not broadcast, a bad
            ``alpha``/``iters``/``tol``, an invalid geometry or a singular nominal Jacobian.
    """
    iters = count("iters", iters)
    alpha = _check_alpha(alpha)
    geometry, lengths, x_init, nominal, shape, dtype = _prepare(geometry, lengths, x_init, nominal, need_nominal=True)
    tol = _default_tol(tol, dtype)
    native = None if (return_history or nominal.ndim > 1) else _native.target(geometry, dtype)
    return _fixed_jacobian_jit(geometry, lengths, x_init, nominal, jnp.asarray(alpha, dtype), iters, tol, return_history,
                               shape, native)


@functools.partial(jax.jit, static_argnums=(5, 6, 7, 8, 9))
def _fixed_jacobian_jit(geometry, lengths, x_init, nominal, alpha, iters, tol, return_history, shape, native=None):
    n = int(np.prod(shape, dtype=np.int64))
    m = geometry.n
    lm = jnp.broadcast_to(lengths, shape + (m,)).reshape(n, m)
    x = jnp.broadcast_to(x_init, shape + (m,)).reshape(n, m)
    if nominal.ndim == 1 and not return_history:
        if native is not None:
            x_n, status, res = _fixed_jacobian_native(native, iters, tol, geometry, lm, x, nominal, alpha)
        else:
            x_n, (status, res) = _fixed_jacobian_fast(geometry, lm, x, nominal, alpha, iters, tol)
        return Solution(x=x_n.reshape(shape + (m,)), status=status.reshape(shape), residual=res.reshape(shape))
    finite_input = _finite_rows(lm) & _finite_rows(x)
    jinv = jnp.linalg.inv(geometry.jacobian(nominal))
    if nominal.ndim == 1:
        finite_input &= jnp.all(jnp.isfinite(nominal))
        jinv_soa = jinv
        reference = nominal
    else:
        nom = jnp.broadcast_to(nominal, shape + (m,)).reshape(n, m)
        finite_input &= _finite_rows(nom)
        jinv_soa = jnp.moveaxis(jnp.broadcast_to(jinv, shape + (m, m)).reshape(n, m, m), 0, -1)
        reference = nom
    if return_history:
        hist, res0, res, finite_it = _history(geometry, lm.T, x.T, jinv_soa, alpha, iters)
        x_n = hist[-1]
        history = jnp.moveaxis(hist, -1, 0).reshape(shape + (iters + 1, m))
    else:
        x_n, res0, res, finite_it = _kernel.fixed_jacobian(geometry.lengths_soa, lm.T, x.T, jinv_soa, alpha, iters)
        history = None
    feasible = _feasible(geometry, lm, reference)
    status = _iterative_status(finite_input, res0, res, finite_it, feasible, tol)
    return Solution(x=x_n.T.reshape(shape + (m,)), status=status.reshape(shape), residual=res.reshape(shape), history=history)


def _fixed_jacobian_fast(geometry, lm, x, nominal, alpha, iters, tol):
    """Shared nominal, no history: the whole solve, status included, per block of the
    ``(n, m)`` rows in :func:`_kernel.fixed_jacobian_aos` (sharded over the devices only
    when :data:`hapjax.estimator._kernel.SHARD` is on). Returns ``(x_N (n, m), (status (n,), residual (n,)))``.

    The feasibility test (for the stylus two trilaterations) only decides the status of
    samples that did not converge, so a block evaluates it only when it holds one.
    """
    jinv = jnp.linalg.inv(geometry.jacobian(nominal))
    nominal_finite = jnp.all(jnp.isfinite(nominal))

    def feasible_of(lm_b):
        # Rows vectorise across a large block; for a few samples the (equal) array form
        # compiles to fewer kernels, which is what the latency of small calls is made of.
        if hasattr(geometry, "feasible_rows") and lm_b.shape[0] > _kernel.SMALL:
            return geometry.feasible_rows(lm_b, nominal)
        return _feasible(geometry, lm_b, nominal)

    def epilogue(lm_b, x_b, res0, res, finite_it):
        finite_input = _finite_rows(lm_b) & _finite_rows(x_b) & nominal_finite
        undecided = finite_input & ~(finite_it & (res <= tol))
        feasible = jax.lax.cond(jnp.any(undecided), lambda: feasible_of(lm_b), lambda: jnp.ones(lm_b.shape[:1], bool))
        return _iterative_status(finite_input, res0, res, finite_it, feasible, tol), res

    def solve(lm_s, x_s):
        return _kernel.fixed_jacobian_aos(geometry.lengths_soa, lm_s, x_s, jinv, alpha, iters, epilogue)

    return _kernel.sharded(solve, lm, x)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _fixed_jacobian_native(name, iters, tol, geometry, lm, x, nominal, alpha):
    """:func:`_fixed_jacobian_fast` on the native kernel ``name`` (:mod:`._native`):
    ``(x_N (n, m), status (n,), residual (n,))``. The status table runs here in JAX, and
    the feasibility test (evaluated only when a sample did not converge) too, except the
    stylus's and the delta's, which the native library holds; derivatives are those of the JAX kernel
    (:func:`_native_jvp`)."""
    jinv = jnp.linalg.inv(geometry.jacobian(nominal))
    x_n, res0, res, finite_input, finite_it = _native.solve(name, geometry, lm, x, jinv, alpha, iters)
    finite_input &= jnp.all(jnp.isfinite(nominal))
    undecided = finite_input & ~(finite_it & (res <= tol))
    feasible = _native.feasible_target(name, geometry)
    if feasible is not None:
        ok = _native.feasible(feasible, geometry, lm, nominal, undecided)
    else:
        ok = _feasible_where(geometry, lm, nominal, undecided)
    return x_n, _iterative_status(finite_input, res0, res, finite_it, ok, tol), res


def _feasible_where(geometry, lm, nominal, undecided, block: int = _kernel.AOS_BLOCK):
    """``(n,)`` the feasibility of ``lm (n, m)``, evaluated only in the blocks of ``block``
    samples that hold an ``undecided`` one (elsewhere ``True``, which the status table then
    ignores). Blocks are windows of the input, the last one moved back to end at ``n``."""
    n = lm.shape[0]

    def feasible(lm_b):
        if hasattr(geometry, "feasible_rows") and lm_b.shape[0] > _kernel.SMALL:
            return geometry.feasible_rows(lm_b, nominal)
        return _feasible(geometry, lm_b, nominal)

    def one(lm_b, und_b):
        return jax.lax.cond(jnp.any(und_b), feasible, lambda _: jnp.ones(lm_b.shape[:1], bool), lm_b)

    if n <= block:
        return one(lm, undecided)

    def body(i, ok):
        start = jnp.minimum(i * block, n - block)
        window = one(jax.lax.dynamic_slice_in_dim(lm, start, block), jax.lax.dynamic_slice_in_dim(undecided, start, block))
        return jax.lax.dynamic_update_slice_in_dim(ok, window, start, 0)

    return jax.lax.fori_loop(0, -(-n // block), body, jnp.ones((n,), bool))


@_fixed_jacobian_native.defjvp
def _native_jvp(name, iters, tol, primals, tangents):
    """Values from the native kernel, tangents from the JAX kernel's (the same estimator), so
    that ``jax.grad``/``jax.jvp`` through the native path equal those of the JAX path."""

    def jax_path(geometry, lm, x, nominal, alpha):
        x_n, (status, res) = _fixed_jacobian_fast(geometry, lm, x, nominal, alpha, iters, tol)
        return x_n, status, res

    _, tangents_out = jax.jvp(jax_path, primals, tangents)
    return _fixed_jacobian_native(name, iters, tol, *primals), tangents_out


def _history(geometry, lm, x, jinv, alpha, iters):
    """Like :func:`_kernel.fixed_jacobian` but keeps every iterate: ``(iters + 1, m, n)``."""

    def body(carry, _):
        x_k, finite = carry
        x_next, res = _kernel.soa_step(geometry.lengths_soa, lm, x_k, jinv, alpha)
        finite = finite & jnp.all(jnp.isfinite(x_next), axis=0)
        return (x_next, finite), (x_next, res)

    (x_n, finite), (xs, residuals) = jax.lax.scan(body, (x, jnp.ones(x.shape[-1], bool)), length=iters)
    res0 = residuals[0] if iters else _kernel.soa_residual(geometry.lengths_soa, lm, x)
    res = _kernel.soa_residual(geometry.lengths_soa, lm, x_n)
    return jnp.concatenate([x[None], xs]), res0, res, finite


def fk_newton(geometry, lengths, x_init, iters: int = 8, *, tol: Optional[float] = None, return_history: bool = False) -> Solution:
    """Full Newton-Raphson: ``x̂_{k+1} = x̂_k + J(x̂_k)^{-1} (l_m - l(x̂_k))``.

    The Jacobian is re-evaluated (and an ``n x n`` system solved) at every iteration; converges
    quadratically near a solution, at several times the cost of :func:`fk_fixed_jacobian`
    per iteration. Arguments, shapes, dtypes and status as for :func:`fk_fixed_jacobian`.
    """
    iters = count("iters", iters)
    geometry, lengths, x_init, _, shape, dtype = _prepare(geometry, lengths, x_init)
    tol = _default_tol(tol, dtype)
    return _newton_jit(geometry, lengths, x_init, iters, tol, return_history, shape)


@functools.partial(jax.jit, static_argnums=(3, 4, 5, 6))
def _newton_jit(geometry, lengths, x_init, iters, tol, return_history, shape):
    lm = jnp.broadcast_to(lengths, shape + (geometry.n,))
    x0 = jnp.broadcast_to(x_init, shape + (geometry.n,))
    finite_input = _finite_rows(lm) & _finite_rows(x0)

    def residual(x):
        return jnp.max(jnp.abs(lm - geometry.lengths(x)), axis=-1)

    def body(carry, _):
        x, finite = carry
        r = lm - geometry.lengths(x)
        x_next = x + jnp.linalg.solve(geometry.jacobian(x), r[..., None])[..., 0]
        finite = finite & _finite_rows(x_next)
        return (x_next, finite), (x_next if return_history else None)

    (x_n, finite_it), xs = jax.lax.scan(body, (x0, jnp.ones(shape, bool)), length=iters)
    res = residual(x_n)
    status = _iterative_status(finite_input, residual(x0), res, finite_it, _feasible(geometry, lm, x0), tol)
    history = jnp.moveaxis(jnp.concatenate([x0[None], xs]), 0, -2) if return_history else None
    return Solution(x=x_n, status=status, residual=res, history=history)


def fk_closed_form(geometry, lengths, reference=None) -> Solution:
    """Exact forward kinematics, for the mechanisms that have one (``ValueError`` otherwise).

    Stylus: two trilaterations. ``q`` is the intersection of the spheres about ``c_4, c_5,
    c_6`` with radii ``l_4, l_5, l_6``; ``p`` that of the spheres about ``c_2, c_3, q`` with
    radii ``l_2, l_3, l_1``. Of the two mirror roots of each, the one nearest ``reference``
    is taken: nearest the nominal pose is correct over the whole default workspace; nearest a
    previous estimate is correct while its ``p`` is within about 44 mm of the true ``p``.
    Delta: the intersection of three spheres about the shifted elbows, the root nearest
    ``reference``. See each mechanism's page in ``docs/``.

    Args:
        geometry: a mechanism with ``has_closed_form``.
        lengths: ``(..., n)`` measured actuator coordinates.
        reference: ``(n,)`` or ``(..., n)`` pose choosing the roots; ``None``: the nominal.

    Returns:
        A :class:`Solution`: ``OK`` where real roots exist, ``INFEASIBLE`` where they do not
        (``x`` is then the nearest real point of the degenerate intersection) or where a rod
        length is not positive, ``NOT_CONVERGED`` for a degenerate (collinear) intersection,
        ``NONFINITE_INPUT``.
    """
    check_mechanism(geometry)
    if not geometry.has_closed_form:
        raise InputError(f"the {geometry.name} mechanism has no closed-form forward kinematics; use fk_newton")
    dtype = float_dtype(lengths, name="lengths")
    n = geometry.n
    lengths = as_poses("lengths", lengths, dtype, width=n)
    reference = as_poses("reference", geometry.nominal if reference is None else reference, dtype, width=n)
    shape = batch_shape(("lengths", lengths.shape[:-1]), ("reference", reference.shape[:-1]))
    return _closed_form_jit(geometry.astype(dtype), lengths, reference, shape)


@functools.partial(jax.jit, static_argnums=(3,))
def _closed_form_jit(geometry, lengths, reference, shape):
    lm = jnp.broadcast_to(lengths, shape + (geometry.n,))
    ref = jnp.broadcast_to(reference, shape + (geometry.n,))
    finite_input = _finite_rows(lm) & _finite_rows(ref)
    x, ok, degenerate = geometry.closed_form(lm, ref)
    res = jnp.max(jnp.abs(lm - geometry.lengths(x)), axis=-1)
    status = jnp.where(ok, Status.OK, Status.INFEASIBLE)
    status = jnp.where(degenerate, Status.NOT_CONVERGED, status)
    status = jnp.where(finite_input, status, Status.NONFINITE_INPUT).astype(STATUS_DTYPE)
    return Solution(x=x, status=status, residual=res)
