"""Error against run time, and the stability suite: ``python -m calibrate report [--out DIR] [--quick]``.

Measured on this machine (:func:`jaxca.timing.machine`), each time after a
warm-up call and blocked on its result (:func:`jaxca.timing.timed`):

1. **Exact ensemble**: standard error of crest width and height against the
   number of seeds, and wall time.
2. **Relaxed model**: bias of its crest against the exact-ensemble mean,
   over tau and horizon, against wall time per evaluation and per gradient.
3. **Score-function estimator**: error of d(loss)/d(mu_floor) against exact
   central differences, over seeds, and wall time.
4. **Calibration**: exact-CA crest error (mm, Euclidean over width and
   height) against cumulative wall time, for every method.
5. **Gradient estimators** (from ``calibrate gradcheck``'s JSON, when
   ``--gradcheck DIR`` is given): each estimator's median relative error,
   rms bias and rms standard error against exact CRN finite differences of
   the disordered CA, against its wall time per gradient.

Then the stability suite (:mod:`calibrate.stability`).  Writes
``error_vs_runtime.png``, ``report.json`` and ``report.md`` to ``DIR``.
``--quick`` uses the small 11 x 8 cylinder and tiny sizes (under 2 minutes).
"""
from __future__ import annotations

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.judge import crest_at, default_scene, small_scene
from calibrate.fit import TraceRow, cma_fit, grid_fit, relaxed_fit, score_fit
from jaxca.outputs import prepare_dir, write_atomic, write_json
from calibrate.loss import loss
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.estimators.score import score_gradient
from calibrate.stability import run_suite
from calibrate.targets import EXPERIMENT, Target
from jaxca.twin.gravity import soft_crest_mm
from jaxca.twin.friction import relaxed_friction_run
from jaxca.coefficients import Friction
from jaxca.paper import MEASURED_MU
from jaxca.timing import machine, timed

SMALL = small_scene()

FULL = dict(seeds=(16, 64, 256, 1024, 4096), taus=(1.0, 0.5, 0.3, 0.1, 0.03), horizons=(75, 150, 300),
            score_seeds=(16, 64, 256), score_batches=4, fd_seeds=1024, fit_scale=1.0)
QUICK = dict(seeds=(8, 32), taus=(1.0, 0.1), horizons=(60,), score_seeds=(4, 8), score_batches=2, fd_seeds=32,
             fit_scale=0.0)


def exact_sem(scene, mu, seeds_list, seed=0):
    rows = []
    for n in seeds_list:
        fr = Friction.from_dict(mu)
        ev, wall = timed(lambda: crest_at(fr, seeds=n, seed=seed, scene=scene),  # warm-up: one step compiles
                         warmup=lambda: crest_at(fr, seeds=n, seed=seed, scene=scene, max_steps=1))
        rows.append({"seeds": n, "width_mm": float(ev["width_mm"][0]), "width_sem": float(ev["width_sem"][0]),
                     "height_mm": float(ev["height_mm"][0]), "height_sem": float(ev["height_sem"][0]),
                     "wall_s": wall, "steps": int(ev["steps"])})
    return rows


def relaxed_bias(scene, mu, taus, horizons, exact_ref):
    rows = []
    for T in horizons:
        fwd = jax.jit(lambda fr, tau, T=T: jnp.stack(soft_crest_mm(relaxed_friction_run(scene, fr, T, tau=tau))))
        fr = jax.tree.map(jnp.float32, Friction.from_dict(mu))
        for tau in taus:
            c, t_eval = timed(lambda: fwd(fr, jnp.float32(tau)))
            # The gradient the fits use (shares its compilation with them).
            _, t_grad = timed(lambda: relaxed_gradient(scene, Friction.from_dict(mu), tau=tau, steps=T))
            w, h = (float(v) for v in c)
            rows.append({"tau": tau, "steps": T, "width_mm": w, "height_mm": h,
                         "bias_width_mm": w - exact_ref[0], "bias_height_mm": h - exact_ref[1],
                         "bias_mm": float(np.hypot(w - exact_ref[0], h - exact_ref[1])),
                         "eval_s": t_eval, "grad_s": t_grad})
    return rows


