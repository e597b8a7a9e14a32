"""The native CPU kernel of the fixed-Jacobian estimator against the pure-JAX kernel: the
same values (bit for bit on the stylus and the Gough-Stewart platform here; the delta's
atan2 is libm's, not XLA's), the same status codes, bit-identity across batches, the JAX
kernel's derivatives, and a clean fallback. Skipped where the kernel is not built, unless
``HAPJAX_REQUIRE_NATIVE=1`` (CI) makes that a failure."""

import contextlib
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import Status
from hapjax.estimator import _native

NAMES = ("stylus", "gough_stewart", "delta")
DTYPES = (jnp.float32, jnp.float64)

if _native._load()[0] is None:
    if os.environ.get("HAPJAX_REQUIRE_NATIVE") == "1":
        raise RuntimeError(f"HAPJAX_REQUIRE_NATIVE=1 but {_native._load()[1]}")
    pytest.skip(f"native kernel unavailable: {_native._load()[1]}", allow_module_level=True)


@contextlib.contextmanager
def kernel(mode):
    old = os.environ.get(hj.KERNEL_ENV)
    os.environ[hj.KERNEL_ENV] = mode
    try:
        yield
    finally:
        os.environ.pop(hj.KERNEL_ENV) if old is None else os.environ.__setitem__(hj.KERNEL_ENV, old)


def _solve(mode, m, q, x_init, **kw):
    with kernel(mode):
        assert hj.kernel_info(m, q.dtype)["path"] == mode
        return hj.fk_fixed_jacobian(m, q, x_init, **kw)


def _problem(name, n, dtype, seed=0):
    """``(mechanism, q, x_init, x_true)``: poses sampled in the default workspace, initial
    estimates off by about 0.5 mm (and 0.005 rad on rotation coordinates)."""
    m = hj.default_geometry(name)
    x = hj.sample_poses(jax.random.key(seed), m, n)
    scale = np.array([1.0 if u == "mm" else 0.01 for u in m.pose_units])
    z = np.random.default_rng(seed).normal(size=(n, m.n)) * 0.5 * scale
    x = jnp.asarray(x, dtype)
    x_init = x + jnp.asarray(z, dtype)
    return m, hj.inverse_kinematics(m.astype(dtype), x), x_init, x


def _mixed(name, n, dtype):
    """:func:`_problem` plus samples of every status: NaN and inf inputs, infeasible
    actuator coordinates, a start far off, a NaN nominal's row left alone."""
    m, q, x_init, x = _problem(name, n, dtype)
    q, x_init = np.array(q), np.array(x_init)
    q[3, 1] = np.nan
    x_init[5, 0] = np.inf
    q[7, 2] *= 5.0  # out of reach (the delta: an angle of 5 θ)
    x_init[11, :3] += 300.0
    return m, jnp.asarray(q), jnp.asarray(x_init), x


def _q_ulps(m, q, dx):
    """``|dx| (n, m)`` in units of the estimator's resolution: the spacing of the measured
    actuator coordinates ``q`` propagated through ``|J0^-1|`` (what one ulp of ``q`` moves
    each coordinate of ``x``); NaN against NaN counts 0."""
    jinv = np.abs(np.linalg.inv(np.asarray(m.jacobian(m.nominal), np.float64)))
    unit = np.spacing(np.abs(np.asarray(q))).astype(np.float64) @ jinv.T
    return np.where(np.isnan(dx), 0.0, np.abs(dx) / unit)


def test_kernel_info_names_the_path_and_build():
    info = hj.kernel_info()
    assert info["path"] == "native" and info["target"] == "hapjax_fk_stylus_f32"
    assert "flags:" in info["build"] and info["threads"] >= 1
    with kernel("jax"):
        assert hj.kernel_info()["path"] == "jax" and "HAPJAX_KERNEL=jax" in hj.kernel_info()["reason"]
    with kernel("fast"):
        with pytest.raises(ValueError, match="HAPJAX_KERNEL must be"):
            hj.kernel_info()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", NAMES)
