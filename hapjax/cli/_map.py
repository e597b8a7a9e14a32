"""``hapjax map``: a workspace-wide convergence map, streamed, sharded and resumable.

Writes into ``--out``: ``map.npz`` (per-cell aggregates and axis edges, bit-identical for a
seed whatever the chunk size or device count), ``summary.json`` (headline figures, speed,
memory, arguments), one PNG per heatmap, and ``checkpoint.npz`` while running.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time

import numpy as np

HELP = "workspace-wide convergence map of the fixed-Jacobian estimator"
DESCRIPTION = (
    "Sample poses over a workspace, run the fixed-Jacobian estimator from E initial errors of "
    "size d per pose, and fold the measured contraction (ρ̂, geometric-mean rate, final error, "
    "status) and the Theorem's guaranteed rate into per-cell aggregates over 1-3 workspace axes. "
    "Streamed in chunks over all devices, checkpointed, resumable after a kill with the same "
    "arguments. The default geometry is a reconstruction of the paper's device."
)

OUTPUTS = ("map.npz", "summary.json", "checkpoint.npz", "rho_worst.png", "rho_median.png",
           "divergent_fraction.png", "rho_guaranteed.png")


def _count(text: str) -> int:
    """An integer count, also written like ``1e6``."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not math.isfinite(v) or v != int(v):
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    return int(v)


def _numbers(n: int):
    def parse(text: str) -> tuple:
        try:
            v = tuple(float(a) for a in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}") from None
        if len(v) != n or not all(math.isfinite(a) for a in v):
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated finite numbers, got {text!r}")
        return v

    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--geometry", metavar="FILE.json", help="geometry JSON (default: the reconstructed default)")
    p.add_argument("--nominals", metavar="FILE.json",
                   help='nominal poses {"nominal_poses_mm": [[6 numbers], ...]}; each pose uses the nearest')
    p.add_argument("--workspace", choices=("default", "ball"), default="default",
                   help="default: a box of centres times orientation ranges (MATH.md §2); ball: both end "
                        "points within --r of the (first) nominal")
    p.add_argument("--r", type=float, default=6.0, metavar="MM", help="ball radius, mm (default 6)")
    p.add_argument("--centre", type=_numbers(3), metavar="X,Y,Z", help="box centre, mm (default 0,0,400)")
    p.add_argument("--half-widths", type=_numbers(3), metavar="HX,HY,HZ", help="box half widths, mm (default 40,40,40)")
    p.add_argument("--azimuth", type=_numbers(2), metavar="LO,HI", help="azimuth range, degrees (default -30,30)")
    p.add_argument("--elevation", type=_numbers(2), metavar="LO,HI", help="elevation range, degrees (default -30,30)")
    p.add_argument("--poses", choices=("random", "grid"), default="random", help="uniform random poses or a regular grid")
    p.add_argument("--samples", type=_count, default=30_000_000, metavar="N",
                   help="samples (pose, initial error) pairs (default 3e7)")
    p.add_argument("--errors-per-pose", type=_count, default=4, metavar="E", help="random initial errors per pose (default 4)")
    p.add_argument("--worst-direction", action="store_true",
                   help="add the worst linear direction (top right singular vector of E(x)) as one more error per pose")
    p.add_argument("--d", type=float, default=1.0, metavar="MM", help="initial error size, mm (default 1)")
    p.add_argument("--iters", type=_count, default=8, metavar="N", help="estimator iterations per sample (default 8)")
    p.add_argument("--alpha", type=float, default=1.0, help="step size α (default 1)")
    p.add_argument("--tol", type=float, default=1e-6, metavar="MM", help="error tolerance for OK / iterations-to-tol (1e-6)")
    p.add_argument("--axes", default="azimuth,elevation",
                   help="1-3 map axes from x,y,z,azimuth,elevation (default azimuth,elevation)")
    p.add_argument("--bins", type=_count, default=24, metavar="B", help="cells per map axis (default 24)")
    p.add_argument("--chunk-size", type=_count, default=2**21, metavar="C", help="samples per chunk (default 2^21)")
    p.add_argument("--seed", type=_count, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--out", default=os.path.join("hapjax-out", "map"), metavar="DIR", help="output directory")
    p.add_argument("--overwrite", action="store_true", help="replace a map with other arguments in DIR")
    p.add_argument("--checkpoint-seconds", type=float, default=5.0, help=argparse.SUPPRESS)
    p.add_argument("--block-size", type=_count, default=None, help=argparse.SUPPRESS)


def _maybe_distributed() -> None:
    """``jax.distributed.initialize`` from ``HAPJAX_COORDINATOR`` (host:port),
    ``HAPJAX_NUM_PROCESSES`` and ``HAPJAX_PROCESS_ID`` when set."""
    coord = os.environ.get("HAPJAX_COORDINATOR")
    if not coord:
        return
    import jax

    try:
        n, i = int(os.environ["HAPJAX_NUM_PROCESSES"]), int(os.environ["HAPJAX_PROCESS_ID"])
    except (KeyError, ValueError) as err:
        raise ValueError("HAPJAX_COORDINATOR needs integer HAPJAX_NUM_PROCESSES and HAPJAX_PROCESS_ID") from err
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coord, num_processes=n, process_id=i)