def score_error(scene, mu, seeds_list, batches, fd_seeds, target, tau=0.05, steps=150, h=0.05):
    ev = crest_at(Friction.from_dict(mu).replace(mu_floor=[mu["mu_floor"] - h, mu["mu_floor"] + h]),
                  seeds=fd_seeds, scene=scene)
    fd = float((loss(ev["width_mm"][1], ev["height_mm"][1], target)
                - loss(ev["width_mm"][0], ev["height_mm"][0], target)) / (2 * h))
    rows = []
    for n in seeds_list:
        p = Friction.from_dict(mu)
        g, wall = timed(lambda: [score_gradient(scene, p, tau=tau, target=target, seeds=n, seed=100 + b, steps=steps)
                                 ["grad"]["mu_floor"] for b in range(batches)],
                        warmup=lambda: score_gradient(scene, p, tau=tau, target=target, seeds=n, steps=steps))
        wall /= batches
        g = np.asarray(g)
        rows.append({"seeds": n, "mean": float(g.mean()), "spread": float(g.std(ddof=1)),
                     "rmse_vs_fd": float(np.sqrt(np.mean((g - fd) ** 2))), "wall_s": wall})
    return {"fd": fd, "fd_seeds": fd_seeds, "tau": tau, "rows": rows}


def _rows(d):
    """A fit's JSON record's trajectory as :class:`TraceRow` (the crest its search saw at each iterate)."""
    return [TraceRow.from_flat(row, d["grid"]["names"], l, 0.0) for row, l in zip(d["trajectory"], d["loss_history"])]


def _error_mm(widths, heights, target):
    """Distance of each crest from the target, mm."""
    return np.hypot(np.asarray(widths) - target.width_mm, np.asarray(heights) - target.height_mm)


def _curve(name, d, target, scene, small):
    """Exact crest error against cumulative wall time from a fit's JSON record."""
    rows = _rows(d)
    if name == "score":  # its trajectory holds the stochastic crest: measure the exact one at each iterate
        ev = crest_at(Friction.stack([Friction(**r.mu) for r in rows]), seeds=8 if small else 32, seed=2, scene=scene)
        w, h = ev["width_mm"], ev["height_mm"]
    else:
        w, h = [r.width_mm for r in rows], [r.height_mm for r in rows]
    err = _error_mm(w, h, target)
    return {"wall_s": list(map(float, d["iteration_wall_s"])), "error_mm": err.tolist(),
            "final_error_mm": float(np.hypot(*d["exact"]["error_mm"].values())), "total_wall_s": d["wall_s"],
            "mu": d["mu"], "exact": d["exact"], "simulator_calls": d["simulator_calls"]}


def calibration_curves(scene, target, scale, progress, fits_dir=None):
    """Every method from the measured mu; exact crest error against cumulative wall time.

    With ``fits_dir``, the fits are read from ``fits_dir/real_<method>/fit.json``
    (as written by ``docs/calibration/run.py`` on this machine) instead of
    being run again.
    """
    if fits_dir is not None:
        out = {}
        for name in ("relaxed", "score", "grid", "cma"):
            path = os.path.join(fits_dir, f"real_{name}", "fit.json")
            if not os.path.exists(path):
                out[name] = {"skipped": f"no {path}"}
                continue
            with open(path) as fh:
                out[name] = dict(_curve(name, json.load(fh), target, scene, False), source=path)
        return out

    small = scale == 0.0
    kw = dict(scene=scene, validate_seeds=16 if small else 256, progress=progress)
    runs = {
        "relaxed": lambda: relaxed_fit(target, iters=3 if small else 20, check_seeds=8 if small else 32,
                                         steps=60 if small else 150, **kw),
        "score": lambda: score_fit(target, iters=2 if small else 10, seeds=8 if small else 32,
                                     steps=60 if small else 150, **kw),
        "grid": lambda: grid_fit(target, points=3 if small else 7, rounds=1 if small else 3,
                                   seeds=8 if small else 32, **kw),
        "cma": lambda: cma_fit(target, iters=2 if small else 8, popsize=4 if small else 8,
                                 seeds=8 if small else 32, **kw),
    }
    out = {}
    for name, run in runs.items():
        try:
            r = run()
        except ValueError as e:  # e.g. the optional cma package missing
            out[name] = {"skipped": str(e)}
            continue
        out[name] = _curve(name, r.to_json(), target, scene, small)
    return out


