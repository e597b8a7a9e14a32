"""``hapjax optimize nominals|geometry``: design optimisation from the command line."""

from __future__ import annotations

import argparse
import json
import os
import time

HELP = "optimise nominal-point placement or the actuator geometry"
DESCRIPTION = (
    "nominals: place M nominal poses (nearest-nominal rule in the Theorem's metric) to minimise a "
    "smooth worst case of sigma(E) (or of the measured rate), and compare with baselines on a "
    "held-out sample set. geometry: optimise the five base points (optionally the nominal pose) "
    "under rod-length, separation, radius and conditioning constraints. Units: mm, degrees."
)


def _common(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--geometry", metavar="FILE", help="geometry JSON (default: the built-in reconstruction)")
    p.add_argument("--steps", type=int, default=300, help="optimiser steps (default 300)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed; results are deterministic for it (default 0)")
    p.add_argument("--out", default=out, metavar="DIR", help=f"output folder (default {out})")
    p.add_argument("--learning-rate", type=float, default=None, help="Adam step size")
    p.add_argument("--smooth", choices=("lse", "cvar"), default="lse", help="smooth worst case: log-sum-exp or CVaR")
    p.add_argument("--smooth-parameter", type=float, default=None,
                   help="final log-sum-exp temperature (default 0.003 for nominals, 0.005 for geometry) or CVaR level (default 0.99)")
    p.add_argument("--held-out-factor", type=int, default=5, help="held-out samples per training sample (>= 5)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip the figures")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    n = sub.add_parser("nominals", help="place M nominal poses", description="Place M nominal poses; compare with baselines.")
    _common(n, os.path.join("hapjax-out", "optimize-nominals"))
    n.add_argument("--count", type=int, default=8, help="number of nominals M (default 8)")
    n.add_argument("--objective", choices=("sigma", "rho"), default="sigma",
                   help="minimise the worst sigma(E) (default) or the unrolled measured rate at d")
    n.add_argument("--starts", type=int, default=3,
                   help="optimiser starts, from the baselines with the lowest top-1%% sigma(E) (default 3)")
    n.add_argument("--assignment", choices=("robust", "soft", "hard"), default="robust",
                   help="training-time assignment, annealed to the nearest-nominal rule: robust (default; worst "
                        "of the nearest nominals, penalised by their extra distance), soft (softmin average) or hard")
    n.add_argument("--n-base", type=int, default=4096, help="uniform training samples always in the batch")
    n.add_argument("--n-selection", type=int, default=65536,
                   help="samples that pick the result among the runs' iterates and the baselines")
    n.add_argument("--probes", type=int, default=1024,
                   help="worst selection poses refined by local ascent when scoring (default 1024; 0: plain samples)")
    n.add_argument("--n-pool", type=int, default=32768, help="fresh samples mined for hard poses each round")
    n.add_argument("--n-hard", type=int, default=4096, help="hard poses kept for training")
    n.add_argument("--rounds", type=int, default=10, help="mining rounds (default 10)")
    n.add_argument("--batch", type=int, default=8192, help="samples per step (minibatch when the training set is larger)")
    n.add_argument("--search-count", action="store_true",
                   help="also find the smallest M whose held-out worst measured rate is <= the target (slow)")
    n.add_argument("--count-max", type=int, default=256, help="largest M of --search-count (default 256)")
    g = sub.add_parser("geometry", help="optimise the base points", description="Optimise the base points under constraints.")
    _common(g, os.path.join("hapjax-out", "optimize-geometry"))
    g.add_argument("--objective", choices=("sigma", "rho", "rstar", "conditioning"), default="sigma",
                   help="smooth worst sigma(E) (default), measured rate, -r*, or -min sigma_min(J)")
    g.add_argument("--mode", choices=("plane", "ring", "free"), default="plane",
                   help="base points: anywhere in z=0 (default), on a common ring, or free 3D within --z-range")
    g.add_argument("--radius-max", type=float, default=450.0, help="base points within this of the ring centre, mm")
    g.add_argument("--z-range", type=float, nargs=2, default=(-100.0, 100.0), metavar=("LO", "HI"), help="free mode heights, mm")
    g.add_argument("--min-separation", type=float, default=100.0, help="least distance between base points, mm")
    g.add_argument("--rod-range", type=float, nargs=2, default=(350.0, 750.0), metavar=("LO", "HI"), help="rod lengths, mm")
    g.add_argument("--margin", type=float, default=4.0, help="rod-range margin kept while optimising, mm (half at the end)")
    g.add_argument("--min-sigma-j", type=float, default=0.05, help="least smallest singular value of J over the workspace")
    g.add_argument("--optimize-nominal", action="store_true", help="optimise the nominal pose too (kept in the workspace)")
    g.add_argument("--n-train", type=int, default=4096, help="training samples")
    g.add_argument("--n-dense", type=int, default=65536, help="random samples of the dense constraint check")


def _bar(total, disable):
    from tqdm import tqdm

    return tqdm(total=total, disable=disable, dynamic_ncols=True)


def _write_json(path, data):
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def _fmt(e: dict) -> str:
    s, r = e["sigma_e"], e["rho"]
    return (f"sigma(E) worst {s['worst']:.4f} p99 {s['p99']:.4f} median {s['median']:.4f} | "
            f"rho worst {r['worst']:.4f} p99 {r['p99']:.4f} median {r['median']:.4f} | "
            f"rho<=rho* {100 * e['fraction_rho_le_target']:.1f}%")


def run(args) -> int:
    import jax

    import hapjax as hj

    from ..design import _geometry_opt as go
    from ..design import _objectives as obj
    from ..design import _placement as pl

    if args.held_out_factor < 5:
        raise ValueError(f"--held-out-factor must be at least 5, got {args.held_out_factor}")
    if args.steps < 0:
        raise ValueError(f"--steps must be non-negative, got {args.steps}")
    geometry = hj.load_geometry(args.geometry) if args.geometry else hj.default_geometry()
    workspace = hj.default_workspace()
    if args.smooth == "lse":
        default_t = pl.PlacementSettings.smooth.parameter if args.target == "nominals" else go.GeometrySettings.smooth.parameter
        smooth = obj.Smooth("lse", default_t if args.smooth_parameter is None else args.smooth_parameter)
    else:
        smooth = obj.Smooth("cvar", 0.99 if args.smooth_parameter is None else args.smooth_parameter)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    if args.target == "nominals":
        code = _run_nominals(args, jax, hj, geometry, workspace, smooth)
    else:
        code = _run_geometry(args, jax, hj, geometry, workspace, smooth)
    print(f"done in {time.perf_counter() - t0:.1f} s; outputs in {args.out}")
    return code


def _run_nominals(args, jax, hj, geometry, workspace, smooth) -> int:
    import numpy as np

    from ..design import _design as de
    from ..design import _placement as pl
    from ..plots import _plot_design as plot

    t0 = time.perf_counter()
    samples = pl.TrainingSamples(args.n_base, args.n_selection, args.n_pool, args.n_hard, args.rounds)
    kw = {} if args.learning_rate is None else {"learning_rate": args.learning_rate}
    settings = pl.PlacementSettings(objective=args.objective, smooth=smooth, steps=args.steps, batch=args.batch,
                                    assignment=args.assignment, probes=args.probes, **kw)
    if args.count < 1:
        raise ValueError(f"--count must be positive, got {args.count}")
    key = jax.random.key(args.seed)
    L = geometry.stylus_length
    placement = de.place_nominals(key, geometry, workspace, args.count, samples=samples, settings=settings,
                                  starts=args.starts, progress=lambda n: _bar(n, args.no_progress))
    held = de.held_out_set(key, workspace, samples, L, args.held_out_factor)
    ekey = jax.random.fold_in(key, 1 << 21)
    print(f"held-out: {held.shape[0]} poses, disjoint from the {samples.total} the optimiser saw")
    print(f"chosen on the selection set: {placement.chosen} (worst sigma(E) {placement.selection_worst:.4f})")
    results = {"optimised": de.evaluate_nominals(geometry, placement.nominals, held, ekey)}
    print(f"  optimised ({args.count}): {_fmt(results['optimised'])}")
    results["centre (M=1)"] = de.evaluate_nominals(geometry, pl.centre_nominals(workspace, L), held, ekey)
    print(f"  centre (M=1): {_fmt(results['centre (M=1)'])}")
    grids = [k for k in placement.baselines if k.startswith("grid")]
    ranked = sorted(grids, key=placement.selection_scores.get)
    # At M = 8 every 2x2x2 grid (three of the five axes at their quarter points), then the
    # three grids that scored best on the selection set and the optimiser's starts.
    chosen = [k for k in grids if k.startswith("grid 2x2x2 ")] + ranked[:3] + [k for k in placement.starts if k in grids]
    for label in list(dict.fromkeys(chosen)) + (["k-means"] if "k-means" in placement.baselines else []):
        results[label] = de.evaluate_nominals(geometry, placement.baselines[label], held, ekey)
        print(f"  {label}: {_fmt(results[label])}")
    same_m = {k: v for k, v in results.items() if k != "optimised" and (k != "centre (M=1)" or args.count == 1)}
    best = min(same_m, key=lambda k: same_m[k]["sigma_e"]["worst"]) if same_m else None
    gain = None
    if best is not None:
        b, o = same_m[best]["sigma_e"]["worst"], results["optimised"]["sigma_e"]["worst"]
        gain = 100.0 * (b - o) / b
        print(f"best baseline at M={args.count}: {best}; held-out worst sigma(E) gain {gain:.1f} %")
    r_star, k_refresh = de.r_star_and_k(geometry)
    out = {
        "count": args.count,
        "objective": args.objective,
        "seed": args.seed,
        "assignment_rule": "nearest nominal in max(|p - p0_j|, |q - q0_j|)",
        "settings": {"steps": args.steps, "smooth": [smooth.kind, smooth.parameter], "assignment": args.assignment,
                     "learning_rate": settings.learning_rate, "starts": args.starts,
                     "probes": args.probes, "n_selection": args.n_selection},
        "training_samples": samples.total,
        "held_out_samples": int(held.shape[0]),
        "held_out": results,
        "chosen": placement.chosen,
        "starts": list(placement.starts),
        "chosen_selection_worst": placement.selection_worst,
        "best_baseline": best,
        "gain_worst_sigma_e_percent": gain,
        "selection_scores": placement.selection_scores,
        "paper_rule": {"r_star_mm": r_star, "K_intervals": k_refresh, "rho_target": de.RHO_TARGET, "d_mm": de.ERROR_MM},
        "trace_count": placement.history["trace_count"],
    }
    if args.search_count:
        out["count_search"] = de.smallest_count(key, geometry, workspace, samples=samples, settings=settings,
                                                count_max=args.count_max, factor=args.held_out_factor,
                                                progress=None if args.no_progress else print)
        print(f"smallest M with held-out worst rho <= {de.RHO_TARGET}: {out['count_search']['smallest']}")
    out["run_time_s"] = time.perf_counter() - t0
    noms = np.asarray(placement.nominals, np.float64)
    _write_json(os.path.join(args.out, "nominals.json"), {"nominal_poses_mm": noms.tolist()})
    _write_json(os.path.join(args.out, "result.json"), out)
    _write_json(os.path.join(args.out, "history.json"), placement.history)
    if not args.no_plot:
        plot.plot_history(placement.history, os.path.join(args.out, "history.png"), f"nominal placement, M = {args.count}")
        plot.plot_comparison(results, os.path.join(args.out, "comparison.png"),
                             f"held-out figures, M = {args.count} ({held.shape[0]} poses)")
    return 0


def _run_geometry(args, jax, hj, geometry, workspace, smooth) -> int:
    from ..design import _design as de
    from ..design import _geometry_opt as go
    from ..plots import _plot_design as plot

    t0 = time.perf_counter()
    c = go.GeometryConstraints(mode=args.mode, radius_max=args.radius_max, z_range=tuple(args.z_range),
                               min_separation=args.min_separation, rod_range=tuple(args.rod_range), margin=args.margin,
                               min_sigma_j=args.min_sigma_j, optimize_nominal=args.optimize_nominal)
    kw = {} if args.learning_rate is None else {"learning_rate": args.learning_rate}
    s = go.GeometrySettings(objective=args.objective, smooth=smooth, steps=args.steps, n_train=args.n_train,
                            n_dense=args.n_dense, **kw)
    key = jax.random.key(args.seed)
    bar = _bar(args.steps, args.no_progress)
    res = go.optimize_geometry(key, geometry, workspace, c, s, progress=bar)
    bar.close()
    n_seen = s.n_train + s.n_dense
    held = hj.sample_workspace(key, workspace, args.held_out_factor * n_seen, geometry.stylus_length, start=n_seen)
    ekey = jax.random.fold_in(key, 1 << 21)
    before = de.evaluate_nominals(res.start, res.start.nominal[None], held, ekey)
    after = de.evaluate_nominals(res.geometry, res.geometry.nominal[None], held, ekey)
    print(f"held-out: {held.shape[0]} poses, disjoint from the {n_seen} the optimiser saw")
    print(f"  before: {_fmt(before)}")
    print(f"  after:  {_fmt(after)}")
    print(f"  active constraints: {', '.join(res.active) or 'none'}")
    b, a = before["sigma_e"]["worst"], after["sigma_e"]["worst"]
    rb, kb = de.r_star_and_k(res.start)
    ra, ka = de.r_star_and_k(res.geometry)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "geometry.json")
    hj.save_geometry(res.geometry, path)
    start_path = os.path.join(args.out, "geometry-start.json")
    hj.save_geometry(res.start, start_path)
    out = {
        "objective": args.objective,
        "seed": args.seed,
        "constraints": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(c).items()},
        "held_out_samples": int(held.shape[0]),
        "before": before,
        "after": after,
        "gain_worst_sigma_e_percent": 100.0 * (b - a) / b,
        "paper_rule": {"before": {"r_star_mm": rb, "K_intervals": kb}, "after": {"r_star_mm": ra, "K_intervals": ka}},
        "slacks_dense": res.slacks,
        "slacks_dense_start": res.start_slacks,
        "active_constraints": res.active,
        "backtracked_fraction": res.backtracked,
        "trace_count": res.trace_count,
        "run_time_s": time.perf_counter() - t0,
        "maps": f"hapjax map --geometry {start_path}  and  hapjax map --geometry {path}",
    }
    _write_json(os.path.join(args.out, "result.json"), out)
    _write_json(os.path.join(args.out, "history.json"), res.history)
    if not args.no_plot:
        plot.plot_history({"geometry": res.history}, os.path.join(args.out, "history.png"), "geometry optimisation")
        plot.plot_comparison({"before": before, "after": after}, os.path.join(args.out, "comparison.png"),
                             f"held-out figures, single nominal ({held.shape[0]} poses)")
    print(f"before/after maps: {out['maps']}")
    return 0