def test_native_equals_the_jax_kernel(name, dtype):
    """Within one unit of resolution (:func:`_q_ulps`) per coordinate for the stylus and the
    Gough-Stewart platform, which share the JAX kernel's arithmetic (here bit for bit; the
    batch spans several of the JAX kernel's blocks, whose program is the one large batches
    run). The delta's atan2 is libm's (within 4 ulp), not XLA's: its estimates differ by up
    to a few hundred units near the workspace's edge and are no farther from the true pose
    than the JAX kernel's."""
    m, q, x_init, x = _problem(name, 16384, dtype)
    a = _solve("native", m, q, x_init, iters=8)
    b = _solve("jax", m, q, x_init, iters=8)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    assert np.mean(np.asarray(b.status) == Status.OK) > 0.5  # a test set that converges
    diff = _q_ulps(m, q, np.asarray(a.x, np.float64) - np.asarray(b.x, np.float64))
    if name != "delta":
        assert diff.max() <= 1.0
        np.testing.assert_allclose(np.asarray(a.residual), np.asarray(b.residual), rtol=0,
                                   atol=float(np.spacing(np.max(np.abs(np.asarray(q))))))
    else:
        assert np.quantile(diff.max(axis=1), 0.999) <= 64
        truth = np.asarray(x, np.float64)
        err_a = _q_ulps(m, q, np.asarray(a.x, np.float64) - truth).max(axis=1)
        err_b = _q_ulps(m, q, np.asarray(b.x, np.float64) - truth).max(axis=1)
        ok = np.asarray(b.status) == Status.OK
        assert err_a[ok].max() <= err_b[ok].max() + 64


def test_gough_stewart_large_rotations_take_the_closed_forms():
    """Rotations of 0.3-0.7 rad (|ω|² up to 0.49, beyond the series' range of 0.25): the
    native kernel solves those samples again with the closed forms, whose sines are libm's;
    the estimates stay within two units of the JAX kernel's, with the same statuses."""
    m = hj.default_geometry("gough_stewart")
    rng = np.random.default_rng(0)
    d = rng.normal(size=(600, 3))
    x = np.tile(np.asarray(m.nominal, np.float64), (600, 1))
    x[:, 3:] = rng.uniform(0.3, 0.7, size=(600, 1)) * d / np.linalg.norm(d, axis=1, keepdims=True)
    q = hj.inverse_kinematics(m, jnp.asarray(x))
    x_init = jnp.asarray(x + rng.normal(size=x.shape) * np.array([0.5] * 3 + [0.005] * 3))
    a = _solve("native", m, q, x_init, iters=8)
    b = _solve("jax", m, q, x_init, iters=8)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    assert _q_ulps(m, q, np.asarray(a.x) - np.asarray(b.x)).max() <= 2.0


@pytest.mark.parametrize("name", NAMES)
def test_status_codes_equal_the_jax_kernel(name):
    m, q, x_init, _ = _mixed(name, 300, jnp.float64)
    a = _solve("native", m, q, x_init, iters=8)
    b = _solve("jax", m, q, x_init, iters=8)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    assert {Status.NONFINITE_INPUT, Status.OK} <= set(np.asarray(a.status).tolist())
    ok = np.asarray(a.status) == Status.OK
    diff = _q_ulps(m, np.asarray(q)[ok], np.asarray(a.x)[ok] - np.asarray(b.x)[ok])
    assert diff.max() <= (1.0 if name != "delta" else 1024)
    # The bad samples leave every other sample as it is alone.
    alone = _solve("native", m, q[:1], x_init[:1], iters=8)
    np.testing.assert_array_equal(np.asarray(alone.x[0]), np.asarray(a.x[0]))


@pytest.mark.parametrize("name", NAMES)
def test_empty_batch_and_zero_iterations(name):
    m, q, x_init, _ = _problem(name, 40, jnp.float64)
    empty = _solve("native", m, q[:0], x_init[:0], iters=8)
    assert empty.x.shape == (0, m.n) and empty.status.shape == (0,)
    a = _solve("native", m, q, x_init, iters=0)
    b = _solve("jax", m, q, x_init, iters=0)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(x_init))
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    # The JAX kernel's residual of this small batch is its small-batch program's rounding.
    np.testing.assert_allclose(np.asarray(a.residual), np.asarray(b.residual), rtol=1e-13)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", NAMES)
def test_a_sample_gets_the_same_bits_in_every_batch(name, dtype):
    """Batch sizes below, at and across the kernel's blocks (256) and its threads' chunks."""
    m, q, x_init, _ = _problem(name, 5000, dtype, seed=3)
    whole = _solve("native", m, q, x_init, iters=8)
    for lo, hi in ((0, 1), (17, 273), (255, 257), (1000, 5000), (4999, 5000)):
        part = _solve("native", m, q[lo:hi], x_init[lo:hi], iters=8)
        np.testing.assert_array_equal(np.asarray(part.x), np.asarray(whole.x[lo:hi]))
        np.testing.assert_array_equal(np.asarray(part.residual), np.asarray(whole.residual[lo:hi]))


