"""Tighter, numerical bounds on the Jacobian error, for every mechanism (``docs/certified.md``).

Two estimates of ``δ*(r) = sup σ(E(x))`` over the Theorem's ball ``B(r)`` of a mechanism
(``distance(x, x0) <= r``; for the stylus ``{|p - p0| <= r, |q - q0| <= r, |p - q| = L}``):

- :func:`delta_sampled`, ``δ_num(r)``: dense random sampling of ``B(r)`` plus projected
  gradient ascent (optax) from the best samples. A *lower* estimate of ``δ*``.
- :func:`delta_certified`, ``δ_cert(r)``: a rigorous *upper* bound from a covering of
  ``B(r)`` by cells, each bounded by ``σ(E)`` at its centre plus a Lipschitz term, refined
  best-first. Reported as ``min(that, δ)`` with the closed-form ``δ`` (Lemma 1 for the
  stylus, :func:`hapjax.bounds.delta_lipschitz` otherwise).

So ``δ_num <= δ* <= δ_cert <= δ`` always. Every mechanism's ball is sampled by
:func:`hapjax.sample_ball` (its ``ball_soa``). The stylus keeps its own exact projection and
(centre, direction) covering (``docs/certified.md#ball``); every other mechanism takes the
generic path through the protocol (``docs/certified.md#other-mechanisms``): a radial
retraction onto the ball (or its own ``project_ball``), and a covering of its ``chart_box``
by chart boxes whose metric radius comes from ``cell_metric_radius`` (or
``metric_lipschitz``), bounded with ``jacobian_lipschitz``. Both run host-side loops over
jitted batches of fixed size (one compilation per mechanism type and dtype), take seconds,
and are not differentiated.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._errors import InputError
from ..theory import _bounds
from .._checks import count, is_concrete, positive, prng_key
from ..mechanisms._stylus import Geometry
from ..mechanisms._workspace import sample_ball, theorem_distance

#: Cells evaluated per jitted batch of the certified covering.
CHUNK = 8192
SMALL_CHUNK = 1024
#: Default number of cell evaluations for one certified bound (about 0.5 s on 2 CPU cores).
DEFAULT_BUDGET = 131072


def is_stylus(mechanism) -> bool:
    """Whether ``mechanism`` takes the stylus's own sampler, projection and covering."""
    return isinstance(mechanism, Geometry)


def _nominal(mechanism, nominal):
    return jnp.asarray(_bounds._nominal(mechanism, nominal))


def _check_r(geometry, r, nominal) -> float:
    if not is_stylus(geometry):
        return _bounds._radius("r", r)
    if not is_concrete(r):
        raise InputError("numerical bounds need a concrete radius r (they are not traced)")
    r = float(r)
    _bounds._check_radius(geometry, r, nominal)
    L = float(geometry.stylus_length)
    if r >= L / math.sqrt(2.0):
        raise InputError(
            f"numerical bounds assume r < L/sqrt(2) = {L / math.sqrt(2):.6g} mm (the stylus turns by "
            f"less than 90 degrees in the ball), got r = {r:.6g}"
        )
    return r


# --- feasibility: the exact projection onto the ball ---------------------------------------


