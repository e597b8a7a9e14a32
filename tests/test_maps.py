"""Convergence maps: per-sample metrics, aggregates against NumPy, invariances, bounds, CLI errors."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax.maps import _aggregate
from hapjax.maps import _maps
from hapjax.estimator._status import Status

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Runs ``hapjax map`` through the real front end with only the map subcommand registered,
#: so that this test does not depend on the other subcommands.
CLI = (
    "import sys; from hapjax import cli; cli.SUBCOMMANDS = {'map': 'hapjax.cli._map'}; "
    "sys.exit(cli.main(['map'] + sys.argv[1:]))"
)


def start_cli(args, devices=None, **kw) -> subprocess.Popen:
    """Start ``hapjax map ARGS`` in a subprocess with ``devices`` XLA CPU devices."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    if devices is not None:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return subprocess.Popen([sys.executable, "-c", CLI, *map(str, args)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def finish(proc: subprocess.Popen, timeout=300) -> tuple[int, str]:
    """Wait for a subprocess; its exit code and stderr."""
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def main_code(cli, argv) -> int:
    """Exit code of ``cli.main`` (argparse's own errors exit through ``SystemExit``)."""
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def shifted_nominal(g, dx):
    x0 = np.asarray(g.nominal).copy()
    x0[[0, 3]] += dx
    return x0


@pytest.fixture(scope="module")
def small():
    """A small box map with two nominals and the worst direction: stats and per-sample metrics."""
    g = hj.default_geometry()
    noms = np.stack([np.asarray(g.nominal), shifted_nominal(g, 20.0)])
    spec = _maps.MapSpec(samples=3000, errors_per_pose=2, worst_direction=True, iters=3, axes=("x", "azimuth"),
                         bins=4, seed=3)
    stats = _maps.run_map(spec, g, noms, chunk_size=700, block_samples_=300)
    per = _maps.map_sample_metrics(spec, g, noms, n_poses=spec.n_poses)
    return g, noms, spec, stats, per


def test_per_sample_metrics_match_library(small):
    """Poses, errors, nearest nominal, contraction and guaranteed rate agree with the public API."""
    g, noms, spec, _, s = small
    x, e0 = s["x_true"].T, s["e0"].T
    np.testing.assert_allclose(np.linalg.norm(x[:, :3] - x[:, 3:], axis=1), 145.0, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(e0, axis=1), spec.d, rtol=1e-12)
    ws = spec.for_mechanism(g).workspace  # the default: the geometry's own, about its nominal
    assert ws == hj.default_workspace()
    lo, hi = ws.lower, ws.upper
    c = np.asarray(hj.workspace_coordinates(x))
    assert np.all(c >= lo - 1e-9) and np.all(c <= hi + 1e-9)
    idx, r = hj.nearest_nominal(x, noms)
    np.testing.assert_array_equal(s["nominal"], np.asarray(idx))
    np.testing.assert_allclose(s["r"], np.asarray(r), rtol=1e-12)
    for j in range(2):
        m = s["nominal"] == j
        ref = hj.measure_contraction(g, x[m], e0[m], nominal=noms[j], iters=spec.iters)
        np.testing.assert_allclose(s["rho_max"][m], np.asarray(ref.rho_max), rtol=1e-7)
        np.testing.assert_allclose(s["e_final"][m], np.asarray(ref.e_final), rtol=1e-6)
        rate = np.asarray(hj.bounds.rho(g, s["r"][m], spec.d, nominal=noms[j]))
        np.testing.assert_allclose(s["rho_analytic"][m], rate, rtol=1e-12)
    status = np.where(s["e_final"] > 1.0, Status.DIVERGED, np.where(s["e_final"] <= spec.for_mechanism(g).tol, Status.OK, Status.NOT_CONVERGED))
    np.testing.assert_array_equal(s["status"], status)


