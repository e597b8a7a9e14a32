"""A fuzzer for the command line: malformed geometry and nominal files, damaged checkpoints
and outputs, and random argument vectors, run through ``hapjax.cli.main`` in-process.

Every case must end in exit 0 with a valid result, or exit 2 with exactly one line on
stderr and no traceback; a finished run's files (hashed before and after) never change.
Most cases fail at validation, before anything is compiled; the map cases reuse the one
tiny map of ``tests/test_map_resume.py`` (the same settings, so the same compiled program).
The default run tries a few hundred cases; ``-m slow`` more than 10^4.
"""

import contextlib
import copy
import functools
import hashlib
import io
import json
import os
import shutil
import signal
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hapjax as hj
from hapjax import cli
from hapjax.maps import _checkpoint, _maps, _run
from hapjax.mechanisms import _io

MAP = ["map", "--samples", "64", "--bins", "2", "--axes", "azimuth,z", "--seed", "3", "--chunk-size", "16",
       "--block-size", "16", "--no-plot"]
SPEC = _maps.MapSpec(samples=64, bins=2, axes=("azimuth", "z"), seed=3)
KW = dict(chunk_size=16, block_samples=16, plots=False, progress=False)
FAST = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much])
#: Cases tried, by kind (reported by the slow test).
COUNT = {}


# ------------------------------------------------------------------------------ fixtures


