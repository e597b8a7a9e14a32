"""The fast batched fixed-Jacobian estimator shared by the solvers, the maps and the design.

Layout: structure of arrays. A batch of ``n`` poses of a mechanism with ``m`` degrees of
freedom is an ``(m, n)`` array whose rows are the chart's coordinates (for the stylus
``px, py, pz, qx, qy, qz``); actuator coordinates are ``(m, n)`` likewise. Every operation
below is elementwise across the batch, written out per row (the ``m x m`` product
``J0^-1 r`` as ``m^2`` scalar multiply-adds), so that

- XLA fuses one iteration into a single loop over the batch, vectorised across samples;
- a sample's arithmetic does not depend on the batch size or on where the batch is cut
  (results are bit-identical whatever the chunking), which the maps rely on.

The batch is processed in column blocks of :data:`BLOCK` samples (``lax.map``), so that the
iterations of one block run in cache; the iterations are a ``fori_loop``, never unrolled
(unrolling them inside ``lax.map`` makes XLA compile for minutes).

:func:`fixed_jacobian_aos` is the same estimator for row-major ``(n, m)`` arrays, as users
pass them: each block of :data:`AOS_BLOCK` rows is transposed to ``m`` ``(B,)`` rows in
cache, iterated (the first step peeled off, as it yields the starting residual), and its
per-sample epilogue (the solver's status) is computed there too, so the whole solve is one
pass over memory. XLA:CPU runs each kernel of that loop on all cores of the device.
:func:`sharded` can split a batch over ``jax.devices()`` but is off by default
(:data:`SHARD`).

Bit-identity holds for one compiled program whatever the batch size or block: XLA:CPU
contracts multiply-adds to FMAs the same way in every program built from these
expressions (tests check it), but a program compiled differently (the per-device programs
of :func:`sharded`, or op-by-op dispatch outside ``jit``) may round differently in the last
bit.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import _soa

#: Samples per column block: large enough to amortise loop overhead, small enough for cache.
BLOCK = 16384


def soa_matvec(m: jax.Array, v: Sequence[jax.Array]) -> list[jax.Array]:
    """``m @ v`` for SoA vectors, elementwise: ``m`` is ``(k, k)`` or ``(k, k, n)``."""
    out = []
    for i in range(len(v)):
        acc = m[i, 0] * v[0]
        for j in range(1, len(v)):
            acc = acc + m[i, j] * v[j]
        out.append(acc)
    return out


def soa_step(lengths_soa: Callable, lm, x, jinv, alpha) -> tuple[jax.Array, jax.Array]:
    """One estimator step ``x + α J0^-1 (l_m - l(x))`` (docs/theory.md#estimator) on SoA arrays.

    ``lengths_soa`` maps ``(m, n)`` poses to a list of ``m`` actuator rows (the
    mechanism's inverse kinematics). Returns ``(x_next (m, n), max_i |l_m - l(x)|_i (n,))``:
    the residual is that of the input ``x``.
    """
    lx = lengths_soa(x)
    r = [lm[j] - lx[j] for j in range(len(lx))]
    dx = soa_matvec(jinv, r)
    res = jnp.max(jnp.abs(jnp.stack(r)), axis=0)
    return jnp.stack([x[i] + alpha * dx[i] for i in range(len(dx))]), res


def soa_residual(lengths_soa: Callable, lm, x) -> jax.Array:
    """``max_i |l_m - l(x)|_i`` for SoA arrays, ``(n,)`` mm."""
    lx = lengths_soa(x)
    return jnp.max(jnp.abs(jnp.stack([lm[j] - lx[j] for j in range(len(lx))])), axis=0)


def blocked(fn: Callable, *arrays: jax.Array, block: int = BLOCK):
    """Apply ``fn`` to column blocks of SoA arrays ``(..., n)``; outputs are ``(..., n)``.

    ``n`` is padded to a multiple of the block by repeating the last column (a valid
    sample, so padding never introduces NaNs) and the padding is cut from the outputs.
    Arrays whose last axis is not ``n`` (per-batch constants) must be closed over in ``fn``.
    """
    n = arrays[0].shape[-1]
    if n <= block:
        return fn(*arrays)
    nb = -(-n // block)
    pad = nb * block - n

    def split(a):
        a = jnp.concatenate([a, jnp.repeat(a[..., -1:], pad, axis=-1)], axis=-1) if pad else a
        return jnp.moveaxis(a.reshape(*a.shape[:-1], nb, block), -2, 0)

    out = jax.lax.map(lambda args: fn(*args), tuple(split(a) for a in arrays))

    def join(o):
        o = jnp.moveaxis(o, 0, -2)
        return o.reshape(*o.shape[:-2], nb * block)[..., :n]

    return jax.tree_util.tree_map(join, out)


def fixed_jacobian(lengths_soa: Callable, lm, x, jinv, alpha, iters: int, *, block: int = BLOCK):
    """Run ``iters`` steps of the fixed-Jacobian estimator on SoA arrays.

    Args:
        lengths_soa: the mechanism's SoA inverse kinematics, see :func:`soa_step`.
        lm: ``(m, n)`` measured actuator coordinates.
        x: ``(m, n)`` initial estimates.
        jinv: ``(m, m)`` shared ``J0^-1`` or ``(m, m, n)`` one per sample.
        alpha: step size, scalar.
        iters: number of iterations (static).

    Returns:
        ``(x_N (m, n), residual_0 (n,), residual_N (n,), all_finite (n,))``: the final
        estimate, the length residual ``max_i |l_m - l(x)|_i`` at the start and at the end,
        and whether every iterate stayed finite.
    """
    per_sample = jinv.ndim == 3

    def run(lm_b, x_b, *maybe_jinv):
        j = maybe_jinv[0] if per_sample else jinv

        def body(k, carry):
            x_k, res0, finite = carry
            x_next, res = soa_step(lengths_soa, lm_b, x_k, j, alpha)
            res0 = jnp.where(k == 0, res, res0)
            return x_next, res0, finite & jnp.all(jnp.isfinite(x_next), axis=0)

        init = (x_b, jnp.zeros(x_b.shape[-1], x_b.dtype), jnp.ones(x_b.shape[-1], bool))
        x_n, res0, finite = jax.lax.fori_loop(0, iters, body, init)
        if iters == 0:
            res0 = soa_residual(lengths_soa, lm_b, x_b)
        return x_n, res0, soa_residual(lengths_soa, lm_b, x_n), finite

    args = (lm, x, jinv) if per_sample else (lm, x)
    return blocked(run, *args, block=block)


# --- The AoS fast path: the whole solve for (n, 6) arrays, in blocks. ---------------------

#: Samples per block of :func:`fixed_jacobian_aos`.
AOS_BLOCK = 8192

#: Whether :func:`sharded` splits batches over ``jax.devices()``. Off by default: on CPU,
#: XLA already runs each kernel of the blocked loop on all cores of one device, so sharding
#: gains little, and the per-device programs are compiled separately and may contract
#: multiply-adds differently (results then differ from the unsharded ones in the last bit,
#: which would make a sample's result depend on the batch size).
SHARD = False
#: Smallest batch that :func:`sharded` splits when sharding is on.
SHARD_MIN = 1 << 17


#: Blocks of at most this many samples skip the barrier of :func:`_rows_step` (fewer, larger
#: kernels: latency matters there, and recomputing the roots costs little).
SMALL = 64


def _rows_step(lengths_soa, lm, x, jinv, alpha):
    """One step on rows (tuples of ``m`` ``(B,)`` arrays): ``(x_next, r = l_m - l(x))``."""
    lx = lengths_soa(jnp.stack(x))
    r = tuple(lm[j] - lx[j] for j in range(len(lx)))
    if lm[0].shape[0] > SMALL:
        # Materialise r once: without the barrier XLA recomputes the six square roots for
        # every row of the product.
        r = jax.lax.optimization_barrier(r)
    dx = soa_matvec(jinv, r)
    return tuple(x[i] + alpha * dx[i] for i in range(len(dx))), r


def _max_abs(r):
    return jnp.max(jnp.abs(jnp.stack(r)), axis=0)


def _solve_block(lengths_soa, lm_b, x_b, jinv, alpha, iters, epilogue):
    """The iterations for one ``(B, m)`` block, transposed to rows in cache."""
    m = lm_b.shape[1]
    lm = tuple(lm_b[:, i] for i in range(m))
    x = tuple(x_b[:, i] for i in range(m))
    if iters == 0:
        xn = x
        res0 = resn = _max_abs(_rows_step(lengths_soa, lm, x, jinv, alpha)[1])
    else:
        x1, r0 = _rows_step(lengths_soa, lm, x, jinv, alpha)  # the first step gives res0
        res0 = _max_abs(r0)
        if lm_b.shape[0] > SMALL:
            xn = jax.lax.fori_loop(1, iters, lambda k, xs: _rows_step(lengths_soa, lm, xs, jinv, alpha)[0], x1)
        else:  # one stacked carry: a single kernel per iteration
            step = lambda k, xs: jnp.stack(_rows_step(lengths_soa, lm, tuple(xs), jinv, alpha)[0])  # noqa: E731
            xn = tuple(jax.lax.fori_loop(1, iters, step, jnp.stack(x1)))
        lxn = lengths_soa(jnp.stack(xn))
        resn = _max_abs([lm[j] - lxn[j] for j in range(m)])
    xn = jnp.stack(xn, axis=-1)
    # A non-finite coordinate stays non-finite (inf + finite is inf, inf - inf is NaN, NaN
    # stays NaN), so a finite x_N means that every iterate was finite.
    finite = jnp.all(jnp.isfinite(xn), axis=-1)
    return xn, epilogue(lm_b, x_b, res0, resn, finite)


def fixed_jacobian_aos(lengths_soa, lm, x, jinv, alpha, iters: int, epilogue=None, *, block: int = AOS_BLOCK):
    """:func:`fixed_jacobian` for row-major ``(n, m)`` arrays, with a per-block epilogue.

    The batch runs in blocks of ``block`` samples; each block is transposed to rows, iterated
    and transposed back while it is in cache, and ``epilogue`` turns its per-sample results
    into outputs there too. Blocks are ``dynamic_slice`` windows of the inputs: the last one
    is moved back to end at ``n`` and overlaps its predecessor (recomputing identical
    samples), so no padding copy is made.

    Args:
        lengths_soa, alpha, iters: as for :func:`fixed_jacobian`.
        lm: ``(n, m)`` measured actuator coordinates.
        x: ``(n, m)`` initial estimates.
        jinv: ``(m, m)`` ``J0^-1``, shared.
        epilogue: ``(lm_b (B, m), x_b (B, m), residual_0 (B,), residual_N (B,),
            all_finite (B,)) -> pytree of (B, ...) arrays``; default: those three arrays.

    Returns:
        ``(x_N (n, m), epilogue outputs (n, ...))``.
    """
    if epilogue is None:
        epilogue = lambda lm_b, x_b, res0, resn, finite: (res0, resn, finite)  # noqa: E731
    n = lm.shape[0]

    def solve(lm_b, x_b):
        return _solve_block(lengths_soa, lm_b, x_b, jinv, alpha, iters, epilogue)

    if n <= block:
        return solve(lm, x)
    shapes = jax.eval_shape(solve, lm[:block], x[:block])
    out0 = jax.tree_util.tree_map(lambda s: jnp.zeros((n,) + s.shape[1:], s.dtype), shapes)

    def body(i, out):
        start = jnp.minimum(i * block, n - block)
        res = solve(jax.lax.dynamic_slice_in_dim(lm, start, block), jax.lax.dynamic_slice_in_dim(x, start, block))
        return jax.tree_util.tree_map(lambda o, r: jax.lax.dynamic_update_slice_in_dim(o, r, start, 0), out, res)

    return jax.lax.fori_loop(0, -(-n // block), body, out0)


def sharded(fn: Callable, *arrays: jax.Array, shard=None):
    """``fn(*arrays)`` with axis 0 of every array split over ``jax.devices()`` (``shard_map``).

    ``fn`` maps ``(m, ...)`` arrays to a pytree of ``(m, ...)`` arrays sample by sample.
    It is called directly unless sharding is on (``shard``, default :data:`SHARD`), there
    are several devices and at least :data:`SHARD_MIN` samples. ``n`` is padded to a
    multiple of the device count by repeating the last sample; the padding is cut off.
    """
    devices = jax.devices()
    n = arrays[0].shape[0]
    shard = SHARD if shard is None else shard
    if not (shard and len(devices) > 1 and n >= max(SHARD_MIN, len(devices))):
        return fn(*arrays)
    nd = len(devices)
    pad = -n % nd
    if pad:
        arrays = tuple(_soa.pad_rows(a, n + pad) for a in arrays)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    out = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(*arrays)
    return jax.tree_util.tree_map(lambda o: o[:n], out) if pad else out
