"""A convergence map written to a folder: checkpointed, resumable, locked and verified.

:func:`run_map_to` computes a map (:mod:`hapjax.maps._maps`) into ``out_dir``:

- ``map.npz``: the per-cell statistics on the cell grid (shape ``bins`` per map axis, then
  any per-cell dimension), the axis edges ``edges_<axis>``, ``axes`` and ``hist_edges``,
  sealed with a format version and a sha256 of the arrays bound to the run's fingerprint
  (:mod:`hapjax.maps._checkpoint`). The meaning and unit of each array are in
  ``summary.json`` under ``"map_npz_arrays"`` (:data:`MAP_ARRAYS`).
- ``summary.json``: whole-map figures, speed, memory, the fingerprint, the sha256 of
  ``map.npz``, ``"map_npz_arrays"``; strict JSON (an infinite figure is ``null``).
- ``checkpoint.npz`` every ``checkpoint_every`` seconds, on SIGINT or SIGTERM (then
  :class:`MapInterrupted` is raised), and at the end; and one PNG per heatmap.

The folder is claimed with :class:`hapjax._files.OutputFolder` (an OS lock for the run's
lifetime, a manifest of what hapjax wrote). Rerunning with the same settings resumes from
the checkpoint, bit-identical to an uninterrupted run whatever the chunk size or device
count, or does nothing when the map is complete; other settings, a damaged checkpoint or
output, or files hapjax did not write are refused (``ValueError``) unless ``overwrite``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import math
import os
import resource
import signal
import sys
import threading
import time
from typing import Callable

import jax
import numpy as np

from .. import _files
from .._errors import InputError
from ..estimator._status import Status
from ..mechanisms._io import default_geometry, geometry_to_dict
from . import _aggregate
from . import _checkpoint
from . import _maps

MAP, SUMMARY = "map.npz", "summary.json"
PNGS = ("rho_worst.png", "rho_median.png", "divergent_fraction.png", "rho_guaranteed.png")
#: Every file a map run writes into its folder.
OUTPUTS = (MAP, SUMMARY, _checkpoint.CHECKPOINT) + PNGS
SUMMARY_FORMAT = 2
#: Samples per chunk by default (:func:`hapjax.maps._maps.prepare`'s default).
DEFAULT_CHUNK = inspect.signature(_maps.prepare).parameters["chunk_size"].default
DEFAULT_CHECKPOINT_SECONDS = 5.0
#: Largest block: its per-sample arrays are materialised at once.
MAX_BLOCK_SAMPLES = 2**22

_CELL = "per cell"
#: ``map.npz`` arrays: ``name -> (unit, meaning)``; ``edges_<axis>`` are added per map.
MAP_ARRAYS = {
    "count": ("samples", f"{_CELL}: samples in the cell"),
    "rho_max": ("1", f"{_CELL}: largest measured per-step contraction rho_hat (0 when empty)"),
    "rho_min": ("1", f"{_CELL}: smallest rho_hat"),
    "rho_mean": ("1", f"{_CELL}: mean rho_hat, each capped at {_aggregate.FIXED_CAP:g}"),
    "rho_median": ("1", f"{_CELL}: upper bound of the median rho_hat (upper edge of its histogram bin)"),
    "rho_median_lo": ("1", f"{_CELL}: lower bound of the median rho_hat"),
    "rho_p99": ("1", f"{_CELL}: upper bound of the 99th percentile of rho_hat"),
    "rho_p99_lo": ("1", f"{_CELL}: lower bound of the 99th percentile of rho_hat"),
    "rho_geo_mean": ("1", f"{_CELL}: mean geometric-mean rate over the iterations"),
    "rho_geo_max": ("1", f"{_CELL}: largest geometric-mean rate"),
    "divergent_fraction": ("1", f"{_CELL}: share of samples whose status is DIVERGED"),
    "status_counts": ("samples", f"{_CELL}, last axis the status ({', '.join(s.name for s in Status)}): samples"),
    "rho_analytic_max": ("1", f"{_CELL}: largest guaranteed rate rho_analytic of the Theorem (inf: no formula, "
                              "r >= shortest nominal rod)"),
    "guaranteed_fraction": ("1", f"{_CELL}: share of samples with rho_analytic < 1"),
    "violations": ("samples", f"{_CELL}: guaranteed samples whose rho_hat exceeds rho_analytic (the Theorem says 0)"),
    "r_max": ("mm", f"{_CELL}: largest Theorem distance max(|p - p0|, |q - q0|) to the nearest nominal"),
    "r_min": ("mm", f"{_CELL}: smallest Theorem distance to the nearest nominal"),
    "e_final_max": ("mm", f"{_CELL}: largest error after the last iteration"),
    "iters_to_tol_mean": ("iterations", f"{_CELL}: mean iterations to reach the tolerance (N + 1 when never)"),
    "nominal_counts": ("samples", f"{_CELL}, last axis the nominal: samples nearest to each nominal"),
    "rho_hist": ("samples", f"{_CELL}, last axis the bin: histogram of rho_hat over hist_edges, plus an underflow "
                            "(first) and an overflow (last, and non-finite) bin"),
    "axes": ("-", "names of the map axes, in the order of the grid's dimensions"),
    "hist_edges": ("1", f"{_aggregate.HIST_BINS + 1} log-spaced edges of the regular rho_hat histogram bins"),
}


def array_docs(axes, geometry) -> dict:
    """``{name: {"unit", "meaning"}}`` of every array of a ``map.npz`` of ``geometry`` (a
    mechanism) over ``axes``."""
    docs = {k: {"unit": u, "meaning": m} for k, (u, m) in MAP_ARRAYS.items()}
    if geometry.name != "stylus":  # the metric and the guarantee as this mechanism has them
        metric = "Theorem distance (largest attachment-point displacement, Mechanism.distance)"
        docs["r_max"]["meaning"] = f"{_CELL}: largest {metric} to the nearest nominal"
        if not getattr(geometry, "has_lemma_constants", False):
            docs["rho_analytic_max"]["meaning"] = (f"{_CELL}: inf: the {geometry.name} mechanism has no Lemma "
                                                   "constants, so no guaranteed rate (hapjax certify bounds it)")
    units = dict(zip(geometry.workspace_axes, geometry.workspace_units))
    for a in axes:
        docs[f"edges_{a}"] = {"unit": units.get(a, "?"), "meaning": f"bins + 1 cell edges along {a}"}
    docs[_checkpoint.META_KEY] = {"unit": "-", "meaning": "JSON: file kind, format version, sha256 of the fingerprint"}
    docs[_checkpoint.CHECKSUM_KEY] = {"unit": "-", "meaning": "sha256 of the meta and of every other array"}
    return docs


@dataclasses.dataclass(frozen=True)
class MapResult:
    """What :func:`run_map_to` did and produced.

    Attributes:
        out_dir: the folder.
        stats: per-cell statistics as stored in ``map.npz`` (cell-grid shaped, NumPy).
        edges: one edge array per map axis (mm or degrees).
        summary: the content of ``summary.json``.
        already_complete: the folder held this map already; nothing was computed.
        resumed_from_sample: samples taken from a checkpoint (0: a fresh run).
        computed_samples: samples computed by this call.
        paths: the files written or found, by name.
    """

    out_dir: str
    stats: dict
    edges: tuple
    summary: dict
    already_complete: bool
    resumed_from_sample: int
    computed_samples: int
    paths: dict


class MapInterrupted(Exception):
    """A map stopped by SIGINT or SIGTERM after checkpointing; rerun to resume."""

    def __init__(self, signum: int, next_sample: int, total: int, out_dir: str):
        self.signum, self.next_sample, self.total, self.out_dir = signum, next_sample, total, out_dir
        name = signal.Signals(signum).name
        super().__init__(f"interrupted by {name}; {next_sample:,} of {total:,} samples are saved in "
                         f"{os.path.join(out_dir, _checkpoint.CHECKPOINT)}: rerun the same command to resume")


def settings(spec: _maps.MapSpec, geometry, nominals) -> dict:
    """Everything that determines a map's result (the fingerprint's content); ``spec``
    with its workspace resolved (:meth:`hapjax.maps._maps.MapSpec.for_mechanism`). A map
    on the native contraction loop says so (``"contraction_loop"``): its last bits differ
    from the JAX loop's, so a checkpoint of one never resumes on the other."""
    noms = None if nominals is None else np.asarray(nominals, np.float64).tolist()
    out = {"spec": spec.to_dict(), "geometry": geometry_to_dict(geometry), "nominals": noms}
    if _maps.contraction_loop(geometry, spec.dtype) is not None:
        out["contraction_loop"] = "native"
    return out


