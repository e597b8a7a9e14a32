"""The Theorem's terms for any mechanism, and the stylus's Lemma constants.

Mechanism-independent (``docs/theory.md#generic-bounds``), for any :class:`Mechanism`:
``sigma_jinv``, ``jacobian_error``, ``sigma_e``, ``worst_linear_direction`` (jit-able);
``rho_theorem`` (the Theorem's rate from any valid ``δ``, ``ε``); and, from the mechanism's
``jacobian_lipschitz`` and ``metric_lipschitz`` (host-side floats, not traced):
``delta_lipschitz``, ``second_order_constant``, ``epsilon_lipschitz`` and ``epsilon_bound``.

The stylus's Lemma constants (``docs/theory.md#stylus-lemmas``): ``gamma``, ``delta``
(Lemma 1), ``epsilon`` (Lemma 2), ``rho``, ``r_star`` and the design rules built on them are
plain, jit-able and differentiable functions of a geometry, radii and a nominal pose
(default: the geometry's). ``nominal`` may be ``(6,)`` or ``(..., 6)``; radii broadcast
against its batch shape. Units: mm for ``r`` and ``d``, 1/mm for ``γ``. For a mechanism
without Lemma constants (``has_lemma_constants`` false) they raise ``ValueError``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_poses, count, is_concrete, positive
from .._strict import real_array
from .._errors import InputError
from ..mechanisms._base import check_mechanism


def _nominal(geometry, nominal):
    """The nominal pose (default: the geometry's), checked where concrete: real, finite and
    ``(..., n)``, else ``ValueError`` (a NaN nominal would give a plausible-looking bound)."""
    check_mechanism(geometry, validate=False)
    if nominal is None:
        return geometry.nominal
    x0 = jnp.asarray(real_array("nominal", nominal))
    if is_concrete(x0):
        a = np.asarray(x0)
        if a.ndim == 0 or a.shape[-1] != geometry.n:
            raise InputError(f"nominal must have shape (..., {geometry.n}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"nominal must be finite, got {a.tolist()}")
    return x0


def has_lemma_constants(mechanism) -> bool:
    """Whether the paper's Lemmas 1 and 2 (closed-form ``γ``, ``δ``, ``ε``) apply to
    ``mechanism``: its class attribute ``has_lemma_constants`` (the stylus only)."""
    return bool(getattr(mechanism, "has_lemma_constants", False))


def mechanism_name(mechanism) -> str:
    """The mechanism's registry name (``"stylus"``, ``"gough_stewart"``, ...)."""
    return str(getattr(mechanism, "name", type(mechanism).__name__))


def require_lemma_constants(mechanism):
    """``ValueError`` unless ``mechanism`` has the paper's Lemma constants."""
    check_mechanism(mechanism, validate=False)
    if not has_lemma_constants(mechanism):
        raise InputError(f"the {mechanism_name(mechanism)} mechanism has no Lemma constants; use the certified "
                         "bounds (hapjax.bounds.delta_certified, epsilon_lipschitz, r_star_certified)")


def sigma_jinv(geometry, nominal=None) -> jax.Array:
    """``σ(J_0^{-1}) = 1 / σ_min(J(x_0))``, the largest singular value of the inverse
    nominal Jacobian, ``(...)`` for ``(..., n)`` nominals; any mechanism."""
    check_mechanism(geometry, validate=False)
    s = jnp.linalg.svd(geometry.jacobian(_nominal(geometry, nominal)), compute_uv=False)
    return 1.0 / s[..., -1]


def nominal_rod_lengths(geometry, nominal=None) -> jax.Array:
    """``(..., 5)`` nominal lengths ``l_i0`` of rods 2..6, mm (stylus only)."""
    require_lemma_constants(geometry)
    return geometry.lengths(_nominal(geometry, nominal))[..., 1:]


def _check_radius(geometry, r, nominal, name="r"):
    """``ValueError`` unless ``0 <= r < min_i l_i0`` (the Lemmas' assumption), when concrete."""
    require_lemma_constants(geometry)
    r = real_array(name, r)
    if not is_concrete(r, geometry, nominal):
        return
    r_np = np.asarray(r)
    if not np.all(np.isfinite(r_np)) or np.any(r_np < 0):
        raise InputError(f"{name} must be finite and non-negative (mm), got {r!r}")
    with jax.ensure_compile_time_eval():  # concrete inputs inside a caller's trace (jit of another argument)
        lmin = float(np.min(np.asarray(nominal_rod_lengths(geometry, nominal))))
    if np.any(r_np >= lmin):
        raise InputError(f"the bounds assume {name} < min nominal rod length = {lmin:.6g} mm, got max {np.max(r_np):.6g}")


def gamma(geometry, r, nominal=None) -> jax.Array:
    """Lemma 1's constant, 1/mm:

        γ(r) = σ(J_0^{-1}) sqrt( Σ_{i=2..6} 4/(2 l_i0 - r)^2 + 8/L^2 ).

    Assumes ``0 <= r < min_i l_i0``. Proof idea: ``σ(E) <= σ(J_0^{-1}) ‖J_0 - J(x)‖_F``;
    rods' rows are differences of unit vectors whose arguments differ by at most ``r``
    (Dunkl-Williams: ``<= 2r/(2 l_i0 - r)``); the stylus row's is at most ``2√2 r/L``.
    """
    _check_radius(geometry, r, _nominal(geometry, nominal))
    return _gamma(geometry, r, nominal)


@jax.jit  # the bounds' formulas: one program per shape outside a trace, not one per primitive
def _gamma(geometry, r, nominal):
    l0 = nominal_rod_lengths(geometry, nominal)
    r = jnp.asarray(r, l0.dtype)
    s = jnp.sum(4.0 / (2.0 * l0 - r[..., None]) ** 2, axis=-1) + 8.0 / geometry.stylus_length**2
    return sigma_jinv(geometry, nominal) * jnp.sqrt(s)


def delta(geometry, r, nominal=None) -> jax.Array:
    """Lemma 1: ``σ(E(x)) <= δ(r) = γ(r) r`` for poses with both end points within ``r``
    of the nominal's and ``|p - q| = L`` (dimensionless)."""
    return gamma(geometry, r, nominal) * jnp.asarray(r, geometry.stylus_length.dtype)


def epsilon(geometry, r, d, nominal=None) -> jax.Array:
    """Lemma 2, the linearisation error: ``|J_0^{-1} R(x, e)| <= ε |e|`` for ``|e| <= d``,

        ε(r, d) = σ(J_0^{-1}) d sqrt( max(A, B) + 1/L^2 ),
        A = Σ_{i=2,3} 1/(4 m_i^2),  B = Σ_{i=4..6} 1/(4 m_i^2),  m_i = l_i0 - r.

    Assumes ``0 <= r < min_i l_i0`` and ``d >= 0``. Proof idea: a distance's second-order
    remainder is at most ``|h|^2/(2ℓ)``; rods 2, 3 see ``e_p``, rods 4-6 ``e_q``, the stylus
    ``e_p - e_q``, and ``|e_p|^4 + |e_q|^4 <= |e|^4``.
    """
    nominal_ = _nominal(geometry, nominal)
    _check_radius(geometry, r, nominal_)
    d = real_array("d", d)
    if is_concrete(d) and (not np.all(np.isfinite(np.asarray(d))) or np.any(np.asarray(d) < 0)):
        raise InputError(f"d must be finite and non-negative (mm), got {d!r}")
    return _epsilon(geometry, r, d, nominal)


@jax.jit
def _epsilon(geometry, r, d, nominal):
    l0 = nominal_rod_lengths(geometry, nominal)
    r = jnp.asarray(r, l0.dtype)
    m = l0 - r[..., None]
    quarter = 1.0 / (4.0 * m**2)
    worst = jnp.maximum(jnp.sum(quarter[..., :2], axis=-1), jnp.sum(quarter[..., 2:], axis=-1))
    return sigma_jinv(geometry, nominal) * jnp.asarray(d, l0.dtype) * jnp.sqrt(worst + 1.0 / geometry.stylus_length**2)


def rho(geometry, r, d, alpha=1.0, nominal=None) -> jax.Array:
    """The Theorem's guaranteed contraction factor per iteration,

        ρ(α) = |1 - α| + α (δ(r) + ε(r, d)),   α > 0.

    If ``ρ < 1`` and ``|e_0| <= d``, every iterate stays within ``d`` and
    ``|e_N| <= ρ^N |e_0|``. Smallest at ``α = 1`` (``ρ = δ + ε``).
    """
    _check_alpha(alpha)
    require_lemma_constants(geometry)
    r, d = real_array("r", r), real_array("d", d)
    alpha = jnp.asarray(alpha, geometry.stylus_length.dtype)
    return jnp.abs(1.0 - alpha) + alpha * (delta(geometry, r, nominal) + epsilon(geometry, r, d, nominal))


def _check_alpha(alpha):
    alpha = real_array("alpha", alpha)
    if is_concrete(alpha) and not (np.all(np.asarray(alpha) > 0) and np.all(np.isfinite(np.asarray(alpha)))):
        raise InputError(f"the Theorem needs alpha > 0, got {alpha!r}")


def _non_negative_bound(name, value) -> None:
    """``ValueError`` where a concrete bound is NaN or negative (``inf``, no bound, is allowed)."""
    if is_concrete(value):
        a = np.asarray(value, np.float64)
        if np.any(np.isnan(a)) or np.any(a < 0):
            raise InputError(f"{name} must be a non-negative bound (inf allowed), got {value!r}")


def rho_theorem(delta_, epsilon_, alpha=1.0) -> jax.Array:
    """The Theorem's contraction factor from any valid constants (``docs/theory.md#theorem``),

        ρ(α) = |1 - α| + α (δ + ε),   α > 0,

    where ``δ >= σ(E(x))`` on the ball ``B(r)`` (Lemma 1, :func:`delta_lipschitz` or a
    certified ``δ_cert``) and ``|J_0^{-1} R(x, e)| <= ε |e|`` there for ``|e| <= d``
    (Lemma 2 or :func:`epsilon_lipschitz`). Any mechanism; jit-able.
    """
    _check_alpha(alpha)
    delta_, epsilon_ = jnp.asarray(real_array("delta", delta_)), real_array("epsilon", epsilon_)
    _non_negative_bound("delta", delta_)
    _non_negative_bound("epsilon", epsilon_)
    alpha = jnp.asarray(alpha, delta_.dtype)
    return jnp.abs(1.0 - alpha) + alpha * (delta_ + jnp.asarray(epsilon_, delta_.dtype))


def jacobian_error(geometry, x, nominal=None) -> jax.Array:
    """``E(x) = I - J_0^{-1} J(x)``, ``(..., n, n)``; any mechanism."""
    nominal = _nominal(geometry, nominal)
    x = as_poses("x", x, width=geometry.n)
    jinv = jnp.linalg.inv(geometry.jacobian(nominal))
    return jnp.eye(jinv.shape[-1], dtype=jinv.dtype) - jinv @ geometry.jacobian(x)


def error_weights(mechanism):
    """The error norm's weights ``w`` (``Mechanism.error_weights``, mm per chart unit) as a
    float64 ``(n,)`` NumPy array, or ``None`` for the Euclidean chart norm
    (``docs/theory.md#error-norm``). Host-side (concrete mechanisms)."""
    check_mechanism(mechanism, validate=False)
    w = getattr(mechanism, "error_weights", None)
    return None if w is None else np.asarray(w, np.float64)


def _weights(mechanism, dtype):
    """``error_weights`` as a ``dtype`` array (traceable: the weights may be computed from the
    mechanism's leaves), or ``None``."""
    w = getattr(mechanism, "error_weights", None)
    return None if w is None else jnp.asarray(w, dtype)


def error_matrix(geometry, x, nominal=None) -> jax.Array:
    """``W E(x) W^{-1}``, ``(..., n, n)``: the Jacobian error in the error norm ``|W e|``
    (``W = diag(error_weights)``; ``E(x)`` itself when the mechanism declares none)."""
    E = jacobian_error(geometry, x, nominal)
    w = _weights(geometry, E.dtype)
    if w is None:
        return E
    return E * (w[:, None] / w[None, :])


def sigma_e(geometry, x, nominal=None) -> jax.Array:
    """``σ(E(x))``, the local linear contraction of the estimator at ``α = 1``, ``(...)``;
    any mechanism, in its error norm (``σ(W E W^{-1})`` with ``error_weights``;
    ``docs/theory.md#error-dynamics``)."""
    check_mechanism(geometry, validate=False)
    nominal = None if nominal is None else _nominal(geometry, nominal)  # checked here: the jit would skip it
    return _sigma_e_jit(geometry, as_poses("x", x, width=geometry.n), nominal)


@jax.jit
def _sigma_e_jit(geometry, x, nominal):
    # One program per shape, not one per primitive (op-by-op dispatch outside a trace).
    return jnp.linalg.svd(error_matrix(geometry, x, nominal), compute_uv=False)[..., 0]


def worst_linear_direction(geometry, x, d=1.0, nominal=None) -> jax.Array:
    """The top right singular vector of ``E(x)`` scaled to length ``d``
    (``docs/theory.md#measured-contraction``), ``(..., n)`` in chart units: the initial error
    the linearised iteration shrinks least. Any mechanism; with ``error_weights`` the vector
    ``v`` of ``W E W^{-1}``, mapped back as ``W^{-1} v`` (so ``|W e| = d``)."""
    check_mechanism(geometry, validate=False)
    nominal = None if nominal is None else _nominal(geometry, nominal)  # checked here: the jit would skip it
    d = jnp.asarray(real_array("d", d))
    return _worst_direction_jit(geometry, as_poses("x", x, width=geometry.n), d, nominal)


@jax.jit
def _worst_direction_jit(geometry, x, d, nominal):
    # One program per shape, not one per primitive (op-by-op dispatch outside a trace).
    _, _, vt = jnp.linalg.svd(error_matrix(geometry, x, nominal))
    v = d * vt[..., 0, :]
    w = _weights(geometry, v.dtype)
    return v if w is None else v / w


def error_norm(geometry, e) -> jax.Array:
    """``|W e|``, ``(...)``: the error norm of chart vectors ``e (..., n)``."""
    check_mechanism(geometry, validate=False)
    e = as_poses("e", e, width=geometry.n)
    w = _weights(geometry, e.dtype)
    return jnp.linalg.norm(e if w is None else e * w, axis=-1)


def sigma_weighted_jinv(geometry, nominal=None) -> jax.Array:
    """``σ(W J_0^{-1})``: the factor of the generic bounds in the error norm (``σ(J_0^{-1})``
    without ``error_weights``)."""
    check_mechanism(geometry, validate=False)
    if getattr(geometry, "error_weights", None) is None:
        return sigma_jinv(geometry, nominal)
    jinv = jnp.linalg.inv(geometry.jacobian(_nominal(geometry, nominal)))
    return jnp.linalg.svd(jinv * _weights(geometry, jinv.dtype)[:, None], compute_uv=False)[..., 0]


# --- the Theorem's terms for any mechanism (docs/theory.md#generic-bounds) -----------------


@jax.jit
def _sigma_w_jit(mechanism, nominal):
    return sigma_weighted_jinv(mechanism, nominal)


def _sigma_w(mechanism, nominal) -> float:
    """``σ(W J_0^{-1})`` as a host float (one compiled call per mechanism type)."""
    return float(_sigma_w_jit(mechanism, jnp.asarray(_nominal(mechanism, nominal))))


def _radius(name, r) -> float:
    if not is_concrete(r):
        raise InputError(f"{name} must be concrete (the Lipschitz bounds are host-side floats, not traced)")
    r = float(r)
    if not (math.isfinite(r) and r >= 0):
        raise InputError(f"{name} must be finite and non-negative (mm), got {r!r}")
    return r


def metric_lipschitz(mechanism, *, weighted: bool = False) -> float:
    """``Λ`` (mm per chart unit) with ``distance(x, y) <= Λ |x - y|`` for all chart poses:
    the mechanism's ``metric_lipschitz()`` (1 for the stylus and the delta, whose metric is at
    most the chart's Euclidean distance).

    ``weighted=True``: ``Λ_W`` with ``distance(x, y) <= Λ_W |W (x - y)|`` in the error norm
    (``docs/theory.md#error-norm``): the mechanism's ``metric_lipschitz_weighted()`` where it
    has one, else ``Λ / min(w)`` (``|x - y| <= |W (x - y)| / min(w)``); ``Λ`` without weights.
    """
    w = error_weights(mechanism)
    if weighted and w is not None:
        own = getattr(mechanism, "metric_lipschitz_weighted", None)
        if own is not None:
            return _positive(mechanism, "metric_lipschitz_weighted()", own())
        return metric_lipschitz(mechanism) / float(w.min())
    fn = getattr(mechanism, "metric_lipschitz", None)
    if fn is None:
        raise InputError(f"the {mechanism_name(mechanism)} mechanism supplies no metric_lipschitz(), the bound Λ of "
                         "distance(x, y) <= Λ |x - y| that the second-order term needs")
    return _positive(mechanism, "metric_lipschitz()", fn())


def _positive(mechanism, what, value) -> float:
    value = float(value)
    if not (value > 0):  # NaN too
        raise InputError(f"{what} of the {mechanism_name(mechanism)} mechanism must be positive, got {value!r}")
    return value


def jacobian_lipschitz(mechanism, radius, nominal=None, *, weighted: bool = False) -> float:
    """``H(radius)``: the mechanism's ``jacobian_lipschitz(x0, radius)``, with
    ``σ(J(x) - J(y)) <= H distance(x, y)`` for ``x, y`` in the metric ball of that radius
    about ``x0`` (``docs/theory.md#jacobian-lipschitz``), in actuator units per mm per chart
    unit. ``inf`` where the mechanism has no bound at that radius (it returns ``inf`` or NaN,
    or raises ``ValueError``).

    ``weighted=True``: ``H_W`` with ``σ((J(x) - J(y)) W^{-1}) <= H_W distance(x, y)``, the
    Jacobian of the scaled chart ``W x`` (``docs/theory.md#error-norm``): the mechanism's
    ``jacobian_lipschitz_weighted(x0, radius)`` where it has one, else ``H / min(w)``; ``H``
    without weights."""
    check_mechanism(mechanism, validate=False)
    radius = _radius("radius", radius)
    x0 = np.asarray(mechanism.nominal if nominal is None else nominal, np.float64)
    name = "jacobian_lipschitz"
    if weighted:  # a mechanism's own weighted bound first (no weights to read: it is called often)
        if getattr(mechanism, "jacobian_lipschitz_weighted", None) is not None:
            name = "jacobian_lipschitz_weighted"
        else:
            w = error_weights(mechanism)
            if w is not None:
                return jacobian_lipschitz(mechanism, radius, nominal) / float(w.min())
    try:
        H = float(getattr(mechanism, name)(x0, radius))
    except NotImplementedError as err:
        raise InputError(f"the {mechanism_name(mechanism)} mechanism supplies no {name}(x0, radius)") from err
    except ValueError:
        return math.inf  # the mechanism's argument does not reach this radius
    return H if H >= 0 else math.inf  # NaN: no bound


def delta_lipschitz(mechanism, r, nominal=None) -> float:
    """A Lemma 1 for any mechanism (``docs/theory.md#jacobian-lipschitz``):

        σ(E(x)) <= σ(J_0^{-1}) σ(J(x) - J_0) <= σ(J_0^{-1}) H(r) r   for x in B(r),

    ``H(r)`` from :func:`jacobian_lipschitz`. In an error norm ``|W e|``
    (``error_weights``), ``σ(W E W^{-1}) <= σ(W J_0^{-1}) H_W(r) r``. Host-side float
    (``inf`` where ``H`` is)."""
    check_mechanism(mechanism, validate=False)
    r = _radius("r", r)
    if r == 0.0:
        return 0.0
    return _sigma_w(mechanism, nominal) * jacobian_lipschitz(mechanism, r, nominal, weighted=True) * r


def second_order_constant(mechanism, r, d, nominal=None) -> float:
    """``H' = Λ H(r + Λ d)``: for a true pose ``x`` in ``B(r)`` and any error ``|e| <= d``
    (chart Euclidean norm), ``|q(x + e) - q(x) - J(x) e| <= (H'/2) |e|^2``.

    Derivation (``docs/theory.md#second-order``). Along the segment ``x + t e``,
    ``R(x, e) = ∫_0^1 (J(x + t e) - J(x)) e dt``. The attachment points move at most
    ``Λ`` mm per chart unit (:func:`metric_lipschitz`), so ``distance(x + t e, x) <= Λ t |e|``
    and ``distance(x + t e, x_0) <= r + Λ d``: both ends lie in the metric ball of radius
    ``R = r + Λ d``, where ``σ(J(x + t e) - J(x)) <= H(R) Λ t |e|``. Hence
    ``|R(x, e)| <= H(R) Λ |e|^2 ∫_0^1 t dt = (Λ H(R)/2) |e|^2``. With ``Λ = 1`` (stylus,
    delta) this is ``H(r + d)``; the chart-to-metric factor ``Λ`` matters where the chart
    mixes units (a rotation vector in rad moves joints by their lever arm in mm). In an error
    norm ``|W e|`` (``error_weights``; ``d`` and ``|e|`` in it) the same argument in the
    scaled chart gives ``H' = Λ_W H_W(r + Λ_W d)`` (:func:`metric_lipschitz`,
    :func:`jacobian_lipschitz` with ``weighted=True``), bounding ``|R| <= (H'/2)|W e|^2``.
    """
    r, d = _radius("r", r), _radius("d", d)
    lam = metric_lipschitz(mechanism, weighted=True)
    return lam * jacobian_lipschitz(mechanism, r + lam * d, nominal, weighted=True)


def epsilon_lipschitz(mechanism, r, d, nominal=None) -> float:
    """The mechanism-independent second-order term (``docs/theory.md#second-order``):

        |J_0^{-1} R(x, e)| <= ε |e|,   ε(r, d) = σ(J_0^{-1}) (d/2) H',   x in B(r), |e| <= d,

    with ``H' = Λ H(r + Λ d)`` of :func:`second_order_constant` (the remainder bound
    ``|R(x, e)| <= (H'/2)|e|^2``, used once with ``|e| <= d``). In an error norm ``|W e|``,
    ``|W J_0^{-1} R| <= σ(W J_0^{-1}) (d/2) H' |W e|``. Host-side float."""
    check_mechanism(mechanism, validate=False)
    d = _radius("d", d)
    if d == 0.0:
        return 0.0
    return _sigma_w(mechanism, nominal) * 0.5 * d * second_order_constant(mechanism, r, d, nominal)


def epsilon_bound(mechanism, r, d, nominal=None) -> float:
    """The second-order term that the certified and sampled rates use: Lemma 2's ``ε`` where
    the mechanism has Lemma constants (sharper, and the stylus figures' term), else
    :func:`epsilon_lipschitz`. Host-side float."""
    if has_lemma_constants(mechanism):
        return float(epsilon(mechanism, r, d, nominal))
    return epsilon_lipschitz(mechanism, r, d, nominal)


#: Doublings of the bracket of :func:`r_star_lipschitz` (from 1 mm) before giving up on an upper end.
MAX_DOUBLINGS = 60


def r_star_lipschitz(mechanism, rho_target, d, *, tol: float = 1e-9, nominal=None) -> float:
    """The design rule with the generic constants: the largest ``r`` (mm) with
    ``δ_lip(r) + ε_lip(r, d) <= ρ*`` (:func:`delta_lipschitz`, :func:`epsilon_lipschitz`,
    ``α = 1``), by bisection to ``tol`` mm (both terms increase with ``r``, as ``H`` does).
    Any mechanism; host-side float.

    Raises:
        ValueError: ``ρ*`` outside ``(0, 1)``, or unattainable (``ε_lip(0, d) > ρ*``).
    """
    check_mechanism(mechanism, validate=False)
    rho_target = float(rho_target)
    if not 0 < rho_target < 1:
        raise InputError(f"rho_target must lie in (0, 1), got {rho_target!r}")

    d = _radius("d", d)
    tol = positive("tol", tol, unit=" (mm)")
    sigma, lam = _sigma_w(mechanism, nominal), metric_lipschitz(mechanism, weighted=True)

    def rate(r):  # delta_lipschitz + epsilon_lipschitz, with σ(W J_0^{-1}) and Λ_W computed once
        H = jacobian_lipschitz(mechanism, r, nominal, weighted=True) if r > 0 else 0.0
        second = lam * jacobian_lipschitz(mechanism, r + lam * d, nominal, weighted=True) if d > 0 else 0.0
        return sigma * H * r + sigma * 0.5 * d * second

    floor = rate(0.0)
    if not floor <= rho_target:
        raise InputError(f"rho_target = {rho_target!r} is unattainable: even at r = 0 the generic rate is {floor:.6g} "
                         f"(second-order term ε_lip(0, d) at d = {d!r})")
    lo, hi = 0.0, 1.0
    for _ in range(MAX_DOUBLINGS):
        if not rate(hi) <= rho_target:
            break
        lo, hi = hi, 2.0 * hi
    else:
        return lo
    while hi - lo > tol * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:  # adjacent floats: a smaller tol cannot be met
            break
        lo, hi = (mid, hi) if rate(mid) <= rho_target else (lo, mid)
    return lo


# --- design rules (docs/theory.md#design-rules) -------------------------------------------------------------

#: Bisection steps of :func:`r_star`: the bracket ``[0, min l_i0)`` shrinks by 2^-80.
R_STAR_BISECTIONS = 80


def n_step_factor(rho_, iters) -> jax.Array:
    """The Theorem's factor over one sensor interval, ``ρ^N`` (``|e_N| <= ρ^N |e_0|``).

    Args:
        rho_: ``(...)`` per-iteration contraction factor, ``0 <= ρ < 1`` for a guarantee.
        iters: ``N >= 1`` iterations per interval.
    """
    rho_, iters = real_array("rho", rho_), real_array("iters", iters)
    _non_negative_bound("rho", rho_)
    if is_concrete(iters) and (np.any(np.asarray(iters) < 1) or not np.all(np.asarray(iters) % 1 == 0)):
        raise InputError(f"iters must be a positive integer, got {iters!r}")
    rho_ = jnp.asarray(rho_)
    return rho_ ** jnp.asarray(iters, rho_.dtype)


def time_constant(rho_, T, iters) -> jax.Array:
    """The estimator's low-pass time constant ``τ = -T / (N ln ρ)`` (``docs/theory.md#time-constant``), seconds.

    The error after ``t = jT`` (``j`` intervals of ``N`` iterations) is at most
    ``ρ^{jN} |e_0| = exp(-t/τ) |e_0|``. Needs ``0 <= ρ < 1`` (``ρ = 0`` gives ``τ = 0``):
    with ``ρ >= 1`` nothing contracts and there is no time constant (``ValueError``).

    Args:
        rho_: ``(...)`` per-iteration factor; T: sensor interval, s; iters: ``N >= 1``.
    """
    rho_, T = real_array("rho", rho_), real_array("T", T)
    if is_concrete(rho_):
        r_np = np.asarray(rho_)
        if not np.all(np.isfinite(r_np)) or np.any(r_np < 0) or np.any(r_np >= 1):
            raise InputError(f"a time constant needs 0 <= rho < 1 (a contraction), got {rho_!r}")
    if is_concrete(T) and not (np.all(np.isfinite(np.asarray(T))) and np.all(np.asarray(T) > 0)):
        raise InputError(f"T must be a positive time in seconds, got {T!r}")
    count("iters", iters, minimum=1)
    rho_ = jnp.asarray(rho_)
    logn = jnp.log(rho_) * jnp.asarray(iters, rho_.dtype)
    # ρ = 0 contracts in one step: τ = 0 (guard the division so its gradient stays finite).
    return jnp.where(rho_ > 0, -jnp.asarray(T, rho_.dtype) / jnp.where(rho_ > 0, logn, -1.0), 0.0)


def initial_error(v, T) -> jax.Array:
    """The design rule's initial error per interval ``d = 2 v T`` (``docs/theory.md#initial-error``), mm.

    ``v``: greatest rod (end-point) speed, mm/s; ``T``: sensor interval, s. The paper's
    ``v = 2000 mm/s``, ``T = 0.25e-3 s`` give ``d = 1 mm``.
    """
    v, T = real_array("v", v), real_array("T", T)
    for name, val in (("v", v), ("T", T)):
        if is_concrete(val) and not (np.all(np.isfinite(np.asarray(val))) and np.all(np.asarray(val) > 0)):
            raise InputError(f"{name} must be positive and finite, got {val!r}")
    v = jnp.asarray(v)
    return 2.0 * v * jnp.asarray(T, v.dtype)


def refresh_intervals(r_star_, v, T) -> jax.Array:
    """``K = floor(r* / (v T))``: sensor intervals between Jacobian refreshes (``docs/theory.md#refresh``).

    An end point moves at most ``v T`` per interval, so after ``K`` intervals it is still
    within ``r*`` of where the Jacobian was taken. Returns ``int32`` (not differentiable).
    """
    initial_error(v, T)  # the same checks on v and T
    r_star_ = jnp.asarray(real_array("r_star", r_star_))
    if is_concrete(r_star_) and not np.all(np.isfinite(np.asarray(r_star_)) & (np.asarray(r_star_) >= 0)):
        raise InputError(f"r_star must be finite and non-negative (mm), got {r_star_!r}")
    step = jnp.asarray(v, r_star_.dtype) * jnp.asarray(T, r_star_.dtype)
    return jnp.floor(r_star_ / step).astype(jnp.int32)


def _rate_gap(geometry, nominal, rho_target, d, alpha, r):
    """``ρ(α; r, d) - ρ*``: increasing in ``r``, its root is ``r*``."""
    return rho(geometry, r, d, alpha, nominal) - rho_target


def _bisect(geometry, nominal, rho_target, d, alpha):
    lmin = jnp.min(nominal_rod_lengths(geometry, nominal), axis=-1)
    shape = jnp.broadcast_shapes(jnp.shape(lmin), jnp.shape(rho_target), jnp.shape(d))
    lo = jnp.zeros(shape, lmin.dtype)
    hi = jnp.broadcast_to(lmin, shape)  # ε -> ∞ as r -> min l_i0: the root lies below

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        below = _rate_gap(geometry, nominal, rho_target, d, alpha, mid) <= 0
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, _ = jax.lax.fori_loop(0, R_STAR_BISECTIONS, body, (lo, hi))
    return lo


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _r_star_root(geometry, nominal, rho_target, d, alpha):
    return _bisect(geometry, nominal, rho_target, d, alpha)


def _r_star_jvp(alpha, primals, tangents):
    # Implicit function theorem on f(r, θ) = ρ(r; θ) - ρ* = 0:  dr = -(∂f/∂θ · dθ) / (∂f/∂r).
    geometry, nominal, rho_target, d = primals
    r = _bisect(geometry, nominal, rho_target, d, alpha)
    _, df_theta = jax.jvp(lambda g, n, t, dd: _rate_gap(g, n, t, dd, alpha, r), primals, tangents)
    _, df_r = jax.jvp(lambda rr: _rate_gap(geometry, nominal, rho_target, d, alpha, rr), (r,), (jnp.ones_like(r),))
    return r, -df_theta / df_r


_r_star_root.defjvp(_r_star_jvp)
_r_star = jax.jit(_r_star_root, static_argnums=4)


def r_star(geometry, rho_target, d, alpha=1.0, nominal=None) -> jax.Array:
    """``r*(ρ*, d)``: the largest radius whose guaranteed rate is ``ρ(α; r, d) <= ρ*`` (``docs/theory.md#r-star``),

        r* = max { r : |1 - α| + α (γ(r) r + ε(r, d)) <= ρ* },   mm.

    ``ρ`` is continuous and strictly increasing in ``r`` on ``[0, min l_i0)`` (and tends to
    infinity there), so the root is unique and found by bisection to machine precision in
    jnp (jit-able, vmap-able). Its gradient with respect to the geometry, nominal, ``ρ*``
    and ``d`` comes from the implicit function theorem (``dr = -f_θ dθ / f_r``), not from
    differentiating the bisection.

    Args:
        geometry: a :class:`~hapjax.Geometry`.
        rho_target: ``ρ*``, the desired per-iteration contraction, ``0 < ρ* < 1``.
        d: initial error bound, mm (``2 v T`` by the design rule).
        alpha: step size ``α > 0`` (a Python float, not differentiated).
        nominal: ``(6,)`` nominal pose; default the geometry's.

    Raises:
        ValueError: (when concrete) ``ρ*`` outside ``(0, 1)``, ``d < 0``, or ``ρ*`` unattainable,
            i.e. ``ρ(α; 0, d) = |1 - α| + α ε(0, d) > ρ*`` even at ``r = 0``.
    """
    require_lemma_constants(geometry)
    nominal_ = _nominal(geometry, nominal)
    if is_concrete(rho_target):
        t = np.asarray(rho_target)
        if not np.all(np.isfinite(t)) or np.any(t <= 0) or np.any(t >= 1):
            raise InputError(f"rho_target must lie in (0, 1), got {rho_target!r}")
    if is_concrete(rho_target, d, alpha, geometry, nominal_):
        floor = np.asarray(rho(geometry, 0.0, d, alpha, nominal_))
        if np.any(floor > np.asarray(rho_target)):
            raise InputError(
                f"rho_target = {rho_target!r} is unattainable: even at r = 0 the guaranteed rate is "
                f"{np.max(floor):.6g} (linearisation error ε(0, d) at d = {d!r} mm, alpha = {alpha!r})"
            )
    dtype = geometry.stylus_length.dtype
    return _r_star(geometry, nominal_, jnp.asarray(rho_target, dtype), jnp.asarray(d, dtype), float(alpha))
