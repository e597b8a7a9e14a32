"""The rotary delta mechanism (the kinematics of desktop delta haptic devices).

Geometry (millimetres and radians throughout). Three motors sit on a circle of radius
``R_b`` (``base_radius``) about the z axis, in the base plane ``z = 0``, at azimuths
``φ_i = 0°, 120°, 240°``. Upper arm ``i`` (length ``l_a``, ``upper_arm``) turns in the
vertical plane through motor ``i`` and the z axis, by an angle ``θ_i`` measured **below** the
base plane (``θ_i > 0`` points the arm down). A parallelogram forearm of length ``l_f``
(``forearm``) joins the elbow to the effector, a platform that only translates, whose joints
lie on a circle of radius ``R_e`` (``effector_radius``) about its centre. The pose is the
effector centre ``x = (x, y, z)``; the workspace lies below the base, ``z < 0``.

In arm ``i``'s frame (the world turned by ``-φ_i`` about z) the motor is at ``(R_b, 0, 0)``,
the elbow at ``(R_b + l_a cos θ_i, 0, -l_a sin θ_i)`` and the forearm's lower end at
``P_i + (R_e, 0, 0)``, ``P_i = (p_x, p_y, p_z)`` the effector centre in that frame. The
constraint is ``g_i(θ_i, x) = |elbow - end|² - l_f² = 0``. With ``u = p_x - (R_b - R_e)``,
``w = -p_z`` it reads ``A cos θ + B sin θ = C`` with

    A = 2 l_a u,   B = 2 l_a w,   C = l_a² + u² + p_y² + w² - l_f²,

whose two roots are ``(cos θ, sin θ) = (A C ± B s, B C ∓ A s) / (A² + B²)``,
``s = sqrt(A² + B² - C²)``. Of the two, :meth:`Delta.lengths` takes the elbow-out root:
the larger ``cos θ``, i.e. the elbow farther out along the arm's radial direction (for the
default geometry's workspace both elbows lie on the motor's side of the z axis, so this is
the elbow farther from the z axis). It is ``σ = sign(B)`` (``+1`` at ``B = 0``) in
``(A C + σ B s, B C - σ A s)``. On it ``∂g/∂θ = A sin θ - B cos θ = -σ s``, so the arm is
singular exactly where ``s = 0`` (arm and forearm in line, the reach boundary).

Poses out of reach (``A² + B² < C²``) give ``NaN`` angles (and NaN Jacobian rows); the
solvers treat non-finite values as a status. The elbow-out choice flips between the two
mirror roots on the base plane ``z = 0`` (``B = 0``), where ``θ`` is discontinuous; keep
workspaces strictly below the base.

Every per-sample function is elementwise (the three arms are written out row by row; no
matrix product across the batch), so a sample's result does not depend on its batch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .. import _strict
from .._errors import InputError
from ._base import Box, Mechanism, _native_feasibility_kind, _native_kind, register

#: Motor azimuths ``φ_i`` of arms 1, 2, 3, degrees from +x towards +y.
ARM_ANGLES_DEG = (0.0, 120.0, 240.0)
_COS = (1.0, -0.5, -0.5)
_SIN = (0.0, math.sqrt(3.0) / 2.0, -math.sqrt(3.0) / 2.0)

#: Largest condition number of the nominal Jacobian that validation accepts.
MAX_NOMINAL_CONDITION = 1e6

#: Half width (mm) on each axis of :meth:`Delta.default_workspace` about the nominal pose.
WORKSPACE_HALF_WIDTH_MM = 40.0

#: Relative slack on the sphere-intersection discriminant before angles count as infeasible
#: (in units of ``eps · (l_f² + R²)``, ``R`` the centres' circumradius), so that round-off at
#: a tangency is not reported as infeasible.
DISCRIMINANT_SLACK = 256.0

#: Slack (in units of ``eps · l_a · l_f``) before a closed-form pose counts as reached with
#: an arm elbow-in, so that round-off at the reach boundary (where the roots meet) is not.
ELBOW_SLACK = 1e3

_DIMENSIONS = ("base_radius", "effector_radius", "upper_arm", "forearm")
_JSON_KEYS = ("base_radius_mm", "effector_radius_mm", "upper_arm_mm", "forearm_mm", "nominal_pose_mm")


def _float_dtype(*arrays):
    """The float dtype of the first floating array, else of the default float."""
    for a in arrays:
        dt = jnp.asarray(a).dtype
        if jnp.issubdtype(dt, jnp.floating):
            return dt
    return jnp.asarray(0.0).dtype


def _to_arm(i, X, Y, Z):
    """World coordinates (rows) in arm ``i``'s frame (the world turned by ``-φ_i``)."""
    c, s = _COS[i], _SIN[i]
    if i == 0:
        return X, Y, Z
    return c * X + s * Y, c * Y - s * X, Z


