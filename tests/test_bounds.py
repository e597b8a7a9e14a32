"""The convergence bounds (docs/theory.md, docs/certified.md): check values, design rules, gradients, and that
every bound dominates what is measured."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hapjax as hj
from hapjax import bounds
from hapjax.theory import _numerical_bounds as nb

V, T = 2000.0, 0.25e-3  # the paper's rod speed (mm/s) and sensor interval (s)

# Jitted once for the module (called eagerly they re-trace on every call).
sample_ball = jax.jit(hj.sample_ball, static_argnums=3)
measure = jax.jit(hj.measure_contraction, static_argnames="iters")
SAMPLED = dict(samples=4096, starts=64, steps=200)  # one compilation of the ascent (shared with reproduce)
#: Float64 figures of the default geometry's sampled and certified bounds, recorded before the
#: bounds went through the mechanism protocol: the stylus keeps its own paths, and these values.
STYLUS_FIGURES = {
    # delta_sampled(r = 6, key 0, SAMPLED). Re-pinned when hj.sample_ball took the maps' ball
    # distribution (q uniform by area on its cap; before: 0.13433785088048877, then
    # 0.13433857642499322), and when the ascent kept its best iterate, not its last.
    "delta_sampled_6": 0.134423081214501,
    "rho_certified_6": 0.2697120585578905,  # rho_certified(r = 6, d = 1, budget 16384)
    "r_star_certified_8192": 11.857079134567657,  # r_star_certified(0.5, 1, budget 8192, tol 0.1)
}


def test_check_values(geometry):
    """Check values (docs/theory.md#check-values) for the default geometry."""
    assert float(bounds.gamma(geometry, 0.0)) == pytest.approx(0.09976, abs=5e-6)
    assert float(bounds.gamma(geometry, 6.0)) == pytest.approx(0.09979, abs=5e-6)
    assert float(bounds.delta(geometry, 6.0)) == pytest.approx(0.5987, abs=5e-5)
    assert float(bounds.epsilon(geometry, 6.0, 1.0)) == pytest.approx(0.03546, abs=5e-6)
    assert float(bounds.rho(geometry, 6.0, 1.0)) == pytest.approx(0.6342, abs=5e-5)
    d = bounds.initial_error(V, T)
    assert float(d) == pytest.approx(1.0, rel=1e-12)
    r = bounds.r_star(geometry, 0.5, d)
    assert float(r) == pytest.approx(4.656, abs=5e-4)
    assert int(bounds.refresh_intervals(r, V, T)) == 9


def test_r_star_solves_its_equation(geometry):
    for target, d in ((0.5, 1.0), (0.2, 0.3), (0.9, 2.0)):
        r = bounds.r_star(geometry, target, d)
        assert float(bounds.rho(geometry, r, d)) == pytest.approx(target, abs=1e-12)
        assert float(bounds.rho(geometry, r * (1 + 1e-9), d)) > target
    # alpha != 1: |1 - α| + α(δ + ε) = ρ*
    r = bounds.r_star(geometry, 0.5, 1.0, alpha=0.8)
    assert float(bounds.rho(geometry, r, 1.0, alpha=0.8)) == pytest.approx(0.5, abs=1e-12)


def test_r_star_jit_vmap(geometry):
    targets = jnp.array([0.2, 0.5, 0.8])
    batched = jax.jit(jax.vmap(lambda t: bounds.r_star(geometry, t, 1.0)))(targets)
    loop = np.array([float(bounds.r_star(geometry, float(t), 1.0)) for t in targets])
    np.testing.assert_allclose(np.asarray(batched), loop, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(bounds.r_star(geometry, targets, 1.0)), loop, rtol=1e-14)


def test_time_constant_and_n_step(geometry):
    rho_, n = 0.5, 4
    tau = bounds.time_constant(rho_, T, n)
    # exp(-N T / τ) = ρ^N: one interval of N iterations shrinks the error by ρ^N.
    assert math.exp(-T / float(tau)) == pytest.approx(float(bounds.n_step_factor(rho_, n)), rel=1e-12)
    assert float(bounds.time_constant(0.0, T, n)) == 0.0
    assert float(jax.grad(lambda r: bounds.time_constant(r, T, n))(0.5)) > 0  # slower contraction, longer lag


def test_errors(geometry):
    lmin = float(jnp.min(bounds.nominal_rod_lengths(geometry)))
    with pytest.raises(ValueError, match="min nominal rod length"):
        bounds.delta(geometry, lmin)
    with pytest.raises(ValueError, match="rho < 1"):
        bounds.time_constant(1.0, T, 4)
    with pytest.raises(ValueError, match="rho < 1"):
        bounds.time_constant(bounds.rho(geometry, 40.0, 1.0), T, 4)
    with pytest.raises(ValueError, match="unattainable"):
        bounds.r_star(geometry, 0.5, 100.0)  # ε(0, 100) ≈ 3.5 already
    with pytest.raises(ValueError, match=r"\(0, 1\)"):
        bounds.r_star(geometry, 1.0, 1.0)
    with pytest.raises(ValueError, match="positive"):
        bounds.initial_error(-1.0, T)
    with pytest.raises(ValueError, match="alpha > 0"):
        bounds.rho(geometry, 1.0, 1.0, alpha=0.0)
    with pytest.raises(ValueError, match="L/sqrt"):
        nb.delta_certified(geometry, 110.0)
    for n in (0, -1, 2.5):  # N >= 1 iterations per interval (0 gave inf, -1 a negative time)
        with pytest.raises(ValueError, match="iters"):
            bounds.time_constant(0.5, T, n)
    # A bisection to tol <= 0 never ended; NaN returned the unrefined start.
    for tol in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="tol must be a finite positive"):
            bounds.r_star_lipschitz(geometry, 0.5, 1.0, tol=tol)
        with pytest.raises(ValueError, match="tol must be a finite positive"):
            nb.r_star_certified(geometry, 0.5, 1.0, tol=tol, budget=64)
    # A tol below float resolution stops where the bracket cannot be split.
    assert bounds.r_star_lipschitz(geometry, 0.5, 1.0, tol=1e-300) == pytest.approx(
        bounds.r_star_lipschitz(geometry, 0.5, 1.0), rel=1e-8)
    bad = jnp.asarray(geometry.nominal).at[0].set(jnp.nan)  # r* came out as 0.0, a plausible value
    for f in (lambda: bounds.r_star(geometry, 0.5, 1.0, nominal=bad), lambda: bounds.rho(geometry, 6.0, 1.0, nominal=bad),
              lambda: nb.delta_certified(geometry, 2.0, budget=64, nominal=bad)):
        with pytest.raises(ValueError, match="nominal must be finite"):
            f()


