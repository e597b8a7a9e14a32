"""Where does one fixed Jacobian converge? A coarse convergence map, printed as a table.

Runs the fixed-Jacobian estimator (8 iterations, initial errors of 1 mm) over the default
workspace of the default geometry (a reconstruction of the paper's device), folds the
measured worst-case rate ρ̂ into cells over azimuth x elevation, and checks the Theorem on
the ball of radius 6 mm. For full-size maps with heatmaps use ``hapjax map``.

    python examples/workspace_map.py [--samples 200000]
"""

import argparse

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import hapjax as hj  # noqa: E402


def main(samples: int) -> None:
    g = hj.default_geometry()
    spec = hj.MapSpec(samples=samples, axes=("azimuth", "elevation"), bins=5, worst_direction=True)
    m = hj.run_map(spec, g)
    worst = m["rho_max"].reshape(5, 5)
    az, el = m["edges"]
    print(f"worst measured rate ρ̂ per cell ({spec.n_samples} samples), rows: elevation, columns: azimuth")
    print("elev \\ az " + " ".join(f"{0.5 * (a + b):7.0f}" for a, b in zip(az[:-1], az[1:])))
    for j in reversed(range(5)):
        print(f"{0.5 * (el[j] + el[j + 1]):9.0f} " + " ".join(f"{worst[i, j]:7.3f}" for i in range(5)))
    print(f"divergent samples: {m['status_counts'][:, hj.Status.DIVERGED].sum()} of {m['count'].sum()}")

    ball = hj.MapSpec(kind="ball", r=6.0, samples=max(samples // 10, 100), axes=("x",), bins=1)
    b = hj.run_map(ball, g)
    bound = float(hj.bounds.rho(g, 6.0, 1.0))
    print(f"ball r = 6 mm: worst measured ρ̂ = {b['rho_max'].max():.4f} <= guaranteed ρ = {bound:.4f}: "
          f"{bool(b['rho_max'].max() <= bound)}")
    assert np.all(b["violations"] == 0)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=200_000)
    main(p.parse_args().samples)
