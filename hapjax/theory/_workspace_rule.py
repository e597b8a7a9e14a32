"""Workspace-wide refresh rules: a Jacobian-refresh interval ``K`` that holds for every nominal
pose of a workspace, not only at one (``docs/workspace.md``).

The paper's rule ``K(x0) = floor(r*(x0) / (v T))`` is derived at one nominal ``x0``. A device
re-takes its Jacobian wherever the estimate is, so the interval that binds is
``K_ws = min over x0 in W of K(x0)``. :func:`workspace_refresh` certifies a lower bound of it:
the workspace box ``W`` of map coordinates is covered by cells, and on each cell the
constants of the Theorem at *every* nominal of the cell are bounded from those at the cell's
centre ``c`` (``docs/workspace.md#cell-constants``):

- ``σ(J(x0)^{-1}) <= σ(J(c)^{-1}) / (1 - η)`` with ``η >= σ(E(x0; c))``, since
  ``J(x0) = J(c) (I - E(x0; c))``;
- every metric ball about ``x0`` lies in the ball of radius ``+ h`` about ``c``, ``h`` the
  cell's metric radius (:meth:`Mechanism.workspace_cell_radius`), so Lipschitz constants
  taken about ``c`` on the larger ball hold about ``x0``; the stylus's rod lengths satisfy
  ``l_i(x0) >= l_i(c) - h``.

The rate built from these constants bounds the Theorem's rate at every nominal of the cell;
its largest certified radius gives the cell's ``K``, and ``K_ws`` is the smallest over the
cells. Cells whose ``K`` binds are halved (best first) until the certificate meets the
pointwise rule's smallest value at a cell centre (then it is exact) or a budget of cell
evaluations is spent.

Two families of constants: the stylus's Lemmas 1 and 2 (``route="lemma"``, vectorised) and
the generic Lipschitz bounds of every mechanism (``route="lipschitz"``, host-side). The
certified covering's sharper rule ``K_cert(x0)`` (:func:`k_certified`) is evaluated at given
nominals (a grid for the heatmaps); it is certified at those nominals, not between them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import count
from .._errors import InputError
from ..theory import _bounds
from ..theory import _numerical_bounds as nb

#: Cells evaluated per jitted batch of the stylus's route.
CHUNK = 4096
#: Default budgets of cell evaluations: the vectorised Lemma route and the host-side Lipschitz route.
DEFAULT_BUDGET = {"lemma": 1 << 17, "lipschitz": 2048}
#: Bisection steps for a cell's certified radius (the bracket shrinks by 2^-60).
BISECTIONS = 60


@dataclasses.dataclass(frozen=True)
class RefreshRule:
    """The design rule's inputs (``docs/theory.md#design-rules``).

    Attributes:
        v: greatest attachment-point speed, mm/s (the paper's 2 m/s = 2000).
        T: sensor interval, s (0.25 ms).
        rho_target: ``ρ*``, the guaranteed per-iteration contraction, in (0, 1).
        d: initial error bound of each interval, mm (the paper's ``d = 2 v T = 1``).
        iters: estimator iterations per interval ``N`` (for the per-interval factor ``ρ*^N``
            and the time constant; ``K`` does not depend on it).
    """

    v: float = 2000.0
    T: float = 0.25e-3
    rho_target: float = 0.5
    d: float = 1.0
    iters: int = 4

    def __post_init__(self):
        for name in ("v", "T", "d"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val) and val > 0):
                raise InputError(f"RefreshRule.{name} must be a positive number, got {val!r}")
        if not self.v * self.T >= 1e-9:  # K = r / (v T) must stay a number
            raise InputError(f"the step per interval v T = {self.v * self.T:g} mm is below 1e-9 mm: "
                             "give a larger speed or sensor interval")
        if not (isinstance(self.rho_target, (int, float)) and 0 < self.rho_target < 1):
            raise InputError(f"RefreshRule.rho_target must lie in (0, 1), got {self.rho_target!r}")
        object.__setattr__(self, "iters", count("RefreshRule.iters", self.iters, minimum=1))

    @property
    def step(self) -> float:
        """``v T``, mm: how far an attachment point moves in one interval."""
        return self.v * self.T

    def k_of(self, r: float) -> int:
        """``K = floor(r / (v T))`` (0 for a radius below one step or not finite)."""
        return int(math.floor(r / self.step)) if math.isfinite(r) and r > 0 else 0

    def as_dict(self) -> dict:
        return {"v_mm_s": self.v, "T_s": self.T, "rho_target": self.rho_target, "d_mm": self.d,
                "iters": self.iters, "step_mm": self.step,
                "per_interval_factor": self.rho_target ** self.iters,
                "time_constant_s": -self.T / (self.iters * math.log(self.rho_target))}


@dataclasses.dataclass(frozen=True)
class WorkspaceRefresh:
    """Result of :func:`workspace_refresh` (host floats and NumPy arrays).

    Attributes:
        k_workspace: the certified workspace-wide ``K``: for every nominal pose of the
            workspace, the route's rate at radius ``K v T`` is at most ``ρ*``.
        r_star_mm: the radius certified at every nominal (``>= K v T``).
        tightest_pose: ``(n,)`` chart pose, the centre of the cell where the certificate binds
            (smallest certified radius); tightest_coordinates: its map coordinates.
        k_upper: the smallest pointwise ``K`` at any evaluated cell centre or corner of the
            box: the true workspace minimum lies in ``[k_workspace, k_upper]``; upper_pose
            its nominal.
        exact: ``k_workspace == k_upper``.
        route: ``"lemma"`` (the stylus's Lemmas) or ``"lipschitz"`` (generic constants).
        cells, evaluations: final cells and cells evaluated in all.
        centres, half_widths: ``(cells, k)`` map-coordinate boxes of the final cells;
        k_cells: ``(cells,)`` their certified ``K``; k_points: ``(cells,)`` the pointwise
            ``K`` at their centres; h_mm: ``(cells,)`` their metric radii.
    """

    k_workspace: int
    r_star_mm: float
    tightest_pose: np.ndarray
    tightest_coordinates: np.ndarray
    k_upper: int
    upper_pose: np.ndarray
    exact: bool
    route: str
    cells: int
    evaluations: int
    centres: np.ndarray
    half_widths: np.ndarray
    k_cells: np.ndarray
    k_points: np.ndarray
    h_mm: np.ndarray


# --- the stylus's route: Lemma constants over a cell (vectorised) ---------------------------


def _lemma_rate(sig, l0, L, r, d):
    """The Theorem's rate at ``α = 1`` from Lemma 1 and Lemma 2 with the constants ``σ(J0^-1) = sig``
    ``(B,)`` and nominal rod lengths ``l0 (B, 5)`` (``docs/theory.md#stylus-lemmas``), radius ``r (B,)``."""
    rr = r[:, None]
    gamma = jnp.sqrt(jnp.sum(4.0 / (2.0 * l0 - rr) ** 2, axis=-1) + 8.0 / L**2)
    quarter = 1.0 / (4.0 * (l0 - rr) ** 2)
    worst = jnp.maximum(jnp.sum(quarter[:, :2], axis=-1), jnp.sum(quarter[:, 2:], axis=-1))
    return sig * (gamma * r + d * jnp.sqrt(worst + 1.0 / L**2))


def _largest_radius(rate, r_max, rho_target):
    """Largest ``r`` in ``[0, r_max)`` with ``rate(r) <= ρ*`` by bisection (``rate`` increasing),
    ``0`` where even ``rate(0)`` exceeds it; elementwise over ``(B,)``."""
    lo, hi = jnp.zeros_like(r_max), r_max

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        ok = rate(mid) <= rho_target
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, BISECTIONS, body, (lo, hi))
    return jnp.where(rate(jnp.zeros_like(r_max)) <= rho_target, lo, 0.0)


@jax.jit
def _stylus_cells(geometry, coords, half, rho_target, d):
    """Per cell (map coordinates ``coords (B, 5)``, half-widths ``half (B, 5)``, mm and deg):
    the radius certified at every nominal of the cell, the pointwise ``r*`` at its centre,
    and its metric radius ``h``, all mm."""
    L = geometry.stylus_length
    c = geometry.poses_from_coordinates(coords)
    jinv = jnp.linalg.inv(geometry.jacobian(c))
    sig = jnp.linalg.svd(jinv, compute_uv=False)[:, 0]
    l_c = geometry.lengths(c)[:, 1:]
    h = geometry.workspace_cell_radius(coords, half)
    a_w = jnp.linalg.norm(jnp.deg2rad(half[:, 3:]), axis=-1)
    # η >= σ(E(x0; c)) = σ(J(c)^-1 (J(c) - J(x0))), rows split as in the certified covering: the
    # stylus row [u, -u] changes by √2 |Δw| <= √2 |a_w|, a rod row (a unit vector whose argument
    # moves by <= h) by <= 2h / (2 l_i(c) - h).
    c1 = jnp.linalg.norm(jinv[:, :, 0], axis=-1)
    c_rods = jnp.linalg.svd(jinv[:, :, 1:], compute_uv=False)[:, 0]
    rods = jnp.sqrt(jnp.sum((2.0 * h[:, None] / jnp.maximum(2.0 * l_c - h[:, None], 1e-300)) ** 2, axis=-1))
    eta = c1 * math.sqrt(2.0) * a_w + c_rods * rods
    sig_bar = jnp.where(eta < 1.0, sig / jnp.where(eta < 1.0, 1.0 - eta, 1.0), jnp.inf)
    l_lo = l_c - h[:, None]
    ok = (eta < 1.0) & jnp.all(l_lo > 0, axis=-1)
    r_cell = _largest_radius(lambda r: _lemma_rate(sig_bar, l_lo, L, r, d), jnp.maximum(jnp.min(l_lo, axis=-1), 0.0),
                             rho_target)
    r_point = _largest_radius(lambda r: _lemma_rate(sig, l_c, L, r, d), jnp.min(l_c, axis=-1), rho_target)
    return jnp.where(ok, r_cell, 0.0), r_point, h


def _evaluate_lemma(geometry, rule, coords, half):
    args = (jnp.asarray(rule.rho_target, jnp.float64), jnp.asarray(rule.d, jnp.float64))
    return _padded(lambda g, c, a: _stylus_cells(g, c, a, *args), geometry, coords, half,
                   size=CHUNK if len(coords) > 256 else 256)  # two batch shapes, two compilations


# --- the generic route: Lipschitz constants over a cell (host side) ------------------------


@jax.jit
def _generic_centres(mechanism, coords, half):
    """``σ(W J(c)^{-1})`` and the metric radius ``h`` of each cell, and its chart centre."""
    c = mechanism.poses_from_coordinates(coords)
    return _bounds.sigma_weighted_jinv(mechanism, c), mechanism.workspace_cell_radius(coords, half), c


def largest_k(ok, known: int, guess: int, cap: int = 1 << 20) -> int:
    """The largest ``K >= 0`` with ``ok(K)`` (``ok`` decreasing in ``K``), given ``known``, a
    value known to be ok (or ``-1``), and a ``guess``: galloping from the guess, then
    bisection. ``0`` when nothing is ok."""
    lo = known
    k = max(guess, lo + 1)
    if k > cap:
        return max(lo, 0)
    if ok(k):
        lo, step = k, 1
        while True:
            k = lo + step
            if k > cap:
                return lo
            if not ok(k):
                hi = k
                break
            lo, step = k, 2 * step
    else:
        hi = k
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return max(lo, 0)


def _generic_rate(mechanism, centre, sig, h, lam, d):
    """``r -> ρ`` bounding the generic rate at every nominal within metric radius ``h`` of
    ``centre`` (``docs/workspace.md#cell-constants``), or ``None`` where ``η >= 1``:
    ``σ̄ = σ_c / (1 - σ_c H_W(c, h) h)``, ``ρ(r) = σ̄ H_W(c, r + h) r + σ̄ (d/2) Λ_W H_W(c, r + Λ_W d + h)``."""
    H = functools.partial(_bounds.jacobian_lipschitz, mechanism, nominal=centre, weighted=True)
    eta = sig * H(h) * h if h > 0 else 0.0
    if not eta < 1.0:
        return None
    sb = sig / (1.0 - eta)
    return lambda r: sb * H(r + h) * r + sb * 0.5 * d * lam * H(r + lam * d + h)


def _padded(fn, mechanism, *arrays, size=256):
    """``fn(mechanism, *arrays)`` over fixed-size batches of the arrays' first axis, the last
    batch padded by repeating the last row (one compilation per size), as float64 NumPy."""
    n = arrays[0].shape[0]
    pad = (-n) % size
    arrays = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in arrays]
    outs = [fn(mechanism, *(jnp.asarray(a[i:i + size]) for a in arrays)) for i in range(0, n + pad, size)]
    return [np.concatenate([np.asarray(o[k], np.float64) for o in outs])[:n] for k in range(len(outs[0]))]


def _evaluate_lipschitz(mechanism, rule, coords, half, known, guess):
    """Certified and pointwise ``K`` of each cell, host side; ``known``/``guess`` seed the searches."""
    sig, h, centres = _padded(_generic_centres, mechanism, coords, half)
    lam = _bounds.metric_lipschitz(mechanism, weighted=True)
    k_cell, k_point = np.zeros(len(coords), np.int64), np.zeros(len(coords), np.int64)
    step, target = rule.step, rule.rho_target
    for i in range(len(coords)):
        point = _generic_rate(mechanism, centres[i], sig[i], 0.0, lam, rule.d)
        k_point[i] = largest_k(lambda k: point(k * step) <= target, -1, int(guess[i]))
        rate = _generic_rate(mechanism, centres[i], sig[i], float(h[i]), lam, rule.d)
        if rate is None:
            k_cell[i] = max(int(known[i]), 0)
            continue
        k_cell[i] = largest_k(lambda k: rate(k * step) <= target, int(known[i]), min(int(k_point[i]), int(known[i]) + 1),
                              cap=int(k_point[i]))
    return k_cell, k_point, h


def _radius_between(rate, lo, hi, target, tol=1e-6):
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rate(mid) <= target else (lo, mid)
    return lo


# --- the covering of the workspace ---------------------------------------------------------


@jax.jit
def _halving_axes(mechanism, coords, half):
    return (nb.halving_axis(mechanism.workspace_cell_radius, coords, half)[1],)


def _split_axis(mechanism, coords, half):
    """Per cell, the map axis whose halving shrinks the metric radius most
    (:func:`hapjax.theory._numerical_bounds.halving_axis`)."""
    (axis,) = _padded(_halving_axes, mechanism, coords, half, size=CHUNK if len(coords) > 256 else 256)
    return axis.astype(np.int64)


def workspace_refresh(mechanism, workspace=None, rule: RefreshRule = RefreshRule(), *, route: str | None = None,
                      budget: int | None = None, initial: int = 2) -> WorkspaceRefresh:
    """The certified workspace-wide refresh interval ``K_ws`` (``docs/workspace.md``).

    For every nominal pose ``x0`` whose map coordinates lie in ``workspace`` (a box of the
    mechanism's map coordinates; default ``mechanism.default_workspace()``, the box about its
    nominal), the route's rate at radius ``K_ws v T`` is at most ``ρ*``: refreshing the
    Jacobian at least every ``K_ws`` intervals keeps the Theorem's guarantee wherever it is
    refreshed.

    The box starts as ``initial`` cells per axis; each cell's constants bound those of every
    nominal in it (module docstring), giving a certified ``K`` per cell. While budget remains
    and the smallest cell ``K`` is below the smallest pointwise ``K`` at any evaluated centre,
    every binding cell is halved along the axis that shrinks its metric radius most.

    Args:
        mechanism: any mechanism with ``workspace_cell_radius``.
        workspace: a box of map coordinates (``Workspace`` for the stylus, ``Box`` otherwise).
        rule: ``v``, ``T``, ``ρ*``, ``d``.
        route: ``"lemma"`` (stylus only, its Lemma constants; the default there) or
            ``"lipschitz"`` (every mechanism's generic constants, the stylus's included; the
            default otherwise).
        budget: most cell evaluations (default :data:`DEFAULT_BUDGET` of the route).
        initial: cells per map axis to start from.

    Returns:
        A :class:`WorkspaceRefresh`.
    """
    from ..design import _placement as pl

    workspace = pl.check_workspace(workspace, mechanism)
    lemma = _bounds.has_lemma_constants(mechanism)
    route = route or ("lemma" if lemma else "lipschitz")
    if route not in DEFAULT_BUDGET:
        raise InputError(f"route must be 'lemma' or 'lipschitz', got {route!r}")
    if route == "lemma" and not lemma:
        raise InputError(f"route='lemma' needs the paper's Lemma constants, which the {_bounds.mechanism_name(mechanism)} "
                         "mechanism does not have; use route='lipschitz'")
    budget = DEFAULT_BUDGET[route] if budget is None else budget
    budget = count("budget", budget, minimum=1)
    if isinstance(initial, bool) or not isinstance(initial, numbers.Integral) or not 1 <= initial <= 64:
        raise InputError(f"initial must be a number of cells per axis in [1, 64], got {initial!r}")
    m = mechanism.astype(jnp.float64)
    lo, hi = (np.asarray(a, np.float64) for a in pl._box(workspace))
    k = lo.size
    if initial**k > budget:
        raise InputError(f"the first grid ({initial}^{k} = {initial**k} cells) exceeds the budget of {budget} cell evaluations")
    axes = [lo[j] + (np.arange(initial) + 0.5) / initial * (hi[j] - lo[j]) for j in range(k)]
    coords = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, k)
    half = np.broadcast_to((hi - lo) / (2.0 * initial), coords.shape).copy()

    def evaluate(c, a, known, guess):
        if route == "lemma":
            r_cell, r_point, h = _evaluate_lemma(m, rule, c, a)
            kc = np.array([rule.k_of(r) for r in r_cell], np.int64)
            return np.maximum(kc, known), np.array([rule.k_of(r) for r in r_point], np.int64), h, r_cell
        kc, kp, h = _evaluate_lipschitz(m, rule, c, a, known, guess)
        return kc, kp, h, kc * rule.step

    n0 = len(coords)
    kc, kp, h, rc = evaluate(coords, half, np.full(n0, -1), np.full(n0, 1))
    evaluations = n0
    # The box's corners are nominals too: their pointwise K sharpens the upper estimate.
    corners = lo + (hi - lo) * ((np.arange(2**k)[:, None] >> np.arange(k)) & 1)
    _, k_corner, _, _ = evaluate(corners, np.zeros_like(corners), np.full(len(corners), -1),
                                 np.full(len(corners), int(kp.min())))
    while True:
        k_ws, k_up = int(kc.min()), min(int(kp.min()), int(k_corner.min()))
        binding = np.flatnonzero(kc == k_ws)
        binding = binding[np.argsort(rc[binding], kind="stable")][: (budget - evaluations) // 2]
        if k_ws >= k_up or len(binding) == 0:
            break
        rest = np.setdiff1d(np.arange(len(coords)), binding)
        c_child, a_child = nb.halve(coords[binding], half[binding], _split_axis(m, coords[binding], half[binding]))
        parent = np.concatenate([binding, binding])
        new = evaluate(c_child, a_child, kc[parent], kp[parent])
        evaluations += len(c_child)
        coords, half = np.concatenate([coords[rest], c_child]), np.concatenate([half[rest], a_child])
        kc, kp, h, rc = (np.concatenate([v[rest], w]) for v, w in zip((kc, kp, h, rc), new))
    k_ws = int(kc.min())
    binding = np.flatnonzero(kc == k_ws)
    if route == "lipschitz":  # the binding cells' certified radii, between K v T and (K + 1) v T
        sig, hh, centres = _padded(_generic_centres, m, coords[binding], half[binding])
        lam = _bounds.metric_lipschitz(m, weighted=True)
        for j, i in enumerate(binding):
            rate = _generic_rate(m, centres[j], sig[j], float(hh[j]), lam, rule.d)
            ok = rate is not None and rate(k_ws * rule.step) <= rule.rho_target
            rc[i] = _radius_between(rate, k_ws * rule.step, (k_ws + 1) * rule.step, rule.rho_target) if ok else 0.0
    tight = binding[int(np.argmin(rc[binding]))]
    probes, k_probes = np.concatenate([coords, corners]), np.concatenate([kp, k_corner])
    up = int(np.argmin(k_probes))
    poses = np.asarray(m.poses_from_coordinates(jnp.asarray(np.stack([coords[tight], probes[up]]))), np.float64)
    return WorkspaceRefresh(
        k_workspace=k_ws, r_star_mm=float(rc[tight]), tightest_pose=poses[0], tightest_coordinates=coords[tight].copy(),
        k_upper=int(k_probes[up]), upper_pose=poses[1], exact=bool(k_ws == int(k_probes[up])), route=route,
        cells=int(len(coords)), evaluations=int(evaluations), centres=coords, half_widths=half, k_cells=kc,
        k_points=kp, h_mm=h,
    )


# --- the certified covering's rule at given nominals -----------------------------------------


def k_certified(mechanism, nominal, rule: RefreshRule = RefreshRule(), *, budget: int = 16384,
                known: int | None = None) -> tuple[int, int]:
    """``(K(x0), K_cert(x0))`` at one nominal pose: the pointwise rule from the route's
    constants (Lemmas or generic Lipschitz) and from the certified covering
    (:func:`hapjax.bounds.rho_certified` at ``budget`` cell evaluations): the largest ``K``
    whose radius ``K v T`` has a certified rate ``<= ρ*``. ``K_cert >= K`` (the covering is
    never above the closed-form ``δ``); searched upward from ``K`` (``known`` if given)."""
    from ..design import _design

    x0 = np.asarray(nominal, np.float64)
    if known is None:
        known = _design.r_star_and_k(mechanism, nominal=x0, rho_target=rule.rho_target, d=rule.d,
                                     step_mm=rule.step)[1] or 0
    k = known

    def ok(kk):
        if kk == 0:
            return True
        try:
            return nb.rho_certified(mechanism, kk * rule.step, rule.d, budget=budget, nominal=x0) <= rule.rho_target
        except ValueError:  # beyond the bounds' assumptions (radius too large)
            return False

    return int(k), largest_k(ok, int(k), 2 * int(k) + 1, cap=1 << 16)


# --- the command's result ----------------------------------------------------------------------


def projected_minimum(result: WorkspaceRefresh, i: int, j: int, edges_i, edges_j, values=None) -> np.ndarray:
    """``(len(edges_i) - 1, len(edges_j) - 1)``: at each pixel centre ``(u, v)`` of map axes
    ``i, j``, the smallest certified ``K`` over the cells whose box contains it on those two
    axes, i.e. a certified ``K`` for every nominal of the workspace with those two coordinates
    (smallest over the others). ``values``: per-cell values to project instead (for instance
    ``result.k_points``)."""
    values = result.k_cells if values is None else np.asarray(values)
    ui, uj = 0.5 * (edges_i[1:] + edges_i[:-1]), 0.5 * (edges_j[1:] + edges_j[:-1])
    out = np.full((len(ui), len(uj)), np.iinfo(np.int64).max, np.int64)
    lo, hi = result.centres - result.half_widths, result.centres + result.half_widths
    tol = 1e-9 * np.maximum(np.abs(lo) + np.abs(hi), 1.0)
    ai0 = np.searchsorted(ui, lo[:, i] - tol[:, i], "left")
    ai1 = np.searchsorted(ui, hi[:, i] + tol[:, i], "right")
    aj0 = np.searchsorted(uj, lo[:, j] - tol[:, j], "left")
    aj1 = np.searchsorted(uj, hi[:, j] + tol[:, j], "right")
    for c in range(len(values)):
        out[ai0[c]:ai1[c], aj0[c]:aj1[c]] = np.minimum(out[ai0[c]:ai1[c], aj0[c]:aj1[c]], values[c])
    return out


def certify(mechanism, workspace=None, rule: RefreshRule = RefreshRule(), *, budget: int | None = None,
            cert_grid: int = 5, cert_budget: int = 16384, axes=None, pixels: int = 48) -> dict:
    """Everything ``hapjax certify`` reports (``docs/workspace.md#command``): the certified
    workspace-wide rule (:func:`workspace_refresh`), the rules at the geometry's nominal
    (``K`` of the Lemmas or the generic constants, ``K_cert`` of the certified covering), the
    covering's ``K_cert`` on a ``cert_grid``² grid of nominals over two map ``axes`` (the other
    coordinates at the nominal's, clipped into the workspace) and the certified ``K`` projected
    onto those axes (:func:`projected_minimum`, ``pixels``² pixels). Returns
    ``{"json": {...}, "refresh": WorkspaceRefresh, ...arrays for the figures}``."""
    from ..design import _design
    from ..design import _placement as pl

    t0 = time.perf_counter()
    workspace = pl.check_workspace(workspace, mechanism)
    names, units = tuple(mechanism.workspace_axes), tuple(mechanism.workspace_units)
    axes = tuple(mechanism.default_map_axes) if axes is None else tuple(axes)
    i, j = names.index(axes[0]), names.index(axes[1])
    ws = workspace_refresh(mechanism, workspace, rule, budget=budget)
    t_ws = time.perf_counter() - t0
    lo, hi = (np.asarray(a, np.float64) for a in pl._box(workspace))
    x0 = np.asarray(mechanism.nominal, np.float64)
    m64 = mechanism.astype(jnp.float64)
    u0 = np.asarray(m64.coordinates(jnp.asarray(x0)), np.float64)
    inside = bool(np.all(u0 >= lo - 1e-9) and np.all(u0 <= hi + 1e-9))
    r_nom, k_nom = _design.r_star_and_k(mechanism, nominal=x0, rho_target=rule.rho_target, d=rule.d,
                                        step_mm=rule.step)
    k_nom, k_cert_nom = k_certified(mechanism, x0, rule, budget=cert_budget, known=k_nom or 0)
    # K_cert on a grid of nominals (cell centres of a cert_grid² grid over the two axes).
    gi = lo[i] + (np.arange(cert_grid) + 0.5) / cert_grid * (hi[i] - lo[i])
    gj = lo[j] + (np.arange(cert_grid) + 0.5) / cert_grid * (hi[j] - lo[j])
    base = np.clip(u0, lo, hi)
    grid_k, grid_kc = np.zeros((cert_grid, cert_grid), np.int64), np.zeros((cert_grid, cert_grid), np.int64)
    for a, va in enumerate(gi):
        for b, vb in enumerate(gj):
            u = base.copy()
            u[i], u[j] = va, vb
            pose = np.asarray(m64.poses_from_coordinates(jnp.asarray(u)), np.float64)
            grid_k[a, b], grid_kc[a, b] = k_certified(mechanism, pose, rule, budget=cert_budget)
    t_grid = time.perf_counter() - t0 - t_ws
    ei, ej = np.linspace(lo[i], hi[i], pixels + 1), np.linspace(lo[j], hi[j], pixels + 1)
    proj = projected_minimum(ws, i, j, ei, ej)
    proj_points = projected_minimum(ws, i, j, ei, ej, ws.k_points)
    a, b = np.unravel_index(int(np.argmin(grid_kc)), grid_kc.shape)
    out = {
        "mechanism": mechanism.name,
        "workspace": {"axes": list(names), "units": list(units), "lower": lo.tolist(), "upper": hi.tolist(),
                      "nominal_coordinates": u0.tolist(), "nominal_inside": inside},
        "rule": rule.as_dict(),
        "route": ws.route,
        "K_workspace": ws.k_workspace,
        "r_star_workspace_mm": ws.r_star_mm,
        # What the schedule costs a real-time loop: one Jacobian factorisation every K_ws intervals.
        "inversions_per_s": 1.0 / (ws.k_workspace * rule.T) if ws.k_workspace > 0 else None,
        "jinv_bytes_float32": 4 * mechanism.n * mechanism.n,
        "tightest_nominal_pose": ws.tightest_pose.tolist(),
        "tightest_nominal_coordinates": ws.tightest_coordinates.tolist(),
        "K_upper": ws.k_upper,
        "K_upper_pose": ws.upper_pose.tolist(),
        "exact": ws.exact,
        "cells": ws.cells,
        "evaluations": ws.evaluations,
        "budget": budget if budget is not None else DEFAULT_BUDGET[ws.route],
        "h_mm": {"min": float(ws.h_mm.min()), "max": float(ws.h_mm.max())},
        "K_at_nominal": k_nom,
        "r_star_at_nominal_mm": float(r_nom),
        "rule_at_nominal": _design.rule_name(mechanism),
        "K_cert_at_nominal": k_cert_nom,
        "cert_budget": cert_budget,
        "K_cert_grid": {"axes": list(axes), "coordinates": [gi.tolist(), gj.tolist()],
                        "other_coordinates": base.tolist(), "K": grid_k.tolist(), "K_cert": grid_kc.tolist(),
                        "K_cert_min": int(grid_kc.min()), "K_cert_min_coordinates": [float(gi[a]), float(gj[b])]},
        "projected": {"axes": list(axes), "edges": [ei.tolist(), ej.tolist()], "K_min": proj.tolist(),
                      "K_point_min": proj_points.tolist()},
        "seconds": {"workspace": t_ws, "K_cert_grid": t_grid},
    }
    return {"json": out, "refresh": ws, "grid": (gi, gj, grid_kc), "projected": (ei, ej, proj, proj_points), "axes": axes,
            "units": (units[i], units[j])}


def format_certify(res: dict) -> str:
    """The command's summary as text."""
    rule = res["rule"]
    names = res["workspace"]["axes"]
    coords = ", ".join(f"{n} {v:.4g}" for n, v in zip(names, res["tightest_nominal_coordinates"]))
    consts = "the stylus's Lemma constants" if res["route"] == "lemma" else "the generic Lipschitz constants"
    lines = [
        f"{res['mechanism']}: v = {rule['v_mm_s']:g} mm/s, T = {rule['T_s']:g} s (vT = {rule['step_mm']:g} mm), "
        f"rho* = {rule['rho_target']:g}, d = {rule['d_mm']:g} mm, N = {rule['iters']}"
        + ("" if math.isclose(rule["d_mm"], 2.0 * rule["step_mm"], rel_tol=1e-9) else
           f" (d as given: the paper's rule d = 2 v T would be {2.0 * rule['step_mm']:g} mm)"),
        f"certified workspace-wide K = {res['K_workspace']} (r* >= {res['r_star_workspace_mm']:.4g} mm at every nominal, "
        f"{consts}; {res['cells']} cells, {res['evaluations']} evaluated)",
        *([f"  refreshing every {res['K_workspace']} intervals costs {res['inversions_per_s']:.0f} Jacobian inversions/s "
           f"and one {res['jinv_bytes_float32']}-byte float32 J0^-1"] if res["inversions_per_s"] else []),
        f"  binds at the nominal ({coords})" if res["K_workspace"] > 0 else
        f"  no interval is certified at every nominal with this budget: the cells' metric radii are still "
        f"{res['h_mm']['min']:.3g}-{res['h_mm']['max']:.3g} mm (certify a smaller box with --bounds, or raise "
        f"--budget); the weakest "
        f"cell is at ({coords})",
        f"  smallest pointwise K at a cell centre or corner: {res['K_upper']} "
        + ("(the certificate is exact)" if res["exact"] else "(the workspace minimum lies between the two)"),
        f"at the geometry's nominal: K = {res['K_at_nominal']} (r* = {res['r_star_at_nominal_mm']:.4g} mm"
        f"{'' if res.get('rule_at_nominal', 'Lemmas 1, 2') == 'Lemmas 1, 2' else ', the generic Lipschitz rule'}), "
        f"K_cert = {res['K_cert_at_nominal']} (certified covering)",
        f"K_cert on the {len(res['K_cert_grid']['K_cert'])}^2 grid of {', '.join(res['K_cert_grid']['axes'])}: "
        f"smallest {res['K_cert_grid']['K_cert_min']} (certified at those nominals, not between them)",
    ]
    return "\n".join(lines)


def tracking_check(mechanism, k: int, key, workspace=None, *, starts: int = 16, per_start: int = 4,
                   duration: float = 0.25, iters: int = 4, motion=None, start_fraction: float = 0.5) -> dict:
    """The refresh rule against the tracking simulation (``docs/workspace.md#tracking``): smooth
    random trajectories (:func:`hapjax.theory._tracking.random_trajectories`, attachment points
    at most ``v`` fast) from ``starts`` nominals uniform in the central ``start_fraction`` of
    each axis of the workspace box, ``per_start``
    each, for ``duration`` seconds; the Jacobian is taken at each start and re-taken from the
    estimate every ``k`` intervals (:func:`hapjax.theory._tracking.simulate_tracking`,
    ``policy="refresh"``). A trajectory counts until its true pose first leaves the workspace
    (the rule says nothing about refreshes outside it; what follows cannot change the
    intervals before).

    Returns ``{"ratio_max"}``, the largest measured per-step ratio ``|e_{k+1}|/|e_k|`` over the
    counted intervals (``inf`` if an iterate was not finite there), ``"counted"`` steps,
    ``"inside_fraction"`` of the intervals counted, and ``"largest_distance_mm"`` of a true pose
    from the pose where its Jacobian was taken."""
    from ..design import _placement as pl
    from ..theory import _tracking

    from .._checks import positive, prng_key

    k = count("k (intervals)", k, minimum=1)
    starts, per_start = count("starts", starts, minimum=1), count("per_start", per_start, minimum=1)
    iters = count("iters", iters, minimum=1)
    duration = positive("duration", duration, unit=" (s)")
    prng_key(key)
    motion = motion or _tracking.MotionSettings()
    workspace = pl.check_workspace(workspace, mechanism)
    lo, hi = (np.asarray(a, np.float64) for a in pl._box(workspace))
    steps = max(1, int(round(duration / motion.T)))
    if not 0 < start_fraction <= 1:
        raise InputError(f"start_fraction must lie in (0, 1], got {start_fraction!r}")
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * start_fraction
    u0 = mid + half * np.asarray(jax.random.uniform(jax.random.fold_in(key, 0), (starts, lo.size), jnp.float64, -1.0, 1.0))
    x0 = np.asarray(mechanism.astype(jnp.float64).poses_from_coordinates(jnp.asarray(u0)), np.float64)
    worst, counted, dist, finite, kept = 0.0, 0, 0.0, True, 0
    for s in range(starts):
        m = dataclasses.replace(mechanism, nominal=jnp.asarray(x0[s]))
        traj = _tracking.random_trajectories(jax.random.fold_in(key, 1 + 2 * s), m, per_start, steps, motion)
        run = _tracking.simulate_tracking(m, traj, jax.random.fold_in(key, 2 + 2 * s), policy="refresh", iters=iters,
                                          refresh=k)
        u = np.asarray(m.astype(jnp.float64).coordinates(jnp.asarray(traj[1:], jnp.float64)))
        alive = np.cumprod(np.all((u >= lo) & (u <= hi), axis=-1), axis=0).astype(bool)  # (steps, n)
        if not alive.any():
            continue
        kept += int(alive.sum())
        finite &= bool(run.finite[alive].all())
        worst = max(worst, float(run.ratio_max[alive].max()))
        counted += int(run.counted[alive].sum())
        dist = max(dist, float(run.nominal_distance[alive].max()))
    return {"k": k, "ratio_max": worst if finite else math.inf, "counted": counted, "trajectories": starts * per_start,
            "intervals": steps, "inside_fraction": kept / (starts * per_start * steps), "largest_distance_mm": dist}
