"""The native CPU kernel of the fixed-Jacobian estimator (``csrc/fk.cc``, docs/performance.md).

The kernel is a shared library built when the package is installed (``setup.py``) and
called through XLA's foreign-function interface (``jax.ffi``): one handler per mechanism
and dtype. :func:`target` decides, outside any trace, whether a call runs there; it does
when the library loaded, the environment does not ask for the JAX kernel
(``HAPJAX_KERNEL=jax``), the backend is the CPU and the mechanism offers the kernel
(:meth:`native_params`). Everything else runs the pure-JAX kernel
(:mod:`hapjax.estimator._kernel`), which is also the reference the tests hold it to.
:func:`kernel_info` says which path runs and why.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.machinery
import os

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError

#: Environment variable choosing the kernel: ``auto`` (native where available), ``jax`` or
#: ``native`` (like auto, but :func:`target` raises where the native kernel cannot run).
KERNEL_ENV = "HAPJAX_KERNEL"
_DTYPES = {np.dtype(np.float32): "f32", np.dtype(np.float64): "f64"}
_MECHANISMS = ("stylus", "gough_stewart", "delta")
_FEASIBLE = ("stylus", "delta")  # mechanisms whose feasibility test the library also holds


def _library_path() -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = os.path.join(here, "_fk_native" + suffix)
        if os.path.exists(path):
            return path
    return None


@functools.cache
def _load() -> tuple[ctypes.CDLL | None, str]:
    """``(library, reason)``: the loaded and registered library, or ``None`` and why not."""
    path = _library_path()
    if path is None:
        return None, "the native kernel is not built (reinstall with a C++17 compiler and OpenMP)"
    if not hasattr(jax, "ffi"):
        return None, f"jax {jax.__version__} has no jax.ffi"
    try:
        lib = ctypes.CDLL(path)
        names = [f"hapjax_fk_{mech}_{suffix}" for mech in _MECHANISMS for suffix in _DTYPES.values()]
        names += [f"hapjax_contract_{mech}_{suffix}" for mech in _MECHANISMS for suffix in _DTYPES.values()]
        names += [f"hapjax_top_vector_{suffix}" for suffix in _DTYPES.values()]
        names += [f"hapjax_error_matrix_{suffix}" for suffix in _DTYPES.values()]
        names += [f"hapjax_feasible_{mech}_{suffix}" for mech in _FEASIBLE for suffix in _DTYPES.values()]
        for name in names:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
        lib.hapjax_native_info.restype = ctypes.c_char_p
    except (OSError, AttributeError, RuntimeError, TypeError) as err:
        return None, f"the native kernel at {path} did not load: {err}"
    return lib, "loaded"


def _mode() -> str:
    mode = os.environ.get(KERNEL_ENV, "auto").strip().lower() or "auto"
    if mode not in ("auto", "jax", "native"):
        raise InputError(f"{KERNEL_ENV} must be auto, jax or native, got {mode!r}")
    return mode


def _decide(geometry, dtype) -> tuple[str | None, str]:
    """``(target or None, why)`` for ``geometry`` in ``dtype`` under the environment's mode."""
    if _mode() == "jax":
        return None, f"{KERNEL_ENV}=jax"
    lib, reason = _load()
    kind = getattr(geometry, "native_kernel", lambda: None)()
    if lib is None:
        return None, reason
    if jax.default_backend() != "cpu":
        return None, f"the default backend is {jax.default_backend()}; the native kernel is for the CPU"
    if kind is None:
        return None, f"{type(geometry).__name__} has no native kernel"
    if np.dtype(dtype) not in _DTYPES:
        return None, f"no native kernel for {np.dtype(dtype)}"
    return f"hapjax_fk_{kind}_{_DTYPES[np.dtype(dtype)]}", "native kernel"


def target(geometry, dtype) -> str | None:
    """The FFI target that runs the fixed-Jacobian estimator for ``geometry`` in ``dtype``,
    or ``None`` for the pure-JAX kernel. Raises ``ValueError`` under ``HAPJAX_KERNEL=native``
    where the native kernel cannot run."""
    name, why = _decide(geometry, dtype)
    if name is None and _mode() == "native":
        raise InputError(f"{KERNEL_ENV}=native but {why}")
    return name


