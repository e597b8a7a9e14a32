"""Cell corners in the table rule (docs/tables.md#corners).

Under the table rule a cell ``C`` is served by one nominal ``a(C)`` everywhere in it, and
``σ(E(x; x0))`` grows with the distance of ``x`` from ``x0``: over a small cell it peaks at
the cell's corners, where uniform samples almost never fall (``2^k`` corners in ``k``
dimensions, each a vertex that a sample approaches only within its own small box). A table
assigned on samples alone therefore ranks the nominals of a cell by its interior, and a
placement trained on samples alone leaves the corners high. Both then look better on the
samples they saw than on fresh ones.

Here the corners of every cell are evaluated exactly for every nominal:

- :func:`corner_worst` ``(C, M)``: ``max σ(E(x; x0_j))`` over the ``2^k`` corner poses of
  each cell (each corner pose is computed once and shared by the cells that meet there);
- :func:`reassign_with_corners`: each cell takes the nominal of smallest ``max(sampled
  worst, corner worst)``;
- :func:`polish`: Adam on the nominals for the smooth maximum of ``σ(E)`` over the worst
  training poses *and* cell corners, each with its cell's nominal, the cells re-assigned
  between rounds; the iterate kept is the one that scores lowest on the selection set.

Neither looks at a held-out pose: the corners are a fixed grid of the table, the training
poses and the selection set those of :class:`hapjax.design._placement.TrainingSamples`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..design import _objectives as obj
from ..design import _placement as pl
from ..design import _table as tb


def corner_poses(mechanism, table: pl.CellTable, dtype=jnp.float64) -> tuple[jax.Array, np.ndarray]:
    """The corner poses of a table's cells, each once, ``(P, n)`` with ``P = prod(c_k + 1)``,
    and for each cell (C order) the rows of its ``2^k`` corners, ``(C, 2^k)``."""
    edges = [np.asarray(e, np.float64) for e in table.edges]
    k, counts = len(edges), [e.size - 1 for e in edges]
    grid = np.stack(np.meshgrid(*edges, indexing="ij"), axis=-1).reshape(-1, k)
    x = pl.poses_from_map(pl._in_dtype(mechanism, dtype), jnp.asarray(grid, dtype))
    cell = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), axis=-1).reshape(-1, k)
    bits = np.stack(np.meshgrid(*[[0, 1]] * k, indexing="ij"), axis=-1).reshape(-1, k)
    corner = cell[:, None, :] + bits[None]  # (C, 2^k, k) corner indices per axis
    rows = np.ravel_multi_index(tuple(np.moveaxis(corner, -1, 0)), [c + 1 for c in counts])
    return x, rows


@jax.jit
def _all_sigmas(mechanism, jinv, x):
    """``(b, M)`` ``σ(E(x_i; x0_j))`` for every pose and nominal (a NaN counts as ``inf``)."""
    s = obj.error_sigma(mechanism, jinv[None], mechanism.jacobian(x)[:, None])
    return jnp.where(jnp.isnan(s), jnp.inf, s)


def _padded_rows(x: np.ndarray, size: int):
    """``x`` cut into blocks of ``size`` rows, the last padded with its last row (fixed shapes)."""
    for a in range(0, x.shape[0], size):
        xx = x[a:a + size]
        n = xx.shape[0]
        if n < size:
            xx = np.concatenate([xx, np.repeat(xx[-1:], size - n, axis=0)])
        yield a, n, xx


def corner_worst(mechanism, nominals, table: pl.CellTable, corners=None) -> np.ndarray:
    """``(C, M)`` the worst ``σ(E(x; x0_j))`` over the ``2^k`` corner poses of each cell, for
    every nominal ``j``. A corner pose with no finite value for any nominal (outside the
    reachable set) is left out (``-inf``: no corner counts); one that fails for some nominals
    only counts as ``inf`` for those. ``corners``: the :func:`corner_poses` of ``table``, when
    the caller has them."""
    dtype = table.edges[0].dtype
    noms = jnp.asarray(nominals, dtype)
    x, rows = corner_poses(mechanism, table, dtype) if corners is None else corners
    m = mechanism.astype(dtype)
    jinv = pl._inverse_jacobians(m, noms)
    size = max(256, (1 << 16) // int(noms.shape[0]))
    x = np.asarray(x)
    sig = np.empty((x.shape[0], noms.shape[0]))
    for a, n, xx in _padded_rows(x, min(size, x.shape[0])):
        sig[a:a + n] = np.asarray(_all_sigmas(m, jinv, jnp.asarray(xx)))[:n]
    sig[~np.isfinite(sig).any(axis=1)] = -np.inf
    out = sig[rows[:, 0]]
    for b in range(1, rows.shape[1]):  # (C, M) at a time, not (C, 2^k, M)
        np.maximum(out, sig[rows[:, b]], out=out)
    return out


def reassign_with_corners(geometry, nominals, x, table: pl.CellTable, corners=None) -> pl.CellTable:
    """The table whose cells each take the nominal of smallest ``max(sampled worst over the
    poses x (s, n) in the cell, corner worst)`` (:func:`corner_worst`; ``-inf`` where either
    has nothing); a cell keeps its nominal where that one attains the minimum, or where it has
    neither samples nor a reachable corner (:func:`hapjax.design._placement.assign_by_worst`)."""
    sampled = pl.cell_worst(geometry, nominals, x, table)
    return pl.assign_by_worst(table, np.maximum(sampled, corner_worst(geometry, nominals, table, corners)))


def _block(n: int, largest: int = 1 << 16) -> int:
    """Rows per block for ``n`` rows: ``largest``, or for fewer the power of two above ``n``
    (at least 1,024), so that a count that changes a little compiles no new program."""
    return largest if n >= largest else max(1024, 1 << (n - 1).bit_length())


def _values(geometry, nominals, x: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``(s,)`` ``σ(E(x_i; x0_{idx_i}))`` of host rows, in blocks of fixed size."""
    out = np.empty(x.shape[0])
    for a, n, xx in _padded_rows(x, _block(x.shape[0])):
        ii = np.concatenate([idx[a:a + n], np.repeat(idx[a + n - 1:a + n], xx.shape[0] - n)])
        out[a:a + n] = np.asarray(tb._assigned_sigma_chunk(geometry, nominals, jnp.asarray(xx), jnp.asarray(ii)))[:n]
    return out


