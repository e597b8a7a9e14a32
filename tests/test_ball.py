"""``hj.sample_ball``, the one sampler of the Theorem's ball (docs/stylus.md#metric,
docs/maps.md#samples): every pose in the ball, a pose depends only on its key and index, the
maps' ``ball_soa`` and ball poses, dtype, jit, argument checks and the distribution."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import _soa
from hapjax.maps._maps import MapSpec, map_sample_metrics

R = 6.0
#: Jitted once for the module (under jit only the static and shape checks run; the eager
#: calls below check the values).
sample = jax.jit(hj.sample_ball, static_argnums=3)


@pytest.fixture(scope="module")
def delta():
    return hj.default_geometry("delta")


def _ks(u) -> float:
    """Kolmogorov–Smirnov distance of the samples ``u`` from the uniform law on [0, 1]."""
    u = np.sort(np.asarray(u, np.float64))
    i = np.arange(1, u.size + 1)
    return float(max(np.max(i / u.size - u), np.max(u - (i - 1) / u.size)))


#: 1 % critical value of the Kolmogorov–Smirnov distance for ``n`` samples.
def _ks_bound(n):
    return 1.63 / np.sqrt(n)


def test_stylus_poses_lie_in_the_ball(geometry):
    x = np.asarray(sample(jax.random.key(0), geometry.nominal, R, 4096))
    assert x.shape == (4096, 6) and x.dtype == np.float64
    assert np.max(np.asarray(hj.theorem_distance(x, geometry.nominal))) <= R * (1 + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(x[:, :3] - x[:, 3:], axis=-1), float(geometry.stylus_length), rtol=1e-12)
    # The geometry as the mechanism: the same ball (its nominal has |p0 - q0| = L).
    y = sample(jax.random.key(0), None, R, 4096, mechanism=geometry)
    np.testing.assert_allclose(np.asarray(y), x, rtol=0, atol=1e-11)


def test_mechanism_poses_lie_in_the_ball(delta):
    x = sample(jax.random.key(1), delta.nominal, R, 2048, mechanism=delta)
    assert x.shape == (2048, 3) and x.dtype == jnp.float64
    assert float(jnp.max(delta.distance(x, delta.nominal))) <= R * (1 + 1e-12)


@pytest.mark.parametrize("which", ["stylus", "stylus as mechanism", "delta"])
def test_a_pose_depends_only_on_key_and_index(geometry, delta, which):
    m = {"stylus": None, "stylus as mechanism": geometry, "delta": delta}[which]
    nom = (geometry if m is None else m).nominal
    key = jax.random.key(7)
    big = np.asarray(hj.sample_ball(key, nom, R, 64, mechanism=m))
    for start in (0, 20, 57):
        small = hj.sample_ball(key, nom, R, 7, start=start, mechanism=m)
        np.testing.assert_array_equal(big[start:start + 7], np.asarray(small))
    assert not np.any(np.asarray(hj.sample_ball(jax.random.key(8), nom, R, 64, mechanism=m)) == big)


def test_every_sampler_draws_a_pose_the_same_whatever_the_batch(geometry, delta):
    """The index-based samplers run the program of ``n``'s size class (a multiple of 256:
    no remainder loop, whose code may round otherwise) and keep the first ``n`` poses, so a
    pose has the same bits in a batch of 13 as in one of 1300 (another program)."""
    from hapjax.design import _placement as pl

    assert [_soa.size_class(n) for n in (0, 1, 1024, 1025, 1536, 1537, 4096, 5000)] == [
        0, 1024, 1024, 1280, 1536, 1792, 4096, 5120]
    gs = hj.default_geometry("gough_stewart")
    key, ws, box = jax.random.key(11), geometry.default_workspace(), delta.default_workspace()
    nominal32 = jnp.asarray(geometry.nominal, jnp.float32)
    draws = [
        lambda n: hj.sample_ball(key, nominal32, R, n),  # float32: batch sizes once rounded apart
        lambda n: hj.sample_ball(key, None, R, n, mechanism=delta),
        lambda n: hj.sample_poses(key, gs, n),
        lambda n: hj.sample_workspace(key, ws, n, 145.0, start=3),
        lambda n: pl.sample_box(key, box, n, delta, start=5),
    ]
    for draw in draws:
        small, large = np.asarray(draw(13)), np.asarray(draw(1300))
        assert small.shape[0] == 13 and small.tobytes() == large[:13].tobytes()
        assert np.asarray(draw(np.int64(13))).tobytes() == small.tobytes()  # a NumPy count is a count
    with pytest.raises(ValueError, match="non-negative integer"):
        hj.sample_workspace(key, ws, -1)


def test_jit_matches_eager_and_empty_batch(geometry):
    key = jax.random.key(3)
    np.testing.assert_array_equal(np.asarray(sample(key, geometry.nominal, R, 32)),
                                  np.asarray(hj.sample_ball(key, geometry.nominal, R, 32)))
    assert hj.sample_ball(key, geometry.nominal, R, 0).shape == (0, 6)


def test_the_maps_ball_soa_on_the_same_words(geometry, delta):
    key = jax.random.key(4)
    index = jnp.arange(10, 30, dtype=jnp.uint32)
    ball_soa = jax.jit(lambda m, w: m.ball_soa(w, m.nominal, R, jnp.float64))
    # Another compiled program: the same poses to round-off (the generic ball's bisection
    # resolves its ray to 4 s_1 / 2^40, about 2e-11 mm, where a comparison may round apart).
    for m, tol in ((geometry, 1e-12), (delta, 1e-9)):
        w = _soa.words(jax.random.key_data(key), index, _soa.POSE_STREAM, m.ball_words)
        want = np.asarray(ball_soa(m, jnp.stack(w))).T
        got = np.asarray(hj.sample_ball(key, m.nominal, R, 20, start=10, mechanism=m))
        np.testing.assert_allclose(got, want, rtol=0, atol=tol)


def test_the_poses_of_a_ball_map(geometry):
    """A ball map of seed s evaluates the poses of ``sample_ball(jax.random.key(s), ...)``."""
    spec = MapSpec(kind="ball", r=R, samples=400, seed=3)
    xt = np.asarray(map_sample_metrics(spec, geometry, start=100, n_poses=50)["x_true"]).T[:: spec.per_pose]
    x = hj.sample_ball(jax.random.key(3), geometry.nominal, R, 50, start=100)
    np.testing.assert_allclose(np.asarray(x), xt, rtol=0, atol=1e-11)


def test_dtype_follows_the_nominal(geometry, delta):
    for m in (None, delta):
        nom = (geometry if m is None else m).nominal
        x32 = hj.sample_ball(jax.random.key(5), nom.astype(jnp.float32), R, 256, mechanism=m)
        assert x32.dtype == jnp.float32
        x64 = hj.sample_ball(jax.random.key(5), nom, R, 256, mechanism=m)
        np.testing.assert_allclose(np.asarray(x32, np.float64), np.asarray(x64), rtol=0, atol=2e-3)
    ints = hj.sample_ball(jax.random.key(5), np.round(np.asarray(geometry.nominal)).astype(int), R, 4)
    assert ints.dtype == jnp.result_type(float)


def test_stylus_distribution(geometry):
    """p uniform in its ball (an eighth within r/2; (|p - p0|/r)^3 uniform) and q uniform by
    area on its cap: the height (1 - t)/(1 - cos β) of q - p along q0 - p is uniform (Archimedes)."""
    n = 20000
    x = np.asarray(sample(jax.random.key(11), geometry.nominal, R, n))
    nom = np.asarray(geometry.nominal)
    L = float(geometry.stylus_length)
    rp = np.linalg.norm(x[:, :3] - nom[:3], axis=-1)
    frac = np.mean(rp <= R / 2)
    assert abs(frac - 1 / 8) <= 4 * np.sqrt(1 / 8 * 7 / 8 / n)
    assert _ks((rp / R) ** 3) <= _ks_bound(n)
    c = nom[3:] - x[:, :3]
    ell = np.linalg.norm(c, axis=-1)
    t = np.sum((x[:, 3:] - x[:, :3]) * c, axis=-1) / (L * ell)
    cos_b = (L * L + ell * ell - R * R) / (2 * L * ell)
    assert _ks((1 - t) / (1 - cos_b)) <= _ks_bound(n)


def test_mechanism_distribution(delta):
    """The delta's metric ball is a Euclidean ball of the chart: uniform in it."""
    n = 20000
    x = np.asarray(sample(jax.random.key(12), delta.nominal, R, n, mechanism=delta))
    rad = np.linalg.norm(x - np.asarray(delta.nominal), axis=-1)
    assert abs(np.mean(rad <= R / 2) - 1 / 8) <= 4 * np.sqrt(1 / 8 * 7 / 8 / n)
    assert _ks(np.minimum(rad / R, 1.0) ** 3) <= _ks_bound(n)


