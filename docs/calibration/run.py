"""Regenerate the calibration figures and JSON of docs/calibration (issue 4's acceptance runs).

    .venv/bin/python docs/calibration/run.py        # about 20 minutes on 2 CPU cores

Runs, one after the other so their wall times compare:
landscape (exact loss grid), two synthetic recoveries, and the fit to the
measured 155 x 30 mm crest with every method (relaxed, score, grid, cma).
"""
import json
import os
import sys

from calibrate.cli import main
from calibrate.judge import crest_at
from jaxca import Friction

HERE = os.path.dirname(os.path.abspath(__file__))


def fit(name, *argv):
    out = os.path.join(HERE, name)
    rc = main(["fit", "--dim", "2", "--out", out, "--force", "--json", *argv])  # the 2D runs of issue 4 (3D: run3d.py)
    if rc:
        sys.exit(rc)
    with open(os.path.join(out, "fit.json")) as fh:
        return json.load(fh)


def synthetic(mg, mf):
    ev = crest_at(Friction(mu_grain=mg, mu_floor=mf), seeds=256, seed=11)
    return float(ev["width_mm"][0]), float(ev["height_mm"][0])


if __name__ == "__main__":
    assert main(["landscape", "--points", "11", "--seeds", "32", "--out", os.path.join(HERE, "landscape")]) == 0
    summary = {}
    for tag, truth in (("synthetic_070_035", (0.7, 0.35)), ("synthetic_060_025", (0.6, 0.25))):
        w, h = synthetic(*truth)
        r = fit(tag, "--method", "relaxed", "--target-width-mm", str(w), "--target-height-mm", str(h),
                "--start-mu-grain", "0.9",
                "--start-mu-floor", "0.6")
        summary[tag] = {"truth": truth, "target": [w, h], "mu": r["mu"], "exact": r["exact"], "wall_s": r["wall_s"]}
    for method in ("relaxed", "score", "grid", "cma"):
        r = fit(f"real_{method}", "--method", method)
        summary[f"real_{method}"] = {"mu": r["mu"], "exact": r["exact"], "loss": r["loss"], "wall_s": r["wall_s"],
                                     "simulator_calls": r["simulator_calls"],
                                     "ensemble_members": r["ensemble_members"], "loss_history": r["loss_history"]}
    with open(os.path.join(HERE, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
