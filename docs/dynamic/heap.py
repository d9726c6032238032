"""The poured heap: the hourglass's flank angle against the static and the dynamic grain-grain coefficient (2D).

The hourglass (Figs. 2 and 3; ``jaxca.scenes.hourglass``) pours its grains through the neck into the
chamber; the heap they leave is measured by ``jaxca.metrics.flank_angle_deg`` (a least-squares fit of the
column heights against the distance from the heap's centre).  For each chamber width (and, at one width, with the main job's friction disorder), every pair of
(mu_grain, mu_grain_dynamic) runs in one compiled ensemble on the same keys; mu_floor and mu_wall stay
at 0.43 (Table 4; the paper gives no wall value), static and dynamic alike.  Writes ``heap.json`` and
``heap.png`` beside this script.

    .venv/bin/python docs/dynamic/heap.py            # several minutes on 2 cores
"""
import json
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

from jaxca import FRICTION, Friction, metrics, scenes, simulate
from jaxca.engine import ensemble_keys
from jaxca.plotting import plt
from jaxca.rules import with_disorder, with_dynamic

HERE = os.path.dirname(os.path.abspath(__file__))
STATIC = (0.5, 0.7, 0.9, 1.1)
RATIO = (1.0, 0.7, 0.5, 0.3)  # mu_grain_dynamic / mu_grain
WIDTHS = (45, 61, 81)
SEEDS = 32
CASES = tuple((w, 0.0) for w in WIDTHS) + ((61, 0.2),)
"""(chamber width, friction disorder sigma): the paper's rule at three widths, and the disordered rule (the main
job's sigma) at one."""


def run():
    out = {"static": list(STATIC), "ratio": list(RATIO), "widths": list(WIDTHS), "seeds": SEEDS, "cases": []}
    g, r = (a.ravel() for a in np.meshgrid(STATIC, RATIO, indexing="ij"))
    k = g.size
    for width, sigma in CASES:
        rule = with_dynamic(with_disorder(FRICTION) if sigma else FRICTION)
        scene = scenes.hourglass(chamber_width=width)
        t = time.perf_counter()
        fr = Friction(mu_grain=np.repeat(g, SEEDS), mu_grain_dynamic=np.repeat(g * r, SEEDS), sigma=sigma)
        res = simulate(scene, rule, keys=jnp.tile(ensemble_keys(0, SEEDS), k), params={"friction": fr},
                       max_steps=4000, progress=True)
        region = metrics.crop(res.occ, scene.region)
        ang = metrics.flank_angle_deg(region).reshape(k, SEEDS)
        touches = region[..., 0, :][..., [0, -1]].any(axis=-1).reshape(k, SEEDS)  # the heap reaches a wall
        case = {"chamber_width": width, "sigma": sigma, "wall_s": time.perf_counter() - t, "settled": bool(res.all_settled),
                "angle_deg": ang.mean(1).reshape(len(STATIC), len(RATIO)).tolist(),
                "angle_sem": (ang.std(1, ddof=1) / np.sqrt(SEEDS)).reshape(len(STATIC), len(RATIO)).tolist(),
                "wall_touched_fraction": touches.mean(1).reshape(len(STATIC), len(RATIO)).tolist()}
        out["cases"].append(case)
        print(f"chamber {width}, sigma {sigma}: {case['wall_s']:.0f} s, settled {case['settled']}", file=sys.stderr,
              flush=True)
    return out


def plot(out, path):
    fig, axes = plt.subplots(1, len(out["cases"]), figsize=(4.2 * len(out["cases"]), 3.6), constrained_layout=True,
                             sharey=True)
    for ax, case in zip(np.atleast_1d(axes), out["cases"]):
        a, s = np.asarray(case["angle_deg"]), np.asarray(case["angle_sem"])
        for j, ratio in enumerate(out["ratio"]):
            ax.errorbar(out["static"], a[:, j], yerr=2 * s[:, j], fmt="o-", ms=3, capsize=2,
                        label=f"mu_grain_dynamic = {ratio:g} mu_grain")
        ax.plot(out["static"], np.degrees(np.arctan(out["static"])), "k:", lw=1, label="atan(mu_grain)")
        ax.axhspan(35, 44, color="0.9", label="rice's angle of repose, 35-44 deg")
        ax.set_title(f"chamber {case['chamber_width']} cells, sigma {case['sigma']:g}", fontsize=9)
        ax.set_xlabel("mu_grain (static)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("flank angle of the poured heap (deg)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    out = run()
    with open(os.path.join(HERE, "heap.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    plot(out, os.path.join(HERE, "heap.png"))
