"""The benchmark harnesses run (``--quick``) and report what they claim; no timing is asserted.

``python -m jaxca bench`` times the CA; ``python -m calibrate bench`` the main job end to end.
"""
import json
import math
import os

import pytest

from calibrate.cli import main as calibrate_main
from jaxca.cli import main

pytestmark = pytest.mark.slow  # the quick bench times every case (the slow tier)


def test_bench_quick_json_and_files(tmp_path, capsys):
    assert main(["bench", "--quick", "--json", "--quiet", "--out", str(tmp_path)]) == 0
    rep = json.loads(capsys.readouterr().out)
    names = {c["name"] for c in rep["cases"]}
    assert {"moore/packed/1", "moore/packed/64", "moore/dense/64", "friction/dense/64", "moore3d/dense/8",
            "friction3d/dense/2"} <= names
    for c in rep["cases"]:
        for k in ("cells_per_s", "baseline_cells_per_s", "ratio"):
            assert math.isfinite(c[k]) and c[k] > 0, (c["name"], k)
        assert math.isclose(c["ratio"], c["cells_per_s"] / c["baseline_cells_per_s"])
    for rule in ("moore", "friction", "moore3d", "friction3d"):  # best against best, from the rows themselves
        b, rows = rep["best"][rule], [c for c in rep["cases"] if c["rule"] == rule]
        assert b["jaxca_cells_per_s"] == max(c["cells_per_s"] for c in rows)
        assert b["numpy_cells_per_s"] == max(c["baseline_cells_per_s"] for c in rows)
        assert math.isclose(b["ratio"], b["jaxca_cells_per_s"] / b["numpy_cells_per_s"])
    r = rep["relaxed"]
    assert r["forward_s"] > 0 and r["gradient_s"] > 0
    for s in rep["needs"]["settling"]:
        assert s["settled"] and s["steps_run"] - s["steps_needed"] <= 2  # stops right after the last move
    d = rep["needs"]["domain"]
    assert not d["runout"]["edge_hit"] and d["runout"]["width_cells_max"] == d["fixed"]["width_cells_max"]
    assert rep["machine"]["jax"] and "main_job" not in rep
    with open(os.path.join(tmp_path, "bench.json")) as fh:
        assert json.load(fh)["cases"] == rep["cases"]
    md = open(os.path.join(tmp_path, "bench.md")).read()
    assert "| moore | packed | 14 x 105 | 64 |" in md and "| moore3d | dense | 14 x 49 x 49 | 8 |" in md
    assert "| friction3d | dense | 14 x 49 x 49 | 2 | 2 |" in md and "Best against best" in md


@pytest.mark.parametrize("cli", [main, calibrate_main], ids=["jaxca", "calibrate"])
def test_bench_help_lists_flags(cli, capsys):
    with pytest.raises(SystemExit) as e:
        cli(["bench", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--quick" in out and "--json" in out and "--out" in out


def test_main_job_bench_quick_json_and_files(tmp_path, capsys):
    """A small fit twice in fresh processes (an empty, then a warm compilation cache): its figures add up."""
    assert calibrate_main(["bench", "--quick", "--json", "--quiet", "--out", str(tmp_path)]) == 0
    rep = json.loads(capsys.readouterr().out)
    j = rep["main_job"]
    assert rep["quick"] and rep["machine"]["jax"] and j["command"].startswith("python -m calibrate fit --small")
    for run in (j, j["warm"]):
        assert run["wall_s"] > run["fit_wall_s"] > 0
        assert math.isclose(run["startup_and_import_s"], run["wall_s"] - run["fit_wall_s"])
        assert 0 < run["first_iteration_s"] <= run["iterations_s"] <= run["fit_wall_s"]
        assert run["iterations"] == 1
    assert j["warm"]["mu"] == j["mu"]
    with open(os.path.join(tmp_path, "main_job.json")) as fh:
        assert json.load(fh)["main_job"] == j
    md = open(os.path.join(tmp_path, "main_job.md")).read()
    assert "Main job (`python -m calibrate fit --small" in md and "Quick run." in md
