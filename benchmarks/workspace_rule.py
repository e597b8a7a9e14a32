"""The workspace-wide refresh rule (docs/workspace.md): certified K_ws against the pointwise
upper estimate for each mechanism and workspace at a given budget, the tracking check on the
stylus's default workspace over three seeds, and the stylus geometry optimised for the rule
(``objective="k-workspace"``, three seeds): K_ws and the worst cond J before and after.

    python benchmarks/workspace_rule.py [--skip-geometry] [--out benchmarks/results/workspace_rule.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

CASES = (
    ("stylus", None, 1 << 17),
    ("stylus", {"x": (-10, 10), "y": (-10, 10), "z": (390, 410), "azimuth": (-10, 10), "elevation": (-10, 10)}, 4096),
    ("delta", None, 2048),
    ("delta", None, 16384),
    ("gough_stewart", {"x": (-5, 5), "y": (-5, 5), "z": (295, 305), "rx": (-2, 2), "ry": (-2, 2), "rz": (-2, 2)}, 2048),
    ("gough_stewart", None, 8192),
)
TRACK_K = (3, 5, 9, 29, 100)
SEEDS = (0, 1, 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "workspace_rule.json"))
    parser.add_argument("--skip-geometry", action="store_true", help="skip the geometry optimisation (minutes)")
    args = parser.parse_args()
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import hapjax as hj
    from hapjax.cli._common import workspace_from_bounds
    from hapjax.design import _design as de
    from hapjax.theory import _tracking
    from hapjax.theory import _workspace_rule as wr

    load = os.getloadavg()
    cases = []
    for name, bounds, budget in CASES:
        m = hj.default_geometry(name)
        ws_box = workspace_from_bounds(m, list((bounds or {}).items()))
        wr.workspace_refresh(m, ws_box, budget=64)  # compile
        t = time.perf_counter()
        ws = wr.workspace_refresh(m, ws_box, budget=budget)
        seconds = time.perf_counter() - t
        k_nom = de.r_star_and_k(m)[1]
        row = {"mechanism": name, "workspace": [list(map(float, ws_box.lower)), list(map(float, ws_box.upper))],
               "budget": budget, "evaluations": ws.evaluations, "cells": ws.cells, "seconds": seconds,
               "K_at_nominal": k_nom, "K_workspace": ws.k_workspace, "K_upper": ws.k_upper, "exact": ws.exact,
               "r_star_workspace_mm": ws.r_star_mm, "h_min_mm": float(ws.h_mm.min()),
               "tightest_coordinates": ws.tightest_coordinates.tolist()}
        print(json.dumps(row), flush=True)
        cases.append(row)
    g = hj.default_geometry()
    motion = _tracking.MotionSettings(amplitude=20.0, angle=0.3)
    track = []
    for k in TRACK_K:
        for seed in SEEDS:
            r = wr.tracking_check(g, k, jax.random.key(seed), motion=motion, starts=16, per_start=4, duration=0.5)
            row = {"K": k, "seed": seed, **r}
            print(json.dumps(row), flush=True)
            track.append(row)
    geometry = []
    if not args.skip_geometry:
        from hapjax.design import _geometry_opt as go

        for seed in SEEDS:
            t = time.perf_counter()
            res = go.optimize_geometry(jax.random.key(seed), g, None, go.GeometryConstraints(),
                                       go.GeometrySettings(objective="k-workspace"))
            seconds = time.perf_counter() - t
            wb, wa = wr.workspace_refresh(res.start), wr.workspace_refresh(res.geometry)
            row = {"seed": seed, "seconds": seconds, "max_condition": res.limits["max_condition"],
                   "worst_cond_j": [res.figures["before"]["worst_cond_j"], res.figures["after"]["worst_cond_j"]],
                   "worst_sigma_e_dense": [res.figures["before"]["worst_sigma_e"], res.figures["after"]["worst_sigma_e"]],
                   "dense_samples": res.figures["after"]["samples"],
                   "K_at_nominal": [de.r_star_and_k(res.start)[1], de.r_star_and_k(res.geometry)[1]],
                   "K_workspace": [wb.k_workspace, wa.k_workspace], "K_upper": [wb.k_upper, wa.k_upper],
                   "active_constraints": res.active, "base_points_mm": np.asarray(res.geometry.base_points).tolist()}
            print(json.dumps(row), flush=True)
            geometry.append(row)
    out = {"machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
                       "load_average_start": load, "load_average_end": os.getloadavg()},
           "jax": jax.__version__, "cases": cases,
           "tracking": {"motion": {"amplitude_mm": 20.0, "angle_rad": 0.3, "v_mm_s": motion.v, "T_s": motion.T},
                        "starts": 16, "per_start": 4, "duration_s": 0.5, "start_fraction": 0.5, "runs": track},
           "geometry_k_workspace": geometry}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
