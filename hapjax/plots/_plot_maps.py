"""Heatmaps of a convergence map (matplotlib, imported only when they are drawn).

One PNG per quantity: worst-case ``ρ̂``, median ``ρ̂``, divergence fraction and the
guaranteed rate ``ρ_analytic``; on each, the cells where the guarantee holds for every
sample (``ρ_analytic < 1``) are outlined. 1-axis maps are drawn as step curves with that
region shaded. Empty cells are left blank.
"""

from __future__ import annotations

import os

import numpy as np

from ..plots._plots import pyplot
from ..mechanisms._workspace import WORKSPACE_AXES, WORKSPACE_UNITS

#: (file stem, statistic, title, log colour scale)
PANELS = (
    ("rho_worst", "rho_max", "worst-case measured rate ρ̂ (max per cell)", True),
    ("rho_median", "rho_median", "median measured rate ρ̂ (upper bin edge)", True),
    ("divergent_fraction", "divergent_fraction", "fraction of divergent samples", False),
    ("rho_guaranteed", "rho_analytic_max", "guaranteed rate ρ_analytic (max per cell)", True),
)
#: Guaranteed rates above this (and inf: no formula) are drawn at this value.
RATE_CAP = 10.0


def _label(axis: str) -> str:
    return f"{axis} ({WORKSPACE_UNITS[WORKSPACE_AXES.index(axis)]})"


def write_heatmaps(stats: dict, edges: list, axes: tuple, outdir: str, subtitle: str) -> list[str]:
    """Write the PNGs of :data:`PANELS` for a 1- or 2-axis map into ``outdir``.

    Args:
        stats: per-cell statistics (:func:`hapjax.maps._aggregate.statistics`), cells flattened
            with the last axis fastest.
        edges: one edge array per axis.
        axes: the axis names.
        subtitle: a second title line (geometry, workspace, sample counts).

    Returns:
        The paths written.
    """
    plt = pyplot()
    from matplotlib.colors import LogNorm, Normalize

    shape = tuple(len(e) - 1 for e in edges)
    count = stats["count"].reshape(shape)
    holds = ((stats["rho_analytic_max"] < 1) & (stats["count"] > 0)).reshape(shape)
    paths = []
    for stem, key, title, log in PANELS:
        v = np.minimum(stats[key].astype(np.float64), RATE_CAP).reshape(shape)
        masked = np.ma.masked_where((count == 0) | (log & (v <= 0)), v)
        fig, ax = plt.subplots(figsize=(6.4, 5.0), constrained_layout=True)
        if len(shape) == 1:
            centres = 0.5 * (edges[0][1:] + edges[0][:-1])
            ax.step(centres, masked, where="mid")
            for lo, hi, h in zip(edges[0][:-1], edges[0][1:], holds):
                if h:
                    ax.axvspan(lo, hi, color="tab:green", alpha=0.15, lw=0)
            ax.set_xlabel(_label(axes[0]))
            ax.set_ylabel(key)
            if log and masked.count():
                ax.set_yscale("log")
        else:
            finite = masked.compressed()
            if log and finite.size:
                norm = LogNorm(vmin=max(finite.min(), 1e-6), vmax=max(finite.max(), finite.min() * 1.01))
            else:
                norm = Normalize(vmin=0.0, vmax=max(1.0, finite.max() if finite.size else 1.0) if not log else 1.0)
            mesh = ax.pcolormesh(edges[0], edges[1], masked.T, norm=norm, cmap="viridis", shading="flat")
            fig.colorbar(mesh, ax=ax, label=key + (f" (capped at {RATE_CAP:g})" if key == "rho_analytic_max" else ""))
            if holds.any():
                cx, cy = (0.5 * (e[1:] + e[:-1]) for e in edges)
                ax.contour(cx, cy, holds.T.astype(float), levels=[0.5], colors="red", linewidths=1.5)
            ax.set_xlabel(_label(axes[0]))
            ax.set_ylabel(_label(axes[1]))
        note = "red: guarantee ρ_analytic < 1 holds" if holds.any() else "the guarantee (ρ_analytic < 1) holds in no cell"
        ax.set_title("\n".join([title, *(part.strip() for part in subtitle.split(";")), note]), fontsize=8)
        path = os.path.join(outdir, f"{stem}.png")
        fig.savefig(f"{path}.tmp.png", dpi=110)
        plt.close(fig)
        os.replace(f"{path}.tmp.png", path)
        paths.append(path)
    return paths
