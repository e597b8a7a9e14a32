"""The theory on mechanisms other than the stylus, through the protocol (docs/theory.md#generic-bounds,
docs/certified.md#other-mechanisms): the generic terms dominate what is sampled, the sampled
supremum stays below the certified bound, the certified design rule holds, and tracking and
reproduce run. A small tripod (three telescopic legs to a point) keeps the default run fast,
in the plain and in a weighted error norm; the Gough–Stewart platform and the delta run
behind ``-m slow``."""

import dataclasses
import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import bounds
from hapjax.mechanisms._base import Mechanism, safe_norm
from hapjax.theory import _numerical_bounds as nb
from hapjax.theory import _reproduce, _tracking


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tripod(Mechanism):
    """Three legs from ``pivots (3, 3)`` to a point ``x`` (mm): ``q_i = |x - b_i|``."""

    pivots: jax.Array
    nominal: jax.Array

    name: ClassVar[str] = "test_tripod"
    pose_names: ClassVar[tuple] = ("x", "y", "z")
    pose_units: ClassVar[tuple] = ("mm",) * 3
    actuator_names: ClassVar[tuple] = ("l1", "l2", "l3")
    actuator_units: ClassVar[tuple] = ("mm",) * 3

    def lengths(self, x):
        return safe_norm(jnp.asarray(x)[..., None, :] - self.pivots)

    def jacobian(self, x):
        v = jnp.asarray(x)[..., None, :] - self.pivots
        return v / safe_norm(v, keepdims=True)

    def attachment_points(self, x):
        return jnp.asarray(x)[..., None, :]

    def metric_lipschitz(self):
        return 1.0

    def chart_box(self, x0, radius):
        x0 = np.asarray(x0, np.float64)
        return x0 - radius, x0 + radius

    def jacobian_lipschitz(self, x0, radius):
        # A row is the unit vector along x - b_i, at least l_i - R long: it moves by <= h/(l_i - R).
        legs = np.linalg.norm(np.asarray(x0, np.float64) - np.asarray(self.pivots, np.float64), axis=-1)
        return math.inf if radius >= legs.min() else float(np.sqrt(np.sum(1.0 / (legs - radius) ** 2)))

    def to_dict(self):
        return {"mechanism": self.name, "pivots_mm": np.asarray(self.pivots).tolist(),
                "nominal_pose_mm": np.asarray(self.nominal).tolist()}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WeightedTripod(Tripod):
    """The tripod with the error norm ``|w ⊙ e|`` (no sharper weighted constants: the theory's
    fallbacks ``Λ / min w`` and ``H / min w`` are exercised)."""

    error_weights: ClassVar[tuple] = (1.0, 0.5, 0.8)  # <= 1: a motion of vT moves the error by <= vT


def tripod(cls=Tripod):
    a = np.deg2rad([90.0, 210.0, 330.0])
    # Pivots close to the point so that the Jacobian varies fast: the bounds have something to bound.
    pivots = np.stack([60 * np.cos(a), 60 * np.sin(a), [0.0, 10.0, -5.0]], axis=-1)
    return cls(jnp.asarray(pivots), jnp.asarray([5.0, -3.0, -80.0]))


# Each mechanism type compiles the sampler, the ascent, the covering and the estimator once, so
# the default run uses one: the weighted tripod, whose error norm exercises every step of the
# unweighted path as well (the stylus covers W = I; the delta and Gough–Stewart run with -m slow).
M = tripod(WeightedTripod)
D = 1.0


@functools.partial(jax.jit, static_argnums=2)
def _poses(m, r, n, key):
    return hj.sample_ball(key, m.nominal, r, n, mechanism=m)


@functools.partial(jax.jit, static_argnums=1)
def _errors(m, n, d, key):
    """``n`` errors with ``|W e| = d``."""
    return _reproduce._directions(m, key, d, n)


@jax.jit
def _remainder(m, x, e):
    """``(|W J0^-1 R(x, e)|, |R(x, e)|)``, ``R = q(x + e) - q(x) - J(x) e``."""
    jinv = jnp.linalg.inv(m.jacobian(m.nominal))
    R = m.lengths(x + e) - m.lengths(x) - jnp.einsum("nij,nj->ni", m.jacobian(x), e)
    return bounds.error_norm(m, R @ jinv.T), jnp.linalg.norm(R, axis=-1)


_sigma_e = jax.jit(bounds.sigma_e)
_distance = jax.jit(lambda m, x, y: m.distance(x, y))


