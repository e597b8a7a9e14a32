"""``hapjax optimize`` on every mechanism: the workspace follows the geometry (``--bounds``
replaces an axis), each mechanism takes its own constraint options and refuses the others',
and (slow) both targets run end to end and write outputs that load back."""

import json

import numpy as np
import pytest

import hapjax as hj
from hapjax import cli
from hapjax.cli import _optimize
from hapjax.design import _geometry_opt as go

NAMES = ("stylus", "gough_stewart", "delta")


def run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def refused(argv, capsys, *words):
    code, out, err = run(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, out, err)
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _plan(argv):
    return _optimize._plan(cli.build_parser().parse_args(["optimize", *[str(a) for a in argv]]))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("geoms")
    out = {}
    for name in NAMES:
        out[name] = d / f"{name}.json"
        hj.save_geometry(hj.default_geometry(name), out[name])
    return out


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("target", ["nominals", "geometry"])
def test_dry_run_on_every_mechanism(name, target, files, tmp_path, capsys):
    code, out, err = run(["optimize", target, "--geometry", files[name], "--dry-run", "--out", tmp_path / "o"], capsys)
    assert code == 0, err
    assert name in out and not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", NAMES)
def test_default_workspace_is_the_geometrys_and_bounds_replace_one_axis(name, files):
    m = hj.default_geometry(name)
    ws = _plan(["nominals", "--geometry", files[name]])["workspace"]
    np.testing.assert_allclose(ws.lower, m.default_workspace().lower)
    np.testing.assert_allclose(ws.upper, m.default_workspace().upper)
    axis = m.workspace_axes[2]
    c = float(np.asarray(m.coordinates(m.nominal))[2])
    ws = _plan(["nominals", "--geometry", files[name], "--bounds", f"{axis}={c - 5:g},{c + 7:g}"])["workspace"]
    lo, hi, lo0, hi0 = (np.asarray(a, np.float64) for a in (ws.lower, ws.upper, m.default_workspace().lower,
                                                           m.default_workspace().upper))
    assert lo[2] == pytest.approx(c - 5) and hi[2] == pytest.approx(c + 7)
    keep = np.arange(lo.size) != 2
    np.testing.assert_allclose(lo[keep], lo0[keep])
    np.testing.assert_allclose(hi[keep], hi0[keep])


def test_a_moved_stylus_nominal_moves_the_workspace(tmp_path):
    g = hj.default_geometry()
    moved = hj.Geometry(g.base_points, g.stylus_length, g.nominal + np.array([5.0, -8.0, -20.0] * 2))
    f = tmp_path / "moved.json"
    hj.save_geometry(moved, f)
    ws = _plan(["geometry", "--geometry", f])["workspace"]
    np.testing.assert_allclose(ws.centre, np.asarray(hj.default_workspace().centre) + [5.0, -8.0, -20.0])


def test_bounds_errors(files, tmp_path, capsys):
    out = ["--out", tmp_path / "o"]
    refused(["optimize", "nominals", "--geometry", files["delta"], "--bounds", "azimuth=0,1", *out], capsys,
            "azimuth", "x, y, z")
    refused(["optimize", "nominals", "--geometry", files["delta"], "--bounds", "z=-200,-180", "--bounds",
             "z=-210,-190", *out], capsys, "twice")
    refused(["optimize", "nominals", "--bounds", "z=400", *out], capsys, "--bounds")
    refused(["optimize", "nominals", "--bounds", "z=410,390", *out], capsys, "LO <= HI")
    refused(["optimize", "nominals", "--bounds", "elevation=-95,0", *out], capsys, "elevation")


def test_constraint_options_belong_to_their_mechanism(files, tmp_path, capsys):
    out = ["--out", tmp_path / "o", "--dry-run"]
    for name in ("gough_stewart", "delta"):
        refused(["optimize", "geometry", "--geometry", files[name], "--mode", "ring", *out], capsys, "--mode",
                "stylus", "--parameters")
        refused(["optimize", "geometry", "--geometry", files[name], "--rod-range", "300", "700", *out], capsys,
                "--rod-range")
    refused(["optimize", "geometry", "--max-condition", "10", *out], capsys, "--max-condition", "--mode")
    refused(["optimize", "geometry", "--geometry", files["delta"], "--parameters", "base_points", *out], capsys,
            "base_points", "upper_arm")
    refused(["optimize", "geometry", "--geometry", files["delta"], "--objective", "rstar", *out], capsys, "rstar",
            "Lemma")
    c = _plan(["geometry", "--geometry", files["delta"], "--parameters", "upper_arm,forearm", "--relative-range",
               "0.1", "--min-separation", "5", "--actuator-range", "-1", "1.5"])["constraints"]
    assert c == go.DesignConstraints(parameters=("upper_arm", "forearm"), relative_range=0.1, min_separation=5.0,
                                     actuator_range=(-1.0, 1.5))
    assert _plan(["geometry"])["constraints"] == go.GeometryConstraints()
    assert _plan(["geometry", "--geometry", files["gough_stewart"]])["constraints"] == go.DesignConstraints()


