"""``hapjax optimize nominals|geometry``: design optimisation from the command line, for any mechanism."""

from __future__ import annotations

import argparse
import functools
import math
import os
import time

from .._errors import InputError
from ._common import (RECONSTRUCTION_NOTE, add_output_arguments, add_workspace_bounds, check_output, check_range,
                      claim_output, count, field_default, function_default, load_geometry, print_dry_run, real, workspace_from_bounds, settings_fingerprint)

HELP = "optimise nominal-pose placement or the mechanism's geometry"
DESCRIPTION = (
    "nominals: place M nominal poses to minimise a smooth worst case of sigma(E) (or of the "
    "measured rate) under a selection rule (a certified table of workspace cells, each taking its "
    "best nominal, or the nearest nominal in the Theorem's metric), and compare with baselines on a "
    "held-out sample set; --certify-target finds the smallest M whose certified workspace-wide rate "
    "meets a target. geometry: optimise the mechanism's design parameters (the stylus's base "
    "points under rod-length, separation, radius and conditioning constraints; any other "
    "mechanism's fields within a box about the given values, under conditioning, separation and "
    "actuator-range constraints), optionally the nominal pose too. The workspace defaults to the "
    "mechanism's own box about its nominal pose (--bounds replaces an axis). Units: mm, degrees; actuator "
    "ranges in the mechanism's own units. " + RECONSTRUCTION_NOTE
)


#: Largest sample-set size, step count and nominal count accepted.
MAX_SAMPLES, MAX_STEPS, MAX_COUNT = 2**22, 10**6, 4096
#: The CVaR level used when --smooth cvar is given without --smooth-parameter.
DEFAULT_CVAR = 0.99
#: Nominal poses placed by default.
DEFAULT_COUNT = 8
OUTPUTS = {
    "nominals": ("nominals.json", "result.json", "history.json", "history.png", "comparison.png"),
    "geometry": ("geometry.json", "geometry-start.json", "result.json", "history.json", "history.png", "comparison.png"),
}
#: The stylus's constraint options (:class:`GeometryConstraints`) and those of every other
#: mechanism (:class:`DesignConstraints`): option dest -> constraint field.
STYLUS_OPTIONS = {"mode": "mode", "radius_max": "radius_max", "z_range": "z_range", "rod_range": "rod_range",
                  "min_sigma_j": "min_sigma_j"}
GENERIC_OPTIONS = {"parameters": "parameters", "relative_range": "relative_range", "max_condition": "max_condition",
                   "actuator_range": "actuator_range"}


def _common(p: argparse.ArgumentParser, out: str, settings_cls) -> None:
    from ..design import _design as de

    p.add_argument("--geometry", metavar="FILE", help="geometry JSON of any mechanism (default: the stylus's "
                                                      "reconstructed geometry)")
    add_workspace_bounds(p)
    p.add_argument("--steps", type=count, default=field_default(settings_cls, "steps"), help="optimiser steps")
    p.add_argument("--seed", type=count, default=0, help="PRNG seed; results are deterministic for it")
    add_output_arguments(p, out)
    p.add_argument("--learning-rate", type=real, default=field_default(settings_cls, "learning_rate"), help="Adam step size")
    p.add_argument("--smooth", choices=("lse", "cvar"), default=field_default(settings_cls, "smooth").kind,
                   help="smooth worst case: log-sum-exp or CVaR")
    p.add_argument("--smooth-parameter", type=real, default=None,
                   help=f"final log-sum-exp temperature (default: {field_default(settings_cls, 'smooth').parameter:g}) "
                        f"or CVaR level (default: {DEFAULT_CVAR:g})")
    p.add_argument("--held-out-factor", type=count, default=function_default(de.held_out_set, "factor"),
                   help="held-out samples per training sample (>= 5)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip the figures")


def _names(text: str) -> tuple:
    names = tuple(s.strip() for s in text.split(","))
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected comma-separated field names, got {text!r}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..design import _design as de
    from ..design import _geometry_opt as go
    from ..design import _placement as pl
    from ..design import _table as tb

    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    formatter = parser.formatter_class
    n = sub.add_parser("nominals", help="place M nominal poses", description="Place M nominal poses; compare with baselines. " + RECONSTRUCTION_NOTE,
                       formatter_class=formatter)
    _common(n, os.path.join("hapjax-out", "optimize-nominals"), pl.PlacementSettings)
    ps = lambda name: field_default(pl.PlacementSettings, name)  # noqa: E731
    ts = lambda name: field_default(pl.TrainingSamples, name)  # noqa: E731
    n.add_argument("--count", type=count, default=DEFAULT_COUNT, help="number of nominals M")
    n.add_argument("--objective", choices=("sigma", "rho"), default=ps("objective"),
                   help="minimise the worst sigma(E) or the unrolled measured rate at d")
    n.add_argument("--starts", type=count, default=function_default(de.place_nominals, "starts"),
                   help="optimiser starts, from the baselines with the lowest top-1%% sigma(E)")
    n.add_argument("--selection", choices=("table", "nearest"), default="table",
                   help="run-time selection rule: table (the estimate's cell of a table over the workspace "
                        "coordinates, each cell assigned the nominal with the smallest certified rate over the cell "
                        "dilated by the error radius; written with its certificate) or nearest (nearest nominal in "
                        "the Theorem's metric)")
    n.add_argument("--table-shape", default=None, metavar="C1,...,Ck",
                   help="table cells per map axis, or one count for every axis (default: c per length axis and 2c "
                        "per angle axis, at most 512 cells: stylus 2,2,2,4,4; delta 8,8,8; gough_stewart 2,2,2,4,4,4)")
    n.add_argument("--certify-budget", type=count, default=tb.DEFAULT_BUDGET, metavar="N",
                   help="sub-cell evaluations of the table's certificate (more: tighter, slower)")
    n.add_argument("--certify-target", type=real, default=None, metavar="RHO",
                   help="also find the smallest M (1, 2, 4, ... <= --count-max) whose certified workspace-wide rate "
                        "is <= RHO at d = 1 mm, with its table and memory, beside the held-out measured rate (slow: "
                        "minutes)")
    n.add_argument("--assignment", choices=("robust", "soft", "hard"), default=None,
                   help=f"training-time assignment of --selection nearest, annealed to the nearest-nominal rule: "
                        f"robust (worst of the nearest nominals, penalised by their extra distance; the default), "
                        f"soft (softmin average) or hard (--selection table: see --table-training)")
    n.add_argument("--table-training", choices=("table", "best"), default=None,
                   help="training rule of --selection table: table (each pose with the nominal of its cell of the "
                        "--table-shape table, each cell re-assigned every round to its nominal of smallest sampled "
                        "worst sigma(E); the default, lower held-out worst sigma(E) on the default stylus at M = 8) "
                        "or best (each pose with the best of its nearest nominals, the limit of a fine table)")
    n.add_argument("--corner-rounds", type=count, default=None,
                   help="--table-training table: rounds that then lower the worst sigma(E) at the table cells' corners "
                        "too, where it peaks and samples rarely fall (each round: the cells re-assigned on samples and "
                        "corners, %s Adam steps; default %s; 0: none)" % (ps("corner_steps"), ps("corner_rounds")))
    n.add_argument("--n-base", type=count, default=ts("n_base"), help="uniform training samples always in the batch")
    n.add_argument("--n-selection", type=count, default=ts("n_selection"),
                   help="samples that pick the result among the runs' iterates and the baselines")
    n.add_argument("--probes", type=count, default=ps("probes"),
                   help="worst selection poses refined by local ascent when scoring (0: plain samples)")
    n.add_argument("--n-pool", type=count, default=ts("n_pool"), help="fresh samples mined for hard poses each round")
    n.add_argument("--n-hard", type=count, default=ts("n_hard"), help="hard poses kept for training")
    n.add_argument("--rounds", type=count, default=ts("rounds"), help="mining rounds")
    n.add_argument("--batch", type=count, default=ps("batch"), help="samples per step (minibatch when the training set is larger)")
    n.add_argument("--search-count", action="store_true",
                   help=f"also find the smallest M whose held-out worst measured rate is <= rho* = {de.RHO_TARGET:g} "
                        f"at d = {de.ERROR_MM:g} mm (slow)")
    n.add_argument("--count-max", type=count, default=None,
                   help=f"largest M of --search-count and --certify-target (default "
                        f"{function_default(de.smallest_count, 'count_max')})")
    g = sub.add_parser("geometry", help="optimise the design parameters",
                       description="Optimise the mechanism's design parameters under constraints. " + RECONSTRUCTION_NOTE, formatter_class=formatter)
    _common(g, os.path.join("hapjax-out", "optimize-geometry"), go.GeometrySettings)
    gs = lambda name: field_default(go.GeometrySettings, name)  # noqa: E731
    gc = lambda name: field_default(go.GeometryConstraints, name)  # noqa: E731
    dc = lambda name: field_default(go.DesignConstraints, name)  # noqa: E731
    g.add_argument("--objective", choices=("sigma", "rho", "rstar", "conditioning", "k-workspace"),
                   default=gs("objective"),
                   help="smooth worst sigma(E), measured rate, -r* at the nominal (stylus), -min sigma_min(J), or "
                        "-r* smallest over the workspace's nominals (stylus; the worst cond J over the workspace "
                        "kept no worse than the given geometry's), which raises the certified workspace-wide K")
    g.add_argument("--optimize-nominal", action="store_true", help="optimise the nominal pose too (kept in the workspace)")
    g.add_argument("--project-start", action="store_true",
                   help="start from the projection of a geometry the constraints cannot represent (reported), "
                        "instead of refusing it")
    g.add_argument("--min-separation", type=real, default=None, metavar="MM",
                   help=f"least distance between two attachment points, mm (default: stylus {gc('min_separation'):g}; "
                        "others half the given geometry's)")
    g.add_argument("--margin", type=real, default=None,
                   help=f"kept inside the limits while optimising, half at the end (default: stylus "
                        f"{gc('margin'):g} mm of rod range; others {dc('margin'):g} of each normalised limit)")
    g.add_argument("--n-train", type=count, default=gs("n_train"), help="training samples")
    g.add_argument("--workspace-budget", type=count, default=None, metavar="N",
                   help="cell evaluations of the certified workspace-wide refresh rule reported before and after "
                        "(stylus; default 131072, 0 skips it)")
    g.add_argument("--n-dense", type=count, default=gs("n_dense"), help="random samples of the dense constraint check")
    st = g.add_argument_group("stylus constraints")
    st.add_argument("--mode", choices=("plane", "ring", "free"), default=None,
                    help=f"base points: anywhere in z=0, on a common ring, or free 3D within --z-range "
                         f"(default: {gc('mode')})")
    st.add_argument("--radius-max", type=real, default=None, metavar="MM",
                    help=f"base points within this of the ring centre, mm (default: {gc('radius_max'):g})")
    st.add_argument("--z-range", type=real, nargs=2, default=None, metavar=("LO", "HI"),
                    help=f"free mode heights, mm (default: {gc('z_range')[0]:g} {gc('z_range')[1]:g})")
    st.add_argument("--rod-range", type=real, nargs=2, default=None, metavar=("LO", "HI"),
                    help=f"rod lengths, mm (default: {gc('rod_range')[0]:g} {gc('rod_range')[1]:g})")
    st.add_argument("--min-sigma-j", type=real, default=None,
                    help=f"least smallest singular value of J over the workspace (default: {gc('min_sigma_j'):g})")
    ge = g.add_argument_group("constraints of the other mechanisms")
    ge.add_argument("--parameters", type=_names, default=None, metavar="A,B",
                    help="design parameters to move (default: all the mechanism's, e.g. gough_stewart: "
                         "base_points,platform_points; delta: base_radius,effector_radius,upper_arm,forearm)")
    ge.add_argument("--relative-range", type=real, default=None,
                    help=f"each moving entry within the given value +- this times its field's size "
                         f"(default: {dc('relative_range'):g})")
    ge.add_argument("--max-condition", type=real, default=None,
                    help=f"largest cond J over the workspace (default: {go.CONDITION_FACTOR:g} x the given geometry's)")
    ge.add_argument("--actuator-range", type=real, nargs=2, default=None, metavar=("LO", "HI"),
                    help="allowed actuator coordinates over the workspace, in the mechanism's actuator units, not "
                         "degrees: gough_stewart leg lengths in mm, delta motor angles in rad (default: none)")


