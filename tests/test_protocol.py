"""Every mechanism through the one protocol: the solvers, measured contraction, maps and
JSON dispatch behave the same way for the stylus, the Gough-Stewart platform and the delta."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAMES = ("stylus", "gough_stewart", "delta")


@pytest.fixture(scope="module", params=NAMES)
def mech(request):
    return hj.default_geometry(request.param)


def _w(m):
    """The mechanism's error-norm weights (ones when it has none)."""
    return jnp.ones(m.n) if m.error_weights is None else jnp.asarray(m.error_weights)


def _poses(m, n, seed=0):
    return hj.sample_poses(jax.random.key(seed), m, n)


def test_names_and_shapes(mech):
    n = mech.n
    assert len(mech.pose_names) == len(mech.pose_units) == n
    assert len(mech.actuator_names) == len(mech.actuator_units) == n
    assert len(mech.workspace_axes) == len(mech.workspace_units)
    # Every documented class attribute is there (the Lemma constants: the stylus only).
    assert mech.has_lemma_constants is (mech.name == "stylus") is hj.bounds.has_lemma_constants(mech)
    x = _poses(mech, 5)
    assert x.shape == (5, n)
    assert hj.inverse_kinematics(mech, x).shape == (5, n)
    assert hj.actuator_jacobian(mech, x).shape == (5, n, n)
    np.testing.assert_allclose(mech.coordinates(mech.poses_from_coordinates(mech.coordinates(x))), mech.coordinates(x),
                               atol=1e-9)
    c = np.asarray(mech.coordinates(x))
    ws = mech.default_workspace()
    assert np.all(c >= np.asarray(ws.lower) - 1e-9) and np.all(c <= np.asarray(ws.upper) + 1e-9)
    c0 = np.asarray(mech.coordinates(mech.nominal))
    np.testing.assert_allclose(0.5 * (np.asarray(ws.lower) + np.asarray(ws.upper)), c0, atol=1e-9)


def test_jacobian_matches_autodiff_and_soa_rows(mech):
    x = _poses(mech, 20, seed=1)
    J = hj.actuator_jacobian(mech, x)
    auto = jax.vmap(jax.jacfwd(mech.lengths))(x)
    np.testing.assert_allclose(J, auto, rtol=1e-9, atol=1e-12)
    rows = jnp.stack(mech.lengths_soa(x.T))
    np.testing.assert_allclose(rows.T, mech.lengths(x), rtol=1e-13, atol=1e-12)
    Jsoa = np.array([[np.broadcast_to(np.asarray(e), (20,)) for e in row] for row in mech.jacobian_soa(x.T)])
    np.testing.assert_allclose(np.moveaxis(Jsoa, -1, 0), J, rtol=1e-9, atol=1e-12)


def test_fixed_jacobian_step_formula_and_status(mech):
    """One iteration is ``x + α J0^-1 (q_m - q(x))``; the shapes and codes are the stylus's."""
    x = _poses(mech, 64, seed=2)
    q = hj.inverse_kinematics(mech, x)
    x_init = x + 0.2 * jax.random.normal(jax.random.key(3), x.shape) / _w(mech)
    one = hj.fk_fixed_jacobian(mech, q, x_init, alpha=0.7, iters=1)
    J0inv = jnp.linalg.inv(mech.jacobian(mech.nominal))
    want = x_init + 0.7 * (q - mech.lengths(x_init)) @ J0inv.T
    np.testing.assert_allclose(one.x, want, rtol=1e-12, atol=1e-10)
    sol = hj.fk_fixed_jacobian(mech, q, x_init, iters=30)
    assert sol.status.dtype == jnp.int8 and sol.status.shape == (64,)
    assert np.all(np.asarray(sol.status) == int(hj.Status.OK))
    np.testing.assert_allclose(sol.x, x, atol=1e-6)
    hist = hj.fk_fixed_jacobian(mech, q, x_init, iters=3, return_history=True)
    assert hist.history.shape == (64, 4, mech.n)
    np.testing.assert_allclose(hist.history[:, 1], hj.fk_fixed_jacobian(mech, q, x_init, iters=1).x, rtol=1e-12, atol=1e-10)


