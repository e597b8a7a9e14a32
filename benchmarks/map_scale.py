"""Map throughput and memory at 10^6, 10^7 and 10^8 samples beside the raw estimator kernel.

Each size runs in a fresh subprocess (so its peak RSS is its own) with one XLA CPU device
per core, the default map settings (float64, 8 iterations, 4 errors per pose, x-y cells)
and the CLI's chunk size. In the same process, chunk by chunk and interleaved with the
map's chunks (so both see the same machine load), the raw kernel
``hapjax.estimator._kernel.fixed_jacobian`` iterates the same number of samples, in chunks of the
same size on the same devices (as calls of ``RAW_BATCH`` samples per device), from
precomputed lengths and initial estimates; its buffers count in the peak RSS, so that
figure is an upper bound on the map's. Reported:
samples/s, pose-iterations/s, their ratio, compile time and peak RSS.

    python benchmarks/map_scale.py [--sizes 1e6,1e7,1e8] [--out benchmarks/results/map_scale.json]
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
    from hapjax.estimator import _kernel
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

    t_map = t_raw = c_map = c_raw = 0.0
    raw_samples = 0
    for first in range(0, spec.n_poses, run.chunk_poses):
        t0, c0 = time.perf_counter(), time.process_time()
        run.run_chunk(first)
        run.block_until_ready()
        t1, c1 = time.perf_counter(), time.process_time()
        jax.block_until_ready([raw(*inputs[d]) for _ in range(calls) for d in devs])
        t2, c2 = time.perf_counter(), time.process_time()
        t_map, c_map = t_map + t1 - t0, c_map + c1 - c0
        t_raw, c_raw = t_raw + t2 - t1, c_raw + c2 - c1
        raw_samples += calls * batch * len(devs)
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
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "devices": [str(d) for d in jax.devices()],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1e6,1e7,1e8")
    p.add_argument("--chunk-size", type=int, default=2**21)
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "map_scale.json"))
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
    for size in args.sizes.split(","):
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, "--child", size, "--chunk-size", str(args.chunk_size)],
                              env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["process_wall_s"] = time.perf_counter() - t0
        results.append(r)
        print(f"{r['samples']:.0e} samples: {r['samples_per_s']:.3g} samples/s, {r['pose_iters_per_s']:.3g} pose-iters/s "
              f"= {r['ratio_to_raw']:.0%} of raw {r['raw_pose_iters_per_s']:.3g} (CPU time: {r['ratio_to_raw_cpu']:.0%}); peak RSS {r['peak_rss_mb']:.0f} MB", flush=True)
    import jax
    import numpy

    out = {
        "benchmark": "map_scale",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
                    "xla_flags": env["XLA_FLAGS"]},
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
