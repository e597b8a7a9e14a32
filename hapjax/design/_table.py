"""Nominal tables: a selection rule that a real-time loop evaluates in O(1), with a certificate
(``docs/tables.md``), for any mechanism of the protocol.

A :class:`NominalTable` cuts the workspace box of map coordinates (``Mechanism.workspace_axes``)
into a product grid of cells and assigns each cell one of ``M`` nominals. At run time the
*estimate* ``x̂`` picks the cell (its map coordinates, clamped into the box), and the estimator
iterates with that nominal's ``J0^{-1}``. The true pose ``x`` lies within the estimate's error
``|W (x̂ - x)| <= d`` (the Theorem's assumption, kept by every iterate when ``ρ < 1``), so the
nominal of cell ``C`` serves every workspace pose of ``C`` *dilated* by the map-coordinate
reach of that error, :meth:`Mechanism.coordinate_dilation` (clamping is 1-Lipschitz per
coordinate, so it keeps that bound).

:func:`certify_table` bounds, for each cell and each candidate nominal ``j``,

    U_Cj >= sup { σ(E(x; x0_j)) : x in the dilated cell, inside the workspace },

by a covering of the dilated cell with sub-cells (centre ``y``, metric radius ``h``):
``σ(E(x)) <= σ(E(y)) + σ(J0_j^{-1} (J(x) - J(y)))``, the last term bounded by the stylus's
row split (the certified covering's) or by ``σ(W J0_j^{-1}) H_W(y, h) h`` (the mechanism's
Jacobian Lipschitz constant about ``y``). With ``ε_Cj = ε(r_Cj, d)`` at the largest distance
``r_Cj`` of the dilated cell from ``x0_j`` (Lemma 2 for the stylus, the generic term otherwise),
the Theorem gives the per-cell rate ``ρ_C = min_j (U_Cj + ε_Cj)`` (α = 1), and the cell takes the
``j`` that attains it. The **certified workspace-wide ρ** is ``max_C ρ_C``. Sub-cells whose bound
binds are halved best first until a budget of evaluations is spent.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import _soa
from .._checks import count
from .._errors import InputError
from ..design import _objectives as obj
from ..design import _placement as pl
from ..theory import _bounds
from ..theory import _numerical_bounds as nb
from ..theory import _workspace_rule as wr

#: Largest number of cells of the default table.
DEFAULT_CELLS = 512
#: Default sub-cell evaluations of :func:`certify_table`, and candidate nominals per cell.
DEFAULT_BUDGET = 1 << 17
CANDIDATES = 8
#: Sub-cells evaluated per jitted batch (two batch shapes: two compilations).
CHUNK = 4096
SMALL = 512


def default_shape(mechanism) -> tuple[int, ...]:
    """Cells per map axis of the default table: ``c`` on a length axis and ``2c`` on an angle
    axis (degrees; ``σ(E)`` varies faster with direction), the largest ``c`` with at most 512
    cells: stylus 2x2x2x4x4, delta 8x8x8, Gough-Stewart 2x2x2x4x4x4."""
    units = tuple(getattr(mechanism, "workspace_units", ("mm",) * 3 + ("deg",) * 2))
    per = [2 if u == "deg" else 1 for u in units]
    c = 1
    while int(np.prod([(c + 1) * p for p in per])) <= DEFAULT_CELLS:
        c += 1
    return tuple(c * p for p in per)


def parse_shape(text: str, mechanism) -> tuple[int, ...]:
    """``"4,4,4,4,4"`` (one count per map axis) or ``"4"`` (every axis) -> a shape."""
    k = pl.workspace_width(mechanism)
    try:
        parts = [int(p) for p in str(text).split(",")]
    except ValueError:
        raise InputError(f"a table shape is comma-separated cell counts, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * k
    if len(parts) != k or min(parts) < 1:
        raise InputError(f"a table shape needs {k} positive counts (one per axis: {', '.join(pl.axis_names(mechanism))}), "
                         f"got {text!r}")
    return tuple(parts)


@dataclasses.dataclass(frozen=True)
class NominalTable:
    """A product grid of cells over map coordinates, each assigned a nominal.

    Attributes:
        axes: the map coordinates' names, in ``Mechanism.workspace_axes`` order (all of them).
        edges: per axis, the increasing cell edges ``(c_k + 1,)`` in map units.
        assignment: ``(prod c_k,)`` int nominal index per cell, C order (last axis fastest).
    """

    axes: tuple
    edges: tuple
    assignment: np.ndarray

    def __post_init__(self):
        edges = tuple(np.asarray(e, np.float64) for e in self.edges)
        object.__setattr__(self, "axes", tuple(str(a) for a in self.axes))
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "assignment", np.asarray(self.assignment, np.int64).reshape(-1))
        if len(edges) != len(self.axes):
            raise InputError(f"a table needs one edge list per axis ({len(self.axes)}), got {len(edges)}")
        for a, e in zip(self.axes, edges):
            if e.ndim != 1 or e.size < 2 or not np.all(np.isfinite(e)) or not np.all(np.diff(e) > 0):
                raise InputError(f"the edges of table axis {a!r} must be at least 2 finite, increasing numbers")
        if self.assignment.size != self.cells:
            raise InputError(f"a {'x'.join(map(str, self.shape))} table has {self.cells} cells, "
                             f"got {self.assignment.size} assignments")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(e.size - 1 for e in self.edges)

    @property
    def cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def lower(self) -> np.ndarray:
        return np.array([e[0] for e in self.edges])

    @property
    def upper(self) -> np.ndarray:
        return np.array([e[-1] for e in self.edges])

    @classmethod
    def uniform(cls, mechanism, workspace, shape, assignment=None) -> "NominalTable":
        """Equal cells over ``workspace`` (a box of the mechanism's map coordinates)."""
        lo, hi = pl._box(workspace)
        if len(shape) != lo.size or min(shape) < 1:
            raise InputError(f"a table shape needs {lo.size} positive counts, got {tuple(shape)}")
        if np.any(hi <= lo):
            raise InputError("a table needs a workspace of positive width on every axis")
        edges = [np.linspace(lo[k], hi[k], shape[k] + 1) for k in range(lo.size)]
        cells = int(np.prod(shape))
        return cls(pl.axis_names(mechanism), edges, np.zeros(cells, np.int64) if assignment is None else assignment)

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower (C, k), upper (C, k))`` corners of every cell, C order."""
        lo = np.meshgrid(*[e[:-1] for e in self.edges], indexing="ij")
        hi = np.meshgrid(*[e[1:] for e in self.edges], indexing="ij")
        return (np.stack(lo, -1).reshape(-1, len(self.edges)), np.stack(hi, -1).reshape(-1, len(self.edges)))

    def cell_of(self, coords, *, clamp: bool = False):
        """``(...)`` int cell of map coordinates ``(..., k)`` (NumPy or JAX, jit-able): ``-1``
        outside the box or non-finite, unless ``clamp`` (what a real-time loop does with an
        estimate: the nearest cell; a non-finite coordinate is still ``-1``). A point on an
        inner edge goes to the upper cell; the box's upper faces belong to the last cells."""
        xp = jnp if isinstance(coords, jax.Array) else np
        c = xp.asarray(coords)
        cell = xp.zeros(c.shape[:-1], xp.int64 if xp is np else jnp.int32)
        bad = xp.zeros(c.shape[:-1], bool)
        for k, e in enumerate(self.edges):
            v = c[..., k]
            bad = bad | ~xp.isfinite(v)
            if not clamp:
                bad = bad | (v < e[0]) | (v > e[-1])
            i = xp.clip(xp.searchsorted(xp.asarray(e[1:-1]), v, side="right"), 0, e.size - 2)
            cell = cell * (e.size - 1) + i
        return xp.where(bad, -1, cell)

    def nominal_of(self, coords, *, clamp: bool = False):
        """``(...)`` the nominal index the table gives map coordinates ``(..., k)``; ``-1`` where
        :meth:`cell_of` is."""
        xp = jnp if isinstance(coords, jax.Array) else np
        cell = self.cell_of(coords, clamp=clamp)
        return xp.where(cell >= 0, xp.asarray(self.assignment)[xp.maximum(cell, 0)], -1)

    def to_dict(self) -> dict:
        """``{"axes": [...], "edges": [[...] per axis], "assignment": [...]}`` (JSON)."""
        return {"axes": list(self.axes), "edges": [e.tolist() for e in self.edges],
                "assignment": [int(a) for a in self.assignment]}

    @classmethod
    def from_dict(cls, data, mechanism=None, count: int | None = None) -> "NominalTable":
        """Read :meth:`to_dict`'s form, checked against the mechanism's map axes and the
        number of nominals ``count``; ``ValueError`` naming the problem."""
        from .._strict import check_keys, number_array

        if not isinstance(data, dict):
            raise InputError(f'a table must be {{"axes", "edges", "assignment"}}, got a JSON {type(data).__name__}')
        check_keys("a table", data, ["axes", "edges", "assignment"], [])
        axes = data["axes"]
        if not isinstance(axes, list) or not all(isinstance(a, str) for a in axes):
            raise InputError("table axes must be a list of names")
        if mechanism is not None and tuple(axes) != tuple(pl.axis_names(mechanism)):
            raise InputError(f"table axes must be the map coordinates {list(pl.axis_names(mechanism))}, got {axes}")
        edges = data["edges"]
        if not isinstance(edges, list):
            raise InputError("table edges must be a list of edge lists, one per axis")
        if len(edges) != len(axes):
            raise InputError(f"a table needs one edge list per axis ({len(axes)}), got {len(edges)}")
        edges = [number_array(f"table edges of {a!r}", e) for a, e in zip(axes, edges)]
        assignment = data["assignment"]
        if not isinstance(assignment, list) or not all(isinstance(a, int) and not isinstance(a, bool)
                                                       for a in assignment):
            raise InputError("the table assignment must be a list of integer nominal indices")
        bad = next((a for a in assignment if not 0 <= a < 2**31), None)
        if bad is not None:
            raise InputError(f"the table assignment holds {bad}: nominal indices are counted from 0 (and below 2^31)")
        table = cls(axes, edges, np.asarray(assignment, np.int64))
        if count is not None and table.assignment.size and (table.assignment.min() < 0 or table.assignment.max() >= count):
            raise InputError(f"the table assigns nominal indices in [{table.assignment.min()}, {table.assignment.max()}], "
                             f"but there are {count} nominals")
        return table

    def check_covers(self, workspace, what: str = "the workspace"):
        """``ValueError`` unless the box ``workspace`` lies inside the table's box."""
        lo, hi = pl._box(workspace)
        if lo.shape != self.lower.shape or np.any(lo < self.lower - 1e-9) or np.any(hi > self.upper + 1e-9):
            raise InputError(f"{what} [{lo.tolist()}, {hi.tolist()}] is not inside the table's box "
                             f"[{self.lower.tolist()}, {self.upper.tolist()}]: a pose outside every cell has no nominal")


