"""Resumable maps: an interrupted map (SIGINT, SIGTERM, kill -9) resumes bit-identical to an
uninterrupted one; a finished folder is left untouched; other arguments are refused.

The default run works in-process on one tiny map (one compilation, reused through
``hapjax.maps._run``'s cache of prepared maps); the kill -9 test runs the real command line
in a subprocess and is marked slow."""

import argparse
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import hapjax as hj
from hapjax import _files
from hapjax.cli import _map as _cli_map
from hapjax.maps import _aggregate
from hapjax.maps import _checkpoint
from hapjax.maps import _maps
from hapjax.maps import _run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPEC = _maps.MapSpec(samples=64, bins=2, axes=("azimuth", "z"), seed=3)
#: Small blocks and chunks: the 16 poses take several chunks, so a run can stop midway.
KW = dict(chunk_size=16, block_samples=16, plots=False, progress=False)


def files_of(folder):
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.iterdir()}


def npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """The uninterrupted map and its folder."""
    out = tmp_path_factory.mktemp("finished") / "m"
    res = _run.run_map_to(out, SPEC, hj.default_geometry(), **KW)
    assert not res.already_complete and res.computed_samples == 64
    return out, res


def interrupt_at_first_chunk(signum):
    calls = []

    def progress(done, total):
        calls.append(done)
        if len(calls) == 1:
            signal.raise_signal(signum)

    return progress


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_checkpoints_and_resume_is_bit_identical(tmp_path, finished, signum):
    out = tmp_path / "m"
    g = hj.default_geometry()
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(_run.MapInterrupted) as info:
        _run.run_map_to(out, SPEC, g, **{**KW, "progress": interrupt_at_first_chunk(signum)})
    err = info.value
    assert err.signum == signum and 0 < err.next_sample < 64 and "rerun the same command" in str(err)
    ckpt = _checkpoint.load(str(out))
    assert ckpt.next_pose * SPEC.per_pose == err.next_sample and not (out / "summary.json").exists()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # restored

    # Resume with another chunk size: the same map, bit for bit.
    res = _run.run_map_to(out, SPEC, g, **{**KW, "chunk_size": 40})
    assert res.resumed_from_sample == err.next_sample and res.computed_samples == 64 - err.next_sample
    a, b = npz(out / "map.npz"), npz(finished[0] / "map.npz")
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert a["count"].sum() == 64


def test_finished_folder_is_left_untouched(finished):
    out, first = finished
    before = files_of(out)
    res = _run.run_map_to(out, SPEC, hj.default_geometry(), **KW)
    assert res.already_complete and res.computed_samples == 0
    assert files_of(out) == before
    for k, v in first.stats.items():
        np.testing.assert_array_equal(res.stats[k], v, err_msg=k)


def test_result_and_summary_describe_map_npz(finished):
    out, res = finished
    summary = json.loads((out / "summary.json").read_text())
    assert summary == res.summary and summary["complete"] and summary["samples"] == 64
    assert summary["map_npz_sha256"] == _files.sha256_file(out / "map.npz")
    docs = summary["map_npz_arrays"]
    with np.load(out / "map.npz") as z:
        assert set(z.files) == set(docs), set(z.files) ^ set(docs)
        assert z["count"].shape == (2, 2) and z["status_counts"].shape == (2, 2, len(hj.Status))
    assert all(d["unit"] and d["meaning"] for d in docs.values())
    assert docs["edges_azimuth"]["unit"] == "deg" and docs["edges_z"]["unit"] == "mm"
    stats, edges, axes = _run.read_map(str(out / "map.npz"), _run.map_fingerprint(SPEC, hj.default_geometry()))
    assert axes == ("azimuth", "z") and len(edges) == 2 and stats["count"].sum() == 64


def test_other_arguments_are_refused(finished, tmp_path):
    out, _ = finished
    before = files_of(out)
    other = _maps.MapSpec(samples=64, bins=2, axes=("azimuth", "z"), seed=4)
    with pytest.raises(ValueError, match="other arguments.*--overwrite"):
        _run.run_map_to(out, other, hj.default_geometry(), **KW)
    assert files_of(out) == before

    # An interrupted map (a checkpoint, no summary) guards its folder too.
    part = tmp_path / "part"
    with pytest.raises(_run.MapInterrupted):
        _run.run_map_to(part, SPEC, hj.default_geometry(), **{**KW, "progress": interrupt_at_first_chunk(signal.SIGINT)})
    with pytest.raises(ValueError, match="other arguments"):
        _run.run_map_to(part, other, hj.default_geometry(), **KW)


def test_complete_checkpoint_without_summary_finishes_without_computing(finished, tmp_path, monkeypatch):
    """Killed after the last checkpoint but before the summary: the rerun only writes the outputs."""
    import shutil

    out = tmp_path / "m"
    shutil.copytree(finished[0], out)
    (out / "summary.json").unlink()
    (out / "map.npz").unlink()
    monkeypatch.setattr(_maps, "prepare", lambda *a, **k: pytest.fail("nothing should be compiled"))
    monkeypatch.setattr(_run, "_PREPARED", {})
    res = _run.run_map_to(out, SPEC, hj.default_geometry(), **KW)
    assert res.computed_samples == 0 and res.resumed_from_sample == 64
    for k, v in npz(finished[0] / "map.npz").items():
        np.testing.assert_array_equal(npz(out / "map.npz")[k], v, err_msg=k)


