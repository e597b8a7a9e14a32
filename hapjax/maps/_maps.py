"""Workspace-wide convergence maps: sampling, per-sample metrics and sharded chunks.

A **sample** is one (true pose, initial error) pair run for ``N`` iterations of the
fixed-Jacobian estimator (docs/maps.md#samples). A map has ``poses × k`` samples, ``k`` =
errors per pose (+1 for the worst linear direction). Sample ``s`` belongs to pose
``s // k``; everything about it is a function of ``(seed, s)`` alone:

- randomness is counter based: Threefry-2x32 of the key on the counter
  ``(global index, stream · 2^16 + word block)`` (:func:`hapjax._soa.words`), so no key is split per
  sample and a sample's numbers do not depend on the chunk or device that draws it;
- the per-sample arithmetic is elementwise in the structure-of-arrays layout of
  :mod:`hapjax.estimator._kernel` (including the worst direction, by an elementwise power iteration
  instead of a batched SVD), computed in blocks of a fixed size;
- the per-cell aggregates (:mod:`hapjax.maps._aggregate`) are integer sums and maxima.

Hence the aggregates are bit-identical whatever the chunk size and device count. Each
device of ``jax.devices()`` (several CPU devices, a GPU, or the devices of several hosts
under ``jax.distributed``) runs the same single-device program on its part of a chunk and
folds its blocks into its own aggregate, merged only when read (:class:`MapRun`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import itertools
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .. import _soa
from .._errors import InputError
from ..estimator import _contraction, _native
from ..estimator._status import Status
from ..mechanisms._base import Mechanism, check_mechanism
from ..theory import _bounds
from . import _aggregate as agg_

#: The most nominal poses a map takes (each adds a column to the per-cell aggregates).
MAX_NOMINALS = 4096

#: Samples per block (rounded to whole poses): the unit of per-sample work.
BLOCK_SAMPLES = 16384
#: Largest aggregate, bytes per device, that a map accepts.
MAX_AGGREGATE_BYTES = 256 * 2**20

_STREAM_POSE, _STREAM_ERROR = _soa.POSE_STREAM, 2

#: ``MapSpec.tol`` and ``MapSpec.other_pose`` (mm) by dtype, where the spec gives none.
DEFAULT_TOL = {"float64": 1e-6, "float32": 1e-3}
DEFAULT_OTHER_POSE = {"float64": 1e-3, "float32": 1.0}


@dataclasses.dataclass(frozen=True)
class MapSpec:
    """Settings of a convergence map (everything that determines its result).

    Attributes:
        workspace: the box of map coordinates (``kind == "box"``): a stylus
            :class:`~hapjax.Workspace` or a :class:`~hapjax.Box` over the mechanism's
            ``workspace_axes``; ``None`` (the default): the mechanism's
            ``default_workspace()``, centred on its nominal pose.
        kind: ``"box"`` (uniform or grid poses in ``workspace``) or ``"ball"`` (both end
            points within ``r`` of the first nominal, ``|p - q| = L``).
        r: mm, radius of the ball.
        poses: ``"random"`` or ``"grid"`` (box only: cell-centred, ``grid`` points per axis).
        samples: requested number of samples (default 3·10^7, the command line's main job);
            rounded up to whole poses (random) or set by the grid.
        errors_per_pose: ``E`` random initial errors of size ``d`` per pose.
        worst_direction: add the top right singular vector of ``E(x)`` as one more error.
        d: mm, size of the initial errors.
        iters: ``N`` estimator iterations.
        alpha: step size ``α``.
        tol: mm, error for the iterations-to-tolerance count and ``Status.OK``; also the
            actuator residual (actuator units) below which an estimate counts as settled.
            ``None`` (the default): :data:`DEFAULT_TOL` of the dtype, 1e-6 in float64 and
            1e-3 in float32 (whose round-off near poses of 100-400 mm is 1e-5 to 1e-4 mm,
            so a float64 tolerance would leave every float32 sample ``NOT_CONVERGED``).
        other_pose: mm (error norm), final error above which a settled estimate (actuator
            residual ``<= tol``) is ``Status.OTHER_POSE``: it converged to another pose with
            the same actuator coordinates (docs/maps.md#statuses). ``None`` (the default):
            :data:`DEFAULT_OTHER_POSE` of the dtype, 1e-3 in float64 and 1 in float32
            (``1000 tol`` in both).
        axes: 1-3 of the mechanism's ``workspace_axes`` (stylus: ``x, y, z, azimuth,
            elevation``): the axes of the cell grid; ``None`` (the default): the mechanism's
            ``default_map_axes`` (stylus: azimuth, elevation; otherwise its first two).
        bins: cells per axis.
        seed: integer seed.
        dtype: ``"float64"`` or ``"float32"``.
        table: ``None`` (each pose uses its nearest nominal) or a nominal table
            (:class:`hapjax.NominalTable`, or its ``to_dict`` form): each pose uses the
            nominal of its cell (the true pose's cell; box maps inside the table's box only).
    """

    workspace: object = None
    kind: str = "box"
    r: float = 6.0
    poses: str = "random"
    samples: int = 30_000_000
    errors_per_pose: int = 4
    worst_direction: bool = False
    d: float = 1.0
    iters: int = 8
    alpha: float = 1.0
    tol: float | None = None
    other_pose: float | None = None
    axes: tuple | None = None
    bins: int = 24
    seed: int = 0
    dtype: str = "float64"
    table: tuple | None = None

    def __post_init__(self):
        if self.axes is not None:
            axes = self.axes.split(",") if isinstance(self.axes, str) else self.axes  # "x,y" as on the command line
            try:
                axes = tuple(axes)
            except TypeError:
                raise InputError(f"axes must be a sequence of map coordinate names, got {self.axes!r}") from None
            if not all(isinstance(a, str) for a in axes):
                raise InputError(f"axes must be map coordinate names, got {self.axes!r}")
            object.__setattr__(self, "axes", tuple(a.strip() for a in axes))
        if not isinstance(self.worst_direction, (bool, np.bool_)):
            raise InputError(f"worst_direction must be True or False, got {self.worst_direction!r}")
        object.__setattr__(self, "worst_direction", bool(self.worst_direction))
        if self.table is not None and not isinstance(self.table, tuple):
            # Held as nested tuples (axes, edges, assignment): hashable, and exact in the fingerprint.
            if not (isinstance(self.table, dict) or hasattr(self.table, "to_dict")):
                raise InputError(f"table must be a NominalTable or its dict (load_table), got {type(self.table).__name__}")
            t = self.table if isinstance(self.table, dict) else self.table.to_dict()
            try:
                table = (tuple(t["axes"]), tuple(tuple(float(v) for v in e) for e in t["edges"]),
                         tuple(int(a) for a in t["assignment"]))
            except (KeyError, TypeError, ValueError) as err:
                raise InputError(f"table must hold axes, edges and assignment (a NominalTable's dict), "
                                 f"got {type(err).__name__}: {err}") from None
            object.__setattr__(self, "table", table)
        if self.kind not in ("box", "ball"):
            raise InputError(f"workspace kind must be 'box' or 'ball', got {self.kind!r}")
        if self.poses not in ("random", "grid"):
            raise InputError(f"poses must be 'random' or 'grid', got {self.poses!r}")
        if self.poses == "grid" and self.kind == "ball":
            raise InputError("grid poses need a box workspace, not the ball")
        for name in ("samples", "errors_per_pose", "iters", "bins", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise InputError(f"{name} must be an integer, got {v!r}")
        if self.samples < 1:
            raise InputError(f"samples must be >= 1, got {self.samples}")
        if self.errors_per_pose < 0 or self.errors_per_pose + self.worst_direction < 1:
            raise InputError(f"need at least one initial error per pose, got errors_per_pose={self.errors_per_pose}")
        if not 1 <= self.iters <= 10_000:
            raise InputError(f"iters must be in 1..10000, got {self.iters}")
        if not 1 <= self.bins <= 1024:
            raise InputError(f"bins must be in 1..1024, got {self.bins}")
        if not 0 <= self.seed < 2**32:
            raise InputError(f"seed must be in 0..2^32-1, got {self.seed}")
        for name in ("r", "d", "alpha", "tol", "other_pose"):
            v = getattr(self, name)
            if v is None and name in ("tol", "other_pose"):
                continue  # by dtype, in for_mechanism (so that a replaced dtype changes it too)
            if isinstance(v, (bool, np.bool_)) or not (isinstance(v, (int, float, np.integer, np.floating))
                                                         and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.dtype not in ("float64", "float32"):
            raise InputError(f"dtype must be 'float64' or 'float32', got {self.dtype!r}")
        if self.axes is not None and (not 1 <= len(self.axes) <= 3 or len(set(self.axes)) != len(self.axes)):
            raise InputError(f"axes must be 1 to 3 distinct names, got {','.join(self.axes)!r}")
        if self.workspace is not None and not (hasattr(self.workspace, "lower") and hasattr(self.workspace, "upper")):
            raise InputError(f"workspace must be a hapjax Workspace or Box, got {type(self.workspace).__name__}")

    def for_mechanism(self, mechanism) -> "MapSpec":
        """This spec with its workspace resolved (``None``: the mechanism's default) and its
        axes checked against the mechanism's ``workspace_axes``; ``ValueError`` otherwise."""
        names = tuple(mechanism.workspace_axes)
        axes = tuple(mechanism.default_map_axes) if self.axes is None else self.axes
        bad = [a for a in axes if a not in names]
        if bad:
            raise InputError(f"unknown axis {bad[0]!r} for the {mechanism.name} mechanism; choose from {', '.join(names)}")
        ws = mechanism.default_workspace() if self.workspace is None else self.workspace
        if np.asarray(ws.lower).shape != (len(names),):
            raise InputError(f"the {mechanism.name} workspace has {len(names)} coordinates ({', '.join(names)}), "
                             f"got a box of {np.asarray(ws.lower).size}")
        if self.kind == "box":  # the ball's box is checked with its nominal (make_problem)
            mechanism.check_coordinate_box(np.asarray(ws.lower, np.float64), np.asarray(ws.upper, np.float64),
                                           "the map's workspace")
        tol = DEFAULT_TOL[self.dtype] if self.tol is None else self.tol
        other = DEFAULT_OTHER_POSE[self.dtype] if self.other_pose is None else self.other_pose
        return dataclasses.replace(self, workspace=ws, axes=axes, tol=tol, other_pose=other)

    @property
    def per_pose(self) -> int:
        """``k``, samples per pose."""
        return self.errors_per_pose + int(self.worst_direction)

    def grid_shape(self) -> tuple[int, ...]:
        """Grid points per workspace axis: ``round(poses^(1/m))`` on each of the ``m`` axes
        of non-zero width, 1 on the others."""
        if self.workspace is None:
            raise InputError("a grid needs a resolved workspace: use spec.for_mechanism(geometry)")
        widths = np.asarray(self.workspace.upper, np.float64) - np.asarray(self.workspace.lower, np.float64)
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
        d["workspace"] = None if self.workspace is None else dataclasses.asdict(self.workspace)
        d["axes"] = None if self.axes is None else list(self.axes)
        if self.table is None:
            del d["table"]  # keeps the fingerprints of maps without a table
        else:
            d["table"] = self.nominal_table().to_dict()
        return d

    def nominal_table(self):
        """The :class:`hapjax.NominalTable` of ``table`` (``None`` without one)."""
        if self.table is None:
            return None
        from ..design._table import NominalTable

        return NominalTable(*self.table)


def validate_nominals(geometry: Mechanism, nominals) -> np.ndarray:
    """``(M, n)`` float64 nominal poses, each checked like the mechanism's own nominal
    (for the stylus: finite, ``|p0 - q0| = L``, well-conditioned Jacobian), or ``ValueError``."""
    n = geometry.n
    try:
        arr = np.asarray(nominals, np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(f"nominal poses must be numbers, got {nominals!r}") from err
    if arr.ndim != 2 or arr.shape[1] != n or arr.shape[0] < 1:
        raise InputError(f"nominal poses must have shape (M, {n}) with M >= 1, got {arr.shape}")
    if arr.shape[0] > MAX_NOMINALS:
        raise InputError(f"at most {MAX_NOMINALS} nominal poses, got {arr.shape[0]}")
    for j, x0 in enumerate(arr):
        try:
            dataclasses.replace(geometry, nominal=jnp.asarray(x0)).validate()
        except ValueError as err:
            raise InputError(f"nominal pose {j}: {err}") from err
    return arr


def cell_edges(spec: MapSpec, geometry: Mechanism, nominals: np.ndarray) -> list[np.ndarray]:
    """``bins + 1`` edges per map axis (in ``workspace_units``), spanning the workspace; for
    the ball, a box of map coordinates holding it (``Mechanism.ball_coordinate_box``).
    Samples outside (only by round-off) fall in the edge cells."""
    if spec.kind == "box":
        lo, hi = np.asarray(spec.workspace.lower, np.float64), np.asarray(spec.workspace.upper, np.float64)
    else:
        lo, hi = geometry.ball_coordinate_box(nominals[0], spec.r)
    edges = []
    for a in spec.axes:
        i = geometry.workspace_axes.index(a)
        l, h = float(lo[i]), float(hi[i])
        if h <= l:
            h = l + 1.0  # a fixed coordinate: one unit-wide span
        edges.append(np.linspace(l, h, spec.bins + 1))
    return edges


# ------------------------------------------------------------------------ pose sampling


def _box_poses(spec: MapSpec, g: Mechanism, key_data, pose, dtype) -> jax.Array:
    """Poses ``(n, b)`` uniform (or on the cell-centred grid) in the box of map coordinates."""
    lo, hi = (jnp.asarray(np.asarray(a, np.float64), dtype) for a in (spec.workspace.lower, spec.workspace.upper))
    k = lo.shape[0]
    if spec.poses == "grid":
        shape = spec.grid_shape()
        rest, coords = pose, [None] * k
        for i in reversed(range(k)):  # last axis fastest, as in grid_workspace
            j = (rest % np.uint32(shape[i])).astype(dtype)
            rest = rest // np.uint32(shape[i])
            coords[i] = lo[i] + (j + 0.5) / shape[i] * (hi[i] - lo[i])
    else:
        u = _soa.words(key_data, pose, _STREAM_POSE, k)
        coords = [lo[i] + _soa.uniform(u[i], dtype) * (hi[i] - lo[i]) for i in range(k)]
    return g.poses_soa(coords)


# ---------------------------------------------------------------------- per-sample block


@dataclasses.dataclass(frozen=True)
class _Problem:
    """Host-side constants of a map, closed over by the jitted chunk (not traced)."""

    spec: MapSpec  # with its workspace resolved
    geometry: Mechanism  # cast to the map's dtype
    geometry64: Mechanism  # float64, for the bounds
    nominals: np.ndarray  # (M, n) float64
    jinv: np.ndarray  # (M, n, n) float64
    lmin: np.ndarray  # (M,) min nominal rod length per nominal, mm (Lemma mechanisms), else inf
    edges: tuple  # per map axis, (bins + 1,) float64
    native: str | None = None  # the native contraction loop's target, or None for the JAX loop

    @property
    def cells(self) -> int:
        return self.spec.bins ** len(self.spec.axes)


def contraction_loop(geometry: Mechanism, dtype) -> str | None:
    """The native contraction loop's target that a map of ``geometry`` in ``dtype`` runs
    (:func:`hapjax.estimator._native.contract_target`: wherever the native estimator runs,
    unless ``HAPJAX_KERNEL=jax``), or ``None`` for the JAX loop. The two round differently
    in the last bits, so a map's fingerprint names the native one."""
    return _native.contract_target(geometry, jnp.dtype(dtype))


def _check_devices(devices) -> list:
    """``devices`` (default ``jax.devices()``) as a non-empty list of JAX devices, or ``ValueError``."""
    if devices is None:
        return list(jax.devices())
    if isinstance(devices, (str, bytes)):
        raise InputError(f"devices must be a list of JAX devices (jax.devices()), got {devices!r}")
    try:
        devs = list(devices)
    except TypeError:
        raise InputError(f"devices must be a list of JAX devices (jax.devices()), got {devices!r}") from None
    if not devs or not all(isinstance(d, jax.Device) for d in devs):
        raise InputError(f"devices must be a non-empty list of JAX devices (jax.devices()), got {devices!r}")
    return devs


def make_problem(spec: MapSpec, geometry: Mechanism, nominals=None) -> _Problem:
    """Validate the inputs (``ValueError`` before any tracing) and precompute constants."""
    if not jax.config.jax_enable_x64:
        raise InputError("maps need 64-bit integers for exact aggregates: enable jax_enable_x64")
    if not isinstance(spec, MapSpec):
        raise InputError(f"spec must be a hapjax MapSpec, got {type(spec).__name__}")
    geometry = check_mechanism(geometry)
    spec = spec.for_mechanism(geometry)
    nominals = validate_nominals(geometry, np.asarray(geometry.nominal)[None] if nominals is None else nominals)
    if getattr(geometry, "has_lemma_constants", False):
        lmin = np.array([float(np.min(np.asarray(_bounds.nominal_rod_lengths(geometry, x0)))) for x0 in nominals])
        if spec.kind == "ball" and spec.r >= lmin[0]:
            raise InputError(f"ball radius r = {spec.r} mm must be below the shortest nominal rod, {lmin[0]:.6g} mm")
    else:
        lmin = np.full(nominals.shape[0], np.inf)
    floor = _roundoff_floor(spec, geometry, nominals)
    if spec.d <= floor:
        raise InputError(f"d = {spec.d:g} mm is at or below the {spec.dtype} round-off floor of this workspace, "
                         f"{floor:.3g} mm (1e3 eps max|x|), below which no step is counted: its samples would read "
                         f"rho_hat = 0, as if perfectly contracting. Use a larger d{' or float64' if spec.dtype == 'float32' else ''}")
    k = spec.per_pose
    if (spec.n_poses + 64 * BLOCK_SAMPLES) * k >= 2**32:
        raise InputError(f"at most about 4e9 samples per map, got {spec.n_samples}")
    cells = spec.bins ** len(spec.axes)
    width = agg_.HIST_BINS + 2 + len(agg_.ISUM_COLUMNS) + nominals.shape[0] + len(agg_.FMAX_COLUMNS)
    if cells * width * 8 > MAX_AGGREGATE_BYTES:
        raise InputError(f"{cells} cells need {cells * width * 8 / 2**20:.0f} MiB of aggregates; use fewer bins or axes")
    table = spec.nominal_table()
    if table is not None:
        if spec.kind != "box":
            raise InputError("a nominal table selects by cell of the workspace box: it needs a box map, not the ball")
        if table.axes != tuple(geometry.workspace_axes):
            raise InputError(f"the table's axes {list(table.axes)} are not the {geometry.name} map coordinates "
                             f"{list(geometry.workspace_axes)}")
        if table.assignment.min() < 0 or table.assignment.max() >= nominals.shape[0]:
            raise InputError(f"the table assigns nominal indices up to {table.assignment.max()}, but there are "
                             f"{nominals.shape[0]} nominals")
        table.check_covers(spec.workspace, "the map's workspace")
    if spec.kind == "ball":
        geometry.check_coordinate_box(*geometry.ball_coordinate_box(nominals[0], spec.r), f"the ball of r = {spec.r:g} mm")
    jinv = np.linalg.inv(np.asarray(geometry.astype(jnp.float64).jacobian(jnp.asarray(nominals))))
    edges = tuple(cell_edges(spec, geometry, nominals))
    native = contraction_loop(geometry, spec.dtype)
    return _Problem(spec, geometry.astype(spec.dtype), geometry.astype(jnp.float64), nominals, jinv, lmin, edges,
                    native)


def _roundoff_floor(spec: MapSpec, g: Mechanism, nominals: np.ndarray) -> float:
    """The largest round-off floor (:func:`hapjax.estimator._contraction.roundoff_floor`) of
    the map's poses: at the poses of the box's corners, or the ball's ``max|x0| + r``."""
    if spec.kind == "ball":
        biggest = float(np.max(np.abs(nominals[0]))) + spec.r
    else:
        lo, hi = (np.asarray(a, np.float64) for a in (spec.workspace.lower, spec.workspace.upper))
        corners = np.array(list(itertools.product(*zip(lo, hi))))
        biggest = float(np.max(np.abs(np.asarray(g.astype(jnp.float64).poses_from_coordinates(jnp.asarray(corners))))))
    return _contraction.FLOOR_FACTOR * float(np.finfo(spec.dtype).eps) * biggest


def _analytic_rate(prob: _Problem, r, nearest) -> jax.Array:
    """The Theorem's guaranteed rate ``ρ(α)`` from the Lemma constants at distance ``r``
    from the chosen nominal (:func:`hapjax.bounds.rho`), ``inf`` where ``r >= min rod
    length`` (no formula) and for mechanisms without Lemma constants."""
    r = r.astype(jnp.float64)  # the bound in float64 whatever the map's dtype
    out = jnp.full(r.shape, jnp.inf, jnp.float64)
    if not getattr(prob.geometry, "has_lemma_constants", False):
        return out
    for j, x0 in enumerate(prob.nominals):
        ok = (nearest == j) & (r < prob.lmin[j])
        r_safe = jnp.where(ok, r, 0.0)  # keeps 2 l_i0 - r away from 0 on unused lanes
        rate = _bounds.rho(prob.geometry64, r_safe, prob.spec.d, prob.spec.alpha, nominal=jnp.asarray(x0, jnp.float64))
        out = jnp.where(ok, rate, out)
    return out


def block_samples(prob: _Problem, key_data, pose) -> dict[str, jax.Array]:
    """Per-sample metrics of the poses ``pose`` (uint32 global indices, ``(b,)``).

    Returns ``(b·k,)`` arrays, sample ``j`` of pose ``i`` at ``i·k + j``: ``x_true`` and
    ``e0`` ``(n, b·k)``, ``coords`` ``(len(workspace_axes), b·k)``, ``rho_max``, ``rho_geo``,
    ``e_final``, ``iters_to_tol``, ``status`` (:class:`Status`), ``nominal`` (index), ``r``
    (mm, the Theorem's distance to it), ``rho_analytic``, ``valid`` (pose index below the
    map's).
    """
    spec, g = prob.spec, prob.geometry
    dtype = jnp.dtype(spec.dtype)
    k = spec.per_pose
    n = g.n
    if spec.kind == "box":
        xt = _box_poses(spec, g, key_data, pose, dtype)
    else:
        w = _soa.words(key_data, pose, _STREAM_POSE, g.ball_words)
        xt = g.ball_soa(w, jnp.asarray(prob.nominals[0], dtype), spec.r, dtype)
    # Materialise the poses: XLA would otherwise fuse their sampling into each of the k
    # samples that repeat them, computing it k times.
    xt = jax.lax.optimization_barrier(xt)
    # Nearest nominal in the Theorem's metric, ties to the lowest index.
    noms = jnp.asarray(prob.nominals, dtype)
    dist = [g.distance_soa(xt, noms[j]) for j in range(noms.shape[0])]
    nearest, r = jnp.zeros(pose.shape, jnp.int32), dist[0]
    if spec.table is None:
        for j in range(1, len(dist)):
            closer = dist[j] < r
            nearest, r = jnp.where(closer, j, nearest), jnp.where(closer, dist[j], r)
    else:  # the nominal of the pose's table cell (box poses lie in the table's box: clamped edges only)
        nearest = spec.nominal_table().nominal_of(jnp.stack(g.coords_soa(xt), axis=-1), clamp=True).astype(jnp.int32)
        for j in range(1, len(dist)):
            r = jnp.where(nearest == j, dist[j], r)
    jtab = jnp.asarray(prob.jinv, dtype)
    jinv_pose = jtab[0] if len(dist) == 1 else jnp.moveaxis(jtab[nearest], 0, -1)  # (n,n) or (n,n,b)
    rate = _analytic_rate(prob, r, nearest)
    coords = jnp.stack(g.coords_soa(xt))
    nearest, r, rate, coords = jax.lax.optimization_barrier((nearest, r, rate, coords))  # per pose, as xt

    # Initial errors: E random directions of size d (in the error norm), then the worst
    # linear direction.
    weights = g.error_weights
    sample = (pose[:, None] * np.uint32(k) + jnp.arange(k, dtype=jnp.uint32)).reshape(-1)
    xs = jnp.repeat(xt, k, axis=1)
    e0 = jnp.zeros_like(xs)
    if spec.errors_per_pose:
        if n == 6:
            z = jnp.stack(_soa.normals6(_soa.words(key_data, sample, _STREAM_ERROR, 4), dtype))
        else:
            z = jnp.stack(_soa.normals(_soa.words(key_data, sample, _STREAM_ERROR, 2 * ((n + 1) // 2)), dtype)[:n])
        e0 = jnp.asarray(spec.d, dtype) * z / _soa.norm(z)
        if weights is not None:
            w = jnp.asarray(weights, dtype)
            e0 = jnp.stack([e0[i] / w[i] for i in range(n)])
    if spec.worst_direction:
        wd = worst_direction(g, jinv_pose, xt, jnp.asarray(spec.d, dtype))
        wd = jax.lax.optimization_barrier(wd)
        last = (jnp.arange(k) == k - 1)[None, None, :]
        e0 = jnp.where(last, wd[:, :, None], e0.reshape(n, -1, k)).reshape(n, -1)
    xi = xs + e0
    if prob.native is None:
        jinv = jinv_pose if jinv_pose.ndim == 2 else jnp.repeat(jinv_pose, k, axis=2)
        c, residual = _contraction.contract(g.lengths_soa, xs, xi, jinv, jnp.asarray(spec.alpha, dtype), spec.iters,
                                            jnp.asarray(spec.tol, dtype), weights)
    else:  # the table of inverse Jacobians and each sample's row (one call per device: no threads)
        c, residual = _contraction.contract_native(prob.native, g, xs, xi, jtab, jnp.repeat(nearest, k),
                                                   jnp.asarray(spec.alpha, dtype), spec.iters,
                                                   jnp.asarray(spec.tol, dtype), weights, parallel=False)
    finite_in = jnp.all(jnp.isfinite(xs), axis=0) & jnp.all(jnp.isfinite(xi), axis=0)
    # Settled (final actuator residual within tol) far from the true pose: another assembly mode.
    other = (residual <= jnp.asarray(spec.tol, dtype)) & (c.e_final > jnp.asarray(spec.other_pose, dtype))
    status = jnp.where(
        ~finite_in,
        Status.NONFINITE_INPUT,
        jnp.where(other, Status.OTHER_POSE, jnp.where(
            c.diverged, Status.DIVERGED, jnp.where(c.iters_to_tol <= spec.iters, Status.OK, Status.NOT_CONVERGED))),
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


def worst_direction(g: Mechanism, jinv, x, d) -> jax.Array:
    """The worst linear initial error of size ``d`` at SoA poses ``x`` ``(n, b)``: the top
    right singular vector of ``E(x)`` in the mechanism's error norm (:func:`hapjax._soa.worst_direction_soa`)."""
    return _soa.worst_direction_soa(g.jacobian_soa(x), jinv, x, d, g.error_weights)


def _clean(v) -> jax.Array:
    """float64, NaN -> inf and -0.0 -> +0.0, so that maxima are order independent."""
    v = v.astype(jnp.float64)
    return jnp.where(jnp.isnan(v), jnp.inf, jnp.where(v == 0, 0.0, v))


def cell_index(prob: _Problem, coords) -> jax.Array:
    """Flattened cell of each sample from its map coordinates: comparison with the
    edges (exact, reproducible by NumPy), clipped into the grid, last map axis fastest."""
    cell = jnp.zeros(coords.shape[1], jnp.int32)
    for a, e in zip(prob.spec.axes, prob.edges):
        c = coords[prob.geometry.workspace_axes.index(a)]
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


def map_sample_metrics(spec: MapSpec, geometry: Mechanism, nominals=None, *, start: int = 0, n_poses: int = 1000) -> dict:
    """Per-sample metrics (NumPy) of poses ``start .. start + n_poses - 1``, as the map
    computes them (see :func:`block_samples`), with their ``cell`` and histogram ``bin``."""
    from .._checks import count
    from ..mechanisms._workspace import _check_start

    n_poses = count("n_poses", n_poses)
    _check_start(start, n_poses)  # pose indices are uint32: beyond 2^32 they would wrap onto others
    prob = make_problem(spec, geometry, nominals)

    @jax.jit
    def f(pose):
        s = block_samples(prob, _key_data(prob.spec.seed), pose)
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


def check_sizes(chunk_size, block_samples_) -> None:
    """``ValueError`` unless the chunk and block sizes are positive integers."""
    for name, v in (("chunk size", chunk_size), ("block size", block_samples_)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be a positive integer, got {v!r}")


def prepare(
    spec: MapSpec,
    geometry: Mechanism,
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
    check_sizes(chunk_size, block_samples_)
    prob = make_problem(spec, geometry, nominals)
    spec = prob.spec
    k = spec.per_pose
    devs = _check_devices(devices)
    mesh = Mesh(np.array(devs), ("d",))
    nd = len(devs)
    bp = max(1, block_samples_ // k)
    blocks = max(1, -(-chunk_size // (k * bp * nd)))
    blocks = min(blocks, max(1, -(-spec.n_poses // (bp * nd))))  # no chunk beyond the map
    ident = agg_.empty(prob.cells, prob.nominals.shape[0])
    if initial is not None:
        for n in ident:
            if np.shape(initial[n]) != ident[n].shape:
                raise InputError(f"checkpoint aggregate {n!r} has shape {np.shape(initial[n])}, expected {ident[n].shape}")
    local = [(d, i) for i, d in enumerate(devs) if d.process_index == jax.process_index()]
    step = _block_step(prob, bp)
    aggs = {d: jax.device_put(initial if (initial is not None and i == 0) else ident, d) for d, i in local}

    def compile_for(dev):
        return step.lower(aggs[dev], jax.device_put(np.uint32(0), dev), jax.device_put(np.int32(1), dev)).compile()

    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(len(local)) as pool:
        steps = dict(zip([d for d, _ in local], pool.map(compile_for, [d for d, _ in local])))
    return MapRun(prob, mesh, bp, blocks, local, steps, aggs, time.perf_counter() - t0)


def run_map(spec: MapSpec, geometry: Mechanism, nominals=None, *, chunk_size: int = 2**20, block_samples_: int = BLOCK_SAMPLES,
            devices=None) -> dict[str, np.ndarray]:
    """Compute a whole map in memory and return its per-cell statistics
    (:func:`hapjax.maps._aggregate.statistics`) with ``edges`` (a list per map axis).
    A later call with the same settings and block size reuses the compiled programs."""
    from ._run import _plan, _prepare  # _run builds on this module

    prob, noms, fp, _ = _plan(spec, geometry, nominals)  # every check, nothing compiled
    run = _prepare(prob.spec, geometry, noms, fp, chunk_size, block_samples_, devices, None)
    for first in range(0, run.prob.spec.n_poses, run.chunk_poses):
        run.run_chunk(first)
    stats = agg_.statistics(run.merged(), run.prob.nominals.shape[0])
    stats["edges"] = list(run.prob.edges)
    return stats
