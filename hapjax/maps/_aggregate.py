"""Streamed, order-independent per-cell aggregates of per-sample map metrics.

A map folds every sample into one **cell** of a regular grid over 1-3 workspace axes. Each
cell keeps three fixed-size arrays, so memory is ``O(cells × (bins + columns))`` whatever
the number of samples:

- ``hist``  ``(cells, H)`` int64: counts of ``ρ̂`` in :data:`HIST_BINS` log-spaced bins
  over ``[HIST_LO, HIST_HI]`` plus an underflow bin (``ρ̂ < HIST_LO``, including 0 when no
  step was counted) and an overflow bin (``ρ̂ >= HIST_HI`` or non-finite);
- ``isum``  ``(cells, KI)`` int64: counts and fixed-point sums (:data:`ISUM_COLUMNS`, then
  one count per nominal);
- ``fmax``  ``(cells, KF)`` float64: maxima (:data:`FMAX_COLUMNS`; minima as maxima of
  negated values).

Integer addition (even wrapping) and max are associative and commutative, so the result
is bit-identical whatever the order, chunking or device split of the samples; float sums
are never used. Means come from fixed-point sums: a value ``v`` adds
``round(min(v, FIXED_CAP) · 2^FIXED_BITS)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..estimator._status import Status

HIST_BINS = 256
HIST_LO, HIST_HI = 1e-6, 1e2
FIXED_BITS = 24
FIXED_CAP = 256.0

#: Integer columns of ``isum`` (nominal counts follow, one per nominal).
ISUM_COLUMNS = ("count",) + tuple(f"status_{s.name.lower()}" for s in Status) + (
    "guaranteed",  # samples whose guaranteed rate ρ_analytic < 1
    "violations",  # guaranteed samples whose measured ρ̂ exceeds ρ_analytic (the Theorem says 0)
    "rho_fp",  # fixed-point sum of min(ρ̂, cap)
    "rho_geo_fp",  # fixed-point sum of min(geometric-mean rate, cap)
    "iters_to_tol",  # sum of iterations to reach the tolerance (N + 1 if never)
)
#: Float columns of ``fmax``; ``neg_*`` hold negated minima.
FMAX_COLUMNS = ("rho_max", "neg_rho_min", "rho_geo_max", "rho_analytic_max", "r_max", "neg_r_min", "e_final_max")


def hist_edges() -> np.ndarray:
    """``(HIST_BINS + 1,)`` log-spaced edges of the regular bins, float64."""
    return np.logspace(np.log10(HIST_LO), np.log10(HIST_HI), HIST_BINS + 1)


def hist_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper edge of each of the ``HIST_BINS + 2`` bins (underflow ``[0, lo)``,
    overflow ``[hi, inf]``)."""
    e = hist_edges()
    return np.concatenate([[0.0], e]), np.concatenate([e, [np.inf]])


def empty(cells: int, nominals: int) -> dict[str, np.ndarray]:
    """The identity aggregate: zero counts, ``-inf`` maxima."""
    return {
        "hist": np.zeros((cells, HIST_BINS + 2), np.int64),
        "isum": np.zeros((cells, len(ISUM_COLUMNS) + nominals), np.int64),
        "fmax": np.full((cells, len(FMAX_COLUMNS)), -np.inf, np.float64),
    }


def combine(a: dict, b: dict) -> dict:
    """Merge two aggregates (NumPy or JAX arrays): sums add, maxima take the max."""
    xp = jnp if isinstance(a["hist"], jax.Array) else np
    return {"hist": a["hist"] + b["hist"], "isum": a["isum"] + b["isum"], "fmax": xp.maximum(a["fmax"], b["fmax"])}


def fixed_point(v: jax.Array) -> jax.Array:
    """``round(min(v, FIXED_CAP) · 2^FIXED_BITS)`` as int64, for ``v >= 0`` (exact scaling)."""
    v = jnp.clip(v, 0.0, FIXED_CAP)
    return jnp.round(v * jnp.asarray(2.0**FIXED_BITS, v.dtype)).astype(jnp.int64)


def _bin_guess(edges: np.ndarray, v: jax.Array, log: bool) -> jax.Array:
    """Exact ``searchsorted(edges, v, side="right")`` for finite ``v`` with edges uniform in
    ``log10 v`` (``log``) or in ``v``: a guess from the formula, moved by at most one after
    comparing ``v`` with the edges around it (NumPy reproduces the result exactly)."""
    n = edges.size
    e = jnp.asarray(edges, v.dtype)
    t = jnp.log10(v) if log else v
    lo, hi = (float(np.log10(edges[0])), float(np.log10(edges[-1]))) if log else (float(edges[0]), float(edges[-1]))
    g = jnp.floor((t - lo) * ((n - 1) / (hi - lo))) + 1
    g = jnp.clip(jnp.where(jnp.isfinite(g), g, 0), 0, n).astype(jnp.int32)
    # Invariant wanted: edges[g-1] <= v < edges[g] (with edges[-1] = -inf, edges[n] = +inf).
    below = jnp.where(g > 0, e[jnp.maximum(g - 1, 0)], -jnp.inf)
    g = jnp.where(v < below, g - 1, g)
    above = jnp.where(g < n, e[jnp.minimum(g, n - 1)], jnp.inf)
    return jnp.where(v >= above, g + 1, g)


def hist_bin(rho: jax.Array) -> jax.Array:
    """Histogram bin of each ``ρ̂``, exactly ``searchsorted(hist_edges(), ρ̂, "right")``:
    0 underflow (including 0), ``HIST_BINS + 1`` overflow (and non-finite)."""
    ok = jnp.isfinite(rho) & (rho > 0)
    b = _bin_guess(hist_edges(), jnp.where(ok, rho, jnp.asarray(1.0, rho.dtype)), log=True)
    return jnp.where(ok, b, jnp.where(jnp.isfinite(rho), 0, HIST_BINS + 1)).astype(jnp.int32)