def _inputs(args):
    """Geometry, nominals, spec and whether the geometry is the reconstructed default."""
    from ..maps import _maps
    from ..mechanisms._io import default_geometry, geometry_to_dict, load_geometry
    from ..mechanisms._workspace import Workspace

    default = default_geometry()
    g = default if args.geometry is None else load_geometry(args.geometry)
    is_default = geometry_to_dict(g) == geometry_to_dict(default)
    nominals = None
    if args.nominals is not None:
        try:
            with open(args.nominals) as f:
                data = json.load(f)
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read nominal poses from {args.nominals}: {err}") from err
        if not isinstance(data, dict) or "nominal_poses_mm" not in data:
            raise ValueError(f'{args.nominals} must hold {{"nominal_poses_mm": [[6 numbers], ...]}}')
        nominals = _maps.validate_nominals(g, data["nominal_poses_mm"])
    ws = Workspace()
    box = {"centre": args.centre, "half_widths": args.half_widths, "azimuth_deg": args.azimuth, "elevation_deg": args.elevation}
    if args.workspace == "ball" and any(v is not None for v in box.values()):
        raise ValueError("--centre/--half-widths/--azimuth/--elevation describe a box; they do not apply to --workspace ball")
    ws = Workspace(**{k: (v if v is not None else getattr(ws, k)) for k, v in box.items()})
    spec = _maps.MapSpec(
        workspace=ws, kind="ball" if args.workspace == "ball" else "box", r=args.r, poses=args.poses,
        samples=args.samples, errors_per_pose=args.errors_per_pose, worst_direction=args.worst_direction,
        d=args.d, iters=args.iters, alpha=args.alpha, tol=args.tol,
        axes=tuple(a.strip() for a in args.axes.split(",")), bins=args.bins, seed=args.seed, dtype=args.dtype,
    )
    return g, nominals, spec, is_default


def _settings(g, nominals, spec) -> dict:
    from ..mechanisms._io import geometry_to_dict

    noms = None if nominals is None else np.asarray(nominals).tolist()
    return {"spec": spec.to_dict(), "geometry": geometry_to_dict(g), "nominals": noms}


def _read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def _global_figures(merged: dict, nominals: int) -> dict:
    """Whole-map figures from the merged aggregate (all cells folded into one)."""
    from ..maps import _aggregate

    total = {k: (v.max(axis=0, keepdims=True) if k == "fmax" else v.sum(axis=0, keepdims=True)) for k, v in merged.items()}
    s = _aggregate.statistics(total, nominals)
    from ..estimator._status import Status

    return {
        "rho_max": float(s["rho_max"][0]),
        "rho_median": float(s["rho_median"][0]),
        "rho_median_lower": float(s["rho_median_lo"][0]),
        "rho_p99": float(s["rho_p99"][0]),
        "rho_p99_lower": float(s["rho_p99_lo"][0]),
        "rho_mean": float(s["rho_mean"][0]),
        "rho_geo_mean": float(s["rho_geo_mean"][0]),
        "divergent_fraction": float(s["divergent_fraction"][0]),
        "status_counts": {st.name: int(s["status_counts"][0, st.value]) for st in Status},
        "guaranteed_fraction": float(s["guaranteed_fraction"][0]),
        "guarantee_violations": int(s["violations"][0]),
        "rho_analytic_max": float(s["rho_analytic_max"][0]),
        "r_max_mm": float(s["r_max"][0]),
        "e_final_max_mm": float(s["e_final_max"][0]),
        "iters_to_tol_mean": float(s["iters_to_tol_mean"][0]),
    }


def _write_map(path: str, stats: dict, edges, axes) -> None:
    from ..maps import _aggregate
    from ..maps._checkpoint import write_atomic

    arrays = {k: v.reshape(tuple(len(e) - 1 for e in edges) + v.shape[1:]) for k, v in stats.items()}
    arrays.update({f"edges_{a}": e for a, e in zip(axes, edges)})
    arrays["axes"] = np.array(list(axes))
    arrays["hist_edges"] = _aggregate.hist_edges()
    write_atomic(path, lambda f: np.savez_compressed(f, **arrays))


def _plots(out, merged, prob, spec, is_default, n_samples) -> list[str]:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("hapjax map: matplotlib is not installed; skipping the PNG heatmaps", file=sys.stderr)
        return []
    from ..maps import _aggregate
    from ..plots._plot_maps import write_heatmaps

    axes, edges = list(spec.axes), list(prob.edges)
    fold = ""
    while len(axes) > 2:  # draw a 3-axis map folded over its last axis
        merged = _aggregate.fold_cells(merged, tuple(len(e) - 1 for e in edges), len(axes) - 1)
        fold = f", folded over {axes.pop()}"
        edges.pop()
    stats = _aggregate.statistics(merged, prob.nominals.shape[0])
    geo = "default geometry (a reconstruction, not the paper's device)" if is_default else "user geometry"
    where = f"ball r = {spec.r:g} mm" if spec.kind == "ball" else "box workspace"
    sub = f"{geo}; {where}; {n_samples:.3g} samples, d = {spec.d:g} mm, N = {spec.iters}{fold}"
    return write_heatmaps(stats, edges, tuple(axes), out, sub)


