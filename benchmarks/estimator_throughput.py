"""Throughput of the fixed-Jacobian estimator on its three mechanisms, hapjax against C.

The estimator (docs/theory.md#estimator) ``x_{k+1} = x_k + α J0^-1 (q_m - q(x_k))`` runs ``--iters``
iterations on every pose of a batch; throughput is in pose-iterations per second
(``n * iters / seconds``). Three mechanisms, float32 and float64 each:

- the 5-DOF stylus (``hj.default_geometry()``): poses uniform in its default workspace
  (centre within ±40 mm of (0, 0, 400), azimuth and elevation within ±30°), initial
  estimates 1 mm off in random directions; references NumPy, plain Python, numba and C
  (``c_reference/fixed_jacobian.c``), as in every earlier run of this benchmark;
- the Gough–Stewart 6-6 platform (``hj.default_geometry("gough_stewart")``) and the rotary
  delta (``hj.default_geometry("delta")``): poses ``m.poses_from_coordinates`` of uniform
  samples of the box ``m.default_workspace()``, initial estimates 1 mm off in random
  directions (``initial_offsets``: 1 mm in the mechanism's error norm where it declares
  ``error_weights``, else in the chart's norm where the chart is all mm, else 1 mm in the
  Theorem's metric, the largest displacement of the moving body's attachment points); C
  references ``c_reference/gough_stewart.c`` and ``c_reference/delta.c``.

Nominal: the mechanism's. Every C reference has one contract: AoS ``(n, dof)`` actuator
coordinates and initial estimates in, AoS final estimates and the final residual
``max_i |q_m - q(x_N)|`` out, the same ``J0^-1`` as hapjax's (formed in the run's dtype),
OpenMP over samples, the arithmetic of the mechanism's ``lengths_soa``. The final estimates of
hapjax and C must agree within ``AGREEMENT_TOL`` (the run fails otherwise).

Protocol, the same for every implementation: one warm-up call (for hapjax it compiles; its
time less the best steady time is reported as the compile time), then the best of
``--repeats`` timed calls, each ended by ``block_until_ready`` for JAX. hapjax is called as
users call it, ``hj.fk_fixed_jacobian(m, q, x_init, nominal=x0, iters=N)`` on ``(n, dof)``
arrays; the full run also times that call wrapped in ``jax.jit`` (``hapjax_jit``: the
argument checks, which run in Python on every direct call, are then skipped).

JAX runs with one host device per CPU core: this script sets
``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>`` before importing jax (unless
``XLA_FLAGS`` already names a device count), so that large batches are sharded over the
cores.

The C references are compiled into a temporary directory with
``cc -O3 -march=native -fno-math-errno -fopenmp`` (float32 and float64 builds, the iteration
count a compile-time constant) and skipped with a note when there is no compiler. Where the
CPU has AVX-512, a second build adds ``-mprefer-vector-width=512`` (the full run times both
and records which was faster); the delta's full run also times a build with the scalar libm
``atan2`` (``-DSCALAR_ATAN2``) beside the default vector one (libmvec).

Other processes slow every implementation, and OpenMP's static schedule (C) more than XLA's
work stealing: the JSON records the load average before and after and whether the machine
was loaded; figures from a loaded machine are not claims, the ratios within one run are
what the benchmark compares.

Usage::

    python benchmarks/estimator_throughput.py            # full run, several minutes
    python benchmarks/estimator_throughput.py --quick --out /tmp/quick.json
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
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
#: Where the C references' executables are kept between runs (ignored by git).
BUILD_DIR = os.path.join(HERE, "_build")
C_SOURCE = os.path.join(HERE, "c_reference", "fixed_jacobian.c")
C_HARNESS = os.path.join(HERE, "c_reference", "harness.h")
C_SOURCES = {
    "stylus": C_SOURCE,
    "gough_stewart": os.path.join(HERE, "c_reference", "gough_stewart.c"),
    "delta": os.path.join(HERE, "c_reference", "delta.c"),
}
C_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fopenmp"]
WIDE_FLAG = "-mprefer-vector-width=512"
TARGET_N = 2**22
#: Batch sizes of the stylus's hapjax runs and of its references (as in every earlier run;
#: the last one gives the ratios).
STYLUS_SIZES = [10**3, 10**4, 10**5, 10**6, 10**7, TARGET_N]
STYLUS_REFERENCE_SIZES = [10**4, 10**6, TARGET_N]
#: Batch sizes of the Gough–Stewart and delta runs (the last one gives the ratios).
MECHANISM_SIZES = [10**4, TARGET_N]
QUICK_N = 4096
MECHANISMS = ("stylus", "gough_stewart", "delta")
DTYPES = {"float32": (jnp.float32, np.float32), "float64": (jnp.float64, np.float64)}
#: Largest |hapjax x_N - C x_N| accepted, per dtype and pose unit (the rad bound is the mm
#: bound over 100 mm, about the Gough–Stewart's platform radius). Both run the same
#: arithmetic but round differently (XLA and GCC contract other multiply-adds into FMAs; the
#: delta's atan2 is XLA's polynomial against glibc's), and the iterations carry those
#: differences: float32 poses of a few hundred mm have an ulp of 3e-5 mm, and runs differ by
#: a few ulp; float64 ones by about 1e-13 mm.
AGREEMENT_TOL = {"float32": {"mm": 2e-3, "rad": 2e-5}, "float64": {"mm": 1e-9, "rad": 1e-11}}


# --- data ------------------------------------------------------------------------------------


def make_problem(n: int, dtype, seed: int = 0):
    """``(geometry, lengths (n, 6), x_init (n, 6), x_true (n, 6), nominal (6,))`` in ``dtype``
    (one compiled call: op-by-op it would compile dozens of small kernels per size)."""
    g = hj.default_geometry().astype(dtype)
    lengths, x_init, x_true = _stylus_problem(g, jax.random.key(seed), n, float(g.stylus_length), jnp.dtype(dtype))
    jax.block_until_ready((lengths, x_init))
    return g, lengths, x_init, x_true, g.nominal


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _stylus_problem(g, key, n, stylus_length, dtype):
    key_pose, key_err = jax.random.split(key)
    x_true = _pose.sample_workspace(key_pose, _pose.default_workspace(), n, stylus_length=stylus_length, dtype=dtype)
    x_init = x_true + _pose.random_directions(key_err, (n,), 1.0, dtype=dtype)
    return g.lengths(x_true), x_init, x_true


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


def has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return re.search(r"^flags\s*:.*\bavx512f\b", f.read(), re.M) is not None
    except OSError:
        return False


def cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            m = re.search(r"^flags\s*:\s*(.+)$", f.read(), re.M)
            return m.group(1).strip() if m else ""
    except OSError:
        return ""


class CBuilds:
    """The C references' builds: ``(mechanism, dtype name, variant)`` -> executable.

    Variants: ``"default"`` (``C_FLAGS``), ``"wide"`` (``C_FLAGS`` + ``WIDE_FLAG``) and, for
    the delta, ``"scalar_atan2"`` (``-DSCALAR_ATAN2``). All builds run before any timing (a
    compiler running beside a timed call would slow it), two at a time. Executables are kept
    in ``BUILD_DIR`` under a hash of the compiler, its command, the source and the CPU's
    flags (``-march=native``), and reused while those stay the same."""

    VARIANT_FLAGS = {"default": [], "wide": [WIDE_FLAG], "scalar_atan2": ["-DSCALAR_ATAN2"]}

    def __init__(self, workdir: str, iters: int, cache_dir: str | None = None):
        self.workdir, self.iters, self.cache_dir = workdir, iters, cache_dir
        self.cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        self.exes, self.commands, self.notes, self.reused = {}, {}, [], []
        self.version = None
        if self.cc is None:
            self.notes.append("no C compiler found: C references skipped")
            return
        out = subprocess.run([self.cc, "--version"], capture_output=True, text=True).stdout
        self.version = out.splitlines()[0] if out else os.path.basename(self.cc)

    def _command(self, key, exe):
        mech, name, variant = key
        real = "float" if name == "float32" else "double"
        return [self.cc, *C_FLAGS, *self.VARIANT_FLAGS[variant], f"-DREAL={real}", f"-DITERS={self.iters}",
                C_SOURCES[mech], "-o", exe, "-lm"]

    def _cached_path(self, key):
        if self.cache_dir is None:
            return None
        source = b""
        for path in (C_SOURCES[key[0]], C_HARNESS):  # the reference and the harness it includes
            with open(path, "rb") as f:
                source += f.read()
        h = hashlib.sha256()
        for part in (self.version, " ".join(self._command(key, "")[1:]), cpu_flags()):
            h.update(part.encode() + b"\0")
        h.update(source)
        return os.path.join(self.cache_dir, f"{'_'.join(key)}_{h.hexdigest()[:16]}")

    def build(self, keys) -> float:
        """Build every ``key`` (two compilers at a time); returns the seconds it took."""
        if self.cc is None:
            return 0.0
        t = time.perf_counter()
        pending = []
        for key in keys:
            exe = self._cached_path(key)
            self.commands[key] = " ".join([os.path.basename(self.cc), *self._command(key, "EXE")[1:]]).replace(HERE + os.sep, "")
            if exe is not None and os.access(exe, os.X_OK):
                self.exes[key] = exe
                self.reused.append("/".join(key))
            else:
                pending.append((key, exe))
        running = []
        while pending or running:
            while pending and len(running) < 2:
                key, final = pending.pop(0)
                exe = os.path.join(self.workdir, "_".join(key))
                cmd = self._command(key, exe)
                running.append((key, exe, final, cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
            key, exe, final, cmd, proc = running.pop(0)
            _, err = proc.communicate()
            if proc.returncode != 0:
                self.notes.append(f"C reference {key} skipped: {' '.join(cmd)} failed: {err.strip()[:500]}")
                continue
            if final is not None:
                os.makedirs(self.cache_dir, exist_ok=True)
                tmp = f"{final}.{os.getpid()}"
                shutil.copy2(exe, tmp)
                os.replace(tmp, final)
                exe = final
            self.exes[key] = exe
        return time.perf_counter() - t

    def get(self, mech, name, variant="default"):
        return self.exes.get((mech, name, variant))


def run_c_raw(exe: str, workdir: str, dtype, consts, lm, x0, repeats: int):
    """Run a C reference: ``(report, x_N (n, dof), residual (n,))``; ``consts`` are the
    arrays written between ``n`` and the batch (mechanism constants, Jinv, alpha)."""
    inp, outp = os.path.join(workdir, "input.bin"), os.path.join(workdir, "output.bin")
    n, dof = lm.shape
    with open(inp, "wb") as f:
        np.int64(n).tofile(f)
        for a in (*consts, lm, x0):
            np.ascontiguousarray(a, dtype).tofile(f)
    proc = subprocess.run([exe, inp, outp, str(repeats)], capture_output=True, text=True, check=True)
    report = json.loads(proc.stdout)
    out = np.fromfile(outp, dtype)
    os.remove(inp)
    os.remove(outp)
    return report, out[: dof * n].reshape(n, dof), out[dof * n :]


def run_c(exe: str, workdir: str, dtype, base, jinv, alpha, lm, x0, repeats: int):
    """Best seconds of the stylus's C reference, its threads and its ``(x_N, residual)``."""
    report, x, res = run_c_raw(exe, workdir, dtype, (base, jinv, np.array([alpha])), lm, x0, repeats)
    return min(report["seconds"]), report["threads"], x, res