def memory_bytes(table: NominalTable, count: int, n: int) -> dict:
    """What an embedded loop stores: the ``count`` ``J0^{-1}`` in float32 and the table (one
    byte per cell up to 256 nominals, else two; the edges as float32)."""
    per_cell = 1 if count <= 256 else 2
    edges = sum(e.size for e in table.edges) * 4
    return {"jinv_float32": int(count * n * n * 4), "table": int(table.cells * per_cell + edges),
            "total": int(count * n * n * 4 + table.cells * per_cell + edges)}


# ----------------------------------------------------------------------------- sub-cell bounds


def _candidates(mechanism, nominals, centres, k: int) -> np.ndarray:
    """``(C, k)`` the ``k`` nominals nearest each cell centre pose (Theorem metric)."""
    k = min(k, nominals.shape[0])
    r = np.asarray(_centre_metric(mechanism, jnp.asarray(centres), jnp.asarray(nominals)))
    return np.argsort(r, axis=1, kind="stable")[:, :k]


@jax.jit
def _centre_metric(mechanism, centres, nominals):
    """``(C, M)`` Theorem metric from each cell centre's pose to each nominal (one program)."""
    x = pl.poses_from_map(mechanism, centres)
    return obj.metric(mechanism, x[:, None, :], nominals[None])


