"""The 5-DOF stylus mechanism: the Geometry pytree, its default, validation and JSON I/O.

Layout (fixed, relied on by the closed form and the bounds): five prismatic rods pivot at
base points ``c_2 ... c_6``; rods 2 and 3 end at the stylus's left end point ``p``, rods
4, 5 and 6 at its right end point ``q``. The stylus itself is "rod 1", of fixed length
``L = |p - q|``. Units are millimetres throughout.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..estimator import _kernel

from ..mechanisms import _rods as _kinematics

#: Base-point angles of the default geometry, degrees from +x towards +y, rods 2..6.
DEFAULT_BASE_ANGLES_DEG = (120.0, 240.0, 300.0, 0.0, 60.0)
DEFAULT_RING_RADIUS_MM = 400.0
DEFAULT_STYLUS_LENGTH_MM = 145.0
DEFAULT_NOMINAL_CENTRE_MM = (0.0, 0.0, 400.0)

#: Largest condition number of the nominal Jacobian that validation accepts.
MAX_NOMINAL_CONDITION = 1e6


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Geometry:
    """A 5-DOF stylus mechanism. A pytree: every field is a float leaf that can be
    differentiated (geometry optimisation does) and batched.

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

    def lengths(self, x: jax.Array) -> jax.Array:
        """Rod lengths ``l(x)``, ``(..., 6) -> (..., 6)`` mm; see :func:`hapjax.rod_lengths`."""
        return _kinematics.lengths(self.base_points, self.stylus_length, x)

    def jacobian(self, x: jax.Array) -> jax.Array:
        """Closed-form ``∂l/∂x``, ``(..., 6) -> (..., 6, 6)``; see :func:`hapjax.rod_jacobian`."""
        return _kinematics.jacobian(self.base_points, self.stylus_length, x)

    def lengths_soa(self, x: jax.Array) -> list[jax.Array]:
        """Rod lengths of structure-of-arrays poses ``(6, n)``: a list of 6 rows ``(n,)``.
        The fast estimator kernel's only access to the mechanism."""
        return _kernel.soa_lengths(self.base_points, x)

    def astype(self, dtype) -> "Geometry":
        """The same geometry with every leaf cast to ``dtype``."""
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), self)


def nominal_pose(geometry: Geometry) -> jax.Array:
    """The geometry's nominal pose ``x0 = (p0, q0)``, shape ``(6,)``, mm."""
    return geometry.nominal


def pose_from_centre(centre, azimuth, elevation, stylus_length) -> jax.Array:
    """End points from centre and direction (MATH.md §1).

    ``w = (cos θ cos φ, cos θ sin φ, sin θ)``, ``p = m - (L/2) w``, ``q = m + (L/2) w``.

    Args:
        centre: ``(..., 3)`` mm, the stylus midpoint ``m``.
        azimuth: ``(...)`` radians, ``φ`` measured from +x towards +y.
        elevation: ``(...)`` radians, ``θ`` above the ``z = 0`` plane.
        stylus_length: ``()`` mm.

    Returns:
        ``(..., 6)`` pose ``(p, q)`` in mm.
    """
    centre = jnp.asarray(centre)
    azimuth, elevation = jnp.asarray(azimuth), jnp.asarray(elevation)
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
    x = jnp.asarray(x)
    p, q = x[..., :3], x[..., 3:]
    d = q - p
    horizontal = jnp.hypot(d[..., 0], d[..., 1])
    return 0.5 * (p + q), jnp.arctan2(d[..., 1], d[..., 0]), jnp.arctan2(d[..., 2], horizontal)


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
    angles = np.deg2rad(np.asarray(base_angles_deg, dtype=np.float64))
    if angles.shape != (5,):
        raise ValueError(f"base_angles_deg must hold 5 angles (rods 2..6), got shape {angles.shape}")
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
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be numeric, got {value!r}") from err
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


_jacobian_jit = jax.jit(_kinematics.jacobian)


def nominal_jacobians(base_points, stylus_length, nominals) -> np.ndarray:
    """``J(x)`` of concrete poses as a float64 NumPy array, for checks run before tracing.

    One compiled call (not op-by-op dispatch), evaluated eagerly even inside a trace.
    """
    args = (np.asarray(base_points, np.float64), np.asarray(stylus_length, np.float64), np.asarray(nominals, np.float64))
    with jax.ensure_compile_time_eval():
        return np.asarray(_jacobian_jit(*args), np.float64)


