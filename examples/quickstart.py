"""Quick start: inverse kinematics, the paper's fixed-Jacobian estimator and its guaranteed rate.

Run: python examples/quickstart.py [--poses N]
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import hapjax as hj  # noqa: E402


def main(poses: int = 100_000) -> dict:
    g = hj.default_geometry()  # a reconstruction of the paper's device
    key_pose, key_err = jax.random.split(jax.random.key(0))
    x = hj.sample_workspace(key_pose, hj.default_workspace(), poses, g.stylus_length)
    lengths = hj.rod_lengths(g, x)  # (n, 6) mm: stylus, rods 2..6
    x_init = x + hj.random_directions(key_err, (poses,), d=1.0)  # 1 mm initial errors
    sol = hj.fk_fixed_jacobian(g, lengths, x_init, iters=8)  # J0 fixed at the nominal pose
    exact = hj.fk_closed_form(g, lengths)
    err = jnp.linalg.norm(sol.x - x, axis=-1)
    out = {
        "status": hj.status_counts(sol.status),
        "median_error_mm": float(jnp.median(err)),
        "closed_form_max_error_mm": float(jnp.max(jnp.abs(exact.x - x))),
        "guaranteed_rate_r6_d1": float(hj.bounds.rho(g, 6.0, 1.0)),
    }
    for k, v in out.items():
        print(f"{k:26s} {v}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=100_000)
    main(parser.parse_args().poses)