@jax.jit
def project_to_ball(x, nominal, r):
    """Project poses onto ``B(r)``: ``p`` onto the ball about ``p0``, then ``q`` onto the cap
    ``{q : |q - p| = L, |q - q0| <= r}`` (closest point, closed form), ``(..., 6)``.

    The cap is the set of directions ``u = (q - p)/L`` within angle ``β`` of
    ``a = (q0 - p)/|q0 - p|``, ``cos β = (L² + D² - r²)/(2 L D)`` with ``D = |q0 - p|``;
    ``|D - L| <= r`` whenever ``|p - p0| <= r``, so the cap is never empty.
    """
    p0, q0 = nominal[:3], nominal[3:]
    L = jnp.linalg.norm(p0 - q0)
    p, q = x[..., :3], x[..., 3:]
    dp = p - p0
    n = jnp.linalg.norm(dp, axis=-1, keepdims=True)
    p = p0 + dp * jnp.minimum(1.0, r / jnp.maximum(n, 1e-300))
    axis = q0 - p
    D = jnp.linalg.norm(axis, axis=-1, keepdims=True)
    a = axis / D
    u = q - p
    u = u / jnp.maximum(jnp.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    cos_b = jnp.clip((L**2 + D**2 - r**2) / (2.0 * L * D), -1.0, 1.0)
    sin_b = jnp.sqrt(1.0 - cos_b**2)
    ua = jnp.sum(u * a, axis=-1, keepdims=True)
    perp = u - ua * a
    pn = jnp.linalg.norm(perp, axis=-1, keepdims=True)
    # u anti-parallel to a has no preferred side: any perpendicular works; guard the division.
    perp = jnp.where(pn > 1e-12, perp / jnp.maximum(pn, 1e-300), _any_perpendicular(a))
    u = jnp.where(ua >= cos_b, u, cos_b * a + sin_b * perp)
    return jnp.concatenate([p, p + L * u], axis=-1)


def _any_perpendicular(a):
    e = jnp.where(jnp.abs(a[..., :1]) < 0.9, jnp.array([1.0, 0.0, 0.0], a.dtype), jnp.array([0.0, 1.0, 0.0], a.dtype))
    v = e - jnp.sum(e * a, axis=-1, keepdims=True) * a
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


# --- sampled lower estimate ----------------------------------------------------------------


def _ascend(geometry, nominal, x, s, starts, steps, learning_rate, scale, project):
    """From the ``starts`` best of the poses ``x`` (values ``s = σ(E(x))``), ``steps`` of
    projected momentum ascent on ``|E(x) v|`` over ``(x, |v| = 1)`` in coordinates scaled by
    ``scale`` (scalar or ``(n,)``); ``project`` maps poses into the ball. ``E`` is taken in
    the mechanism's error norm (:func:`hapjax.bounds.error_matrix`). Returns the largest
    ``σ(E)`` seen (the samples and every iterate of the ascent, which need not end at its
    best; NaN values are skipped) and its pose."""
    best = jnp.argsort(-jnp.where(jnp.isnan(s), -jnp.inf, s))[:starts]
    x_start = x[best]
    _, _, vt = jnp.linalg.svd(_bounds.error_matrix(geometry, x_start, nominal))
    # Ascend |E(x) v| jointly over the pose and a unit vector v: its supremum is sup σ(E),
    # and unlike σ itself it stays differentiable where singular values cross.
    params = {"z": (x_start - nominal) / scale, "v": vt[:, 0, :]}

    def objective(prm):
        xx = nominal + scale * prm["z"]
        ev = jnp.einsum("nij,nj->ni", _bounds.error_matrix(geometry, xx, nominal), prm["v"])
        # log: the gradient in r-scaled coordinates is O(1) at every radius.
        return jnp.sum(jnp.log(jnp.linalg.norm(ev, axis=-1)))

    def proj(prm):
        xx = project(nominal + scale * prm["z"])
        v = prm["v"] / jnp.linalg.norm(prm["v"], axis=-1, keepdims=True)
        return {"z": (xx - nominal) / scale, "v": v}

    # Plain gradient steps: Adam's per-coordinate scaling fights the projection (it ascends
    # the constraint's normal and the projection undoes it), SGD's steps project cleanly.
    opt = optax.sgd(learning_rate, momentum=0.5)

    def value(prm):
        s = _bounds.sigma_e(geometry, nominal + scale * prm["z"], nominal)
        return jnp.where(jnp.isnan(s), -jnp.inf, s)

    def step(carry, _):
        prm, state, z_best, s_best = carry
        g = jax.grad(lambda p: -objective(p))(prm)
        upd, state = opt.update(g, state, prm)
        prm = proj(optax.apply_updates(prm, upd))
        # Keep each start's best iterate: the ascent is not monotone (the retraction onto the
        # ball and the momentum can lose what a step gained).
        s_k = value(prm)
        better = s_k > s_best
        return (prm, state, jnp.where(better[:, None], prm["z"], z_best), jnp.where(better, s_k, s_best)), None

    params = proj(params)
    carry = (params, opt.init(params), params["z"], value(params))
    (_, _, z_best, _), _ = jax.lax.scan(step, carry, length=steps)
    x_end = project(nominal + scale * z_best)
    s_end = _bounds.sigma_e(geometry, x_end, nominal)
    x_all = jnp.concatenate([x, x_end])
    s_all = jnp.concatenate([s, s_end])
    i = jnp.argmax(jnp.where(jnp.isnan(s_all), -jnp.inf, s_all))
    return s_all[i], x_all[i]


@functools.partial(jax.jit, static_argnames=("samples", "starts", "steps"))
def _sampled(geometry, nominal, r, key, samples, starts, steps, learning_rate):
    x = sample_ball(jax.random.fold_in(key, 0), nominal, r, samples, mechanism=geometry)
    s = _bounds.sigma_e(geometry, x, nominal)
    return _ascend(geometry, nominal, x, s, starts, steps, learning_rate, jnp.maximum(r, 1e-3),
                   lambda xx: project_to_ball(xx, nominal, r))


def retract_to_ball(mechanism, x, nominal, r):
    """Poses ``x (..., n)`` moved into the metric ball ``distance(·, x0) <= r``: unchanged
    inside; outside, the point of the chart ray from ``x0`` through ``x`` on the sphere
    (:meth:`Mechanism.on_sphere`, bisection: always inside). The mechanism's own
    ``project_ball(x, x0, r)`` replaces it where the mechanism has one. Jit-able."""
    project = getattr(mechanism, "project_ball", None)
    if project is not None:
        return project(x, nominal, r)
    x = jnp.asarray(x)
    inside = mechanism.distance(x, nominal) <= r
    ray = jnp.where(inside[..., None], jnp.ones_like(x), x - nominal)  # inside: unused, kept finite
    y = mechanism.on_sphere(jnp.broadcast_to(nominal, x.shape), ray, r)
    return jnp.where(inside[..., None], x, y)


def chart_scale(mechanism, nominal, r):
    """``(n,)`` chart units per ``r`` mm of metric displacement along each chart axis at the
    nominal (:meth:`Mechanism.metric_scale`): the ascent's and the motion's coordinate scale."""
    n = nominal.shape[-1]
    s = mechanism.metric_scale(jnp.broadcast_to(nominal, (n, n)), jnp.eye(n, dtype=nominal.dtype))
    r = jnp.maximum(jnp.asarray(r, nominal.dtype), 1e-3)
    return r * jnp.where(jnp.isfinite(s) & (s > 0), s, 1.0)  # an axis that moves nothing: unit scale


@functools.partial(jax.jit, static_argnames=("samples", "starts", "steps"))
def _sampled_generic(mechanism, nominal, r, key, samples, starts, steps, learning_rate):
    x = sample_ball(jax.random.fold_in(key, 0), nominal, r, samples, mechanism=mechanism)
    s = _bounds.sigma_e(mechanism, x, nominal)
    return _ascend(mechanism, nominal, x, s, starts, steps, learning_rate, chart_scale(mechanism, nominal, r),
                   lambda xx: retract_to_ball(mechanism, xx, nominal, r))


def delta_sampled(geometry, r, key, *, samples: int = 16384, starts: int = 64, steps: int = 200,
                  learning_rate: float = 0.05, nominal=None, return_pose: bool = False):
    """``δ_num(r)``: the largest ``σ(E(x))`` found on ``B(r)`` (``docs/certified.md#sampled``),
    a lower estimate of the sup. Any mechanism.

    ``samples`` poses of the ball; from the ``starts`` best, ``steps`` of gradient ascent
    (``optax.sgd`` with momentum) on ``|E(x) v|`` over ``(x, |v| = 1)``, each step followed by
    a map into the ball and ``v / |v|``. Poses from :func:`hapjax.sample_ball` (the
    mechanism's ``ball_soa``). Stylus: the exact projection :func:`project_to_ball` (every
    iterate has ``|p - q| = L`` and lies in the ball), coordinates scaled by ``r``. Other
    mechanisms: :func:`retract_to_ball`, and each chart axis scaled by ``r`` times
    its :meth:`Mechanism.metric_scale` (so that one learning rate fits every radius and unit).

    Args:
        geometry: a mechanism (``hj.default_geometry()``, a Gough–Stewart, a delta ...);
            r: radius, mm; key: a ``jax.random`` key.
        nominal: ``(n,)``; default the mechanism's.
        return_pose: also return the maximising pose ``(n,)``.

    Returns:
        ``δ_num`` (a 0-d array), and the pose if asked.
    """
    prng_key(key)
    nominal = _nominal(geometry, nominal)
    r = _check_r(geometry, r, nominal)
    samples, starts = count("samples", samples, minimum=1), count("starts", starts, minimum=1)
    steps = count("steps", steps)
    if starts > samples:
        raise InputError(f"starts ({starts}) cannot exceed samples ({samples})")
    dtype = nominal.dtype
    fn = _sampled if is_stylus(geometry) else _sampled_generic
    value, pose = fn(geometry.astype(dtype), nominal, jnp.asarray(r, dtype), key, samples, starts, steps,
                     jnp.asarray(learning_rate, dtype))
    return (value, pose) if return_pose else value


# --- certified upper bound -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CertifiedBound:
    """Result of :func:`delta_certified` (floats).

    Attributes:
        value: ``δ_cert = min(max over cells of upper bounds, δ(r))``.
        covering: the covering's own bound, before the ``min`` with ``δ(r)``.
        analytic: ``δ(r)`` of Lemma 1.
        lower: the largest ``σ(E)`` at a cell centre inside the ball (a lower estimate).
        h_max: the largest per-end-point covering radius among the final cells, mm.
        cells: number of final cells; evaluations: cells evaluated in all.
    """

    value: float
    covering: float
    analytic: float
    lower: float
    h_max: float
    cells: int
    evaluations: int


def _tangent_basis(w0):
    e1 = np.cross(w0, [0.0, 0.0, 1.0]) if abs(w0[2]) < 0.9 else np.cross(w0, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(w0, e1)


@jax.jit
def _cell_bounds(geometry, nominal, r, basis, coords, a_m, a_t):
    """Upper bounds of ``σ(E)`` on cells. ``coords (n, 5)`` = centre offset ``m - m0`` (mm)
    and tangent-plane coordinates ``t`` of ``w = (w0 + t1 e1 + t2 e2)/|...|``; half-widths
    ``a_m`` (mm) and ``a_t`` (``(n,)`` each). Returns ``σ(E(y))``, the bound, its slack due
    to ``a_m`` and to ``a_t`` (which axes to split), ``h`` and the Theorem distance of ``y``."""
    L = geometry.stylus_length
    w0, e1, e2 = basis
    m = 0.5 * (nominal[:3] + nominal[3:]) + coords[:, :3]
    w = w0 + coords[:, 3:4] * e1 + coords[:, 4:5] * e2
    w = w / jnp.linalg.norm(w, axis=-1, keepdims=True)
    y = jnp.concatenate([m - 0.5 * L * w, m + 0.5 * L * w], axis=-1)
    sig = _bounds.sigma_e(geometry, y, nominal)
    # Covering radius per end point: |m_x - m_y| <= √3 a_m, |w_x - w_y| <= |t_x - t_y| <= √2 a_t
    # (the gnomonic map t -> w is 1-Lipschitz), and |p_x - p_y| <= |m_x - m_y| + (L/2)|w_x - w_y|.
    h_m, h_t = math.sqrt(3.0) * a_m, 0.5 * L * math.sqrt(2.0) * a_t
    # σ(E(x)) - σ(E(y)) <= σ(J0^-1 D), D = J(x) - J(y) = Σ_i e_i D_i (rows), and
    # σ(J0^-1 D) <= |J0^-1 e_1| |D_1| + σ(J0^-1[:, 2:6]) ‖D_{2..6}‖_F.  The stylus row is
    # [u, -u] with u = -w: |D_1| = √2 |w_x - w_y| <= 2 a_t. A rod row (docs/certified.md#cell-bound, the Lemma 1
    # argument) differs by unit vectors whose arguments differ by at most h: <= 2h/(|a_x| + |a_y|)
    # <= 2h/(l_i0 - r + |a_y|), with |a_y| the grid point's own rod length (inside the ball or out).
    jinv = jnp.linalg.inv(geometry.jacobian(nominal))
    c1 = jnp.linalg.norm(jinv[:, 0])
    c_rods = jnp.linalg.svd(jinv[:, 1:], compute_uv=False)[0]
    l0 = _bounds.nominal_rod_lengths(geometry, nominal)
    ly = geometry.lengths(y)[:, 1:]
    rods = c_rods * jnp.sqrt(jnp.sum(4.0 / (l0 - r + ly) ** 2, axis=-1))  # per mm of h
    slack_m = rods * h_m
    slack_t = c1 * 2.0 * a_t + rods * h_t
    return sig, sig + slack_m + slack_t, slack_m, slack_t, h_m + h_t, theorem_distance(y, nominal)


def _evaluate(geometry, nominal, r, basis, coords, a_m, a_t):
    n = coords.shape[0]
    # Two batch shapes only (two compilations): small refinement levels use SMALL_CHUNK.
    size = SMALL_CHUNK if n <= SMALL_CHUNK else CHUNK
    pad = (-n) % size
    coords = np.concatenate([coords, np.repeat(coords[-1:], pad, 0)])
    a_m = np.concatenate([a_m, np.repeat(a_m[-1:], pad)])
    a_t = np.concatenate([a_t, np.repeat(a_t[-1:], pad)])
    outs = [
        _cell_bounds(geometry, nominal, r, basis, coords[i:i + size], a_m[i:i + size], a_t[i:i + size])
        for i in range(0, coords.shape[0], size)
    ]
    return [np.concatenate([np.asarray(o[k]) for o in outs])[:n] for k in range(6)]


def _offsets(k):
    return np.array(np.meshgrid(*([[-0.5, 0.5]] * k), indexing="ij")).reshape(k, -1).T


_SPLIT_M = np.concatenate([_offsets(3), np.zeros((8, 2))], 1)  # halve the 3 centre axes: 8 children
_SPLIT_T = np.concatenate([np.zeros((4, 3)), _offsets(2)], 1)  # halve the 2 direction axes: 4 children


def delta_certified(geometry, r, *, budget: int = DEFAULT_BUDGET, initial=None, nominal=None) -> CertifiedBound:
    """``δ_cert(r)``: a rigorous upper bound of ``σ(E(x))`` over ``B(r)`` (``docs/certified.md#covering``),
    for any mechanism.

    The stylus takes :func:`_delta_certified_stylus` (cells in centre and direction
    coordinates, ``initial = (n_m, n_t)`` cells per axis, default ``(2, 4)``); every other
    mechanism :func:`_delta_certified_generic` (chart boxes, ``initial`` cells per chart
    axis, default from the budget). ``value = min(covering bound, δ)`` with Lemma 1's ``δ``
    for the stylus and :func:`hapjax.bounds.delta_lipschitz` otherwise.

    Args:
        geometry: a mechanism; r: radius, mm (stylus: ``0 <= r < L/√2``).
        budget: the most cell evaluations; initial: see above.
        nominal: ``(n,)``; default the mechanism's.

    Returns:
        A :class:`CertifiedBound`.
    """
    if is_stylus(geometry):
        return _delta_certified_stylus(geometry, r, budget=budget, initial=STYLUS_INITIAL if initial is None else initial,
                                       nominal=nominal)
    return _delta_certified_generic(geometry, r, budget=budget, initial=initial, nominal=nominal)


#: The stylus covering's first cells per axis ``(n_m, n_t)`` (:func:`delta_certified`).
STYLUS_INITIAL = (2, 4)


def min_budget(mechanism) -> int:
    """The fewest cell evaluations :func:`delta_certified` accepts for ``mechanism`` at its
    default ``initial``: the stylus's first covering (``n_m^3 n_t^2`` cells); 1 for the
    others, whose first grid follows the budget."""
    n_m, n_t = STYLUS_INITIAL
    return n_m**3 * n_t**2 if is_stylus(mechanism) else 1


def check_budget(mechanism, budget: int, name: str = "budget") -> None:
    """``ValueError`` where ``budget`` is below :func:`min_budget`, named ``name`` (a setting
    or an option), before anything that will spend it starts."""
    least = min_budget(mechanism)
    if budget < least:
        raise InputError(f"{name} = {budget} is below the {least} cell evaluations of the {mechanism.name}'s first "
                         f"certified covering: give at least {least}")


def _delta_certified_stylus(geometry, r, *, budget: int = DEFAULT_BUDGET, initial: tuple[int, int] = STYLUS_INITIAL,
                            nominal=None) -> CertifiedBound:
    """The stylus's covering (``docs/certified.md#cells``).

    Covering: every ``x`` in ``B(r)`` has centre ``m`` with ``|m - m0| <= r`` and direction
    ``w`` within angle ``θ_max = 2 asin(r/L)`` of ``w0`` (``|w - w0| <= 2r/L``), so
    ``w = (w0 + t)/|w0 + t|`` with ``t`` in the tangent plane, ``|t| <= tan θ_max``. Cells
    are boxes in ``(m - m0, t)`` with half-widths ``a_m`` (3 axes) and ``a_t`` (2 axes),
    starting from ``initial = (n_m, n_t)`` cells per axis over ``[-r, r]^3 × [-tan θ_max,
    tan θ_max]^2``. A cell's covering radius per end point is ``h = √3 a_m + (L/2) √2 a_t``
    (``|p_x - p_y| <= |m_x - m_y| + (L/2)|w_x - w_y|``, the gnomonic map being 1-Lipschitz),
    and on it (``y`` the cell centre, ``|a_y,i|`` its rod lengths, ``D = J(x) - J(y)``)

        σ(E(x)) <= σ(E(y)) + |J_0^{-1} e_1| · 2 a_t + σ(J_0^{-1}[:, 2:6]) · h · sqrt(Σ_i 4/(l_i0 - r + |a_y,i|)^2),

    the Lipschitz term of ``docs/certified.md#cell-bound``, with the stylus row bounded by its direction change alone
    and the centre's exact rod lengths in place of ``l_i0 - (r + h)``. Cells whose centre is
    farther than ``r + h`` from the nominal (Theorem metric) hold no ball pose and are
    dropped. Best-first refinement: the cells whose bound is largest (above the best in-ball
    centre value) are halved along the centre axes (8 children) or the direction axes (4),
    whichever contributes more slack, until ``budget`` cells have been evaluated.

    Args:
        geometry: a :class:`~hapjax.Geometry`; r: radius, mm, ``0 <= r < L/√2``.
        budget: the most cell evaluations; initial: cells per axis ``(n_m, n_t)``.
        nominal: ``(6,)``; default the geometry's.

    Returns:
        A :class:`CertifiedBound`; ``value = min(covering bound, δ(r))``.
    """
    nominal = jnp.asarray(geometry.nominal if nominal is None else nominal)
    r = _check_r(geometry, r, nominal)
    budget = count("budget", budget, minimum=1)
    analytic = float(_bounds.delta(geometry, r, nominal))
    if r == 0.0:
        return CertifiedBound(0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
    nom = np.asarray(nominal, np.float64)
    L = float(geometry.stylus_length)
    w0 = (nom[3:] - nom[:3]) / np.linalg.norm(nom[3:] - nom[:3])
    basis = jnp.asarray(np.stack([w0, *_tangent_basis(w0)]), nominal.dtype)
    t_max = math.tan(2.0 * math.asin(r / L))
    try:
        n_m, n_t = (count("initial (cells per axis)", v, minimum=1) for v in initial)
    except (TypeError, ValueError):
        raise InputError(f"initial must be two positive counts (n_m, n_t) of cells per axis, got {initial!r}") from None
    if n_m**3 * n_t**2 > budget:
        raise InputError(f"the first covering, {n_m}^3 x {n_t}^2 = {n_m**3 * n_t**2} cells (initial = {initial!r}), "
                         f"exceeds the budget of {budget} cell evaluations: give a larger budget or a smaller initial")
    cm = (np.arange(n_m) + 0.5) / n_m * 2.0 * r - r
    ct = (np.arange(n_t) + 0.5) / n_t * 2.0 * t_max - t_max
    coords = np.stack(np.meshgrid(cm, cm, cm, ct, ct, indexing="ij"), -1).reshape(-1, 5)
    a_m = np.full(len(coords), r / n_m)
    a_t = np.full(len(coords), t_max / n_t)
    g = geometry.astype(nominal.dtype)
    rr = jnp.asarray(r, nominal.dtype)

    def evaluate(c, am, at):
        sig, ub, s_m, s_t, h, dist = _evaluate(g, nominal, rr, basis, c, am, at)
        keep = dist <= r + h
        return [a[keep] for a in (c, am, at, sig, ub, s_m, s_t, h, dist)]

    cells = evaluate(coords, a_m, a_t)
    evaluations = len(coords)
    while True:
        coords, a_m, a_t, sig, ub, s_m, s_t, h, dist = cells
        inside = dist <= r
        lower = float(sig[inside].max()) if inside.any() else 0.0
        worth = np.flatnonzero(ub > lower)
        order = worth[np.argsort(-ub[worth])]
        cost = np.where(s_m[order] >= s_t[order], 8, 4)
        order = order[np.cumsum(cost) <= budget - evaluations]
        if len(order) == 0:
            break
        rest = np.setdiff1d(np.arange(len(coords)), order)
        new = [[a[rest] for a in cells]]
        for offsets, on_m in ((_SPLIT_M, True), (_SPLIT_T, False)):
            idx = order[(s_m[order] >= s_t[order]) == on_m]
            if len(idx) == 0:
                continue
            scale = np.concatenate([np.repeat(a_m[idx, None], 3, 1), np.repeat(a_t[idx, None], 2, 1)], 1)
            child = (coords[idx, None, :] + offsets[None] * scale[:, None, :]).reshape(-1, 5)
            k = len(offsets)
            am = np.repeat(a_m[idx] / (2 if on_m else 1), k)
            at = np.repeat(a_t[idx] / (1 if on_m else 2), k)
            new.append(evaluate(child, am, at))
            evaluations += len(child)
        cells = [np.concatenate(parts) for parts in zip(*new)]
    covering = float(cells[4].max())
    return CertifiedBound(
        value=min(covering, analytic), covering=covering, analytic=analytic, lower=lower,
        h_max=float(cells[7].max()), cells=int(len(cells[0])), evaluations=int(evaluations),
    )


# --- the generic covering (docs/certified.md#other-mechanisms) ------------------------------


def cell_metric_radius(mechanism, centre, half_widths):
    """``(...)`` mm: a bound of ``distance(x, centre)`` over the chart box
    ``|x_k - centre_k| <= a_k`` (``half_widths (..., n)``): the mechanism's own
    ``cell_metric_radius`` where it has one, else ``Λ |a|`` (``Λ`` of ``metric_lipschitz``,
    the box being convex). Jit-able."""
    own = getattr(mechanism, "cell_metric_radius", None)
    if own is not None:
        return own(centre, half_widths)
    lam = _bounds.metric_lipschitz(mechanism)
    return lam * jnp.linalg.norm(half_widths, axis=-1)


@jax.jit
def _generic_cells(mechanism, nominal, centres, half):
    """Per cell (centres ``y (k, n)``, half-widths ``a (k, n)``): ``σ(E(y))``, the cell's
    metric radius ``h``, the centre's distance from the nominal, and the chart axis whose
    halving shrinks ``h`` most."""
    sig = _bounds.sigma_e(mechanism, centres, nominal)
    h, axis = halving_axis(lambda c, a: cell_metric_radius(mechanism, c, a), centres, half)
    return sig, h, mechanism.distance(centres, nominal), axis


def halving_axis(radius, centres, half):
    """``(h, axis)`` of boxes with centres and half-widths ``(k, n)``: their radius
    ``h = radius(centres, half)`` and the axis whose halving shrinks it most. Ties (a radius
    that ignores some axes) go to the widest axis relative to the box. Jit-able."""
    h = radius(centres, half)
    halved = jnp.stack([radius(centres, half.at[:, j].multiply(0.5)) for j in range(half.shape[-1])], -1)
    tie = 1e-12 * h[:, None] * half / jnp.max(half, axis=-1, keepdims=True)
    return h, jnp.argmin(halved - tie, axis=-1)


def halve(centres, half, axis) -> tuple[np.ndarray, np.ndarray]:
    """The two children of each box (centres, half-widths ``(k, n)``) halved along ``axis (k,)``:
    ``(centres (2k, n), half-widths (2k, n))``, the lower children first."""
    rows = np.arange(len(centres))
    a = half.copy()
    a[rows, axis] *= 0.5
    step = np.zeros_like(a)
    step[rows, axis] = a[rows, axis]
    return np.concatenate([centres - step, centres + step]), np.concatenate([a, a])


def _evaluate_generic(mechanism, nominal, centres, half):
    n = centres.shape[0]
    # Two batch shapes only (two compilations), as for the stylus.
    size = SMALL_CHUNK if n <= SMALL_CHUNK else CHUNK
    pad = (-n) % size
    centres = np.concatenate([centres, np.repeat(centres[-1:], pad, 0)])
    half = np.concatenate([half, np.repeat(half[-1:], pad, 0)])
    outs = [_generic_cells(mechanism, nominal, jnp.asarray(centres[i:i + size]), jnp.asarray(half[i:i + size]))
            for i in range(0, centres.shape[0], size)]
    return [np.concatenate([np.asarray(o[k]) for o in outs])[:n] for k in range(4)]


def chart_box(mechanism, r, nominal=None) -> tuple[np.ndarray, np.ndarray]:
    """The mechanism's ``chart_box(x0, r)``: float64 ``(lo, hi)``, ``(n,)`` each, a chart box
    holding every pose within metric distance ``r`` of ``x0``."""
    fn = getattr(mechanism, "chart_box", None)
    name = _bounds.mechanism_name(mechanism)
    if fn is None:
        raise InputError(f"the {name} mechanism supplies no chart_box(x0, r), the chart box holding the metric "
                         "ball that the certified covering starts from")
    x0 = np.asarray(_nominal(mechanism, nominal), np.float64)
    lo, hi = (np.asarray(a, np.float64) for a in fn(x0, r))
    if lo.shape != x0.shape or hi.shape != x0.shape or not (np.all(lo <= x0) and np.all(x0 <= hi)):
        raise InputError(f"chart_box of the {name} mechanism must return (lo, hi) of shape {x0.shape} around x0, "
                         f"got {lo.tolist()}, {hi.tolist()}")
    return lo, hi


def _delta_certified_generic(mechanism, r, *, budget: int = DEFAULT_BUDGET, initial=None,
                             nominal=None) -> CertifiedBound:
    """The covering of any mechanism's ball by chart boxes (``docs/certified.md#other-mechanisms``).

    Cells are boxes of the chart with centre ``y`` and half-widths ``a``, starting from a
    regular grid of ``initial`` cells per axis over the mechanism's ``chart_box(x0, r)``
    (which holds ``B(r)``; default ``initial``: the largest ``k`` with ``k^n <= budget/16``).
    A cell's metric radius ``h`` (``distance(x, y) <= h`` on it) is :func:`cell_metric_radius`.
    With ``h_0`` the largest initial radius and ``H = jacobian_lipschitz(x0, r + h_0)``, Weyl's
    inequality gives, for every pose ``x`` of ``B(r)`` in the cell (``x`` and ``y`` both lie in
    the ball of radius ``r + h_0``),

        σ(E(x)) <= σ(E(y)) + σ(J_0^{-1} (J(x) - J(y))) <= σ(E(y)) + σ(J_0^{-1}) H h  =: U.

    In an error norm ``|W e|`` (``error_weights``) the same holds for ``σ(W E W^{-1})`` with
    ``σ(W J_0^{-1})`` and ``H_W`` (:func:`hapjax.bounds.jacobian_lipschitz`, ``weighted=True``).

    Cells whose centre is farther than ``r + h`` from ``x0`` hold no ball pose and are
    dropped. Best-first refinement: while budget remains, every cell whose ``U`` exceeds the
    best ``σ(E)`` at an in-ball centre is halved along the axis that shrinks its ``h`` most
    (2 children), largest ``U`` first. Returns ``min(max U, δ_lip(r))``
    (:func:`hapjax.bounds.delta_lipschitz`); ``inf`` where ``H`` is.
    """
    nominal = _nominal(mechanism, nominal)
    r = _check_r(mechanism, r, nominal)
    budget = count("budget", budget, minimum=1)
    if r == 0.0:
        return CertifiedBound(0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
    n = int(nominal.shape[-1])
    if initial is None:
        initial = max(1, int(math.floor((budget / 16.0) ** (1.0 / n) + 1e-9)))
    initial = count("initial (cells per chart axis)", initial, minimum=1)
    analytic = _bounds.delta_lipschitz(mechanism, r, nominal)
    lo, hi = chart_box(mechanism, r, nominal)
    axes = [lo[j] + (np.arange(initial) + 0.5) / initial * (hi[j] - lo[j]) for j in range(n)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, n)
    half = np.broadcast_to((hi - lo) / (2.0 * initial), centres.shape).copy()
    m = mechanism.astype(nominal.dtype)
    first = _evaluate_generic(m, nominal, centres.astype(nominal.dtype), half.astype(nominal.dtype))
    h0 = float(np.max(first[1]))
    H = _bounds.jacobian_lipschitz(mechanism, r + h0, nominal, weighted=True)
    if not math.isfinite(H):
        return CertifiedBound(analytic, math.inf, analytic, 0.0, h0, len(centres), len(centres))
    slope = float(_bounds.sigma_weighted_jinv(mechanism, nominal)) * H

    def keep(c, a, out):
        sig, h, dist, axis = out
        ub = np.where(np.isnan(sig), np.inf, sig + slope * h)
        k = ~(dist > r + h)  # NaN distances are kept
        return [v[k] for v in (c, a, sig, ub, h, dist, axis)]

    cells = keep(centres, half, first)
    evaluations = len(centres)
    lower = 0.0
    while True:
        c, a, sig, ub, h, dist, axis = cells
        inside = (dist <= r) & np.isfinite(sig)
        lower = max(lower, float(sig[inside].max()) if inside.any() else 0.0)
        worth = np.flatnonzero(ub > lower)
        order = worth[np.argsort(-ub[worth], kind="stable")][: max(0, (budget - evaluations) // 2)]
        if len(order) == 0:
            break
        rest = np.setdiff1d(np.arange(len(c)), order)
        child_c, child_a = halve(c[order], a[order], axis[order])
        new = keep(child_c, child_a, _evaluate_generic(m, nominal, child_c, child_a))
        evaluations += len(child_c)
        cells = [np.concatenate([v[rest], w]) for v, w in zip(cells, new)]
    ub = cells[3]
    covering = float(ub.max()) if len(ub) else 0.0
    return CertifiedBound(
        value=min(covering, analytic), covering=covering, analytic=analytic, lower=lower,
        h_max=float(cells[4].max()) if len(ub) else 0.0, cells=int(len(ub)), evaluations=int(evaluations),
    )


def rho_certified(geometry, r, d, *, budget: int = DEFAULT_BUDGET, nominal=None) -> float:
    """``ρ_cert(r, d) = δ_cert(r) + ε(r, d)``: the Theorem's rate at ``α = 1`` with the certified
    ``δ`` (``docs/certified.md#design``); rigorous. ``ε`` is :func:`hapjax.bounds.epsilon_bound`:
    Lemma 2 for the stylus (so never above ``ρ(r, d)`` of the Lemmas), the generic
    :func:`hapjax.bounds.epsilon_lipschitz` otherwise. Any mechanism."""
    bound = delta_certified(geometry, r, budget=budget, nominal=nominal)
    return bound.value + _bounds.epsilon_bound(geometry, r, d, nominal)


def r_star_certified(geometry, rho_target, d, *, budget: int = DEFAULT_BUDGET, tol: float = 1e-3,
                     nominal=None) -> float:
    """``r*_cert``: a radius, mm, whose certified rate is ``ρ_cert(r, d) <= ρ*`` (``docs/certified.md#design``),
    for any mechanism.

    Starts from a radius certified already: ``r*`` of :func:`hapjax.bounds.r_star` for the
    stylus (``δ_cert <= δ``), :func:`hapjax.bounds.r_star_lipschitz` otherwise
    (``δ_cert <= δ_lip``, the same ``ε``). Doubles until the certificate fails (stylus: or
    ``r`` nears ``min(min l_i0, L/√2)``), then bisects to ``tol`` mm. The covering differs at
    every radius, so ``ρ_cert`` need not be exactly monotone: the result is the largest
    radius certified along the search (each accepted radius is certified on its own), not
    necessarily the largest of all.

    Raises:
        ValueError: ``ρ*`` outside ``(0, 1)`` or unattainable (as :func:`hapjax.bounds.r_star`
            or :func:`hapjax.bounds.r_star_lipschitz`), or ``tol`` not a positive length.
    """
    tol = positive("tol", tol, unit=" (mm)")
    nominal = _nominal(geometry, nominal)
    if is_stylus(geometry):
        lo = float(_bounds.r_star(geometry, rho_target, d, nominal=nominal))
        cap = (1.0 - 1e-9) * min(float(jnp.min(_bounds.nominal_rod_lengths(geometry, nominal))),
                                 float(geometry.stylus_length) / math.sqrt(2.0))
    else:
        lo = _bounds.r_star_lipschitz(geometry, rho_target, d, nominal=nominal)
        cap = math.inf

    def ok(r):
        return rho_certified(geometry, r, d, budget=budget, nominal=nominal) <= rho_target

    hi = None
    r = lo
    for _ in range(_bounds.MAX_DOUBLINGS):
        r = min(2.0 * r if r > 0 else 1.0, cap)
        if not ok(r):
            hi = r
            break
        if r >= cap:
            return r
        lo = r
    if hi is None:
        return lo
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:  # adjacent floats: a smaller tol cannot be met
            break
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo
