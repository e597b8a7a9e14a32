"""Real-time tracking simulation of the estimator, for any mechanism
(``docs/theory.md#estimator``, ``docs/theory.md#design-rules``).

A batch of smooth random trajectories whose attachment points move at most ``v`` is
sampled every ``T``; in each interval the estimator runs ``N`` iterations on the measured
actuator coordinates (optionally noisy and quantised), seeded by the last estimate.
Jacobian policies: the fixed nominal ``J_0``; ``J`` refreshed from the current estimate
every ``K`` intervals (the design rule's ``K``); full Newton (``J(x̂_k)`` every iteration).
The stylus moves its centre and direction; other mechanisms move in their chart.

Layout: trajectories ``(steps + 1, n, dim)`` (time first, then the batch, then the chart);
the simulation is one ``lax.scan`` over intervals, broadcast over trajectories, with
explicit keys. Errors are measured in the mechanism's error norm (``error_weights``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_poses, count, non_negative, positive, prng_key
from .._errors import InputError
from ..theory import _bounds

from ..theory import _numerical_bounds
from ..estimator._contraction import roundoff_floor
from ..mechanisms._base import check_mechanism
from ..mechanisms._stylus import pose_from_centre, validate_geometry
from ..mechanisms._workspace import theorem_distance
from ..theory._reproduce import is_default_geometry


@dataclasses.dataclass(frozen=True)
class MotionSettings:
    """Random motion (units mm, s, rad).

    Attributes:
        v: greatest speed of the attachment points, mm/s (stylus: ``|ṗ|, |q̇| <= |ṁ| + (L/2)|ω|
            <= v`` always; other mechanisms: ``distance(x_{j+1}, x_j) <= v T`` per interval).
        T: sampling interval, s.
        amplitude: typical excursion from the nominal, mm (stylus: of the centre; others: of
            each chart axis, in mm of the metric).
        angle: typical excursion of the stylus's direction, rad (stylus only).
        speed: typical speed as a fraction of ``v`` before clipping.
    """

    v: float = 2000.0
    T: float = 0.25e-3
    amplitude: float = 10.0
    angle: float = math.radians(8.0)
    speed: float = 0.6

    def __post_init__(self):
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise InputError(f"MotionSettings.{f.name} must be a positive number, got {val!r}")


def _rotate(w, omega, dt):
    """Rodrigues: rotate unit vectors ``w (n, 3)`` by the rotation vector ``omega dt``."""
    th = jnp.linalg.norm(omega, axis=-1, keepdims=True) * dt
    safe = jnp.where(th > 0, th, 1.0)  # guard the division at zero rotation
    k = omega * dt / safe
    c, s = jnp.cos(th), jnp.sin(th)
    kw = jnp.sum(k * w, axis=-1, keepdims=True)
    out = w * c + jnp.cross(k, w) * s + k * kw * (1.0 - c)
    out = jnp.where(th > 0, out, w)
    return out / jnp.linalg.norm(out, axis=-1, keepdims=True)


@functools.partial(jax.jit, static_argnames=("n", "steps"))
def _trajectories(key, nominal, n, steps, v, T, amplitude, angle, speed):
    dtype = nominal.dtype
    p0, q0 = nominal[:3], nominal[3:]
    L = jnp.linalg.norm(q0 - p0)
    m0, w0 = 0.5 * (p0 + q0), (q0 - p0) / L
    # A damped oscillator about the nominal, driven by smooth (Ornstein-Uhlenbeck) accelerations:
    # natural frequency from the typical speed and excursion, acceleration correlation time 1/wn.
    wn = speed * v / amplitude
    decay = jnp.exp(-wn * T)
    kick = jnp.sqrt(1.0 - decay**2)
    sig_a = 2.0 * wn * speed * v  # centre acceleration scale, mm/s^2
    sig_al = 2.0 * wn * (angle * wn)  # angular acceleration scale, rad/s^2

    def step(state, k):
        m, w, vel, om, a, al = state
        ka, kal = jax.random.split(jax.random.fold_in(key, k))
        a = decay * a + kick * sig_a * jax.random.normal(ka, (n, 3), dtype)
        al = decay * al + kick * sig_al * jax.random.normal(kal, (n, 3), dtype)
        vel = vel + T * (a - wn**2 * (m - m0) - 1.4 * wn * vel)
        om = om + T * (al + wn**2 * jnp.cross(w, w0) - 1.4 * wn * om)
        om = om - jnp.sum(om * w, axis=-1, keepdims=True) * w  # roll is not part of the pose
        # Speed limit: |ṗ|, |q̇| <= |ṁ| + (L/2)|ω| <= v, so each end point moves <= vT per interval.
        s = jnp.linalg.norm(vel, axis=-1, keepdims=True) + 0.5 * L * jnp.linalg.norm(om, axis=-1, keepdims=True)
        scale = jnp.minimum(1.0, v / jnp.where(s > 0, s, 1.0))
        vel, om = vel * scale, om * scale
        m = m + T * vel
        w = _rotate(w, om, T)
        x = jnp.concatenate([m - 0.5 * L * w, m + 0.5 * L * w], axis=-1)
        return (m, w, vel, om, a, al), x

    zeros = jnp.zeros((n, 3), dtype)
    init = (jnp.broadcast_to(m0, (n, 3)), jnp.broadcast_to(w0, (n, 3)), zeros, zeros, zeros, zeros)
    _, xs = jax.lax.scan(step, init, jnp.arange(steps, dtype=jnp.uint32))
    return jnp.concatenate([jnp.broadcast_to(nominal, (1, n, 6)), xs])


#: Rescalings of a chart step to the speed limit (the metric is not linear in the step; each
#: pass multiplies the excess by about the relative curvature of one step).
SPEED_PASSES = 4


@functools.partial(jax.jit, static_argnames=("n", "steps"))
def _chart_trajectories(mechanism, key, nominal, n, steps, v, T, amplitude, speed):
    dim = nominal.shape[-1]
    dtype = nominal.dtype
    # Chart units per mm of metric displacement along each axis at the nominal: the offsets
    # y and velocities below are in mm, x = x0 + scale ⊙ y.
    scale = _numerical_bounds.chart_scale(mechanism, nominal, 1.0)
    wn = speed * v / amplitude
    decay = jnp.exp(-wn * T)
    kick = jnp.sqrt(1.0 - decay**2)
    sig_a = 2.0 * wn * speed * v  # acceleration scale, mm/s^2
    limit = v * T

    def step(state, k):
        y, vel, a, x = state
        a = decay * a + kick * sig_a * jax.random.normal(jax.random.fold_in(key, k), (n, dim), dtype)
        vel = vel + T * (a - wn**2 * y - 1.4 * wn * vel)
        # Speed limit in the metric: the attachment points move at most vT per interval.
        dx = scale * (T * vel)
        c = jnp.ones((n,), dtype)
        for _ in range(SPEED_PASSES):
            dist = mechanism.distance(x + c[:, None] * dx, x)
            c = c * jnp.minimum(1.0, limit / jnp.where(dist > 0, dist, 1.0))
        vel = vel * c[:, None]
        y = y + T * vel
        x = x + c[:, None] * dx
        return (y, vel, a, x), x

    zeros = jnp.zeros((n, dim), dtype)
    init = (zeros, zeros, zeros, jnp.broadcast_to(nominal, (n, dim)))
    _, xs = jax.lax.scan(step, init, jnp.arange(steps, dtype=jnp.uint32))
    return jnp.concatenate([jnp.broadcast_to(nominal, (1, n, dim)), xs])


def random_trajectories(key, geometry, n: int, steps: int, motion: MotionSettings = MotionSettings()) -> jax.Array:
    """Smooth random trajectories starting at the nominal pose, ``(steps + 1, n, dim)``.

    Stylus (mm): centre ``m`` and direction ``w`` follow damped oscillators about the nominal
    driven by Ornstein-Uhlenbeck accelerations (smooth in time); the velocities are rescaled
    whenever ``|ṁ| + (L/2)|ω| > v``, so both end points move at most ``v T`` per interval;
    ``w`` turns by exact rotations, so ``|p - q| = L`` holds to round-off.

    Other mechanisms (chart units): the same oscillator for every chart axis, in mm of the
    metric (axis ``i`` scaled by its :meth:`Mechanism.metric_scale` at the nominal, typical
    excursion ``amplitude``), and each interval's chart step shrunk until the attachment
    points move at most ``v T``: ``distance(x_{j+1}, x_j) <= v T`` (to round-off after
    :data:`SPEED_PASSES` rescalings). ``motion.angle`` is unused.

    Sample ``k`` of the motion noise uses ``fold_in(key, k)``.
    """
    check_mechanism(geometry, validate=False)
    prng_key(key)
    n, steps = count("n", n, minimum=1), count("steps", steps, minimum=1)
    nominal = jnp.asarray(geometry.nominal)
    dt = nominal.dtype
    m = motion
    if not _numerical_bounds.is_stylus(geometry):
        return _chart_trajectories(geometry.astype(dt), key, nominal, n, steps,
                                   *(jnp.asarray(a, dt) for a in (m.v, m.T, m.amplitude, m.speed)))
    return _trajectories(key, nominal, n, steps, *(jnp.asarray(a, dt) for a in (m.v, m.T, m.amplitude, m.angle, m.speed)))


POLICIES = ("fixed", "refresh", "newton")


@dataclasses.dataclass(frozen=True)
class TrackingRun:
    """Per-interval results of :func:`simulate_tracking`, each ``(steps, n)`` (interval ``j`` = true pose ``x_{j+1}``).

    Attributes:
        error: ``|x̂ - x|`` at the end of the interval, in the error norm (mm for the stylus).
        error_start: ``|x̂ - x|`` at its start (the previous estimate against the new pose).
        ratio_max: largest per-step ``|e_{k+1}|/|e_k|`` counted while ``|e_k|`` is above the
            round-off floor and, with noise, ten times the measurement floor
            ``σ(W J_0^{-1}) √dim (3 σ_noise + q/2)`` (0 if none).
        counted: number of counted steps.
        jump: largest metric displacement ``distance(x̂_{k+1}, x̂_k)`` of one iteration, mm
            (stylus: ``max(|Δp̂|, |Δq̂|)``; smoothness).
        nominal_distance: Theorem distance of the true pose from the Jacobian's pose, mm
            (0 for Newton).
        finite: every iterate finite.
    """

    error: np.ndarray
    error_start: np.ndarray
    ratio_max: np.ndarray
    counted: np.ndarray
    jump: np.ndarray
    nominal_distance: np.ndarray
    finite: np.ndarray


@functools.partial(jax.jit, static_argnames=("policy", "iters"))
def _simulate(geometry, traj, key, policy, iters, refresh, noise, quantisation):
    n, dim = traj.shape[1], traj.shape[2]
    dtype = traj.dtype
    stylus = _numerical_bounds.is_stylus(geometry)
    jinv0 = jnp.linalg.inv(geometry.jacobian(geometry.nominal))
    # Noisy lengths move the fixed point by up to about σ(W J0^-1) |Δl|, |Δl| <= √dim (3 noise + q/2):
    # ratios are counted only while the error is 10x above that, where they measure contraction.
    gain = jnp.linalg.norm(jinv0, 2) if stylus else _bounds.sigma_weighted_jinv(geometry)
    noise_floor = 10.0 * gain * math.sqrt(float(dim)) * (3.0 * noise + 0.5 * quantisation)

    def measure(x, k):
        lm = geometry.lengths(x)
        lm = lm + noise * jax.random.normal(jax.random.fold_in(key, k), lm.shape, dtype)
        q = jnp.where(quantisation > 0, quantisation, 1.0)
        return jnp.where(quantisation > 0, jnp.round(lm / q) * q, lm)

    def interval(carry, inp):
        x_hat, jinv, x_ref = carry
        j, x = inp
        if policy == "refresh":
            due = (j % refresh) == 0
            jinv = jnp.where(due, jnp.linalg.inv(geometry.jacobian(x_hat)), jinv)
            x_ref = jnp.where(due, x_hat, x_ref)
        lm = measure(x, j)
        floor = jnp.maximum(roundoff_floor(x.T), noise_floor)
        e_start = _bounds.error_norm(geometry, x_hat - x)

        def iteration(_, c):
            x_hat, e, rmax, count, jump, finite = c
            r = lm - geometry.lengths(x_hat)
            if policy == "newton":
                dx = jnp.linalg.solve(geometry.jacobian(x_hat), r[..., None])[..., 0]
            else:
                dx = jnp.einsum("nij,nj->ni", jinv, r)
            x_prev, x_hat = x_hat, x_hat + dx
            e_next = _bounds.error_norm(geometry, x_hat - x)
            use = (e > floor) & jnp.isfinite(e_next)
            rmax = jnp.maximum(rmax, jnp.where(use, e_next / jnp.where(use, e, 1.0), 0.0))  # guarded ratio
            count = count + use.astype(jnp.int32)
            if stylus:
                moved = jnp.maximum(jnp.linalg.norm(dx[:, :3], axis=-1), jnp.linalg.norm(dx[:, 3:], axis=-1))
            else:
                moved = geometry.distance(x_hat, x_prev)
            jump = jnp.maximum(jump, moved)
            finite = finite & jnp.all(jnp.isfinite(x_hat), axis=-1)
            return x_hat, e_next, rmax, count, jump, finite

        zeros = jnp.zeros(n, dtype)
        x_hat, e, rmax, count, jump, finite = jax.lax.fori_loop(
            0, iters, iteration, (x_hat, e_start, zeros, jnp.zeros(n, jnp.int32), zeros, jnp.ones(n, bool)))
        if policy == "newton":
            dist = jnp.zeros(n, dtype)
        else:
            dist = theorem_distance(x, x_ref) if stylus else geometry.distance(x, x_ref)
        return (x_hat, jinv, x_ref), (e, e_start, rmax, count, jump, dist, finite)

    if policy == "refresh":  # the Jacobian is first taken where each trajectory starts
        init = (traj[0], jnp.linalg.inv(geometry.jacobian(traj[0])), traj[0])
    else:
        init = (traj[0], jnp.broadcast_to(jinv0, (n, dim, dim)), jnp.broadcast_to(geometry.nominal, (n, dim)))
    steps = traj.shape[0] - 1
    _, out = jax.lax.scan(interval, init, (jnp.arange(1, steps + 1, dtype=jnp.int32), traj[1:]))
    return out


def simulate_tracking(geometry, trajectories, key, *, policy: str = "fixed", iters: int = 4, refresh: Optional[int] = None,
             noise: float = 0.0, quantisation: float = 0.0) -> TrackingRun:
    """Run the estimator along ``trajectories (steps + 1, n, dim)`` and record every interval.

    Any mechanism. The estimate starts at ``trajectories[0]`` (exact); in interval ``j`` the
    actuator coordinates of the true pose ``x_j`` are measured (``+ noise · N(0, 1)`` in
    actuator units, then rounded to multiples of ``quantisation`` when positive) and ``iters``
    iterations run from the last estimate: ``x̂ <- x̂ + J^{-1}(l_m - l(x̂))``
    (``docs/theory.md#estimator``, ``α = 1``) with

    - ``policy="fixed"``: ``J = J(x_0)``, the geometry's nominal, throughout;
    - ``policy="refresh"``: ``J = J(x̂)`` taken at each trajectory's start and re-taken from
      the current estimate at the start of every ``refresh``-th interval (the design rule's ``K``);
    - ``policy="newton"``: ``J = J(x̂_k)`` at every iteration.

    Returns:
        A :class:`TrackingRun` of numpy arrays.
    """
    if policy not in POLICIES:
        raise InputError(f"policy must be one of {POLICIES}, got {policy!r}")
    check_mechanism(geometry, validate=False)
    prng_key(key)
    iters = count("iters", iters, minimum=1)
    if policy == "refresh":
        refresh = count("refresh (K intervals, policy 'refresh')", refresh, minimum=1)
    noise, quantisation = (non_negative(k, v, unit=" (actuator units; 0 for none)")
                           for k, v in (("noise", noise), ("quantisation", quantisation)))
    dim = int(np.shape(geometry.nominal)[-1])
    traj = as_poses("trajectories", trajectories, width=dim)  # integer poses promoted to floats
    if traj.ndim != 3 or traj.shape[-1] != dim or traj.shape[0] < 2:
        raise InputError(f"trajectories must have shape (steps + 1, n, {dim}) with steps >= 1, got {traj.shape}")
    g = geometry.astype(traj.dtype)
    out = _simulate(g, traj, key, policy, iters, jnp.asarray(refresh if policy == "refresh" else 1, jnp.int32),
                    jnp.asarray(noise, traj.dtype), jnp.asarray(quantisation, traj.dtype))
    return TrackingRun(*(np.asarray(a) for a in out))


@dataclasses.dataclass(frozen=True)
class StepResponse:
    """A step response (:func:`step_response`).

    Attributes:
        errors: ``(k_max + 1,)`` ``|e_k|`` per iteration, mm; times: ``(k_max + 1,)`` s.
        tau_fit: time constant from a least-squares fit of ``ln |e_k|`` against time over the
            iterations above the round-off floor, s.
        rho_geo: the measured per-step rate ``(|e_K|/|e_0|)^{1/K}`` over those iterations.
        tau_rate: ``-T / (N ln ρ_geo)``, the time constant that rate implies, s.
        counted: iterations used.
    """

    errors: np.ndarray
    times: np.ndarray
    tau_fit: Optional[float]
    rho_geo: Optional[float]
    tau_rate: Optional[float]
    counted: int


def step_response(geometry, x_before, x_after, *, T: float, iters: int, intervals: int = 4,
                  policy: str = "fixed") -> StepResponse:
    """The estimator's response to a jump of the true pose from ``x_before`` to ``x_after`` ``(dim,)``.

    The estimate starts at ``x_before``; ``intervals`` sensor intervals of ``iters``
    iterations each run on the exact lengths of ``x_after`` (iteration ``k`` at time
    ``k T / N``). The lag is fitted as ``|e(t)| ≈ |e_0| exp(-t/τ)``; ``docs/theory.md#time-constant`` predicts
    ``τ = -T/(N ln ρ)`` for a per-step rate ``ρ``.
    """
    check_mechanism(geometry, validate=False)
    dim = int(np.shape(geometry.nominal)[-1])
    x_before = as_poses("x_before", x_before, width=dim)
    x_after = as_poses("x_after", x_after, x_before.dtype, width=dim)
    for name, v in (("x_before", x_before), ("x_after", x_after)):
        if not np.all(np.isfinite(np.asarray(v))):
            raise InputError(f"{name} must be finite, got {np.asarray(v).tolist()}")
    if x_before.shape != (dim,) or x_after.shape != (dim,):
        raise InputError(f"x_before and x_after must each be one pose of shape ({dim},), got "
                         f"{tuple(x_before.shape)} and {tuple(x_after.shape)}")
    T = positive("T", T, unit=" (s)")
    iters, intervals = count("iters", iters, minimum=1), count("intervals", intervals, minimum=1)
    # One iteration per simulated interval records every iterate (the Jacobian policies
    # "fixed" and "newton" do not depend on the interval count).
    if policy not in ("fixed", "newton"):
        raise InputError(f"step_response supports the policies 'fixed' and 'newton', got {policy!r}")
    traj = jnp.stack([x_before] + [x_after] * (intervals * iters))[:, None, :]
    run = simulate_tracking(geometry, traj, jax.random.key(0), policy=policy, iters=1)
    errors = np.concatenate([[float(_bounds.error_norm(geometry, x_after - x_before))], run.error[:, 0]])
    times = np.arange(errors.size) * T / iters
    floor = float(roundoff_floor(x_after[:, None])[0])
    below = np.flatnonzero(errors <= floor)
    k = int(below[0]) - 1 if below.size else errors.size - 1  # last iterate before the floor
    if k < 1:
        return StepResponse(errors, times, None, None, None, 0)
    slope = np.polyfit(times[: k + 1], np.log(errors[: k + 1]), 1)[0]
    rho_geo = (errors[k] / errors[0]) ** (1.0 / k)
    tau_rate = -T / (iters * math.log(rho_geo)) if 0 < rho_geo < 1 else None
    return StepResponse(errors, times, -1.0 / slope if slope < 0 else None, float(rho_geo), tau_rate, k)


@dataclasses.dataclass(frozen=True)
class TrackSettings:
    """Settings of :func:`track` (units mm, s).

    Attributes:
        trajectories: number of trajectories; duration: simulated time, s.
        iters: estimator iterations per interval ``N``.
        noise: standard deviation of the actuator noise, in the mechanism's actuator units
            (``actuator_units``: mm for rods, rad for the delta's motors); quantisation: the
            actuator step, in the same units (0: none).
        rho_target: ``ρ*`` of the design rule; seed: PRNG seed; motion: :class:`MotionSettings`.
        cert_budget: cell evaluations per certified bound (for ``K_cert``).
    """

    trajectories: int = 64
    duration: float = 0.1
    iters: int = 4
    noise: float = 0.0
    quantisation: float = 0.0
    rho_target: float = 0.5
    seed: int = 0
    motion: MotionSettings = MotionSettings()
    cert_budget: int = 131072

    def __post_init__(self):
        for name in ("trajectories", "iters", "cert_budget"):
            object.__setattr__(self, name, count(name, getattr(self, name), minimum=1))
        object.__setattr__(self, "seed", count("seed", self.seed))
        if not (math.isfinite(self.duration) and self.duration >= self.motion.T):
            raise InputError(f"duration must be at least one interval T = {self.motion.T} s, got {self.duration!r}")
        for name in ("noise", "quantisation"):
            non_negative(name, getattr(self, name), unit=" (actuator units; 0 for none)")
        if not 0 < self.rho_target < 1:
            raise InputError(f"rho_target must lie in (0, 1), got {self.rho_target!r}")

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.motion.T))


def _summary(run: TrackingRun, rho_target: float) -> dict:
    finite = run.finite.all(axis=0)
    err = np.where(np.isfinite(run.error), run.error, np.inf)
    counted = run.counted > 0
    ratios = run.ratio_max[counted & run.finite]
    series = err.max(axis=1)
    return {
        "error_max_mm": float(err.max()) if finite.all() else None,
        "error_rms_mm": float(np.sqrt(np.mean(err**2))) if finite.all() else None,
        "error_start_max_mm": float(np.nanmax(run.error_start)),
        "step_ratio_max": float(ratios.max()) if ratios.size else None,
        "step_ratio_median": float(np.median(ratios)) if ratios.size else None,
        "intervals_above_rho_target": int(np.count_nonzero(ratios > rho_target)),
        "intervals_counted": int(ratios.size),
        "nominal_distance_max_mm": float(run.nominal_distance.max()),
        "jump_max_mm": float(np.nanmax(run.jump)),
        "trajectories_nonfinite": int(np.count_nonzero(~finite)),
        "error_max_series_mm": [float(v) if np.isfinite(v) else None for v in series],
    }


def _unattainable_note(fn, *args, **kwargs):
    """``(value, None)``, or ``(None, note)`` where ``ρ*`` is unattainable (``ValueError``)."""
    try:
        return fn(*args, **kwargs), None
    except ValueError as err:
        return None, str(err)


def _step_cases_stylus(geometry, d, r_star, r_cert):
    nominal = np.asarray(geometry.nominal, np.float64)
    L = float(geometry.stylus_length)
    m0, w0 = 0.5 * (nominal[:3] + nominal[3:]), (nominal[3:] - nominal[:3]) / L
    side = np.cross(w0, [0.0, 0.0, 1.0]) if abs(w0[2]) < 0.9 else np.cross(w0, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, w0)
    for label, offset, policy in (("J at the true pose", 0.0, "fixed"), ("J at r* from it", r_star, "fixed"),
                                  ("J at r*_cert from it", r_cert, "fixed"), ("full Newton", 0.0, "newton")):
        # True pose after the jump: both end points `offset` from the nominal; before: centre d/√2 lower.
        x_after = np.asarray(pose_from_centre(m0 + offset * side, np.arctan2(w0[1], w0[0]), np.arcsin(w0[2]), L))
        x_before = x_after - np.concatenate([up, up]) * d / math.sqrt(2.0)
        yield label, offset, policy, x_after, x_before


def _step_cases_chart(geometry, d, r_cert):
    """The generic step responses: the true pose at metric distance ``offset`` from the
    nominal along the chart diagonal, the estimate ``d`` away (error norm) along the same ray."""
    nominal = jnp.asarray(geometry.nominal)
    dim = nominal.shape[-1]
    ray = jnp.ones((dim,), nominal.dtype)
    unit = ray / _bounds.error_norm(geometry, ray)
    cases = [("J at the true pose", 0.0, "fixed")]
    if r_cert is not None:
        cases.append(("J at r*_cert from it", r_cert, "fixed"))
    cases.append(("full Newton", 0.0, "newton"))
    for label, offset, policy in cases:
        x_after = nominal if offset == 0 else geometry.on_sphere(nominal, ray, offset)
        yield label, offset, policy, np.asarray(x_after), np.asarray(x_after - d * unit)


def check_settings(geometry, settings: TrackSettings) -> None:
    """``ValueError`` where :func:`track` would refuse ``settings`` for ``geometry`` after
    starting: a ``cert_budget`` below the first certified covering, and with Lemma constants a
    ``ρ*`` unattainable at ``d = 2 v T`` (no ``r*``)."""
    _numerical_bounds.check_budget(geometry, settings.cert_budget, "cert_budget")
    if _bounds.has_lemma_constants(geometry):
        _bounds.r_star(geometry, settings.rho_target, float(_bounds.initial_error(settings.motion.v, settings.motion.T)))


def track(geometry, settings: TrackSettings = TrackSettings()) -> dict:
    """Simulate real-time tracking under each Jacobian policy and summarise (JSON-ready ``dict``).

    Any mechanism. Policies: ``fixed`` (the nominal ``J_0``), ``refresh K`` with the design
    rule's ``K`` from the Lemmas (mechanisms with Lemma constants only) and ``K_cert`` from the
    certified bound (where ``ρ*`` is attainable), and ``newton``. For each: tracking error at
    the end of each interval (max, RMS), the largest per-step error ratio (counted above the
    round-off floor) against ``ρ*``, the largest distance of the true pose from the pose the
    Jacobian was taken at (against ``r*``), and the largest jump of the estimate in one
    iteration (smoothness). Step responses (a jump of ``d = 2vT``) with the Jacobian taken
    ``0``, ``r*`` (Lemmas) and ``r*_cert`` from the true pose, and with Newton: fitted lag
    against ``τ`` from the measured per-step rate and the guaranteed ``τ(ρ*)``.

    The result's ``r_star_mm`` and ``K_intervals`` are the Lemmas' rule (``None`` without
    Lemma constants); ``r_star_certified_mm``/``K_certified`` the certified rule and
    ``r_star_lipschitz_mm`` the generic closed-form rule (``None`` with a ``*_note`` where
    ``ρ*`` is unattainable).
    """
    stylus = _numerical_bounds.is_stylus(geometry)
    geometry = validate_geometry(geometry) if stylus else check_mechanism(geometry)
    lemmas = _bounds.has_lemma_constants(geometry)
    check_settings(geometry, settings)
    s, mo = settings, settings.motion
    d = float(_bounds.initial_error(mo.v, mo.T))
    notes = {}
    r_star = K = None
    if lemmas:
        r_star = float(_bounds.r_star(geometry, s.rho_target, d))
        K = int(_bounds.refresh_intervals(r_star, mo.v, mo.T))
    r_cert, notes["r_star_certified_note"] = _unattainable_note(
        _numerical_bounds.r_star_certified, geometry, s.rho_target, d, budget=s.cert_budget, tol=0.01)
    K_cert = None if r_cert is None else int(_bounds.refresh_intervals(r_cert, mo.v, mo.T))
    r_lip, notes["r_star_lipschitz_note"] = _unattainable_note(_bounds.r_star_lipschitz, geometry, s.rho_target, d)
    key = jax.random.key(s.seed)
    traj = random_trajectories(jax.random.fold_in(key, 0), geometry, s.trajectories, s.steps, mo)
    k_noise = jax.random.fold_in(key, 1)
    policies = {}
    rules = [("fixed nominal", "fixed", None, None)]
    if lemmas:
        rules.append((f"refresh K={K} (Lemmas)", "refresh", max(K, 1), r_star))
    if r_cert is not None:
        rules.append((f"refresh K_cert={K_cert} (certified)", "refresh", max(K_cert, 1), r_cert))
    rules.append(("full Newton", "newton", None, None))
    for name, policy, refresh, r_rule in rules:
        run = simulate_tracking(geometry, traj, k_noise, policy=policy, iters=s.iters, refresh=refresh,
                       noise=s.noise, quantisation=s.quantisation)
        policies[name] = {"policy": policy, "K": refresh, "r_rule_mm": r_rule, **_summary(run, s.rho_target)}

    tau_star = float(_bounds.time_constant(s.rho_target, mo.T, s.iters))
    cases = _step_cases_stylus(geometry, d, r_star, r_cert) if stylus else _step_cases_chart(geometry, d, r_cert)
    steps = []
    for label, offset, policy, x_after, x_before in cases:
        sr = step_response(geometry, jnp.asarray(x_before), jnp.asarray(x_after), T=mo.T, iters=s.iters, policy=policy)
        steps.append({"case": label, "offset_mm": offset, "tau_fit_s": sr.tau_fit, "tau_rate_s": sr.tau_rate,
                      "rho_geo": sr.rho_geo, "iterations_counted": sr.counted,
                      "tau_guaranteed_s": tau_star if policy == "fixed" else None})
    distance = theorem_distance(traj, geometry.nominal) if stylus else geometry.distance(traj, geometry.nominal)
    return {
        "mechanism": _bounds.mechanism_name(geometry),
        "has_lemma_constants": lemmas,
        "geometry_is_default": is_default_geometry(geometry),
        "v_mm_per_s": mo.v, "T_s": mo.T, "d_mm": d, "vT_mm": mo.v * mo.T, "iters": s.iters,
        "trajectories": s.trajectories, "duration_s": s.duration, "intervals": s.steps,
        "noise": s.noise, "quantisation": s.quantisation, "actuator_unit": actuator_unit(geometry),
        "actuators": int(np.shape(geometry.nominal)[-1]), "seed": s.seed,
        "motion": dataclasses.asdict(mo),
        "rho_target": s.rho_target, "r_star_mm": r_star, "K_intervals": K,
        "r_star_certified_mm": r_cert, "K_certified": K_cert, "r_star_lipschitz_mm": r_lip,
        **{k: v for k, v in notes.items() if v is not None},
        "tau_guaranteed_s": tau_star,
        "trajectory_distance_max_mm": float(jnp.max(distance)),
        "policies": policies,
        "step_response": steps,
    }


def actuator_unit(geometry) -> str:
    """The unit of the mechanism's actuator coordinates (``"mm"``, ``"rad"``), or
    ``"actuator units"`` where they differ."""
    units = set(getattr(geometry, "actuator_units", ("mm",)))
    return units.pop() if len(units) == 1 else "actuator units"


def format_table(result: dict) -> str:
    """The comparison table that ``hapjax track`` prints."""

    def f(x, w=10, p=3):
        return f"{'n/a':>{w}}" if x is None else f"{x:>{w}.{p}g}"

    noisy = result["noise"] > 0 or result["quantisation"] > 0
    unit = result["actuator_unit"]
    lines = [
        f"{result['trajectories']} trajectories x {result['intervals']} intervals (T = {result['T_s'] * 1e3:g} ms, "
        f"end-point speed <= {result['v_mm_per_s']:g} mm/s), N = {result['iters']} iterations per interval, "
        f"actuator noise {result['noise']:g} {unit}, quantisation {result['quantisation']:g} {unit}",
        f"rule: rho* = {result['rho_target']:g}, r* = {f(result['r_star_mm'], 0, 4)} mm (K = {result['K_intervals']}), "
        f"r*_cert = {f(result['r_star_certified_mm'], 0, 4)} mm (K_cert = {result['K_certified']}); trajectories reach "
        f"{result['trajectory_distance_max_mm']:.3g} mm from the nominal",
        "",
        f"{'policy':<34}{'err max':>10}{'err rms':>10}{'ratio max':>10}{'>rho*':>7}{'J dist':>10}{'jump max':>10}",
        f"{'':<34}{'(mm)':>10}{'(mm)':>10}{'':>10}{'':>7}{'(mm)':>10}{'(mm)':>10}",
    ]
    for name, p in result["policies"].items():
        lines.append(f"{name:<34}{f(p['error_max_mm'])}{f(p['error_rms_mm'])}{f(p['step_ratio_max'])}"
                     f"{p['intervals_above_rho_target']:>7}{f(p['nominal_distance_max_mm'])}{f(p['jump_max_mm'])}")
    if noisy:
        lines.append("(noisy actuators: ratios counted only while the error is 10x above the measurement floor "
                     f"sigma(J0^-1) sqrt({result['actuators']}) (3 noise + q/2); below it the estimate follows the "
                     "measured, not the true, pose)")
    lines += ["", f"step response to a jump of d = {result['d_mm']:g} mm: fitted lag vs tau from the measured rate "
                  f"(guaranteed tau(rho*) = {result['tau_guaranteed_s'] * 1e6:.4g} us)",
              f"{'case':<24}{'tau fit (us)':>14}{'tau rate (us)':>15}{'rate/step':>11}"]
    for st in result["step_response"]:
        tf = None if st["tau_fit_s"] is None else st["tau_fit_s"] * 1e6
        tr = None if st["tau_rate_s"] is None else st["tau_rate_s"] * 1e6
        lines.append(f"{st['case']:<24}{f(tf, 14, 4)}{f(tr, 15, 4)}{f(st['rho_geo'], 11, 3)}")
    return "\n".join(lines)
