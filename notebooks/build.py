"""Write and execute the notebooks (their source lives here; the .ipynb files are committed with outputs).

Run from the repository root: ``.venv/bin/python notebooks/build.py [NAME ...]``.
Each notebook runs on the small sizes (``FULL = False``) in under a minute on 2
cores; ``tests/test_notebooks.py`` executes the committed notebooks the same way.
"""
import os
import shutil
import sys

import nbformat
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))

SETUP = '''FULL = False  # True: the paper's sizes (minutes on 2 cores); False: small sizes that run in seconds
import json
import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # keep XLA's C++ compile-time notices out of the outputs

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from jaxca import CELL_MM, FRICTION, MOORE, NEUMANN, Friction, metrics, scenes, simulate

ROOT = os.path.abspath("..")  # the repository root (notebooks run from notebooks/)
%matplotlib inline'''


def md(text):
    return nbformat.v4.new_markdown_cell(text.strip())


def code(text):
    return nbformat.v4.new_code_cell(text.strip())


NOTEBOOKS = {}

NOTEBOOKS["01_rules"] = [
    md("""
# 01 - The gravity rules: von Neumann (Table 1) and Moore (Table 2)

A grain looks at the cells below it and moves down, or diagonally down, into a
vacant one; ties are broken by random numbers drawn from an explicit key, so one
seed gives one trajectory. Cells are 3.5 mm squares (one rice grain); every axis
below is in mm. This notebook runs the paper's hourglass (Figs. 2 and 3) with both
rules and animates the collapse of the rice pipe (Fig. 9)."""),
    code(SETUP),
    md("""
## The hourglass with both rules

`scenes.hourglass()` is a 45-degree funnel above a closed chamber. `simulate` runs
an ensemble (vmapped over seeds) until every member has settled, or a step cap.
The von Neumann rule has no diagonal moves: grains fall straight down and walk
sideways along the top, so the chamber fills as a flat layer (Fig. 2), and the
walking never stops (the run ends at the cap of 200 steps and reports "not
settled"). The Moore rule adds the diagonal moves and builds a 45-degree heap
(Fig. 3) that settles."""),
    code('''
hg = scenes.hourglass()
seeds = 256 if FULL else 8
runs = {rule.name: simulate(hg, rule, seeds=seeds, seed=0, max_steps=200) for rule in (NEUMANN, MOORE)}
extent = (0, hg.shape[1] * CELL_MM, 0, hg.shape[0] * CELL_MM)
fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
axes[0].imshow(np.where(hg.solid, 0.5, hg.init.astype(float)), origin="lower", cmap="Greys", extent=extent)
axes[0].set_title("start: the funnel full of grains")
for ax, (name, r) in zip(axes[1:], runs.items()):
    ax.imshow(np.where(hg.solid, 0.5, r.occ[0].astype(float)), origin="lower", cmap="Greys", extent=extent)
    c = metrics.crest(metrics.crop(r.occ, hg.region))
    ax.set_title(f"{name}: heap {c['width_mm']['mean']:.0f} x {c['height_mm']['mean']:.0f} mm, {r.steps} steps")
for ax in axes:
    ax.set_xlabel("x (mm)")
axes[0].set_ylabel("height (mm)")
plt.show()
for name, r in runs.items():
    print(f"{name}: mass conserved {r.mass_conserved}, all settled {r.all_settled}")'''),
    md("""
## The collapse of the rice pipe, step by step

`jaxca.engine.trajectory` replays member 0 of an ensemble one step at a time (the
same key and step as `simulate`), and `jaxca.plotting.animate` writes a GIF. The
dashed line is the measured rice crest, 155 mm x 30 mm (Table 3): gravity alone
leaves the heap higher and narrower (the paper's Sim I)."""),
    code('''
from jaxca.engine import trajectory
from jaxca.plotting import animate

pipe = scenes.cylinder(21, 14)
frames = trajectory(pipe, MOORE, seed=0)
gif = "collapse.gif"  # notebooks/build.py copies it to docs/img/ for the README
animate(frames, gif, scene=pipe, title="Moore rule", target=(155, 30))
final = metrics.crest(frames[-1][None])
print(f"{len(frames)} frames; final crest {final['width_mm']['mean']:.1f} x {final['height_mm']['mean']:.1f} mm")
display(Image(filename=gif))'''),
]

