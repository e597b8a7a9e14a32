"""One front door to every mechanism: defaults by name, JSON dispatch on ``"mechanism"``,
and the inverse kinematics and Jacobian of any mechanism."""

from __future__ import annotations

import functools
import importlib
import json
import os

import jax
import jax.numpy as jnp

from .. import _soa
from .._checks import as_poses, count
from .._errors import InputError
from . import _base

#: mechanism name -> (module, default constructor, {preset name: constructor}).
_MODULES = {
    "stylus": ("hapjax.mechanisms._stylus", "default_geometry", {}),
    "gough_stewart": ("hapjax.mechanisms._gough_stewart", "default_gough_stewart",
                      {"dietmaier": "dietmaier_gough_stewart"}),
    "delta": ("hapjax.mechanisms._delta", "default_delta", {}),
}


def mechanism_names() -> tuple[str, ...]:
    """The names :func:`default_geometry` and the JSON ``"mechanism"`` field accept."""
    return tuple(_MODULES)


def _module(name: str):
    if not isinstance(name, str):
        raise InputError(f"the mechanism must be named by text ({', '.join(_MODULES)}), got {name!r}")
    if name not in _MODULES:
        from .._strict import closest

        raise InputError(f"unknown mechanism {name!r}{closest(str(name), _MODULES)}; "
                         f"choose from {', '.join(_MODULES)}")
    return importlib.import_module(_MODULES[name][0])


def default_geometry(mechanism: str = "stylus", preset: str | None = None):
    """The default of a mechanism: ``"stylus"`` (the paper's device, a reconstruction of its
    geometry), ``"gough_stewart"`` (optionally ``preset="dietmaier"``) or ``"delta"``.

    Each default is documented on its mechanism's page (``docs/``), with its check values.
    """
    mod = _module(mechanism)
    _, default, presets = _MODULES[mechanism]
    if preset is None:
        return getattr(mod, default)()
    if preset not in presets:
        raise InputError(f"the {mechanism} mechanism has no preset {preset!r}"
                         + (f"; presets: {', '.join(presets)}" if presets else ""))
    return getattr(mod, presets[preset])()


def geometry_to_dict(mechanism) -> dict:
    """The JSON form of any mechanism, with its ``"mechanism"`` field."""
    _base.check_mechanism(mechanism, "mechanism")
    return mechanism.to_dict()


def geometry_from_dict(data, *, validate: bool = True):
    """The mechanism that ``data["mechanism"]`` names (absent: the stylus)."""
    if not isinstance(data, dict):
        raise InputError(f"a geometry must be a JSON object, got {type(data).__name__}")
    name = data.get("mechanism", "stylus")
    if not isinstance(name, str):
        raise InputError(f"mechanism must be a string naming one of {', '.join(_MODULES)}, got {name!r}")
    _module(name)
    return _base.REGISTRY[name].from_dict(data, validate=validate)


def save_geometry(mechanism, path: str | os.PathLike) -> None:
    """Write a mechanism to ``path`` as JSON, atomically (a unique temporary file in the
    same folder, then a rename)."""
    from .._files import write_json

    write_json(path, geometry_to_dict(mechanism))


def load_geometry(path: str | os.PathLike, *, validate: bool = True):
    """Read a mechanism from JSON: the one its ``"mechanism"`` field names (no field: the
    stylus). ``ValueError`` for a missing, unreadable or malformed file."""
    data = _read_json(path, "geometry file")
    path = os.fspath(path)
    try:
        return geometry_from_dict(data, validate=validate)
    except ValueError as err:
        raise InputError(f"geometry file {path}: {err}") from None


def inverse_kinematics(mechanism, x) -> jax.Array:
    """Actuator coordinates ``q(x)`` of any mechanism, ``(..., n) -> (..., n)``, in the
    dtype of ``x`` (rod lengths in mm, motor angles in rad)."""
    _base.check_mechanism(mechanism, "mechanism", validate=False)
    x = as_poses("x", x, width=mechanism.n)
    return _lengths_jit(mechanism, x)


@jax.jit
def _lengths_jit(mechanism, x):
    # One compiled program per shape, not one per primitive as op-by-op dispatch would.
    return mechanism.astype(x.dtype).lengths(x)


