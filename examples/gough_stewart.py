"""A Gough-Stewart 6-6 platform: inverse kinematics, the fixed-Jacobian estimator against
full Newton, a small convergence map, and the Dietmaier preset's assembly modes.

Run: python examples/gough_stewart.py [--poses N] [--samples N]
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hapjax as hj  # noqa: E402


def main(poses: int = 20_000, samples: int = 20_000) -> dict:
    g = hj.default_geometry("gough_stewart")  # pose (t mm, rotation vector rad)
    key_pose, key_err = jax.random.split(jax.random.key(0))
    x = hj.sample_poses(key_pose, g, poses)  # uniform in the default workspace box
    legs = hj.inverse_kinematics(g, x)  # (n, 6) leg lengths, mm
    # 1 mm initial errors in translation; the estimator keeps J0 fixed at the nominal pose.
    x_init = x.at[:, :3].add(jax.random.normal(key_err, (poses, 3)) / np.sqrt(3.0))
    fixed = hj.fk_fixed_jacobian(g, legs, x_init, iters=8)
    newton = hj.fk_newton(g, legs, x_init, iters=8)
    m = hj.run_map(hj.MapSpec(samples=samples, axes=("x", "z"), bins=4, worst_direction=True), g)
    preset = hj.default_geometry("gough_stewart", preset="dietmaier")
    out = {
        "fixed_jacobian_status": hj.status_counts(fixed.status),
        "fixed_jacobian_median_error_mm": float(jnp.median(jnp.linalg.norm(fixed.x[:, :3] - x[:, :3], axis=-1))),
        "newton_status": hj.status_counts(newton.status),
        "map_worst_rho": float(np.nanmax(m["rho_max"])),
        "map_median_rho_upper": float(np.nanmax(m["rho_median"])),
        "dietmaier_nominal_legs_mm": np.round(np.asarray(hj.inverse_kinematics(preset, preset.nominal)), 6).tolist(),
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
