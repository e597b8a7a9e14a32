"""The estimator kernel: bit-identical results whatever the batching, sharding, a per-sample
reference, status, NaN isolation and gradients through the fast path."""

import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import Status
from hapjax.mechanisms import _stylus as _closed_form
from hapjax.estimator import _kernel
from hapjax.estimator import _solvers

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _problem(n, dtype=jnp.float64, seed=0, d=1.0):
    """``(geometry (float64; the solvers cast it), lengths, x_init, x_true)``, in ``dtype``."""
    g = hj.default_geometry()
    x = hj.sample_workspace(jax.random.key(seed), hj.default_workspace(), n, 145.0, dtype=dtype)
    x_init = x + hj.random_directions(jax.random.key(seed + 1), (n,), d, dtype)
    return g, hj.rod_lengths(g.astype(dtype), x), x_init, x


def _mixed_problem(n, dtype=jnp.float64):
    """Workspace poses plus samples of every status: NaN/inf inputs, infeasible lengths
    (a rod far too long), a diverging start."""
    g, lm, x_init, x = _problem(n, dtype)
    lm, x_init = np.array(lm), np.array(x_init)
    lm[3, 2] = np.nan
    x_init[5, 0] = np.inf
    lm[7, 4] *= 3.0  # no pose reaches that far
    x_init[11, 0] += 400.0  # p far off along x: diverges
    return g, jnp.asarray(lm), jnp.asarray(x_init), x


def _reference(g, lm, x_init, iters, alpha=1.0, tol=None):
    """The estimator one sample at a time in float64 NumPy, with the status table."""
    base = np.asarray(g.base_points, np.float64)
    jinv = np.linalg.inv(np.asarray(hj.rod_jacobian(g, g.nominal), np.float64))
    tol = _solvers.DEFAULT_TOL_MM[np.dtype(lm.dtype)] if tol is None else tol
    feasible = np.asarray(hj.fk_closed_form(g, lm).status) != Status.INFEASIBLE

    def residual(L, v):
        p, q = v[:3], v[3:]
        ends = [p, p, q, q, q]
        lx = [np.linalg.norm(p - q)] + [np.linalg.norm(e - c) for e, c in zip(ends, base)]
        return L - np.array(lx)

    xs, statuses = [], []
    for L, v in zip(np.asarray(lm, np.float64), np.asarray(x_init, np.float64)):
        with np.errstate(all="ignore"):
            finite_in = np.all(np.isfinite(L)) and np.all(np.isfinite(v))
            res0 = np.max(np.abs(residual(L, v)))
            for _ in range(iters):
                v = v + alpha * jinv @ residual(L, v)
            res = np.max(np.abs(residual(L, v)))
        xs.append(v)
        finite = np.all(np.isfinite(v))
        if not finite_in:
            s = Status.NONFINITE_INPUT
        elif finite and res <= tol:
            s = Status.OK
        elif not feasible[len(statuses)]:
            s = Status.INFEASIBLE
        elif not finite or res > res0:
            s = Status.DIVERGED
        else:
            s = Status.NOT_CONVERGED
        statuses.append(s)
    return np.array(xs), np.array(statuses)


def _with_block(monkeypatch, block):
    monkeypatch.setattr(_kernel, "AOS_BLOCK", block)
    _solvers._fixed_jacobian_jit.clear_cache()


def _bits(sol):
    return np.asarray(sol.x).tobytes(), np.asarray(sol.status).tobytes(), np.asarray(sol.residual).tobytes()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_fast_path_matches_a_per_sample_reference(dtype):
    g, lm, x_init, _ = _mixed_problem(300, dtype)
    sol = hj.fk_fixed_jacobian(g, lm, x_init, iters=8)
    x_ref, status_ref = _reference(g, lm, x_init, 8)
    np.testing.assert_array_equal(np.asarray(sol.status), status_ref)
    ok = status_ref == Status.OK
    atol = 2e-3 if dtype == jnp.float32 else 1e-9
    np.testing.assert_allclose(np.asarray(sol.x)[ok], x_ref[ok], rtol=0, atol=atol)
    assert {Status.OK, Status.NONFINITE_INPUT, Status.INFEASIBLE, Status.DIVERGED} <= set(status_ref.tolist())


