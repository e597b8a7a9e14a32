"""Inverse kinematics, Jacobian and the three forward-kinematics solvers."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import Status


def _workspace_poses(n, seed=0, dtype=jnp.float64):
    return hj.sample_workspace(jax.random.key(seed), hj.default_workspace(), n, 145.0, dtype=dtype)


def _errors(n, d=1.0, seed=1, dtype=jnp.float64):
    return hj.random_directions(jax.random.key(seed), (n,), d, dtype)


def test_closed_form_inverts_ik_over_the_workspace(geometry):
    x = _workspace_poses(2000)
    sol = hj.fk_closed_form(geometry, hj.rod_lengths(geometry, x))
    assert np.all(np.asarray(sol.status) == Status.OK)
    assert float(jnp.max(jnp.abs(sol.x - x))) < 1e-9


def test_closed_form_picks_the_root_nearest_the_reference(geometry):
    x = _workspace_poses(50)
    mirrored = x * jnp.array([1, 1, -1, 1, 1, -1.0])  # q's mirror root is in z -> -z
    sol = hj.fk_closed_form(geometry, hj.rod_lengths(geometry, x), reference=mirrored)
    np.testing.assert_allclose(sol.x, mirrored, atol=1e-9)


def test_analytic_jacobian_equals_autodiff(geometry):
    x = _workspace_poses(20)
    J = hj.rod_jacobian(geometry, x)
    J_ad = jax.vmap(jax.jacfwd(lambda xi: hj.rod_lengths(geometry, xi)))(x)
    np.testing.assert_allclose(J, J_ad, atol=1e-13)


def test_fixed_jacobian_one_step_equals_the_formula(geometry):
    x = _workspace_poses(10)
    x_init = x + _errors(10)
    lm = hj.rod_lengths(geometry, x)
    alpha = 0.7
    sol = hj.fk_fixed_jacobian(geometry, lm, x_init, alpha=alpha, iters=1)
    J0inv = jnp.linalg.inv(hj.rod_jacobian(geometry, geometry.nominal))
    expected = x_init + alpha * (lm - hj.rod_lengths(geometry, x_init)) @ J0inv.T
    np.testing.assert_allclose(sol.x, expected, rtol=0, atol=1e-11)


def test_fixed_jacobian_converges_near_the_nominal(geometry):
    x = hj.sample_ball(jax.random.key(0), geometry.nominal, 5.0, 500)
    sol = hj.fk_fixed_jacobian(geometry, hj.rod_lengths(geometry, x), x + _errors(500), iters=12)
    assert np.all(np.asarray(sol.status) == Status.OK)
    assert float(jnp.max(jnp.linalg.norm(sol.x - x, axis=-1))) < 1e-6


def test_history_matches_the_plain_path(geometry):
    x = _workspace_poses(64)
    lm, x_init = hj.rod_lengths(geometry, x), x + _errors(64)
    plain = hj.fk_fixed_jacobian(geometry, lm, x_init, iters=5)
    hist = hj.fk_fixed_jacobian(geometry, lm, x_init, iters=5, return_history=True)
    assert hist.history.shape == (64, 6, 6)
    np.testing.assert_array_equal(hist.history[:, 0], x_init)
    np.testing.assert_allclose(hist.history[:, -1], plain.x, atol=1e-12)
    np.testing.assert_array_equal(hist.status, plain.status)


def test_newton_converges_quadratically(geometry):
    x = _workspace_poses(200)
    lm = hj.rod_lengths(geometry, x)
    sol = hj.fk_newton(geometry, lm, x + _errors(200, d=2.0), iters=6, return_history=True)
    assert np.all(np.asarray(sol.status) == Status.OK)
    err = np.linalg.norm(np.asarray(sol.history) - np.asarray(x)[:, None], axis=-1)
    # e_{k+1} <= C e_k^2 with one modest C on every step whose result is above round-off.
    above = err[:, 1:] > 1e-10
    c = err[:, 1:] / err[:, :-1] ** 2
    assert above[:, :2].all() and np.max(c[above]) < 0.05
    assert np.all(err[:, 3] < 1e-9)
    # ...and faster than linear: the second step's ratio is smaller than the first's.
    assert np.all(err[:, 2] / err[:, 1] < err[:, 1] / err[:, 0])


@pytest.mark.parametrize("solver", ["fixed", "newton", "closed"])
def test_jit_and_vmap_equal_a_per_sample_loop(geometry, solver):
    x = _workspace_poses(8)
    lm, x_init = hj.rod_lengths(geometry, x), x + _errors(8)
    call = {
        "fixed": lambda l, xi: hj.fk_fixed_jacobian(geometry, l, xi, iters=6),
        "newton": lambda l, xi: hj.fk_newton(geometry, l, xi, iters=4),
        "closed": lambda l, xi: hj.fk_closed_form(geometry, l),
    }[solver]
    batch = call(lm, x_init)
    jitted = jax.jit(call)(lm, x_init)
    vmapped = jax.vmap(call)(lm, x_init)
    for i in range(8):
        one = call(lm[i], x_init[i])
        np.testing.assert_allclose(batch.x[i], one.x, atol=1e-10)
        np.testing.assert_allclose(jitted.x[i], one.x, atol=1e-10)
        np.testing.assert_allclose(vmapped.x[i], one.x, atol=1e-10)
        assert batch.status[i] == one.status == vmapped.status[i]


def test_leading_batch_shapes_and_per_sample_nominals(geometry):
    x = _workspace_poses(12).reshape(3, 4, 6)
    lm = hj.rod_lengths(geometry, x)
    assert lm.shape == (3, 4, 6) and hj.rod_jacobian(geometry, x).shape == (3, 4, 6, 6)
    nominals = x + 0.5  # one nominal per sample, broadcasting (3, 4, 6)
    sol = hj.fk_fixed_jacobian(geometry, lm, x + 0.3, nominal=nominals, iters=10)
    assert sol.x.shape == (3, 4, 6) and sol.status.shape == (3, 4)
    for idx in [(0, 0), (2, 3)]:
        one = hj.fk_fixed_jacobian(geometry, lm[idx], x[idx] + 0.3, nominal=nominals[idx], iters=10)
        np.testing.assert_allclose(sol.x[idx], one.x, atol=1e-10)
    # A (6,) x_init broadcasts against a batch of lengths.
    assert hj.fk_newton(geometry, lm, geometry.nominal).x.shape == (3, 4, 6)


@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 2e-3), (jnp.float64, 1e-9)])
def test_results_follow_the_dtype_of_the_lengths(geometry, dtype, tol):
    x = hj.sample_ball(jax.random.key(3), geometry.nominal, 4.0, 256)
    lm = hj.rod_lengths(geometry, x).astype(dtype)
    x_init = (x + _errors(256)).astype(dtype)
    for sol in (
        hj.fk_fixed_jacobian(geometry, lm, x_init, iters=12),
        hj.fk_newton(geometry, lm, x_init),
        hj.fk_closed_form(geometry, lm),
    ):
        assert sol.x.dtype == dtype and sol.residual.dtype == dtype
        assert np.all(np.asarray(sol.status) == Status.OK)
        assert float(jnp.max(jnp.abs(sol.x.astype(jnp.float64) - x))) < tol


def test_gradients_match_finite_differences(geometry):
    x = hj.sample_ball(jax.random.key(5), geometry.nominal, 3.0, 1)[0]
    lm = hj.rod_lengths(geometry, x)
    x_init = x + _errors(1)[0]
    w = jnp.arange(1.0, 7.0)

    def f(g, l):
        return jnp.dot(w, hj.fk_fixed_jacobian(g, l, x_init, iters=4).x)

    g_geom, g_len = jax.grad(f, argnums=(0, 1))(geometry, lm)
    # Central differences of f ~ 10^3 (poses ~ 400 mm): h = 1e-6 leaves a round-off of about
    # 1e-6 relative, as large as the tolerance; at h = 1e-4 both error terms are ~1e-8.
    h = 1e-4
    for i in range(6):
        e = jnp.zeros(6).at[i].set(h)
        fd = (f(geometry, lm + e) - f(geometry, lm - e)) / (2 * h)
        assert float(g_len[i]) == pytest.approx(float(fd), rel=1e-6, abs=1e-8)
    for i, j in [(0, 0), (2, 1), (4, 2)]:
        def shifted(s):
            return dataclasses.replace(geometry, base_points=geometry.base_points.at[i, j].add(s))
        fd = (f(shifted(h), lm) - f(shifted(-h), lm)) / (2 * h)
        assert float(g_geom.base_points[i, j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-8)
    # At the nominal itself (zero residual, zero step) gradients stay finite.
    l0 = hj.rod_lengths(geometry, geometry.nominal)
    g0 = jax.grad(lambda g: jnp.sum(hj.fk_fixed_jacobian(g, l0, g.nominal, iters=3).x))(geometry)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(g0))
    gc = jax.grad(lambda l: jnp.sum(hj.fk_closed_form(geometry, l).x))(l0)
    assert np.all(np.isfinite(gc))


def test_bad_samples_get_status_and_leave_the_others_untouched(geometry):
    x = _workspace_poses(6)
    lm = hj.rod_lengths(geometry, x)
    x_init = x + _errors(6)
    bad = lm.at[1, 2].set(jnp.nan).at[3].set(jnp.array([145.0, 10.0, 10.0, 10.0, 10.0, 10.0]))
    bad_init = x_init.at[4, 0].set(jnp.inf)
    for solve in (
        lambda l, xi: hj.fk_fixed_jacobian(geometry, l, xi, iters=10),
        lambda l, xi: hj.fk_newton(geometry, l, xi),
        lambda l, xi: hj.fk_closed_form(geometry, l, reference=xi),
    ):
        clean, dirty = solve(lm, x_init), solve(bad, bad_init)
        st = np.asarray(dirty.status)
        assert st[1] == Status.NONFINITE_INPUT and st[4] == Status.NONFINITE_INPUT
        assert st[3] == Status.INFEASIBLE
        for i in (0, 2, 5):
            np.testing.assert_array_equal(dirty.x[i], clean.x[i])
            assert dirty.status[i] == clean.status[i]


def test_non_convergence_and_divergence_are_reported(geometry):
    x = _workspace_poses(1)
    lm = hj.rod_lengths(geometry, x)
    slow = hj.fk_fixed_jacobian(geometry, lm, x + 1.0, iters=1)
    assert int(slow.status[0]) == Status.NOT_CONVERGED
    far = hj.fk_fixed_jacobian(geometry, lm, x + jnp.array([200.0, 0, 0, -200.0, 0, 0]), iters=30)
    assert int(far.status[0]) == Status.DIVERGED


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda g: hj.rod_lengths(g, jnp.zeros((3, 5))), r"\(\.\.\., 6\)"),
        (lambda g: hj.fk_fixed_jacobian(g, jnp.zeros((3, 6)), jnp.zeros((2, 6))), "broadcast"),
        (lambda g: hj.fk_fixed_jacobian(g, jnp.ones(6), g.nominal, iters=-1), "iters"),
        (lambda g: hj.fk_fixed_jacobian(g, jnp.ones(6), g.nominal, alpha=0.0), "alpha"),
        (lambda g: hj.fk_fixed_jacobian(g, jnp.ones(6), g.nominal, nominal=jnp.zeros(6)), "singular|conditioned"),
        (lambda g: hj.fk_newton(g, jnp.ones(6), g.nominal, tol=-1.0), "tol"),
        (lambda g: hj.fk_closed_form(g, jnp.ones((2, 7))), r"\(\.\.\., 6\)"),
        (lambda g: hj.fk_fixed_jacobian(g, jnp.ones(6, jnp.float16), g.nominal), "float32 or float64"),
    ],
)
def test_bad_arguments_raise_clear_errors(geometry, call, message):
    with pytest.raises(ValueError, match=message):
        call(geometry)


def test_singular_geometry_is_rejected():
    collinear = hj.Geometry(
        base_points=jnp.array([[-100.0, 0, 0], [100.0, 0, 0], [200.0, 0, 0], [300.0, 0, 0], [400.0, 0, 0]]),
        stylus_length=jnp.array(145.0),
        nominal=jnp.array([-72.5, 0, 400, 72.5, 0, 400]),
    )
    with pytest.raises(ValueError, match="singular|conditioned"):
        hj.fk_fixed_jacobian(collinear, jnp.ones(6), collinear.nominal)


@pytest.mark.parametrize("alpha", ["1", None, 1j, True])
def test_alpha_must_be_a_real_positive_scalar(alpha):
    """Text, None and complex step sizes ended in NumPy's TypeError; True was taken as 1."""
    g = hj.default_geometry()
    x = jnp.asarray(g.nominal)[None]
    with pytest.raises(ValueError, match="alpha must be a finite positive scalar"):
        hj.fk_fixed_jacobian(g, hj.inverse_kinematics(g, x), x, alpha=alpha)
