"""Per-sample status codes, one table shared by every solver and by the maps."""

from __future__ import annotations

import enum

import jax.numpy as jnp
import numpy as np

from .._errors import InputError


class Status(enum.IntEnum):
    """Outcome of one sample. Stored as ``int8`` arrays; compare with ``Status.OK`` etc.

    ====  =================  ==========================================================
    code  name               meaning
    ====  =================  ==========================================================
    0     OK                 iterative solvers: final length residual
                             ``max_i |l_i - l_i(x̂)| <= tol``; closed form: real roots found
    1     NOT_CONVERGED      finite, but the residual is above ``tol`` (closed form: the
                             trilateration is degenerate, its sphere centres collinear)
    2     DIVERGED           the residual grew above its starting value, or an iterate
                             became non-finite from finite input (maps: the error against
                             the true pose grew over the iterations)
    3     NONFINITE_INPUT    a length, initial estimate or nominal of this sample is NaN/inf
    4     INFEASIBLE         no pose has these lengths (a trilateration has no real root)
    5     OTHER_POSE         maps only: converged to another pose with the same actuator
                             coordinates (another assembly mode): the final estimate's
                             actuator residual is ``<= tol`` but its error against the true
                             pose exceeds ``MapSpec.other_pose``; never a success
    ====  =================  ==========================================================
    """

    OK = 0
    NOT_CONVERGED = 1
    DIVERGED = 2
    NONFINITE_INPUT = 3
    INFEASIBLE = 4
    OTHER_POSE = 5


STATUS_DTYPE = jnp.int8


def status_counts(status) -> dict[str, int]:
    """``{name: count}`` over every status code (zeros included) of an array of codes."""
    if status is None:
        raise InputError("status must be an array of status codes, got None")
    status = np.asarray(status).ravel()
    if status.size and (not np.issubdtype(status.dtype, np.integer) or status.min() < 0 or status.max() >= len(Status)):
        raise InputError(f"status codes are integers 0..{len(Status) - 1} (hj.Status), got {np.unique(status)[:8]}")
    return {s.name: int(np.count_nonzero(status == s.value)) for s in Status}