NOTEBOOKS["02_friction"] = [
    md("""
# 02 - The friction rule (Section 4): loads, pushes and F = mu N

A grain at rest carries its own weight and what the grains above hand down (N);
half-grains push the grains below outward (H). Where the push a chain of grains
cannot hold exceeds its friction, F = mu N (Eq. 1), the chain slides.
`docs/friction-model.md` derives every assumption. Forces are in grain weights."""),
    code(SETUP),
    md("""
## The force pass on a settled pile

`jaxca.forces.force_pass` computes N and H for one lattice. Below: N as a heatmap,
and H as a heatmap with arrows (arrow length proportional to H), on the heap that
the Moore rule leaves."""),
    code('''
import jax.numpy as jnp
from jaxca.forces import force_pass

pile = simulate(scenes.cylinder(21, 14), MOORE, seeds=1, seed=0).occ[0]
f = force_pass(jnp.asarray(pile), None, 0.9, 0.43)
nz, nx = pile.shape
extent = (0, nx * CELL_MM, 0, nz * CELL_MM)
load = np.where(pile, np.asarray(f.load), np.nan)
push = np.where(np.asarray(f.at_rest), np.asarray(f.pushes[0]), np.nan)
fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), constrained_layout=True)
im = axes[0].imshow(load, origin="lower", extent=extent, cmap="magma")
fig.colorbar(im, ax=axes[0], label="N (grain weights)")
axes[0].set_title(f"vertical load N; the floor carries {float(f.floor.sum()):.0f} of {int(pile.sum())} grains")
lim = np.nanmax(np.abs(push))
im = axes[1].imshow(push, origin="lower", extent=extent, cmap="coolwarm", vmin=-lim, vmax=lim)
fig.colorbar(im, ax=axes[1], label="H (grain weights, + is +x)")
z, x = np.nonzero(np.asarray(f.at_rest))
axes[1].quiver((x + 0.5) * CELL_MM, (z + 0.5) * CELL_MM, np.asarray(f.pushes[0])[z, x], 0 * z, angles="xy",
               scale_units="xy", scale=0.25, width=0.002)
axes[1].set_title("horizontal push H on the grains at rest (arrows point where they are pushed)")
for ax in axes:
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("height (mm)")
    ax.set_xlim(15 * CELL_MM, (nx - 15) * CELL_MM)
plt.show()'''),
    md("""
## The tilt test (Section 3.2)

The paper measured mu from the angle at which rice starts to slide on a tilted
plane. `jaxca.tilt.tilt_angles` tilts a layer of grains on the CA and reports the
angle of the first slide, against atan(mu)."""),
    code('''
from jaxca.tilt import tilt_angles

for mu in (0.43, 0.9):
    out = tilt_angles(FRICTION, Friction(mu_floor=mu), substrate="floor")
    print(f"mu_floor {mu}: onset {out['onset_deg']:.2f} deg, atan(mu) {out['atan_mu_deg']:.2f} deg")'''),
    md("""
## Crest against mu

A sweep is one compiled ensemble: mu is traced, so every value shares the same
compiled run and the same seeds (common random numbers). The lines are the
experiment and the paper's two simulations."""),
    code('''
from jaxca.sweeps import plot_sweeps, sweep

scene = scenes.cylinder(21, 14, margin=42) if FULL else scenes.cylinder(11, 8, margin=24)
seeds = 64 if FULL else 8
results = [sweep(scene, FRICTION, "mu_floor", np.linspace(0.2, 1.0, 5), seeds=seeds),
           sweep(scene, FRICTION, "mu_grain", np.linspace(0.4, 1.4, 5), seeds=seeds)]
path = plot_sweeps(results, "sweeps.png", measured={"mu_grain": 0.9, "mu_floor": 0.43})
display(Image(filename=path))
print(f"{scene.shape} lattice, {seeds} seeds per value" + ("" if FULL else " (small scene: FULL = True for the pipe)"))'''),
    md("""
## The staircase and its removal by friction disorder

With one threshold F = mu N everywhere, the crest width against mu_grain is a staircase: plateaus with no
gradient, separated by jumps. Quenched friction disorder (`FRICTION_DISORDER`, `docs/friction-model.md`
section 11) scales each site's contact mu by a mean-1 log-normal factor of width sigma, and with sigma > 0
the width falls smoothly and monotonically. The sweep below was computed once by `docs/disorder/staircase.py`
(2D calibration scene, steps of 0.01, bands 2 sem; not rerun here), and the printed criteria are its worst
excess over "monotone within 2 sem" and "no jump larger than 2 sem + 1 cell" (negative meets them). Against
mu_floor the width is monotone too, but where the pile runs out (the lowest mu_floor) it falls so steeply
that the jump criterion fails at every sigma."""),
    code('''
import importlib.util
import io

# docs/disorder/staircase.py's own plot function: importing the script runs no sweep.
spec = importlib.util.spec_from_file_location("staircase", os.path.join(ROOT, "docs", "disorder", "staircase.py"))
staircase = importlib.util.module_from_spec(spec)
spec.loader.exec_module(staircase)
with open(os.path.join(ROOT, "docs", "disorder", "staircase.json")) as fh:
    stair = json.load(fh)
staircase.plot(stair, io.BytesIO())  # draws the figure from the JSON (shown here); no file is written
plt.show()
print(f"2D scene {tuple(stair['scene'])}, {stair['seeds']} members per point; width criteria in mm (< 0 meets them):")
for name, sw in stair["sweeps"].items():
    print(f"{name} {sw['values'][0]:g} to {sw['values'][-1]:g}:")
    for run in sw["runs"]:
        c = run["width_criteria"]
        print(f"  sigma {run['sigma']:g}: worst rise over 2 sem {c['worst_rise_over_2sem_mm']:+.1f},"
              f" worst jump over 2 sem + 1 cell {c['worst_jump_over_2sem_plus_cell_mm']:+.1f},"
              f" largest step {c['largest_step_mm']:.1f}")'''),
]