def test_a_start_the_mode_cannot_hold_is_refused_unless_projected(tmp_path, capsys):
    g = hj.default_geometry()
    lifted = hj.Geometry(g.base_points.at[0, 2].set(5.0), g.stylus_length, g.nominal)
    f = tmp_path / "lifted.json"
    hj.save_geometry(lifted, f)
    refused(["optimize", "geometry", "--geometry", f, "--dry-run", "--out", tmp_path / "o"], capsys, "project_start")
    code, _, err = run(["optimize", "geometry", "--geometry", f, "--project-start", "--dry-run", "--out",
                        tmp_path / "o"], capsys)
    assert code == 0, err
    # A moved nominal that its parameters rebuild to within round-off (1e-6 mm here) is no
    # reason to refuse, and was blamed on base points that lie exactly on z = 0.
    moved = hj.hexagonal_geometry(nominal_centre=(30, -20, 380), nominal_azimuth_deg=20, nominal_elevation_deg=-15)
    f = tmp_path / "moved.json"
    hj.save_geometry(moved, f)
    code, _, err = run(["optimize", "geometry", "--geometry", f, "--optimize-nominal", "--dry-run", "--out",
                        tmp_path / "o2"], capsys)
    assert code == 0, err


SMALL_N = ["--steps", "4", "--n-base", "64", "--n-selection", "128", "--n-pool", "128", "--n-hard", "16", "--rounds",
           "1", "--starts", "1", "--probes", "0", "--no-progress", "--no-plot"]