def test_worst_direction_is_top_singular_vector(small):
    g, noms, spec, _, s = small
    k = spec.per_pose
    x, e0, nom = s["x_true"].T[k - 1 :: k], s["e0"].T[k - 1 :: k], s["nominal"][k - 1 :: k]
    E = np.asarray(hj.bounds.jacobian_error(g, x, nominal=noms[nom]))
    u, sv, vt = np.linalg.svd(E)
    gap = sv[:, 0] > 1.05 * sv[:, 1]
    assert gap.mean() > 0.5
    dots = np.abs(np.sum(vt[:, 0, :] * e0, axis=1))
    assert np.all(dots[gap] > 1 - 1e-9)


def test_aggregates_equal_numpy(small):
    g, noms, spec, stats, s = small
    prob = _maps.make_problem(spec, g, noms)
    cells = prob.cells
    # Cells and bins from the coordinates and values, by NumPy's own comparisons.
    cell = np.zeros(s["rho_max"].shape, np.int64)
    for a, e in zip(spec.axes, prob.edges):
        i = np.clip(np.searchsorted(e, s["coords"][hj.Geometry.workspace_axes.index(a)], side="right") - 1, 0, spec.bins - 1)
        cell = cell * spec.bins + i
    np.testing.assert_array_equal(cell, s["cell"])
    b = np.searchsorted(_aggregate.hist_edges(), s["rho_max"], side="right")
    count = np.bincount(cell, minlength=cells)
    np.testing.assert_array_equal(stats["count"], count)
    assert count.sum() == spec.n_samples
    hist = np.zeros((cells, _aggregate.HIST_BINS + 2), np.int64)
    np.add.at(hist, (cell, b), 1)
    np.testing.assert_array_equal(stats["rho_hist"], hist)
    for name, fn, key in (("rho_max", np.maximum, "rho_max"), ("rho_min", np.minimum, "rho_max"),
                          ("r_max", np.maximum, "r"), ("rho_analytic_max", np.maximum, "rho_analytic"),
                          ("e_final_max", np.maximum, "e_final")):
        ref = np.full(cells, -np.inf if fn is np.maximum else np.inf)
        fn.at(ref, cell, s[key])
        np.testing.assert_allclose(stats[name], ref, rtol=1e-12, err_msg=name)
    mean = np.bincount(cell, s["rho_max"], minlength=cells) / count
    np.testing.assert_allclose(stats["rho_mean"], mean, atol=2.0**-23)
    status = np.zeros((cells, len(Status)), np.int64)
    np.add.at(status, (cell, s["status"]), 1)
    np.testing.assert_array_equal(stats["status_counts"], status)
    np.testing.assert_allclose(stats["divergent_fraction"], status[:, Status.DIVERGED] / count)
    nom = np.zeros((cells, 2), np.int64)
    np.add.at(nom, (cell, s["nominal"]), 1)
    np.testing.assert_array_equal(stats["nominal_counts"], nom)
    np.testing.assert_allclose(stats["iters_to_tol_mean"], np.bincount(cell, s["iters_to_tol"], minlength=cells) / count)
    for name in ("rho_median", "rho_p99"):
        assert np.all(np.isfinite(stats[name]))


def test_quantiles_bracket_true_quantiles(small):
    _, _, _, stats, s = small
    cell = s["cell"]
    for name, q in (("rho_median", 0.5), ("rho_p99", 0.99)):
        for c in np.unique(cell):
            true = np.quantile(s["rho_max"][cell == c], q, method="inverted_cdf")
            assert stats[f"{name}_lo"][c] <= true <= stats[name][c], (name, c)
            # one log bin wide at most (8 decades over 256 bins)
            assert stats[name][c] <= stats[f"{name}_lo"][c] * 10 ** (8 / 256) * (1 + 1e-12)