FITS_3D = ("newton", "grid", "cma")
"""The 3D fits the report compares, read from ``DIR/real3d_<method>/fit.json`` (``docs/calibration/run3d.py``)."""


def calibration3d(fits_dir, target):
    """The 3D fits on the disordered model: exact crest error against wall time and against exact member-runs.

    Each iteration's error is the distance of the search's own exact
    ensemble crest (few seeds) from the target; ``final_error_mm`` is the
    validated one.  Without ``fits_dir`` every method is skipped (a 3D fit
    costs minutes; the report does not run them).
    """
    out = {}
    for name in FITS_3D:
        path = os.path.join(fits_dir, f"real3d_{name}", "fit.json") if fits_dir else None
        if path is None or not os.path.exists(path):
            out[name] = {"skipped": f"no {path}" if path else "3D fits are read from --fits DIR"
                         " (docs/calibration/run3d.py writes DIR/real3d_<method>/fit.json)"}
            continue
        with open(path) as fh:
            d = json.load(fh)
        rows = _rows(d)
        out[name] = {"wall_s": list(map(float, d["iteration_wall_s"])), "members": d.get("iteration_members"),
                     "error_mm": _error_mm([r.width_mm for r in rows], [r.height_mm for r in rows], target).tolist(),
                     "final_error_mm": float(np.hypot(*d["exact"]["error_mm"].values())),
                     "total_wall_s": d["wall_s"], "ensemble_members": d["ensemble_members"],
                     "members_to_one_cell": d.get("members_to_one_cell"), "mu": d["mu"], "exact": d["exact"],
                     "simulator_calls": d["simulator_calls"], "source": path}
    return out


