"""The mechanism protocol: what every parallel mechanism supplies to hapjax.

A mechanism is a frozen dataclass registered as a pytree (its float leaves differentiable),
subclassing :class:`Mechanism`. The estimator sees it only through its actuator rows
:meth:`Mechanism.lengths_soa` and its Jacobian at a nominal pose; the bounds through its
Jacobian, metric and Lipschitz data; the maps through its workspace chart and metric ball.
See ``docs/mechanisms.md`` for the contract and ``docs/theory.md`` for the metric.

Conventions:

- a pose is an ``(..., n)`` array in the mechanism's chart (``pose_names``, ``pose_units``);
  a step ``dx`` is applied additively, ``x + dx``;
- actuator coordinates ``q(x)`` are ``(..., n)`` (rod lengths in mm, motor angles in rad);
- the Theorem's metric is the largest displacement (mm) of the moving body's attachment
  points, :meth:`Mechanism.distance`;
- every per-sample function is elementwise over the batch (no matrix products across the
  batch axis), so that a sample's result does not depend on the batch it is computed in.

A new mechanism is one module: a subclass with the class attributes below, ``lengths``,
``attachment_points``, ``validate``, ``to_dict``/``from_dict`` and a ``default``, registered
with :func:`register`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError

def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient is finite (zero) at ``v = 0``."""
    s = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    positive = s > 0
    # Guard the sqrt's input too, or its gradient at 0 is inf and poisons grad through where.
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, s, 1.0)), 0.0 * s)  # NaN stays NaN


#: name -> mechanism class, filled by :func:`register`.
REGISTRY: dict[str, type] = {}


def register(cls):
    """Class decorator: make ``cls`` loadable by its ``name`` (JSON ``"mechanism"`` field)."""
    REGISTRY[cls.name] = cls
    return cls


@dataclasses.dataclass(frozen=True)
class Box:
    """A box workspace in a mechanism's map coordinates.

    Attributes:
        lower: lower corner, one entry per coordinate of ``Mechanism.workspace_axes``.
        upper: upper corner, same units (``Mechanism.workspace_units``).
    """

    lower: tuple
    upper: tuple

    def __post_init__(self):
        from .._strict import real_array

        lo = np.asarray(real_array("Box.lower", self.lower), np.float64)
        hi = np.asarray(real_array("Box.upper", self.upper), np.float64)
        if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
            raise InputError(f"Box.lower and Box.upper must be 1-D of one length, got {self.lower!r}, {self.upper!r}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise InputError(f"Box corners must be finite, got {self.lower!r}, {self.upper!r}")
        if np.any(lo > hi):
            i = int(np.argmax(lo > hi))
            raise InputError(f"Box coordinate {i} has lower {lo[i]} > upper {hi[i]}")
        object.__setattr__(self, "lower", tuple(float(v) for v in lo))
        object.__setattr__(self, "upper", tuple(float(v) for v in hi))

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.lower, np.float64)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.upper, np.float64)