def test_bad_samples_do_not_poison_the_batch(mech):
    x = _poses(mech, 8, seed=4)
    q = np.array(hj.inverse_kinematics(mech, x))
    q[3] = np.nan
    for solve in (lambda: hj.fk_fixed_jacobian(mech, q, x, iters=4), lambda: hj.fk_newton(mech, q, x, iters=4)):
        s = np.asarray(solve().status)
        assert s[3] == int(hj.Status.NONFINITE_INPUT)
        assert np.all(s[np.arange(8) != 3] == int(hj.Status.OK))


def test_newton_round_trip_and_closed_form(mech):
    x = _poses(mech, 200, seed=5)
    q = hj.inverse_kinematics(mech, x)
    start = x + 0.5 * jax.random.normal(jax.random.key(6), x.shape) / _w(mech)
    sol = hj.fk_newton(mech, q, start, iters=20)
    np.testing.assert_allclose(sol.x, x, atol=1e-9)
    if mech.has_closed_form:
        np.testing.assert_allclose(hj.fk_closed_form(mech, q).x, x, atol=1e-9)
    else:
        with pytest.raises(ValueError, match="no closed-form"):
            hj.fk_closed_form(mech, q)


def test_jit_and_vmap_match_loops(mech):
    x = _poses(mech, 6, seed=7)
    loop = np.stack([np.asarray(mech.lengths(xi)) for xi in x])
    np.testing.assert_allclose(jax.jit(jax.vmap(mech.lengths))(x), loop, rtol=1e-14, atol=1e-12)
    q = hj.inverse_kinematics(mech, x)
    batch = hj.fk_fixed_jacobian(mech, q, x + 1e-3, iters=5).x
    one = np.stack([np.asarray(hj.fk_fixed_jacobian(mech, q[i], x[i] + 1e-3, iters=5).x) for i in range(6)])
    np.testing.assert_allclose(batch, one, rtol=0, atol=1e-12)


