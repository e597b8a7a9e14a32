"""Atomic checkpoints of a map's aggregates and position, and the run's fingerprint.

A checkpoint is one ``.npz`` (``hist``, ``isum``, ``fmax``, ``next_pose``, ``fingerprint``)
written to a temporary file, flushed to disk and moved over the old one with
``os.replace``: a process killed at any moment leaves either the previous checkpoint or
the new one, never a torn file. The fingerprint is canonical JSON of every setting that
determines the result (not the chunk size, device count or paths), so a rerun with the
same settings resumes and one with different settings is refused.
"""

from __future__ import annotations

import json
import os

import numpy as np

CHECKPOINT = "checkpoint.npz"


def fingerprint(settings: dict) -> str:
    """Canonical JSON of ``settings`` (sorted keys, floats as ``repr``)."""
    return json.dumps(settings, sort_keys=True, separators=(",", ":"))


def write_atomic(path: str, write) -> None:
    """Call ``write(file)`` on ``path + ".tmp"`` (binary), fsync it, then ``os.replace``."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save(directory: str, aggregate: dict, next_pose: int, fp: str) -> None:
    """Write the checkpoint of ``aggregate`` (merged, NumPy) done up to ``next_pose``."""
    arrays = {k: np.asarray(v) for k, v in aggregate.items()}
    write_atomic(
        os.path.join(directory, CHECKPOINT),
        lambda f: np.savez(f, next_pose=np.int64(next_pose), fingerprint=np.array(fp), **arrays),
    )


def load(directory: str) -> tuple[dict, int, str] | None:
    """``(aggregate, next_pose, fingerprint)`` of the checkpoint in ``directory``, or ``None``."""
    path = os.path.join(directory, CHECKPOINT)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            agg = {k: z[k] for k in ("hist", "isum", "fmax")}
            return agg, int(z["next_pose"]), str(z["fingerprint"])
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(f"{path} is not a readable hapjax map checkpoint ({err}); rerun with --overwrite") from err