@jax.jit
def _stylus_subcells(geometry, nominals, coords, half, cand):
    """Per sub-cell (``coords``, ``half`` ``(B, 5)``, candidates ``cand (B, c)``): ``σ(E(y; x0_j))``,
    its upper bound on the sub-cell, the distance of ``y`` from ``x0_j`` and the metric radius."""
    y = geometry.poses_from_coordinates(coords)
    jinv_all = jnp.linalg.inv(geometry.jacobian(nominals))  # (M, 6, 6)
    jinv = jinv_all[cand]  # (B, c, 6, 6)
    e = jnp.eye(6, dtype=y.dtype) - jinv @ geometry.jacobian(y)[:, None]
    sig = jnp.linalg.svd(e, compute_uv=False)[..., 0]
    h = geometry.workspace_cell_radius(coords, half)
    # σ(J0^-1 D) <= |J0^-1 e_1| |D_1| + σ(J0^-1[:, 1:]) ‖D_rods‖_F (docs/tables.md#sub-cells): the
    # stylus row moves by √2 |Δw| <= √2 |a_w|, a rod row by <= 2h / (l_i(x) + l_i(y)) <= 2h / (2 l_i(y) - h).
    a_w = jnp.linalg.norm(jnp.deg2rad(half[:, 3:]), axis=-1)
    # Constants of each nominal: taken once per nominal, not once per sub-cell and candidate.
    c1 = jnp.linalg.norm(jinv_all[:, :, 0], axis=-1)[cand]
    c_rods = jnp.linalg.svd(jinv_all[:, :, 1:], compute_uv=False)[:, 0][cand]
    den = 2.0 * geometry.lengths(y)[:, 1:] - h[:, None]
    rods = jnp.where(jnp.all(den > 0, axis=-1),
                     jnp.sqrt(jnp.sum((2.0 * h[:, None] / jnp.where(den > 0, den, 1.0)) ** 2, axis=-1)), jnp.inf)
    ub = sig + c1 * math.sqrt(2.0) * a_w[:, None] + c_rods * rods[:, None]
    return sig, ub, obj.metric(geometry, y[:, None], nominals[cand]), h


