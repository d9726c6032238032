"""The 3D gravity-only baseline (the 3D analogue of Sim I) against 2D and the experiment.

Run from the repository root: ``.venv/bin/python docs/3d/run.py`` (about 75 s on 2 cores).
Writes ``docs/3d/results.json``, ``heap3d.png`` (one settled heap) and
``profiles.png`` (2D and 3D profiles against the 155 x 30 mm target cone).
"""
import json
import os
import time


from jaxca import FRICTION, MOORE, metrics, plotting, scenes, simulate
from jaxca.paper import CREST_MM
from jaxca.rules import MOORE3D

OUT = os.path.dirname(os.path.abspath(__file__))
SEEDS = 256


def main():
    rows = {}
    t = time.perf_counter()
    r3 = simulate(scenes.cylinder3d(), MOORE3D, seeds=SEEDS, seed=0, max_steps=2000)
    c3 = metrics.crest3d(r3.occ)
    d3 = metrics.diameters_cells(r3.occ).mean(axis=0) * 3.5
    rows["moore3d"] = {"scene": "cylinder3d", "shape": list(r3.occ.shape[1:]), "grains": int(r3.mass0[0]),
                       "seeds": SEEDS, "steps": r3.steps, "settled": r3.all_settled,
                       "mass_conserved": r3.mass_conserved, "edge_hit": bool(r3.edge_hit.any()), **c3,
                       "diameter_by_direction_mm": {f"{22.5 * k:g}": float(v) for k, v in enumerate(d3)},
                       "wall_s": time.perf_counter() - t}
    r2 = simulate(scenes.cylinder(21, 14), MOORE, seeds=SEEDS, seed=0)
    r2f = simulate(scenes.cylinder(21, 14, margin=42), FRICTION, seeds=SEEDS, seed=0, max_steps=3000)
    for name, r in (("moore2d", r2), ("friction2d_measured_mu", r2f)):
        rows[name] = {"seeds": SEEDS, **metrics.crest(r.occ), "settled": r.all_settled}
    with open(os.path.join(OUT, "results.json"), "w") as fh:
        json.dump(rows, fh, indent=2)
    plotting.plot_heap3d(r3.occ[0], os.path.join(OUT, "heap3d.png"),
                         title=f"3D Moore rule, one settled heap of {int(r3.mass0[0])} grains")
    profiles = [("3D Moore (radial, 256 seeds)", *metrics.radial_profile_mm(r3.occ)),
                ("2D Moore, Sim I (256 seeds)", *metrics.half_profile_mm(r2.occ)),
                ("2D friction, measured mu (256 seeds)", *metrics.half_profile_mm(r2f.occ))]
    plotting.plot_radial_profiles(profiles, os.path.join(OUT, "profiles.png"), target=CREST_MM,
                                  title="heap profiles against the rice crest")
    m = rows["moore3d"]
    print(f"3D Moore: diameter {m['diameter_mm']['mean']:.1f} +- {m['diameter_mm']['sem']:.2f} mm "
          f"(anisotropy {m['anisotropy']['mean']:.3f}), height {m['height_mm']['mean']:.1f} +- "
          f"{m['height_mm']['sem']:.2f} mm, {m['steps']} steps, {m['wall_s']:.1f} s")


if __name__ == "__main__":
    main()
