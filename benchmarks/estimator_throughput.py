"""Throughput of the fixed-Jacobian estimator: hapjax against NumPy, Python, numba and C.

The estimator (MATH.md eq. 2) ``x_{k+1} = x_k + α J0^-1 (l_m - l(x_k))`` runs ``--iters``
iterations on every pose of a batch; throughput is in pose-iterations per second
(``n * iters / seconds``). Poses are uniform in the default workspace (centre within ±40 mm
of (0, 0, 400), azimuth and elevation within ±30°), initial estimates 1 mm off in random
directions, nominal the geometry's.

Protocol, the same for every implementation: one warm-up call (for hapjax it compiles; its
time less the best steady time is reported as the compile time), then the best of
``--repeats`` timed calls, each ended by ``block_until_ready`` for JAX. hapjax is called as
users call it, ``hj.fk_fixed_jacobian(g, l, x_init, nominal=x0, iters=N)`` on ``(n, 6)``
arrays.

JAX runs with one host device per CPU core: this script sets
``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>`` before importing jax (unless
``XLA_FLAGS`` already names a device count), so that large batches are sharded over the
cores.

The C reference ``c_reference/fixed_jacobian.c`` is compiled into a temporary directory
with ``cc -O3 -march=native -fno-math-errno -fopenmp`` (float32 and float64 builds, the
iteration count a compile-time constant) and skipped with a note when there is no compiler.

Usage::

    python benchmarks/estimator_throughput.py            # full run, a few minutes
    python benchmarks/estimator_throughput.py --quick --out /tmp/quick.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time

CORES = os.cpu_count() or 1
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={CORES}").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import hapjax as hj  # noqa: E402
from hapjax.mechanisms import _workspace as _pose  # noqa: E402

DEFAULT_OUT = os.path.join(HERE, "results", "estimator_throughput.json")
C_SOURCE = os.path.join(HERE, "c_reference", "fixed_jacobian.c")
C_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fopenmp"]
TARGET_N = 2**22


# --- data ------------------------------------------------------------------------------------


def make_problem(n: int, dtype, seed: int = 0):
    """``(geometry, lengths (n, 6), x_init (n, 6), x_true (n, 6), nominal (6,))`` in ``dtype``."""
    g = hj.default_geometry().astype(dtype)
    key_pose, key_err = jax.random.split(jax.random.key(seed))
    x_true = _pose.sample_workspace(key_pose, _pose.default_workspace(), n, stylus_length=float(g.stylus_length), dtype=dtype)
    x_init = x_true + _pose.random_directions(key_err, (n,), 1.0, dtype=dtype)
    lengths = g.lengths(x_true)
    jax.block_until_ready((lengths, x_init))
    return g, lengths, x_init, x_true, g.nominal


def best_of(fn, repeats: int) -> tuple[float, float, object]:
    """``(first-call seconds, best of `repeats` seconds, last result)``; ``fn`` blocks."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return first, min(times), out


# --- implementations -------------------------------------------------------------------------


def numpy_fixed_jacobian(base, jinv, alpha, lm, x, iters):
    """The estimator vectorised over the batch in NumPy: ``(6, n)`` rows, ``dtype`` of ``x``."""
    x = [x[i].copy() for i in range(6)]
    c = base

    def residual(x):
        px, py, pz, qx, qy, qz = x
        lx = [np.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)]
        lx += [np.sqrt((px - c[i, 0]) ** 2 + (py - c[i, 1]) ** 2 + (pz - c[i, 2]) ** 2) for i in (0, 1)]
        lx += [np.sqrt((qx - c[i, 0]) ** 2 + (qy - c[i, 1]) ** 2 + (qz - c[i, 2]) ** 2) for i in (2, 3, 4)]
        return [lm[j] - lx[j] for j in range(6)]

    for _ in range(iters):
        r = residual(x)
        x = [x[i] + alpha * sum(jinv[i, j] * r[j] for j in range(6)) for i in range(6)]
    res = np.max(np.abs(np.stack(residual(x))), axis=0)
    return np.stack(x), res