@pytest.mark.parametrize("kwargs, match", [
    (dict(r=0.0), "r must be finite and positive"),
    (dict(r=-1.0), "r must be finite and positive"),
    (dict(r=float("nan")), "r must be finite and positive"),
    (dict(r=float("inf")), "r must be finite and positive"),
    (dict(r=[1.0, 2.0]), "r must be a scalar"),
    (dict(n=-1), "n must be a non-negative integer"),
    (dict(n=2.5), "n must be a non-negative integer"),
    (dict(n=True), "n must be a non-negative integer"),
    (dict(nominal=np.zeros(5)), r"shape \(\.\.\., 6\)"),
    (dict(nominal=np.zeros((2, 6))), r"one pose of shape \(6,\)"),
    (dict(nominal=None), "needs a nominal pose"),
    (dict(start=-1), "start must satisfy"),
    (dict(start=1.5), "start must be a non-negative integer"),
    (dict(start=2**32 - 3), "start must satisfy"),
    (dict(key=0), "key must be a jax.random key"),
    (dict(key="rbg"), "threefry2x32"),
    (dict(key="batch"), "one jax.random key, got a batch"),
    (dict(mechanism="stylus"), "mechanism must be a hapjax mechanism"),
])
def test_bad_arguments_are_refused(geometry, kwargs, match):
    args = dict(key=jax.random.key(0), nominal=geometry.nominal, r=R, n=4)
    args.update(kwargs)
    if isinstance(args["key"], str):
        args["key"] = {"rbg": jax.random.key(0, impl="rbg"), "batch": jax.random.split(jax.random.key(0), 3)}[args["key"]]
    key, nominal, r, n = (args.pop(k) for k in ("key", "nominal", "r", "n"))
    with pytest.raises(ValueError, match=match):
        hj.sample_ball(key, nominal, r, n, **args)


