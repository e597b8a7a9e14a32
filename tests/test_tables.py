"""Nominal tables (docs/tables.md): the dilation bounds how far an estimate's map coordinates
can move, the certificate is never below a sampled-plus-ascent worst case over the dilated
cells (adversarial starts included), the table's lookup and JSON round-trip, and the maps and
held-out figures use the table's nominal."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax.design import _design as de
from hapjax.design import _objectives as obj
from hapjax.design import _placement as pl
from hapjax.design import _table as tb

NAMES = ("stylus", "gough_stewart", "delta")


def _small_workspace(m):
    """A box a quarter of the default's width about its centre (keeps the certificates quick)."""
    lo, hi = (np.asarray(a, np.float64) for a in pl._box(m.default_workspace()))
    mid, half = 0.5 * (lo + hi), 0.125 * (hi - lo)
    return hj.Box(tuple(mid - half), tuple(mid + half))


@pytest.mark.parametrize("name", NAMES)
def test_dilation_bounds_the_estimates_coordinates(name):
    m = hj.default_geometry(name).astype(jnp.float64)
    ws = m.default_workspace()
    d = 1.0
    dil = np.asarray(m.coordinate_dilation(d, ws))
    x = hj.sample_poses(jax.random.key(0), m, 4000, ws)
    z = jax.random.normal(jax.random.key(1), x.shape, jnp.float64)
    w = np.ones(m.n) if m.error_weights is None else np.asarray(m.error_weights)
    e = d * z / jnp.linalg.norm(z * w, axis=-1, keepdims=True)  # |W e| = d
    axis = np.asarray(jax.random.randint(jax.random.key(2), (1000,), 0, m.n))
    sign = np.where(np.arange(1000) % 2, 1.0, -1.0)
    e = e.at[:1000].set(jnp.asarray(np.eye(m.n)[axis] * (sign * d)[:, None] / w))  # along one chart axis
    moved = np.abs(np.asarray(m.coordinates(x + e)) - np.asarray(m.coordinates(x)))
    assert np.all(moved <= dil * (1 + 1e-9) + 1e-12), (moved.max(0), dil)
    assert np.all(moved.max(0) >= 0.2 * dil)  # and is not vacuous


def test_cell_of_and_nominal_of():
    g = hj.default_geometry()
    ws = g.default_workspace()
    t = tb.NominalTable.uniform(g, ws, (2, 1, 1, 3, 1), assignment=[0, 1, 2, 3, 4, 5])
    lo, hi = t.lower, t.upper
    mid = 0.5 * (lo + hi)
    assert t.cell_of(mid) == 0 * 3 + 1 + 3  # x upper half (cell 1 of 2), azimuth middle third
    assert t.cell_of(lo) == 0 and t.cell_of(hi) == t.cells - 1  # the upper faces belong to the last cells
    outside = lo - 1.0
    assert t.cell_of(outside) == -1 and t.nominal_of(outside) == -1
    assert t.cell_of(outside, clamp=True) == 0
    assert t.cell_of(np.full(5, np.nan), clamp=True) == -1
    pts = lo + np.random.default_rng(0).uniform(-0.1, 1.1, (500, 5)) * (hi - lo)
    jit_cells = np.asarray(jax.jit(lambda c: t.cell_of(c, clamp=True))(jnp.asarray(pts)))
    assert np.array_equal(jit_cells, t.cell_of(pts, clamp=True))
    np_nom = t.nominal_of(pts)
    assert np.array_equal(np.asarray(t.nominal_of(jnp.asarray(pts))), np_nom)
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    assert np.all((np_nom >= 0) == inside)
    # The jitted lookup of poses that the held-out figures use is nominal_of of their coordinates:
    # inside, outside, on the inner and outer edges, non-finite.
    edge = np.stack([np.asarray([e[i % e.size] for e in t.edges]) for i in range(4)])
    pts = np.concatenate([pts, edge, np.full((1, 5), np.nan)])
    x = g.poses_from_coordinates(jnp.asarray(pts))
    coords = np.asarray(pl.map_coordinates(g, x), np.float64)
    edges = tuple(jnp.asarray(e) for e in t.edges)
    got = np.asarray(tb._table_lookup(g, edges, jnp.asarray(t.assignment, jnp.int32), x))
    assert np.array_equal(got, t.nominal_of(coords)) and got[-1] == -1 and np.any(got == -1) and np.any(got >= 0)