def test_quantiles_synthetic():
    """Heavy-tailed values with zeros and infinities, folded through the JAX update."""
    rng = np.random.default_rng(0)
    v = np.concatenate([10 ** rng.uniform(-8, 3, 5000), np.zeros(30), [np.inf] * 3])
    cell = rng.integers(0, 3, v.size)
    agg = jax.tree_util.tree_map(jnp.asarray, _aggregate.empty(3, 1))
    isum = np.zeros((v.size, agg["isum"].shape[1]), np.int64)
    isum[:, 0] = 1
    fmax = np.stack([np.where(np.isfinite(v), v, np.inf), np.where(v == 0, 0.0, -v)] + [np.zeros(v.size)] * 5, axis=1)
    agg = _aggregate.update(agg, jnp.asarray(cell, jnp.int32), _aggregate.hist_bin(jnp.asarray(v)), jnp.asarray(isum),
                            jnp.asarray(fmax))
    st = _aggregate.statistics(jax.tree_util.tree_map(np.asarray, agg), 1)
    for c in range(3):
        for name, q in (("rho_median", 0.5), ("rho_p99", 0.99)):
            true = np.quantile(v[cell == c], q, method="inverted_cdf")
            assert st[f"{name}_lo"][c] <= true <= st[name][c]
    assert all(not np.any(np.isnan(a)) for a in st.values())


def test_chunk_and_block_size_do_not_change_the_map():
    g = hj.default_geometry()
    spec = _maps.MapSpec(samples=5000, errors_per_pose=3, axes=("y", "elevation", "z"), bins=3, seed=11)
    ref = _maps.run_map(spec, g, chunk_size=10**6, block_samples_=1000)
    for chunk in (300, 2000):  # the chunk size (--chunk-size): bit for bit
        out = _maps.run_map(spec, g, chunk_size=chunk, block_samples_=1000)
        for k in ref:
            if k != "edges":
                np.testing.assert_array_equal(out[k], ref[k], err_msg=k)
    # The block size (an internal setting) sets the shapes XLA compiles. On some CPUs (AMD EPYC,
    # AVX2) their vectorised code rounds the per-sample arithmetic differently in the last
    # bits, and a measured rate of errors near the round-off floor amplifies that (cell
    # means moved by 1e-7, a cell minimum by 1.6e-4). Every count stays exact and the
    # worst rates agree to rounding.
    for chunk, block in ((300, 300), (2000, 701)):
        out = _maps.run_map(spec, g, chunk_size=chunk, block_samples_=block)
        for k in ref:
            if k != "edges" and np.issubdtype(np.asarray(ref[k]).dtype, np.integer):
                np.testing.assert_array_equal(out[k], ref[k], err_msg=k)
        np.testing.assert_allclose(out["rho_max"], ref["rho_max"], rtol=1e-9, atol=0)


def test_a_second_map_of_the_same_settings_reuses_the_compiled_program(monkeypatch):
    from hapjax.maps import _run

    monkeypatch.setattr(_run, "_PREPARED", {})
    calls = []
    prepare = _maps.prepare
    monkeypatch.setattr(_maps, "prepare", lambda *a, **k: calls.append(1) or prepare(*a, **k))
    g = hj.default_geometry()
    spec = _maps.MapSpec(samples=600, errors_per_pose=2, axes=("x",), bins=2, seed=4)
    first = _maps.run_map(spec, g, block_samples_=200)
    again = _maps.run_map(spec, g, chunk_size=400, block_samples_=200)  # the chunk size is a runtime value
    assert len(calls) == 1
    for k in first:
        if k != "edges":
            np.testing.assert_array_equal(again[k], first[k], err_msg=k)
    _maps.run_map(dataclasses.replace(spec, seed=5), g, block_samples_=200)  # other settings: compiled anew
    assert len(calls) == 2
    # A grid map of the default workspace (resolved from the mechanism) hits the cache too.
    grid = dataclasses.replace(spec, poses="grid", samples=2 * 3**5)
    first = _maps.run_map(grid, g, block_samples_=200)
    again = _maps.run_map(grid, g, block_samples_=200)
    assert len(calls) == 3
    np.testing.assert_array_equal(again["count"], first["count"])
    # The sizes are checked on a cache hit as well, and no aggregate stays held by the cache.
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="chunk size must be a positive integer"):
            _maps.run_map(grid, g, chunk_size=bad, block_samples_=200)
    assert all(not run.aggs for run in _run._PREPARED.values())


