"""Heatmaps of a convergence map (matplotlib, imported only when they are drawn).

One PNG per quantity: worst-case ``ρ̂``, median ``ρ̂``, divergence fraction and, for
mechanisms with the paper's Lemma constants, the guaranteed rate ``ρ_analytic``; on each,
the cells where the guarantee holds for every sample (``ρ_analytic < 1``) are outlined, and
the rate panels mark the contours ``ρ̂ = 1`` (convergence) and ``ρ̂ = ρ*``. 1-axis maps are
drawn as step curves with that region shaded. Empty cells are left blank.
"""

from __future__ import annotations

import os

import numpy as np

from .. import _files
from ..mechanisms._workspace import WORKSPACE_AXES, WORKSPACE_UNITS
from ..plots._plots import pyplot

#: (file stem, statistic, title, log colour scale, colour-bar label)
PANELS = (
    ("rho_worst", "rho_max", "worst-case measured rate ρ̂ (max per cell)", True,
     "worst measured contraction factor per step"),
    ("rho_median", "rho_median", "median measured rate ρ̂ (upper bin edge)", True,
     "median measured contraction factor per step"),
    ("divergent_fraction", "divergent_fraction", "fraction of divergent samples", False,
     "share of samples whose error grew"),
    ("rho_guaranteed", "rho_analytic_max", "guaranteed rate ρ_analytic (max per cell)", True,
     "the Theorem's guaranteed factor (worst per cell)"),
)
#: The target rate drawn as a contour on the rate panels.
RHO_TARGET = 0.5
#: Guaranteed rates above this (and inf: no formula) are drawn at this value.
RATE_CAP = 10.0


def _label(axis: str, units: dict | None) -> str:
    if units and axis in units:
        return f"{axis} ({units[axis]})"
    if axis in WORKSPACE_AXES:
        return f"{axis} ({WORKSPACE_UNITS[WORKSPACE_AXES.index(axis)]})"
    return axis


def write_heatmaps(stats: dict, edges: list, axes: tuple, outdir: str, subtitle: str, units: dict | None = None,
                   rho_target: float = RHO_TARGET) -> list[str]:
    """Write the PNGs of :data:`PANELS` for a 1- or 2-axis map into ``outdir``.

    Args:
        stats: per-cell statistics (:func:`hapjax.maps._aggregate.statistics`), cells flattened
            with the last axis fastest.
        edges: one edge array per axis.
        axes: the axis names.
        subtitle: a second title line (geometry, workspace, sample counts).
        units: axis name -> unit (the mechanism's ``workspace_units``); default the stylus's.
        rho_target: the ``ρ*`` whose contour the rate panels draw beside ``ρ̂ = 1``.

    Returns:
        The paths written.
    """
    plt = pyplot()
    from matplotlib.colors import LogNorm, Normalize

    shape = tuple(len(e) - 1 for e in edges)
    count = stats["count"].reshape(shape)
    holds = ((stats["rho_analytic_max"] < 1) & (stats["count"] > 0)).reshape(shape)
    paths = []
    for stem, key, title, log, cbar in PANELS:
        if key == "rho_analytic_max" and not np.any(np.isfinite(stats[key])):
            continue  # no Lemma constants for this mechanism: no guaranteed rate to draw
        v = np.minimum(stats[key].astype(np.float64), RATE_CAP).reshape(shape)
        masked = np.ma.masked_where((count == 0) | (log & (v <= 0)), v)
        fig, ax = plt.subplots(figsize=(6.4, 5.0), constrained_layout=True)
        if len(shape) == 1:
            centres = 0.5 * (edges[0][1:] + edges[0][:-1])
            ax.step(centres, masked, where="mid")
            for lo, hi, h in zip(edges[0][:-1], edges[0][1:], holds):
                if h:
                    ax.axvspan(lo, hi, color="tab:green", alpha=0.15, lw=0)
            ax.set_xlabel(_label(axes[0], units))
            ax.set_ylabel(cbar)
            if key in ("rho_max", "rho_median"):
                ax.axhline(1.0, color="black", lw=1, ls="--", label="ρ̂ = 1")
                ax.axhline(rho_target, color="tab:orange", lw=1, ls=":", label=f"ρ̂ = ρ* = {rho_target:g}")
                ax.legend(fontsize=7)
            if log and masked.count():
                ax.set_yscale("log")
        else:
            finite = masked.compressed()
            if log and finite.size:
                norm = LogNorm(vmin=max(finite.min(), 1e-6), vmax=max(finite.max(), finite.min() * 1.01))
            else:
                norm = Normalize(vmin=0.0, vmax=max(1.0, finite.max() if finite.size else 1.0) if not log else 1.0)
            mesh = ax.pcolormesh(edges[0], edges[1], masked.T, norm=norm, cmap="viridis", shading="flat")
            fig.colorbar(mesh, ax=ax, label=cbar + (f" (capped at {RATE_CAP:g})" if key == "rho_analytic_max" else ""))
            if key in ("rho_max", "rho_median") and masked.count() > 1 and min(shape) > 1:
                cx, cy = (0.5 * (e[1:] + e[:-1]) for e in edges)
                filled = np.ma.filled(masked, np.nan).T
                for level, colour in ((1.0, "black"), (rho_target, "tab:orange")):
                    if np.nanmin(filled) < level < np.nanmax(filled):
                        ax.contour(cx, cy, filled, levels=[level], colors=colour, linewidths=1.0, linestyles="--")
            if holds.any():
                cx, cy = (0.5 * (e[1:] + e[:-1]) for e in edges)
                ax.contour(cx, cy, holds.T.astype(float), levels=[0.5], colors="red", linewidths=1.5)
            ax.set_xlabel(_label(axes[0], units))
            ax.set_ylabel(_label(axes[1], units))
        if not np.any(np.isfinite(stats["rho_analytic_max"])):
            note = "no Lemma constants for this mechanism: no analytic guarantee"
        elif holds.any():
            note = "red: guarantee ρ_analytic < 1 holds"
        else:
            note = "the guarantee (ρ_analytic < 1) holds in no cell"
        if key in ("rho_max", "rho_median"):
            note += f"; dashed: ρ̂ = 1 (black), ρ̂ = {rho_target:g} (orange)"
        ax.set_title("\n".join([title, *(part.strip() for part in subtitle.split(";")), note]), fontsize=8)
        path = os.path.join(outdir, f"{stem}.png")
        try:
            with _files.staged(path, ".png") as tmp:  # a unique temporary file, moved over ``path``
                fig.savefig(tmp, dpi=110)
        finally:
            plt.close(fig)
        paths.append(path)
    return paths