NOTEBOOKS["03_ensembles"] = [
    md("""
# 03 - Ensembles: vmap over seeds and over parameters

The CA is random (ties are broken by coins), so every answer is an ensemble mean
with a standard error. `simulate` vmaps one pure step `(state, key, params) -> state`
over the members; member i always uses `fold_in(key(seed), i)`, whatever the
ensemble size."""),
    code(SETUP),
    code('''
pipe = scenes.cylinder(21, 14)
n = 1024 if FULL else 128
r = simulate(pipe, MOORE, seeds=n, seed=0)
w = metrics.crest_width_cells(r.occ) * CELL_MM
nz, nx = pipe.shape
fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), constrained_layout=True)
im = axes[0].imshow(r.occ.mean(axis=0), origin="lower", extent=(0, nx * CELL_MM, 0, nz * CELL_MM), vmin=0, vmax=1)
fig.colorbar(im, ax=axes[0], label="P(cell occupied)")
axes[0].set_title(f"mean occupancy of {n} runs")
axes[0].set_xlabel("x (mm)")
axes[0].set_ylabel("height (mm)")
axes[1].hist(w, bins=np.arange(w.min() - 3.5, w.max() + 7, 3.5), color="C0")
axes[1].axvline(w.mean(), color="k", label=f"mean {w.mean():.1f} mm")
axes[1].set_xlabel("crest width (mm)")
axes[1].set_ylabel("runs")
axes[1].legend()
plt.show()'''),
    md("""
## Standard error against ensemble size

The first n members of one ensemble are an ensemble of n: the standard error of
the mean width falls as 1/sqrt(n)."""),
    code('''
sizes = [8, 16, 32, 64, 128] + ([256, 512, 1024] if FULL else [])
sem = [w[:k].std(ddof=1) / np.sqrt(k) for k in sizes]
plt.figure(figsize=(5, 3.4))
plt.loglog(sizes, sem, "o-", label="sem of the mean width")
plt.loglog(sizes, sem[0] * np.sqrt(sizes[0] / np.asarray(sizes)), "k--", label="1 / sqrt(n)")
plt.xlabel("ensemble size n")
plt.ylabel("sem (mm)")
plt.legend()
plt.show()'''),
    md("""
## A parameter grid in one compiled run

`jaxca.sweeps.ensemble_crests` runs k parameter sets x s seeds as one ensemble of
k s members: the friction coefficients are traced, so the grid costs one compile."""),
    code('''
from jaxca.sweeps import ensemble_crests

scene = scenes.cylinder(21, 14, margin=42) if FULL else scenes.cylinder(11, 8, margin=24)
g = np.linspace(0.4, 1.2, 3)
fl = np.linspace(0.2, 0.8, 3)
G, F = np.meshgrid(g, fl, indexing="ij")
ev = ensemble_crests(scene, FRICTION, {"friction": Friction(mu_grain=G.ravel(), mu_floor=F.ravel())}, G.size,
                     seeds=32 if FULL else 8)
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
for ax, key in zip(axes, ("width_mm", "height_mm")):
    df, dg = fl[1] - fl[0], g[1] - g[0]  # pixels centred on the grid points
    im = ax.imshow(ev[key].reshape(G.shape), origin="lower", aspect="auto",
                   extent=(fl[0] - df / 2, fl[-1] + df / 2, g[0] - dg / 2, g[-1] + dg / 2))
    fig.colorbar(im, ax=ax, label=f"crest {key.split('_')[0]} (mm)")
    ax.set_xlabel("mu_floor")
    ax.set_ylabel("mu_grain")
plt.show()
print(f"{ev['members']} members in one run, {ev['wall_s']:.1f} s (compile included)")'''),
]

