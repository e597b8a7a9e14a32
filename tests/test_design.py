"""Design optimisation: objectives, placement, geometry optimisation and the CLI outputs."""

import json
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax.theory import _bounds
from hapjax.design import _design as de
from hapjax.design import _geometry_opt as go
from hapjax.design import _objectives as obj
from hapjax.design import _placement as pl

WS = hj.default_workspace()
SMALL = pl.TrainingSamples(n_base=256, n_selection=512, n_pool=512, n_hard=64, rounds=2)

# Stylus results of the design library recorded before it served the other mechanisms (the
# generic code keeps the stylus's own formulas; these were equal bit for bit after the change).
# Compared to 1e-12 relative so that a platform's last-bit rounding does not fail them.
PINNED_PLACEMENT = {  # place_nominals(key(3), default, WS, 4, SMALL, steps=6, batch=128, probes=64, starts=2)
    "chosen": "grid 2x2 (azimuth, elevation)",
    "selection_worst": 1.1173941191010226,
    "nominals": [[-67.64342088718591, 18.124999999999996, 418.76438076993276, 67.64342088718591, -18.124999999999996,
                  381.23561923006724],
                 [-67.64342088718591, 18.124999999999996, 381.23561923006724, 67.64342088718591, -18.124999999999996,
                  418.76438076993276],
                 [-67.64342088718591, -18.124999999999996, 418.76438076993276, 67.64342088718591, 18.124999999999996,
                  381.23561923006724],
                 [-67.64342088718591, -18.124999999999996, 381.23561923006724, 67.64342088718591, 18.124999999999996,
                  418.76438076993276]],
}
PINNED_KMEANS = [  # kmeans_nominals(key(6), sample_workspace(key(5), WS, 512, 145), 8, L)
    [-94.20816059030945, 15.239633884443144, 402.8935392616014, 49.55357509076728, 21.0955539056351, 384.91378524021286],
    [-62.76853617469158, 27.061809972156436, 393.8136029118391, 72.08930527507813, 12.214244847207954, 444.97914218749986],
    [-87.62540535286472, -20.88476397294134, 401.78853983811746, 52.39251438825066, -28.255322453557586, 364.8337428686524],
    [-93.19469810715434, -19.465311428887173, 381.4431064318679, 45.26059111677537, -15.14939548760184, 424.2975782581047],
    [-53.93336898965048, 17.59976148767518, 436.74719977059766, 87.62037554311328, 18.067692707968448, 405.3255758608421],
    [-48.08680157402456, -28.416797901041473, 381.20647424234437, 89.69334274668913, 16.678804264537472, 378.374779292824],
    [-52.44216786594433, 34.793649298105144, 369.6498917454173, 84.71218171495225, -10.946637835770694, 380.6730729537531],
    [-48.23248610406813, -26.663219755050463, 425.7595525274314, 96.30538511251258, -20.86490196553769, 415.7503919736712],
]
PINNED_ASSIGNMENTS = {  # k = 4, tau = 20 on the `poses` fixture: (sum, max, values at 0, 17, 63)
    "robust": (26.881039899402413, 0.8578193840044469, (0.38855671950797294, 0.6156250131545854, 0.43911064935820926)),
    "soft": (40.140496231129134, 0.8069189681996946, (0.7342246265014494, 0.6165511548215908, 0.712795351281519)),
    "hard": (23.059123100810574, 0.7834804284237402, (0.3885567195079727, 0.6156250131545854, 0.43911064935820926)),
}
PINNED_GEOMETRY = {  # the slow test's runs: base points, last objective, backtracked fraction
    "plane": ([[-118.29333172606678, 371.2690297202544, 0.0], [-199.7762158514275, -346.49983497985255, 0.0],
               [202.30954139663928, -351.0964764413076, 0.0], [393.60547873044743, -44.16629113181881, 0.0],
               [252.85476526535692, 299.04837311910603, 0.0]], 0.9533981426974063, 1.0),
    "ring": ([[-69.64988068529573, 377.9982430022876, 0.0], [-75.25761648282695, -376.92183374489747, 0.0],
              [77.24479105108016, -376.5196141607597, 0.0], [375.6280448860563, -81.46992995806079, 0.0],
              [226.5760515846768, 310.47877615159183, 0.0]], 0.9122010317023878, 1.0),
    "free": ([[-69.97650228667594, 377.27484619058515, -15.345901365971727],
              [-76.04881697233158, -376.64097362624517, -14.709458518552836],
              [95.20618104993083, -402.062469612935, 18.183807580168548],
              [385.34182727218916, -86.72677173375683, -18.12500148262241],
              [234.55036124362985, 300.93056352773334, 17.708230157994407]], 0.9063911651632077, 1.0),
}


