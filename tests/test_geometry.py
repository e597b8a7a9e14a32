"""Geometry: default check values, constructor, validation, JSON round trip, pose conversions."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj


def test_default_geometry_check_values(geometry):
    x0 = hj.nominal_pose(geometry)
    np.testing.assert_allclose(x0, [-72.5, 0, 400, 72.5, 0, 400])
    np.testing.assert_allclose(hj.rod_lengths(geometry, x0), [145, 544.294, 544.294, 544.294, 516.968, 544.294], atol=5e-4)
    J0 = np.asarray(hj.rod_jacobian(geometry, x0))
    assert np.linalg.norm(np.linalg.inv(J0), 2) == pytest.approx(5.0024, abs=1e-4)
    assert np.linalg.cond(J0) == pytest.approx(8.33, abs=5e-3)


def test_geometry_is_a_differentiable_pytree(geometry):
    leaves = jax.tree_util.tree_leaves(geometry)
    assert len(leaves) == 3
    # A function of the geometry can be differentiated with respect to all its leaves.
    grads = jax.grad(lambda g: jnp.sum(g.lengths(g.nominal)))(geometry)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(grads))
    assert float(jnp.abs(grads.base_points).sum()) > 0


def test_json_round_trip(geometry, tmp_path):
    path = tmp_path / "g.json"
    hj.save_geometry(geometry, path)
    data = json.loads(path.read_text())
    assert set(data) == {"mechanism", "base_points_mm", "stylus_length_mm", "nominal_pose_mm"}
    assert data["mechanism"] == "stylus"
    g2 = hj.load_geometry(path)
    for a, b in zip(jax.tree_util.tree_leaves(geometry), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_array_equal(a, b)


def test_saving_where_no_file_can_go_names_the_path(geometry, tmp_path):
    """A missing folder, a parent that is a file and a target that is a folder each give a
    ``ValueError`` that names the path the user gave (not a temporary file), and leave
    nothing behind."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "afile").write_text("x")
    cases = {
        tmp_path / "missing" / "g.json": "folder .*missing does not exist",
        tmp_path / "afile" / "g.json": "afile is not a folder",
        tmp_path / "sub": "it is a folder",
    }
    for path, why in cases.items():
        with pytest.raises(ValueError, match=why) as info:
            hj.save_geometry(geometry, path)
        assert str(info.value).startswith(f"cannot write {path}:")
        assert ".hapjax-tmp-" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "sub"]
    assert list((tmp_path / "sub").iterdir()) == []


def test_hexagonal_constructor_matches_default(geometry):
    g = hj.hexagonal_geometry(400.0, (120, 240, 300, 0, 60), 0.0, 145.0)
    np.testing.assert_allclose(g.base_points, geometry.base_points)
    tilted = hj.hexagonal_geometry(nominal_elevation_deg=10.0, base_height=-5.0)
    p, q = tilted.nominal[:3], tilted.nominal[3:]
    assert float(jnp.linalg.norm(p - q)) == pytest.approx(145.0)
    assert float(tilted.base_points[0, 2]) == -5.0


def _bad(**changes):
    d = hj.geometry_to_dict(hj.default_geometry())
    d.update(changes)
    return d


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"base_points_mm": [[0, 0, 0]] * 4}, "shape"),
        ({"stylus_length_mm": float("nan")}, "finite"),
        ({"stylus_length_mm": -145.0}, "stylus length|positive"),
        ({"base_points_mm": [[400, 0, 0], [400, 0, 0], [0, 400, 0], [-400, 0, 0], [0, -400, 0]]}, "coincide"),
        ({"nominal_pose_mm": [-70, 0, 400, 70, 0, 400]}, "stylus length"),
        ({"base_points_mm": [[-100, 0, 0], [100, 0, 0], [200, 0, 0], [300, 0, 0], [400, 0, 0]]}, "singular|conditioned"),
    ],
)
def test_validation_names_the_problem(changes, message):
    with pytest.raises(ValueError, match=message):
        hj.geometry_from_dict(_bad(**changes))


def test_missing_json_key_is_named(tmp_path):
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"base_points_mm": [[0, 0, 0]] * 5}))
    with pytest.raises(ValueError, match="stylus_length_mm"):
        hj.load_geometry(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="JSON"):
        hj.load_geometry(path)


