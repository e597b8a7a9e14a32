"""Optimisation of a mechanism's actuator geometry under its constraints (docs/design.md#geometry).

The fields that move are those the mechanism names in ``Mechanism.design_parameters`` (the
stylus's base points, a Gough–Stewart platform's base and platform joints, a delta's four
lengths); everything else the caller gave (the nominal pose unless ``optimize_nominal``, the
stylus length, the workspace) is kept. Every step is feasibility-preserving: it tries the
Adam update scaled by 1, 1/2, ..., 1/32 and takes the largest that is feasible on a check set
(a ``3^k`` lattice of the workspace box plus training poses), else stays. The result is finally
checked on a dense set (a finer lattice plus random poses) and by ``Mechanism.validate()``;
should it fail there, it is moved back along the segment towards the (feasible) start, by
bisection, until it passes. The before/after figures (:attr:`GeometryResult.figures`) are
those of the geometry the caller gave and of the result, never of a moved start.

**The stylus** (:class:`GeometryConstraints`, its default). Parametrisation (constraints that
hold by construction), base point ``i`` of rods 2..6:

- ``"plane"``: ``c_i = R σ(s_i) (cos a_i, sin a_i, 0)`` about the ring centre, ``R`` the
  largest allowed radius (``σ`` the logistic function): in ``z = 0`` and within ``R``;
- ``"ring"``: as ``"plane"`` with one common radius ``R σ(s)``: the points stay on a ring;
- ``"free"``: ``"plane"`` in ``x, y`` and ``z = z_lo + (z_hi - z_lo) σ(t_i)``.

A start the mode cannot represent is refused unless ``project_start``. With
``optimize_nominal`` the nominal pose is ``tanh``-mapped into the workspace box (centre,
azimuth, elevation), so ``|p0 - q0| = L`` and it stays inside the workspace. The stylus length
never changes. The other constraints — base points at least ``min_separation`` apart, every
rod length over the workspace within ``rod_range`` (less a margin), ``σ_min(J(x)) >=
min_sigma_j`` over the workspace (no singularity) — enter the objective as quadratic hinge
penalties and are enforced exactly by the feasibility-preserving step.

**Any mechanism** (:class:`DesignConstraints`, the default of every other mechanism). Each
entry ``v`` of a moving field is ``lo + (hi - lo) σ(s)`` with ``[lo, hi]`` the start's value
``± relative_range`` times the field's scale (its largest point norm, or for a scalar its
magnitude) or the ``bounds`` given: inside the box by construction, so a delta's lengths stay
positive (``relative_range < 1``). The enforced constraints, normalised so that one margin
serves them all:

- ``condition``: ``log(max_condition) - log max_x cond J(x) >= 0`` over the workspace, which
  keeps the design well conditioned and every workspace pose reachable (a non-finite Jacobian
  fails it: a delta pose out of reach, an arm straightened); ``max_condition`` defaults to
  ``CONDITION_FACTOR`` times the start's worst ``cond J`` on the dense set;
- ``reachable``: every Jacobian on the set finite;
- ``<field>_separation`` (point-set fields, ``(k, 3)``): the smallest distance between two
  points of the field at least ``min_separation`` (default ``SEPARATION_FRACTION`` of the
  start's), as ``d_min / min_separation - 1 >= 0``;
- ``actuator_min`` / ``actuator_max`` (with ``actuator_range``): every actuator coordinate
  over the workspace within the range, as fractions of its span.

While optimising each is kept ``margin`` inside its limit, at the dense check half that.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._checks import condition_limit, non_negative, positive
from .._errors import InputError
from ..design import _objectives as obj
from ..design import _placement as pl
from ..mechanisms._stylus import Geometry, validate_geometry
from ..design._placement import nominals_from_params, params_from_nominals
from ..mechanisms._workspace import Workspace, sample_workspace
from ..theory import _bounds

MODES = ("plane", "ring", "free")
OBJECTIVES = ("sigma", "rho", "rstar", "conditioning", "k-workspace")
_SCALES = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)
#: Default ``DesignConstraints.max_condition``: this factor times the start's worst ``cond J``
#: over the dense set.
CONDITION_FACTOR = 2.0
#: Default ``DesignConstraints.min_separation``: this fraction of the start's smallest
#: distance between two points of a point-set field.
SEPARATION_FRACTION = 0.5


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
        project_start: start from the projection of a start the mode cannot represent (base
            points off ``z = 0`` in ``"plane"`` mode, off one ring in ``"ring"`` mode), instead
            of refusing it; the result reports how far it moved (``start_moved``).
        max_condition: the worst ``cond J`` over the workspace may not exceed this (a
            dexterity constraint); ``None``: no such constraint, except that the
            ``"k-workspace"`` objective takes the start's own worst value on the dense set.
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
    project_start: bool = False
    max_condition: float | None = None

    def __post_init__(self):
        if self.max_condition is not None:
            object.__setattr__(self, "max_condition", condition_limit("max_condition", self.max_condition))
        if self.mode not in MODES:
            raise InputError(f"mode must be one of {MODES}, got {self.mode!r}")
        lo, hi = self.rod_range
        if not (0 <= lo < hi) or self.margin < 0 or 2 * self.margin >= hi - lo:
            raise InputError(f"rod_range must be 0 <= lo < hi with room for the margin, got {self.rod_range}, {self.margin}")
        positive("radius_max", self.radius_max, unit=" (mm)")
        non_negative("min_separation", self.min_separation, unit=" (mm)")
        non_negative("min_sigma_j", self.min_sigma_j)
        if not self.z_range[0] < self.z_range[1]:
            raise InputError(f"z_range must be (lo, hi) with lo < hi, got {self.z_range}")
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
        raise InputError(f"start base points reach {rad.max():.6g} mm from the ring centre, beyond radius_max {c.radius_max}")
    p = {"angle": jnp.asarray(np.arctan2(xy[:, 1], xy[:, 0]))}
    p["s"] = jnp.asarray(_logit(rad / c.radius_max) if c.mode != "ring" else _logit(np.array([rad.mean() / c.radius_max])))
    if c.mode == "free":
        lo, hi = c.z_range
        if np.any(base[:, 2] <= lo) or np.any(base[:, 2] >= hi):
            raise InputError(f"start base-point heights {base[:, 2].tolist()} lie outside z_range {c.z_range}")
        p["t"] = jnp.asarray(_logit((base[:, 2] - lo) / (hi - lo)))
    if c.optimize_nominal:
        u = np.asarray(params_from_nominals(geometry.nominal[None], workspace))[0]
        if np.any(np.abs(u) >= 1):
            raise InputError("the start nominal pose lies outside the workspace; it cannot be optimised within it")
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
    out = {
        "separation": jnp.min(sep) - c.min_separation,
        "rod_min": jnp.min(rods) - (lo + margin),
        "rod_max": (hi - margin) - jnp.max(rods),
        "sigma_min_j": jnp.min(obj.sigma_min_jacobian(geometry, x)) - c.min_sigma_j,
    }
    if c.max_condition is not None:
        out["condition"] = c.max_condition - jnp.max(_condition_of(geometry.jacobian(x)))
    return out


#: Per constraint: (band, scale). The penalty ``((band - slack) / scale)_+^2`` starts inside
#: the feasible set, so an optimiser pressing on a constraint feels it and slides along it
#: instead of stalling at the feasibility-preserving step.
_PENALTY = {"separation": (2.0, 10.0), "rod_min": (2.0, 10.0), "rod_max": (2.0, 10.0), "sigma_min_j": (0.002, 0.01),
            "condition": (0.2, 1.0)}


def _penalty(slacks: dict) -> jax.Array:
    return sum(jnp.maximum((band - slacks[k]) / s, 0.0) ** 2 for k, (band, s) in _PENALTY.items() if k in slacks)


def _feasible(slacks: dict) -> jax.Array:
    return jnp.all(jnp.stack([v >= 0 for v in slacks.values()]))


def check_set(workspace, mechanism, grid: int = 3) -> jax.Array:
    """Poses on a ``grid^k`` cell-corner lattice of the workspace box (``k`` map coordinates),
    including its corners (actuator ranges and conditioning are extreme at the boundary):
    ``(grid^k, n)``. ``mechanism``: the mechanism, or for the stylus its length."""
    axes = [np.linspace(lo, hi, grid) for lo, hi in zip(workspace.lower, workspace.upper)]
    coords = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    return pl.poses_from_map(mechanism, jnp.asarray(coords))


@dataclasses.dataclass(frozen=True)
class DesignConstraints:
    """Constraints of geometry optimisation on any mechanism (see the module doc); hashable.

    Attributes:
        parameters: the fields to move, a subset of ``Mechanism.design_parameters`` (``None``:
            all of them); the others keep the start's values.
        relative_range: each moving entry stays within the start's value ``±`` this times the
            field's scale (its largest point norm; for a scalar its magnitude); in ``(0, 1)``.
        bounds: ``((field, lo, hi), ...)``, absolute bounds (the field's units) replacing the
            relative box of that field, for every entry of it.
        max_condition: largest ``cond J(x)`` over the workspace (chart units); ``None``:
            ``CONDITION_FACTOR`` times the start's worst on the dense set.
        min_separation: least distance (mm) between two points of a point-set field; ``None``:
            ``SEPARATION_FRACTION`` of the start's; 0: no separation constraint.
        actuator_range: ``(lo, hi)`` allowed actuator coordinates over the workspace (the
            mechanism's actuator units); ``None``: no range constraint.
        margin: kept inside every normalised limit while optimising; the dense check demands
            half.
        optimize_nominal: optimise the nominal pose too (``tanh``-mapped into the workspace box).
        project_start: clip a start outside ``bounds`` (or a nominal outside the workspace) into
            them instead of refusing it; the result reports how far it moved.
    """

    parameters: tuple | None = None
    relative_range: float = 0.25
    bounds: tuple = ()
    max_condition: float | None = None
    min_separation: float | None = None
    actuator_range: tuple | None = None
    margin: float = 0.02
    optimize_nominal: bool = False
    project_start: bool = False

    def __post_init__(self):
        if self.parameters is not None:
            if isinstance(self.parameters, str) or not all(isinstance(n, str) for n in self.parameters):
                raise InputError(f"parameters must be a tuple of field names, got {self.parameters!r}")
            if not self.parameters:
                raise InputError("parameters must name at least one design parameter (None: all of them)")
            object.__setattr__(self, "parameters", tuple(self.parameters))
        if not 0 < float(self.relative_range) < 1:
            raise InputError(f"relative_range must lie in (0, 1), got {self.relative_range!r}")
        bounds = []
        for entry in self.bounds:
            try:
                name, lo, hi = entry
                lo, hi = float(lo), float(hi)
            except (TypeError, ValueError) as err:
                raise InputError(f"each bound must be (field, lo, hi), got {entry!r}") from err
            if not (isinstance(name, str) and math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f"bound {entry!r} must name a field and have finite lo < hi")
            bounds.append((name, lo, hi))
        object.__setattr__(self, "bounds", tuple(bounds))
        if self.max_condition is not None:
            object.__setattr__(self, "max_condition", condition_limit("max_condition", self.max_condition))
        if self.min_separation is not None and not (math.isfinite(self.min_separation) and self.min_separation >= 0):
            raise InputError(f"min_separation must be a non-negative number of mm, got {self.min_separation!r}")
        if self.actuator_range is not None:
            lo, hi = (float(v) for v in self.actuator_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f"actuator_range must be finite (lo, hi) with lo < hi, got {self.actuator_range!r}")
            object.__setattr__(self, "actuator_range", (lo, hi))
        if not 0 <= self.margin < 0.5:
            raise InputError(f"margin must lie in [0, 0.5), got {self.margin!r}")


def _field_scale(v: np.ndarray) -> float:
    """A field's size: its largest point norm (rows of a ``(k, d)`` array), else ``max |v|``."""
    return float(np.max(np.linalg.norm(v, axis=-1))) if v.ndim >= 2 else float(np.max(np.abs(v)))


def _pair_distances(points: jax.Array) -> jax.Array:
    """Distances between the rows of ``(k, 3)`` points, pairs only (never the zero diagonal)."""
    diff = points[:, None, :] - points[None, :, :]
    iu = np.triu_indices(points.shape[0], 1)
    return jnp.sqrt(jnp.sum(diff[iu] ** 2, axis=-1))


#: Per generic constraint family: (band, scale) of the penalty ``((band - slack) / scale)_+^2``
#: on normalised slacks.
_DESIGN_PENALTY = {"condition": (0.05, 0.1), "separation": (0.05, 0.1), "actuator": (0.02, 0.05), "reachable": (0.0, 1.0)}


def _family(name: str) -> str:
    if name.endswith("_separation"):
        return "separation"
    return "actuator" if name.startswith("actuator") else name


class _Design:
    """:class:`DesignConstraints` resolved against a start mechanism and workspace: the boxes of
    the moving fields, the limits, the parametrisation and the slacks (host-side values)."""

    def __init__(self, start, c: DesignConstraints, workspace):
        self.start, self.c, self.workspace = start, c, workspace
        known = tuple(start.design_parameters)
        names = known if c.parameters is None else c.parameters
        bad = [n for n in names if n not in known]
        if bad:
            raise InputError(f"the {start.name} mechanism has no design parameter {bad[0]!r}; "
                             f"its design parameters are {', '.join(known)}")
        explicit = {}
        for name, lo, hi in c.bounds:
            if name not in names:
                raise InputError(f"bounds given for {name!r}, which is not optimised (optimised: {', '.join(names)})")
            explicit[name] = (lo, hi)
        self.names, self.lo, self.hi, self.points = tuple(names), {}, {}, []
        for name in self.names:
            v = np.asarray(getattr(start, name), np.float64)
            if name in explicit:
                lo, hi = np.full(v.shape, explicit[name][0]), np.full(v.shape, explicit[name][1])
            else:
                scale = _field_scale(v)
                if not scale > 0:
                    raise InputError(f"{name} is zero, so it has no relative range; give its bounds explicitly")
                lo, hi = v - c.relative_range * scale, v + c.relative_range * scale
            if not (np.all(v > lo) and np.all(v < hi)) and not c.project_start:
                raise InputError(f"the start's {name} {v.tolist()} lies outside its bounds [{lo.min():.6g}, {hi.max():.6g}]; "
                                 "widen them, or allow project_start to clip it into them")
            self.lo[name], self.hi[name] = lo, hi
            if v.ndim == 2 and v.shape[-1] == 3 and v.shape[0] >= 2:
                self.points.append(name)
        self.max_condition = c.max_condition
        self.min_separation = {}
        for name in self.points:
            d = float(np.min(np.asarray(_pair_distances(jnp.asarray(np.asarray(getattr(start, name), np.float64))))))
            self.min_separation[name] = SEPARATION_FRACTION * d if c.min_separation is None else c.min_separation

    # --- parametrisation --------------------------------------------------------------
    def params(self, m) -> dict:
        """Logits (and, with ``optimize_nominal``, ``arctanh`` of the nominal's normalised map
        coordinates) that reproduce ``m``; clipped into the box with ``project_start``."""
        p = {}
        for name in self.names:
            v = np.asarray(getattr(m, name), np.float64)
            frac = (v - self.lo[name]) / (self.hi[name] - self.lo[name])
            p[name] = jnp.asarray(_logit(np.clip(frac, 1e-6, 1 - 1e-6) if self.c.project_start else frac))
        if self.c.optimize_nominal:
            u = np.asarray(params_from_nominals(jnp.asarray(m.nominal)[None], self.workspace, m), np.float64)[0]
            if np.any(np.abs(u) >= 1):
                if not self.c.project_start:
                    raise InputError("the start nominal pose lies outside the workspace; it cannot be optimised within it")
                u = np.clip(u, -1 + 1e-6, 1 - 1e-6)
            p["nominal"] = jnp.asarray(np.arctanh(u))
        return p

    def mechanism(self, params: dict):
        """The mechanism of ``params`` (differentiable); the other fields are the start's."""
        fields = {}
        for name in self.names:
            s = params[name]
            lo, hi = jnp.asarray(self.lo[name], s.dtype), jnp.asarray(self.hi[name], s.dtype)
            fields[name] = lo + (hi - lo) * jax.nn.sigmoid(s)
        g = dataclasses.replace(self.start, **fields)
        if self.c.optimize_nominal:
            nominal = nominals_from_params(jnp.tanh(params["nominal"])[None], self.workspace, g)[0]
            g = dataclasses.replace(g, nominal=nominal)
        return g

    # --- constraints --------------------------------------------------------------------
    def resolve(self, x_dense) -> None:
        """Fix ``max_condition`` from the start's worst ``cond J`` on the dense set when not given;
        ``ValueError`` if the start does not reach every dense pose."""
        cond = np.asarray(_condition(self.start, x_dense))
        if not np.all(np.isfinite(cond)):
            raise InputError(f"the start {self.start.name} geometry does not reach the whole workspace "
                             f"({int(np.sum(~np.isfinite(cond)))} of {cond.size} check poses have no finite Jacobian)")
        if self.max_condition is None:
            self.max_condition = CONDITION_FACTOR * float(np.max(cond))

    def slacks(self, g, x: jax.Array, margin) -> dict:
        """Normalised slack of every constraint on poses ``x`` (>= 0 where met, ``margin`` inside)."""
        jac = g.jacobian(x)
        cond = _condition_of(jac)
        dtype = x.dtype
        out = {"condition": jnp.log(jnp.asarray(self.max_condition, dtype)) - jnp.log(jnp.max(cond)) - margin,
               "reachable": jnp.where(jnp.all(jnp.isfinite(jac)), 0.0, -1.0).astype(dtype)}
        for name in self.points:
            if self.min_separation[name] > 0:
                d = jnp.min(_pair_distances(getattr(g, name)))
                out[f"{name}_separation"] = d / self.min_separation[name] - 1.0 - margin
        if self.c.actuator_range is not None:
            lo, hi = self.c.actuator_range
            q = g.lengths(x)
            out["actuator_min"] = (jnp.min(q) - lo) / (hi - lo) - margin
            out["actuator_max"] = (hi - jnp.max(q)) / (hi - lo) - margin
        return out

    @staticmethod
    def penalty(slacks: dict) -> jax.Array:
        return sum(jnp.maximum((_DESIGN_PENALTY[_family(k)][0] - v) / _DESIGN_PENALTY[_family(k)][1], 0.0) ** 2
                   for k, v in slacks.items())

    def active(self, g, slacks: dict) -> list:
        """Constraints within twice their band of the limit, and fields at their box edge."""
        out = [k for k, v in slacks.items() if (v < 0 if k == "reachable" else v <= 2 * _DESIGN_PENALTY[_family(k)][0])]
        for name in self.names:
            frac = (np.asarray(getattr(g, name), np.float64) - self.lo[name]) / (self.hi[name] - self.lo[name])
            if np.any(frac <= 0.01) or np.any(frac >= 0.99):
                out.append(f"bounds:{name}")
        return out

    def limits(self) -> dict:
        """The resolved limits, for reports."""
        return {"parameters": list(self.names), "max_condition": self.max_condition,
                "min_separation_mm": dict(self.min_separation), "actuator_range": self.c.actuator_range,
                "bounds": {n: [float(self.lo[n].min()), float(self.hi[n].max())] for n in self.names}}


def _condition_of(jac: jax.Array) -> jax.Array:
    """``cond J`` of ``(..., n, n)`` Jacobians, ``σ_max / σ_min`` with finite gradients (the
    singular vectors of one SVD held constant); ``inf`` where singular, NaN where not finite."""
    _, _, vt = jnp.linalg.svd(jax.lax.stop_gradient(jac))
    top = obj.safe_norm(jnp.einsum("...ij,...j->...i", jac, vt[..., 0, :]))
    bottom = obj.safe_norm(jnp.einsum("...ij,...j->...i", jac, vt[..., -1, :]))
    return top / bottom


@jax.jit
def _condition(m, x):
    return _condition_of(m.jacobian(x))


@dataclasses.dataclass(frozen=True)
class GeometrySettings:
    """Settings of :func:`optimize_geometry`.

    Attributes:
        objective: ``"sigma"`` (smooth worst σ(E), default), ``"rho"`` (unrolled ρ̂ at ``d``),
            ``"rstar"`` (``-r*(ρ*, d)`` at the nominal; the stylus only, which has the Lemma
            constants), ``"conditioning"`` (``-min σ_min(J)``).
        smooth: smooth worst case over the samples.
        steps, learning_rate: Adam (radians for angles, logits otherwise).
        n_train: uniform training poses; n_dense: random poses of the final dense check (plus
            a ``dense_grid^k`` lattice of the ``k`` map coordinates).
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
            raise InputError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.steps < 0 or self.n_train < 1 or self.n_dense < 1 or self.dense_grid < 2:
            raise InputError("steps >= 0, n_train >= 1, n_dense >= 1 and dense_grid >= 2 are required")
        if not self.learning_rate > 0:
            raise InputError(f"learning_rate must be positive, got {self.learning_rate}")


def objective_value(settings: GeometrySettings, geometry, x: jax.Array, e0: jax.Array) -> jax.Array:
    """The geometry objective on poses ``x`` (lower is better), the nominal the geometry's."""
    noms = geometry.nominal[None]
    if settings.objective == "sigma":
        return obj.sigma_objective(geometry, noms, x, settings.smooth)
    if settings.objective == "rho":
        return obj.rho_objective(geometry, noms, x, e0, settings.smooth)
    if settings.objective == "rstar":
        return obj.rstar_objective(geometry, noms, settings.rho_target, settings.d)
    if settings.objective == "k-workspace":  # every training pose as a nominal: the workspace's smallest r*
        return obj.rstar_objective(geometry, x, settings.rho_target, settings.d)
    return obj.conditioning_objective(geometry, noms, x)


@jax.jit
def _figure_values(m, x):
    s = jnp.linalg.svd(m.jacobian(x), compute_uv=False)
    s0 = jnp.linalg.svd(m.jacobian(m.nominal), compute_uv=False)
    return s0[0] / s0[-1], s[..., 0] / s[..., -1], obj.sigma_e_assigned(m, m.nominal[None], x)


def _worst(v: np.ndarray) -> float:
    return float(np.max(v)) if np.all(np.isfinite(v)) else math.inf


def geometry_figures(mechanism, x: jax.Array) -> dict:
    """Figures of a geometry with its own nominal on poses ``x``: ``cond_j0`` (``cond J(x0)``,
    chart units), ``worst_cond_j`` over ``x``, and the worst, p99 and median ``σ(E)`` (error
    norm); a non-finite value makes a worst ``inf``."""
    c0, cond, sig = (np.asarray(v, np.float64) for v in _figure_values(mechanism, x))
    finite = sig[np.isfinite(sig)]
    return {
        "cond_j0": float(c0),
        "worst_cond_j": _worst(cond),
        "worst_sigma_e": _worst(sig),
        "p99_sigma_e": float(np.quantile(finite, 0.99)) if finite.size else math.inf,
        "median_sigma_e": float(np.median(finite)) if finite.size else math.inf,
        "samples": int(x.shape[0]),
    }


@dataclasses.dataclass
class GeometryResult:
    """``geometry``: the optimised, feasible, valid geometry; ``start``: the geometry as given;
    ``slacks``: the result's constraint slacks on the dense set (exact limits less half the
    margin), ``start_slacks`` the given geometry's; ``active``: constraints at their limit;
    ``history``: per-step objective, penalty, accepted step scale; ``backtracked``: the
    fraction of the segment start -> optimum kept after the dense check (1 = none needed);
    ``figures``: ``{"before": ..., "after": ...}`` of :func:`geometry_figures` on the dense set
    (``before``: the geometry as given); ``projected_start``: where the optimiser began (the
    given geometry up to round-off, unless ``project_start`` moved it by ``start_moved``, the
    largest change of a moving entry in its units); ``limits``: the resolved limits (generic
    constraints)."""

    geometry: object
    start: object
    slacks: dict
    start_slacks: dict
    active: list
    history: dict
    backtracked: float
    trace_count: int
    projected_start: object = None
    start_moved: float = 0.0
    figures: dict = dataclasses.field(default_factory=dict)
    limits: dict = dataclasses.field(default_factory=dict)


def _make_step(settings, to_geometry, slacks, penalty, optimizer, *, unrolled: bool = True):
    """The jitted step ``(params, opt_state, x, x_check, e0) -> (params, opt_state, objective,
    penalty, scale)`` of the parametrisation ``to_geometry`` and constraint ``slacks(g, x)``.
    The candidate scales are checked one after the other in the traced program (``unrolled``,
    the stylus's form) or in a ``lax.map`` loop (one copy of the check: compiles faster)."""
    traces = [0]

    def loss(params, x, x_check, e0):
        g = to_geometry(params)
        f = objective_value(settings, g, x, e0)
        pen = penalty(slacks(g, x_check))
        return f + settings.penalty_weight * pen, (f, pen)

    @jax.jit
    def step(params, opt_state, x, x_check, e0):
        traces[0] += 1  # Python side effect: only while tracing
        (_, (f, pen)), grad = jax.value_and_grad(loss, has_aux=True)(params, x, x_check, e0)
        # optax's Adam raises a float to its int32 step count: allow that promotion here.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimizer.update(grad, opt_state, params)
        if unrolled:
            ok = []
            for s in _SCALES:
                cand = optax.apply_updates(params, jax.tree_util.tree_map(lambda u: s * u, updates))
                ok.append(_feasible(slacks(to_geometry(cand), x_check)))
            ok = jnp.stack(ok)
        else:
            def feasible_at(s):
                cand = optax.apply_updates(params, jax.tree_util.tree_map(lambda u: s * u, updates))
                return _feasible(slacks(to_geometry(cand), x_check))

            ok = jax.lax.map(feasible_at, jnp.asarray(_SCALES, f.dtype))
        scale = jnp.where(jnp.any(ok), jnp.asarray(_SCALES, f.dtype)[jnp.argmax(ok)], 0.0)
        new = optax.apply_updates(params, jax.tree_util.tree_map(lambda u: scale * u, updates))
        return new, opt_state, f, pen, scale

    step.trace_count = lambda: traces[0]
    return step


def make_geometry_step(settings, c, start, workspace, optimizer):
    """The stylus's jitted step ``(params, opt_state, x, x_check, e0) -> (params, opt_state,
    objective, penalty, scale)``; ``.trace_count()`` counts its traces."""
    return _make_step(settings, lambda p: geometry_from_params(p, c, start, workspace),
                      lambda g, x: constraint_slacks(g, c, x, c.margin), _penalty, optimizer)


def _descend(settings, step, optimizer, params, to_geometry, x_train, x_check, e0, progress, objective=None):
    """Adam with feasibility-preserving steps; the best (lowest objective) feasible iterate.
    ``objective(params)``: the final iterate's objective (default: evaluated op by op)."""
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
    if objective is None:
        final = float(objective_value(settings, to_geometry(params), x_train, e0))
    else:
        final = float(objective(params))
    if final < best_f:
        best_p = params
    return best_p, hist


def _backtrack(p0, best_p, ok) -> tuple[dict, float]:
    """The point of the segment ``p0 -> best_p`` nearest ``best_p`` that passes ``ok`` (by
    bisection, 30 halvings; ``p0`` is assumed to pass), and its fraction ``t``."""

    def seg(t):
        return jax.tree_util.tree_map(lambda a, b: a + t * (b - a), p0, best_p)

    t = 1.0
    if not ok(seg(1.0)):
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(seg(mid)) else (lo, mid)
        t = lo
    return seg(t), t


def _random_errors(key, mechanism, x_train, d):
    """``(n, 1, dof)`` fixed initial errors of size ``d`` (error norm) for the ``"rho"`` objective."""
    z = jax.random.normal(jax.random.fold_in(key, 1 << 20), x_train.shape, x_train.dtype)
    w = obj.weights(mechanism, x_train.dtype)
    return (d * z / jnp.linalg.norm(z if w is None else z * w, axis=-1, keepdims=True))[:, None]


def held_out_poses(key, workspace, mechanism, settings: GeometrySettings = GeometrySettings(), factor: int = 5):
    """``(factor * (n_train + n_dense), n)`` workspace poses disjoint from every pose
    :func:`optimize_geometry` drew from ``key`` (indices from ``n_train + n_dense`` on)."""
    if factor < 5:
        raise InputError(f"the held-out set must be at least 5x the optimiser's samples, got factor {factor}")
    seen = settings.n_train + settings.n_dense
    workspace = pl.check_workspace(workspace, mechanism)
    return pl.sample_box(key, workspace, factor * seen, mechanism, start=seen)


def _default_constraints(start):
    return GeometryConstraints() if obj.is_stylus(start) else DesignConstraints()


def check_start(start, constraints=None, workspace=None, settings: GeometrySettings | None = None) -> None:
    """The checks :func:`optimize_geometry` makes before computing anything: a valid start of a
    mechanism, constraints of the right kind, a workspace box of its map coordinates, a start
    the parametrisation represents (or ``project_start``), an objective it supports, and the
    constraints met on the workspace box's ``3^k`` lattice (its corners, edge midpoints and
    centre: where a start violates them grossly); ``ValueError`` naming the problem. (Full
    feasibility on the workspace needs the dense set and is checked by
    :func:`optimize_geometry` before its first step.)"""
    from ..mechanisms._base import check_mechanism

    check_mechanism(start, "the start geometry")
    constraints = _default_constraints(start) if constraints is None else constraints
    workspace = pl.check_workspace(workspace, start)
    if settings is not None and settings.objective in ("rstar", "k-workspace") and not _bounds.has_lemma_constants(start):
        raise InputError(f"the {settings.objective} objective needs the Lemma constants, which the {start.name} "
                         "mechanism lacks; use sigma, rho or conditioning")
    if isinstance(constraints, GeometryConstraints):
        if not obj.is_stylus(start):
            raise InputError(f"GeometryConstraints describe the stylus's base points; use DesignConstraints for the "
                             f"{start.name} mechanism")
        _stylus_start(start, constraints, workspace)
        x = check_set(workspace, start.stylus_length, 3)
        slacks = jax.jit(lambda g: constraint_slacks(g, constraints, x, 0.5 * constraints.margin))(start)
    elif isinstance(constraints, DesignConstraints):
        design = _Design(start, constraints, workspace)
        design.params(start)
        x = check_set(workspace, start, 3)
        design.resolve(x)
        slacks = jax.jit(lambda g: design.slacks(g, x, 0.5 * constraints.margin))(start)
    else:
        raise InputError(f"constraints must be GeometryConstraints (stylus) or DesignConstraints, got "
                         f"{type(constraints).__name__}")
    slacks = {k: float(v) for k, v in slacks.items()}
    bad = [k for k, v in slacks.items() if not v >= 0]
    if bad:
        raise InputError(f"the start geometry violates {', '.join(bad)} on the workspace's corner lattice (slacks "
                         f"{', '.join(f'{k} {v:.4g}' for k, v in slacks.items())}); start from a feasible one or "
                         "relax the constraints")


def _stylus_start(start, c, workspace):
    """Parameters of the stylus start, its projection and how far that moved it (``ValueError``
    if it moved and ``project_start`` is off)."""
    params = params_from_geometry(start, c, workspace)
    start_g = geometry_from_params(params, c, start, workspace)
    base = float(np.max(np.abs(np.asarray(start_g.base_points) - np.asarray(start.base_points))))
    nominal = float(np.max(np.abs(np.asarray(start_g.nominal) - np.asarray(start.nominal))))
    tol = 1e-9 * max(1.0, c.radius_max, float(np.max(np.abs(np.asarray(start.base_points)))))
    # The nominal is rebuilt from its coordinates with |q0 - p0| = L exactly: it moves by the
    # length gap that validation allows (1e-6 L), e.g. from a geometry file written in float32.
    tol_nominal = max(tol, 1e-6 * float(start.stylus_length))
    if base > tol and not c.project_start:
        why = {"plane": "base points off z = 0", "ring": "base points not on one ring about the ring centre",
               "free": "base points the parametrisation cannot represent"}[c.mode]
        raise InputError(f"mode {c.mode!r} would move the start's base points by up to {base:.6g} mm ({why}); "
                         "choose the mode that holds them, or allow project_start to start from the projection")
    if nominal > tol_nominal and not c.project_start:
        raise InputError(f"the optimiser's parameters would move the start's nominal pose by up to {nominal:.6g} mm "
                         "(it is rebuilt from its centre, azimuth and elevation with |q0 - p0| = stylus_length); "
                         "allow project_start to start from the projection")
    moved = max(base if base > tol else 0.0, nominal if nominal > tol_nominal else 0.0)
    return params, start_g, moved


def optimize_geometry(
    key, start, workspace=None, constraints=None, settings: GeometrySettings = GeometrySettings(), *, progress=None,
) -> GeometryResult:
    """Optimise the design parameters of ``start`` (any mechanism) over ``workspace`` (a box of
    its map coordinates; ``None``: ``start.default_workspace()``); see the module doc.

    ``constraints``: :class:`GeometryConstraints` (the stylus's default) or
    :class:`DesignConstraints` (every other mechanism's default; the stylus takes them too).
    Training poses are the uniform workspace samples of ``key`` at indices ``[0, n_train)``
    plus the ``3^k`` lattice of the box; the dense check uses indices
    ``[n_train, n_train + n_dense)`` and a ``dense_grid^k`` lattice, so a held-out set from
    index ``n_train + n_dense`` onwards (:func:`held_out_poses`) meets neither. ``ValueError``
    before any tracing if ``start`` is invalid, not representable or infeasible.
    """
    constraints = _default_constraints(start) if constraints is None else constraints
    check_start(start, constraints, workspace, settings)
    workspace = pl.check_workspace(workspace, start)
    start.validate()
    if isinstance(constraints, GeometryConstraints):
        return _optimize_stylus(key, start, workspace, constraints, settings, progress)
    return _optimize_design(key, start, workspace, constraints, settings, progress)


def _optimize_stylus(key, start, workspace, constraints, settings, progress) -> GeometryResult:
    validate_geometry(start)
    L = start.stylus_length
    params, start_g, moved = _stylus_start(start, constraints, workspace)
    x_train = sample_workspace(key, workspace, settings.n_train, L)
    x_check = jnp.concatenate([check_set(workspace, L, 3), x_train[: min(1024, settings.n_train)]])
    x_dense = jnp.concatenate(
        [check_set(workspace, L, settings.dense_grid), sample_workspace(key, workspace, settings.n_dense, L, start=settings.n_train)]
    )
    if settings.objective == "k-workspace" and constraints.max_condition is None:
        # Dexterity: the worst cond J over the workspace no worse than the start's (dense set).
        worst = float(jnp.max(_condition(start.astype(x_dense.dtype), x_dense)))
        constraints = dataclasses.replace(constraints, max_condition=worst * (1 + 1e-9))
    dense = jax.jit(lambda g: constraint_slacks(g, constraints, x_dense, 0.5 * constraints.margin))
    start_slacks = {k: float(v) for k, v in dense(start).items()}
    bad = [k for k, v in start_slacks.items() if v < 0]
    if moved and not bad:
        bad = [k for k, v in dense(start_g).items() if float(v) < 0]
    if bad:
        raise InputError(f"the start geometry violates {', '.join(bad)} (slacks {start_slacks}); start from a feasible one")
    e0 = _random_errors(key, start, x_train, settings.d)
    optimizer = optax.adam(settings.learning_rate)
    step = make_geometry_step(settings, constraints, start, workspace, optimizer)

    def to_geometry(p):
        return geometry_from_params(p, constraints, start, workspace)

    best_p, hist = _descend(settings, step, optimizer, params, to_geometry, x_train, x_check, e0, progress)
    # Exact feasibility on the dense set: back off towards the start if needed.
    p0 = params_from_geometry(start, constraints, workspace)
    p, t = _backtrack(p0, best_p, lambda q: all(float(v) >= 0 for v in dense(to_geometry(q)).values()))
    out = to_geometry(p)
    validate_geometry(out)
    slacks = {k: float(v) for k, v in dense(out).items()}
    active = _active(out, slacks, constraints)
    figures = {"before": geometry_figures(start, x_dense), "after": geometry_figures(out, x_dense)}
    limits = {"max_condition": constraints.max_condition} if constraints.max_condition is not None else {}
    return GeometryResult(out, start, slacks, start_slacks, active, hist, t, step.trace_count(), start_g, moved, figures,
                          limits)


def _valid(m) -> bool:
    try:
        m.validate()
    except ValueError:
        return False
    return True


def _optimize_design(key, start, workspace, constraints, settings, progress) -> GeometryResult:
    design = _Design(start, constraints, workspace)
    params = design.params(start)
    start_p = design.mechanism(params)
    moved = max(float(np.max(np.abs(np.asarray(getattr(start_p, n)) - np.asarray(getattr(start, n)))))
                for n in design.names + (("nominal",) if constraints.optimize_nominal else ()))
    # Round-off of the parameters' round trip is not a move (1e-17 read as a projection).
    scale = max([1.0] + [float(np.max(np.abs(np.asarray(getattr(start, n))))) for n in design.names])
    moved = moved if moved > 1e-9 * scale else 0.0
    x_train = pl.sample_box(key, workspace, settings.n_train, start)
    # Every training pose is checked (not a subset): a mechanism whose reach ends inside the
    # box (a delta) would otherwise give the objective a pose without a Jacobian.
    x_check = jnp.concatenate([check_set(workspace, start, 3), x_train])
    x_dense = jnp.concatenate([check_set(workspace, start, settings.dense_grid),
                               pl.sample_box(key, workspace, settings.n_dense, start, start=settings.n_train)])
    design.resolve(x_dense)
    dense = jax.jit(lambda g: design.slacks(g, x_dense, 0.5 * constraints.margin))
    start_slacks = {k: float(v) for k, v in dense(start).items()}
    bad = [k for k, v in start_slacks.items() if not v >= 0]
    if not bad:
        bad = [k for k, v in dense(start_p).items() if not float(v) >= 0]
    if bad:
        raise InputError(f"the start geometry violates {', '.join(bad)} (slacks {start_slacks}); start from a feasible "
                         "one or relax the constraints")
    e0 = _random_errors(key, start, x_train, settings.d)
    optimizer = optax.adam(settings.learning_rate)
    step = _make_step(settings, design.mechanism, lambda g, x: design.slacks(g, x, constraints.margin), design.penalty,
                      optimizer, unrolled=False)
    final = jax.jit(lambda q: objective_value(settings, design.mechanism(q), x_train, e0))
    best_p, hist = _descend(settings, step, optimizer, params, design.mechanism, x_train, x_check, e0, progress, final)

    def ok(q):
        g = design.mechanism(q)
        return all(float(v) >= 0 for v in dense(g).values()) and _valid(g)

    p, t = _backtrack(params, best_p, ok)
    out = design.mechanism(p)
    out = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a, np.float64)), out)  # concrete float64 leaves
    out.validate()
    slacks = {k: float(v) for k, v in dense(out).items()}
    figures = {"before": geometry_figures(start, x_dense), "after": geometry_figures(out, x_dense)}
    return GeometryResult(out, start, slacks, start_slacks, design.active(out, slacks), hist, t, step.trace_count(),
                          start_p, moved, figures, design.limits())