def _from_arm(i, vx, vy, vz):
    """Arm ``i``'s frame (rows) back to world coordinates (turned by ``+φ_i``)."""
    c, s = _COS[i], _SIN[i]
    if i == 0:
        return vx, vy, vz
    return c * vx - s * vy, s * vx + c * vy, vz


def _equal_spheres(c1, c2, c3, radius, reference):
    """Intersection nearest ``reference`` of three spheres of one ``radius`` about ``c1, c2,
    c3`` (3-tuples of rows): ``(point (3-tuple), discriminant_ok, degenerate)``.

    Equal radii put both roots on the normal to the centres' plane through their
    circumcentre ``o = c3 + ((|a|² b - |b|² a) × n) / (2 |n|²)``, ``a = c1 - c3``,
    ``b = c2 - c3``, ``n = a × b``: the roots are ``o ± Z n/|n|`` with
    ``Z² = radius² - |o - c3|²``. ``discriminant_ok`` is false where ``Z² < 0`` beyond
    round-off (the point returned is then ``o``, the nearest real point); ``degenerate``
    where the centres are (nearly) collinear.
    """

    def cross(p, q):
        return (p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0])

    def dot(p, q):
        return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]

    a = tuple(c1[k] - c3[k] for k in range(3))
    b = tuple(c2[k] - c3[k] for k in range(3))
    n = cross(a, b)
    aa, bb, nn = dot(a, a), dot(b, b), dot(n, n)
    eps = jnp.finfo(nn.dtype).eps
    degenerate = nn <= (1e3 * eps) ** 2 * aa * bb
    nn_safe = jnp.where(degenerate, 1.0, nn)
    m = cross(tuple(aa * b[k] - bb * a[k] for k in range(3)), n)
    oc = tuple(m[k] / (2.0 * nn_safe) for k in range(3))  # o - c3
    o = tuple(c3[k] + oc[k] for k in range(3))
    r2 = radius * radius
    circ2 = dot(oc, oc)
    z2 = r2 - circ2
    ok = z2 >= -DISCRIMINANT_SLACK * eps * (r2 + circ2)
    positive = z2 > 0
    Z = jnp.where(positive, jnp.sqrt(jnp.where(positive, z2, 1.0)), 0.0)
    scale = Z / jnp.sqrt(nn_safe)
    side = jnp.sign(dot(tuple(reference[k] - o[k] for k in range(3)), n))
    side = jnp.where(side == 0, 1.0, side)
    return tuple(o[k] + side * scale * n[k] for k in range(3)), ok, degenerate


