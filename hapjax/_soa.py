"""Elementwise helpers on structure-of-arrays rows, shared by the maps and the mechanisms.

Counter-based randomness (Threefry-2x32 of a key on explicit counters, so that a sample's
numbers depend only on its global index), norms that round the same in every compiled
program, and small dense linear algebra written out per entry (``n x n`` nested lists of
``(B,)`` rows), so that no result depends on the batch it is computed in.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry2x32_p


#: Counter stream of sampled poses: the maps' (box and ball) and :func:`hapjax.sample_ball`'s.
POSE_STREAM = 1

#: The smallest batch a sampler compiles for (see :func:`size_class`).
MIN_SIZE_CLASS = 1024


def size_class(n: int) -> int:
    """The batch size a sampler of ``n`` index-based samples compiles for: ``n`` rounded up
    to ``k 2^j`` with ``4 <= k < 8`` (at most a quarter more), and at least
    :data:`MIN_SIZE_CLASS`; always a multiple of 256. Sample ``i`` depends only on its
    index, and a program over a multiple of 256 has no remainder loop (whose code may round
    otherwise), so a sample has the same bits whatever ``n`` it is drawn with; and one
    program serves every ``n`` of its class instead of one compile (about a second, mostly
    Threefry) per ``n``."""
    if n <= MIN_SIZE_CLASS:
        return MIN_SIZE_CLASS if n > 0 else 0
    j = (n - 1).bit_length() - 3
    return -(-n // (1 << j)) << j


def first(x: jax.Array, n: int) -> jax.Array:
    """The first ``n`` rows of ``x`` (``x`` itself when it has ``n``)."""
    return x if x.shape[0] == n else jax.lax.slice_in_dim(x, 0, n)


def pad_rows(a: jax.Array, size: int) -> jax.Array:
    """``a`` with its first axis padded to ``size`` rows by repeating its last row (a valid
    sample, no NaNs); ``a`` itself when it has at least ``size``."""
    n = a.shape[0]
    return jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)]) if n < size else a


def words(key_data, index, stream: int, n: int) -> list[jax.Array]:
    """``n`` uint32 words, each ``(len(index),)``, Threefry-2x32 of ``(index, stream·2^16 + b)``."""
    out = []
    for b in range((n + 1) // 2):
        ctr = jnp.full(index.shape, np.uint32(stream * 65536 + b), jnp.uint32)
        out += threefry2x32_p.bind(key_data[0], key_data[1], index, ctr)
    return out[:n]


def uniform(w, dtype) -> jax.Array:
    """A uniform in ``[0, 1]`` from one uint32 word (32 bits of resolution)."""
    return w.astype(dtype) * jnp.asarray(2.0**-32, dtype) + jnp.asarray(2.0**-33, dtype)


def normals(words, dtype) -> list[jax.Array]:
    """Standard normals by Box-Muller in float32 (direction sampling needs no more), one per
    word, then cast to ``dtype``."""
    out = []
    for a, b in zip(words[0::2], words[1::2]):
        u1 = ((a >> 8).astype(jnp.float32) + 0.5) * np.float32(2.0**-24)
        u2 = (b >> 8).astype(jnp.float32) * np.float32(2.0**-24)
        rad = jnp.sqrt(np.float32(-2.0) * jnp.log(u1))
        th = np.float32(2 * np.pi) * u2
        out += [(rad * jnp.cos(th)).astype(dtype), (rad * jnp.sin(th)).astype(dtype)]
    return out


def normals6(words, dtype) -> list[jax.Array]:
    """Six standard normals by Box-Muller in float32 from 4 uint32 words, cast to ``dtype``.

    Pair ``j`` takes its radius uniform from the top 24 bits of word ``j`` and its angle
    (16 bits) from the low byte of word ``j`` and byte ``j`` of word 3: two Threefry blocks
    per sample instead of three, ample for a direction."""
    out = []
    for j in range(3):
        u1 = ((words[j] >> 8).astype(jnp.float32) + 0.5) * np.float32(2.0**-24)
        hi, lo = words[j] & np.uint32(0xFF), (words[3] >> (8 * j)) & np.uint32(0xFF)
        u2 = ((hi << 8) | lo).astype(jnp.float32) * np.float32(2.0**-16)
        rad = jnp.sqrt(np.float32(-2.0) * jnp.log(u1))
        th = np.float32(2 * np.pi) * u2
        out += [(rad * jnp.cos(th)).astype(dtype), (rad * jnp.sin(th)).astype(dtype)]
    return out


def norm(v) -> jax.Array:
    """Euclidean norm of SoA rows. The barrier keeps XLA from rewriting ``a / sqrt(s)`` as
    ``a * rsqrt(s)`` (not correctly rounded), which it does in some compile pipelines and
    not others (one device vs several): results would then depend on the device count."""
    return jax.lax.optimization_barrier(jnp.sqrt(sum(c * c for c in v)))


def _matmul(a, b) -> list[list]:
    """Product of square nested lists of rows/scalars, skipping structural zeros of ``b``."""
    n = len(a)
    out = []
    for i in range(n):
        row = []
        for j in range(n):
            terms = [a[i][k] * b[k][j] for k in range(n) if not (isinstance(b[k][j], int) and b[k][j] == 0)]
            acc = terms[0]
            for t in terms[1:]:
                acc = acc + t
            row.append(acc)
        out.append(row)
    return out


def _square_sym(m) -> list[list]:
    """``m @ m`` for a symmetric nested list: the entries of the upper triangle, mirrored."""
    n = len(m)
    out = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            acc = m[i][0] * m[0][j]
            for k in range(1, n):
                acc = acc + m[i][k] * m[k][j]
            out[i][j] = out[j][i] = acc
    return out


def worst_direction_soa(J, jinv, x, d, weights=None, squarings: int = 5) -> jax.Array:
    """Top right singular vector of ``E(x) = I - J_0^{-1} J(x)`` scaled to ``d``, ``(n, B)``.

    Elementwise (no batched linear algebra, so bit-identical whatever the batch): the
    eigenvector of ``M = E^T E`` for its largest eigenvalue ``σ_1^2``, by ``squarings``
    normalised squarings ``M ← M² / ‖M²‖_F`` (relative weight of the other eigenvectors
    ``(σ_2/σ_1)^(2^(s+1))``), the column of largest norm, then one power step with ``M``.
    Where ``E = 0`` (at the nominal itself) every direction is worst; the result is then
    the first basis vector. The sign is arbitrary, as for an SVD.

    Args:
        J: ``J(x)`` as an ``n x n`` nested list of ``(B,)`` rows (structural zeros as ``0``).
        jinv: ``(n, n)`` or ``(n, n, B)``; x: ``(n, B)`` poses (for shape and dtype).
        d: size of the result in the error norm ``|w ⊙ e|``.
        weights: ``w``, ``(n,)`` per-coordinate weights of the error norm; ``None``: ones.
            With weights the vector is that of ``W E W^-1`` (the worst direction in that
            norm), mapped back by ``W^-1``.
    """
    n = len(J)
    jl = [[jinv[i, k] for k in range(n)] for i in range(n)]
    A = _matmul(jl, J)
    E = [[(1.0 if i == j else 0.0) - A[i][j] for j in range(n)] for i in range(n)]
    if weights is not None:
        w = jnp.asarray(weights, x.dtype)
        E = [[E[i][j] * (w[i] / w[j]) for j in range(n)] for i in range(n)]
    Et = [[E[j][i] for j in range(n)] for i in range(n)]
    M0 = _matmul(Et, E)
    tiny = jnp.asarray(jnp.finfo(x.dtype).tiny, x.dtype) ** 0.5

    def square(_, flat):  # one normalised squaring; a loop, so that it compiles once
        M = _square_sym([list(flat[n * i : n * i + n]) for i in range(n)])
        f = jnp.maximum(jnp.sqrt(sum(M[i][j] * M[i][j] for i in range(n) for j in range(n))), tiny)
        return tuple(M[i][j] / f for i in range(n) for j in range(n))

    b = x.shape[-1]
    flat = tuple(jnp.broadcast_to(M0[i][j], (b,)) for i in range(n) for j in range(n))
    flat = jax.lax.fori_loop(0, squarings, square, flat)
    M = [list(flat[n * i : n * i + n]) for i in range(n)]
    norms = [norm([M[i][j] for i in range(n)]) for j in range(n)]
    best, v = norms[0], [M[i][0] for i in range(n)]
    for j in range(1, n):
        pick = norms[j] > best
        best = jnp.where(pick, norms[j], best)
        v = [jnp.where(pick, M[i][j], v[i]) for i in range(n)]
    mv = [sum(M0[i][j] * v[j] for j in range(n)) for i in range(n)]
    mvn = norm(mv)
    ok = mvn > tiny
    v = [jnp.where(ok, mv[i] / jnp.where(ok, mvn, 1.0), v[i]) for i in range(n)]
    vn = norm(v)
    fallback = vn <= tiny  # E = 0: choose e_1
    v = [jnp.where(fallback, 1.0 if i == 0 else 0.0, v[i] / jnp.where(fallback, 1.0, vn)) for i in range(n)]
    if weights is not None:
        return jnp.stack([d * v[i] / w[i] for i in range(n)])
    return jnp.stack([d * vi for vi in v])


def jacobian_soa(lengths_soa, x) -> list[list]:
    """``J(x)`` of SoA poses ``(n, B)`` as an ``n x n`` nested list of ``(B,)`` rows, column
    ``j`` the directional derivative of ``lengths_soa`` along ``e_j`` (forward mode,
    elementwise)."""
    n = x.shape[0]
    cols = []
    for j in range(n):
        tangent = jnp.zeros_like(x).at[j].set(1.0)
        _, col = jax.jvp(lambda y: jnp.stack(lengths_soa(y)), (x,), (tangent,))
        cols.append(col)
    return [[cols[j][i] for j in range(n)] for i in range(n)]