def python_fixed_jacobian(base, jinv, alpha, lm, x, iters):
    """One pose at a time in plain Python floats: ``lm``, ``x`` are lists of 6-lists."""
    c = [list(map(float, row)) for row in base]
    J = [list(map(float, row)) for row in jinv]
    out = []
    for L, v in zip(lm, x):
        v = list(v)
        for _ in range(iters):
            p, q = v[:3], v[3:]
            lx = [math.dist(p, q), math.dist(p, c[0]), math.dist(p, c[1]), math.dist(q, c[2]), math.dist(q, c[3]), math.dist(q, c[4])]
            r = [L[j] - lx[j] for j in range(6)]
            v = [v[i] + alpha * sum(J[i][j] * r[j] for j in range(6)) for i in range(6)]
        out.append(v)
    return out


def make_numba(iters: int):
    """A numba ``parallel=True`` (``prange`` over poses, ``fastmath=False``) estimator, or None."""
    try:
        import numba
    except ImportError:
        return None, None

    @numba.njit(parallel=True, fastmath=False, cache=False)
    def solve(base, jinv, alpha, lm, x0, x_out, res_out):
        n = lm.shape[0]
        for s in numba.prange(n):
            v = x0[s].copy()
            r = np.empty(6, x0.dtype)
            for k in range(iters + 1):
                r[0] = lm[s, 0] - np.sqrt((v[0] - v[3]) ** 2 + (v[1] - v[4]) ** 2 + (v[2] - v[5]) ** 2)
                for i in range(2):
                    r[1 + i] = lm[s, 1 + i] - np.sqrt((v[0] - base[i, 0]) ** 2 + (v[1] - base[i, 1]) ** 2 + (v[2] - base[i, 2]) ** 2)
                for i in range(2, 5):
                    r[1 + i] = lm[s, 1 + i] - np.sqrt((v[3] - base[i, 0]) ** 2 + (v[4] - base[i, 1]) ** 2 + (v[5] - base[i, 2]) ** 2)
                if k == iters:
                    break
                for i in range(6):
                    acc = jinv[i, 0] * r[0]
                    for j in range(1, 6):
                        acc += jinv[i, j] * r[j]
                    v[i] += alpha * acc
            x_out[s] = v
            res_out[s] = np.max(np.abs(r))

    return solve, numba.__version__


