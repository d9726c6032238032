"""The 3D friction rule at the paper's measured mu and at the 3D fit, against 2D and the experiment.

Run from the repository root after the 3D fit (``python -m calibrate fit --dim 3 --out docs/3d/fit``):
``.venv/bin/python docs/3d/friction.py`` (about 8 minutes on 2 cores).
Writes ``docs/3d/friction.json``, ``heap3d_friction.png`` (one settled heap at
the measured mu) and ``profiles_friction.png`` (radial profiles of the 3D
friction heap at the measured and the fitted mu, the 2D friction section,
and the 155 x 30 mm target cone).
"""
import json
import os
import time

from calibrate.judge import default_scene
from jaxca import FRICTION, Friction, metrics, plotting, scenes, simulate
from jaxca.rules import FRICTION3D
from jaxca.paper import CREST_MM, MEASURED_MU, SIM_II_MM

OUT = os.path.dirname(os.path.abspath(__file__))
SEEDS = 64
PAPER_SIM2 = SIM_II_MM  # Table 5, heights read swapped (docs/paper-notes.md section 1)
TARGET = CREST_MM


def crest_row(res, seeds, wall_s):
    c = metrics.crest3d(res.occ)
    d = metrics.diameters_cells(res.occ).mean(axis=0) * 3.5
    return {"shape": list(res.occ.shape[1:]), "grains": int(res.mass0[0]), "seeds": seeds, "steps": res.steps,
            "settled": res.all_settled, "mass_conserved": res.mass_conserved,
            "edge_hit_fraction": float(res.edge_hit.mean()), **c,
            "diameter_by_direction_mm": {f"{22.5 * k:g}": float(v) for k, v in enumerate(d)},
            "error_mm": {"diameter": c["diameter_mm"]["mean"] - TARGET[0], "height": c["height_mm"]["mean"] - TARGET[1]},
            "wall_s": wall_s}


def main():
    scene = default_scene(3)
    rows = {"scene": {"name": scene.name, "shape": list(scene.shape), "grains": int(scene.n_grains)},
            "target_mm": TARGET, "paper_sim2_mm": PAPER_SIM2}
    t = time.perf_counter()
    measured = simulate(scene, FRICTION3D, seeds=SEEDS, seed=11, params={"friction": Friction()}, max_steps=3000,
                        progress=True)
    rows["measured_mu"] = {"mu": MEASURED_MU, **crest_row(measured, SEEDS, time.perf_counter() - t)}
    profiles = [("3D friction, measured mu", *metrics.radial_profile_mm(measured.occ))]
    fit_path = os.path.join(OUT, "fit", "fit.json")
    if os.path.exists(fit_path):
        with open(fit_path) as fh:
            mu = json.load(fh)["mu"]
        t = time.perf_counter()
        fitted = simulate(scene, FRICTION3D, seeds=SEEDS, seed=12, params={"friction": Friction.from_dict(mu)},
                          max_steps=3000, progress=True)
        rows["fitted_mu"] = {"mu": mu, **crest_row(fitted, SEEDS, time.perf_counter() - t)}
        profiles.append((f"3D friction, 3D fit (mu {mu['mu_grain']:.2f} / {mu['mu_floor']:.2f})",
                         *metrics.radial_profile_mm(fitted.occ)))
    r2 = simulate(scenes.cylinder(21, 14, margin=42), FRICTION, seeds=SEEDS, seed=11, max_steps=3000)
    rows["friction2d_measured_mu"] = {"seeds": SEEDS, **metrics.crest(r2.occ)}
    profiles.append(("2D friction, measured mu (section)", *metrics.half_profile_mm(r2.occ)))
    with open(os.path.join(OUT, "friction.json"), "w") as fh:
        json.dump(rows, fh, indent=2)
    plotting.plot_heap3d(measured.occ[0], os.path.join(OUT, "heap3d_friction.png"),
                         title=f"3D friction rule at the measured mu, one heap of {int(measured.mass0[0])} grains")
    plotting.plot_radial_profiles(profiles, os.path.join(OUT, "profiles_friction.png"), target=TARGET,
                                  title="3D friction heaps against the rice crest (155 x 30 mm)")
    for key in ("measured_mu", "fitted_mu"):
        if key in rows:
            m = rows[key]
            print(f"{key}: diameter {m['diameter_mm']['mean']:.1f} +- {m['diameter_mm']['sem']:.2f} mm"
                  f" (anisotropy {m['anisotropy']['mean']:.3f}), height {m['height_mm']['mean']:.2f} +-"
                  f" {m['height_mm']['sem']:.2f} mm, {m['steps']} steps, edge {m['edge_hit_fraction']:.2f},"
                  f" {m['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