def test_fast_path_matches_the_generic_path():
    g, lm, x_init, _ = _mixed_problem(200)
    fast = hj.fk_fixed_jacobian(g, lm, x_init, iters=6)
    generic = hj.fk_fixed_jacobian(g, lm, x_init, iters=6, return_history=True)
    np.testing.assert_array_equal(fast.status, generic.status)
    np.testing.assert_allclose(fast.x, generic.x, rtol=1e-13, atol=1e-11)
    np.testing.assert_allclose(fast.residual, generic.residual, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_results_are_bit_identical_whatever_the_batch_and_block(monkeypatch, dtype):
    g, lm, x_init, _ = _mixed_problem(203, dtype)
    _with_block(monkeypatch, 64)
    full = hj.fk_fixed_jacobian(g, lm, x_init, iters=8)
    # Sub-batches (one sample, a small block, several blocks with an overlapping tail).
    for lo, hi in ((7, 8), (0, 50), (3, 203)):
        part = hj.fk_fixed_jacobian(g, lm[lo:hi], x_init[lo:hi], iters=8)
        for a, b in zip(_bits(part), (np.asarray(full.x)[lo:hi], np.asarray(full.status)[lo:hi], np.asarray(full.residual)[lo:hi])):
            assert a == b.tobytes(), (lo, hi)
    for block in (16, 4096):
        _with_block(monkeypatch, block)
        assert _bits(hj.fk_fixed_jacobian(g, lm, x_init, iters=8)) == _bits(full), block


def test_soa_kernel_bits_do_not_depend_on_the_block(geometry):
    _, lm, x_init, _ = _problem(150)
    jinv = jnp.linalg.inv(geometry.jacobian(geometry.nominal))
    run = jax.jit(lambda g, a, b, j, block: _kernel.fixed_jacobian(g.lengths_soa, a, b, j, 1.0, 5, block=block), static_argnums=4)
    outs = [run(geometry, lm.T, x_init.T, jinv, b) for b in (16, 64, 1000)]
    for o in outs[1:]:
        for a, b in zip(o, outs[0]):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_one_bad_sample_changes_no_other():
    g, lm, x_init, _ = _problem(100)
    clean = hj.fk_fixed_jacobian(g, lm, x_init, iters=8)
    bad = hj.fk_fixed_jacobian(g, lm.at[40, 1].set(jnp.nan), x_init.at[60].set(jnp.inf), iters=8)
    keep = np.ones(100, bool)
    keep[[40, 60]] = False
    assert np.asarray(bad.x)[keep].tobytes() == np.asarray(clean.x)[keep].tobytes()
    np.testing.assert_array_equal(np.asarray(bad.status)[keep], np.asarray(clean.status)[keep])
    assert np.asarray(bad.status)[40] == np.asarray(bad.status)[60] == Status.NONFINITE_INPUT


def test_infeasible_status_in_blocks_that_mostly_converge(monkeypatch):
    """The feasibility test runs only in blocks holding an unconverged sample."""
    g, lm, x_init, _ = _problem(512)
    lm = np.array(lm)
    lm[[5] + list(range(300, 340)), 3] *= 3.0
    _with_block(monkeypatch, 128)
    sol = hj.fk_fixed_jacobian(g, jnp.asarray(lm), x_init, iters=30)
    status = np.asarray(sol.status)
    expected = np.asarray(hj.fk_closed_form(g, jnp.asarray(lm)).status) == Status.INFEASIBLE
    assert expected.sum() == 41
    np.testing.assert_array_equal(status == Status.INFEASIBLE, expected)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_row_feasibility_equals_the_closed_form(dtype):
    g, lm, _, _ = _problem(4000, dtype)
    # Lengths perturbed by up to ±60 mm each: about half of them reach no pose.
    lm = lm + jax.random.uniform(jax.random.key(7), lm.shape, dtype, -60.0, 60.0)
    lm = lm.at[::10, 2].multiply(-1.0).at[5::10, 4].set(0.0)  # non-positive lengths reach nothing
    g = g.astype(dtype)
    rows = jax.jit(_closed_form.feasible_rows)(g.base_points, lm, g.nominal)
    aos = jax.jit(_solvers._feasible)(g, lm, jnp.broadcast_to(g.nominal, lm.shape))
    assert 0.2 < float(jnp.mean(rows)) < 0.8
    np.testing.assert_array_equal(rows, aos)


def test_gradients_through_the_fast_path_equal_the_generic_ones():
    g, lm, x_init, _ = _problem(40)

    def loss(base, history):
        geo = hj.Geometry(base, g.stylus_length, g.nominal)
        sol = hj.fk_fixed_jacobian(geo, lm, x_init, iters=6, return_history=history)
        return jnp.sum(sol.x**2)

    fast = jax.grad(loss)(g.base_points, False)
    generic = jax.grad(loss)(g.base_points, True)
    assert np.all(np.isfinite(np.asarray(fast))) and float(jnp.max(jnp.abs(fast))) > 0
    np.testing.assert_allclose(fast, generic, rtol=1e-9, atol=1e-9)


def test_outer_jit_and_vmap_give_the_same_bits():
    g, lm, x_init, _ = _problem(64)
    direct = hj.fk_fixed_jacobian(g, lm, x_init, iters=8)
    jitted = jax.jit(lambda geo, a, b: hj.fk_fixed_jacobian(geo, a, b, iters=8))(g, lm, x_init)
    assert _bits(jitted) == _bits(direct)
    batched = jax.vmap(lambda a, b: hj.fk_fixed_jacobian(g, a, b, iters=8))(lm.reshape(8, 8, 6), x_init.reshape(8, 8, 6))
    assert np.asarray(batched.x).reshape(64, 6).tobytes() == np.asarray(direct.x).tobytes()


def test_sharded_matches_unsharded_on_two_devices():
    script = textwrap.dedent(
        """
        import os, sys
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp, numpy as np
        import hapjax as hj
        from hapjax.estimator import _kernel
        from hapjax.estimator import _solvers
        assert len(jax.devices()) == 2
        g = hj.default_geometry()
        n = 301  # odd: the shards are padded
        x = hj.sample_workspace(jax.random.key(0), hj.default_workspace(), n, 145.0)
        lm = hj.rod_lengths(g, x).at[17, 0].set(jnp.nan)
        x_init = x + hj.random_directions(jax.random.key(1), (n,), 1.0)
        _kernel.AOS_BLOCK = 32
        _kernel.SHARD_MIN = 0

        def run(shard):
            _kernel.SHARD = shard
            _solvers._fixed_jacobian_jit.clear_cache()
            sol = hj.fk_fixed_jacobian(g, lm, x_init, iters=8)
            jitted = jax.jit(lambda geo: hj.fk_fixed_jacobian(geo, lm, x_init, iters=8).x)(g)
            grad = jax.grad(lambda b: jnp.sum(hj.fk_fixed_jacobian(hj.Geometry(b, g.stylus_length, g.nominal), lm[:40], x_init[:40], iters=4).x ** 2))
            return [np.asarray(a) for a in (sol.x, sol.status, sol.residual, jitted, grad(g.base_points))], sol

        ref, _ = run(False)
        got, sol = run(True)
        assert len(sol.x.sharding.device_set) == 2, sol.x.sharding
        # Same status bits; values equal to the last bit or so (each device's program is
        # compiled on its own and may contract multiply-adds differently).
        assert ref[1].tobytes() == got[1].tobytes()
        for a, b in zip(ref, got):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
        print("OK")
        """
    )
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    env[hj.KERNEL_ENV] = "jax"  # sharding is the JAX kernel's; the native one threads on its own
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-3000:]


