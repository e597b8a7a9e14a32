"""Gough–Stewart 6-6 platform: kinematics, chart, metric, Lipschitz bound, JSON, validation,
and the Dietmaier instance's assembly modes."""

import dataclasses
import functools
import json
import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapjax.mechanisms import _gough_stewart as gs
from hapjax.mechanisms._base import REGISTRY, Box, Mechanism

GS = gs.GoughStewart


@pytest.fixture(scope="module")
def default():
    return gs.default_gough_stewart()


@pytest.fixture(scope="module")
def dietmaier():
    return gs.dietmaier_gough_stewart()


# --- shared compiled helpers (the geometry is an argument: one compilation per dtype/shape) ---

# Compiled functions are shared by the tests and called on a few fixed batch sizes (N poses,
# NEWTON_N starts), so that the file compiles each about once.
N = 64
NEWTON_N = 256


def _batched(f):
    """``f(g, x, ...)`` compiled, for up to ``N`` poses ``x``: padded to ``N`` rows (with
    copies of the first) and trimmed back, in NumPy (no eager JAX operations to compile)."""
    jf = jax.jit(f)

    def pad(a):
        a = np.asarray(a)
        return np.concatenate([a, np.repeat(a[:1], N - len(a), 0)])

    def call(g, x, *rest):
        x = np.asarray(x)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        n = len(x)
        assert n <= N
        out = np.asarray(jf(g, pad(x), *(pad(r) for r in rest)))[:n]
        return out[0] if single else out

    return call


_lengths = _batched(lambda g, x: g.lengths(x))
_jacobian = _batched(lambda g, x: g.jacobian(x))
_jacobian_ad = _batched(lambda g, x: Mechanism.jacobian(g, x))
_attach = _batched(lambda g, x: g.attachment_points(x))
_distance = _batched(lambda g, x, y: g.distance(x, y))
_on_sphere = _batched(lambda g, x0, u, r: g.on_sphere(x0, u, r[:, 0]))
_soa = jax.jit(lambda g, x: g.lengths_soa(x))
_soa_more = jax.jit(lambda g, x, x0: (g.jacobian_soa(x), g.distance_soa(x, x0)))


@jax.jit
def _newton_block(g, q, x, iters, max_step):
    def body(_, x):
        dx = jnp.linalg.solve(g.jacobian(x), (q - g.lengths(x))[..., None])[..., 0]
        size = jnp.max(jnp.abs(dx), axis=-1, keepdims=True)
        return x + dx * jnp.minimum(1.0, max_step / jnp.maximum(size, 1e-300))

    x = jax.lax.fori_loop(0, iters, body, x)
    return x, jnp.max(jnp.abs(q - g.lengths(x)), axis=-1)


def _newton(g, q, x, iters=30, max_step=np.inf):
    """Full Newton ``x <- x + J(x)^-1 (q - q(x))`` (steps capped at ``max_step`` in the
    max-norm) from starts ``x`` ``(n, 6)``, in blocks of ``NEWTON_N``; ``(x, max residual)``."""
    x = np.asarray(x)
    dtype = x.dtype
    q = np.broadcast_to(np.asarray(q, dtype), x.shape)
    n = len(x)
    pad = (-n) % NEWTON_N
    x = np.concatenate([x, np.repeat(x[:1], pad, 0)])
    q = np.concatenate([q, np.repeat(q[:1], pad, 0)])
    outs = [_newton_block(g, q[i:i + NEWTON_N], x[i:i + NEWTON_N], iters, np.asarray(max_step, dtype))
            for i in range(0, len(x), NEWTON_N)]
    return np.concatenate([np.asarray(o[0]) for o in outs])[:n], np.concatenate([np.asarray(o[1]) for o in outs])[:n]


def _fixed_jacobian(g, x, q, jinv):
    """The estimator ``x <- x + J0^-1 (q - q(x))``, 60 steps, ``J0^-1 r`` row by row."""

    def body(_, x):
        return x + jnp.sum(jinv * (q - g.lengths(x))[..., None, :], axis=-1)

    return jax.lax.fori_loop(0, 60, body, x)


_estimate = _batched(_fixed_jacobian)


def workspace_poses(g, n, seed=0):
    box = g.default_workspace()
    c = np.random.default_rng(seed).uniform(box.lo, box.hi, (n, 6))
    return np.concatenate([c[:, :3], np.deg2rad(c[:, 3:])], axis=1)  # poses_from_coordinates, in NumPy


def special_poses(g):
    """Poses at and near the Rodrigues branch point and at large rotations."""
    t0 = np.asarray(g.nominal)[:3]
    d = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    thetas = [0.0, 1e-12, 1e-7, 1e-3, 0.5 - 1e-9, 0.5, 0.5 + 1e-9, 1.0, 2.0, 3.1, 4.0]
    return np.array([np.concatenate([t0 + [1.0, -2.0, 3.0], th * d]) for th in thetas])


# --- the class --------------------------------------------------------------------------------

# --- the class --------------------------------------------------------------------------------


def test_registered_mechanism_with_its_chart(default):
    assert REGISTRY["gough_stewart"] is GS
    assert isinstance(default, Mechanism) and default.n == 6
    assert GS.pose_units == ("mm",) * 3 + ("rad",) * 3
    assert GS.workspace_units == ("mm", "mm", "mm", "deg", "deg", "deg")
    assert GS.actuator_names == ("l1", "l2", "l3", "l4", "l5", "l6")
    assert not GS.has_closed_form
    leaves = jax.tree_util.tree_leaves(default)
    assert [np.shape(a) for a in leaves] == [(6, 3), (6, 3), (6,)]
    assert all(hasattr(default, name) for name in GS.design_parameters)
    with pytest.raises(ValueError, match="no closed-form"):
        default.closed_form(None, None)