def _fd(f, x, v, h=1e-5):
    return (f(x + h * v) - f(x - h * v)) / (2 * h)


@pytest.fixture(scope="module")
def poses():
    return hj.sample_workspace(jax.random.key(0), WS, 64, 145.0)


@pytest.fixture(scope="module")
def two_nominals():
    g = hj.default_geometry()
    return jnp.stack([g.nominal, g.nominal + jnp.array([12.0, -5.0, 3.0, 12.0, -5.0, 3.0])])


@pytest.mark.parametrize("name", ["sigma", "rho", "rstar", "conditioning", pytest.param("sigma_cvar", marks=pytest.mark.slow)])
def test_objective_gradients_match_finite_differences(geometry, poses, two_nominals, name):
    e0 = hj.random_directions(jax.random.key(1), (poses.shape[0], 2), 1.0)
    fns = {
        "sigma": lambda g, n: obj.sigma_objective(g, n, poses),
        "sigma_cvar": lambda g, n: obj.sigma_objective(g, n, poses, obj.Smooth("cvar", 0.9)),
        "rho": lambda g, n: obj.rho_objective(g, n, poses, e0),
        "rstar": lambda g, n: obj.rstar_objective(g, n),
        "conditioning": lambda g, n: obj.conditioning_objective(g, n, poses),
    }
    f = jax.jit(fns[name])
    # ρ̂ divides errors of ~1e-6 mm formed from poses of ~400 mm: its value carries ~1e-13 of
    # round-off, so its finite differences need a larger step.
    h = 1e-3 if name == "rho" else 1e-5
    grad_g, grad_n = jax.grad(f, argnums=(0, 1))(geometry, two_nominals)
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree_util.tree_leaves((grad_g, grad_n)))
    vb = jax.random.normal(jax.random.key(2), (5, 3), jnp.float64)
    vn = jax.random.normal(jax.random.key(3), (2, 6), jnp.float64)
    fb = lambda b: f(hj.Geometry(b, geometry.stylus_length, geometry.nominal), two_nominals)  # noqa: E731
    np.testing.assert_allclose(jnp.sum(grad_g.base_points * vb), _fd(fb, geometry.base_points, vb, h), rtol=1e-5, atol=1e-10)
    if name != "conditioning":  # the conditioning objective does not depend on the nominals
        fn = lambda n: f(geometry, n)  # noqa: E731
        np.testing.assert_allclose(jnp.sum(grad_n * vn), _fd(fn, two_nominals, vn, h), rtol=1e-5, atol=1e-10)


def test_sigma_objective_values_and_finite_gradient_at_the_nominal(geometry, poses, two_nominals):
    s = jax.jit(obj.sigma_e_assigned)(geometry, two_nominals, poses)
    idx, _ = hj.nearest_nominal(poses, two_nominals)
    ref = jax.jit(_bounds.sigma_e)(geometry, poses, two_nominals[idx])
    np.testing.assert_allclose(s, ref, rtol=1e-12, atol=1e-14)
    # A pose at a nominal has E = 0 (a repeated singular value): the gradient stays finite.
    x = jnp.concatenate([poses[:3], two_nominals[:1]])
    f = jax.jit(jax.grad(lambda n: obj.sigma_objective(geometry, n, x)))
    assert bool(jnp.all(jnp.isfinite(f(two_nominals))))
    v = jnp.array([0.1, 0.5, 0.3], jnp.float64)
    for sm in (obj.Smooth("lse", 0.01), obj.Smooth("cvar", 0.5)):
        assert float(obj.smooth_max(v, sm)) <= 0.5 + 1e-12
    assert float(obj.smooth_max(v, obj.Smooth("lse", 1e-4))) > 0.499


def test_r_star_matches_the_paper_check_value(geometry):
    r = float(obj.r_star(geometry, 0.5, 1.0))
    np.testing.assert_allclose(r, 4.656, atol=5e-4)
    f = float(_bounds.delta(geometry, r) + _bounds.epsilon(geometry, r, 1.0))
    np.testing.assert_allclose(f, 0.5, atol=1e-9)
    assert de.r_star_and_k(geometry)[1] == 9


def test_smooth_rejects_bad_parameters():
    with pytest.raises(ValueError, match="temperature"):
        obj.Smooth("lse", 0.0)
    with pytest.raises(ValueError, match="level"):
        obj.Smooth("cvar", 1.0)
    with pytest.raises(ValueError, match="objective"):
        pl.PlacementSettings(objective="nope")


def test_nominal_parametrisation_keeps_the_stylus_length(geometry):
    u = jax.random.uniform(jax.random.key(4), (7, 5), jnp.float64, -1.5, 1.5)
    x = pl.nominals_from_params(u, WS, geometry.stylus_length)
    np.testing.assert_allclose(jnp.linalg.norm(x[:, :3] - x[:, 3:], axis=-1), 145.0, rtol=1e-12)
    np.testing.assert_allclose(pl.params_from_nominals(x, WS), u, atol=1e-10)