def _bar(total, disable):
    from tqdm import tqdm

    return tqdm(total=total, disable=True if disable else None, dynamic_ncols=True)


def _fmt(e: dict) -> str:
    s, r = e["sigma_e"], e["rho"]
    return (f"sigma(E) worst {s['worst']:.4f} p99 {s['p99']:.4f} median {s['median']:.4f} | "
            f"rho worst {r['worst']:.4f} p99 {r['p99']:.4f} median {r['median']:.4f} | "
            f"rho<=rho* {100 * e['fraction_rho_le_target']:.1f}%")


def _option(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def constraints_from_args(args, geometry):
    """The geometry constraints the options describe: :class:`GeometryConstraints` for the
    stylus, :class:`DesignConstraints` otherwise; ``ValueError`` for an option of the other kind."""
    from ..design import _geometry_opt as go

    stylus = geometry.name == "stylus"
    own, other = (STYLUS_OPTIONS, GENERIC_OPTIONS) if stylus else (GENERIC_OPTIONS, STYLUS_OPTIONS)
    wrong = [d for d in other if getattr(args, d, None) is not None]
    if wrong:
        kind = "the stylus's" if not stylus else "the other mechanisms'"
        raise InputError(f"{_option(wrong[0])} is one of {kind} constraint options; the {geometry.name} mechanism "
                         f"takes {', '.join(_option(d) for d in own)}, --min-separation and --margin")
    for name in ("radius_max", "min_separation", "margin", "min_sigma_j", "z_range", "rod_range", "relative_range",
                 "max_condition", "actuator_range"):
        vals = getattr(args, name, None)
        if vals is not None and not all(abs(v) <= 1e6 for v in (vals if isinstance(vals, (list, tuple)) else [vals])):
            raise InputError(f"{_option(name)} must be within 1e6, got {vals}")
    given = {field: getattr(args, dest) for dest, field in own.items() if getattr(args, dest) is not None}
    for dest in ("min_separation", "margin"):
        if getattr(args, dest) is not None:
            given[dest] = getattr(args, dest)
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    cls = go.GeometryConstraints if stylus else go.DesignConstraints
    return cls(optimize_nominal=args.optimize_nominal, project_start=args.project_start, **given)


def _plan(args) -> dict:
    """Every input and setting of the run, checked (nothing computed)."""
    from ..design import _geometry_opt as go
    from ..design import _objectives as obj
    from ..design import _placement as pl
    from ..design import _table as tb

    ps_default = lambda name: field_default(pl.PlacementSettings, name)  # noqa: E731

    check_range("--held-out-factor", args.held_out_factor, 5, 1000)
    check_range("--steps", args.steps, 0, MAX_STEPS)
    check_range("--seed", args.seed, 0, 2**63 - 1)
    geometry = load_geometry(args.geometry)
    workspace = workspace_from_bounds(geometry, args.bounds)
    cls = pl.PlacementSettings if args.target == "nominals" else go.GeometrySettings
    if args.smooth == "lse":
        default_t = field_default(cls, "smooth").parameter
        smooth = obj.Smooth("lse", default_t if args.smooth_parameter is None else args.smooth_parameter)
    else:
        smooth = obj.Smooth("cvar", DEFAULT_CVAR if args.smooth_parameter is None else args.smooth_parameter)
    plan = {"geometry": geometry, "workspace": workspace, "smooth": smooth}
    if args.target == "nominals":
        from ..design import _design as de

        check_range("--count", args.count, 1, MAX_COUNT)
        check_range("--starts", args.starts, 1, 64)
        if args.count_max is not None and not args.search_count and args.certify_target is None:
            raise InputError("--count-max bounds the search of --search-count or --certify-target; give one of them")
        if args.count_max is None:  # resolved into args, as the defaults were, for the run's fingerprint
            args.count_max = function_default(de.smallest_count, "count_max")
        check_range("--count-max", args.count_max, 1, MAX_COUNT)
        if args.selection != "table" and (args.table_shape is not None or args.table_training is not None):
            raise InputError(f"{'--table-shape' if args.table_shape is not None else '--table-training'} sets the "
                             "table of --selection table; --selection nearest has none")
        if args.table_training is None:
            args.table_training = "table"
        for name in ("n_base", "n_selection", "n_pool", "n_hard", "batch", "probes"):
            check_range(_option(name), getattr(args, name), 0 if name == "probes" else 1, MAX_SAMPLES)
        check_range("--rounds", args.rounds, 1, 1000)
        if args.corner_rounds is not None:
            if args.selection != "table" or args.table_training != "table":
                raise InputError("--corner-rounds polishes placements trained on the table (--selection table "
                                 "--table-training table)")
            check_range("--corner-rounds", args.corner_rounds, 0, 1000)
        check_range("--certify-budget", args.certify_budget, 1, 1 << 26)
        if args.selection == "table" and args.assignment is not None:
            raise InputError("--assignment sets the training of --selection nearest; --table-training sets that of "
                             "--selection table")
        if args.certify_target is not None and not 0 < args.certify_target < 1:
            raise InputError(f"--certify-target must lie in (0, 1), got {args.certify_target:g}")
        plan["table_shape"] = (tb.default_shape(geometry) if args.table_shape is None
                               else tb.parse_shape(args.table_shape, geometry))
        if args.selection == "table":
            check_range("--table-shape cells", math.prod(plan["table_shape"]), 1, 1 << 20)
        plan["samples"] = pl.TrainingSamples(args.n_base, args.n_selection, args.n_pool, args.n_hard, args.rounds)
        check_range("--held-out-factor x the training samples", args.held_out_factor * plan["samples"].total, 1,
                    16 * MAX_SAMPLES, " (use fewer or smaller sample sets)")
        plan["settings"] = pl.PlacementSettings(objective=args.objective, smooth=smooth, steps=args.steps,
                                                batch=args.batch, probes=args.probes,
                                                assignment=args.table_training if args.selection == "table"
                                                else args.assignment or ps_default("assignment"),
                                                table_shape=plan["table_shape"] if args.selection == "table" else None,
                                                learning_rate=args.learning_rate,
                                                corner_rounds=ps_default("corner_rounds") if args.corner_rounds is None
                                                else args.corner_rounds)
    else:
        for name in ("n_train", "n_dense"):
            check_range(_option(name), getattr(args, name), 1, MAX_SAMPLES)
        if args.workspace_budget is not None:
            if geometry.name != "stylus":
                raise InputError(f"--workspace-budget sets the stylus's certified workspace-wide rule; the "
                                 f"{geometry.name} mechanism reports none")
            check_range("--workspace-budget", args.workspace_budget, 0, 1 << 24)
        if getattr(args, "z_range", None) is not None and (args.mode or field_default(go.GeometryConstraints, "mode")) != "free":
            raise InputError("--z-range sets the heights of --mode free; the base points of the other modes lie "
                             "in z = 0")
        plan["constraints"] = constraints_from_args(args, geometry)
        plan["settings"] = go.GeometrySettings(objective=args.objective, smooth=smooth, steps=args.steps,
                                               n_train=args.n_train, n_dense=args.n_dense,
                                               learning_rate=args.learning_rate)
        # The start must be a valid, representable geometry for these constraints and objective.
        go.check_start(geometry, plan["constraints"], workspace, plan["settings"])
    return plan


def _fingerprint(args, plan) -> str:
    from ..mechanisms._io import geometry_to_dict

    skip = {"out", "overwrite", "dry_run", "no_progress", "no_plot", "geometry", "_module", "command"}
    return settings_fingerprint(f"optimize {args.target}", geometry=geometry_to_dict(plan["geometry"]),
                                arguments={k: v for k, v in sorted(vars(args).items()) if k not in skip})


def run(args) -> int:
    import jax

    plan = _plan(args)
    command, outputs, fp = f"optimize {args.target}", OUTPUTS[args.target], _fingerprint(args, plan)
    if getattr(args, "dry_run", False):
        check_output(args, command, outputs, fp)
        return print_dry_run(command, [f"{plan['geometry'].name}, {args.steps} steps; writes {', '.join(outputs)} "
                                       f"in {args.out}"])
    t0 = time.perf_counter()
    with claim_output(args, command, outputs, fp) as folder:
        folder.mark(fingerprint=fp, complete=False)
        if args.target == "nominals":
            code = _run_nominals(args, folder, jax, plan)
        else:
            code = _run_geometry(args, folder, jax, plan)
        folder.mark(complete=True)
    print(f"done in {time.perf_counter() - t0:.1f} s; outputs in {args.out}")
    return code


def _workspace_json(geometry, workspace) -> dict:
    import numpy as np

    return {"axes": list(geometry.workspace_axes), "units": list(geometry.workspace_units),
            "lower": np.asarray(workspace.lower, np.float64).tolist(),
            "upper": np.asarray(workspace.upper, np.float64).tolist()}


def _run_nominals(args, folder, jax, plan) -> int:
    import numpy as np

    from ..design import _design as de
    from ..design import _placement as pl
    from ..design import _table as tb
    from ..plots import _plot_design as plot

    t0 = time.perf_counter()
    geometry, workspace, smooth = plan["geometry"], plan["workspace"], plan["smooth"]
    samples, settings, shape = plan["samples"], plan["settings"], plan["table_shape"]
    table_rule = args.selection == "table"
    key = jax.random.key(args.seed)
    print(f"{geometry.name}: workspace {_workspace_json(geometry, workspace)}")
    rule_text = (f"table of {'x'.join(map(str, shape))} cells over ({', '.join(geometry.workspace_axes)})"
                 if table_rule else "nearest nominal in the Theorem's metric")
    print(f"selection rule: {rule_text}")
    placement = de.place_nominals(key, geometry, workspace, args.count, samples=samples, settings=settings,
                                  starts=args.starts, progress=lambda n: _bar(n, args.no_progress))
    held = de.held_out_set(key, workspace, samples, geometry, args.held_out_factor)
    ekey = jax.random.fold_in(key, 1 << 21)
    # The sampled tables are assigned on the selection set (never on the held-out set).
    assign = samples.selection_set(key, workspace, geometry)
    print(f"held-out: {held.shape[0]} poses, disjoint from the {samples.total} the optimiser saw")
    print(f"chosen on the selection set: {placement.chosen} (worst sigma(E) {placement.selection_worst:.4f})")

    tables = {}  # label -> the candidate's table, computed once
    # Fresh poses after the held-out set's indices, which nothing trained on, no table is
    # assigned on and the held-out figures never see: they pick the result among the candidates.
    score_set = (pl.sample_box(key, workspace, 2 * samples.n_pool, geometry,
                               start=samples.held_out_start + held.shape[0]) if table_rule else None)

    def table_of(label, noms):
        # Assigned on the selection set and the cells' corners (docs/tables.md#corners), for every candidate.
        if label not in tables:
            tables[label] = tb.sampled_table(geometry, noms, assign, shape, workspace, corners=True)
        return tables[label]

    def evaluate(label, noms):
        # Table rule: each candidate with its own table, assigned on the selection set (sampled); the
        # certified tables of the result and of the best baseline follow below.
        return de.evaluate_nominals(geometry, noms, held, ekey, table=table_of(label, noms) if table_rule else None)

    chosen_nominals, table_scores = placement.nominals, None
    if table_rule:
        # Placement trains on a table fitted to training poses (or, with --table-training best, on each
        # pose's best nominal); the file holds a table of `shape` assigned on the selection set. So the
        # result is the candidate (the optimised set or a baseline) whose own table scores lowest on
        # fresh samples (score_set).
        cands = {"optimised": placement.nominals, **placement.baselines}
        def table_score(label, cn):
            return float(np.max(tb.sigma_e_table(geometry, cn, table_of(label, cn), score_set)))

        scored = de.side_by_side([functools.partial(table_score, label, cn) for label, cn in cands.items()],
                                 lapack_batch=args.count)
        table_scores = dict(zip(cands, scored))
        pick = min(table_scores, key=table_scores.get)
        chosen_nominals = cands[pick]
        print(f"with its table, the lowest worst sigma(E) on {score_set.shape[0]} fresh samples: {pick} "
              f"({table_scores[pick]:.4f}; optimised {table_scores['optimised']:.4f})")
        if pick != "optimised":
            print(f"  the result is {pick}: on a {'x'.join(map(str, shape))} table it beats the optimised set")
    grids = [k for k in placement.baselines if k.startswith("grid")]
    ranked = sorted(grids, key=placement.selection_scores.get)
    # At M = 8 every 2x2x2 grid (three of the axes at their quarter points), then the three
    # grids that scored best on the selection set and the optimiser's starts.
    chosen = [k for k in grids if k.startswith("grid 2x2x2 ")] + ranked[:3] + [k for k in placement.starts if k in grids]
    labels = ["optimised", "centre (M=1)"] + list(dict.fromkeys(chosen))
    labels += ["k-means"] if "k-means" in placement.baselines else []
    centre = pl.centre_nominals(workspace, geometry)
    tasks = [functools.partial(evaluate, "optimised", placement.nominals),
             functools.partial(de.evaluate_nominals, geometry, centre, held, ekey)]
    tasks += [functools.partial(evaluate, label, placement.baselines[label]) for label in labels[2:]]

    def done(i, result):
        label = labels[i]
        print(f"  {label}{f' ({args.count})' if label == 'optimised' else ''}: {_fmt(result)}")

    # Side by side, the same figures; the centre (M = 1) compiles its own programs beside the first.
    results = dict(zip(labels, de.side_by_side(tasks, done, lapack_batch=args.count, lead=2)))
    same_m = {k: v for k, v in results.items() if k != "optimised" and (k != "centre (M=1)" or args.count == 1)}
    best = min(same_m, key=lambda k: same_m[k]["sigma_e"]["worst"]) if same_m else None
    gain = None
    if best is not None:
        b, o = same_m[best]["sigma_e"]["worst"], results["optimised"]["sigma_e"]["worst"]
        gain = 100.0 * (b - o) / b
        print(f"best baseline at M={args.count}: {best}; held-out worst sigma(E) gain {gain:.1f} %")
    noms = np.asarray(chosen_nominals, np.float64)
    certificate, certified = None, {}
    if table_rule:
        sampled = table_of(pick, chosen_nominals)
        cert = tb.certify_table(geometry, noms, workspace, shape, d=de.ERROR_MM, budget=args.certify_budget,
                                prefer=sampled.assignment)
        certificate = cert.summary()
        certified["result"] = certificate["certified_workspace_rho"]
        if pick in results and tb.same_table(sampled, cert.table):
            # The same nominals, poses, key and table as an evaluation above: the same figures.
            results["result (certified table)"] = dict(results[pick])
        else:
            results["result (certified table)"] = de.evaluate_nominals(geometry, noms, held, ekey, table=cert.table)
        print(f"  result ({pick}), certified table: {_fmt(results['result (certified table)'])}")
        print(f"certified workspace-wide rho (d = {de.ERROR_MM:g} mm): {_rate(cert.value)}; sub-cell sigma(E) "
              f"found up to {certificate['max_lower']:.4f} with the assigned nominals, >= {cert.best_lower:.4f} "
              f"with any ({cert.evaluations} sub-cells, {cert.seconds:.1f} s)")
        if best is not None and best in placement.baselines and best != pick:
            bn = placement.baselines[best]
            bc = tb.certify_table(geometry, np.asarray(bn), workspace, shape, d=de.ERROR_MM, budget=args.certify_budget,
                                  prefer=table_of(best, bn).assignment)
            certified[best] = bc.summary()["certified_workspace_rho"]
            print(f"  {best}: certified workspace-wide rho {_rate(bc.value)}")
        memory = tb.memory_bytes(cert.table, noms.shape[0], geometry.n)
        print(f"an embedded loop stores {memory['jinv_float32']} B of J0^-1 (float32) and a {memory['table']} B table")
    r_star, k_refresh = de.r_star_and_k(geometry)
    out = {
        "mechanism": geometry.name,
        "workspace": _workspace_json(geometry, workspace),
        "count": args.count,
        "objective": args.objective,
        "seed": args.seed,
        "selection": args.selection,
        "assignment_rule": (f"table: the pose's cell of {'x'.join(map(str, shape))} over the map coordinates; "
                            "baselines and 'optimised' each with its table assigned on the selection set and the "
                            "cells' corners, "
                            "'result (certified table)': the set written to nominals.json (the candidate whose table "
                            "scored lowest on fresh samples, disjoint from training and held-out), with its certified table"
                            if table_rule else "nearest nominal in the Theorem's metric (Mechanism.distance)"),
        "settings": {"steps": args.steps, "smooth": [smooth.kind, smooth.parameter], "assignment": settings.assignment,
                     "learning_rate": settings.learning_rate, "starts": args.starts,
                     "probes": args.probes, "n_selection": args.n_selection,
                     **({"corner_rounds": settings.corner_rounds, "corner_steps": settings.corner_steps,
                         "corner_top": settings.corner_top, "corner_learning_rate": settings.corner_learning_rate}
                        if table_rule and settings.assignment == "table" else {})},
        "training_samples": samples.total,
        "held_out_samples": int(held.shape[0]),
        "held_out": results,
        "chosen": placement.chosen,
        "starts": list(placement.starts),
        "chosen_selection_worst": placement.selection_worst,
        "best_baseline": best,
        "gain_worst_sigma_e_percent": gain,
        "selection_scores": placement.selection_scores,
        "paper_rule": {"r_star_mm": r_star, "K_intervals": k_refresh, "rho_target": de.RHO_TARGET, "d_mm": de.ERROR_MM,
                       "constants": de.rule_name(geometry)},
        "trace_count": placement.history["trace_count"],
    }
    if table_rule:
        out["table_shape"] = list(shape)
        out["result"] = pick
        out["table_scores"] = table_scores
        out["certified_workspace_rho"] = certified
        out["certificate"] = {k: v for k, v in certificate.items() if k != "cells"}
        out["memory_bytes"] = memory
    if args.search_count:
        out["count_search"] = de.smallest_count(key, geometry, workspace, samples=samples, settings=settings,
                                                count_max=args.count_max, factor=args.held_out_factor,
                                                progress=None if args.no_progress else print)
        print(f"smallest M with held-out worst rho <= {de.RHO_TARGET}: {out['count_search']['smallest']}")
    if args.certify_target is not None:
        print(f"smallest M with a certified workspace-wide rho <= {args.certify_target:g} (d = {de.ERROR_MM:g} mm):")
        found = tb.smallest_certified_count(key, geometry, workspace, rho_target=args.certify_target, d=de.ERROR_MM,
                                            count_max=args.count_max, budget=args.certify_budget, samples=samples,
                                            progress=print)
        found.pop("certificate")
        out["certify_target"] = found
        bestc = found["best_certified"]
        print(f"smallest certified M: {found['smallest_certified']} (best certified rho "
              f"{_rate(bestc['certified_workspace_rho'])} at M = {bestc['count']}); smallest M with a held-out worst "
              f"rho <= {args.certify_target:g}: {found['smallest_sampled']}")
    out["run_time_s"] = time.perf_counter() - t0
    # The poses are in the mechanism's chart (a platform's rotation in rad, whatever the key
    # says), the table's edges in its map coordinates (degrees for angles).
    extra = {"mechanism": geometry.name, "pose_units": list(geometry.pose_units)}
    if table_rule:
        extra.update(table=cert.table.to_dict(), table_units=list(geometry.workspace_units),
                     certified_workspace_rho=certificate["certified_workspace_rho"], certificate=certificate)
    folder.write_json("nominals.json", {"nominal_poses_mm": noms.tolist(), "count": int(noms.shape[0]), **extra})
    folder.write_json("result.json", _to_json(out))
    folder.write_json("history.json", _to_json(placement.history))
    if not args.no_plot:
        with folder.stage("history.png") as tmp:
            plot.plot_history(placement.history, tmp, f"nominal placement, M = {args.count}")
        with folder.stage("comparison.png") as tmp:
            plot.plot_comparison(results, tmp, f"held-out figures, M = {args.count} ({held.shape[0]} poses)")
    return 0


def _rate(v) -> str:
    return "none (a cell has no bound)" if v is None or v == float("inf") else f"{v:.4f}"


def _run_geometry(args, folder, jax, plan) -> int:
    from ..design import _design as de
    from ..design import _geometry_opt as go
    from ..mechanisms._io import geometry_to_dict
    from ..plots import _plot_design as plot

    t0 = time.perf_counter()
    geometry, workspace, c, s = plan["geometry"], plan["workspace"], plan["constraints"], plan["settings"]
    key = jax.random.key(args.seed)
    print(f"{geometry.name}: workspace {_workspace_json(geometry, workspace)}")
    bar = _bar(args.steps, args.no_progress)
    res = go.optimize_geometry(key, geometry, workspace, c, s, progress=bar)
    bar.close()
    if res.start_moved:
        how = " (--project-start)" if getattr(args, "project_start", False) else ""
        print(f"note: the optimiser started from the nearest geometry its parameters represent, which moved the "
              f"given one by up to {res.start_moved:.6g} (chart units: mm, rad){how}; the 'before' figures are of "
              "the geometry as given")
    held = go.held_out_poses(key, workspace, geometry, s, args.held_out_factor)
    ekey = jax.random.fold_in(key, 1 << 21)
    before = de.evaluate_nominals(res.start, res.start.nominal[None], held, ekey)
    after = de.evaluate_nominals(res.geometry, res.geometry.nominal[None], held, ekey)
    print(f"held-out: {held.shape[0]} poses, disjoint from the {s.n_train + s.n_dense} the optimiser saw")
    print(f"  before: {_fmt(before)}")
    print(f"  after:  {_fmt(after)}")
    print(f"  active constraints: {', '.join(res.active) or 'none'}")
    b, a = before["sigma_e"]["worst"], after["sigma_e"]["worst"]
    rb, kb = de.r_star_and_k(res.start)
    ra, ka = de.r_star_and_k(res.geometry)
    print(f"  refresh rule (rho* {de.RHO_TARGET}, d {de.ERROR_MM} mm, vT {de.STEP_MM} mm, {de.rule_name(res.start)}): "
          f"r* {rb:.3f} -> {ra:.3f} mm, K {kb} -> {ka}")
    rule = _workspace_rules(res, workspace, args.workspace_budget)
    if rule:
        b_, a_ = rule["before"], rule["after"]
        print(f"  certified over the workspace: K_ws {b_['K_workspace']} -> {a_['K_workspace']} (smallest pointwise "
              f"{b_['K_upper']} -> {a_['K_upper']}); worst cond J {res.figures['before']['worst_cond_j']:.3f} -> "
              f"{res.figures['after']['worst_cond_j']:.3f}")
    path = folder.write_json("geometry.json", geometry_to_dict(res.geometry))
    start_path = folder.write_json("geometry-start.json", geometry_to_dict(res.start))
    out = {
        "mechanism": geometry.name,
        "workspace": _workspace_json(geometry, workspace),
        "objective": args.objective,
        "seed": args.seed,
        "constraints": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(c).items()},
        "resolved_limits": res.limits,
        "start_moved": res.start_moved,
        "held_out_samples": int(held.shape[0]),
        "before": before,
        "after": after,
        "gain_worst_sigma_e_percent": 100.0 * (b - a) / b,
        "dense_check_figures": res.figures,
        "paper_rule": {"before": {"r_star_mm": rb, "K_intervals": kb}, "after": {"r_star_mm": ra, "K_intervals": ka},
                       "rho_target": de.RHO_TARGET, "d_mm": de.ERROR_MM, "vT_mm": de.STEP_MM,
                       "constants": de.rule_name(res.start)},
        "workspace_rule": rule,
        "slacks_dense": res.slacks,
        "slacks_dense_start": res.start_slacks,
        "active_constraints": res.active,
        "backtracked_fraction": res.backtracked,
        "trace_count": res.trace_count,
        "run_time_s": time.perf_counter() - t0,
        # Both over the optimiser's box: a map's default box follows its geometry's nominal,
        # which --optimize-nominal moves.
        "maps": f"hapjax map --geometry {start_path} {_bounds_text(geometry, workspace)}  and  "
                f"hapjax map --geometry {path} {_bounds_text(geometry, workspace)}",
    }
    folder.write_json("result.json", _to_json(out))
    folder.write_json("history.json", _to_json(res.history))
    if not args.no_plot:
        with folder.stage("history.png") as tmp:
            plot.plot_history({"geometry": res.history}, tmp, f"{geometry.name} geometry optimisation")
        with folder.stage("comparison.png") as tmp:
            plot.plot_comparison({"before": before, "after": after}, tmp,
                                 f"held-out figures, single nominal ({held.shape[0]} poses)")
    print(f"before/after maps: {out['maps']}")
    return 0