NOTEBOOKS["04_calibration"] = [
    md("""
# 04 - Calibration: dynamic friction, the 3D gradient fit, its uncertainty, and the baselines

The main job (`make run`, `python -m calibrate fit`) holds the static coefficients at the
measured mu (0.9 grain on grain, 0.43 on the floor; Table 4) and fits the **dynamic**
ones, which hold a grain in motion (`docs/friction-model.md` section 13), to the measured
155 x 30 mm crest, on the 3D friction rule with quenched friction disorder (sigma 0.2,
fixed; section 11). `--fit static` fits the static coefficients instead.

The fit is **Gauss-Newton on the exact CA**: each iteration runs the current point and
finite-difference points 0.05 around it in one compiled ensemble with common random
numbers, so the crest and its Jacobian both come from the exact CA. optax clips the step
to the trust region. The fitted point is then judged on the exact CA with fresh seeds,
and its **one-cell range** is the set of coefficients whose linearised crest stays within
one cell of the target, two sem inside (`calibrate/fit/uncertainty.py`)."""),
    code(SETUP),
    md("""
## The two coefficients on the tilted plane

A layer at rest starts to slide at atan(mu_static); a layer already sliding keeps sliding
above atan(mu_dynamic) and stops below it. Between the two angles it shows hysteresis."""),
    code('''
from jaxca.rules import with_dynamic
from jaxca.tilt import tilt_angles

fr = Friction(mu_floor=0.6, mu_floor_dynamic=0.3)
out = tilt_angles(FRICTION, fr)
print(f"onset {out['onset_deg']:.2f} deg (atan 0.6 = {out['atan_mu_deg']:.2f}); stop {out['stop_deg']:.2f} deg"
      f" (atan 0.3 = {out['atan_mu_dynamic_deg']:.2f})")
tilt = scenes.tilt()
between = {"friction": fr, "tilt_deg": 24.0}
rest = simulate(tilt, with_dynamic(FRICTION), seeds=1, params=between, max_steps=4)
going = simulate(tilt, with_dynamic(FRICTION), seeds=1, params=between, max_steps=4, moving=tilt.init)
fig, axes = plt.subplots(1, 3, figsize=(11, 1.8), constrained_layout=True)
for ax, occ, title in zip(axes, (tilt.init, rest.occ[0], going.occ[0]),
                          ("start", "at rest, 4 steps at 24 deg", "set moving, 4 steps at 24 deg")):
    ax.imshow(occ, origin="lower", cmap="Greys", interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_yticks([])
plt.show()'''),
    md("""
## The fit

With `FULL = False` the notebook fits the small 3D scene to a synthetic crest made by the
exact CA at a known dynamic coefficient (static ones held at the measured values), so you
can see whether the range holds the truth; `FULL = True` fits the rice pipe to the
measured 155 x 30 mm (about 5 minutes)."""),
    code('''
from calibrate.judge import crest_at, default_scene, small_scene
from calibrate.fit import SIGMA, as_friction, grid_fit, newton_fit
from calibrate.fit.uncertainty import range_text
from calibrate.plots import plot_fit
from calibrate.targets import EXPERIMENT, Target

if FULL:
    scene, target, truth = default_scene(3), EXPERIMENT, None
else:
    scene = small_scene(3)
    truth = {"mu_grain_dynamic": 0.5}
    made = crest_at(Friction(**truth, sigma=SIGMA), seeds=64, seed=99, scene=scene)
    target = Target(float(made["width_mm"][0]), float(made["height_mm"][0]))
print(f"scene {scene.shape}, {scene.n_grains} grains; target {target.width_mm:.2f} x {target.height_mm:.2f} mm;"
      f" truth {truth}; sigma {SIGMA}")'''),
    code('''
names = ("mu_grain_dynamic", "mu_floor_dynamic")
r = newton_fit(target, names, scene=scene, validate_seeds=64, progress=False)
display(Image(filename=plot_fit(r, target, "fit_newton.png")))
e = r.exact
print(f"newton: mu_grain_dynamic {r.mu['mu_grain_dynamic']:.3f}, mu_floor_dynamic {r.mu['mu_floor_dynamic']:.3f}"
      f" (held: mu_grain {r.mu['mu_grain']}, mu_floor {r.mu['mu_floor']}) after {r.iterations} iterations"
      f" ({r.stop or 'budget used'})")
print(f"exact CA at the fit ({e['seeds']} fresh seeds): {e['width_mm']['mean']:.2f} +- {e['width_mm']['sem']:.2f} x"
      f" {e['height_mm']['mean']:.2f} +- {e['height_mm']['sem']:.2f} mm; error {e['error_mm']['width']:+.2f} /"
      f" {e['error_mm']['height']:+.2f} mm")
print(range_text(r.uncertainty, names))
print(f"{r.members} exact member-runs ({r.members_to_one_cell} until the search crest was within one cell),"
      f" {r.wall_s:.1f} s")'''),
    md("""
## Is the range right? A profile of the exact crest

The range comes from a straight line through the fit. The profile below runs the exact
CA along mu_grain_dynamic around the fit, with the target and one cell marked: where the
measured crest leaves the band is where the range should end. mu_floor_dynamic's range
reaches both bounds of its box: the crest does not move by a cell over it (the base of
the pile does not slide), so it is not identified and is reported at its static value."""),
    code('''
g = r.uncertainty["mu_grain_dynamic"]
if g["low"] is None:  # no value keeps the crest within one cell: profile around the fit instead
    g = dict(g, low=r.mu["mu_grain_dynamic"], high=r.mu["mu_grain_dynamic"])
xs = np.linspace(max(0.05, g["low"] - 0.1), min(0.9, g["high"] + 0.1), 7)
prof = crest_at(as_friction([r.mu]).at(0).replace(mu_grain_dynamic=xs), seeds=32 if FULL else 16, seed=5,
                scene=scene)
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
for ax, q, t in zip(axes, ("width", "height"), (target.width_mm, target.height_mm)):
    ax.errorbar(xs, prof[f"{q}_mm"], yerr=2 * prof[f"{q}_sem"], fmt="o-", ms=3, label="exact CA (+-2 sem)")
    ax.axhspan(t - CELL_MM, t + CELL_MM, color="0.85", label="target +- one cell")
    ax.axvspan(g["low"], g["high"], color="C2", alpha=0.2, label="one-cell range of mu_grain_dynamic")
    if truth:
        ax.axvline(truth["mu_grain_dynamic"], color="k", ls=":", label="true mu_grain_dynamic")
    ax.set_xlabel("mu_grain_dynamic")
    ax.set_ylabel(f"crest {q} (mm)")
    ax.legend(fontsize=7)
plt.show()'''),
    md("""
## Against the gradient-free baseline, on the same target

The grid search runs the same exact disordered CA on the same two coefficients. What
matters is the exact crest error against the exact member-runs each method spent (the
validation not counted)."""),
    code('''
gr = grid_fit(target, names, scene=scene, points=5, rounds=2, seeds=2 if FULL else 8, validate_seeds=64,
              sigma=SIGMA, progress=False)
for name, res in (("newton", r), ("grid", gr)):
    e = res.exact
    print(f"{name:7s} mu_grain_dynamic {res.mu['mu_grain_dynamic']:.3f}: exact error {e['error_mm']['width']:+.2f} /"
          f" {e['error_mm']['height']:+.2f} mm; {res.members - e['seeds']} search member-runs (first within one"
          f" cell after {res.members_to_one_cell}); {res.wall_s:.1f} s")'''),
    md("""
## The rice pipe: no dynamic pair reaches the measured crest

At the measured static coefficients the 3D crest against the two dynamic ones
(`docs/dynamic/run.py map`, 4 members a point) reaches the width, but where the diameter is near 155 mm
its height is 35 mm or more, 5 mm above 30 mm: no pair is within one cell. `docs/friction-model.md`
section 13 measures why, and the main job reports it."""),
    code('''
path = os.path.join(ROOT, "docs", "dynamic", "map.png")
if os.path.exists(path):
    display(Image(filename=path))'''),
]

