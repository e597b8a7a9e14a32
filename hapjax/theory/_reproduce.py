"""Reproduction of the paper's Section 3 for any mechanism (``docs/theory.md#design-rules``,
``docs/certified.md``): guaranteed, certified, sampled and measured contraction rates against
the radius, and the Jacobian-refresh design rule. The Lemmas' rows and rule appear where the
mechanism has Lemma constants (the stylus); the generic, certified, sampled and measured ones
for every mechanism.

:func:`reproduce` computes a JSON-ready ``dict``; :func:`write_outputs` writes
``reproduce.json`` and ``figure5.png``. The command line is ``hapjax reproduce``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import _files
from .._checks import count
from .._errors import InputError
from ..plots import _plots
from ..theory import _bounds

from ..theory import _numerical_bounds
from ..estimator._contraction import measure_contraction
from ..mechanisms import _io
from ..mechanisms._base import check_mechanism
from ..mechanisms._stylus import default_geometry, geometry_to_dict, validate_geometry
from ..mechanisms._workspace import random_directions, sample_ball

#: Radii of the table and the figure, mm (the paper's example is r = 6).
DEFAULT_RADII_MM = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0, 40.0)

# Jitted once per module: called eagerly these re-trace (and recompile) on every call.
_measure = jax.jit(measure_contraction, static_argnames="iters")
_worst = jax.jit(_bounds.worst_linear_direction)


@functools.partial(jax.jit, static_argnames="n")
def _directions(mechanism, key, d, n: int):
    """``n`` chart errors ``e = d W^{-1} u`` with ``u`` uniform on the unit sphere: uniform on
    the sphere ``|W e| = d`` of the error norm (``W = I`` without ``error_weights``)."""
    dim = mechanism.nominal.shape[-1]
    z = jax.random.normal(key, (n, dim), mechanism.nominal.dtype)
    e = d * z / jnp.linalg.norm(z, axis=-1, keepdims=True)
    w = _bounds._weights(mechanism, e.dtype)
    return e if w is None else e / w


@dataclasses.dataclass(frozen=True)
class ReproduceSettings:
    """Settings of :func:`reproduce` (units: mm, s).

    Attributes:
        v: greatest end-point speed, mm/s; T: sensor interval, s.
        d: initial error per interval, mm; ``None``: the design rule's ``2 v T``.
        rho_target: ``ρ*``, the desired per-iteration contraction.
        samples: poses per radius for the measured rates (each run with a random error
            direction and with the worst linear direction, so ``2 * samples`` runs).
        iters: estimator iterations per run ``N``.
        seed: PRNG seed; radii: the table's radii, mm.
        cert_budget: cell evaluations per certified bound; r_star_tol: mm, the certified
            radius search's resolution.
        sampled: keyword arguments of :func:`hapjax.bounds.delta_sampled`.
    """

    v: float = 2000.0
    T: float = 0.25e-3
    d: Optional[float] = None
    rho_target: float = 0.5
    samples: int = 4096
    iters: int = 8
    seed: int = 0
    radii: tuple = DEFAULT_RADII_MM
    cert_budget: int = _numerical_bounds.DEFAULT_BUDGET
    r_star_tol: float = 0.01
    sampled: tuple = (("samples", 16384), ("starts", 64), ("steps", 200))

    def __post_init__(self):
        for name in ("v", "T", "rho_target", "r_star_tol"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise InputError(f"{name} must be a positive number, got {val!r}")
        if self.d is not None and not (math.isfinite(self.d) and self.d > 0):
            raise InputError(f"d must be a positive length in mm, got {self.d!r}")
        if not self.rho_target < 1:
            raise InputError(f"rho_target must be below 1, got {self.rho_target!r}")
        for name in ("samples", "iters", "cert_budget"):
            val = getattr(self, name)
            object.__setattr__(self, name, count(name, val, minimum=1))
        radii = tuple(float(r) for r in self.radii)
        if not radii or min(radii) <= 0 or not all(map(math.isfinite, radii)):
            raise InputError(f"radii must be positive finite lengths in mm, got {self.radii!r}")
        object.__setattr__(self, "radii", tuple(sorted(set(radii))))
        known = ("samples", "starts", "steps", "learning_rate")  # delta_sampled's keywords
        try:
            sampled = dict(self.sampled)
        except (TypeError, ValueError):
            raise InputError(f"sampled must be (name, value) pairs of {', '.join(known)}, got {self.sampled!r}") from None
        bad = [k for k in sampled if k not in known]
        if bad:
            raise InputError(f"unknown sampled setting {bad[0]!r}; known: {', '.join(known)}")

    @property
    def initial_error(self) -> float:
        return float(_bounds.initial_error(self.v, self.T)) if self.d is None else float(self.d)


def check_settings(geometry, settings: ReproduceSettings) -> None:
    """``ValueError`` unless every radius of ``settings`` is within the assumptions of the
    bounds :func:`reproduce` evaluates for ``geometry`` (for the stylus ``r < min_i l_i0``
    and ``r < L/sqrt(2)``) and, with Lemma constants, ``ρ*`` is attainable at ``d`` (the
    Lemmas' ``r*`` exists), so that these are refused before anything is computed."""
    _numerical_bounds._check_r(geometry, max(settings.radii), None)
    _numerical_bounds.check_budget(geometry, settings.cert_budget, "cert_budget")
    if _bounds.has_lemma_constants(geometry):
        _bounds.r_star(geometry, settings.rho_target, settings.initial_error)


def is_default_geometry(geometry) -> bool:
    """Whether ``geometry`` equals its mechanism's default (:func:`hapjax.default_geometry`
    of its name, to 1e-9 in every leaf)."""
    if _numerical_bounds.is_stylus(geometry):
        ref = default_geometry()
    else:
        try:
            ref = _io.default_geometry(_bounds.mechanism_name(geometry))
        except (KeyError, ValueError):
            return False
        if type(ref) is not type(geometry):
            return False
    return all(np.shape(a) == np.shape(b) for a, b in zip(jax.tree_util.tree_leaves(geometry),
                                                           jax.tree_util.tree_leaves(ref))) and all(
        np.allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0.0, atol=1e-9)
        for a, b in zip(jax.tree_util.tree_leaves(geometry), jax.tree_util.tree_leaves(ref))
    )


