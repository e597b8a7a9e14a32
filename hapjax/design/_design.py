"""Design studies: held-out evaluation of a nominal set, placement with baselines, and the
search for the smallest number of nominals that reaches a target rate (docs/design.md), for
any mechanism of the protocol.

Every reported figure uses the nearest-nominal rule in the Theorem's metric
(:meth:`hapjax.Mechanism.distance`; for the stylus ``max(|p - p0_j|, |q - q0_j|)``) and a
held-out set drawn from the same key as the training samples but from a disjoint index range
(:attr:`TrainingSamples.held_out_start` onwards), at least five times as large as everything
the optimiser looked at. ``σ(E)`` and ``ρ̂`` are measured in the mechanism's error norm
(``Mechanism.error_weights``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _soa
from .._errors import InputError
from .._parallel import side_by_side
from ..estimator import _contraction, _native
from ..design import _objectives as obj
from ..design import _placement as pl
from ..theory import _bounds

#: The paper's design values (docs/theory.md#design-rules): contraction target, error size d = 2 v T (mm),
#: rod speed times sensor interval v T (mm).
RHO_TARGET = 0.5
ERROR_MM = 1.0
STEP_MM = 0.5


def held_out_set(key, workspace, samples: pl.TrainingSamples, mechanism, factor: int = 5) -> jax.Array:
    """``(factor * samples.total, n)`` uniform poses of the workspace box disjoint from every
    training index (``mechanism``: the mechanism, or for the stylus its length)."""
    from .._checks import count

    if not isinstance(samples, pl.TrainingSamples):
        raise InputError(f"samples must be a TrainingSamples, got {type(samples).__name__}")
    factor = count("factor", factor, minimum=1)
    if factor < 5:
        raise InputError(f"the held-out set must be at least 5x the training set, got factor {factor}")
    return pl.sample_box(key, workspace, factor * samples.total, mechanism, start=samples.held_out_start)


def _chunks(n: int, size: int):
    return [(s, min(s + size, n)) for s in range(0, n, size)]


@functools.partial(jax.jit, static_argnames=("iters", "random_directions", "native"))
def _chunk_figures(geometry, nominals, x, idx, key, d, iters, random_directions, native=None):
    """``σ(E) (s,)``, worst-direction ``ρ̂ (s,)`` (inf where it diverged) and ``r (s,)`` of a
    chunk, each pose with nominal ``idx`` (``-1``: its nearest), in the error norm ``|W e|``
    (initial errors of size ``d`` in it). ``native``: the native contraction's target
    (:func:`hapjax.estimator._native.contract_target`) or ``None`` for the JAX loop."""
    near, _ = obj.nearest(geometry, x, nominals)
    idx = jnp.where(idx < 0, near, idx)
    r = obj.metric(geometry, x, nominals[idx])
    jinv_all = jnp.linalg.inv(geometry.jacobian(nominals))
    e = obj.error_matrix_rows(geometry, jinv_all, idx, geometry.jacobian(x))
    v = obj.held_top_vector(e)  # native Jacobi sweeps where they run: a batched eigh is 4x slower
    jinv = jnp.moveaxis(jinv_all[idx], 0, -1)
    w = obj.weights(geometry, x.dtype)
    # The worst linear direction in both signs: either is the worst linear direction, and ρ̂
    # of +v and -v differ at second order.
    v0 = d * v if w is None else d * v / w
    dirs = [v0, -v0]
    for k in range(random_directions):
        z = jax.random.normal(jax.random.fold_in(key, k), x.shape, x.dtype)
        dirs.append(d * z / jnp.linalg.norm(z if w is None else z * w, axis=-1, keepdims=True))
    worst = jnp.zeros(x.shape[0], x.dtype)
    for e0 in dirs:
        if native is None:
            out = _contraction.contraction_soa(geometry.lengths_soa, x.T, (x + e0).T, jinv, jnp.ones((), x.dtype),
                                               iters, weights=w)
        else:  # the table of inverse Jacobians and each pose's row, without a per-pose copy
            out = _contraction.contract_native(native, geometry, x.T, (x + e0).T, jinv_all, idx, jnp.ones((), x.dtype),
                                               iters, jnp.asarray(_contraction.TOL, x.dtype), w)[0]
        worst = jnp.maximum(worst, jnp.where(out.diverged | ~jnp.isfinite(out.rho_max), jnp.inf, out.rho_max))
    return jnp.linalg.norm(jnp.einsum("nij,nj->ni", e, v), axis=-1), worst, r


def _stats(v: np.ndarray) -> dict:
    """Worst, p99, median of the finite values, and how many were not finite (never NaN)."""
    finite = np.isfinite(v)
    f = v[finite]
    if f.size == 0:
        return {"worst": math.inf, "p99": math.inf, "median": math.inf, "non_finite": int(v.size)}
    return {
        "worst": float(f.max()) if finite.all() else math.inf,
        "p99": float(np.quantile(f, 0.99)),
        "median": float(np.median(f)),
        "non_finite": int(v.size - f.size),
    }


def evaluate_nominals(
    geometry, nominals, x, key, *, d: float = ERROR_MM, iters: int = 8, rho_target: float = RHO_TARGET,
    random_directions: int = 1, chunk: int = 32768, table=None,
) -> dict:
    """Held-out figures of a nominal set ``(M, n)`` on poses ``x (s, n)`` of any mechanism.

    Each pose uses its nearest nominal (Theorem metric), or with ``table``
    (:class:`hapjax.design._table.NominalTable`) the nominal of its cell (the true pose's:
    ``ValueError`` for a pose outside every cell). ``σ(E) = |E v|`` with ``v`` the top right
    singular vector (:func:`hapjax.design._objectives.held_top_vector`), in the error norm.
    ``ρ̂`` is the measured contraction of :func:`hapjax.estimator._contraction.contract`
    (α = 1, ``iters`` iterations; the native loop where it runs, whose last bits may differ
    from the JAX loop's) from initial errors of size ``d`` (mm in the error norm):
    the worst linear direction in both signs and ``random_directions`` random ones from
    ``key``, the worst of them per pose. A non-finite ``ρ̂`` (divergence) counts as ``inf``:
    worst becomes ``inf`` and the pose fails the target.

    Returns:
        ``{"sigma_e": {worst, p99, median, non_finite}, "rho": {...}, "fraction_rho_le_target",
        "rho_target", "d_mm", "iters", "samples", "count", "r_max_mm"}``.
    """
    from .._checks import as_poses, count, positive, prng_key
    from .._strict import real_array
    from ..maps._maps import validate_nominals
    from ..mechanisms._base import check_mechanism

    prng_key(key)
    check_mechanism(geometry, validate=False)
    x = as_poses("x", x, width=geometry.n)
    nominals = jnp.asarray(real_array("nominals", nominals), x.dtype)
    if nominals.ndim != 2 or nominals.shape[1] != geometry.n or nominals.shape[0] < 1:
        raise InputError(f"nominals must be (M, {geometry.n}) with M >= 1, got {tuple(nominals.shape)}")
    validate_nominals(geometry, nominals)  # each like the mechanism's own: one bad nominal poisons its poses
    if x.ndim != 2 or x.shape[0] < 1:
        raise InputError(f"poses must be (s, {geometry.n}) with s >= 1, got {tuple(x.shape)}")
    d = positive("d", d, unit=" (mm)")
    rho_target = positive("rho_target", rho_target, below=1.0)
    iters, chunk = count("iters", iters, minimum=1), count("chunk", chunk, minimum=1)
    random_directions = count("random_directions", random_directions)
    g = geometry.astype(x.dtype)
    native = _native.contract_target(g, x.dtype)
    n = x.shape[0]
    size = min(chunk, n)
    sig, rho, rmax = [], [], []
    for c, (a, b) in enumerate(_chunks(n, size)):
        xc = _soa.pad_rows(x[a:b], size)
        if table is None:
            idx = jnp.full((size,), -1, jnp.int32)
        else:
            from ..design._table import table_indices

            idx = jnp.asarray(table_indices(g, table, xc), jnp.int32)
        s, w, r = _chunk_figures(g, nominals, xc, idx, jax.random.fold_in(key, c), jnp.asarray(d, x.dtype),
                                 iters=iters, random_directions=random_directions, native=native)
        sig.append(np.asarray(s)[: b - a])
        rho.append(np.asarray(w)[: b - a])
        rmax.append(float(jnp.max(r[: b - a])))
    sig, rho = np.concatenate(sig), np.concatenate(rho)
    return {
        "count": int(nominals.shape[0]),
        "samples": int(n),
        "sigma_e": _stats(sig),
        "rho": _stats(np.where(np.isfinite(rho), rho, np.inf)),
        "fraction_rho_le_target": float(np.mean(rho <= rho_target)),
        "rho_target": float(rho_target),
        "d_mm": float(d),
        "iters": int(iters),
        "r_max_mm": max(rmax),
        "rule": "nearest" if table is None else "table",
    }


@dataclasses.dataclass
class Placement:
    """Outcome of :func:`place_nominals`: the chosen nominals ``(M, n)``, the candidate
    baselines ``{label: (M, n)}``, their selection-set scores, the optimiser's history, and
    which candidate was chosen (``"optimised from <label>"`` or a baseline's label) with its
    selection-set score (never above the best baseline's), and the baselines the optimiser
    started from. For the table rule, ``table`` is the chosen set's
    :class:`hapjax.design._placement.CellTable` (fitted on training poses), ``None`` otherwise."""

    nominals: jax.Array
    baselines: dict
    selection_scores: dict
    history: dict
    chosen: str = ""
    selection_worst: float = float("nan")
    starts: tuple = ()
    table: object = None


def _balanced(shape, max_factor: int) -> bool:
    """A grid with at most ``max_factor`` points per axis whose used axes differ by at most 2x
    in count, using as many axes as it can (every axis once it has more than ``2^k`` points)."""
    used = [k for k in shape if k > 1]
    if not used or max(used) > max_factor or max(used) > 2 * min(used):
        return False
    return len(used) == len(shape) or all(k == 2 for k in used)


def baseline_candidates(key, geometry, workspace, x_train, count: int, *, grids: bool = True,
                        max_grid_factor: int | None = None) -> dict:
    """``{label: (count, n)}``: the workspace centre (``count == 1``), every product grid of
    ``count`` points over the workspace's map coordinates
    (:func:`hapjax.design._placement.grid_shapes`; with ``max_grid_factor``, only the balanced
    ones, see :func:`_balanced`) and k-means of ``x_train``
    (:func:`hapjax.design._placement.kmeans_nominals`)."""
    dtype = x_train.dtype
    k, names = pl.workspace_width(geometry), pl.axis_names(geometry)
    out = {}
    if count == 1:
        out["centre"] = pl.centre_nominals(workspace, geometry, dtype)
    if grids:
        for shape in pl.grid_shapes(count, k):
            if count > 1 and (max_grid_factor is None or _balanced(shape, max_grid_factor)):
                out[pl.grid_label(shape, names)] = pl.grid_nominals(workspace, shape, geometry, dtype)
    if count <= x_train.shape[0]:
        out["k-means"] = pl.kmeans_nominals(key, x_train, count, geometry, workspace=workspace)
    return out


#: Placement runs side by side per core: with two, a third run on two cores finishes with the
#: others instead of alone after them.
_RUNS_PER_CORE = 2


def _side_by_side(run, n: int, step, count: int = 1) -> list:
    """``[run(i, step) for i in range(n)]`` (:func:`hapjax._parallel.side_by_side`) on up to
    two threads per core (a placement keeps about one core busy). The first run goes alone
    until ``step`` has compiled, so the others reuse its program instead of tracing it
    again; each run's result is the same as alone (its own key and state). ``count``
    nominals: above :data:`hapjax._parallel.LAPACK_BATCH_SIDE_BY_SIDE` (the inverses of their
    Jacobians) the runs go one after the other."""
    compiled = threading.Event()  # set after the first step

    def first_step(*args, **kwargs):
        out = step(*args, **kwargs)
        compiled.set()
        return out

    for name in ("hard_values", "ascend", "trace_count"):
        setattr(first_step, name, getattr(step, name))
    tasks = [functools.partial(run, 0, first_step)] + [functools.partial(run, i, step) for i in range(1, n)]
    return side_by_side(tasks, lapack_batch=count, threads=_RUNS_PER_CORE * (os.cpu_count() or 1), started=compiled)


def place_nominals(
    key, geometry, workspace, count: int, *, samples: pl.TrainingSamples = pl.TrainingSamples(),
    settings: pl.PlacementSettings = pl.PlacementSettings(), starts: int = 3, grids: bool = True,
    max_grid_factor: int | None = None, progress=None,
) -> Placement:
    """Place ``count`` nominals of ``geometry`` (any mechanism) over ``workspace`` (a box of its
    map coordinates; ``None``: ``geometry.default_workspace()``): score the baselines on the
    selection set (:func:`hapjax.design._placement.selection_score`), start the optimiser from the ``starts``
    baselines with the lowest upper tail there (mean of the top 1 % of ``σ(E)``), and return
    the lowest-scoring of every run's best iterate *and every baseline*, so the result is
    never worse than the best baseline on the selection set (a tie keeps the baseline). For
    the table rule with ``settings.corner_rounds``, the best run is first polished for the
    cells' corners (:func:`hapjax.design._placement.polish_run`) and the baselines' tables
    are fitted on samples and corners alike (docs/tables.md#corners).

    ``progress`` (optional): a callable ``total -> tqdm-like bar``.
    """
    from .._checks import count as _count

    count = _count("count (nominals)", count, minimum=1)
    starts = _count("starts", starts, minimum=1)
    workspace = pl.check_workspace(workspace, geometry)
    base = samples.base_set(key, workspace, geometry)
    selection = samples.selection_set(key, workspace, geometry)
    cands = baseline_candidates(jax.random.fold_in(key, 7), geometry, workspace, base, count, grids=grids,
                                max_grid_factor=max_grid_factor)
    tables = dict.fromkeys(cands)
    if settings.rule == "table":
        # Each baseline with its own table, fitted on training poses (the base set and the first pool).
        shape = pl.training_table_shape(settings, geometry)
        fit = jnp.concatenate([base, samples.pool(key, workspace, geometry, 0)])
        corners = settings.corner_rounds > 0  # the baselines' tables as the polished result's
        tables = dict(zip(cands, side_by_side((functools.partial(pl.fit_table, geometry, workspace, shape, noms, fit,
                                                                 corners) for noms in cands.values()),
                                              lapack_batch=count)))
    rules = {label: (pl.hard_values_fn(geometry, settings.rule, tables[label]),
                     pl.ascent_fn(geometry, workspace, rule=settings.rule, table=tables[label])) for label in cands}

    def score(label):
        v = rules[label][0](cands[label], selection)
        return v, pl.selection_score(*rules[label], cands[label], selection, settings.probes, v)

    values, scores = {}, {}
    for label, (v, sc) in zip(cands, side_by_side((functools.partial(score, label) for label in cands),
                                                  lapack_batch=count)):
        values[label], scores[label] = v, sc
    order = sorted(scores, key=scores.get)
    # Starts: the lowest upper tail (mean of the top 1 % of σ(E) on the selection set). The
    # optimiser lowers peaks well but cannot repair a poor bulk, and a sampled maximum is
    # too noisy to rank placements that differ mainly in their peaks.
    tails = {label: float(obj.smooth_max(v, obj.Smooth("cvar", 0.99))) for label, v in values.items()}
    start_order = sorted(tails, key=tails.get)
    optimizer = optax.adam(settings.learning_rate)
    step = pl.make_step(settings, geometry, workspace, optimizer)
    bar = progress(starts * settings.steps + settings.polish_steps) if progress is not None else None
    labels = start_order[:starts]
    if bar is not None:
        bar.set_description(f"M={count}, {len(labels)} start{'s' * (len(labels) > 1)}")
    runs = _side_by_side(lambda i, st: pl.run_placement(jax.random.fold_in(key, 100 + i), geometry, workspace, samples,
                                                        cands[labels[i]], settings, step=st, progress=bar,
                                                        polish=False),
                         len(labels), step, count)
    best, history = None, {}
    for i, (label, run) in enumerate(zip(labels, runs)):  # in start order, as one after the other would
        history[label] = {**run.history, "selection_worst": run.best_worst}
        if best is None or run.best_worst < best.best_worst:
            best, best_label, best_i = run, label, i
    # The corner polish (table rule) refines the best start only: it costs about a start's main steps.
    best = pl.polish_run(jax.random.fold_in(key, 100 + best_i), geometry, workspace, samples, best, settings,
                         progress=bar)
    if "corners" in best.history:
        history[best_label] = {**best.history, "selection_worst": best.best_worst}
    if bar is not None:
        bar.close()
    history["trace_count"] = step.trace_count()
    chosen, nominals, worst, table = order[0], cands[order[0]], scores[order[0]], tables[order[0]]
    if best.best_worst < worst:
        chosen, nominals, worst, table = f"optimised from {best_label}", best.nominals, best.best_worst, best.table
    history["chosen"] = chosen
    return Placement(nominals, cands, scores, history, chosen, worst, tuple(start_order[:starts]), table)


def rule_name(geometry) -> str:
    """Which constants :func:`r_star_and_k` uses for ``geometry``: ``"Lemmas 1, 2"`` (the
    stylus) or ``"generic Lipschitz"``."""
    return "Lemmas 1, 2" if _bounds.has_lemma_constants(geometry) else "generic Lipschitz"


def r_star_and_k(geometry, nominal=None, rho_target: float = RHO_TARGET, d: float = ERROR_MM, step_mm: float = STEP_MM):
    """``(r* mm, K)`` of the Jacobian-refresh rule ``K = floor(r* / (v T))`` (docs/theory.md#refresh).

    The stylus uses its Lemma constants (:func:`hapjax.design._objectives.r_star`); an
    unattainable target gives ``(0, 0)``. Another mechanism uses the generic constants
    (:func:`hapjax.bounds.r_star_lipschitz`, ``d`` in its error norm): ``(0, 0)`` where the
    target is unattainable, ``(nan, None)`` where the mechanism cannot supply the bound's data
    (its Lipschitz constants) for this nominal and radius."""
    if _bounds.has_lemma_constants(geometry):
        r = float(obj.r_star(geometry, rho_target, d, nominal))
        return r, int(math.floor(r / step_mm))
    try:
        r = float(_bounds.r_star_lipschitz(geometry, rho_target, d, nominal=nominal))
    except ValueError as err:
        if "unattainable" in str(err):
            return 0.0, 0
        return math.nan, None
    return r, int(math.floor(r / step_mm)) if math.isfinite(r) else None


def smallest_count(
    key, geometry, workspace, *, samples: pl.TrainingSamples = pl.TrainingSamples(),
    settings: pl.PlacementSettings = pl.PlacementSettings(), rho_target: float = RHO_TARGET, count_max: int = 256,
    factor: int = 5, progress=None,
) -> dict:
    """The smallest ``M <= count_max`` whose placed nominals (:func:`place_nominals`, one start
    from the best of k-means and the small grids) reach a held-out worst measured ``ρ̂ <=
    rho_target``: doubling ``M = 1, 2, 4, ...``, then bisection between the last failure and the
    first success (which assumes the worst case falls with ``M``; every tried ``M`` is reported).
    ``ρ̂`` is measured from initial errors of the settings' ``d`` (mm).

    Returns ``{"smallest": M or None, "tried": {M: held-out figures}}``.
    """
    if count_max < 1:
        raise InputError(f"count_max must be positive, got {count_max}")
    workspace = pl.check_workspace(workspace, geometry)
    held = held_out_set(key, workspace, samples, geometry, factor)
    tried = {}

    def worst(m):
        p = place_nominals(jax.random.fold_in(key, m), geometry, workspace, m, samples=samples, settings=settings,
                           starts=1, max_grid_factor=4)
        tried[m] = evaluate_nominals(geometry, p.nominals, held, jax.random.fold_in(key, 1 << 21), d=settings.d)
        if progress is not None:
            progress(f"  M = {m}: held-out worst rho {tried[m]['rho']['worst']:.4f}, sigma(E) {tried[m]['sigma_e']['worst']:.4f}")
        return tried[m]["rho"]["worst"]

    lo, hi, m = 0, None, 1
    while m <= count_max:
        if worst(m) <= rho_target:
            hi = m
            break
        lo, m = m, 2 * m
    if hi is None:
        return {"smallest": None, "count_max": count_max, "tried": tried}
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if worst(mid) <= rho_target:
            hi = mid
        else:
            lo = mid
    return {"smallest": hi, "count_max": count_max, "tried": {str(k): v for k, v in sorted(tried.items())}}
