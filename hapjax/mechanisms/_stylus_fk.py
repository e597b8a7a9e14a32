"""Exact forward kinematics of the stylus mechanism by two trilaterations (MATH.md §3).

``q`` is an intersection of the spheres about ``c_4, c_5, c_6`` with radii ``l_4, l_5, l_6``;
then ``p`` is an intersection of the spheres about ``c_2, c_3, q`` with radii ``l_2, l_3, L``.
Each has two mirror roots; the one nearest a reference pose is taken.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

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
    eps = jnp.finfo(r1.dtype).eps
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
    """``(B,)`` bool: "real roots or a degenerate trilateration" for ``(B, 6)`` lengths, with
    the centres as scalars; ``reference`` ``(6,)`` picks the roots."""
    c = [tuple(base_points[k, i] for i in range(3)) for k in range(5)]
    l = [lm_b[:, i] for i in range(6)]
    ref_p, ref_q = tuple(reference[i] for i in range(3)), tuple(reference[i] for i in range(3, 6))
    q, ok_q, deg_q = trilaterate_rows(c[2], c[3], c[4], l[3], l[4], l[5], ref_q)
    _, ok_p, deg_p = trilaterate_rows(c[0], c[1], q, l[1], l[2], l[0], ref_p)
    return (ok_q & ok_p) | deg_q | deg_p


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