def _finite(x) -> Optional[float]:
    x = float(x)
    return x if math.isfinite(x) else None


def measured_rates(geometry, r: float, d: float, samples: int, iters: int, key) -> dict:
    """Measured per-sample contraction ``ρ̂ = max_k ρ_k`` (``docs/theory.md#measured-contraction``)
    on the ball of radius ``r``, any mechanism.

    ``samples`` poses of the ball (:func:`hapjax.sample_ball`), each run twice: initial error
    of size ``d`` (in the error norm) in a random direction and in the worst linear
    direction. Only runs with at least one step above the round-off floor give a ``ρ̂`` (no
    ratio of round-off is reported).

    Returns:
        ``{"max", "median", "geo_median", "runs", "counted", "diverged"}``; ``max``/``median``
        are ``None`` when no run was counted.
    """
    k_pose, k_dir = jax.random.split(key)
    dtype = geometry.nominal.dtype
    x = sample_ball(k_pose, geometry.nominal, jnp.asarray(r, dtype), samples, mechanism=geometry)  # jitted inside
    if _numerical_bounds.is_stylus(geometry):
        e_rand = random_directions(k_dir, (samples,), d, x.dtype)
        measure = _measure
    else:
        e_rand = _directions(geometry, k_dir, jnp.asarray(d, dtype), samples)
        measure = measure_contraction
    e = jnp.concatenate([e_rand, _worst(geometry, x, jnp.asarray(d, x.dtype))])
    c = measure(geometry, jnp.concatenate([x, x]), e, iters=iters)
    counted = np.asarray(c.counted) > 0
    rho_hat = np.asarray(c.rho_max)[counted]
    geo = np.asarray(c.rho_geo)[counted]
    return {
        "max": _finite(rho_hat.max()) if rho_hat.size else None,
        "median": _finite(np.median(rho_hat)) if rho_hat.size else None,
        "geo_median": _finite(np.median(geo)) if geo.size else None,
        "runs": int(counted.size),
        "counted": int(counted.sum()),
        "diverged": int(np.count_nonzero(np.asarray(c.diverged))),
    }


def _attainable(fn, *args, **kwargs):
    """``(value, None)``, or ``(None, note)`` where ``ρ*`` is unattainable (``ValueError``)."""
    try:
        return fn(*args, **kwargs), None
    except ValueError as err:
        return None, str(err)