@register
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Delta(Mechanism):
    """A rotary delta mechanism (see the module docstring for the kinematics). A pytree:
    every field is a float leaf that can be differentiated and batched.

    Attributes:
        base_radius: ``()`` mm, ``R_b``, radius of the motor circle about the z axis.
        effector_radius: ``()`` mm, ``R_e``, radius of the effector's joint circle.
        upper_arm: ``()`` mm, ``l_a``, motor axis to elbow.
        forearm: ``()`` mm, ``l_f``, elbow to effector joint (the parallelogram's length).
        nominal: ``(3,)`` mm, the nominal effector centre ``x0`` at which the estimator's
            fixed Jacobian is taken.

    Build one with :func:`default_delta` or :meth:`from_dict`; check a hand-made one with
    :meth:`validate`.
    """

    base_radius: jax.Array
    effector_radius: jax.Array
    upper_arm: jax.Array
    forearm: jax.Array
    nominal: jax.Array

    name: ClassVar[str] = "delta"
    pose_names: ClassVar[tuple] = ("x", "y", "z")
    pose_units: ClassVar[tuple] = ("mm", "mm", "mm")
    actuator_names: ClassVar[tuple] = ("theta1", "theta2", "theta3")
    actuator_units: ClassVar[tuple] = ("rad", "rad", "rad")
    workspace_axes: ClassVar[tuple] = ("x", "y", "z")
    workspace_units: ClassVar[tuple] = ("mm", "mm", "mm")
    design_parameters: ClassVar[tuple] = _DIMENSIONS
    has_closed_form: ClassVar[bool] = True

    # --- leaves ----------------------------------------------------------------------------
    def _dims(self, dtype):
        """``(R_b, R_e, l_a, l_f)`` as ``dtype`` scalars."""
        return tuple(jnp.asarray(getattr(self, f)).astype(dtype) for f in _DIMENSIONS)

    # --- inverse kinematics ----------------------------------------------------------------
    def _arm_rows(self, i, X, Y, Z, dims):
        """Arm ``i`` at world poses given as rows: ``(θ, cos θ, sin θ, d)``, ``d`` the
        arm-frame vector elbow - end (3-tuple), on the elbow-out root."""
        R_b, R_e, l_a, l_f = dims
        px, py, pz = _to_arm(i, X, Y, Z)
        u = px - (R_b - R_e)
        w = -pz
        A = 2.0 * l_a * u
        B = 2.0 * l_a * w
        C = l_a * l_a + u * u + py * py + w * w - l_f * l_f
        rho2 = A * A + B * B
        s = jnp.sqrt(rho2 - C * C)  # NaN out of reach
        sigma = jnp.where(B >= 0, 1.0, -1.0).astype(s.dtype)
        cos_n = A * C + sigma * B * s
        sin_n = B * C - sigma * A * s
        theta = jnp.arctan2(sin_n, cos_n)
        cos_t, sin_t = cos_n / rho2, sin_n / rho2
        d = (l_a * cos_t - u, -py, w - l_a * sin_t)
        return theta, cos_t, sin_t, d

    def _theta_rows(self, X, Y, Z):
        dtype = _float_dtype(X, Y, Z)
        X, Y, Z = (jnp.asarray(v).astype(dtype) for v in (X, Y, Z))
        dims = self._dims(dtype)
        return [self._arm_rows(i, X, Y, Z, dims)[0] for i in range(3)]

    def lengths(self, x: jax.Array) -> jax.Array:
        """Motor angles ``θ(x)``, ``(..., 3) mm -> (..., 3)`` rad, elbow-out; ``NaN`` where
        an arm cannot reach."""
        x = jnp.asarray(x)
        return jnp.stack(self._theta_rows(x[..., 0], x[..., 1], x[..., 2]), axis=-1)

    def lengths_soa(self, x: jax.Array) -> list[jax.Array]:
        """Motor angles of structure-of-arrays poses ``(3, B)``: a list of 3 rows ``(B,)``
        (the same arithmetic as :meth:`lengths`)."""
        return self._theta_rows(x[0], x[1], x[2])

    def native_kernel(self) -> str | None:
        return _native_kind(self, Delta, "delta")

    def native_feasibility(self) -> str | None:
        return _native_feasibility_kind(self, Delta, "delta")

    def native_params(self, dtype) -> jax.Array:
        """``(R_b, R_e, l_a, l_f)``, ``(4,)`` mm."""
        return jnp.stack(self._dims(dtype))

    def jacobian(self, x: jax.Array) -> jax.Array:
        """Closed-form ``∂θ/∂x``, ``(..., 3) -> (..., 3, 3)`` rad/mm (row ``i`` is arm ``i``).

        Implicit differentiation of ``g_i = |e_i(θ_i) - t_i(x)|² - l_f² = 0``:
        ``∂g/∂x = -2 R(φ_i) d``, ``∂g/∂θ = 2 d · e'(θ)`` with ``d = e - t`` in the arm frame
        and ``e' = l_a (-sin θ, 0, -cos θ)``, so ``∂θ_i/∂x = R(φ_i) d / (d · e')``.
        """
        x = jnp.asarray(x)
        dtype = _float_dtype(x)
        x = x.astype(dtype)
        dims = self._dims(dtype)
        l_a = dims[2]
        rows = []
        for i in range(3):
            _, c, s, d = self._arm_rows(i, x[..., 0], x[..., 1], x[..., 2], dims)
            dg = -l_a * (s * d[0] + c * d[2])  # d · e'
            rows.append(jnp.stack([v / dg for v in _from_arm(i, *d)], axis=-1))
        return jnp.stack(rows, axis=-2)

    # --- forward kinematics ------------------------------------------------------------------
    def closed_form(self, q, reference=None):
        """Exact forward kinematics by three-sphere intersection: ``(x, ok, degenerate)``.

        Shifting each elbow by ``R_e`` towards the z axis (``-R_e`` along its arm's radial
        direction) makes the effector centre lie on the three spheres of radius ``l_f``
        about the shifted elbows ``c_i = R(φ_i) (R_b - R_e + l_a cos θ_i, 0, -l_a sin θ_i)``.
        Of their two mirror intersections the one nearest ``reference`` (``(..., 3)`` mm,
        default the nominal pose: usually the lower root, ``z < 0``) is taken.

        Args:
            q: ``(..., 3)`` motor angles, rad.
            reference: ``(..., 3)`` pose picking the root; default :attr:`nominal`.

        Returns:
            ``x (..., 3)`` mm; ``ok (...)``: the spheres meet (no real root: ``x`` is then
            the nearest real point, the roots' common foot) **and** every arm reaches ``x``
            elbow-out (so that ``lengths(x) == q``; an elbow-in arm would give a pose of the
            mechanism that :meth:`lengths` does not describe), to round-off at the reach
            boundary; ``degenerate (...)``: the three centres are (nearly) collinear.
        """
        q = jnp.asarray(q)
        dtype = _float_dtype(q)
        q = q.astype(dtype)
        if reference is None:
            reference = self.nominal
        reference = jnp.asarray(reference).astype(dtype)
        R_b, R_e, l_a, l_f = self._dims(dtype)
        centres = []
        for i in range(3):
            t = q[..., i]
            centres.append(_from_arm(i, R_b - R_e + l_a * jnp.cos(t), jnp.zeros_like(t), -l_a * jnp.sin(t)))
        ref = tuple(reference[..., k] for k in range(3))
        point, ok, degenerate = _equal_spheres(*centres, l_f, ref)
        X, Y, Z = (jnp.broadcast_to(p, q.shape[:-1]) for p in point)
        # elbow-out check: on the elbow-out root σ (d · e') = -σ² s / 2 <= 0.
        eps = jnp.finfo(dtype).eps
        for i in range(3):
            t = q[..., i]
            px, py, pz = _to_arm(i, X, Y, Z)
            c, s = jnp.cos(t), jnp.sin(t)
            dx = R_b - R_e + l_a * c - px
            dz = -l_a * s - pz
            dg = -l_a * (s * dx + c * dz)
            sigma = jnp.where(pz <= 0, 1.0, -1.0).astype(dtype)
            ok = ok & (sigma * dg <= ELBOW_SLACK * eps * l_a * l_f)
        ok = ok & jnp.isfinite(X) & jnp.isfinite(Y) & jnp.isfinite(Z)
        return jnp.stack([X, Y, Z], axis=-1), ok, degenerate

    # --- the Theorem's metric ------------------------------------------------------------------
    def attachment_points(self, x: jax.Array) -> jax.Array:
        """``(..., 3, 3)`` mm: the three effector joints ``x + R_e (cos φ_i, sin φ_i, 0)``.
        The effector only translates, so :meth:`distance` is ``|x - y|``."""
        x = jnp.asarray(x)
        dtype = _float_dtype(x)
        x = x.astype(dtype)
        R_e = self._dims(dtype)[1]
        zero = jnp.zeros_like(R_e)
        offsets = jnp.stack([jnp.stack([R_e * _COS[i], R_e * _SIN[i], zero]) for i in range(3)])
        return x[..., None, :] + offsets

    # --- workspace -----------------------------------------------------------------------------
    def default_workspace(self) -> Box:
        """The box of ``±WORKSPACE_HALF_WIDTH_MM`` (40 mm) on each axis about the nominal.

        For :func:`default_delta` (the box ``[-40, 40]² x [-240, -160]`` mm): on an 8³ grid
        of it, corners included (tests check it), every point is reachable, ``cond J ≤ 1.84``
        (1.40 at the nominal), the motor angles span -30.0° to 53.3°, the elbows stay at
        least 165 mm from the z axis, and every arm keeps ``|∂g/∂θ| / (2 l_a l_f) ≥ 0.555``
        (the forearm at least 33.7° off the line of its upper arm, the singular
        configuration). Beyond the grid, :meth:`jacobian_lipschitz` is finite on the ball of
        radius ``40 √3`` mm about the nominal, which contains the box: its interval argument
        proves every point of the box reachable with no arm singular.
        """
        x0 = np.asarray(self.nominal, np.float64)
        h = WORKSPACE_HALF_WIDTH_MM
        return Box(lower=tuple(x0 - h), upper=tuple(x0 + h))

    # --- validation and JSON --------------------------------------------------------------------
    def validate(self, *, max_condition: float = MAX_NOMINAL_CONDITION) -> "Delta":
        """Check the mechanism outside of ``jit``; return it or raise ``ValueError``.

        Checks: each dimension a finite positive scalar; ``nominal`` three finite numbers;
        the nominal pose reachable by every arm (finite angles); the nominal Jacobian's
        condition number at most ``max_condition``. Skipped (``self`` returned) when any
        leaf is traced: validate before tracing.
        """
        leaves = jax.tree_util.tree_leaves(self)
        if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            return self
        for f in _DIMENSIONS:
            v = getattr(self, f)
            try:
                a = np.asarray(v, np.float64)
            except (TypeError, ValueError) as err:
                raise InputError(f"delta {f} must be a number (mm), got {v!r}") from err
            if a.shape != ():
                raise InputError(f"delta {f} must be a scalar, got shape {a.shape}")
            if not np.isfinite(a):
                raise InputError(f"delta {f} must be finite, got {float(a)!r}")
            if not a > 0:
                raise InputError(f"delta {f} must be positive, got {float(a)!r} mm")
        try:
            x0 = np.asarray(self.nominal, np.float64)
        except (TypeError, ValueError) as err:
            raise InputError(f"delta nominal must be 3 numbers (mm), got {self.nominal!r}") from err
        if x0.shape != (3,):
            raise InputError(f"delta nominal must have shape (3,), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise InputError(f"delta nominal must be finite, got {x0.tolist()}")
        with jax.ensure_compile_time_eval():
            q0, J0 = _nominal_check(self)
        q0, J0 = np.asarray(q0, np.float64), np.asarray(J0, np.float64)
        if not np.all(np.isfinite(q0)):
            bad = [i + 1 for i in range(3) if not np.isfinite(q0[i])]
            raise InputError(
                f"delta nominal pose {x0.tolist()} mm is out of reach of arm(s) {bad} "
                f"(no motor angle puts the forearm of length {float(self.forearm):.6g} mm there)"
            )
        cond = np.linalg.cond(J0) if np.all(np.isfinite(J0)) else np.inf
        if not np.isfinite(cond) or cond > max_condition:
            raise InputError(
                f"delta nominal Jacobian is singular or badly conditioned (condition number {cond:.3g} > "
                f"{max_condition:.3g}); move the nominal pose away from the reach boundary"
            )
        return self

    def to_dict(self) -> dict:
        """The JSON exchange format: ``{"mechanism": "delta", "base_radius_mm", "effector_radius_mm",
        "upper_arm_mm", "forearm_mm", "nominal_pose_mm": [x, y, z]}``."""
        return {
            "mechanism": self.name,
            "base_radius_mm": float(self.base_radius),
            "effector_radius_mm": float(self.effector_radius),
            "upper_arm_mm": float(self.upper_arm),
            "forearm_mm": float(self.forearm),
            "nominal_pose_mm": np.asarray(self.nominal, np.float64).tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict, *, validate: bool = True) -> "Delta":
        """Inverse of :meth:`to_dict`, strict: an unknown or missing key, a string, boolean or
        non-finite value is a ``ValueError`` naming it. ``"mechanism"`` may be omitted; if
        present it must be ``"delta"``."""
        _strict.check_keys("delta mechanism", data, _JSON_KEYS, ("mechanism",))
        if "mechanism" in data and data["mechanism"] != cls.name:
            raise InputError(f"delta mechanism: \"mechanism\" must be {cls.name!r}, got {data['mechanism']!r}")
        dims = [_strict.positive_number(k, data[k]) for k in _JSON_KEYS[:4]]
        nominal = _strict.number_array("nominal_pose_mm", data["nominal_pose_mm"], (3,))
        m = cls(*(jnp.asarray(np.float64(v)) for v in dims), nominal=jnp.asarray(nominal))
        return m.validate() if validate else m

    # --- the bounds' Lipschitz data --------------------------------------------------------------
    def chart_box(self, x0, radius):
        """A chart box holding the metric ball of ``radius`` about ``x0``: the metric is the
        Euclidean distance of the chart, so ``x0 ± radius`` per axis."""
        x0 = np.asarray(x0, np.float64)
        return x0 - float(radius), x0 + float(radius)

    def metric_lipschitz(self) -> float:
        """``distance(x, y) <= Λ |x - y|`` with ``Λ = 1``: the chart is the metric."""
        return 1.0

    def jacobian_lipschitz(self, x0, radius) -> float:
        """``H`` (rad/mm²) with ``‖J(x) - J(y)‖₂ ≤ H |x - y|`` for ``x, y`` in the ball of
        ``radius`` (mm) about ``x0`` (the metric :meth:`distance` is ``|x - y|``); ``inf``
        where the argument below does not apply (the ball leaves the reach or meets z = 0).

        Derivation. Row ``i`` of ``J`` is ``∇θ_i``. On the (convex) ball
        ``|∇θ_i(x) - ∇θ_i(y)| ≤ M_i |x - y|`` with ``M_i ≥ sup ‖∇²θ_i‖₂``, and
        ``‖ΔJ‖₂ ≤ ‖ΔJ‖_F``, so ``H = sqrt(Σ M_i²)``.

        *The Hessian, exactly.* Differentiating ``g(θ(x), x) = 0`` twice,
        ``∇²θ = -(g_xx + g_xθ ∇θᵀ + ∇θ g_xθᵀ + g_θθ ∇θ ∇θᵀ) / g_θ``. On the constraint, with
        ``d̂ = d / l_f`` (unit forearm), ``t̂ = e' / l_a`` (unit arm tangent) and
        ``c = d̂ · t̂``: ``g_θ = 2 l_a l_f c``, ``∇θ = R d̂ / (l_a c)``, ``g_xx = 2 I``,
        ``g_xθ = -2 l_a R t̂``, and ``g_θθ = 2 (l_a² + d · e'') = C`` (law of cosines:
        ``d · e'' = -(e - m) · (e - t) = -(l_a² + l_f² - |m - t|²) / 2``, ``m`` the motor).
        In the orthonormal basis ``(d̂, n̂)`` of the plane of ``d̂, t̂`` (``t̂ = c d̂ + s' n̂``,
        ``s' = sqrt(1 - c²)``) and its normal,
        ``-2 l_a l_f c ∇²θ = [[κ - 2, -2 s'/c], [-2 s'/c, 2]] ⊕ [2]`` with
        ``κ = C / (l_a² c²)``, whose spectral norm is
        ``max(2, |κ|/2 + sqrt((κ - 4)²/4 + 4 (1 - c²)/c²))``.

        *Intervals over the ball.* Everything is a function of ``D = |(u, w)|`` (in-plane
        distance from the motor axis to the shifted end) and ``|p_y|``: ``C = l_a² - l_f² +
        D² + p_y²`` and ``|g_θ| = s`` with ``s² = 4 l_a² D² - C² = (l_a + D + r)(l_a + D - r)
        (r - l_a + D)(r + l_a - D)``, ``r = sqrt(l_f² - p_y²)`` (sixteen times the squared
        area of the triangle ``l_a, D, r``). On the ball of radius ``ρ``,
        ``D ∈ [D0 - ρ, D0 + ρ]`` and ``|p_y| ∈ [|p_y0| - ρ, |p_y0| + ρ]`` (both
        1-Lipschitz). ``C`` is increasing in both, and each factor of ``s²`` is monotone in
        ``D`` and ``r``, so evaluating each at its worst corner bounds ``s`` below and above,
        giving ``c_min ≤ |c| ≤ c_max``; ``κ`` then lies in an interval, the norm above is
        convex in ``κ`` (so largest at an end) and increasing in ``1/c²``, and

            M_i = max(2, max over κ ∈ {κ_lo, κ_hi} of |κ|/2 + sqrt((κ-4)²/4 + 4(1-c_min²)/c_min²))
                  / (2 l_a l_f c_min).

        This is conservative (interval arithmetic), and tight at small ``ρ``. The ball must
        keep every factor positive (the arm never straightens or folds) and ``|p_z| > ρ`` (the
        elbow-out root is one smooth branch off ``z = 0``), else ``inf``. Evaluated in
        float64 with a ``1e-9`` relative margin for round-off. Needs concrete (untraced)
        values.
        """
        M = self.hessian_bounds(x0, radius)
        return math.sqrt(sum(v * v for v in M)) * (1.0 + 1e-9)

    def hessian_bounds(self, x0, radius) -> tuple:
        """``(M_1, M_2, M_3)`` rad/mm², ``M_i ≥ sup ‖∇²θ_i‖₂`` over the ball of ``radius``
        about ``x0`` (``inf`` where the argument does not apply); the per-arm bounds that
        :meth:`jacobian_lipschitz` combines (see there for the derivation). At ``radius = 0``
        it is the Hessian's norm at ``x0``."""
        try:
            R_b, R_e, l_a, l_f = (float(np.asarray(getattr(self, f), np.float64)) for f in _DIMENSIONS)
            x0 = np.asarray(x0, np.float64)
            rho = float(np.asarray(radius, np.float64))
        except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError) as err:
            raise InputError("jacobian_lipschitz needs concrete mechanism, x0 and radius") from err
        if x0.shape != (3,) or not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must be 3 finite numbers (mm), got {x0.tolist()}")
        if not (math.isfinite(rho) and rho >= 0):
            raise InputError(f"radius must be finite and non-negative, got {radius!r}")
        out = []
        scale = 2.0 * l_a * l_f
        for i in range(3):
            px, py, pz = _to_arm(i, *x0)
            u, w = px - (R_b - R_e), -pz
            if abs(w) <= rho:
                out.append(math.inf)
                continue
            D0 = math.hypot(u, w)
            D_lo, D_hi = max(0.0, D0 - rho), D0 + rho
            py_lo, py_hi = max(0.0, abs(py) - rho), abs(py) + rho
            if py_hi >= l_f:
                out.append(math.inf)
                continue
            r_lo, r_hi = math.sqrt(l_f * l_f - py_hi * py_hi), math.sqrt(l_f * l_f - py_lo * py_lo)
            lo = (l_a + D_lo + r_lo, l_a + D_lo - r_hi, r_lo - l_a + D_lo, r_lo + l_a - D_hi)
            if min(lo) <= 0:
                out.append(math.inf)
                continue
            hi = (l_a + D_hi + r_hi, l_a + D_hi - r_lo, r_hi - l_a + D_hi, r_hi + l_a - D_lo)
            c_min = math.sqrt(lo[0] * lo[1] * lo[2] * lo[3]) / scale
            c_max = min(1.0, math.sqrt(hi[0] * hi[1] * hi[2] * hi[3]) / scale)
            C_lo = l_a * l_a - l_f * l_f + D_lo * D_lo + py_lo * py_lo
            C_hi = l_a * l_a - l_f * l_f + D_hi * D_hi + py_hi * py_hi
            k_lo = C_lo / (l_a * l_a * (c_min * c_min if C_lo < 0 else c_max * c_max))
            k_hi = C_hi / (l_a * l_a * (c_min * c_min if C_hi > 0 else c_max * c_max))
            q2 = 4.0 * (1.0 - c_min * c_min) / (c_min * c_min)
            norm = max(2.0, *(abs(k) / 2.0 + math.sqrt((k - 4.0) ** 2 / 4.0 + q2) for k in (k_lo, k_hi)))
            out.append(norm / (scale * c_min) * (1.0 + 1e-9))
        return tuple(out)


