"""``hapjax reproduce``: the paper's Section 3 for a geometry (MATH.md §5-7)."""

from __future__ import annotations

import argparse
import time

HELP = "reproduce the paper's Section 3: guaranteed, certified and measured rates; r* and K"
DESCRIPTION = (
    "Tabulate, against the ball radius r, the Theorem's guaranteed contraction rate (Lemmas 1 and 2), "
    "the certified and sampled numerical bounds and the measured worst and median rates; compute the "
    "design rule r*(rho*, d = 2vT), K = floor(r*/(vT)) and their certified versions. Writes "
    "DIR/reproduce.json and DIR/figure5.png. The default geometry is a reconstruction, not the paper's device."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="hapjax-out/reproduce", metavar="DIR", help="output folder (default: %(default)s)")
    parser.add_argument("--samples", type=int, default=4096, help="poses per radius for measured rates (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default: %(default)s)")
    parser.add_argument("--geometry", metavar="FILE.json", help="geometry JSON (default: the reconstructed default)")
    parser.add_argument("--v", type=float, default=2000.0, help="greatest end-point speed, mm/s (default: %(default)s)")
    parser.add_argument("--T", type=float, default=0.25e-3, help="sensor interval, s (default: %(default)s)")
    parser.add_argument("--d", type=float, default=None, help="initial error per interval, mm (default: 2 v T)")
    parser.add_argument("--rho-target", type=float, default=0.5, help="desired contraction rho* (default: %(default)s)")
    parser.add_argument("--iters", type=int, default=8, help="estimator iterations per run (default: %(default)s)")
    parser.add_argument("--radii", default=None, help="comma-separated radii in mm (default: 0.5 ... 40, 13 radii)")
    parser.add_argument("--cert-budget", type=int, default=None, help="cell evaluations per certified bound")
    parser.add_argument("--ascent-samples", type=int, default=16384,
                        help="random poses per radius for the sampled bound (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="print only the final table")


def run(args) -> int:
    from ..theory import _reproduce
    from ..mechanisms._io import load_geometry

    t0 = time.perf_counter()
    geometry = load_geometry(args.geometry) if args.geometry else None
    kw = {}
    if args.radii:
        try:
            kw["radii"] = tuple(float(r) for r in args.radii.split(","))
        except ValueError as err:
            raise ValueError(f"--radii must be comma-separated numbers, got {args.radii!r}") from err
    if args.cert_budget is not None:
        kw["cert_budget"] = args.cert_budget
    if args.ascent_samples < 1:
        raise ValueError(f"--ascent-samples must be positive, got {args.ascent_samples}")
    kw["sampled"] = (("samples", args.ascent_samples), ("starts", min(64, args.ascent_samples)), ("steps", 200))
    settings = _reproduce.ReproduceSettings(
        v=args.v, T=args.T, d=args.d, rho_target=args.rho_target, samples=args.samples,
        iters=args.iters, seed=args.seed, **kw,
    )

    def progress(row):
        if not args.quiet:
            print(f"  r = {row['r_mm']:g} mm done", flush=True)

    result = _reproduce.reproduce(geometry, settings, progress=progress)
    paths = _reproduce.write_outputs(result, args.out)
    print(_reproduce.format_table(result))
    print(f"\nwrote {paths['json']}")
    if paths["figure"] is None:
        print("matplotlib is not installed: figure5.png skipped")
    else:
        print(f"wrote {paths['figure']}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0
