"""The 3D crest against mu_grain just above the fit: where the lattice's staircase jumps.

Run from the repository root: ``.venv/bin/python docs/3d/staircase.py`` (about 4 minutes
on 2 cores).  Exact 3D friction CA on the calibration scene, mu_floor = 0.43, 8 seeds
per value (common random numbers); writes ``docs/3d/staircase.json``.
"""
import json
import os

from calibrate.judge import crest_at, default_scene
from jaxca import Friction

MU_GRAIN = [0.50, 0.52, 0.54, 0.56, 0.60, 0.65]


def main():
    ev = crest_at(Friction(mu_grain=MU_GRAIN, mu_floor=0.43), seeds=8, seed=5, scene=default_scene(3),
                  stop_at_edge=True)
    rows = [dict(mu_grain=m, width=float(w), wsem=float(ws), height=float(h), hsem=float(hs))
            for m, w, ws, h, hs in zip(MU_GRAIN, ev["width_mm"], ev["width_sem"], ev["height_mm"], ev["height_sem"])]
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "staircase.json"), "w") as fh:
        json.dump({"mu_floor": 0.43, "seeds": 8, "rows": rows, "wall_s": ev["wall_s"]}, fh, indent=1)
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
