"""The rotary delta mechanism: kinematics against an independent world-frame model, the
closed-form forward kinematics and Jacobian, the Lipschitz bound under adversarial search,
JSON, validation, float32 and batch independence.

Every batch evaluation goes through one of the compiled helpers below, with batches of
``N`` poses, so that the file compiles a handful of programs and runs in seconds.
"""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapjax.mechanisms._base import REGISTRY, Box, Mechanism
from hapjax.mechanisms._delta import Delta, default_delta

PHI = np.deg2rad([0.0, 120.0, 240.0])
RADIAL = np.stack([np.cos(PHI), np.sin(PHI), np.zeros(3)], axis=-1)  # (3 arms, 3)
N = 512


@jax.jit
def ik(m, x):
    return m.lengths(x)


@jax.jit
def jac(m, x):
    return m.jacobian(x)


def jac_autodiff_(m, x):
    return Mechanism.jacobian(m, x)  # the base class's default: forward-mode autodiff


jac_autodiff = jax.jit(jac_autodiff_)


@jax.jit
def fk(m, q, reference):
    return m.closed_form(q, reference)


def hessians_(m, x):
    """``(..., 3, 3, 3)``: ``∂²θ_i/∂x_j∂x_k``, by autodiff of the closed-form Jacobian."""
    return jax.vmap(jax.jacfwd(m.jacobian))(x)


hessians = jax.jit(hessians_)


@jax.jit
def feasible(m, q):
    return m.feasible(q, m.nominal)


@pytest.fixture(scope="module")
def delta():
    return default_delta()


def box_samples(mech, n=N, seed=0, margin=0.0):
    box = mech.default_workspace()
    return np.random.default_rng(seed).uniform(box.lo - margin, box.hi + margin, size=(n, 3))


def ball_samples(rng, x0, r, n=N):
    d = rng.normal(size=(n, 3))
    return x0 + d / np.linalg.norm(d, axis=1, keepdims=True) * r * rng.uniform(size=(n, 1)) ** (1 / 3)


def dims(mech):
    return tuple(float(getattr(mech, f)) for f in ("base_radius", "effector_radius", "upper_arm", "forearm"))


def world_model(mech, x, theta):
    """Independent world-frame geometry: motors ``M_i``, elbows ``E_i`` and forearm ends
    ``T_i`` (``(..., 3, 3)``) from the description: motor on the base circle, arm turning by
    ``θ`` below the base plane in the vertical plane through the motor."""
    R_b, R_e, l_a, _ = dims(mech)
    theta = np.asarray(theta)[..., :, None]
    motor = R_b * RADIAL
    elbow = motor + l_a * (np.cos(theta) * RADIAL - np.sin(theta) * np.array([0.0, 0.0, 1.0]))
    end = np.asarray(x)[..., None, :] + R_e * RADIAL
    return motor, elbow, end


def other_root(mech, x, theta):
    """The second root of each arm's constraint: ``a cos θ + b sin θ = c`` (from expanding
    ``|E(θ) - T|² = l_f²``) is symmetric about ``ψ = atan2(b, a)``, so it is ``2ψ - θ``."""
    motor, _, end = world_model(mech, x, theta)
    v = motor - end
    return 2.0 * np.arctan2(-v[..., 2], np.sum(v * RADIAL, axis=-1)) - np.asarray(theta)


# --- the chart and inverse kinematics -----------------------------------------------------------
def test_registered_and_chart(delta):
    assert REGISTRY["delta"] is Delta and isinstance(delta, Mechanism)
    assert delta.n == 3 and delta.name == "delta" and Delta.has_closed_form
    assert Delta.design_parameters == ("base_radius", "effector_radius", "upper_arm", "forearm")
    assert Delta.actuator_units == ("rad",) * 3 and Delta.workspace_axes == ("x", "y", "z")
    leaves = jax.tree_util.tree_leaves(delta)
    assert [np.shape(a) for a in leaves] == [(), (), (), (), (3,)]
    assert all(a.dtype == jnp.float64 for a in leaves)


