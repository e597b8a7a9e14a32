"""The quick-start example runs at a tiny size and says what it should."""

import importlib.util
import pathlib

import hapjax as hj

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quickstart_runs(capsys):
    out = _load("quickstart").main(poses=200)
    assert sum(out["status"].values()) == 200
    assert out["closed_form_max_error_mm"] < 1e-9
    assert out["guaranteed_rate_r6_d1"] == float(hj.bounds.rho(hj.default_geometry(), 6.0, 1.0))
    assert "median_error_mm" in capsys.readouterr().out