def run(args) -> int:
    _maybe_distributed()
    import jax

    from ..maps import _aggregate

    from ..maps import _checkpoint

    from ..maps import _maps

    if not args.checkpoint_seconds > 0:
        raise ValueError(f"--checkpoint-seconds must be positive, got {args.checkpoint_seconds}")
    g, nominals, spec, is_default = _inputs(args)
    fp = _checkpoint.fingerprint(_settings(g, nominals, spec))
    out = args.out
    lead = jax.process_index() == 0

    if os.path.isdir(out):
        summary = _read_json(os.path.join(out, "summary.json"))
        ckpt_fp = None
        loaded = _checkpoint.load(out) if not args.overwrite else None
        if loaded is not None:
            ckpt_fp = loaded[2]
        old = (summary or {}).get("fingerprint", ckpt_fp)
        if old is not None and old != fp and not args.overwrite:
            raise ValueError(f"{out} holds a map made with other arguments; pass --overwrite to replace it or choose another --out")
        if args.overwrite and lead:
            for name in OUTPUTS:
                if os.path.exists(os.path.join(out, name)):
                    os.remove(os.path.join(out, name))
            loaded, summary = None, None
        if summary is not None and summary.get("complete") and os.path.exists(os.path.join(out, "map.npz")):
            print(f"hapjax map: {out} is already complete for these arguments; nothing to do")
            return 0
    else:
        loaded = None
        os.makedirs(out, exist_ok=True)

    initial, next_pose = (None, 0) if loaded is None else (loaded[0], loaded[1])
    run_ = _maps.prepare(spec, g, nominals, chunk_size=args.chunk_size,
                         block_samples_=args.block_size or _maps.BLOCK_SAMPLES, initial=initial)
    k, n_poses = spec.per_pose, spec.n_poses
    done0 = min(next_pose, n_poses)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        tqdm = None
    bar = tqdm(total=n_poses * k, initial=done0 * k, unit="sample", unit_scale=True, dynamic_ncols=True,
               desc="hapjax map", disable=None) if tqdm else None

    t0 = last = time.perf_counter()
    first = next_pose
    while first < n_poses:
        run_.run_chunk(first)
        run_.block_until_ready()
        first += run_.chunk_poses
        if bar:
            bar.update((min(first, n_poses) - max(first - run_.chunk_poses, done0)) * k)
        now = time.perf_counter()
        if now - last >= args.checkpoint_seconds and first < n_poses:
            merged = run_.merged()
            if lead:
                _checkpoint.save(out, merged, first, fp)
            last = now
    wall = time.perf_counter() - t0
    if bar:
        bar.close()
    merged = run_.merged()
    if not lead:
        return 0
    if first != next_pose or loaded is None:
        _checkpoint.save(out, merged, max(first, n_poses), fp)

    stats = _aggregate.statistics(merged, run_.prob.nominals.shape[0])
    _write_map(os.path.join(out, "map.npz"), stats, run_.prob.edges, spec.axes)
    pngs = _plots(out, merged, run_.prob, spec, is_default, spec.n_samples)
    computed = (n_poses - done0) * k
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    summary = {
        "complete": True,
        "samples": spec.n_samples,
        "poses": n_poses,
        "samples_requested": spec.samples,
        "samples_per_pose": k,
        "cells": run_.prob.cells,
        **_global_figures(merged, run_.prob.nominals.shape[0]),
        "samples_this_session": computed,
        "resumed_from_sample": done0 * k,
        "wall_s": wall,
        "compile_s": run_.compile_s,
        "samples_per_s": computed / wall if wall > 0 else 0.0,
        "pose_iters_per_s": computed * spec.iters / wall if wall > 0 else 0.0,
        "peak_rss_mb": rss_kb / 1024.0 if sys.platform != "darwin" else rss_kb / 2**20,
        "devices": [str(d) for d in jax.devices()],
        "device_count": jax.device_count(),
        "process_count": jax.process_count(),
        "chunk_poses": run_.chunk_poses,
        "geometry_is_default_reconstruction": is_default,
        "jax_version": jax.__version__,
        "numpy_version": np.__version__,
        "outputs": ["map.npz"] + [os.path.basename(p) for p in pngs],
        "arguments": {k_: v for k_, v in vars(args).items() if not k_.startswith("_")},
        "fingerprint": fp,
    }
    from ..maps._checkpoint import write_atomic

    write_atomic(os.path.join(out, "summary.json"), lambda f: f.write((json.dumps(summary, indent=2, default=str) + "\n").encode()))
    print(f"hapjax map: {spec.n_samples:,} samples over {run_.prob.cells} cells in {wall:.1f} s "
          f"({summary['samples_per_s']:.3g} samples/s); rho_max {summary['rho_max']:.4g}, median <= "
          f"{summary['rho_median']:.4g}, p99 <= {summary['rho_p99']:.4g}, divergent {summary['divergent_fraction']:.3%}; "
          f"wrote {out}")
    return 0