def test_ik_satisfies_the_constraint_elbow_out(delta):
    x = box_samples(delta, margin=10.0)
    theta = np.asarray(ik(delta, x))
    assert np.all(np.isfinite(theta))
    l_f = dims(delta)[3]
    _, elbow, end = world_model(delta, x, theta)
    np.testing.assert_allclose(np.linalg.norm(elbow - end, axis=-1), l_f, rtol=0, atol=1e-9)
    # the mirror angle is the other root of the same constraint, a distinct one ...
    theta2 = other_root(delta, x, theta)
    _, elbow2, end2 = world_model(delta, x, theta2)
    np.testing.assert_allclose(np.linalg.norm(elbow2 - end2, axis=-1), l_f, atol=1e-9)
    assert np.min(np.abs(np.cos(theta) - np.cos(theta2))) > 1e-3
    # ... and the chosen elbow is the one farther from the z axis
    assert np.all(np.hypot(elbow[..., 0], elbow[..., 1]) > np.hypot(elbow2[..., 0], elbow2[..., 1]))


def test_nominal_angles_and_symmetry(delta):
    np.testing.assert_allclose(np.asarray(delta.lengths(delta.nominal)), 0.286670, atol=5e-7)  # eager
    # a turn by 120° about z moves each arm's pose to the next arm
    x = box_samples(delta, seed=2)
    c, s = math.cos(2 * math.pi / 3), math.sin(2 * math.pi / 3)
    xr = np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1], x[:, 2]], axis=-1)
    np.testing.assert_allclose(np.asarray(ik(delta, xr)), np.roll(np.asarray(ik(delta, x)), 1, axis=-1), atol=1e-12)


def test_out_of_reach_is_nan(delta):
    x = np.broadcast_to(np.asarray(delta.nominal), (N, 3)).copy()
    x[0] = [0.0, 0.0, -400.0]  # beyond every arm
    x[1] = [-200.0, 0.0, -250.0]  # beyond arm 1 only
    q, J = np.asarray(ik(delta, x)), np.asarray(jac(delta, x))
    assert np.all(np.isnan(q[0])) and np.isnan(q[1, 0]) and np.all(np.isfinite(q[1, 1:]))
    assert np.all(np.isfinite(q[2:]))
    assert np.all(np.isnan(J[0])) and np.all(np.isnan(J[1, 0])) and np.all(np.isfinite(J[1, 1:]))


def test_closed_form_jacobian_matches_autodiff(delta):
    x = box_samples(delta, seed=3, margin=10.0)
    J = np.asarray(jac(delta, x))
    assert J.shape == (N, 3, 3)
    np.testing.assert_allclose(J, np.asarray(jac_autodiff(delta, x)), rtol=1e-10, atol=1e-15)


def test_lengths_soa_matches_lengths(delta):
    x = box_samples(delta, seed=4)
    rows = jax.jit(lambda m, x: m.lengths_soa(x))(delta, x.T)
    assert len(rows) == 3 and all(r.shape == (N,) for r in rows)
    np.testing.assert_allclose(np.stack(rows, axis=-1), np.asarray(ik(delta, x)), rtol=1e-14, atol=0)


def test_attachment_points_translate_together(delta):
    x, y = box_samples(delta, 20, seed=5), box_samples(delta, 20, seed=6)
    P = np.asarray(delta.attachment_points(x))
    assert P.shape == (20, 3, 3)
    np.testing.assert_allclose(P, world_model(delta, x, np.zeros((20, 3)))[2], atol=1e-12)
    np.testing.assert_allclose(np.asarray(delta.distance(x, y)), np.linalg.norm(x - y, axis=-1), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(delta.coordinates(x)), x)
    np.testing.assert_array_equal(np.asarray(delta.poses_from_coordinates(x)), x)


