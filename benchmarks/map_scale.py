"""Map throughput and memory at 10^6, 10^7 and 10^8 samples beside the raw estimator kernel.

Each size runs in a fresh subprocess (so its peak RSS is its own) with one XLA CPU device
per core, the default map settings (float64, 8 iterations, 4 errors per pose, x-y cells)
and the CLI's chunk size. In the same process, chunk by chunk and interleaved with the
map's chunks (so both see the same machine load), the raw kernel
``hapjax.estimator._kernel.fixed_jacobian`` iterates the same number of samples, in chunks of the
same size on the same devices (as calls of ``RAW_BATCH`` samples per device), from
precomputed lengths and initial estimates; its buffers count in the peak RSS, so that
figure is an upper bound on the map's. Where the native library is built, the native
estimator (``hj.fk_fixed_jacobian``'s path, all cores) iterates the same samples too, a
second raw baseline. Each size is mapped on the native contraction loop and, in its own
processes, on the JAX loop (``HAPJAX_KERNEL=jax``). Reported: samples/s,
pose-iterations/s, the ratios to both raw kernels, compile time, peak RSS and the load
average before and after.

    python benchmarks/map_scale.py [--sizes 1e6,1e7,1e8] [--loops native,jax] [--out benchmarks/results/map_scale.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

#: Samples per device per raw-kernel call (keeps its buffers small beside the map's).
RAW_BATCH = 2**18


def child(n: int, chunk: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import hapjax as hj
    from hapjax.estimator import _kernel, _native
    from hapjax.maps import _maps

    g = hj.default_geometry()
    spec = _maps.MapSpec(samples=n)
    run = _maps.prepare(spec, g, chunk_size=chunk)
    devs = [d for d, _ in run.local]
    per_dev = run.blocks * run.block_poses * spec.per_pose  # samples per device per chunk

    # Raw kernel inputs: RAW_BATCH samples per device, run repeatedly for a chunk's worth.
    batch = min(per_dev, RAW_BATCH)
    calls = -(-per_dev // batch)
    x = hj.sample_workspace(jax.random.key(0), hj.default_workspace(), batch, 145.0)
    e = hj.random_directions(jax.random.key(1), (batch,), 1.0)
    jinv = jnp.linalg.inv(g.jacobian(g.nominal))
    lm = jnp.stack(g.lengths_soa(x.T))
    xi = (x + e).T
    raw = jax.jit(lambda lm, x: _kernel.fixed_jacobian(g.lengths_soa, lm, x, jinv, 1.0, spec.iters)[0])
    inputs = {d: (jax.device_put(lm, d), jax.device_put(xi, d)) for d in devs}
    jax.block_until_ready([raw(*inputs[d]) for d in devs])  # compile for each device
    # The native estimator (where built): the same samples, row-major as users pass them, one
    # call per device's share on the first device, which runs it on all cores (OpenMP).
    target = _native.target(g, jnp.float64)
    if target is not None:
        lm_aos, xi_aos = jax.device_put(lm.T, devs[0]), jax.device_put(xi.T, devs[0])
        raw_native = jax.jit(lambda lm, x: hj.fk_fixed_jacobian(g, lm, x, iters=spec.iters, tol=1e-9).x)
        for _ in range(3):  # its first calls fault in fresh output pages
            jax.block_until_ready(raw_native(lm_aos, xi_aos))
    t_nat = 0.0

    t_map = t_raw = c_map = c_raw = 0.0
    raw_samples = 0
    for first in range(0, spec.n_poses, run.chunk_poses):
        t0, c0 = time.perf_counter(), time.process_time()
        run.run_chunk(first)
        run.block_until_ready()
        t1, c1 = time.perf_counter(), time.process_time()
        jax.block_until_ready([raw(*inputs[d]) for _ in range(calls) for d in devs])
        t2, c2 = time.perf_counter(), time.process_time()
        if target is not None:
            for _ in range(calls * len(devs)):  # one output alive at a time, so that the peak RSS stays the map's
                jax.block_until_ready(raw_native(lm_aos, xi_aos))
        t3 = time.perf_counter()
        t_map, c_map = t_map + t1 - t0, c_map + c1 - c0
        t_raw, c_raw = t_raw + t2 - t1, c_raw + c2 - c1
        t_nat += t3 - t2
        raw_samples += calls * batch * len(devs)
    # The native estimator again, alone after the map (no map chunk between its calls): the
    # faster of the two timings is its figure.
    t_nat_alone = 0.0
    if target is not None:
        for first in range(0, spec.n_poses, run.chunk_poses):
            t2 = time.perf_counter()
            for _ in range(calls * len(devs)):
                jax.block_until_ready(raw_native(lm_aos, xi_aos))
            t_nat_alone += time.perf_counter() - t2
        t_nat = min(t_nat, t_nat_alone)
    merged = run.merged()
    assert int(merged["isum"][:, 0].sum()) == spec.n_samples
    s = spec.n_samples
    return {
        "samples": s,
        "poses": spec.n_poses,
        "iters": spec.iters,
        "dtype": spec.dtype,
        "chunk_samples": run.chunk_poses * spec.per_pose,
        "chunks": -(-spec.n_poses // run.chunk_poses),
        "compile_s": run.compile_s,
        "map_s": t_map,
        "samples_per_s": s / t_map,
        "pose_iters_per_s": s * spec.iters / t_map,
        "raw_samples": raw_samples,
        "raw_s": t_raw,
        "raw_pose_iters_per_s": raw_samples * spec.iters / t_raw,
        "ratio_to_raw": (s * spec.iters / t_map) / (raw_samples * spec.iters / t_raw),
        # The same ratio in CPU time (all threads), which other load on the machine disturbs less.
        "map_cpu_s": c_map,
        "raw_cpu_s": c_raw,
        "ratio_to_raw_cpu": (s / c_map) / (raw_samples / c_raw),
        "contraction_loop": "native" if run.prob.native else "jax",
        "raw_native_s": t_nat if target is not None else None,
        "raw_native_alone_s": t_nat_alone if target is not None else None,
        "raw_native_pose_iters_per_s": raw_samples * spec.iters / t_nat if target is not None else None,
        "ratio_to_raw_native": (s * spec.iters / t_map) / (raw_samples * spec.iters / t_nat) if target else None,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "devices": [str(d) for d in jax.devices()],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1e6,1e7,1e8")
    p.add_argument("--chunk-size", type=int, default=2**21)
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "map_scale.json"))
    p.add_argument("--loops", default="native,jax",
                   help="contraction loops to map with, each in its own processes (jax: HAPJAX_KERNEL=jax, whose "
                        "raw figures are then the JAX kernel's only)")
    p.add_argument("--child", type=float, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(int(args.child), args.chunk_size)))
        return 0
    env = dict(os.environ)
    env.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    results = []
    load_before = os.getloadavg()
    for loop, size in [(loop, size) for size in args.sizes.split(",") for loop in args.loops.split(",")]:
        t0 = time.perf_counter()
        child_env = dict(env, HAPJAX_KERNEL="jax") if loop == "jax" else env
        proc = subprocess.run([sys.executable, __file__, "--child", size, "--chunk-size", str(args.chunk_size)],
                              env=child_env, capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["process_wall_s"] = time.perf_counter() - t0
        results.append(r)
        print(f"{r['contraction_loop']} loop, {r['samples']:.0e} samples: {r['samples_per_s']:.3g} samples/s, {r['pose_iters_per_s']:.3g} pose-iters/s "
              f"= {r['ratio_to_raw']:.0%} of raw {r['raw_pose_iters_per_s']:.3g} (CPU time: {r['ratio_to_raw_cpu']:.0%}); peak RSS {r['peak_rss_mb']:.0f} MB", flush=True)
    import jax
    import numpy

    out = {
        "benchmark": "map_scale",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
                    "xla_flags": env["XLA_FLAGS"], "load_average_before": load_before,
                    "load_average_after": os.getloadavg()},
        "versions": {"python": platform.python_version(), "jax": jax.__version__, "numpy": numpy.__version__},
        "settings": "default map: float64, N = 8, E = 4 random errors per pose, d = 1 mm, default workspace, axes x,y, 24 bins",
        "results": results,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
        f.write("\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