def loss(mode):
    """``sum(x_6^2)`` of the estimator's iterates on the ``mode`` kernel (a scalar to differentiate)."""
    def f(m, q, x_init):
        with kernel(mode):
            return jnp.sum(hj.fk_fixed_jacobian(m, q, x_init, iters=6).x ** 2)
    return f


@pytest.mark.parametrize("name", NAMES)
def test_derivatives_equal_the_jax_kernel(name):
    """``jax.grad`` (reverse) through the native path gives the JAX kernel's derivatives, in
    the measurements, the initial estimates and the geometry."""
    m, q, x_init, _ = _problem(name, 64, jnp.float64, seed=5)

    # Jitted: tracing once is far cheaper than dispatching the
    # blocked kernel op by op.
    ga = jax.jit(jax.grad(loss("native"), argnums=(0, 1, 2)))(m, q, x_init)
    gb = jax.jit(jax.grad(loss("jax"), argnums=(0, 1, 2)))(m, q, x_init)
    for a, b in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_tangents_equal_the_jax_kernel(name):
    """``jax.jvp`` (forward) through the native path gives the JAX kernel's tangents, in the
    geometry, the measurements and the initial estimates at once (the rule that reverse
    mode transposes)."""
    m, q, x_init, _ = _problem(name, 64, jnp.float64, seed=5)
    rng = np.random.default_rng(0)
    primals = (m, q, x_init)
    tangents = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=np.shape(a)), a.dtype), primals)
    ta = jax.jit(lambda p, t: jax.jvp(loss("native"), p, t))(primals, tangents)
    tb = jax.jit(lambda p, t: jax.jvp(loss("jax"), p, t))(primals, tangents)
    assert abs(float(ta[1])) > 0  # the tangent is not trivially zero
    np.testing.assert_allclose(float(ta[1]), float(tb[1]), rtol=1e-12)
    assert abs(float(ta[0]) - float(tb[0])) <= 1e-9 * abs(float(tb[0]))


def test_jit_and_vmap_through_the_native_path():
    m, q, x_init, _ = _problem("stylus", 96, jnp.float64)
    with kernel("native"):
        direct = hj.fk_fixed_jacobian(m, q, x_init, iters=8)
        jitted = jax.jit(lambda q, x: hj.fk_fixed_jacobian(m, q, x, iters=8))(q, x_init)
        mapped = jax.vmap(lambda q, x: hj.fk_fixed_jacobian(m, q, x, iters=8).x)(q.reshape(3, 32, 6),
                                                                                 x_init.reshape(3, 32, 6))
    np.testing.assert_array_equal(np.asarray(jitted.x), np.asarray(direct.x))
    np.testing.assert_array_equal(np.asarray(mapped).reshape(96, 6), np.asarray(direct.x))


def test_fallbacks(monkeypatch):
    """A subclass that changes the inverse kinematics, history, per-sample nominals and a
    missing library all run the JAX kernel, and say so."""
    m, q, x_init, _ = _problem("stylus", 50, jnp.float64)

    @jax.tree_util.register_dataclass
    @dataclasses.dataclass(frozen=True)
    class Shifted(type(m)):
        def lengths_soa(self, x):
            return [r + 0.0 for r in super().lengths_soa(x)]

    shifted = Shifted(**{f.name: getattr(m, f.name) for f in dataclasses.fields(m)})
    assert shifted.native_kernel() is None and hj.kernel_info(shifted)["path"] == "jax"
    assert "has no native kernel" in hj.kernel_info(shifted)["reason"]
    with kernel("native"):
        with pytest.raises(ValueError, match="HAPJAX_KERNEL=native but"):
            hj.fk_fixed_jacobian(shifted, q, x_init)
        hist = hj.fk_fixed_jacobian(m, q, x_init, iters=4, return_history=True)
        fast = hj.fk_fixed_jacobian(m, q, x_init, iters=4)
    np.testing.assert_allclose(np.asarray(hist.x), np.asarray(fast.x), rtol=0, atol=1e-12)
    monkeypatch.setattr(_native, "_library_path", lambda: None)
    _native._load.cache_clear()
    try:
        info = hj.kernel_info()
        assert info["path"] == "jax" and "not built" in info["reason"]
        again = hj.fk_fixed_jacobian(m, q, x_init, iters=4)
        np.testing.assert_allclose(np.asarray(again.x), np.asarray(fast.x), rtol=0, atol=1e-12)
    finally:
        monkeypatch.undo()
        _native._load.cache_clear()
    assert hj.kernel_info()["path"] == "native"