def test_a_nominal_of_the_wrong_width_for_the_mechanism(geometry, delta):
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        hj.sample_ball(jax.random.key(0), geometry.nominal, R, 4, mechanism=delta)


def test_every_sampler_names_a_bad_key_or_workspace(geometry):
    """An integer seed, a batch of keys, a missing workspace or a bad dtype is named by every
    sampler (JAX's own TypeError came from deep inside the first three; int dtypes
    truncated grid poses and a negative stylus length flipped them)."""
    ws = hj.default_workspace()
    key, batch = jax.random.key(0), jax.random.split(jax.random.key(0), 3)
    samplers = {
        "sample_poses": lambda k: hj.sample_poses(k, geometry, 4),
        "sample_workspace": lambda k: hj.sample_workspace(k, ws, 4),
        "random_directions": lambda k: hj.random_directions(k, (4,)),
        "random_trajectories": lambda k: hj.random_trajectories(k, geometry, 2, 3),
    }
    for name, draw in samplers.items():
        with pytest.raises(ValueError, match=r"key must be a jax.random key \(jax.random.key\(seed\)\), got int 7"):
            draw(7)
        with pytest.raises(ValueError, match=r"one jax.random key, got a batch of shape \(3,\)"):
            draw(batch)
        assert np.all(np.isfinite(np.asarray(draw(jax.random.PRNGKey(1)))))  # legacy keys still serve
    for call, match in (
        (lambda: hj.sample_workspace(key, None, 4), "workspace must be a hapjax Workspace"),
        (lambda: hj.sample_poses(key, geometry, 4, workspace=(0.0, 1.0)), "workspace must be a box"),
        (lambda: hj.sample_workspace(key, ws, 4, dtype="foo"), "dtype must be float32 or float64"),
        (lambda: hj.grid_workspace(ws, (1, 1, 1, 1, 2), dtype=int), "dtype must be float32 or float64"),
        (lambda: hj.grid_workspace(ws, (1, 1, 1, 1, 2), stylus_length=-145.0), "stylus_length must be"),
        (lambda: hj.grid_workspace(None, (1, 1, 1, 1, 2)), "workspace must be a hapjax Workspace"),
    ):
        with pytest.raises(ValueError, match=match):
            call()
