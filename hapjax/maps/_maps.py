"""Workspace-wide convergence maps: sampling, per-sample metrics and sharded chunks.

A **sample** is one (true pose, initial error) pair run for ``N`` iterations of the
fixed-Jacobian estimator (MATH.md §3, §7). A map has ``poses × k`` samples, ``k`` =
errors per pose (+1 for the worst linear direction). Sample ``s`` belongs to pose
``s // k``; everything about it is a function of ``(seed, s)`` alone:

- randomness is counter based: Threefry-2x32 of the key on the counter
  ``(global index, stream · 2^16 + word block)`` (:func:`_words`), so no key is split per
  sample and a sample's numbers do not depend on the chunk or device that draws it;
- the per-sample arithmetic is elementwise in the structure-of-arrays layout of
  :mod:`hapjax.estimator._kernel` (including the worst direction, by an elementwise power iteration
  instead of a batched SVD), computed in blocks of a fixed size;
- the per-cell aggregates (:mod:`hapjax.maps._aggregate`) are integer sums and maxima.

Hence the aggregates are bit-identical whatever the chunk size and device count. A chunk
is one jitted ``shard_map`` over every device of ``jax.devices()`` (several CPU devices, a
GPU, or the devices of several hosts under ``jax.distributed``): each device folds its
blocks into its own aggregate, merged only when read.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry2x32_p
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..maps import _aggregate as agg_
from ..theory import _bounds
from ..estimator import _contraction
from ..estimator import _kernel
from ..mechanisms._stylus import Geometry, validate_geometry
from ..mechanisms._workspace import WORKSPACE_AXES, Workspace
from ..estimator._status import Status

#: Samples per block (rounded to whole poses): the unit of per-sample work.
BLOCK_SAMPLES = 16384
#: Largest aggregate, bytes per device, that a map accepts.
MAX_AGGREGATE_BYTES = 256 * 2**20

_STREAM_POSE, _STREAM_ERROR = 1, 2


@dataclasses.dataclass(frozen=True)
class MapSpec:
    """Settings of a convergence map (everything that determines its result).

    Attributes:
        workspace: the :class:`Workspace` box (``kind == "box"``).
        kind: ``"box"`` (uniform or grid poses in ``workspace``) or ``"ball"`` (both end
            points within ``r`` of the first nominal, ``|p - q| = L``).
        r: mm, radius of the ball.
        poses: ``"random"`` or ``"grid"`` (box only: cell-centred, ``grid`` points per axis).
        samples: requested number of samples; rounded up to whole poses (random) or set by
            the grid.
        errors_per_pose: ``E`` random initial errors of size ``d`` per pose.
        worst_direction: add the top right singular vector of ``E(x)`` as one more error.
        d: mm, size of the initial errors.
        iters: ``N`` estimator iterations.
        alpha: step size ``α``.
        tol: mm, error for the iterations-to-tolerance count and ``Status.OK``.
        axes: 1-3 of ``x, y, z, azimuth, elevation``: the axes of the cell grid.
        bins: cells per axis.
        seed: integer seed.
        dtype: ``"float64"`` or ``"float32"``.
    """

    workspace: Workspace = Workspace()
    kind: str = "box"
    r: float = 6.0
    poses: str = "random"
    samples: int = 100_000
    errors_per_pose: int = 4
    worst_direction: bool = False
    d: float = 1.0
    iters: int = 8
    alpha: float = 1.0
    tol: float = 1e-6
    axes: tuple = ("x", "y")
    bins: int = 24
    seed: int = 0
    dtype: str = "float64"

    def __post_init__(self):
        object.__setattr__(self, "axes", tuple(self.axes))
        if self.kind not in ("box", "ball"):
            raise ValueError(f"workspace kind must be 'box' or 'ball', got {self.kind!r}")
        if self.poses not in ("random", "grid"):
            raise ValueError(f"poses must be 'random' or 'grid', got {self.poses!r}")
        if self.poses == "grid" and self.kind == "ball":
            raise ValueError("grid poses need a box workspace, not the ball")
        for name in ("samples", "errors_per_pose", "iters", "bins", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        if self.samples < 1:
            raise ValueError(f"samples must be >= 1, got {self.samples}")
        if self.errors_per_pose < 0 or self.errors_per_pose + self.worst_direction < 1:
            raise ValueError(f"need at least one initial error per pose, got errors_per_pose={self.errors_per_pose}")
        if not 1 <= self.iters <= 10_000:
            raise ValueError(f"iters must be in 1..10000, got {self.iters}")
        if not 1 <= self.bins <= 1024:
            raise ValueError(f"bins must be in 1..1024, got {self.bins}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be in 0..2^32-1, got {self.seed}")
        for name in ("r", "d", "alpha", "tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype must be 'float64' or 'float32', got {self.dtype!r}")
        if not 1 <= len(self.axes) <= 3 or len(set(self.axes)) != len(self.axes):
            raise ValueError(f"axes must be 1 to 3 distinct names, got {','.join(self.axes)!r}")
        bad = [a for a in self.axes if a not in WORKSPACE_AXES]
        if bad:
            raise ValueError(f"unknown axis {bad[0]!r}; choose from {', '.join(WORKSPACE_AXES)}")

    @property
    def per_pose(self) -> int:
        """``k``, samples per pose."""
        return self.errors_per_pose + int(self.worst_direction)

    def grid_shape(self) -> tuple[int, ...]:
        """Grid points per workspace axis: ``round(poses^(1/m))`` on each of the ``m`` axes
        of non-zero width, 1 on the others."""
        widths = self.workspace.upper - self.workspace.lower
        m = int(np.count_nonzero(widths > 0))
        want = -(-self.samples // self.per_pose)
        n = max(1, int(round(want ** (1.0 / max(m, 1)))))
        return tuple(n if w > 0 else 1 for w in widths)

    @property
    def n_poses(self) -> int:
        if self.poses == "grid":
            return int(np.prod(self.grid_shape()))
        return -(-self.samples // self.per_pose)

    @property
    def n_samples(self) -> int:
        return self.n_poses * self.per_pose

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["workspace"] = dataclasses.asdict(self.workspace)
        d["axes"] = list(self.axes)
        return d


def validate_nominals(geometry: Geometry, nominals) -> np.ndarray:
    """``(M, 6)`` float64 nominal poses, each checked like the geometry's own nominal
    (finite, ``|p0 - q0| = L``, well-conditioned Jacobian), or ``ValueError``."""
    try:
        arr = np.asarray(nominals, np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"nominal poses must be numbers, got {nominals!r}") from err
    if arr.ndim != 2 or arr.shape[1] != 6 or arr.shape[0] < 1:
        raise ValueError(f"nominal poses must have shape (M, 6) with M >= 1, got {arr.shape}")
    if arr.shape[0] > 64:
        raise ValueError(f"at most 64 nominal poses, got {arr.shape[0]}")
    for j, x0 in enumerate(arr):
        try:
            validate_geometry(dataclasses.replace(geometry, nominal=jnp.asarray(x0)))
        except ValueError as err:
            raise ValueError(f"nominal pose {j}: {err}") from err
    return arr


def cell_edges(spec: MapSpec, geometry: Geometry, nominals: np.ndarray) -> list[np.ndarray]:
    """``bins + 1`` edges per map axis (mm or degrees), spanning the workspace; for the
    ball, its bounding box in (centre, direction) coordinates. Samples outside (only by
    round-off) fall in the edge cells."""
    if spec.kind == "box":
        lo, hi = spec.workspace.lower, spec.workspace.upper
    else:
        x0 = nominals[0]
        L = float(geometry.stylus_length)
        m0, w = 0.5 * (x0[:3] + x0[3:]), (x0[3:] - x0[:3]) / L
        az0, el0 = math.degrees(math.atan2(w[1], w[0])), math.degrees(math.atan2(w[2], math.hypot(w[0], w[1])))
        ang = math.degrees(2 * math.asin(min(1.0, spec.r / L)))  # angle between w and w0
        daz = 180.0 if abs(el0) + ang >= 89.0 else ang / math.cos(math.radians(abs(el0) + ang))
        lo = np.concatenate([m0 - spec.r, [az0 - min(daz, 180.0), max(el0 - ang, -90.0)]])
        hi = np.concatenate([m0 + spec.r, [az0 + min(daz, 180.0), min(el0 + ang, 90.0)]])
    edges = []
    for a in spec.axes:
        i = WORKSPACE_AXES.index(a)
        l, h = float(lo[i]), float(hi[i])
        if h <= l:
            h = l + 1.0  # a fixed coordinate: one unit-wide span
        edges.append(np.linspace(l, h, spec.bins + 1))
    return edges


# ---------------------------------------------------------------- counter-based randomness


def _words(key_data, index, stream: int, n: int) -> list[jax.Array]:
    """``n`` uint32 words, each ``(len(index),)``, Threefry-2x32 of ``(index, stream·2^16 + b)``."""
    out = []
    for b in range((n + 1) // 2):
        ctr = jnp.full(index.shape, np.uint32(stream * 65536 + b), jnp.uint32)
        out += threefry2x32_p.bind(key_data[0], key_data[1], index, ctr)
    return out[:n]


def _uniform(w, dtype) -> jax.Array:
    """A uniform in ``[0, 1]`` from one uint32 word (32 bits of resolution)."""
    return w.astype(dtype) * jnp.asarray(2.0**-32, dtype) + jnp.asarray(2.0**-33, dtype)


def _normals(words, dtype) -> list[jax.Array]:
    """Standard normals by Box-Muller in float32 (direction sampling needs no more), one per
    word, then cast to ``dtype``."""
    out = []
    for a, b in zip(words[0::2], words[1::2]):
        u1 = ((a >> 8).astype(jnp.float32) + 0.5) * np.float32(2.0**-24)
        u2 = (b >> 8).astype(jnp.float32) * np.float32(2.0**-24)
        rad = jnp.sqrt(np.float32(-2.0) * jnp.log(u1))
        th = np.float32(2 * np.pi) * u2
        out += [(rad * jnp.cos(th)).astype(dtype), (rad * jnp.sin(th)).astype(dtype)]
    return out


def _normals6(words, dtype) -> list[jax.Array]:
    """Six standard normals by Box-Muller in float32 from 4 uint32 words, cast to ``dtype``.

    Pair ``j`` takes its radius uniform from the top 24 bits of word ``j`` and its angle
    (16 bits) from the low byte of word ``j`` and byte ``j`` of word 3: two Threefry blocks
    per sample instead of three, ample for a direction."""
    out = []
    for j in range(3):
        u1 = ((words[j] >> 8).astype(jnp.float32) + 0.5) * np.float32(2.0**-24)
        hi, lo = words[j] & np.uint32(0xFF), (words[3] >> (8 * j)) & np.uint32(0xFF)
        u2 = ((hi << 8) | lo).astype(jnp.float32) * np.float32(2.0**-16)
        rad = jnp.sqrt(np.float32(-2.0) * jnp.log(u1))
        th = np.float32(2 * np.pi) * u2
        out += [(rad * jnp.cos(th)).astype(dtype), (rad * jnp.sin(th)).astype(dtype)]
    return out


def _norm(v) -> jax.Array:
    """Euclidean norm of SoA rows. The barrier keeps XLA from rewriting ``a / sqrt(s)`` as
    ``a * rsqrt(s)`` (not correctly rounded), which it does in some compile pipelines and
    not others (one device vs several): results would then depend on the device count."""
    return jax.lax.optimization_barrier(jnp.sqrt(sum(c * c for c in v)))


# ------------------------------------------------------------------------ pose sampling


def _poses_from_coords(coords, L) -> jax.Array:
    """SoA ``(x, y, z mm, azimuth, elevation deg)`` rows -> ``(6, n)`` poses (MATH.md §1)."""
    az, el = jnp.deg2rad(coords[3]), jnp.deg2rad(coords[4])
    w = (jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el))
    h = 0.5 * L
    return jnp.stack([coords[i] - h * w[i] for i in range(3)] + [coords[i] + h * w[i] for i in range(3)])


def _coords_soa(x) -> list[jax.Array]:
    """``(6, n)`` poses -> 5 rows (x, y, z mm, azimuth, elevation deg)."""
    d = [x[3 + i] - x[i] for i in range(3)]
    m = [0.5 * (x[i] + x[3 + i]) for i in range(3)]
    az = jnp.rad2deg(jnp.arctan2(d[1], d[0]))
    el = jnp.rad2deg(jnp.arctan2(d[2], jnp.sqrt(d[0] * d[0] + d[1] * d[1])))
    return m + [az, el]


def _box_poses(spec: MapSpec, key_data, pose, L, dtype) -> jax.Array:
    lo, hi = (jnp.asarray(a, dtype) for a in (spec.workspace.lower, spec.workspace.upper))
    if spec.poses == "grid":
        shape = spec.grid_shape()
        rest, coords = pose, [None] * 5
        for i in reversed(range(5)):  # last axis fastest, as in grid_workspace
            j = (rest % np.uint32(shape[i])).astype(dtype)
            rest = rest // np.uint32(shape[i])
            coords[i] = lo[i] + (j + 0.5) / shape[i] * (hi[i] - lo[i])
    else:
        u = _words(key_data, pose, _STREAM_POSE, 5)
        coords = [lo[i] + _uniform(u[i], dtype) * (hi[i] - lo[i]) for i in range(5)]
    return _poses_from_coords(coords, L)


def _ball_poses(spec: MapSpec, key_data, pose, x0, L, dtype) -> jax.Array:
    """``p`` uniform in the ball of radius ``r`` about ``p0``; ``q`` uniform (by area) on the
    cap of the sphere ``|q - p| = L`` within ``r`` of ``q0`` (never empty: the projection of
    ``q0`` onto that sphere is within ``|p - p0|`` of ``q0``)."""
    w = _words(key_data, pose, _STREAM_POSE, 7)
    z = _normals(w[:4], dtype)[:3]
    r = jnp.asarray(spec.r, dtype)
    rad = r * jnp.cbrt(_uniform(w[4], dtype)) / jnp.maximum(_norm(z), jnp.asarray(1e-30, dtype))
    p = [x0[i] + rad * z[i] for i in range(3)]
    c = [x0[3 + i] - p[i] for i in range(3)]
    ell = _norm(c)
    ch = [ci / ell for ci in c]
    cos_b = jnp.clip((L * L + ell * ell - r * r) / (2 * L * ell), -1.0, 1.0)
    t = 1.0 - _uniform(w[5], dtype) * (1.0 - cos_b)  # w·ĉ, uniform on the cap (Archimedes)
    phi = jnp.asarray(2 * np.pi, dtype) * _uniform(w[6], dtype)
    # An orthonormal pair (u1, u2) perpendicular to ĉ, elementwise: helper axis z or x.
    use_z = jnp.abs(ch[2]) < 0.9
    a = [jnp.where(use_z, 0.0, 1.0), jnp.zeros_like(ell), jnp.where(use_z, 1.0, 0.0)]
    u1 = [a[1] * ch[2] - a[2] * ch[1], a[2] * ch[0] - a[0] * ch[2], a[0] * ch[1] - a[1] * ch[0]]
    n1 = _norm(u1)
    u1 = [v / n1 for v in u1]
    u2 = [ch[1] * u1[2] - ch[2] * u1[1], ch[2] * u1[0] - ch[0] * u1[2], ch[0] * u1[1] - ch[1] * u1[0]]
    s = jnp.sqrt(jnp.maximum(1.0 - t * t, 0.0))
    q = [p[i] + L * (t * ch[i] + s * (jnp.cos(phi) * u1[i] + jnp.sin(phi) * u2[i])) for i in range(3)]
    return jnp.stack(p + q)


# ----------------------------------------------------------------- worst linear direction


def _jacobian_soa(base, x) -> list[list]:
    """Closed-form ``J(x)`` as a 6x6 nested list of ``(n,)`` rows, structural zeros as 0."""
    p, q = [x[i] for i in range(3)], [x[3 + i] for i in range(3)]
    vecs = [[p[j] - q[j] for j in range(3)]]
    vecs += [[p[j] - base[i, j] for j in range(3)] for i in (0, 1)]
    vecs += [[q[j] - base[i, j] for j in range(3)] for i in (2, 3, 4)]
    units = [[v / _norm(vec) for v in vec] for vec in vecs]
    J = [units[0] + [-v for v in units[0]]]
    J += [u + [0, 0, 0] for u in units[1:3]]
    J += [[0, 0, 0] + u for u in units[3:]]
    return J


def _matmul(a, b) -> list[list]:
    """Product of 6x6 nested lists of rows/scalars, skipping structural zeros."""
    out = []
    for i in range(6):
        row = []
        for j in range(6):
            terms = [a[i][k] * b[k][j] for k in range(6) if not (isinstance(b[k][j], int) and b[k][j] == 0)]
            acc = terms[0]
            for t in terms[1:]:
                acc = acc + t
            row.append(acc)
        out.append(row)
    return out


def _square_sym(m) -> list[list]:
    """``m @ m`` for a symmetric 6x6 nested list: the 21 entries of the upper triangle."""
    out = [[None] * 6 for _ in range(6)]
    for i in range(6):
        for j in range(i, 6):
            acc = m[i][0] * m[0][j]
            for k in range(1, 6):
                acc = acc + m[i][k] * m[k][j]
            out[i][j] = out[j][i] = acc
    return out


def worst_direction_soa(base, jinv, x, d, squarings: int = 5) -> jax.Array:
    """Top right singular vector of ``E(x) = I - J_0^{-1} J(x)`` scaled to ``d``, ``(6, n)``.

    Elementwise (no batched linear algebra, so bit-identical whatever the batch): the
    eigenvector of ``M = E^T E`` for its largest eigenvalue ``σ_1^2``, by ``squarings``
    normalised squarings ``M ← M² / ‖M²‖_F`` (relative weight of the other eigenvectors
    ``(σ_2/σ_1)^(2^(s+1))``), the column of largest norm, then one power step with ``M``.
    Where ``E = 0`` (at the nominal itself) every direction is worst; the result is then
    the first basis vector. The sign is arbitrary, as for an SVD.

    Args:
        base: ``(5, 3)`` base points; jinv: ``(6, 6)`` or ``(6, 6, n)``; x: ``(6, n)`` mm.
    """
    J = _jacobian_soa(base, x)
    jl = [[jinv[i, k] for k in range(6)] for i in range(6)]
    A = _matmul(jl, J)
    E = [[(1.0 if i == j else 0.0) - A[i][j] for j in range(6)] for i in range(6)]
    Et = [[E[j][i] for j in range(6)] for i in range(6)]
    M0 = _matmul(Et, E)
    tiny = jnp.asarray(jnp.finfo(x.dtype).tiny, x.dtype) ** 0.5

    def square(_, flat):  # one normalised squaring; a loop, so that it compiles once
        M = _square_sym([list(flat[6 * i : 6 * i + 6]) for i in range(6)])
        f = jnp.maximum(jnp.sqrt(sum(M[i][j] * M[i][j] for i in range(6) for j in range(6))), tiny)
        return tuple(M[i][j] / f for i in range(6) for j in range(6))

    n = x.shape[-1]
    flat = tuple(jnp.broadcast_to(M0[i][j], (n,)) for i in range(6) for j in range(6))
    flat = jax.lax.fori_loop(0, squarings, square, flat)
    M = [list(flat[6 * i : 6 * i + 6]) for i in range(6)]
    norms = [_norm([M[i][j] for i in range(6)]) for j in range(6)]
    best, v = norms[0], [M[i][0] for i in range(6)]
    for j in range(1, 6):
        pick = norms[j] > best
        best = jnp.where(pick, norms[j], best)
        v = [jnp.where(pick, M[i][j], v[i]) for i in range(6)]
    mv = [sum(M0[i][j] * v[j] for j in range(6)) for i in range(6)]
    mvn = _norm(mv)
    ok = mvn > tiny
    v = [jnp.where(ok, mv[i] / jnp.where(ok, mvn, 1.0), v[i]) for i in range(6)]
    vn = _norm(v)
    fallback = vn <= tiny  # E = 0: choose e_1
    v = [jnp.where(fallback, 1.0 if i == 0 else 0.0, v[i] / jnp.where(fallback, 1.0, vn)) for i in range(6)]
    return jnp.stack([d * vi for vi in v])


# --------------------------------------------------------------- measured contraction


def contract(lengths_soa: Callable, xt, xi, jinv, alpha, iters: int, tol) -> _contraction.Contraction:
    """The metrics of :func:`hapjax.estimator._contraction.contraction_soa` (MATH.md §7), same
    definitions and round-off floor, for one block ``(6, n)`` without re-blocking, at the
    cost of the raw estimator: the geometric mean accumulates the product of the counted
    ratios (rescaled by ``2^500`` when it gets small, counted in an integer) and takes one
    logarithm at the end, instead of a logarithm per step."""
    dtype = xt.dtype
    lm = jnp.stack(lengths_soa(xt))
    floor = _contraction.roundoff_floor(xt)
    e0 = _contraction._norm_soa(xi - xt)
    n = xt.shape[-1]
    big = 2.0 ** (500 if dtype == jnp.float64 else 60)

    def body(k, carry):
        x, e_prev, rmax, prod, rescales, count, first = carry
        x_next, _ = _kernel.soa_step(lengths_soa, lm, x, jinv, alpha)
        e_next = _contraction._norm_soa(x_next - xt)
        use = (e_prev > floor) & jnp.isfinite(e_next)
        # Guard the division on uncounted steps so it never makes NaNs.
        ratio = jnp.where(use, e_next / jnp.where(use, e_prev, 1.0), 0.0)
        rmax = jnp.maximum(rmax, ratio)
        prod = prod * jnp.where(use & (ratio > 0), ratio, 1.0)
        small = prod < 1.0 / big
        prod = jnp.where(small, prod * big, prod)
        first = jnp.where((first > iters) & (e_next <= tol), k + 1, first)
        return x_next, e_next, rmax, prod, rescales + small.astype(jnp.int32), count + use.astype(jnp.int32), first

    zeros = jnp.zeros(n, dtype)
    first0 = jnp.where(e0 <= tol, 0, iters + 1).astype(jnp.int32)
    init = (xi, e0, zeros, jnp.ones(n, dtype), jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int32), first0)
    _, e_n, rmax, prod, rescales, count, first = jax.lax.fori_loop(0, iters, body, init)
    log_prod = jnp.log(prod) - rescales.astype(dtype) * jnp.asarray(np.log(big), dtype)
    geo = jnp.where(count > 0, jnp.exp(log_prod / jnp.maximum(count, 1).astype(dtype)), 0.0)
    diverged = ~jnp.isfinite(e_n) | (e_n > e0)
    return _contraction.Contraction(rmax, geo, count, e0, e_n, first, diverged)


# ---------------------------------------------------------------------- per-sample block


@dataclasses.dataclass(frozen=True)
class _Problem:
    """Host-side constants of a map, closed over by the jitted chunk (not traced)."""

    spec: MapSpec
    geometry: Geometry  # cast to the map's dtype
    geometry64: Geometry  # float64, for the bounds
    nominals: np.ndarray  # (M, 6) float64
    jinv: np.ndarray  # (M, 6, 6) float64
    lmin: np.ndarray  # (M,) min nominal rod length per nominal, mm
    edges: tuple  # per map axis, (bins + 1,) float64

    @property
    def cells(self) -> int:
        return self.spec.bins ** len(self.spec.axes)


def make_problem(spec: MapSpec, geometry: Geometry, nominals=None) -> _Problem:
    """Validate the inputs (``ValueError`` before any tracing) and precompute constants."""
    if not jax.config.jax_enable_x64:
        raise ValueError("maps need 64-bit integers for exact aggregates: enable jax_enable_x64")
    geometry = validate_geometry(geometry)
    nominals = validate_nominals(geometry, np.asarray(geometry.nominal)[None] if nominals is None else nominals)
    lmin = np.array([float(np.min(np.asarray(_bounds.nominal_rod_lengths(geometry, x0)))) for x0 in nominals])
    if spec.kind == "ball" and spec.r >= lmin[0]:
        raise ValueError(f"ball radius r = {spec.r} mm must be below the shortest nominal rod, {lmin[0]:.6g} mm")
    k = spec.per_pose
    if (spec.n_poses + 64 * BLOCK_SAMPLES) * k >= 2**32:
        raise ValueError(f"at most about 4e9 samples per map, got {spec.n_samples}")
    cells = spec.bins ** len(spec.axes)
    width = agg_.HIST_BINS + 2 + len(agg_.ISUM_COLUMNS) + nominals.shape[0] + len(agg_.FMAX_COLUMNS)
    if cells * width * 8 > MAX_AGGREGATE_BYTES:
        raise ValueError(f"{cells} cells need {cells * width * 8 / 2**20:.0f} MiB of aggregates; use fewer bins or axes")
    jinv = np.linalg.inv(np.asarray(geometry.jacobian(jnp.asarray(nominals))))
    edges = tuple(cell_edges(spec, geometry, nominals))
    return _Problem(spec, geometry.astype(spec.dtype), geometry.astype(jnp.float64), nominals, jinv, lmin, edges)


def _analytic_rate(prob: _Problem, r, nearest) -> jax.Array:
    """The Theorem's guaranteed rate ``ρ(α)`` at distance ``r`` from the chosen nominal
    (:func:`hapjax.bounds.rho`), ``inf`` where ``r >= min rod length`` (no formula)."""
    r = r.astype(jnp.float64)  # the bound in float64 whatever the map's dtype
    out = jnp.full(r.shape, jnp.inf, jnp.float64)
    for j, x0 in enumerate(prob.nominals):
        ok = (nearest == j) & (r < prob.lmin[j])
        r_safe = jnp.where(ok, r, 0.0)  # keeps 2 l_i0 - r away from 0 on unused lanes
        rate = _bounds.rho(prob.geometry64, r_safe, prob.spec.d, prob.spec.alpha, nominal=jnp.asarray(x0, jnp.float64))
        out = jnp.where(ok, rate, out)
    return out


def block_samples(prob: _Problem, key_data, pose) -> dict[str, jax.Array]:
    """Per-sample metrics of the poses ``pose`` (uint32 global indices, ``(b,)``).

    Returns ``(b·k,)`` arrays, sample ``j`` of pose ``i`` at ``i·k + j``: ``x_true`` and
    ``e0`` ``(6, b·k)``, ``coords`` ``(5, b·k)``, ``rho_max``, ``rho_geo``, ``e_final``,
    ``iters_to_tol``, ``status`` (:class:`Status`), ``nominal`` (index), ``r`` (mm, the
    Theorem's distance to it), ``rho_analytic``, ``valid`` (pose index below the map's).
    """
    spec, g = prob.spec, prob.geometry
    dtype = jnp.dtype(spec.dtype)
    k = spec.per_pose
    L = g.stylus_length
    if spec.kind == "box":
        xt = _box_poses(spec, key_data, pose, L, dtype)
    else:
        xt = _ball_poses(spec, key_data, pose, jnp.asarray(prob.nominals[0], dtype), L, dtype)
    # Materialise the poses: XLA would otherwise fuse their sampling into each of the k
    # samples that repeat them, computing it k times.
    xt = jax.lax.optimization_barrier(xt)
    # Nearest nominal in the Theorem's metric, ties to the lowest index.
    noms = jnp.asarray(prob.nominals, dtype)
    dist = [jnp.maximum(_norm([xt[i] - noms[j, i] for i in range(3)]), _norm([xt[3 + i] - noms[j, 3 + i] for i in range(3)]))
            for j in range(noms.shape[0])]
    nearest, r = jnp.zeros(pose.shape, jnp.int32), dist[0]
    for j in range(1, len(dist)):
        closer = dist[j] < r
        nearest, r = jnp.where(closer, j, nearest), jnp.where(closer, dist[j], r)
    jtab = jnp.asarray(prob.jinv, dtype)
    jinv_pose = jtab[0] if len(dist) == 1 else jnp.moveaxis(jtab[nearest], 0, -1)  # (6,6) or (6,6,b)
    rate = _analytic_rate(prob, r, nearest)
    coords = jnp.stack(_coords_soa(xt))
    nearest, r, rate, coords = jax.lax.optimization_barrier((nearest, r, rate, coords))  # per pose, as xt

    # Initial errors: E random directions of size d, then the worst linear direction.
    sample = (pose[:, None] * np.uint32(k) + jnp.arange(k, dtype=jnp.uint32)).reshape(-1)
    xs = jnp.repeat(xt, k, axis=1)
    e0 = jnp.zeros_like(xs)
    if spec.errors_per_pose:
        z = jnp.stack(_normals6(_words(key_data, sample, _STREAM_ERROR, 4), dtype))
        e0 = jnp.asarray(spec.d, dtype) * z / _norm(z)
    if spec.worst_direction:
        wd = jax.lax.optimization_barrier(worst_direction_soa(g.base_points, jinv_pose, xt, jnp.asarray(spec.d, dtype)))
        last = (jnp.arange(k) == k - 1)[None, None, :]
        e0 = jnp.where(last, wd[:, :, None], e0.reshape(6, -1, k)).reshape(6, -1)
    jinv = jinv_pose if jinv_pose.ndim == 2 else jnp.repeat(jinv_pose, k, axis=2)
    xi = xs + e0
    c = contract(g.lengths_soa, xs, xi, jinv, jnp.asarray(spec.alpha, dtype), spec.iters, jnp.asarray(spec.tol, dtype))
    finite_in = jnp.all(jnp.isfinite(xs), axis=0) & jnp.all(jnp.isfinite(xi), axis=0)
    status = jnp.where(
        ~finite_in,
        Status.NONFINITE_INPUT,
        jnp.where(c.diverged, Status.DIVERGED, jnp.where(c.iters_to_tol <= spec.iters, Status.OK, Status.NOT_CONVERGED)),
    ).astype(jnp.int32)
    rep = lambda a: jnp.repeat(a, k)  # noqa: E731  (pose -> its k samples)
    return {
        "x_true": xs,
        "e0": e0,
        "coords": jnp.repeat(coords, k, axis=1),
        "rho_max": c.rho_max,
        "rho_geo": c.rho_geo,
        "e_final": c.e_final,
        "iters_to_tol": c.iters_to_tol,
        "status": status,
        "nominal": rep(nearest),
        "r": rep(r),
        "rho_analytic": rep(rate),
        "valid": rep(pose < np.uint32(spec.n_poses)),
    }


def _clean(v) -> jax.Array:
    """float64, NaN -> inf and -0.0 -> +0.0, so that maxima are order independent."""
    v = v.astype(jnp.float64)
    return jnp.where(jnp.isnan(v), jnp.inf, jnp.where(v == 0, 0.0, v))


def cell_index(prob: _Problem, coords) -> jax.Array:
    """Flattened cell of each sample from its coordinates ``(5, n)``: comparison with the
    edges (exact, reproducible by NumPy), clipped into the grid, last map axis fastest."""
    cell = jnp.zeros(coords.shape[1], jnp.int32)
    for a, e in zip(prob.spec.axes, prob.edges):
        c = coords[WORKSPACE_AXES.index(a)]
        c = jnp.where(jnp.isfinite(c), c, jnp.asarray(e[0], c.dtype))
        i = agg_.linear_bin(e, c) - 1
        cell = cell * prob.spec.bins + jnp.clip(i, 0, prob.spec.bins - 1)
    return cell


def block_contributions(prob: _Problem, s: dict):
    """``(cell, rho_bin, isum_cols, fmax_cols)`` of per-sample metrics for
    :func:`hapjax.maps._aggregate.update`; invalid samples go to the dropped cell."""
    cell = jnp.where(s["valid"], cell_index(prob, s["coords"]), prob.cells)
    one = lambda b: b.astype(jnp.int64)  # noqa: E731
    cols = [jnp.ones(cell.shape, jnp.int64)]
    cols += [one(s["status"] == st) for st in Status]
    guaranteed = s["rho_analytic"] < 1
    cols += [one(guaranteed), one(guaranteed & (s["rho_max"].astype(jnp.float64) > s["rho_analytic"]))]
    cols += [agg_.fixed_point(s["rho_max"]), agg_.fixed_point(s["rho_geo"])]
    cols += [s["iters_to_tol"].astype(jnp.int64)]
    cols += [one(s["nominal"] == j) for j in range(prob.nominals.shape[0])]
    rho, r = _clean(s["rho_max"]), _clean(s["r"])
    fcols = [rho, _clean(-rho), _clean(s["rho_geo"]), _clean(s["rho_analytic"]), r, _clean(-r), _clean(s["e_final"])]
    return cell, agg_.hist_bin(s["rho_max"]), jnp.stack(cols, axis=1), jnp.stack(fcols, axis=1)


def sample_metrics(spec: MapSpec, geometry: Geometry, nominals=None, *, start: int = 0, n_poses: int = 1000) -> dict:
    """Per-sample metrics (NumPy) of poses ``start .. start + n_poses - 1``, as the map
    computes them (see :func:`block_samples`), with their ``cell`` and histogram ``bin``."""
    prob = make_problem(spec, geometry, nominals)

    @jax.jit
    def f(pose):
        s = block_samples(prob, _key_data(spec.seed), pose)
        cell, b, _, _ = block_contributions(prob, s)
        return {**s, "cell": cell, "bin": b}

    return jax.tree_util.tree_map(np.asarray, f(jnp.arange(start, start + n_poses, dtype=jnp.uint32)))


def _key_data(seed: int) -> jax.Array:
    return jax.random.key_data(jax.random.key(seed))


# ----------------------------------------------------------------- chunks over devices


def _block_step(prob: _Problem, block_poses: int) -> Callable:
    """``step(agg, start, nblocks)``: fold ``nblocks`` blocks of ``block_poses`` poses from
    pose ``start`` into one device's aggregate. One program for every device, chunk size
    and device count (``start`` and ``nblocks`` are runtime values)."""
    key_data = _key_data(prob.spec.seed)

    def step(agg, start, nblocks):
        def body(b, a):
            pose = start + b.astype(jnp.uint32) * np.uint32(block_poses) + jnp.arange(block_poses, dtype=jnp.uint32)
            return agg_.update(a, *block_contributions(prob, block_samples(prob, key_data, pose)))

        return jax.lax.fori_loop(jnp.int32(0), nblocks, body, agg)

    return jax.jit(step, donate_argnums=0)


@dataclasses.dataclass
class MapRun:
    """A map's plan over the devices, its compiled per-device programs and aggregates.

    Poses are processed in chunks of ``chunk_poses = devices × blocks × block_poses``;
    chunk ``c`` covers poses from ``c · chunk_poses``, device ``i`` (its position in
    ``devices``) the ``blocks`` blocks from ``c · chunk_poses + i · blocks · block_poses``
    and folds them into its own aggregate ``aggs[i]``.

    Each device runs the same single-device program rather than one ``shard_map``: XLA
    compiles a partitioned program through another pipeline, which orders float operations
    differently, so results would differ between one device and several. The per-device
    aggregates are merged (integer sums, maxima) through a ``NamedSharding`` over a mesh of
    all devices, which also spans several hosts under ``jax.distributed``; each process
    drives its own devices.
    """

    prob: _Problem
    mesh: Mesh
    block_poses: int
    blocks: int
    local: list  # (device, position) of this process's devices
    steps: dict  # device -> compiled step
    aggs: dict  # device -> aggregate dict
    compile_s: float

    @property
    def chunk_poses(self) -> int:
        return self.mesh.devices.size * self.blocks * self.block_poses

    def run_chunk(self, first_pose: int) -> None:
        """Fold the chunk starting at pose ``first_pose`` into the aggregates (asynchronous)."""
        per_device = self.blocks * self.block_poses
        for dev, pos in self.local:
            start = jax.device_put(np.uint32(first_pose + pos * per_device), dev)
            nblocks = jax.device_put(np.int32(self.blocks), dev)
            self.aggs[dev] = self.steps[dev](self.aggs[dev], start, nblocks)

    def block_until_ready(self) -> None:
        jax.block_until_ready(list(self.aggs.values()))

    def merged(self) -> dict[str, np.ndarray]:
        """The aggregate merged over all devices (of all processes), on the host."""
        sharded = NamedSharding(self.mesh, P("d"))
        out = {}
        for name in ("hist", "isum", "fmax"):
            parts = [self.aggs[dev][name][None] for dev, _ in self.local]
            shape = (self.mesh.devices.size,) + parts[0].shape[1:]
            glob = jax.make_array_from_single_device_arrays(shape, sharded, parts)
            red = _reduce_fn(self.mesh, name)(glob)
            out[name] = np.asarray(red.addressable_data(0))
        return out


def _reduce_fn(mesh, name):
    rep = NamedSharding(mesh, P())
    return jax.jit((lambda a: a.max(0)) if name == "fmax" else (lambda a: a.sum(0)), out_shardings=rep)


def prepare(
    spec: MapSpec,
    geometry: Geometry,
    nominals=None,
    *,
    chunk_size: int = 2**20,
    block_samples_: int = BLOCK_SAMPLES,
    initial: dict | None = None,
    devices=None,
) -> MapRun:
    """Validate, plan and compile a map (``ValueError`` on bad input, before tracing).

    Args:
        chunk_size: samples per chunk, rounded up to whole blocks on every device; does not
            change the result.
        block_samples_: samples per block, rounded down to whole poses (at least one).
        initial: a merged aggregate to resume from (from :meth:`MapRun.merged`).
        devices: the devices to spread the work over (default ``jax.devices()``).
    """
    for name, v in (("chunk size", chunk_size), ("block size", block_samples_)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    prob = make_problem(spec, geometry, nominals)
    k = spec.per_pose
    devs = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devs), ("d",))
    nd = len(devs)
    bp = max(1, block_samples_ // k)
    blocks = max(1, -(-chunk_size // (k * bp * nd)))
    blocks = min(blocks, max(1, -(-spec.n_poses // (bp * nd))))  # no chunk beyond the map
    ident = agg_.empty(prob.cells, prob.nominals.shape[0])
    if initial is not None:
        for n in ident:
            if np.shape(initial[n]) != ident[n].shape:
                raise ValueError(f"checkpoint aggregate {n!r} has shape {np.shape(initial[n])}, expected {ident[n].shape}")
    local = [(d, i) for i, d in enumerate(devs) if d.process_index == jax.process_index()]
    step = _block_step(prob, bp)
    aggs = {d: jax.device_put(initial if (initial is not None and i == 0) else ident, d) for d, i in local}

    def compile_for(dev):
        return step.lower(aggs[dev], jax.device_put(np.uint32(0), dev), jax.device_put(np.int32(1), dev)).compile()

    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(len(local)) as pool:
        steps = dict(zip([d for d, _ in local], pool.map(compile_for, [d for d, _ in local])))
    return MapRun(prob, mesh, bp, blocks, local, steps, aggs, time.perf_counter() - t0)


def run_map(spec: MapSpec, geometry: Geometry, nominals=None, *, chunk_size: int = 2**20, block_samples_: int = BLOCK_SAMPLES,
            devices=None) -> dict[str, np.ndarray]:
    """Compute a whole map in memory and return its per-cell statistics
    (:func:`hapjax.maps._aggregate.statistics`) with ``edges`` (a list per map axis)."""
    run = prepare(spec, geometry, nominals, chunk_size=chunk_size, block_samples_=block_samples_, devices=devices)
    for first in range(0, spec.n_poses, run.chunk_poses):
        run.run_chunk(first)
    stats = agg_.statistics(run.merged(), run.prob.nominals.shape[0])
    stats["edges"] = list(run.prob.edges)
    return stats