def reproduce(geometry=None, settings: ReproduceSettings = ReproduceSettings(),
              progress: Optional[Callable[[dict], None]] = None) -> dict:
    """Reproduce the paper's Section 3 for ``geometry``, any mechanism (default:
    :func:`hapjax.default_geometry`, the stylus).

    For every radius: the generic ``δ_lip``, ``ε_lip`` and ``ρ_lip = δ_lip + ε_lip``
    (``docs/theory.md#generic-bounds``); where the mechanism has Lemma constants, Lemma 1's
    ``δ`` and the Theorem's ``ρ = δ + ε``; the sampled ``δ_num`` (largest ``σ(E)`` at any ball
    pose evaluated: random samples, gradient ascent, and the certified covering's in-ball cell
    centres) and certified ``δ_cert`` with ``ρ_cert = δ_cert + ε``, where ``ε`` is Lemma 2's
    where the mechanism has it and ``ε_lip`` otherwise; the measured worst and median ``ρ̂``.
    Then the design rules (``d``; ``r*``, ``K`` of the Lemmas; ``r*_cert``, ``K_cert``;
    ``r*_lip``, ``K_lip``), the time constant ``τ`` at ``ρ*`` and the factor by which the
    guarantee overstates the measured rate on the ball of radius ``r*`` (the Lemmas' rule,
    or the certified one without Lemma constants). ``progress`` is called with each
    finished row.

    Returns:
        A JSON-ready ``dict`` (no NaN: undefined values are ``None`` with a ``*_note``). Each
        of ``rows`` holds ``r_mm``; ``epsilon`` (the ``ε`` of the certified and sampled
        rates); ``delta_lipschitz``, ``epsilon_lipschitz``, ``rho_lipschitz``; with Lemma
        constants ``delta_analytic`` and ``rho_analytic``; ``delta_sampled`` and
        ``rho_sampled = δ_num + ε`` (estimates, not bounds); ``delta_certified``,
        ``rho_certified`` and the covering's largest cell radius ``certified_h_max_mm``;
        ``rho_empirical_max``/``_median`` over the counted runs; ``samples`` (counted runs),
        ``poses`` (the settings' ``samples``: two runs each), ``runs`` and ``diverged`` (runs whose error grew). ``r_star_mm`` and ``K_intervals``
        are present with Lemma constants only.
    """
    geometry = default_geometry() if geometry is None else geometry
    stylus = _numerical_bounds.is_stylus(geometry)
    geometry = validate_geometry(geometry) if stylus else check_mechanism(geometry)
    lemmas = _bounds.has_lemma_constants(geometry)
    name = _bounds.mechanism_name(geometry)
    s = settings
    check_settings(geometry, s)
    d = s.initial_error
    key = jax.random.key(s.seed)
    timing = {}
    notes = {}
    t0 = time.perf_counter()

    if lemmas:
        r_star = float(_bounds.r_star(geometry, s.rho_target, d))
        K = int(_bounds.refresh_intervals(r_star, s.v, s.T))
    t = time.perf_counter()
    r_cert, notes["r_star_certified_note"] = _attainable(
        _numerical_bounds.r_star_certified, geometry, s.rho_target, d, budget=s.cert_budget, tol=s.r_star_tol)
    K_cert = None if r_cert is None else int(_bounds.refresh_intervals(r_cert, s.v, s.T))
    timing["r_star_certified_s"] = time.perf_counter() - t
    r_lip, notes["r_star_lipschitz_note"] = _attainable(_bounds.r_star_lipschitz, geometry, s.rho_target, d)
    K_lip = None if r_lip is None else int(_bounds.refresh_intervals(r_lip, s.v, s.T))

    rows = []
    t_num = t_cert = t_meas = 0.0
    for i, r in enumerate(s.radii):
        k_row = jax.random.fold_in(key, i)
        row = {"r_mm": r}
        if lemmas:
            delta_a = float(_bounds.delta(geometry, r))
        eps = _bounds.epsilon_bound(geometry, r, d)
        d_lip, e_lip = _bounds.delta_lipschitz(geometry, r), _bounds.epsilon_lipschitz(geometry, r, d)
        t = time.perf_counter()
        cert = _numerical_bounds.delta_certified(geometry, r, budget=s.cert_budget)
        t_cert += time.perf_counter() - t
        t = time.perf_counter()
        num = max(float(_numerical_bounds.delta_sampled(geometry, r, jax.random.fold_in(k_row, 0), **dict(s.sampled))),
                  cert.lower)
        t_num += time.perf_counter() - t
        t = time.perf_counter()
        meas = measured_rates(geometry, r, d, s.samples, s.iters, jax.random.fold_in(k_row, 1))
        t_meas += time.perf_counter() - t
        if lemmas:
            row.update(delta_analytic=delta_a, epsilon=eps, rho_analytic=delta_a + eps)
        else:
            row.update(epsilon=eps)
        row.update({
            "delta_lipschitz": d_lip,
            "epsilon_lipschitz": e_lip,
            "rho_lipschitz": d_lip + e_lip,
            "delta_sampled": num,
            "rho_sampled": num + eps,
            "delta_certified": cert.value,
            "rho_certified": cert.value + eps,
            "certified_h_max_mm": cert.h_max,
            "rho_empirical_max": meas["max"],
            "rho_empirical_median": meas["median"],
            "samples": meas["counted"],
            "poses": meas["runs"] // 2,  # --samples: each pose runs twice (a random and the worst direction)
            "runs": meas["runs"],
            "diverged": meas["diverged"],
        })
        if meas["max"] is None:
            row["rho_empirical_note"] = "no run had a step above the round-off floor"
        rows.append(row)
        if progress is not None:
            progress(row)
    timing.update(delta_sampled_s=t_num, delta_certified_s=t_cert, measured_s=t_meas)

    # The guarantee against the measured rate on the ball of the design rule's radius.
    if lemmas:
        r_rule, bound = r_star, "lemmas"
        rho_at = float(_bounds.rho(geometry, r_star, d))
    elif r_cert is not None:
        r_rule, bound = r_cert, "certified"
        rho_at = _numerical_bounds.rho_certified(geometry, r_cert, d, budget=s.cert_budget)
    else:
        r_rule = None
    if r_rule is None:
        ratio = {"r_mm": None, "note": "rho_target is unattainable: no guaranteed radius"}
    else:
        at_r_star = measured_rates(geometry, r_rule, d, s.samples, s.iters, jax.random.fold_in(key, 10**6))
        ratio = {"r_mm": r_rule, "rho_analytic": rho_at, "rho_empirical_max": at_r_star["max"],
                 "rho_empirical_median": at_r_star["median"], "samples": at_r_star["counted"]}
        if not lemmas:
            ratio["bound"] = bound
        for label, key_ in (("worst", "max"), ("median", "median")):
            m = at_r_star[key_]
            ratio[label] = rho_at / m if m else None
            if not m:
                ratio[f"{label}_note"] = "measured rate undefined or zero on this ball (no counted step)"

    default = is_default_geometry(geometry)
    if stylus:
        note = "the reconstructed default geometry (not the paper's published device)" if default else "a user geometry"
    else:
        note = f"the default {name} mechanism" if default else f"a user {name} mechanism"
    result = {
        "mechanism": name,
        "has_lemma_constants": lemmas,
        "geometry": geometry_to_dict(geometry) if stylus else geometry.to_dict(),
        "geometry_is_default": default,
        "geometry_note": note,
        "v_mm_per_s": s.v,
        "T_s": s.T,
        "d_mm": d,
        "rho_target": s.rho_target,
        "iters": s.iters,
        "seed": s.seed,
        "sigma_J0inv": float(_bounds.sigma_jinv(geometry)),
    }
    if _bounds.error_weights(geometry) is not None:
        result["error_weights"] = _bounds.error_weights(geometry).tolist()
        result["sigma_WJ0inv"] = float(_bounds.sigma_weighted_jinv(geometry))
    if lemmas:
        result.update(r_star_mm=r_star, K_intervals=K)
    result.update({
        "r_star_certified_mm": r_cert,
        "K_certified": K_cert,
        "r_star_lipschitz_mm": r_lip,
        "K_lipschitz": K_lip,
        **{k: v for k, v in notes.items() if v is not None},
        "rho_target_per_interval": s.rho_target ** s.iters,
        "tau_s": float(_bounds.time_constant(s.rho_target, s.T, s.iters)),
        "guaranteed_over_measured": ratio,
        "rows": rows,
        "timing_s": {**timing, "total_s": time.perf_counter() - t0},
    })
    return result