def test_lemma_functions_refuse_mechanisms_without_them():
    m = tripod()
    assert not bounds.has_lemma_constants(m)
    for fn in (lambda: bounds.gamma(m, 1.0), lambda: bounds.delta(m, 1.0), lambda: bounds.epsilon(m, 1.0, D),
               lambda: bounds.rho(m, 1.0, D), lambda: bounds.r_star(m, 0.5, D), lambda: bounds.nominal_rod_lengths(m)):
        with pytest.raises(ValueError, match="test_tripod mechanism has no Lemma constants; use the certified"):
            fn()
    # The Theorem's rate takes any valid constants.
    assert float(bounds.rho_theorem(0.2, 0.1, alpha=0.8)) == pytest.approx(0.2 + 0.8 * 0.3)
    with pytest.raises(ValueError, match="alpha > 0"):
        bounds.rho_theorem(0.2, 0.1, alpha=-1.0)


def test_generic_terms_dominate_samples(m=M):
    """σ(E) <= δ_lip on the ball; |W J0^-1 R(x, e)| <= ε_lip |W e| for |W e| <= d."""
    r = 6.0
    key = jax.random.key(3)
    x = _poses(m, jnp.asarray(r), 512, key)
    assert float(jnp.max(_distance(m, x, m.nominal))) <= r * (1 + 1e-12)
    assert float(jnp.max(_sigma_e(m, x))) <= bounds.delta_lipschitz(m, r)
    for scale in (1.0, 0.3):
        e = _errors(m, 512, jnp.asarray(scale * D), jax.random.fold_in(key, 1))
        size = np.asarray(bounds.error_norm(m, e))
        np.testing.assert_allclose(size, scale * D, rtol=1e-12)
        scaled, R = (np.asarray(a) for a in _remainder(m, x, e))
        assert np.max(scaled / size) <= bounds.epsilon_lipschitz(m, r, D)
        # and the remainder inequality itself, |R| <= (H'/2)|W e|^2
        assert np.max(R / size**2) <= 0.5 * bounds.second_order_constant(m, r, D)
    assert bounds.epsilon_bound(m, r, D) == bounds.epsilon_lipschitz(m, r, D)
    assert bounds.delta_lipschitz(m, 0.0) == 0.0 and bounds.epsilon_lipschitz(m, r, 0.0) == 0.0


def test_sampled_stays_below_certified(m=M):
    """δ_num (ascent from many starts) <= δ_cert <= δ_lip, and the covering is not vacuous."""
    for r in (1.0, 6.0):
        num, pose = bounds.delta_sampled(m, r, jax.random.key(1), samples=2048, starts=64, steps=100,
                                         return_pose=True)
        assert float(m.distance(pose, m.nominal)) <= r * (1 + 1e-9)
        cert = bounds.delta_certified(m, r, budget=4096)
        assert float(num) <= cert.value <= cert.analytic == bounds.delta_lipschitz(m, r)
        assert cert.lower <= float(num) * (1 + 1e-9)  # the ascent beats the covering's centres
        assert cert.value < 0.7 * cert.analytic
        x = _poses(m, jnp.asarray(r), 256, jax.random.key(9))
        assert float(jnp.max(_sigma_e(m, x))) <= float(num)


def test_generic_cell_bound_dominates_points_in_the_cell(m=M):
    """The Lipschitz step of δ_cert: σ(E(x)) <= U(cell) for every ball pose x in the cell, and
    every pose of the cell within its metric radius h of the centre."""
    r = 6.0
    key = jax.random.key(5)
    n_cells, per_cell = nb.SMALL_CHUNK, 16  # the covering's own batch shape: one compilation
    lo, hi = bounds.chart_box(m, r)
    assert np.all(lo <= np.asarray(m.nominal)) and np.all(np.asarray(m.nominal) <= hi)
    centres = np.asarray(m.nominal) + np.asarray(jax.random.uniform(key, (n_cells, 3), jnp.float64, -1.0, 1.0)) * r
    half = np.full((n_cells, 3), 1.5)
    sig, h, _, _ = (np.asarray(a) for a in nb._generic_cells(m, m.nominal, jnp.asarray(centres), jnp.asarray(half)))
    H = bounds.jacobian_lipschitz(m, r + float(np.max(h)), weighted=True)
    ub = sig + float(bounds.sigma_weighted_jinv(m)) * H * h
    off = np.asarray(jax.random.uniform(jax.random.fold_in(key, 1), (n_cells, per_cell, 3), jnp.float64, -1.0, 1.0))
    x = (centres[:, None, :] + off * half[:, None, :]).reshape(-1, 3)
    y = np.repeat(centres, per_cell, 0)
    assert np.all(np.asarray(_distance(m, jnp.asarray(x), jnp.asarray(y))) <= np.repeat(h, per_cell) * (1 + 1e-12))
    inside = np.asarray(_distance(m, jnp.asarray(x), m.nominal)) <= r
    assert inside.sum() > 1000
    assert np.all(np.where(inside, np.asarray(_sigma_e(m, jnp.asarray(x))) <= np.repeat(ub, per_cell), True))


