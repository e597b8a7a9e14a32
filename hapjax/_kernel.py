"""The fast batched fixed-Jacobian estimator shared by the solvers, the maps and the design.

Layout: structure of arrays. A batch of ``n`` poses is a ``(6, n)`` array whose rows are
``px, py, pz, qx, qy, qz``; lengths are ``(6, n)`` likewise. Every operation below is
elementwise across the batch, written out per row (the 6x6 product ``J0^-1 r`` as 36
scalar multiply-adds), so that

- XLA fuses one iteration into a single loop over the batch, vectorised across samples;
- a sample's arithmetic does not depend on the batch size or on where the batch is cut
  (results are bit-identical whatever the chunking), which the maps rely on.

The batch is processed in column blocks of :data:`BLOCK` samples (``lax.map``), so that the
iterations of one block run in cache; the iterations are a ``fori_loop``, never unrolled
(unrolling them inside ``lax.map`` makes XLA compile for minutes).
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp

#: Samples per column block: large enough to amortise loop overhead, small enough for cache.
BLOCK = 16384


def soa_lengths(base_points: jax.Array, x: jax.Array) -> list[jax.Array]:
    """Rod lengths of the stylus mechanism for SoA poses: ``x (6, n) -> [6 rows of (n,)]``,
    stylus first (:meth:`hapjax.Geometry.lengths_soa`; the kernel only ever calls that)."""
    px, py, pz, qx, qy, qz = (x[i] for i in range(6))
    c = base_points
    rows = [jnp.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)]
    rows += [jnp.sqrt((px - c[i, 0]) ** 2 + (py - c[i, 1]) ** 2 + (pz - c[i, 2]) ** 2) for i in (0, 1)]
    rows += [jnp.sqrt((qx - c[i, 0]) ** 2 + (qy - c[i, 1]) ** 2 + (qz - c[i, 2]) ** 2) for i in (2, 3, 4)]
    return rows


def soa_matvec(m: jax.Array, v: Sequence[jax.Array]) -> list[jax.Array]:
    """``m @ v`` for SoA vectors, elementwise: ``m`` is ``(6, 6)`` or ``(6, 6, n)``."""
    out = []
    for i in range(6):
        acc = m[i, 0] * v[0]
        for j in range(1, 6):
            acc = acc + m[i, j] * v[j]
        out.append(acc)
    return out


def soa_step(lengths_soa: Callable, lm, x, jinv, alpha) -> tuple[jax.Array, jax.Array]:
    """One estimator step ``x + α J0^-1 (l_m - l(x))`` (MATH.md eq. 2) on SoA arrays.

    ``lengths_soa`` maps ``(6, n)`` poses to a list of 6 length rows (the mechanism's
    inverse kinematics). Returns ``(x_next (6, n), max_i |l_m - l(x)|_i (n,))``: the
    residual is that of the input ``x``.
    """
    lx = lengths_soa(x)
    r = [lm[j] - lx[j] for j in range(6)]
    dx = soa_matvec(jinv, r)
    res = jnp.max(jnp.abs(jnp.stack(r)), axis=0)
    return jnp.stack([x[i] + alpha * dx[i] for i in range(6)]), res


def soa_residual(lengths_soa: Callable, lm, x) -> jax.Array:
    """``max_i |l_m - l(x)|_i`` for SoA arrays, ``(n,)`` mm."""
    lx = lengths_soa(x)
    return jnp.max(jnp.abs(jnp.stack([lm[j] - lx[j] for j in range(6)])), axis=0)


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
        lm: ``(6, n)`` measured lengths, mm.
        x: ``(6, n)`` initial estimates, mm.
        jinv: ``(6, 6)`` shared ``J0^-1`` or ``(6, 6, n)`` one per sample.
        alpha: step size, scalar.
        iters: number of iterations (static).

    Returns:
        ``(x_N (6, n), residual_0 (n,), residual_N (n,), all_finite (n,))``: the final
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