def to_json(obj):
    """``obj`` with every non-finite float replaced by ``None`` (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def format_table(result: dict) -> str:
    """The readable summary that ``hapjax reproduce`` prints. Without Lemma constants the
    closed-form columns are the generic ``δ_lip``, ``ρ_lip`` and the Lemmas' rule is absent."""

    def f(x, w=9, p=4):
        return f"{'n/a':>{w}}" if x is None else f"{x:>{w}.{p}g}"

    lemmas = result.get("has_lemma_constants", True)
    delta_key, rho_key = ("delta_analytic", "rho_analytic") if lemmas else ("delta_lipschitz", "rho_lipschitz")
    lines = [
        f"geometry: {result['geometry_note']}",
        f"v = {result['v_mm_per_s']:g} mm/s, T = {result['T_s']:g} s, d = 2vT = {result['d_mm']:g} mm, "
        f"rho* = {result['rho_target']:g}, N = {result['iters']} iterations, sigma(J0^-1) = {result['sigma_J0inv']:.5g}",
        "",
        f"{'r (mm)':>7} {'delta' if lemmas else 'd_lip':>9} {'eps':>9} {'rho' if lemmas else 'rho_lip':>9} "
        f"{'d_num':>9} {'d_cert':>9} {'rho_cert':>9} {'meas max':>9} {'meas med':>9} {'runs':>6}",
    ]
    for row in result["rows"]:
        lines.append(
            f"{row['r_mm']:>7g} {f(row[delta_key])} {f(row['epsilon'])} {f(row[rho_key])} "
            f"{f(row['delta_sampled'])} {f(row['delta_certified'])} {f(row['rho_certified'])} "
            f"{f(row['rho_empirical_max'])} {f(row['rho_empirical_median'])} {row['samples']:>6}"
        )
    g = result["guaranteed_over_measured"]
    lines.append("")
    if lemmas:
        lines.append(f"design rule (Lemmas):    r* = {result['r_star_mm']:.4f} mm, refresh every K = {result['K_intervals']} "
                     "intervals")
    else:
        lines.append(f"design rule (Lipschitz): r*_lip = {f(result['r_star_lipschitz_mm'], 0)} mm, "
                     f"K_lip = {result['K_lipschitz']}")
    r_cert = result["r_star_certified_mm"]
    lines.append(f"design rule (certified): r*_cert = {'n/a' if r_cert is None else format(r_cert, '.4f')} mm, "
                 f"K_cert = {result['K_certified']}")
    lines.append(f"time constant at rho*:   tau = {result['tau_s'] * 1e6:.4g} us (rho*^N = "
                 f"{result['rho_target_per_interval']:.3g} per interval)")
    if g.get("r_mm") is None:
        lines.append(f"guaranteed / measured: {g.get('note', 'n/a')}")
    else:
        lines.append(f"guaranteed / measured on the ball r* = {g['r_mm']:.4g} mm: worst x{f(g['worst'], 0, 3)}, "
                     f"median x{f(g['median'], 0, 3)}")
    return "\n".join(lines)