def actuator_jacobian(mechanism, x) -> jax.Array:
    """``∂q/∂x`` of any mechanism, ``(..., n) -> (..., n, n)`` (closed form where the
    mechanism has one)."""
    _base.check_mechanism(mechanism, "mechanism", validate=False)
    x = as_poses("x", x, width=mechanism.n)
    return mechanism.astype(x.dtype).jacobian(x)


def rod_lengths(geometry, x) -> jax.Array:
    """Inverse kinematics of a rod mechanism: rod lengths ``l(x)``, mm.

    Args:
        geometry: a stylus :class:`hapjax.Geometry` or a Gough–Stewart platform.
        x: ``(..., 6)`` poses in the mechanism's chart.

    Returns:
        ``(..., 6)`` mm (for the stylus: ``|p - q|`` then rods 2..6), in the dtype of ``x``.
    """
    _check_rods(geometry)
    return inverse_kinematics(geometry, x)


def rod_jacobian(geometry, x) -> jax.Array:
    """Closed-form Jacobian ``J(x) = ∂l/∂x`` of :func:`rod_lengths`, ``(..., 6, 6)``."""
    _check_rods(geometry)
    return actuator_jacobian(geometry, x)


def _check_rods(geometry) -> None:
    _base.check_mechanism(geometry, validate=False)
    if not all(u == "mm" for u in geometry.actuator_units):
        raise InputError(f"the {geometry.name} mechanism has no rods (its actuators are "
                         f"{', '.join(geometry.actuator_names)}); use inverse_kinematics")


#: Keys a nominal-set file may hold besides ``nominal_poses_mm``.
NOMINAL_FILE_KEYS = ("count", "mechanism", "table", "settings", "certificate", "certified_workspace_rho",
                     "pose_units", "table_units")


def _read_json(path, what: str):
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise InputError(f"{what}: expected a path, got {type(path).__name__}")
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputError(f"{what} {path} is a directory; give the path of a JSON file")
    if os.path.exists(path) and not os.path.isfile(path):
        raise InputError(f"{what} {path} is not a regular file")

    def no_constant(name):
        raise InputError(f"{what} {path} holds {name}, which is not JSON; write a finite number")

    try:
        with open(path) as f:
            return json.load(f, parse_constant=no_constant)
    except RecursionError:
        raise InputError(f"{what} {path} is nested too deeply") from None
    except FileNotFoundError:
        raise InputError(f"{what} {path} does not exist") from None
    except PermissionError:
        raise InputError(f"{what} {path} cannot be read (permission denied)") from None
    except UnicodeDecodeError:
        raise InputError(f"{what} {path} is not a text (JSON) file") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{what} {path} is not valid JSON: {err}") from None


def load_nominals(path: str | os.PathLike, geometry=None):
    """Read a set of nominal poses: ``[[n numbers], ...]`` or ``{"nominal_poses_mm": [[n
    numbers], ...], ...}`` (as ``hapjax optimize nominals`` writes it; ``"table"`` and the
    other keys of :data:`NOMINAL_FILE_KEYS` may accompany it).

    Returns ``(M, n)`` float64 poses, each validated against ``geometry`` (its nominal
    replaced) when one is given; ``ValueError`` naming the problem otherwise.
    """
    import numpy as np

    from .._strict import check_keys, number_array

    data = _read_json(path, "nominal file")
    path = os.fspath(path)
    try:
        if isinstance(data, dict):
            check_keys("a nominal file", data, ["nominal_poses_mm"], NOMINAL_FILE_KEYS)
            poses = data["nominal_poses_mm"]
        elif isinstance(data, list):
            poses = data
        else:
            raise InputError('a nominal file must hold [[n numbers], ...] or {"nominal_poses_mm": [...]}, '
                             f"got a JSON {type(data).__name__}")
        arr = number_array("nominal_poses_mm", poses)
        n = geometry.n if geometry is not None else (arr.shape[-1] if arr.ndim == 2 else 6)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != n:
            raise InputError(f"nominal_poses_mm must have shape (M, {n}) with M >= 1, got {arr.shape}")
        c = data.get("count", arr.shape[0]) if isinstance(data, dict) else arr.shape[0]
        if isinstance(c, bool) or not isinstance(c, int) or c != arr.shape[0]:
            raise InputError(f"count is {c!r} but the file holds {arr.shape[0]} poses")
        if geometry is not None:
            from ..maps._maps import validate_nominals

            arr = validate_nominals(geometry, arr)
    except ValueError as err:
        raise InputError(f"nominal file {path}: {err}") from None
    return np.asarray(arr, np.float64)


