"""``hapjax track``: real-time tracking simulation under each Jacobian policy (MATH.md §3, §5)."""

from __future__ import annotations

import argparse
import json
import os
import time

HELP = "simulate real-time tracking: fixed, refreshed (K, K_cert) and Newton Jacobians"
DESCRIPTION = (
    "Simulate smooth random stylus trajectories (end-point speed <= v), sample the rod lengths every T "
    "(optionally noisy and quantised), run N estimator iterations per sample from the last estimate, and "
    "compare Jacobian policies: the fixed nominal, refreshed every K (Lemmas) or K_cert (certified) "
    "intervals, and full Newton. Writes DIR/track.json and DIR/track.png."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trajectories", type=int, default=64, help="number of trajectories (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=0.1, help="simulated time, s (default: %(default)s)")
    parser.add_argument("--iters", type=int, default=4, help="estimator iterations per interval (default: %(default)s)")
    parser.add_argument("--noise", type=float, default=0.0, help="length noise standard deviation, mm (default: 0)")
    parser.add_argument("--quantisation", type=float, default=0.0, help="length quantisation step, mm (default: 0)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default: %(default)s)")
    parser.add_argument("--out", default="hapjax-out/track", metavar="DIR", help="output folder (default: %(default)s)")
    parser.add_argument("--geometry", metavar="FILE.json", help="geometry JSON (default: the reconstructed default)")
    parser.add_argument("--v", type=float, default=2000.0, help="greatest end-point speed, mm/s (default: %(default)s)")
    parser.add_argument("--T", type=float, default=0.25e-3, help="sensor interval, s (default: %(default)s)")
    parser.add_argument("--rho-target", type=float, default=0.5, help="rho* of the design rule (default: %(default)s)")
    parser.add_argument("--cert-budget", type=int, default=131072, help="cell evaluations per certified bound")


def run(args) -> int:
    from ..plots import _plot_theory
    from ..theory import _reproduce
    from ..theory import _tracking
    from ..mechanisms._io import default_geometry, load_geometry

    t0 = time.perf_counter()
    geometry = load_geometry(args.geometry) if args.geometry else default_geometry()
    motion = _tracking.MotionSettings(v=args.v, T=args.T)
    settings = _tracking.TrackSettings(
        trajectories=args.trajectories, duration=args.duration, iters=args.iters, noise=args.noise,
        quantisation=args.quantisation, rho_target=args.rho_target, seed=args.seed, motion=motion,
        cert_budget=args.cert_budget,
    )
    result = _tracking.track(geometry, settings)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "track.json")
    with open(path + ".tmp", "w") as fh:
        json.dump(_reproduce.to_json(result), fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(path + ".tmp", path)
    print(_tracking.format_table(result))
    print(f"\nwrote {path}")
    fig = os.path.join(args.out, "track.png")
    if _plot_theory.plot_tracking(result, fig):
        print(f"wrote {fig}")
    else:
        print("matplotlib is not installed: track.png skipped")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0