# --- forward kinematics -----------------------------------------------------------------------------
def test_closed_form_inverts_ik(delta):
    x = box_samples(delta, seed=7)
    q = ik(delta, x)
    x0 = np.broadcast_to(np.asarray(delta.nominal), x.shape)
    xf, ok, deg = fk(delta, q, x0)
    assert xf.shape == (N, 3) and ok.shape == deg.shape == (N,)
    assert bool(jnp.all(ok)) and not bool(jnp.any(deg))
    np.testing.assert_allclose(np.asarray(xf), x, rtol=0, atol=1e-9)
    assert bool(jnp.all(feasible(delta, q)))
    # the other root, the mirror through the centres' plane, is above and on the spheres too
    xu, _, _ = fk(delta, q, x + np.array([0.0, 0.0, 1000.0]))
    assert np.all(np.asarray(xu)[:, 2] > x[:, 2] + 1.0)
    _, elbow, end = world_model(delta, np.asarray(xu), np.asarray(q))
    np.testing.assert_allclose(np.linalg.norm(elbow - end, axis=-1), dims(delta)[3], atol=1e-9)


def test_newton_loop_inverts_ik(delta):
    x = box_samples(delta, seed=8)

    def solve3(A, b):  # Cramer's rule, per sample
        def det(c0, c1, c2):
            return jnp.sum(c0 * jnp.cross(c1, c2), axis=-1)

        cols = [A[..., :, k] for k in range(3)]
        d = det(*cols)
        return jnp.stack([det(*(b if j == k else cols[j] for j in range(3))) / d for k in range(3)], axis=-1)

    def newton(m, q):
        def body(_, xk):
            return xk + solve3(m.jacobian(xk), q - m.lengths(xk))

        return jax.lax.fori_loop(0, 8, body, jnp.broadcast_to(m.nominal, q.shape))

    newton = jax.jit(newton)

    np.testing.assert_allclose(np.asarray(newton(delta, ik(delta, x))), x, rtol=0, atol=1e-9)


def test_closed_form_unreachable_angles(delta):
    q = np.zeros((N, 3))
    q[0] = [0.86, -1.45, -2.88]
    R_b, R_e, l_a, l_f = dims(delta)
    t = q[0]
    c = (R_b - R_e + l_a * np.cos(t))[:, None] * RADIAL + np.outer(-l_a * np.sin(t), [0.0, 0.0, 1.0])
    a, b, e = np.linalg.norm(c[1] - c[2]), np.linalg.norm(c[0] - c[2]), np.linalg.norm(c[0] - c[1])
    area = 0.5 * np.linalg.norm(np.cross(c[1] - c[0], c[2] - c[0]))
    assert a * b * e / (4 * area) > l_f  # the centres' circumradius: the spheres cannot meet
    q[1] = [np.nan, 0.0, 0.0]
    x, ok, deg = fk(delta, q, np.broadcast_to(np.asarray(delta.nominal), q.shape))
    ok, deg = np.asarray(ok), np.asarray(deg)
    assert not ok[0] and not ok[1] and np.all(ok[2:]) and not np.any(deg)
    assert np.all(np.isfinite(np.asarray(x)[0]))  # the nearest real point
    f = np.asarray(feasible(delta, q))
    assert not f[0] and not f[1] and np.all(f[2:])


def test_closed_form_rejects_an_elbow_in_arm(delta):
    x = box_samples(delta, seed=9)
    q = np.asarray(ik(delta, x))
    q_in = q.copy()
    q_in[:, 1] = other_root(delta, x, q)[:, 1]  # arm 2 folded in: a real pose, not lengths'
    xf, ok, _ = fk(delta, q_in, np.broadcast_to(np.asarray(delta.nominal), x.shape))
    np.testing.assert_allclose(np.asarray(xf), x, atol=1e-8)  # the spheres still meet at x
    assert not bool(jnp.any(ok)) and not bool(jnp.any(feasible(delta, q_in)))


def test_closed_form_degenerate_centres(delta):
    R_b, R_e, l_a, _ = dims(delta)
    t = math.acos(-(R_b - R_e) / l_a)  # every shifted elbow on the z axis: collinear centres
    q = jnp.asarray([t, t, -t])
    assert bool(delta.closed_form(q)[2])
    assert bool(delta.feasible(q, delta.nominal))