# --- the Gough–Stewart platform and the delta --------------------------------------------------


def offset_rule(m) -> str:
    """How ``initial_offsets`` measures the 1 mm: ``"error_norm"``, ``"chart_mm"`` or ``"metric"``."""
    if m.error_weights is not None:
        return "error_norm"
    if all(u == "mm" for u in m.pose_units):
        return "chart_mm"
    return "metric"


OFFSET_RULES = {
    "error_norm": "1 mm in the mechanism's error norm |w ⊙ e| (its error_weights), random directions",
    "chart_mm": "1 mm in the chart's Euclidean norm (every pose coordinate in mm), random directions",
    "metric": "1 mm in the Theorem's metric (largest displacement of the moving body's attachment points, "
    "Mechanism.on_sphere), random chart directions; the mechanism declares no error_weights",
}


def _mechanism_draws(n: int, box, dof: int, seed: int):
    """Uniform map coordinates of the box ``(n, k)`` and standard normals ``(n, dof)``,
    float64 (NumPy's generator: no compile)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(box.lower, np.float64), np.asarray(box.upper, np.float64)
    return lo + rng.random((n, lo.size)) * (hi - lo), rng.standard_normal((n, dof))


def initial_offsets(m, x_true, z, rule: str):
    """Offsets of 1 mm along the random directions ``z`` (see :func:`offset_rule`)."""
    if rule == "error_norm":
        w = jnp.asarray(m.error_weights, z.dtype)
        return z / jnp.sqrt(jnp.sum((w * z) ** 2, axis=-1, keepdims=True))
    if rule == "chart_mm":
        return z / jnp.sqrt(jnp.sum(z * z, axis=-1, keepdims=True))
    return m.on_sphere(x_true, z, 1.0) - x_true


_initial_offsets = jax.jit(initial_offsets, static_argnums=3)
_jinv = jax.jit(lambda m: jnp.linalg.inv(m.jacobian(m.nominal)))
_ik = jax.jit(lambda m, x: m.lengths(x))


def make_mechanism_problem(name: str, n: int, dtype, seed: int = 0):
    """``(mechanism in dtype, q (n, dof), x_init (n, dof), x_true (n, dof), offset rule)``:
    poses drawn in float64 (``m.poses_from_coordinates`` of uniform samples of the box
    ``m.default_workspace()``) and rounded to ``dtype``, ``q = m.lengths(x_true)`` computed in
    ``dtype`` (what ``hj.inverse_kinematics`` computes, jitted)."""
    m = hj.default_geometry(name)
    m64 = m.astype(jnp.float64)
    coords, z = _mechanism_draws(n, m.default_workspace(), m.n, seed)
    x_true = m64.poses_from_coordinates(jnp.asarray(coords))
    z = jnp.asarray(z)
    rule = offset_rule(m)
    x_init = x_true + _initial_offsets(m64, x_true, z, rule)
    md = m.astype(dtype)
    xt, xi = x_true.astype(dtype), x_init.astype(dtype)
    q = _ik(md, xt)
    jax.block_until_ready((q, xi))
    return md, q, xi, xt, rule


def c_constants(m, np_dtype):
    """The mechanism's constants as its C reference reads them."""
    if m.name == "gough_stewart":
        return (np.asarray(m.base_points, np_dtype), np.asarray(m.platform_points, np_dtype))
    if m.name == "delta":
        return (np.array([float(np.asarray(getattr(m, f))) for f in ("base_radius", "effector_radius", "upper_arm", "forearm")], np_dtype),)
    raise ValueError(m.name)