# --- the native feasibility tests (stylus, delta) --------------------------------------------


def _infeasible_mix(name, n):
    """Float64 actuator coordinates of which about half reach no pose: the delta's angles
    scaled by up to 8 and a quarter drawn anywhere in (-pi, pi); the stylus's lengths moved by
    up to +-60 mm, with a zero or negative length in one row of ten."""
    rng = np.random.default_rng(3)
    _, q, _, _ = _problem(name, n, jnp.float64)
    q = np.array(q)
    if name == "delta":
        q *= rng.uniform(0.0, 8.0, size=(n, 1))
        q[: n // 4] = rng.uniform(-np.pi, np.pi, size=(n // 4, 3))
    else:
        q += rng.uniform(-60.0, 60.0, size=q.shape)
        rows = np.arange(0, n, 10)
        q[rows, rng.integers(0, 6, size=rows.size)] *= rng.choice([0.0, -1.0], size=rows.size)
    return q


@pytest.mark.parametrize("name", ("stylus", "delta"))
@pytest.mark.parametrize("dtype", DTYPES)
def test_native_feasibility_equals_the_mechanisms_test(name, dtype):
    """The native feasibility test answers as the mechanism's own ``feasible`` (the delta's
    three-sphere closed form, the stylus's two trilaterations with positive lengths) on
    coordinates inside and far outside the reachable set, and True for samples not asked
    about; the stylus's row form (the estimator's JAX path) answers the same."""
    n = 4000
    md = hj.default_geometry(name).astype(dtype)
    q = jnp.asarray(_infeasible_mix(name, n), dtype)
    ref = md.nominal.astype(dtype)
    want = np.asarray(md.feasible(q, jnp.broadcast_to(ref, q.shape)))
    assert 0.2 < want.mean() < 0.8
    name_ = _native.feasible_target(_native.target(md, dtype), md)
    assert name_ == f"hapjax_feasible_{name}_{_native._DTYPES[np.dtype(dtype)]}"
    asked = np.arange(n) % 3 != 0
    got = np.asarray(_native.feasible(name_, md, q, ref, jnp.asarray(asked)))
    np.testing.assert_array_equal(got[asked], want[asked])
    assert got[~asked].all()
    if name == "stylus":
        assert not want[::10].any()  # the non-positive lengths are refused
        np.testing.assert_array_equal(np.asarray(jax.jit(md.feasible_rows)(q, ref)), want)


def _stylus_variant(base_points):
    g = hj.default_geometry()
    return hj.Geometry(jnp.asarray(base_points), g.stylus_length, g.nominal)


@pytest.mark.parametrize("dtype", DTYPES)
def test_stylus_native_feasibility_picks_the_referenced_roots(dtype):
    """On pivots off one plane the root each trilateration keeps changes the answer: the
    native test follows the reference to either root of q, as Geometry.feasible does."""
    bp = np.array(hj.default_geometry().base_points)
    bp[:, 2] += [0.0, 30.0, -20.0, 50.0, 10.0]
    md = _stylus_variant(bp).astype(dtype)
    assert md.native_feasibility() == "stylus"
    n = 4000
    x = hj.sample_poses(jax.random.key(5), md.astype(jnp.float64), n)
    q = np.asarray(md.astype(jnp.float64).lengths(x))
    q = jnp.asarray(q + np.random.default_rng(6).uniform(-60.0, 60.0, size=q.shape), dtype)
    name = _native.feasible_target(_native.target(md, dtype), md)
    asked = jnp.ones((n,), bool)
    answers = []
    for flip in (1.0, -1.0):  # the reference above the pivots, then mirrored below them
        ref = (md.nominal * jnp.asarray([1, 1, flip, 1, 1, flip], dtype)).astype(dtype)
        want = np.asarray(md.feasible(q, jnp.broadcast_to(ref, q.shape)))
        np.testing.assert_array_equal(np.asarray(_native.feasible(name, md, q, ref, asked)), want)
        answers.append(want)
    assert 0.2 < answers[0].mean() < 0.8
    assert (answers[0] != answers[1]).sum() > 20  # the roots matter on this geometry


@pytest.mark.parametrize("dtype", DTYPES)
def test_stylus_native_feasibility_keeps_degenerate_trilaterations(dtype):
    """Collinear pivots c_4, c_5, c_6 make the first trilateration degenerate: every sample
    counts as feasible then, zero and negative lengths included, natively as in JAX."""
    bp = np.array(hj.default_geometry().base_points)
    bp[4] = (bp[2] + bp[3]) / 2
    md = _stylus_variant(bp).astype(dtype)
    q = jnp.asarray(_infeasible_mix("stylus", 1000), dtype)
    ref = md.nominal.astype(dtype)
    want = np.asarray(md.feasible(q, jnp.broadcast_to(ref, q.shape)))
    assert want.all()
    name = _native.feasible_target(_native.target(md, dtype), md)
    np.testing.assert_array_equal(np.asarray(_native.feasible(name, md, q, ref, jnp.ones((1000,), bool))), want)


def _as(cls, m):
    """``m``'s fields in an instance of ``cls``."""
    return cls(**{f.name: getattr(m, f.name) for f in dataclasses.fields(m)})


def _strict_closed_form(m):
    """An instance of a subclass of ``type(m)`` whose closed form reaches nothing."""

    @jax.tree_util.register_dataclass
    @dataclasses.dataclass(frozen=True)
    class Strict(type(m)):
        def closed_form(self, q, reference=None):
            x, ok, deg = super().closed_form(q, reference)
            return x, jnp.zeros_like(ok), jnp.zeros_like(deg)  # nothing is reachable

    return _as(Strict, m)


@pytest.mark.parametrize("name", ("stylus", "delta"))
def test_native_feasibility_falls_back_for_a_subclass(name):
    """A subclass with its own closed form keeps the estimator's native kernel but takes its
    feasibility test in JAX (in rows too: more than a few samples), and its statuses follow
    its own test."""
    m, q, x_init, _ = _mixed(name, 256, jnp.float64)
    strict = _strict_closed_form(m)
    assert m.native_feasibility() == name
    assert _native.target(strict, np.float64) is not None and strict.native_feasibility() is None
    assert _native.feasible_target(_native.target(strict, np.float64), strict) is None
    # A subclass without the closed form (feasible: finite coordinates) loses it too.
    no_form = type("NoClosedForm", (type(m),), {"has_closed_form": False})
    no_form = jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(no_form))
    assert _as(no_form, m).native_feasibility() is None
    a = _solve("native", strict, q, x_init, iters=8)
    b = _solve("jax", strict, q, x_init, iters=8)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    status = np.asarray(a.status)
    assert Status.INFEASIBLE in status.tolist()
    assert set(status.tolist()) <= {Status.OK, Status.INFEASIBLE, Status.NONFINITE_INPUT}