def top_finite(v: np.ndarray, k: int) -> np.ndarray | None:
    """Indices of the ``k`` largest finite values of ``v``, largest first; where fewer are
    finite, the largest repeated in the rest (its weight in a smooth maximum grows, nothing
    infinite enters); ``None`` where none is."""
    w = np.where(np.isfinite(v), v, -np.inf)
    pick = np.argsort(-w, kind="stable")[:k]
    if not np.isfinite(w[pick[0]]):
        return None
    return np.where(np.isfinite(w[pick]), pick, pick[0])


def _corner_pairs(table: pl.CellTable, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (corner pose, nominal) pairs of the table: every corner of every cell with
    that cell's nominal."""
    a = np.asarray(table.assignment)
    pairs = np.unique(np.stack([rows.reshape(-1), np.repeat(a, rows.shape[1])], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


@functools.lru_cache(maxsize=8)
def _polish_step(workspace, smooth: obj.Smooth, learning_rate: float):
    optimizer = optax.adam(learning_rate)

    @jax.jit
    def step(geometry, u, opt_state, x, idx):
        def loss(u):
            s = tb._assigned_sigma_chunk(geometry, pl.nominals_from_params(u, workspace, geometry), x, idx)
            return obj.smooth_max(s, smooth)

        value, grad = jax.value_and_grad(loss)(u)
        with jax.numpy_dtype_promotion("standard"):  # Adam's int32 step count
            updates, opt_state = optimizer.update(grad, opt_state, u)
        return optax.apply_updates(u, updates), opt_state, value

    return optimizer, step


def polish(geometry, workspace, nominals, table: pl.CellTable, x, score, *, rounds: int, steps: int, top: int,
           learning_rate: float, smooth: obj.Smooth, progress=None):
    """Lower the table rule's worst case at the cells' corners as well as at the poses ``x
    (s, n)`` (training poses); see the module doc.

    Each round re-assigns the cells (:func:`reassign_with_corners` on ``x``), takes the
    ``top`` highest finite ``σ(E)`` among the poses of ``x`` and the (corner, cell nominal)
    pairs, and runs ``steps`` Adam steps on their smooth maximum (``smooth``; a fixed number
    of pairs, so one program for every round). ``score(nominals, table) -> float`` ranks the
    iterates (the caller's selection-set score). The start counts, re-scored with its
    corner-aware table (which may score above the caller's own table for it).

    Returns ``(nominals, table, score, history)``: the best-scoring iterate with the table it
    was scored with, and per round the active set's hard maximum, the loss and the score. A
    round with no finite value to train on ends the polish.
    """
    dtype = jnp.asarray(nominals).dtype
    x = np.asarray(x)
    corners = corner_poses(geometry, table, dtype)
    xc = np.asarray(corners[0])
    optimizer, step = _polish_step(workspace, smooth, float(learning_rate))
    u = pl.params_from_nominals(jnp.asarray(nominals), workspace, geometry)
    opt_state = optimizer.init(u)
    noms = jnp.asarray(nominals)
    table = reassign_with_corners(geometry, noms, x, table, corners)
    best = (score(noms, table), noms, table)
    hist = {"active_max": [], "loss": [], "selection_worst": [best[0]]}
    cells = np.asarray(pl._cells_of(geometry, table.edges, jnp.asarray(x)))
    k = min(top, x.shape[0])
    for _ in range(rounds):
        a = np.asarray(table.assignment)
        crow, cnom = _corner_pairs(table, corners[1])
        xs, ids = np.concatenate([x, xc[crow]]), np.concatenate([a[cells], cnom])
        v = _values(geometry, noms, xs, ids)
        pick = top_finite(v, k)
        if pick is None:
            break
        xa, ia = jnp.asarray(xs[pick]), jnp.asarray(ids[pick], jnp.int32)
        for _ in range(steps):
            u, opt_state, loss = step(geometry, u, opt_state, xa, ia)
            if progress is not None:
                progress.update(1)
        noms = pl.nominals_from_params(u, workspace, geometry)
        table = reassign_with_corners(geometry, noms, x, table, corners)
        s = score(noms, table)
        hist["active_max"].append(float(v[pick[0]]))
        hist["loss"].append(float(loss))
        hist["selection_worst"].append(s)
        if s < best[0]:
            best = (s, noms, table)
    return best[1], best[2], best[0], hist
