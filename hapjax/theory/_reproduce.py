"""Reproduction of the paper's Section 3 (MATH.md §5-7): guaranteed, certified, sampled and
measured contraction rates against the radius, and the Jacobian-refresh design rule.

:func:`reproduce` computes a JSON-ready ``dict``; :func:`write_outputs` writes
``reproduce.json`` and ``figure5.png``. The command line is ``hapjax reproduce``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..theory import _bounds

from ..theory import _numerical_bounds
from ..estimator._contraction import measure_contraction
from ..mechanisms._stylus import default_geometry, geometry_to_dict, validate_geometry
from ..mechanisms._workspace import random_directions, sample_ball

#: Radii of the table and the figure, mm (MATH.md §5 uses r = 6 as its example).
DEFAULT_RADII_MM = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0, 40.0)

# Jitted once per module: called eagerly these re-trace (and recompile) on every call.
_sample_ball = jax.jit(sample_ball, static_argnums=3)
_measure = jax.jit(measure_contraction, static_argnames="iters")
_worst = jax.jit(_bounds.worst_linear_direction)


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
                raise ValueError(f"{name} must be a positive number, got {val!r}")
        if self.d is not None and not (math.isfinite(self.d) and self.d > 0):
            raise ValueError(f"d must be a positive length in mm, got {self.d!r}")
        if not self.rho_target < 1:
            raise ValueError(f"rho_target must be below 1, got {self.rho_target!r}")
        for name in ("samples", "iters", "cert_budget"):
            val = getattr(self, name)
            if not isinstance(val, int) or isinstance(val, bool) or val < 1:
                raise ValueError(f"{name} must be a positive integer, got {val!r}")
        radii = tuple(float(r) for r in self.radii)
        if not radii or min(radii) <= 0 or not all(map(math.isfinite, radii)):
            raise ValueError(f"radii must be positive finite lengths in mm, got {self.radii!r}")
        object.__setattr__(self, "radii", tuple(sorted(set(radii))))

    @property
    def initial_error(self) -> float:
        return float(_bounds.initial_error(self.v, self.T)) if self.d is None else float(self.d)


def is_default_geometry(geometry) -> bool:
    """Whether ``geometry`` equals :func:`hapjax.default_geometry` (to 1e-9 mm)."""
    ref = default_geometry()
    return all(
        np.allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0.0, atol=1e-9)
        for a, b in zip(jax.tree_util.tree_leaves(geometry), jax.tree_util.tree_leaves(ref))
    )


def _finite(x) -> Optional[float]:
    x = float(x)
    return x if math.isfinite(x) else None


def measured_rates(geometry, r: float, d: float, samples: int, iters: int, key) -> dict:
    """Measured per-sample contraction ``ρ̂ = max_k ρ_k`` (MATH.md §7) on the ball of radius ``r``.

    ``samples`` poses from :func:`hapjax.sample_ball`, each run twice: initial error of size
    ``d`` in a random direction and in the worst linear direction. Only runs with at least
    one step above the round-off floor give a ``ρ̂`` (no ratio of round-off is reported).

    Returns:
        ``{"max", "median", "geo_median", "runs", "counted", "diverged"}``; ``max``/``median``
        are ``None`` when no run was counted.
    """
    k_pose, k_dir = jax.random.split(key)
    x = _sample_ball(k_pose, geometry.nominal, jnp.asarray(r, geometry.nominal.dtype), samples)
    e = jnp.concatenate([random_directions(k_dir, (samples,), d, x.dtype), _worst(geometry, x, jnp.asarray(d, x.dtype))])
    c = _measure(geometry, jnp.concatenate([x, x]), e, iters=iters)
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


def reproduce(geometry=None, settings: ReproduceSettings = ReproduceSettings(),
              progress: Optional[Callable[[dict], None]] = None) -> dict:
    """Reproduce the paper's Section 3 for ``geometry`` (default: :func:`hapjax.default_geometry`).

    For every radius: Lemma 1's ``δ``, Lemma 2's ``ε``, the Theorem's ``ρ = δ + ε``; the
    sampled ``δ_num`` (largest ``σ(E)`` at any ball pose evaluated: random samples, gradient
    ascent, and the certified covering's in-ball cell centres) and certified ``δ_cert`` with
    ``ρ_cert = δ_cert + ε``; the measured worst and median ``ρ̂``. Then the design rule
    (``d``, ``r*``, ``K``; ``r*_cert``, ``K_cert``), the time constant ``τ`` at ``ρ*`` and
    the factor by which the guarantee overstates the measured rate on the ball of radius
    ``r*``. ``progress`` is called with each finished row.

    Returns:
        A JSON-ready ``dict`` (no NaN: undefined values are ``None`` with a ``*_note``). Each
        of ``rows`` holds ``r_mm``; ``delta_analytic``, ``epsilon``, ``rho_analytic``;
        ``delta_sampled`` and ``rho_sampled = δ_num + ε`` (estimates, not bounds);
        ``delta_certified``, ``rho_certified`` and the covering's largest cell radius
        ``certified_h_max_mm``; ``rho_empirical_max``/``_median`` over the counted runs;
        ``samples`` (counted runs), ``runs`` and ``diverged`` (runs whose error grew).
    """
    geometry = validate_geometry(default_geometry() if geometry is None else geometry)
    s = settings
    d = s.initial_error
    key = jax.random.key(s.seed)
    timing = {}
    t0 = time.perf_counter()

    r_star = float(_bounds.r_star(geometry, s.rho_target, d))
    K = int(_bounds.refresh_intervals(r_star, s.v, s.T))
    t = time.perf_counter()
    r_cert = _numerical_bounds.r_star_certified(geometry, s.rho_target, d, budget=s.cert_budget, tol=s.r_star_tol)
    K_cert = int(_bounds.refresh_intervals(r_cert, s.v, s.T))
    timing["r_star_certified_s"] = time.perf_counter() - t

    rows = []
    t_num = t_cert = t_meas = 0.0
    for i, r in enumerate(s.radii):
        k_row = jax.random.fold_in(key, i)
        delta_a = float(_bounds.delta(geometry, r))
        eps = float(_bounds.epsilon(geometry, r, d))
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
        row = {
            "r_mm": r,
            "delta_analytic": delta_a,
            "epsilon": eps,
            "rho_analytic": delta_a + eps,
            "delta_sampled": num,
            "rho_sampled": num + eps,
            "delta_certified": cert.value,
            "rho_certified": cert.value + eps,
            "certified_h_max_mm": cert.h_max,
            "rho_empirical_max": meas["max"],
            "rho_empirical_median": meas["median"],
            "samples": meas["counted"],
            "runs": meas["runs"],
            "diverged": meas["diverged"],
        }
        if meas["max"] is None:
            row["rho_empirical_note"] = "no run had a step above the round-off floor"
        rows.append(row)
        if progress is not None:
            progress(row)
    timing.update(delta_sampled_s=t_num, delta_certified_s=t_cert, measured_s=t_meas)

    at_r_star = measured_rates(geometry, r_star, d, s.samples, s.iters, jax.random.fold_in(key, 10**6))
    rho_at = float(_bounds.rho(geometry, r_star, d))
    ratio = {"r_mm": r_star, "rho_analytic": rho_at, "rho_empirical_max": at_r_star["max"],
             "rho_empirical_median": at_r_star["median"], "samples": at_r_star["counted"]}
    for name, key_ in (("worst", "max"), ("median", "median")):
        m = at_r_star[key_]
        ratio[name] = rho_at / m if m else None
        if not m:
            ratio[f"{name}_note"] = "measured rate undefined or zero on this ball (no counted step)"

    result = {
        "geometry": geometry_to_dict(geometry),
        "geometry_is_default": is_default_geometry(geometry),
        "geometry_note": ("the reconstructed default geometry (not the paper's published device)"
                          if is_default_geometry(geometry) else "a user geometry"),
        "v_mm_per_s": s.v,
        "T_s": s.T,
        "d_mm": d,
        "rho_target": s.rho_target,
        "iters": s.iters,
        "seed": s.seed,
        "sigma_J0inv": float(_bounds.sigma_jinv(geometry)),
        "r_star_mm": r_star,
        "K_intervals": K,
        "r_star_certified_mm": r_cert,
        "K_certified": K_cert,
        "rho_target_per_interval": s.rho_target ** s.iters,
        "tau_s": float(_bounds.time_constant(s.rho_target, s.T, s.iters)),
        "guaranteed_over_measured": ratio,
        "rows": rows,
        "timing_s": {**timing, "total_s": time.perf_counter() - t0},
    }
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
    """The readable summary that ``hapjax reproduce`` prints."""

    def f(x, w=9, p=4):
        return f"{'n/a':>{w}}" if x is None else f"{x:>{w}.{p}g}"

    lines = [
        f"geometry: {result['geometry_note']}",
        f"v = {result['v_mm_per_s']:g} mm/s, T = {result['T_s']:g} s, d = 2vT = {result['d_mm']:g} mm, "
        f"rho* = {result['rho_target']:g}, N = {result['iters']} iterations, sigma(J0^-1) = {result['sigma_J0inv']:.5g}",
        "",
        f"{'r (mm)':>7} {'delta':>9} {'eps':>9} {'rho':>9} {'d_num':>9} {'d_cert':>9} {'rho_cert':>9} "
        f"{'meas max':>9} {'meas med':>9} {'runs':>6}",
    ]
    for row in result["rows"]:
        lines.append(
            f"{row['r_mm']:>7g} {f(row['delta_analytic'])} {f(row['epsilon'])} {f(row['rho_analytic'])} "
            f"{f(row['delta_sampled'])} {f(row['delta_certified'])} {f(row['rho_certified'])} "
            f"{f(row['rho_empirical_max'])} {f(row['rho_empirical_median'])} {row['samples']:>6}"
        )
    g = result["guaranteed_over_measured"]
    lines += [
        "",
        f"design rule (Lemmas):    r* = {result['r_star_mm']:.4f} mm, refresh every K = {result['K_intervals']} intervals",
        f"design rule (certified): r*_cert = {result['r_star_certified_mm']:.4f} mm, K_cert = {result['K_certified']}",
        f"time constant at rho*:   tau = {result['tau_s'] * 1e6:.4g} us (rho*^N = {result['rho_target_per_interval']:.3g} per interval)",
        f"guaranteed / measured on the ball r* = {g['r_mm']:.4g} mm: worst x{f(g['worst'], 0, 3)}, median x{f(g['median'], 0, 3)}",
    ]
    return "\n".join(lines)


def plot_figure5(result: dict, path: str) -> bool:
    """Figure 5: rates against ``r``. Returns ``False`` (and writes nothing) without matplotlib."""
    from ..plots import _plot_theory

    return _plot_theory.plot_rates(result, path)


def write_outputs(result: dict, out_dir: str) -> dict:
    """Write ``out_dir/reproduce.json`` and ``out_dir/figure5.png``; returns their paths
    (``figure`` is ``None`` when matplotlib is missing)."""
    os.makedirs(out_dir, exist_ok=True)
    json_path = os.path.join(out_dir, "reproduce.json")
    with open(json_path + ".tmp", "w") as fh:
        json.dump(to_json(result), fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(json_path + ".tmp", json_path)
    fig_path = os.path.join(out_dir, "figure5.png")
    return {"json": json_path, "figure": fig_path if plot_figure5(result, fig_path) else None}