def test_baselines(geometry):
    shapes = pl.grid_shapes(8)
    assert len(set(shapes)) == len(shapes) and all(np.prod(s) == 8 for s in shapes)
    assert sum(1 for s in shapes if sorted(s) == [1, 1, 2, 2, 2]) == 10  # the 2x2x2 grids on 3 of 5 axes
    g = pl.grid_nominals(WS, (2, 2, 2, 1, 1), geometry.stylus_length)
    c = np.asarray(hj.workspace_coordinates(g))
    assert sorted(set(np.round(c[:, 0], 9))) == [-20.0, 20.0]  # quarter points of [-40, 40]
    x = hj.sample_workspace(jax.random.key(5), WS, 512, 145.0)
    km = pl.kmeans_nominals(jax.random.key(6), x, 8, geometry.stylus_length)
    assert km.shape == (8, 6)
    np.testing.assert_allclose(km, PINNED_KMEANS, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(pl.kmeans_nominals(jax.random.key(6), x, 8, geometry)), np.asarray(km))
    np.testing.assert_allclose(jnp.linalg.norm(km[:, :3] - km[:, 3:], axis=-1), 145.0, rtol=1e-12)
    # k-means lowers the within-cluster spread below that of 8 random samples.
    spread = lambda c: float(jnp.mean(jnp.min(jnp.sum((x[:, None] - c[None]) ** 2, -1), -1)))  # noqa: E731
    assert spread(km) < spread(x[:8])


def test_held_out_is_disjoint_from_everything_the_optimiser_sees(geometry):
    key = jax.random.key(0)
    L = geometry.stylus_length
    seen = [SMALL.base_set(key, WS, L), SMALL.selection_set(key, WS, L)]
    seen += [SMALL.pool(key, WS, L, r) for r in range(SMALL.rounds)]
    seen = np.asarray(jnp.concatenate(seen))
    held = np.asarray(de.held_out_set(key, WS, SMALL, L))
    assert seen.shape[0] == SMALL.total and held.shape[0] >= 5 * SMALL.total
    assert len(np.unique(seen, axis=0)) == len(seen)
    d = np.min(np.linalg.norm(held[:, None, :] - seen[None, ::7, :], axis=-1))
    assert d > 0
    both = np.concatenate([seen, held])
    assert len(np.unique(both, axis=0)) == len(both)
    with pytest.raises(ValueError, match="5x"):
        de.held_out_set(key, WS, SMALL, L, factor=4)


@pytest.mark.parametrize("k", [2, 4])
def test_training_assignments_bracket_the_nearest_nominal_rule(geometry, poses, k):
    noms = pl.grid_nominals(WS, (1, 1, 1, 2, 2), geometry.stylus_length)
    hard = obj.sigma_e_assigned(geometry, noms, poses)
    for tau in (20.0, 1.0):
        robust = pl.robust_sigma_e(geometry, noms, poses, tau, k)
        soft = pl.soft_sigma_e(geometry, noms, poses, tau, k)
        assert bool(jnp.all(robust >= hard - 1e-12))  # an upper bound of the reported rule
        if tau == 20.0:  # strict for the poses near a cell boundary
            assert bool(jnp.any(robust > hard + 1e-3))
        s, _ = pl._nearest_sigmas(geometry, noms, poses, k)  # a weighted mean of these
        assert bool(jnp.all((soft >= s.min(-1) - 1e-12) & (soft <= s.max(-1) + 1e-12)))
        assert bool(jnp.all(robust <= s.max(-1) + 1e-12))
        if k == 4 and tau == 20.0:
            for name, v in (("robust", robust), ("soft", soft), ("hard", hard)):
                total, top, at = PINNED_ASSIGNMENTS[name]
                np.testing.assert_allclose([jnp.sum(v), jnp.max(v), v[0], v[17], v[63]], [total, top, *at], rtol=1e-12)
    # Both tend to the nearest-nominal value as tau -> 0.
    np.testing.assert_allclose(pl.robust_sigma_e(geometry, noms, poses, 1e-6, k), hard, rtol=1e-12)
    np.testing.assert_allclose(pl.soft_sigma_e(geometry, noms, poses, 1e-6, k), hard, rtol=1e-9)
    # Its gradient in the nominals matches finite differences.
    f = lambda n: jnp.sum(pl.robust_sigma_e(geometry, n, poses, 20.0, k))  # noqa: E731
    v = jax.random.normal(jax.random.key(9), noms.shape, noms.dtype)
    np.testing.assert_allclose(jnp.vdot(jax.grad(f)(noms), v), _fd(f, noms, v, 1e-4), rtol=1e-5)