def plot(rep, path):
    from jaxca.plotting import plt  # deferred: matplotlib is heavy and only the figure needs it

    fig, ax = plt.subplots(2, 4, figsize=(21, 8.5), constrained_layout=True)
    a = ax[0, 0]
    e = rep["exact"]
    t = [r["wall_s"] for r in e]
    a.loglog(t, [max(r["width_sem"], 1e-3) for r in e], "o-", label="width sem")
    a.loglog(t, [max(r["height_sem"], 1e-3) for r in e], "s-", label="height sem")
    for r in e:
        a.annotate(str(r["seeds"]), (r["wall_s"], max(r["width_sem"], 1e-3)), fontsize=7)
    a.set_xlabel("wall time per ensemble (s)")
    a.set_ylabel("standard error (mm)")
    a.set_title(f"exact CA: sem against seeds (mu = {rep['mu']['mu_grain']}, {rep['mu']['mu_floor']})", fontsize=9)
    a.legend(fontsize=8)
    a = ax[0, 1]
    for T in sorted({r["steps"] for r in rep["relaxed"]}):
        rows = [r for r in rep["relaxed"] if r["steps"] == T]
        a.loglog([r["eval_s"] for r in rows], [r["bias_mm"] for r in rows], "o-", label=f"T = {T}, forward")
        a.loglog([r["grad_s"] for r in rows], [r["bias_mm"] for r in rows], "x:", label=f"T = {T}, gradient")
        for r in rows:
            a.annotate(f"tau {r['tau']:g}", (r["eval_s"], r["bias_mm"]), fontsize=7)
    a.set_xlabel("wall time per evaluation (s)")
    a.set_ylabel("|relaxed crest - exact mean| (mm)")
    a.set_title("relaxed model: bias against cost", fontsize=9)
    a.legend(fontsize=7)
    a = ax[1, 0]
    s = rep["score"]
    a.loglog([r["wall_s"] for r in s["rows"]], [r["rmse_vs_fd"] for r in s["rows"]], "o-", label="RMS error vs exact FD")
    a.loglog([r["wall_s"] for r in s["rows"]], [r["spread"] for r in s["rows"]], "s:", label="spread (std)")
    for r in s["rows"]:
        a.annotate(str(r["seeds"]), (r["wall_s"], r["rmse_vs_fd"]), fontsize=7)
    a.set_xlabel("wall time per gradient (s)")
    a.set_ylabel("dL/dmu_floor error")
    a.set_title(f"score estimator (tau {s['tau']}): exact FD = {s['fd']:+.3f}", fontsize=9)
    a.legend(fontsize=8)
    a = ax[1, 1]
    for name, c in rep["calibration"].items():
        if "skipped" in c:
            continue
        a.loglog(np.maximum(c["wall_s"], 1e-3), np.maximum(c["error_mm"], 1e-2), "o-", ms=3, label=name)
    a.axhline(3.5, color="k", lw=0.8, ls="--", label="one cell (3.5 mm)")
    a.set_xlabel("cumulative wall time (s)")
    a.set_ylabel("exact-CA crest error (mm)")
    a.set_title(f"calibration to {rep['target'][0]:g} x {rep['target'][1]:g} mm", fontsize=9)
    a.legend(fontsize=8)
    _plot_gradients(ax[0, 2], ax[1, 2], rep.get("gradients", {}))
    _plot_3d(ax[0, 3], ax[1, 3], rep.get("calibration3d", {}), rep["target"])
    for a in ax.ravel():
        a.grid(alpha=0.3, which="both")
    fig.suptitle(f"error against run time ({rep['machine']['summary']})", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_3d(a_wall, a_members, fits, target):
    """The 3D fits: exact crest error against cumulative wall time (top) and exact member-runs (bottom)."""
    shown = {k: c for k, c in fits.items() if "skipped" not in c}
    for a, key, label in ((a_wall, "wall_s", "cumulative wall time (s)"),
                          (a_members, "members", "cumulative exact member-runs")):
        for name, c in shown.items():
            if c.get(key):
                a.semilogy(c[key], np.maximum(c["error_mm"], 1e-2), "o-", ms=3,
                           label=f"{name} (validated {c['final_error_mm']:.1f} mm)")
        a.axhline(3.5, color="k", lw=0.8, ls="--", label="one cell (3.5 mm)")
        a.set_xlabel(label)
        a.set_ylabel("exact-CA crest error (mm)")
        a.legend(fontsize=7)
        if not shown:
            a.text(0.5, 0.5, "no 3D fits (report --fits DIR)", ha="center", va="center", transform=a.transAxes)
    a_wall.set_title(f"3D calibration to {target[0]:g} x {target[1]:g} mm (disordered rule)", fontsize=9)
    a_members.set_title("3D calibration: error against exact member-runs", fontsize=9)


def _plot_gradients(a_err, a_bias, grads):
    """Panels 5 and 6: each gradient estimator's median relative error, and its rms bias and sem, against cost."""
    if not grads:
        for a in (a_err, a_bias):
            a.text(0.5, 0.5, "no gradient check given (--gradcheck DIR)", ha="center", va="center",
                   transform=a.transAxes, fontsize=9)
        return
    marks = {"2": "o", "3": "s"}
    for dim, g in sorted(grads.items()):
        for k, e in g["summary"].items():
            if e["median_rel_err"] is None:
                continue
            t = max(e["wall_s_per_point"], 1e-3)
            a_err.loglog(t, max(e["median_rel_err"], 1e-3), marks.get(dim, "o"), label=f"{k} ({dim}D)")
            a_err.annotate(k, (t, max(e["median_rel_err"], 1e-3)), fontsize=7)
            a_bias.loglog(t, max(e["rms_bias"], 1e-2), marks.get(dim, "o"), color="tab:red")
            a_bias.loglog(t, max(e["rms_sem"], 1e-2), marks.get(dim, "o"), color="tab:blue", mfc="white")
            a_bias.annotate(f"{k} {dim}D", (t, max(e["rms_bias"], 1e-2)), fontsize=7)
    a_err.axhline(0.30, color="k", lw=0.8, ls="--", label="bar: 30 %")
    a_err.set_xlabel("wall time per gradient (s)")
    a_err.set_ylabel("median |estimate - exact FD| / |FD|")
    a_err.set_title(f"gradient estimators vs exact CRN FD (sigma {next(iter(grads.values()))['sigma']})", fontsize=9)
    a_err.legend(fontsize=6)
    a_bias.set_xlabel("wall time per gradient (s)")
    a_bias.set_ylabel("mm per unit mu (red: rms bias, blue open: rms sem)")
    a_bias.set_title("gradient estimators: bias and standard error", fontsize=9)


GRADCHECK_KEYS = ("summary", "default", "sigma", "scene", "h", "max_seeds")


def load_gradchecks(folder) -> dict:
    """``{"2": result, "3": result}`` from ``gradcheck_2d.json`` / ``gradcheck_3d.json`` in ``folder``.

    ``ValueError`` (one line) for a folder with neither, or a file that is not a gradient check's JSON."""
    out = {}
    for dim in ("2", "3"):
        path = os.path.join(folder, f"gradcheck_{dim}d.json")
        if os.path.exists(path):
            try:
                with open(path) as fh:
                    g = json.load(fh)
                out[dim] = {k: g[k] for k in GRADCHECK_KEYS}
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise ValueError(f"{path}: not a gradient check result ({type(e).__name__}: {e})") from None
    if not out:
        raise ValueError(f"{folder}: holds neither gradcheck_2d.json nor gradcheck_3d.json")
    return out


def summary_md(rep) -> str:
    m = rep["machine"]
    lines = [f"# Error against run time{' (quick)' if rep['quick'] else ''}", "",
             f"Machine: {m['platform']}, {m['cpus']} cores, Python {m['python']}, JAX {m['jax']},"
             f" devices {', '.join(m['devices'])}. Scene: {rep['scene']}. Total {rep['wall_s']:.0f} s.", ""]
    if rep.get("reused_from"):
        lines += [f"The exact-ensemble, relaxed-model, score-estimator and stability sections are reused from"
                  f" `{rep['reused_from']}` (`calibrate report --reuse`), measured then on the machine above;"
                  " the calibration and gradient sections are read from their fits and checks again.", ""]
    lines += ["## Exact ensemble", "", "| seeds | width mm (sem) | height mm (sem) | wall s |", "|---|---|---|---|"]
    for r in rep["exact"]:
        lines.append(f"| {r['seeds']} | {r['width_mm']:.2f} ({r['width_sem']:.3f}) | {r['height_mm']:.2f}"
                     f" ({r['height_sem']:.3f}) | {r['wall_s']:.2f} |")
    lines += ["", "## Relaxed model (bias against the largest exact ensemble)", "",
              "| tau | steps | crest mm | bias mm | forward s | gradient s |", "|---|---|---|---|---|---|"]
    for r in rep["relaxed"]:
        lines.append(f"| {r['tau']:g} | {r['steps']} | {r['width_mm']:.1f} x {r['height_mm']:.1f} |"
                     f" {r['bias_mm']:.1f} | {r['eval_s']:.3f} | {r['grad_s']:.3f} |")
    s = rep["score"]
    lines += ["", f"## Score estimator, dL/dmu_floor (exact FD {s['fd']:+.4f}, {s['fd_seeds']} seeds)", "",
              "| seeds | mean | spread | RMS error | wall s |", "|---|---|---|---|---|"]
    for r in s["rows"]:
        lines.append(f"| {r['seeds']} | {r['mean']:+.4f} | {r['spread']:.4f} | {r['rmse_vs_fd']:.4f} |"
                     f" {r['wall_s']:.2f} |")
    lines += ["", "## Calibration", "", "| method | final exact error mm | wall s | simulator calls | mu |",
              "|---|---|---|---|---|"]
    for name, c in rep["calibration"].items():
        if "skipped" in c:
            lines.append(f"| {name} | skipped: {c['skipped']} | | | |")
            continue
        mu = ", ".join(f"{k} {v:.3f}" for k, v in c["mu"].items() if k != "mu_wall")
        lines.append(f"| {name} | {c['final_error_mm']:.1f} | {c['total_wall_s']:.0f} | {c['simulator_calls']} | {mu} |")
    c3 = rep.get("calibration3d", {})
    if c3:
        lines += ["", "## Calibration, 3D (the disordered rule; exact members include the validation)", "",
                  "| method | exact crest at the fit mm (sem) | error width / height mm | wall s | exact members |"
                  " members to one cell | mu |", "|---|---|---|---|---|---|---|"]
        for name, c in c3.items():
            if "skipped" in c:
                lines.append(f"| {name} | skipped: {c['skipped']} | | | | | |")
                continue
            e = c["exact"]
            mu = ", ".join(f"{k} {v:.3f}" for k, v in c["mu"].items() if k != "mu_wall")
            first = "never" if c["members_to_one_cell"] is None else str(c["members_to_one_cell"])
            lines.append(f"| {name} | {e['width_mm']['mean']:.1f} ({e['width_mm']['sem']:.2f}) x"
                         f" {e['height_mm']['mean']:.1f} ({e['height_mm']['sem']:.2f}) |"
                         f" {e['error_mm']['width']:+.1f} / {e['error_mm']['height']:+.1f} |"
                         f" {c['total_wall_s']:.0f} | {c['ensemble_members']} | {first} | {mu} |")
    for dim, g in sorted(rep.get("gradients", {}).items()):
        lines += ["", f"## Gradient estimators, {dim}D (sigma {g['sigma']}, scene {g['scene']['name']}"
                      f" {g['scene']['shape']}; against exact CRN finite differences, `calibrate gradcheck`)", "",
                  "| estimator | scored entries | signs right | median rel. error | rms bias | rms sem | s per gradient |",
                  "|---|---|---|---|---|---|---|"]
        for k, e in g["summary"].items():
            f = lambda v, spec: "-" if v is None else format(v, spec)
            lines.append(f"| {k} | {e['scored']} | {f(e['sign_ok'], '.0%')} | {f(e['median_rel_err'], '.0%')} |"
                         f" {f(e['rms_bias'], '.1f')} | {f(e['rms_sem'], '.1f')} | {e['wall_s_per_point']:.2f} |")
        lines.append(f"\nDefault (best accuracy per second among those meeting >= 90 % signs and <= 30 % median error):"
                     f" {g['default'] or 'none'}.")
    lines += ["", "## Stability suite", "", "| case | result | detail |", "|---|---|---|"]
    for r in rep["stability"]:
        lines.append(f"| {r['case']} | {'pass' if r['ok'] else 'FAIL'} | {r['detail']} |")
    return "\n".join(lines) + "\n"


REUSED = ("quick", "scene", "mu", "machine", "exact", "relaxed", "score", "stability", "wall_s")
"""What ``--reuse`` takes from an earlier report.json: every section the report measures itself."""


def load_reuse(path) -> dict:
    """The measured sections of an earlier ``report.json`` (:data:`REUSED`); a one-line ``ValueError`` otherwise."""
    try:
        with open(path) as fh:
            old = json.load(fh)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--reuse {path}: cannot read it ({e})") from None
    missing = [k for k in REUSED if not isinstance(old, dict) or k not in old]
    if missing:
        raise ValueError(f"--reuse {path}: not a report.json (no {', '.join(missing)})")
    return {k: old[k] for k in REUSED}


def build_report(out_dir, quick=False, target: Target = EXPERIMENT, progress=True, fits_dir=None,
                 gradcheck_dir=None, reuse=None) -> dict:
    """Measure everything and write ``out_dir``; ``reuse`` (a report.json) keeps its measured sections.

    With ``reuse`` only the fits (from ``fits_dir``) and the gradient checks
    (from ``gradcheck_dir``) are read again: seconds instead of minutes; the
    report says which sections were reused (``reused_from``).
    """
    gradients = load_gradchecks(gradcheck_dir) if gradcheck_dir else None  # checked before any work
    old = load_reuse(reuse) if reuse else None
    prepare_dir(out_dir)  # and the output folder too: made and proved writable before the minutes of measuring
    if old is not None:
        rep = dict(old, target=[target.width_mm, target.height_mm], reused_from=str(reuse))
        scene = SMALL if old["quick"] else default_scene()
        rep["calibration"] = calibration_curves(scene, target, (QUICK if old["quick"] else FULL)["fit_scale"],
                                                progress=False, fits_dir=fits_dir)
        rep["calibration_source"] = fits_dir or "run here"
        rep["calibration3d"] = calibration3d(fits_dir, target)
        if gradients:
            rep["gradients"] = gradients
        return _write(rep, out_dir)

    cfg = QUICK if quick else FULL
    scene = SMALL if quick else default_scene()
    say = (lambda m: print(m, file=sys.stderr)) if progress else (lambda m: None)
    t0 = time.perf_counter()
    mu = dict(MEASURED_MU, mu_grain=0.9, mu_floor=0.25)  # on the steep flank: every estimator has work to do
    rep = {"quick": quick, "scene": f"{scene.name} {scene.shape}", "mu": mu, "machine": machine(),
           "target": [target.width_mm, target.height_mm]}
    rep["exact"] = exact_sem(scene, mu, cfg["seeds"])
    say(f"exact ensembles done, {time.perf_counter() - t0:.0f} s")
    ref = rep["exact"][-1]
    rep["relaxed"] = relaxed_bias(scene, mu, cfg["taus"], cfg["horizons"], (ref["width_mm"], ref["height_mm"]))
    say(f"relaxed model done, {time.perf_counter() - t0:.0f} s")
    rep["score"] = score_error(scene, mu, cfg["score_seeds"], cfg["score_batches"], cfg["fd_seeds"], target,
                               steps=60 if quick else 150)
    say(f"score estimator done, {time.perf_counter() - t0:.0f} s")
    rep["calibration"] = calibration_curves(scene, target, cfg["fit_scale"], progress=False, fits_dir=fits_dir)
    rep["calibration_source"] = fits_dir or "run here"
    rep["calibration3d"] = calibration3d(fits_dir, target)
    say(f"calibration done, {time.perf_counter() - t0:.0f} s")
    if gradients:
        rep["gradients"] = gradients
    rep["stability"] = run_suite(quick=quick)
    say(f"stability suite done, {time.perf_counter() - t0:.0f} s")
    rep["wall_s"] = time.perf_counter() - t0
    return _write(rep, out_dir)


def _write(rep, out_dir):
    write_json(os.path.join(out_dir, "report.json"), rep)
    write_atomic(os.path.join(out_dir, "report.md"), summary_md(rep))
    plot(rep, os.path.join(out_dir, "error_vs_runtime.png"))
    return rep
