"""Workspaces and pose sampling from explicit keys (docs/stylus.md#workspace-coordinates).

A **workspace** is a box of stylus centres times ranges of azimuth and elevation. Random
samples depend only on the key and their global index (:func:`sample_workspace` through
``fold_in(key, index)``, :func:`sample_ball` through the maps' counter-based words), so sample
``i`` is the same whatever the batch it is drawn in.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import _soa
from .._checks import as_poses, count, is_concrete, positive, prng_key
from .._errors import InputError
from ._stylus import BALL_WORDS, DEFAULT_NOMINAL_CENTRE_MM, ball_soa, centre_coordinates, centre_pose

#: Names and units of the five workspace coordinates, in order.
WORKSPACE_AXES = ("x", "y", "z", "azimuth", "elevation")
WORKSPACE_UNITS = ("mm", "mm", "mm", "deg", "deg")


@dataclasses.dataclass(frozen=True)
class Workspace:
    """A box of stylus poses in (centre, direction) coordinates.

    Attributes:
        centre: ``(3,)`` mm, centre of the box of stylus midpoints ``m``.
        half_widths: ``(3,)`` mm, half extent of the box on each axis.
        azimuth_deg: ``(lo, hi)`` degrees, range of the azimuth ``φ``.
        elevation_deg: ``(lo, hi)`` degrees, range of the elevation ``θ`` (within ±90).
    """

    centre: tuple = DEFAULT_NOMINAL_CENTRE_MM
    half_widths: tuple = (40.0, 40.0, 40.0)
    azimuth_deg: tuple = (-30.0, 30.0)
    elevation_deg: tuple = (-30.0, 30.0)

    def __post_init__(self):
        from .._strict import real_array

        for name, n in (("centre", 3), ("half_widths", 3), ("azimuth_deg", 2), ("elevation_deg", 2)):
            v = np.asarray(real_array(f"Workspace.{name}", getattr(self, name)), np.float64)
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise InputError(f"Workspace.{name} must be {n} finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(float(a) for a in v))
        if min(self.half_widths) < 0:
            raise InputError(f"Workspace.half_widths must be non-negative, got {self.half_widths}")
        for name in ("azimuth_deg", "elevation_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise InputError(f"Workspace.{name} must be (lo, hi) with lo <= hi, got {(lo, hi)}")
        if self.elevation_deg[0] < -90 or self.elevation_deg[1] > 90:
            raise InputError(f"Workspace.elevation_deg must lie within [-90, 90], got {self.elevation_deg}")

    @property
    def lower(self) -> np.ndarray:
        """``(5,)`` lower corner in (x, y, z mm, azimuth, elevation deg)."""
        c, h = np.asarray(self.centre), np.asarray(self.half_widths)
        return np.concatenate([c - h, [self.azimuth_deg[0], self.elevation_deg[0]]])

    @property
    def upper(self) -> np.ndarray:
        """``(5,)`` upper corner in (x, y, z mm, azimuth, elevation deg)."""
        c, h = np.asarray(self.centre), np.asarray(self.half_widths)
        return np.concatenate([c + h, [self.azimuth_deg[1], self.elevation_deg[1]]])


def default_workspace() -> Workspace:
    """Centre within ±40 mm of (0, 0, 400) per axis, azimuth and elevation ±30° (docs/stylus.md#default-workspace)."""
    return Workspace()


def poses_from_coordinates(coords, stylus_length) -> jax.Array:
    """``(..., 5)`` workspace coordinates (mm, mm, mm, deg, deg) -> ``(..., 6)`` poses."""
    return centre_pose(coords, stylus_length)


def workspace_coordinates(x) -> jax.Array:
    """``(..., 6)`` poses -> ``(..., 5)`` (centre x, y, z mm; azimuth, elevation deg)."""
    return _workspace_coordinates(as_poses("x", x))  # checked outside the jit (lists would arrive as tracers)


@jax.jit  # one program per shape, not one per primitive
def _workspace_coordinates(x) -> jax.Array:
    return centre_coordinates(x)


def _uniform_rows(key, indices, width, dtype):
    """``(n, width)`` uniforms in [0, 1), row ``i`` a function of ``(key, indices[i])`` only."""
    return jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (width,), dtype))(indices)