def max_by_unit(m, a) -> dict:
    """``max |a|`` over the batch per pose unit of ``m`` (NaN counts as inf)."""
    a = np.abs(np.asarray(a, np.float64))
    a = np.where(np.isnan(a), np.inf, a)
    units = list(m.pose_units)
    return {u: float(a[:, [i for i, v in enumerate(units) if v == u]].max()) for u in dict.fromkeys(units)}


def nan_aware_diff(a, b):
    """``|a - b|``, 0 where both are NaN, inf where one is."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    both = np.isnan(a) & np.isnan(b)
    d = np.abs(a - b)
    return np.where(both, 0.0, np.where(np.isnan(d), np.inf, d))


@contextlib.contextmanager
def kernel(mode: str):
    """``HAPJAX_KERNEL=mode`` inside the block (``jax``: the pure-JAX kernel)."""
    old = os.environ.get(hj.KERNEL_ENV)
    os.environ[hj.KERNEL_ENV] = mode
    try:
        yield
    finally:
        if old is None:
            del os.environ[hj.KERNEL_ENV]
        else:
            os.environ[hj.KERNEL_ENV] = old


def time_hapjax(m, q, xi, xt, iters, repeats, jitted: bool):
    """One hapjax measurement: ``(row, solution)``; ``row["kernel"]`` is the path that ran."""
    if jitted:
        solve = jax.jit(lambda g, l, x: hj.fk_fixed_jacobian(g, l, x, nominal=g.nominal, iters=iters))

        def call():
            return jax.block_until_ready(solve(m, q, xi))
    else:

        def call():
            return jax.block_until_ready(hj.fk_fixed_jacobian(m, q, xi, nominal=m.nominal, iters=iters))

    first, best, sol = best_of(call, repeats)
    n = q.shape[0]
    row = {
        "n": n,
        "seconds": best,
        "pose_iterations_per_s": n * iters / best,
        "first_call_seconds": first,
        "compile_seconds": max(first - best, 0.0),
        "max_error": max_by_unit(m, np.asarray(sol.x) - np.asarray(xt)),
        "status_counts": hj.status_counts(sol.status),
        "kernel": hj.kernel_info(m, q.dtype)["path"],
    }
    return row, sol


def time_jax_kernel(m, q, xi, xt, iters, repeats, sol):
    """The pure-JAX kernel on the same problem (``HAPJAX_KERNEL=jax``), with its largest
    difference from ``sol`` per pose unit."""
    with kernel("jax"):
        row, ref = time_hapjax(m, q, xi, xt, iters, repeats, jitted=False)
    row["max_abs_diff_vs_hapjax"] = max_by_unit(m, nan_aware_diff(np.asarray(ref.x, np.float64), np.asarray(sol.x, np.float64)))
    row["status_equal"] = bool(np.array_equal(np.asarray(ref.status), np.asarray(sol.status)))
    return row


def time_c(exe, workdir, m, np_dtype, jinv, lm, x0, xt, iters, repeats, hap_x, hap_res, tol):
    """One C measurement against hapjax's solution."""
    report, x_c, res_c = run_c_raw(exe, workdir, np_dtype, (*c_constants(m, np_dtype), jinv, np.array([1.0])), lm, x0, repeats)
    n = lm.shape[0]
    best = min(report["seconds"])
    diff = max_by_unit(m, nan_aware_diff(x_c, hap_x))
    row = {
        "n": n,
        "seconds": best,
        "pose_iterations_per_s": n * iters / best,
        "openmp_threads": report["threads"],
        "max_error": max_by_unit(m, x_c - np.asarray(xt, np.float64)),
        "max_abs_diff_vs_hapjax": diff,
        "max_abs_diff_residual_vs_hapjax": float(nan_aware_diff(res_c, hap_res).max()),
        "agrees_with_hapjax": all(v <= tol[u] for u, v in diff.items()),
    }
    for key in ("atan2", "closed_form_samples"):
        if key in report:
            row[key] = report[key]
    return row