def _bounds_text(geometry, workspace) -> str:
    """``--bounds AXIS=LO,HI`` for every map coordinate of ``workspace`` (exact floats)."""
    return " ".join(f"--bounds {a}={float(lo)!r},{float(hi)!r}"
                    for a, lo, hi in zip(geometry.workspace_axes, workspace.lower, workspace.upper))


def _workspace_rules(res, workspace, budget=None) -> dict | None:
    """The certified workspace-wide refresh rule (``hj.bounds.workspace_refresh``, ``budget``
    cell evaluations, default the route's) of the given and the optimised geometry, for a
    mechanism with Lemma constants (about 10 s each at the default); ``None`` otherwise or for
    a budget of 0."""
    from ..theory import _bounds
    from ..theory import _workspace_rule as wr

    budget = wr.DEFAULT_BUDGET["lemma"] if budget is None else budget
    if not _bounds.has_lemma_constants(res.geometry) or budget == 0:
        return None
    out = {}
    for label, m in (("before", res.start), ("after", res.geometry)):
        w = wr.workspace_refresh(m, workspace, budget=budget)
        out[label] = {"K_workspace": w.k_workspace, "r_star_workspace_mm": w.r_star_mm, "K_upper": w.k_upper,
                      "exact": w.exact, "tightest_nominal_pose": w.tightest_pose.tolist(), "cells": w.cells}
    out["rule"] = wr.RefreshRule().as_dict()
    out["budget"] = budget
    return out


def _to_json(obj):
    """Strict JSON values (a non-finite float becomes ``None``)."""
    from ..theory._reproduce import to_json

    return to_json(obj)