# --- the top right singular vector (the design loops' sigma(E)) -----------------------------


def _matrices(k, n, dtype, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, k, k))
    a[:5] = 0.0
    a[1] = np.eye(k)  # every singular value repeated
    a[2, :, 0] = 1.0  # rank one
    a[3, 0, 0] = np.nan
    a[4] = np.diag(np.arange(k, 0, -1.0))
    return jnp.asarray(a, dtype)


@pytest.mark.parametrize("k", (3, 6, 8))
@pytest.mark.parametrize("dtype", DTYPES)
def test_top_vector_gives_the_largest_singular_value(k, dtype):
    """Unit vectors with |a v| = sigma_max(a) to round-off (against NumPy's SVD), NaN where a
    holds a NaN, whatever the batch shape (jit, vmap, leading dimensions)."""
    a = _matrices(k, 700, dtype)
    name = _native.top_vector_target(dtype, k)
    assert name is not None
    v = np.asarray(jax.jit(lambda a: _native.top_vector(name, a))(a), np.float64)
    a64 = np.asarray(a, np.float64)
    ok = np.all(np.isfinite(a64), axis=(1, 2))
    assert np.all(np.isnan(v[~ok])) and ok.sum() == 699
    sigma = np.linalg.svd(a64[ok], compute_uv=False)[:, 0]
    got = np.linalg.norm(np.einsum("nij,nj->ni", a64[ok], v[ok]), axis=-1)
    eps = float(jnp.finfo(dtype).eps)
    np.testing.assert_allclose(np.linalg.norm(v[ok], axis=-1), 1.0, atol=16 * eps)
    assert np.all(np.abs(got - sigma) <= 16 * eps * np.maximum(sigma, 1.0))
    batched = jax.vmap(lambda a: _native.top_vector(name, a))(a[:699].reshape(3, 233, k, k))
    np.testing.assert_array_equal(np.asarray(batched).reshape(699, k), np.asarray(v[:699], np.dtype(dtype)))


