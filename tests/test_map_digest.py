"""The stylus's maps are pinned bit for bit: digests of small maps taken on this code base
before the mechanism protocol existed. A change that alters any per-sample arithmetic,
random draw or aggregate of the stylus fails here. XLA compiles different CPU code for
different instruction sets, so each map has one digest per CPU type it was recorded on
(three so far: two AVX2 machines and an AVX-512 one); a code change moves every one of them.
The pins are of the JAX contraction loop (``HAPJAX_KERNEL=jax``); the native loop, which
maps run where it is built, rounds differently in the last bits (tests/test_maps.py)."""

import hashlib

import jax
import numpy as np
import pytest

import hapjax as hj
from hapjax.maps._maps import MapSpec, run_map


#: The outcomes the pinned maps knew; ``Status.OTHER_POSE`` came later and must stay empty
#: on these stylus maps (errors of 1 mm converge to the true pose or not at all).
PINNED_STATUSES = 5


def _digest(stats) -> str:
    h = hashlib.sha256()
    for k in sorted(stats):
        h.update(k.encode())
        v = stats[k]
        if k == "edges":
            for e in v:
                h.update(np.asarray(e, np.float64).tobytes())
        elif k == "status_counts":
            counts = np.asarray(v)
            assert counts.shape[-1] == len(hj.Status) and not counts[..., PINNED_STATUSES:].any()
            h.update(np.ascontiguousarray(counts[..., :PINNED_STATUSES]).tobytes())
        else:
            h.update(np.ascontiguousarray(np.asarray(v)).tobytes())
    return h.hexdigest()


CASES = {
    "box_az_el": (dict(samples=20000, axes=("azimuth", "elevation"), bins=6), 4096,
                  ("2932cc4536bd74693ca6e8cb1358854cc98c7edda55a4ab6416c3207bd9b6729",
                   "2fbf0e272f91a87e36ae220122064fd0ba79fa82172ea4ffe8a83776af63debd",
                   "f530c2a757708810f24442a8a3b3dd7f77fe1ea0628b96ab40ce9d873137373f")),
    "ball_worst": (dict(kind="ball", r=6.0, samples=8000, worst_direction=True, axes=("x", "y"), bins=5), 2**20,
                   ("56027bb827966abe4f55c6d48a3d0380b1c9db6822dcf992fac5c801c90e5e70",
                    "d9617e862e993da61135233da5727dc9b83fe084d5d6e352aa35633ead8bb899",
                    "26a80d6a9da4e6ca3b502d0a36861a09dcf204f3105dc9cb881edeb76ec28ab6")),
    # Pinned with the float64 tolerances, float32's defaults until they followed the dtype.
    "grid_f32": (dict(poses="grid", samples=4000, dtype="float32", axes=("z",), bins=4, tol=1e-6, other_pose=1e-3),
                 2**20,
                 ("7b2efe20a09a0fe813c4feac04833e7efd739caf8b3657678205aa441a673d77",
                  "761a73cdee4bc86d814b266b0b58417c92453ca2e1b75d7e5a92a5541d3ef726")),
}


@pytest.fixture(autouse=True)
def jax_loop(monkeypatch):
    monkeypatch.setenv(hj.KERNEL_ENV, "jax")


@pytest.mark.parametrize("name", sorted(CASES))
def test_stylus_map_digest_is_pinned(name):
    kw, chunk, want = CASES[name]
    g = hj.default_geometry()
    stats = run_map(MapSpec(**kw), g, chunk_size=chunk, devices=[jax.devices()[0]])
    assert _digest(stats) in want


def test_stylus_map_digest_with_several_nominals():
    g = hj.default_geometry()
    noms = np.asarray(g.nominal) + np.array([[0.0] * 6, [10, 0, 0, 10, 0, 0], [0, -10, 5, 0, -10, 5]])
    stats = run_map(MapSpec(samples=12000, axes=("x", "y", "z"), bins=3), g, noms, chunk_size=8192,
                    devices=[jax.devices()[0]])
    assert _digest(stats) in ("73c0a50ee810fd0de46aa82b31f9a0b109d1569bd0cff4772374e28ad44f144d",
                              "9f6b426ef0c1e3e07548df57c08e819a31aebddaf5850b1f538711ece1c76a39",
                              "6074daa6bfc32711344304ac0ce5171efb6078b57b1fa647bc8228a756ff3986")
