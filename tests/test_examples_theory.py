"""The Section 3 example runs at a tiny size and its numbers are consistent."""

import importlib.util
import pathlib

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def test_reproduce_paper_runs(capsys):
    spec = importlib.util.spec_from_file_location("reproduce_paper", EXAMPLES / "reproduce_paper.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(samples=512, budget=2048)  # sizes shared with test_bounds' compilations
    assert out["r_star_mm"] <= out["r_star_certified_mm"]
    assert out["K"] <= out["K_certified"]
    assert out["delta_sampled_r6"] <= out["delta_certified_r6"] <= out["delta_analytic_r6"]
    assert out["rho_measured_max_r6"] <= out["rho_analytic_r6"]
    assert "r_star_mm" in capsys.readouterr().out
