"""Figures of ``hapjax certify``: the certified workspace-wide ``K`` projected onto two map
axes, and the certified covering's ``K_cert`` on a grid of nominals.

matplotlib is optional: each function returns ``None`` when it is missing, the path otherwise.
"""

from __future__ import annotations

import os

import numpy as np

from ..plots._plots import pyplot


def _label(name, unit):
    return f"{name} ({unit})"


def _finish(fig, ax, path):
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def plot_k_workspace(result: dict, path: str | os.PathLike):
    """Two heatmaps over the two map axes, each the smallest over the other coordinates: the
    certified ``K`` of the covering's cells (the tightest nominal marked), and the pointwise
    ``K`` at the cells' centres (not certified between them)."""
    plt = pyplot()
    if plt is None:
        return None
    (ei, ej, proj, points), axes, units, res = result["projected"], result["axes"], result["units"], result["json"]
    names = res["workspace"]["axes"]
    i, j = names.index(axes[0]), names.index(axes[1])
    fig, panels = plt.subplots(1, 2, figsize=(11, 4.6))
    lo, hi = int(min(proj.min(), points.min())), int(max(proj.max(), points.max()))
    t, u0 = res["tightest_nominal_coordinates"], res["workspace"]["nominal_coordinates"]
    for ax, data, title in ((panels[0], proj, f"certified K over the cells: K_workspace = {res['K_workspace']}"),
                            (panels[1], points,
                             f"pointwise K at the cell centres (smallest with the corners: {res['K_upper']})")):
        im = ax.pcolormesh(ei, ej, data.T, cmap="viridis", shading="flat", vmin=lo, vmax=hi)
        ax.plot([t[i]], [t[j]], "rx", ms=10, mew=2, label=f"binds: K = {res['K_workspace']}")
        ax.plot([u0[i]], [u0[j]], "w+", ms=10, mew=2, label=f"nominal: K = {res['K_at_nominal']}")
        ax.set_xlabel(_label(axes[0], units[0]))
        ax.set_ylabel(_label(axes[1], units[1]))
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="lower left", framealpha=0.8)
    fig.colorbar(im, ax=panels, label="K, smallest over the other coordinates")
    fig.suptitle(f"{res['mechanism']}: Jacobian-refresh interval over the workspace ({res['route']} constants)",
                 fontsize=10)
    try:
        fig.savefig(path, dpi=120)
        return path
    finally:
        plt.close(fig)


def plot_k_cert(result: dict, path: str | os.PathLike):
    """Heatmap of ``K_cert`` (certified covering) at a grid of nominals, its smallest marked."""
    plt = pyplot()
    if plt is None:
        return None
    (gi, gj, kc), axes, units, res = result["grid"], result["axes"], result["units"], result["json"]
    fig, ax = plt.subplots(figsize=(6, 5))
    edges = [np.concatenate([[g[0] - 0.5 * (g[1] - g[0]) if len(g) > 1 else g[0] - 0.5],
                             0.5 * (g[1:] + g[:-1]),
                             [g[-1] + 0.5 * (g[-1] - g[-2]) if len(g) > 1 else g[0] + 0.5]]) for g in (gi, gj)]
    im = ax.pcolormesh(edges[0], edges[1], kc.T, cmap="viridis", shading="flat")
    fig.colorbar(im, ax=ax, label="K_cert at the nominal (certified covering)")
    for a in range(len(gi)):
        for b in range(len(gj)):
            ax.text(gi[a], gj[b], str(int(kc[a, b])), ha="center", va="center", fontsize=8, color="w")
    m = res["K_cert_grid"]["K_cert_min_coordinates"]
    ax.plot([m[0]], [m[1]], "rx", ms=12, mew=2, label=f"smallest: {res['K_cert_grid']['K_cert_min']}")
    ax.set_xlabel(_label(axes[0], units[0]))
    ax.set_ylabel(_label(axes[1], units[1]))
    ax.set_title(f"{res['mechanism']}: K_cert on a grid of nominals (other coordinates at the nominal's)", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    try:
        return _finish(fig, ax, path)
    finally:
        plt.close(fig)