def test_certified_design_rule(m=M):
    r_lip = bounds.r_star_lipschitz(m, 0.5, D)
    assert bounds.delta_lipschitz(m, r_lip) + bounds.epsilon_lipschitz(m, r_lip, D) == pytest.approx(0.5, abs=1e-6)
    r_cert = bounds.r_star_certified(m, 0.5, D, budget=2048, tol=0.1)
    assert r_cert >= r_lip
    assert bounds.rho_certified(m, r_cert, D, budget=2048) <= 0.5
    with pytest.raises(ValueError, match="unattainable"):
        bounds.r_star_certified(m, 0.5, 500.0, budget=2048)  # the second-order term alone exceeds ρ*


def test_tracking_on_a_chart_mechanism(m=M):
    motion = _tracking.MotionSettings()
    traj = np.asarray(_tracking.random_trajectories(jax.random.key(4), m, 8, 120, motion))
    assert traj.shape == (121, 8, 3)
    step = np.asarray(_distance(m, jnp.asarray(traj[1:]), jnp.asarray(traj[:-1])))
    vt = motion.v * motion.T
    assert step.max() <= vt * (1 + 1e-9) and step.max() > 0.9 * vt
    # The same sizes, so track() reuses these trajectories' compilation.
    result = _tracking.track(m, _tracking.TrackSettings(trajectories=8, duration=0.03, cert_budget=2048))
    d = result["d_mm"]
    assert result["mechanism"] == "test_tripod" and result["r_star_mm"] is None and result["K_intervals"] is None
    refresh = f"refresh K_cert={result['K_certified']} (certified)"
    assert set(result["policies"]) == {"fixed nominal", refresh, "full Newton"}
    assert result["K_certified"] >= int(bounds.refresh_intervals(result["r_star_lipschitz_mm"], motion.v, motion.T))
    # The Theorem's premises hold along the refreshed run, and so does its rate.
    run = result["policies"][refresh]
    assert run["trajectories_nonfinite"] == 0 and run["intervals_counted"] > 0
    assert run["error_start_max_mm"] <= d and run["step_ratio_max"] <= result["rho_target"]
    assert run["nominal_distance_max_mm"] <= result["r_star_certified_mm"] + run["error_max_mm"]
    assert result["policies"]["full Newton"]["error_max_mm"] <= run["error_max_mm"]
    assert [c["case"] for c in result["step_response"]] == ["J at the true pose", "J at r*_cert from it", "full Newton"]
    assert "n/a" in _tracking.format_table(result)
    # Noise and quantisation are in the mechanism's actuator units (rad for a delta's motors,
    # which the table and the JSON called mm), over its own number of actuators.
    assert result["actuator_unit"] == _tracking.actuator_unit(m) and result["actuators"] == 3
    noisy = _tracking.format_table({**result, "noise": 1e-3})
    assert f"actuator noise 0.001 {result['actuator_unit']}" in noisy and "sqrt(3)" in noisy
    assert [_tracking.actuator_unit(hj.default_geometry(k)) for k in ("stylus", "gough_stewart", "delta")] == [
        "mm", "mm", "rad"]


