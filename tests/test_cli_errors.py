"""Every user mistake at the command line is one line on stderr, exit status 2, no traceback,
and is reported before any computation; outputs are never damaged by surprise.

In-process ``hapjax.cli.main`` calls; the only map computed is the tiny one of
``tests/test_map_resume.py`` (the same settings, so its compiled program is reused)."""

import functools
import json
import os
import shutil
import signal

import numpy as np
import pytest

import hapjax as hj
from hapjax import _files, cli
from hapjax._errors import InputError
from hapjax.cli import _common
from hapjax.maps import _checkpoint, _maps, _run

#: The tiny map (as tests/test_map_resume.py's SPEC): 16 poses in chunks of 4.
MAP = ["map", "--samples", "64", "--bins", "2", "--axes", "azimuth,z", "--seed", "3", "--chunk-size", "16",
       "--block-size", "16", "--no-plot"]
SPEC = _maps.MapSpec(samples=64, bins=2, axes=("azimuth", "z"), seed=3)
KW = dict(chunk_size=16, block_samples=16, plots=False, progress=False)


def run(argv, capsys):
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as e:  # pragma: no cover - main returns argparse's codes
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def refused(argv, capsys, *words):
    """Exit 2 with exactly one stderr line holding ``words``; returns the line."""
    code, out, err = run(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2, (code, out, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def files_of(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "finished"
    _run.run_map_to(out, SPEC, hj.default_geometry(), **KW)
    return out


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """A folder holding a checkpoint after the first chunk (no summary)."""
    out = tmp_path_factory.mktemp("cli") / "interrupted"
    calls = []

    def progress(done, total):
        calls.append(done)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(_run.MapInterrupted):
        _run.run_map_to(out, SPEC, hj.default_geometry(), **{**KW, "progress": progress})
    return out


@pytest.fixture
def no_compute(monkeypatch):
    """Any computation fails the test: every refusal must come first."""
    from hapjax.design import _design, _geometry_opt
    from hapjax.theory import _reproduce, _tracking, _workspace_rule

    def failing(orig):
        @functools.wraps(orig)  # keeps the signature the command line reads its defaults from
        def fail(*a, **k):
            pytest.fail("a computation started before the mistake was reported")

        return fail

    for mod, name in ((_tracking, "track"), (_reproduce, "reproduce"), (_design, "place_nominals"),
                      (_geometry_opt, "optimize_geometry"), (_maps, "prepare"), (_workspace_rule, "certify")):
        monkeypatch.setattr(mod, name, failing(getattr(mod, name)))
    monkeypatch.setattr(_run, "_PREPARED", {})


COMMANDS = [["map", "--samples", "64"], ["reproduce"], ["track"], ["optimize", "nominals"], ["optimize", "geometry"],
            ["certify", "--budget", "64", "--cert-grid", "1"]]


# ------------------------------------------------------------------------------ inputs


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c[:2]))
def test_missing_or_folder_geometry(cmd, tmp_path, capsys, no_compute):
    refused(cmd + ["--geometry", "/nonexistent.json", "--out", tmp_path / "o"], capsys, "/nonexistent.json",
            "does not exist")
    refused(cmd + ["--geometry", tmp_path, "--out", tmp_path / "o"], capsys, "is a folder")
    refused(cmd + ["--geometry", "/dev/null", "--out", tmp_path / "o"], capsys, "not a regular file")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text, words", [
    ("", ["is empty"]),
    ("{", ["not valid JSON"]),
    ('{"base_points_mm": NaN}', ["NaN", "finite"]),
    ('{"stylus_length_mm": 1e400}', ["out of range"]),
    ('{"a": 1, "a": 2}', ["appears twice"]),
    ("[" * 100000 + "]" * 100000, ["nested too deeply"]),
    ('"a string"', []),
    ('{"stylus_length_mm": 145}', []),
])
def test_malformed_geometry_files(text, words, tmp_path, capsys, no_compute):
    f = tmp_path / "g.json"
    f.write_text(text)
    line = refused(["map", "--geometry", f, "--out", tmp_path / "o"], capsys, *words)
    assert str(f) in line


def test_geometry_file_not_utf8(tmp_path, capsys, no_compute):
    f = tmp_path / "g.json"
    f.write_bytes(b"\xff\xfe\x00{")
    refused(["track", "--geometry", f], capsys, "not UTF-8")