def bench_mechanism(name, builds, workdir, sizes, dtypes, iters, repeats, *, jit_variant, wide, scalar_atan2, log):
    """hapjax and C on one mechanism: ``{dtype name: {"rows": [...], ...}}``."""
    out = {}
    for dname in dtypes:
        jdt, ndt = DTYPES[dname]
        tol = AGREEMENT_TOL[dname]
        rows = []
        for n in sizes:
            m, q, xi, xt, rule = make_mechanism_problem(name, n, jdt)
            entry = {"n": n}
            entry["hapjax"], sol = time_hapjax(m, q, xi, xt, iters, repeats, jitted=False)
            log(f"{name} hapjax {dname} n={n}: {entry['hapjax']['pose_iterations_per_s'] / 1e6:.2f} M pose-it/s "
                f"(compile {entry['hapjax']['compile_seconds']:.2f} s)")
            if jit_variant and n == sizes[-1]:
                entry["hapjax_jit"], _ = time_hapjax(m, q, xi, xt, iters, repeats, jitted=True)
                log(f"{name} hapjax_jit {dname} n={n}: {entry['hapjax_jit']['pose_iterations_per_s'] / 1e6:.2f} M pose-it/s")
            if n == sizes[-1] and entry["hapjax"]["kernel"] == "native":
                entry["hapjax_jax_kernel"] = time_jax_kernel(m, q, xi, xt, iters, repeats, sol)
                log(f"{name} hapjax (JAX kernel) {dname} n={n}: "
                    f"{entry['hapjax_jax_kernel']['pose_iterations_per_s'] / 1e6:.2f} M pose-it/s, "
                    f"max |x_JAX - x_native| {entry['hapjax_jax_kernel']['max_abs_diff_vs_hapjax']}")
            hap_x, hap_res = np.asarray(sol.x, np.float64), np.asarray(sol.residual, np.float64)
            jinv = np.asarray(_jinv(m), ndt)
            lm, x0 = np.asarray(q, ndt), np.asarray(xi, ndt)
            variants = ["default"]
            if n == sizes[-1]:
                variants += (["wide"] if wide else []) + (["scalar_atan2"] if scalar_atan2 and name == "delta" else [])
            for variant in variants:
                exe = builds.get(name, dname, variant)
                if exe is None:
                    continue
                key = "c" if variant == "default" else f"c_{variant}"
                entry[key] = time_c(exe, workdir, m, ndt, jinv, lm, x0, xt, iters, repeats, hap_x, hap_res, tol)
                entry[key]["build"] = builds.commands[(name, dname, variant)]
                log(f"{name} {key} {dname} n={n}: {entry[key]['pose_iterations_per_s'] / 1e6:.2f} M pose-it/s, "
                    f"max |x_C - x_hapjax| {entry[key]['max_abs_diff_vs_hapjax']}")
            rows.append(entry)
            del m, q, xi, xt, sol, hap_x, hap_res, lm, x0
        units = dict.fromkeys(hj.default_geometry(name).pose_units)
        out[dname] = {"rows": rows, "initial_error": OFFSET_RULES[rule], "agreement_tolerance": {u: tol[u] for u in units}}
    return out