def linear_bin(edges: np.ndarray, v: jax.Array) -> jax.Array:
    """Exactly ``searchsorted(edges, v, "right")`` for linearly spaced ``edges``, finite ``v``."""
    return _bin_guess(edges, v, log=False)


def update(agg: dict, cell, rho_bin, isum_cols, fmax_cols) -> dict:
    """Fold one batch of samples into ``agg`` (JAX arrays; used inside ``jit``).

    Args:
        cell: ``(n,)`` int32 cell of each sample; ``cells`` (out of range) drops it.
        rho_bin: ``(n,)`` int32 from :func:`hist_bin`.
        isum_cols: ``(n, KI)`` int64 per-sample contributions.
        fmax_cols: ``(n, KF)`` float64 per-sample values (no NaN, no ``-0.0``).
    """
    cells, nbins = agg["hist"].shape
    flat = jnp.where(cell < cells, cell * nbins + rho_bin, cells * nbins)
    hist = agg["hist"].reshape(-1).at[flat].add(jnp.int64(1), mode="drop").reshape(cells, nbins)
    isum = agg["isum"].at[cell].add(isum_cols, mode="drop")
    fmax = agg["fmax"].at[cell].max(fmax_cols, mode="drop")
    return {"hist": hist, "isum": isum, "fmax": fmax}


def _quantile(hist, count, q, lo_cap, hi_cap):
    """Bracket of the ``q`` quantile (the order statistic of rank ``ceil(q n)``, NumPy's
    ``inverted_cdf``) from per-cell histograms: ``(lower, upper)`` edges of its bin,
    tightened by the cell's min and max; 0 for empty cells."""
    lo_e, hi_e = hist_bounds()
    rank = np.maximum(np.ceil(q * count - 1e-9 * count), 1)
    b = np.argmax(np.cumsum(hist, axis=-1) >= rank[..., None], axis=-1)
    lower = np.maximum(lo_e[b], lo_cap)
    upper = np.minimum(hi_e[b], hi_cap)
    return np.where(count > 0, lower, 0.0), np.where(count > 0, upper, 0.0)


def statistics(agg: dict, nominals: int) -> dict[str, np.ndarray]:
    """Per-cell statistics from an aggregate (NumPy), never NaN: empty cells read 0.

    Returns arrays over cells: ``count``, ``rho_max``, ``rho_min``, ``rho_mean``,
    ``rho_median`` and ``rho_p99`` (upper edges of the quantile's bin, so upper bounds;
    ``*_lo`` the lower edges), ``rho_geo_mean``, ``rho_geo_max``, ``divergent_fraction``,
    ``status_counts`` (cells, 6), ``rho_analytic_max`` (``inf`` where some sample has no
    guarantee formula, i.e. ``r >= min rod length``), ``guaranteed_fraction`` (share with
    ``ρ_analytic < 1``), ``violations`` (of those, samples with ``ρ̂ > ρ_analytic``),
    ``r_max``, ``r_min``, ``e_final_max``, ``iters_to_tol_mean``,
    ``nominal_counts`` (cells, M) and ``rho_hist`` (cells, H).
    """
    hist, isum, fmax = (np.asarray(agg[k]) for k in ("hist", "isum", "fmax"))
    col = {n: isum[:, i] for i, n in enumerate(ISUM_COLUMNS)}
    fcol = {n: fmax[:, i] for i, n in enumerate(FMAX_COLUMNS)}
    count = col["count"]
    has = count > 0
    denom = np.maximum(count, 1).astype(np.float64)

    def where(v):
        return np.where(has, v, 0.0)

    scale = 2.0**FIXED_BITS
    out = {
        "count": count,
        "rho_max": where(fcol["rho_max"]),
        "rho_min": where(-fcol["neg_rho_min"]),
        "rho_mean": where(col["rho_fp"] / scale / denom),
        "rho_geo_mean": where(col["rho_geo_fp"] / scale / denom),
        "rho_geo_max": where(fcol["rho_geo_max"]),
        "divergent_fraction": where(col["status_diverged"] / denom),
        "status_counts": np.stack([col[f"status_{s.name.lower()}"] for s in Status], axis=-1),
        "rho_analytic_max": where(fcol["rho_analytic_max"]),
        "guaranteed_fraction": where(col["guaranteed"] / denom),
        "violations": col["violations"],
        "r_max": where(fcol["r_max"]),
        "r_min": where(-fcol["neg_r_min"]),
        "e_final_max": where(fcol["e_final_max"]),
        "iters_to_tol_mean": where(col["iters_to_tol"] / denom),
        "nominal_counts": isum[:, len(ISUM_COLUMNS) : len(ISUM_COLUMNS) + nominals],
        "rho_hist": hist,
    }
    for name, q in (("rho_median", 0.5), ("rho_p99", 0.99)):
        out[f"{name}_lo"], out[name] = _quantile(hist, count, q, out["rho_min"], out["rho_max"])
    return out


def fold_cells(agg: dict, shape: tuple[int, ...], axis: int) -> dict:
    """Merge the cells of an aggregate along one grid axis (e.g. for plotting a 3-axis map
    as 2-D): ``shape`` is the cell grid, the result has that axis removed."""
    out = {}
    for k, v in agg.items():
        v = np.asarray(v).reshape(shape + v.shape[-1:])
        out[k] = (v.max(axis=axis) if k == "fmax" else v.sum(axis=axis)).reshape(-1, v.shape[-1])
    return out
