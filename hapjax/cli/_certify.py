"""``hapjax certify``: the Jacobian-refresh interval certified over the whole workspace
(docs/workspace.md).

Writes ``DIR/certify.json`` and two heatmaps: the certified ``K`` of the covering's cells
(smallest over the other map coordinates) and the certified covering's ``K_cert`` on a grid
of nominals.
"""

from __future__ import annotations

import argparse
import math
import time

from .._errors import InputError
from ._common import (RECONSTRUCTION_NOTE, add_output_arguments, add_workspace_bounds, check_output, check_range,
                      claim_output, count, elapsed, function_default, load_geometry, print_dry_run, real, settings_fingerprint, workspace_from_bounds)

HELP = "certify the Jacobian-refresh interval K over the whole workspace"
DESCRIPTION = (
    "The paper's rule K = floor(r*/(vT)) holds at one nominal pose; a device refreshes its Jacobian wherever "
    "it is. This command certifies a K that holds for every nominal pose of the workspace (a covering of the "
    "workspace by cells, each bounding the Theorem's constants at every nominal in it), reports the pose where "
    "it binds, the existing rules at the geometry's nominal, and the certified covering's K_cert on a grid of "
    "nominals. Writes DIR/certify.json, DIR/certify_k_workspace.png and DIR/certify_k_cert.png. " + RECONSTRUCTION_NOTE
)
OUTPUTS = ("certify.json", "certify_k_workspace.png", "certify_k_cert.png")
MAX_BUDGET = 1 << 22
#: Default greatest attachment-point speed, m/s.
SPEED_M_S = 2.0
MAX_CERT_GRID = 15
PIXELS = 48


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--geometry", metavar="FILE.json", help="mechanism JSON (default: the reconstructed stylus)")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--speed-m-s", type=real, default=None,
                       help=f"greatest attachment-point speed v, m/s (default: {SPEED_M_S:g})")
    speed.add_argument("--v", type=real, default=None, metavar="MM_S",
                       help="the same speed in mm/s, as reproduce and track take it")
    parser.add_argument("--interval-s", "--T", type=real, default=0.25e-3, dest="interval_s",
                        help="sensor interval T, s")
    parser.add_argument("--rho-target", type=real, default=0.5, help="guaranteed contraction per iteration rho*")
    parser.add_argument("--d-mm", "--d", type=real, default=1.0, dest="d_mm",
                        help="initial error bound d of each interval, mm, taken as given: it does not follow the "
                             "speed (the paper's rule d = 2 v T is 1 mm at the default v and T)")
    parser.add_argument("--iters", type=count, default=4, help="estimator iterations per interval N (reported "
                                                               "per-interval factor and time constant)")
    add_workspace_bounds(parser)
    parser.add_argument("--budget", type=count, default=None,
                        help="cell evaluations of the workspace covering (default: 131072 for the stylus's Lemma "
                             "constants, 2048 for the generic Lipschitz constants)")
    parser.add_argument("--cert-grid", type=count, default=5, help="nominals per heatmap axis for K_cert")
    parser.add_argument("--cert-budget", type=count, default=16384, help="cell evaluations per certified bound")
    parser.add_argument("--axes", default=None, metavar="A,B",
                        help="the two map coordinates of the heatmaps (default: the mechanism's first two)")
    add_output_arguments(parser, "hapjax-out/certify")


