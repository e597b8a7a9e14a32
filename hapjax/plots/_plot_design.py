"""Figures of the design commands: optimisation history and before/after comparisons.

matplotlib is optional: every function returns ``None`` (after printing a notice) when it is
missing, and the path written otherwise.
"""

from __future__ import annotations

import os

from ..plots._plots import pyplot


def _pyplot():
    plt = pyplot()
    if plt is None:
        print("matplotlib is not installed: skipping the figures (pip install 'hapjax[plot]')")
    return plt


def plot_history(history: dict, path: str | os.PathLike, title: str = "optimisation history"):
    """``history``: ``{run label: {"loss": [...], "worst": [...], ...}}`` (per step) -> a PNG."""
    plt = _pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, h in history.items():
        if not isinstance(h, dict) or "loss" not in h:
            continue
        (line,) = ax.plot(h["loss"], lw=1.2, label=f"{label}: smooth objective")
        if "worst" in h:
            ax.plot(h["worst"], lw=0.6, alpha=0.5, color=line.get_color(), label=f"{label}: batch worst case")
    ax.set_xlabel("step")
    ax.set_ylabel("objective")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_comparison(results: dict, path: str | os.PathLike, title: str, rho_target: float = 0.5):
    """``results``: ``{label: evaluate_nominals(...) dict}`` -> grouped bars of worst / p99 /
    median σ(E) and ρ̂ (held-out), with the target ρ* drawn on the ρ̂ panel."""
    plt = _pyplot()
    if plt is None:
        return None
    labels = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4 + 0.12 * len(labels)))
    for ax, key, name in ((axes[0], "sigma_e", "σ(E)"), (axes[1], "rho", "measured ρ̂")):
        for k, (stat, off) in enumerate((("worst", -0.27), ("p99", 0.0), ("median", 0.27))):
            vals = [min(results[lab][key][stat], 10.0) for lab in labels]
            ax.barh([i + off for i in range(len(labels))], vals, height=0.25, label=stat)
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(labels, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(f"{name} (held-out)")
        ax.grid(axis="x", alpha=0.3)
    axes[1].axvline(rho_target, color="k", ls="--", lw=0.8, label=f"ρ* = {rho_target}")
    axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_pareto(points: list, path: str | os.PathLike, title: str = "certified K_ws against cond J"):
    """``points``: :func:`hapjax.pareto_front`'s -> certified workspace-wide ``K`` against the
    worst ``cond J`` over the workspace, the Pareto points joined."""
    plt = _pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    groups = []  # points that coincide on the plot (same K, cond J within 2 %) share one label
    for p in sorted(points, key=lambda p: (-p["K_workspace"], p["worst_cond_j"])):
        g = groups[-1] if groups else None
        if g and g[0]["K_workspace"] == p["K_workspace"] and p["worst_cond_j"] <= 1.02 * g[0]["worst_cond_j"]:
            g.append(p)
        else:
            groups.append([p])
    for i, ps in enumerate(groups):
        cond, k = ps[0]["worst_cond_j"], ps[0]["K_workspace"]
        on = any(p["pareto"] for p in ps)
        ax.plot([p["worst_cond_j"] for p in ps], [k] * len(ps), "o" if on else "x", ms=7, color="C0" if on else "C3")
        limits = [p["max_condition"] for p in ps if p["max_condition"] is not None]
        text = ", ".join(p["label"] for p in ps if p["max_condition"] is None)
        if limits:
            text = (text + "; " if text else "") + "k-workspace, cond J limit " + ", ".join(f"{v:.3g}" for v in limits)
        ax.annotate(text, (cond, k), fontsize=7, xytext=(8, 6 if i % 2 == 0 else -10), textcoords="offset points")
    front = sorted((p for p in points if p["pareto"]), key=lambda p: p["worst_cond_j"])
    ax.plot([p["worst_cond_j"] for p in front], [p["K_workspace"] for p in front], "-", color="C0", lw=1)
    ax.set_xlabel("worst cond J over the workspace (dense check set)")
    ax.set_ylabel("certified workspace-wide K (intervals)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
