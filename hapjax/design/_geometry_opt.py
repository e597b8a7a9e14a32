"""Optimisation of the actuator geometry (base points, optionally the nominal pose) under
the mechanism's real constraints.

Parametrisation (constraints that hold by construction), base point ``i`` of rods 2..6:

- ``"plane"``: ``c_i = R σ(s_i) (cos a_i, sin a_i, 0)`` about the ring centre, ``R`` the
  largest allowed radius (``σ`` the logistic function): in ``z = 0`` and within ``R``;
- ``"ring"``: as ``"plane"`` with one common radius ``R σ(s)``: the points stay on a ring;
- ``"free"``: ``"plane"`` in ``x, y`` and ``z = z_lo + (z_hi - z_lo) σ(t_i)``.

With ``optimize_nominal`` the nominal pose is ``tanh``-mapped into the workspace box
(centre, azimuth, elevation), so ``|p0 - q0| = L`` and it stays inside the workspace. The
stylus length never changes.

The other constraints — base points at least ``min_separation`` apart, every rod length over
the workspace within ``rod_range`` (less a margin), ``σ_min(J(x)) >= min_sigma_j`` over the
workspace (no singularity) — enter the objective as quadratic hinge penalties and are
enforced exactly by a feasibility-preserving step: each step tries the Adam update scaled by
1, 1/2, ..., 1/32 and takes the largest that is feasible on the check set (else stays). The
result is finally checked on a dense set (grid plus random poses); should it fail there, it
is moved back along the segment towards the (feasible) start until it passes.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..design import _objectives as obj
from ..mechanisms._stylus import Geometry, validate_geometry
from ..design._placement import nominals_from_params, params_from_nominals
from ..mechanisms._workspace import Workspace, poses_from_coordinates, sample_workspace

MODES = ("plane", "ring", "free")
OBJECTIVES = ("sigma", "rho", "rstar", "conditioning")
_SCALES = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)


@dataclasses.dataclass(frozen=True)
class GeometryConstraints:
    """The design constraints (mm unless stated).

    Attributes:
        mode: ``"plane"``, ``"ring"`` or ``"free"`` (see the module doc).
        radius_max: base points within this distance of the ring centre (in x, y).
        ring_centre: ``(x, y)`` of the ring centre.
        z_range: ``(lo, hi)`` base-point heights in ``"free"`` mode.
        min_separation: smallest distance between two base points.
        rod_range: ``(lo, hi)`` allowed rod lengths (rods 2..6) over the workspace.
        margin: kept inside ``rod_range`` while optimising; the dense final check demands half.
        min_sigma_j: least smallest singular value of ``J`` over the workspace (no singularity;
            ``cond J <= σ_max / min_sigma_j`` with ``σ_max <= sqrt(7)``, rows being unit vectors).
        optimize_nominal: optimise the nominal pose too.
    """

    mode: str = "plane"
    radius_max: float = 450.0
    ring_centre: tuple = (0.0, 0.0)
    z_range: tuple = (-100.0, 100.0)
    min_separation: float = 100.0
    rod_range: tuple = (350.0, 750.0)
    margin: float = 4.0
    min_sigma_j: float = 0.05
    optimize_nominal: bool = False

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        lo, hi = self.rod_range
        if not (0 <= lo < hi) or self.margin < 0 or 2 * self.margin >= hi - lo:
            raise ValueError(f"rod_range must be 0 <= lo < hi with room for the margin, got {self.rod_range}, {self.margin}")
        if not self.radius_max > 0 or self.min_separation < 0 or self.min_sigma_j < 0:
            raise ValueError("radius_max must be positive, min_separation and min_sigma_j non-negative")
        if not self.z_range[0] < self.z_range[1]:
            raise ValueError(f"z_range must be (lo, hi) with lo < hi, got {self.z_range}")
        object.__setattr__(self, "ring_centre", tuple(float(v) for v in self.ring_centre))
        object.__setattr__(self, "z_range", tuple(float(v) for v in self.z_range))
        object.__setattr__(self, "rod_range", tuple(float(v) for v in self.rod_range))


def _logit(p):
    p = np.clip(p, 1e-9, 1 - 1e-9)
    return np.log(p / (1 - p))


def params_from_geometry(geometry: Geometry, c: GeometryConstraints, workspace: Workspace) -> dict:
    """Parameters that reproduce ``geometry`` (in ``"ring"`` mode: the mean radius; in
    ``"plane"`` mode: ``z`` set to 0). ``ValueError`` if a base point lies outside the allowed
    radius or height range, where no parameter reaches it."""
    base = np.asarray(geometry.base_points, np.float64)
    xy = base[:, :2] - np.asarray(c.ring_centre)
    rad = np.linalg.norm(xy, axis=-1)
    if np.any(rad >= c.radius_max):
        raise ValueError(f"start base points reach {rad.max():.6g} mm from the ring centre, beyond radius_max {c.radius_max}")
    p = {"angle": jnp.asarray(np.arctan2(xy[:, 1], xy[:, 0]))}
    p["s"] = jnp.asarray(_logit(rad / c.radius_max) if c.mode != "ring" else _logit(np.array([rad.mean() / c.radius_max])))
    if c.mode == "free":
        lo, hi = c.z_range
        if np.any(base[:, 2] <= lo) or np.any(base[:, 2] >= hi):
            raise ValueError(f"start base-point heights {base[:, 2].tolist()} lie outside z_range {c.z_range}")
        p["t"] = jnp.asarray(_logit((base[:, 2] - lo) / (hi - lo)))
    if c.optimize_nominal:
        u = np.asarray(params_from_nominals(geometry.nominal[None], workspace))[0]
        if np.any(np.abs(u) >= 1):
            raise ValueError("the start nominal pose lies outside the workspace; it cannot be optimised within it")
        p["nominal"] = jnp.asarray(np.arctanh(u))
    return p


def geometry_from_params(params: dict, c: GeometryConstraints, start: Geometry, workspace: Workspace) -> Geometry:
    """The geometry of ``params`` (differentiable); stylus length and, unless optimised, the
    nominal pose come from ``start``."""
    rad = c.radius_max * jax.nn.sigmoid(params["s"])
    rad = jnp.broadcast_to(rad, (5,))
    a = params["angle"]
    x = c.ring_centre[0] + rad * jnp.cos(a)
    y = c.ring_centre[1] + rad * jnp.sin(a)
    if c.mode == "free":
        lo, hi = c.z_range
        z = lo + (hi - lo) * jax.nn.sigmoid(params["t"])
    else:
        z = jnp.zeros_like(x)
    nominal = start.nominal
    if c.optimize_nominal:
        nominal = nominals_from_params(jnp.tanh(params["nominal"])[None], workspace, start.stylus_length)[0]
    return Geometry(jnp.stack([x, y, z], axis=-1), start.stylus_length, nominal)


def constraint_slacks(geometry: Geometry, c: GeometryConstraints, x: jax.Array, margin) -> dict:
    """Slack of every non-parametrised constraint on poses ``x (n, 6)`` (>= 0 where met):
    ``separation`` (mm), ``rod_min`` / ``rod_max`` (mm, against ``rod_range`` less ``margin``),
    ``sigma_min_j`` (dimensionless)."""
    b = geometry.base_points
    diff = b[:, None, :] - b[None, :, :]
    iu = np.triu_indices(5, 1)
    sep = jnp.sqrt(jnp.sum(diff[iu] ** 2, axis=-1))  # pairs only: never the zero diagonal
    rods = geometry.lengths(x)[:, 1:]
    lo, hi = c.rod_range
    return {
        "separation": jnp.min(sep) - c.min_separation,
        "rod_min": jnp.min(rods) - (lo + margin),
        "rod_max": (hi - margin) - jnp.max(rods),
        "sigma_min_j": jnp.min(obj.sigma_min_jacobian(geometry, x)) - c.min_sigma_j,
    }


#: Per constraint: (band, scale). The penalty ``((band - slack) / scale)_+^2`` starts inside
#: the feasible set, so an optimiser pressing on a constraint feels it and slides along it
#: instead of stalling at the feasibility-preserving step.
_PENALTY = {"separation": (2.0, 10.0), "rod_min": (2.0, 10.0), "rod_max": (2.0, 10.0), "sigma_min_j": (0.002, 0.01)}


def _penalty(slacks: dict) -> jax.Array:
    return sum(jnp.maximum((band - slacks[k]) / s, 0.0) ** 2 for k, (band, s) in _PENALTY.items())


def _feasible(slacks: dict) -> jax.Array:
    return jnp.all(jnp.stack([v >= 0 for v in slacks.values()]))


def check_set(workspace: Workspace, stylus_length, grid: int = 3) -> jax.Array:
    """Poses on a ``grid^5`` cell-corner lattice including the box corners (rod lengths and
    conditioning are extreme at the boundary): ``(grid^5, 6)``."""
    axes = [np.linspace(lo, hi, grid) for lo, hi in zip(workspace.lower, workspace.upper)]
    coords = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 5)
    return poses_from_coordinates(jnp.asarray(coords), stylus_length)


@dataclasses.dataclass(frozen=True)
class GeometrySettings:
    """Settings of :func:`optimize_geometry`.

    Attributes:
        objective: ``"sigma"`` (smooth worst σ(E), default), ``"rho"`` (unrolled ρ̂ at ``d``),
            ``"rstar"`` (``-r*(ρ*, d)`` at the nominal), ``"conditioning"`` (``-min σ_min(J)``).
        smooth: smooth worst case over the samples.
        steps, learning_rate: Adam (radians for angles, logits otherwise).
        n_train: uniform training poses; n_dense: random poses of the final dense check (plus
            a ``dense_grid^5`` lattice).
        penalty_weight: weight of the hinge penalties.
        rho_target, d: for ``"rstar"`` and ``"rho"``.
    """

    objective: str = "sigma"
    smooth: obj.Smooth = obj.Smooth("lse", 0.005)
    steps: int = 300
    learning_rate: float = 0.03
    n_train: int = 4096
    n_dense: int = 65536
    dense_grid: int = 7
    penalty_weight: float = 1.0
    rho_target: float = 0.5
    d: float = 1.0

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.steps < 0 or self.n_train < 1 or self.n_dense < 1 or self.dense_grid < 2:
            raise ValueError("steps >= 0, n_train >= 1, n_dense >= 1 and dense_grid >= 2 are required")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")


def objective_value(settings: GeometrySettings, geometry: Geometry, x: jax.Array, e0: jax.Array) -> jax.Array:
    """The geometry objective on poses ``x`` (lower is better), the nominal the geometry's."""
    noms = geometry.nominal[None]
    if settings.objective == "sigma":
        return obj.sigma_objective(geometry, noms, x, settings.smooth)
    if settings.objective == "rho":
        return obj.rho_objective(geometry, noms, x, e0, settings.smooth)
    if settings.objective == "rstar":
        return obj.rstar_objective(geometry, noms, settings.rho_target, settings.d)
    return obj.conditioning_objective(geometry, noms, x)