@jax.jit
def _nominal_check(mech: Delta):
    """``(θ(x0), J(x0))`` in one compiled call, for :meth:`Delta.validate`."""
    return mech.lengths(mech.nominal), mech.jacobian(mech.nominal)


def default_delta() -> Delta:
    """hapjax's default rotary delta, of desktop-haptic size.

    ``R_b = 100`` mm, ``R_e = 35`` mm, ``l_a = 110`` mm, ``l_f = 240`` mm; nominal effector
    centre ``(0, 0, -200)`` mm, below the base, with the default workspace the box of
    ±40 mm about it (:meth:`Delta.default_workspace`). These are the proportions of the
    desktop delta haptic devices, not the dimensions of any one of them.

    Check values: ``θ(x0) = 0.286670 rad`` (16.425°) on every arm; singular values of
    ``J(x0)`` 0.012651 (vertical) and 0.009031 (twice, horizontal) rad/mm, so
    ``cond J(x0) = 1.401`` and ``σ(J(x0)^-1) = 110.73`` mm/rad;
    :meth:`Delta.jacobian_lipschitz` at the nominal gives ``H = 9.426e-5`` rad/mm² for
    radius 1 mm and ``1.1685e-4`` for 6 mm.
    """
    return Delta(
        base_radius=jnp.asarray(np.float64(100.0)),
        effector_radius=jnp.asarray(np.float64(35.0)),
        upper_arm=jnp.asarray(np.float64(110.0)),
        forearm=jnp.asarray(np.float64(240.0)),
        nominal=jnp.asarray(np.array([0.0, 0.0, -200.0])),
    ).validate()
