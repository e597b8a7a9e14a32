"""How fine the table must be (docs/tables.md#placement): for each seed of
``benchmarks/results/table_rule.json``, the optimised M = 8 nominals and the best grid
baselines on tables of several shapes, each assigned on every sample the optimiser saw (the
selection set and the mined pools, never the held-out set); the held-out worst σ(E) on the
same held-out set as ``table_rule.py``.

    python benchmarks/table_shapes.py [--runs benchmarks/results/table_rule.json] [--out benchmarks/results/table_shapes.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

SHAPES = ((2, 2, 2, 4, 4), (4, 4, 4, 4, 4), (4, 4, 4, 8, 8))


def main() -> None:
    here = os.path.dirname(__file__)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default=os.path.join(here, "results", "table_rule.json"))
    parser.add_argument("--out", default=os.path.join(here, "results", "table_shapes.json"))
    parser.add_argument("--factor", type=int, default=6)
    parser.add_argument("--baselines", type=int, default=3, help="best grid baselines (by held-out worst) per seed")
    args = parser.parse_args()
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import hapjax as hj
    from hapjax.design import _design as de
    from hapjax.design import _placement as pl
    from hapjax.design import _table as tb

    g = hj.default_geometry()
    ws = g.default_workspace()
    samples = pl.TrainingSamples()
    load = os.getloadavg()
    with open(args.runs) as f:
        runs = json.load(f)["runs"]
    out_runs = []
    for run in runs:
        t0 = time.perf_counter()
        key = jax.random.key(run["seed"])
        held = de.held_out_set(key, ws, samples, g, args.factor)
        seen = jax.numpy.concatenate([samples.selection_set(key, ws, g)]
                                     + [samples.pool(key, ws, g, r) for r in range(samples.rounds)])
        grids = [k for k in sorted(run["held_out_worst_sigma_e_table"], key=run["held_out_worst_sigma_e_table"].get)
                 if k.startswith("grid")][: args.baselines]
        cands = {"optimised": np.asarray(run["nominals"])}
        cands.update({k: pl.grid_nominals(ws, tb._grid_of(k, g), g) for k in grids})
        worst = {}
        for shape in SHAPES:
            label_shape = "x".join(map(str, shape))
            worst[label_shape] = {}
            for label, noms in cands.items():
                table = tb.sampled_table(g, noms, seen, shape, ws)
                worst[label_shape][label] = float(np.max(tb.sigma_e_table(g, noms, table, held)))
            print(run["seed"], label_shape, json.dumps(worst[label_shape]), flush=True)
        out_runs.append({"seed": run["seed"], "held_out_samples": int(held.shape[0]), "assigned_on": int(seen.shape[0]),
                         "held_out_worst_sigma_e": worst,
                         "pointwise_best_worst_sigma_e": run["pointwise_best_worst_sigma_e"],
                         "seconds": time.perf_counter() - t0})
    out = {"what": "held-out worst sigma(E) under tables of several shapes, default stylus (reconstructed geometry)",
           "shapes": [list(s) for s in SHAPES], "runs": out_runs,
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load,
                       "load_after": os.getloadavg(), "jax": jax.__version__}}
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
