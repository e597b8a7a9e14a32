"""The Pareto front of the certified workspace-wide refresh interval against the worst
``cond J`` over the workspace, for the stylus's default geometry (``hj.pareto_front``,
docs/design.md#pareto). Writes ``benchmarks/results/pareto.json`` and ``pareto.png``.

    python benchmarks/pareto.py [--seed 0] [--levels 4] [--out benchmarks/results/pareto.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--levels", type=int, default=4)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "pareto.json"))
    args = parser.parse_args()
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import hapjax as hj
    from hapjax.plots import _plot_design

    load = os.getloadavg()
    t = time.perf_counter()
    front = hj.pareto_front(jax.random.key(args.seed), hj.default_geometry(), levels=args.levels)
    seconds = time.perf_counter() - t
    for p in front["points"]:
        print(json.dumps(p), flush=True)
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average_start": load,
                       "load_average_end": os.getloadavg()},
           "seed": args.seed, "levels": args.levels, "seconds": seconds, "points": front["points"],
           "base_points_mm": [np.asarray(g.base_points).tolist() for g in front["geometries"]]}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    png = os.path.splitext(args.out)[0] + ".png"
    _plot_design.plot_pareto(front["points"], png, "stylus (reconstructed default): certified K_ws against cond J")
    print(f"wrote {args.out} and {png} in {seconds:.0f} s")


if __name__ == "__main__":
    main()