@pytest.mark.parametrize("name", ("stylus", "gough_stewart"))
def test_error_matrix_equals_xla_batched_dot_bit_for_bit(name):
    """``I - table[idx] @ J(x)`` from the native kernel equals XLA's batched dot to the bit
    (the held-out figures keep their digits), for one nominal and a table of them, under jit
    and vmap; shapes where XLA sums otherwise get no target."""
    m = hj.default_geometry(name)
    rng = np.random.default_rng(2)
    jx = m.jacobian(hj.sample_poses(jax.random.key(2), m, 3001))
    base = np.linalg.inv(np.asarray(m.jacobian(m.nominal)))
    target = _native.error_matrix_target(jnp.float64, 6)
    assert target is not None
    for t in (1, 5):
        table = jnp.asarray(base[None] * (1 + 0.01 * rng.normal(size=(t, 6, 6))))
        idx = jnp.asarray(rng.integers(0, t, jx.shape[0]), jnp.int32)
        want = np.asarray(jax.jit(lambda a, i, b: jnp.eye(6) - a[i] @ b)(table, idx, jx))
        got = np.asarray(jax.jit(lambda a, i, b: _native.error_matrix(target, a, i, b))(table, idx, jx))
        np.testing.assert_array_equal(got, want)
        mapped = jax.vmap(lambda i, b: _native.error_matrix(target, table, i, b))(idx[:3000].reshape(3, 1000),
                                                                                 jx[:3000].reshape(3, 1000, 6, 6))
        np.testing.assert_array_equal(np.asarray(mapped).reshape(3000, 6, 6), want[:3000])
    assert _native.error_matrix_target(jnp.float32, 6) is None and _native.error_matrix_target(jnp.float64, 3) is None


def test_sigma_e_and_its_gradient_match_the_eigh_path():
    """The design loops' sigma(E) (top_singular_value) on the native vector equals the eigh
    path's, and so does its gradient (the vector is held constant in both)."""
    from hapjax.design import _objectives as obj

    m = hj.default_geometry()
    x = hj.sample_poses(jax.random.key(2), m, 512)
    e = obj.error_matrix_assigned(m, jnp.asarray(m.nominal)[None], x)

    def value_and_grad(mode):
        with kernel(mode):  # read while tracing: a fresh function per mode
            assert (_native.top_vector_target(e.dtype, 6) is None) == (mode == "jax")
            return jax.value_and_grad(lambda e: jnp.sum(obj.top_singular_value(e) ** 2))(e)

    (va, ga), (vb, gb) = value_and_grad("native"), value_and_grad("jax")
    np.testing.assert_allclose(float(va), float(vb), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(ga), np.asarray(gb), rtol=1e-9, atol=1e-12)


# --- the measured contraction's native loop ------------------------------------------------

