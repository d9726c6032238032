"""The stability suite, one test per case (quick sizes), and the report's quick mode."""
import json

import pytest

from calibrate import stability

pytestmark = pytest.mark.slow  # long runs of every stiff and extreme case (the slow tier)

# Cases known to fail, with what was measured: on record as strict xfails, so a fix that makes one pass is
# flagged (then move it out of here).
KNOWN_FAILING = {
    "friction disorder sigma = 3 (the widest accepted): finite, mass exact, settled":
        "sigma 3 (MAX_SIGMA), measured: 2 of 8 members (25 %) of the small 2D scene settle in 3000 steps"
        " (seed 1; the rest cycle between nearly frictionless sites, 2 of 8 reach the domain edge). The full"
        " case's 3D part: 4 of 4 settle, all at the domain edge. docs/friction-model.md section 11",
}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_FAILING[n])) if n in KNOWN_FAILING else n
    for n in stability.CASES])
def test_stability_case(name):
    ok, detail = stability.CASES[name](True)
    assert ok, detail


def test_report_quick_runs_and_writes_everything(tmp_path):
    from calibrate.cli import main

    assert main(["report", "--quick", "--quiet", "--out", str(tmp_path), "--json"]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert {"exact", "relaxed", "score", "calibration", "stability", "machine"} <= set(rep)
    assert all(r["ok"] != (r["case"] in KNOWN_FAILING) for r in rep["stability"]), rep["stability"]
    sems = [r["width_sem"] for r in rep["exact"]]
    assert sems[-1] <= sems[0] + 1e-9  # more seeds, no larger error
    for c in rep["calibration"].values():
        assert "skipped" in c or len(c["error_mm"]) == len(c["wall_s"]) > 0
    assert (tmp_path / "error_vs_runtime.png").stat().st_size > 20_000
    assert "Stability suite" in (tmp_path / "report.md").read_text()