# ----------------------------------------------------------------------------- outputs


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c[:2]))
def test_unusable_out(cmd, tmp_path, capsys, no_compute):
    existing = tmp_path / "file"
    existing.write_text("mine")
    refused(cmd + ["--out", "/proc/hapjax-test/out"], capsys, "/proc/hapjax-test/out", "choose another --out")
    refused(cmd + ["--out", existing], capsys, "existing file")
    refused(cmd + ["--out", existing / "sub"], capsys, "is a file")
    refused(cmd + ["--out", ""], capsys, "--out is empty")
    assert existing.read_text() == "mine"


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c[:2]))
def test_folder_with_the_users_files_is_refused(cmd, tmp_path, capsys, no_compute):
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": true}')
    refused(cmd + ["--out", out], capsys, "not empty", "--overwrite")
    assert files_of(out) == {"summary.json": b'{"mine": true}'}


def test_overwrite_replaces_only_what_hapjax_writes(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": true}')
    (out / "notes.txt").write_text("keep")
    code, _, err = run(MAP + ["--out", out, "--overwrite"], capsys)
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["complete"]
    assert (out / "notes.txt").read_text() == "keep"
    code, stdout, err = run(MAP + ["--out", out], capsys)  # a hapjax folder now, notes and all
    assert code == 0 and "already complete" in stdout, err


def test_an_output_name_hapjax_did_not_write_is_refused(finished, tmp_path, capsys, no_compute):
    out = tmp_path / "o"
    shutil.copytree(finished, out)
    os.unlink(out / "map.npz")
    manifest = json.loads((out / _files.MANIFEST_NAME).read_text())
    del manifest["files"]["map.npz"]
    (out / _files.MANIFEST_NAME).write_text(json.dumps(manifest))
    (out / "map.npz").write_bytes(b"my own map")
    refused(MAP + ["--out", out], capsys, "map.npz was not written by hapjax", "--overwrite")
    assert (out / "map.npz").read_bytes() == b"my own map"


def test_a_folder_in_use_is_refused(finished, tmp_path, capsys, no_compute):
    out = tmp_path / "o"
    shutil.copytree(finished, out)
    before = files_of(out)
    with _files.OutputFolder.claim(str(out), "map", _run.OUTPUTS, keep_previous=True):
        refused(MAP + ["--out", out], capsys, "in use by another hapjax run")
    assert files_of(out) == before
    code, stdout, _ = run(MAP + ["--out", out], capsys)  # released with the claim
    assert code == 0 and "already complete" in stdout


def test_another_seed_on_a_finished_folder_is_refused(finished, capsys, no_compute):
    before = files_of(finished)
    refused([("4" if a == "3" else a) for a in MAP] + ["--out", finished], capsys, "other arguments", "--overwrite")
    refused(["track", "--out", finished], capsys, "hapjax map", "--overwrite")
    assert files_of(finished) == before


def test_temporary_files_are_unique_and_cleaned(tmp_path):
    target = tmp_path / "f.json"
    names = []
    real = _files._temp_in

    def spy(*a, **k):
        fd, name = real(*a, **k)
        names.append(name)
        return fd, name

    _files._temp_in = spy
    try:
        _files.write_json(target, {"a": 1})
        _files.write_json(target, {"a": 2})
        with pytest.raises(ZeroDivisionError):
            _files.atomic_write(target, lambda f: 1 / 0)
    finally:
        _files._temp_in = real
    assert len(set(names)) == 3 and all(os.path.basename(n).startswith(_files.TEMP_PREFIX) for n in names)
    assert json.loads(target.read_text()) == {"a": 2} and sorted(os.listdir(tmp_path)) == ["f.json"]
    with pytest.raises(ValueError, match="NaN|not JSON compliant"):
        _files.write_json(target, {"a": float("nan")})
    assert json.loads(target.read_text()) == {"a": 2}


def test_stale_temporaries_of_a_killed_run_are_ignored_and_removed(finished, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(finished, out)
    (out / f"{_files.TEMP_PREFIX}summary.json.abc.tmp").write_text("half")
    code, stdout, err = run(MAP + ["--out", out], capsys)
    assert code == 0 and "already complete" in stdout, err
    assert not [e for e in os.listdir(out) if e.startswith(_files.TEMP_PREFIX)]


# ------------------------------------------------------------------ damaged checkpoints


def _rewrite(path, edit, reseal):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop(_checkpoint.META_KEY)))
    checksum = arrays.pop(_checkpoint.CHECKSUM_KEY)
    edit(arrays, meta)
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"))
    if reseal:
        checksum = np.array(_checkpoint.checksum(arrays, text))
    np.savez(path, **arrays, **{_checkpoint.META_KEY: np.array(text), _checkpoint.CHECKSUM_KEY: checksum})


