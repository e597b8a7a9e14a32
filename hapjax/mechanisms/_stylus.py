"""The 5-DOF stylus mechanism: the Geometry pytree, its default, validation and JSON I/O.

Layout (fixed, relied on by the closed form and the bounds): five prismatic rods pivot at
base points ``c_2 ... c_6``; rods 2 and 3 end at the stylus's left end point ``p``, rods
4, 5 and 6 at its right end point ``q``. The stylus itself is "rod 1", of fixed length
``L = |p - q|``. Units are millimetres throughout.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import _soa
from .._errors import InputError
from .._strict import check_keys, number_array, real_array
from ._base import _FEASIBILITY, Mechanism, _native_feasibility_kind, _native_kind, _owns, register, safe_norm

# --- inverse kinematics (array and structure-of-arrays forms) ---------------------------

def _rod_vectors(base_points: jax.Array, stylus_length: jax.Array, x: jax.Array) -> jax.Array:
    """``(..., 6, 3)`` rod vectors: ``p - q``, ``p - c_2``, ``p - c_3``, ``q - c_4..6``."""
    p, q = x[..., None, :3], x[..., None, 3:]
    return jnp.concatenate([p - q, p - base_points[:2], q - base_points[2:]], axis=-2)


@jax.jit  # one program per shape when called outside a trace, not one per primitive
def lengths(base_points: jax.Array, stylus_length: jax.Array, x: jax.Array) -> jax.Array:
    """``l(x) = (|p - q|, |p - c_2|, |p - c_3|, |q - c_4|, |q - c_5|, |q - c_6|)``, mm.

    ``x`` is ``(..., 6)``; the result ``(..., 6)``. ``stylus_length`` is unused (the first
    entry is measured, so that a pose off the constraint shows its stylus residual) but kept
    in the signature for mechanisms whose lengths depend on it.
    """
    del stylus_length
    return safe_norm(_rod_vectors(base_points, None, x))


@jax.jit  # one program per shape when called outside a trace, not one per primitive
def jacobian(base_points: jax.Array, stylus_length: jax.Array, x: jax.Array) -> jax.Array:
    """Closed-form ``J(x) = ∂l/∂x``, ``(..., 6, 6)``, dimensionless (docs/stylus.md#jacobian).

    Rows are unit vectors: row 1 ``[u, -u]`` with ``u = (p - q)/|p - q|``; rows 2, 3
    ``[a_i, 0]`` with ``a_i = (p - c_i)/|p - c_i|``; rows 4-6 ``[0, b_i]`` likewise for ``q``.
    """
    v = _rod_vectors(base_points, stylus_length, x)
    n = safe_norm(v, keepdims=True)
    u = v / jnp.where(n > 0, n, 1.0)  # a zero rod has a zero row rather than NaNs
    zero = jnp.zeros_like(u[..., :1, :])
    row1 = jnp.concatenate([u[..., :1, :], -u[..., :1, :]], axis=-1)
    rows_p = jnp.concatenate([u[..., 1:3, :], jnp.broadcast_to(zero, u[..., 1:3, :].shape)], axis=-1)
    rows_q = jnp.concatenate([jnp.broadcast_to(zero, u[..., 3:, :].shape), u[..., 3:, :]], axis=-1)
    return jnp.concatenate([row1, rows_p, rows_q], axis=-2)


def soa_lengths(base_points: jax.Array, x: jax.Array) -> list[jax.Array]:
    """Rod lengths of the stylus mechanism for SoA poses: ``x (6, n) -> [6 rows of (n,)]``,
    stylus first (:meth:`Geometry.lengths_soa`)."""
    px, py, pz, qx, qy, qz = (x[i] for i in range(6))
    c = base_points
    rows = [jnp.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)]
    rows += [jnp.sqrt((px - c[i, 0]) ** 2 + (py - c[i, 1]) ** 2 + (pz - c[i, 2]) ** 2) for i in (0, 1)]
    rows += [jnp.sqrt((qx - c[i, 0]) ** 2 + (qy - c[i, 1]) ** 2 + (qz - c[i, 2]) ** 2) for i in (2, 3, 4)]
    return rows


# --- exact forward kinematics: two trilaterations ----------------------------------------

#: Relative slack on the trilateration discriminant before lengths count as infeasible
#: (in units of ``eps * r^2``), so that round-off at a tangency is not reported as infeasible.
DISCRIMINANT_SLACK = 256.0


def _split(v):
    return tuple(v[..., k] for k in range(3))


def trilaterate(c1, c2, c3, r1, r2, r3, reference):
    """Intersection of three spheres nearest ``reference``.

    Args:
        c1, c2, c3: ``(..., 3)`` centres, mm.
        r1, r2, r3: ``(...)`` radii, mm.
        reference: ``(..., 3)`` point that picks one of the two mirror roots.

    Returns:
        ``(point (..., 3), discriminant_ok (...), degenerate (...))``. In the frame with
        ``e_x`` along ``c2 - c1`` and ``e_y`` towards ``c3`` in their plane, the roots are
        ``c1 + X e_x + Y e_y ± Z e_z`` with ``X = (r1² - r2² + d²)/(2d)``,
        ``Y = (r1² - r3² + i² + j²)/(2j) - i X / j`` and ``Z² = r1² - X² - Y²``.
        ``discriminant_ok`` is false where ``Z² < 0`` beyond round-off (no real root);
        ``degenerate`` where the centres are (nearly) collinear. The arithmetic is that of
        :func:`trilaterate_rows`.
    """
    point, ok, degenerate = trilaterate_rows(_split(c1), _split(c2), _split(c3), r1, r2, r3, _split(reference))
    return jnp.stack(jnp.broadcast_arrays(*point), axis=-1), ok, degenerate


def trilaterate_rows(c1, c2, c3, r1, r2, r3, reference):
    """:func:`trilaterate` on rows: points are 3-tuples of scalars or ``(...)`` arrays, radii
    ``(...)``. Written elementwise, so per-sample terms vectorise across a batch and
    geometry-only terms (scalar centres) are computed once.
    Returns ``(point (3-tuple), discriminant_ok (...), degenerate (...))``."""

    def sub(a, b):
        return tuple(a[k] - b[k] for k in range(3))

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    def unit(v):
        s = dot(v, v)
        n = jnp.where(s > 0, jnp.sqrt(jnp.where(s > 0, s, 1.0)), 0.0)
        safe = jnp.where(n > 0, n, 1.0)
        return tuple(vk / safe for vk in v), n

    ex, d = unit(sub(c2, c1))
    v3 = sub(c3, c1)
    i = dot(ex, v3)
    ey, j = unit(tuple(v3[k] - i * ex[k] for k in range(3)))
    ez = (ex[1] * ey[2] - ex[2] * ey[1], ex[2] * ey[0] - ex[0] * ey[2], ex[0] * ey[1] - ex[1] * ey[0])
    eps = jnp.asarray(jnp.finfo(r1.dtype).eps, r1.dtype)  # a float32 threshold stays float32 under NumPy 1
    degenerate = (d <= eps * (r1 + r2)) | (jnp.abs(j) <= 1e3 * eps * jnp.maximum(d, jnp.abs(i)))
    d_safe = jnp.where(degenerate, 1.0, d)
    j_safe = jnp.where(degenerate, 1.0, j)
    X = (r1**2 - r2**2 + d_safe**2) / (2 * d_safe)
    Y = (r1**2 - r3**2 + i**2 + j_safe**2) / (2 * j_safe) - i * X / j_safe
    z2 = r1**2 - X**2 - Y**2
    ok = z2 >= -DISCRIMINANT_SLACK * eps * (r1**2 + d_safe**2 + i**2 + j_safe**2)
    Z = jnp.where(z2 > 0, jnp.sqrt(jnp.where(z2 > 0, z2, 1.0)), 0.0)
    base = tuple(c1[k] + X * ex[k] + Y * ey[k] for k in range(3))
    side = jnp.sign(dot(sub(reference, base), ez))
    side = jnp.where(side == 0, 1.0, side)
    return tuple(base[k] + side * Z * ez[k] for k in range(3)), ok, degenerate


def feasible_rows(base_points, lm_b, reference):
    """``(B,)`` bool: :meth:`Geometry.feasible` for ``(B, 6)`` lengths ("real roots and
    positive lengths, or a degenerate trilateration"), with the centres as scalars;
    ``reference`` ``(6,)`` picks the roots."""
    c = [tuple(base_points[k, i] for i in range(3)) for k in range(5)]
    l = [lm_b[:, i] for i in range(6)]
    ref_p, ref_q = tuple(reference[i] for i in range(3)), tuple(reference[i] for i in range(3, 6))
    q, ok_q, deg_q = trilaterate_rows(c[2], c[3], c[4], l[3], l[4], l[5], ref_q)
    _, ok_p, deg_p = trilaterate_rows(c[0], c[1], q, l[1], l[2], l[0], ref_p)
    return (ok_q & ok_p & jnp.all(lm_b > 0, axis=-1)) | deg_q | deg_p


def closed_form(base_points, lengths, reference):
    """Both trilaterations for ``(..., 6)`` lengths; see :func:`hapjax.fk_closed_form`.

    Returns ``(x (..., 6), feasible (...), degenerate (...))``.
    """
    c = base_points
    shape = lengths.shape[:-1]

    def centre(i):
        return jnp.broadcast_to(c[i], shape + (3,))

    l = lengths
    q, ok_q, deg_q = trilaterate(centre(2), centre(3), centre(4), l[..., 3], l[..., 4], l[..., 5], reference[..., 3:])
    p, ok_p, deg_p = trilaterate(centre(0), centre(1), q, l[..., 1], l[..., 2], l[..., 0], reference[..., :3])
    return jnp.concatenate([p, q], axis=-1), ok_q & ok_p, deg_q | deg_p


def feasible(base_points, lengths) -> jax.Array:
    """``(...)`` bool: some pose has these lengths (both discriminants non-negative)."""
    _, ok, _ = closed_form(base_points, lengths, jnp.zeros_like(lengths))
    return ok


# --- structure-of-arrays forms for the maps (elementwise over (6, B) rows) ---------------

#: uint32 words per pose that :func:`ball_soa` consumes.
BALL_WORDS = 7


def poses_from_coords_soa(coords, L) -> jax.Array:
    """SoA ``(x, y, z mm, azimuth, elevation deg)`` rows -> ``(6, n)`` poses."""
    az, el = jnp.deg2rad(coords[3]), jnp.deg2rad(coords[4])
    w = (jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el))
    h = 0.5 * L
    return jnp.stack([coords[i] - h * w[i] for i in range(3)] + [coords[i] + h * w[i] for i in range(3)])


def check_azimuth_range(lower, upper, what: str = "the workspace") -> None:
    """``ValueError`` unless a box of stylus map coordinates keeps its azimuth (index 3) within
    [-180°, 180°]: the coordinates take azimuths from ``atan2``, in (-180°, 180°], so the poses
    of a box that crosses ±180° would land outside it (and in the wrong cells of a map)."""
    lo, hi = float(np.asarray(lower)[3]), float(np.asarray(upper)[3])
    if lo < -180.0 - 1e-9 or hi > 180.0 + 1e-9:
        raise InputError(
            f"{what}'s azimuth range [{lo:g}, {hi:g}] deg crosses +-180 deg, where the stylus's map coordinates "
            "(atan2, in (-180, 180]) wrap: poses past it would fall outside the box. Keep it within [-180, 180] "
            "(shifted by 360 deg, or with the geometry turned about z so that its nominal points away from -x)")


def coords_soa(x) -> list[jax.Array]:
    """``(6, n)`` poses -> 5 rows (x, y, z mm, azimuth, elevation deg)."""
    d = [x[3 + i] - x[i] for i in range(3)]
    m = [0.5 * (x[i] + x[3 + i]) for i in range(3)]
    az = jnp.rad2deg(jnp.arctan2(d[1], d[0]))
    el = jnp.rad2deg(jnp.arctan2(d[2], jnp.sqrt(d[0] * d[0] + d[1] * d[1])))
    return m + [az, el]


def jacobian_soa(base, x) -> list[list]:
    """Closed-form ``J(x)`` as a 6x6 nested list of ``(n,)`` rows, structural zeros as 0."""
    p, q = [x[i] for i in range(3)], [x[3 + i] for i in range(3)]
    vecs = [[p[j] - q[j] for j in range(3)]]
    vecs += [[p[j] - base[i, j] for j in range(3)] for i in (0, 1)]
    vecs += [[q[j] - base[i, j] for j in range(3)] for i in (2, 3, 4)]
    units = [[v / _soa.norm(vec) for v in vec] for vec in vecs]
    J = [units[0] + [-v for v in units[0]]]
    J += [u + [0, 0, 0] for u in units[1:3]]
    J += [[0, 0, 0] + u for u in units[3:]]
    return J


def ball_soa(w, x0, r, L, dtype) -> jax.Array:
    """``p`` uniform in the ball of radius ``r`` about ``p0``; ``q`` uniform (by area) on the
    cap of the sphere ``|q - p| = L`` within ``r`` of ``q0`` (never empty: the projection of
    ``q0`` onto that sphere is within ``|p - p0|`` of ``q0``). ``w``: :data:`BALL_WORDS`
    uint32 rows; ``x0`` ``(6,)``; returns ``(6, B)``."""
    z = _soa.normals(w[:4], dtype)[:3]
    r = jnp.asarray(r, dtype)
    rad = r * jnp.cbrt(_soa.uniform(w[4], dtype)) / jnp.maximum(_soa.norm(z), jnp.asarray(1e-30, dtype))
    p = [x0[i] + rad * z[i] for i in range(3)]
    c = [x0[3 + i] - p[i] for i in range(3)]
    ell = _soa.norm(c)
    ch = [ci / ell for ci in c]
    cos_b = jnp.clip((L * L + ell * ell - r * r) / (2 * L * ell), -1.0, 1.0)
    t = 1.0 - _soa.uniform(w[5], dtype) * (1.0 - cos_b)  # w·ĉ, uniform on the cap (Archimedes)
    phi = jnp.asarray(2 * np.pi, dtype) * _soa.uniform(w[6], dtype)
    # An orthonormal pair (u1, u2) perpendicular to ĉ, elementwise: helper axis z or x.
    use_z = jnp.abs(ch[2]) < 0.9
    a = [jnp.where(use_z, 0.0, 1.0), jnp.zeros_like(ell), jnp.where(use_z, 1.0, 0.0)]
    u1 = [a[1] * ch[2] - a[2] * ch[1], a[2] * ch[0] - a[0] * ch[2], a[0] * ch[1] - a[1] * ch[0]]
    n1 = _soa.norm(u1)
    u1 = [v / n1 for v in u1]
    u2 = [ch[1] * u1[2] - ch[2] * u1[1], ch[2] * u1[0] - ch[0] * u1[2], ch[0] * u1[1] - ch[1] * u1[0]]
    s = jnp.sqrt(jnp.maximum(1.0 - t * t, 0.0))
    q = [p[i] + L * (t * ch[i] + s * (jnp.cos(phi) * u1[i] + jnp.sin(phi) * u2[i])) for i in range(3)]
    return jnp.stack(p + q)


def distance_soa(x, x0) -> jax.Array:
    """``max(|p - p0|, |q - q0|)`` of SoA poses ``(6, B)`` from one pose ``x0`` ``(6,)``."""
    return jnp.maximum(_soa.norm([x[i] - x0[i] for i in range(3)]), _soa.norm([x[3 + i] - x0[3 + i] for i in range(3)]))


def ball_coordinate_box(x0, r, L) -> tuple[np.ndarray, np.ndarray]:
    """A box of map coordinates (centre mm, azimuth and elevation deg) holding the ball of
    radius ``r`` about ``x0``: the centre moves by at most ``r``, the direction by at most
    ``2 asin(r / L)``."""
    x0 = np.asarray(x0, np.float64)
    m0, w = 0.5 * (x0[:3] + x0[3:]), (x0[3:] - x0[:3]) / L
    az0, el0 = math.degrees(math.atan2(w[1], w[0])), math.degrees(math.atan2(w[2], math.hypot(w[0], w[1])))
    ang = math.degrees(2 * math.asin(min(1.0, r / L)))  # angle between w and w0
    daz = 180.0 if abs(el0) + ang >= 89.0 else ang / math.cos(math.radians(abs(el0) + ang))
    # Every azimuth (near a pole): atan2's whole range, whatever the nominal's azimuth.
    az_lo, az_hi = (-180.0, 180.0) if daz >= 180.0 else (az0 - daz, az0 + daz)
    lo = np.concatenate([m0 - r, [az_lo, max(el0 - ang, -90.0)]])
    hi = np.concatenate([m0 + r, [az_hi, min(el0 + ang, 90.0)]])
    return lo, hi


#: Base-point angles of the default geometry, degrees from +x towards +y, rods 2..6.
DEFAULT_BASE_ANGLES_DEG = (120.0, 240.0, 300.0, 0.0, 60.0)
DEFAULT_RING_RADIUS_MM = 400.0
DEFAULT_STYLUS_LENGTH_MM = 145.0
DEFAULT_NOMINAL_CENTRE_MM = (0.0, 0.0, 400.0)

#: Largest coordinate (mm) that validation accepts: a kilometre is not a haptic device, and
#: beyond it the checks below would overflow.
MAX_COORDINATE_MM = 1e6
#: Largest condition number of the nominal Jacobian that validation accepts.
MAX_NOMINAL_CONDITION = 1e6


@register
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Geometry(Mechanism):
    """The 5-DOF stylus mechanism (the paper's device). A pytree: every field is a float
    leaf that can be differentiated (geometry optimisation does) and batched.

    Pose chart: ``x = (p, q)``, the stylus's two end points in mm, with the constraint
    ``|p - q| = L`` measured as the first "rod", so that poses and actuator coordinates are
    both 6-vectors. Metric: ``max(|p - p'|, |q - q'|)`` (the end points are the attachment
    points). Map coordinates: centre ``(x, y, z)`` mm, azimuth and elevation in degrees
    (``docs/stylus.md``).

    Attributes:
        base_points: ``(5, 3)`` mm, the pivots ``c_2 ... c_6`` of rods 2..6 in that order.
        stylus_length: ``()`` mm, ``L = |p - q|``.
        nominal: ``(6,)`` mm, the nominal pose ``x0 = (p0, q0)`` at which the fixed Jacobian
            of the estimator is taken.

    Build one with :func:`default_geometry`, :func:`hexagonal_geometry` or
    :func:`load_geometry`, and check a hand-made one with :func:`validate_geometry`.
    """

    base_points: jax.Array
    stylus_length: jax.Array
    nominal: jax.Array

    name: ClassVar[str] = "stylus"
    pose_names: ClassVar[tuple] = ("px", "py", "pz", "qx", "qy", "qz")
    pose_units: ClassVar[tuple] = ("mm",) * 6
    actuator_names: ClassVar[tuple] = ("stylus", "l2", "l3", "l4", "l5", "l6")
    actuator_units: ClassVar[tuple] = ("mm",) * 6
    workspace_axes: ClassVar[tuple] = ("x", "y", "z", "azimuth", "elevation")
    workspace_units: ClassVar[tuple] = ("mm", "mm", "mm", "deg", "deg")
    design_parameters: ClassVar[tuple] = ("base_points",)
    has_closed_form: ClassVar[bool] = True
    has_lemma_constants: ClassVar[bool] = True
    default_map_axes: ClassVar[tuple] = ("azimuth", "elevation")

    def lengths(self, x: jax.Array) -> jax.Array:
        """Rod lengths ``l(x)``, ``(..., 6) -> (..., 6)`` mm; see :func:`hapjax.rod_lengths`."""
        return lengths(self.base_points, self.stylus_length, x)

    def jacobian(self, x: jax.Array) -> jax.Array:
        """Closed-form ``∂l/∂x``, ``(..., 6) -> (..., 6, 6)``; see :func:`hapjax.rod_jacobian`."""
        return jacobian(self.base_points, self.stylus_length, x)

    def lengths_soa(self, x: jax.Array) -> list[jax.Array]:
        """Rod lengths of structure-of-arrays poses ``(6, n)``: a list of 6 rows ``(n,)``.
        The fast estimator kernel's only access to the mechanism."""
        return soa_lengths(self.base_points, x)

    def native_kernel(self) -> str | None:
        return _native_kind(self, Geometry, "stylus")

    def native_params(self, dtype) -> jax.Array:
        """``c_2 .. c_6`` flat, ``(15,)`` mm."""
        return jnp.asarray(self.base_points, dtype).reshape(-1)

    def attachment_points(self, x: jax.Array) -> jax.Array:
        """``(..., 2, 3)``: the end points ``p`` and ``q``."""
        x = jnp.asarray(x)
        return jnp.stack([x[..., :3], x[..., 3:]], axis=-2)

    def coordinates(self, x: jax.Array) -> jax.Array:
        """``(..., 6)`` poses -> ``(..., 5)`` centre (mm), azimuth and elevation (deg)."""
        return centre_coordinates(x)

    def check_coordinate_box(self, lower, upper, what: str = "the workspace") -> None:
        """``ValueError`` if the box's azimuth range crosses ±180° (:func:`check_azimuth_range`)."""
        check_azimuth_range(lower, upper, what)

    def poses_from_coordinates(self, c: jax.Array) -> jax.Array:
        """Inverse of :meth:`coordinates`."""
        return centre_pose(c, self.stylus_length)

    def default_workspace(self):
        """Centres within ±40 mm of the nominal centre per axis, azimuth and elevation
        within ±30° of the nominal's (for the default geometry: the box about (0, 0, 400)
        with azimuth and elevation in ±30°)."""
        from ._workspace import Workspace

        c = np.asarray(self.coordinates(np.asarray(self.nominal, np.float64)), np.float64)
        return Workspace(centre=tuple(c[:3]), azimuth_deg=(c[3] - 30.0, c[3] + 30.0),
                         elevation_deg=(max(c[4] - 30.0, -90.0), min(c[4] + 30.0, 90.0)))

    def closed_form(self, q, reference):
        """Two trilaterations, ``(x, ok, degenerate)``; see :func:`hapjax.fk_closed_form`.
        Non-positive lengths are not ``ok``."""
        x, ok, deg = closed_form(self.base_points, q, reference)
        return x, ok & jnp.all(q > 0, axis=-1), deg

    def feasible_rows(self, q_b, reference):
        """:meth:`feasible` of a ``(B, 6)`` block with a shared ``(6,)`` reference, in rows
        (a subclass's own :meth:`feasible` where it changes the test)."""
        if not _owns(self, Geometry, _FEASIBILITY):
            return self.feasible(q_b, jnp.broadcast_to(reference, q_b.shape))
        return feasible_rows(self.base_points, q_b, reference)

    def native_feasibility(self) -> str | None:
        return _native_feasibility_kind(self, Geometry, "stylus", also=("feasible_rows",))

    # structure-of-arrays forms for the maps
    ball_words: ClassVar[int] = BALL_WORDS

    def ball_soa(self, w, x0, r, dtype):
        """``p`` uniform in the ball about ``p0``, ``q`` uniform on the feasible cap."""
        return ball_soa(w, x0, r, self.stylus_length, dtype)

    def coords_soa(self, x):
        return coords_soa(x)

    def poses_soa(self, coords):
        return poses_from_coords_soa(coords, self.stylus_length)

    def distance_soa(self, x, x0):
        return distance_soa(x, x0)

    def jacobian_soa(self, x):
        return jacobian_soa(self.base_points, x)

    def ball_coordinate_box(self, x0, r):
        return ball_coordinate_box(x0, r, float(self.stylus_length))

    def nominal_jacobians(self, nominals) -> np.ndarray:
        """``J`` of concrete poses as float64 NumPy, for checks before tracing."""
        return nominal_jacobians(self.base_points, self.stylus_length, nominals)

    def validate(self) -> "Geometry":
        return validate_geometry(self)

    def to_dict(self) -> dict:
        return geometry_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict, *, validate: bool = True) -> "Geometry":
        return geometry_from_dict(data, validate=validate)

    # --- data of the generic certified bounds (docs/certified.md#other-mechanisms) ----------
    def metric_lipschitz(self) -> float:
        """``Λ = 1`` (mm per chart mm): ``distance(x, y) = max(|p_x - p_y|, |q_x - q_y|) <= |x - y|``."""
        return 1.0

    def chart_box(self, x0, radius) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, float64 ``(6,)`` each: the chart box ``x0 ± radius``, which holds every
        pose within ``radius`` of ``x0`` in the metric (``|p - p0| <= r`` bounds each coordinate)."""
        x0, r = np.asarray(x0, np.float64), float(radius)
        return x0 - r, x0 + r

    def coordinate_dilation(self, d, workspace) -> np.ndarray:
        """``(5,)`` mm and deg: how far the map coordinates of an estimate ``x + e``,
        ``|e| <= d``, can lie from those of a workspace pose ``x``.

        Centre: ``|Δm| = |e_p + e_q| / 2 <= d / √2``. Direction: ``q - p`` (length ``L``)
        moves by ``|e_q - e_p| <= √2 d``, so ``w`` turns by at most ``ψ = asin(√2 d / L)``;
        the elevation moves by at most ``ψ`` and the azimuth by at most
        ``asin(sin ψ / cos θ_max)`` (the widest longitude of a spherical cap of radius ``ψ``
        about a direction of elevation ``|θ| <= θ_max``, the workspace's largest).
        ``ValueError`` where ``√2 d >= L`` or the cap reaches a pole."""
        L = float(self.stylus_length)
        d = float(d)
        if not math.sqrt(2.0) * d < L:
            raise InputError(f"an error of {d} mm can flip the stylus direction (L = {L} mm): no table can be certified")
        psi = math.asin(math.sqrt(2.0) * d / L)
        lo, hi = np.asarray(workspace.lower, np.float64), np.asarray(workspace.upper, np.float64)
        theta = math.radians(max(abs(lo[4]), abs(hi[4])))
        if not math.sin(psi) < math.cos(theta):
            raise InputError("the workspace reaches elevation ±90° within the estimate's error: its azimuth is undefined "
                             "there and no table can be certified")
        dphi = math.asin(math.sin(psi) / math.cos(theta))
        return np.array([d / math.sqrt(2.0)] * 3 + [math.degrees(dphi), math.degrees(psi)])

    def workspace_cell_radius(self, centre, half_widths) -> jax.Array:
        """``|a_m| + (L/2) |a_w|``, ``(...)`` mm: a bound of ``distance(x0, c)`` over the box of
        map coordinates ``|u_k - centre_k| <= a_k`` (``half_widths (..., 5)``: centre mm,
        azimuth and elevation deg), ``a_m`` the centre's and ``a_w`` the angles' half-widths
        in rad. ``w(φ, θ)`` has orthogonal partial derivatives of norms ``cos θ`` and 1, so
        ``|Δw| <= |a_w|`` on the (convex) box, and ``|Δp|, |Δq| <= |Δm| + (L/2) |Δw|``. Jit-able."""
        a = jnp.asarray(half_widths)
        return jnp.linalg.norm(a[..., :3], axis=-1) + 0.5 * self.stylus_length * jnp.linalg.norm(
            jnp.deg2rad(a[..., 3:]), axis=-1)

    def cell_metric_radius(self, centre, half_widths) -> jax.Array:
        """``max(|a_p|, |a_q|)``, ``(...)`` mm: the largest ``distance(x, centre)`` over the chart
        box ``|x_k - centre_k| <= a_k`` (``half_widths (..., 6)``), exactly."""
        a = jnp.asarray(half_widths)
        return jnp.maximum(jnp.linalg.norm(a[..., :3], axis=-1), jnp.linalg.norm(a[..., 3:], axis=-1))

    def jacobian_lipschitz(self, x0, radius) -> float:
        """``H`` (per mm) with ``σ(J(x) - J(y)) <= H distance(x, y)`` for all chart poses
        ``x, y`` (on the constraint or not) within ``R = radius`` of ``x0`` in the metric:

            H = sqrt( Σ_{i=2..6} 1/(l_i - R)^2 + 8/(L_0 - 2R)^2 ),

        ``l_i`` the rod lengths and ``L_0 = |p_0 - q_0|`` at ``x0``; ``inf`` unless
        ``R < min l_i`` and ``2R < L_0``. Derivation (``h = distance(x, y)``,
        ``σ <= ‖·‖_F``, the unit-vector inequality ``|â - b̂| <= 2|a - b|/(|a| + |b|)`` of
        ``docs/theory.md#dunkl-williams``): a rod row moves by at most ``h/(l_i - R)``, since
        its vector changes by ``|Δp| <= h`` and is at least ``l_i - R`` long at both poses; the
        stylus row ``[u, -u]`` has ``|Δ(p - q)| <= 2h`` and ``|p - q| >= L_0 - 2R``, so
        ``|Δu| <= 2h/(L_0 - 2R)`` and the row moves by ``√2`` times that. Needs concrete values.
        """
        try:
            base = np.asarray(self.base_points, np.float64)
            x0 = np.asarray(x0, np.float64)
            R = float(radius)
        except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError) as err:
            raise InputError("jacobian_lipschitz needs a concrete geometry, x0 and radius") from err
        if x0.shape != (6,) or not np.all(np.isfinite(x0)) or not (math.isfinite(R) and R >= 0):
            raise InputError(f"jacobian_lipschitz needs a finite (6,) pose and radius >= 0, got {x0.tolist()}, {radius!r}")
        rods = np.linalg.norm(np.concatenate([np.repeat(x0[None, :3], 2, 0), np.repeat(x0[None, 3:], 3, 0)]) - base,
                              axis=-1)
        L0 = float(np.linalg.norm(x0[:3] - x0[3:]))
        if R >= rods.min() or 2.0 * R >= L0:
            return math.inf
        # 1e-12 relative margin for the round-off of this float64 evaluation.
        return math.sqrt(float(np.sum(1.0 / (rods - R) ** 2)) + 8.0 / (L0 - 2.0 * R) ** 2) * (1.0 + 1e-12)


def nominal_pose(geometry: Geometry) -> jax.Array:
    """The geometry's nominal pose ``x0 = (p0, q0)``, shape ``(6,)``, mm (any mechanism:
    its nominal in its chart)."""
    from ._base import check_mechanism

    return check_mechanism(geometry, validate=False).nominal


def pose_from_centre(centre, azimuth, elevation, stylus_length) -> jax.Array:
    """End points from centre and direction (docs/stylus.md#workspace-coordinates).

    ``w = (cos θ cos φ, cos θ sin φ, sin θ)``, ``p = m - (L/2) w``, ``q = m + (L/2) w``.

    Args:
        centre: ``(..., 3)`` mm, the stylus midpoint ``m``.
        azimuth: ``(...)`` radians, ``φ`` measured from +x towards +y.
        elevation: ``(...)`` radians, ``θ`` above the ``z = 0`` plane.
        stylus_length: ``()`` mm.

    Returns:
        ``(..., 6)`` pose ``(p, q)`` in mm.
    """
    from .._checks import batch_shape

    # Checked here, outside the jit (which would hand a Python list over as a list of tracers).
    centre = jnp.asarray(real_array("centre", centre))
    azimuth, elevation = jnp.asarray(real_array("azimuth", azimuth)), jnp.asarray(real_array("elevation", elevation))
    stylus_length = jnp.asarray(real_array("stylus_length", stylus_length))
    if centre.ndim == 0 or centre.shape[-1] != 3:
        raise InputError(f"centre must have shape (..., 3), got {tuple(centre.shape)}")
    if stylus_length.ndim != 0:
        raise InputError(f"stylus_length must be a scalar (mm), got shape {tuple(stylus_length.shape)}")
    batch_shape(("centre", centre.shape[:-1]), ("azimuth", azimuth.shape), ("elevation", elevation.shape))
    return _pose_from_centre(centre, azimuth, elevation, stylus_length)


@jax.jit  # one program per shape when called outside a trace, not one per primitive
def _pose_from_centre(centre, azimuth, elevation, stylus_length) -> jax.Array:
    w = jnp.stack(
        [jnp.cos(elevation) * jnp.cos(azimuth), jnp.cos(elevation) * jnp.sin(azimuth), jnp.sin(elevation)],
        axis=-1,
    )
    half = 0.5 * jnp.asarray(stylus_length, w.dtype) * w
    return jnp.concatenate([centre - half, centre + half], axis=-1)


def centre_direction(x) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Centre, azimuth and elevation of poses; the inverse of :func:`pose_from_centre`.

    Args:
        x: ``(..., 6)`` poses ``(p, q)``, mm.

    Returns:
        ``(centre (..., 3) mm, azimuth (...) rad in (-π, π], elevation (...) rad in [-π/2, π/2])``
        of the direction ``w = (q - p)/|q - p|``.
    """
    from .._checks import as_poses

    return _centre_direction(as_poses("x", x))


@jax.jit  # one program per shape when called outside a trace, not one per primitive
def _centre_direction(x) -> tuple[jax.Array, jax.Array, jax.Array]:
    p, q = x[..., :3], x[..., 3:]
    d = q - p
    horizontal = jnp.hypot(d[..., 0], d[..., 1])
    return 0.5 * (p + q), jnp.arctan2(d[..., 1], d[..., 0]), jnp.arctan2(d[..., 2], horizontal)


def centre_coordinates(x) -> jax.Array:
    """``(..., 6)`` poses -> ``(..., 5)`` map coordinates: centre x, y, z (mm), azimuth and
    elevation (deg), from :func:`centre_direction`."""
    m, az, el = centre_direction(x)
    return jnp.concatenate([m, jnp.rad2deg(az)[..., None], jnp.rad2deg(el)[..., None]], axis=-1)


def centre_pose(c, stylus_length) -> jax.Array:
    """Inverse of :func:`centre_coordinates`: ``(..., 5)`` map coordinates (mm, mm, mm, deg,
    deg) -> ``(..., 6)`` poses, mm, for a stylus of length ``stylus_length`` mm."""
    c = jnp.asarray(c)
    return pose_from_centre(c[..., :3], jnp.deg2rad(c[..., 3]), jnp.deg2rad(c[..., 4]), stylus_length)


def hexagonal_geometry(
    ring_radius: float = DEFAULT_RING_RADIUS_MM,
    base_angles_deg: Sequence[float] = DEFAULT_BASE_ANGLES_DEG,
    base_height: float = 0.0,
    stylus_length: float = DEFAULT_STYLUS_LENGTH_MM,
    nominal=None,
    *,
    nominal_centre: Sequence[float] = DEFAULT_NOMINAL_CENTRE_MM,
    nominal_azimuth_deg: float = 0.0,
    nominal_elevation_deg: float = 0.0,
    validate: bool = True,
) -> Geometry:
    """A geometry whose base points lie on a horizontal ring.

    Args:
        ring_radius: mm, radius of the base ring, centred on the z axis.
        base_angles_deg: five angles in degrees (from +x towards +y) of the base points of
            rods 2..6, in that order.
        base_height: mm, the z of the ring plane.
        stylus_length: mm, ``L``.
        nominal: ``(6,)`` nominal pose ``(p0, q0)`` in mm. When omitted it is built from
            ``nominal_centre`` (mm), ``nominal_azimuth_deg`` and ``nominal_elevation_deg``.
        validate: run :func:`validate_geometry` on the result.
    """
    from .._checks import real_scalar

    scalars = {"ring_radius": ring_radius, "base_height": base_height, "stylus_length": stylus_length,
               "nominal_azimuth_deg": nominal_azimuth_deg, "nominal_elevation_deg": nominal_elevation_deg}
    for name, v in scalars.items():
        real_scalar(name, v)
    angles = np.deg2rad(np.asarray(real_array("base_angles_deg", base_angles_deg), dtype=np.float64))
    if angles.shape != (5,):
        raise InputError(f"base_angles_deg must hold 5 angles (rods 2..6), got shape {angles.shape}")
    if nominal is None and np.shape(real_array("nominal_centre", nominal_centre)) != (3,):
        raise InputError(f"nominal_centre must be (x, y, z) in mm, got {nominal_centre!r}")
    base = np.stack(
        [ring_radius * np.cos(angles), ring_radius * np.sin(angles), np.full(5, float(base_height))], axis=-1
    )
    if nominal is None:
        nominal = pose_from_centre(
            np.asarray(nominal_centre, np.float64),
            math.radians(nominal_azimuth_deg),
            math.radians(nominal_elevation_deg),
            stylus_length,
        )
    g = Geometry(
        base_points=jnp.asarray(base),
        stylus_length=jnp.asarray(np.asarray(stylus_length, np.float64)),
        nominal=jnp.asarray(np.asarray(nominal, np.float64)),
    )
    return validate_geometry(g) if validate else g


def default_geometry() -> Geometry:
    """hapjax's default geometry, a **reconstruction** of the paper's device.

    The paper's table of parameters did not survive; this geometry is sized to match its
    legible fragments (rods of about 517-544 mm, stylus length 145 mm). It is not the
    authors' device. Base ring of radius 400 mm in ``z = 0`` with rods 2..6 at 120°, 240°,
    300°, 0° and 60° (the vertex at 180° is empty); ``L = 145`` mm; nominal pose horizontal
    along +x, centred 400 mm above the ring centre: ``p0 = (-72.5, 0, 400)``,
    ``q0 = (72.5, 0, 400)``.

    Check values: ``l(x0) = (145, 544.294, 544.294, 544.294, 516.968, 544.294)`` mm,
    ``σ(J(x0)^-1) = 5.0024``, ``cond J(x0) = 8.33``.
    """
    return hexagonal_geometry()


def _as_float_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    value = real_array(name, value)  # complex and boolean refused (a cast would drop or convert them)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be numeric, got {value!r}") from err
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def nominal_jacobians(base_points, stylus_length, nominals) -> np.ndarray:
    """``J(x)`` of concrete poses as a float64 NumPy array, for checks run before tracing.

    One compiled call (not op-by-op dispatch), evaluated eagerly even inside a trace.
    """
    args = (np.asarray(base_points, np.float64), np.asarray(stylus_length, np.float64), np.asarray(nominals, np.float64))
    with jax.ensure_compile_time_eval():
        return np.asarray(jacobian(*args), np.float64)


def validate_geometry(geometry: Geometry, *, max_condition: float = MAX_NOMINAL_CONDITION) -> Geometry:
    """Check a geometry outside of ``jit``; return it unchanged or raise ``ValueError``.

    Checks: shapes ``(5, 3)``, ``()``, ``(6,)``; finite values; ``L > 0``; distinct base
    points; ``|p0 - q0| = L`` to 1e-6 relative; every nominal rod longer than zero; a
    nominal Jacobian whose condition number is at most ``max_condition``.
    """
    if not isinstance(geometry, Geometry):
        raise InputError(f"expected a hapjax stylus Geometry, got {type(geometry).__name__}")
    from .._checks import condition_limit

    max_condition = condition_limit("max_condition", max_condition, finite=False)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(geometry)):
        return geometry  # traced: the values are not known here; validate before tracing.
    base = _as_float_array("base_points", geometry.base_points, (5, 3))
    L = float(_as_float_array("stylus_length", geometry.stylus_length, ()))
    x0 = _as_float_array("nominal", geometry.nominal, (6,))
    if L <= 0:
        raise InputError(f"stylus_length must be positive, got {L}")
    for name, v in (("base_points", base), ("stylus_length", L), ("nominal", x0)):
        if np.max(np.abs(v)) > MAX_COORDINATE_MM:
            raise InputError(f"{name} must lie within ±{MAX_COORDINATE_MM:g} mm, got {np.asarray(v).tolist()}")
    gaps = np.where(np.eye(5, dtype=bool), np.inf, np.linalg.norm(base[:, None, :] - base[None, :, :], axis=-1))
    i, j = np.unravel_index(np.argmin(gaps), gaps.shape)
    if gaps[i, j] <= 1e-9 * max(1.0, np.abs(base).max()):
        raise InputError(f"base points of rods {i + 2} and {j + 2} coincide ({base[i].tolist()})")
    length0 = np.linalg.norm(x0[:3] - x0[3:])
    if abs(length0 - L) > 1e-6 * L:
        raise InputError(f"nominal pose has stylus length |p0 - q0| = {length0:.9g} mm, but stylus_length is {L:.9g} mm")
    rods0 = np.linalg.norm(np.concatenate([x0[None, :3].repeat(2, 0), x0[None, 3:].repeat(3, 0)]) - base, axis=-1)
    if rods0.min() <= 1e-9 * L:
        raise InputError(f"nominal pose puts an end point on the base point of rod {int(np.argmin(rods0)) + 2}")
    J0 = nominal_jacobians(base, L, x0)
    cond = np.linalg.cond(J0)
    if not np.isfinite(cond) or cond > max_condition:
        raise InputError(
            f"nominal Jacobian is singular or badly conditioned (condition number {cond:.3g} > {max_condition:.3g}); "
            "move the nominal pose or the base points"
        )
    return geometry


def geometry_to_dict(geometry: Geometry) -> dict:
    """The JSON exchange format: ``{"mechanism": "stylus", "base_points_mm": [[x, y, z] x 5],
    "stylus_length_mm": L, "nominal_pose_mm": [p0x, p0y, p0z, q0x, q0y, q0z]}``."""
    return {
        "mechanism": Geometry.name,
        "base_points_mm": np.asarray(geometry.base_points, np.float64).tolist(),
        "stylus_length_mm": float(geometry.stylus_length),
        "nominal_pose_mm": np.asarray(geometry.nominal, np.float64).tolist(),
    }


_KEYS = ("base_points_mm", "stylus_length_mm", "nominal_pose_mm")


def geometry_from_dict(data: dict, *, validate: bool = True) -> Geometry:
    """Inverse of :func:`geometry_to_dict` (the ``"mechanism"`` key is optional); raises
    ``ValueError`` naming a missing, unknown or badly typed key."""
    check_keys("a stylus geometry", data, _KEYS, ("mechanism",))
    if data.get("mechanism", Geometry.name) != Geometry.name:
        raise InputError(f"expected mechanism 'stylus', got {data['mechanism']!r}")
    g = Geometry(
        base_points=jnp.asarray(number_array("base_points_mm", data["base_points_mm"], (5, 3))),
        stylus_length=jnp.asarray(number_array("stylus_length_mm", data["stylus_length_mm"], ())),
        nominal=jnp.asarray(number_array("nominal_pose_mm", data["nominal_pose_mm"], (6,))),
    )
    return validate_geometry(g) if validate else g
