"""Figures of ``hapjax reproduce`` (rates against radius) and ``hapjax track`` (error against
time). matplotlib is optional: without it the functions return ``False`` and draw nothing."""

from __future__ import annotations

from ..plots._plots import pyplot as _pyplot


def _title_geometry(result: dict) -> str:
    """Which geometry: only the default stylus is a reconstruction of the paper's device."""
    name, default = result.get("mechanism", "stylus"), result.get("geometry_is_default")
    if name == "stylus":
        return "reconstructed default geometry (not the paper's device)" if default else "user geometry"
    return f"{'default' if default else 'user'} {name} geometry"


def rate_labels(result: dict) -> dict:
    """Legend and axis words of :func:`plot_rates`: the Lemmas' rate and ``r*`` for a
    mechanism with Lemma constants (the stylus), else the generic Lipschitz ones."""
    if result.get("has_lemma_constants", True):
        return {"line": "guaranteed ρ = δ + ε (Lemmas 1, 2)", "r_star": "r*",
                "x": "ball radius r (mm): both end points within r of the nominal"}
    return {"line": "generic ρ_lip = δ_lip + ε_lip (Lipschitz constants)", "r_star": "r*_lip",
            "x": "ball radius r (mm): every attachment point within r of the nominal's"}


def plot_rates(result: dict, path: str) -> bool:
    """Guaranteed (Lemmas), certified and sampled rates as lines, measured worst and median
    ``ρ̂`` as points, against ``r`` on log-log axes, with ``ρ*``, ``r*`` and ``r*_cert``."""
    plt = _pyplot()
    if plt is None:
        return False
    rows = result["rows"]
    r = [row["r_mm"] for row in rows]
    words = rate_labels(result)
    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=120)
    ax.plot(r, [row["rho_analytic"] for row in rows], "-", color="C0", lw=2, label=words["line"])
    ax.plot(r, [row["rho_certified"] for row in rows], "--", color="C1", lw=2, label="certified ρ_cert = δ_cert + ε")
    ax.plot(r, [row["rho_sampled"] for row in rows], ":", color="C2", lw=2, label="sampled δ_num + ε (lower estimate)")

    def points(key):
        pts = [(row["r_mm"], row[key]) for row in rows if row.get(key)]
        return [p[0] for p in pts], [p[1] for p in pts]

    ax.plot(*points("rho_empirical_max"), "v", color="C3", ms=7, label="measured worst ρ̂ (max over runs)")
    ax.plot(*points("rho_empirical_median"), "o", color="C4", ms=5, label="measured median ρ̂")
    ax.axhline(result["rho_target"], color="0.4", lw=1)
    ax.axhline(1.0, color="0.7", lw=1, ls="-.")
    ax.axvline(result["r_star_mm"], color="C0", lw=1, alpha=0.6)
    ax.axvline(result["r_star_certified_mm"], color="C1", lw=1, alpha=0.6)
    top = ax.get_xaxis_transform()  # x in data, y in axes fraction
    ax.text(result["r_star_mm"], 0.97, f" {words['r_star']} = {result['r_star_mm']:.3g} mm", transform=top, fontsize=8,
            color="C0", va="top")
    ax.text(result["r_star_certified_mm"], 0.90, f" r*_cert = {result['r_star_certified_mm']:.3g} mm", transform=top,
            fontsize=8, color="C1", va="top")
    ax.text(0.01, result["rho_target"], f"ρ* = {result['rho_target']:g}", transform=ax.get_yaxis_transform(),
            fontsize=8, color="0.3", va="bottom")  # x in axes fraction, y in data
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(words["x"])
    ax.set_ylabel("contraction per iteration (dimensionless)")
    ax.set_title(
        f"Convergence rate vs radius, d = {result['d_mm']:g} mm, ρ* = {result['rho_target']:g}\n{_title_geometry(result)}",
        fontsize=10,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def plot_tracking(result: dict, path: str) -> bool:
    """Tracking error against time for each Jacobian policy (max over trajectories), log scale."""
    plt = _pyplot()
    if plt is None:
        return False
    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    for i, (name, pol) in enumerate(result["policies"].items()):
        series = pol["error_max_series_mm"]
        t = [k * result["T_s"] * 1e3 for k in range(1, len(series) + 1)]
        vals = [v if v is not None and v > 0 else None for v in series]
        ax.plot(t, [v if v is not None else float("nan") for v in vals], lw=1.2, color=f"C{i}", label=name)
    ax.set_yscale("log")
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("tracking error |x̂ − x| (mm)\nend of interval, max over trajectories")
    ax.set_title(f"Real-time tracking, v = {result['v_mm_per_s']:g} mm/s, T = {result['T_s'] * 1e3:g} ms, "
                 f"N = {result['iters']}\n{_title_geometry(result)}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True