def summarise(rows_by_dtype, iters) -> dict:
    """Per dtype, at the largest n: hapjax, C (default build, and the faster build), ratios."""
    out = {}
    for dname, block in rows_by_dtype.items():
        e = block["rows"][-1]
        s = {"n": e["n"], "iters": iters, "kernel": e["hapjax"].get("kernel", "jax"),
             "hapjax_pose_iterations_per_s": e["hapjax"]["pose_iterations_per_s"],
             "hapjax_compile_seconds": e["hapjax"]["compile_seconds"]}
        if "hapjax_jax_kernel" in e:
            s["jax_kernel_pose_iterations_per_s"] = e["hapjax_jax_kernel"]["pose_iterations_per_s"]
            s["native_over_jax_kernel"] = s["hapjax_pose_iterations_per_s"] / s["jax_kernel_pose_iterations_per_s"]
            s["max_abs_diff_native_vs_jax_kernel"] = e["hapjax_jax_kernel"]["max_abs_diff_vs_hapjax"]
            s["status_equal_native_vs_jax_kernel"] = e["hapjax_jax_kernel"]["status_equal"]
        if "hapjax_jit" in e:
            s["hapjax_jit_pose_iterations_per_s"] = e["hapjax_jit"]["pose_iterations_per_s"]
        if "c" in e:
            s["c_pose_iterations_per_s"] = e["c"]["pose_iterations_per_s"]
            s["hapjax_over_c"] = s["hapjax_pose_iterations_per_s"] / s["c_pose_iterations_per_s"]
            builds = {"default": e["c"]}
            if "c_wide" in e:
                builds[WIDE_FLAG] = e["c_wide"]
            fastest = max(builds, key=lambda k: builds[k]["pose_iterations_per_s"])
            s["c_faster_build"] = fastest
            s["c_fastest_pose_iterations_per_s"] = builds[fastest]["pose_iterations_per_s"]
            s["hapjax_over_c_fastest"] = s["hapjax_pose_iterations_per_s"] / s["c_fastest_pose_iterations_per_s"]
            if "hapjax_jax_kernel" in e:
                s["jax_kernel_over_c"] = s["jax_kernel_pose_iterations_per_s"] / s["c_pose_iterations_per_s"]
            if "hapjax_jit" in e:
                s["hapjax_jit_over_c_fastest"] = s["hapjax_jit_pose_iterations_per_s"] / s["c_fastest_pose_iterations_per_s"]
            if "c_scalar_atan2" in e:
                s["c_scalar_atan2_pose_iterations_per_s"] = e["c_scalar_atan2"]["pose_iterations_per_s"]
            s["max_abs_diff_hapjax_vs_c"] = e["c"]["max_abs_diff_vs_hapjax"]
            s["agreement_tolerance"] = block["agreement_tolerance"]
            s["agrees"] = all(e[k]["agrees_with_hapjax"] for k in e if k.startswith("c"))
        out[dname] = s
    return out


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