# --- transformations ------------------------------------------------------------------------------
def test_jit_and_vmap_match_loops(delta):
    x = box_samples(delta, seed=10)
    ik1, jac1 = jax.jit(lambda m, x: m.lengths(x)), jax.jit(lambda m, x: m.jacobian(x))
    fk1 = jax.jit(lambda m, q: m.closed_form(q)[0])  # the default reference: the nominal
    q, J = np.asarray(ik(delta, x)), np.asarray(jac(delta, x))
    xf = np.asarray(fk(delta, q, np.broadcast_to(np.asarray(delta.nominal), x.shape))[0])
    for i in range(0, N, 101):
        np.testing.assert_allclose(np.asarray(ik1(delta, x[i])), q[i], rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(np.asarray(jac1(delta, x[i])), J[i], rtol=1e-13, atol=1e-17)
        np.testing.assert_allclose(np.asarray(fk1(delta, q[i])), xf[i], rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(delta.lengths))(x)), q, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(lambda q: delta.closed_form(q)[0]))(q)), xf, rtol=1e-13, atol=1e-12)
    # vmap over mechanisms (batched leaves)
    mechs = jax.tree_util.tree_map(lambda a: jnp.stack([a, a * 1.01]), delta)
    q2 = np.asarray(jax.vmap(ik1, in_axes=(0, None))(mechs, x[0]))
    scaled = Delta(*(a * 1.01 for a in jax.tree_util.tree_leaves(delta)))
    np.testing.assert_allclose(q2, np.stack([q[0], np.asarray(ik1(scaled, x[0]))]), rtol=1e-14, atol=1e-15)


def test_validate_is_skipped_under_jit(delta):
    out = jax.jit(lambda m: m.validate().lengths(m.nominal))(delta)
    np.testing.assert_allclose(np.asarray(out), 0.286670, atol=5e-7)


def test_geometry_gradients_match_finite_differences(delta):
    x = box_samples(delta, 8, seed=11)
    q_fixed = ik(delta, x)
    rng = np.random.default_rng(12)
    w, W = rng.normal(size=(9, 3)), rng.normal(size=(9, 3, 3))

    def f(m):  # the angles and Jacobians at the poses and at the nominal (J0), and the FK
        X = jnp.concatenate([x, m.nominal[None]])
        xf, _, _ = m.closed_form(q_fixed, x)
        return jnp.sum(w * m.lengths(X)) + 10.0 * jnp.sum(W * m.jacobian(X)) + 1e-3 * jnp.sum(w[:8] * xf)

    # forward mode (reverse mode is its transpose: no custom rules here); one program gives
    # the value for the differences and the derivative along a leaf
    value_and_tangent = jax.jit(lambda m, t: jax.jvp(f, (m,), (t,)))
    zero = jax.tree_util.tree_map(jnp.zeros_like, delta)
    h = 1e-4
    for name in ("base_radius", "effector_radius", "upper_arm", "forearm", "nominal"):
        leaf = np.asarray(getattr(delta, name))
        for idx in np.ndindex(leaf.shape):
            e = np.zeros_like(leaf)
            e[idx] = 1.0
            _, derivative = value_and_tangent(delta, dataclasses.replace(zero, **{name: jnp.asarray(e)}))
            plus = dataclasses.replace(delta, **{name: jnp.asarray(leaf + h * e)})
            minus = dataclasses.replace(delta, **{name: jnp.asarray(leaf - h * e)})
            fd = (float(value_and_tangent(plus, zero)[0]) - float(value_and_tangent(minus, zero)[0])) / (2 * h)
            np.testing.assert_allclose(float(derivative), fd, rtol=1e-6, atol=1e-9, err_msg=f"{name}{idx}")
            assert abs(fd) > 1e-3  # every leaf matters to f