def test_ball_map_lies_below_the_guarantee():
    """On the ball r = 6 mm with d = 1 mm the Theorem guarantees ρ(6, 1) = 0.634 (docs/theory.md#check-values)."""
    g = hj.default_geometry()
    spec = _maps.MapSpec(kind="ball", r=6.0, samples=40_000, errors_per_pose=3, worst_direction=True,
                         axes=("x", "azimuth"), bins=5)
    st = _maps.run_map(spec, g)
    bound = float(hj.bounds.rho(g, 6.0, 1.0))
    assert st["count"].sum() == spec.n_samples
    assert st["r_max"].max() <= 6.0 + 1e-9
    assert np.all(st["guaranteed_fraction"][st["count"] > 0] == 1.0)
    assert st["violations"].sum() == 0
    assert 0 < st["rho_max"].max() < bound
    assert np.all(st["rho_max"] <= st["rho_analytic_max"])
    assert st["rho_analytic_max"].max() <= bound


def test_grid_poses_are_the_workspace_grid():
    g = hj.default_geometry()
    ws = hj.Workspace(half_widths=(10.0, 0.0, 5.0), azimuth_deg=(-10.0, 10.0), elevation_deg=(0.0, 20.0))
    spec = _maps.MapSpec(workspace=ws, poses="grid", samples=2 * 81, errors_per_pose=2, axes=("x",), bins=3)
    assert spec.grid_shape() == (3, 1, 3, 3, 3) and spec.n_poses == 81
    s = _maps.map_sample_metrics(spec, g, n_poses=81)
    ref = np.asarray(hj.grid_workspace(ws, spec.grid_shape(), 145.0))
    np.testing.assert_allclose(s["x_true"].T[::2], ref, atol=1e-10)


def test_device_count_and_chunk_size_invariance(tmp_path):
    """map.npz is bit-identical on 2 XLA devices and on 1, with other chunk sizes."""
    args = ["--samples", 6000, "--errors-per-pose", 2, "--worst-direction", "--axes", "x,elevation", "--bins", 3,
            "--seed", 5, "--block-size", 512]
    a = start_cli(args + ["--out", tmp_path / "a", "--chunk-size", 600], devices=2)
    b = start_cli(args + ["--out", tmp_path / "b", "--chunk-size", 5000], devices=1)
    for proc in (a, b):
        code, err = finish(proc)
        assert code == 0, err
    sa, sb = (json.loads((tmp_path / d / "summary.json").read_text()) for d in "ab")
    assert (sa["device_count"], sb["device_count"]) == (2, 1)
    with np.load(tmp_path / "a" / "map.npz") as za, np.load(tmp_path / "b" / "map.npz") as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
            np.testing.assert_array_equal(za[k], zb[k], err_msg=k)
        assert za["count"].sum() == 6000


@pytest.mark.parametrize(
    "args, message",
    [
        (["--axes", "x,w"], "unknown axis"),
        (["--axes", "x,x"], "distinct"),
        (["--bins", "0"], "bins"),
        (["--samples", "-5"], "samples"),
        (["--iters", "0"], "iters"),
        (["--d", "-1"], "d must be"),
        (["--workspace", "ball", "--r", "600"], "shortest nominal rod"),
        (["--workspace", "ball", "--centre", "0,0,1"], "box"),
        (["--elevation=-95,0"], "elevation"),
        (["--centre", "1,2"], "3 comma-separated"),
        (["--samples", "1.5"], "whole number"),
        (["--checkpoint-seconds", "0"], "checkpoint"),
        (["--poses", "grid", "--workspace", "ball"], "grid"),
        (["--errors-per-pose", "0"], "initial error"),
    ],
)
def test_bad_arguments_are_clear_errors(monkeypatch, capsys, tmp_path, args, message):
    from hapjax import cli

    monkeypatch.setattr(cli, "SUBCOMMANDS", {"map": "hapjax.cli._map"})
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") or "--xla_force_host_platform_device_count=1")
    assert main_code(cli, ["map", "--out", str(tmp_path / "m"), "--samples", "100", *args]) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err