def test_default_check_values(default):
    x0 = np.asarray(default.nominal)
    np.testing.assert_array_equal(x0, [0, 0, 300, 0, 0, 0])
    np.testing.assert_allclose(_lengths(default, x0), [342.85079374] * 6, atol=1e-7)
    J0 = np.asarray(_jacobian(default, x0))
    np.testing.assert_allclose(default.nominal_jacobians(x0), J0, rtol=0, atol=1e-13)
    assert np.linalg.cond(J0) == pytest.approx(280.03, abs=5e-3)
    assert np.linalg.norm(np.linalg.inv(J0), 2) == pytest.approx(1.2318, abs=1e-4)
    assert np.linalg.cond(J0 * np.array([1, 1, 1, 1 / 150, 1 / 150, 1 / 150])) == pytest.approx(2.68, abs=5e-3)
    assert default.jacobian_lipschitz(x0, 1.0) == pytest.approx(5.036, abs=1e-3)
    assert default.jacobian_lipschitz(x0, 6.0) == pytest.approx(5.137, abs=1e-3)
    box = default.default_workspace()
    assert isinstance(box, Box)
    assert box.lower == (-30.0, -30.0, 270.0, -10.0, -10.0, -10.0)
    assert box.upper == (30.0, 30.0, 330.0, 10.0, 10.0, 10.0)


# --- SO(3) ------------------------------------------------------------------------------------


def _exact_series(theta: float, m: int) -> float:
    """``Σ_k (-θ²)^k / (2k + m)!`` in exact rational arithmetic (60 terms)."""
    s = Fraction(theta) ** 2
    return float(sum(Fraction((-1) ** k) * s**k / math.factorial(2 * k + m) for k in range(60)))


THETAS = [0.0, 1e-9, 1e-4, 0.1, 0.3, 0.5 - 1e-12, 0.5, 0.5 + 1e-12, 0.9, 1.7, 2.9]


def test_so3_coefficients_exact_on_both_branches():
    direction = np.array([0.48, -0.6, 0.64])  # unit
    w = jnp.asarray(np.outer(THETAS, direction))
    _, a, b, c = (np.asarray(v) for v in jax.jit(gs.so3_coefficients)(w[:, 0], w[:, 1], w[:, 2]))
    _, na, nb, nc = gs._np_coefficients(np.asarray(w))
    for i, theta in enumerate(THETAS):
        assert a[i] == pytest.approx(_exact_series(theta, 1), rel=4e-16, abs=0)
        assert b[i] == pytest.approx(_exact_series(theta, 2), rel=4e-16, abs=0)
        # C's closed form loses a few digits to θ - sin θ just above the branch point.
        assert c[i] == pytest.approx(_exact_series(theta, 3), rel=1e-13 if theta > 0.5 else 4e-16, abs=0)
    np.testing.assert_allclose(np.stack([na, nb, nc]), np.stack([a, b, c]), rtol=1e-15)


