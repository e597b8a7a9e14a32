"""``hapjax reproduce``: the paper's Section 3 for a geometry (docs/theory.md#design-rules, docs/certified.md).

Defaults come from :class:`hapjax.theory._reproduce.ReproduceSettings`.
"""

from __future__ import annotations

import argparse
import time

from .._errors import InputError
from ._common import (RECONSTRUCTION_NOTE, add_output_arguments, check_output, check_range, claim_output, count,
                      field_default, fmt_numbers, load_geometry, numbers, print_dry_run, real, settings_fingerprint)

HELP = "reproduce the paper's Section 3: guaranteed, certified and measured rates; r* and K"
DESCRIPTION = (
    "Tabulate, against the ball radius r, the Theorem's guaranteed contraction rate (Lemmas 1 and 2), "
    "the certified and sampled numerical bounds and the measured worst and median rates; compute the "
    "design rule r*(rho*, d = 2vT), K = floor(r*/(vT)) and their certified versions. Writes "
    "DIR/reproduce.json and DIR/figure5.png. " + RECONSTRUCTION_NOTE
)
OUTPUTS = ("reproduce.json", "figure5.png")
MAX_SAMPLES = 2**22
MAX_RADII = 256
MAX_CERT_BUDGET = 2**24


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..theory._reproduce import ReproduceSettings

    d = lambda name: field_default(ReproduceSettings, name)  # noqa: E731
    add_output_arguments(parser, "hapjax-out/reproduce")
    parser.add_argument("--samples", type=count, default=d("samples"), help="poses per radius for measured rates")
    parser.add_argument("--seed", type=count, default=d("seed"), help="PRNG seed")
    parser.add_argument("--geometry", metavar="FILE.json", help="geometry JSON (default: the reconstructed default)")
    parser.add_argument("--v", type=real, default=d("v"), help="greatest end-point speed, mm/s")
    parser.add_argument("--T", type=real, default=d("T"), help="sensor interval, s")
    parser.add_argument("--d", type=real, default=d("d"), help="initial error per interval, mm (default: 2 v T)")
    parser.add_argument("--rho-target", type=real, default=d("rho_target"), help="desired contraction rho*")
    parser.add_argument("--iters", type=count, default=d("iters"), help="estimator iterations per run")
    parser.add_argument("--radii", type=numbers(None), default=None, metavar="R1,R2,...",
                        help=f"comma-separated radii in mm (default: {fmt_numbers(d('radii'))})")
    parser.add_argument("--cert-budget", type=count, default=d("cert_budget"), help="cell evaluations per certified bound")
    parser.add_argument("--ascent-samples", type=count, default=dict(d("sampled"))["samples"],
                        help="random poses per radius for the sampled bound")
    parser.add_argument("--quiet", action="store_true", help="print only the final table")


def _plan(args):
    from ..mechanisms._io import default_geometry
    from ..theory import _reproduce

    geometry = load_geometry(args.geometry)
    check_range("--samples", args.samples, 1, MAX_SAMPLES)
    check_range("--ascent-samples", args.ascent_samples, 1, MAX_SAMPLES)
    check_range("--cert-budget", args.cert_budget, 1, MAX_CERT_BUDGET)
    check_range("--iters", args.iters, 1, 10_000)
    check_range("--seed", args.seed, 0, 2**63 - 1)
    kw = {}
    if args.radii is not None:
        radii = args.radii if isinstance(args.radii, tuple) else numbers(None)(args.radii)
        if len(radii) > MAX_RADII:
            raise InputError(f"--radii lists {len(radii)} radii, more than {MAX_RADII}")
        kw["radii"] = radii
    sampled = dict(field_default(_reproduce.ReproduceSettings, "sampled"))
    sampled.update(samples=args.ascent_samples, starts=min(sampled["starts"], args.ascent_samples))
    settings = _reproduce.ReproduceSettings(
        v=args.v, T=args.T, d=args.d, rho_target=args.rho_target, samples=args.samples,
        iters=args.iters, seed=args.seed, cert_budget=args.cert_budget, sampled=tuple(sampled.items()), **kw,
    )
    if not 0 < settings.initial_error < 1e6:
        raise InputError(f"the initial error d = {settings.initial_error:g} mm (--d, or 2 --v --T) must be in (0, 1e6)")
    _reproduce.check_settings(geometry if args.geometry else default_geometry(), settings)
    return geometry, settings


def run(args) -> int:
    from tqdm import tqdm

    from ..mechanisms._io import default_geometry, geometry_to_dict
    from ..theory import _reproduce

    t0 = time.perf_counter()
    geometry, settings = _plan(args)
    fp = settings_fingerprint("reproduce", geometry=geometry_to_dict(geometry), settings=settings)
    if getattr(args, "dry_run", False):
        check_output(args, "reproduce", OUTPUTS, fp)
        return print_dry_run("reproduce", [f"{len(settings.radii)} radii, {settings.samples} poses each; writes "
                                           f"{', '.join(OUTPUTS)} in {args.out}"])
    with claim_output(args, "reproduce", OUTPUTS, fp) as folder:
        folder.mark(fingerprint=fp, complete=False)
        with tqdm(total=len(settings.radii), unit="radius", desc="hapjax reproduce", disable=True if args.quiet else None,
                  leave=False) as bar:
            def progress(row):
                bar.update(1)
                if not args.quiet and bar.disable:
                    print(f"  r = {row['r_mm']:g} mm done", flush=True)

            result = _reproduce.reproduce(geometry if args.geometry else default_geometry(), settings, progress=progress)
        json_path = folder.write_json("reproduce.json", _reproduce.to_json(result))
        with folder.stage("figure5.png") as tmp:
            drawn = _reproduce.plot_figure5(result, tmp)
        folder.mark(complete=True)
    print(_reproduce.format_table(result))
    print(f"\nwrote {json_path}")
    if drawn:
        print(f"wrote {folder.join('figure5.png')}")
    elif not _reproduce.plottable(result):
        print("figure5.png skipped: no rate is defined at these settings (see the notes in reproduce.json)")
    else:
        print("matplotlib is not installed: figure5.png skipped")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0