@jax.jit
def _generic_subcells(mechanism, nominals, coords, half, cand):
    """``σ(E(y; x0_j))``, ``σ(W J0_j^{-1})``, the distance of ``y`` from ``x0_j``, the metric
    radius and the pose ``y`` of each sub-cell (the Lipschitz constant is taken host-side)."""
    y = mechanism.poses_from_coordinates(coords)
    jinv = jnp.linalg.inv(mechanism.jacobian(nominals))[cand]
    e = obj.weigh(mechanism, jnp.eye(mechanism.n, dtype=y.dtype) - jinv @ mechanism.jacobian(y)[:, None])
    sig = jnp.linalg.svd(e, compute_uv=False)[..., 0]
    sig_w = _bounds.sigma_weighted_jinv(mechanism, nominals)[cand]
    h = mechanism.workspace_cell_radius(coords, half)
    return sig, sig_w, obj.metric(mechanism, y[:, None], nominals[cand]), h, y


def _batched(fn, mechanism, nominals, coords, half, cand):
    """``fn(mechanism, nominals, coords, half, cand)`` in fixed-size batches of sub-cells (two
    batch shapes: two compilations)."""
    noms = jnp.asarray(nominals)
    return wr._padded(lambda m, c, a, k: fn(m, noms, c, a, k), mechanism, coords, half, cand,
                      size=SMALL if coords.shape[0] <= SMALL else CHUNK)


def _evaluate(mechanism, nominals, coords, half, cand):
    """``(σ, U, dist, h)`` per sub-cell and candidate (``(B, c)``; ``h (B,)``)."""
    if obj.is_stylus(mechanism):
        return _batched(_stylus_subcells, mechanism, nominals, coords, half, cand)
    sig, sig_w, dist, h, y = _batched(_generic_subcells, mechanism, nominals, coords, half, cand)
    H = np.array([_bounds.jacobian_lipschitz(mechanism, float(hh), nominal=yy, weighted=True) if hh > 0 else 0.0
                  for hh, yy in zip(h, y)])
    ub = np.where(np.isfinite(sig), sig + sig_w * (H * h)[:, None], np.inf)
    return sig, ub, dist, h


def _epsilon(mechanism, nominals, r, d) -> np.ndarray:
    """``ε(r, d)`` of each nominal ``(C, c, n)`` at radius ``r (C, c)``; ``inf`` where the bound
    does not hold (the stylus: ``r`` at or beyond a nominal rod length)."""
    if _bounds.has_lemma_constants(mechanism):
        return np.asarray(_lemma_epsilon(mechanism, jnp.asarray(nominals), jnp.asarray(r), jnp.asarray(d, r.dtype)))
    out = np.full(r.shape, np.inf)
    for idx in np.ndindex(r.shape):
        if np.isfinite(r[idx]):
            out[idx] = _bounds.epsilon_lipschitz(mechanism, float(r[idx]), d, nominals[idx])
    return out


@jax.jit
def _lemma_epsilon(mechanism, nominals, r, d):
    # One program per shape (op-by-op dispatch compiled each primitive on its own).
    l0 = _bounds.nominal_rod_lengths(mechanism, nominals)
    ok = jnp.isfinite(r) & (r < l0.min(axis=-1))
    eps = _bounds.epsilon(mechanism, jnp.where(ok, r, 0.0), d, nominals)
    return jnp.where(ok, eps, jnp.inf)