def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_gradients_match_finite_differences(geometry):
    # Each function and its gradient jitted: one program each instead of one per primitive.
    def check(f, x, h, rel=1e-6):
        f = jax.jit(f)
        assert float(jax.jit(jax.grad(f))(x)) == pytest.approx(float(_fd(f, x, h)), rel=rel)

    h = 1e-5
    for f in (lambda r: bounds.gamma(geometry, r), lambda r: bounds.epsilon(geometry, r, 1.0),
              lambda r: bounds.delta(geometry, r)):
        check(f, 6.0, h)
    check(lambda d: bounds.epsilon(geometry, 6.0, d), 1.0, h)
    check(lambda t: bounds.r_star(geometry, t, 1.0), 0.5, 1e-6)
    check(lambda d: bounds.r_star(geometry, 0.5, d), 1.0, 1e-6)
    # Geometry: move the base points along a fixed random direction.
    direction = jax.random.normal(jax.random.key(3), (5, 3), jnp.float64)

    def along(fn):
        return lambda s: fn(dataclasses.replace(geometry, base_points=geometry.base_points + s * direction))

    for fn in (lambda g: bounds.gamma(g, 6.0), lambda g: bounds.epsilon(g, 6.0, 1.0), lambda g: bounds.r_star(g, 0.5, 1.0)):
        grad = jax.jit(jax.grad(fn))(geometry).base_points
        assert float(jnp.sum(grad * direction)) == pytest.approx(float(_fd(jax.jit(along(fn)), 0.0, 1e-4)), rel=1e-6)