def kernel_info(geometry=None, dtype=np.float32) -> dict:
    """Which kernel :func:`hapjax.fk_fixed_jacobian` runs for ``geometry`` (default the
    stylus) in ``dtype``, with a shared nominal and no history: ``{"path": "native" | "jax",
    "target", "reason", "library", "build", "threads", "environment"}``; ``build`` is the
    compiler and flags the library was built with, ``threads`` its OpenMP thread count."""
    if geometry is None:
        from ..mechanisms._io import default_geometry

        geometry = default_geometry()
    name, why = _decide(geometry, dtype)
    lib, _ = _load()
    return {"path": "native" if name else "jax", "target": name, "reason": why, "library": _library_path(),
            "build": lib.hapjax_native_info().decode() if lib is not None else None,
            "threads": int(lib.hapjax_native_threads()) if lib is not None else None,
            "environment": os.environ.get(KERNEL_ENV, "auto")}


def top_vector_target(dtype, k: int) -> str | None:
    """The FFI target of :func:`top_vector` for ``(k, k)`` matrices in ``dtype``, or ``None``
    (the JAX path): under the environment's mode, read when the caller is traced."""
    if _mode() == "jax" or _load()[0] is None or jax.default_backend() != "cpu":
        return None
    if np.dtype(dtype) not in _DTYPES or not 2 <= k <= 8:
        return None
    return f"hapjax_top_vector_{_DTYPES[np.dtype(dtype)]}"


def top_vector(name: str, a: jax.Array) -> jax.Array:
    """``(..., k)`` the unit top right singular vector of each ``(..., k, k)`` matrix (sign
    arbitrary): the eigenvector of the largest eigenvalue of ``aᵀa`` by cyclic Jacobi sweeps
    in the native kernel (``csrc/fk.cc``); NaN where ``a`` holds a NaN. Not differentiable:
    callers hold it constant (``jax.lax.stop_gradient``)."""
    out = jax.ShapeDtypeStruct(a.shape[:-1], a.dtype)
    return jax.ffi.ffi_call(name, out, vmap_method="broadcast_all")(a)


#: ``(dtype, k)`` where XLA's batched dot on the CPU sums in order without fused multiply-adds,
#: so that :func:`error_matrix` equals it bit for bit (float64 6 x 6: the stylus and the
#: Gough-Stewart platform); XLA sums other shapes and float32 in other orders.
_ERROR_MATRIX_SHAPES = ((np.dtype(np.float64), 6),)


def error_matrix_target(dtype, k: int) -> str | None:
    """The FFI target of :func:`error_matrix` for ``(k, k)`` matrices in ``dtype``, or
    ``None`` (XLA's batched dot): as :func:`top_vector_target`, for the shapes of
    ``_ERROR_MATRIX_SHAPES`` only."""
    name = top_vector_target(dtype, k)
    if name is None or (np.dtype(dtype), k) not in _ERROR_MATRIX_SHAPES:
        return None
    return name.replace("top_vector", "error_matrix")


def error_matrix(name: str, table: jax.Array, idx: jax.Array, jx: jax.Array) -> jax.Array:
    """``E = I - table[idx] @ jx`` ``(n, k, k)`` for Jacobians ``jx (n, k, k)``, a table of
    inverse nominal Jacobians ``(T, k, k)`` and each matrix's row ``idx (n,)`` (read only when
    ``T > 1``), in the native kernel: equal bit for bit to XLA's batched dot on the CPU (each
    sum in order, no fused multiply-adds), without its cost (~0.3 µs per 6 x 6 product).
    Not differentiable: callers that need derivatives use the dot."""
    out = jax.ShapeDtypeStruct(jx.shape, jx.dtype)
    return jax.ffi.ffi_call(name, out, vmap_method="sequential")(table, idx.astype(jnp.int32), jx)


