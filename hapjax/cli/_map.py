"""``hapjax map``: a workspace-wide convergence map, streamed, sharded and resumable.

Writes into ``--out`` (see :func:`hapjax.maps._run.run_map_to`): ``map.npz`` (per-cell
aggregates and axis edges, bit-identical for a seed whatever the chunk size or device
count; each array's meaning and unit in ``summary.json`` under ``"map_npz_arrays"``),
``summary.json`` (headline figures, speed, memory, arguments), one PNG per heatmap, and
``checkpoint.npz``. Defaults come from :class:`hapjax.maps._maps.MapSpec`.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

from .._errors import InputError
from ._common import (RECONSTRUCTION_NOTE, add_output_arguments, add_workspace_bounds, count, fmt_numbers, numbers,
                      print_dry_run, real, workspace_from_bounds)

HELP = "workspace-wide convergence map of the fixed-Jacobian estimator"
DESCRIPTION = (
    "Sample poses over a workspace, run the fixed-Jacobian estimator from E initial errors of "
    "size d per pose, and fold the measured contraction (ρ̂, geometric-mean rate, final error, "
    "status) and the Theorem's guaranteed rate into per-cell aggregates over 1-3 workspace axes. "
    "Streamed in chunks over all devices, checkpointed (also on Ctrl-C), resumable after a kill "
    "with the same arguments. " + RECONSTRUCTION_NOTE
)

#: Largest --block-size: a block's arrays are materialised at once.
MAX_BLOCK_SAMPLES = 2**22


def _outputs():
    from ..maps import _run

    return _run.OUTPUTS


@functools.lru_cache(maxsize=1)
def _default_workspace():
    # For the help texts: the default stylus unvalidated (validation compiles programs, about
    # 0.7 s at every start); runs validate the geometry they use.
    from ..mechanisms._stylus import hexagonal_geometry

    return hexagonal_geometry(validate=False).default_workspace()


def _add_workspace_arguments(p: argparse.ArgumentParser, spec) -> None:
    """The workspace options: the ball, or the stylus's box (default: the mechanism's
    default workspace about its nominal pose)."""
    ws = _default_workspace()
    about = "for the default geometry"
    p.add_argument("--workspace", choices=("default", "ball"), default="ball" if spec.kind == "ball" else "default",
                   help="default: the mechanism's box of map coordinates about its nominal (stylus: centres times "
                        "orientation ranges, docs/stylus.md#workspace-coordinates); ball: both end points within --r of the (first) nominal")
    p.add_argument("--r", type=real, default=spec.r, metavar="MM", help="ball radius, mm")
    p.add_argument("--centre", type=numbers(3), metavar="X,Y,Z",
                   help=f"stylus box centre, mm (default: the nominal's centre, {fmt_numbers(ws.centre)} {about})")
    p.add_argument("--half-widths", type=numbers(3), metavar="HX,HY,HZ",
                   help=f"stylus box half widths, mm (default: {fmt_numbers(ws.half_widths)})")
    p.add_argument("--azimuth", type=numbers(2), metavar="LO,HI",
                   help=f"stylus azimuth range, degrees (default: the nominal's ±30, {fmt_numbers(ws.azimuth_deg)} {about})")
    p.add_argument("--elevation", type=numbers(2), metavar="LO,HI",
                   help=f"stylus elevation range, degrees (default: the nominal's ±30, "
                        f"{fmt_numbers(ws.elevation_deg)} {about})")
    add_workspace_bounds(p)
    p.add_argument("--poses", choices=("random", "grid"), default=spec.poses,
                   help="uniform random poses or a regular grid (box only)")


def _workspace(args, geometry):
    """``(kind, workspace)`` from the workspace options (``None``: the mechanism's default)."""
    from ..mechanisms._workspace import Workspace

    box = {"centre": args.centre, "half_widths": args.half_widths, "azimuth_deg": args.azimuth,
           "elevation_deg": args.elevation}
    kind = "ball" if args.workspace == "ball" else "box"
    given = {k: v for k, v in box.items() if v is not None}
    if args.bounds:
        if kind == "ball":
            raise InputError("--bounds replaces a range of the box; it does not apply to --workspace ball")
        if given:
            raise InputError("give the box either by --bounds or by --centre/--half-widths/--azimuth/--elevation, "
                             "not both")
        return kind, workspace_from_bounds(geometry, args.bounds)
    if not given:
        return kind, None
    if kind == "ball":
        raise InputError("--centre/--half-widths/--azimuth/--elevation describe a box; they do not apply to --workspace ball")
    if geometry.name != "stylus":
        raise InputError(f"--centre/--half-widths/--azimuth/--elevation describe the stylus's box; the {geometry.name} "
                         "mechanism maps over its default workspace")
    base = geometry.default_workspace()
    ws = Workspace(**{k: given.get(k, getattr(base, k)) for k in box})
    if not all(abs(v) <= 1e6 for v in (*ws.lower, *ws.upper)):
        raise InputError("the box must lie within 1e6 mm of the origin: check --centre and --half-widths")
    return kind, ws


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..maps import _maps, _run

    spec = _maps.MapSpec()
    p.add_argument("--geometry", metavar="FILE.json", help="geometry JSON (default: the reconstructed default)")
    p.add_argument("--nominals", metavar="FILE.json",
                   help='nominal poses, [[n numbers], ...] or {"nominal_poses_mm": [[n numbers], ...]} (n = 6 for '
                        "the stylus); each pose uses the nearest, or the nominal of its cell when the file holds a "
                        '"table" (as hapjax optimize nominals writes it; a box map inside the table\'s box). '
                        "Default: the geometry's nominal")
    _add_workspace_arguments(p, spec)
    p.add_argument("--samples", type=count, default=spec.samples, metavar="N",
                   help="(pose, initial error) samples, rounded up to whole poses of E (+1 with --worst-direction) "
                        "samples each: --samples 3 runs 4 with E = 4; a grid takes round(poses^(1/m)) points on "
                        "each of its m axes")
    p.add_argument("--errors-per-pose", type=count, default=spec.errors_per_pose, metavar="E",
                   help="random initial errors per pose")
    p.add_argument("--worst-direction", action="store_true",
                   help="add the worst linear direction (top right singular vector of E(x)) as one more error per pose")
    p.add_argument("--d", type=real, default=spec.d, metavar="MM", help="initial error size, mm")
    p.add_argument("--iters", type=count, default=spec.iters, metavar="N", help="estimator iterations per sample")
    p.add_argument("--alpha", type=real, default=spec.alpha, help="step size α")
    tol, other = _maps.DEFAULT_TOL, _maps.DEFAULT_OTHER_POSE
    p.add_argument("--tol", type=real, default=None, metavar="MM",
                   help="error tolerance for OK and iterations-to-tol, mm; also the actuator residual of a settled "
                        f"estimate (default: {tol['float64']:g} in float64, {tol['float32']:g} in float32)")
    p.add_argument("--other-pose", type=real, default=None, metavar="MM",
                   help="final error above which a settled estimate counts as OTHER_POSE (converged to another "
                        f"assembly mode), mm (default: {other['float64']:g} in float64, {other['float32']:g} in float32)")
    p.add_argument("--axes", default=None,
                   help="1-3 map axes from the mechanism's coordinates (stylus: x,y,z,azimuth,elevation); "
                        "default: the mechanism's (stylus: azimuth,elevation; others: their first two)")
    p.add_argument("--bins", type=count, default=spec.bins, metavar="B", help="cells per map axis")
    p.add_argument("--chunk-size", type=count, default=_run.DEFAULT_CHUNK, metavar="C",
                   help="samples per chunk (progress and checkpoint unit), rounded up to whole blocks on every "
                        "device; does not change the result")
    p.add_argument("--seed", type=count, default=spec.seed, metavar="S", help="random seed")
    p.add_argument("--dtype", choices=("float64", "float32"), default=spec.dtype, help="precision")
    add_output_arguments(p, os.path.join("hapjax-out", "map"))
    p.add_argument("--no-plot", action="store_true", help="skip the PNG heatmaps")
    p.add_argument("--checkpoint-seconds", type=real, default=_run.DEFAULT_CHECKPOINT_SECONDS, metavar="S",
                   help="seconds between checkpoints")
    p.add_argument("--block-size", type=count, default=_maps.BLOCK_SAMPLES, help=argparse.SUPPRESS)


def _maybe_distributed() -> None:
    """``jax.distributed.initialize`` from ``HAPJAX_COORDINATOR`` (host:port),
    ``HAPJAX_NUM_PROCESSES`` and ``HAPJAX_PROCESS_ID`` when set. It must run before anything
    starts the JAX backend, the parser's defaults included: :func:`hapjax.cli.main` calls it
    first for a ``map`` that is not a dry run."""
    coord = os.environ.get("HAPJAX_COORDINATOR")
    if not coord:
        return
    import jax

    try:
        n, i = int(os.environ["HAPJAX_NUM_PROCESSES"]), int(os.environ["HAPJAX_PROCESS_ID"])
    except (KeyError, ValueError) as err:
        raise InputError("HAPJAX_COORDINATOR needs integer HAPJAX_NUM_PROCESSES and HAPJAX_PROCESS_ID") from err
    if not 0 <= i < n:
        raise InputError(f"HAPJAX_PROCESS_ID must be in 0..HAPJAX_NUM_PROCESSES-1, got {i} of {n}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coord, num_processes=n, process_id=i)


def _inputs(args):
    """Geometry, nominals, spec and whether the geometry is the reconstructed default."""
    from ..maps import _maps, _run
    from ..mechanisms._io import geometry_to_dict
    from ._common import in_options, load_geometry, load_nominals

    g = load_geometry(args.geometry)
    is_default = geometry_to_dict(g) == _run._default_dict(g.name)
    nominals, table = (None, None) if args.nominals is None else load_nominals(args.nominals, g)
    with in_options({"Workspace.centre": "--centre", "Workspace.half_widths": "--half-widths",
                     "Workspace.azimuth_deg": "--azimuth", "Workspace.elevation_deg": "--elevation"}):
        kind, ws = _workspace(args, g)
    with in_options({"errors_per_pose": "--errors-per-pose", "other_pose": "--other-pose"}):
        spec = _maps.MapSpec(
            workspace=ws, kind=kind, r=args.r, poses=args.poses,
            samples=args.samples, errors_per_pose=args.errors_per_pose, worst_direction=args.worst_direction,
            d=args.d, iters=args.iters, alpha=args.alpha, tol=args.tol, other_pose=args.other_pose,
            axes=None if args.axes is None else tuple(a.strip() for a in args.axes.split(",")), bins=args.bins,
            seed=args.seed, dtype=args.dtype, table=table,
        )
    return g, nominals, spec, is_default


def _check_run_options(args) -> None:
    if not args.checkpoint_seconds > 0:
        raise InputError(f"--checkpoint-seconds must be positive, got {args.checkpoint_seconds}")
    if args.chunk_size < 1:
        raise InputError(f"--chunk-size must be positive, got {args.chunk_size}")
    if not 1 <= args.block_size <= MAX_BLOCK_SAMPLES:
        raise InputError(f"--block-size must be in 1..{MAX_BLOCK_SAMPLES}, got {args.block_size}")


def _rounding_note(spec) -> str | None:
    if spec.n_samples == spec.samples:
        return None
    how = (f"a {'x'.join(map(str, spec.grid_shape()))} grid of poses" if spec.poses == "grid"
           else f"whole poses of {spec.per_pose} samples")
    return f"--samples {spec.samples:,} runs {spec.n_samples:,} ({how})"


def _g(v, spec: str = ".4g") -> str:
    """A summary figure (``None``: infinite or undefined)."""
    return "undefined" if v is None else format(v, spec)


def _arguments(args) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items() if not k.startswith("_")}


def run(args) -> int:
    from ..maps import _maps, _run

    _check_run_options(args)
    g, nominals, spec, is_default = _inputs(args)
    prob = _run.plan_map(spec, g, nominals)  # every check, nothing compiled
    spec = prob.spec
    note = _rounding_note(spec)
    if args.dry_run:
        state = _run.inspect_folder(args.out, spec, g, nominals, overwrite=args.overwrite)
        lines = [f"{spec.n_samples:,} samples ({spec.n_poses:,} poses of {spec.per_pose}) over {prob.cells:,} cells "
                 f"of {','.join(spec.axes)}; {'default' if is_default else 'user'} geometry, "
                 f"{prob.nominals.shape[0]} nominal(s)", f"{args.out}: {state}"]
        return print_dry_run("map", lines + ([note] if note else []))
    if note:
        print(f"hapjax map: {note}")
    try:
        result = _run.run_map_to(args.out, spec, g, nominals, checkpoint_every=args.checkpoint_seconds,
                                 overwrite=args.overwrite, progress=True, plots=not args.no_plot,
                                 chunk_size=args.chunk_size, block_samples=args.block_size,
                                 extra={"arguments": _arguments(args)})
    except _run.MapInterrupted as err:
        print(f"hapjax map: {err}", file=sys.stderr)
        return 128 + err.signum
    if result.already_complete:
        print(f"hapjax map: {args.out} is already complete for these arguments; nothing to do")
        return 0
    s = result.summary
    if not s:  # not the process that writes
        return 0
    print(f"hapjax map: {s['samples']:,} samples over {s['cells']} cells in {s['wall_s']:.1f} s "
          f"({_g(s['samples_per_s'], '.3g')} samples/s); rho_max {_g(s['rho_max'])}, median <= "
          f"{_g(s['rho_median'])}, p99 <= {_g(s['rho_p99'])}, divergent {_g(s['divergent_fraction'], '.3%')}"
          + (f", converged to another pose {s['status_counts']['OTHER_POSE']:,}" if s["status_counts"]["OTHER_POSE"] else "")
          + f"; wrote {args.out}")
    return 0