def _measured(geometry, r, d, n, key, iters=8):
    """Per-sample measured contraction on the ball: random directions and the worst linear one."""
    k1, k2 = jax.random.split(key)
    x = sample_ball(k1, geometry.nominal, r, n)
    e_rand = hj.random_directions(k2, (n,), d)
    e_worst = bounds.worst_linear_direction(geometry, x, d)
    xs = jnp.concatenate([x, x])
    c = measure(geometry, xs, jnp.concatenate([e_rand, e_worst]), iters=iters)
    return xs, c


@pytest.mark.parametrize("r", [1.0, 6.0, 15.0])
def test_measured_ratios_below_bounds(geometry, r):
    d = 1.0
    x, c = _measured(geometry, r, d, 256, jax.random.key(7))
    assert int(jnp.min(c.counted)) > 0
    rho_a = float(bounds.rho(geometry, r, d))
    rho_c = nb.rho_certified(geometry, r, d, budget=16384)
    if r == 6.0:
        assert rho_c == pytest.approx(STYLUS_FIGURES["rho_certified_6"], rel=1e-12)
    assert rho_c <= rho_a
    assert float(jnp.max(c.rho_max)) <= rho_c
    assert float(jnp.max(c.rho_max)) <= rho_a
    assert float(jnp.max(bounds.sigma_e(geometry, x))) <= nb.delta_certified(geometry, r, budget=16384).value


def test_bound_ordering(geometry):
    """δ_num <= δ_cert <= δ, and δ_cert strictly below the analytic δ."""
    r = 6.0
    num = float(nb.delta_sampled(geometry, r, jax.random.key(0), **SAMPLED))
    assert num == pytest.approx(STYLUS_FIGURES["delta_sampled_6"], rel=1e-12)
    cert = nb.delta_certified(geometry, r, budget=32768)
    assert num <= cert.value < float(bounds.delta(geometry, r))
    # The sampled supremum beats an independent random sample of the ball.
    x = sample_ball(jax.random.key(11), geometry.nominal, r, 512)
    assert num >= float(jnp.max(bounds.sigma_e(geometry, x)))


def test_projection_is_feasible_and_idempotent(geometry):
    r = 6.0
    nom = geometry.nominal
    x = nom + 20.0 * jax.random.normal(jax.random.key(1), (512, 6), jnp.float64)
    y = nb.project_to_ball(x, nom, r)
    assert float(jnp.max(hj.theorem_distance(y, nom))) <= r * (1 + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(y[:, :3] - y[:, 3:], axis=-1), float(geometry.stylus_length), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(nb.project_to_ball(y, nom, r)), np.asarray(y), atol=1e-9)
    inside = sample_ball(jax.random.key(2), nom, r, 512)
    np.testing.assert_allclose(np.asarray(nb.project_to_ball(inside, nom, r)), np.asarray(inside), atol=1e-9)