def _expm(k: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a 30-term Taylor series."""
    j = max(0, int(np.ceil(np.log2(max(np.linalg.norm(k, 2), 1e-300)))) + 1)
    a = k / 2.0**j
    e, term = np.eye(3), np.eye(3)
    for n in range(1, 30):
        term = term @ a / n
        e = e + term
    for _ in range(j):
        e = e @ e
    return e


def test_rotation_is_the_matrix_exponential(default):
    rng = np.random.default_rng(1)
    x = np.concatenate([special_poses(default), rng.normal(size=(16, 6))])
    a = np.asarray(default.platform_points)
    got = np.asarray(_attach(default, x))
    for xi, p in zip(x, got):
        w = xi[3:]
        want = xi[:3] + a @ _expm(np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])).T
        np.testing.assert_allclose(p, want, rtol=0, atol=1e-12 * 300)


# The pose gradient and geometry gradient of one scalar, by reverse mode (as design
# optimisation uses it), and forward-mode derivatives of the closed-form Jacobian.
@jax.jit
def _scalar_grads(g, x, c):
    return jax.grad(lambda g, x: jnp.sum(c * g.lengths(x)), argnums=(0, 1))(g, x)


def _scalar(g, x, c):
    """``Σ_j c_j q_j(x)`` per pose, from the shared compiled lengths."""
    return np.sum(c * _lengths(g, x), axis=-1)
_jacobian_jvp = jax.jit(lambda g, x, dg, dx: jax.jvp(lambda g, x: g.jacobian(x), (g, x), (dg, dx))[1])


def _zero_rotation_poses(g):
    x = np.concatenate([np.repeat(np.asarray(g.nominal)[None], 6, 0), workspace_poses(g, N - 6, seed=2)])
    x[1:6, 3:] = np.outer([1e-300, 1e-12, 1e-6, 0.5 - 1e-15, 0.5], [0.48, -0.6, 0.64])
    return x


def test_derivatives_finite_and_exact_at_zero_rotation(default):
    x = _zero_rotation_poses(default)
    c = np.random.default_rng(3).normal(size=(N, 6))
    gg, gx = _scalar_grads(default, jnp.asarray(x), jnp.asarray(c))
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves((gg, gx)))
    # The pose gradient against central differences (ω = 0 among the rows).
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        fd = (np.asarray(_scalar(default, x + e, c)) - np.asarray(_scalar(default, x - e, c))) / (2 * h)
        np.testing.assert_allclose(gx[:, k], fd, rtol=1e-6, atol=1e-6)
    # d(R a)/dω at ω = 0 is -[a]× (the series branch).
    a = np.asarray(default.platform_points)
    for k in range(3):
        e = np.zeros(6)
        e[3 + k] = h
        dp = (np.asarray(_attach(default, x[0] + e)) - np.asarray(_attach(default, x[0] - e))) / (2 * h)
        np.testing.assert_allclose(dp, np.cross(np.eye(3)[k], a), atol=1e-7)  # e_k × a = -[a]× e_k


@pytest.mark.slow
def test_closed_form_jacobian_derivatives_match_central_differences(default):
    """Forward-mode derivatives of the closed-form Jacobian (what ascent on σ(E) takes),
    along the rotation axes at and near ω = 0 and along a geometry direction."""
    x = _zero_rotation_poses(default)
    h = 1e-6
    zero_g = jax.tree_util.tree_map(jnp.zeros_like, default)
    for k in range(3):
        dx = np.zeros((N, 6))
        dx[:, 3 + k] = 1.0
        dj = np.asarray(_jacobian_jvp(default, jnp.asarray(x), zero_g, jnp.asarray(dx)))
        assert np.all(np.isfinite(dj))
        fd = (np.asarray(_jacobian(default, x + h * dx)) - np.asarray(_jacobian(default, x - h * dx))) / (2 * h)
        np.testing.assert_allclose(dj, fd, rtol=0, atol=1e-6 * 300)
    rng = np.random.default_rng(10)
    direction = GS(jnp.asarray(rng.normal(size=(6, 3))), jnp.asarray(rng.normal(size=(6, 3))), jnp.zeros(6))
    dj = _jacobian_jvp(default, jnp.asarray(x), direction, jnp.zeros((N, 6)))
    h = 1e-4
    shifted = [jax.tree_util.tree_map(lambda a, d: a + s * d, default, direction) for s in (h, -h)]
    fd = (np.asarray(_jacobian(shifted[0], x)) - np.asarray(_jacobian(shifted[1], x))) / (2 * h)
    np.testing.assert_allclose(dj, fd, rtol=0, atol=1e-8)


# --- inverse kinematics, Jacobian, rows ---------------------------------------------------------


@pytest.mark.parametrize("which", ["default", "dietmaier"])
def test_closed_form_jacobian_matches_autodiff(which, request):
    g = request.getfixturevalue(which)
    x = np.concatenate([workspace_poses(g, N - 11, seed=4), special_poses(g)])
    if which == "dietmaier":
        x[: len(gs.DIETMAIER_ASSEMBLY_MODES)] = gs.DIETMAIER_ASSEMBLY_MODES
    J, J_ad = np.asarray(_jacobian(g, x)), np.asarray(_jacobian_ad(g, x))
    assert np.all(np.isfinite(J_ad))
    np.testing.assert_allclose(J, J_ad, rtol=0, atol=1e-13 * np.abs(J_ad).max())
    np.testing.assert_allclose(g.nominal_jacobians(x), J, rtol=0, atol=1e-13 * np.abs(J_ad).max())


def test_lengths_soa_rows_match_lengths_and_leg_norms(default):
    x = np.concatenate([workspace_poses(default, 1000 - 11, seed=5), special_poses(default)])
    rows = _soa(default, jnp.asarray(x.T))  # the batch size of the batch-independence test
    assert len(rows) == 6 and rows[0].shape == (1000,)
    q = np.concatenate([_lengths(default, x[i:i + N]) for i in range(0, 1000, N)])
    np.testing.assert_allclose(np.stack(rows, -1), q, rtol=1e-15, atol=0)
    p = np.asarray(_attach(default, x[-N:]))
    np.testing.assert_allclose(q[-N:], np.linalg.norm(p - np.asarray(default.base_points), axis=-1), rtol=1e-14)
    # The other row forms the maps use: the Jacobian and the distance from one pose.
    jac_rows, dist_rows = _soa_more(default, jnp.asarray(x[-N:].T), jnp.asarray(default.nominal))
    np.testing.assert_allclose(np.moveaxis(np.asarray(jac_rows), -1, 0), _jacobian(default, x[-N:]), rtol=0, atol=1e-13)
    x0 = np.repeat(np.asarray(default.nominal)[None], N, 0)
    np.testing.assert_allclose(dist_rows, _distance(default, x[-N:], x0), rtol=1e-14, atol=1e-12)
    # Rows of any batch shape (6, ...), traced only.
    shapes = jax.eval_shape(default.lengths_soa, jax.ShapeDtypeStruct((6, 10, 100), jnp.float64))
    assert [r.shape for r in shapes] == [(10, 100)] * 6


def test_jit_and_vmap_match_python_loops(default, dietmaier):
    # A batch of (geometry, pose) pairs: both designs and perturbed copies.
    rng = np.random.default_rng(6)
    k = 8
    geoms = [default if i % 2 == 0 else dietmaier for i in range(k)]
    geoms = [dataclass_replace(g, "platform_points", np.asarray(g.platform_points) * (1 + 0.01 * i))
             for i, g in enumerate(geoms)]
    xs = np.stack([np.asarray(g.nominal) + rng.normal(size=6) * 0.01 for g in geoms])
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *geoms)
    batched = jax.jit(jax.vmap(lambda g, x: (g.lengths(x), g.jacobian(x))))(stacked, jnp.asarray(xs))
    for i, (g, x) in enumerate(zip(geoms, xs)):  # one sample per call
        np.testing.assert_allclose(batched[0][i], _lengths(g, x), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(batched[1][i], _jacobian(g, x), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_lengths_soa_do_not_depend_on_the_batch(default, dtype):
    g = default.astype(dtype)
    x = workspace_poses(default, 1000, seed=7).copy()
    x[1, 3:] = 0.0  # the series branch
    x[2, 3:] = [0.6, 0.0, 0.0]  # the closed-form branch
    big = jnp.asarray(x.T, dtype)
    rows_big, rows_small = _soa(g, big), _soa(g, big[:, :7])
    for rb, rs in zip(rows_big, rows_small):
        assert rb.dtype == dtype
        np.testing.assert_array_equal(np.asarray(rb)[:7], np.asarray(rs))


def dataclass_replace(g, name, value):
    return dataclasses.replace(g, **{name: jnp.asarray(value)})


def test_geometry_gradients_match_central_differences(default):
    x = workspace_poses(default, N, seed=8)
    c = np.random.default_rng(9).normal(size=(N, 6))
    grads, _ = _scalar_grads(default, jnp.asarray(x), jnp.asarray(c))
    np.testing.assert_array_equal(grads.nominal, np.zeros(6))  # the nominal enters neither
    h = 1e-4
    for name in GS.design_parameters:
        leaf = np.asarray(getattr(default, name))
        fd = np.zeros_like(leaf)
        for idx in np.ndindex(leaf.shape):
            e = np.zeros_like(leaf)
            e[idx] = h
            plus = float(np.sum(_scalar(dataclass_replace(default, name, leaf + e), x, c)))
            minus = float(np.sum(_scalar(dataclass_replace(default, name, leaf - e), x, c)))
            fd[idx] = (plus - minus) / (2 * h)
        np.testing.assert_allclose(getattr(grads, name), fd, rtol=1e-6, atol=1e-6)


# --- forward kinematics by Newton ------------------------------------------------------------------


def test_newton_inverts_the_lengths_over_the_default_workspace(default):
    x_true = workspace_poses(default, NEWTON_N, seed=11)
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * 6, indexing="ij")).reshape(6, -1).T
    box = default.default_workspace()
    x_true[:64] = np.asarray(default.poses_from_coordinates(box.lo + corners * (box.hi - box.lo)))
    q = np.concatenate([_lengths(default, x_true[i:i + N]) for i in range(0, NEWTON_N, N)])
    x, res = _newton(default, q, np.repeat(np.asarray(default.nominal)[None], NEWTON_N, 0), iters=12)
    assert res.max() < 1e-9
    np.testing.assert_allclose(x, x_true, rtol=0, atol=1e-9)


def test_fixed_jacobian_estimator_converges_over_the_default_workspace(default):
    x_true = workspace_poses(default, N, seed=12)
    q = _lengths(default, x_true)
    jinv = np.linalg.inv(default.nominal_jacobians(default.nominal))
    x = _estimate(default, np.repeat(np.asarray(default.nominal)[None], N, 0), q, np.repeat(jinv[None], N, 0))
    np.testing.assert_allclose(x, x_true, rtol=0, atol=1e-9)


# --- the metric -------------------------------------------------------------------------------------


def test_distance_properties(default):
    x, y, z = (workspace_poses(default, N, seed=s) for s in (13, 14, 15))
    np.testing.assert_array_equal(_distance(default, x, x), np.zeros(N))
    np.testing.assert_array_equal(_distance(default, x, y), _distance(default, y, x))
    dxy, dyz, dxz = _distance(default, x, y), _distance(default, y, z), _distance(default, x, z)
    assert np.all(dxz <= dxy + dyz + 1e-12)
    shift = np.random.default_rng(16).normal(size=(N, 3)) * 10
    moved = x.copy()
    moved[:, :3] += shift
    np.testing.assert_allclose(_distance(default, x, moved), np.linalg.norm(shift, axis=-1), rtol=1e-12)
    # One rotation, two rotation vectors: distance zero.
    other = x.copy()
    w = x[:, 3:]
    other[:, 3:] = w - 2 * np.pi * w / np.linalg.norm(w, axis=-1, keepdims=True)
    np.testing.assert_allclose(_distance(default, x, other), 0.0, atol=1e-9)


@pytest.mark.parametrize("which,r", [("default", 0.5), ("default", 6.0), ("default", 30.0), ("dietmaier", 0.05)])
def test_on_sphere_is_at_metric_distance_r(which, r, request):
    g = request.getfixturevalue(which)
    u = np.random.default_rng(17).normal(size=(N, 6))
    u[:4] = np.eye(6)[[0, 2, 3, 5]]  # pure translations and pure rotations among them
    x0 = np.repeat(np.asarray(g.nominal)[None], N, 0)
    s = _on_sphere(g, x0, u, np.full((N, 1), r))
    np.testing.assert_allclose(_distance(g, s, x0), r, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(s[:2, :3] - x0[:2, :3], axis=-1), r, rtol=0, atol=1e-9)


# --- the Lipschitz bound ------------------------------------------------------------------------------


def _ratio_b(g, x, y):
    """``‖J(x) - J(y)‖₂ / distance(x, y)`` for up to ``N`` pairs, from the shared compiled
    Jacobian and distance, with NumPy's SVD."""
    dj = np.asarray(_jacobian(g, x)) - np.asarray(_jacobian(g, y))
    return np.linalg.norm(dj, ord=2, axis=(-2, -1)) / np.asarray(_distance(g, x, y))


ASCENT_STARTS = 16


def _sigma_max(m, iters=12):
    """Largest singular value of ``(..., 6, 6)`` by power iteration on ``mᵀm`` (a lower
    estimate; exact SVD is used wherever a value is asserted)."""
    mtm = jnp.sum(m[..., :, :, None] * m[..., :, None, :], axis=-3)

    def step(_, v):
        v = jnp.sum(mtm * v[..., None, :], axis=-1)
        return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))

    v = jax.lax.fori_loop(0, iters, step, jnp.ones(m.shape[:-2] + (6,), m.dtype))
    return jnp.sqrt(jnp.sqrt(jnp.sum(jnp.sum(mtm * v[..., None, :], axis=-1) ** 2, axis=-1)))


