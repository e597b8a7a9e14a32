"""The design-study example runs at its small size and its table is consistent."""

import importlib.util
import math
import pathlib

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def test_design_study_runs(capsys):
    spec = importlib.util.spec_from_file_location("design_study", EXAMPLES / "design_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = module.main(small=True, counts=(1, 2))
    assert {r["study"] for r in rows} == {"placement", "geometry"}
    for r in rows:
        assert all(math.isfinite(r[c]) for c in ("worst σ(E)", "p99 σ(E)", "worst ρ̂", "median ρ̂"))
        assert r["p99 σ(E)"] <= r["worst σ(E)"] and 0.0 <= r["ρ̂ ≤ 0.5"] <= 1.0
    assert "optimised base points" in capsys.readouterr().out