def test_cell_bound_dominates_points_in_the_cell(geometry):
    """The Lipschitz step of δ_cert: σ(E(x)) <= bound(cell) for every ball pose x in the cell."""
    r, L = 6.0, float(geometry.stylus_length)
    nom = geometry.nominal
    w0 = np.asarray((nom[3:] - nom[:3]) / L)
    basis = jnp.asarray(np.stack([w0, *nb._tangent_basis(w0)]))
    t_max = math.tan(2 * math.asin(r / L))
    key = jax.random.key(5)
    n_cells, per_cell = 64, 64
    u = jax.random.uniform(key, (n_cells, 5), jnp.float64, -1.0, 1.0)
    centres = np.asarray(u) * np.array([r, r, r, t_max, t_max])
    a_m = np.full(n_cells, 1.5)
    a_t = np.full(n_cells, t_max / 3)
    sig, ub, _, _, h, _ = nb._cell_bounds(geometry, nom, jnp.asarray(r), basis, jnp.asarray(centres),
                                          jnp.asarray(a_m), jnp.asarray(a_t))
    off = np.asarray(jax.random.uniform(jax.random.fold_in(key, 1), (n_cells, per_cell, 5), jnp.float64, -1.0, 1.0))
    pts = centres[:, None, :] + off * np.stack([a_m, a_m, a_m, a_t, a_t], -1)[:, None, :]
    m = 0.5 * np.asarray(nom[:3] + nom[3:]) + pts[..., :3]
    w = w0 + pts[..., 3:4] * np.asarray(basis[1]) + pts[..., 4:5] * np.asarray(basis[2])
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    x = jnp.asarray(np.concatenate([m - 0.5 * L * w, m + 0.5 * L * w], -1))
    y_m = 0.5 * np.asarray(nom[:3] + nom[3:]) + centres[:, :3]
    # covering radius claim: both end points within h of the cell centre's
    wc = w0 + centres[:, 3:4] * np.asarray(basis[1]) + centres[:, 4:5] * np.asarray(basis[2])
    wc /= np.linalg.norm(wc, axis=-1, keepdims=True)
    y = np.concatenate([y_m - 0.5 * L * wc, y_m + 0.5 * L * wc], -1)
    dist_pq = np.maximum(np.linalg.norm(np.asarray(x)[..., :3] - y[:, None, :3], axis=-1),
                         np.linalg.norm(np.asarray(x)[..., 3:] - y[:, None, 3:], axis=-1))
    assert np.all(dist_pq <= np.asarray(h)[:, None] * (1 + 1e-12))
    inside = np.asarray(hj.theorem_distance(x, nom)) <= r
    s = np.asarray(bounds.sigma_e(geometry, x))
    assert inside.sum() > 100
    assert np.all(np.where(inside, s <= np.asarray(ub)[:, None], True))
    # and the bound is not vacuous: its slack is the Lipschitz term, a fraction of δ(r)
    assert float(jnp.max(ub - sig)) < float(bounds.delta(geometry, r))


def test_certified_design_rule(geometry):
    d = 1.0
    r_a = float(bounds.r_star(geometry, 0.5, d))
    r_c = nb.r_star_certified(geometry, 0.5, d, budget=8192, tol=0.1)
    assert r_c == pytest.approx(STYLUS_FIGURES["r_star_certified_8192"], rel=1e-12)
    assert r_c >= r_a
    assert nb.rho_certified(geometry, r_c, d, budget=8192) <= 0.5