def _check_start(start, n: int) -> None:
    """``ValueError`` unless ``start`` is an integer with ``0 <= start`` and ``start + n <= 2^32``
    (indices are uint32: beyond, they would wrap onto other samples)."""
    if isinstance(start, bool) or np.ndim(start) != 0:
        raise InputError(f"start must be a non-negative integer, got {start!r}")
    if is_concrete(start):
        if not (isinstance(start, (int, np.integer)) or jnp.issubdtype(jnp.result_type(start), jnp.integer)):
            raise InputError(f"start must be a non-negative integer, got {start!r}")
        if not 0 <= int(start) <= 2**32 - int(n):
            raise InputError(f"start must satisfy 0 <= start and start + n <= 2**32, got start = {start!r}, n = {n}")


def _check_workspace(workspace) -> None:
    if not isinstance(workspace, Workspace):
        raise InputError(f"workspace must be a hapjax Workspace (hj.default_workspace(), hj.Workspace(...)), "
                         f"got {type(workspace).__name__}")


def _check_length_and_dtype(stylus_length, dtype) -> None:
    if is_concrete(stylus_length):
        positive("stylus_length", stylus_length, unit=" (mm)")
    _check_dtype(dtype)


def _check_dtype(dtype) -> None:
    """``None`` (the default float) or float32/float64, else ``ValueError``."""
    if dtype is not None:
        try:
            dt = jnp.dtype(dtype)
        except TypeError:
            raise InputError(f"dtype must be float32 or float64, got {dtype!r}") from None
        if dt not in (jnp.float32, jnp.float64):
            raise InputError(f"dtype must be float32 or float64, got {dt}")


def sample_workspace(key, workspace: Workspace, n: int, stylus_length=145.0, *, start: int = 0, dtype=None) -> jax.Array:
    """Uniform poses in (centre, azimuth, elevation) over ``workspace``.

    Args:
        key: a ``jax.random`` key.
        workspace: the :class:`Workspace`.
        n: number of poses.
        stylus_length: mm, ``L`` of the geometry.
        start: global index of the first pose; pose ``i`` depends only on ``(key, start + i)``.
        dtype: float dtype of the result (default: the default float dtype).

    Returns:
        ``(n, 6)`` poses ``(p, q)``, mm.
    """
    prng_key(key)
    _check_workspace(workspace)
    n = count("n", n)
    _check_start(start, n)
    _check_length_and_dtype(stylus_length, dtype)
    # One program per size class (the samples are index-based: the first n are the same).
    return _soa.first(_sample_workspace(key, workspace, _soa.size_class(n), stylus_length, start=start, dtype=dtype), n)


@functools.partial(jax.jit, static_argnames=("workspace", "n", "dtype"))
def _sample_workspace(key, workspace: Workspace, n: int, stylus_length=145.0, *, start: int = 0, dtype=None):
    dtype = jnp.result_type(float) if dtype is None else dtype
    idx = jnp.arange(n, dtype=jnp.uint32) + jnp.asarray(start).astype(jnp.uint32)
    u = _uniform_rows(key, idx, 5, dtype)
    lo, hi = jnp.asarray(workspace.lower, dtype), jnp.asarray(workspace.upper, dtype)
    return poses_from_coordinates(lo + u * (hi - lo), jnp.asarray(stylus_length, dtype))


def grid_workspace(workspace: Workspace, shape, stylus_length=145.0, dtype=None) -> jax.Array:
    """A regular grid of cell-centred poses over ``workspace``.

    ``shape`` is 5 counts (x, y, z, azimuth, elevation); the result is
    ``(prod(shape), 6)`` poses, last axis fastest.
    """
    try:
        shape = tuple(count("grid shape", s) for s in shape)
    except TypeError:
        raise InputError(f"grid shape must be 5 positive counts (x, y, z, azimuth, elevation), got {shape!r}") from None
    if len(shape) != 5 or min(shape) < 1:
        raise InputError(f"grid shape must be 5 positive counts, got {shape}")
    _check_workspace(workspace)
    _check_length_and_dtype(stylus_length, dtype)
    dtype = jnp.result_type(float) if dtype is None else dtype
    lo, hi = workspace.lower, workspace.upper
    axes = [lo[i] + (np.arange(s) + 0.5) / s * (hi[i] - lo[i]) for i, s in enumerate(shape)]
    coords = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 5)
    return poses_from_coordinates(jnp.asarray(coords, dtype), jnp.asarray(stylus_length, dtype))