def test_bad_nominal_files(monkeypatch, capsys, tmp_path):
    from hapjax import cli

    monkeypatch.setattr(cli, "SUBCOMMANDS", {"map": "hapjax.cli._map"})
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") or "--xla_force_host_platform_device_count=1")
    g = hj.default_geometry()
    cases = {
        "shape": {"nominal_poses_mm": [[1, 2, 3]]},
        "finite": {"nominal_poses_mm": [[float("nan")] * 6]},
        "stylus length": {"nominal_poses_mm": [(np.asarray(g.nominal) + [0, 0, 0, 5, 0, 0]).tolist()]},
        "nominal_poses_mm": {"poses": []},
        "badly conditioned": {"nominal_poses_mm": [[-72.5, 0, 0.0, 72.5, 0, 0.0]]},
    }
    for message, data in cases.items():
        path = tmp_path / "n.json"
        path.write_text(json.dumps(data))
        assert main_code(cli, ["map", "--out", str(tmp_path / "m"), "--nominals", str(path)]) == 2
        err = capsys.readouterr().err
        assert message in err, (message, err)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_contraction_metrics_follow_their_definitions(dtype):
    """The one contraction loop (``_contraction.contract``, which maps, ``contraction_soa`` and
    ``measure_contraction`` run) against the definitions applied to the estimator's stored
    iterates: ρ̂ the largest counted ratio, the geometric mean of the counted ratios, the
    round-off floor, the first iteration within ``tol``, divergence, the final residual."""
    from hapjax.estimator import _contraction

    g = hj.default_geometry().astype(dtype)
    x = hj.sample_workspace(jax.random.key(0), hj.default_workspace(), 2000, 145.0, dtype=jnp.dtype(dtype)).T
    e = hj.random_directions(jax.random.key(1), (2000,), 1.0, dtype=jnp.dtype(dtype)).T
    jinv = jnp.linalg.inv(g.jacobian(g.nominal))
    iters, one, tol = 6, jnp.asarray(1.0, dtype), jnp.asarray(1e-6 if dtype == "float64" else 0.2, dtype)
    a, res = jax.jit(lambda x, xi: _contraction.contract(g.lengths_soa, x, xi, jinv, one, iters, tol))(x, x + e)
    b = jax.jit(lambda x, xi: _contraction.contraction_soa(g.lengths_soa, x, xi, jinv, one, iters, tol=tol, block=512))(
        x, x + e)
    for name in ("rho_max", "rho_geo", "counted", "e0", "e_final", "iters_to_tol", "diverged"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)  # blocking changes nothing
    # The definitions, in NumPy float64, on the estimator's own iterates.
    hist = np.asarray(hj.fk_fixed_jacobian(g, g.lengths(x.T), (x + e).T, iters=iters, return_history=True).history,
                      np.float64)  # (n, iters + 1, 6)
    err = np.linalg.norm(hist - np.asarray(x.T, np.float64)[:, None], axis=-1)
    floor = 1e3 * np.finfo(dtype).eps * np.max(np.abs(np.asarray(x, np.float64)), axis=0)
    use = (err[:, :-1] > floor[:, None]) & np.isfinite(err[:, 1:])
    ratio = np.where(use, err[:, 1:] / np.where(use, err[:, :-1], 1.0), 0.0)
    count = use.sum(axis=1)
    within = err <= float(tol)
    first = np.where(within.any(axis=1), np.argmax(within, axis=1), iters + 1)
    # Samples whose last counted error is near the floor may count one step more or less in
    # another program's rounding; elsewhere the counts are exact.
    clear = np.all(np.abs(np.log(err[:, :-1] / floor[:, None])) > 0.01, axis=1)
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(np.asarray(a.counted)[clear], count[clear])
    # Iterates from another program differ by round-off, about eps·|x| in each error: a
    # ratio's relative error is bounded by that over the smallest error it involves.
    emin = np.min(np.maximum(err, floor[:, None]), axis=1)
    rtol = 1e-9 + 100 * np.finfo(dtype).eps * np.max(np.abs(np.asarray(x, np.float64)), axis=0) / emin
    np.testing.assert_allclose(np.asarray(a.e0), err[:, 0], rtol=float(np.finfo(dtype).eps) * 10)
    assert np.all(np.abs(np.asarray(a.rho_max) - ratio.max(axis=1))[clear] <= (rtol * ratio.max(axis=1))[clear])
    logs = np.where(use & (ratio > 0), np.log(np.where(ratio > 0, ratio, 1.0)), 0.0).sum(axis=1)
    geo = np.where(count > 0, np.exp(logs / np.maximum(count, 1)), 0.0)
    assert np.all(np.abs(np.asarray(a.rho_geo) - geo)[clear] <= (rtol * geo)[clear])
    settled = clear & np.all(np.abs(err - float(tol)) > 0.01 * float(tol), axis=1)
    np.testing.assert_array_equal(np.asarray(a.iters_to_tol)[settled], first[settled])
    np.testing.assert_array_equal(np.asarray(a.diverged), ~np.isfinite(err[:, -1]) | (err[:, -1] > err[:, 0]))
    # The residual of the final estimate; iterates that differ by round-off change it by a
    # few units in the last place of the lengths.
    q = np.asarray(g.lengths(x.T), np.float64)
    ref = np.max(np.abs(np.asarray(g.lengths(jnp.asarray(hist[:, -1], dtype)), np.float64) - q), axis=-1)
    np.testing.assert_allclose(res, ref, rtol=1e-6, atol=8 * float(np.finfo(dtype).eps) * float(q.max()))