def _set(key, value):
    return lambda arrays, meta: meta.__setitem__(key, value)


CORRUPTIONS = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "damaged"),
    "empty": (lambda p: p.write_bytes(b""), "damaged"),
    "junk": (lambda p: p.write_text("not a checkpoint"), "damaged"),
    "flip_data": (lambda p: _flip(p, 0.5), "damaged"),
    "flip_header": (lambda p: _flip(p, 0.01), "damaged"),
    "flip_directory": (lambda p: _flip(p, 0.995), "damaged"),
    "next_pose_1e12": (lambda p: _rewrite(p, _set("next_pose", 10**12), False), "checksum"),
    "next_pose_1e12_resealed": (lambda p: _rewrite(p, _set("next_pose", 10**12), True), "outside"),
    "next_pose_negative_resealed": (lambda p: _rewrite(p, _set("next_pose", -5), True), "outside"),
    "next_pose_float_resealed": (lambda p: _rewrite(p, _set("next_pose", 2.5), True), "integers"),
    "next_pose_1_resealed": (lambda p: _rewrite(p, _set("next_pose", 1), True), "counts"),
    "n_poses_resealed": (lambda p: _rewrite(p, _set("n_poses", 10**6), True), "plan"),
    "format_resealed": (lambda p: _rewrite(p, _set("format", 1), True), "format"),
    "fingerprint_resealed": (lambda p: _rewrite(p, _set("fingerprint", "{}"), True), "other arguments"),
    "dtype_resealed": (lambda p: _rewrite(p, lambda a, m: a.__setitem__("hist", a["hist"].astype(np.float64)), True),
                       "expected int64"),
    "shape_resealed": (lambda p: _rewrite(p, lambda a, m: a.__setitem__("isum", a["isum"][:1]), True), "expected"),
    "extra_array_resealed": (lambda p: _rewrite(p, lambda a, m: a.__setitem__("x", np.zeros(3)), True), "unexpected"),
    "pickled": (lambda p: np.savez(p, hist=np.array([object()], dtype=object)), "damaged"),
}


def _flip(path, where):
    data = bytearray(path.read_bytes())
    i = min(len(data) - 1, int(where * len(data)))
    data[i] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_damaged_checkpoint_is_reported_never_trusted(name, interrupted, tmp_path, capsys, no_compute):
    corrupt, word = CORRUPTIONS[name]
    out = tmp_path / "o"
    shutil.copytree(interrupted, out)
    corrupt(out / "checkpoint.npz")
    damaged = (out / "checkpoint.npz").read_bytes()
    line = refused(MAP + ["--out", out] + (["--dry-run"] if name == "truncated" else []), capsys, word)
    assert "--overwrite" in line
    assert (out / "checkpoint.npz").read_bytes() == damaged and not (out / "map.npz").exists()


