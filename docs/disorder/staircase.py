"""The 2D crest against mu_grain and mu_floor, with and without friction disorder (issue 16, item 2, in 2D).

Run from the repository root: ``.venv/bin/python docs/disorder/staircase.py [--dim 3] [mu_grain] [mu_floor]``
(2D: about 8 minutes per parameter on 2 cores; both by default).  ``--dim 3`` runs the 3D lattice in
steps of 0.025 on the small 3D scene (:func:`calibrate.judge.small_scene`: a 7-cell disc 5 layers high,
185 grains; the calibration pipe's 4,662 grains cost about 5 s per member here) and writes
``staircase3d.json`` and ``staircase3d.png``.  The exact 2D friction CA on the
calibration scene (21 x 14 pipe, 42 free cells each side), one coefficient stepped by 0.01 with the
other at its measured value (Table 4), sigma in {0, 0.1, 0.2, 0.3}, 32 members per value with common
random numbers (the same keys, so the same disorder fields, at every mu).  Writes
``staircase.json`` (a parameter it did not run keeps its earlier entry) and ``staircase.png`` here,
and prints, per sigma, the issue's two criteria: monotone within 2 sem, and no jump between
neighbouring mu larger than 2 sem + 1 cell.
"""
import json
import os
import sys

import numpy as np

from calibrate.judge import crest_at, default_scene, small_scene
from jaxca.lattice import CELL_MM
from jaxca.coefficients import Friction
from jaxca.paper import CREST_MM, MEASURED_MU
from jaxca.plotting import plt  # matplotlib with the Agg backend

HERE = os.path.dirname(os.path.abspath(__file__))
GRIDS = {"mu_grain": np.round(np.arange(0.30, 1.5001, 0.01), 2), "mu_floor": np.round(np.arange(0.10, 1.2001, 0.01), 2)}
GRIDS3 = {"mu_grain": np.round(np.arange(0.20, 1.2001, 0.025), 3),
          "mu_floor": np.round(np.arange(0.10, 1.0001, 0.025), 3)}
SIGMAS = (0.0, 0.1, 0.2, 0.3)
SEEDS = 32


def criteria(mean, sem):
    """Worst excess over the two criteria (> 0: broken), for a quantity that should fall as mu rises."""
    tol = 2 * np.hypot(sem[1:], sem[:-1])
    return {"worst_rise_over_2sem_mm": float((np.diff(mean) - tol).max()),
            "worst_jump_over_2sem_plus_cell_mm": float((-np.diff(mean) - tol - CELL_MM).max()),
            "largest_step_mm": float(np.abs(np.diff(mean)).max())}


def sweep(name, scene, grids=GRIDS):
    grid = grids[name]
    runs = []
    for s in SIGMAS:
        ev = crest_at(Friction(sigma=s).replace(**{name: grid}), seeds=SEEDS, seed=0, scene=scene, progress=True)
        run = {"sigma": s, "width_mm": ev["width_mm"].tolist(), "width_sem": ev["width_sem"].tolist(),
               "height_mm": ev["height_mm"].tolist(), "height_sem": ev["height_sem"].tolist(),
               "edge_hit": ev["edge_hit"].tolist(), "settled": ev["settled"].tolist(), "wall_s": ev["wall_s"],
               "width_criteria": criteria(ev["width_mm"], ev["width_sem"])}
        runs.append(run)
        print(f"{name}, sigma {s}: {run['width_criteria']}, edge {max(run['edge_hit']):.2f},"
              f" settled {min(run['settled']):.2f}, {ev['wall_s']:.0f} s", file=sys.stderr, flush=True)
    return {"values": grid.tolist(), "fixed": {k: v for k, v in MEASURED_MU.items() if k != name}, "runs": runs}


def plot(out, path):
    names = [n for n in GRIDS if n in out["sweeps"]]
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 3.8 * len(names)), constrained_layout=True, squeeze=False)
    for row, name in zip(axes, names):
        sw = out["sweeps"][name]
        x = np.asarray(sw["values"])
        for run in sw["runs"]:
            for ax, q in zip(row, ("width", "height")):
                m, e = np.asarray(run[f"{q}_mm"]), np.asarray(run[f"{q}_sem"])
                ax.plot(x, m, lw=1.2, label=f"sigma {run['sigma']:g}")
                ax.fill_between(x, m - 2 * e, m + 2 * e, alpha=0.25)
        for ax, q, t in zip(row, ("width", "height"), CREST_MM):
            ax.axhline(t, color="k", ls="--", lw=0.8, label="experiment (Table 3)")
            fixed = ", ".join(f"{k} {v:g}" for k, v in sw["fixed"].items() if k != "mu_wall")
            ax.set_xlabel(f"{name} ({fixed})")
            ax.set_ylabel(f"crest {q} (mm)")
        row[0].legend(fontsize=8)
    fig.suptitle(f"{out.get('dim', 2)}D crest ({out['scene']}), {out['seeds']} members per point, bands 2 sem:"
                 " friction disorder against the staircase")
    fig.savefig(path, dpi=110)


def main(names, dim=2):
    scene = default_scene(2) if dim == 2 else small_scene(3)
    stem = os.path.join(HERE, "staircase" if dim == 2 else "staircase3d")
    path = stem + ".json"
    out = {"scene": list(scene.shape), "seeds": SEEDS, "sweeps": {}, "dim": dim}
    if os.path.exists(path):
        with open(path) as fh:
            out["sweeps"].update(json.load(fh).get("sweeps", {}))
    for name in names:
        out["sweeps"][name] = sweep(name, scene, GRIDS if dim == 2 else GRIDS3)
        with open(path, "w") as fh:
            json.dump(out, fh, indent=1)
    plot(out, stem + ".png")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="staircase.py", description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, choices=(2, 3), default=2)
    ap.add_argument("names", nargs="*", metavar="PARAMETER", help="mu_grain and/or mu_floor (default: both)")
    a = ap.parse_args()
    for n in a.names:
        if n not in GRIDS:
            ap.error(f"unknown parameter {n!r}; choose from {sorted(GRIDS)}")
    main(a.names or list(GRIDS), a.dim)