def test_centre_direction_round_trip():
    rng = np.random.default_rng(0)
    m = rng.uniform(-50, 50, (100, 3)) + [0, 0, 400]
    az, el = rng.uniform(-3.0, 3.0, 100), rng.uniform(-1.5, 1.5, 100)
    x = hj.pose_from_centre(m, az, el, 145.0)
    np.testing.assert_allclose(jnp.linalg.norm(x[:, :3] - x[:, 3:], axis=-1), 145.0)
    m2, az2, el2 = hj.centre_direction(x)
    np.testing.assert_allclose(m2, m, atol=1e-12)
    np.testing.assert_allclose(az2, az, atol=1e-12)
    np.testing.assert_allclose(el2, el, atol=1e-12)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"stylus_lenght_mm": 145.0}, "unknown key 'stylus_lenght_mm'.*did you mean 'stylus_length_mm'"),
        ({"colour": "red"}, "unknown key 'colour'"),
        ({"stylus_length_mm": "145"}, "stylus_length_mm must hold JSON numbers, got '145'"),
        ({"stylus_length_mm": True}, "stylus_length_mm must hold JSON numbers, got True"),
        ({"stylus_length_mm": None}, "stylus_length_mm must hold JSON numbers, got None"),
        ({"base_points_mm": [[1e308, 0, 0]] + [[0, 400, 0], [-400, 0, 0], [0, -400, 0], [300, 300, 0]]}, "within"),
        ({"mechanism": "stylus2"}, "expected mechanism 'stylus'|unknown mechanism"),
    ],
)
def test_geometry_json_is_strict(changes, message):
    with pytest.raises(ValueError, match=message):
        hj.geometry_from_dict(_bad(**changes))


def test_file_without_mechanism_field_is_a_stylus(tmp_path, geometry):
    d = hj.geometry_to_dict(geometry)
    del d["mechanism"]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(d))
    g = hj.load_geometry(path)
    assert isinstance(g, hj.Geometry)
    np.testing.assert_array_equal(g.base_points, geometry.base_points)


def test_unreadable_geometry_paths_are_value_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        hj.load_geometry(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="directory"):
        hj.load_geometry(tmp_path)
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        hj.load_geometry(tmp_path / "list.json")


def test_stylus_protocol(geometry):
    """The stylus through the mechanism protocol: chart, metric, workspace coordinates."""
    assert geometry.n == 6 and geometry.name == "stylus"
    rng = np.random.default_rng(1)
    x = np.asarray(geometry.nominal) + rng.normal(0, 5, (50, 6))
    y = np.asarray(geometry.nominal) + rng.normal(0, 5, (50, 6))
    want = np.maximum(np.linalg.norm(x[:, :3] - y[:, :3], axis=-1), np.linalg.norm(x[:, 3:] - y[:, 3:], axis=-1))
    np.testing.assert_allclose(geometry.distance(x, y), want, rtol=1e-14)
    np.testing.assert_allclose(hj.theorem_distance(x, y), want, rtol=1e-14)
    on = hj.pose_from_centre(rng.uniform(-30, 30, (50, 3)) + [0, 0, 400], rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), 145.0)
    c = geometry.coordinates(on)
    np.testing.assert_allclose(geometry.poses_from_coordinates(c), on, atol=1e-11)
    np.testing.assert_allclose(c, hj.workspace_coordinates(on), atol=1e-12)
    ws = geometry.default_workspace()
    assert ws == hj.default_workspace()  # the default geometry's box is the documented one
    moved = hj.hexagonal_geometry(nominal_centre=(10.0, -5.0, 380.0), nominal_azimuth_deg=12.0)
    ws = moved.default_workspace()
    np.testing.assert_allclose(ws.centre, (10.0, -5.0, 380.0), atol=1e-12)
    np.testing.assert_allclose(ws.azimuth_deg, (-18.0, 42.0), atol=1e-12)


def test_inverse_kinematics_and_jacobian_take_sequences(geometry):
    x = [-72.5, 0, 400, 72.5, 0, 400]
    np.testing.assert_array_equal(hj.inverse_kinematics(geometry, x), hj.rod_lengths(geometry, np.asarray(x)))
    J = hj.actuator_jacobian(geometry, x)
    np.testing.assert_allclose(J, jax.jacfwd(geometry.lengths)(jnp.asarray(x, jnp.float64)), atol=1e-14)
    for bad, message in [(np.asarray(x) + 0j, "complex"), (np.ones(6, bool), "boolean"), ([1, 2, 3], r"\(\.\.\., 6\)")]:
        with pytest.raises(ValueError, match=message):
            hj.inverse_kinematics(geometry, bad)
    for bad in (None, {}, "stylus"):
        with pytest.raises(ValueError, match="mechanism"):
            hj.inverse_kinematics(bad, x)
    with pytest.raises(ValueError, match="unknown mechanism 'stewart'"):
        hj.default_geometry("stewart")