def _max_norm(d):
    return jnp.sqrt(jnp.max(jnp.sum(d * d, axis=-1), axis=-1))


@functools.partial(jax.jit, static_argnames=("steps",))
def _ascend(g, x0, r, x, y, steps=80):
    """Gradient ascent of ``log(‖J(x) - J(y)‖₂ / distance(x, y))`` over both poses (12 chart
    coordinates scaled to the ball, central differences). Each step evaluates, in one batch,
    the trial point and its 24 probes; the trial is accepted when it improves the ratio with
    both poses in the ball (then the step grows ×1.5 and the next trial follows the trial's
    own gradient), else the step halves from the last accepted point along its gradient."""
    a_max = jnp.max(jnp.sqrt(jnp.sum(g.platform_points**2, axis=-1)))
    sc = r * jnp.concatenate([jnp.ones(3, x0.dtype), jnp.ones(3, x0.dtype) / a_max])
    eye = jnp.eye(12, dtype=x0.dtype)
    offsets = jnp.concatenate([jnp.zeros((1, 12), x0.dtype), 1e-6 * eye, -1e-6 * eye])  # (25, 12)
    p0 = g.attachment_points(x0)

    def evaluate(z):
        """Log ratio at ``z``, its unit ascent direction, and whether ``z`` is in the ball."""
        zz = z[:, None, :] + offsets[None]
        both = x0 + sc * jnp.stack([zz[..., :6], zz[..., 6:]])  # x and y in one batch
        p, j = g.attachment_points(both), g.jacobian(both)
        px, py = p[0], p[1]
        f = jnp.log(_sigma_max(j[0] - j[1]) / _max_norm(px - py))
        grad = (f[:, 1:13] - f[:, 13:]) / 2e-6
        unit = grad / jnp.maximum(jnp.sqrt(jnp.sum(grad * grad, axis=-1, keepdims=True)), 1e-300)
        inside = (_max_norm(px[:, 0] - p0) <= r) & (_max_norm(py[:, 0] - p0) <= r)
        return f[:, 0], unit, inside

    def body(_, carry):
        z_best, f_best, u_best, z_try, step = carry
        f, u, inside = evaluate(z_try)
        better = inside & jnp.isfinite(f) & (f > f_best)
        z_best = jnp.where(better[:, None], z_try, z_best)
        f_best = jnp.where(better, f, f_best)
        u_best = jnp.where(better[:, None], u, u_best)
        step = jnp.where(better, 1.5 * step, 0.5 * step)
        return z_best, f_best, u_best, z_best + step[:, None] * u_best, step

    # The first pass evaluates the starts themselves (always accepted: they are in the ball).
    z = jnp.concatenate([(x - x0) / sc, (y - x0) / sc], axis=-1)
    full = functools.partial(jnp.full, z.shape[:1], dtype=x0.dtype)
    start = (z, full(-jnp.inf), jnp.zeros_like(z), z, full(0.1 / 1.5))
    z, _, _, _, _ = jax.lax.fori_loop(0, steps, body, start)
    return x0 + sc * z[:, :6], x0 + sc * z[:, 6:]