# --- the estimator and the bound ------------------------------------------------------------------
def test_fixed_jacobian_step_contracts_at_the_bound_rate(delta):
    """``x + J0^-1 (q_m - q(x))`` maps the error by ``I - J0^-1 J̄``, of norm at most
    ``σ(J0^-1) H ρ`` for ``ρ`` the radius about the nominal that holds the iterates."""
    r = 6.0
    x0 = np.asarray(delta.nominal)
    J0inv = np.linalg.inv(np.asarray(jac(delta, np.broadcast_to(x0, (N, 3))))[0])
    kappa = np.linalg.norm(J0inv, 2) * delta.jacobian_lipschitz(x0, 2 * r) * 2 * r  # iterates stay within 2r
    assert kappa < 0.25
    x_true = ball_samples(np.random.default_rng(14), x0, r)
    qm = np.asarray(ik(delta, x_true))
    xk = np.broadcast_to(x0, x_true.shape)
    err = np.linalg.norm(xk - x_true, axis=1)
    worst = 0.0
    for _ in range(8):
        xk = xk + (qm - np.asarray(ik(delta, xk))) @ J0inv.T
        new = np.linalg.norm(xk - x_true, axis=1)
        assert np.all(new <= kappa * err + 1e-12)
        if np.any(err > 1e-6):
            worst = max(worst, float(np.max(new[err > 1e-6] / err[err > 1e-6])))
        err = new
    assert err.max() < 1e-9
    assert worst > 0.1 * kappa  # the bound is not vacuous here


def test_hessian_bounds_are_exact_at_a_point(delta):
    xs = box_samples(delta, seed=15)
    norms = np.linalg.norm(np.asarray(hessians(delta, xs)), 2, axis=(-2, -1))
    for x, nx in zip(xs[:8], norms[:8]):
        np.testing.assert_allclose(delta.hessian_bounds(x, 0.0), nx, rtol=1e-7)


def _ratios_and_gradients(m, a, b):
    """The four ratios over pairs ``(a, b)`` ``(n, 3)`` and their gradients: column 0 is
    ``‖J(a) - J(b)‖_F / |a - b|`` (at least the spectral norm's ratio; the bound's
    derivation bounds the Frobenius norm), columns 1-3 arm ``i``'s
    ``|∇θ_i(a) - ∇θ_i(b)| / |a - b|``. Gradients by the chain rule from the Hessians
    ``∂J_ij/∂x_k`` (autodiff of the closed-form Jacobian); returns ``(v (n, 4), ga, gb
    (n, 4, 3))``."""
    dJ = np.asarray(jac(m, a)) - np.asarray(jac(m, b))
    Ha, Hb = np.asarray(hessians(m, a)), np.asarray(hessians(m, b))
    delta = a - b
    dist = np.linalg.norm(delta, axis=-1)[:, None]
    rows = np.linalg.norm(dJ, axis=-1)
    num = np.concatenate([np.linalg.norm(rows, axis=-1, keepdims=True), rows], axis=-1)  # (n, 4)
    ra = np.einsum("nij,nijk->nik", dJ, Ha)  # ∂(|ΔJ_i|²/2)/∂a
    rb = -np.einsum("nij,nijk->nik", dJ, Hb)
    ga_num = np.concatenate([ra.sum(1, keepdims=True), ra], axis=1) / num[..., None]
    gb_num = np.concatenate([rb.sum(1, keepdims=True), rb], axis=1) / num[..., None]
    v = num / dist
    unit = (delta / dist)[:, None, :]
    return v, ga_num / dist[..., None] - (v / dist)[..., None] * unit, gb_num / dist[..., None] + (v / dist)[..., None] * unit


def _ascent(m, x0, r, a, b, steps=40):
    """Projected, normalised gradient ascent over pairs in the ball of radius ``r`` about
    ``x0`` from the starts ``a, b`` ``(N, 3)``, start ``j`` climbing ratio ``j % 4``;
    returns the largest value of each ratio seen (and checks the gradients' sign)."""

    def project(x):
        d = x - x0
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        return x0 + d * np.minimum(1.0, r / np.maximum(n, 1e-30))

    k = np.arange(len(a)) % 4
    pick = np.arange(len(a))
    best = np.zeros(4)
    for i in range(steps + 1):
        v, ga, gb = _ratios_and_gradients(m, a, b)
        mine = v[pick, k]
        ok = np.linalg.norm(a - b, axis=-1) > 1e-6 * r
        best = np.maximum(best, np.max(np.where(ok[:, None], v, 0.0), axis=0))
        if i == steps:
            return best
        ga, gb = ga[pick, k], gb[pick, k]
        lr = 0.1 * r * 0.9**i
        na = np.linalg.norm(ga, axis=-1, keepdims=True) + 1e-300
        nb = np.linalg.norm(gb, axis=-1, keepdims=True) + 1e-300
        if i == 0:  # a short step along the gradient raises the ratio
            h = 1e-4 * r
            up, _, _ = _ratios_and_gradients(m, a + h * ga / na, b + h * gb / nb)
            assert np.mean(up[pick, k] > mine) > 0.9
        a, b = project(a + lr * ga / na), project(b + lr * gb / nb)