def test_json_dispatch_round_trip(mech, tmp_path):
    path = tmp_path / "m.json"
    hj.save_geometry(mech, path)
    assert json.loads(path.read_text())["mechanism"] == mech.name
    back = hj.load_geometry(path)
    assert type(back) is type(mech)
    for a, b in zip(jax.tree_util.tree_leaves(mech), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(a, b)


def test_measured_contraction_runs_and_is_below_one_near_nominal(mech):
    x = jnp.broadcast_to(mech.nominal, (16, mech.n))
    e = jax.random.normal(jax.random.key(8), x.shape)
    w = _w(mech)
    e = e / w
    e = 0.5 * e / jnp.linalg.norm(e * w, axis=-1, keepdims=True)  # |w ⊙ e| = 0.5
    c = hj.measure_contraction(mech, x, e, iters=4)
    np.testing.assert_allclose(c.e0, 0.5, rtol=1e-12)
    assert np.all(np.asarray(c.rho_max) < 0.5)
    # The arguments fk_fixed_jacobian checks are checked here too (a bad iters ended in an
    # XLA runtime error from the native loop; a NaN alpha in all-NaN estimates).
    for kw, match in ((dict(iters=-1), "iters"), (dict(iters=2.0), "iters"), (dict(iters=1 << 30), "at most"),
                      (dict(alpha=float("nan")), "alpha"), (dict(alpha=0.0), "alpha"), (dict(tol=-1.0), "tol"),
                      # A shared NaN or singular nominal read as perfect contraction (ρ̂ = 0
                      # everywhere); bad shapes ended in JAX's own errors.
                      (dict(nominal=jnp.full(mech.n, jnp.nan)), "nominal must be finite"),
                      (dict(nominal=jnp.zeros(mech.n)), "singular|not finite"),
                      (dict(nominal=jnp.zeros(mech.n + 1)), "nominal must have shape"),
                      (dict(nominal=jnp.broadcast_to(mech.nominal, (3, mech.n))), "do not broadcast")):
        with pytest.raises(ValueError, match=match):
            hj.measure_contraction(mech, x, e, **kw)
    with pytest.raises(ValueError, match="do not broadcast"):
        hj.measure_contraction(mech, x, e[:3])
    # A per-sample NaN nominal spoils its own sample only.
    noms = jnp.broadcast_to(mech.nominal, x.shape)
    c1 = hj.measure_contraction(mech, x, e, nominal=noms, iters=4)
    c2 = hj.measure_contraction(mech, x, e, nominal=noms.at[1].set(jnp.nan), iters=4)
    assert bool(c2.diverged[1]) and int(c2.counted[1]) == 0 and not bool(c1.diverged[1])
    keep = np.arange(16) != 1
    np.testing.assert_array_equal(np.asarray(c2.rho_max)[keep], np.asarray(c1.rho_max)[keep])


def test_measured_contraction_bits_do_not_depend_on_the_batch(mech):
    """A sample's figures are the same bits in any batch: XLA compiles other code for other
    batch lengths (the delta's inverse kinematics rounded otherwise in 1 sample of 8)."""
    x = hj.sample_poses(jax.random.key(2), mech, 2048)
    e = jax.random.normal(jax.random.key(3), x.shape) / _w(mech)
    e = 0.5 * e / jnp.linalg.norm(e * _w(mech), axis=-1, keepdims=True)
    ref = hj.measure_contraction(mech, x, e)
    for n in (1, 300, 1999):
        c = hj.measure_contraction(mech, x[:n], e[:n])
        for name in ("rho_max", "rho_geo", "e_final", "iters_to_tol", "counted"):
            np.testing.assert_array_equal(getattr(c, name), np.asarray(getattr(ref, name))[:n], err_msg=f"{name} {n}")


def test_measured_contraction_default_tol_follows_the_dtype(mech):
    """``iters_to_tol`` counts down to 1e-6 mm in float64 and 1e-3 mm in float32: float32
    round-off near the nominal (about 1e-5 mm) never reached the float64 default, so every
    float32 sample read as never within tolerance."""
    x = jnp.broadcast_to(mech.nominal, (16, mech.n))
    e = jax.random.normal(jax.random.key(9), x.shape) / _w(mech)
    e = 0.2 * e / jnp.linalg.norm(e * _w(mech), axis=-1, keepdims=True)
    for dtype, tol in ((jnp.float64, 1e-6), (jnp.float32, 1e-3)):
        xd, ed = x.astype(dtype), e.astype(dtype)
        c = hj.measure_contraction(mech, xd, ed, iters=12)
        ref = hj.measure_contraction(mech, xd, ed, iters=12, tol=tol)
        np.testing.assert_array_equal(c.iters_to_tol, ref.iters_to_tol)
        assert np.all(np.asarray(c.iters_to_tol) <= 12), dtype  # all converge near the nominal


def test_map_is_bit_identical_across_chunkings(mech):
    spec = hj.MapSpec(samples=1200, axes=mech.workspace_axes[:2], bins=2, worst_direction=True)
    dev = [jax.devices()[0]]
    a = hj.run_map(spec, mech, chunk_size=1 << 20, devices=dev)
    b = hj.run_map(spec, mech, chunk_size=300, devices=dev)
    for k in a:
        if k == "edges":
            continue
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
    assert int(np.sum(a["count"])) == spec.n_samples
    assert np.all(np.isfinite(np.asarray(a["rho_max"])))


def test_map_axes_are_the_mechanisms(mech):
    with pytest.raises(ValueError, match="unknown axis 'elbow'"):
        hj.run_map(hj.MapSpec(samples=10, axes=("elbow",), bins=2), mech)


def test_maps_on_two_devices_match_one():
    """The non-stylus mechanisms' maps do not depend on the device count either."""
    code = """
import jax, json, numpy as np
jax.config.update("jax_enable_x64", True)
import hapjax as hj
out = {}
for name in ("gough_stewart", "delta"):
    g = hj.default_geometry(name)
    st = hj.run_map(hj.MapSpec(samples=900, axes=g.workspace_axes[:1], bins=3, worst_direction=True), g,
                    chunk_size=256, devices=jax.devices())
    out[name] = {k: np.asarray(v).tolist() for k, v in st.items() if k != "edges"}
print(json.dumps(out))
"""
    res = {}
    for devices in (1, 2):
        env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        res[devices] = json.loads(p.stdout.strip().splitlines()[-1])
    assert res[1] == res[2]
