"""A rotary delta (the kinematics of desktop delta haptic devices): motor angles from the
effector position, the exact three-sphere forward kinematics, the fixed-Jacobian estimator,
and a convergence map over its workspace.

Run: python examples/delta.py [--poses N] [--samples N]
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hapjax as hj  # noqa: E402


def main(poses: int = 20_000, samples: int = 20_000) -> dict:
    g = hj.default_geometry("delta")  # pose (x, y, z) mm of the effector centre, z < 0
    key_pose, key_err = jax.random.split(jax.random.key(0))
    x = hj.sample_poses(key_pose, g, poses)
    theta = hj.inverse_kinematics(g, x)  # (n, 3) motor angles, rad
    exact = hj.fk_closed_form(g, theta)  # three-sphere intersection
    e = jax.random.normal(key_err, x.shape)
    x_init = x + e / jnp.linalg.norm(e, axis=-1, keepdims=True)  # 1 mm initial errors
    fixed = hj.fk_fixed_jacobian(g, theta, x_init, iters=8)
    c = hj.measure_contraction(g, x, x_init - x, iters=8)
    m = hj.run_map(hj.MapSpec(samples=samples, axes=("x", "z"), bins=4, worst_direction=True), g)
    out = {
        "closed_form_max_error_mm": float(jnp.max(jnp.abs(exact.x - x))),
        "fixed_jacobian_status": hj.status_counts(fixed.status),
        "fixed_jacobian_median_error_mm": float(jnp.median(jnp.linalg.norm(fixed.x - x, axis=-1))),
        "measured_worst_rho": float(jnp.max(c.rho_max)),
        "map_worst_rho": float(np.nanmax(m["rho_max"])),
    }
    for k, v in out.items():
        print(f"{k:32s} {v}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=20_000)
    parser.add_argument("--samples", type=int, default=20_000)
    a = parser.parse_args()
    main(a.poses, a.samples)