def theorem_distance(x, nominal, mechanism=None) -> jax.Array:
    """The Theorem's metric ``max(|p - p0|, |q - q0|)``, mm; broadcasts ``(..., 6)``.

    Without ``mechanism`` the poses are the stylus's ``(p, q)``. A Gough-Stewart pose is six
    numbers too, but mixes mm and rad: pass its mechanism, whose metric
    (:meth:`hapjax.Mechanism.distance`, the largest joint displacement) is then used."""
    from .._checks import batch_shape

    if mechanism is not None:
        from ._base import check_mechanism

        mechanism = check_mechanism(mechanism, "mechanism", validate=False)
        x = as_poses("x", x, width=mechanism.n)
        nominal = as_poses("nominal", nominal, x.dtype, width=mechanism.n)
        batch_shape(("x", x.shape[:-1]), ("nominal", nominal.shape[:-1]))
        return mechanism.astype(x.dtype).distance(x, nominal)
    x = as_poses("x", x)
    nominal = as_poses("nominal", nominal, x.dtype)
    batch_shape(("x", x.shape[:-1]), ("nominal", nominal.shape[:-1]))
    dp = jnp.linalg.norm(x[..., :3] - nominal[..., :3], axis=-1)
    dq = jnp.linalg.norm(x[..., 3:] - nominal[..., 3:], axis=-1)
    return jnp.maximum(dp, dq)


def nearest_nominal(x, nominals, mechanism=None) -> tuple[jax.Array, jax.Array]:
    """Index of the nominal nearest each pose in the Theorem's metric, and that distance.

    Args:
        x: ``(..., 6)`` poses; nominals: ``(M, 6)``; without ``mechanism``, the stylus's
            ``(p, q)``. mechanism: the mechanism whose poses (``(..., n)``, ``(M, n)``) and
            metric to use (:func:`theorem_distance`).

    Returns:
        ``(index (...) int32, r (...) mm)``; ties go to the lowest index.
    """
    if mechanism is not None:
        from ._base import check_mechanism

        mechanism = check_mechanism(mechanism, "mechanism", validate=False)
    n = 6 if mechanism is None else mechanism.n
    x = as_poses("x", x, width=n)
    nominals = as_poses("nominals", nominals, x.dtype, width=n)
    if nominals.ndim != 2 or nominals.shape[0] < 1:
        raise InputError(f"nominals must be (M, {n}) with M >= 1, got {tuple(nominals.shape)}")
    if is_concrete(nominals):
        finite = np.all(np.isfinite(np.asarray(nominals)), axis=1)
        if not finite.all():
            raise InputError(f"nominals must be finite: nominal {int(np.argmin(finite))} holds NaN or inf")
    r = theorem_distance(x[..., None, :], nominals, mechanism)
    idx = jnp.argmin(r, axis=-1).astype(jnp.int32)
    return idx, jnp.take_along_axis(r, idx[..., None], axis=-1)[..., 0]


def random_directions(key, shape, d=1.0, dtype=None) -> jax.Array:
    """``shape + (6,)`` vectors uniform on the sphere of radius ``d`` (mm) in R^6."""
    prng_key(key)
    _check_dtype(dtype)
    dtype = jnp.result_type(float) if dtype is None else dtype
    try:
        shape = tuple(count("shape", s) for s in shape)
    except TypeError:
        raise InputError(f"shape must be a tuple of counts, got {shape!r}") from None
    if np.ndim(d) != 0:
        raise InputError(f"d must be a scalar radius (mm), got shape {np.shape(d)}")
    if is_concrete(d):
        positive("d", d, unit=" (mm)")
    z = jax.random.normal(key, shape + (6,), dtype)
    return d * z / jnp.linalg.norm(z, axis=-1, keepdims=True)


