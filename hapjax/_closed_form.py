"""Exact forward kinematics of the stylus mechanism by two trilaterations (MATH.md §3).

``q`` is an intersection of the spheres about ``c_4, c_5, c_6`` with radii ``l_4, l_5, l_6``;
then ``p`` is an intersection of the spheres about ``c_2, c_3, q`` with radii ``l_2, l_3, L``.
Each has two mirror roots; the one nearest a reference pose is taken.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._kinematics import safe_norm

#: Relative slack on the trilateration discriminant before lengths count as infeasible
#: (in units of ``eps * r^2``), so that round-off at a tangency is not reported as infeasible.
DISCRIMINANT_SLACK = 256.0


def _unit(v):
    n = safe_norm(v, keepdims=True)
    return v / jnp.where(n > 0, n, 1.0), n[..., 0]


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
        ``degenerate`` where the centres are (nearly) collinear.
    """
    ex, d = _unit(c2 - c1)
    v3 = c3 - c1
    i = jnp.sum(ex * v3, axis=-1)
    ey, j = _unit(v3 - i[..., None] * ex)
    ez = jnp.cross(ex, ey)
    eps = jnp.finfo(ex.dtype).eps
    degenerate = (d <= eps * (r1 + r2)) | (jnp.abs(j) <= 1e3 * eps * jnp.maximum(d, jnp.abs(i)))
    d_safe = jnp.where(degenerate, 1.0, d)  # keep the unused branch finite under grad
    j_safe = jnp.where(degenerate, 1.0, j)
    X = (r1**2 - r2**2 + d_safe**2) / (2 * d_safe)
    Y = (r1**2 - r3**2 + i**2 + j_safe**2) / (2 * j_safe) - i * X / j_safe
    z2 = r1**2 - X**2 - Y**2
    ok = z2 >= -DISCRIMINANT_SLACK * eps * (r1**2 + d_safe**2 + i**2 + j_safe**2)
    z2_pos = jnp.maximum(z2, 0.0)
    # sqrt'(0) is inf: feed the sqrt a safe value at the tangency and pick 0 there.
    Z = jnp.where(z2_pos > 0, jnp.sqrt(jnp.where(z2_pos > 0, z2_pos, 1.0)), 0.0)
    base = c1 + X[..., None] * ex + Y[..., None] * ey
    side = jnp.sign(jnp.sum((reference - base) * ez, axis=-1))
    side = jnp.where(side == 0, 1.0, side)
    return base + (side * Z)[..., None] * ez, ok, degenerate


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
