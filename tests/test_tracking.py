"""Real-time tracking simulation: trajectories respect the speed bound, the design rule's K
keeps every step within ρ*, and the step response's lag matches τ from the measured rate."""

import argparse
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import bounds
from hapjax.cli import _track as _cli_track
from hapjax.theory import _tracking

MOTION = _tracking.MotionSettings()
D = float(bounds.initial_error(MOTION.v, MOTION.T))


@pytest.fixture(scope="module")
def trajectories():
    g = hj.default_geometry()
    return _tracking.random_trajectories(jax.random.key(4), g, 16, 160, MOTION)


def test_trajectories_respect_the_speed_bound(trajectories):
    g = hj.default_geometry()
    x = np.asarray(trajectories)
    assert x.shape == (161, 16, 6)
    np.testing.assert_array_equal(x[0], np.broadcast_to(np.asarray(g.nominal), (16, 6)))
    vt = MOTION.v * MOTION.T
    for sl in (slice(0, 3), slice(3, 6)):
        step = np.linalg.norm(np.diff(x[..., sl], axis=0), axis=-1)
        assert step.max() <= vt * (1 + 1e-12)
        assert step.max() > 0.9 * vt  # the bound is actually reached: the rule is exercised
    np.testing.assert_allclose(np.linalg.norm(x[..., :3] - x[..., 3:], axis=-1), float(g.stylus_length), rtol=1e-12)


def test_rule_K_keeps_every_step_within_rho_target(trajectories):
    g = hj.default_geometry()
    rho_target = 0.5
    r_star = float(bounds.r_star(g, rho_target, D))
    K = int(bounds.refresh_intervals(r_star, MOTION.v, MOTION.T))
    run = _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="refresh", iters=4, refresh=K)
    assert run.finite.all()
    assert np.all(run.counted > 0)
    # The Theorem's premises: initial error <= d, true pose within r* (+ the estimate's error) of J's pose.
    assert run.error_start.max() <= D
    assert run.nominal_distance.max() <= r_star + run.error.max()
    assert run.ratio_max.max() <= rho_target
    fixed = _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="fixed", iters=4)
    newton = _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="newton", iters=4)
    assert newton.error.max() <= run.error.max() <= fixed.error.max()


def test_noise_and_quantisation_limit_the_error(trajectories):
    g = hj.default_geometry()
    clean = _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="newton", iters=4)
    noisy = _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="newton", iters=4, noise=1e-3)
    quant = _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="newton", iters=4, quantisation=1e-2)
    assert clean.error.max() < 1e-9 < noisy.error.max()
    sj = float(bounds.sigma_jinv(g))
    assert quant.error.max() <= 1.01 * sj * math.sqrt(6) * 0.5e-2  # |J^-1 Δl| with |Δl_i| <= q/2


def test_step_response_lag_matches_rate():
    g = hj.default_geometry()
    L = float(g.stylus_length)
    taus = []
    for offset in (2.0, 4.0, 12.0):
        after = hj.pose_from_centre(jnp.array([0.0, offset, 400.0]), 0.0, 0.0, L)
        before = after - jnp.array([0.0, 0.0, 1.0, 0.0, 0.0, 1.0]) * (D / math.sqrt(2))
        sr = _tracking.step_response(g, before, after, T=MOTION.T, iters=4)
        assert sr.counted >= 2
        assert sr.tau_fit == pytest.approx(sr.tau_rate, rel=0.05)
        rho_measured_max = float(hj.measure_contraction(g, after, before - after, iters=8).rho_max)
        assert sr.rho_geo <= rho_measured_max
        taus.append(sr.tau_fit)
    assert taus[0] < taus[1] < taus[2]  # the farther from J's pose, the slower
    # Within the Theorem's ball (both end points 4 mm from J's pose) the lag is at most τ(ρ(4, d)).
    assert taus[1] <= float(bounds.time_constant(bounds.rho(g, 4.0, D), MOTION.T, 4))


def test_bad_arguments(trajectories):
    g = hj.default_geometry()
    with pytest.raises(ValueError, match="policy"):
        _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="chord")
    with pytest.raises(ValueError, match="refresh"):
        _tracking.simulate_tracking(g, trajectories, jax.random.key(0), policy="refresh")
    with pytest.raises(ValueError, match="noise"):
        _tracking.simulate_tracking(g, trajectories, jax.random.key(0), noise=-1.0)
    with pytest.raises(ValueError, match="positive"):
        _tracking.MotionSettings(v=0.0)
    key, short = jax.random.key(0), trajectories[:6, :2]
    for kw, match in ((dict(noise=1j), "noise"), (dict(noise=None), "noise"), (dict(iters=True), "iters"),
                      (dict(iters=0), "iters")):
        with pytest.raises(ValueError, match=match):
            _tracking.simulate_tracking(g, short, key, **kw)
    for args, match in (((None, short, key), "mechanism"), ((g, np.asarray(short) + 0j, key), "real")):
        with pytest.raises(ValueError, match=match):
            _tracking.simulate_tracking(*args)
    x0, x1 = g.nominal, g.nominal.at[0].add(0.5)
    for kw, match in ((dict(T=0.0), "T must"), (dict(T=-1.0), "T must"), (dict(intervals=0), "intervals")):
        with pytest.raises(ValueError, match=match):
            _tracking.step_response(g, x0, x1, **{"T": MOTION.T, "iters": 4, **kw})
    with pytest.raises(ValueError, match="cert_budget"):
        _tracking.TrackSettings(cert_budget=-1)


def test_counts_may_be_numpy_integers_and_poses_integers():
    # NumPy counts and integer poses are accepted as everywhere else, with the same results.
    g = hj.default_geometry()
    a = _tracking.random_trajectories(jax.random.key(1), g, 2, 5, MOTION)
    b = _tracking.random_trajectories(jax.random.key(1), g, np.int64(2), np.int64(5), MOTION)
    np.testing.assert_array_equal(a, b)
    ints = np.round(np.asarray(a))
    r1 = _tracking.simulate_tracking(g, ints.astype(np.int64), jax.random.key(2), iters=np.int64(2))
    r2 = _tracking.simulate_tracking(g, ints, jax.random.key(2), iters=2)
    np.testing.assert_array_equal(r1.error, r2.error)
    assert _tracking.TrackSettings(trajectories=np.int64(4)).trajectories == 4


def test_track_end_to_end(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    _cli_track.add_arguments(parser)
    out = tmp_path / "track"
    # The same sizes as the fixture's trajectories, so the simulations' compilations are shared.
    args = parser.parse_args(["--trajectories", "16", "--duration", "0.04", "--cert-budget", "2048", "--out", str(out)])
    assert _cli_track.run(args) == 0
    assert "full Newton" in capsys.readouterr().out

    def reject(token):
        raise AssertionError(f"JSON contains {token}")

    data = json.loads((out / "track.json").read_text(), parse_constant=reject)
    assert set(data["policies"]) >= {"fixed nominal", "full Newton"}
    assert data["K_certified"] >= data["K_intervals"]
    for pol in data["policies"].values():
        assert len(pol["error_max_series_mm"]) == data["intervals"] == 160
    assert (out / "track.png").stat().st_size > 10_000