@dataclasses.dataclass
class GeometryResult:
    """``geometry``: the optimised, feasible geometry; ``slacks``: its constraint slacks on the
    dense set (exact limits less half the margin); ``active``: constraints at their limit;
    ``history``: per-step objective, penalty, accepted step scale; ``backtracked``: the
    fraction of the segment start -> optimum kept after the dense check (1 = none needed)."""

    geometry: Geometry
    start: Geometry
    slacks: dict
    start_slacks: dict
    active: list
    history: dict
    backtracked: float
    trace_count: int


def make_geometry_step(settings, c, start, workspace, optimizer):
    """The jitted step ``(params, opt_state, x, x_check, e0) -> (params, opt_state, objective,
    penalty, scale)``; ``.trace_count()`` counts its traces."""
    traces = [0]

    def loss(params, x, x_check, e0):
        g = geometry_from_params(params, c, start, workspace)
        f = objective_value(settings, g, x, e0)
        pen = _penalty(constraint_slacks(g, c, x_check, c.margin))
        return f + settings.penalty_weight * pen, (f, pen)

    @jax.jit
    def step(params, opt_state, x, x_check, e0):
        traces[0] += 1  # Python side effect: only while tracing
        (_, (f, pen)), grad = jax.value_and_grad(loss, has_aux=True)(params, x, x_check, e0)
        # optax's Adam raises a float to its int32 step count: allow that promotion here.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimizer.update(grad, opt_state, params)
        ok = []
        for s in _SCALES:
            cand = optax.apply_updates(params, jax.tree_util.tree_map(lambda u: s * u, updates))
            ok.append(_feasible(constraint_slacks(geometry_from_params(cand, c, start, workspace), c, x_check, c.margin)))
        ok = jnp.stack(ok)
        scale = jnp.where(jnp.any(ok), jnp.asarray(_SCALES, f.dtype)[jnp.argmax(ok)], 0.0)
        new = optax.apply_updates(params, jax.tree_util.tree_map(lambda u: scale * u, updates))
        return new, opt_state, f, pen, scale

    step.trace_count = lambda: traces[0]
    return step