def test_placement_step_compiles_once_and_lowers_the_objective(geometry):
    settings = pl.PlacementSettings(steps=40, batch=128)
    key = jax.random.key(1)
    start = pl.grid_nominals(WS, (1, 1, 1, 2, 2), geometry.stylus_length)
    optimizer = __import__("optax").adam(settings.learning_rate)
    step = pl.make_step(settings, geometry, WS, optimizer)
    run = pl.run_placement(key, geometry, WS, SMALL, start, settings, step=step)
    assert step.trace_count() == 1  # 40 steps over two rounds (a minibatch of 128), one trace
    run2 = pl.run_placement(jax.random.key(2), geometry, WS, SMALL, start, settings, step=step)
    assert step.trace_count() == 1
    assert run.best_worst <= run.history["round_selection_worst"][0]
    assert min(run.history["round_selection_worst"][1:]) < run.history["round_selection_worst"][0]
    assert all(np.isfinite(run.history["loss"])) and run2.nominals.shape == (4, 6)
    # Deterministic for a key.
    again = pl.run_placement(key, geometry, WS, SMALL, start, settings, step=step)
    np.testing.assert_array_equal(np.asarray(again.nominals), np.asarray(run.nominals))


def test_placement_is_never_worse_than_the_best_baseline_on_the_selection_set(geometry):
    settings = pl.PlacementSettings(steps=6, batch=128, probes=64)
    p = de.place_nominals(jax.random.key(3), geometry, WS, 4, samples=SMALL, settings=settings, starts=2)
    best = min(p.selection_scores.values())
    assert p.selection_worst <= best
    assert p.chosen == PINNED_PLACEMENT["chosen"]
    np.testing.assert_allclose(p.selection_worst, PINNED_PLACEMENT["selection_worst"], rtol=1e-12)
    np.testing.assert_allclose(p.nominals, PINNED_PLACEMENT["nominals"], rtol=1e-12)
    assert len(p.starts) == 2 and set(p.starts) <= set(p.baselines)
    if not p.chosen.startswith("optimised"):  # a baseline is returned as it is
        np.testing.assert_array_equal(np.asarray(p.nominals), np.asarray(p.baselines[p.chosen]))
    # The returned nominals score as reported on the selection set (no probes: a lower bound).
    sel = SMALL.selection_set(jax.random.key(3), WS, geometry.stylus_length)
    assert float(jnp.max(pl.hard_values_fn(geometry)(p.nominals, sel))) <= p.selection_worst + 1e-12


def test_held_out_figures_do_not_depend_on_the_eigensolver(geometry, monkeypatch):
    """The native Jacobi sweeps and ``eigh`` give the top singular vector with different
    signs; the held-out figures (the worst direction in both signs, a fixed sign for the
    vector) are the same with either."""
    from hapjax.estimator import _native

    if _native.top_vector_target(jnp.float64, 6) is None:
        pytest.skip("the native library is not built: only the eigh path runs")
    x = hj.sample_workspace(jax.random.key(3), WS, 600, 145.0)
    noms = np.stack([np.asarray(geometry.nominal), np.asarray(geometry.nominal) + np.array([0, 0, 10.0, 0, 0, 10.0])])
    out = {}
    for mode in ("native", "jax"):
        monkeypatch.setenv(hj.KERNEL_ENV, mode)
        de._chunk_figures.clear_cache()  # the path is chosen when the chunk is traced
        out[mode] = de.evaluate_nominals(geometry, noms, x, jax.random.key(4), chunk=200, random_directions=0)
    e = jnp.eye(6) - jnp.linalg.inv(geometry.jacobian(geometry.nominal)) @ geometry.jacobian(x[:64])
    monkeypatch.setenv(hj.KERNEL_ENV, "native")
    native = obj.held_top_vector(e)
    monkeypatch.setenv(hj.KERNEL_ENV, "jax")
    np.testing.assert_allclose(native, obj.held_top_vector(e), atol=1e-9)  # the same sign on both paths
    for k in ("worst", "p99", "median"):
        assert out["native"]["sigma_e"][k] == pytest.approx(out["jax"]["sigma_e"][k], rel=1e-12)
        assert out["native"]["rho"][k] == pytest.approx(out["jax"]["rho"][k], rel=1e-9)