def feasible_target(name: str, geometry) -> str | None:
    """The FFI target of the feasibility test that goes with the estimator target ``name``
    (:func:`target`), or ``None`` (the test runs in JAX): the one the mechanism names
    (:meth:`~hapjax.mechanisms.Mechanism.native_feasibility`), where the library holds it."""
    kind = getattr(geometry, "native_feasibility", lambda: None)()
    if kind not in _FEASIBLE:
        return None
    return f"hapjax_feasible_{kind}_{name.rsplit('_', 1)[1]}"


def feasible(name: str, geometry, lm, reference, undecided) -> jax.Array:
    """``(n,)`` bool: ``geometry.feasible(lm, reference)`` for the ``undecided`` samples of
    ``lm (n, m)``, ``True`` elsewhere (which the status table ignores), in the native
    library (one sample at a time, so a sample's answer does not depend on its batch).
    ``reference (m,)`` is shared."""
    dt = lm.dtype
    call = jax.ffi.ffi_call(name, jax.ShapeDtypeStruct(undecided.shape, jnp.uint8), vmap_method="sequential")
    return call(geometry.native_params(dt), reference.astype(dt), lm, undecided.astype(jnp.uint8)) == 1


def solve(name: str, geometry, lm, x, jinv, alpha, iters: int):
    """The native estimator on ``(n, m)`` arrays: ``(x_N (n, m), residual_0 (n,),
    residual_N (n,), finite_input (n,), finite_N (n,))``, the arrays of
    :func:`hapjax.estimator._kernel.fixed_jacobian_aos` (``finite_input``: every coordinate
    of the sample's inputs finite)."""
    n, m = lm.shape
    dt = lm.dtype
    out = (jax.ShapeDtypeStruct((n, m), dt), jax.ShapeDtypeStruct((n,), dt), jax.ShapeDtypeStruct((n,), dt),
           jax.ShapeDtypeStruct((n,), jnp.uint8))
    call = jax.ffi.ffi_call(name, out, vmap_method="sequential")
    params = geometry.native_params(dt)
    x_n, res0, resn, flags = call(params, jinv.astype(dt), jnp.asarray(alpha, dt), lm, x, iters=np.int64(iters))
    return x_n, res0, resn, (flags & 1) == 1, (flags & 2) == 2


def contract_target(geometry, dtype) -> str | None:
    """The FFI target of the measured contraction (:func:`contract`) for ``geometry`` in
    ``dtype``, or ``None`` (the JAX loop of :mod:`hapjax.estimator._contraction`): the
    estimator's decision (:func:`target`), made outside any trace."""
    name = target(geometry, dtype)
    return None if name is None else name.replace("hapjax_fk_", "hapjax_contract_", 1)


def contract(name: str, geometry, lm, xt, xi, table, idx, alpha, tol, weights, floor, iters: int, *,
             parallel: bool = True):
    """The measured contraction's loop in the native library (``csrc/fk.cc``) on SoA arrays
    ``(m, n)``: ``(e0, e_N, rho_max, product, rescales, counted, first, residual_N)``, each
    ``(n,)``, the quantities of :func:`hapjax.estimator._contraction.contract` before its
    logarithm. ``table (T, m, m)`` holds the inverse nominal Jacobians and ``idx (n,)`` each
    sample's row (read only when ``T > 1``); ``weights (m,)`` or ``None``; ``parallel``: run
    the blocks on the library's threads (off where the caller already runs one call per core)."""
    m, n = xt.shape
    dt = xt.dtype
    w = jnp.ones(m, dt) if weights is None else jnp.asarray(weights, dt)
    vec, ivec = jax.ShapeDtypeStruct((n,), dt), jax.ShapeDtypeStruct((n,), jnp.int32)
    call = jax.ffi.ffi_call(name, (vec, vec, vec, vec, ivec, ivec, ivec, vec), vmap_method="sequential")
    return call(geometry.native_params(dt), table.astype(dt), idx.astype(jnp.int32), jnp.asarray(alpha, dt),
                jnp.asarray(tol, dt), w, lm, xt, xi, floor.astype(dt), iters=np.int64(iters),
                parallel=np.int64(bool(parallel)))