def _ball_pairs(g, r, blocks, seed):
    """``blocks * N`` pairs of poses in the metric ball about the nominal, the even ones near
    pairs (``y`` within ``1e-3 r`` of ``x``)."""
    rng = np.random.default_rng(seed)
    x0 = np.repeat(np.asarray(g.nominal)[None], N, 0)
    rr = np.full((N, 1), r)
    xs, ys = [], []
    for _ in range(blocks):
        x = x0 + rng.uniform(size=(N, 1)) ** (1 / 6) * (_on_sphere(g, x0, rng.normal(size=(N, 6)), rr) - x0)
        far = x0 + rng.uniform(size=(N, 1)) ** (1 / 6) * (_on_sphere(g, x0, rng.normal(size=(N, 6)), rr) - x0)
        near = _on_sphere(g, x, rng.normal(size=(N, 6)), 1e-3 * rr)
        y = np.where((np.arange(N) % 2 == 0)[:, None], near, far)
        keep = np.asarray(_distance(g, y, x0)) <= r
        xs.append(np.asarray(x)[keep])
        ys.append(np.asarray(y)[keep])
    return np.concatenate(xs), np.concatenate(ys)


@pytest.mark.parametrize("which,r", [("default", 1.0), ("default", 6.0), ("default", 30.0),
                                     ("dietmaier", 0.01), ("dietmaier", 0.1)])
def test_lipschitz_bound_holds_on_sampled_and_ascended_pairs(which, r, request):
    g = request.getfixturevalue(which)
    H = g.jacobian_lipschitz(g.nominal, r)
    x, y = _ball_pairs(g, r, blocks=16, seed=18)
    x0 = np.repeat(np.asarray(g.nominal)[None], N, 0)
    assert len(x) > 8 * N and all(np.all(np.asarray(_distance(g, x[i:i + N], x0[: len(x[i:i + N])])) <= r * (1 + 1e-12))
                                  for i in range(0, len(x), N))
    sampled = np.concatenate([np.asarray(_ratio_b(g, x[i:i + N], y[i:i + N])) for i in range(0, len(x), N)])
    best = np.argsort(-sampled)[:ASCENT_STARTS]
    xa, ya = _ascend(g, g.nominal, r, jnp.asarray(x[best]), jnp.asarray(y[best]))
    ratios = np.asarray(_ratio_b(g, xa, ya))
    assert np.all(np.asarray(_distance(g, xa, x0[:ASCENT_STARTS])) <= r)
    assert np.all(np.asarray(_distance(g, ya, x0[:ASCENT_STARTS])) <= r)
    assert np.all(ratios >= sampled[best] * (1 - 1e-6))  # the ascent only improves (to power-iteration accuracy)
    found = float(ratios.max())
    assert sampled.max() <= H and found <= H, (found, H)
    # The bound is rigorous, not tight: on these designs it is within a factor 5 of the search.
    assert found >= H / 5, (found, H)