NOTEBOOKS["05_error_vs_runtime"] = [
    md("""
# 05 - Error against run time: how accurate each answer is, and what it cost

`python -m calibrate report` measures every method on one machine and writes
`docs/report/` (`report.json`, `report.md`, `error_vs_runtime.png`). This notebook
reads the committed full-size report (`FULL = True` reruns the quick version,
about 2 minutes)."""),
    code(SETUP),
    code('''
src = os.path.join(ROOT, "docs", "report")
if FULL:
    from calibrate.report import build_report
    src = "report_quick"
    build_report(src, quick=True, progress=False)
rep = json.load(open(os.path.join(src, "report.json")))
print("measured on:", rep["machine"]["summary"], "| scene", rep["scene"], "| mu", rep["mu"])
display(Image(filename=os.path.join(src, "error_vs_runtime.png")))'''),
    md("""
## How to read the panels

* **Exact CA**: the standard error of the ensemble-mean crest against wall time as
  the ensemble grows; it falls as 1/sqrt(seeds), so halving it costs four times the
  time.
* **Relaxed twin**: its bias against the exact crest (it is a mean-field model, so
  the bias does not shrink with more compute) at each temperature and horizon,
  against the cost of one value-and-gradient.
* **Score-function gradient**: its error against a finite-difference gradient of the
  exact CA, against wall time.
* **Calibration to 155 x 30 mm**: the exact CA's crest error (mm) at each fit
  method's iterates against cumulative wall time; the dashed line is one cell.
  No 2D method gets below about 14 mm.
* **3D calibration** (right column): the 3D fits on the disordered rule (sigma 0.2),
  the main job's Gauss-Newton fit against the grid and CMA-ES baselines on the same
  target, their exact crest error against wall time (top) and against the exact
  member-runs they spent (bottom). Each point is the search's own few-seed exact
  crest; the legend gives the validated error on 64 fresh seeds.

The numbers behind each panel:"""),
    code('''
for row in rep["exact"]:
    print(f"exact  {row['seeds']:5d} seeds: width {row['width_mm']:.2f} +- {row['width_sem']:.2f} mm,"
          f" {row['wall_s']:.2f} s")
for row in rep["relaxed"][:4]:
    print(f"relaxed tau {row['tau']:g}, {row['steps']} steps: width bias {row['bias_width_mm']:+.1f} mm,"
          f" value+gradient {row['grad_s']:.3f} s")
for row in rep["score"]["rows"]:
    print(f"score  {row['seeds']:5d} seeds: rmse vs finite differences {row['rmse_vs_fd']:.3f}, {row['wall_s']:.1f} s")
for name, c in rep.get("calibration3d", {}).items():
    if "skipped" in c:
        print(f"3D {name}: skipped ({c['skipped']})")
        continue
    e = c["exact"]["error_mm"]
    print(f"3D {name:7s}: validated error {e['width']:+.1f} / {e['height']:+.1f} mm, {c['total_wall_s']:.0f} s,"
          f" {c['ensemble_members']} exact member-runs, first within one cell after {c['members_to_one_cell']}")'''),
]