_PLOTTED = ("rho_analytic", "rho_lipschitz", "rho_certified", "rho_sampled", "rho_empirical_max", "rho_empirical_median")


def plottable(result: dict) -> bool:
    """Whether any rate of ``result`` is a finite positive number (Figure 5's log axes need
    one; with a huge ``d`` every rate can be undefined)."""
    return any(isinstance(v, (int, float)) and math.isfinite(v) and v > 0
               for row in result["rows"] for v in (row.get(k) for k in _PLOTTED))


def plot_figure5(result: dict, path: str) -> bool:
    """Figure 5: rates against ``r``. Returns ``False`` (and writes nothing) without matplotlib
    or without a rate to plot (:func:`plottable`). Without Lemma constants the closed-form
    line and radius are the generic ``ρ_lip`` and ``r*_lip`` (undefined radii are drawn as NaN)."""
    from ..plots import _plot_theory

    if not plottable(result):
        return False
    if not result.get("has_lemma_constants", True):
        nan = float("nan")
        result = dict(result, rows=[dict(row, rho_analytic=row["rho_lipschitz"]) for row in result["rows"]],
                      r_star_mm=nan if result["r_star_lipschitz_mm"] is None else result["r_star_lipschitz_mm"],
                      r_star_certified_mm=nan if result["r_star_certified_mm"] is None else result["r_star_certified_mm"])
    return _plot_theory.plot_rates(result, path)


def write_outputs(result: dict, out_dir: str) -> dict:
    """Write ``out_dir/reproduce.json`` and ``out_dir/figure5.png``; returns their paths
    (``figure`` is ``None`` when matplotlib is missing or no rate is defined, :func:`plottable`)."""
    os.makedirs(out_dir, exist_ok=True)
    json_path = os.path.join(out_dir, "reproduce.json")
    _files.write_json(json_path, to_json(result))  # atomically, through a unique temporary file
    fig_path = os.path.join(out_dir, "figure5.png")
    if _plots.pyplot() is None or not plottable(result):
        return {"json": json_path, "figure": None}
    with _files.staged(fig_path, ".png") as tmp:
        plot_figure5(result, tmp)
    return {"json": json_path, "figure": fig_path}