@pytest.mark.slow
def test_evaluate_nominals_is_finite_and_consistent(geometry):
    x = hj.sample_workspace(jax.random.key(3), WS, 300, 145.0)
    e = de.evaluate_nominals(geometry, geometry.nominal[None], x, jax.random.key(4), chunk=128)
    s = np.asarray(_bounds.sigma_e(geometry, x))
    np.testing.assert_allclose(e["sigma_e"]["worst"], s.max(), rtol=1e-12)
    np.testing.assert_allclose(e["sigma_e"]["median"], np.median(s), rtol=1e-12)
    assert e["samples"] == 300 and 0 <= e["fraction_rho_le_target"] <= 1
    assert all(np.isfinite(v) for v in e["rho"].values())
    # At d = 1 mm the measured rate is close to the linear one.
    assert abs(e["rho"]["worst"] - e["sigma_e"]["worst"]) < 0.1
    # A Python list is a batch of poses; bad settings are refused (iters = 0 reported every
    # pose as meeting the target, d <= 0 a wrong or infinite figure).
    assert de.evaluate_nominals(geometry, geometry.nominal[None], np.asarray(x).tolist(), jax.random.key(4),
                                chunk=128)["sigma_e"] == e["sigma_e"]
    for kw, match in ((dict(iters=0), "iters"), (dict(d=0.0), "d must"), (dict(d=-1.0), "d must"),
                      (dict(rho_target=1.5), "rho_target"), (dict(random_directions=-1), "random_directions"),
                      (dict(chunk=0), "chunk")):
        with pytest.raises(ValueError, match=match):
            de.evaluate_nominals(geometry, geometry.nominal[None], x, jax.random.key(4), **kw)
    complex_x = np.asarray(x) + 0j  # NumPy: JAX's strict promotion (the tests') refuses float + complex
    for noms, poses, match in ((geometry.nominal[None], x[:0], "poses"), (geometry.nominal[None][:0], x, "nominal"),
                               (geometry.nominal[None], complex_x, "complex")):
        with pytest.raises(ValueError, match=match):
            de.evaluate_nominals(geometry, noms, poses, jax.random.key(4))