def test_negative_lengths_are_infeasible(geometry):
    l = hj.rod_lengths(geometry, geometry.nominal)
    for solve in (lambda q: hj.fk_closed_form(geometry, q), lambda q: hj.fk_fixed_jacobian(geometry, q, geometry.nominal),
                  lambda q: hj.fk_newton(geometry, q, geometry.nominal)):
        assert int(solve(-l).status) == int(hj.Status.INFEASIBLE)
        assert int(solve(l.at[2].set(0.0)).status) == int(hj.Status.INFEASIBLE)
        assert int(solve(l).status) == int(hj.Status.OK)


def test_stylus_helpers_refuse_what_they_cannot_mean(geometry, tmp_path):
    # Each of these returned a result for input it cannot mean (a 3-wide pose's distance,
    # complex poses, codes that are no status) or failed deep inside JAX.
    from hapjax import bounds

    key, ws = jax.random.key(0), hj.default_workspace()
    x = hj.sample_workspace(key, ws, 10, 145.0)
    cases = [
        (lambda: hj.theorem_distance(x[:, :3], geometry.nominal[:3]), r"shape \(\.\.\., 6\)"),
        (lambda: hj.nearest_nominal(x, np.zeros((0, 6))), "M >= 1"),
        (lambda: hj.workspace_coordinates(x[:, :5]), r"shape \(\.\.\., 6\)"),
        (lambda: hj.random_directions(key, (-1,)), "non-negative integer"),
        (lambda: hj.random_directions(key, (3,), d=float("nan")), "d must"),
        (lambda: hj.grid_workspace(ws, 2), "5 positive counts"),
        (lambda: hj.sample_workspace(key, ws, 4, float("nan")), "stylus_length"),
        (lambda: hj.sample_workspace(key, ws, 4, 145.0, start=-1), "start must"),
        (lambda: hj.sample_workspace(key, ws, 4, 145.0, dtype=jnp.int32), "float32 or float64"),
        (lambda: bounds.refresh_intervals(float("nan"), 2000.0, 2.5e-4), "r_star"),
        (lambda: bounds.refresh_intervals(-1.0, 2000.0, 2.5e-4), "r_star"),
        (lambda: hj.status_counts([0, 7, -1]), "status codes"),
        (lambda: hj.status_counts([0.5, 1.0]), "status codes"),
        (lambda: bounds.error_norm(geometry, x[:, :2]), r"shape \(\.\.\., 6\)"),
        (lambda: hj.pose_from_centre(np.zeros(3) + 1j, 0.0, 0.0, 145.0), "real"),
        (lambda: hj.save_nominals(np.asarray(geometry.nominal)[None] + 0j, tmp_path / "n.json"), "real"),
        # A file that load_nominals would refuse, and extras that are not JSON (a json TypeError).
        (lambda: hj.save_nominals(np.asarray(geometry.nominal)[None], tmp_path / "n.json", count=5), "count is 5"),
        (lambda: hj.save_nominals(np.asarray(geometry.nominal)[None], tmp_path / "n.json", settings=object()),
         "JSON values"),
    ]
    for f, match in cases:
        with pytest.raises(ValueError, match=match):
            f()
    assert not (tmp_path / "n.json").exists()
    # The valid forms still work, traced too.
    assert hj.status_counts(np.array([0, 1, 1, 5]))["NOT_CONVERGED"] == 2
    np.testing.assert_array_equal(jax.jit(hj.theorem_distance)(x, geometry.nominal), hj.theorem_distance(x, geometry.nominal))
    assert hj.grid_workspace(ws, (2, 1, 1, 1, 1)).shape == (2, 6)


def test_complex_and_inconsistent_inputs_are_refused(geometry, tmp_path):
    from hapjax import bounds

    cases = [
        (lambda: bounds.n_step_factor(0.5 + 1j, 3), "real"),  # these returned complex128
        (lambda: bounds.initial_error(1 + 1j, 2.5e-4), "real"),
        (lambda: bounds.rho_theorem(0.2 + 1j, 0.1), "real"),
        (lambda: bounds.rho(geometry, True, 1.0), "boolean"),  # was r = 1
        (lambda: bounds.time_constant(0.5 + 0j, 2.5e-4, 4), "real"),
        (lambda: hj.validate_geometry(hj.Geometry(np.asarray(geometry.base_points) + 0j, geometry.stylus_length,
                                                  geometry.nominal)), "real"),
        (lambda: hj.validate_geometry(geometry, max_condition=float("nan")), "max_condition"),  # disabled the check
    ]
    for f, match in cases:
        with pytest.raises(ValueError, match=match):
            f()
    path = tmp_path / "n.json"
    hj.save_nominals(np.asarray(geometry.nominal)[None], path)
    data = json.loads(path.read_text())
    data["count"] = 3  # was ignored
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="count is 3 but the file holds 1 poses"):
        hj.load_nominals(path)