def test_cli_reports_an_interrupt_and_resumes(tmp_path, capsys, monkeypatch, finished):
    from hapjax import cli

    out = tmp_path / "m"
    argv = ["map", "--samples", "64", "--bins", "2", "--axes", "azimuth,z", "--seed", "3", "--chunk-size", "16",
            "--block-size", "16", "--no-plot", "--out", str(out)]
    real = _maps.MapRun.run_chunk
    calls = []

    def run_chunk(self, first):
        calls.append(first)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGINT)
        return real(self, first)

    monkeypatch.setattr(_maps.MapRun, "run_chunk", run_chunk)
    assert cli.main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted by SIGINT" in err[0] and "rerun the same command" in err[0]
    assert cli.main(argv) == 0
    assert json.loads((out / "summary.json").read_text())["resumed_from_sample"] > 0
    a, b = npz(out / "map.npz"), npz(finished[0] / "map.npz")
    for k in b:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ---------------------------------------------------------------- kill -9, real command line

CLI = (
    "import sys; from hapjax import cli; cli.SUBCOMMANDS = {'map': 'hapjax.cli._map'}; "
    "sys.exit(cli.main(['map'] + sys.argv[1:]))"
)
ARGS = ["--samples", "400000", "--axes", "azimuth,z", "--bins", "5", "--seed", "7", "--chunk-size", "8000",
        "--checkpoint-seconds", "0.02", "--no-plot"]


def cli(args, wait=True):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    proc = subprocess.Popen([sys.executable, "-c", CLI, *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    if not wait:
        return proc
    out, err = proc.communicate(timeout=600)
    return proc.returncode, out, err


def reference_stats():
    """The same map computed in this process, uninterrupted, in one chunk per device."""
    p = argparse.ArgumentParser()
    _cli_map.add_arguments(p)
    g, noms, spec, _ = _cli_map._inputs(p.parse_args(ARGS))
    return _maps.run_map(spec, g, noms, chunk_size=10**7)


@pytest.mark.slow
def test_kill_and_resume_is_bit_identical(tmp_path):
    out = tmp_path / "map"
    args = ARGS + ["--out", str(out)]
    proc = cli(args, wait=False)
    ckpt = out / "checkpoint.npz"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL, "the map finished before it could be killed; make it longer"
    assert ckpt.exists() and not (out / "summary.json").exists()
    killed_at = _checkpoint.load(str(out)).next_pose
    assert killed_at > 0

    code, _, err = cli(args)  # the killed run left no lock behind
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["samples"] == 400_000
    assert 0 < summary["resumed_from_sample"] < summary["samples"]
    assert summary["peak_rss_mb"] > 0 and summary["samples_per_s"] > 0

    ref = reference_stats()
    with np.load(out / "map.npz") as z:
        assert z["count"].sum() == 400_000
        for k, v in ref.items():
            if k == "edges":
                for a, e in zip(("azimuth", "z"), v):
                    np.testing.assert_array_equal(z[f"edges_{a}"], e)
            else:
                np.testing.assert_array_equal(z[k].reshape(v.shape), v, err_msg=k)

    # A finished map: same arguments leave it untouched and succeed.
    before = files_of(out)
    code, stdout, err = cli(args)
    assert code == 0, err
    assert "already complete" in stdout
    assert files_of(out) == before

    # Other arguments on the same directory: a clear error, unless --overwrite.
    code, _, err = cli([("8" if a == "7" else a) for a in ARGS] + ["--out", str(out)])
    assert code == 2 and "other arguments" in err and "--overwrite" in err and "Traceback" not in err
    code, _, err = cli(["--samples", "2000", "--bins", "2", "--out", str(out), "--overwrite", "--no-plot"])
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["samples"] == 2000


@pytest.mark.slow
def test_concurrent_runs_on_one_folder(tmp_path):
    """Two maps with different seeds on one --out: one runs, the other is refused at once."""
    out = tmp_path / "map"
    a = cli(ARGS + ["--out", str(out)], wait=False)
    while not (out / _files.LOCK_NAME).exists() and a.poll() is None:
        time.sleep(0.01)
    time.sleep(0.5)
    other = [("9" if a == "7" else a) for a in ARGS]
    code, _, err = cli(other + ["--out", str(out)])
    assert code == 2 and "in use by another hapjax run" in err and len(err.strip().splitlines()) == 1
    _, err_a = a.communicate(timeout=600)
    assert a.returncode == 0, err_a
    assert json.loads((out / "summary.json").read_text())["arguments"]["seed"] == 7


def test_checkpoint_of_an_empty_aggregate_is_refused_when_counts_disagree(tmp_path):
    """A checkpoint whose sums disagree with its position is damaged, whatever its checksum."""
    g = hj.default_geometry()
    out = tmp_path / "m"
    folder = _files.OutputFolder.claim(str(out), "map", _run.OUTPUTS)
    fp = _run.map_fingerprint(SPEC, g)
    prob = _maps.make_problem(SPEC, g)
    _checkpoint.save(str(out), _aggregate.empty(prob.cells, 1), 4, fp, n_poses=SPEC.n_poses, per_pose=SPEC.per_pose,
                     folder=folder)
    folder.release()
    with pytest.raises(ValueError, match="damaged.*counts 0 samples.*--overwrite"):
        _run.run_map_to(out, SPEC, g, **KW)