def test_table_json_round_trip_and_errors(tmp_path):
    g = hj.default_geometry()
    ws = g.default_workspace()
    noms = np.asarray(pl.grid_nominals(ws, (1, 1, 2, 1, 1), g))
    t = tb.NominalTable.uniform(g, ws, (1, 1, 2, 2, 1), assignment=[0, 1, 1, 0])
    path = tmp_path / "n.json"
    hj.save_nominals(noms, path, table=t, mechanism="stylus", certified_workspace_rho=0.9)
    back = hj.load_table(path, g)
    assert back.axes == t.axes and np.array_equal(back.assignment, t.assignment)
    assert all(np.array_equal(a, b) for a, b in zip(back.edges, t.edges))
    assert np.array_equal(hj.load_nominals(path, g), noms)
    data = json.loads(path.read_text())
    assert set(data["table"]) == {"axes", "edges", "assignment"}
    bad = dict(data, table=dict(data["table"], assignment=[0, 1, 2, 0]))
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="2 nominals"):
        hj.load_table(path, g)
    path.write_text(json.dumps(dict(data, table=dict(data["table"], axes=["x", "y", "z", "a", "b"]))))
    with pytest.raises(ValueError, match="map coordinates"):
        hj.load_table(path, g)
    path.write_text(json.dumps(dict(data, table=dict(data["table"], edges=[[0, 1]] * 4 + [[1, 0]]))))
    with pytest.raises(ValueError, match="increasing"):
        hj.load_table(path, g)
    path.write_text(json.dumps({"nominal_poses_mm": noms.tolist()}))
    assert hj.load_table(path, g) is None


@functools.partial(jax.jit, static_argnames=("steps",))
def _ascend_in_box(m, noms, j, lo, hi, u0, steps=40):
    """Sign-gradient ascent of σ(E(x; x0_j)) in map coordinates, kept in the box [lo, hi]
    (jitted once per mechanism: every cell has the same shapes)."""

    def total(u):
        jinv = jnp.linalg.inv(m.jacobian(noms[j]))
        e = obj.weigh(m, jnp.eye(m.n) - jinv @ m.jacobian(m.poses_from_coordinates(u)))
        return jnp.sum(obj.top_singular_value(e))

    size = 0.1 * (hi - lo)

    def body(k, u):
        return jnp.clip(u + size * (1 - k / steps) * jnp.sign(jax.grad(total)(u)), lo, hi)

    return jax.lax.fori_loop(0, steps, body, u0)


@pytest.mark.parametrize("name", NAMES)
def test_certificate_is_never_below_sampled_plus_ascent(name):
    m = hj.default_geometry(name).astype(jnp.float64)
    ws = _small_workspace(m)
    noms = np.asarray(pl.grid_nominals(ws, (2,) + (1,) * (len(m.workspace_axes) - 1), m))
    shape = (2,) * len(m.workspace_axes)
    cert = tb.certify_table(m, noms, ws, shape, d=1.0, budget=4096)
    assert cert.table.cells == 2 ** len(shape) and np.all(np.isfinite(cert.rho))
    assert np.all(cert.rho >= cert.delta) and np.all(cert.delta >= cert.lower - 1e-12)
    lo_c, hi_c = cert.table.boxes()
    ws_lo, ws_hi = pl._box(ws)
    lo_c, hi_c = np.maximum(lo_c - cert.dilation, ws_lo), np.minimum(hi_c + cert.dilation, ws_hi)
    rng = np.random.default_rng(0)
    k = lo_c.shape[1]
    for c in range(cert.table.cells):
        # Random points and the box's corners (adversarial starts), then ascent within the box.
        corners = lo_c[c] + (hi_c[c] - lo_c[c]) * ((np.arange(2**k)[:, None] >> np.arange(k)) & 1)
        u0 = np.concatenate([corners, lo_c[c] + rng.uniform(0, 1, (200, k)) * (hi_c[c] - lo_c[c])])
        j = int(cert.table.assignment[c])
        u = _ascend_in_box(m, jnp.asarray(noms), j, jnp.asarray(lo_c[c]), jnp.asarray(hi_c[c]), jnp.asarray(u0))
        x = m.poses_from_coordinates(u)
        worst = float(jnp.max(hj.bounds.sigma_e(m, x, jnp.asarray(noms[j]))))
        assert worst <= cert.delta[c] + 1e-12, (name, c, worst, cert.delta[c])
        r = float(jnp.max(m.distance(x, jnp.asarray(noms[j]))))
        assert r <= cert.radius[c] + 1e-9
    assert cert.value == pytest.approx(float(np.max(cert.rho)))


def test_refinement_tightens_the_certificate():
    g = hj.default_geometry().astype(jnp.float64)
    ws = _small_workspace(g)
    noms = np.asarray(pl.grid_nominals(ws, (1, 1, 2, 1, 1), g))
    coarse = tb.certify_table(g, noms, ws, (1, 1, 2, 1, 1), budget=64)
    fine = tb.certify_table(g, noms, ws, (1, 1, 2, 1, 1), budget=8192)
    assert fine.value < coarse.value and fine.evaluations > coarse.evaluations
    assert fine.value >= float(np.max(fine.lower)) + float(np.min(fine.epsilon))


def test_the_certified_assignment_follows_the_nominals_not_their_order():
    g = hj.default_geometry().astype(jnp.float64)
    ws = _small_workspace(g)
    noms = np.asarray(pl.grid_nominals(ws, (1, 1, 4, 1, 1), g))
    cert = tb.certify_table(g, noms, ws, (1, 1, 4, 1, 1), budget=2048)
    other = tb.certify_table(g, noms[::-1].copy(), ws, (1, 1, 4, 1, 1), budget=2048)
    assert list(other.table.assignment) == [3 - int(j) for j in cert.table.assignment]
    np.testing.assert_allclose(other.rho, cert.rho, rtol=1e-9)