def map_fingerprint(spec: _maps.MapSpec, geometry, nominals=None) -> str:
    return _checkpoint.fingerprint(settings(spec.for_mechanism(geometry), geometry, nominals))


def _json_safe(obj):
    """``obj`` as strict JSON values: non-finite floats become ``None``, tuples lists,
    NumPy scalars Python numbers, anything else its ``str``."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def global_figures(merged: dict, nominals: int) -> dict:
    """Whole-map figures from the merged aggregate (all cells folded into one)."""
    total = {k: (v.max(axis=0, keepdims=True) if k == "fmax" else v.sum(axis=0, keepdims=True)) for k, v in merged.items()}
    s = _aggregate.statistics(total, nominals)
    return {
        "rho_max": float(s["rho_max"][0]),
        "rho_median": float(s["rho_median"][0]),
        "rho_median_lower": float(s["rho_median_lo"][0]),
        "rho_p99": float(s["rho_p99"][0]),
        "rho_p99_lower": float(s["rho_p99_lo"][0]),
        "rho_mean": float(s["rho_mean"][0]),
        "rho_geo_mean": float(s["rho_geo_mean"][0]),
        "divergent_fraction": float(s["divergent_fraction"][0]),
        "status_counts": {st.name: int(s["status_counts"][0, st.value]) for st in Status},
        "guaranteed_fraction": float(s["guaranteed_fraction"][0]),
        "guarantee_violations": int(s["violations"][0]),
        "rho_analytic_max": float(s["rho_analytic_max"][0]),
        "r_max_mm": float(s["r_max"][0]),
        "e_final_max_mm": float(s["e_final_max"][0]),
        "iters_to_tol_mean": float(s["iters_to_tol_mean"][0]),
    }


def map_arrays(stats: dict, edges, axes) -> dict:
    """The arrays of ``map.npz``: statistics on the cell grid, edges, axes, histogram edges."""
    grid = tuple(len(e) - 1 for e in edges)
    arrays = {k: np.asarray(v).reshape(grid + np.shape(v)[1:]) for k, v in stats.items()}
    arrays.update({f"edges_{a}": np.asarray(e, np.float64) for a, e in zip(axes, edges)})
    arrays["axes"] = np.array(list(axes))
    arrays["hist_edges"] = _aggregate.hist_edges()
    return arrays


def read_map(path: str, fp: str | None = None) -> tuple[dict, tuple, tuple]:
    """``(stats, edges, axes)`` of a verified ``map.npz`` (of the run ``fp`` when given),
    or :class:`hapjax.maps._checkpoint.Damaged`."""
    arrays, meta = _checkpoint.open_sealed(path, "map")
    if fp is not None and meta.get("fingerprint_sha256") != _checkpoint.digest(fp):
        raise _checkpoint.Damaged(f"{path} belongs to another map than its summary: rerun with --overwrite")
    try:
        axes = tuple(str(a) for a in arrays.pop("axes"))
        edges = tuple(arrays.pop(f"edges_{a}") for a in axes)
        arrays.pop("hist_edges")
    except KeyError as err:
        raise _checkpoint.Damaged(f"{path} lacks {err}: rerun with --overwrite") from None
    return arrays, edges, axes


def _read_summary(path: str) -> dict | None:
    if not os.path.lexists(path):
        return None
    bad = f"{path} is damaged or is not a hapjax map summary"
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError, RecursionError) as err:
        raise _checkpoint.Damaged(f"{bad} ({_checkpoint._reason(err)}): rerun with --overwrite") from None
    if not isinstance(data, dict):
        raise _checkpoint.Damaged(f"{bad} (it holds a JSON {type(data).__name__}, not an object): rerun with --overwrite")
    if data.get("format") != SUMMARY_FORMAT or not isinstance(data.get("fingerprint"), str) or not isinstance(
            data.get("complete"), bool) or not isinstance(data.get("map_npz_sha256"), str):
        raise _checkpoint.Damaged(f"{bad} (format, fingerprint or checksum missing): rerun with --overwrite")
    return data


# --------------------------------------------------------------------------- running


@contextlib.contextmanager
def _signals_caught():
    """SIGINT and SIGTERM set a flag (read between chunks) instead of killing the run; a
    second one stops at once. Only in the main thread (elsewhere nothing changes)."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def handler(signum, frame):
        if caught:
            raise KeyboardInterrupt
        caught.append(signum)

    old = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
        yield caught
    finally:
        for s, h in old.items():
            signal.signal(s, h)