def _active(g: Geometry, slacks: dict, c: GeometryConstraints) -> list:
    """Names of the stylus constraints at (within a small tolerance of) their limit."""
    out = [k for k, v in slacks.items() if v <= 2 * _PENALTY[k][0]]
    rad = np.linalg.norm(np.asarray(g.base_points)[:, :2] - np.asarray(c.ring_centre), axis=-1)
    if np.any(rad >= c.radius_max - 1.0):
        out.append("radius_max")
    if c.mode == "free":
        z = np.asarray(g.base_points)[:, 2]
        if np.any(z <= c.z_range[0] + 1.0) or np.any(z >= c.z_range[1] - 1.0):
            out.append("z_range")
    return out


def pareto_front(key, start, workspace=None, limits=None, constraints: GeometryConstraints | None = None,
                 settings: GeometrySettings = GeometrySettings(objective="k-workspace"), *, budget: int | None = None,
                 levels: int = 4, progress=None) -> dict:
    """Certified workspace-wide ``K`` against the worst ``cond J`` over the workspace, for the
    stylus (``docs/design.md#pareto``).

    First the geometry farthest from singularity that the constraints allow (objective
    ``"conditioning"``: the largest smallest singular value of ``J`` over the workspace, from
    ``start``). Then, for each dexterity limit (``limits``; default ``levels`` values evenly
    from that geometry's worst ``cond J`` to the start's), the ``"k-workspace"`` optimum under
    ``max_condition = limit``, started from that geometry, which meets every such limit. Each
    point (the start, that geometry and one per limit) carries its worst ``cond J`` on the
    dense set, its certified ``K_ws`` (:func:`hapjax.bounds.workspace_refresh`, ``budget``)
    and ``K`` at its nominal; points no other point beats in both are marked
    ``"pareto": True``.

    ``K`` follows the settings' ``rho_target`` and ``d`` (the objective's), with ``v T = 0.5`` mm.

    Returns ``{"points": [...], "geometries": [...], "rule"}`` (the geometries in the points'
    order; ``rule`` the :class:`hapjax.bounds.RefreshRule` of the ``K``, as a dict).
    """
    from ..design import _design as de
    from ..theory import _workspace_rule as wr

    if not _bounds.has_lemma_constants(start):
        raise InputError(f"the Pareto front of the workspace rule needs the Lemma constants, which the {start.name} "
                         "mechanism lacks")
    constraints = GeometryConstraints() if constraints is None else constraints
    if settings.objective != "k-workspace":
        raise InputError(f"the Pareto front optimises the k-workspace objective, got {settings.objective!r}")
    workspace = pl.check_workspace(workspace, start)
    dex = optimize_geometry(key, start, workspace, dataclasses.replace(constraints, max_condition=None),
                            dataclasses.replace(settings, objective="conditioning"), progress=progress)
    c_start, c_dex = dex.figures["before"]["worst_cond_j"], dex.figures["after"]["worst_cond_j"]
    if limits is None:
        limits = np.linspace(c_dex, c_start, levels).tolist() if c_start > c_dex else [c_start]
    limits = [float(v) for v in limits]
    if any(not v >= c_dex * (1 - 1e-9) for v in limits):
        raise InputError(f"every limit must be at least the worst cond J of the geometry farthest from singularity, "
                         f"{c_dex:.6g}")

    # K by the rule the points were optimised for (the settings' ρ* and d; v T = 0.5 mm).
    rule = wr.RefreshRule(rho_target=settings.rho_target, d=settings.d)

    def point(label, m, cond, limit=None):
        w = wr.workspace_refresh(m, workspace, rule, budget=budget)
        k_nominal = de.r_star_and_k(m, rho_target=rule.rho_target, d=rule.d, step_mm=rule.step)[1]
        return {"label": label, "max_condition": limit, "worst_cond_j": cond, "K_workspace": w.k_workspace,
                "K_upper": w.k_upper, "exact": w.exact, "K_at_nominal": k_nominal}

    points = [point("given", start, c_start), point("largest min sigma_min(J)", dex.geometry, c_dex)]
    geometries = [start, dex.geometry]
    for limit in limits:
        res = optimize_geometry(key, dex.geometry, workspace,
                                dataclasses.replace(constraints, max_condition=limit * (1 + 1e-9)), settings,
                                progress=progress)
        points.append(point(f"k-workspace, cond J <= {limit:.4g}", res.geometry, res.figures["after"]["worst_cond_j"],
                            limit))
        geometries.append(res.geometry)
    for p in points:
        p["pareto"] = not any(q["K_workspace"] >= p["K_workspace"] and q["worst_cond_j"] <= p["worst_cond_j"]
                              and (q["K_workspace"] > p["K_workspace"] or q["worst_cond_j"] < p["worst_cond_j"])
                              for q in points)
    return {"points": points, "geometries": geometries, "rule": rule.as_dict()}