def _contraction_problem(name, n, seed=0):
    """SoA true poses and initial estimates: the default workspace (for the Gough-Stewart a
    quarter of the samples rotated 0.55-0.7 rad, where the native loop re-runs the closed
    forms), initial errors of 1 mm in the error norm; with 4 iterations every counted ratio
    stays far above the round-off floor, so both loops' figures must agree to round-off."""
    m = hj.default_geometry(name)
    x = np.array(hj.sample_poses(jax.random.key(seed), m, n), np.float64)
    rng = np.random.default_rng(seed)
    if name == "gough_stewart":
        d = rng.normal(size=(n // 4, 3))
        x[: n // 4, 3:] = rng.uniform(0.55, 0.7, size=(n // 4, 1)) * d / np.linalg.norm(d, axis=1, keepdims=True)
    w = np.ones(m.n) if m.error_weights is None else np.asarray(m.error_weights)
    z = rng.normal(size=x.shape)
    e = z / np.linalg.norm(z * w, axis=1, keepdims=True)
    return m, jnp.asarray(x.T), jnp.asarray((x + e).T)


def _contractions(m, xt, xi, jinv, iters=4):
    from hapjax.estimator import _contraction as C

    dt = xt.dtype
    one, tol = jnp.ones((), dt), jnp.asarray(1e-3, dt)
    name = _native.contract_target(m, dt)
    table = jinv[None] if jinv.ndim == 2 else jnp.moveaxis(jinv, -1, 0)
    idx = jnp.zeros(xt.shape[1], jnp.int32) if jinv.ndim == 2 else jnp.arange(xt.shape[1], dtype=jnp.int32)
    jx = jax.jit(lambda a, b: C.contract(m.lengths_soa, a, b, jinv, one, iters, tol, m.error_weights))(xt, xi)
    nat = jax.jit(lambda a, b: C.contract_native(name, m, a, b, table, idx, one, iters, tol, m.error_weights))(xt, xi)
    return jx, nat


@pytest.mark.parametrize("name", NAMES)
def test_native_contraction_equals_the_jax_loop(name):
    """Same counts, first hits and divergence flags; ρ̂, geometric mean, |e_N| and residual
    equal to round-off (the delta's atan2 and the loops' multiply-add contractions round
    differently in the last bits)."""
    m, xt, xi = _contraction_problem(name, 1000)
    jinv = jnp.linalg.inv(m.jacobian(m.nominal))
    (a, ra), (b, rb) = _contractions(m, xt, xi, jinv)
    for f in ("counted", "iters_to_tol", "diverged"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=f)
    np.testing.assert_array_equal(np.asarray(a.e0), np.asarray(b.e0))  # no iterate yet: the same norm
    assert int(np.sum(np.asarray(a.counted))) == 4 * 1000
    # Round-off: iterates are good to a few units of eps·max|x|, so a ratio's relative error
    # is bounded by that over the smallest error |e_N| (10x the maps' round-off floor over it).
    from hapjax.estimator import _contraction as C

    rel = 10 * np.asarray(C.roundoff_floor(xt)) / np.asarray(a.e_final)
    assert np.median(rel) < 1e-4  # not vacuous: below the figures' printed digits for most samples
    for f in ("rho_max", "rho_geo", "e_final"):
        u, v = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        diff = np.abs(v - u) / np.abs(u)
        assert np.all(diff <= rel), (f, diff.max())
        assert np.median(diff) < 1e-9, f  # typically a few units in the last place
    np.testing.assert_allclose(np.asarray(rb), np.asarray(ra), rtol=0, atol=float(np.max(np.asarray(C.roundoff_floor(xt)))))


@pytest.mark.parametrize("dtype", DTYPES)
def test_roundoff_floor_is_the_nan_skipping_maximum(dtype):
    """``1e3 eps max_i |x_i|`` per sample, bit for bit against NumPy, with NaN coordinates
    skipped and ``-inf`` where all are NaN (infinities and -0.0 among them), under jit and
    for one pose."""
    from hapjax.estimator import _contraction as C

    rng = np.random.default_rng(5)
    x = rng.normal(size=(6, 4001)) * 300
    x[rng.random(x.shape) < 0.2] = np.nan
    x[rng.random(x.shape) < 0.05] = -np.inf
    x[rng.random(x.shape) < 0.05] = -0.0
    x[:, :7] = np.nan
    x = x.astype(dtype)
    a = np.abs(x)
    biggest = np.where(np.isnan(a).all(axis=0), -np.inf, np.nanmax(np.where(np.isnan(a), -np.inf, a), axis=0))
    want = (C.FLOOR_FACTOR * float(np.finfo(dtype).eps) * biggest.astype(dtype)).astype(dtype)
    got = np.asarray(jax.jit(C.roundoff_floor)(jnp.asarray(x)))
    np.testing.assert_array_equal(got.view(np.uint8), want.view(np.uint8))
    assert np.isneginf(got[:7]).all() and np.isinf(got).sum() > 7 and np.isfinite(got).sum() > 2500
    one = np.asarray(C.roundoff_floor(jnp.asarray(x[:, 9])))
    assert one.shape == () and one == got[9]


def test_native_contraction_bits_do_not_depend_on_the_batch_or_the_table():
    """A sample's metrics are the same bits alone in a short batch (padded), in a long one,
    and with its inverse Jacobian given per sample instead of shared; non-finite samples
    leave the others unchanged."""
    m, xt, xi = _contraction_problem("stylus", 700)
    jinv = jnp.linalg.inv(m.jacobian(m.nominal))
    _, (full, rf) = _contractions(m, xt, xi, jinv)
    _, (part, rp) = _contractions(m, xt[:, :300], xi[:, :300], jinv)
    _, (per, rper) = _contractions(m, xt, xi, jnp.broadcast_to(jinv[:, :, None], (6, 6, 700)))
    bad = xi.at[:, 5].set(jnp.nan).at[2, 9].set(jnp.inf)
    _, (poisoned, _) = _contractions(m, xt, bad, jinv)
    keep = np.setdiff1d(np.arange(700), [5, 9])
    for f in ("rho_max", "rho_geo", "counted", "e_final", "iters_to_tol"):
        u = np.asarray(getattr(full, f))
        np.testing.assert_array_equal(u[:300], np.asarray(getattr(part, f)), err_msg=f)
        np.testing.assert_array_equal(u, np.asarray(getattr(per, f)), err_msg=f)
        np.testing.assert_array_equal(u[keep], np.asarray(getattr(poisoned, f))[keep], err_msg=f)
    np.testing.assert_array_equal(np.asarray(rf)[:300], np.asarray(rp))
    np.testing.assert_array_equal(np.asarray(rf), np.asarray(rper))
    assert bool(np.asarray(poisoned.diverged)[5]) and bool(np.asarray(poisoned.diverged)[9])
    assert int(np.asarray(poisoned.counted)[5]) == 0


def _contraction_loss(mode, e0):
    """A scalar of the measured contraction (``ρ̂``, its geometric mean and ``|e_N|``) on
    the ``mode`` loop, as a function of the geometry, the nominal and the true poses."""
    def f(m, nominal, x):
        with kernel(mode):
            c = hj.measure_contraction(m, x, e0, nominal=nominal, iters=4)
        return jnp.sum(c.rho_max) + jnp.sum(c.rho_geo) + jnp.sum(c.e_final)
    return f


def test_contraction_derivatives_through_the_native_loop():
    """``jax.grad`` of the measured contraction on the native loop equals the JAX loop's in
    the geometry, the nominal and the poses, and matches a central difference in the
    nominal (the derivative the design loops take)."""
    m, xt, xi = _contraction_problem("stylus", 48, seed=2)
    x, e0 = xt.T, (xi - xt).T
    nominal = m.nominal + 2.0
    with kernel("native"):
        assert _native.contract_target(m, jnp.float64) is not None
    ga = jax.jit(jax.grad(_contraction_loss("native", e0), argnums=(0, 1, 2)))(m, nominal, x)
    gb = jax.jit(jax.grad(_contraction_loss("jax", e0), argnums=(0, 1, 2)))(m, nominal, x)
    leaves = list(zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)))
    assert any(np.any(np.asarray(b) != 0) for _, b in leaves)
    for a, b in leaves:
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    f = jax.jit(_contraction_loss("native", e0))
    h = 1e-4
    for j in range(m.n):
        step = jnp.zeros(m.n).at[j].set(h)
        fd = (float(f(m, nominal + step, x)) - float(f(m, nominal - step, x))) / (2 * h)
        assert abs(float(ga[1][j]) - fd) <= 1e-5 * (1 + abs(fd)), (j, float(ga[1][j]), fd)


def test_held_out_figures_are_those_of_the_jax_loop(monkeypatch):
    """evaluate_nominals on the native loop gives the JAX loop's figures (to round-off)."""
    from hapjax.design import _design

    g = hj.default_geometry()
    x = hj.sample_workspace(jax.random.key(3), hj.default_workspace(), 512, 145.0)
    noms = jnp.stack([g.nominal, g.nominal + jnp.array([8.0, 0, 0, 8.0, 0, 0])])
    assert _native.contract_target(g, jnp.float64) is not None
    a = _design.evaluate_nominals(g, noms, x, jax.random.key(1), chunk=512)
    monkeypatch.setattr(_native, "contract_target", lambda *args: None)
    b = _design.evaluate_nominals(g, noms, x, jax.random.key(1), chunk=512)
    for k in ("worst", "p99", "median"):
        assert a["rho"][k] == pytest.approx(b["rho"][k], rel=1e-9)
        assert a["sigma_e"][k] == b["sigma_e"][k]
    assert a["fraction_rho_le_target"] == b["fraction_rho_le_target"]