def test_damaged_checkpoint_is_replaced_with_overwrite(interrupted, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(interrupted, out)
    (out / "checkpoint.npz").write_bytes(b"")
    code, _, err = run(MAP + ["--out", out, "--overwrite"], capsys)
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["resumed_from_sample"] == 0


def _reseal_manifest(folder, name):
    m = json.loads((folder / _files.MANIFEST_NAME).read_text())
    m["files"][name] = [_files.sha256_file(folder / name)]
    (folder / _files.MANIFEST_NAME).write_text(json.dumps(m))


@pytest.mark.parametrize("name, content, word", [
    ("map.npz", b"junk", "damaged or was edited"),
    ("summary.json", b"[1, 2]", "JSON list"),
    ("summary.json", b"{", "damaged"),
    ("summary.json", b'{"complete": true}', "format"),
])
def test_damaged_finished_outputs(name, content, word, finished, tmp_path, capsys, no_compute):
    out = tmp_path / "o"
    shutil.copytree(finished, out)
    (out / name).write_bytes(content)
    refused(MAP + ["--out", out], capsys, f"{name} was changed after hapjax wrote it", "--overwrite")
    _reseal_manifest(out, name)  # a manifest that agrees: the file's own checks catch it
    refused(MAP + ["--out", out], capsys, word, "--overwrite")
    assert (out / name).read_bytes() == content


def test_damaged_manifest(finished, tmp_path, capsys, no_compute):
    out = tmp_path / "o"
    shutil.copytree(finished, out)
    (out / _files.MANIFEST_NAME).write_text("[]")
    refused(MAP + ["--out", out], capsys, "manifest", "--overwrite")


# ----------------------------------------------------------------------------- arguments


def test_negative_values_as_written(tmp_path, capsys):
    p = cli.build_parser()
    a = p.parse_args(["map", "--azimuth", "-20,20", "--elevation", "-5.5,3", "--centre", "-10,-2,400", "--r", "-.5"])
    assert a.azimuth == (-20.0, 20.0) and a.elevation == (-5.5, 3.0) and a.centre == (-10.0, -2.0, 400.0) and a.r == -0.5
    a = p.parse_args(["optimize", "geometry", "--z-range", "-100", "-1e1", "--rod-range", "350", "750"])
    assert a.z_range == [-100.0, -10.0]
    code, stdout, err = run(["map", "--azimuth", "-20,20", "--elevation", "-5,5", "--dry-run", "--out", tmp_path / "o"],
                            capsys)
    assert code == 0 and "usable" in stdout, err
    refused(["map", "--samples", "-5", "--out", tmp_path / "o"], capsys, "samples must be >= 1")
    refused(["map", "--azimuth", "-20", "--out", tmp_path / "o"], capsys, "2 comma-separated")
    refused(["map", "--out"], capsys, "expected one argument", "--help")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, words", [
    (["demo", "--iters", "1000000"], ["--iters must be in 0..1000"]),
    (["demo", "--poses", "1e12"], ["--poses"]),
    (["demo", "--poses", "abc"], ["whole number"]),
    (["demo", "--d", "nan"], ["finite"]),
    (["demo", "--d", "0"], ["--d must be a length in (0, 1e6] mm, got 0"]),
    (["track", "--trajectories", "1e9"], ["--trajectories"]),
    (["track", "--duration", "1e300", "--T", "1e-300"], ["intervals"]),
    (["track", "--cert-budget", "1e12"], ["--cert-budget"]),
    (["reproduce", "--samples", "1e12"], ["--samples"]),
    (["reproduce", "--radii", "1,x"], ["comma-separated"]),
    (["reproduce", "--radii", "10,1000"], ["min nominal rod length", "1000"]),
    (["reproduce", "--radii", "10,103"], ["L/sqrt(2)", "103"]),
    (["reproduce", "--rho-target", "0.01"], ["rho_target = 0.01 is unattainable"]),
    (["reproduce", "--d", "50"], ["is unattainable", "d = 50"]),
    (["track", "--rho-target", "0.01"], ["rho_target = 0.01 is unattainable"]),
    (["reproduce", "--cert-budget", "64"], ["cert_budget = 64", "at least 128"]),
    (["track", "--cert-budget", "64"], ["cert_budget = 64", "at least 128"]),
    (["certify", "--cert-budget", "64"], ["--cert-budget = 64", "at least 128"]),
    (["map", "--block-size", "1e12"], ["--block-size"]),
    (["map", "--bins", "1e308"], ["bins"]),
    (["map", "--samples", "1e308"], ["4e9 samples"]),
    (["map", "--half-widths", "1e308,1,1"], ["1e6 mm"]),
    (["map", "--bounds", "azimuth=-20,20", "--centre", "0,0,400"], ["--bounds", "not both"]),
    (["map", "--bounds", "w=0,1"], ["--bounds w", "azimuth"]),
    (["map", "--bounds", "z=1,2", "--workspace", "ball"], ["--bounds", "ball"]),
    (["certify", "--budget", "1e12"], ["--budget"]),
    (["certify", "--budget", "10"], ["--budget 10", "first grid", "32 cells"]),
    (["optimize", "nominals", "--count", "1e9"], ["--count"]),
    (["optimize", "nominals", "--n-selection", "1e12"], ["--n-selection"]),
    (["optimize", "geometry", "--radius-max", "300"], ["radius_max"]),
    # Options that the other choices use were ignored without a word.
    (["optimize", "nominals", "--selection", "nearest", "--table-shape", "2,2,2,4,4"], ["--table-shape", "nearest"]),
    (["optimize", "nominals", "--selection", "nearest", "--table-training", "best"], ["--table-training"]),
    (["optimize", "nominals", "--count-max", "4"], ["--count-max", "--search-count"]),
    (["optimize", "geometry", "--z-range", "-10", "10"], ["--z-range", "--mode free"]),
    (["nosuch"], ["invalid choice"]),
    (["map", "extra"], ["hapjax map: error: unrecognized arguments: extra", "see 'hapjax map --help'"]),
    # Settings objects' field names said in the command line's words.
    (["map", "--errors-per-pose", "0"], ["--errors-per-pose=0"]),
    (["map", "--half-widths", "-1,1,1"], ["--half-widths must be non-negative"]),
    (["track", "--v", "0"], ["--v must be a positive number"]),
    (["optimize", "nominals", "--mode", "ring"], ["unrecognized arguments: --mode ring",
                                                  "see 'hapjax optimize nominals --help'"]),
    (["optimize"], ["TARGET"]),
    # argparse drops a lone "--" from an option's values: no value at all, not an empty list.
    (["track", "--duration=--"], ["--duration", "expected one argument"]),
    (["reproduce", "--samples=--"], ["--samples", "expected one argument"]),
    (["certify", "--speed-m-s=--"], ["--speed-m-s", "expected one argument"]),
    (["certify", "--interval-s", "1e-320"], ["v T", "1e-9 mm"]),
])
def test_bad_values_are_bounded_before_computing(argv, words, capsys, tmp_path, no_compute):
    refused(argv + (["--out", tmp_path / "o"] if argv[0] not in ("demo", "nosuch") and argv != ["optimize"] else []),
            capsys, *words)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("n, i", [("2", "5"), ("two", "0")])