#: Recently prepared maps (their compiled programs), reused by a run of the same settings.
_PREPARED: dict = {}
_PREPARED_KEEP = 4


def _prepare(spec, geometry, nominals, fp, chunk_size, block_samples, devices, initial) -> _maps.MapRun:
    """:func:`hapjax.maps._maps.prepare`, reusing the compiled programs of an earlier run of
    the same settings and block size in this process (the chunk size is a runtime value)."""
    _maps.check_sizes(chunk_size, block_samples)
    devs = _maps._check_devices(devices)
    # The class too: a subclass may change the kinematics without changing the JSON form.
    key = (fp, type(geometry), block_samples, tuple(str(d) for d in devs), jax.process_index())
    cached = _PREPARED.pop(key, None)
    if cached is None:
        run = _maps.prepare(spec, geometry, nominals, chunk_size=chunk_size, block_samples_=block_samples,
                            initial=initial, devices=devs)
    else:
        ident = _aggregate.empty(cached.prob.cells, cached.prob.nominals.shape[0])
        aggs = {d: jax.device_put(initial if (initial is not None and i == 0) else ident, d) for d, i in cached.local}
        nd, bp, resolved = len(devs), cached.block_poses, cached.prob.spec
        blocks = max(1, -(-chunk_size // (resolved.per_pose * bp * nd)))  # as prepare plans them
        blocks = min(blocks, max(1, -(-resolved.n_poses // (bp * nd))))
        run = dataclasses.replace(cached, aggs=aggs, blocks=blocks, compile_s=0.0)
    _PREPARED[key] = dataclasses.replace(run, aggs={})  # the programs only: no aggregate stays held
    while len(_PREPARED) > _PREPARED_KEEP:
        _PREPARED.pop(next(iter(_PREPARED)), None)
    return run


def _decide(save_now: bool, stop: bool) -> tuple[bool, bool]:
    """Whether to checkpoint and whether to stop after this chunk. Under
    ``jax.distributed`` process 0 decides for all (merging is a collective, so every
    process must checkpoint, and stop, after the same chunk)."""
    if jax.process_count() == 1:
        return save_now, stop
    from jax.experimental import multihost_utils

    flags = np.asarray(multihost_utils.broadcast_one_to_all(np.array([save_now, stop], np.int32)))
    return bool(flags[0]), bool(flags[1])


def _progress_fn(progress, total: int, done: int) -> tuple[Callable[[int], None], Callable[[], None]]:
    if callable(progress):
        return (lambda n: progress(n, total)), (lambda: None)
    if not progress:
        return (lambda n: None), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, unit="sample", unit_scale=True, dynamic_ncols=True, desc="hapjax map",
               disable=None)
    state = {"n": done}

    def update(n):
        bar.update(n - state["n"])
        state["n"] = n

    return update, bar.close


def _subtitle(spec, name, is_default, fold) -> str:
    if name == "stylus":
        geo = "default geometry (a reconstruction, not the paper's device)" if is_default else "user geometry"
    else:
        geo = f"{'default' if is_default else 'user'} {name} geometry"
    where = f"ball r = {spec.r:g} mm" if spec.kind == "ball" else "box workspace"
    return f"{geo}; {where}; {spec.n_samples:.3g} samples, d = {spec.d:g} mm, N = {spec.iters}{fold}"


def _plots(folder, merged, prob, spec, is_default) -> list[str]:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("hapjax map: matplotlib is not installed; skipping the PNG heatmaps", file=sys.stderr)
        return []
    from ..plots._plot_maps import write_heatmaps

    axes, edges = list(spec.axes), list(prob.edges)
    fold = ""
    while len(axes) > 2:  # draw a 3-axis map folded over its last axis
        merged = _aggregate.fold_cells(merged, tuple(len(e) - 1 for e in edges), len(axes) - 1)
        fold = f", folded over {axes.pop()}"
        edges.pop()
    stats = _aggregate.statistics(merged, prob.nominals.shape[0])
    with folder.staging_folder() as tmp:
        paths = write_heatmaps(stats, edges, tuple(axes), tmp, _subtitle(spec, prob.geometry.name, is_default, fold),
                               units=dict(zip(prob.geometry.workspace_axes, prob.geometry.workspace_units)))
        return [folder.adopt(p) for p in paths]


def _check_counts(ckpt: _checkpoint.Checkpoint, path: str, per_pose: int) -> None:
    """Every sample of the first ``next_pose`` poses is counted once, in one cell and one
    histogram bin: a checkpoint whose sums disagree is damaged, whatever its checksum."""
    want = ckpt.next_pose * per_pose
    count = int(ckpt.aggregate["isum"][:, 0].sum())
    hist = int(ckpt.aggregate["hist"].sum())
    if count != want or hist != want:
        raise _checkpoint.Damaged(f"{path} is damaged (it counts {count:,} samples, its position says {want:,}): "
                                  f"rerun with --overwrite to start again")


def _other_arguments(out: str) -> ValueError:
    return InputError(f"{out} holds a map made with other arguments: pass --overwrite to replace it or choose another --out")


def _existing(out, fp, expected, n_poses, k, overwrite):
    """``(summary, checkpoint)`` already in ``out``: the summary only when the map is
    complete (its ``map.npz`` checked against it), the verified checkpoint otherwise (or
    ``None``); ``ValueError`` for another map's files or a damaged one."""
    if overwrite or not os.path.isdir(out):
        return None, None
    summary = _read_summary(os.path.join(out, SUMMARY))
    if summary is not None and summary["fingerprint"] != fp:
        raise _other_arguments(out)
    if summary is not None and summary["complete"]:
        map_path = os.path.join(out, MAP)
        if not os.path.isfile(map_path):
            raise _checkpoint.Damaged(f"{map_path} is missing from a finished map: rerun with --overwrite")
        if _files.sha256_file(map_path) != summary["map_npz_sha256"]:
            raise _checkpoint.Damaged(f"{map_path} is damaged or was edited (its sha256 is not the summary's): "
                                      f"rerun with --overwrite")
        return summary, None
    ckpt_path = os.path.join(out, _checkpoint.CHECKPOINT)
    ckpt = _checkpoint.load(out, expected=expected)
    if ckpt is not None:
        if ckpt.fingerprint != fp:
            raise _other_arguments(out)
        if ckpt.n_poses != n_poses or ckpt.per_pose != k:
            raise _checkpoint.Damaged(f"{ckpt_path} is damaged (its plan, {ckpt.n_poses} poses of {ckpt.per_pose}, "
                                      f"is not this map's): rerun with --overwrite to start again")
        _check_counts(ckpt, ckpt_path, k)
    return None, ckpt


_PLANS: dict = {}


def _default_dict(name: str) -> dict:
    key = ("default", name)
    if key not in _PLANS:
        _PLANS[key] = geometry_to_dict(default_geometry(name))
    return _PLANS[key]


def _plan(spec, geometry, nominals):
    """``(problem, nominals, fingerprint, aggregate shapes)``: every check of the inputs,
    nothing compiled; remembered for the last few settings (the command line plans a map
    once to check it and once to run it)."""
    if not isinstance(spec, _maps.MapSpec):
        raise InputError(f"spec must be a hapjax MapSpec, got {type(spec).__name__}")
    gdict = geometry_to_dict(geometry)
    key = _checkpoint.fingerprint({"spec": spec.to_dict(), "geometry": gdict,
                                   "nominals": None if nominals is None else np.asarray(nominals, np.float64).tolist()})
    if key in _PLANS:
        return _PLANS[key]
    prob = _maps.make_problem(spec, geometry, nominals)  # validates everything, compiles nothing big
    nominals = None if nominals is None else prob.nominals
    fp = _checkpoint.fingerprint(settings(prob.spec, geometry, nominals))
    expected = {n: a.shape for n, a in _aggregate.empty(prob.cells, prob.nominals.shape[0]).items()}
    _PLANS[key] = plan = (prob, nominals, fp, expected)
    while len(_PLANS) > 16:
        _PLANS.pop(next(iter(_PLANS)))
    return plan


def plan_map(spec: _maps.MapSpec, geometry, nominals=None):
    """The checked problem of a map (:func:`hapjax.maps._maps.make_problem`), ``ValueError``
    for bad inputs; nothing is compiled."""
    return _plan(spec, geometry, nominals)[0]


def inspect_folder(out_dir, spec: _maps.MapSpec, geometry, nominals=None, *, overwrite: bool = False) -> str:
    """What :func:`run_map_to` would do with ``out_dir``, changing nothing: ``"new"``,
    ``"complete: nothing to do"`` or ``"resume from sample N"``; ``ValueError`` for
    what it would refuse."""
    out = os.fspath(out_dir) if isinstance(out_dir, os.PathLike) else out_dir
    prob, nominals, fp, expected = _plan(spec, geometry, nominals)
    spec = prob.spec
    _files.check_folder_target(out, "--out")
    if not os.path.isdir(out):
        return "a new folder"
    _files.OutputFolder._check(out, "map", list(OUTPUTS), overwrite, fp, "--out", True)
    summary, ckpt = _existing(out, fp, expected, spec.n_poses, spec.per_pose, overwrite)
    if summary is not None:
        return "already complete for these arguments: nothing to do"
    if ckpt is not None:
        return f"resumes from sample {ckpt.next_pose * spec.per_pose:,} of {spec.n_samples:,}"
    return "replaced (--overwrite)" if overwrite and os.listdir(out) else "a new map"


def run_map_to(
    out_dir: str | os.PathLike,
    spec: _maps.MapSpec,
    geometry,
    nominals=None,
    *,
    checkpoint_every: float = DEFAULT_CHECKPOINT_SECONDS,
    overwrite: bool = False,
    progress: bool | Callable[[int, int], None] = True,
    plots: bool = True,
    chunk_size: int = DEFAULT_CHUNK,
    block_samples: int = _maps.BLOCK_SAMPLES,
    devices=None,
    extra: dict | None = None,
) -> MapResult:
    """Compute the map of ``spec`` for ``geometry`` (and ``nominals``) into ``out_dir``,
    resuming from its checkpoint; see the module doc.

    Args:
        checkpoint_every: seconds between checkpoints (positive).
        overwrite: replace whatever map (or other outputs) the folder holds.
        progress: a tqdm bar on stderr when it is a terminal (``True``), none (``False``),
            or ``progress(samples_done, samples_total)`` called after every chunk.
        plots: draw the PNG heatmaps (needs matplotlib).
        chunk_size, block_samples, devices: as :func:`hapjax.maps._maps.prepare`; they do
            not change the result.
        extra: more JSON-ready entries for ``summary.json`` (e.g. the command line's
            arguments).

    Raises:
        ValueError: bad settings, an unusable folder, other settings in the folder, a
            damaged checkpoint or output (before anything is computed).
        MapInterrupted: SIGINT or SIGTERM, after the checkpoint is saved.
    """
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, (int, float)) or not (
            checkpoint_every > 0 and math.isfinite(checkpoint_every)):
        raise InputError(f"checkpoint_every must be a positive number of seconds, got {checkpoint_every!r}")
    for name, v in (("chunk_size", chunk_size), ("block_samples", block_samples)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be a positive integer, got {v!r}")
    if block_samples > MAX_BLOCK_SAMPLES:
        raise InputError(f"block_samples must be at most {MAX_BLOCK_SAMPLES}, got {block_samples}")
    out = os.fspath(out_dir) if isinstance(out_dir, os.PathLike) else out_dir
    prob, nominals, fp, expected = _plan(spec, geometry, nominals)
    spec = prob.spec  # its workspace resolved for the mechanism
    k, n_poses = spec.per_pose, spec.n_poses
    is_default = geometry_to_dict(geometry) == _default_dict(geometry.name)
    lead = jax.process_index() == 0

    folder = None
    if lead:
        folder = _files.OutputFolder.claim(out, "map", OUTPUTS, overwrite=overwrite, keep_previous=True)
    else:
        _files.check_path_text(out, "--out")
    try:
        summary, ckpt = _existing(out, fp, expected, n_poses, k, overwrite)
        if summary is not None:
            stats, edges, _ = read_map(os.path.join(out, MAP), fp)
            paths = {n: os.path.join(out, n) for n in OUTPUTS if os.path.exists(os.path.join(out, n))}
            return MapResult(out, stats, edges, summary, True, 0, 0, paths)
        if folder is not None:
            folder.mark(fingerprint=_checkpoint.digest(fp), complete=False)
        return _compute(folder, out, spec, geometry, nominals, prob, fp, ckpt, lead, is_default, checkpoint_every,
                        progress, plots, chunk_size, block_samples, devices, extra)
    finally:
        if folder is not None:
            folder.release()


def _compute(folder, out, spec, geometry, nominals, prob, fp, ckpt, lead, is_default, checkpoint_every, progress,
             plots, chunk_size, block_samples, devices, extra) -> MapResult:
    k, n_poses, total = spec.per_pose, spec.n_poses, spec.n_samples
    next_pose = 0 if ckpt is None else ckpt.next_pose
    merged = None if ckpt is None else ckpt.aggregate

    def save(at, agg):
        if lead:
            _checkpoint.save(out, agg, at, fp, n_poses=n_poses, per_pose=k, folder=folder)

    t0 = time.perf_counter()
    compile_s, chunk_poses, first = 0.0, 0, next_pose
    if next_pose < n_poses:
        update, close = _progress_fn(progress, total, next_pose * k)
        try:
            with _signals_caught() as caught:
                run = _prepare(spec, geometry, nominals, fp, chunk_size, block_samples, devices, merged)
                compile_s, chunk_poses = run.compile_s, run.chunk_poses
                t0 = last = time.perf_counter()
                stop = False
                while first < n_poses and not stop:
                    run.run_chunk(first)
                    run.block_until_ready()
                    first = min(first + chunk_poses, n_poses)
                    update(first * k)
                    now = time.perf_counter()
                    save_now, stop = _decide(now - last >= checkpoint_every and first < n_poses, bool(caught))
                    if save_now and not stop:
                        save(first, run.merged())
                        last = now
                merged = run.merged()
                if stop and first < n_poses:
                    if first > next_pose:
                        save(first, merged)
                    raise MapInterrupted(caught[0] if caught else signal.SIGINT, first * k, total, out)
        finally:
            close()
    wall = time.perf_counter() - t0
    if not lead:
        return MapResult(out, {}, tuple(prob.edges), {}, False, next_pose * k, (n_poses - next_pose) * k, {})
    if first != next_pose or ckpt is None:
        save(n_poses, merged)

    stats = _aggregate.statistics(merged, prob.nominals.shape[0])
    arrays = map_arrays(stats, prob.edges, spec.axes)
    sealed = _checkpoint.seal(arrays, {"kind": "map", "fingerprint_sha256": _checkpoint.digest(fp),
                                       "samples": total, "cells": prob.cells})
    paths = {MAP: folder.write(MAP, lambda f: np.savez_compressed(f, **sealed))}
    if plots:
        try:
            drawn = _plots(folder, merged, prob, spec, is_default)
        except Exception as err:  # an optional figure must not lose a computed map
            print(f"hapjax map: the heatmaps could not be drawn ({type(err).__name__}: {' '.join(str(err).split())}); "
                  f"{MAP} is complete", file=sys.stderr)
            drawn = []
        paths.update({os.path.basename(p): p for p in drawn})
    computed = (n_poses - next_pose) * k
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    summary = {
        "format": SUMMARY_FORMAT,
        "complete": True,
        "samples": total,
        "poses": n_poses,
        "samples_requested": spec.samples,
        "samples_per_pose": k,
        "cells": prob.cells,
        **global_figures(merged, prob.nominals.shape[0]),
        "samples_this_session": computed,
        "resumed_from_sample": next_pose * k,
        "wall_s": wall,
        "compile_s": compile_s,
        # With a persistent compilation cache, compile_s is mostly the time to load the programs from it.
        "compile_cache_dir": jax.config.jax_compilation_cache_dir or None,
        "samples_per_s": computed / wall if wall > 0 else 0.0,
        "pose_iters_per_s": computed * spec.iters / wall if wall > 0 else 0.0,
        "peak_rss_mb": rss_kb / 1024.0 if sys.platform != "darwin" else rss_kb / 2**20,
        "devices": [str(d) for d in jax.devices()],
        "device_count": jax.device_count(),
        "process_count": jax.process_count(),
        "chunk_poses": chunk_poses,
        "geometry_is_default": is_default,
        "geometry_is_default_reconstruction": is_default and geometry.name == "stylus",  # the paper's device
        "jax_version": jax.__version__,
        "numpy_version": np.__version__,
        "outputs": sorted(paths),
        "map_npz_arrays": array_docs(spec.axes, geometry),
        "map_npz_sha256": _files.sha256_file(paths[MAP]),
        **(extra or {}),
        "fingerprint": fp,
        "null_means": "an infinite or undefined figure (JSON has no infinity)",
    }
    summary = _json_safe(summary)
    paths[SUMMARY] = folder.write_json(SUMMARY, summary)
    folder.mark(complete=True)
    return MapResult(out, {k_: np.asarray(v) for k_, v in arrays.items() if k_ in stats}, tuple(prob.edges), summary,
                     False, next_pose * k, computed, paths)