def test_held_out_figures_use_the_tables_nominal():
    g = hj.default_geometry().astype(jnp.float64)
    ws = g.default_workspace()
    noms = pl.grid_nominals(ws, (1, 1, 2, 1, 1), g)
    x = pl.sample_box(jax.random.key(3), ws, 2000, g)
    # A table that gives every pose the far nominal: worse than the nearest rule.
    far = tb.NominalTable.uniform(g, ws, (1, 1, 2, 1, 1), assignment=[1, 0])
    near = tb.NominalTable.uniform(g, ws, (1, 1, 2, 1, 1), assignment=[0, 1])
    key = jax.random.key(0)
    a = de.evaluate_nominals(g, noms, x, key, table=far)
    b = de.evaluate_nominals(g, noms, x, key, table=near)
    c = de.evaluate_nominals(g, noms, x, key)
    assert a["sigma_e"]["worst"] > b["sigma_e"]["worst"]
    assert b["sigma_e"]["worst"] == pytest.approx(c["sigma_e"]["worst"], rel=1e-12)  # z halves = nearest here
    idx = tb.table_indices(g, far, x)
    s = hj.bounds.sigma_e(g, x, jnp.asarray(noms)[idx])
    assert a["sigma_e"]["worst"] == pytest.approx(float(jnp.max(s)), rel=1e-12)
    small = tb.NominalTable.uniform(g, _small_workspace(g), (1, 1, 2, 1, 1), assignment=[0, 1])
    with pytest.raises(ValueError, match="outside every cell"):
        de.evaluate_nominals(g, noms, x, key, table=small)


def test_best_rule_is_the_pointwise_best_nominal():
    g = hj.default_geometry().astype(jnp.float64)
    ws = g.default_workspace()
    noms = pl.grid_nominals(ws, (1, 1, 2, 2, 2), g)
    x = pl.sample_box(jax.random.key(5), ws, 500, g)
    s = np.stack([np.asarray(hj.bounds.sigma_e(g, x, noms[j])) for j in range(noms.shape[0])], -1)
    np.testing.assert_allclose(np.asarray(pl.sigma_e_best(g, noms, x)), s.min(-1), rtol=1e-10)
    t = tb.sampled_table(g, noms, x, (2, 2, 2, 2, 2), ws)
    v = np.asarray(hj.bounds.sigma_e(g, x, noms[tb.table_indices(g, t, x)]))
    assert v.max() >= s.min(-1).max() - 1e-12  # a table is never better than the pointwise best


def test_map_with_a_table_uses_the_cells_nominal():
    g = hj.default_geometry()
    ws = g.default_workspace()
    noms = np.asarray(pl.grid_nominals(ws, (1, 1, 2, 1, 1), g))
    far = tb.NominalTable.uniform(g, ws, (1, 1, 2, 1, 1), assignment=[1, 0])
    spec = hj.MapSpec(samples=4000, bins=2, axes=("z",))
    plain = hj.run_map(spec, g, noms)
    tabled = hj.run_map(hj.MapSpec(samples=4000, bins=2, axes=("z",), table=far), g, noms)
    # Under the far table, z's lower half is served by nominal 1 only and the upper by 0 only;
    # the nearest nominal serves each half mostly by its own.
    counts, near = tabled["nominal_counts"], plain["nominal_counts"]
    assert counts[0, 0] == 0 and counts[1, 1] == 0 and counts[0, 1] > 0 and counts[1, 0] > 0
    assert near[0, 0] > near[0, 1] and near[1, 1] > near[1, 0]
    assert counts.sum() == near.sum()
    with pytest.raises(ValueError, match="not inside the table"):
        small = tb.NominalTable.uniform(g, _small_workspace(g), (1, 1, 2, 1, 1), assignment=[0, 1])
        hj.run_map(hj.MapSpec(samples=4000, bins=2, axes=("z",), table=small), g, noms)


def test_same_table_compares_axes_edges_and_assignment():
    """Two tables are the same only with equal axes, edges and assignment (the command line
    reuses a held-out evaluation only then)."""
    import dataclasses

    from hapjax.design import _table as tb

    g = hj.default_geometry()
    a = hj.NominalTable.uniform(g, hj.default_workspace(), (2, 2, 1, 2, 2))
    assert tb.same_table(a, dataclasses.replace(a))
    moved = a.assignment.copy()
    moved[3] = 1
    assert not tb.same_table(a, dataclasses.replace(a, assignment=moved))
    edges = list(a.edges)
    edges[0] = edges[0] + 1.0
    assert not tb.same_table(a, dataclasses.replace(a, edges=tuple(edges)))
    assert not tb.same_table(a, hj.NominalTable.uniform(g, hj.default_workspace(), (2, 2, 1, 4, 1)))
