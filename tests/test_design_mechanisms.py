"""The design library on every mechanism through the protocol: placement, gradients and
geometry optimisation on the Gough–Stewart platform and the rotary delta (the stylus's own
results are pinned in test_design.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax.design import _design as de
from hapjax.design import _geometry_opt as go
from hapjax.design import _objectives as obj
from hapjax.design import _placement as pl

MECHANISMS = ["gough_stewart", "delta"]
# The placement and geometry runs compile the optimisers' steps for each mechanism (tens of
# seconds each): they are marked slow. Sizes keep the jitted shapes few.
SAMPLES = pl.TrainingSamples(n_base=128, n_selection=512, n_pool=256, n_hard=64, rounds=2)
PLACE = pl.PlacementSettings(steps=6, batch=128, probes=64)
GEO = go.GeometrySettings(steps=4, n_train=64, n_dense=192, dense_grid=2)


def _fd(f, x, v, h):
    return (f(x + h * v) - f(x - h * v)) / (2 * h)


@pytest.fixture(scope="module", params=MECHANISMS)
def mech(request):
    m = hj.default_geometry(request.param)
    return m, m.default_workspace()


def test_chart_sampling_and_baselines(mech):
    m, ws = mech
    k = len(m.workspace_axes)
    key = jax.random.key(0)
    x = pl.sample_box(key, ws, 40, m)
    # Pose i depends only on (key, start + i): disjoint index ranges give disjoint sets.
    np.testing.assert_array_equal(np.asarray(pl.sample_box(key, ws, 40, m, start=30))[:10], np.asarray(x[30:]))
    c = np.asarray(m.coordinates(x))
    assert x.shape == (40, m.n) and np.all(c >= np.asarray(ws.lower) - 1e-9) and np.all(c <= np.asarray(ws.upper) + 1e-9)
    u = pl.params_from_nominals(x, ws, m)
    np.testing.assert_allclose(pl.nominals_from_params(u, ws, m), x, atol=1e-10)
    np.testing.assert_allclose(pl.centre_nominals(ws, m)[0], m.nominal, atol=1e-12)  # the box is centred on it
    assert len(pl.grid_shapes(4, k)) == k + k * (k - 1) // 2  # 4 on one axis, or 2x2 on two
    g = pl.grid_nominals(ws, (2,) + (1,) * (k - 1), m)
    np.testing.assert_allclose(pl.params_from_nominals(g, ws, m)[:, 0], [-0.5, 0.5], atol=1e-12)
    assert pl.grid_label((2,) + (1,) * (k - 1), m.workspace_axes) == f"grid 2 ({m.workspace_axes[0]})"
    km = pl.kmeans_nominals(jax.random.key(1), x, 4, m, workspace=ws)
    assert km.shape == (4, m.n)
    uk, un = np.asarray(pl.params_from_nominals(km, ws, m)), np.asarray(u)
    assert np.all(np.abs(uk) <= 1 + 1e-12)  # valid poses of the box
    for x0 in np.asarray(km):
        dataclasses.replace(m, nominal=x0).validate()
    spread = lambda c: float(np.mean(np.min(np.sum((un[:, None] - c[None]) ** 2, -1), -1)))  # noqa: E731
    assert spread(uk) < spread(un[:4])
    # The nearest nominal in the mechanism's metric.
    (idx, r), d = jax.jit(lambda y, n: (obj.nearest(m, y, n), m.distance(y[:, None], n[None])))(x, km)
    np.testing.assert_array_equal(np.asarray(idx), np.argmin(np.asarray(d), axis=-1))
    np.testing.assert_allclose(r, np.min(np.asarray(d), axis=-1), rtol=1e-12)
    with pytest.raises(ValueError, match="map coordinates"):
        pl.check_workspace(hj.Box((0.0,) * (k + 1), (1.0,) * (k + 1)), m)


def test_sigma_gradients_match_finite_differences(mech):
    m, ws = mech
    x = pl.sample_box(jax.random.key(2), ws, 40, m)
    noms = pl.grid_nominals(ws, (2,) + (1,) * (len(ws.lower) - 1), m)
    field = m.design_parameters[0]

    def sigma(v, n):
        g = dataclasses.replace(m, **{field: v})
        s = obj.sigma_e_assigned(g, n, x)
        return obj.smooth_max(s, obj.Smooth("lse", 0.01)), (s, obj.nearest(g, x, n)[0])

    values = jax.jit(jax.value_and_grad(sigma, has_aux=True))  # one compilation: gradient and differences
    v0 = getattr(m, field)
    (_, (hard, idx)), gv = values(v0, noms)
    dv = jax.random.normal(jax.random.key(3), jnp.shape(v0), jnp.float64)
    fs = lambda v: values(v, noms)[0][0]  # noqa: E731
    np.testing.assert_allclose(jnp.sum(gv * dv), _fd(fs, v0, dv, 1e-6), rtol=1e-6, atol=1e-11)
    # σ(E) is that of W E W^{-1} with the nearest nominal (float64 NumPy reference).
    jac, jac0 = m.nominal_jacobians(x), m.nominal_jacobians(noms)
    e = np.eye(m.n) - np.linalg.inv(jac0)[np.asarray(idx)] @ jac
    w = np.ones(m.n) if m.error_weights is None else np.asarray(m.error_weights, np.float64)
    ref = np.linalg.svd(e * (w[:, None] / w[None, :]), compute_uv=False)[:, 0]
    np.testing.assert_allclose(hard, ref, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("name", [pytest.param("gough_stewart", marks=pytest.mark.slow), "delta"])
def test_robust_assignment_gradient_matches_finite_differences(name):
    m = hj.default_geometry(name)
    ws = m.default_workspace()
    x = pl.sample_box(jax.random.key(2), ws, 40, m)
    noms = pl.grid_nominals(ws, (2,) + (1,) * (len(ws.lower) - 1), m)

    def robust(n):
        v = pl.robust_sigma_e(m, n, x, 20.0, 2)
        return jnp.sum(v), (v, obj.sigma_e_assigned(m, n, x))

    values = jax.jit(jax.value_and_grad(robust, has_aux=True))
    (_, (rob, hard)), gr = values(noms)
    assert bool(jnp.all(rob >= hard - 1e-12))  # an upper bound of the nearest-nominal value
    dn = jax.random.normal(jax.random.key(4), noms.shape, jnp.float64)
    # h: σ(E) curves strongly in a rotation vector (rad), where a larger step's truncation error shows.
    np.testing.assert_allclose(jnp.vdot(gr, dn), _fd(lambda n: values(n)[0][0], noms, dn, 1e-6), rtol=1e-6, atol=1e-11)


@pytest.mark.slow
def test_placement_beats_the_centre_on_held_out_samples(mech):
    m, ws = mech
    key = jax.random.key(5)
    p = de.place_nominals(key, m, ws, 2, samples=SAMPLES, settings=PLACE, starts=1)
    assert p.nominals.shape == (2, m.n) and p.selection_worst <= min(p.selection_scores.values())
    held = de.held_out_set(key, ws, SAMPLES, m)
    assert held.shape[0] == 5 * SAMPLES.total
    e = de.evaluate_nominals(m, p.nominals, held, jax.random.key(6))
    centre = de.evaluate_nominals(m, pl.centre_nominals(ws, m), held, jax.random.key(6))
    assert e["samples"] == held.shape[0] and e["count"] == 2
    assert e["sigma_e"]["worst"] <= centre["sigma_e"]["worst"]
    assert all(np.isfinite(v) for v in (*e["rho"].values(), *e["sigma_e"].values()))
    assert abs(e["rho"]["worst"] - e["sigma_e"]["worst"]) < 0.1  # at d = 1 close to the linear rate


@pytest.mark.slow
def test_geometry_optimisation_lowers_the_objective_and_stays_valid(mech):
    m, ws = mech
    key = jax.random.key(7)
    res = go.optimize_geometry(key, m, ws, None, GEO)
    g = res.geometry
    g.validate()
    assert res.start is m and res.trace_count == 1 and res.start_moved < 1e-9
    assert all(v >= 0 for v in res.slacks.values()) and all(v >= 0 for v in res.start_slacks.values())
    for name in m.design_parameters:
        lo, hi = res.limits["bounds"][name]
        v = np.asarray(getattr(g, name))
        assert np.all((v > lo) & (v < hi))
    np.testing.assert_array_equal(np.asarray(g.nominal), np.asarray(m.nominal))  # kept unless freed
    if m.name == "delta":
        assert all(float(getattr(g, f)) > 0 for f in m.design_parameters)
    # Lower objective on the training poses, from the same start.
    x_train = pl.sample_box(key, ws, GEO.n_train, m)
    e0 = jnp.zeros((GEO.n_train, 1, m.n), jnp.float64)
    assert float(go.objective_value(GEO, g, x_train, e0)) < float(go.objective_value(GEO, m, x_train, e0))
    # Figures of the geometry as given and of the result; conditioning within its limit on fresh poses.
    b, a = res.figures["before"], res.figures["after"]
    np.testing.assert_allclose(b["cond_j0"], np.linalg.cond(np.asarray(m.jacobian(m.nominal))), rtol=1e-9)
    assert a["worst_cond_j"] <= res.limits["max_condition"]
    fresh = jnp.concatenate([go.check_set(ws, g, 3), pl.sample_box(jax.random.key(9), ws, 256, g)])
    cond = np.linalg.cond(np.asarray(g.jacobian(fresh)))
    assert np.all(np.isfinite(cond)) and cond.max() <= res.limits["max_condition"]


def test_design_constraints_are_checked_before_computing(mech):
    m, ws = mech
    with pytest.raises(ValueError, match="DesignConstraints"):
        go.check_start(m, go.GeometryConstraints(), ws)
    with pytest.raises(ValueError, match="rstar"):
        go.check_start(m, None, ws, go.GeometrySettings(objective="rstar"))
    with pytest.raises(ValueError, match="no design parameter"):
        go.check_start(m, go.DesignConstraints(parameters=("nominal",)), ws)
    field = m.design_parameters[0]
    v = np.asarray(getattr(m, field))
    outside = go.DesignConstraints(parameters=(field,), bounds=((field, float(v.max()) + 1.0, float(v.max()) + 2.0),))
    with pytest.raises(ValueError, match="outside its bounds"):
        go.check_start(m, outside, ws)
    go.check_start(m, dataclasses.replace(outside, project_start=True), ws)
    with pytest.raises(ValueError, match="relative_range"):
        go.DesignConstraints(relative_range=1.0)
    # The parametrisation reproduces the start (the nominal too, when freed) inside its box.
    design = go._Design(m, go.DesignConstraints(optimize_nominal=True), ws)
    again = design.mechanism(design.params(m))
    for name in (*m.design_parameters, "nominal"):
        np.testing.assert_allclose(getattr(again, name), getattr(m, name), rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="Lemma constants"):
        obj.r_star(m, 0.5, 1.0)


@pytest.mark.slow
def test_stylus_through_the_generic_constraints():
    g, ws = hj.default_geometry(), hj.default_workspace()
    res = go.optimize_geometry(jax.random.key(0), g, ws, go.DesignConstraints(), GEO)
    res.geometry.validate()
    assert res.history["loss"][-1] < res.history["loss"][0] and res.limits["parameters"] == ["base_points"]
    np.testing.assert_allclose(np.linalg.norm(res.geometry.nominal[:3] - res.geometry.nominal[3:]), 145.0)