@functools.partial(jax.jit, static_argnames="n")
def _ball(key_data, nominal, r, start, mechanism, n: int) -> jax.Array:
    dtype = nominal.dtype
    index = jnp.arange(n, dtype=jnp.uint32) + start.astype(jnp.uint32)
    r = jnp.asarray(r, dtype)
    if mechanism is None:  # the stylus of the nominal's length
        w = _soa.words(key_data, index, _soa.POSE_STREAM, BALL_WORDS)
        x = ball_soa(w, nominal, r, _soa.norm([nominal[3 + i] - nominal[i] for i in range(3)]), dtype)
    else:
        mechanism = mechanism.astype(dtype)
        w = _soa.words(key_data, index, _soa.POSE_STREAM, mechanism.ball_words)
        x = mechanism.ball_soa(w, nominal, r, dtype)
    return x.T


def sample_ball(key, nominal, r, n: int, *, start: int = 0, mechanism=None) -> jax.Array:
    """``n`` poses of the Theorem's metric ball of radius ``r`` about ``nominal``.

    The one ball sampler of hapjax: the mechanism's ``ball_soa`` (the maps' ball poses) fed
    with counter-based Threefry words of the key's data (``docs/maps.md#samples``). Pose
    ``i`` depends only on ``(key, start + i)``, so a pose is the same whatever the batch it is
    drawn in, and ``sample_ball(jax.random.key(s), ...)`` draws the poses of a ball map of
    seed ``s``.

    Without ``mechanism``, the stylus ball ``|p - p0| <= r``, ``|q - q0| <= r``,
    ``|p - q| = L = |p0 - q0|`` (``docs/stylus.md#metric``): ``p`` uniform in its ball, ``q``
    uniform by area on the cap of the sphere ``|q - p| = L`` within ``r`` of ``q0``, sampled
    exactly (never empty, no rejection). With
    a ``mechanism``, its ball ``distance(x, nominal) <= r`` by its ``ball_soa``: the same for
    the stylus (with its ``stylus_length``), by default ``ball_from_normals`` (a chart
    direction and the radius fraction ``u^(1/n)``, ``docs/mechanisms.md#metric``).

    Jit-able with ``n`` static; the arguments are checked before tracing where concrete.

    Args:
        key: a ``jax.random`` key (the default ``threefry2x32`` implementation).
        nominal: ``(n_dof,)`` nominal pose, mm (``(6,)`` for the stylus); ``None`` with a
            ``mechanism``: its own nominal.
        r: radius, mm, finite and positive.
        n: number of poses, ``>= 0``.
        start: global index of the first pose.
        mechanism: a hapjax mechanism whose ball to sample; default the stylus.

    Returns:
        ``(n, n_dof)`` poses, mm, in the nominal's dtype (integers promoted to the default
        float dtype).
    """
    from ._base import check_mechanism

    if mechanism is not None:
        check_mechanism(mechanism, "mechanism", validate=False)
        if nominal is None:
            nominal = mechanism.nominal
    elif nominal is None:
        raise InputError("sample_ball needs a nominal pose (or a mechanism whose nominal to use)")
    width = 6 if mechanism is None else mechanism.n
    nominal = as_poses("nominal", nominal, width=width)
    if nominal.shape != (width,):
        raise InputError(f"nominal must be one pose of shape ({width},), got {tuple(nominal.shape)}")
    if is_concrete(nominal) and not np.all(np.isfinite(np.asarray(nominal))):
        raise InputError(f"nominal must be finite, got {np.asarray(nominal).tolist()}")
    n = count("n", n)
    if np.ndim(r) != 0:
        raise InputError(f"r must be a scalar radius (mm), got shape {np.shape(r)}")
    if is_concrete(r) and not (math.isfinite(float(r)) and float(r) > 0):
        raise InputError(f"r must be finite and positive (mm), got {r!r}")
    _check_start(start, n)
    key_data = jax.random.key_data(prng_key(key))
    if key_data.shape != (2,) or key_data.dtype != jnp.uint32:
        raise InputError("key must be one jax.random key of the default threefry2x32 implementation "
                         f"(jax.random.key(seed)), got key data of shape {tuple(key_data.shape)}")
    return _soa.first(_ball(key_data, nominal, r, jnp.asarray(start), mechanism, _soa.size_class(n)), n)