class Mechanism:
    """Base class of the mechanisms (see the module docstring for the contract).

    Class attributes a subclass sets:
        name: JSON ``"mechanism"`` value.
        pose_names, pose_units: the chart's coordinates.
        actuator_names, actuator_units: the actuator coordinates ``q``.
        workspace_axes, workspace_units: the map coordinates (:meth:`coordinates`).
        design_parameters: the float fields that geometry optimisation may move.
        has_closed_form: whether :meth:`closed_form` is implemented.
        has_lemma_constants: whether the paper's closed-form Lemmas apply (the stylus); the
            bounds otherwise use the generic, numerically certified constants.
    """

    name: ClassVar[str] = "mechanism"
    pose_names: ClassVar[tuple] = ()
    pose_units: ClassVar[tuple] = ()
    actuator_names: ClassVar[tuple] = ()
    actuator_units: ClassVar[tuple] = ()
    workspace_axes: ClassVar[tuple] = ()
    workspace_units: ClassVar[tuple] = ()
    design_parameters: ClassVar[tuple] = ()
    has_closed_form: ClassVar[bool] = False
    has_lemma_constants: ClassVar[bool] = False

    # --- the chart ---------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Degrees of freedom: pose and actuator width."""
        return len(self.pose_names)

    # --- inverse kinematics --------------------------------------------------------------
    def lengths(self, x: jax.Array) -> jax.Array:
        """Actuator coordinates ``q(x)``, ``(..., n) -> (..., n)``."""
        raise NotImplementedError

    def jacobian(self, x: jax.Array) -> jax.Array:
        """``∂q/∂x``, ``(..., n) -> (..., n, n)``; by default forward-mode autodiff."""
        x = jnp.asarray(x)
        f = jax.jacfwd(self.lengths)
        for _ in range(x.ndim - 1):
            f = jax.vmap(f)
        return f(x)

    def lengths_soa(self, x: jax.Array) -> list[jax.Array]:
        """``q`` of structure-of-arrays poses ``(n, B)``: a list of ``n`` rows ``(B,)``.
        The fast kernel's only access to the mechanism; override with per-row formulas."""
        q = self.lengths(jnp.moveaxis(x, 0, -1))
        return [q[..., i] for i in range(self.n)]

    def astype(self, dtype):
        """The same mechanism with every leaf cast to ``dtype``."""
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), self)

    # --- the Theorem's metric --------------------------------------------------------------
    def attachment_points(self, x: jax.Array) -> jax.Array:
        """``(..., k, 3)`` mm: the moving body's attachment points at poses ``x``."""
        raise NotImplementedError

    def distance(self, x, y) -> jax.Array:
        """``max_i |P_i(x) - P_i(y)|``, mm, ``(...)``: the metric of the Theorem."""
        d = self.attachment_points(x) - self.attachment_points(y)
        return jnp.sqrt(jnp.max(jnp.sum(d * d, axis=-1), axis=-1))

    def metric_scale(self, x0, direction) -> jax.Array:
        """``s`` with ``distance(x0 + s u, x0) ≈ 1`` mm to first order along ``u = direction``
        (``(..., n)``), from the attachment points' directional derivative."""
        direction = jnp.asarray(direction)
        x0 = jnp.broadcast_to(jnp.asarray(x0, direction.dtype), jnp.broadcast_shapes(jnp.shape(x0), direction.shape))
        direction = jnp.broadcast_to(direction, x0.shape)
        _, dp = jax.jvp(self.attachment_points, (x0,), (direction,))
        return 1.0 / jnp.sqrt(jnp.max(jnp.sum(dp * dp, axis=-1), axis=-1))

    def on_sphere(self, x0, direction, r, steps: int = 40) -> jax.Array:
        """The pose ``x0 + s u`` at metric distance ``r`` from ``x0`` along the chart direction
        ``u``: ``s`` by bisection (``steps`` halvings) on ``[0, 4 s_1]``, ``s_1`` the linear
        estimate. Elementwise over ``(..., n)``; a ray that stays inside gets ``4 s_1``."""
        direction = jnp.asarray(direction)
        x0 = jnp.broadcast_to(jnp.asarray(x0, direction.dtype), jnp.broadcast_shapes(jnp.shape(x0), direction.shape))
        direction = jnp.broadcast_to(direction, x0.shape)
        r = jnp.asarray(r, direction.dtype)
        s1 = r * self.metric_scale(x0, direction)
        lo, hi = jnp.zeros_like(s1), 4.0 * s1

        def body(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            inside = self.distance(x0 + mid[..., None] * direction, x0) <= r
            return jnp.where(inside, mid, lo), jnp.where(inside, hi, mid)

        lo, _ = jax.lax.fori_loop(0, steps, body, (lo, hi))
        return x0 + lo[..., None] * direction

    def ball_from_normals(self, x0, normals, uniform, r) -> jax.Array:
        """Poses in the metric ball of radius ``r`` about ``x0`` from standard normals
        ``(..., n)`` (the chart direction) and uniforms ``(...)`` in ``[0, 1)`` (the radius
        fraction ``u^(1/n)`` along the ray to the sphere). Star-shaped: it covers the ball
        (every point of it is reachable), which is what the sampled bounds need."""
        sphere = self.on_sphere(x0, normals, r)
        frac = jnp.asarray(uniform) ** (1.0 / self.n)
        return x0 + frac[..., None] * (sphere - x0)

    # --- structure-of-arrays forms for the maps (elementwise over (n, B) rows) ---------------
    @property
    def error_weights(self):
        """Per-coordinate weights ``w`` ``(n,)`` of the error norm ``|w ⊙ e|`` that the maps
        and the measured contraction use (mm per chart unit: a rotation's error counts as
        the displacement it causes at a characteristic radius); ``None``: the Euclidean
        chart norm (all coordinates in mm)."""
        return None

    @property
    def ball_words(self) -> int:
        """uint32 words per pose that :meth:`ball_soa` consumes."""
        return 2 * ((self.n + 1) // 2) + 1

    def ball_soa(self, w, x0, r, dtype) -> jax.Array:
        """Poses ``(n, B)`` in the metric ball of radius ``r`` about ``x0`` ``(n,)`` from
        :attr:`ball_words` uint32 rows ``w`` (:meth:`ball_from_normals`)."""
        from .. import _soa

        k = 2 * ((self.n + 1) // 2)
        z = jnp.stack(_soa.normals(w[:k], dtype)[: self.n], axis=-1)
        u = _soa.uniform(w[k], dtype)
        x0 = jnp.asarray(x0, dtype)
        return jnp.moveaxis(self.ball_from_normals(x0, z, u, jnp.asarray(r, dtype)), -1, 0)

    def coords_soa(self, x) -> list[jax.Array]:
        """Map coordinates of SoA poses ``(n, B)``, one row per workspace axis."""
        c = self.coordinates(jnp.moveaxis(x, 0, -1))
        return [c[..., i] for i in range(c.shape[-1])]

    def poses_soa(self, coords) -> jax.Array:
        """SoA poses ``(n, B)`` from map-coordinate rows; inverse of :meth:`coords_soa`."""
        return jnp.moveaxis(self.poses_from_coordinates(jnp.stack(coords, axis=-1)), -1, 0)

    def distance_soa(self, x, x0) -> jax.Array:
        """:meth:`distance` of SoA poses ``(n, B)`` from one pose ``x0`` ``(n,)``."""
        return self.distance(jnp.moveaxis(x, 0, -1), x0)

    def jacobian_soa(self, x) -> list[list]:
        """``J(x)`` of SoA poses as an ``n x n`` nested list of ``(B,)`` rows."""
        from .. import _soa

        return _soa.jacobian_soa(self.lengths_soa, x)

    def ball_coordinate_box(self, x0, r) -> tuple[np.ndarray, np.ndarray]:
        """A box of map coordinates holding the metric ball of radius ``r`` about ``x0``
        (for the cells of a ball map); by default the range of 4096 samples of the ball
        and of its sphere, widened by 1 %."""
        n = self.n
        key = jax.random.key(0)
        z = jax.random.normal(key, (4096, n), jnp.float64)
        u = jnp.concatenate([jnp.ones(2048), jax.random.uniform(jax.random.fold_in(key, 1), (2048,))])
        x = self.astype(jnp.float64).ball_from_normals(jnp.asarray(x0, jnp.float64), z, u, float(r))
        c = np.asarray(self.coordinates(x), np.float64)
        lo, hi = c.min(axis=0), c.max(axis=0)
        pad = 0.01 * (hi - lo)
        return lo - pad, hi + pad

    def coordinate_dilation(self, d, workspace) -> np.ndarray:
        """``(k,)`` map units: how far each map coordinate can move when a pose of
        ``workspace`` moves by a chart error of size ``|W e| <= d`` (the error norm): what a
        nominal table must dilate its cells by, since the estimate, not the true pose, picks
        the cell. By default, for a mechanism whose map coordinates are its chart,
        ``|e_k| <= d / w_k``; a mechanism with other map coordinates overrides it."""
        if type(self).coordinates is not Mechanism.coordinates:
            raise NotImplementedError(f"the {self.name} mechanism's map coordinates are not its chart: it must supply "
                                      "coordinate_dilation(d, workspace) for nominal tables")
        w = self.error_weights
        w = np.ones(self.n) if w is None else np.asarray(w, np.float64)
        return float(d) / w

    def workspace_cell_radius(self, centre, half_widths) -> jax.Array:
        """``(...)`` mm: a bound of ``distance(x0, c)`` for every pose ``x0`` whose map
        coordinates lie in the box ``|u_k - centre_k| <= a_k`` (``half_widths (..., k)``) about
        the pose ``c`` at ``centre``: what the workspace-wide refresh rule needs of a cell.
        By default, for a mechanism whose map coordinates are its chart, the chart box's
        :func:`hapjax.bounds.cell_metric_radius`; a mechanism with other map coordinates
        overrides it."""
        if type(self).coordinates is not Mechanism.coordinates:
            raise NotImplementedError(f"the {self.name} mechanism's map coordinates are not its chart: it must supply "
                                      "workspace_cell_radius(centre, half_widths) for the workspace-wide rule")
        from ..theory._numerical_bounds import cell_metric_radius

        return cell_metric_radius(self, jnp.asarray(centre), jnp.asarray(half_widths))

    def nominal_jacobians(self, nominals) -> np.ndarray:
        """``J`` of concrete poses ``(..., n)`` as float64 NumPy, for checks before tracing
        (evaluated eagerly, even inside a trace)."""
        with jax.ensure_compile_time_eval():
            m = self.astype(jnp.float64)
            return np.asarray(_jacobian_jit(m, jnp.asarray(nominals, jnp.float64)), np.float64)

    # --- workspace ---------------------------------------------------------------------------
    @property
    def default_map_axes(self) -> tuple:
        """The map axes a map uses when none are given: the first two map coordinates."""
        return tuple(self.workspace_axes[:2])

    def coordinates(self, x: jax.Array) -> jax.Array:
        """Map coordinates (``workspace_axes``) of poses ``(..., n)``; default: the chart."""
        return jnp.asarray(x)

    def poses_from_coordinates(self, c: jax.Array) -> jax.Array:
        """Inverse of :meth:`coordinates`."""
        return jnp.asarray(c)

    def check_coordinate_box(self, lower, upper, what: str = "the workspace") -> None:
        """``ValueError`` if the box of map coordinates ``[lower, upper]`` leaves the range
        that :meth:`coordinates` returns (periodic coordinates); default: nothing to check."""

    def default_workspace(self) -> Box:
        """A box of map coordinates centred on the nominal pose."""
        raise NotImplementedError

    # --- validation and JSON ------------------------------------------------------------------
    def validate(self):
        """Return ``self`` or raise ``ValueError`` naming the problem (skipped when traced)."""
        return self

    def to_dict(self) -> dict:
        raise NotImplementedError

    @classmethod
    def from_dict(cls, data: dict, *, validate: bool = True):
        raise NotImplementedError

    # --- optional ------------------------------------------------------------------------------
    def closed_form(self, q, reference):
        """Exact forward kinematics ``(x, ok, degenerate)``, where the mechanism has one."""
        raise InputError(f"the {self.name} mechanism has no closed-form forward kinematics; use fk_newton")

    def feasible(self, q, reference) -> jax.Array:
        """Whether actuator coordinates ``q`` ``(..., n)`` are reachable; by default those that
        are finite (and, for mechanisms with a closed form, that it finds real roots)."""
        if self.has_closed_form:
            _, ok, deg = self.closed_form(q, reference)
            return ok | deg
        return jnp.all(jnp.isfinite(q), axis=-1)

    def native_kernel(self) -> str | None:
        """The native estimator kernel that evaluates this mechanism's :meth:`lengths_soa`
        (``"stylus"``, ``"gough_stewart"``, ``"delta"``), or ``None`` for the pure-JAX kernel.
        A mechanism that returns a name also gives :meth:`native_params`; a subclass that
        changes the inverse kinematics gets ``None`` (:func:`_native_kind`)."""
        return None

    def native_params(self, dtype) -> jax.Array:
        """The flat constants the native kernel reads (see ``csrc/fk.cc``), ``dtype``."""
        raise NotImplementedError

    def native_feasibility(self) -> str | None:
        """The native test that evaluates this mechanism's :meth:`feasible` on the native
        estimator path (``"stylus"``, ``"delta"``), or ``None`` for the JAX test. A mechanism that returns
        a name reads the constants of :meth:`native_params`; a subclass that changes
        :meth:`feasible` or :meth:`closed_form` or sets ``has_closed_form`` (the stylus: also
        ``feasible_rows``) gets ``None``."""
        return None

    def jacobian_lipschitz(self, x0, radius) -> float:
        """``H`` with ``‖J(x) - J(y)‖₂ ≤ H · distance(x, y)`` for ``x, y`` in the metric ball
        of ``radius`` about ``x0`` (per mm); used by the certified covering."""
        raise NotImplementedError


def _owns(mechanism, owner: type, names) -> bool:
    """Whether ``mechanism``'s class takes every attribute in ``names`` from ``owner`` (no
    subclass replaced one)."""
    return all(getattr(type(mechanism), a) is getattr(owner, a) for a in names)


def _native_kind(mechanism, owner: type, kind: str) -> str | None:
    """``kind`` when ``mechanism`` evaluates ``owner``'s inverse kinematics (a subclass that
    overrides ``lengths_soa`` gets the JAX kernel), else ``None``."""
    return kind if _owns(mechanism, owner, ("lengths_soa",)) else None


#: What a native feasibility test reproduces: a subclass that changes one keeps the JAX test.
_FEASIBILITY = ("feasible", "closed_form", "has_closed_form")


def _native_feasibility_kind(mechanism, owner: type, kind: str, also=()) -> str | None:
    """``kind`` when ``mechanism`` runs ``owner``'s native kernel and its ``_FEASIBILITY``
    (and ``also``) are ``owner``'s, else ``None``."""
    own = _owns(mechanism, owner, _FEASIBILITY + tuple(also))
    return kind if own and mechanism.native_kernel() == kind else None


@jax.jit
def _jacobian_jit(mechanism, x):
    """``mechanism.jacobian(x)``, compiled once per mechanism type and shape (the mechanism is
    a pytree argument, not a fresh bound method)."""
    return mechanism.jacobian(x)


def is_mechanism(obj) -> bool:
    return isinstance(obj, Mechanism)


def check_mechanism(obj, what: str = "geometry", *, validate: bool = True):
    """``ValueError`` unless ``obj`` is a hapjax mechanism; returns it (validated unless
    ``validate=False``)."""
    if not isinstance(obj, Mechanism):
        raise InputError(
            f"{what} must be a hapjax mechanism (hj.default_geometry(), hj.load_geometry(path)), "
            f"got {type(obj).__name__}"
        )
    return obj.validate() if validate else obj