def compile_c(workdir: str, iters: int):
    """``({"float32": exe, "float64": exe}, compiler description)`` or ``(None, note)``."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None, "no C compiler found: C reference skipped"
    exes = {}
    for name, real in (("float32", "float"), ("float64", "double")):
        exe = os.path.join(workdir, f"fixed_jacobian_{name}")
        cmd = [cc, *C_FLAGS, f"-DREAL={real}", f"-DITERS={iters}", C_SOURCE, "-o", exe, "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            return None, f"C reference skipped: {' '.join(cmd)} failed: {proc.stderr.strip()[:500]}"
        exes[name] = exe
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return exes, f"{version}; {' '.join([os.path.basename(cc), *C_FLAGS])}"


def run_c(exe: str, workdir: str, dtype, base, jinv, alpha, lm, x0, repeats: int):
    """Best seconds of the C reference and its ``(x_N, residual)`` for checking."""
    inp, outp = os.path.join(workdir, "input.bin"), os.path.join(workdir, "output.bin")
    n = lm.shape[0]
    with open(inp, "wb") as f:
        np.int64(n).tofile(f)
        for a in (base, jinv, np.array([alpha]), lm, x0):
            np.ascontiguousarray(a, dtype).tofile(f)
    proc = subprocess.run([exe, inp, outp, str(repeats)], capture_output=True, text=True, check=True)
    report = json.loads(proc.stdout)
    out = np.fromfile(outp, dtype)
    os.remove(inp)
    os.remove(outp)
    return min(report["seconds"]), report["threads"], out[: 6 * n].reshape(n, 6), out[6 * n :]


# --- measurements ----------------------------------------------------------------------------


def bench_hapjax(n, dtype, iters, repeats):
    g, l, xi, xt, x0 = make_problem(n, dtype)

    def call():
        s = hj.fk_fixed_jacobian(g, l, xi, nominal=x0, iters=iters)
        return jax.block_until_ready(s)

    first, best, sol = best_of(call, repeats)
    err = np.asarray(jnp.max(jnp.abs(sol.x - xt)))
    return {
        "n": n,
        "seconds": best,
        "pose_iterations_per_s": n * iters / best,
        "first_call_seconds": first,
        "compile_seconds": max(first - best, 0.0),
        "max_error_mm": float(err),
        "status_counts": hj.status_counts(sol.status),
    }


def bench_latency(dtype, iters, calls):
    """Median and p99 of one jitted single-pose solve called from Python, µs."""
    g, l, xi, _, _ = make_problem(1, dtype)
    solve = jax.jit(lambda geometry, lengths, x: hj.fk_fixed_jacobian(geometry, lengths, x, iters=iters))
    out = {}
    for shape in ((6,), (1, 6)):
        li, xii = l.reshape(shape), xi.reshape(shape)
        jax.block_until_ready(solve(g, li, xii))
        times = np.empty(calls)
        for k in range(calls):
            t = time.perf_counter()
            jax.block_until_ready(solve(g, li, xii))
            times[k] = time.perf_counter() - t
        out[str(shape)] = {"median_us": float(np.median(times) * 1e6), "p99_us": float(np.percentile(times, 99) * 1e6), "calls": calls}
    return out


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            m = re.search(r"^model name\s*:\s*(.+)$", f.read(), re.M)
            if m:
                return m.group(1).strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes and few repeats: a smoke run of a few seconds")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"JSON file to write (default {DEFAULT_OUT})")
    ap.add_argument("--iters", type=int, default=8, help="iterations N per pose (default 8)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 3, quick 1)")
    args = ap.parse_args(argv)
    iters = args.iters
    repeats = args.repeats or (1 if args.quick else 3)
    sizes = [10**3, 10**4] if args.quick else [10**3, 10**4, 10**5, 10**6, 10**7, TARGET_N]
    target = 10**4 if args.quick else TARGET_N
    ref_sizes = sorted({10**4, target}) if args.quick else [10**4, 10**6, TARGET_N]
    python_n = 100 if args.quick else 1000

    result = {
        "benchmark": "fixed-Jacobian estimator throughput (MATH.md eq. 2)",
        "unit": "pose-iterations per second (n * iters / best seconds)",
        "iters": iters,
        "repeats": repeats,
        "quick": args.quick,
        "protocol": "one warm-up call, then best of `repeats` calls; JAX results block_until_ready; "
        "hapjax called as hj.fk_fixed_jacobian(g, l, x_init, nominal=x0, iters) on (n, 6) arrays",
        "problem": "poses uniform in the default workspace, initial estimates 1 mm off in random directions",
        "environment": {
            "device": str(jax.devices()[0].device_kind),
            "jax_devices": len(jax.devices()),
            "platform": jax.default_backend(),
            "cpu_model": cpu_model(),
            "cpu_cores": CORES,
            "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "numpy": np.__version__,
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            # Other processes on the machine slow every implementation, and OpenMP's static
            # schedule (C) more than XLA's work stealing: compare ratios at low load.
            "load_average_1min_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
        "hapjax": {},
        "references": {},
        "ratios": {},
        "notes": [],
    }
    try:
        import jaxlib

        result["environment"]["jaxlib"] = jaxlib.__version__
    except ImportError:
        pass

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    for name, dtype in (("float32", jnp.float32), ("float64", jnp.float64)):
        rows = []
        for n in sizes:
            r = bench_hapjax(n, dtype, iters, repeats)
            rows.append(r)
            log(f"hapjax {name} n={n}: {r['pose_iterations_per_s'] / 1e6:.1f} M pose-it/s (compile {r['compile_seconds']:.2f} s)")
        result["hapjax"][name] = rows
    result["hapjax"]["latency_single_pose"] = {
        name: bench_latency(dtype, iters, 200 if args.quick else 3000) for name, dtype in (("float32", jnp.float32), ("float64", jnp.float64))
    }
    log(f"latency: {json.dumps(result['hapjax']['latency_single_pose'])}")

    refs = result["references"]
    numba_solve, numba_version = make_numba(iters)
    if numba_solve is None:
        result["notes"].append("numba not installed: numba reference skipped")
    with tempfile.TemporaryDirectory() as workdir:
        c_exes, c_note = compile_c(workdir, iters)
        if c_exes is None:
            result["notes"].append(c_note)
        else:
            refs["c_compiler"] = c_note
        for name, dtype in (("float32", np.float32), ("float64", np.float64)):
            for n in ref_sizes:
                g, l, xi, xt, x0 = make_problem(n, jnp.float32 if dtype == np.float32 else jnp.float64)
                base, lm, x_init = np.asarray(g.base_points), np.asarray(l), np.asarray(xi)
                jinv = np.asarray(jnp.linalg.inv(g.jacobian(x0)))
                hap = hj.fk_fixed_jacobian(g, l, xi, nominal=x0, iters=iters)
                hap_x = np.asarray(hap.x)

                _, best, (x_np, _) = best_of(lambda: numpy_fixed_jacobian(base, jinv, dtype(1.0), lm.T, x_init.T, iters), repeats)
                refs.setdefault(f"numpy_{name}", []).append(
                    {"n": n, "seconds": best, "pose_iterations_per_s": n * iters / best, "max_abs_diff_vs_hapjax_mm": float(np.abs(x_np.T - hap_x).max())}
                )
                log(f"numpy {name} n={n}: {n * iters / best / 1e6:.2f} M pose-it/s")

                if numba_solve is not None:
                    x_out, res_out = np.empty_like(x_init), np.empty(n, dtype)
                    first, best, _ = best_of(lambda: numba_solve(base, jinv, dtype(1.0), lm, x_init, x_out, res_out), repeats)
                    refs.setdefault(f"numba_{name}", []).append(
                        {
                            "n": n,
                            "seconds": best,
                            "pose_iterations_per_s": n * iters / best,
                            "compile_seconds": max(first - best, 0.0),
                            "version": numba_version,
                            "options": "parallel=True (prange over poses), fastmath=False",
                            "max_abs_diff_vs_hapjax_mm": float(np.abs(x_out - hap_x).max()),
                        }
                    )
                    log(f"numba {name} n={n}: {n * iters / best / 1e6:.1f} M pose-it/s")

                if c_exes is not None:
                    best, threads, x_c, _ = run_c(c_exes[name], workdir, dtype, base, jinv, 1.0, lm, x_init, repeats)
                    refs.setdefault(f"c_{name}", []).append(
                        {
                            "n": n,
                            "seconds": best,
                            "pose_iterations_per_s": n * iters / best,
                            "openmp_threads": threads,
                            "max_abs_diff_vs_hapjax_mm": float(np.abs(x_c - hap_x).max()),
                        }
                    )
                    log(f"C {name} n={n}: {n * iters / best / 1e6:.1f} M pose-it/s")
                del g, l, xi, xt, lm, x_init, hap, hap_x

    g, l, xi, _, _ = make_problem(python_n, jnp.float64)
    jinv = np.asarray(jnp.linalg.inv(g.jacobian(g.nominal)))
    lm_list, x_list = np.asarray(l).tolist(), np.asarray(xi).tolist()
    _, best, _ = best_of(lambda: python_fixed_jacobian(np.asarray(g.base_points), jinv, 1.0, lm_list, x_list, iters), repeats)
    refs["python_float64"] = [{"n": python_n, "seconds": best, "pose_iterations_per_s": python_n * iters / best}]
    log(f"python n={python_n}: {python_n * iters / best / 1e6:.3f} M pose-it/s")

    def rate(rows, n):
        return next((r["pose_iterations_per_s"] for r in rows if r["n"] == n), None)

    for name in ("float32", "float64"):
        ours = rate(result["hapjax"][name], target)
        ratios = {"n": target}
        for ref in ("c", "numpy", "numba"):
            theirs = rate(refs.get(f"{ref}_{name}", []), target)
            if theirs:
                ratios[f"hapjax_over_{ref}"] = ours / theirs
        py = refs["python_float64"][0]["pose_iterations_per_s"]
        ratios["hapjax_over_python_float64"] = ours / py
        result["ratios"][name] = ratios

    if hasattr(os, "getloadavg"):
        result["environment"]["load_average_1min_end"] = os.getloadavg()[0]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")
    log(f"wrote {args.out}: {json.dumps(result['ratios'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
