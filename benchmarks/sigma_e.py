"""Throughput of the σ(E) evaluation that the bounds and the design loops spend their time in:
``σ(W E(x) W^-1)``, ``E(x) = I - J(x0)^-1 J(x)``, the largest singular value over poses ``x``
for one nominal ``x0``, against a NumPy reference in the same run.

Per mechanism (stylus, Gough–Stewart; float64, ``--n`` poses sampled in the default
workspace with ``hj.sample_poses``):

- hapjax: ``hapjax.design._objectives.sigma_e_assigned(m, x0[None], x)``, jitted, as the
  placement calls it (closed-form Jacobians; ``σ = |E v|`` with ``v`` the top eigenvector of
  ``EᵀE`` from the native kernel's Jacobi sweeps where it is built, ``hj.kernel_info``), and
  the same with ``HAPJAX_KERNEL=jax`` (``v`` from XLA's batched ``eigh``);
- NumPy: the same closed-form Jacobian in float64 NumPy, the same ``E``, and ``σ`` both from
  ``eigh(EᵀE)`` (the same algorithm) and from ``np.linalg.norm(E, 2)`` (an SVD).

One warm-up call, then the best of ``--repeats``; JAX results ``block_until_ready``. The JSON
records the machine, the load average and the largest relative difference between the two.

    python benchmarks/sigma_e.py [--n 1048576] [--out benchmarks/results/sigma_e.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import hapjax as hj  # noqa: E402
from hapjax.design import _objectives as obj  # noqa: E402
from hapjax.estimator import _native  # noqa: E402
from estimator_throughput import best_of  # noqa: E402
from hapjax.mechanisms import _gough_stewart as gs  # noqa: E402


def stylus_jacobian_np(m, x):
    """The stylus's closed-form Jacobian (docs/stylus.md#jacobian) in NumPy, ``(n, 6, 6)``."""
    c = np.asarray(m.base_points, np.float64)
    p, q = x[:, :3], x[:, 3:]
    v = np.stack([p - q, p - c[0], p - c[1], q - c[2], q - c[3], q - c[4]], axis=1)
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    j = np.zeros((x.shape[0], 6, 6))
    j[:, 0, :3], j[:, 0, 3:] = u[:, 0], -u[:, 0]
    j[:, 1:3, :3] = u[:, 1:3]
    j[:, 3:, 3:] = u[:, 3:]
    return j


NUMPY_JACOBIANS = {
    "stylus": stylus_jacobian_np,
    "gough_stewart": lambda m, x: gs.numpy_jacobian(m.base_points, m.platform_points, x),
}


def numpy_sigma(m, jac, x0, x, method):
    jinv = np.linalg.inv(jac(m, x0[None])[0])
    e = np.eye(x.shape[1]) - jinv @ jac(m, x)
    w = m.error_weights
    if w is not None:
        w = np.asarray(w, np.float64)
        e = e * (w[:, None] / w[None, :])
    if method == "eigh":
        return np.sqrt(np.maximum(np.linalg.eigvalsh(np.swapaxes(e, -1, -2) @ e)[:, -1], 0.0))
    return np.linalg.norm(e, 2, axis=(1, 2))


def _traced_under(mode, f, *args):
    """``f(*args)`` with ``HAPJAX_KERNEL=mode`` while it runs (it is read when ``f`` traces)."""
    old = os.environ.get(hj.KERNEL_ENV)
    os.environ[hj.KERNEL_ENV] = mode
    try:
        return f(*args)
    finally:
        os.environ.pop(hj.KERNEL_ENV) if old is None else os.environ.__setitem__(hj.KERNEL_ENV, old)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1 << 20, help="poses per mechanism (default 2^20)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "sigma_e.json"))
    args = ap.parse_args()
    load_start = os.getloadavg()
    def sigma_fn(mode):
        f = jax.jit(lambda m, x0, x: obj.sigma_e_assigned(m, x0[None], x))
        return lambda m, x0, x: _traced_under(mode, f, m, x0, x)

    sigma, sigma_eigh = sigma_fn("auto"), sigma_fn("jax")
    out = {"benchmark": "sigma(E) over poses, hapjax (jit) against NumPy", "n": args.n, "repeats": args.repeats,
           "dtype": "float64", "unit": "poses per second", "mechanisms": {},
           "environment": {"cpu_cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                           "jax": jax.__version__, "numpy": np.__version__, "jax_devices": len(jax.devices()),
                           "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                           "load_average_start": list(load_start)}}
    for name, jac in NUMPY_JACOBIANS.items():
        m = hj.default_geometry(name)
        x = hj.sample_poses(jax.random.key(0), m, args.n)
        x0 = jnp.asarray(m.nominal, jnp.float64)
        first, best, s_jax = best_of(lambda: jax.block_until_ready(sigma(m, x0, x)), args.repeats)
        xn, x0n = np.asarray(x), np.asarray(x0)
        row = {"hapjax_poses_per_s": args.n / best, "hapjax_seconds": best, "hapjax_compile_seconds": max(first - best, 0.0),
               "top_vector": "native" if _native.top_vector_target(jnp.float64, m.n) else "eigh"}
        _, t_eigh, s_eigh = best_of(lambda: jax.block_until_ready(sigma_eigh(m, x0, x)), args.repeats)
        row["hapjax_eigh_poses_per_s"] = args.n / t_eigh
        row["native_over_eigh"] = t_eigh / best
        s_jax = np.asarray(s_jax)
        row["max_rel_diff_native_vs_eigh"] = float(np.max(np.abs(s_jax - np.asarray(s_eigh)) / np.abs(np.asarray(s_eigh))))
        for method in ("eigh", "svd"):
            _, t_np, s_np = best_of(lambda: numpy_sigma(m, jac, x0n, xn, method), args.repeats)
            row[f"numpy_{method}_poses_per_s"] = args.n / t_np
            row[f"hapjax_over_numpy_{method}"] = t_np / best
            row[f"max_rel_diff_vs_numpy_{method}"] = float(np.max(np.abs(s_jax - s_np) / np.maximum(np.abs(s_np), 1e-300)))
        row["worst_sigma"] = float(np.max(s_jax))
        out["mechanisms"][name] = row
        print(name, json.dumps(row), file=sys.stderr, flush=True)
    out["environment"]["load_average_end"] = list(os.getloadavg())
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main()
