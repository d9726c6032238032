"""``python -m calibrate fit ...``: fit friction coefficients to a crest (see --help)."""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import fields

import numpy as np

from calibrate import bench, landscape
from calibrate.judge import SIGMA, crest_at, default_scene, rule_for, small_scene
from calibrate.fit import CONFIGS, SettingError, reachability_warning, setup, solve
from calibrate.fit.methods import DEFAULT_FIT
from calibrate.fit.problem import fit_names
from calibrate.fit.uncertainty import range_text
from calibrate.estimators.gradcheck import DEFAULTS as GC_DEFAULTS
from calibrate.estimators.gradcheck import check_settings, estimators, gradient_check, plot_check, table
from calibrate.plots import plot_fit
from calibrate.report import build_report, summary_md
from calibrate.targets import Target
from jaxca.cli_common import OneLineParser, add_report_flags, report_job, run_main, seed
from jaxca.engine.memory import check_fits
from jaxca.lattice import CELL_MM
from jaxca.outputs import prepare_dir, write_atomic, write_json
from jaxca.paper import CREST_MM, MEASURED_MU
from jaxca.coefficients import Friction


def _common_flags(sp, out_help):
    """--seed, --json, --out and --quiet, shared by the subcommands."""
    sp.add_argument("--seed", type=seed, default=0, help="base seed, in [0, 2**32)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.add_argument("--out", default=None, help=out_help)
    sp.add_argument("--quiet", action="store_true", help="no progress on stderr")


class _FitHelp(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, except where it is ``None`` (the help then says it per method)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def build_parser():
    p = OneLineParser(prog="python -m calibrate", description="Calibrate the friction CA against a measured crest.",
                      epilog="Each command has its own --help with every option, its units and its default. Crest"
                      " sizes are in mm; friction coefficients are dimensionless; temperatures tau are in grain"
                      " weights.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    f = sub.add_parser("fit", help="fit mu to a crest; the fitted mu is checked on the exact CA",
                       formatter_class=_FitHelp)
    f.add_argument("--target-width-mm", type=float, default=CREST_MM[0], help="crest width to match (Table 3)")
    f.add_argument("--target-height-mm", type=float, default=CREST_MM[1], help="crest height to match (Table 3)")
    f.add_argument("--width-weight", type=float, default=1.0, help="loss weight of the width error")
    f.add_argument("--height-weight", type=float, default=1.0, help="loss weight of the height error")
    f.add_argument("--dim", type=int, choices=(2, 3), default=3,
                   help="2: the 21 x 14 section of the pipe (Fig. 9); 3: the whole pipe on a cubic lattice of 3.5 mm"
                   " cells (4,662 grains, 14 x 55 x 55; width = mean deposit diameter in mm)")
    f.add_argument("--small", action="store_true",
                   help="the small test scene (2D: an 11 x 8 cylinder; 3D: a 7-cell disc 5 layers high), for a quick try")
    f.add_argument("--method", choices=("newton", "relaxed", "score", "grid", "cma"), default="newton",
                   help="newton: Gauss-Newton on the exact disordered CA, its Jacobian from common-random-number"
                   " finite differences (the main job); relaxed: Adam with the 2D relaxed model's Jacobian and the"
                   " exact CA's residual; score: Adam on the score-function gradient; grid: gradient-free grid search"
                   " on the exact CA; cma: CMA-ES on the exact CA (needs the 'cma' package)")
    f.add_argument("--fit", default=None, help="what to fit: dynamic (mu_grain_dynamic and mu_floor_dynamic, the"
                   " static ones held at --start-mu-grain and --start-mu-floor), static (mu_grain and mu_floor), or"
                   " comma-separated names (default: dynamic for newton, the main job; static for the others)")
    f.add_argument("--start-mu-grain", type=float, default=MEASURED_MU["mu_grain"], help="starting mu_grain (Table 4)")
    f.add_argument("--start-mu-floor", type=float, default=MEASURED_MU["mu_floor"], help="starting mu_floor (Table 4)")
    for dest, (flag, kind, what) in SETTINGS.items():
        f.add_argument(flag, dest=dest, default=None, help=f"{_readers_text(dest)}: {what} ({_defaults_text(dest)})",
                       **kind)
    f.add_argument("--resume", action="store_true", help=f"{', '.join(CHECKPOINTED)}: continue from --out"
                   " DIR/checkpoint.npz")
    f.add_argument("--force", action="store_true", help="replace the fit already in --out DIR (its fit.json,"
                   " fit.png and checkpoint are removed first); without it such a folder is refused")
    _common_flags(f, "folder for fit.json, fit.png and the checkpoint (default: none, nothing is written)")
    gc = sub.add_parser("gradcheck", help="every gradient estimator against exact finite differences of the"
                        " disordered CA", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    gc.add_argument("--dim", type=int, default=2, choices=(2, 3), help="2: the calibration scene on a 3 x 3 grid;"
                    " 3: the small 3D scene at 4 points")
    gc.add_argument("--disorder", type=float, default=SIGMA, metavar="SIGMA", help="quenched friction disorder"
                    " width of the exact CA (> 0)")
    gc.add_argument("--h", type=float, default=GC_DEFAULTS["h"], help="finite-difference half step in mu")
    gc.add_argument("--batch", type=int, default=GC_DEFAULTS["batch"], help="reference: members added per round")
    gc.add_argument("--max-seeds", type=int, default=GC_DEFAULTS["max_seeds"], help="reference: most members per"
                    " point (an entry under 3 sem there is not scored)")
    gc.add_argument("--only", default=None, help="comma-separated estimators to run (default: all of"
                    " fd_small, twin, pathwise, score, coupled)")
    gc.add_argument("--reuse", default=None, metavar="JSON", help="reuse the reference of an earlier"
                    " gradcheck JSON made with the same settings")
    _common_flags(gc, "folder for gradcheck_<dim>d.json, .md and .png")
    ls = sub.add_parser("landscape", help="exact-CA loss over a grid of (mu_grain, mu_floor)",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ls.add_argument("--points", type=int, default=11, help="grid points per coefficient")
    ls.add_argument("--seeds", type=int, default=32, help="ensemble size per grid point")
    ls.add_argument("--truth", default="0.7,0.35", help="mu_grain,mu_floor of a synthetic target made by the exact"
                    " CA (256 seeds); '' for none")
    ls.add_argument("--target-width-mm", type=float, default=CREST_MM[0], help="measured crest width (Table 3)")
    ls.add_argument("--target-height-mm", type=float, default=CREST_MM[1], help="measured crest height (Table 3)")
    _common_flags(ls, "folder for landscape.json and landscape.png")
    rp = sub.add_parser("report", help="error against run time for every method, and the stability suite",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    rp.add_argument("--out", default="out/report", help="folder for error_vs_runtime.png, report.json, report.md"
                    " (the committed report is docs/report: give --out docs/report to regenerate it)")
    rp.add_argument("--quick", action="store_true", help="small scene and tiny sizes (under 2 minutes)")
    rp.add_argument("--fits", default=None, help="read the 2D calibration fits from DIR/real_<method>/fit.json"
                    " (docs/calibration/run.py writes them) instead of running them, and the 3D ones from"
                    " DIR/real3d_<method>/fit.json (docs/calibration/run3d.py; without --fits the 3D fits are left"
                    " out)")
    rp.add_argument("--gradcheck", default=None, metavar="DIR", help="add the gradient estimators' bias, sem and"
                    " cost from DIR/gradcheck_2d.json and gradcheck_3d.json (calibrate gradcheck writes them)")
    rp.add_argument("--reuse", default=None, metavar="JSON", help="keep the measured sections (exact ensemble,"
                    " relaxed model, score estimator, stability) of an earlier report.json and read only the fits"
                    " and gradient checks again (seconds; the report says so)")
    rp.add_argument("--json", action="store_true", help="print one JSON object")
    rp.add_argument("--quiet", action="store_true", help="no progress on stderr")
    b = sub.add_parser("bench", help="the main job (calibrate fit) timed end to end, in fresh processes",
                       description="Runs python -m calibrate fit twice in fresh processes, on an empty and on a warm"
                       " compilation cache, and says where its time goes (start-up, first iteration, iterations,"
                       " validation). The CA's own figures are python -m jaxca bench.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_report_flags(b, "a small fit (the small 2D scene, one iteration) instead of the main job", "main_job")
    return p


run_bench = report_job(bench.run_bench, bench.markdown, "main_job")
"""``calibrate bench``: :func:`calibrate.bench.run_bench`, written to --out DIR as main_job.json and main_job.md."""


def run_report(args) -> dict:
    if args.fits and not os.path.isdir(args.fits):
        raise ValueError(f"--fits {args.fits}: no such folder")
    if args.gradcheck and not os.path.isdir(args.gradcheck):
        raise ValueError(f"--gradcheck {args.gradcheck}: no such folder")
    if args.reuse and args.quick:
        raise ValueError("--reuse keeps an earlier report's measurements; --quick would measure again (give one)")
    if args.reuse and not os.path.isfile(args.reuse):
        raise ValueError(f"--reuse {args.reuse}: no such file")
    return build_report(args.out, quick=args.quick, progress=not args.quiet, fits_dir=args.fits,
                        gradcheck_dir=args.gradcheck, reuse=args.reuse)


def _report_text(args, out) -> str:
    return summary_md(out) + f"\nwritten to {args.out}/"


def run_landscape(args) -> dict:
    if args.points < 2 or args.seeds < 1:
        raise ValueError(f"need --points >= 2 and --seeds >= 1, got {args.points}, {args.seeds}")
    targets = [("experiment", Target(args.target_width_mm, args.target_height_mm), None)]
    truth = None
    if args.truth:
        try:
            mg, mf = (float(v) for v in args.truth.split(","))
        except ValueError:
            raise ValueError(f"--truth must be 'mu_grain,mu_floor', got {args.truth!r}") from None
        for name, v in (("mu_grain", mg), ("mu_floor", mf)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"--truth {name} must be finite and >= 0, got {v:g}")
        truth = {"mu_grain": mg, "mu_floor": mf}
    scene = default_scene()
    check_fits(scene.shape, rule_for(scene), args.points ** 2 * args.seeds,
               what=f"the landscape ({args.points} x {args.points} points x {args.seeds} seeds)")
    if args.out:
        prepare_dir(args.out)
    if truth is not None:
        ev = crest_at(Friction(**truth), seeds=256, seed=args.seed + 11)
        targets.append((f"synthetic, exact CA at mu* = ({mg}, {mf})",
                        Target(float(ev["width_mm"][0]), float(ev["height_mm"][0])), truth))
    grid = landscape.crest_grid(args.points, args.seeds, args.seed, progress=not args.quiet)
    out = {"grid": grid, "targets": []}
    for name, t, truth in targets:
        g = landscape.with_loss(grid, t)
        i = int(np.argmin(g["loss"]))
        best = {"mu_grain": grid["axes"][0][i // args.points], "mu_floor": grid["axes"][1][i % args.points]}
        out["targets"].append({"name": name, "width_mm": t.width_mm, "height_mm": t.height_mm, "truth": truth,
                               "loss": g["loss"], "best_grid_mu": best, "best_grid_loss": float(np.min(g["loss"])),
                               "plateau_fraction": landscape.plateau_fraction(g)})
    if args.out:
        write_json(os.path.join(args.out, "landscape.json"), out)
        grids = [landscape.with_loss(grid, Target(t["width_mm"], t["height_mm"])) for t in out["targets"]]
        titles = [f"{t['name']}: {t['width_mm']:.1f} x {t['height_mm']:.1f} mm" for t in out["targets"]]
        landscape.plot(grids, titles, os.path.join(args.out, "landscape.png"),
                       [{"truth": t["truth"], "fit": t["best_grid_mu"]} for t in out["targets"]])
    return out


def _landscape_text(args, out) -> str:
    lines = []
    for t in out["targets"]:
        b = t["best_grid_mu"]
        lines.append(f"{t['name']} ({t['width_mm']:.1f} x {t['height_mm']:.1f} mm): best grid point mu_grain ="
                     f" {b['mu_grain']:.3f}, mu_floor = {b['mu_floor']:.3f}, loss {t['best_grid_loss']:.5f};"
                     f" {100 * t['plateau_fraction']:.0f}% of the grid shares the minimum")
    return "\n".join(lines)


def run_gradcheck(args) -> dict:
    check_settings(args.dim, sigma=args.disorder, h=args.h, batch=args.batch, max_seeds=args.max_seeds)
    only = [o.strip() for o in args.only.split(",") if o.strip()] if args.only is not None else None
    known = sorted(estimators())
    if only is not None and (not only or set(only) - set(known)):
        raise ValueError(f"--only {args.only!r}: choose one or more of {', '.join(known)}")
    reuse = None
    if args.reuse:
        try:
            with open(args.reuse) as fh:
                reuse = json.load(fh)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--reuse {args.reuse}: cannot read it ({e})") from None
        if not isinstance(reuse, dict) or not all(k in reuse for k in ("rows", "summary", "wall_s")):
            raise ValueError(f"--reuse {args.reuse}: not a gradient check result (no rows, summary and wall_s)")
    if args.out:
        prepare_dir(args.out)
    out = gradient_check(args.dim, sigma=args.disorder, h=args.h, batch=args.batch, max_seeds=args.max_seeds,
                         seed=args.seed, only=only, reuse=reuse, progress=not args.quiet)
    out["table"] = table(out)
    if args.out:
        stem = os.path.join(args.out, f"gradcheck_{args.dim}d")
        write_json(stem + ".json", out)
        write_atomic(stem + ".md", out["table"] + "\n")
        plot_check(out, stem + ".png")
    return out


SETTINGS = {
    "iters": ("--iters", {"type": int}, "Gauss-Newton steps, Adam steps, refinement rounds (grid) or generations"
              " (cma)"),
    "seeds": ("--seeds", {"type": int}, "ensemble size per evaluation during the search (newton's points, exact"
              " checks of relaxed, members of score, grid points, cma candidates)"),
    "validate_seeds": ("--validate-seeds", {"type": int}, "ensemble size of the final exact check"),
    "sigma": ("--disorder", {"type": float, "metavar": "SIGMA"}, "fit the exact CA with quenched friction disorder"
              " of width SIGMA (each site's mu times exp(SIGMA xi - SIGMA^2/2)), fixed during the fit; not the CMA-ES"
              " step size, which is --cma-step"),
    "fd_step": ("--fd-step", {"type": float}, "finite-difference step in mu (forward steps while far, central"
                " differences of this half width near the fit)"),
    "max_step": ("--max-step", {"type": float}, "trust region, the largest change of a coefficient per iteration"),
    "points": ("--points", {"type": int}, "points per coefficient per round"),
    "popsize": ("--popsize", {"type": int}, "candidates per generation"),
    "cma_step": ("--cma-step", {"type": float}, "initial CMA-ES step size in sigmoid-bounded units"),
    "lr": ("--lr", {"type": float}, "Adam learning rate (sigmoid-bounded units)"),
    "tau_start": ("--tau-start", {"type": float}, "initial temperature in grain weights"),
    "tau_end": ("--tau-end", {"type": float}, "final temperature, geometric annealing"),
    "residual": ("--residual", {"choices": ("exact", "relaxed")}, "take the loss residual from the exact CA or from"
                 " the relaxed crest"),
    "steps": ("--steps", {"type": int}, "fixed horizon of every run"),
}
"""The fit's options that set a method's config (:mod:`calibrate.fit.config`): dest -> (flag, argparse keywords,
help).  Their defaults are the configs' (with ``DIMS`` for the scene's dimension), filled in by
:func:`fill_dim_defaults`; an option a method's config does not read is refused with that method."""

CHECKPOINTED = tuple(m for m, c in CONFIGS.items() if c.CHECKPOINTS)
"""The methods that keep a checkpoint in --out and resume from it."""


def _field(method, dest):
    """The config field of ``method`` that option ``dest`` sets, or ``None`` if the method does not read it."""
    cfg = CONFIGS[method]
    name = cfg.FLAGS.get(dest, dest)
    return name if name in {f.name for f in fields(cfg)} else None


def _readers_text(dest):
    readers = [m for m in CONFIGS if _field(m, dest)]
    return "every method" if len(readers) == len(CONFIGS) else ", ".join(readers)


def _defaults_text(dest):
    """The option's defaults per method, e.g. ``newton 16 in 2D, 8 in 3D; grid 7 in 2D, 5 in 3D``."""
    def say(v):
        return {None: "none"}.get(v, f"{v:g}" if isinstance(v, float) else str(v))

    parts = []
    for m, cfg in CONFIGS.items():
        name = _field(m, dest)
        if name is None:
            continue
        v2, v3 = cfg.defaults(2)[name], cfg.defaults(3)[name]
        if dest == "tau_end" and v2 is None:
            parts.append(f"{m}: the start")
        elif dest == "sigma" and v2 is None:
            parts.append(f"{m}: none, the paper's rule")
        else:
            parts.append(f"{m} {say(v2)}" if v2 == v3 else f"{m} {say(v2)} in 2D, {say(v3)} in 3D")
    return "default: " + "; ".join(parts)


def fill_dim_defaults(args):
    """Set the options of ``args.method`` left ``None`` to its config's defaults on a ``args.dim``-D scene.

    In place; returns ``args``.  An option the method does not read stays ``None``.
    """
    defaults = CONFIGS[args.method].defaults(args.dim)
    for dest in SETTINGS:
        name = _field(args.method, dest)
        if name is not None and getattr(args, dest) is None:
            setattr(args, dest, defaults[name])
    return args


def fit_config(args):
    """The method's config from the filled-in options; a bad value is one line naming its flag."""
    cfg = CONFIGS[args.method]
    given = {_field(args.method, d): (d, getattr(args, d)) for d in SETTINGS if _field(args.method, d)}
    try:
        return cfg(**{name: v for name, (_, v) in given.items()})
    except SettingError as e:
        raise ValueError(f"{SETTINGS[given[e.field][0]][0]} {e.rule}, got {e.value}") from None


FIT_FILES = ("fit.json", "fit.png", "checkpoint.npz")
"""What a fit writes into its --out folder."""


SET_ASIDE = ".replaced-"
"""Prefix under which ``--force`` keeps the old fit's files until the new fit has written its own."""


def check_out_folder(args):
    """A fit's --out folder: created and writable; refused if it holds another fit, unless --resume or --force.

    With ``--force`` the old fit's files are set aside (renamed) and returned:
    :func:`settle_old` removes them once the new fit has written, or puts
    them back if it failed before writing anything, so a refused or failed
    run never costs the old result and never leaves two fits mixed.
    """
    prepare_dir(args.out)
    held = [f for f in FIT_FILES if os.path.exists(os.path.join(args.out, f))]
    if held and not (args.resume or args.force):
        raise ValueError(f"--out {args.out} already holds a fit ({', '.join(held)}): give --resume to continue it,"
                         " --force to replace it, or another folder")
    if not args.force:
        return []
    for f in held:
        os.replace(os.path.join(args.out, f), os.path.join(args.out, SET_ASIDE + f))
    return held


def settle_old(out, aside, done):
    """After a ``--force`` fit: drop the set-aside files if it wrote (``done`` or a new checkpoint), else restore."""
    wrote = done or any(os.path.exists(os.path.join(out, f)) for f in FIT_FILES)
    for f in aside:
        old = os.path.join(out, SET_ASIDE + f)
        if wrote:
            os.remove(old)
        else:
            os.replace(old, os.path.join(out, f))


def fit_interrupted(args):
    """What Ctrl-C leaves of a fit (the last line :func:`jaxca.cli_common.run_main` prints)."""
    ck = os.path.join(args.out, "checkpoint.npz") if getattr(args, "out", None) else None
    if ck and args.method in CHECKPOINTED and os.path.exists(ck):
        return f"the checkpoint of the last finished iteration is {ck}; run the same command with --resume to go on"
    return None


def run_fit(args) -> dict:
    """The fit: every option checked and the problem and solver built before any work or any --out."""
    for dest, (flag, _, _) in SETTINGS.items():  # before the defaults fill them in
        if getattr(args, dest) is not None and not _field(args.method, dest):
            readers = [m for m in CONFIGS if _field(m, dest)]
            raise ValueError(f"{flag} is a {' or '.join(readers)} option; the {args.method} fit does not read it")
    if args.resume and args.method not in CHECKPOINTED:
        raise ValueError(f"--resume applies to the {' and '.join(CHECKPOINTED)} methods, not {args.method}")
    if args.force and args.resume:
        raise ValueError("--force replaces the fit in --out and --resume continues it: give one")
    if args.force and not args.out:
        raise ValueError("--force replaces the fit in --out DIR; without --out nothing is written")
    if args.resume and not args.out:
        raise ValueError("--resume needs --out DIR (the checkpoint lives there)")
    fill_dim_defaults(args)
    target = Target(args.target_width_mm, args.target_height_mm, args.width_weight, args.height_weight)
    names = fit_names(DEFAULT_FIT[args.method] if args.fit is None else args.fit)
    start = {"mu_grain": args.start_mu_grain, "mu_floor": args.start_mu_floor}
    scene = (small_scene if args.small else default_scene)(args.dim)
    problem, solver = setup(args.method, target, names, start=start, scene=scene, seed=args.seed,
                            config=fit_config(args))
    warning = reachability_warning(target, scene)
    biggest = max(solver.config.ensemble(len(names)), solver.config.validate_seeds)
    check_fits(scene.shape, rule_for(scene, True), biggest, what=f"the fit's largest ensemble ({biggest:,} members)")
    aside = check_out_folder(args) if args.out else []
    done = False
    try:
        out = _run_fit(args, problem, solver, warning)
        done = True
        return out
    finally:
        if aside:
            settle_old(args.out, aside, done)


def _run_fit(args, problem, solver, warning) -> dict:
    """The fit itself, once every option is checked (:func:`run_fit`); writes fit.json and fit.png into --out."""
    if warning and not args.quiet:
        print(f"warning: {warning}", file=sys.stderr)
    ck = os.path.join(args.out, "checkpoint.npz") if args.out and args.method in CHECKPOINTED else None
    res = solve(problem, solver, progress=not args.quiet, checkpoint=ck, resume=args.resume)
    target, scene = problem.target, problem.scene
    out = res.to_json()
    out["target"] = {"width_mm": target.width_mm, "height_mm": target.height_mm}
    out["dim"] = args.dim
    out["scene"] = {"name": scene.name, "shape": list(scene.shape), "grains": int(scene.n_grains)}
    out["warning"] = warning
    if args.out:
        write_json(os.path.join(args.out, "fit.json"), out)
        plot_fit(res, target, os.path.join(args.out, "fit.png"))
    return out


def _text(args, out) -> str:
    w, h = out["exact"]["width_mm"], out["exact"]["height_mm"]
    mu = ", ".join(f"{k} = {v:.4f}" for k, v in out["mu"].items())
    lines = [
        f"fit ({out['method']}): {mu}",
        f"  exact CA at the fit ({out['exact']['seeds']} seeds): width {w['mean']:.2f} +- {w['sem']:.2f} mm,"
        f" height {h['mean']:.2f} +- {h['sem']:.2f} mm",
        f"  target {out['target']['width_mm']:g} x {out['target']['height_mm']:g} mm;"
        f" error {out['exact']['error_mm']['width']:+.2f} / {out['exact']['error_mm']['height']:+.2f} mm;"
        f" loss {out['loss']:.5f}",
        f"  {out['simulator_calls']} compiled ensemble runs, {out['ensemble_members']} members,"
        f" {out['wall_s']:.1f} s",
    ]
    fitted = out["grid"]["names"]
    rng = out.get("uncertainty") or {}
    def said(n):  # what the one-cell range says of coefficient n, if anything
        if n not in rng or rng[n]["identified"]:
            return ""
        if not any(rng["jacobian"][n]):
            return ", not identified: the crest does not move with it"
        return ", no mu gets the crest within one cell" if rng[n]["low"] is None else ", not identified by the crest"

    static = [n for n in fitted if n in MEASURED_MU]
    if static:
        lines.append("  against the measured mu (Table 4): " + ", ".join(
            f"{n} {out['mu'][n]:.3f} vs {MEASURED_MU[n]:g} ({out['mu'][n] - MEASURED_MU[n]:+.3f}{said(n)})"
            for n in static))
    dynamic = [n for n in fitted if n not in MEASURED_MU]
    if dynamic:
        lines.append("  dynamic friction: " + ", ".join(
            f"{n} {out['mu'][n]:.3f} ({out['mu'][n] / out['mu'][n[:-len('_dynamic')]]:.2f} of the static"
            f" {out['mu'][n[:-len('_dynamic')]]:g}{said(n)})" for n in dynamic))
    held = [n for n in ("mu_grain", "mu_floor") if n not in fitted]
    if held:
        lines.append("  held: " + ", ".join(f"{n} {out['mu'][n]:g}" + (" (measured, Table 4)" if out["mu"][n] ==
                                                                         MEASURED_MU[n] else "") for n in held))
    if out.get("uncertainty"):
        lines.append("  one-cell range (the Jacobian and the validation's sem; docs: calibrate/fit/uncertainty.py):")
        lines += ["    " + ln for ln in range_text(out["uncertainty"], fitted).splitlines()]
    err = out["exact"]["error_mm"]
    if max(abs(err["width"]), abs(err["height"])) <= CELL_MM:
        lines.append(f"  within one cell ({CELL_MM:g} mm) of the target on both numbers")
    else:
        far = " and ".join(f"the {q} by {v:+.2f} mm" for q, v in err.items() if abs(v) > CELL_MM)
        main_job = (out.get("dim") == 3 and out["scene"]["shape"] == list(default_scene(3).shape)
                    and (out["target"]["width_mm"], out["target"]["height_mm"]) == CREST_MM)
        hint = ("; on the rice pipe no dynamic pair at the measured static mu reaches the measured crest"
                " (docs/friction-model.md section 13); --fit static fits the static coefficients"
                if main_job and any(n.endswith("_dynamic") for n in fitted) else "")
        lines.append(f"  NOT within one cell ({CELL_MM:g} mm) of the target: {far}{hint}")
    if out.get("members_to_one_cell") is not None:
        lines.append(f"  the search's crest was first within one cell after {out['members_to_one_cell']} exact members")
    if out.get("stop"):
        lines.append(f"  {out['stop']}")
    if out.get("warning"):
        lines.append(f"  WARNING: {out['warning']}")
    if out["exact"]["edge_hit_fraction"] > 0:
        lines.append("  WARNING: grains reached the domain edge at the fit")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "gradcheck":
        return run_main(parser, argv, run_gradcheck, lambda a, out: out["table"])
    if args.command == "report":
        return run_main(parser, argv, run_report, _report_text)
    if args.command == "landscape":
        return run_main(parser, argv, run_landscape, _landscape_text)
    if args.command == "bench":
        return run_main(parser, argv, run_bench, lambda a, out: bench.markdown(out))
    return run_main(parser, argv, run_fit, _text, fit_interrupted)
