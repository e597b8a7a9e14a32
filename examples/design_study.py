"""Design study: where to put the nominal points, how many, and which base points.

1. one nominal: the workspace centre against an optimised placement;
2. M nominals for a few M: the best baseline (grids, k-means) against the optimiser;
3. the base points in the plane z = 0 under the default constraints.

Every figure is held-out (a sample set disjoint from, and 5x larger than, everything the
optimisers saw), with each pose using its nearest nominal in the Theorem's metric.

Run: python examples/design_study.py [--small]   (``hapjax optimize`` writes files and plots)
"""

import argparse
import os

import jax

jax.config.update("jax_enable_x64", True)

import hapjax as hj  # noqa: E402


def main(small: bool = False, counts=(1, 4, 8)) -> list[dict]:
    g, ws = hj.default_geometry(), hj.default_workspace()  # a reconstruction of the paper's device
    key = jax.random.key(0)
    if small:
        samples = hj.TrainingSamples(n_base=128, n_selection=256, n_pool=256, n_hard=32, rounds=2)
        place = hj.PlacementSettings(steps=6)  # the sizes of the CLI test: compilations are shared
        geo = hj.GeometrySettings(steps=4, n_train=128, n_dense=512)
    else:
        samples, place, geo = hj.TrainingSamples(), hj.PlacementSettings(), hj.GeometrySettings()
    held = hj.held_out_set(key, ws, samples, g)
    rows = []

    def row(study, label, geometry, nominals):
        e = hj.evaluate_nominals(geometry, nominals, held, jax.random.key(1))
        rows.append({"study": study, "M": int(nominals.shape[0]), "placement": label, **{
            "worst σ(E)": e["sigma_e"]["worst"], "p99 σ(E)": e["sigma_e"]["p99"], "worst ρ̂": e["rho"]["worst"],
            "median ρ̂": e["rho"]["median"], "ρ̂ ≤ 0.5": e["fraction_rho_le_target"]}})

    for m in counts:
        p = hj.place_nominals(key, g, ws, m, samples=samples, settings=place, starts=1)
        base = {"centre": hj.centre_nominals(ws, g)} if m == 1 else {}
        best = min(p.selection_scores, key=p.selection_scores.get)  # chosen on training data only
        base[f"best baseline: {best}"] = p.baselines[best]
        for label, noms in base.items():
            row("placement", label, g, noms)
        row("placement", "optimised", g, p.nominals)

    res = hj.optimize_geometry(key, g, ws, hj.GeometryConstraints(), geo)
    # The geometry check draws its own training and dense sets; score it on poses beyond them.
    n_seen = geo.n_train + geo.n_dense
    held_g = hj.sample_workspace(key, ws, 5 * n_seen, g.stylus_length, start=n_seen)
    for label, gg in (("default geometry", res.start), ("optimised base points", res.geometry)):
        e = hj.evaluate_nominals(gg, gg.nominal[None], held_g, jax.random.key(1))
        rows.append({"study": "geometry", "M": 1, "placement": label, "worst σ(E)": e["sigma_e"]["worst"],
                     "p99 σ(E)": e["sigma_e"]["p99"], "worst ρ̂": e["rho"]["worst"], "median ρ̂": e["rho"]["median"],
                     "ρ̂ ≤ 0.5": e["fraction_rho_le_target"]})

    cols = ["worst σ(E)", "p99 σ(E)", "worst ρ̂", "median ρ̂", "ρ̂ ≤ 0.5"]
    print(f"{'study':10s} {'M':>3s}  {'placement':44s}" + "".join(f"{c:>11s}" for c in cols))
    for r in rows:
        print(f"{r['study']:10s} {r['M']:3d}  {r['placement'][:44]:44s}" + "".join(f"{r[c]:11.4f}" for c in cols))
    print(f"active constraints of the optimised geometry: {', '.join(res.active) or 'none'}")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", default=bool(os.environ.get("HAPJAX_SMALL")),
                        help="tiny sizes (seconds; also with HAPJAX_SMALL=1)")
    main(small=parser.parse_args().small)
