"""Bias of the disordered rule's twin against the exact disordered ensemble (issue 16, item 3).

Run from the repository root: ``.venv/bin/python docs/twin/bias.py`` (about 3 minutes on 2 cores).
On the 2D calibration scene, at the 3 x 3 grid of the gradient check
(:data:`calibrate.estimators.gradcheck.GRID_2D`) and sigma in {0.1, 0.2, 0.3}: the twin's soft crest
(``relaxed_friction_run(..., disordered=True)``) after T in {100, 150, 300} steps (the relaxed fit's
horizon is 150), against the exact disordered ensemble's mean crest (64 members, run to rest).
Writes ``bias.json`` and ``bias.md`` here.
"""
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.estimators.gradcheck import GRID_2D
from calibrate.judge import crest_at, default_scene
from jaxca import Friction
from jaxca.twin.friction import relaxed_friction_run
from jaxca.twin.gravity import soft_crest_mm

HERE = os.path.dirname(os.path.abspath(__file__))
SIGMAS = (0.1, 0.2, 0.3)
HORIZONS = (100, 150, 300)
SEEDS = 64


def main():
    scene = default_scene()
    runs = {T: jax.jit(lambda fr, T=T: soft_crest_mm(relaxed_friction_run(scene, fr, T, disordered=True)))
            for T in HORIZONS}
    rows = []
    t0 = time.perf_counter()
    for sigma in SIGMAS:
        pts = [Friction(p["mu_grain"], p["mu_floor"], p["mu_floor"], sigma) for p in GRID_2D]
        ev = crest_at(Friction.stack(pts), seeds=SEEDS, scene=scene)
        for i, (p, fr) in enumerate(zip(GRID_2D, pts)):
            th = jax.tree.map(jnp.float32, fr)
            row = {"sigma": sigma, "point": {k: p[k] for k in ("mu_grain", "mu_floor")},
                   "exact": [float(ev["width_mm"][i]), float(ev["height_mm"][i])],
                   "exact_sem": [float(ev["width_sem"][i]), float(ev["height_sem"][i])],
                   "exact_edge_hit": float(ev["edge_hit"][i]), "twin": {}}
            for T, f in runs.items():
                w, h = (float(v) for v in f(th))
                row["twin"][str(T)] = {"crest": [w, h], "bias": [w - row["exact"][0], h - row["exact"][1]]}
            rows.append(row)
        print(f"sigma {sigma} done, {time.perf_counter() - t0:.0f} s", flush=True)
    out = {"scene": {"name": scene.name, "shape": list(scene.shape)}, "seeds": SEEDS, "rows": rows,
           "wall_s": time.perf_counter() - t0}
    with open(os.path.join(HERE, "bias.json"), "w") as fh:
        json.dump(out, fh, indent=2)
    lines = ["| sigma | (mu_grain, mu_floor) | exact crest mm (sem) | " + " | ".join(f"twin T={T}: crest (bias)"
                                                                          for T in HORIZONS) + " |",
             "|---|---|---|" + "---|" * len(HORIZONS)]
    for r in rows:
        p = r["point"]
        cells = [f"{t['crest'][0]:.1f} x {t['crest'][1]:.1f} ({t['bias'][0]:+.1f}, {t['bias'][1]:+.1f})"
                 for t in r["twin"].values()]
        lines.append(f"| {r['sigma']} | ({p['mu_grain']}, {p['mu_floor']}) | {r['exact'][0]:.1f} x {r['exact'][1]:.1f}"
                     f" ({r['exact_sem'][0]:.1f}, {r['exact_sem'][1]:.1f}) | " + " | ".join(cells) + " |")
    summ = []
    for T in HORIZONS:
        bw = np.array([r["twin"][str(T)]["bias"][0] for r in rows])
        bh = np.array([r["twin"][str(T)]["bias"][1] for r in rows])
        summ.append(f"T = {T}: width bias median {np.median(bw):+.1f} mm, max |bias| {np.abs(bw).max():.1f} mm;"
                    f" height bias median {np.median(bh):+.1f} mm, max |bias| {np.abs(bh).max():.1f} mm")
    with open(os.path.join(HERE, "bias.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n\n" + "\n".join(f"- {s}" for s in summ) + "\n")
    print("\n".join(summ))


if __name__ == "__main__":
    main()