def test_more_arguments_that_were_not_checked(geometry):
    key = jax.random.key(0)
    cases = [
        (lambda: hj.sample_ball(key, jnp.asarray(geometry.nominal).at[0].set(jnp.nan), 3.0, 4), "finite"),  # NaN poses
        (lambda: hj.nominal_pose(None), "mechanism"),
        (lambda: hj.load_geometry(None), "expected a path"),
        (lambda: hj.load_nominals(None), "expected a path"),
        (lambda: hj.load_table(None, geometry), "expected a path"),
        (lambda: hj.map_sample_metrics(hj.MapSpec(samples=100), geometry, n_poses=-1), "n_poses"),
        (lambda: hj.map_sample_metrics(hj.MapSpec(samples=100), geometry, start=2**32), "2\\*\\*32"),  # wrapped to 0
        (lambda: hj.step_response(geometry, geometry.nominal, jnp.asarray(geometry.nominal).at[0].set(jnp.nan),
                                  T=2.5e-4, iters=4), "finite"),
    ]
    for f, match in cases:
        with pytest.raises(ValueError, match=match):
            f()
    assert hj.nominal_pose(hj.default_geometry("delta")).shape == (3,)


@pytest.mark.parametrize("kwargs", [dict(nominal_centre=(0, 400)), dict(nominal_centre=(0, 0, 400j)),
                                    dict(base_angles_deg=np.arange(5) + 1j), dict(ring_radius=1j),
                                    dict(nominal_azimuth_deg=None)])
def test_hexagonal_constructor_refuses_bad_numbers(kwargs):
    with pytest.raises(ValueError, match="nominal_centre|base_angles_deg|ring_radius|nominal_azimuth_deg"):
        hj.hexagonal_geometry(**kwargs)  # each was a TypeError from inside NumPy or JAX


@pytest.mark.parametrize("bad", ["10", True, float("nan"), 0.5, 2 + 0j, np.array([3.0])])
def test_condition_limits_are_checked_alike(geometry, bad):
    """Every bound on a condition number refuses text, booleans, NaN, values below 1,
    complex numbers and arrays with a ``ValueError`` naming it, and takes NumPy scalars."""
    for make in (lambda v: hj.validate_geometry(geometry, max_condition=v),
                 lambda v: hj.GeometryConstraints(max_condition=v),
                 lambda v: hj.DesignConstraints(max_condition=v)):
        with pytest.raises(ValueError, match="max_condition must be a .*condition number >= 1"):
            make(bad)
        make(np.float64(50.0))
    assert hj.GeometryConstraints(max_condition=np.array(50.0)).max_condition == 50.0
    with pytest.raises(ValueError, match="finite"):
        hj.DesignConstraints(max_condition=float("inf"))
    hj.validate_geometry(geometry, max_condition=float("inf"))  # no limit


def test_pose_conversions_take_lists_and_name_bad_shapes(geometry):
    """Python sequences are accepted like arrays (inside the jit they arrived as lists of
    tracers and were refused), and shapes that clash are named."""
    x0 = np.asarray(geometry.nominal)
    np.testing.assert_array_equal(hj.workspace_coordinates(x0.tolist()), hj.workspace_coordinates(x0))
    np.testing.assert_array_equal(hj.pose_from_centre([0.0, 0.0, 400.0], 0.0, 0.0, 145.0), x0)
    c, az, el = hj.centre_direction(x0.tolist())
    np.testing.assert_allclose(np.asarray(c), [0.0, 0.0, 400.0])
    with pytest.raises(ValueError, match="do not broadcast"):
        hj.pose_from_centre(np.zeros((4, 3)), np.zeros(3), 0.0, 145.0)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 6\)"):
        hj.centre_direction(x0[:5])
    with pytest.raises(ValueError, match="stylus_length must be a scalar"):
        hj.pose_from_centre(np.zeros(3), 0.0, 0.0, [145.0, 145.0])


