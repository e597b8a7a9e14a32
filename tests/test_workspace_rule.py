"""The workspace-wide refresh rule (docs/workspace.md): cell radii bound the metric, cell
constants bound every nominal in the cell, the certificate is never above a sampled
pointwise worst case, and refreshing every K_ws intervals keeps the measured rates within
ρ* along trajectories through the workspace, while a much larger K does not."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapjax as hj
from hapjax import cli
from hapjax.design import _placement as pl
from hapjax.theory import _tracking
from hapjax.theory import _workspace_rule as wr

NAMES = ("stylus", "gough_stewart", "delta")
RULE = wr.RefreshRule()


def _box(m):
    lo, hi = (np.asarray(a, np.float64) for a in pl._box(m.default_workspace()))
    return lo, hi


def _in_cell(key, centre, half, n):
    """``n`` points of the box, corners first."""
    k = centre.size
    corners = centre + half * (2.0 * ((np.arange(2**k)[:, None] >> np.arange(k)) & 1) - 1.0)
    u = np.asarray(jax.random.uniform(key, (n, k), jnp.float64, -1.0, 1.0))
    return np.concatenate([corners, centre + half * u])


@pytest.mark.parametrize("name", NAMES)
def test_workspace_cell_radius_bounds_the_metric(name):
    m = hj.default_geometry(name).astype(jnp.float64)
    lo, hi = _box(m)
    rng = np.random.default_rng(0)
    for trial in range(4):
        centre = lo + rng.uniform(0.2, 0.8, lo.size) * (hi - lo)
        half = rng.uniform(0.01, 0.15, lo.size) * (hi - lo)
        h = float(m.workspace_cell_radius(jnp.asarray(centre), jnp.asarray(half)))
        u = _in_cell(jax.random.key(trial), centre, half, 2000)
        d = np.asarray(m.distance(m.poses_from_coordinates(jnp.asarray(u)), m.poses_from_coordinates(jnp.asarray(centre))))
        assert d.max() <= h * (1 + 1e-12), (name, d.max(), h)
        assert d.max() >= 0.3 * h  # and is not vacuous


def test_lemma_cell_at_zero_width_is_the_papers_rule():
    g = hj.default_geometry().astype(jnp.float64)
    lo, hi = _box(g)
    rng = np.random.default_rng(1)
    coords = lo + rng.uniform(0, 1, (6, lo.size)) * (hi - lo)
    r_cell, r_point, h = wr._stylus_cells(g, jnp.asarray(coords), jnp.zeros_like(jnp.asarray(coords)), 0.5, 1.0)
    poses = g.poses_from_coordinates(jnp.asarray(coords))
    for i in range(len(coords)):
        ref = float(hj.bounds.r_star(g, 0.5, 1.0, nominal=poses[i]))
        assert float(r_point[i]) == pytest.approx(ref, rel=1e-9)
        assert float(r_cell[i]) == pytest.approx(ref, rel=1e-9) and float(h[i]) == 0.0
        rate = wr._lemma_rate(jnp.asarray([hj.bounds.sigma_jinv(g, poses[i])]), g.lengths(poses[i])[None, 1:],
                              g.stylus_length, jnp.asarray([3.0]), 1.0)
        assert float(rate[0]) == pytest.approx(float(hj.bounds.rho(g, 3.0, 1.0, nominal=poses[i])), rel=1e-12)


def test_lemma_cells_bound_every_nominal_in_them():
    g = hj.default_geometry().astype(jnp.float64)
    lo, hi = _box(g)
    rng = np.random.default_rng(2)
    for trial in range(5):
        centre = lo + rng.uniform(0.1, 0.9, lo.size) * (hi - lo)
        half = rng.uniform(0.002, 0.05, lo.size) * (hi - lo)
        r_cell, _, _ = wr._stylus_cells(g, jnp.asarray(centre[None]), jnp.asarray(half[None]), 0.5, 1.0)
        u = _in_cell(jax.random.key(10 + trial), centre, half, 200)
        poses = g.poses_from_coordinates(jnp.asarray(u))
        r = np.asarray(hj.bounds.r_star(g, 0.5, 1.0, nominal=poses))
        assert float(r_cell[0]) > 0 and r.min() >= float(r_cell[0]), (trial, r.min(), float(r_cell[0]))


def _pointwise_k(m, poses):
    from hapjax.design import _design

    return np.array([_design.r_star_and_k(m, nominal=np.asarray(x))[1] for x in poses])


@pytest.mark.parametrize("name,budget", [("stylus", 16384), ("delta", 256)])
def test_certificate_is_never_above_a_sampled_or_adversarial_worst_case(name, budget):
    m = hj.default_geometry(name)
    ws = wr.workspace_refresh(m, budget=budget)
    assert 1 <= ws.k_workspace <= ws.k_upper
    # Every final cell certifies its K at nominals sampled in it (corners included) ...
    m64 = m.astype(jnp.float64)
    rng = np.random.default_rng(3)
    for c in rng.choice(ws.cells, size=4, replace=False):
        u = _in_cell(jax.random.key(int(c)), ws.centres[c], ws.half_widths[c], 12 if name == "stylus" else 24)
        k = _pointwise_k(m, np.asarray(m64.poses_from_coordinates(jnp.asarray(u))))
        assert k.min() >= ws.k_cells[c], (c, k.min(), ws.k_cells[c])
    # ... and the workspace-wide K is at most the pointwise K at the box's corners and where it binds.
    lo, hi = _box(m)
    corners = _in_cell(jax.random.key(0), 0.5 * (lo + hi), 0.5 * (hi - lo), 0)
    poses = np.asarray(m64.poses_from_coordinates(jnp.asarray(corners)))
    k = _pointwise_k(m, np.concatenate([poses, ws.tightest_pose[None], ws.upper_pose[None]]))
    assert ws.k_workspace <= k.min()
    assert ws.k_upper == _pointwise_k(m, ws.upper_pose[None])[0]


def test_largest_k_matches_a_linear_scan():
    for threshold in (0, 1, 2, 7, 64, 65, 300):
        for known in (-1, 0, min(threshold, 3)):
            for guess in (1, 5, 400):
                calls = []

                def ok(k):
                    calls.append(k)
                    return k <= threshold

                if known > threshold:
                    continue
                assert wr.largest_k(ok, known, guess) == threshold
                assert len(calls) <= 2 * (max(threshold, guess) + 2).bit_length() + 2


def test_projected_minimum_is_the_minimum_over_the_cells_containing_each_pixel():
    rng = np.random.default_rng(4)
    centres = rng.uniform(0, 10, (50, 3))
    half = rng.uniform(0.2, 2.0, (50, 3))
    ws = wr.WorkspaceRefresh(0, 0.0, np.zeros(3), np.zeros(3), 0, np.zeros(3), False, "lemma", 50, 50, centres, half,
                             rng.integers(1, 20, 50), rng.integers(1, 20, 50), np.zeros(50))
    ei, ej = np.linspace(0, 10, 9), np.linspace(0, 10, 7)
    out = wr.projected_minimum(ws, 0, 2, ei, ej)
    for a, u in enumerate(0.5 * (ei[1:] + ei[:-1])):
        for b, v in enumerate(0.5 * (ej[1:] + ej[:-1])):
            inside = (np.abs(centres[:, 0] - u) <= half[:, 0]) & (np.abs(centres[:, 2] - v) <= half[:, 2])
            want = ws.k_cells[inside].min() if inside.any() else np.iinfo(np.int64).max
            assert out[a, b] == want


def test_refreshing_every_k_workspace_keeps_the_rate_and_a_much_larger_k_does_not():
    g = hj.default_geometry()
    ws = wr.workspace_refresh(g, budget=32768)
    assert ws.k_workspace >= 2
    # Trajectories from 16 nominals in the central half of the default workspace, about 20 mm
    # and 17° in excursion, at the speed limit v, counted while they stay in the workspace.
    motion = _tracking.MotionSettings(amplitude=20.0, angle=0.3)
    key = jax.random.key(0)
    ok = wr.tracking_check(g, ws.k_workspace, key, starts=16, per_start=4, duration=0.5, motion=motion)
    assert ok["counted"] > 20_000 and ok["ratio_max"] <= RULE.rho_target, ok
    assert ok["largest_distance_mm"] <= ws.k_workspace * RULE.step * (1 + 1e-6)
    bad = wr.tracking_check(g, 50 * ws.k_workspace, key, starts=16, per_start=4, duration=0.5, motion=motion)
    assert bad["ratio_max"] > RULE.rho_target, bad


def test_k_cert_at_the_nominal_is_at_least_the_lemma_rule():
    g = hj.default_geometry()
    k, kc = wr.k_certified(g, g.nominal, budget=2048)
    assert k == 9 and kc >= k


def test_refresh_rule_refuses_bad_values():
    for kw in ({"v": 0.0}, {"T": -1.0}, {"rho_target": 1.0}, {"d": float("nan")}, {"iters": 0}, {"v": True}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            wr.RefreshRule(**kw)
    with pytest.raises(ValueError, match="route"):
        wr.workspace_refresh(hj.default_geometry("delta"), route="lemma")
    with pytest.raises(ValueError, match="budget"):
        wr.workspace_refresh(hj.default_geometry("delta"), budget=4)


def test_certify_command_writes_its_json(tmp_path, capsys):
    path = tmp_path / "delta.json"
    hj.save_geometry(hj.default_geometry("delta"), path)
    out = tmp_path / "out"
    code = cli.main(["certify", "--geometry", str(path), "--budget", "64", "--cert-grid", "2", "--cert-budget", "512",
                     "--bounds", "z=-210,-190", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    res = json.loads((out / "certify.json").read_text())
    for key in ("K_workspace", "r_star_workspace_mm", "tightest_nominal_pose", "K_at_nominal", "K_cert_at_nominal"):
        assert key in res
    assert isinstance(res["K_workspace"], int) and res["K_workspace"] <= res["K_upper"]
    assert res["workspace"]["lower"][2] == -210 and res["workspace"]["upper"][2] == -190
    assert res["r_star_workspace_mm"] >= res["K_workspace"] * res["rule"]["step_mm"]
    assert len(res["tightest_nominal_pose"]) == 3 and res["K_cert_at_nominal"] >= res["K_at_nominal"]
    assert f"certified workspace-wide K = {res['K_workspace']}" in text
    if res["K_workspace"] > 0:
        assert res["inversions_per_s"] == pytest.approx(1.0 / (res["K_workspace"] * res["rule"]["T_s"]))
    assert res["jinv_bytes_float32"] == 4 * 3 * 3


@pytest.mark.parametrize("argv,words", [
    (["--axes", "x"], ["--axes"]),
    (["--axes", "x,q"], ["--axes", "x, y, z"]),
    (["--rho-target", "1.5"], ["--rho-target"]),
    (["--speed-m-s", "0"], ["--speed-m-s"]),
    (["--v", "-5"], ["--v", "-5"]),
    (["--v", "1000", "--speed-m-s", "1"], ["--speed-m-s", "not allowed with", "--v"]),
    (["--bounds", "w=0,1"], ["--bounds", "w"]),
])
def test_certify_refuses_bad_arguments_in_one_line(tmp_path, capsys, argv, words):
    path = tmp_path / "delta.json"
    hj.save_geometry(hj.default_geometry("delta"), path)
    code = cli.main(["certify", "--geometry", str(path), *argv, "--out", str(tmp_path / "o"), "--dry-run"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and all(w in err[0] for w in words), err


def test_certify_takes_the_speed_interval_and_error_as_reproduce_and_track_name_them(tmp_path, capsys):
    """``--v`` (mm/s), ``--T`` (s) and ``--d`` (mm), as in reproduce and track, give the rule
    that ``--speed-m-s``, ``--interval-s`` and ``--d-mm`` give."""
    plans = []
    for argv in (["--speed-m-s", "1.5", "--interval-s", "0.0005", "--d-mm", "2"], ["--v", "1500", "--T", "0.0005", "--d", "2"]):
        assert cli.main(["certify", *argv, "--out", str(tmp_path / "o"), "--dry-run"]) == 0
        plans.append(capsys.readouterr().out)
    assert plans[0] == plans[1] and "v = 1500 mm/s, T = 0.0005 s" in plans[0] and "d = 2 mm" in plans[0]
    # d does not follow the speed (reproduce and track take d = 2 v T): the plan says so.
    assert "(as given; 2 v T = 1.5 mm)" in plans[0]
    assert cli.main(["certify", "--out", str(tmp_path / "o"), "--dry-run"]) == 0
    assert "as given" not in capsys.readouterr().out  # 2 v T = 1 mm at the defaults


def test_certify_says_plainly_when_nothing_is_certified(tmp_path, capsys):
    path = tmp_path / "gs.json"
    hj.save_geometry(hj.default_geometry("gough_stewart"), path)
    out = tmp_path / "out"
    # Two cells per axis of the default box are tens of mm in metric radius: nothing holds everywhere.
    code = cli.main(["certify", "--geometry", str(path), "--budget", "64", "--cert-grid", "1", "--cert-budget", "64",
                     "--out", str(out)])
    text = capsys.readouterr().out
    res = json.loads((out / "certify.json").read_text())
    assert code == 0 and res["K_workspace"] == 0 and res["K_upper"] > 0 and res["inversions_per_s"] is None
    # The rule at the nominal is the generic Lipschitz one here, and says so (K alone read as the Lemmas').
    assert res["rule_at_nominal"] == "generic Lipschitz" and "the generic Lipschitz rule" in text
    assert "no interval is certified at every nominal" in text and "--bounds" in text


def test_tracking_check_names_bad_counts_and_durations():
    """starts=0 raised ZeroDivisionError and a negative duration ran silently."""
    g = hj.default_geometry()
    for kw, match in ((dict(starts=0), "starts must be a positive integer"),
                      (dict(duration=-1.0), "duration must be a finite positive"),
                      (dict(duration=float("nan")), "duration must be a finite positive"),
                      (dict(per_start=1.5), "per_start must be a positive integer")):
        with pytest.raises(ValueError, match=match):
            wr.tracking_check(g, 2, jax.random.key(0), **kw)
    with pytest.raises(ValueError, match="key must be a jax.random key"):
        wr.tracking_check(g, 2, 0)