def optimize_geometry(
    key, start: Geometry, workspace: Workspace, constraints: GeometryConstraints = GeometryConstraints(),
    settings: GeometrySettings = GeometrySettings(), *, progress=None,
) -> GeometryResult:
    """Optimise the base points (and optionally the nominal) of ``start``; see the module doc.

    Training poses are ``sample_workspace(key, ..., n_train)`` (indices ``[0, n_train)``) plus
    the ``3^5`` lattice of the box; the dense check uses indices ``[n_train, n_train + n_dense)``
    and a ``dense_grid^5`` lattice, so a held-out set from index ``n_train + n_dense`` onwards
    meets neither. ``ValueError`` before any tracing if ``start`` is invalid or infeasible.
    """
    validate_geometry(start)
    L = start.stylus_length
    params = params_from_geometry(start, constraints, workspace)
    start_g = geometry_from_params(params, constraints, start, workspace)
    x_train = sample_workspace(key, workspace, settings.n_train, L)
    x_check = jnp.concatenate([check_set(workspace, L, 3), x_train[: min(1024, settings.n_train)]])
    x_dense = jnp.concatenate(
        [check_set(workspace, L, settings.dense_grid), sample_workspace(key, workspace, settings.n_dense, L, start=settings.n_train)]
    )
    dense = jax.jit(lambda g: constraint_slacks(g, constraints, x_dense, 0.5 * constraints.margin))
    start_slacks = {k: float(v) for k, v in dense(start_g).items()}
    bad = [k for k, v in start_slacks.items() if v < 0]
    if bad:
        raise ValueError(f"the start geometry violates {', '.join(bad)} (slacks {start_slacks}); start from a feasible one")
    z = jax.random.normal(jax.random.fold_in(key, 1 << 20), x_train.shape, x_train.dtype)
    e0 = (settings.d * z / jnp.linalg.norm(z, axis=-1, keepdims=True))[:, None]
    optimizer = optax.adam(settings.learning_rate)
    step = make_geometry_step(settings, constraints, start, workspace, optimizer)
    opt_state = optimizer.init(params)
    hist = {"loss": [], "penalty": [], "scale": []}
    best_p, best_f = params, math.inf
    for _ in range(settings.steps):
        p_in = params
        params, opt_state, f, pen, scale = step(params, opt_state, x_train, x_check, e0)
        # ``f`` belongs to the incoming (feasible) parameters.
        if float(f) < best_f:
            best_f, best_p = float(f), p_in
        hist["loss"].append(float(f))
        hist["penalty"].append(float(pen))
        hist["scale"].append(float(scale))
        if progress is not None:
            progress.set_postfix(objective=f"{float(f):.4f}", step_scale=f"{float(scale):.3g}")
            progress.update(1)
    final = float(objective_value(settings, geometry_from_params(params, constraints, start, workspace), x_train, e0))
    if final < best_f:
        best_p = params
    # Exact feasibility on the dense set: back off towards the start if needed.
    p0 = params_from_geometry(start, constraints, workspace)

    def seg(t):
        return jax.tree_util.tree_map(lambda a, b: a + t * (b - a), p0, best_p)

    t = 1.0
    if not all(float(v) >= 0 for v in dense(geometry_from_params(seg(1.0), constraints, start, workspace)).values()):
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            ok = all(float(v) >= 0 for v in dense(geometry_from_params(seg(mid), constraints, start, workspace)).values())
            lo, hi = (mid, hi) if ok else (lo, mid)
        t = lo
    out = geometry_from_params(seg(t), constraints, start, workspace)
    validate_geometry(out)
    slacks = {k: float(v) for k, v in dense(out).items()}
    active = _active(out, slacks, constraints)
    return GeometryResult(out, start_g, slacks, start_slacks, active, hist, t, step.trace_count())


def _active(g: Geometry, slacks: dict, c: GeometryConstraints) -> list:
    """Names of the constraints at (within a small tolerance of) their limit."""
    out = [k for k, v in slacks.items() if v <= 2 * _PENALTY[k][0]]
    rad = np.linalg.norm(np.asarray(g.base_points)[:, :2] - np.asarray(c.ring_centre), axis=-1)
    if np.any(rad >= c.radius_max - 1.0):
        out.append("radius_max")
    if c.mode == "free":
        z = np.asarray(g.base_points)[:, 2]
        if np.any(z <= c.z_range[0] + 1.0) or np.any(z >= c.z_range[1] - 1.0):
            out.append("z_range")
    return out