NOTEBOOKS["06_3d"] = [
    md("""
# 06 - Three dimensions: the heap that 2D cannot form

A 2D section keeps its area, so it cannot reach 155 x 30 mm without a flat top; a 3D
heap keeps volume, and a cone of 155 x 30 mm holds the pipe's rice to within 6 %.
The 3D rules run on the same engine, on a cubic lattice of 3.5 mm cells:
`MOORE3D` (gravity) and `FRICTION3D` (the friction rule with the horizontal force as
a 2-vector). `docs/3d/` holds the full-size results."""),
    code(SETUP),
    code('''
from jaxca.plotting import plot_heap3d
from jaxca.rules import FRICTION3D, MOORE3D

scene = scenes.cylinder3d(margin=17) if FULL else scenes.cylinder3d(diameter=9, height=6, margin=8)
seeds = 64 if FULL else 8
heaps = {rule.name: simulate(scene, rule, seeds=seeds, seed=0,
                             params={"friction": Friction(mu_grain=0.5)} if rule is FRICTION3D else None)
         for rule in (MOORE3D, FRICTION3D)}
for name, r in heaps.items():
    c = metrics.crest3d(r.occ)
    print(f"{name:10s} diameter {c['diameter_mm']['mean']:.1f} mm (anisotropy {c['anisotropy']['mean']:.3f}),"
          f" height {c['height_mm']['mean']:.1f} mm, mass conserved {r.mass_conserved}")
display(Image(filename=plot_heap3d(heaps["friction3d"].occ[0], "heap3d.png", title="friction3d, mu_grain 0.5")))'''),
    code('''
profiles = [(f"3D {name}", *metrics.radial_profile_mm(r.occ)) for name, r in heaps.items()]
plt.figure(figsize=(6.4, 3.8))
for label, rr, h in profiles:
    plt.step(rr, h, where="mid", label=label)
plt.plot([0, 77.5], [30, 0], "k--", label="target cone 155 x 30 mm")
plt.xlabel("distance from the axis (mm)")
plt.ylabel("height (mm)")
plt.legend()
plt.show()'''),
    md("""
## 2D against 3D against the experiment (full size, committed results)"""),
    code('''
d3 = os.path.join(ROOT, "docs", "3d")
gravity = json.load(open(os.path.join(d3, "results.json")))
rows = [("experiment (Table 3)", 155.0, 30.0), ("paper Sim I, 2D gravity", 122.5, 49.0),
        ("paper Sim II, 2D friction", 164.5, 38.5),
        ("jaxca 2D Moore", gravity["moore2d"]["width_mm"]["mean"], gravity["moore2d"]["height_mm"]["mean"]),
        ("jaxca 3D Moore", gravity["moore3d"]["diameter_mm"]["mean"], gravity["moore3d"]["height_mm"]["mean"])]
fr = os.path.join(d3, "friction.json")
if os.path.exists(fr):
    friction = json.load(open(fr))
    rows.append(("jaxca 2D friction, measured mu", friction["friction2d_measured_mu"]["width_mm"]["mean"],
                 friction["friction2d_measured_mu"]["height_mm"]["mean"]))
    for key, label in (("measured_mu", "jaxca 3D friction, measured mu"), ("fitted_mu", "jaxca 3D friction, 3D fit")):
        if key in friction:
            rows.append((label, friction[key]["diameter_mm"]["mean"], friction[key]["height_mm"]["mean"]))
cal = os.path.join(ROOT, "docs", "calibration")
fits = [("jaxca 2D friction, 2D fit (relaxed)", os.path.join(cal, "real_relaxed")),
        ("jaxca 3D friction, 3D fit of mu_grain", os.path.join(d3, "fit_mu_grain")),
        ("jaxca 3D, sigma 0.2, Gauss-Newton fit", os.path.join(cal, "real3d_newton")),
        ("jaxca 3D, sigma 0.2, grid fit", os.path.join(cal, "real3d_grid")),
        ("jaxca 3D, sigma 0.2, CMA-ES fit", os.path.join(cal, "real3d_cma"))]
for label, folder in fits:
    if os.path.exists(os.path.join(folder, "fit.json")):
        e = json.load(open(os.path.join(folder, "fit.json")))["exact"]
        rows.append((label, e["width_mm"]["mean"], e["height_mm"]["mean"]))
for label, w, h in rows:
    print(f"{label:38s} {w:6.1f} x {h:5.1f} mm   (error {w - 155:+6.1f} / {h - 30:+5.1f} mm)")
for png in ("profiles_friction.png", "profiles.png"):
    if os.path.exists(os.path.join(d3, png)):
        display(Image(filename=os.path.join(d3, png)))
        break'''),
    md("""
## The 3D gradient fit against the baselines (full size, committed results)

With friction disorder (sigma 0.2) the 3D crest moves smoothly with mu_grain, and the
main job's Gauss-Newton fit reaches the measured crest. The figure is the fit's record
(`docs/calibration/real3d_newton/fit.png`); below it, each method's exact crest error
against the exact member-runs it spent, from `docs/calibration/summary3d.json`
(`docs/calibration/run3d.py`)."""),
    code('''
png = os.path.join(cal, "real3d_newton", "fit.png")
if os.path.exists(png):
    display(Image(filename=png))
summary = os.path.join(cal, "summary3d.json")
if os.path.exists(summary):
    s3 = json.load(open(summary))
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for name in ("real3d_newton", "real3d_grid", "real3d_cma"):
        if name not in s3:
            continue
        d = json.load(open(os.path.join(cal, name, "fit.json")))
        n = len(d["grid"]["names"])
        err = [np.hypot(r[n + 1] - 155.0, r[n + 2] - 30.0) for r in d["trajectory"]]
        ax.semilogy(d["iteration_members"], np.maximum(err, 1e-2), "o-", ms=3,
                    label=f"{d['method']}: validated {np.hypot(*d['exact']['error_mm'].values()):.1f} mm")
    ax.axhline(CELL_MM, color="k", lw=0.8, ls="--", label="one cell")
    ax.set_xlabel("cumulative exact member-runs (search)")
    ax.set_ylabel("exact crest error (mm)")
    ax.legend(fontsize=8)
    plt.show()
    for name, d in s3.items():
        if "mu" not in d or "exact" not in d:  # the profile and sigma entries are not fits
            continue
        u = d.get("uncertainty") or {}
        g = u.get("mu_grain") or {}
        extra = f"; mu_grain one-cell range {g['low']:.3f} to {g['high']:.3f}" if g.get("low") is not None else ""
        print(f"{name:22s} mu_grain {d['mu']['mu_grain']:.3f}, mu_floor {d['mu']['mu_floor']:.3f}{extra}")'''),
]


def build(name, execute=True):
    nb = nbformat.v4.new_notebook()
    nb.cells = NOTEBOOKS[name]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    if execute:
        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": HERE}}).execute()
    path = os.path.join(HERE, f"{name}.ipynb")
    nbformat.write(nb, path)
    if execute and name == "01_rules":
        shutil.copy(os.path.join(HERE, "collapse.gif"), os.path.join(HERE, "..", "docs", "img", "collapse.gif"))
    return path


if __name__ == "__main__":
    for n in sys.argv[1:] or list(NOTEBOOKS):
        print(build(n))
