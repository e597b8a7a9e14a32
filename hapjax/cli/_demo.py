"""``hapjax demo``: the three forward-kinematics solvers on random workspace poses.

Poses ``x`` are uniform in the default workspace (centre within ±40 mm of (0, 0, 400) on
each axis, azimuth and elevation within ±30°); the measured lengths are ``l(x)``; every
solver starts ``d`` mm away from the truth in a random direction (uniform on the sphere in
R^6). Reported per solver: the error ``|x̂ - x|`` (mm; max and median), the status counts
and the throughput. Pose ``i`` depends only on ``(seed, i)``, so results do not depend on
the chunk size used to show progress.
"""

from __future__ import annotations

import argparse
import time

from .._errors import InputError
from ._common import RECONSTRUCTION_NOTE, count, print_dry_run, real

HELP = "run the fixed-Jacobian, Newton and closed-form solvers on random workspace poses"
DESCRIPTION = (
    "Run the fixed-Jacobian, Newton and closed-form solvers of the default stylus on random poses of its "
    "default workspace and report their errors, statuses and throughput. " + RECONSTRUCTION_NOTE
)

#: Poses per chunk: progress is shown chunk by chunk.
CHUNK = 1 << 18
#: Largest --poses (every pose's error is kept for the median) and --iters.
MAX_POSES, MAX_ITERS = 10**8, 1000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--poses", type=count, default=10**6, help=f"number of random poses (at most {MAX_POSES:.0e})")
    parser.add_argument("--seed", type=count, default=0, help="PRNG seed")
    parser.add_argument("--iters", type=count, default=8, help=f"iterations of the iterative solvers (at most {MAX_ITERS})")
    parser.add_argument("--d", type=real, default=1.0, help="initial error of the iterative solvers, mm")
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="precision")
    parser.add_argument("--dry-run", action="store_true", help="check the arguments, say what would run, and stop")


def _initial_errors(key, indices, d, dtype):
    """``(n, 6)`` vectors of length ``d``; row ``i`` depends only on ``(key, indices[i])``."""
    import jax

    from ..mechanisms._workspace import random_directions

    return jax.vmap(lambda i: random_directions(jax.random.fold_in(key, i), (), d, dtype))(indices)


def run(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from ..mechanisms import _workspace as _pose
    from ..mechanisms._io import default_geometry
    from ..estimator._solvers import fk_closed_form, fk_fixed_jacobian, fk_newton
    from ..estimator._status import status_counts

    if not 1 <= args.poses <= MAX_POSES:
        raise InputError(f"--poses must be in 1..{MAX_POSES:.0e}, got {args.poses}")
    if not 0 <= args.iters <= MAX_ITERS:
        raise InputError(f"--iters must be in 0..{MAX_ITERS} (the solvers converge in a handful), got {args.iters}")
    if not 0 <= args.seed < 2**63:
        raise InputError(f"--seed must be in 0..2^63-1, got {args.seed}")
    if not (np.isfinite(args.d) and 0 < args.d <= 1e6):
        raise InputError(f"--d must be a length in (0, 1e6] mm, got {args.d:g}")
    dtype = jnp.dtype(args.dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise InputError("float64 needs x64: jax.config.update('jax_enable_x64', True)")
    if getattr(args, "dry_run", False):
        return print_dry_run("demo", [f"{args.poses:,} poses, {args.iters} iterations, {args.dtype}, d = {args.d:g} mm"],
                             what="the arguments are usable (demo reads no files and writes none)")

    geometry = default_geometry()
    workspace = _pose.default_workspace()
    key_pose, key_err = jax.random.split(jax.random.key(args.seed))
    L = float(geometry.stylus_length)
    n, chunk = args.poses, min(args.poses, CHUNK)

    @jax.jit
    def problem(start):
        # Always a full chunk (one compilation); the tail of the last one is dropped.
        x = _pose.sample_workspace(key_pose, workspace, chunk, L, start=start, dtype=dtype)
        idx = jnp.arange(chunk, dtype=jnp.uint32) + start.astype(jnp.uint32)
        return x, geometry.astype(dtype).lengths(x), x + _initial_errors(key_err, idx, args.d, dtype)

    solvers = {
        "fixed Jacobian (paper)": lambda lm, xi: fk_fixed_jacobian(geometry, lm, xi, iters=args.iters),
        "Newton-Raphson": lambda lm, xi: fk_newton(geometry, lm, xi, iters=args.iters),
        "closed form": lambda lm, xi: fk_closed_form(geometry, lm),
    }
    errors = {name: [] for name in solvers}
    statuses = {name: [] for name in solvers}
    seconds = dict.fromkeys(solvers, 0.0)

    print(
        f"hapjax demo: {n} poses uniform in the default workspace (centre ±40 mm about (0, 0, 400), "
        f"azimuth/elevation ±30°) of the default stylus (a reconstruction, not the paper's device), {args.dtype}, "
        f"initial error {args.d:g} mm, {args.iters} iterations"
    )
    t_start = time.perf_counter()
    # Progress in pose-solves, the first chunk once more for compiling outside the timings.
    with tqdm(total=(n + chunk) * len(solvers), unit="solve", unit_scale=True, delay=1.0, leave=False,
              desc="hapjax demo", disable=None) as bar:
        x, lm, xi = problem(jnp.int32(0))
        for solve in solvers.values():
            jax.block_until_ready(solve(lm, xi))
            bar.update(chunk)
        t_compile = time.perf_counter() - t_start
        for start in range(0, n, chunk):
            if start:
                x, lm, xi = problem(jnp.int32(start))
            valid = min(chunk, n - start)
            for name, solve in solvers.items():
                t = time.perf_counter()
                sol = jax.block_until_ready(solve(lm, xi))
                seconds[name] += time.perf_counter() - t
                err = jnp.linalg.norm((sol.x - x)[:valid], axis=-1)
                errors[name].append(np.asarray(err, np.float64))
                statuses[name].append(np.asarray(sol.status[:valid]))
                bar.update(valid)

    print(f"compile: {t_compile:.2f} s; total {time.perf_counter() - t_start:.2f} s\n")
    header = f"{'solver':24s} {'max err mm':>11s} {'median mm':>11s} {'poses/s':>11s} {'pose-it/s':>11s}  status"
    print(header)
    print("-" * len(header))
    for name in solvers:
        err = np.concatenate(errors[name])
        finite = err[np.isfinite(err)]
        worst = f"{finite.max():11.3g}" if finite.size else f"{'-':>11s}"
        median = f"{np.median(finite):11.3g}" if finite.size else f"{'-':>11s}"
        rate = n / seconds[name] if seconds[name] > 0 else float("inf")
        per_iter = f"{rate * args.iters:11.3g}" if name != "closed form" else f"{'-':>11s}"
        counts = status_counts(np.concatenate(statuses[name]))
        shown = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
        print(f"{name:24s} {worst} {median} {rate:11.3g} {per_iter}  {shown}")
    print("\nerrors are |x̂ - x| over both end points (mm); NaN estimates are left out of max/median")
    return 0
