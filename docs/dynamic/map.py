"""The 3D crest against the two dynamic coefficients at the measured static ones (0.9 / 0.43), sigma 0.2.

The map behind docs/friction-model.md section 13: the rice pipe (``calibrate.judge.default_scene(3)``),
the exact disordered CA with dynamic friction, every point of a grid of (mu_grain_dynamic,
mu_floor_dynamic) in one compiled ensemble on the same keys (common random numbers).  Writes
``map.json`` and ``map.png`` beside this script.

    .venv/bin/python docs/dynamic/map.py            # about 10 minutes on 2 cores
"""
import json
import os
import sys
import time

import numpy as np

from calibrate.judge import crest_at, default_scene
from jaxca import Friction
from jaxca.paper import CREST_MM
from jaxca.plotting import plt

HERE = os.path.dirname(os.path.abspath(__file__))
GRAIN = np.round(np.arange(0.15, 0.901, 0.05), 3)
FLOOR = np.array([0.05, 0.15, 0.25, 0.35, 0.43])
SEEDS = 4
SIGMA = 0.2


def run():
    g, f = np.meshgrid(GRAIN, FLOOR, indexing="ij")
    t = time.perf_counter()
    ev = crest_at(Friction(mu_grain=0.9, mu_floor=0.43, sigma=SIGMA, mu_grain_dynamic=g.ravel(),
                           mu_floor_dynamic=f.ravel()), seeds=SEEDS, seed=0, scene=default_scene(3),
                  stop_at_edge=True, progress=True)
    shape = g.shape
    out = {"mu_grain": 0.9, "mu_floor": 0.43, "sigma": SIGMA, "seeds": SEEDS,
           "mu_grain_dynamic": GRAIN.tolist(), "mu_floor_dynamic": FLOOR.tolist(), "wall_s": time.perf_counter() - t}
    for k in ("width_mm", "width_sem", "height_mm", "height_sem", "edge_hit", "settled"):
        out[k] = np.asarray(ev[k]).reshape(shape).tolist()
    w, h = np.asarray(out["width_mm"]), np.asarray(out["height_mm"])
    within = (np.abs(w - CREST_MM[0]) <= 3.5) & (np.abs(h - CREST_MM[1]) <= 3.5) & (np.asarray(out["edge_hit"]) == 0)
    out["within_one_cell"] = within.tolist()
    out["closest_mm"] = float(np.min(np.hypot(np.maximum(np.abs(w - CREST_MM[0]) - 3.5, 0),
                                              np.maximum(np.abs(h - CREST_MM[1]) - 3.5, 0))))
    return out


def plot(out, path):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for ax, key, t in zip(axes, ("width_mm", "height_mm"), CREST_MM):
        v = np.asarray(out[key])
        for j, fl in enumerate(out["mu_floor_dynamic"]):
            ax.plot(out["mu_grain_dynamic"], v[:, j], "o-", ms=3, label=f"mu_floor_dynamic {fl:g}")
        ax.axhspan(t - 3.5, t + 3.5, color="0.85", label="target +- one cell")
        ax.set_xlabel("mu_grain_dynamic (static mu_grain 0.9, mu_floor 0.43)")
        ax.set_ylabel(f"3D crest {key.split('_')[0]} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"dynamic friction, rice pipe 3D, sigma {out['sigma']}, {out['seeds']} members a point", fontsize=9)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    out = run()
    with open(os.path.join(HERE, "map.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    plot(out, os.path.join(HERE, "map.png"))
    print(f"within one cell: {int(np.sum(out['within_one_cell']))} of {np.size(out['within_one_cell'])} points;"
          f" closest {out['closest_mm']:.1f} mm beyond a cell; {out['wall_s']:.0f} s", file=sys.stderr)