@dataclasses.dataclass
class TableCertificate:
    """Outcome of :func:`certify_table` (NumPy, per cell in C order).

    Attributes:
        table: the table, each cell assigned the nominal of its smallest certified rate.
        rho: certified rate ``U + ε`` of each cell with its nominal (α = 1).
        delta: the certified ``σ(E)`` bound ``U`` over the dilated cell; epsilon: ``ε(r, d)``.
        radius: mm, a bound of the distance from the cell's nominal over the dilated cell.
        lower: the largest ``σ(E)`` at a sub-cell centre with the cell's nominal (a lower
            estimate of ``delta``'s target).
        best_lower: ``max_C min_j`` of those lower estimates: no assignment of these
            nominals can certify a ``max δ`` below it.
        dilation: per map axis, the dilation of the cells (map units) for an error ``d`` mm.
        d: the error radius, mm; subcells: final sub-cells; evaluations: sub-cells evaluated.
    """

    table: NominalTable
    rho: np.ndarray
    delta: np.ndarray
    epsilon: np.ndarray
    radius: np.ndarray
    lower: np.ndarray
    best_lower: float
    dilation: np.ndarray
    d: float
    subcells: int
    evaluations: int
    seconds: float = 0.0

    @property
    def value(self) -> float:
        """The certified workspace-wide ρ: the largest per-cell rate (``inf`` where a cell
        has none)."""
        return float(np.max(self.rho))

    @property
    def worst_cell(self) -> int:
        return int(np.argmax(self.rho))

    def summary(self) -> dict:
        """The JSON form of the certificate (per-cell arrays included)."""
        fin = lambda a: [float(v) if math.isfinite(v) else None for v in np.asarray(a, np.float64)]  # noqa: E731
        return {
            "certified_workspace_rho": self.value if math.isfinite(self.value) else None,
            "worst_cell": self.worst_cell,
            "max_delta": float(np.max(self.delta)) if np.all(np.isfinite(self.delta)) else None,
            "max_lower": float(np.max(self.lower)),
            "best_lower": float(self.best_lower),
            "d_mm": self.d,
            "dilation": [float(v) for v in self.dilation],
            "subcells": self.subcells,
            "evaluations": self.evaluations,
            "seconds": round(self.seconds, 2),
            "cells": {"rho": fin(self.rho), "delta": fin(self.delta), "epsilon": fin(self.epsilon),
                      "radius_mm": fin(self.radius)},
        }


