"""Placement of ``M`` nominal points over a workspace, and the baselines it is judged against
(docs/design.md#placement), for any mechanism of the protocol.

The workspace is a box of the mechanism's map coordinates (``Mechanism.workspace_axes``; the
stylus's :class:`hapjax.Workspace` or a :class:`hapjax.Box`). A nominal is parametrised by its
normalised coordinates ``u ∈ [-1, 1]^k`` in that box: the pose
``m.poses_from_coordinates(mid + half u)``, valid by construction. For the stylus these are
the centre ``m = c + h u_{0:3}`` (mm) and the direction angles ``φ, θ = mid + half u_{3:5}``
(degrees), so that ``|p0 - q0| = L`` holds (:func:`hapjax.pose_from_centre`). The optimiser
(Adam, :mod:`optax`) minimises a smooth worst case (:mod:`hapjax.design._objectives`) of the
per-pose value (``σ(E)`` by default). During training a pose is assigned *pessimistically*
to its nearest nominals: its value is ``max_j σ_j - (r_j - r_min) / τ`` over the few nominals
nearest in the Theorem's metric ``r_j`` (:meth:`hapjax.Mechanism.distance`; for the stylus
``max(|p - p0_j|, |q - q0_j|)``), an upper bound of the
nearest-nominal value that equals it as τ -> 0 (τ is annealed towards 0). A pose near a cell
boundary thus counts against every nominal that a small move could hand it to, so a step
cannot lower the worst case by pushing a peak across a boundary; the log-sum-exp temperature
is annealed too. (A softmin *average* over the nearest nominals, ``assignment="soft"``, can
lie below the nearest-nominal value near a boundary and leaves such peaks in place.) The
training set is the base sample plus a buffer of hard poses mined from fresh pools every
round and refined by local ascent (an exchange method for the semi-infinite min-max). The
iterate kept is the one with the lowest *hard* (nearest-nominal) worst case on a separate
selection set (see ``PlacementSettings.probes``); the start counts, so a run never returns
worse than its start on that set.

For the table rule (``assignment="table"``, docs/tables.md#placement) a pose takes the nominal
of its cell in a product grid of cells over the map coordinates: ``σ(E(x; x0_{a(C(x))}))``
with ``C(x)`` the pose's cell and ``a`` the table's assignment (:class:`CellTable`). The
assignment is held fixed while the nominals move (the loss is then smooth in them, and each
pose costs one nominal) and re-computed between rounds from the current nominals
(:func:`reassign_table`: each cell takes the nominal of smallest sampled worst case over its
training poses), an alternating minimisation of the table rule's sampled worst case.

Functions that used to take the stylus length ``L`` take the mechanism in its place; a bare
number is still read as the stylus length, with the stylus's workspace coordinates. The
stylus keeps its own formulas (sampling, metric, k-means in end-point coordinates), so its
results are unchanged bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _soa
from .._checks import count, positive
from .._errors import InputError
from ..design import _objectives as obj
from ..mechanisms._base import Mechanism
from ..mechanisms._stylus import check_azimuth_range
from ..mechanisms._workspace import (WORKSPACE_AXES, _uniform_rows, poses_from_coordinates, sample_workspace,
                                     workspace_coordinates)

#: Per-pose values a placement can minimise the smooth worst case of.
OBJECTIVES = ("sigma", "rho")
#: Training-time assignments of poses to nominals (see :class:`PlacementSettings`).
ASSIGNMENTS = ("robust", "soft", "hard", "best", "table")
#: How many nominals nearest a pose the ``"best"`` rule compares (all of them up to this many).
BEST_OF = 8


# ----------------------------------------------------------------------------- the workspace chart


def _box(workspace) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of a workspace box (``Workspace`` or ``Box``), float64."""
    return np.asarray(workspace.lower, np.float64), np.asarray(workspace.upper, np.float64)


def _scales(workspace) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = _box(workspace)
    half = 0.5 * (hi - lo)
    return 0.5 * (lo + hi), np.where(half > 0, half, 1.0)


def _is_length(mechanism) -> bool:
    """A bare number in a mechanism's place: the stylus length of the older calling form."""
    return not isinstance(mechanism, Mechanism)


def workspace_width(mechanism) -> int:
    """Number of map coordinates of ``mechanism`` (5 for a stylus length)."""
    return len(WORKSPACE_AXES) if _is_length(mechanism) else len(mechanism.workspace_axes)


def axis_names(mechanism) -> tuple:
    """Names of the map coordinates (``Mechanism.workspace_axes``)."""
    return WORKSPACE_AXES if _is_length(mechanism) else tuple(mechanism.workspace_axes)


