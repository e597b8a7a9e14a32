"""``hapjax reproduce`` end to end at tiny sizes, and its JSON contract."""

import argparse
import json
import math

import pytest

from hapjax.cli import _reproduce as _cli_reproduce

from hapjax.theory import _reproduce

REQUIRED = ("v_mm_per_s", "T_s", "d_mm", "rho_target", "sigma_J0inv", "r_star_mm", "K_intervals",
            "r_star_certified_mm", "K_certified", "guaranteed_over_measured", "rows")
ROW = ("r_mm", "delta_analytic", "epsilon", "rho_analytic", "delta_sampled", "delta_certified", "rho_certified",
       "rho_empirical_max", "rho_empirical_median", "samples")


def _run(argv):
    parser = argparse.ArgumentParser()
    _cli_reproduce.add_arguments(parser)
    return _cli_reproduce.run(parser.parse_args(argv))


def _no_nan(text):
    def reject(token):
        raise AssertionError(f"JSON contains {token}")

    return json.loads(text, parse_constant=reject)


def test_reproduce_end_to_end(tmp_path, capsys):
    out = tmp_path / "rep"
    # Sizes shared with tests/test_bounds.py, so the compilations are too.
    rc = _run(["--out", str(out), "--samples", "256", "--radii", "1,6", "--cert-budget", "2048",
               "--ascent-samples", "4096", "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "r* =" in printed and "reconstructed default geometry" in printed
    data = _no_nan((out / "reproduce.json").read_text())
    for key in REQUIRED:
        assert key in data, key
    assert data["geometry_is_default"] is True
    assert data["mechanism"] == "stylus" and data["has_lemma_constants"] is True
    assert data["r_star_lipschitz_mm"] <= data["r_star_mm"]  # Lemmas 1 and 2 are sharper than the generic terms
    assert [row["r_mm"] for row in data["rows"]] == [1.0, 6.0]
    for row in data["rows"]:
        for key in ROW:
            assert key in row, key
        assert row["delta_sampled"] <= row["delta_certified"] <= row["delta_analytic"] <= row["delta_lipschitz"]
        assert row["epsilon"] <= row["epsilon_lipschitz"] and row["rho_analytic"] <= row["rho_lipschitz"]
        assert row["rho_empirical_median"] <= row["rho_empirical_max"] <= row["rho_certified"] <= row["rho_analytic"]
        assert row["samples"] > 0
    assert data["r_star_mm"] <= data["r_star_certified_mm"]
    assert data["K_intervals"] == math.floor(data["r_star_mm"] / (data["v_mm_per_s"] * data["T_s"]))
    assert data["K_certified"] >= data["K_intervals"]
    g = data["guaranteed_over_measured"]
    assert g["r_mm"] == data["r_star_mm"]
    assert 1.0 <= g["worst"] <= g["median"]
    assert (out / "figure5.png").stat().st_size > 10_000


def test_defaults_cover_the_paper_table():
    s = _reproduce.ReproduceSettings()
    assert len(s.radii) >= 12 and 6.0 in s.radii and min(s.radii) == 0.5 and max(s.radii) == 40.0
    assert s.initial_error == pytest.approx(1.0)


def test_bad_settings():
    with pytest.raises(ValueError, match="rho_target"):
        _reproduce.ReproduceSettings(rho_target=1.5)
    with pytest.raises(ValueError, match="samples"):
        _reproduce.ReproduceSettings(samples=0)
    with pytest.raises(ValueError, match="radii"):
        _reproduce.ReproduceSettings(radii=(-1.0,))
    with pytest.raises(ValueError, match="unknown sampled setting 'foo'"):  # failed only when the table ran
        _reproduce.ReproduceSettings(sampled=(("foo", 1),))


def test_json_has_no_nan():
    assert _reproduce.to_json({"a": float("nan"), "b": [1.0, float("inf")]}) == {"a": None, "b": [1.0, None]}


def test_no_figure_when_no_rate_is_defined(tmp_path):
    """With an error so large that every rate is undefined (None), the figure is skipped:
    matplotlib's log axes raised 'Data cannot be log-scaled' after the JSON was written."""
    keys = ("rho_analytic", "rho_lipschitz", "rho_certified", "rho_sampled", "rho_empirical_max",
            "rho_empirical_median")
    empty = {"rows": [dict({k: None for k in keys}, r_mm=r) for r in (1.0, 2.0)], "has_lemma_constants": False,
             "r_star_lipschitz_mm": None, "r_star_certified_mm": None, "rho_target": 0.5}
    assert not _reproduce.plottable(empty)
    assert _reproduce.plot_figure5(empty, str(tmp_path / "f.png")) is False
    assert not (tmp_path / "f.png").exists()
    one = dict(empty, rows=[dict(empty["rows"][0], rho_certified=0.3), empty["rows"][1]])
    assert _reproduce.plottable(one)