def test_small_batches_are_not_sharded():
    n = 10
    assert n < _kernel.SHARD_MIN
    calls = []
    out = _kernel.sharded(lambda a: calls.append(a.shape) or a * 2, jnp.ones((n, 6)), shard=True)
    assert calls == [(n, 6)] and out.shape == (n, 6)


@pytest.mark.slow
def test_benchmark_quick_run(tmp_path, request):
    """The benchmark's quick mode covers the three mechanisms, and hapjax and its C
    references agree. JAX's persistent compilation cache (under pytest's cache directory)
    keeps repeated runs fast: compiling dominates a quick run."""
    out = tmp_path / "bench.json"
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(request.config.cache.mkdir("jax-compilation-cache")))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "estimator_throughput.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json

    data = json.loads(out.read_text())
    rows = data["hapjax"]["float32"]
    assert all(r["pose_iterations_per_s"] > 0 and math.isfinite(r["max_error_mm"]) for r in rows)
    assert "float32" in data["ratios"]
    env_out = data["environment"]
    assert env_out["cpu_cores"] >= 1 and len(env_out["load_average_start"]) == 3 and len(env_out["load_average_end"]) == 3
    assert isinstance(env_out["machine_loaded"], bool)
    assert set(data["mechanisms"]) == {"stylus", "gough_stewart", "delta"}
    has_c = "c" in data
    for mech, block in data["mechanisms"].items():
        s = block["summary"]["float32"]
        assert s["hapjax_pose_iterations_per_s"] > 0, mech
        entry = block["rows_by_dtype"]["float32"]["rows"][-1]
        assert all(math.isfinite(v) for v in entry["hapjax"]["max_error"].values()), mech
        # 1 mm off, 8 iterations: nothing diverges and nearly every sample converges.
        counts = entry["hapjax"]["status_counts"]
        assert counts["DIVERGED"] == counts["NONFINITE_INPUT"] == counts["INFEASIBLE"] == 0, (mech, counts)
        assert counts["OK"] >= 0.95 * entry["n"], (mech, counts)
        if has_c:
            assert s["c_pose_iterations_per_s"] > 0 and s["hapjax_over_c"] > 0, mech
            assert s["agrees"] and entry["c"]["agrees_with_hapjax"], (mech, entry["c"]["max_abs_diff_vs_hapjax"])
            assert all(v <= s["agreement_tolerance"][u] for u, v in s["max_abs_diff_hapjax_vs_c"].items()), mech
    assert data["table"]["gough_stewart"]["float32"]["n"] == data["table"]["delta"]["float32"]["n"]


def test_demo_runs_and_reports_every_solver(capsys):
    import argparse

    from hapjax.cli import _demo as _cli_demo

    parser = argparse.ArgumentParser()
    _cli_demo.add_arguments(parser)
    args = parser.parse_args(["--poses", "64", "--iters", "6", "--seed", "3"])
    assert _cli_demo.run(args) == 0
    out = capsys.readouterr().out
    for name in ("fixed Jacobian (paper)", "Newton-Raphson", "closed form"):
        line = next(row for row in out.splitlines() if row.startswith(name))
        assert "OK" in line
    assert isinstance(_cli_demo.HELP, str) and "\n" not in _cli_demo.HELP