def check_workspace(workspace, mechanism):
    """``workspace`` (default ``mechanism.default_workspace()``) after checking that it is a box
    of the mechanism's map coordinates; ``ValueError`` naming the mismatch otherwise."""
    if workspace is None:
        if _is_length(mechanism):
            raise InputError("a workspace is needed when the mechanism is given by a stylus length")
        return mechanism.default_workspace()
    try:
        lo, hi = _box(workspace)
    except (AttributeError, TypeError, ValueError) as err:
        raise InputError(f"the workspace must be a box with lower and upper corners, got {workspace!r}") from err
    k = workspace_width(mechanism)
    if lo.shape != (k,) or hi.shape != (k,):
        name = "stylus" if _is_length(mechanism) else mechanism.name
        raise InputError(f"the {name} workspace is a box of {k} map coordinates ({', '.join(axis_names(mechanism))}), "
                         f"got one of {lo.size}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        raise InputError(f"the workspace box must be finite with lower <= upper, got {lo.tolist()}, {hi.tolist()}")
    if _is_length(mechanism):  # the stylus's own coordinates
        check_azimuth_range(lo, hi)
    else:
        mechanism.check_coordinate_box(lo, hi)
    return workspace


def poses_from_map(mechanism, coords) -> jax.Array:
    """Map coordinates ``(..., k)`` -> poses ``(..., n)`` of ``mechanism``
    (``Mechanism.poses_from_coordinates``; a number: the stylus of that length)."""
    if _is_length(mechanism):
        return poses_from_coordinates(coords, mechanism)
    if obj.is_stylus(mechanism):
        return poses_from_coordinates(coords, mechanism.stylus_length)
    return mechanism.poses_from_coordinates(coords)


def map_coordinates(mechanism, x) -> jax.Array:
    """Poses ``(..., n)`` -> map coordinates ``(..., k)`` (``Mechanism.coordinates``; ``None`` or
    a number: the stylus's workspace coordinates)."""
    if mechanism is None or _is_length(mechanism) or obj.is_stylus(mechanism):
        return workspace_coordinates(x)
    return mechanism.coordinates(x)


def nominals_from_params(u: jax.Array, workspace, mechanism) -> jax.Array:
    """``(M, k)`` normalised coordinates -> ``(M, n)`` nominal poses of ``mechanism`` (for a
    stylus, or a stylus length ``L``: poses with ``|p - q| = L``)."""
    mid, half = _scales(workspace)
    return poses_from_map(mechanism, jnp.asarray(mid, u.dtype) + jnp.asarray(half, u.dtype) * u)


def params_from_nominals(nominals: jax.Array, workspace, mechanism=None) -> jax.Array:
    """Inverse of :func:`nominals_from_params` (without ``mechanism``: the stylus's workspace
    coordinates, the stylus length read off the poses)."""
    mid, half = _scales(workspace)
    c = map_coordinates(mechanism, nominals)
    return (c - jnp.asarray(mid, c.dtype)) / jnp.asarray(half, c.dtype)


def sample_box(key, workspace, n: int, mechanism, *, start: int = 0, dtype=None) -> jax.Array:
    """``(n, dof)`` poses uniform in the workspace box of map coordinates. Pose ``i`` depends only
    on ``(key, start + i)`` (as :func:`hapjax.sample_workspace`, which the stylus uses), so that
    disjoint index ranges give disjoint sample sets."""
    if _is_length(mechanism):
        return sample_workspace(key, workspace, n, mechanism, start=start, dtype=dtype)
    if obj.is_stylus(mechanism):
        return sample_workspace(key, workspace, n, mechanism.stylus_length, start=start, dtype=dtype)
    return _soa.first(_sample_box(key, workspace, _soa.size_class(n), mechanism, start=start, dtype=dtype), n)


@functools.partial(jax.jit, static_argnames=("workspace", "n", "dtype"))
def _sample_box(key, workspace, n: int, mechanism, *, start: int = 0, dtype=None) -> jax.Array:
    dtype = jnp.result_type(float) if dtype is None else dtype
    lo, hi = _box(workspace)
    idx = jnp.arange(n, dtype=jnp.uint32) + jnp.asarray(start).astype(jnp.uint32)
    u = _uniform_rows(key, idx, lo.size, dtype)
    return mechanism.poses_from_coordinates(jnp.asarray(lo, dtype) + u * jnp.asarray(hi - lo, dtype))


def _in_dtype(mechanism, dtype):
    return jnp.asarray(mechanism, dtype) if _is_length(mechanism) else mechanism.astype(dtype)


# ----------------------------------------------------------------------------- baselines


def centre_nominals(workspace, mechanism, dtype=jnp.float64) -> jax.Array:
    """``(1, n)``: the workspace centre (centre of the box; for the stylus the middle direction)."""
    k = _box(workspace)[0].size
    return nominals_from_params(jnp.zeros((1, k), dtype), workspace, _in_dtype(mechanism, dtype))


def grid_shapes(count: int, axes: int = 5) -> list[tuple[int, ...]]:
    """Every way of writing ``count`` as a product of per-axis counts on ``axes`` workspace
    axes (default the stylus's five, x, y, z, azimuth, elevation): for 8 these include the ten
    2x2x2 grids on three of the five axes (the quarter points), the twenty 4x2 and the five
    8x1 ones."""
    shapes = []

    def rec(prefix, rest):
        if len(prefix) == axes:
            if rest == 1:
                shapes.append(tuple(prefix))
            return
        for k in range(1, rest + 1):
            if rest % k == 0:
                rec(prefix + [k], rest // k)

    rec([], count)
    return shapes


def grid_nominals(workspace, shape, mechanism, dtype=jnp.float64) -> jax.Array:
    """``(prod(shape), n)``: a cell-centred grid over the workspace box, one count per map
    coordinate (2 points sit at the quarter points; an axis with count 1 stays at the centre)."""
    if len(shape) != _box(workspace)[0].size:
        raise InputError(f"a grid needs one count per workspace axis ({_box(workspace)[0].size}), got {tuple(shape)}")
    axes = [(np.arange(k) + 0.5) / k * 2.0 - 1.0 for k in shape]
    u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(shape))
    return nominals_from_params(jnp.asarray(u, dtype), workspace, _in_dtype(mechanism, dtype))


def grid_label(shape, names=WORKSPACE_AXES) -> str:
    """``"grid 2x2x2 (x, y, azimuth)"`` (``names``: the map coordinates, default the stylus's)."""
    used = [(k, a) for k, a in zip(shape, names) if k > 1]
    if not used:
        return "grid 1 (centre)"
    return f"grid {'x'.join(str(k) for k, _ in used)} ({', '.join(a for _, a in used)})"


def project_to_stylus(c: jax.Array, stylus_length) -> jax.Array:
    """``(..., 6)`` points ``(p, q)`` -> the pose with the same midpoint and direction and
    ``|p - q| = L`` (a coincident pair keeps the +x direction)."""
    m = 0.5 * (c[..., :3] + c[..., 3:])
    v = c[..., 3:] - c[..., :3]
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    ex = jnp.zeros_like(v).at[..., 0].set(1.0)
    w = jnp.where(n > 0, v / jnp.where(n > 0, n, 1.0), ex)
    half = 0.5 * jnp.asarray(stylus_length, c.dtype) * w
    return jnp.concatenate([m - half, m + half], axis=-1)


def kmeans_nominals(key, x: jax.Array, count: int, mechanism, iters: int = 50, *, workspace=None) -> jax.Array:
    """``(count, n)``: k-means (Lloyd) of the poses ``x (s, n)``, seeded by k-means++ from
    ``key``; empty clusters keep their previous centroid.

    For the stylus (or a stylus length ``L``): in end-point coordinates ``R^6`` (Euclidean),
    centroids projected back to ``|p - q| = L``. For another mechanism: in the normalised map
    coordinates of ``workspace`` (default ``mechanism.default_workspace()``; each axis scaled
    by its half width), centroids mapped back by ``poses_from_coordinates``, so they are valid
    poses inside the box (a mean of points of a box lies in it)."""
    n = x.shape[0]
    if count > n:
        raise InputError(f"k-means needs at least as many samples ({n}) as clusters ({count})")
    if _is_length(mechanism) or obj.is_stylus(mechanism):
        L = mechanism if _is_length(mechanism) else mechanism.stylus_length
        return _kmeans(key, x, count, iters, jnp.asarray(L, x.dtype))
    ws = check_workspace(workspace, mechanism)
    u = _kmeans_plain(key, params_from_nominals(x, ws, mechanism), count, iters)
    return nominals_from_params(jnp.clip(u, -1.0, 1.0), ws, mechanism.astype(x.dtype))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _kmeans(key, x, count, iters, stylus_length):
    return project_to_stylus(_lloyd(key, x, count, iters), stylus_length)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _kmeans_plain(key, x, count, iters):
    return _lloyd(key, x, count, iters)


def _lloyd(key, x, count, iters):
    """Centroids ``(count, d)`` of ``x (s, d)``: k-means++ seeding, then ``iters`` Lloyd steps."""
    n = x.shape[0]

    def seed(carry, k):
        cents, d2, j = carry
        i = jax.random.categorical(k, jnp.log(jnp.maximum(d2, 1e-300)))
        cents = cents.at[j].set(x[i])
        d2 = jnp.minimum(d2, jnp.sum((x - x[i]) ** 2, axis=-1))
        return (cents, d2, j + 1), None

    k0, k1 = jax.random.split(key)
    first = jax.random.randint(k0, (), 0, n)
    cents = jnp.zeros((count, x.shape[1]), x.dtype).at[0].set(x[first])
    d2 = jnp.sum((x - x[first]) ** 2, axis=-1)
    (cents, _, _), _ = jax.lax.scan(seed, (cents, d2, 1), jax.random.split(k1, count - 1))

    def lloyd(_, cents):
        lab = jnp.argmin(jnp.sum((x[:, None] - cents[None]) ** 2, axis=-1), axis=-1)
        onehot = jax.nn.one_hot(lab, count, dtype=x.dtype)
        size = jnp.sum(onehot, axis=0)
        mean = (onehot.T @ x) / jnp.where(size > 0, size, 1.0)[:, None]
        return jnp.where(size[:, None] > 0, mean, cents)

    return jax.lax.fori_loop(0, iters, lloyd, cents)


# ----------------------------------------------------------------------------- optimiser


@dataclasses.dataclass(frozen=True)
class PlacementSettings:
    """Settings of :func:`optimize_nominals` (hashable; not differentiated).

    Attributes:
        objective: per-pose value, ``"sigma"`` (σ(E)) or ``"rho"`` (unrolled ρ̂ at ``d``).
        smooth: the smooth worst case; for ``"lse"`` its parameter is the final temperature.
        temperature_start: initial log-sum-exp temperature, annealed geometrically to the final.
        steps: Adam steps per start.
        learning_rate: in normalised coordinates (1 = a half width of the workspace).
        batch: samples per step (a minibatch drawn from the training set when it is larger).
        d: initial error size for ``"rho"``, mm; rho_iters: unrolled iterations; rho_dirs:
            random directions per pose (plus the worst linear one).
        assignment: how a pose is assigned to nominals while training, over its ``soft_k``
            nearest with a distance scale τ annealed from ``tau_start`` to ``tau_end`` mm:
            ``"robust"`` (default; :func:`robust_sigma_e`, an upper bound of the
            nearest-nominal value), ``"soft"`` (:func:`soft_sigma_e`, a softmin average) or
            ``"hard"`` (nearest only); or ``"best"``, the rule of a nominal table: each pose
            takes the best of its ``BEST_OF`` nearest nominals (:func:`sigma_e_best`, the
            limit of a fine table, :mod:`hapjax.design._table`); or ``"table"``, the table
            rule itself: each pose takes the nominal of its cell of a ``table_shape`` table
            (:func:`table_sigma_e`), the assignment re-computed every ``reassign_every``
            rounds (:func:`reassign_table`). The figures reported for the first three use the
            nearest-nominal rule; for ``"best"`` and ``"table"``, the same rule.
        table_shape: cells per map axis of ``"table"`` (``None``: the mechanism's default,
            :func:`hapjax.design._table.default_shape`, stylus 2x2x2x4x4).
        reassign_every: rounds between re-assignments of ``"table"``'s cells.
        probes: worst selection poses refined by local ascent when scoring an iterate; 0 scores
            the plain sampled worst case (which ranks placements worse on the held-out set:
            σ(E) has narrow peaks that the selection set's samples miss).
        corner_rounds: for ``"table"``, rounds of the corner polish after the main steps
            (:func:`hapjax.design._corners.polish`: the cells' corners join the training poses
            and the assignment; 0: none); :func:`hapjax.place_nominals` polishes its best start
            only.
        corner_steps: Adam steps per corner round.
        corner_top: (pose or corner, nominal) pairs of highest ``σ(E)`` trained on per round.
        corner_learning_rate: the polish's Adam rate, in normalised coordinates (as
            ``learning_rate``).
    """

    objective: str = "sigma"
    smooth: obj.Smooth = obj.Smooth("lse", 0.003)
    temperature_start: float = 0.02
    steps: int = 300
    learning_rate: float = 0.002
    batch: int = 8192
    d: float = 1.0
    rho_iters: int = 4
    rho_dirs: int = 1
    assignment: str = "robust"
    soft_k: int = 4
    tau_start: float = 5.0
    tau_end: float = 0.2
    probes: int = 1024
    table_shape: tuple | None = None
    reassign_every: int = 1
    corner_rounds: int = 6
    corner_steps: int = 40
    corner_top: int = 8192
    corner_learning_rate: float = 0.001

    @property
    def polish_steps(self) -> int:
        """Adam steps of the corner polish: ``corner_rounds × corner_steps`` for ``"table"``, else 0."""
        return self.corner_rounds * self.corner_steps if self.assignment == "table" else 0

    @property
    def rule(self) -> str:
        """The selection rule the hard values, mining and scoring use: ``"table"``, ``"best"`` or
        ``"nearest"``."""
        return self.assignment if self.assignment in ("best", "table") else "nearest"

    def __post_init__(self):
        if self.assignment not in ASSIGNMENTS:
            raise InputError(f"assignment must be one of {ASSIGNMENTS}, got {self.assignment!r}")
        if self.objective not in OBJECTIVES:
            raise InputError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.steps < 0 or self.batch < 1 or self.probes < 0:
            raise InputError(f"steps and probes must be >= 0 and batch >= 1, got {self.steps}, {self.probes}, {self.batch}")
        for name in ("learning_rate", "temperature_start", "d"):
            positive(name, getattr(self, name))
        if self.reassign_every < 1:
            raise InputError(f"reassign_every must be >= 1 round, got {self.reassign_every}")
        for name in ("corner_rounds", "corner_steps", "corner_top"):
            object.__setattr__(self, name, count(name, getattr(self, name), minimum=int(name != "corner_rounds")))
        object.__setattr__(self, "corner_learning_rate", positive("corner_learning_rate", self.corner_learning_rate))
        if self.table_shape is not None:
            shape = tuple(int(c) for c in self.table_shape)
            if not shape or min(shape) < 1:
                raise InputError(f"table_shape must be positive cell counts, got {self.table_shape!r}")
            object.__setattr__(self, "table_shape", shape)


def _nearest_sigmas(geometry, nominals, x, k: int) -> tuple[jax.Array, jax.Array]:
    """``(σ_j (s, k), r_j (s, k))``: ``σ(E(x; x0_j))`` (error norm) and the Theorem distance
    (mm, :func:`hapjax.design._objectives.metric`) of the ``k`` nominals nearest each pose,
    nearest first."""
    r = obj.metric(geometry, x[:, None, :], nominals[None])  # (s, M)
    neg, idx = jax.lax.top_k(-r, min(k, nominals.shape[0]))
    jinv = jnp.linalg.inv(geometry.jacobian(nominals))
    return obj.error_sigma(geometry, jinv[idx], geometry.jacobian(x)[:, None]), -neg


def soft_sigma_e(geometry, nominals, x, tau, k: int) -> jax.Array:
    """``(n,)`` ``Σ_j w_j σ(E(x; x0_j))`` over the ``k`` nominals nearest ``x`` (Theorem metric
    ``r_j``), weights ``w = softmax(-r / τ)`` (``τ`` mm). Tends to the nearest-nominal value as
    ``τ -> 0``; for ``τ > 0`` a nominal feels the poses it could take over from a neighbour.
    A weighted mean: near a cell boundary it can lie below the nearest-nominal value."""
    s, r = _nearest_sigmas(geometry, nominals, x, k)
    return jnp.sum(jax.nn.softmax(-r / tau, axis=-1) * s, axis=-1)


def robust_sigma_e(geometry, nominals, x, tau, k: int) -> jax.Array:
    """``(n,)`` ``max_j [σ(E(x; x0_j)) - (r_j - r_min) / τ]`` over the ``k`` nominals nearest
    ``x`` (Theorem metric ``r_j``, ``τ`` mm per unit of ``σ``).

    The nearest nominal enters with no penalty, so this is never below the nearest-nominal
    value and equals it once every other nominal is more than ``τ σ_max`` mm further away
    (in particular as ``τ -> 0``). A pose that a small move of the nominals could hand to a
    worse nominal already counts against it, and the gradient through ``r_j`` pushes such a
    nominal away from poses it serves badly."""
    s, r = _nearest_sigmas(geometry, nominals, x, k)
    return jnp.max(s - (r - r[:, :1]) / tau, axis=-1)


@functools.partial(jax.jit, static_argnames="k")  # one program per shape, not one per primitive
def sigma_e_best(geometry, nominals, x, k: int = BEST_OF) -> jax.Array:
    """``(s,)`` ``min_j σ(E(x; x0_j))`` over the ``k`` nominals nearest each pose (all of them
    when ``M <= k``): the value of a pose under a nominal table fine enough that its cell takes
    the pose's best nominal. Differentiable (the gradient goes to the best nominal)."""
    s, _ = _nearest_sigmas(geometry, nominals, x, k)
    return jnp.min(s, axis=-1)


# ----------------------------------------------------------------------------- the table rule in training


class CellTable(NamedTuple):
    """A nominal table as jitted code takes it (a pytree, so that a new assignment does not
    recompile): per map axis the increasing cell edges ``(c_k + 1,)`` in map units, and the
    nominal index of each of the ``prod c_k`` cells, C order (last axis fastest), as
    :class:`hapjax.design._table.NominalTable` lays them out."""

    edges: tuple
    assignment: jax.Array


def cell_table(geometry, workspace, shape, assignment, dtype=jnp.float64) -> CellTable:
    """A :class:`CellTable` of equal cells over ``workspace`` (``shape`` cells per map axis)."""
    lo, hi = _box(workspace)
    if len(shape) != lo.size or min(shape) < 1:
        raise InputError(f"a table shape needs {lo.size} positive counts, got {tuple(shape)}")
    edges = tuple(jnp.asarray(np.linspace(lo[k], hi[k], shape[k] + 1), dtype) for k in range(lo.size))
    a = jnp.asarray(assignment, jnp.int32)
    if a.shape != (int(np.prod(shape)),):
        raise InputError(f"a {'x'.join(map(str, shape))} table needs {int(np.prod(shape))} assignments, got {a.shape}")
    return CellTable(edges, a)


def table_cells(edges, coords: jax.Array) -> jax.Array:
    """``(...)`` int32 cell of map coordinates ``(..., k)``, each clamped into the box (what a
    real-time loop does with its estimate); equal to ``NominalTable.cell_of(coords,
    clamp=True)`` for finite coordinates (a point on an inner edge goes to the upper cell)."""
    cell = jnp.zeros(coords.shape[:-1], jnp.int32)
    for k, e in enumerate(edges):
        i = jnp.searchsorted(e[1:-1], coords[..., k], side="right").astype(jnp.int32)
        cell = cell * (e.shape[0] - 1) + jnp.clip(i, 0, e.shape[0] - 2)
    return cell


def table_nominals(geometry, table: CellTable, x: jax.Array) -> jax.Array:
    """``(s,)`` the nominal index that ``table`` gives each pose ``x (s, n)`` (its own cell)."""
    return table.assignment[table_cells(table.edges, map_coordinates(geometry, x))]


@jax.jit  # one program per shape, not one per primitive
def table_sigma_e(geometry, nominals, x, table: CellTable) -> jax.Array:
    """``(s,)`` ``σ(E(x; x0_{a(C(x))}))``: each pose with the nominal of its cell ``C(x)``
    (:func:`table_nominals`), in the error norm. One nominal per pose; differentiable in the
    nominals (the assignment is a constant of the pose) and in the pose within its cell."""
    idx = table_nominals(geometry, table, x)
    jinv = jnp.linalg.inv(geometry.jacobian(nominals))
    return obj.error_sigma(geometry, jinv[idx], geometry.jacobian(x))


def _pair_sigmas(mechanism, jinv, jx, i, j):
    """``(P,)`` ``σ(W (I - J(x0_j)^-1 J(x_i)) W^{-1})`` of the pairs ``(i, j)`` (pose rows of
    ``jx``, nominal rows of ``jinv``; a NaN counts as ``inf``). Values only."""
    s = obj.top_singular_value(obj.error_matrix_rows(mechanism, jinv, j, jx[i]))
    return jnp.where(jnp.isnan(s), jnp.inf, s)


def _merge(floor, s, seg, valid, cells: int, m: int):
    """``floor (cells, M)`` raised by the values ``s`` of flat pairs ``seg = cell * M + j``
    (``valid``: which of them count)."""
    top = jax.ops.segment_max(s, jnp.where(valid, seg, jnp.int32(cells * m)), num_segments=cells * m + 1)
    return jnp.maximum(floor, top[:-1].reshape(cells, m))


#: Relative slack of the screen in :func:`_cell_max_screened`: far above the round-off of the
#: bound (a few ulps), far below its spread (``|E|_F / σ`` is about 1.02 in the median).
_SCREEN_SLACK = 1e-6


@functools.partial(jax.jit, static_argnames=("cells", "capacity"))
def _cell_max_screened(mechanism, jinv, jx, cell, floor, cells: int, capacity: int):
    """``floor (cells, M)`` (a running maximum) raised by ``max σ(E(x; x0_j))`` over the poses
    ``x`` of each cell (:func:`_pair_sigmas`), with ``σ`` evaluated only for the pairs that can
    raise a cell's maximum; and how many pairs those were (the result is valid only where that
    count is ``<= capacity``).

    ``σ <= |W E W^{-1}|_F``. First the pair of largest Frobenius norm of every cell and nominal
    takes its exact ``σ``, which raises ``floor``; then every pair whose Frobenius norm is not
    below the raised floor takes it. The others cannot be a cell's maximum, so the result is
    the maximum over every pair, to round-off (XLA rounds the same products differently in
    programs of other shapes: a few ulps)."""
    m, n = jinv.shape[0], jx.shape[-1]
    # |W (I - A B) W^-1|_F^2 = n - 2 tr(A B) + <A^T W^2 A, B W^-2 B^T> for A = J(x0)^-1, B = J(x):
    # small matrix products over the pairs instead of every E, with a bound on their round-off
    # (64 eps times the sums of the terms' magnitudes) added, so that it stays a bound.
    w = obj.weights(mechanism, jx.dtype)
    w2 = jnp.ones((n,), jx.dtype) if w is None else w * w
    g = jnp.einsum("jap,a,jaq->jpq", jinv, w2, jinv).reshape(m, n * n)
    h = jnp.einsum("spb,b,sqb->spq", jx, 1 / w2, jx).reshape(-1, n * n)
    b, at = jx.reshape(-1, n * n), jnp.swapaxes(jinv, -1, -2).reshape(m, n * n)
    tr, q = b @ at.T, h @ g.T
    slack = 64 * jnp.finfo(jx.dtype).eps * (n + 2 * (jnp.abs(b) @ jnp.abs(at).T) + jnp.abs(h) @ jnp.abs(g).T)
    fro = jnp.sqrt(jnp.maximum(n - 2 * tr + q, 0) + slack).reshape(-1)
    fro = jnp.where(jnp.isnan(fro), jnp.inf, fro) * (1 + _SCREEN_SLACK)
    seg = (cell[:, None] * m + jnp.arange(m, dtype=jnp.int32)).reshape(-1)
    peak = jax.ops.segment_max(fro, seg, num_segments=cells * m)
    seeds = min(cells * m, capacity)  # at most one pair per cell and nominal (ties aside)
    at_peak = fro == peak[seg]
    first = jnp.nonzero(at_peak, size=seeds, fill_value=0)[0]
    floor = _merge(floor, _pair_sigmas(mechanism, jinv, jx, first // m, first % m), seg[first],
                   jnp.arange(seeds) < jnp.sum(at_peak), cells, m)
    keep = ~(fro < floor.reshape(-1)[seg])
    count = jnp.sum(keep)
    pick = jnp.nonzero(keep, size=capacity, fill_value=0)[0]
    s = _pair_sigmas(mechanism, jinv, jx, pick // m, pick % m)
    return _merge(floor, s, seg[pick], jnp.arange(capacity) < count, cells, m), count


@jax.jit
def _inverse_jacobians(mechanism, nominals):
    return jnp.linalg.inv(mechanism.jacobian(nominals))


@jax.jit
def _jacobians(mechanism, x):
    return mechanism.jacobian(x)


def cell_max_sigma(mechanism, nominals, x, cell, cells: int, chunk: int = 8192) -> np.ndarray:
    """``(cells, M)`` the sampled worst ``σ(E(x; x0_j))`` over the poses ``x (s, n)`` of each
    cell for every nominal ``j`` (``-inf`` for a cell without poses; a NaN counts as ``inf``),
    in fixed-size chunks of about ``2^16`` pairs and at most ``chunk`` poses (the last padded
    with its last pose, which changes no maximum). ``cell``: the poses' int cell indices
    ``(s,)``, or a function from a chunk of poses to theirs.

    Most pairs cannot be a cell's maximum, and a cheap bound says which
    (:func:`_cell_max_screened`): the exact ``σ`` is taken for the rest, and for a whole chunk
    where too many remain. The result equals evaluating every pair, to round-off."""
    x = np.asarray(x)  # host slices: a device slice compiles once per offset
    noms = jnp.asarray(nominals, x.dtype)
    m = int(noms.shape[0])
    cell_of = cell if callable(cell) else None
    cell = None if callable(cell) else np.asarray(cell, np.int32)
    jinv = _inverse_jacobians(mechanism, noms)
    worst = jnp.full((cells, m), -jnp.inf, x.dtype)
    size = max(1, min(chunk, (1 << 16) // m, x.shape[0]))
    capacity = max(256, size * m // 16)
    for a in range(0, x.shape[0], size):
        xx = x[a:a + size]
        pad = size - xx.shape[0]
        xx = np.concatenate([xx, np.repeat(xx[-1:], pad, axis=0)]) if pad else xx
        if cell_of is None:
            cc = cell[a:a + size]
            cc = np.concatenate([cc, np.repeat(cc[-1:], pad)]) if pad else cc
        else:
            cc = cell_of(xx)
        jx = _jacobians(mechanism, xx)
        new, count = _cell_max_screened(mechanism, jinv, jx, cc, worst, cells=cells, capacity=capacity)
        if int(count) > capacity:  # too many pairs left: room for all of them
            new, _ = _cell_max_screened(mechanism, jinv, jx, cc, worst, cells=cells, capacity=size * m)
        worst = new
    return np.asarray(worst, np.float64)


@jax.jit
def _cells_of(mechanism, edges, x):
    return table_cells(edges, map_coordinates(mechanism, x))


def cell_worst(geometry, nominals, x, table: CellTable, chunk: int = 8192) -> np.ndarray:
    """``(C, M)`` the sampled worst ``σ(E(x; x0_j))`` of every cell ``C`` of ``table`` over the
    poses ``x (s, n)`` in it, for every nominal ``j`` (``-inf`` for a cell without poses;
    :func:`cell_max_sigma`)."""
    cells = int(table.assignment.shape[0])
    return cell_max_sigma(geometry, nominals, x, functools.partial(_cells_of, geometry, table.edges), cells, chunk)


def reassign_table(geometry, nominals, x, table: CellTable) -> CellTable:
    """The table whose cells each take the nominal of smallest sampled worst case over the
    poses ``x`` in the cell, ``a(C) = argmin_j max_{x in C} σ(E(x; x0_j))``. A cell keeps its
    nominal where that one attains the minimum, or where no pose of ``x`` lies in it, so the
    sampled worst case of every cell over ``x`` never rises (host-side, not differentiated)."""
    return assign_by_worst(table, cell_worst(geometry, nominals, x, table))


def assign_by_worst(table: CellTable, worst: np.ndarray) -> CellTable:
    """``table`` with each cell on the nominal of smallest ``worst (C, M)``; a cell keeps its
    nominal where that one attains the minimum or where ``worst`` is ``-inf`` throughout
    (nothing seen there), so no cell's value rises."""
    old = np.asarray(table.assignment)
    rows = np.arange(old.size)
    best = np.argmin(worst, axis=1)
    keep = (worst[rows, old] <= worst[rows, best]) | np.all(worst == -np.inf, axis=1)
    return table._replace(assignment=jnp.asarray(np.where(keep, old, best), jnp.int32))


def fit_table(geometry, workspace, shape, nominals, x, corners: bool = False) -> CellTable:
    """A :class:`CellTable` of ``shape`` cells for ``nominals``: each cell starts with the
    nominal nearest its centre pose (Theorem metric) and is then re-assigned on the poses
    ``x`` (:func:`reassign_table`; with ``corners``, on them and the cell's corners,
    :func:`hapjax.design._corners.reassign_with_corners`)."""
    lo, hi = _box(workspace)
    axes = [lo[k] + (np.arange(c) + 0.5) * (hi[k] - lo[k]) / c for k, c in enumerate(shape)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, lo.size)
    noms = jnp.asarray(nominals, x.dtype)
    y = poses_from_map(_in_dtype(geometry, x.dtype), jnp.asarray(centres, x.dtype))
    near = jnp.argmin(obj.metric(geometry, y[:, None, :], noms[None]), axis=-1)
    table = cell_table(geometry, workspace, shape, near, x.dtype)
    if corners:
        from . import _corners

        return _corners.reassign_with_corners(geometry, noms, x, table)
    return reassign_table(geometry, noms, x, table)


def training_table_shape(settings: PlacementSettings, geometry) -> tuple[int, ...]:
    """``settings.table_shape``, or the mechanism's default table shape."""
    if settings.table_shape is not None:
        return settings.table_shape
    from ..design._table import default_shape

    return default_shape(geometry)


def rule_values(rule: str, geometry, nominals, x, table: CellTable | None = None) -> jax.Array:
    """``σ(E)`` of each pose under a selection rule: ``"nearest"``, ``"best"`` or ``"table"``
    (the nominal of the pose's cell of ``table``)."""
    if rule == "table":
        return table_sigma_e(geometry, nominals, x, table)
    return sigma_e_best(geometry, nominals, x) if rule == "best" else obj.sigma_e_assigned(geometry, nominals, x)


def per_pose_values(settings: PlacementSettings, geometry, nominals, x, key, tau=None, table=None) -> jax.Array:
    """``(n,)`` the value whose worst case is minimised, each pose with its nominal (assigned
    robustly or softly when ``tau`` is given and the settings ask for it; by ``table`` for the
    table rule)."""
    if settings.objective == "sigma":
        if settings.assignment == "table":
            return table_sigma_e(geometry, nominals, x, table)
        if settings.assignment == "best":
            return sigma_e_best(geometry, nominals, x)
        if tau is not None and settings.assignment == "soft":
            return soft_sigma_e(geometry, nominals, x, tau, settings.soft_k)
        if tau is not None and settings.assignment == "robust":
            return robust_sigma_e(geometry, nominals, x, tau, settings.soft_k)
        return obj.sigma_e_assigned(geometry, nominals, x)
    e0 = _error_directions(geometry, nominals, x, key, settings.d, settings.rho_dirs)
    return obj.unrolled_contraction(geometry, nominals, x, e0, settings.rho_iters)


def _error_directions(geometry, nominals, x, key, d, k):
    """``(s, k + 1, n)`` fixed initial errors of size ``d`` in the error norm: the worst linear
    direction (top right singular vector of ``W E W^{-1}``, held constant, mapped back by
    ``W^{-1}``) and ``k`` random ones."""
    e = jax.lax.stop_gradient(obj.error_matrix_assigned(geometry, nominals, x))
    w = obj.weights(geometry, x.dtype)
    worst = obj.held_top_vector(e) * d
    z = jax.random.normal(key, (x.shape[0], k, x.shape[-1]), x.dtype)
    if w is None:
        rand = d * z / jnp.linalg.norm(z, axis=-1, keepdims=True)
    else:
        worst = worst / w
        rand = d * z / jnp.linalg.norm(z * w, axis=-1, keepdims=True)
    return jnp.concatenate([worst[:, None], rand], axis=1)


def make_step(settings: PlacementSettings, geometry, workspace, optimizer) -> Callable:
    """A jitted step ``(u, opt_state, x_train, key, temperature, tau, table=None) -> (u,
    opt_state, loss, worst)``: ``loss`` is the smooth objective of the batch at the incoming
    ``u``, ``worst`` its hard max; ``table`` (a :class:`CellTable`) is the table rule's current
    assignment. ``trace_count()`` on the returned function tells how often it was traced (tests)."""
    traces = [0]

    def loss_fn(u, x, key, temperature, tau, table):
        noms = nominals_from_params(u, workspace, geometry)
        v = per_pose_values(settings, geometry, noms, x, key, tau, table)
        hard = v if settings.assignment in ("hard", "best", "table") else per_pose_values(settings, geometry, noms, x, key)
        return obj.smooth_max(v, settings.smooth, temperature), jnp.max(jax.lax.stop_gradient(hard))

    @jax.jit
    def step(u, opt_state, x_train, key, temperature, tau, table=None):
        traces[0] += 1  # a Python side effect: runs only while tracing
        kb, kd = jax.random.split(key)
        n = x_train.shape[0]
        if n > settings.batch:
            x = x_train[jax.random.choice(kb, n, (settings.batch,), replace=False)]
        else:
            x = x_train
        (loss, worst), grad = jax.value_and_grad(loss_fn, has_aux=True)(u, x, kd, temperature, tau, table)
        # optax's Adam raises a float to its int32 step count: allow that promotion here.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimizer.update(grad, opt_state, u)
        return optax.apply_updates(u, updates), opt_state, loss, worst

    step.trace_count = lambda: traces[0]
    step.hard_values = hard_values_fn(geometry, settings.rule)
    step.ascend = ascent_fn(geometry, workspace, rule=settings.rule)
    return step


@dataclasses.dataclass(frozen=True)
class TrainingSamples:
    """Where the samples an optimiser may look at come from; all are uniform over the workspace
    box (:func:`sample_box`) from one key, in disjoint index ranges, so that a held-out set
    drawn from ``[held_out_start, ...)`` never meets them. The set methods take the mechanism
    (or, as before, a stylus length) after the workspace.

    Attributes:
        base: ``n_base`` samples, indices ``[0, n_base)``, always in the training batch.
        selection: ``n_selection`` samples after them, used only to pick the best iterate of a
            run and the result among the runs and the baselines.
        pools: ``rounds`` fresh pools of ``n_pool`` samples each after those, mined for the
            ``n_hard`` worst poses (kept in a fixed-size buffer, so shapes never change).
    """

    n_base: int = 4096
    n_selection: int = 65536
    n_pool: int = 32768
    n_hard: int = 4096
    rounds: int = 10

    def __post_init__(self):
        for name in ("n_base", "n_selection", "n_pool", "n_hard", "rounds"):
            object.__setattr__(self, name, count(f"TrainingSamples.{name}", getattr(self, name), minimum=1))
        if self.n_hard > self.n_pool:
            raise InputError(f"n_hard ({self.n_hard}) cannot exceed n_pool ({self.n_pool})")

    @property
    def total(self) -> int:
        """Number of distinct samples the optimiser looks at."""
        return self.n_base + self.n_selection + self.rounds * self.n_pool

    @property
    def held_out_start(self) -> int:
        """First index free for a held-out set."""
        return self.total

    def base_set(self, key, workspace, mechanism):
        return sample_box(key, workspace, self.n_base, mechanism)

    def selection_set(self, key, workspace, mechanism):
        return sample_box(key, workspace, self.n_selection, mechanism, start=self.n_base)

    def pool(self, key, workspace, mechanism, r: int):
        start = self.n_base + self.n_selection + r * self.n_pool
        return sample_box(key, workspace, self.n_pool, mechanism, start=start)


@dataclasses.dataclass
class PlacementRun:
    """Result of one start: the best nominals ``(M, n)`` (lowest hard worst case on the
    selection set, checked at the end of every round), that worst case, and the history
    (per step: smooth loss, hard batch worst case, temperature, τ; per round: selection worst).
    For the table rule, ``table`` is the :class:`CellTable` the best nominals were scored with
    (assigned on training poses only), and ``training`` the run's final training poses (base
    set, last hard-pose buffer and every pool; what :func:`polish_run` trains on); ``None``
    otherwise."""

    nominals: jax.Array
    best_worst: float
    history: dict
    table: CellTable | None = None
    training: jax.Array | None = None


def _schedules(settings: PlacementSettings) -> tuple[np.ndarray, np.ndarray]:
    """Per-step log-sum-exp temperature and assignment scale τ (mm), both geometric."""
    t1 = settings.smooth.parameter if settings.smooth.kind == "lse" else settings.temperature_start
    t0 = max(settings.temperature_start, t1)
    frac = np.arange(settings.steps) / max(settings.steps - 1, 1)
    return t0 * (t1 / t0) ** frac, settings.tau_start * (settings.tau_end / settings.tau_start) ** frac


_hard_values = jax.jit(rule_values, static_argnums=0)


def hard_values_fn(geometry, rule: str = "nearest", table: CellTable | None = None) -> Callable:
    """``(nominals (M, n), x (s, n)) -> σ(E) (s,)`` with the selection ``rule``
    (:func:`rule_values`; ``"table"`` with ``table``, also accepted as a keyword of the call),
    jitted once per shape for every geometry (the geometry is an argument, not a constant)."""
    if table is not None:
        return functools.partial(_hard_values, rule, geometry, table=table)
    return functools.partial(_hard_values, rule, geometry)


@functools.partial(jax.jit, static_argnames=("workspace", "steps", "size", "rule"))
def _ascend(geometry, noms, x, workspace, steps, size, rule="nearest", table=None):
    def total(u):
        return jnp.sum(rule_values(rule, geometry, noms, nominals_from_params(u, workspace, geometry), table))

    def body(k, u):
        h = size * (1.0 - k.astype(u.dtype) / steps)
        return jnp.clip(u + h * jnp.sign(jax.grad(total)(u)), -1.0, 1.0)

    u0 = params_from_nominals(x, workspace, geometry)
    return nominals_from_params(jax.lax.fori_loop(0, steps, body, u0), workspace, geometry)


def ascent_fn(geometry, workspace, steps: int = 24, size: float = 0.05, rule: str = "nearest",
              table: CellTable | None = None) -> Callable:
    """``(nominals, x (s, n)) -> x' (s, n)``: each pose moved uphill in ``σ(E)`` (under the
    selection ``rule``, re-assigned every step; for ``"table"`` the nominal of the cell the
    pose is in, by ``table``) by projected sign-gradient steps in normalised workspace
    coordinates (``size`` shrinking linearly to 0), kept inside the box. It turns sampled bad
    poses into near-local maxima, so the worst case is not missed between samples. Jitted
    once per shape and settings."""
    kw = {} if table is None else {"table": table}
    return functools.partial(_ascend, geometry, workspace=workspace, steps=steps, size=size, rule=rule, **kw)


def selection_score(hard, ascend, nominals, selection, probes: int, values=None) -> float:
    """Hard (nearest-nominal) worst ``σ(E)`` of ``nominals`` over the selection set; with
    ``probes > 0`` the worst ``probes`` poses are also refined by local ascent (an estimate of
    the continuous worst case rather than of a sampled one like the held-out table's).
    ``values``: ``hard(nominals, selection)`` when the caller has it already."""
    v = hard(nominals, selection) if values is None else values
    w = jnp.max(v)
    n = min(probes, selection.shape[0])
    if n > 0:
        w = jnp.maximum(w, jnp.max(hard(nominals, ascend(nominals, selection[jax.lax.top_k(v, n)[1]]))))
    return float(w)


def run_placement(
    key, geometry, workspace, samples: TrainingSamples, start_nominals, settings: PlacementSettings,
    *, step=None, progress=None, polish: bool = True,
) -> PlacementRun:
    """Adam from ``start_nominals (M, n)``; see the module doc.

    The steps are split into ``samples.rounds`` rounds. Each round trains on the base set
    plus a buffer of hard poses; at its end the buffer is refilled with the worst (hard
    ``σ(E)`` under the selection rule) poses of a fresh pool and of itself (an exchange method
    for the semi-infinite min-max), and the iterate is scored on the selection set. ``step``
    reuses a function from :func:`make_step` (same settings and ``M``: it compiles once for
    every start); ``progress`` is an optional tqdm-like bar.

    For the table rule the table is fitted to the start on the base set and the first pool
    (:func:`fit_table`); at the end of every ``settings.reassign_every``-th round its cells are
    re-assigned (:func:`reassign_table`) on the base set, the buffer and every pool drawn so
    far, the next one included (the training poses, never the selection set: more poses per
    cell, a steadier assignment), before the iterate is scored and the buffer mined under it.
    With ``polish``, the best iterate is then polished for the cells' corners
    (:func:`polish_run`), and the best-scoring polished iterate returned with its corner-aware
    table (the polish's start counts).
    """
    dtype = start_nominals.dtype
    workspace = check_workspace(workspace, geometry)
    optimizer = optax.adam(settings.learning_rate)
    step = make_step(settings, geometry, workspace, optimizer) if step is None else step
    base = samples.base_set(key, workspace, geometry).astype(dtype)
    selection = samples.selection_set(key, workspace, geometry).astype(dtype)
    u = params_from_nominals(start_nominals, workspace, geometry)
    opt_state = optimizer.init(u)
    pools = [samples.pool(key, workspace, geometry, 0).astype(dtype)]  # the pools drawn so far

    table = None
    if settings.rule == "table":
        shape = training_table_shape(settings, geometry)
        table = fit_table(geometry, workspace, shape, start_nominals, jnp.concatenate([base, pools[0]]))

    def rule(table):
        kw = {} if table is None else {"table": table}
        return functools.partial(step.hard_values, **kw), functools.partial(step.ascend, **kw)

    def mine(u, buffer, fresh, table):
        hard, ascend = rule(table)
        noms = nominals_from_params(u, workspace, geometry)
        cand = jnp.concatenate([buffer, fresh])
        worst = cand[jax.lax.top_k(hard(noms, cand), samples.n_hard)[1]]
        return ascend(noms, worst)

    def score(u, table):
        hard, ascend = rule(table)
        return selection_score(hard, ascend, nominals_from_params(u, workspace, geometry), selection, settings.probes)

    buffer = mine(u, jnp.zeros((0, geometry.n), dtype), pools[0], table)
    temps, taus = _schedules(settings)
    hist = {"loss": [], "worst": [], "temperature": [], "tau": [], "round_selection_worst": []}
    if table is not None:
        hist["reassigned_cells"] = []
    best_u, best_table, best = u, table, score(u, table)
    hist["round_selection_worst"].append(best)
    bounds = np.linspace(0, settings.steps, samples.rounds + 1).round().astype(int)
    skey = jax.random.fold_in(key, 1 << 20)  # step randomness, apart from the sample indices
    for r in range(samples.rounds):
        x_train = jnp.concatenate([base, buffer])
        for i in range(bounds[r], bounds[r + 1]):
            t, tau = jnp.asarray(temps[i], dtype), jnp.asarray(taus[i], dtype)
            u, opt_state, loss, worst = step(u, opt_state, x_train, jax.random.fold_in(skey, i), t, tau, table)
            hist["loss"].append(float(loss))
            hist["worst"].append(float(worst))
            hist["temperature"].append(float(temps[i]))
            hist["tau"].append(float(taus[i]))
            if progress is not None:
                progress.set_postfix(objective=f"{float(loss):.4f}", best=f"{best:.4f}")
                progress.update(1)
        fresh = samples.pool(key, workspace, geometry, r + 1).astype(dtype) if r + 1 < samples.rounds else None
        if table is not None and fresh is not None:
            pools.append(fresh)
        if table is not None and (r + 1) % settings.reassign_every == 0:
            seen = jnp.concatenate([base, buffer, *pools])
            new = reassign_table(geometry, nominals_from_params(u, workspace, geometry), seen, table)
            hist["reassigned_cells"].append(int(np.sum(np.asarray(new.assignment) != np.asarray(table.assignment))))
            table = new
        w = score(u, table)
        hist["round_selection_worst"].append(w)
        if w < best:
            best, best_u, best_table = w, u, table
        if fresh is not None:
            buffer = mine(u, buffer, fresh, table)
    seen = None if table is None else jnp.concatenate([base, buffer, *pools])
    run = PlacementRun(nominals_from_params(best_u, workspace, geometry), best, hist, best_table, seen)
    return polish_run(key, geometry, workspace, samples, run, settings, progress=progress) if polish else run


def polish_run(key, geometry, workspace, samples: TrainingSamples, run: PlacementRun, settings: PlacementSettings,
               *, progress=None) -> PlacementRun:
    """``run`` polished for the table cells' corners (``settings.corner_rounds`` rounds of
    :func:`hapjax.design._corners.polish` on ``run.training``), scored on the selection set of
    ``(key, samples)`` as :func:`run_placement` scores; ``run`` itself for another rule or
    without corner rounds. The history gains ``"corners"``."""
    if run.table is None or settings.rule != "table" or not settings.corner_rounds:
        return run
    if run.training is None:
        raise InputError("polish_run needs the run's training poses (PlacementRun.training), got None")
    from . import _corners

    workspace = check_workspace(workspace, geometry)

    selection = samples.selection_set(key, workspace, geometry).astype(run.nominals.dtype)
    hard, ascend = hard_values_fn(geometry, "table"), ascent_fn(geometry, workspace, rule="table")

    def score(noms, t):
        return selection_score(functools.partial(hard, table=t), functools.partial(ascend, table=t), noms, selection,
                               settings.probes)

    nominals, table, best, corners = _corners.polish(
        geometry, workspace, run.nominals, run.table, run.training, score, rounds=settings.corner_rounds,
        steps=settings.corner_steps, top=settings.corner_top, learning_rate=settings.corner_learning_rate,
        smooth=settings.smooth, progress=progress)
    return dataclasses.replace(run, nominals=nominals, best_worst=best, table=table,
                               history={**run.history, "corners": corners})