def load_average():
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"one small batch (n = {QUICK_N}) per mechanism, float32 only "
                    "unless --dtypes says otherwise, no latency, jit or extra C builds: a smoke run")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"JSON file to write (default {DEFAULT_OUT})")
    ap.add_argument("--iters", type=int, default=8, help="iterations N per pose (default 8)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 3, quick 1)")
    ap.add_argument("--dtypes", default=None, help="comma-separated dtypes (default float32,float64; quick float32)")
    args = ap.parse_args(argv)
    iters = args.iters
    repeats = args.repeats or (1 if args.quick else 3)
    dtypes = (args.dtypes or ("float32" if args.quick else "float32,float64")).split(",")
    if not dtypes or any(d not in DTYPES for d in dtypes):
        ap.error(f"--dtypes must name some of {', '.join(DTYPES)}")
    sizes = [QUICK_N] if args.quick else STYLUS_SIZES
    target = QUICK_N if args.quick else STYLUS_SIZES[-1]
    ref_sizes = [QUICK_N] if args.quick else STYLUS_REFERENCE_SIZES
    mech_sizes = [QUICK_N] if args.quick else MECHANISM_SIZES
    python_n = 1000
    wide = has_avx512() and not args.quick
    load_start = load_average()

    result = {
        "benchmark": "fixed-Jacobian estimator throughput (docs/theory.md#estimator) on the stylus, the Gough-Stewart platform and the delta",
        "unit": "pose-iterations per second (n * iters / best seconds)",
        "iters": iters,
        "repeats": repeats,
        "quick": args.quick,
        "dtypes": dtypes,
        "protocol": "one warm-up call, then best of `repeats` calls; JAX results block_until_ready; "
        "hapjax called as hj.fk_fixed_jacobian(m, q, x_init, nominal=x0, iters) on (n, dof) arrays; "
        "hapjax_jit: the same call inside jax.jit (no per-call argument checks); C: the same arithmetic, "
        "AoS in and out, OpenMP over samples, timed inside the executable (omp_get_wtime)",
        "problem": "stylus: poses uniform in the default workspace, initial estimates 1 mm off in random directions; "
        "gough_stewart, delta: m.poses_from_coordinates of uniform samples of m.default_workspace(), initial "
        "estimates 1 mm off in random directions (the rule per mechanism under mechanisms.<name>.initial_error)",
        "environment": {
            "device": str(jax.devices()[0].device_kind),
            "jax_devices": len(jax.devices()),
            "platform": jax.default_backend(),
            "cpu_model": cpu_model(),
            "cpu_cores": CORES,
            "avx512": has_avx512(),
            "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            # Set (JAX_COMPILATION_CACHE_DIR), compile_seconds may be cache loads.
            "jax_compilation_cache_dir": jax.config.jax_compilation_cache_dir or None,
            "python": platform.python_version(),
            "jax": jax.__version__,
            "numpy": np.__version__,
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            # Other processes on the machine slow every implementation, and OpenMP's static
            # schedule (C) more than XLA's work stealing: compare ratios at low load.
            "load_average_1min_start": load_start[0] if load_start else None,
            "load_average_start": load_start,
        },
        "kernel": {mech: {name: hj.kernel_info(hj.default_geometry(mech), DTYPES[name][1]) for name in dtypes}
                   for mech in MECHANISMS},
        "hapjax": {},
        "references": {},
        "ratios": {},
        "mechanisms": {},
        "notes": [],
    }
    try:
        import jaxlib

        result["environment"]["jaxlib"] = jaxlib.__version__
    except ImportError:
        pass

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    refs = result["references"]
    with tempfile.TemporaryDirectory() as workdir:
        builds = CBuilds(workdir, iters, BUILD_DIR)
        keys = [(mech, name, "default") for mech in MECHANISMS for name in dtypes]
        if wide:
            keys += [(mech, name, "wide") for mech in MECHANISMS for name in dtypes]
        if not args.quick:
            keys += [("delta", name, "scalar_atan2") for name in dtypes]
        build_seconds = builds.build(keys)
        result["notes"] += builds.notes
        if builds.cc is not None:
            refs["c_compiler"] = f"{builds.version}; {' '.join([os.path.basename(builds.cc), *C_FLAGS])}"
            result["c"] = {
                "compiler": os.path.basename(builds.cc),
                "version": builds.version,
                "flags": C_FLAGS,
                "wide_variant_flag": WIDE_FLAG if wide else None,
                "builds": {"/".join(k): cmd for k, cmd in builds.commands.items()},
                "build_seconds": build_seconds,
                "builds_reused": builds.reused,
            }
        log(f"C builds: {len(builds.exes)} in {build_seconds:.1f} s")

        # --- the stylus: the measurements of every earlier run, unchanged -----------------------
        for name in dtypes:
            dtype = DTYPES[name][0]
            rows = []
            for n in sizes:
                r = bench_hapjax(n, dtype, iters, repeats)
                rows.append(r)
                log(f"hapjax {name} n={n}: {r['pose_iterations_per_s'] / 1e6:.1f} M pose-it/s (compile {r['compile_seconds']:.2f} s)")
            result["hapjax"][name] = rows
        if args.quick:
            result["notes"].append("quick run: single-pose latency not measured")
        else:
            result["hapjax"]["latency_single_pose"] = {name: bench_latency(DTYPES[name][0], iters, 3000) for name in dtypes}
            log(f"latency: {json.dumps(result['hapjax']['latency_single_pose'])}")

        numba_solve, numba_version = make_numba(iters)
        if numba_solve is None:
            result["notes"].append("numba not installed: numba reference skipped")
        stylus_extra = {}
        for name in dtypes:
            dtype = DTYPES[name][1]
            for n in ref_sizes:
                g, l, xi, xt, x0 = make_problem(n, jnp.float32 if dtype == np.float32 else jnp.float64)
                base, lm, x_init = np.asarray(g.base_points), np.asarray(l), np.asarray(xi)
                jinv = np.asarray(_jinv(g))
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

                variants = [("c", "default")]
                if n == target:
                    variants += [("c_wide", "wide")] if wide else []
                for key, variant in variants:
                    exe = builds.get("stylus", name, variant)
                    if exe is None:
                        continue
                    best, threads, x_c, _ = run_c(exe, workdir, dtype, base, jinv, 1.0, lm, x_init, repeats)
                    row = {
                        "n": n,
                        "seconds": best,
                        "pose_iterations_per_s": n * iters / best,
                        "openmp_threads": threads,
                        "max_abs_diff_vs_hapjax_mm": float(np.abs(x_c - hap_x).max()),
                    }
                    if key == "c":
                        refs.setdefault(f"c_{name}", []).append(row)
                    else:
                        row["build"] = builds.commands[("stylus", name, variant)]
                        stylus_extra.setdefault(name, {})[key] = row
                    log(f"C {name} {variant} n={n}: {n * iters / best / 1e6:.1f} M pose-it/s")
                if n == target and hj.kernel_info(g, l.dtype)["path"] == "native":
                    stylus_extra.setdefault(name, {})["hapjax_jax_kernel"] = time_jax_kernel(g, l, xi, xt, iters, repeats, hap)
                    log(f"hapjax (JAX kernel) {name} n={n}: "
                        f"{stylus_extra[name]['hapjax_jax_kernel']['pose_iterations_per_s'] / 1e6:.1f} M pose-it/s")
                if n == target and not args.quick:
                    stylus_extra.setdefault(name, {})["hapjax_jit"], _ = time_hapjax(g, l, xi, xt, iters, repeats, jitted=True)
                    log(f"hapjax_jit {name} n={n}: {stylus_extra[name]['hapjax_jit']['pose_iterations_per_s'] / 1e6:.1f} M pose-it/s")
                del g, l, xi, xt, lm, x_init, hap, hap_x

        if args.quick:
            result["notes"].append("quick run: plain-Python reference not timed")
        else:
            g, l, xi, _, _ = make_problem(python_n, jnp.float64)
            jinv = np.asarray(_jinv(g))
            lm_list, x_list = np.asarray(l).tolist(), np.asarray(xi).tolist()
            _, best, _ = best_of(lambda: python_fixed_jacobian(np.asarray(g.base_points), jinv, 1.0, lm_list, x_list, iters), repeats)
            refs["python_float64"] = [{"n": python_n, "seconds": best, "pose_iterations_per_s": python_n * iters / best}]
            log(f"python n={python_n}: {python_n * iters / best / 1e6:.3f} M pose-it/s")

        def rate(rows, n):
            return next((r["pose_iterations_per_s"] for r in rows if r["n"] == n), None)

        for name in dtypes:
            ours = rate(result["hapjax"][name], target)
            ratios = {"n": target}
            for ref in ("c", "numpy", "numba"):
                theirs = rate(refs.get(f"{ref}_{name}", []), target)
                if theirs:
                    ratios[f"hapjax_over_{ref}"] = ours / theirs
            if "python_float64" in refs:
                ratios["hapjax_over_python_float64"] = ours / refs["python_float64"][0]["pose_iterations_per_s"]
            result["ratios"][name] = ratios

        # The stylus in the per-mechanism form of the other two (its rows at n = target).
        stylus = {}
        for name in dtypes:
            hap_row = dict(next(r for r in result["hapjax"][name] if r["n"] == target))
            hap_row["max_error"] = {"mm": hap_row["max_error_mm"]}
            hap_row["kernel"] = hj.kernel_info(hj.default_geometry(), DTYPES[name][1])["path"]
            entry = {"n": target, "hapjax": hap_row}
            c_row = next((r for r in refs.get(f"c_{name}", []) if r["n"] == target), None)
            tol = AGREEMENT_TOL[name]
            for key, row in [("c", c_row), *stylus_extra.get(name, {}).items()]:
                if row is None:
                    continue
                row = dict(row)
                if key.startswith("c"):
                    row["max_abs_diff_vs_hapjax"] = {"mm": row["max_abs_diff_vs_hapjax_mm"]}
                    row["agrees_with_hapjax"] = row["max_abs_diff_vs_hapjax_mm"] <= tol["mm"]
                entry[key] = row
            stylus[name] = {"rows": [entry], "initial_error": "1 mm in the chart's Euclidean norm (every pose coordinate in mm), "
                            "random directions (hj.random_directions)", "agreement_tolerance": {"mm": tol["mm"]}}
        result["mechanisms"]["stylus"] = {"rows_by_dtype": stylus, "summary": summarise(stylus, iters)}

        # --- the Gough–Stewart platform and the delta ---------------------------------------------
        for mech in ("gough_stewart", "delta"):
            block = bench_mechanism(mech, builds, workdir, mech_sizes, dtypes, iters, repeats, jit_variant=not args.quick,
                                    wide=wide, scalar_atan2=not args.quick, log=log)
            result["mechanisms"][mech] = {"rows_by_dtype": block, "summary": summarise(block, iters)}

    load_end = load_average()
    env = result["environment"]
    env["load_average_1min_end"] = load_end[0] if load_end else None
    env["load_average_end"] = load_end
    if load_start and load_end:
        # The end figure includes this run's own threads (a busy benchmark ends near the core
        # count), so only the start says whether something else was running; both are recorded.
        env["machine_loaded"] = load_start[0] > 0.5 * CORES
        env["machine_loaded_rule"] = ("1-min load average above half the core count at the start (the end figure "
                                      "includes the benchmark's own threads)")
        if env["machine_loaded"]:
            result["notes"].append(
                f"the machine was loaded (1-min load average {load_start[0]:.2f} at the start, {load_end[0]:.2f} at the end, "
                f"on {CORES} cores): these figures are not claims of throughput; compare the ratios within this run"
            )
    result["table"] = {
        mech: {name: {k: v for k, v in s.items() if k in ("n", "kernel", "hapjax_pose_iterations_per_s", "c_pose_iterations_per_s",
                                                         "hapjax_over_c", "c_faster_build", "hapjax_over_c_fastest", "agrees",
                                                         "jax_kernel_over_c", "hapjax_compile_seconds")}
               for name, s in result["mechanisms"][mech]["summary"].items()}
        for mech in MECHANISMS
    }
    disagree = [f"{mech}/{name}" for mech in MECHANISMS for name, s in result["mechanisms"][mech]["summary"].items()
                if s.get("agrees") is False]
    if disagree:
        result["notes"].append(f"hapjax and C disagree beyond the tolerance: {', '.join(disagree)}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")
    log(f"wrote {args.out}: {json.dumps(result['table'])}")
    if disagree:
        log(f"hapjax and C disagree beyond the tolerance: {', '.join(disagree)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
