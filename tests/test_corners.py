"""The table rule's cell corners (docs/tables.md#corners): the corner poses are the cells'
corners, their worst σ(E) is the brute-force one, the corner-aware assignment minimises
max(sampled, corner) worst per cell and is a fixed point, and the polish never returns worse
than its start, scores as it reports, and lowers the corner-aware worst case it trains on."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapjax.design import _corners as co
from hapjax.design import _objectives as obj
from hapjax.design import _placement as pl
from hapjax.design import _table as tb

SHAPE = (2, 1, 1, 3, 2)
SMALL = pl.TrainingSamples(n_base=256, n_selection=512, n_pool=512, n_hard=64, rounds=2)


@pytest.fixture(scope="module")
def nominals(stylus):
    g, ws = stylus
    return pl.grid_nominals(ws, (1, 1, 1, 2, 2), g)


def _table(g, ws, assignment=None):
    cells = int(np.prod(SHAPE))
    return pl.cell_table(g, ws, SHAPE, np.zeros(cells, np.int32) if assignment is None else assignment)


def test_corner_poses_are_the_cells_corners(stylus):
    g, ws = stylus
    t = _table(g, ws)
    x, rows = co.corner_poses(g, t)
    assert x.shape == (int(np.prod([c + 1 for c in SHAPE])), g.n) and rows.shape == (int(np.prod(SHAPE)), 2 ** len(SHAPE))
    lo, hi = tb.NominalTable.uniform(g, ws, SHAPE).boxes()
    coords = np.asarray(pl.map_coordinates(g, x))
    for c in range(lo.shape[0]):
        want = {tuple(np.where(b, hi[c], lo[c])) for b in itertools.product([0, 1], repeat=len(SHAPE))}
        got = {tuple(v) for v in coords[rows[c]]}
        assert len(got) == len(want)
        for v in got:  # the round trip pose -> coordinates, to round-off
            assert min(np.max(np.abs(np.subtract(v, w))) for w in want) < 1e-9


def test_corner_worst_is_the_brute_force_maximum(stylus, nominals):
    g, ws = stylus
    t = _table(g, ws)
    got = co.corner_worst(g, nominals, t)
    # Reference: each cell's own box corners (not the shared corner grid), every pair evaluated.
    lo, hi = tb.NominalTable.uniform(g, ws, SHAPE).boxes()
    bits = np.array(list(itertools.product([0, 1], repeat=len(SHAPE))), bool)
    coords = np.where(bits[None], hi[:, None], lo[:, None])  # (C, 2^k, k)
    x = pl.poses_from_map(g, jnp.asarray(coords))
    jinv = jnp.linalg.inv(g.jacobian(nominals))
    ref = obj.error_sigma(g, jinv[:, None, None], g.jacobian(x)[None])  # (M, C, 2^k)
    np.testing.assert_allclose(got, np.asarray(ref).max(axis=-1).T, rtol=1e-12)


def test_an_unreachable_corner_is_left_out_and_infinite_values_never_train(stylus, nominals):
    g, ws = stylus
    t = _table(g, ws)
    x, rows = co.corner_poses(g, t)
    full = co.corner_worst(g, nominals, t, (x, rows))
    jinv = jnp.linalg.inv(g.jacobian(nominals))
    sig = np.asarray(obj.error_sigma(g, jinv[:, None], g.jacobian(x)[None])).T  # (P, M)
    bad = int(rows[0, np.argmax(sig[rows[0], 0])])  # cell 0's worst corner for nominal 0, made unreachable
    cut = co.corner_worst(g, nominals, t, (x.at[bad].set(jnp.nan), rows))
    for c in range(rows.shape[0]):
        keep = [r for r in rows[c] if r != bad]
        np.testing.assert_allclose(cut[c], sig[keep].max(axis=0), rtol=1e-12)
    touched = np.any(rows == bad, axis=1)
    assert np.all(np.isfinite(cut)) and np.any(cut[touched] < full[touched])
    np.testing.assert_array_equal(cut[~touched], full[~touched])
    # The polish trains on the largest finite values only; with none, nothing.
    v = np.array([0.3, np.inf, 0.9, np.nan, 0.5])
    np.testing.assert_array_equal(co.top_finite(v, 2), [2, 4])
    np.testing.assert_array_equal(co.top_finite(v, 5), [2, 4, 0, 2, 2])
    assert co.top_finite(np.array([np.inf, np.nan]), 1) is None


def test_corner_aware_assignment_minimises_the_combined_worst(stylus, nominals):
    g, ws = stylus
    x = pl.sample_box(jax.random.key(3), ws, 2048, g)
    t = co.reassign_with_corners(g, nominals, x, _table(g, ws))
    combined = np.maximum(pl.cell_worst(g, nominals, x, t), co.corner_worst(g, nominals, t))
    a = np.asarray(t.assignment)
    np.testing.assert_array_equal(combined[np.arange(a.size), a], combined.min(axis=1))
    np.testing.assert_array_equal(np.asarray(co.reassign_with_corners(g, nominals, x, t).assignment), a)  # fixed point
    # The public table builder agrees; the samples-only table ranks some cell otherwise here.
    np.testing.assert_array_equal(tb.sampled_table(g, nominals, x, SHAPE, ws, corners=True).assignment, a)
    assert not np.array_equal(tb.sampled_table(g, nominals, x, SHAPE, ws).assignment, a)


def test_polish_never_returns_worse_than_its_start_and_lowers_its_target(stylus, nominals):
    g, ws = stylus
    key = jax.random.key(5)
    x = jnp.concatenate([SMALL.base_set(key, ws, g), SMALL.pool(key, ws, g, 0)])
    sel = SMALL.selection_set(key, ws, g)

    def score(noms, t):
        return float(jnp.max(pl.table_sigma_e(g, noms, sel, t)))

    start = co.reassign_with_corners(g, nominals, x, _table(g, ws))
    noms, t, best, hist = co.polish(g, ws, nominals, _table(g, ws), x, score, rounds=3, steps=15, top=256,
                                    learning_rate=0.01, smooth=obj.Smooth("lse", 0.003))
    assert best == min(hist["selection_worst"]) and hist["selection_worst"][0] == score(nominals, start)
    assert score(noms, t) == pytest.approx(best, rel=1e-12)  # scores as reported, with its table
    # What it trains on: the corner-aware worst case over the training poses and the corners.
    def target(n, tab):
        return float(np.max(np.take_along_axis(
            np.maximum(pl.cell_worst(g, n, x, tab), co.corner_worst(g, n, tab)),
            np.asarray(tab.assignment)[:, None], axis=1)))
    assert hist["active_max"][0] == pytest.approx(target(nominals, start), rel=1e-9)
    final = pl.params_from_nominals(noms, ws, g)
    assert np.all(np.abs(np.asarray(final)) <= 1 + 1e-12)  # nominals stay in the workspace
    assert min(hist["active_max"][1:] + [target(noms, t)]) < hist["active_max"][0]


def test_placement_polishes_table_runs_and_checks_its_settings(stylus):
    g, ws = stylus
    settings = pl.PlacementSettings(assignment="table", table_shape=SHAPE, steps=6, batch=128, probes=16,
                                    corner_rounds=2, corner_steps=5, corner_top=128)
    assert settings.polish_steps == 10 and dataclasses.replace(settings, assignment="best").polish_steps == 0
    run = pl.run_placement(jax.random.key(6), g, ws, SMALL, pl.grid_nominals(ws, (1, 1, 1, 2, 2), g), settings)
    h = run.history["corners"]["selection_worst"]
    assert len(h) == 3 and run.best_worst == min(h)
    assert run.training.shape[0] == SMALL.n_base + SMALL.n_hard + SMALL.rounds * SMALL.n_pool
    # Without the polish, then polished: the same result (the polish starts from the run's best).
    plain = pl.run_placement(jax.random.key(6), g, ws, SMALL, pl.grid_nominals(ws, (1, 1, 1, 2, 2), g), settings,
                             polish=False)
    assert "corners" not in plain.history
    again = pl.polish_run(jax.random.key(6), g, ws, SMALL, plain, settings)
    np.testing.assert_array_equal(np.asarray(again.nominals), np.asarray(run.nominals))
    assert again.best_worst == run.best_worst
    for bad in ({"corner_rounds": -1}, {"corner_steps": 0}, {"corner_top": 0}, {"corner_learning_rate": 0.0},
                {"corner_rounds": True}):
        with pytest.raises(ValueError, match="corner_"):
            pl.PlacementSettings(assignment="table", **bad)
