"""``hapjax track``: real-time tracking simulation under each Jacobian policy (docs/theory.md#refresh).

Defaults come from :class:`hapjax.theory._tracking.TrackSettings` and ``MotionSettings``.
"""

from __future__ import annotations

import argparse
import time

from .._errors import InputError
from ._common import (RECONSTRUCTION_NOTE, add_output_arguments, check_range, claim_output, check_output, count,
                      elapsed, field_default, load_geometry, print_dry_run, real, settings_fingerprint)

HELP = "simulate real-time tracking: fixed, refreshed (K, K_cert) and Newton Jacobians"
DESCRIPTION = (
    "Simulate smooth random trajectories of the mechanism (attachment-point speed <= v), sample its actuator "
    "coordinates every T "
    "(optionally noisy and quantised), run N estimator iterations per sample from the last estimate, and "
    "compare Jacobian policies: the fixed nominal, refreshed every K (Lemmas) or K_cert (certified) "
    "intervals, and full Newton. Writes DIR/track.json and DIR/track.png. " + RECONSTRUCTION_NOTE
)
OUTPUTS = ("track.json", "track.png")
#: Largest trajectories x intervals (the trajectories are held in memory, 48 bytes each).
MAX_TRAJECTORY_STEPS = 5 * 10**7
MAX_CERT_BUDGET = 2**24


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..theory._tracking import MotionSettings, TrackSettings

    d = lambda name: field_default(TrackSettings, name)  # noqa: E731
    m = lambda name: field_default(MotionSettings, name)  # noqa: E731
    parser.add_argument("--trajectories", type=count, default=d("trajectories"), help="number of trajectories")
    parser.add_argument("--duration", type=real, default=d("duration"), help="simulated time, s")
    parser.add_argument("--iters", type=count, default=d("iters"), help="estimator iterations per interval")
    parser.add_argument("--noise", type=real, default=d("noise"),
                        help="actuator noise standard deviation, in actuator units (mm for rods, rad for the delta's "
                             "motors)")
    parser.add_argument("--quantisation", type=real, default=d("quantisation"),
                        help="actuator quantisation step, in actuator units (0: none)")
    parser.add_argument("--seed", type=count, default=d("seed"), help="PRNG seed")
    add_output_arguments(parser, "hapjax-out/track")
    parser.add_argument("--geometry", metavar="FILE.json", help="geometry JSON (default: the reconstructed default)")
    parser.add_argument("--v", type=real, default=m("v"), help="greatest end-point speed, mm/s")
    parser.add_argument("--T", type=real, default=m("T"), help="sensor interval, s")
    parser.add_argument("--rho-target", type=real, default=d("rho_target"), help="rho* of the design rule")
    parser.add_argument("--cert-budget", type=count, default=d("cert_budget"), help="cell evaluations per certified bound")


def _plan(args):
    """Geometry and settings, every check done (nothing computed)."""
    from ..mechanisms._io import default_geometry
    from ..theory import _tracking

    geometry = load_geometry(args.geometry)
    check_range("--seed", args.seed, 0, 2**63 - 1)
    check_range("--cert-budget", args.cert_budget, 1, MAX_CERT_BUDGET)
    from ._common import in_options

    with in_options({"MotionSettings.v": "--v", "MotionSettings.T": "--T"}):
        motion = _tracking.MotionSettings(v=args.v, T=args.T)
    settings = _tracking.TrackSettings(
        trajectories=args.trajectories, duration=args.duration, iters=args.iters, noise=args.noise,
        quantisation=args.quantisation, rho_target=args.rho_target, seed=args.seed, motion=motion,
        cert_budget=args.cert_budget,
    )
    check_range("--iters", args.iters, 1, 10_000)
    intervals = args.duration / args.T
    if not intervals * settings.trajectories <= MAX_TRAJECTORY_STEPS:
        raise InputError(f"{settings.trajectories:,} trajectories x {intervals:.3g} intervals (--duration / --T) is "
                         f"more than {MAX_TRAJECTORY_STEPS:.0e}: use fewer --trajectories or a shorter --duration")
    size = settings.trajectories * settings.steps
    if size > MAX_TRAJECTORY_STEPS:
        raise InputError(f"{settings.trajectories:,} trajectories x {settings.steps:,} intervals is more than "
                         f"{MAX_TRAJECTORY_STEPS:.0e}: use fewer --trajectories or a shorter --duration")
    _tracking.check_settings(geometry if args.geometry else default_geometry(), settings)
    return geometry, settings


def run(args) -> int:
    from ..mechanisms._io import geometry_to_dict
    from ..plots import _plot_theory
    from ..theory import _reproduce
    from ..theory import _tracking

    t0 = time.perf_counter()
    geometry, settings = _plan(args)
    fp = settings_fingerprint("track", geometry=geometry_to_dict(geometry), settings=settings)
    if getattr(args, "dry_run", False):
        check_output(args, "track", OUTPUTS, fp)
        return print_dry_run("track", [f"{settings.trajectories} trajectories x {settings.steps} intervals, "
                                       f"{settings.iters} iterations each; writes {', '.join(OUTPUTS)} in {args.out}"])
    with claim_output(args, "track", OUTPUTS, fp) as folder:
        folder.mark(fingerprint=fp, complete=False)
        with elapsed("hapjax track"):
            result = _tracking.track(geometry, settings)
        path = folder.write_json("track.json", _reproduce.to_json(result))
        print(_tracking.format_table(result))
        print(f"\nwrote {path}")
        with folder.stage("track.png") as tmp:
            drawn = _plot_theory.plot_tracking(result, tmp)
        print(f"wrote {folder.join('track.png')}" if drawn else "matplotlib is not installed: track.png skipped")
        folder.mark(complete=True)
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0