def test_float32_map_has_no_nan():
    g = hj.default_geometry()
    st = _maps.run_map(_maps.MapSpec(samples=2000, dtype="float32", kind="ball", bins=2), g, block_samples_=1024)
    assert st["count"].sum() == 2000
    assert all(not np.isnan(v).any() for k, v in st.items() if k != "edges")
    assert 0 < st["rho_max"].max() < float(hj.bounds.rho(g, 6.0, 1.0))
    # Its tolerances follow the dtype: float32 round-off (1e-5 to 1e-4 mm here) never
    # reaches the float64 default, which left every sample NOT_CONVERGED.
    def resolved(**kw):
        spec = _maps.MapSpec(**kw).for_mechanism(g)
        return spec.tol, spec.other_pose

    assert resolved(dtype="float32") == (1e-3, 1.0) and resolved() == (1e-6, 1e-3)
    assert resolved(dtype="float32", tol=1e-4) == (1e-4, 1.0) and resolved(tol=1e-5) == (1e-5, 1e-3)
    # A dtype replaced later changes the defaults too (they were fixed when the spec was built).
    replaced = dataclasses.replace(_maps.MapSpec(), dtype="float32").for_mechanism(g)
    assert (replaced.tol, replaced.other_pose) == (1e-3, 1.0)
    counts = st["status_counts"].sum(axis=0)
    assert counts[hj.Status.OK] > 0.9 * 2000, counts
    # An initial error below float32's round-off floor here (about 0.05 mm) counts no step:
    # ρ̂ = 0 everywhere, which read as perfect contraction. It is refused.
    with pytest.raises(ValueError, match="round-off floor"):
        _maps.run_map(_maps.MapSpec(samples=2000, dtype="float32", d=0.02, bins=2), g)
    _maps.make_problem(_maps.MapSpec(samples=2000, d=0.02, bins=2), g)  # float64's floor is 1e-10 mm
    assert counts[hj.Status.OTHER_POSE] == 0, counts


