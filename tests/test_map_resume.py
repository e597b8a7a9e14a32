"""``hapjax map --out DIR``: kill -9 mid-run, rerun, and end bit-identical to an uninterrupted map."""

import argparse
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

import hapjax as hj
from hapjax.cli import _map as _cli_map
from hapjax.maps import _maps

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = (
    "import sys; from hapjax import cli; cli.SUBCOMMANDS = {'map': 'hapjax.cli._map'}; "
    "sys.exit(cli.main(['map'] + sys.argv[1:]))"
)
ARGS = ["--samples", "1200000", "--axes", "azimuth,z", "--bins", "5", "--seed", "7", "--chunk-size", "30000",
        "--checkpoint-seconds", "0.02"]


def cli(args, wait=True):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    proc = subprocess.Popen([sys.executable, "-c", CLI, *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    if not wait:
        return proc
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def reference_stats():
    """The same map computed in this process, uninterrupted, in one chunk per device."""
    p = argparse.ArgumentParser()
    _cli_map.add_arguments(p)
    g, noms, spec, _ = _cli_map._inputs(p.parse_args(ARGS))
    return _maps.run_map(spec, g, noms, chunk_size=10**7)


def test_kill_and_resume_is_bit_identical(tmp_path):
    out = tmp_path / "map"
    args = ARGS + ["--out", str(out)]
    proc = cli(args, wait=False)
    ckpt = out / "checkpoint.npz"
    deadline = time.time() + 120
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL, "the map finished before it could be killed; make it longer"
    assert ckpt.exists() and not (out / "summary.json").exists()
    with np.load(ckpt) as z:
        killed_at = int(z["next_pose"])
    assert killed_at > 0

    code, _, err = cli(args)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["samples"] == 1_200_000
    assert 0 < summary["resumed_from_sample"] < summary["samples"]
    assert summary["peak_rss_mb"] > 0 and summary["samples_per_s"] > 0

    ref = reference_stats()
    with np.load(out / "map.npz") as z:
        assert z["count"].sum() == 1_200_000
        for k, v in ref.items():
            if k == "edges":
                for a, e in zip(("azimuth", "z"), v):
                    np.testing.assert_array_equal(z[f"edges_{a}"], e)
            else:
                np.testing.assert_array_equal(z[k].reshape(v.shape), v, err_msg=k)

    # A finished map: same arguments leave it untouched and succeed.
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    code, stdout, err = cli(args)
    assert code == 0, err
    assert "already complete" in stdout
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()} == before

    # Other arguments on the same directory: a clear error, unless --overwrite.
    code, _, err = cli(ARGS[:-4] + ["--seed", "8", "--out", str(out)])
    assert code == 2 and "other arguments" in err and "--overwrite" in err
    code, _, err = cli(["--samples", "2000", "--bins", "2", "--out", str(out), "--overwrite"])
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["samples"] == 2000


def test_interrupted_map_with_other_arguments_is_refused(tmp_path):
    """A checkpoint (no summary yet) also guards its directory."""
    g = hj.default_geometry()
    out = tmp_path / "m"
    out.mkdir()
    from hapjax.maps import _aggregate
    from hapjax.maps import _checkpoint

    _checkpoint.save(str(out), _aggregate.empty(4, 1), 10, _checkpoint.fingerprint({"spec": "something else"}))
    code, _, err = cli(["--samples", "1000", "--out", str(out)])
    assert code == 2 and "other arguments" in err
    del g