def test_a_bad_cluster_environment_is_refused_before_joining(n, i, monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("HAPJAX_COORDINATOR", "localhost:1")
    monkeypatch.setenv("HAPJAX_NUM_PROCESSES", n)
    monkeypatch.setenv("HAPJAX_PROCESS_ID", i)
    refused(["map", "--out", tmp_path / "o"], capsys, "HAPJAX_PROCESS_ID")
    assert not (tmp_path / "o").exists()


def test_internal_errors_keep_their_traceback(monkeypatch, capsys):
    from hapjax.cli import _demo

    def broken(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(_demo, "run", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["demo"])

    def numpy_bug(args):  # a plain ValueError from inside NumPy is a bug too, not a user mistake
        return int(np.zeros(2) @ np.zeros(3))

    monkeypatch.setattr(_demo, "run", numpy_bug)
    with pytest.raises(ValueError, match="mismatch") as info:
        cli.main(["demo"])
    assert not isinstance(info.value, InputError)
    assert capsys.readouterr().err == ""  # not reported as a user mistake


def test_help_shows_every_default_from_the_settings(capsys):
    from hapjax.design import _geometry_opt as go
    from hapjax.design import _placement as pl
    from hapjax.theory import _reproduce, _tracking

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    for name, p in list(sub.items()) + [(f"optimize {k}", v) for k, v in
                                          next(a for a in sub["optimize"]._actions if a.dest == "target").choices.items()]:
        fmt = p._get_formatter()
        for action in p._actions:
            if (action.option_strings and action.help not in (None, "==SUPPRESS==") and action.default is not None
                    and action.default is not False and action.default != "==SUPPRESS=="):
                assert "default" in fmt._get_help_string(action), (name, action.dest)
    text = sub["map"].format_help()
    assert "--samples 3 runs 4" in " ".join(text.split())
    d = parser.parse_args(["map"])
    spec = _maps.MapSpec()
    assert (d.samples, d.axes, d.bins, d.iters, d.seed, d.errors_per_pose) == (
        spec.samples, spec.axes, spec.bins, spec.iters, spec.seed, spec.errors_per_pose)
    assert spec.for_mechanism(hj.default_geometry()).axes == ("azimuth", "elevation")
    assert d.chunk_size == _run.DEFAULT_CHUNK and d.block_size == _maps.BLOCK_SAMPLES
    t, ts = parser.parse_args(["track"]), _tracking.TrackSettings()
    assert (t.trajectories, t.duration, t.iters, t.cert_budget, t.v, t.T) == (
        ts.trajectories, ts.duration, ts.iters, ts.cert_budget, ts.motion.v, ts.motion.T)
    r, rs = parser.parse_args(["reproduce"]), _reproduce.ReproduceSettings()
    assert (r.samples, r.iters, r.cert_budget, r.v, r.T, r.d) == (rs.samples, rs.iters, rs.cert_budget, rs.v, rs.T, rs.d)
    n, ps, tr = parser.parse_args(["optimize", "nominals"]), pl.PlacementSettings(), pl.TrainingSamples()
    assert (n.steps, n.learning_rate, n.batch, n.probes, n.n_selection) == (
        ps.steps, ps.learning_rate, ps.batch, ps.probes, tr.n_selection)
    from hapjax.cli._optimize import _plan as optimize_plan

    assert optimize_plan(n)["settings"].corner_rounds == ps.corner_rounds  # unset: the library's default
    g, gs, gc = parser.parse_args(["optimize", "geometry"]), go.GeometrySettings(), go.GeometryConstraints()
    assert (g.steps, g.learning_rate, g.n_dense) == (gs.steps, gs.learning_rate, gs.n_dense)
    from hapjax.cli import _optimize

    # The constraint options default to "unset"; each mechanism's constraints class supplies the values.
    assert _optimize.constraints_from_args(g, hj.default_geometry()) == gc
    assert _optimize.constraints_from_args(g, hj.default_geometry("delta")) == go.DesignConstraints()
    text = " ".join(sub["optimize"]._subparsers._group_actions[0].choices["geometry"].format_help().split())
    assert f"(default: {gc.radius_max:g})" in text and f"(default: {gc.rod_range[0]:g} {gc.rod_range[1]:g})" in text


def test_samples_rounding_is_said(capsys, tmp_path):
    code, stdout, _ = run(["map", "--samples", "3", "--dry-run", "--out", tmp_path / "o"], capsys)
    assert code == 0 and "--samples 3 runs 4" in stdout


# ----------------------------------------------------------------------- nominal files


def _noms(k):
    x0 = np.asarray(hj.default_geometry().nominal)
    return [(x0 + np.array([0.1 * j, 0, 0, 0.1 * j, 0, 0])).tolist() for j in range(k)]


@pytest.mark.parametrize("data", [
    _noms(1),
    {"nominal_poses_mm": _noms(1), "count": 1},
    pytest.param({"nominal_poses_mm": _noms(65), "count": 65, "mechanism": "stylus"}, marks=pytest.mark.slow),
], ids=["list", "dict", "optimize-65"])
def test_nominal_files_accepted(data, tmp_path, capsys):
    f = tmp_path / "n.json"
    f.write_text(json.dumps(data))
    code, stdout, err = run(["map", "--nominals", f, "--dry-run", "--out", tmp_path / "o"], capsys)
    assert code == 0, err
    assert f"{len(data if isinstance(data, list) else data['nominal_poses_mm'])} nominal(s)" in stdout


@pytest.mark.parametrize("data, words", [
    ({"nominal_pose_mm": _noms(1)}, ["did you mean 'nominal_poses_mm'"]),
    ({"nominal_poses_mm": [["1"] * 6]}, ["JSON numbers"]),
    ({"nominal_poses_mm": [[True] * 6]}, ["JSON numbers"]),
    ({"nominal_poses_mm": None}, ["JSON numbers"]),
    ({"nominal_poses_mm": [[1, 2, 3]]}, ["shape"]),
    ({"nominal_poses_mm": [[1e308] * 6]}, ["nominal pose 0"]),
    ({"nominal_poses_mm": _noms(2), "count": 3}, ["count is 3"]),
    ({"nominal_poses_mm": _noms(2), "count": "2"}, ["count is '2'"]),
    ({"nominal_poses_mm": _noms(2), "mechanism": "delta"}, ["delta"]),
    ("poses", ["JSON str"]),
    ([], ["shape"]),
    ({"nominal_poses_mm": _noms(2), "table": {"axes": list(hj.Geometry.workspace_axes), "edges": [{"a": 1}],
                                               "assignment": [0]}}, ["one edge list per axis"]),
    ({"nominal_poses_mm": _noms(2), "table": {"axes": list(hj.Geometry.workspace_axes), "edges": [[-1e3, 1e3]] * 5,
                                               "assignment": [10**30]}}, ["counted from 0"]),
])
def test_nominal_files_refused(data, words, tmp_path, capsys, no_compute):
    f = tmp_path / "n.json"
    f.write_text(json.dumps(data))
    refused(["map", "--nominals", f, "--out", tmp_path / "o"], capsys, "--nominals", *words)
    (tmp_path / "huge.json").write_text('{"nominal_poses_mm": [[1e400, 0, 0, 0, 0, 0]]}')
    refused(["map", "--nominals", tmp_path / "huge.json", "--out", tmp_path / "o"], capsys, "out of range")


def test_common_types():
    import argparse

    assert _common.count("1e6") == 10**6 and _common.count("12345678901234567891") == 12345678901234567891
    for bad in ("1.5", "inf", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            _common.count(bad)
    assert _common.numbers(None)("1,-2") == (1.0, -2.0)


def test_map_bounds_replace_one_range_of_any_mechanisms_box(tmp_path):
    from hapjax.cli import _map

    path = tmp_path / "delta.json"
    hj.save_geometry(hj.default_geometry("delta"), path)
    args = cli.build_parser().parse_args(["map", "--geometry", str(path), "--bounds", "z=-220,-180"])
    kind, ws = _map._workspace(args, hj.load_geometry(path))
    base = hj.default_geometry("delta").default_workspace()
    assert kind == "box" and ws.lower == (base.lower[0], base.lower[1], -220.0)
    assert ws.upper == (base.upper[0], base.upper[1], -180.0)
    args = cli.build_parser().parse_args(["map", "--bounds", "azimuth=-20,20"])
    _, ws = _map._workspace(args, hj.default_geometry())
    assert ws.azimuth_deg == (-20.0, 20.0) and ws.elevation_deg == hj.default_workspace().elevation_deg


_ENTRY = """
import sys, threading, time
import hapjax.cli as cli

def main():
    print("started", flush=False)  # buffered: entry() must flush it
    threading.Thread(target=time.sleep, args=(60,)).start()  # a worker still running
    return int(sys.argv[1])

cli.main = main
cli.entry()
"""


@pytest.mark.parametrize("code", [130, 2])
def test_the_command_exits_at_once_when_a_stopped_command_left_workers_running(code):
    # Without it the interpreter waits for the worker (a scored candidate, for up to a task's
    # length) and a second Ctrl-C during that wait aborts with a traceback.
    import subprocess
    import sys
    import time

    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _ENTRY, str(code)], capture_output=True, text=True, timeout=50)
    assert time.perf_counter() - t0 < 30
    assert proc.returncode == code and proc.stdout == "started\n" and proc.stderr == ""


def test_stylus_only_design_options_are_refused_for_the_delta(tmp_path, capsys, no_compute):
    path = tmp_path / "delta.json"
    hj.save_geometry(hj.default_geometry("delta"), path)
    refused(["optimize", "geometry", "--geometry", path, "--workspace-budget", "100", "--out", tmp_path / "o"], capsys,
            "--workspace-budget", "delta")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("extra, geometry", [
    (["--rod-range", "600", "610"], None), (["--min-separation", "500"], None), (["--min-sigma-j", "5"], None),
    (["--max-condition", "1.01"], "delta"), (["--actuator-range", "5", "6"], "delta"),
])
def test_an_infeasible_start_is_refused_before_the_folder(extra, geometry, tmp_path, capsys, no_compute):
    """Constraints the start geometry violates at the workspace's corners were found only by
    the dense check, after the output folder was claimed (and about 8 s of work)."""
    args = ["optimize", "geometry", *extra, "--out", tmp_path / "o"]
    if geometry is not None:
        path = tmp_path / f"{geometry}.json"
        hj.save_geometry(hj.default_geometry(geometry), path)
        args += ["--geometry", path]
    refused(args, capsys, "the start geometry violates", "corner lattice")
    assert not (tmp_path / "o").exists()


def test_every_command_that_uses_the_default_stylus_says_it_is_a_reconstruction(capsys):
    """Each command's description, which ``--help`` prints, names the default stylus a
    reconstruction; demo, which runs only it, also says so when it runs, and its dry run
    claims no inputs or output folder it does not have."""
    for name in cli.SUBCOMMANDS:
        assert cli.main([name, "--help"]) == 0
        assert "reconstruction" in capsys.readouterr().out.replace("\n", " "), name
    for target in ("nominals", "geometry"):
        assert cli.main(["optimize", target, "--help"]) == 0
        assert "reconstruction" in capsys.readouterr().out.replace("\n", " "), target
    assert cli.main(["demo", "--dry-run"]) == 0
    assert "writes none" in capsys.readouterr().out
