"""Regenerate the 3D calibration of docs/calibration.

    .venv/bin/python docs/calibration/run3d.py [PART ...]   # all parts: about 40 minutes on 2 CPU cores

One after the other in one process, so their wall times compare (the main
job runs first and pays the compilation):

* ``main_dynamic``: the main job, ``python -m calibrate fit`` on its defaults
  (the dynamic coefficients, the static ones held at the measured mu);
* ``real3d_newton``: ``--fit static``, the 3D Gauss-Newton fit of the static
  coefficients at sigma 0.2 from the measured mu;
* ``real3d_grid``, ``real3d_cma``: the gradient-free baselines on the same
  disordered 3D model and target (``--disorder 0.2``);
* ``synthetic3d_060_030``: a target made by the exact disordered 3D CA at
  mu = (0.6, 0.3) on 64 seeds, fitted from the measured mu (``--fit static``);
* ``synthetic3d_dynamic_050_030``: a target made at the dynamic pair (0.5,
  0.3) with the static mu held at the measured ones, fitted by the main job.

* ``profile3d``: the exact crest along mu_grain through the main job's fit
  (mu_floor held), 8 seeds a point: where it leaves the one-cell band,
  against the one-cell range the fit reported;
* ``sigma3d``: the crest near a width of 155 mm at sigma 0.1, 0.2 and 0.3,
  8 seeds a point: does the crest identify sigma?
* ``real2d_newton``: the fast option, ``python -m calibrate fit --dim 2``
  (the same fit on the 2D section of the pipe).

PARTS (default all): ``dynamic``, ``newton``, ``grid``, ``cma``, ``synthetic``, ``synthetic_dynamic``, ``profile``,
``sigma``, ``newton2d``.  Writes
``summary3d.json`` beside them, keeping the entries of parts not rerun.
"""
import json
import os
import sys
import time

import numpy as np

from calibrate.cli import main
from calibrate.fit import SIGMA, as_friction
from calibrate.judge import crest_at, default_scene
from jaxca import Friction

HERE = os.path.dirname(os.path.abspath(__file__))
TRUTH = {"mu_grain": 0.6, "mu_floor": 0.3}


def fit(name, *argv):
    out = os.path.join(HERE, name)
    t = time.perf_counter()
    rc = main(["fit", "--out", out, "--force", "--json", *argv])
    if rc:
        sys.exit(rc)
    with open(os.path.join(out, "fit.json")) as fh:
        d = json.load(fh)
    d["call_wall_s"] = time.perf_counter() - t  # the whole call: scene, compilation, search and validation
    return d


def brief(d):
    return {k: d.get(k) for k in ("mu", "exact", "loss", "wall_s", "call_wall_s", "simulator_calls",
                                  "ensemble_members", "members_to_one_cell", "uncertainty", "stop", "iterations")}


def synthetic(name="synthetic3d_060_030", truth=TRUTH, fitted="static"):
    """A target made by the exact disordered 3D CA at ``truth`` on 64 seeds, fitted (``--fit fitted``) from the
    measured mu: is it recovered within one cell, and do the ranges hold the truth?"""
    ev = crest_at(Friction(**truth, sigma=SIGMA), seeds=64, seed=11, scene=default_scene(3))
    w, h = float(ev["width_mm"][0]), float(ev["height_mm"][0])
    d = fit(name, "--fit", fitted, "--target-width-mm", str(w), "--target-height-mm", str(h))
    rng, err = d["uncertainty"], d["exact"]["error_mm"]
    return dict(brief(d), truth=truth, target=[w, h],
                target_sem=[float(ev["width_sem"][0]), float(ev["height_sem"][0])],
                within_one_cell=bool(abs(err["width"]) <= 3.5 and abs(err["height"]) <= 3.5),
                range_holds_truth={n: bool(rng[n]["low"] is not None and rng[n]["low"] <= v <= rng[n]["high"])
                                   for n, v in truth.items()})


def profile():
    with open(os.path.join(HERE, "real3d_newton", "fit.json")) as fh:
        d = json.load(fh)
    xs = np.round(np.arange(0.43, 0.5601, 0.01), 3)
    ev = crest_at(as_friction([d["mu"]]).at(0).replace(mu_grain=xs), seeds=8, seed=21, scene=default_scene(3))
    w, h = ev["width_mm"], ev["height_mm"]
    inside = (np.abs(w - 155.0) <= 3.5) & (np.abs(h - 30.0) <= 3.5)
    return {"mu": d["mu"], "mu_grain": xs.tolist(), "seeds": 8, "width_mm": w.tolist(),
            "width_sem": ev["width_sem"].tolist(), "height_mm": h.tolist(), "height_sem": ev["height_sem"].tolist(),
            "within_one_cell": inside.tolist(), "one_cell_range": d["uncertainty"]["mu_grain"], "wall_s": ev["wall_s"]}


def sigma():
    out = {}
    for sig in (0.1, 0.2, 0.3):
        gs = (0.44, 0.48, 0.52)
        ev = crest_at(Friction(mu_grain=gs, sigma=sig), seeds=8, seed=3, scene=default_scene(3))
        out[str(sig)] = {"mu_grain": list(gs), "width_mm": ev["width_mm"].tolist(),
                         "width_sem": ev["width_sem"].tolist(), "height_mm": ev["height_mm"].tolist(),
                         "height_sem": ev["height_sem"].tolist(), "wall_s": ev["wall_s"]}
    return out


PARTS = {
    "dynamic": ("main_dynamic", lambda: brief(fit("main_dynamic"))),
    "newton": ("real3d_newton", lambda: brief(fit("real3d_newton", "--fit", "static"))),
    "grid": ("real3d_grid", lambda: brief(fit("real3d_grid", "--method", "grid", "--disorder", str(SIGMA)))),
    "cma": ("real3d_cma", lambda: brief(fit("real3d_cma", "--method", "cma", "--disorder", str(SIGMA)))),
    "synthetic": ("synthetic3d_060_030", synthetic),
    "synthetic_dynamic": ("synthetic3d_dynamic_050_030", lambda: synthetic(
        "synthetic3d_dynamic_050_030", {"mu_grain_dynamic": 0.5, "mu_floor_dynamic": 0.3}, "dynamic")),
    "profile": ("profile3d", profile),
    "sigma": ("sigma3d", sigma),
    "newton2d": ("real2d_newton", lambda: brief(fit("real2d_newton", "--dim", "2", "--fit", "static"))),
}

if __name__ == "__main__":
    parts = sys.argv[1:] or list(PARTS)
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        sys.exit(f"unknown part(s) {unknown}; choose from {list(PARTS)}")
    path = os.path.join(HERE, "summary3d.json")
    summary = {}
    if os.path.exists(path):
        with open(path) as fh:
            summary = json.load(fh)
    for part, (key, _) in PARTS.items():  # fits made earlier and not rerun now: read their record
        saved = os.path.join(HERE, key, "fit.json")
        if part not in parts and part in ("dynamic", "newton", "grid", "cma", "newton2d") and key not in summary \
                and os.path.exists(saved):
            with open(saved) as fh:
                summary[key] = brief(json.load(fh))
    for part in parts:
        key, run = PARTS[part]
        summary[key] = run()
        with open(path, "w") as fh:  # after every part: a killed run keeps what it finished
            json.dump(summary, fh, indent=2)
