"""The paper's Section 3 in a page: the design rule, the three bounds at r = 6 mm, and how
much better the estimator does than its guarantee (docs/theory.md#design-rules, docs/certified.md).

Run: python examples/reproduce_paper.py [--samples N]
(``hapjax reproduce`` does the full table and figure.)
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import hapjax as hj  # noqa: E402
from hapjax import bounds  # noqa: E402


def main(samples: int = 4096, budget: int = 131072) -> dict:
    g = hj.default_geometry()  # a reconstruction of the paper's device, not its published one
    v, T, rho_target = 2000.0, 0.25e-3, 0.5  # mm/s, s: the paper's rod speed and sensor interval
    d = float(bounds.initial_error(v, T))  # 2 v T = 1 mm
    r_star = float(bounds.r_star(g, rho_target, d))  # largest r with δ(r) + ε(r, d) <= ρ*
    r_cert = bounds.r_star_certified(g, rho_target, d, budget=budget, tol=0.05)
    r = 6.0
    x = jax.jit(hj.sample_ball, static_argnums=3)(jax.random.key(0), g.nominal, r, samples)  # end points within r
    e0 = bounds.worst_linear_direction(g, x, d)  # the error the linear iteration shrinks least
    measured = jax.jit(hj.measure_contraction, static_argnames="iters")(g, x, e0, iters=8)
    out = {
        "r_star_mm": r_star,
        "K": int(bounds.refresh_intervals(r_star, v, T)),
        "r_star_certified_mm": r_cert,
        "K_certified": int(bounds.refresh_intervals(r_cert, v, T)),
        "delta_analytic_r6": float(bounds.delta(g, r)),
        "delta_certified_r6": bounds.delta_certified(g, r, budget=budget).value,
        "delta_sampled_r6": float(bounds.delta_sampled(g, r, jax.random.key(1), samples=max(4096, 8 * samples))),
        "rho_analytic_r6": float(bounds.rho(g, r, d)),
        "rho_measured_max_r6": float(measured.rho_max.max()),
        "tau_us": 1e6 * float(bounds.time_constant(rho_target, T, 8)),
    }
    for k, val in out.items():
        print(f"{k:>22}: {val:.5g}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4096)
    main(parser.parse_args().samples)