def certify_table(mechanism, nominals, workspace=None, shape=None, *, d: float = 1.0, budget: int = DEFAULT_BUDGET,
                  candidates: int = CANDIDATES, prefer=None) -> TableCertificate:
    """The certified table of ``nominals (M, n)`` over ``workspace`` (a box of map
    coordinates; default the mechanism's), ``shape`` cells per axis (default
    :func:`default_shape`), for estimate errors ``|W e| <= d`` mm; see the module doc.

    Each cell considers the ``candidates`` nominals nearest its centre. Its dilated box
    starts as one sub-cell; while budget remains, the sub-cells whose bound for their cell's
    current nominal is largest (and above ``best_lower``, below which nothing can be gained)
    are halved along the axis that shrinks their metric radius most. The assignment and the
    rates are then taken with ``ε``.

    ``prefer`` (``(C,)`` nominal indices, e.g. a :func:`sampled_table`'s assignment): a cell
    keeps its preferred nominal wherever that nominal's certified rate is no larger than the
    certified workspace-wide ρ, which is then unchanged; elsewhere it takes its smallest rate.
    The refinement then follows the preferred nominals. (A loose certificate ranks the
    nominals of a non-binding cell poorly; samples rank them better.) Host-side, not
    differentiated.
    """
    import time

    t0 = time.perf_counter()
    workspace = pl.check_workspace(workspace, mechanism)
    from ..maps._maps import validate_nominals

    noms = validate_nominals(mechanism, nominals)
    budget = count("budget", budget, minimum=1)
    if not (math.isfinite(float(d)) and float(d) >= 0):
        raise InputError(f"d must be a finite error radius >= 0 mm, got {d!r}")
    shape = default_shape(mechanism) if shape is None else tuple(shape)
    table = NominalTable.uniform(mechanism, workspace, shape)
    m = mechanism.astype(jnp.float64)
    ws_lo, ws_hi = pl._box(workspace)
    dil = np.asarray(m.coordinate_dilation(float(d), workspace), np.float64)
    lo, hi = table.boxes()
    lo, hi = np.maximum(lo - dil, ws_lo), np.minimum(hi + dil, ws_hi)
    C = table.cells
    cand_of_cell = _candidates(m, noms, 0.5 * (lo + hi), candidates)  # (C, c)
    if prefer is not None:
        prefer = np.asarray(prefer, np.int64).reshape(-1)
        if prefer.shape != (C,) or prefer.min() < 0 or prefer.max() >= noms.shape[0]:
            raise InputError(f"prefer must hold one nominal index in [0, {noms.shape[0]}) per cell ({C})")
        absent = ~np.any(cand_of_cell == prefer[:, None], axis=1)
        cand_of_cell[absent, -1] = prefer[absent]
        mine = np.argmax(cand_of_cell == prefer[:, None], axis=1)
    c = cand_of_cell.shape[1]

    centre, half, cell = 0.5 * (lo + hi), 0.5 * (hi - lo), np.arange(C)
    sig, ub, dist, h = _evaluate(m, noms, centre, half, cand_of_cell[cell])
    evaluations = C

    def aggregate(cell, sig, ub, dist, h):
        U = np.full((C, c), -np.inf)
        S = np.full((C, c), -np.inf)
        R = np.full((C, c), -np.inf)
        np.maximum.at(U, cell, np.where(np.isnan(ub), np.inf, ub))
        np.maximum.at(S, cell, np.where(np.isnan(sig), np.inf, sig))
        np.maximum.at(R, cell, np.where(np.isnan(dist), np.inf, dist + h[:, None]))
        return U, S, R

    while True:
        U, S, R = aggregate(cell, sig, ub, dist, h)
        # The cell's current nominal: its preferred one, else the one of smallest σ bound.
        best = np.argmin(U, axis=1) if prefer is None else mine
        best_lower = float(np.max(np.min(S, axis=1)))
        value = ub[np.arange(len(cell)), best[cell]]
        worth = np.flatnonzero(value > best_lower)
        room = (budget - evaluations) // 2
        if len(worth) == 0 or room < 1:
            break
        take = min(room, max(SMALL, len(worth) // 4))
        order = worth[np.argsort(-value[worth], kind="stable")][:take]
        child_c, child_a = nb.halve(centre[order], half[order], _split_axes(m, centre[order], half[order]))
        child_cell = np.concatenate([cell[order], cell[order]])
        new = _evaluate(m, noms, child_c, child_a, cand_of_cell[child_cell])
        evaluations += len(child_c)
        keep = np.setdiff1d(np.arange(len(cell)), order)
        centre, half, cell = (np.concatenate([centre[keep], child_c]), np.concatenate([half[keep], child_a]),
                              np.concatenate([cell[keep], child_cell]))
        sig, ub, dist, h = (np.concatenate([a[keep], b]) for a, b in zip((sig, ub, dist, h), new))

    U, S, R = aggregate(cell, sig, ub, dist, h)
    eps = _epsilon(m, noms[cand_of_cell], R, float(d))
    rate = U + eps
    pick = np.argmin(rate, axis=1)
    rows = np.arange(C)
    if prefer is not None:
        value = float(np.max(rate[rows, pick]))
        pick = np.where(rate[rows, mine] <= value, mine, pick)
    table = dataclasses.replace(table, assignment=cand_of_cell[rows, pick])
    return TableCertificate(
        table=table, rho=rate[rows, pick], delta=U[rows, pick], epsilon=eps[rows, pick], radius=R[rows, pick],
        lower=S[rows, pick], best_lower=float(np.max(np.min(S, axis=1))), dilation=dil, d=float(d),
        subcells=int(len(cell)), evaluations=int(evaluations), seconds=time.perf_counter() - t0)


def _split_axes(mechanism, centres, half) -> np.ndarray:
    """Per sub-cell, the map axis whose halving shrinks its metric radius most
    (:func:`hapjax.theory._numerical_bounds.halving_axis`, batched as the sub-cells are)."""
    (axis,) = wr._padded(wr._halving_axes, mechanism, centres, half, size=SMALL if centres.shape[0] <= SMALL else CHUNK)
    return axis.astype(np.int64)


# ----------------------------------------------------------------------------- sampled figures


def sampled_table(mechanism, nominals, x, table_shape, workspace=None, *, corners: bool = False) -> NominalTable:
    """A table whose cells take the nominal with the smallest *sampled* worst ``σ(E)`` over
    the poses ``x (s, n)`` in the cell (no dilation, no certificate: a cheap stand-in used to
    rank candidates). With ``corners``, the worst over the cell's samples and its ``2^k``
    corners (:func:`hapjax.design._corners.corner_worst`; where a cell's peaks lie). A cell
    with nothing to rank it on (no samples, and no reachable corner or no ``corners``) takes
    the nominal nearest its centre."""
    workspace = pl.check_workspace(workspace, mechanism)
    table = NominalTable.uniform(mechanism, workspace, table_shape)
    noms = jnp.asarray(nominals, x.dtype)
    coords = np.asarray(pl.map_coordinates(mechanism, x))
    cell = table.cell_of(coords, clamp=True)
    worst = pl.cell_max_sigma(mechanism.astype(x.dtype), noms, x, cell, table.cells)  # (cells, M)
    if corners:
        from . import _corners

        ct = pl.CellTable(tuple(jnp.asarray(e, x.dtype) for e in table.edges), jnp.zeros(table.cells, jnp.int32))
        worst = np.maximum(worst, _corners.corner_worst(mechanism, noms, ct))
    lo, hi = table.boxes()
    fallback = _candidates(mechanism, np.asarray(nominals, np.float64), 0.5 * (lo + hi), 1)[:, 0]
    seen = np.isfinite(worst).any(axis=1) | (worst > -np.inf).any(axis=1)
    assignment = np.where(seen, np.argmin(np.where(worst == -np.inf, np.inf, worst), axis=1), fallback)
    return dataclasses.replace(table, assignment=assignment)


def same_table(a: NominalTable, b: NominalTable) -> bool:
    """Whether two tables have the same axes, edges and assignment (so give every pose the
    same nominal)."""
    return (a.axes == b.axes and len(a.edges) == len(b.edges)
            and all(np.array_equal(u, v) for u, v in zip(a.edges, b.edges))
            and np.array_equal(a.assignment, b.assignment))


@jax.jit  # one program per shape; the table's edges and assignment are arguments
def _table_lookup(mechanism, edges, assignment, x):
    """:meth:`NominalTable.nominal_of` of the poses' map coordinates (``-1`` outside the box or
    non-finite): the clamped cell of :func:`hapjax.design._placement.table_cells` where the
    coordinates lie in the box."""
    c = pl.map_coordinates(mechanism, x).astype(edges[0].dtype)
    inside = jnp.all(jnp.stack([jnp.isfinite(c[..., k]) & (c[..., k] >= e[0]) & (c[..., k] <= e[-1])
                                for k, e in enumerate(edges)], axis=-1), axis=-1)
    return jnp.where(inside, assignment[pl.table_cells(edges, jnp.where(jnp.isfinite(c), c, 0))], -1)


def table_indices(mechanism, table: NominalTable, x) -> np.ndarray:
    """``(s,)`` the nominal each pose ``x (s, n)`` gets from ``table`` (its own map
    coordinates); ``ValueError`` if any pose lies outside every cell."""
    edges = tuple(jnp.asarray(e, jnp.float64) for e in table.edges)
    idx = np.asarray(_table_lookup(mechanism, edges, jnp.asarray(table.assignment, jnp.int32), jnp.asarray(x)))
    if np.any(idx < 0):
        i = int(np.argmax(idx < 0))
        raise InputError(f"pose {i} lies outside every cell of the table (box [{table.lower.tolist()}, "
                         f"{table.upper.tolist()}]): a table gives no nominal there")
    return idx


# ----------------------------------------------------------------------------- the designer's answer


def table_shape_for(mechanism, count: int, grid_shape=None) -> tuple[int, ...]:
    """The table shape used for ``count`` nominals: the default shape, refined on each axis to
    at least the nominals' grid count there (``grid_shape``) or to ``ceil(count^(1/k))``."""
    base = default_shape(mechanism)
    k = len(base)
    want = grid_shape if grid_shape is not None else (int(math.ceil(count ** (1.0 / k) - 1e-9)),) * k
    return tuple(max(b, int(w)) for b, w in zip(base, want))


def smallest_certified_count(
    key, mechanism, workspace=None, *, rho_target: float = 0.5, d: float = 1.0, count_max: int = 1024,
    budget: int = DEFAULT_BUDGET, samples: pl.TrainingSamples = pl.TrainingSamples(), held_out: int = 1 << 18,
    place=None, progress=None,
) -> dict:
    """The smallest ``M`` (doubling ``1, 2, 4, ... <= count_max``) whose certified table has a
    certified workspace-wide ``ρ <= rho_target`` at error radius ``d`` (``docs/tables.md#smallest-m``),
    or the best certified value reached.

    For each ``M`` the nominals are the best, by the sampled table-rule worst ``σ(E)`` on the
    selection set (with local ascent), of the balanced product grids and k-means of ``M``
    points, or ``place(M)`` when given (for instance an optimised placement). The table is
    :func:`table_shape_for` and certified with ``max(budget, 256 x cells)`` evaluations. Beside it,
    the held-out worst measured ``ρ̂`` under the certified table, on ``held_out`` poses disjoint
    from the selection set, and what an embedded loop stores (:func:`memory_bytes`).

    Returns ``{"smallest_certified": M or None, "best_certified": {...}, "smallest_sampled": M
    or None, "tried": {M: {...}}}``.
    """
    from ..design import _design as de

    workspace = pl.check_workspace(workspace, mechanism)
    if not 0 < rho_target < 1:
        raise InputError(f"rho_target must lie in (0, 1), got {rho_target!r}")
    if count_max < 1:
        raise InputError(f"count_max must be positive, got {count_max}")
    selection = samples.selection_set(key, workspace, mechanism)
    base = samples.base_set(key, workspace, mechanism)
    held = pl.sample_box(key, workspace, held_out, mechanism, start=samples.held_out_start)
    hard, ascend = pl.hard_values_fn(mechanism, "best"), pl.ascent_fn(mechanism, workspace, rule="best")
    tried, smallest, smallest_sampled, best = {}, None, None, None
    m = 1
    while m <= count_max:
        if place is not None:
            label, noms, grid = "placed", place(m), None
        else:
            cands = de.baseline_candidates(jax.random.fold_in(key, 7 + m), mechanism, workspace, base, m,
                                           max_grid_factor=max(4, int(math.ceil(m ** 0.5))))
            scores = {lab: pl.selection_score(hard, ascend, n, selection, 256) for lab, n in cands.items()}
            label = min(scores, key=scores.get)
            noms = cands[label]
            grid = _grid_of(label, mechanism)
        shape = table_shape_for(mechanism, m, grid)
        prefer = sampled_table(mechanism, noms, selection, shape, workspace).assignment
        cert = certify_table(mechanism, np.asarray(noms), workspace, shape, d=d,
                             budget=max(budget, 256 * int(np.prod(shape))), prefer=prefer)
        ev = de.evaluate_nominals(mechanism, noms, held, jax.random.fold_in(key, 1 << 21), d=d, table=cert.table,
                                  rho_target=rho_target)
        row = {"nominals": label, "table_shape": list(shape), "certified_workspace_rho": _finite(cert.value),
               "max_delta": _finite(float(np.max(cert.delta))), "best_lower_sigma_e": cert.best_lower,
               "held_out_samples": int(held.shape[0]), "held_out_worst_sigma_e": ev["sigma_e"]["worst"],
               "held_out_worst_rho": _finite(ev["rho"]["worst"]), "evaluations": cert.evaluations,
               "seconds": round(cert.seconds, 1), "memory_bytes": memory_bytes(cert.table, m, mechanism.n)}
        tried[str(m)] = row
        if progress is not None:
            progress(f"  M = {m}: certified rho {cert.value:.4f} (table {'x'.join(map(str, shape))}), held-out worst "
                     f"rho {ev['rho']['worst']:.4f}, sigma(E) {ev['sigma_e']['worst']:.4f}")
        if best is None or cert.value < best[1]:
            best = (m, cert.value, cert)
        if smallest_sampled is None and ev["rho"]["worst"] <= rho_target:
            smallest_sampled = m
        if cert.value <= rho_target:
            smallest = m
            break
        m *= 2
    return {"rho_target": rho_target, "d_mm": d, "count_max": count_max, "smallest_certified": smallest,
            "best_certified": {"count": best[0], "certified_workspace_rho": _finite(best[1])},
            "smallest_sampled": smallest_sampled, "tried": tried, "certificate": best[2]}


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _grid_of(label: str, mechanism):
    """The per-axis counts of a grid baseline's label (``None`` for another label)."""
    if not label.startswith("grid ") or "(" not in label:
        return None
    counts, names = label[5:].split(" (", 1)
    names = [a.strip() for a in names.rstrip(")").split(",")]
    if names == ["centre"]:
        return None
    shape = dict(zip(names, (int(c) for c in counts.split("x"))))
    return tuple(shape.get(a, 1) for a in pl.axis_names(mechanism))


@jax.jit
def _assigned_sigma_chunk(mechanism, nominals, x, idx):
    jinv = jnp.linalg.inv(mechanism.jacobian(nominals))[idx]
    return obj.error_sigma(mechanism, jinv, mechanism.jacobian(x))  # sampled: the native top vector, not an SVD


def sigma_e_table(mechanism, nominals, table: NominalTable, x, chunk: int = 65536) -> np.ndarray:
    """``(s,)`` ``σ(E(x; x0_j))`` of each pose with its table nominal (the pose's own cell;
    ``ValueError`` outside every cell), in the error norm, chunked (fixed shapes)."""
    noms = jnp.asarray(nominals, x.dtype)
    m = mechanism.astype(x.dtype)
    out = []
    for a in range(0, x.shape[0], chunk):
        xx = x[a:a + chunk]
        n = xx.shape[0]
        if n < chunk and x.shape[0] > chunk:
            xx = _soa.pad_rows(xx, chunk)
        idx = jnp.asarray(table_indices(m, table, xx), jnp.int32)
        out.append(np.asarray(_assigned_sigma_chunk(m, noms, xx, idx))[:n])
    return np.concatenate(out)