def _plan(args):
    """Geometry, workspace, rule and heatmap axes, every check done (nothing computed)."""
    from ..theory._workspace_rule import RefreshRule

    geometry = load_geometry(args.geometry)
    workspace = workspace_from_bounds(geometry, args.bounds)
    if args.v is not None:
        speed, v_mm_s = ("--v", args.v), args.v
    else:
        speed = ("--speed-m-s", SPEED_M_S if args.speed_m_s is None else args.speed_m_s)
        v_mm_s = 1000.0 * speed[1]
    for option, value in (speed, ("--interval-s", args.interval_s), ("--d-mm", args.d_mm)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{option} must be a positive number, got {value!r}")
    if not 0 < args.rho_target < 1:
        raise InputError(f"--rho-target must lie in (0, 1), got {args.rho_target!r}")
    check_range("--iters", args.iters, 1, 10_000)
    if args.budget is not None:
        check_range("--budget", args.budget, 1, MAX_BUDGET)
        from ..theory._workspace_rule import workspace_refresh

        first = function_default(workspace_refresh, "initial") ** len(geometry.workspace_axes)
        if args.budget < first:
            raise InputError(f"--budget {args.budget} is below the first grid of the {geometry.name} workspace "
                             f"({first} cells): give at least {first}")
    check_range("--cert-grid", args.cert_grid, 1, MAX_CERT_GRID)
    check_range("--cert-budget", args.cert_budget, 1, MAX_BUDGET)
    from ..theory._numerical_bounds import check_budget

    check_budget(geometry, args.cert_budget, "--cert-budget")
    names = tuple(geometry.workspace_axes)
    axes = tuple(geometry.default_map_axes) if args.axes is None else tuple(a.strip() for a in args.axes.split(","))
    if len(axes) != 2 or len(set(axes)) != 2 or any(a not in names for a in axes):
        raise InputError(f"--axes must name two different map coordinates of the {geometry.name} mechanism "
                         f"({', '.join(names)}), got {args.axes!r}")
    rule = RefreshRule(v=v_mm_s, T=args.interval_s, rho_target=args.rho_target, d=args.d_mm, iters=args.iters)
    return geometry, workspace, rule, axes


def run(args) -> int:
    from ..mechanisms._io import geometry_to_dict
    from ..theory import _workspace_rule as wr

    t0 = time.perf_counter()
    geometry, workspace, rule, axes = _plan(args)
    settings = dict(rule=rule.as_dict(), workspace=[list(map(float, workspace.lower)), list(map(float, workspace.upper))],
                    budget=args.budget, cert_grid=args.cert_grid, cert_budget=args.cert_budget, axes=axes)
    fp = settings_fingerprint("certify", geometry=geometry_to_dict(geometry), settings=settings)
    if getattr(args, "dry_run", False):
        check_output(args, "certify", OUTPUTS, fp)
        paper_d = 2.0 * rule.step  # the paper's d = 2 v T
        given = "" if math.isclose(rule.d, paper_d, rel_tol=1e-9) else f" (as given; 2 v T = {paper_d:g} mm)"
        return print_dry_run("certify", [
            f"{geometry.name}: workspace-wide K over {', '.join(geometry.workspace_axes)} with v = {rule.v:g} mm/s, "
            f"T = {rule.T:g} s, rho* = {rule.rho_target:g}, d = {rule.d:g} mm{given}; K_cert on a {args.cert_grid}x"
            f"{args.cert_grid} grid of {', '.join(axes)}; writes {', '.join(OUTPUTS)} in {args.out}"])
    with claim_output(args, "certify", OUTPUTS, fp) as folder:
        folder.mark(fingerprint=fp, complete=False)
        with elapsed("hapjax certify"):
            result = wr.certify(geometry, workspace, rule, budget=args.budget, cert_grid=args.cert_grid,
                                cert_budget=args.cert_budget, axes=axes, pixels=PIXELS)
        path = folder.write_json("certify.json", result["json"])
        print(wr.format_certify(result["json"]))
        print(f"\nwrote {path}")
        from ..plots import _plot_certify

        for name, draw in (("certify_k_workspace.png", _plot_certify.plot_k_workspace),
                           ("certify_k_cert.png", _plot_certify.plot_k_cert)):
            with folder.stage(name) as tmp:
                drawn = draw(result, tmp)
            print(f"wrote {folder.join(name)}" if drawn else f"matplotlib is not installed: {name} skipped")
        folder.mark(complete=True)
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0