def test_reproduce_on_a_chart_mechanism(tmp_path, m=M):
    settings = _reproduce.ReproduceSettings(samples=128, radii=(1.0, 6.0), cert_budget=2048,
                                            sampled=(("samples", 2048), ("starts", 64), ("steps", 100)))
    result = _reproduce.reproduce(m, settings)
    assert result["mechanism"] == "test_tripod" and not result["has_lemma_constants"]
    assert "r_star_mm" not in result and result["r_star_certified_mm"] >= result["r_star_lipschitz_mm"]
    for row in result["rows"]:
        assert "delta_analytic" not in row and "rho_analytic" not in row
        assert row["delta_sampled"] <= row["delta_certified"] <= row["delta_lipschitz"]
        assert row["epsilon"] == row["epsilon_lipschitz"]
        assert row["poses"] == settings.samples and row["runs"] == 2 * settings.samples >= row["samples"]
        assert row["rho_empirical_median"] <= row["rho_empirical_max"] <= row["rho_certified"] <= row["rho_lipschitz"]
    g = result["guaranteed_over_measured"]
    assert g["bound"] == "certified" and g["r_mm"] == result["r_star_certified_mm"] and g["worst"] >= 1.0
    assert "d_lip" in _reproduce.format_table(result)
    json_ready = _reproduce.to_json(result)
    assert json_ready["rows"][0]["r_mm"] == 1.0
    # Figure 5 draws the generic closed-form rate in place of the Lemmas' (no Lemma rows to read).
    assert _reproduce.plot_figure5(result, str(tmp_path / "figure5.png")) in (True, False)


# --- the delta and the Gough–Stewart platform (slow: each compiles its own kinematics) ---------


@pytest.fixture(params=["delta", "gough_stewart"])
def real(request):
    """A default delta or Gough–Stewart platform (with their bound data: chart_box,
    metric_lipschitz and, for the platform's weighted error norm, the weighted constants)."""
    from hapjax.mechanisms import _io

    return _io.default_geometry(request.param)


@pytest.mark.slow
def test_real_mechanisms_bounds(real):
    m = real
    assert not bounds.has_lemma_constants(m)
    with pytest.raises(ValueError, match=f"{m.name} mechanism has no Lemma constants"):
        bounds.rho(m, 1.0, D)
    key = jax.random.key(0)
    # The mechanism's constants dominate sampled ratios, in the error norm's scaled chart.
    x = _poses(m, jnp.asarray(6.0), 256, key)
    y = _poses(m, jnp.asarray(6.0), 256, jax.random.fold_in(key, 1))
    w = 1.0 if bounds.error_weights(m) is None else bounds.error_weights(m)
    dJ = np.asarray(m.jacobian(x) - m.jacobian(y)) / w
    dist = np.asarray(_distance(m, x, y))
    assert np.all(np.linalg.norm(dJ, ord=2, axis=(-2, -1)) <= bounds.jacobian_lipschitz(m, 6.0, weighted=True) * dist)
    lam = bounds.metric_lipschitz(m, weighted=True)  # the delta's is attained: allow its round-off
    assert np.all(dist <= lam * np.asarray(bounds.error_norm(m, x - y)) * (1 + 1e-12))
    lo, hi = bounds.chart_box(m, 6.0)
    assert np.all((lo <= np.asarray(x)) & (np.asarray(x) <= hi))
    for r in (1.0, 6.0):
        num = float(bounds.delta_sampled(m, r, jax.random.fold_in(key, 2), samples=4096, starts=64, steps=200))
        cert = bounds.delta_certified(m, r, budget=16384)
        assert num <= cert.value <= cert.analytic
        assert float(jnp.max(_sigma_e(m, _poses(m, jnp.asarray(r), 256, key)))) <= num
    r_cert = bounds.r_star_certified(m, 0.5, D, budget=16384, tol=0.1)
    assert r_cert >= bounds.r_star_lipschitz(m, 0.5, D)
    assert bounds.rho_certified(m, r_cert, D, budget=16384) <= 0.5


@pytest.mark.slow
def test_real_mechanisms_reproduce_and_track(real):
    m = real
    settings = _reproduce.ReproduceSettings(samples=256, radii=(1.0, 6.0), cert_budget=4096,
                                            sampled=(("samples", 4096), ("starts", 64), ("steps", 200)))
    result = _reproduce.reproduce(m, settings)
    assert result["mechanism"] == m.name and result["geometry_is_default"]
    for row in result["rows"]:
        assert row["delta_sampled"] <= row["delta_certified"] <= row["delta_lipschitz"]
        if row["rho_certified"] < 1:
            assert row["rho_empirical_max"] <= row["rho_certified"]
    track = _tracking.track(m, _tracking.TrackSettings(trajectories=8, duration=0.02, cert_budget=4096))
    assert all(p["trajectories_nonfinite"] == 0 for p in track["policies"].values())
    for p in track["policies"].values():
        if p["policy"] == "refresh":
            assert p["step_ratio_max"] <= track["rho_target"]