def _random_geometry(base_jitter, stylus_length, tilt_deg):
    g = hj.default_geometry()
    base = np.asarray(g.base_points) + np.asarray(base_jitter).reshape(5, 3)
    nominal = hj.pose_from_centre(np.array([0.0, 0.0, 400.0]), 0.0, math.radians(tilt_deg), stylus_length)
    return hj.validate_geometry(hj.Geometry(jnp.asarray(base), jnp.asarray(float(stylus_length)), jnp.asarray(nominal)))


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    jitter=st.lists(st.floats(-30.0, 30.0), min_size=15, max_size=15),
    stylus_length=st.floats(90.0, 220.0),
    tilt=st.floats(-20.0, 20.0),
    r=st.floats(0.5, 12.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_bounds_dominate_on_random_geometries(jitter, stylus_length, tilt, r, seed):
    g = _random_geometry(jitter, stylus_length, tilt)
    d = 1.0
    key = jax.random.key(seed)
    x, c = _measured(g, r, d, 256, key, iters=8)
    s = bounds.sigma_e(g, x)
    assert float(jnp.max(s)) <= float(bounds.delta(g, r))
    cert = nb.delta_certified(g, r, budget=4096)
    assert float(jnp.max(s)) <= cert.value <= float(bounds.delta(g, r))
    rho_a = float(bounds.rho(g, r, d))
    if rho_a < 1:  # the Theorem's hypothesis
        assert float(jnp.max(c.rho_max)) <= rho_a
    if cert.value + float(bounds.epsilon(g, r, d)) < 1:
        assert float(jnp.max(c.rho_max)) <= cert.value + float(bounds.epsilon(g, r, d))
    # Lemma 2 directly: |J0^-1 R(x, e)| <= ε |e| for |e| <= d.
    e = hj.random_directions(jax.random.fold_in(key, 9), (x.shape[0],), d)
    jinv = jnp.linalg.inv(g.jacobian(g.nominal))
    R = g.lengths(x + e) - g.lengths(x) - jnp.einsum("nij,nj->ni", g.jacobian(x), e)
    assert float(jnp.max(jnp.linalg.norm(R @ jinv.T, axis=-1))) <= float(bounds.epsilon(g, r, d)) * d


def test_certified_bound_compiles_once_per_batch_shape(geometry):
    nb.delta_certified(geometry, 2.0, budget=20000)
    size = nb._cell_bounds._cache_size()
    for r in (3.0, 7.5):  # other radii reuse the same two batch shapes
        nb.delta_certified(geometry, r, budget=20000)
    assert nb._cell_bounds._cache_size() == size


def test_stylus_lipschitz_data(geometry):
    """The stylus's data for the generic bounds (docs/stylus.md#lipschitz): its chart box holds
    the ball, its cell radius is exact, H dominates sampled Jacobian differences (off the
    constraint too), and the generic terms dominate what they bound, though Lemmas 1 and 2 are
    sharper."""
    r = 6.0
    nom = np.asarray(geometry.nominal)
    lo, hi = geometry.chart_box(nom, r)
    x = np.asarray(sample_ball(jax.random.key(2), geometry.nominal, r, 512))
    assert np.all((lo <= x) & (x <= hi))
    a = np.array([[1.0, 2.0, 2.0, 3.0, 0.0, 4.0]])
    assert float(geometry.cell_metric_radius(np.zeros(6), a)[0]) == pytest.approx(5.0)
    y = x + np.asarray(jax.random.normal(jax.random.key(3), x.shape, jnp.float64))  # off the constraint
    both = np.maximum(np.asarray(hj.theorem_distance(x, nom)), np.asarray(hj.theorem_distance(y, nom)))
    ratio = (np.linalg.norm(np.asarray(geometry.jacobian(x) - geometry.jacobian(y)), ord=2, axis=(-2, -1))
             / np.asarray(hj.theorem_distance(x, y)))
    for R in (6.0, 12.0):
        assert np.all(ratio[both <= R] <= geometry.jacobian_lipschitz(nom, R))
    assert geometry.jacobian_lipschitz(nom, 80.0) == math.inf  # 2R >= L
    assert geometry.metric_lipschitz() == 1.0
    assert bounds.delta_lipschitz(geometry, r) >= float(bounds.delta(geometry, r))
    assert bounds.epsilon_lipschitz(geometry, r, 1.0) >= float(bounds.epsilon(geometry, r, 1.0))
    assert bounds.epsilon_bound(geometry, r, 1.0) == float(bounds.epsilon(geometry, r, 1.0))
    assert float(jnp.max(bounds.sigma_e(geometry, x))) <= bounds.delta_lipschitz(geometry, r)
    assert bounds.r_star_lipschitz(geometry, 0.5, 1.0) <= float(bounds.r_star(geometry, 0.5, 1.0))


def test_bad_arguments_are_named_before_tracing(geometry):
    """The jitted bounds check their arguments outside the trace (a NaN nominal gave NaN
    figures, complex radii lost their imaginary part, a non-mechanism an AttributeError)."""
    B = hj.bounds
    x = hj.sample_poses(jax.random.key(0), geometry, 3)
    nan_nominal = np.asarray(geometry.nominal) * np.nan
    cases = [
        (lambda: B.sigma_e(geometry, x, nominal=nan_nominal), "nominal must be finite"),
        (lambda: B.worst_linear_direction(geometry, x, nominal=nan_nominal), "nominal must be finite"),
        (lambda: B.sigma_e(geometry, x[:, :5]), r"x must have shape \(\.\.\., 6\)"),
        (lambda: B.sigma_e(geometry, np.asarray(x) + 1j), "x must be real"),
        (lambda: B.worst_linear_direction(geometry, x, d="a"), "d must hold real numbers"),
        (lambda: B.epsilon(geometry, 5.0, 1j), "d must be real"),
        (lambda: B.gamma(geometry, 5 + 1j), "r must be real"),
        (lambda: B.delta(geometry, True), "r must hold numbers"),
    ]
    for name in ("sigma_e", "sigma_jinv", "gamma", "error_norm", "jacobian_lipschitz", "delta_lipschitz"):
        fn = getattr(B, name)
        args = {"sigma_e": (x,), "gamma": (5.0,), "error_norm": (x,), "jacobian_lipschitz": (5.0,),
                "delta_lipschitz": (5.0,)}.get(name, ())
        cases.append((lambda fn=fn, args=args: fn(None, *args), "must be a hapjax mechanism"))
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    # The checks leave jit and grad as they were.
    np.testing.assert_allclose(jax.jit(lambda y: B.sigma_e(geometry, y))(x), B.sigma_e(geometry, x), rtol=1e-12)
    g = jax.grad(lambda n: B.sigma_e(geometry, x, nominal=n).sum())(geometry.nominal)
    assert np.all(np.isfinite(np.asarray(g)))


def test_the_stylus_covering_keeps_to_its_budget(geometry):
    """A budget below the first covering (2^3 x 4^2 = 128 cells) was exceeded without a word
    (budget 10 made 128 evaluations); bad ``initial`` pairs raised ZeroDivisionError or
    unpacking errors. Within budget, the evaluations never exceed it."""
    assert nb.min_budget(geometry) == 128
    with pytest.raises(ValueError, match="first covering, 2\\^3 x 4\\^2 = 128 cells"):
        nb.delta_certified(geometry, 2.0, budget=10)
    for initial in ((0, 0), (1, 1, 1), (-1, 2), (1.5, 2)):
        with pytest.raises(ValueError, match="initial must be two positive counts"):
            nb.delta_certified(geometry, 2.0, initial=initial)
    for budget in (10, 200, 1000):
        cert = nb.delta_certified(geometry, 2.0, budget=budget, initial=(1, 1))
        assert 1 <= cert.evaluations <= budget


def test_rate_formulas_refuse_nan_and_negative_constants():
    """``ρ = |1 - α| + α(δ + ε)`` and ``ρ^N`` returned NaN for a NaN constant and a
    negative 'rate' for a negative one; an infinite constant (no bound) stays allowed."""
    for call in (lambda: bounds.rho_theorem(float("nan"), 0.1), lambda: bounds.rho_theorem(-1.0, 0.1),
                 lambda: bounds.rho_theorem(0.3, -0.1), lambda: bounds.n_step_factor(float("nan"), 8)):
        with pytest.raises(ValueError, match="non-negative bound"):
            call()
    assert float(bounds.rho_theorem(float("inf"), 0.1)) == math.inf
    assert float(bounds.rho_theorem(0.3, 0.1)) == pytest.approx(0.4)
    assert float(jax.grad(lambda d: bounds.rho_theorem(d, 0.1))(0.3)) == pytest.approx(1.0)