@pytest.mark.parametrize("where, r", [("nominal", 1.0), ("nominal", 6.0), ("corner", 6.0), ("nominal", 30.0)])
def test_lipschitz_bound_survives_adversarial_pairs(delta, where, r):
    x0 = np.asarray(delta.nominal) if where == "nominal" else delta.default_workspace().lo
    H = delta.jacobian_lipschitz(x0, r)
    bounds = np.array([H, *delta.hessian_bounds(x0, r)])
    assert np.all(np.isfinite(bounds))
    rng = np.random.default_rng(16)
    # sampled pairs (spectral and Frobenius norms, rows), and the Hessians at sampled points
    a, b = ball_samples(rng, x0, r), ball_samples(rng, x0, r)
    v, _, _ = _ratios_and_gradients(delta, a, b)
    assert np.all(v <= bounds)
    dJ = np.asarray(jac(delta, a)) - np.asarray(jac(delta, b))
    assert np.all(np.linalg.norm(dJ, 2, axis=(-2, -1)) <= H * np.linalg.norm(a - b, axis=-1))
    norms = np.linalg.norm(np.asarray(hessians(delta, a)), 2, axis=(-2, -1))
    assert np.all(norms <= bounds[1:])
    # adversarial pairs, from close pairs at sampled points
    b = a + rng.normal(size=a.shape) * 0.02 * r
    best = _ascent(delta, x0, r, a, b)
    assert np.all(best <= bounds), (best, bounds)
    # the search gets near the bounds (tight for small balls, interval-loose for large)
    assert np.all(best >= (0.7 if r <= 6.0 else 0.4) * bounds), (best / bounds)


def test_lipschitz_bound_gives_up_where_the_argument_fails(delta):
    x0 = np.asarray(delta.nominal)
    assert delta.jacobian_lipschitz(x0, 90.0) == math.inf  # the ball reaches the reach boundary
    assert delta.jacobian_lipschitz(np.array([0.0, 0.0, -5.0]), 6.0) == math.inf  # it meets z = 0
    H = [delta.jacobian_lipschitz(x0, r) for r in (0.0, 1.0, 6.0, 20.0, 40.0)]
    assert all(a < b for a, b in zip(H, H[1:]))
    with pytest.raises(ValueError, match="radius"):
        delta.jacobian_lipschitz(x0, -1.0)
    with pytest.raises(ValueError, match="x0"):
        delta.jacobian_lipschitz([0.0, 0.0], 1.0)