def validate_geometry(geometry: Geometry, *, max_condition: float = MAX_NOMINAL_CONDITION) -> Geometry:
    """Check a geometry outside of ``jit``; return it unchanged or raise ``ValueError``.

    Checks: shapes ``(5, 3)``, ``()``, ``(6,)``; finite values; ``L > 0``; distinct base
    points; ``|p0 - q0| = L`` to 1e-6 relative; every nominal rod longer than zero; a
    nominal Jacobian whose condition number is at most ``max_condition``.
    """
    if not isinstance(geometry, Geometry):
        raise ValueError(f"expected a hapjax Geometry, got {type(geometry).__name__}")
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(geometry)):
        return geometry  # traced: the values are not known here; validate before tracing.
    base = _as_float_array("base_points", geometry.base_points, (5, 3))
    L = float(_as_float_array("stylus_length", geometry.stylus_length, ()))
    x0 = _as_float_array("nominal", geometry.nominal, (6,))
    if L <= 0:
        raise ValueError(f"stylus_length must be positive, got {L}")
    gaps = np.where(np.eye(5, dtype=bool), np.inf, np.linalg.norm(base[:, None, :] - base[None, :, :], axis=-1))
    i, j = np.unravel_index(np.argmin(gaps), gaps.shape)
    if gaps[i, j] <= 1e-9 * max(1.0, np.abs(base).max()):
        raise ValueError(f"base points of rods {i + 2} and {j + 2} coincide ({base[i].tolist()})")
    length0 = np.linalg.norm(x0[:3] - x0[3:])
    if abs(length0 - L) > 1e-6 * L:
        raise ValueError(f"nominal pose has stylus length |p0 - q0| = {length0:.9g} mm, but stylus_length is {L:.9g} mm")
    rods0 = np.linalg.norm(np.concatenate([x0[None, :3].repeat(2, 0), x0[None, 3:].repeat(3, 0)]) - base, axis=-1)
    if rods0.min() <= 1e-9 * L:
        raise ValueError(f"nominal pose puts an end point on the base point of rod {int(np.argmin(rods0)) + 2}")
    J0 = nominal_jacobians(base, L, x0)
    cond = np.linalg.cond(J0)
    if not np.isfinite(cond) or cond > max_condition:
        raise ValueError(
            f"nominal Jacobian is singular or badly conditioned (condition number {cond:.3g} > {max_condition:.3g}); "
            "move the nominal pose or the base points"
        )
    return geometry


def geometry_to_dict(geometry: Geometry) -> dict:
    """The JSON exchange format: ``{"base_points_mm": [[x, y, z] x 5], "stylus_length_mm": L,
    "nominal_pose_mm": [p0x, p0y, p0z, q0x, q0y, q0z]}``."""
    return {
        "base_points_mm": np.asarray(geometry.base_points, np.float64).tolist(),
        "stylus_length_mm": float(geometry.stylus_length),
        "nominal_pose_mm": np.asarray(geometry.nominal, np.float64).tolist(),
    }


def geometry_from_dict(data: dict, *, validate: bool = True) -> Geometry:
    """Inverse of :func:`geometry_to_dict`; raises ``ValueError`` naming a missing or bad key."""
    if not isinstance(data, dict):
        raise ValueError(f"a geometry must be a JSON object, got {type(data).__name__}")
    keys = ("base_points_mm", "stylus_length_mm", "nominal_pose_mm")
    missing = [k for k in keys if k not in data]
    if missing:
        raise ValueError(f"geometry JSON lacks {', '.join(missing)} (expects {', '.join(keys)})")
    g = Geometry(
        base_points=jnp.asarray(_as_float_array("base_points_mm", data["base_points_mm"], (5, 3))),
        stylus_length=jnp.asarray(_as_float_array("stylus_length_mm", data["stylus_length_mm"], ())),
        nominal=jnp.asarray(_as_float_array("nominal_pose_mm", data["nominal_pose_mm"], (6,))),
    )
    return validate_geometry(g) if validate else g


def save_geometry(geometry: Geometry, path: str | os.PathLike) -> None:
    """Write ``geometry`` to ``path`` as JSON (see :func:`geometry_to_dict`), atomically."""
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w") as f:
        json.dump(geometry_to_dict(geometry), f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def load_geometry(path: str | os.PathLike, *, validate: bool = True) -> Geometry:
    """Read a geometry JSON file written by :func:`save_geometry` (or by hand)."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{os.fspath(path)} is not valid JSON: {err}") from err
    return geometry_from_dict(data, validate=validate)