def tree_hash(folder) -> dict:
    out = {}
    for root, _, names in os.walk(folder):
        for n in names:
            p = os.path.join(root, n)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = (hashlib.sha256(f.read()).hexdigest(), os.stat(p).st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A finished map (protected), an interrupted one (a template to damage), a scratch area."""
    base = tmp_path_factory.mktemp("fuzz")
    finished = base / "finished"
    _run.run_map_to(finished, SPEC, hj.default_geometry(), **KW)
    interrupted = base / "interrupted"
    calls = []

    def progress(done, total):
        calls.append(done)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(_run.MapInterrupted):
        _run.run_map_to(interrupted, SPEC, hj.default_geometry(), **{**KW, "progress": progress})
    with np.load(finished / "map.npz") as z:
        reference = {k: z[k] for k in z.files}
    a_file = base / "a-file"
    a_file.write_text("not a folder")
    users = base / "users"
    users.mkdir()
    (users / "summary.json").write_text('{"mine": 1}')
    scratch = base / "scratch"
    scratch.mkdir()
    return {"finished": finished, "interrupted": interrupted, "reference": reference, "file": a_file,
            "users": users, "scratch": scratch, "protected": [finished, users], "hashes": None}


def call(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main([str(a) for a in argv])
        except SystemExit as e:  # pragma: no cover - main returns argparse's codes itself
            code = e.code
    return code, out.getvalue(), err.getvalue()


def check(world, argv, kind, *, dry_run=True) -> tuple[int, str, str]:
    """Run one case and assert the invariants; returns ``(code, stdout, stderr)``."""
    COUNT[kind] = COUNT.get(kind, 0) + 1
    before = [tree_hash(p) for p in world["protected"]]
    code, out, err = call(argv)
    assert "Traceback" not in err, (argv, err)
    assert code in (0, 2), (argv, code, out, err)
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "error:" in lines[0], (argv, err)
    elif dry_run and "--help" not in argv and "-h" not in argv and argv[:1] != [] and argv[0] in cli.SUBCOMMANDS:
        assert "usable" in out, (argv, out)
    assert [tree_hash(p) for p in world["protected"]] == before, argv
    return code, out, err


def fresh_dir(world) -> str:
    return tempfile.mkdtemp(dir=world["scratch"])


# ---------------------------------------------------------------------------- strategies

LEAF = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**30), 10**30),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([1e308, -1e308, 5e-324, 0.0, -0.0, 1e300, 145.0, 400.0, 10**400]),
    st.text(max_size=6),
)
JSON = st.recursive(LEAF, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                    max_leaves=12)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _get(obj, path):
    for p in path:
        obj = obj[p]
    return obj


def _typo(draw, key: str) -> str:
    how = draw(st.sampled_from(["drop", "add", "swap", "case"]))
    if not key:
        return "x"
    i = draw(st.integers(0, len(key) - 1))
    if how == "drop":
        return key[:i] + key[i + 1:]
    if how == "add":
        return key[:i] + draw(st.sampled_from("sx_")) + key[i:]
    if how == "swap" and len(key) > 1:
        j = min(i + 1, len(key) - 1)
        k = list(key)
        k[i], k[j] = k[j], k[i]
        return "".join(k)
    return key.upper()


@st.composite
def mutated(draw, base):
    """``base`` (a JSON value) with one to three random mutations."""
    data = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(data))
        path = draw(st.sampled_from(paths))
        how = draw(st.sampled_from(["replace", "typo", "delete", "add", "shape", "scale", "negate"]))
        if not path:
            if how == "replace":
                data = draw(JSON)
            continue
        parent, last = _get(data, path[:-1]), path[-1]
        node = parent[last]
        if how == "replace":
            parent[last] = draw(JSON)
        elif how == "typo" and isinstance(parent, dict):
            parent[_typo(draw, last)] = parent.pop(last)
        elif how == "delete":
            del parent[last]
        elif how == "add" and isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(JSON)
        elif how == "shape" and isinstance(node, list):
            parent[last] = draw(st.sampled_from([node[:-1], node + node[:1], [node], node[0] if node else node]))
        elif how == "scale" and isinstance(node, (int, float)) and not isinstance(node, bool):
            parent[last] = node * draw(st.sampled_from([1e300, -1e300, 1e-300, 0, 1e6]))
        elif how == "negate" and isinstance(node, (int, float)) and not isinstance(node, bool):
            parent[last] = -node
    return data


@st.composite
def file_text(draw, base):
    """JSON text of a mutated ``base``, sometimes further damaged as text."""
    data = draw(mutated(base))
    try:
        text = json.dumps(data)
    except (ValueError, OverflowError):
        text = repr(data)
    how = draw(st.sampled_from(["as is"] * 5 + ["token", "truncate", "bytes", "nest"]))
    if how == "token":
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "1" * 5000, ",", "}", '"'])) + text[i:]
    elif how == "truncate":
        text = text[: draw(st.integers(0, len(text)))]
    elif how == "bytes":
        return draw(st.binary(max_size=64))
    elif how == "nest":
        n = draw(st.integers(100, 5000))
        text = "[" * n + text + "]" * n
    return text.encode("utf-8", "surrogatepass")


@functools.lru_cache(maxsize=None)
def _bases():
    geometries = [_io.geometry_to_dict(_io.default_geometry(n)) for n in _io.mechanism_names()]
    x0 = np.asarray(hj.default_geometry().nominal).tolist()
    nominals = [{"nominal_poses_mm": [x0], "count": 1}, [x0], {"nominal_poses_mm": [x0, x0], "mechanism": "stylus"}]
    return geometries, nominals


def geometry_bases():
    return _bases()[0]


def nominal_bases():
    return _bases()[1]


GEOMETRY_COMMANDS = [["map", "--samples", "64"], ["track"], ["reproduce"], ["optimize", "geometry"],
                     ["optimize", "nominals"]]


# ------------------------------------------------------------------------------ the cases


def geometry_case(world, data, text, cmd):
    d = fresh_dir(world)
    f = os.path.join(d, "g.json")
    with open(f, "wb") as fh:
        fh.write(text)
    out = os.path.join(d, "out")
    check(world, cmd + ["--geometry", f, "--dry-run", "--out", out], "geometry file")
    assert not os.path.exists(out)


def nominal_case(world, text):
    d = fresh_dir(world)
    f = os.path.join(d, "n.json")
    with open(f, "wb") as fh:
        fh.write(text)
    out = os.path.join(d, "out")
    check(world, ["map", "--nominals", f, "--samples", "64", "--dry-run", "--out", out], "nominal file")
    assert not os.path.exists(out)


def _reseal(path, edit):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta_text = str(arrays.pop(_checkpoint.META_KEY))
    arrays.pop(_checkpoint.CHECKSUM_KEY)
    meta = json.loads(meta_text)
    edit(arrays, meta)
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"))
    np.savez(path, **arrays, **{_checkpoint.META_KEY: np.array(text),
                                _checkpoint.CHECKSUM_KEY: np.array(_checkpoint.checksum(arrays, text))})


@st.composite
def corruption(draw, npz=True):
    """``(description, apply(path), detectable)``: a damage to a sealed file; ``detectable``
    is False only for edits of array values sealed again (a forged file, not a damaged one)."""
    kinds = ["none", "truncate", "flip", "overwrite", "delete", "junk"] + (["meta", "meta", "array"] if npz else [])
    how = draw(st.sampled_from(kinds))
    if how == "none":
        return "none", lambda p: None, True
    if how == "truncate":
        frac = draw(st.floats(0, 1, exclude_max=True))
        return f"truncate {frac:.3f}", lambda p: p.write_bytes(p.read_bytes()[: int(frac * p.stat().st_size)]), True
    if how == "flip":
        spots = draw(st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=3))

        def flip(p):
            b = bytearray(p.read_bytes())
            for where, bit in spots:
                b[int(where * len(b))] ^= 1 << bit
            p.write_bytes(bytes(b))

        return f"flip {spots}", flip, True
    if how == "overwrite":
        where, junk = draw(st.floats(0, 1, exclude_max=True)), draw(st.binary(min_size=1, max_size=32))

        def overwrite(p):
            b = bytearray(p.read_bytes())
            i = int(where * len(b))
            b[i:i + len(junk)] = junk
            p.write_bytes(bytes(b))

        return f"overwrite {where:.3f} {junk!r}", overwrite, True
    if how == "meta":
        key = draw(st.sampled_from(["next_pose", "n_poses", "per_pose", "fingerprint", "kind", "format", "extra"]))
        value = draw(st.one_of(st.integers(-(2**70), 2**70), st.integers(-2, 20), LEAF))
        reseal = draw(st.booleans())

        def meta(p):
            if reseal:
                _reseal(p, lambda a, m: m.__setitem__(key, value))
            else:
                with np.load(p) as z:
                    arrays = {k: z[k] for k in z.files}
                m = json.loads(str(arrays[_checkpoint.META_KEY]))
                m[key] = value
                arrays[_checkpoint.META_KEY] = np.array(json.dumps(m, sort_keys=True, separators=(",", ":")))
                np.savez(p, **arrays)

        return f"meta {key}={value!r} resealed={reseal}", meta, True
    if how == "array":
        j = draw(st.integers(0, 100))
        change = draw(st.sampled_from(["value", "shape", "dtype", "drop", "nan"]))
        reseal = draw(st.booleans())
        i = draw(st.integers(0, 10**6))

        def array(p):
            def edit(a, m):
                name = sorted(a)[j % len(a)]
                v = np.array(a[name])
                if change == "drop":
                    del a[name]
                    return
                if v.size == 0 or v.dtype.kind not in "iuf":
                    v = np.zeros(3)
                elif change == "value":
                    v.reshape(-1)[i % v.size] += 1
                elif change == "shape":
                    v = v.reshape(-1)[:1]
                elif change == "dtype":
                    v = v.astype(np.float32)
                elif change == "nan":
                    v = v.astype(np.float64)
                    v.reshape(-1)[i % v.size] = np.nan
                a[name] = v

            if reseal:
                _reseal(p, edit)
            else:
                with np.load(p) as z:
                    arrays = {k: z[k] for k in z.files}
                meta = {k: arrays.pop(k) for k in (_checkpoint.META_KEY, _checkpoint.CHECKSUM_KEY) if k in arrays}
                edit(arrays, {})
                np.savez(p, **arrays, **meta)

        # A resealed edit of a value is a consistent forgery, not damage: only the invariants hold.
        return f"array #{j} {change} resealed={reseal}", array, not (reseal and change in ("value", "nan"))
    if how == "delete":
        return "delete", lambda p: p.unlink(), True
    junk = draw(st.binary(max_size=64))
    return f"junk {junk!r}", lambda p: p.write_bytes(junk), True


def checkpoint_case(world, damage):
    desc, apply, detectable = damage
    d = fresh_dir(world)
    out = os.path.join(d, "m")
    shutil.copytree(world["interrupted"], out)
    apply(_as_path(out, "checkpoint.npz"))
    code, _, err = check(world, MAP + ["--out", out], "checkpoint", dry_run=False)
    if code == 0 and detectable:
        _same_map(world, out, desc)


def finished_case(world, name, damage):
    desc, apply, detectable = damage
    d = fresh_dir(world)
    out = os.path.join(d, "m")
    shutil.copytree(world["finished"], out)
    target = _as_path(out, name)
    apply(target)
    after = target.read_bytes() if target.exists() else None
    code, stdout, err = check(world, MAP + ["--out", out], "finished output", dry_run=False)
    if code == 0:
        _same_map(world, out, f"{name}: {desc}")
    elif after is not None:
        assert target.read_bytes() == after  # a refused run leaves what it found


def _as_path(folder, name):
    import pathlib

    return pathlib.Path(folder) / name


def _same_map(world, out, desc):
    with np.load(os.path.join(out, "map.npz")) as z:
        got = {k: z[k] for k in z.files}
    assert sorted(got) == sorted(world["reference"]), desc
    for k, v in world["reference"].items():
        np.testing.assert_array_equal(got[k], v, err_msg=f"{desc}: {k}")


VALUES = st.one_of(
    st.integers(-(10**20), 10**20).map(str), st.floats().map(repr),
    st.sampled_from(["", "-", "nan", "inf", "-inf", "1e400", "1e308", "-1e308", "0", "-0", "1,2", "-1,2,3", "a,b",
                     "x", "--", "-20,20", "5e-324", "1e-320", "64", "2", "1e6", "3", "-1", "0,0,0", "1,1,1",
                     "stylus", "delta", "gough_stewart", "x,y", "azimuth,elevation", "x,x", "z"]),
    st.text(max_size=8),
)


@st.composite
def argv(draw, world):
    """A random command line (always ``--dry-run``: nothing is computed)."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    name = draw(st.sampled_from(sorted(sub)))
    p, words = sub[name], [name]
    if name == "optimize":
        targets = next(a for a in p._actions if a.dest == "target").choices
        t = draw(st.sampled_from(sorted(targets) + ["bogus"]))
        words.append(t)
        p = targets.get(t, p)
    options = [a for a in p._actions if a.option_strings and a.dest not in ("help", "dry_run", "out")]
    for a in draw(st.lists(st.sampled_from(options), max_size=5, unique_by=lambda a: a.dest)) if options else []:
        opt = draw(st.sampled_from(a.option_strings))
        if a.nargs == 0:
            words.append(opt)
            continue
        n = a.nargs if isinstance(a.nargs, int) else 1
        vals = [draw(st.sampled_from(list(a.choices)) if a.choices and draw(st.booleans()) else VALUES) for _ in range(n)]
        if n == 1 and draw(st.booleans()):
            words.append(f"{opt}={vals[0]}")
        else:
            words += [opt, *vals]
    if name != "demo":
        out = draw(st.sampled_from(["new", "finished", "file", "proc", "empty", "users"]))
        where = {"new": os.path.join(fresh_dir(world), "out"), "finished": str(world["finished"]),
                 "file": str(world["file"]), "proc": "/proc/hapjax/out", "empty": "", "users": str(world["users"])}[out]
        words += ["--out", where]
    words.append("--dry-run")
    if draw(st.integers(0, 20)) == 0:
        words.insert(draw(st.integers(0, len(words))), draw(VALUES))
    return words


@st.composite
def real_map(draw, world):
    """A tiny map with random (mostly valid) settings, computed for real."""
    words = ["map", "--samples", str(draw(st.integers(1, 200))), "--bins", str(draw(st.integers(1, 3))),
             "--iters", str(draw(st.integers(1, 12))), "--seed", str(draw(st.integers(0, 2**32 - 1))),
             "--chunk-size", str(draw(st.integers(1, 300))), "--block-size", str(draw(st.sampled_from([8, 64, 512])))]
    num = st.sampled_from(["1e-300", "1e-9", "0.5", "1", "7", "1e3", "1e300", "-1", "0"])
    for opt in draw(st.lists(st.sampled_from(["--d", "--alpha", "--tol", "--r"]), unique=True, max_size=3)):
        words += [opt, draw(num)]
    words += draw(st.sampled_from([[], ["--worst-direction"], ["--errors-per-pose", "0", "--worst-direction"],
                                   ["--errors-per-pose", "3"]]))
    words += draw(st.sampled_from([[], ["--workspace", "ball"], ["--poses", "grid"], ["--dtype", "float32"],
                                   ["--azimuth", "-1,1", "--elevation", "-89,89"], ["--half-widths", "0,0,0"],
                                   ["--centre", "0,0,0"], ["--axes", "x,y,z"], ["--axes", "elevation"]]))
    if draw(st.booleans()):
        words.append("--no-plot")
    return words + ["--out", os.path.join(fresh_dir(world), "out"), "--checkpoint-seconds", "0.001"]


def real_case(world, words):
    code, out, err = check(world, words, "real map", dry_run=False)
    folder = words[words.index("--out") + 1]
    if code == 0:
        res = _run.read_map(os.path.join(folder, "map.npz"))
        summary = json.loads(open(os.path.join(folder, "summary.json")).read())
        assert summary["complete"] and res[0]["count"].sum() == summary["samples"], words
        again = check(world, words, "real map", dry_run=False)
        assert again[0] == 0 and "already complete" in again[1], (words, again)
    else:
        assert not os.path.exists(os.path.join(folder, "map.npz")), words


def argv_case(world, words):
    new = [w for w in words if w.endswith("/out") and w.startswith(str(world["scratch"]))]
    check(world, words, "argument vector")
    assert not any(os.path.exists(w) for w in new), words


# ------------------------------------------------------------------------------ the tests


def _geometry_test(world, n):
    @settings(FAST, max_examples=n)
    @given(st.data())
    def t(data):
        base = data.draw(st.sampled_from(geometry_bases()))
        text = data.draw(file_text(base))
        cmd = data.draw(st.sampled_from(GEOMETRY_COMMANDS))
        geometry_case(world, base, text, cmd)

    t()


def _nominal_test(world, n):
    @settings(FAST, max_examples=n)
    @given(st.data())
    def t(data):
        nominal_case(world, data.draw(file_text(data.draw(st.sampled_from(nominal_bases())))))

    t()


def _checkpoint_test(world, n):
    @settings(FAST, max_examples=n)
    @given(corruption())
    def t(damage):
        checkpoint_case(world, damage)

    t()


def _finished_test(world, n):
    @settings(FAST, max_examples=n)
    @given(st.data())
    def t(data):
        name = data.draw(st.sampled_from(["map.npz", "summary.json", "checkpoint.npz", ".hapjax-manifest.json"]))
        finished_case(world, name, data.draw(corruption(npz=name.endswith(".npz"))))

    t()


def _argv_test(world, n):
    @settings(FAST, max_examples=n)
    @given(st.data())
    def t(data):
        argv_case(world, data.draw(argv(world)))

    t()


def _real_test(world, n):
    @settings(FAST, max_examples=n)
    @given(st.data())
    def t(data):
        real_case(world, data.draw(real_map(world)))

    t()


def test_fuzz_geometry_files(world):
    _geometry_test(world, 60)


def test_fuzz_nominal_files(world):
    _nominal_test(world, 40)


def test_fuzz_checkpoints(world):
    _checkpoint_test(world, 40)


def test_fuzz_finished_outputs(world):
    _finished_test(world, 24)


def test_fuzz_argument_vectors(world):
    _argv_test(world, 120)


@pytest.mark.slow
def test_fuzz_many(world):
    """More than 10^4 cases of every kind (run with ``-m slow``)."""
    import time

    COUNT.clear()
    t0 = time.perf_counter()
    _geometry_test(world, 3000)
    _nominal_test(world, 1500)
    _checkpoint_test(world, 1500)
    _finished_test(world, 1000)
    _argv_test(world, 4000)
    _real_test(world, 24)
    total = sum(COUNT.values())
    print(f"\nfuzz: {total} cases in {time.perf_counter() - t0:.0f} s: {COUNT}")
    assert total >= 10**4


def test_the_fuzzer_finds_a_traceback(world, monkeypatch):
    """The invariants catch an uncaught error (the fuzzer can fail)."""
    from hapjax.cli import _common

    def broken(path, option):
        raise KeyError("a bug")

    monkeypatch.setattr(_common, "read_json", broken)
    with pytest.raises(KeyError):
        geometry_case(world, None, b"{}", ["map"])