# --- workspace and the default ----------------------------------------------------------------------
def test_default_workspace_is_reachable_and_well_conditioned(delta):
    box = delta.default_workspace()
    assert isinstance(box, Box)
    np.testing.assert_allclose(0.5 * (box.lo + box.hi), np.asarray(delta.nominal))
    np.testing.assert_allclose(box.hi - box.lo, 80.0)
    axes = [np.linspace(a, b, 8) for a, b in zip(box.lo, box.hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    assert grid.shape == (N, 3)
    q = np.asarray(ik(delta, grid))
    assert np.all(np.isfinite(q))
    assert np.degrees(q.min()) > -30.1 and np.degrees(q.max()) < 53.4
    assert np.linalg.cond(np.asarray(jac(delta, grid))).max() <= 1.84
    _, elbow, _ = world_model(delta, grid, q)
    assert np.hypot(elbow[..., 0], elbow[..., 1]).min() >= 165.0
    # the interval argument covers the whole box: a finite bound on the ball around it
    assert np.isfinite(delta.jacobian_lipschitz(delta.nominal, 40.0 * math.sqrt(3.0)))


def test_default_check_values(delta):
    J0 = np.asarray(jac(delta, np.broadcast_to(np.asarray(delta.nominal), (N, 3))))[0]
    np.testing.assert_allclose(np.linalg.svd(J0, compute_uv=False), [0.012651, 0.009031, 0.009031], rtol=1e-4)
    np.testing.assert_allclose(np.linalg.cond(J0), 1.401, rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(np.linalg.inv(J0), 2), 110.73, rtol=1e-4)
    np.testing.assert_allclose(delta.jacobian_lipschitz(delta.nominal, 1.0), 9.426e-5, rtol=1e-3)
    np.testing.assert_allclose(delta.jacobian_lipschitz(delta.nominal, 6.0), 1.1685e-4, rtol=1e-3)


# --- JSON and validation ------------------------------------------------------------------------
def test_json_round_trip(delta):
    d = delta.to_dict()
    assert d == {
        "mechanism": "delta",
        "base_radius_mm": 100.0,
        "effector_radius_mm": 35.0,
        "upper_arm_mm": 110.0,
        "forearm_mm": 240.0,
        "nominal_pose_mm": [0.0, 0.0, -200.0],
    }
    back = Delta.from_dict(json.loads(json.dumps(d)))
    assert back.to_dict() == d
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(delta)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    odd = Delta.from_dict({**d, "forearm_mm": 250.5, "nominal_pose_mm": [1.5, -2.25, -190.0]})
    assert Delta.from_dict(json.loads(json.dumps(odd.to_dict()))).to_dict() == odd.to_dict()
    no_name = {k: v for k, v in d.items() if k != "mechanism"}
    assert Delta.from_dict(no_name).to_dict() == d


@pytest.mark.parametrize(
    "change, message",
    [
        ({"forearm_mm": 0.0}, "forearm_mm must be positive"),
        ({"upper_arm_mm": -110.0}, "upper_arm_mm must be positive"),
        ({"base_radius_mm": float("nan")}, "base_radius_mm must be finite"),
        ({"nominal_pose_mm": [0.0, float("nan"), -200.0]}, "nominal_pose_mm must be finite"),
        ({"nominal_pose_mm": [0.0, 0.0, -400.0]}, "out of reach of arm"),
        ({"nominal_pose_mm": [0.0, -200.0]}, r"nominal_pose_mm must have shape \(3,\)"),
        ({"forarm_mm": 240.0}, r"unknown key 'forarm_mm' \(did you mean 'forearm_mm'\?\)"),
        ({"effector_radius_mm": "35"}, r"effector_radius_mm must hold JSON numbers, got '35' \(str\)"),
        ({"forearm_mm": True}, r"forearm_mm must hold JSON numbers, got True \(bool\)"),
        ({"nominal_pose_mm": [0.0, False, -200.0]}, "nominal_pose_mm must hold JSON numbers"),
        ({"nominal_pose_mm": None}, "nominal_pose_mm must hold JSON numbers"),
        ({"mechanism": "stylus"}, "must be 'delta'"),
    ],
)
def test_from_dict_errors(delta, change, message):
    with pytest.raises(ValueError, match=message):
        Delta.from_dict({**delta.to_dict(), **change})


def test_from_dict_missing_key_and_validate_false(delta):
    d = delta.to_dict()
    del d["upper_arm_mm"]
    with pytest.raises(ValueError, match="lacks 'upper_arm_mm'"):
        Delta.from_dict(d)
    with pytest.raises(ValueError, match="JSON object"):
        Delta.from_dict([1, 2])
    # validate=False skips the reach check but not the strict reading
    far = {**delta.to_dict(), "nominal_pose_mm": [0.0, 0.0, -400.0]}
    assert Delta.from_dict(far, validate=False).to_dict()["nominal_pose_mm"] == [0.0, 0.0, -400.0]
    with pytest.raises(ValueError, match="str"):
        Delta.from_dict({**far, "forearm_mm": "240"}, validate=False)


def test_validate_errors(delta):
    def with_(**kw):
        return Delta(**{**delta.__dict__, **{k: jnp.asarray(v) for k, v in kw.items()}})

    with pytest.raises(ValueError, match="effector_radius must be positive"):
        with_(effector_radius=0.0).validate()
    with pytest.raises(ValueError, match="upper_arm must be positive"):
        with_(upper_arm=-1.0).validate()
    with pytest.raises(ValueError, match="forearm must be finite"):
        with_(forearm=np.inf).validate()
    with pytest.raises(ValueError, match="base_radius must be finite"):
        with_(base_radius=np.nan).validate()
    with pytest.raises(ValueError, match="base_radius must be a scalar"):
        with_(base_radius=[100.0, 1.0]).validate()
    with pytest.raises(ValueError, match=r"nominal must have shape \(3,\)"):
        with_(nominal=[0.0, 0.0]).validate()
    with pytest.raises(ValueError, match="nominal must be finite"):
        with_(nominal=[0.0, np.nan, -200.0]).validate()
    with pytest.raises(ValueError, match=r"arm\(s\) \[1\]"):
        with_(nominal=[-200.0, 0.0, -250.0]).validate()  # only arm 1 falls short
    with pytest.raises(ValueError, match="condition number 1.4 > 1.2"):
        delta.validate(max_condition=1.2)
    assert delta.validate() is delta


# --- float32 and batch independence ----------------------------------------------------------------
def test_float32(delta):
    m32 = delta.astype(jnp.float32)
    assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(m32))
    x64 = box_samples(delta, seed=17)
    x = jnp.asarray(x64, jnp.float32)
    q = ik(m32, x)
    assert q.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(q), np.asarray(ik(delta, x64)), atol=2e-5)
    J = jac(m32, x)
    assert J.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(J), np.asarray(jac(delta, x64)), rtol=1e-4, atol=1e-7)
    xf, ok, deg = fk(m32, q, jnp.broadcast_to(m32.nominal, x.shape))
    assert xf.dtype == jnp.float32 and bool(jnp.all(ok)) and not bool(jnp.any(deg))
    np.testing.assert_allclose(np.asarray(xf), x64, atol=5e-3)
    assert m32.attachment_points(x).dtype == jnp.float32
    # the fixed-Jacobian estimator converges in float32
    J0 = np.asarray(jac(delta, np.broadcast_to(np.asarray(delta.nominal), (N, 3))))[0]
    J0inv = np.linalg.inv(J0).astype(np.float32)
    xk = np.broadcast_to(np.asarray(m32.nominal), x.shape)
    for _ in range(12):
        xk = xk + (np.asarray(q) - np.asarray(ik(m32, xk))) @ J0inv.T
        assert xk.dtype == np.float32
    np.testing.assert_allclose(xk, x64, atol=5e-3)
    assert m32.validate() is m32


def test_lengths_soa_is_batch_size_independent(delta):
    """Bit-identical rows for a sample whatever the batch (of 7 or of 1000) it is in."""
    for m in (delta, delta.astype(jnp.float32)):
        big = jnp.asarray(box_samples(delta, 1000, seed=18).T, m.nominal.dtype)
        f = jax.jit(lambda m, x: m.lengths_soa(x))
        rows_big = [np.asarray(r) for r in f(m, big)]
        for start in (0, 500, 993):
            rows_small = f(m, big[:, start:start + 7])
            for rb, rs in zip(rows_big, rows_small):
                np.testing.assert_array_equal(rb[start:start + 7], np.asarray(rs))


def test_an_out_of_reach_nominal_is_refused_by_name():
    """The Jacobian at an unreachable nominal is not finite: refused by name (the condition
    number's SVD raised NumPy's 'SVD did not converge')."""
    import hapjax as hj

    m = hj.default_geometry("delta")
    q = hj.inverse_kinematics(m, m.nominal[None])
    with pytest.raises(ValueError, match="not finite: the pose is out of the mechanism's reach"):
        hj.fk_fixed_jacobian(m, q, m.nominal[None], nominal=jnp.zeros(3))
