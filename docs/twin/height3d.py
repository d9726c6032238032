"""The 3D twin's crest derivatives at the four points of the 3D gradient check, against its exact reference.

Run from the repository root: ``.venv/bin/python docs/twin/height3d.py [--label NAME] [--out FILE.json]``
(about 160 s on 2 cores: one compilation, four gradients), or ``... height3d.py --exact`` (about 25 s)
for where the exact height moves: 64 exact members to rest at mu_grain 0.4, 0.48 and 0.6 (mu_floor 0.43),
their heights, the columns left at the highest, and the centre column's mean count and top-grain vacancy.
On ``calibrate.judge.small_scene(3)`` (5 x 21 x 21, 185 grains) at sigma 0.2, the ``twin`` estimator of the gradient check
(:func:`calibrate.estimators.relaxed.relaxed_gradient`, 150 steps of the disordered twin) at each point
of :data:`calibrate.estimators.gradcheck.POINTS_3D`: dW/dmu_grain and dH/dmu_grain (mm per unit), the
twin's crest and its centre column's expected count, next to the exact CRN finite differences stored in
``docs/gradcheck/gradcheck_3d.json`` (512 members; not recomputed here).  ``--out`` writes the rows as
JSON; docs/relaxation.md section 11 has the table before and after the side-resolved step thrust.
"""
import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.estimators.gradcheck import POINTS_3D
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.judge import SIGMA, small_scene
from jaxca import Friction
from jaxca.twin.friction import relaxed_friction_run

HERE = os.path.dirname(os.path.abspath(__file__))
REFERENCE = os.path.join(HERE, "..", "gradcheck", "gradcheck_3d.json")
STEPS = 150


def exact_reference():
    """``{(mu_grain, mu_floor, quantity): (fd, sem)}`` of d/dmu_grain from the stored 3D gradient check."""
    with open(REFERENCE) as fh:
        rows = json.load(fh)["rows"]
    return {(r["point"]["mu_grain"], r["point"]["mu_floor"], r["quantity"]): (r["fd"], r["sem"])
            for r in rows if r["coefficient"] == "mu_grain"}


def exact_columns(scene, seeds=64):
    """The exact ensemble's heights and centre column at rest, at mu_grain 0.4, 0.48 and 0.6 (printed)."""
    from calibrate.judge import rule_for
    from jaxca import metrics, simulate

    c = tuple(s // 2 for s in scene.init.shape[1:])
    for g in (0.4, 0.48, 0.6):
        r = simulate(scene, rule_for(scene, True), seeds=seeds, seed=0, max_steps=3000,
                     params={"friction": Friction(g, 0.43, 0.43, SIGMA)})
        occ = np.asarray(r.occ)
        h = metrics.column_heights3d(occ)
        top = h.max(axis=(1, 2))
        at_top = (h == top[:, None, None]).sum(axis=(1, 2))
        print(f"mu_grain {g}: settled {r.settled.mean():.2f} in {r.steps} steps; heights (cells) {np.bincount(top)};"
              f" columns at the highest {at_top.mean():.2f}; centre column {occ[:, :, c[0], c[1]].sum(1).mean():.2f};"
              f" its layer 2 vacant in {(~occ[:, 2, c[0], c[1]]).mean():.0%}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--label", default="twin")
    ap.add_argument("--out", default=None)
    ap.add_argument("--exact", action="store_true")
    args = ap.parse_args()
    scene = small_scene(3)
    if args.exact:
        return exact_columns(scene)
    ref = exact_reference()
    run = jax.jit(lambda f: relaxed_friction_run(scene, f, STEPS, disordered=True))
    c = tuple(s // 2 for s in scene.init.shape[1:])
    rows = []
    t0 = time.time()
    for pt in POINTS_3D:
        g, fl = pt["mu_grain"], pt["mu_floor"]
        fr = Friction(mu_grain=g, mu_floor=fl, mu_wall=fl, sigma=SIGMA)
        r = relaxed_gradient(scene, fr, steps=STEPS)
        p = np.asarray(run(jax.tree.map(jnp.float32, fr)))
        dw, dh = r["dcrest"]["mu_grain"]
        rows.append({"mu_grain": g, "mu_floor": fl, "dW": dw, "dH": dh, "width_mm": r["width_mm"],
                     "height_mm": r["height_mm"], "centre_column": float(p[:, c[0], c[1]].sum()),
                     "exact_dW": ref[(g, fl, "width")], "exact_dH": ref[(g, fl, "height")]})
    print(f"{args.label}: {time.time() - t0:.0f} s")
    print("| point | twin dW | exact dW +- sem | twin dH | exact dH +- sem | twin crest W x H mm | centre column |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| ({r['mu_grain']}, {r['mu_floor']}) | {r['dW']:+.1f}"
              f" | {r['exact_dW'][0]:+.1f} +- {r['exact_dW'][1]:.1f}"
              f" | {r['dH']:+.2f} | {r['exact_dH'][0]:+.1f} +- {r['exact_dH'][1]:.1f} | {r['width_mm']:.2f} x"
              f" {r['height_mm']:.2f} | {r['centre_column']:.3f} |")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"label": args.label, "steps": STEPS, "sigma": SIGMA, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