SMALL_G = ["--steps", "3", "--n-train", "64", "--n-dense", "256", "--no-progress", "--no-plot"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gough_stewart", "delta"])
def test_both_targets_run_and_their_outputs_load_back(name, files, tmp_path, capsys):
    m = hj.default_geometry(name)
    code, out, err = run(["optimize", "nominals", "--geometry", files[name], "--count", "2", "--out", tmp_path / "n",
                          *SMALL_N, "--corner-rounds", "1"], capsys)
    assert code == 0, err
    noms = hj.load_nominals(tmp_path / "n" / "nominals.json", m)
    assert noms.shape == (2, m.n)
    result = json.loads((tmp_path / "n" / "result.json").read_text())
    assert result["mechanism"] == name and result["held_out_samples"] >= 5 * result["training_samples"]
    code, out, err = run(["optimize", "geometry", "--geometry", files[name], "--out", tmp_path / "g", *SMALL_G],
                         capsys)
    assert code == 0, err
    g = hj.load_geometry(tmp_path / "g" / "geometry.json")
    assert type(g) is type(m)
    result = json.loads((tmp_path / "g" / "result.json").read_text())
    assert all(v >= 0 for v in result["slacks_dense"].values())
    assert result["resolved_limits"]["parameters"] == list(m.design_parameters)
    start = hj.load_geometry(tmp_path / "g" / "geometry-start.json")
    for a, b in zip(*(hj.geometry_to_dict(x).values() for x in (start, m))):
        assert a == b  # the start is the geometry as given


def test_table_options_are_checked(files, tmp_path, capsys):
    base = ["optimize", "nominals", "--out", tmp_path / "o", "--dry-run"]
    refused([*base, "--assignment", "soft"], capsys, "--assignment", "--selection nearest")
    refused([*base, "--table-shape", "2,2"], capsys, "table shape", "5 positive counts")
    refused([*base, "--table-shape", "a"], capsys, "table shape")
    refused([*base, "--certify-target", "1.5"], capsys, "--certify-target")
    assert _plan(["nominals", "--table-shape", "3"])["table_shape"] == (3,) * 5
    assert _plan(["nominals", "--geometry", files["delta"]])["table_shape"] == (8, 8, 8)
    assert _plan(["nominals", "--selection", "nearest", "--assignment", "soft"])["settings"].assignment == "soft"
    table = _plan(["nominals", "--table-shape", "2,1,2,3,2"])["settings"]
    assert table.assignment == "table" and table.table_shape == (2, 1, 2, 3, 2)
    assert _plan(["nominals", "--table-training", "best"])["settings"].assignment == "best"
    assert _plan(["nominals", "--selection", "nearest"])["settings"].table_shape is None
    assert _plan(["nominals", "--corner-rounds", "0"])["settings"].corner_rounds == 0
    refused([*base, "--corner-rounds", "-1"], capsys, "--corner-rounds")
    refused([*base, "--corner-rounds", "2", "--selection", "nearest"], capsys, "--corner-rounds", "--table-training table")
    refused([*base, "--corner-rounds", "2", "--table-training", "best"], capsys, "--corner-rounds")


def test_table_selection_writes_a_certified_table_that_map_reads(tmp_path, capsys):
    g = hj.default_geometry()
    code, out, err = run(["optimize", "nominals", "--count", "2", "--out", tmp_path / "n", "--table-shape", "1,1,2,2,1",
                          "--certify-budget", "256", *SMALL_N, "--starts", "2", "--corner-rounds", "1"], capsys)
    assert code == 0, err
    path = tmp_path / "n" / "nominals.json"
    data = json.loads(path.read_text())
    table = hj.load_table(path, g)
    assert table.shape == (1, 1, 2, 2, 1) and set(table.assignment) <= {0, 1}
    cells = data["certificate"]["cells"]["rho"]
    assert data["certified_workspace_rho"] == pytest.approx(max(cells))
    assert data["pose_units"] == ["mm"] * 6 and data["table_units"] == ["mm", "mm", "mm", "deg", "deg"]
    result = json.loads((tmp_path / "n" / "result.json").read_text())
    assert result["selection"] == "table" and result["held_out"]["optimised"]["rule"] == "table"
    scores = result["table_scores"]
    assert scores[result["result"]] == min(scores.values()) and "optimised" in scores
    assert result["trace_count"] == 1 and len(result["starts"]) == 2  # two starts side by side (on two or more cores), one trace
    assert np.asarray(hj.load_nominals(path, g)).shape == (2, 6)  # the result, optimised or a baseline
    assert result["memory_bytes"]["jinv_float32"] == 2 * 36 * 4
    assert result["settings"]["corner_rounds"] == 1 and result["settings"]["corner_top"] == 8192
    history = json.loads((tmp_path / "n" / "history.json").read_text())
    assert sum("corners" in h for h in history.values() if isinstance(h, dict)) == 1  # the best start, polished
    code, out, err = run(["map", "--nominals", path, "--samples", "400", "--bins", "2", "--out", tmp_path / "m",
                          "--no-plot"], capsys)
    assert code == 0, err


def test_nearest_selection_writes_nominals_without_a_table(tmp_path, capsys):
    code, out, err = run(["optimize", "nominals", "--count", "2", "--selection", "nearest", "--out", tmp_path / "k",
                          *SMALL_N], capsys)
    assert code == 0, err
    data = json.loads((tmp_path / "k" / "nominals.json").read_text())
    assert "table" not in data and "table_units" not in data and np.asarray(data["nominal_poses_mm"]).shape == (2, 6)
    assert json.loads((tmp_path / "k" / "result.json").read_text())["held_out"]["optimised"]["rule"] == "nearest"


def test_suggested_maps_cover_the_optimisers_box(files):
    """The before/after maps that ``optimize geometry`` suggests name the optimiser's box:
    a map's default box follows its geometry's nominal, which --optimize-nominal moves."""
    import shlex

    from hapjax.cli import _map

    for name in NAMES:
        g = hj.load_geometry(files[name])
        ws = g.default_workspace()
        args = cli.build_parser().parse_args(["map", "--geometry", "x.json", *shlex.split(_optimize._bounds_text(g, ws))])
        _, got = _map._workspace(args, g)  # every axis given: whatever the geometry's nominal
        np.testing.assert_array_equal(np.asarray(got.lower), np.asarray(ws.lower))
        np.testing.assert_array_equal(np.asarray(got.upper), np.asarray(ws.upper))