@pytest.mark.parametrize("which,r", [("default", 6.0), ("default", 30.0), ("dietmaier", 0.1)])
def test_chart_box_cell_radius_and_metric_constants(which, r, request):
    g = request.getfixturevalue(which)
    x, y = _ball_pairs(g, r, blocks=4, seed=19)  # half of x on or near the sphere (u^(1/6))
    lo, hi = g.chart_box(g.nominal, r)
    assert np.all((lo <= x) & (x <= hi)) and np.all((lo <= y) & (y <= hi))
    clo, chi = g.ball_coordinate_box(g.nominal, r)
    c = np.concatenate([x[:, :3], np.rad2deg(x[:, 3:])], axis=1)
    assert np.all((clo <= c) & (c <= chi))
    # The weighted Jacobian bound on the sampled pairs (the error norm's scaled chart).
    w = np.asarray(g.error_weights)
    h_w = g.jacobian_lipschitz_weighted(g.nominal, r)
    for i in range(0, len(x), N):
        dj = (np.asarray(_jacobian(g, x[i:i + N])) - np.asarray(_jacobian(g, y[i:i + N]))) / w
        d = np.asarray(_distance(g, x[i:i + N], y[i:i + N]))
        assert np.all(np.linalg.norm(dj, ord=2, axis=(-2, -1)) <= h_w * d)
    # Chart-to-metric constants on pairs far apart in the chart, and cell radii on boxes.
    rng = np.random.default_rng(20)
    scale = np.array([1, 1, 1, 1 / g._a_max(), 1 / g._a_max(), 1 / g._a_max()]) * 10 * r
    u, v = (np.asarray(g.nominal) + rng.normal(size=(N, 6)) * scale for _ in range(2))
    d = np.asarray(_distance(g, u, v))
    assert np.all(d <= g.metric_lipschitz() * np.linalg.norm(u - v, axis=-1))
    assert np.all(d <= g.metric_lipschitz_weighted() * np.linalg.norm(w * (u - v), axis=-1) * (1 + 1e-12))
    half = np.abs(rng.normal(size=(N, 6))) * scale
    signs = rng.choice([-1.0, 1.0], size=(N, 6))
    signs[: N // 2] *= rng.uniform(size=(N // 2, 6))  # inside, and corners
    radius = np.asarray(jax.jit(g.cell_metric_radius)(jnp.asarray(u), jnp.asarray(half)))
    assert np.all(np.asarray(_distance(g, u + signs * half, u)) <= radius)


def test_chart_box_beyond_the_rotation_bound(default):
    lo, hi = default.chart_box(default.nominal, 200.0)  # the ball's rotations may exceed 90°
    np.testing.assert_allclose(hi[3:], np.pi)
    np.testing.assert_allclose(lo[3:], -np.pi)
    x0 = np.asarray(default.nominal)
    assert np.all(hi[:3] - x0[:3] >= 200.0)


def test_lipschitz_bound_requirements(default, dietmaier):
    legs = float(np.min(_lengths(default, default.nominal)))
    with pytest.raises(ValueError, match="shortest leg"):
        default.jacobian_lipschitz(default.nominal, legs)
    with pytest.raises(ValueError, match="sin"):
        default.jacobian_lipschitz(default.nominal, 200.0)
    near_pi = np.asarray(default.nominal).copy()
    near_pi[3:] = [3.1, 0.0, 0.0]
    with pytest.raises(ValueError, match="below π"):
        default.jacobian_lipschitz(near_pi, 6.0)
    with pytest.raises(ValueError, match="non-negative"):
        default.jacobian_lipschitz(None, -1.0)
    assert default.jacobian_lipschitz(None, 0.0) <= default.jacobian_lipschitz(None, 1.0)
    assert dietmaier.jacobian_lipschitz(None, 0.0) > 0


@pytest.mark.parametrize("which", ["default", "dietmaier"])
def test_rotation_spread_is_a_lower_bound(which, request):
    a = np.asarray(request.getfixturevalue(which).platform_points)
    rho = gs.rotation_spread(a)
    n = np.random.default_rng(18).normal(size=(100_000, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    i, j = np.triu_indices(6, 1)
    v = a[i] - a[j]
    proj = n @ v.T
    sampled = np.sqrt(np.maximum(np.sum(v * v, -1)[None] - proj**2, 0)).max(1).min()
    assert 0.995 * sampled <= rho <= sampled
    collinear = np.outer(np.arange(6.0), [1.0, 2.0, 2.0])
    assert gs.rotation_spread(collinear) == 0.0


# --- JSON ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["default", "dietmaier"])
def test_json_round_trip(which, request):
    g = request.getfixturevalue(which)
    data = json.loads(json.dumps(g.to_dict()))
    assert set(data) == {"mechanism", "base_points_mm", "platform_points_mm", "nominal_pose"}
    assert data["mechanism"] == "gough_stewart"
    assert set(data["nominal_pose"]) == {"position_mm", "rotation_vector_rad"}
    g2 = GS.from_dict(data)
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_array_equal(a, b)
    del data["mechanism"]  # optional
    assert isinstance(GS.from_dict(data), GS)


def _doc(**changes):
    d = gs.default_gough_stewart().to_dict()
    for k, v in changes.items():
        if k.startswith("nominal_"):
            d["nominal_pose"][k[len("nominal_"):]] = v
        else:
            d[k] = v
    return d


def test_from_dict_is_strict():
    d = _doc()
    d["base_point_mm"] = d.pop("base_points_mm")
    with pytest.raises(ValueError, match="unknown key 'base_point_mm' \\(did you mean 'base_points_mm'\\?\\)"):
        GS.from_dict(d)
    d = _doc()
    d["nominal_pose"]["position"] = d["nominal_pose"].pop("position_mm")
    with pytest.raises(ValueError, match="did you mean 'position_mm'"):
        GS.from_dict(d)
    d = _doc()
    del d["platform_points_mm"]
    with pytest.raises(ValueError, match="lacks 'platform_points_mm'"):
        GS.from_dict(d)
    bad = _doc()
    bad["base_points_mm"][2][1] = "12.5"
    with pytest.raises(ValueError, match="base_points_mm must hold JSON numbers, got '12.5'"):
        GS.from_dict(bad)
    with pytest.raises(ValueError, match="rotation_vector_rad must hold JSON numbers, got True"):
        GS.from_dict(_doc(nominal_rotation_vector_rad=[True, 0, 0]))
    with pytest.raises(ValueError, match="position_mm must hold JSON numbers, got None"):
        GS.from_dict(_doc(nominal_position_mm=[0, None, 300]))
    with pytest.raises(ValueError, match=r"platform_points_mm must have shape \(6, 3\)"):
        GS.from_dict(_doc(platform_points_mm=[[0, 0, 0]] * 5))
    with pytest.raises(ValueError, match="must be finite"):
        GS.from_dict(_doc(nominal_position_mm=[0, float("nan"), 300]))
    with pytest.raises(ValueError, match="mechanism must be 'gough_stewart'"):
        GS.from_dict(_doc(mechanism="stylus"))
    with pytest.raises(ValueError, match="must be a JSON object"):
        GS.from_dict([1, 2])
    flat = _doc()
    flat["nominal_pose"] = [0, 0, 300, 0, 0, 0]
    with pytest.raises(ValueError, match="nominal_pose must be a JSON object"):
        GS.from_dict(flat)
    # Validation runs unless declined.
    coincident = _doc()
    coincident["base_points_mm"][1] = coincident["base_points_mm"][0]
    with pytest.raises(ValueError, match="coincide"):
        GS.from_dict(coincident)
    assert isinstance(GS.from_dict(coincident, validate=False), GS)


# --- validation -----------------------------------------------------------------------------------------


def _with(g, **fields):
    return dataclasses.replace(g, **{k: jnp.asarray(v) for k, v in fields.items()})


def test_validate_names_what_is_wrong(default):
    base, platform, x0 = (np.asarray(a) for a in (default.base_points, default.platform_points, default.nominal))
    assert default.validate() is default
    with pytest.raises(ValueError, match=r"base_points must have shape \(6, 3\), got \(5, 3\)"):
        _with(default, base_points=base[:5]).validate()
    with pytest.raises(ValueError, match=r"nominal must have shape \(6,\)"):
        _with(default, nominal=x0[:5]).validate()
    nan = platform.copy()
    nan[3, 1] = np.nan
    with pytest.raises(ValueError, match="platform_points must be finite"):
        _with(default, platform_points=nan).validate()
    with pytest.raises(ValueError, match="beyond"):
        _with(default, base_points=base * 1e5).validate()
    same = base.copy()
    same[4] = same[2]
    with pytest.raises(ValueError, match="base points of legs 3 and 5 coincide"):
        _with(default, base_points=same).validate()
    same = platform.copy()
    same[5] = same[0]
    with pytest.raises(ValueError, match="platform points of legs 1 and 6 coincide"):
        _with(default, platform_points=same).validate()
    on_base = x0.copy()
    on_base[:3] = base[1] - platform[1]  # platform joint 2 on base joint 2 at ω = 0
    with pytest.raises(ValueError, match="platform joint 2 on its base joint"):
        _with(default, nominal=on_base).validate()
    collinear = np.outer(np.linspace(-1, 1, 6), [150.0, 0.0, 0.0])  # no moment about that line
    with pytest.raises(ValueError, match="nominal Jacobian is singular or badly conditioned"):
        _with(default, platform_points=collinear).validate()
    # Traced geometries are not checked (their values are unknown there).
    bad = _with(default, platform_points=nan)
    out = jax.jit(lambda g: g.validate().platform_points)(bad)
    assert not np.all(np.isfinite(out))
    assert not np.all(np.isfinite(_lengths(bad, bad.nominal)))  # NaN in, NaN out


# --- float32 -----------------------------------------------------------------------------------------------


def test_float32(default):
    g32 = default.astype(jnp.float32)
    assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(g32))
    assert g32.validate() is g32
    x = workspace_poses(default, 1000, seed=19)
    x32 = jnp.asarray(x, jnp.float32)
    q32 = np.stack(_soa(g32, x32.T), -1)
    assert q32.dtype == np.float32
    np.testing.assert_allclose(q32, np.stack(_soa(default, jnp.asarray(x.T)), -1), rtol=2e-6)
    J32 = _jacobian(g32, x32[:N])
    assert J32.dtype == jnp.float32
    np.testing.assert_allclose(J32, _jacobian(default, x[:N]), rtol=0, atol=2e-5 * 300)
    # Float32 poses with the float64 geometry compute in float32 (no promotion error).
    for f in (GS.lengths, GS.jacobian, GS.attachment_points):
        assert jax.eval_shape(lambda x: f(default, x), x32).dtype == jnp.float32
    assert jax.eval_shape(lambda x: default.distance(x, x), x32).dtype == jnp.float32
    # The fixed-Jacobian estimator in float32 reaches float32 round-off from the nominal.
    jinv = np.linalg.inv(default.nominal_jacobians(default.nominal)).astype(np.float32)
    x_n = _estimate(g32, np.repeat(np.asarray(g32.nominal)[None], N, 0), q32[:N], np.repeat(jinv[None], N, 0))
    assert x_n.dtype == np.float32
    np.testing.assert_allclose(x_n, x[:N], rtol=0, atol=1e-3)
    assert g32.jacobian_lipschitz(None, 6.0) == pytest.approx(default.jacobian_lipschitz(None, 6.0), rel=1e-5)


# --- chart and workspace --------------------------------------------------------------------------------------


def test_coordinates_round_trip(default):
    x = workspace_poses(default, 32, seed=20)
    c = np.asarray(default.coordinates(x))
    np.testing.assert_allclose(c[:, 3:], np.rad2deg(x[:, 3:]), rtol=1e-15)
    np.testing.assert_allclose(default.poses_from_coordinates(c), x, rtol=1e-15, atol=1e-15)
    box = default.default_workspace()
    assert np.all((c >= box.lo) & (c <= box.hi))


# --- the Dietmaier instance ------------------------------------------------------------------------------------


def test_dietmaier_data_agree_with_the_ibex_benchmark(dietmaier):
    # Dietmaier.bch states squared leg lengths and squared platform distances to 10 digits.
    bch_legs2 = [1.0, 0.4163798256, 1.180012929, 2.260328827, 1.643352216, 0.5945504870]
    np.testing.assert_allclose(np.square(gs.DIETMAIER_LEG_LENGTHS_MM), bch_legs2, rtol=1e-9)
    a = np.asarray(dietmaier.platform_points)
    bch_pairs2 = {(0, 1): 0.2946372680, (0, 2): 1.195445050, (0, 3): 2.535465199,
                  (1, 2): 0.4512414822, (1, 3): 2.107211052, (2, 3): 2.082590368}
    for (i, j), want in bch_pairs2.items():
        assert np.sum((a[i] - a[j]) ** 2) == pytest.approx(want, rel=2e-9)
    q0 = _lengths(dietmaier, dietmaier.nominal)
    np.testing.assert_allclose(q0, gs.DIETMAIER_LEG_LENGTHS_MM, rtol=0, atol=1e-14)


def test_dietmaier_has_40_distinct_real_assembly_modes(dietmaier):
    modes = np.array(gs.DIETMAIER_ASSEMBLY_MODES)
    assert modes.shape == (40, 6)
    q = np.asarray(gs.DIETMAIER_LEG_LENGTHS_MM)
    assert np.abs(np.asarray(_lengths(dietmaier, modes)) - q).max() < 1e-9
    assert np.all(np.linalg.norm(modes[:, 3:], axis=-1) < np.pi)
    pts = np.asarray(_attach(dietmaier, modes))
    sep = np.sqrt(np.max(np.sum((pts[:, None] - pts[None]) ** 2, axis=-1), axis=-1)) + 10 * np.eye(40)
    assert sep.min() > 0.1  # distinct rigid motions, not two charts of one
    assert np.abs(modes[29] - np.asarray(gs.DIETMAIER_NOMINAL)).max() < 1e-14


def _random_starts(n, seed):
    rng = np.random.default_rng(seed)
    t = rng.uniform(-2.5, 2.5, (n, 3))
    w = rng.normal(size=(n, 3))
    w *= rng.uniform(0, np.pi, (n, 1)) / np.linalg.norm(w, axis=-1, keepdims=True)
    return np.concatenate([t, w], -1)


def _match_modes(g, x, res):
    """Indices into DIETMAIER_ASSEMBLY_MODES of the converged poses ``x`` (-1: no match)."""
    modes = np.array(gs.DIETMAIER_ASSEMBLY_MODES)
    p = np.asarray(x)  # distance by the attachment points, in NumPy: any number of poses
    pts = np.concatenate([np.asarray(_attach(g, p[i:i + N])) for i in range(0, len(p), N)])
    ref = np.asarray(_attach(g, modes))
    d = np.sqrt(np.max(np.sum((pts[:, None] - ref[None]) ** 2, axis=-1), axis=-1))
    idx = np.argmin(d, axis=1)
    ok = (np.asarray(res) < 1e-9) & (d[np.arange(len(idx)), idx] < 1e-7)
    return np.where(ok, idx, -1), np.asarray(res) < 1e-9


def test_newton_from_random_starts_finds_only_known_assembly_modes(dietmaier):
    q = jnp.asarray(gs.DIETMAIER_LEG_LENGTHS_MM)
    x, res = _newton(dietmaier, q, _random_starts(4 * NEWTON_N, 21), iters=60, max_step=0.5)
    idx, converged = _match_modes(dietmaier, x, res)
    assert converged.mean() > 0.8
    assert np.all(idx[converged] >= 0)  # every real solution found is a stored mode
    assert len(set(idx[converged].tolist())) >= 25


def test_newton_near_each_assembly_mode_converges_to_it(dietmaier):
    modes = np.array(gs.DIETMAIER_ASSEMBLY_MODES)
    q = jnp.asarray(gs.DIETMAIER_LEG_LENGTHS_MM)
    k = 6
    x0 = np.repeat(modes, k, 0)
    u = np.random.default_rng(22).normal(size=(40 * k, 6))
    starts = np.concatenate([_on_sphere(dietmaier, x0[i:i + N], u[i:i + N], np.full((len(x0[i:i + N]), 1), 0.002))
                             for i in range(0, len(x0), N)])
    assert np.all(np.abs(np.asarray(_lengths(dietmaier, starts[:N])) - q).max(-1) > 1e-5)
    x, res = _newton(dietmaier, q, starts, iters=30)
    idx, _ = _match_modes(dietmaier, x, res)
    np.testing.assert_array_equal(idx, np.repeat(np.arange(40), k))


@pytest.mark.slow
def test_random_search_finds_all_40_assembly_modes(dietmaier):
    q = jnp.asarray(gs.DIETMAIER_LEG_LENGTHS_MM)
    x, res = _newton(dietmaier, q, _random_starts(80 * NEWTON_N, 23), iters=80, max_step=0.5)
    idx, converged = _match_modes(dietmaier, x, res)
    assert np.all(idx[converged] >= 0)
    assert set(idx[converged].tolist()) == set(range(40))


def test_maps_count_convergence_to_another_assembly_mode(dietmaier):
    """On a box about the Dietmaier nominal some estimates settle on another pose with the
    same leg lengths: the map counts them as OTHER_POSE (never OK), and each is one."""
    import hapjax as hj
    from hapjax.maps import _maps

    c0 = np.asarray(dietmaier.coordinates(dietmaier.nominal))
    half = np.array([0.2] * 3 + [10.0] * 3)
    spec = hj.MapSpec(workspace=hj.Box(tuple(c0 - half), tuple(c0 + half)), samples=2000, d=0.01, iters=100,
                      axes=("x",), bins=2)
    s = _maps.map_sample_metrics(spec, dietmaier, n_poses=500)
    status = np.asarray(s["status"])
    other = status == hj.Status.OTHER_POSE
    assert other.sum() >= 3, np.bincount(status, minlength=6)
    x_true, x_init = np.asarray(s["x_true"]).T, np.asarray(s["x_true"] + s["e0"]).T
    q = dietmaier.lengths(x_true)
    # The library's solver from the same starts, with the same fixed Jacobian, settles there too.
    sol = hj.fk_fixed_jacobian(dietmaier, q, x_init, nominal=dietmaier.nominal, iters=100)
    res = np.max(np.abs(np.asarray(dietmaier.lengths(sol.x)) - np.asarray(q)), axis=-1)
    apart = np.asarray(dietmaier.distance(sol.x, x_true))
    spec = spec.for_mechanism(dietmaier)  # tol and other_pose by dtype
    assert np.all(res[other] <= spec.tol) and np.all(apart[other] > spec.other_pose)
    ok = status == hj.Status.OK
    assert ok.sum() > 100 and np.all(apart[ok] < 1e-6)
    assert not np.any(other & ok)


def test_default_workspace_scales_with_a_small_platform(dietmaier):
    box = dietmaier.default_workspace()
    size = np.max(np.linalg.norm(np.asarray(dietmaier.platform_points), axis=-1))
    np.testing.assert_allclose(0.5 * (box.hi - box.lo), [size / 5] * 3 + [10.0] * 3, rtol=1e-12)
    np.testing.assert_allclose(0.5 * (box.hi + box.lo), np.asarray(dietmaier.coordinates(dietmaier.nominal)), atol=1e-9)