def test_constructors_and_files_name_bad_values(geometry):
    """Text, booleans and complex numbers in a workspace or box, a mechanism named by a
    list and a file name that is not a path reached NumPy's or Python's own errors."""
    from hapjax.mechanisms._base import Box

    for call, match in ((lambda: hj.Workspace(centre="abc"), "Workspace.centre must hold real numbers"),
                        (lambda: hj.Workspace(centre=True), "Workspace.centre must hold numbers"),
                        (lambda: hj.Workspace(centre=(0, 0, 400j)), "Workspace.centre must be real"),
                        (lambda: Box("ab", "cd"), "Box.lower must hold real numbers"),
                        (lambda: hj.default_geometry(["stylus"]), "named by text"),
                        (lambda: hj.save_geometry(geometry, None), "file name must be text or a path")):
        with pytest.raises(ValueError, match=match):
            call()
    assert hj.Workspace(centre=[0, 0, 400]).centre == (0.0, 0.0, 400.0)


def test_theorem_distance_names_clashing_batches(geometry):
    with pytest.raises(ValueError, match=r"do not broadcast: x \(4,\), nominal \(3,\)"):
        hj.theorem_distance(np.zeros((4, 6)), np.zeros((3, 6)))


def test_theorem_distance_takes_the_mechanism_whose_poses_it_measures():
    """A Gough-Stewart pose is six numbers, like the stylus's (p, q), but mixes mm and rad:
    with its mechanism the distance is its metric (10 deg of roll: 0.17 "mm" read as a stylus)."""
    gs = hj.default_geometry("gough_stewart")
    x = jnp.asarray(gs.nominal).at[3].add(np.deg2rad(10.0))
    want = float(gs.distance(x, gs.nominal))
    assert want > 10.0 and float(hj.theorem_distance(x, gs.nominal)) < 1.0  # the stylus reading
    np.testing.assert_allclose(hj.theorem_distance(x, gs.nominal, gs), want, rtol=1e-12)
    noms = jnp.stack([jnp.asarray(gs.nominal), x])
    idx, r = hj.nearest_nominal(jnp.stack([x, jnp.asarray(gs.nominal)]), noms, gs)
    np.testing.assert_array_equal(idx, [1, 0])
    np.testing.assert_allclose(r, 0.0, atol=1e-9)
    delta = hj.default_geometry("delta")
    y = jnp.asarray(delta.nominal) + jnp.array([3.0, 4.0, 0.0])
    np.testing.assert_allclose(hj.theorem_distance(y, delta.nominal, delta), 5.0, rtol=1e-12)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        hj.nearest_nominal(x, noms, delta)
    g = hj.default_geometry()
    z = jnp.asarray(g.nominal) + 1.0
    np.testing.assert_allclose(hj.theorem_distance(z, g.nominal, g), hj.theorem_distance(z, g.nominal), rtol=1e-15)


def test_stylus_boxes_that_cross_180_degrees_are_refused():
    """Map coordinates take azimuths from atan2, in (-180, 180]: a box that crosses ±180 deg
    (the default box of a nominal at 170 deg is 140..200) put a third of a map's samples
    outside it, clipped into its first cell. Such boxes are refused; every box within
    [-180, 180] still works, whatever the geometry's nominal."""
    from hapjax.design import _placement as pl

    g = hj.hexagonal_geometry(nominal_azimuth_deg=170.0)
    for make in (lambda ws: hj.MapSpec(workspace=ws).for_mechanism(g), lambda ws: pl.check_workspace(ws, g),
                 lambda ws: pl.check_workspace(ws, g.stylus_length)):
        with pytest.raises(ValueError, match=r"crosses \+-180"):
            make(g.default_workspace())
        for ws in (hj.Workspace(azimuth_deg=(140.0, 180.0)), hj.Workspace(azimuth_deg=(-180.0, 180.0)),
                   hj.default_workspace()):
            make(ws)  # accepted
    with pytest.raises(ValueError, match=r"crosses \+-180"):  # a ball about a nominal at 178 deg
        hj.run_map(hj.MapSpec(kind="ball", r=6.0, samples=400, bins=2),
                   hj.hexagonal_geometry(nominal_azimuth_deg=178.0))
    # Inside the range, the cells fill evenly, also for a ball about another nominal than the geometry's.
    st = hj.run_map(hj.MapSpec(samples=4000, axes=("azimuth",), bins=8,
                               workspace=hj.Workspace(centre=(0.0, 0.0, 400.0), azimuth_deg=(140.0, 180.0))), g)
    count = np.asarray(st["count"])
    assert count.sum() == 4000 and count.min() > 0.5 * count.mean(), count
    other = np.asarray(hj.hexagonal_geometry(nominal_azimuth_deg=-120.0).nominal)[None]
    st = hj.run_map(hj.MapSpec(kind="ball", r=6.0, samples=2000, axes=("azimuth",), bins=4),
                    hj.hexagonal_geometry(nominal_azimuth_deg=120.0), other)
    assert np.asarray(st["count"]).max() < 0.6 * 2000, st["count"]
