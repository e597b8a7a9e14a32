"""Placement trained on the table rule (docs/tables.md#placement): the jitted cell lookup is the
table's own, the training values are the table's σ(E), re-assignment never raises a cell's
sampled worst case, the gradient in the nominals matches finite differences, the step compiles
once whatever the assignment, and a run never returns worse than its start."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hapjax.design import _design as de
from hapjax.design import _placement as pl
from hapjax.design import _table as tb

SHAPE = (2, 1, 2, 3, 2)
SMALL = pl.TrainingSamples(n_base=256, n_selection=512, n_pool=512, n_hard=64, rounds=3)


@pytest.fixture(scope="module")
def poses(stylus):
    g, ws = stylus
    return pl.sample_box(jax.random.key(0), ws, 2048, g)


def _random_table(g, ws, key, count):
    a = jax.random.randint(key, (int(np.prod(SHAPE)),), 0, count)
    return pl.cell_table(g, ws, SHAPE, a), tb.NominalTable.uniform(g, ws, SHAPE, np.asarray(a))


def _nominals(g, ws, key, count):
    return pl.sample_box(key, ws, count, g, start=1 << 20)


def test_table_cells_equal_the_tables_clamped_lookup(stylus):
    g, ws = stylus
    ct, nt = _random_table(g, ws, jax.random.key(1), 4)
    lo, hi = nt.lower, nt.upper
    # Inside, outside (clamped) and exactly on inner and outer edges.
    u = jax.random.uniform(jax.random.key(2), (4000, lo.size), jnp.float64, -0.3, 1.3)
    coords = np.asarray(lo + u * (hi - lo))
    edges = np.stack([np.asarray([e[i % e.size] for e in nt.edges]) for i in range(6)])
    coords = np.concatenate([coords, edges])
    got = np.asarray(pl.table_cells(ct.edges, jnp.asarray(coords)))
    np.testing.assert_array_equal(got, nt.cell_of(coords, clamp=True))
    assert got.min() >= 0 and got.max() < nt.cells


def _full_cell_max(g, noms, x, cell, cells):
    """Every pair's σ, its cell's maximum on the host: the reference for the screened evaluation."""
    m = noms.shape[0]
    i, j = np.divmod(np.arange(x.shape[0] * m), m)
    sig = jax.jit(pl._pair_sigmas)(g, pl._inverse_jacobians(g, noms), pl._jacobians(g, x), jnp.asarray(i), jnp.asarray(j))
    want = np.full((cells, m), -np.inf)
    np.maximum.at(want, (cell[i], j), np.asarray(sig))
    return want


def test_screened_cell_maxima_equal_every_pair_evaluated(stylus, poses):
    g, ws = stylus
    noms = _nominals(g, ws, jax.random.key(11), 5)
    ct, _ = _random_table(g, ws, jax.random.key(12), 5)
    cells = int(ct.assignment.shape[0])
    x = poses.at[7].set(jnp.nan)  # a NaN pose counts as inf in its cell, for every nominal
    cell = np.asarray(pl.table_cells(ct.edges, pl.map_coordinates(g, x)))
    x, cell = x[cell != 2], cell[cell != 2]  # cell 2 stays empty: -inf
    want = _full_cell_max(g, noms, x, cell, cells)
    assert np.all(want[2] == -np.inf) and np.any(want == np.inf) and np.isfinite(want).sum() > cells
    # XLA rounds the same products differently in programs of other shapes: a few ulps. A
    # screened-out maximum would be another pose's value, far beyond that.
    close = dict(rtol=8 * np.finfo(np.float64).eps, atol=0)
    for chunk in (x.shape[0], 300, 64):  # one chunk, a padded last chunk, many chunks
        np.testing.assert_allclose(pl.cell_max_sigma(g, noms, x, cell, cells, chunk=chunk), want, **close)
    # Most pairs are screened out; with no room for the rest the count says so.
    floor, jinv, jx, cell = jnp.asarray(want), pl._inverse_jacobians(g, noms), pl._jacobians(g, x), jnp.asarray(cell)
    got, count = pl._cell_max_screened(g, jinv, jx, cell, floor, cells=cells, capacity=256)
    assert 0 < int(count) < x.shape[0] * noms.shape[0] // 4
    np.testing.assert_allclose(np.asarray(got), want, **close)
    _, count = pl._cell_max_screened(g, jinv, jx, cell, jnp.full_like(floor, -jnp.inf), cells=cells, capacity=8)
    assert int(count) > 8
    # cell_worst is the same maximum over the table's own cells.
    np.testing.assert_allclose(pl.cell_worst(g, noms, x, ct), want, **close)


def test_table_sigma_e_equals_the_tables_sigma_e(stylus, poses):
    g, ws = stylus
    noms = _nominals(g, ws, jax.random.key(3), 5)
    ct, nt = _random_table(g, ws, jax.random.key(4), 5)
    got = np.asarray(pl.table_sigma_e(g, noms, poses, ct))
    np.testing.assert_allclose(got, tb.sigma_e_table(g, noms, nt, poses), rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(pl.table_nominals(g, ct, poses)), tb.table_indices(g, nt, poses))


def test_reassignment_never_raises_a_cells_sampled_worst(stylus, poses):
    g, ws = stylus
    noms = _nominals(g, ws, jax.random.key(5), 6)
    ct, _ = _random_table(g, ws, jax.random.key(6), 6)
    cells = np.asarray(pl.table_cells(ct.edges, pl.map_coordinates(g, poses)))
    x = poses[np.flatnonzero(cells >= 3)]  # cells 0, 1 and 2 stay empty
    new = pl.reassign_table(g, noms, x, ct)
    worst = pl.cell_worst(g, noms, x, ct)
    rows = np.arange(worst.shape[0])
    old_a, new_a = np.asarray(ct.assignment), np.asarray(new.assignment)
    assert np.all(worst[rows, new_a] <= worst[rows, old_a])
    np.testing.assert_allclose(worst[rows, new_a], worst.min(axis=1))  # each cell at its best
    empty = np.all(worst == -np.inf, axis=1)
    assert np.array_equal(np.flatnonzero(empty), [0, 1, 2]) and np.array_equal(new_a[empty], old_a[empty])
    assert np.any(new_a != old_a)
    # The table's sampled worst case over x is the max over its cells.
    np.testing.assert_allclose(np.max(np.asarray(pl.table_sigma_e(g, noms, x, new))), np.max(worst[rows, new_a]))
    assert np.array_equal(np.asarray(pl.reassign_table(g, noms, x, new).assignment), new_a)  # a fixed point


def test_table_sigma_e_gradient_matches_finite_differences(stylus, poses):
    g, ws = stylus
    noms = _nominals(g, ws, jax.random.key(7), 3)
    ct, _ = _random_table(g, ws, jax.random.key(8), 3)
    f = jax.jit(lambda n: jnp.sum(pl.table_sigma_e(g, n, poses[:256], ct)))
    v = jax.random.normal(jax.random.key(9), noms.shape, noms.dtype)
    h = 1e-5
    fd = (f(noms + h * v) - f(noms - h * v)) / (2 * h)
    np.testing.assert_allclose(jnp.vdot(jax.grad(f)(noms), v), fd, rtol=1e-5)


def test_table_step_compiles_once_across_reassignments(stylus):
    g, ws = stylus
    settings = pl.PlacementSettings(assignment="table", table_shape=SHAPE, steps=9, batch=128, probes=16)
    optimizer = optax.adam(settings.learning_rate)
    start = pl.grid_nominals(ws, (1, 1, 1, 2, 2), g)
    # Three assignments and three starts: one trace.
    step = pl.make_step(settings, g, ws, optimizer)
    x = SMALL.base_set(jax.random.key(2), ws, g)
    one = jnp.asarray(1.0, jnp.float64)
    for seed in range(3):
        ct, _ = _random_table(g, ws, jax.random.key(10 + seed), 4)
        u = pl.params_from_nominals(_nominals(g, ws, jax.random.key(seed), 4), ws, g)
        step(u, optimizer.init(u), x, jax.random.key(seed), one, one, ct)
    assert step.trace_count() == 1
    ascents = pl._ascend._cache_size()
    for seed in range(2):
        ct, _ = _random_table(g, ws, jax.random.key(20 + seed), 4)
        step.ascend(start, x[:16], table=ct)
    assert pl._ascend._cache_size() <= ascents + 1


def test_table_run_never_returns_worse_than_its_start(stylus):
    g, ws = stylus
    settings = pl.PlacementSettings(assignment="table", table_shape=SHAPE, steps=9, batch=128, probes=16,
                                    learning_rate=0.03, corner_rounds=0)  # the corner polish: test_corners.py
    start = pl.grid_nominals(ws, (1, 1, 1, 2, 2), g)
    key = jax.random.key(4)
    step = pl.make_step(settings, g, ws, optax.adam(settings.learning_rate))
    run = pl.run_placement(key, g, ws, SMALL, start, settings, step=step)
    assert step.trace_count() == 1 and len(run.history["reassigned_cells"]) == SMALL.rounds  # re-assigned each round
    h = run.history["round_selection_worst"]
    assert run.best_worst == min(h) <= h[0]
    # The returned nominals score as reported with the returned table.
    sel = SMALL.selection_set(key, ws, g)
    hard = pl.hard_values_fn(g, "table", run.table)
    ascend = pl.ascent_fn(g, ws, rule="table", table=run.table)
    assert pl.selection_score(hard, ascend, run.nominals, sel, settings.probes) == pytest.approx(run.best_worst,
                                                                                                 rel=1e-12)
    # place_nominals: never above its best baseline, each with its own fitted table.
    # With the corner polish: the baselines' tables are corner-aware too.
    polished = dataclasses.replace(settings, corner_rounds=1, corner_steps=3, corner_top=128)
    p = de.place_nominals(key, g, ws, 4, samples=SMALL, settings=polished, starts=2)
    runs = [h for h in p.history.values() if isinstance(h, dict)]
    assert len(runs) == 2 and sum("corners" in h for h in runs) == 1  # only the best start is polished
    assert p.selection_worst <= min(p.selection_scores.values())
    assert isinstance(p.table, pl.CellTable) and np.asarray(p.table.assignment).max() < 4


def test_table_settings_are_checked():
    with pytest.raises(ValueError, match="reassign_every"):
        pl.PlacementSettings(assignment="table", reassign_every=0)
    with pytest.raises(ValueError, match="table_shape"):
        pl.PlacementSettings(assignment="table", table_shape=(2, 0, 2))
    assert pl.PlacementSettings(assignment="table").rule == "table"