@pytest.mark.slow  # the CLI test below checks the default (plane) output's constraints
@pytest.mark.parametrize("mode", ["plane", "ring", "free"])
def test_geometry_optimisation_is_feasible_and_improves(geometry, mode):
    # The default base points are 400 mm apart (neighbours 60° apart on a 400 mm ring): a
    # 360 mm separation is nearly active from the start, and the steps must keep it.
    c = go.GeometryConstraints(mode=mode, min_separation=360.0 if mode == "plane" else 100.0)
    s = go.GeometrySettings(steps=12, learning_rate=0.03, n_train=128, n_dense=1024, dense_grid=3)
    key = jax.random.key(0)
    res = go.optimize_geometry(key, geometry, WS, c, s)
    g = res.geometry
    hj.validate_geometry(g)
    assert res.trace_count == 1
    base, last, kept = PINNED_GEOMETRY[mode]
    np.testing.assert_allclose(g.base_points, base, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose([res.history["loss"][-1], res.backtracked], [last, kept], rtol=1e-12)
    assert res.start is geometry and res.start_moved == 0.0  # the figures are of the geometry as given
    assert res.figures["before"]["worst_sigma_e"] > res.figures["after"]["worst_sigma_e"]
    b = np.asarray(g.base_points)
    assert np.all(np.linalg.norm(b[:, :2], axis=-1) <= c.radius_max)
    if mode != "free":
        assert np.all(b[:, 2] == 0)
    else:
        assert np.all((b[:, 2] >= c.z_range[0]) & (b[:, 2] <= c.z_range[1]))
    if mode == "ring":
        r = np.linalg.norm(b[:, :2], axis=-1)
        np.testing.assert_allclose(r, r[0], rtol=1e-12)
    sep = min(np.linalg.norm(b[i] - b[j]) for i in range(5) for j in range(i + 1, 5))
    assert sep >= c.min_separation
    # Constraints on a fresh dense sample and the box lattice, independent of the optimiser.
    x = jnp.concatenate([go.check_set(WS, 145.0, 5), hj.sample_workspace(jax.random.key(9), WS, 4096, 145.0)])
    rods = np.asarray(g.lengths(x))[:, 1:]
    assert rods.min() >= c.rod_range[0] and rods.max() <= c.rod_range[1]
    smin = np.linalg.svd(np.asarray(g.jacobian(x)), compute_uv=False)[:, -1]
    assert smin.min() >= c.min_sigma_j
    x_train = hj.sample_workspace(key, WS, s.n_train, 145.0)
    e0 = jnp.zeros((s.n_train, 1, 6), jnp.float64)
    before = float(go.objective_value(s, res.start, x_train, e0))
    after = float(go.objective_value(s, g, x_train, e0))
    assert after < before
    assert np.all(np.diff(np.asarray(res.history["scale"]) >= 0) <= 1)


def test_geometry_rejects_an_infeasible_start(geometry):
    with pytest.raises(ValueError, match="rod_min"):
        go.optimize_geometry(jax.random.key(0), geometry, WS, go.GeometryConstraints(rod_range=(500.0, 750.0)),
                             go.GeometrySettings(steps=1, n_train=64, n_dense=64, dense_grid=2))
    with pytest.raises(ValueError, match="radius_max"):
        go.params_from_geometry(geometry, go.GeometryConstraints(radius_max=300.0), WS)
    # A start the mode cannot represent is refused, not silently moved, unless project_start.
    lifted = hj.Geometry(geometry.base_points.at[0, 2].set(5.0), geometry.stylus_length, geometry.nominal)
    go.check_start(lifted, go.GeometryConstraints(mode="free"), WS)
    with pytest.raises(ValueError, match="project_start"):
        go.check_start(lifted, go.GeometryConstraints(mode="plane"), WS)
    go.check_start(lifted, go.GeometryConstraints(mode="plane", project_start=True), WS)
    with pytest.raises(ValueError, match="map coordinates"):
        go.check_start(geometry, None, hj.Box((0.0,) * 3, (1.0,) * 3))


def _cli(argv):
    """Run ``hapjax optimize ...`` through its own module (the front end imports every
    subcommand, some of which other work provides)."""
    import argparse

    from hapjax.cli import _optimize as _cli_optimize

    parser = argparse.ArgumentParser()
    _cli_optimize.add_arguments(parser)
    return _cli_optimize.run(parser.parse_args(argv))


def test_cli_outputs_load_back(tmp_path):
    out_n = tmp_path / "n"
    small = ["--steps", "6", "--n-base", "128", "--n-selection", "256", "--n-pool", "256", "--n-hard", "32",
             "--rounds", "2", "--no-progress", "--no-plot"]
    assert _cli(["nominals", "--count", "3", "--out", str(out_n), *small]) == 0
    noms = np.asarray(json.loads((out_n / "nominals.json").read_text())["nominal_poses_mm"], np.float64)
    assert noms.shape == (3, 6)
    np.testing.assert_allclose(np.linalg.norm(noms[:, :3] - noms[:, 3:], axis=-1), 145.0, rtol=1e-9)
    result = json.loads((out_n / "result.json").read_text())
    assert result["held_out_samples"] >= 5 * result["training_samples"]
    assert "k-means" in result["held_out"] and "optimised" in result["held_out"]
    out_g = tmp_path / "g"
    assert _cli(["geometry", "--steps", "4", "--n-train", "128", "--n-dense", "512", "--out", str(out_g),
                 "--workspace-budget", "512", "--no-progress", "--no-plot"]) == 0
    g = hj.load_geometry(out_g / "geometry.json")
    np.testing.assert_allclose(float(g.stylus_length), 145.0)
    result = json.loads((out_g / "result.json").read_text())
    assert {"before", "after", "active_constraints", "slacks_dense"} <= set(result)
    rule = result["workspace_rule"]
    assert rule["budget"] == 512 and all(rule[k]["K_workspace"] <= rule[k]["K_upper"] for k in ("before", "after"))
    assert all(v >= 0 for v in result["slacks_dense"].values())
    # The constraints, checked here on a fresh sample and the box lattice, not by the optimiser.
    c = go.GeometryConstraints()
    b = np.asarray(g.base_points)
    assert np.all(b[:, 2] == 0) and np.all(np.linalg.norm(b[:, :2], axis=-1) <= c.radius_max)
    assert min(np.linalg.norm(b[i] - b[j]) for i in range(5) for j in range(i + 1, 5)) >= c.min_separation
    x = jnp.concatenate([go.check_set(WS, 145.0, 5), hj.sample_workspace(jax.random.key(9), WS, 4096, 145.0)])
    rods = np.asarray(g.lengths(x))[:, 1:]
    assert rods.min() >= c.rod_range[0] and rods.max() <= c.rod_range[1]
    assert np.linalg.svd(np.asarray(g.jacobian(x)), compute_uv=False)[:, -1].min() >= c.min_sigma_j


def test_k_workspace_objective_keeps_dexterity_and_raises_the_smallest_r_star(geometry):
    from hapjax.theory import _workspace_rule as wr

    s = go.GeometrySettings(objective="k-workspace", steps=10, n_train=128, n_dense=1024, dense_grid=3)
    key = jax.random.key(0)
    res = go.optimize_geometry(key, geometry, WS, go.GeometryConstraints(), s)
    # The dexterity limit is the given geometry's own worst cond J on the dense set, and holds after.
    limit = res.limits["max_condition"]
    assert limit == pytest.approx(res.figures["before"]["worst_cond_j"], rel=1e-6)
    assert res.figures["after"]["worst_cond_j"] <= limit and res.slacks["condition"] >= 0
    x_train = hj.sample_workspace(key, WS, s.n_train, 145.0)
    e0 = jnp.zeros((s.n_train, 1, 6), jnp.float64)
    before = float(go.objective_value(s, res.start, x_train, e0))
    after = float(go.objective_value(s, res.geometry, x_train, e0))
    assert after < before  # -smooth min of r* over the training nominals
    # The objective is a smooth minimum of r* over the training nominals: between their
    # minimum and their mean (the certificate, not the surrogate, is what is reported).
    r = np.asarray(hj.bounds.r_star(res.geometry, 0.5, 1.0, nominal=x_train))
    assert r.min() - 1e-9 <= -after <= r.mean() + 1e-9
    kb = wr.workspace_refresh(res.start, WS, budget=16384).k_workspace
    ka = wr.workspace_refresh(res.geometry, WS, budget=16384).k_workspace
    assert ka >= kb
    with pytest.raises(ValueError, match="k-workspace objective needs the Lemma constants"):
        go.check_start(hj.default_geometry("delta"), None, None, s)


def test_pareto_front_points_meet_their_limits_and_none_on_the_front_is_dominated(geometry):
    s = go.GeometrySettings(objective="k-workspace", steps=2, n_train=32, n_dense=128, dense_grid=2, rho_target=0.3,
                            d=0.5)
    out = hj.pareto_front(jax.random.key(0), geometry, WS, settings=s, levels=2, budget=512)
    pts = out["points"]
    # K by the rule the points were optimised for, not the default rho* = 0.5, d = 1 mm.
    from hapjax.design import _design as de
    from hapjax.theory import _workspace_rule as wr

    rule = wr.RefreshRule(rho_target=0.3, d=0.5)
    assert out["rule"] == rule.as_dict()
    w = wr.workspace_refresh(geometry, WS, rule, budget=512)
    assert (pts[0]["K_workspace"], pts[0]["K_upper"]) == (w.k_workspace, w.k_upper)
    assert pts[0]["K_at_nominal"] == de.r_star_and_k(geometry, rho_target=0.3, d=0.5)[1]
    assert pts[0]["K_at_nominal"] < de.r_star_and_k(geometry)[1]  # the default rule's is larger
    assert [p["label"] for p in pts[:2]] == ["given", "largest min sigma_min(J)"] and len(pts) == 4 == len(out["geometries"])
    assert pts[1]["worst_cond_j"] <= pts[0]["worst_cond_j"]
    for p in pts[2:]:
        assert p["worst_cond_j"] <= p["max_condition"] * (1 + 1e-6)
    front = [p for p in pts if p["pareto"]]
    assert front
    for p in front:
        assert not any(q["K_workspace"] >= p["K_workspace"] and q["worst_cond_j"] < p["worst_cond_j"] for q in pts)
    with pytest.raises(ValueError, match="Lemma constants"):
        hj.pareto_front(jax.random.key(0), hj.default_geometry("delta"))


def test_starts_side_by_side_give_what_one_after_the_other_gives(geometry, monkeypatch):
    """place_nominals runs its starts on several threads; each start's run, the choice and the
    trace count are those of the starts run one after the other."""
    settings = pl.PlacementSettings(steps=4, batch=128, probes=16)
    args = (jax.random.key(5), geometry, WS, 2)
    side = de.place_nominals(*args, samples=SMALL, settings=settings, starts=3)
    monkeypatch.setattr(de.os, "cpu_count", lambda: 1)
    monkeypatch.setattr(de, "_RUNS_PER_CORE", 1)
    alone = de.place_nominals(*args, samples=SMALL, settings=settings, starts=3)
    assert side.starts == alone.starts and side.chosen == alone.chosen
    np.testing.assert_array_equal(np.asarray(side.nominals), np.asarray(alone.nominals))
    for label in side.starts:
        assert side.history[label]["loss"] == alone.history[label]["loss"]
        assert side.history[label]["selection_worst"] == alone.history[label]["selection_worst"]
    assert side.history["trace_count"] == alone.history["trace_count"] == 1


def test_tasks_side_by_side_give_what_one_after_the_other_gives(geometry, monkeypatch):
    """side_by_side (the one thread helper: the held-out evaluations of several candidates and
    the placement starts run on it) gives the figures, their order and the order of the
    callbacks of a plain loop; an error propagates; the later tasks wait for the first."""
    x = de.held_out_set(jax.random.key(2), WS, SMALL, geometry)[:3000]
    sets = [pl.grid_nominals(WS, s, geometry) for s in [(1, 1, 1, 2, 1), (1, 1, 1, 1, 2), (2, 1, 1, 1, 1)]]
    tasks = [lambda n=n: de.evaluate_nominals(geometry, n, x, jax.random.key(3), chunk=1024) for n in sets]
    seen = []
    side = de.side_by_side(tasks, lambda i, r: seen.append((i, r["sigma_e"]["worst"])))
    assert [i for i, _ in seen] == [0, 1, 2] and [w for _, w in seen] == [r["sigma_e"]["worst"] for r in side]
    monkeypatch.setattr(de.os, "cpu_count", lambda: 1)
    assert de.side_by_side(tasks) == side == [t() for t in tasks]
    assert len({r["sigma_e"]["worst"] for r in side}) == 3  # three different figures, not one repeated
    monkeypatch.undo()

    def fail():
        raise RuntimeError("task 2 failed")

    with pytest.raises(RuntimeError, match="task 2 failed"):
        de.side_by_side([tasks[0], fail, tasks[1]])
    assert de.side_by_side([]) == []
    # Tasks that invert large batches of matrices run one after the other, on this thread.
    where = [lambda: threading.get_ident()] * 3
    assert set(de.side_by_side(where, lapack_batch=1024)) == {threading.get_ident()}
    assert threading.get_ident() not in de.side_by_side(where, lapack_batch=8)  # on workers
    # With lead=2 the first two tasks start together: the second runs while the first waits.
    monkeypatch.setattr(de.os, "cpu_count", lambda: 2)
    gate = threading.Event()
    both = [lambda: gate.wait(30), gate.set, lambda: "third"]
    assert de.side_by_side(both, lead=2) == [True, None, "third"]
    # With `started` the others start once the first task sets it (here while it waits for
    # the second), or once it ends without setting it; `threads` caps the threads.
    started, release = threading.Event(), threading.Event()
    first = [lambda: (started.set(), release.wait(10))[1], release.set, lambda: "third"]
    assert de.side_by_side(first, started=started, threads=2) == [True, None, "third"]
    assert de.side_by_side([lambda: 1, lambda: 2], started=threading.Event(), threads=2) == [1, 2]
    assert set(de.side_by_side(where, threads=1)) == {threading.get_ident()}


@pytest.mark.parametrize("bad, why", [(np.nan, "finite"), (1.3, "stylus length"), (0.0, "stylus length")])
def test_a_bad_nominal_is_refused_not_spread(geometry, bad, why):
    """A nominal set with one non-finite or impossible pose (a NaN one made every pose's
    figure non-finite; a singular one got a finite certified ρ) is refused by name."""
    x0 = np.asarray(geometry.nominal)
    noms = np.stack([x0, x0 * bad])
    x = hj.sample_workspace(jax.random.key(0), WS, 8)
    with pytest.raises(ValueError, match=f"nominal pose 1: .*{why}"):
        hj.evaluate_nominals(geometry, noms, x, jax.random.key(1))
    with pytest.raises(ValueError, match=f"nominal pose 1: .*{why}"):
        hj.certify_table(geometry, noms)
    if np.isnan(bad):
        with pytest.raises(ValueError, match="nominal 1 holds NaN"):
            hj.nearest_nominal(x, noms)
    idx, r = hj.nearest_nominal(x, noms[:1])  # the good one alone still serves every pose
    assert np.all(np.asarray(idx) == 0) and np.all(np.isfinite(np.asarray(r)))


def test_counts_of_the_design_loops_are_checked(geometry):
    """TrainingSamples took 4.5 base samples (total 12.5); place_nominals(count=1.5) failed
    deep in JAX; held_out_set took factor '5' to a TypeError."""
    with pytest.raises(ValueError, match="TrainingSamples.n_base must be a positive integer"):
        pl.TrainingSamples(n_base=4.5)
    assert pl.TrainingSamples(n_base=np.int64(8)).n_base == 8
    for count in (1.5, "2", 0):
        with pytest.raises(ValueError, match=r"count \(nominals\) must be a positive integer"):
            hj.place_nominals(jax.random.key(0), geometry, WS, count)
    with pytest.raises(ValueError, match="factor must be a positive integer"):
        de.held_out_set(jax.random.key(0), WS, SMALL, geometry, "5")


def test_smallest_count_measures_at_the_settings_error_size(geometry, monkeypatch):
    """The held-out ρ̂ that decides M is measured from errors of ``settings.d`` (it was 1 mm
    whatever the settings said)."""
    from hapjax.design import _design as de

    seen = []
    monkeypatch.setattr(de, "place_nominals", lambda key, g, ws, m, **kw: de.Placement(
        jnp.broadcast_to(g.nominal, (m, 6)), {}, {}, {}))

    def evaluate(g, noms, held, key, *, d=de.ERROR_MM, **kw):
        seen.append(d)
        return {"rho": {"worst": 0.1}, "sigma_e": {"worst": 0.1}}

    monkeypatch.setattr(de, "evaluate_nominals", evaluate)
    small = pl.TrainingSamples(n_base=64, n_selection=64, n_pool=64, n_hard=8, rounds=1)
    out = de.smallest_count(jax.random.key(0), geometry, None, samples=small, settings=pl.PlacementSettings(d=0.25))
    assert out["smallest"] == 1 and seen == [0.25]
