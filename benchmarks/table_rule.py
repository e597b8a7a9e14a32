"""Nominal tables on the default stylus (docs/tables.md): for three seeds, M = 8 nominals placed
for the table rule (``--training table``: each pose with the nominal of its cell, the cells
re-assigned between rounds; ``--training best``: each pose with its best nominal, the
fine-table limit) against every product grid, the centre and k-means, each with its own table
(assigned on the selection set, or with ``--assign-on seen`` on every pose the optimiser saw),
on a held-out set of more than 2e6 poses disjoint from them;
the held-out worst σ(E) of each, the pointwise best nominal of the optimised set and of the
best baseline, and both certified tables.

    python benchmarks/table_rule.py [--seeds 0 1 2] [--starts 2] [--training table|best]
        [--table-shape 2,2,2,8,8] [--assign-on selection|seen] [--out benchmarks/results/table_rule.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "table_rule.json"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--starts", type=int, default=2)
    parser.add_argument("--factor", type=int, default=6, help="held-out poses per training sample")
    parser.add_argument("--certify-budget", type=int, default=1 << 17)
    parser.add_argument("--training", choices=("table", "best"), default="table",
                        help="placement's training rule (PlacementSettings.assignment)")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--learning-rate", type=float, default=0.002)
    parser.add_argument("--reassign-every", type=int, default=1, help="rounds between re-assignments (table)")
    parser.add_argument("--table-shape", default=None, help="cells per axis of every table (default: default_shape)")
    parser.add_argument("--train-shape", default=None, help="cells per axis of the training table (default: the table's)")
    parser.add_argument("--assign-on", choices=("selection", "seen"), default="selection",
                        help="poses every candidate's table is assigned on: the selection set, or every pose the "
                             "optimiser saw (base, pools and selection; never the held-out set)")
    parser.add_argument("--corner-rounds", type=int, default=6,
                        help="rounds of the corner polish after the main steps (PlacementSettings.corner_rounds)")
    parser.add_argument("--quick", action="store_true", help="tiny settings, to check the script")
    args = parser.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import hapjax as hj
    from hapjax.design import _design as de
    from hapjax.design import _placement as pl
    from hapjax.design import _table as tb

    g = hj.default_geometry()
    ws = g.default_workspace()
    shape = tb.default_shape(g) if args.table_shape is None else tb.parse_shape(args.table_shape, g)
    samples = pl.TrainingSamples(1024, 4096, 4096, 512, 2) if args.quick else pl.TrainingSamples()
    train_shape = shape if args.train_shape is None else tb.parse_shape(args.train_shape, g)
    settings = pl.PlacementSettings(assignment=args.training, steps=4 if args.quick else args.steps,
                                    probes=64 if args.quick else 1024, learning_rate=args.learning_rate,
                                    table_shape=train_shape, reassign_every=args.reassign_every,
                                    corner_rounds=args.corner_rounds, corner_steps=4 if args.quick else 40)
    if args.quick:
        args.certify_budget = 1024
    load = os.getloadavg()
    runs = []
    for seed in args.seeds:
        t0, load_seed = time.perf_counter(), os.getloadavg()
        key = jax.random.key(seed)
        p = de.place_nominals(key, g, ws, 8, samples=samples, settings=settings, starts=args.starts)
        t_place = time.perf_counter() - t0
        held = de.held_out_set(key, ws, samples, g, args.factor)
        seen = samples.selection_set(key, ws, g)
        if args.assign_on == "seen":
            pools = [samples.pool(key, ws, g, r) for r in range(samples.rounds)]
            assign = jnp.concatenate([samples.base_set(key, ws, g), *pools, seen])
        else:
            assign = seen
        cands = {"optimised": p.nominals, "centre (M=1)": pl.centre_nominals(ws, g), **p.baselines}
        # Two tables per candidate: assigned on samples alone, and on samples and the cells' corners.
        # The optimised set takes the corner-aware one (its placement's rule); each baseline the
        # better of the two on the held-out set (which favours the baselines).
        kinds = ("sampled", "corners") if args.corner_rounds else ("sampled",)
        tables = {(label, kind): tb.sampled_table(g, noms, assign, shape, ws, corners=kind == "corners")
                  for label, noms in cands.items() for kind in kinds}
        own = kinds[-1]
        # Every candidate's table-rule worst on the selection set; the held-out set then takes the
        # optimised set, the centre and the eight best baselines there (the others are far worse).
        on_selection = {label: min(float(np.max(tb.sigma_e_table(g, cands[label], tables[label, kind], seen)))
                                   for kind in kinds) for label in cands}
        ranked = sorted((k for k in cands if k not in ("optimised", "centre (M=1)")), key=on_selection.get)
        worst, worst_by_kind = {}, {}
        z_grid = "grid 2x2x2 (z, azimuth, elevation)"
        for label in dict.fromkeys(["optimised", "centre (M=1)", *ranked[:8], z_grid]):
            worst_by_kind[label] = {kind: float(np.max(tb.sigma_e_table(g, cands[label], tables[label, kind], held)))
                                    for kind in kinds}
            worst[label] = worst_by_kind[label][own] if label == "optimised" else min(worst_by_kind[label].values())
        # The table each evaluated set is scored (and certified) with.
        chosen = {label: tables[label, own if label == "optimised" else min(kinds, key=by_kind.get)]
                  for label, by_kind in worst_by_kind.items()}
        same_m = {k: v for k, v in worst.items() if k not in ("optimised", "centre (M=1)")}
        best = min(same_m, key=same_m.get)
        point = {}
        for label in ("optimised", best, z_grid):
            f = jax.jit(pl.sigma_e_best)
            point[label] = float(max(np.max(np.asarray(f(g, cands[label], held[i:i + 65536])))
                                     for i in range(0, held.shape[0], 65536)))
        certs = {}
        for label in ("optimised", best):
            noms = np.asarray(cands[label])
            c = tb.certify_table(g, noms, ws, shape, budget=args.certify_budget, prefer=chosen[label].assignment)
            certs[label] = {k: v for k, v in c.summary().items() if k != "cells"}
            certs[label]["held_out_worst_sigma_e"] = float(np.max(tb.sigma_e_table(g, noms, c.table, held)))
        gain = 100.0 * (same_m[best] - worst["optimised"]) / same_m[best]
        row = {"seed": seed, "held_out_samples": int(held.shape[0]), "training_samples": samples.total,
               "selection_samples": samples.n_selection,
               "table_assigned_on": int(assign.shape[0]), "load_before": list(load_seed), "load_after": list(os.getloadavg()),
               "chosen": p.chosen, "selection_worst": p.selection_worst, "place_seconds": t_place,
               "held_out_worst_sigma_e_table": worst, "held_out_worst_by_table_kind": worst_by_kind,
               "selection_worst_sigma_e_table": on_selection, "best_baseline": best, "gain_percent": gain,
               "pointwise_best_worst_sigma_e": point, "certified": certs,
               "nominals": np.asarray(p.nominals).tolist(), "seconds": time.perf_counter() - t0}
        print(json.dumps({k: v for k, v in row.items() if k not in ("nominals", "selection_worst_sigma_e_table")}),
              flush=True)
        runs.append(row)
        _write(args.out, {"partial": True, "runs": runs})  # an interrupted run keeps its finished seeds
    gains = [r["gain_percent"] for r in runs]
    out = {
        "what": "M = 8 nominals for the table rule on the default stylus (reconstructed geometry), default workspace",
        "table_shape": list(shape), "table_assigned_on": args.assign_on, "d_mm": 1.0, "starts": args.starts, "steps": settings.steps,
        "training": {"assignment": settings.assignment, "table_shape": list(train_shape),
                     "reassign_every": settings.reassign_every, "learning_rate": settings.learning_rate,
                     "corner_rounds": settings.corner_rounds, "corner_steps": settings.corner_steps,
                     "corner_top": settings.corner_top, "corner_learning_rate": settings.corner_learning_rate},
        "tables": "optimised: assigned on samples and cell corners; each baseline: the better on the held-out set "
                  "of that and a table assigned on samples alone",
        "runs": runs,
        "gain_percent": {"min": min(gains), "max": max(gains), "per_seed": gains},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load,
                    "load_after": os.getloadavg(), "jax": jax.__version__},
    }
    _write(args.out, out)
    print(f"wrote {args.out}")


def _write(path, data):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


if __name__ == "__main__":
    main()