def load_table(path: str | os.PathLike, geometry=None):
    """The selection table of a nominal file (:class:`hapjax.NominalTable`), or ``None`` when
    the file has none (its poses then use the nearest-nominal rule); checked against the
    file's poses and ``geometry``'s map coordinates, ``ValueError`` naming the problem."""
    from ..design._table import NominalTable

    noms = load_nominals(path, geometry)  # checks the path too
    path = os.fspath(path)
    data = _read_json(path, "nominal file")
    if not isinstance(data, dict) or "table" not in data:
        return None
    try:
        return NominalTable.from_dict(data["table"], geometry, noms.shape[0])
    except ValueError as err:
        raise InputError(f"nominal file {path}: {err}") from None


def save_nominals(nominals, path: str | os.PathLike, *, table: dict | None = None, **extra) -> None:
    """Write ``(M, n)`` nominal poses as ``{"nominal_poses_mm": [...], "count": M}`` (plus a
    selection ``table`` and ``extra`` keys of :data:`NOMINAL_FILE_KEYS`), atomically."""
    import numpy as np

    from .._strict import real_array

    arr = np.asarray(real_array("nominals", nominals), np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1 or not np.all(np.isfinite(arr)):
        raise InputError(f"nominals must be a finite (M, n) array with M >= 1, got shape {arr.shape}")
    bad = [k for k in extra if k not in NOMINAL_FILE_KEYS]
    if bad:
        raise InputError(f"unknown nominal-file key {bad[0]!r}; known: {', '.join(NOMINAL_FILE_KEYS)}")
    if "count" in extra and extra["count"] != arr.shape[0]:  # load_nominals would refuse the file
        raise InputError(f"count is {extra['count']!r} but there are {arr.shape[0]} nominal poses; leave count out")
    data = {"nominal_poses_mm": arr.tolist(), "count": int(arr.shape[0]), **{k: v for k, v in extra.items() if k != "count"}}
    if table is not None:
        data["table"] = table if isinstance(table, dict) else table.to_dict()
    from .._files import json_text, write_json

    try:
        json_text(data)
    except (TypeError, ValueError) as err:
        raise InputError(f"the nominal file's extra keys must hold JSON values (finite numbers, text, lists, "
                         f"dicts): {err}") from None
    write_json(path, data)


def sample_poses(key, mechanism, n: int, workspace=None) -> jax.Array:
    """``(n, dof)`` poses uniform in a box of the mechanism's map coordinates (default: its
    ``default_workspace()``, centred on the nominal), from an explicit PRNG key."""
    import jax.numpy as jnp
    import numpy as np

    from .._checks import prng_key

    prng_key(key)
    _base.check_mechanism(mechanism, "mechanism", validate=False)
    n = count("n", n)
    ws = mechanism.default_workspace() if workspace is None else workspace
    if not (hasattr(ws, "lower") and hasattr(ws, "upper")):
        raise InputError(f"workspace must be a box of the mechanism's map coordinates (mechanism.default_workspace(), "
                         f"hj.Workspace or hj.Box), got {type(ws).__name__}")
    lo, hi = np.asarray(ws.lower, np.float64), np.asarray(ws.upper, np.float64)
    if lo.shape != (len(mechanism.workspace_axes),):
        raise InputError(f"the {mechanism.name} workspace has {len(mechanism.workspace_axes)} coordinates, "
                         f"got a box of {lo.size}")
    # With partitionable Threefry (JAX's default) jax.random.uniform's bits are a function of
    # the flat index: one program per size class. Otherwise they depend on the shape.
    size = _soa.size_class(n) if jax.config.jax_threefry_partitionable else n
    return _soa.first(_sample_box_jit(key, mechanism, lo, hi - lo, size), n)


@functools.partial(jax.jit, static_argnames=("n",))
def _sample_box_jit(key, mechanism, lo, span, n):
    dtype = jnp.asarray(mechanism.nominal).dtype
    u = jax.random.uniform(key, (n, lo.size), dtype)
    return mechanism.poses_from_coordinates(jnp.asarray(lo, dtype) + u * jnp.asarray(span, dtype))