@pytest.mark.slow
def test_two_processes_with_jax_distributed_match_one(tmp_path):
    """Multi-host launch (two local processes, one CPU device each, gloo collectives)."""
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    args = ["--samples", 40000, "--bins", 3, "--seed", 4, "--worst-direction"]
    procs = []
    for i in range(2):
        env_extra = {"HAPJAX_COORDINATOR": f"localhost:{port}", "HAPJAX_NUM_PROCESSES": "2", "HAPJAX_PROCESS_ID": str(i)}
        os.environ.update(env_extra)
        try:
            procs.append(start_cli(args + ["--out", tmp_path / "multi"], devices=1))
        finally:
            for k in env_extra:
                os.environ.pop(k)
    single = start_cli(args + ["--out", tmp_path / "single"], devices=1)
    for proc in procs + [single]:
        code, err = finish(proc)
        assert code == 0, err
    assert json.loads((tmp_path / "multi" / "summary.json").read_text())["process_count"] == 2
    with np.load(tmp_path / "multi" / "map.npz") as a, np.load(tmp_path / "single" / "map.npz") as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_heatmaps_and_reproduce_outputs_are_written_whole(small, tmp_path):
    """The figures and ``reproduce.json`` go through unique temporary files: afterwards only
    the outputs are there, and a failing writer leaves an earlier output as it was."""
    pytest.importorskip("matplotlib")
    from hapjax.plots import _plot_maps
    from hapjax.theory import _reproduce

    g, noms, spec, stats, per = small
    paths = _plot_maps.write_heatmaps(stats, stats["edges"], spec.axes, str(tmp_path), "test")
    assert paths and sorted(os.listdir(tmp_path)) == sorted(os.path.basename(p) for p in paths)
    for p in paths:
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    before = open(paths[0], "rb").read()
    import matplotlib.figure

    def broken(self, path, **kw):  # a writer that dies half-way through its file
        with open(path, "wb") as f:
            f.write(b"partial")
        raise OSError("disk full")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matplotlib.figure.Figure, "savefig", broken)
        with pytest.raises(OSError, match="disk full"):
            _plot_maps.write_heatmaps(stats, stats["edges"], spec.axes, str(tmp_path), "test")
    assert open(paths[0], "rb").read() == before
    assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(p) for p in paths)
    out = tmp_path / "r"
    with pytest.raises(TypeError):
        _reproduce.write_outputs({"rows": float("nan")}, str(out))  # the figure fails: no temporary file stays
    assert os.listdir(out) == ["reproduce.json"]


@pytest.mark.parametrize("name", ("stylus", "gough_stewart", "delta"))
def test_native_loop_map_equals_the_jax_loop_map(name, monkeypatch):
    """A map on the native contraction loop (where it is built) against the same map on
    the JAX loop: per-cell counts, statuses and histogram bins within a few samples (a
    round-off difference can move a sample across a bin edge or the tolerance), figures to
    round-off; the fingerprint names the native loop."""
    from hapjax.estimator import _native
    from hapjax.maps import _run

    g = hj.default_geometry(name)
    if _native.contract_target(g, jnp.float64) is None:
        pytest.skip("no native contraction loop here")
    spec = _maps.MapSpec(samples=12000, bins=3)
    native = _maps.run_map(spec, g, chunk_size=8192)
    fp_native = _run.map_fingerprint(spec, g)
    monkeypatch.setenv(hj.KERNEL_ENV, "jax")
    assert _maps.make_problem(spec, g).native is None
    ref = _maps.run_map(spec, g, chunk_size=8192)
    assert _run.map_fingerprint(spec, g) != fp_native
    assert "contraction_loop" not in _run.settings(spec.for_mechanism(g), g, None)
    for k in sorted(ref):
        if k == "edges":
            continue
        u, v = np.asarray(ref[k]), np.asarray(native[k])
        if u.dtype.kind in "iu":
            assert np.abs(u.astype(np.int64) - v).sum() <= 6, k
        else:
            np.testing.assert_array_equal(np.isfinite(u), np.isfinite(v), err_msg=k)
            ok = np.isfinite(u)
            np.testing.assert_allclose(v[ok], u[ok], rtol=1e-9, atol=1e-12, err_msg=k)


