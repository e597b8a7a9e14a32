"""The designer's answer on the default stylus (docs/tables.md#smallest-m): the smallest number
of nominals M whose certified table has a certified workspace-wide ρ <= 0.5 at d = 1 mm (or the
best value reached up to M = 1024), beside the held-out worst measured ρ̂ under that table and
what an embedded loop stores, and the refresh policy's cost at the certified K_ws.

    python benchmarks/certified_count.py [--count-max 1024] [--out benchmarks/results/certified_count.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "certified_count.json"))
    parser.add_argument("--count-max", type=int, default=1024)
    parser.add_argument("--budget", type=int, default=1 << 17)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import hapjax as hj
    from hapjax.design import _table as tb
    from hapjax.theory import _workspace_rule as wr

    g = hj.default_geometry()
    load = os.getloadavg()
    t0 = time.perf_counter()
    found = tb.smallest_certified_count(jax.random.key(args.seed), g, rho_target=0.5, d=1.0, count_max=args.count_max,
                                        budget=args.budget, progress=print)
    found.pop("certificate")
    rule = wr.RefreshRule()
    ws = wr.workspace_refresh(g, rule=rule)
    refresh = {"K_workspace": ws.k_workspace, "inversions_per_s": (1.0 / (ws.k_workspace * rule.T)
                                                                   if ws.k_workspace else None),
               "jinv_bytes_float32": g.n * g.n * 4, "rule": rule.as_dict()}
    out = {"what": "smallest certified nominal table, default stylus (reconstructed geometry), default workspace",
           "seed": args.seed, "search": found, "refresh_policy": refresh, "seconds": time.perf_counter() - t0,
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load,
                       "load_after": os.getloadavg(), "jax": jax.__version__}}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: v for k, v in found.items() if k != "tried"}))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