def test_map_spec_checks_its_fields():
    """axes given as one name were split into letters, and a non-boolean worst_direction
    or a malformed table ended in TypeError, KeyError or a wrong count of errors per pose."""
    MapSpec = hj.MapSpec
    assert MapSpec(axes="azimuth").axes == ("azimuth",)
    assert MapSpec(axes="x, y").axes == ("x", "y")
    assert MapSpec(r=np.float32(6)).r == 6.0 and type(MapSpec(r=np.float32(6)).r) is float
    for kw, match in ((dict(axes=3), "axes must be a sequence"), (dict(axes=[1, 2]), "axes must be map coordinate"),
                      (dict(worst_direction="no"), "worst_direction must be True or False"),
                      (dict(worst_direction=5), "worst_direction must be True or False"),
                      (dict(table={}), "table must hold axes, edges and assignment"),
                      (dict(table="x"), "table must be a NominalTable"), (dict(r=True), "r must be a positive")):
        with pytest.raises(ValueError, match=match):
            MapSpec(**kw)


def test_run_map_names_a_bad_spec_or_device_list():
    """spec=None raised AttributeError, devices=[] ZeroDivisionError, devices='cpu' an
    AttributeError on a character."""
    g = hj.default_geometry()
    with pytest.raises(ValueError, match="spec must be a hapjax MapSpec"):
        hj.run_map(None, g)
    for devices in ([], "cpu", [1]):
        with pytest.raises(ValueError, match="devices must be a"):
            hj.run_map(hj.MapSpec(samples=64), g, devices=devices)


def test_labels_name_the_mechanism_not_the_paper_stylus():
    """Only the default stylus is a reconstruction of the paper's device, and only it has the
    Lemma constants and the end-point metric that the stylus's labels describe."""
    from hapjax.maps import _run
    from hapjax.plots import _plot_theory

    title = _plot_theory._title_geometry
    assert title({"mechanism": "delta", "geometry_is_default": True}) == "default delta geometry"
    assert title({"mechanism": "gough_stewart", "geometry_is_default": False}) == "user gough_stewart geometry"
    assert "reconstructed" in title({"mechanism": "stylus", "geometry_is_default": True})
    assert title({"mechanism": "stylus", "geometry_is_default": False}) == "user geometry"
    stylus, delta = (_run.array_docs(("x", "y"), hj.default_geometry(k)) for k in ("stylus", "delta"))
    assert "shortest nominal rod" in stylus["rho_analytic_max"]["meaning"] and "|p - p0|" in stylus["r_max"]["meaning"]
    assert "no Lemma constants" in delta["rho_analytic_max"]["meaning"] and "|p - p0|" not in delta["r_max"]["meaning"]
    # figure 5 of a mechanism without Lemma constants draws the generic Lipschitz rate
    lemma, generic = (_plot_theory.rate_labels({"has_lemma_constants": v}) for v in (True, False))
    assert "Lemmas" in lemma["line"] and lemma["r_star"] == "r*"
    assert "Lipschitz" in generic["line"] and "Lemma" not in generic["line"] and generic["r_star"] == "r*_lip"
