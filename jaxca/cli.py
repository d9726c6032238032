"""Command line: ``python -m jaxca simulate ...`` (see ``--help``)."""
from __future__ import annotations

import argparse
import re
import sys
import time

import numpy as np

from jaxca import metrics, scenes
from jaxca.cli_common import OneLineParser, add_report_flags, nonneg_int, pos_int, report_job, run_main, seed
from jaxca.engine import simulate, trajectory
from jaxca.engine.memory import check_fits
from jaxca.outputs import check_file
from jaxca.paper import CREST_MM, MEASURED_MU
from jaxca.rules import RULES, get_rule
from jaxca.coefficients import DYNAMIC, FIELDS, Friction, check_mu_wall_read
from jaxca.rules.friction import with_disorder, with_dynamic
from jaxca.tilt import tilt_angles


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m jaxca", description="Granular flow cellular automata (exact CA).",
                      epilog="Each command has its own --help with every option, its units and its default. Lengths"
                      " given in cells are cells of 3.5 mm (one rice grain); crests are reported in mm.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    s = sub.add_parser("simulate", help="run an ensemble of the exact CA and report the crest",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--scene", choices=sorted(scenes.SCENES), default="cylinder",
                   help="cylinder: pipe-lift collapse (Fig. 9); hourglass: Figs. 2-3;"
                        " tilt: the angles at which a layer on a tilted plane starts and stops sliding (friction rule);"
                        " cylinder3d: the 71.5 x 50 mm pipe on a cubic lattice (moore3d, or friction3d with"
                        " --rule friction)")
    s.add_argument("--rule", choices=sorted(RULES), default="moore",
                   help="neumann (Table 1), moore (Table 2; on a 3D scene the cubic-lattice rule moore3d), friction"
                        " (Section 4: Moore + H > mu N; on a 3D scene friction3d, H a 2-vector)")
    s.add_argument("--seeds", type=pos_int, default=None, help="ensemble size (default 256; not for the tilt scene)")
    s.add_argument("--seed", type=seed, default=0, help="base seed; member i uses fold_in(key(seed), i)")
    s.add_argument("--width-cells", type=pos_int, default=None,
                   help="cylinder block width, cells of 3.5 mm (default 21 = 71.5 mm)")
    s.add_argument("--height-cells", type=pos_int, default=None,
                   help="cylinder block height, cells of 3.5 mm (default 14 = 50 mm)")
    s.add_argument("--domain-width-cells", type=pos_int, default=None,
                   help="cylinder domain width in cells (default: block + 2 x height, the Moore run-out bound)")
    s.add_argument("--lift-speed", type=float, default=None,
                   help="cylinder pipe lift speed, rows per step (default: pipe removed at t = 0)")
    _friction_flags(s, "friction rule: ", "used only where the scene has walls")
    s.add_argument("--tilt-substrate", choices=("floor", "grain"), default=None,
                   help="tilt scene: grains on the plane (mu_floor, the default) or on glued grains (mu_grain)")
    s.add_argument("--tilt-layers", type=pos_int, default=None, help="tilt scene: layers of free grains (default 1)")
    s.add_argument("--max-steps", type=nonneg_int, default=None, help="step cap (default 2000; not for the tilt"
                   " scene, which runs one lattice per angle)")
    s.add_argument("--backend", choices=("dense", "packed"), default=None,
                   help="dense: any rule, one bool per cell; packed: neumann and moore only, 32 seeds per"
                        " uint32 word (its own random stream); default dense")
    s.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    s.add_argument("--plot", metavar="PATH", default=None, help="write a PNG of one run and the mean occupancy")
    s.add_argument("--animate", metavar="PATH", default=None,
                   help="write an animated GIF of member 0's run, step by step (2D: the section, mm axes; 3D: the"
                        " column heights in mm seen from above)")
    s.add_argument("--animate-every", type=pos_int, default=1, help="keep every N-th step in the animation")
    s.add_argument("--quiet", action="store_true", help="no progress on stderr")

    w = sub.add_parser("sweep", help="friction rule on the cylinder: crest against mu (one compiled run per sweep)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    w.add_argument("--param", action="append", metavar="NAME=START:STOP:NUM", default=None,
                   help="parameter to sweep, repeatable (default: mu_floor=0.1:1.2:12 and mu_grain=0.3:1.5:13)")
    w.add_argument("--seeds", type=pos_int, default=64, help="ensemble size per value")
    w.add_argument("--seed", type=seed, default=0, help="base seed (the same keys for every value)")
    _friction_flags(w, "fixed ", "the cylinder has no walls once the pipe is lifted, so the sweep refuses it")
    w.add_argument("--width-cells", type=pos_int, default=21, help="cylinder block width, cells")
    w.add_argument("--height-cells", type=pos_int, default=14, help="cylinder block height, cells")
    w.add_argument("--max-steps", type=nonneg_int, default=3000, help="step cap")
    w.add_argument("--plot", metavar="PATH", default=None, help="write a PNG of width and height against mu")
    w.add_argument("--json", action="store_true", help="print one JSON object")
    w.add_argument("--quiet", action="store_true", help="no progress on stderr")

    b = sub.add_parser("bench", help="benchmark harness: jaxca against batched NumPy, measured in one run",
                       description="Times the exact CA, its NumPy baselines and the relaxed model on this machine;"
                       " the end-to-end timing of the calibration is its own package's bench (docs/performance.md).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_report_flags(b, "small ensembles and few steps, no sharding case", "bench")
    return p


FRICTION_FLAGS = {"mu_grain": "--mu-grain", "mu_floor": "--mu-floor", "mu_wall": "--mu-wall", "sigma": "--disorder",
                  "mu_grain_dynamic": "--mu-grain-dynamic", "mu_floor_dynamic": "--mu-floor-dynamic",
                  "mu_wall_dynamic": "--mu-wall-dynamic"}
"""The command-line flag of each :class:`jaxca.Friction` field."""


def _friction_flags(p, lead, wall_note):
    """The friction flags of ``simulate`` and ``sweep``: the three contacts, static and dynamic, and --disorder."""
    what = {"mu_grain": "grain-grain", "mu_floor": "grain-floor", "mu_wall": "grain-wall"}
    for n, contact in what.items():
        default = (f"default {MEASURED_MU[n]:g}, Table 4" if n != "mu_wall" else
                   f"default {MEASURED_MU[n]:g}; not measured in the paper; {wall_note}")
        p.add_argument(FRICTION_FLAGS[n], type=float, default=None, help=f"{lead}{contact} coefficient ({default})")
    for n, contact in what.items():
        p.add_argument(FRICTION_FLAGS[n + "_dynamic"], type=float, default=None,
                       help=f"{lead}{contact} coefficient of dynamic friction, holding a grain in motion (it moved"
                            f" in the previous step); at most {FRICTION_FLAGS[n]} (default: equal to it, static"
                            " friction only)")
    p.add_argument("--disorder", type=float, default=None, metavar="SIGMA",
                   help=f"{lead}quenched friction disorder sigma: each site's mu times exp(sigma xi - sigma^2/2), xi"
                        " standard normal, drawn once per member and site (default: none, the paper's rule; 0 is the"
                        " same rule bit for bit)")


def _given_friction(args) -> dict:
    """The friction fields the command line gives, by field name."""
    return {n: getattr(args, "disorder" if n == "sigma" else n) for n in FRICTION_FLAGS
            if getattr(args, "disorder" if n == "sigma" else n) is not None}


def run_bench(args) -> dict:
    from jaxca import bench  # deferred: only the bench reads the NumPy baselines and the twin

    return report_job(bench.run_bench, bench.markdown, "bench")(args)


def _parse_range(text):
    """``NAME=START:STOP:NUM`` -> ``(name, start, stop, num)``, checked; the values are made by :func:`_values`."""
    try:
        name, rng = text.split("=")
        a, b, n = rng.split(":")
        n, a, b = int(n), float(a), float(b)
        if n < 1 or not (np.isfinite(a) and np.isfinite(b)):
            raise ValueError
        return name.strip(), a, b, n
    except ValueError:
        raise ValueError(f"--param must look like mu_floor=0.1:1.2:12 (finite ends, NUM >= 1), got {text!r}") from None


def _values(spec):
    _, a, b, n = spec
    return np.linspace(a, b, n)


def run_sweep(args) -> dict:
    from jaxca.sweeps import plot_sweeps, sweep

    if args.plot:
        check_file(args.plot, ".png", "--plot")
    specs = [_parse_range(t) for t in (args.param or ["mu_floor=0.1:1.2:12", "mu_grain=0.3:1.5:13"])]
    friction = _friction(args)
    rule = _friction_rule(get_rule("friction"), args)
    if any(spec[0] == "sigma" for spec in specs):
        rule = with_disorder(rule)
    if any(spec[0] in DYNAMIC for spec in specs):
        rule = with_dynamic(rule)
    scene = scenes.cylinder(args.width_cells, args.height_cells, margin=3 * args.height_cells)
    if args.mu_wall is not None or args.mu_wall_dynamic is not None or any(
            spec[0] in ("mu_wall", "mu_wall_dynamic") for spec in specs):
        check_mu_wall_read(scene)
    for name, *_, n in specs:  # one compiled ensemble per sweep: refuse one that cannot fit, before any value is made
        if name not in FIELDS:
            raise ValueError(f"--param {name}: choose one of {', '.join(FIELDS)}")
        check_fits(scene.shape, rule, n * args.seeds, what=f"the sweep of {name} ({n:,} values x {args.seeds} seeds)")
    for spec in specs:  # every value checked before the first sweep runs
        friction.replace(**{spec[0]: _values(spec)}).check()
    results = []
    for spec in specs:
        name, values = spec[0], _values(spec)
        if not args.quiet:
            print(f"sweeping {name} over {len(values)} values x {args.seeds} seeds", file=sys.stderr)
        results.append(sweep(scene, rule, name, values, seeds=args.seeds, seed=args.seed, friction=friction,
                             max_steps=args.max_steps, progress=not args.quiet))
    out = {"scene": "cylinder", "rule": rule.name, "fixed": friction.as_dict(), "sweeps": results}
    if args.plot:
        plot_sweeps(results, args.plot, measured={k: MEASURED_MU[k] for k in ("mu_grain", "mu_floor")})
        out["plot"] = args.plot
    return out


def _sweep_text(out):
    lines = []
    for r in out["sweeps"]:
        lines.append(f"{r['param']:>9}   width mm (sem)    height mm (sem)   edge")
        for i, v in enumerate(r["values"]):
            lines.append(f"{v:9.3f}  {r['width_mm']['mean'][i]:7.2f} ({r['width_mm']['sem'][i]:.2f})"
                         f"   {r['height_mm']['mean'][i]:7.2f} ({r['height_mm']['sem'][i]:.2f})"
                         f"   {'EDGE' if r['edge_hit_fraction'][i] > 0 else ''}")
    if "plot" in out:
        lines.append(f"plot written to {out['plot']}")
    return "\n".join(lines)


_SCENE_FLAGS = {
    "cylinder": ("width_cells", "height_cells", "domain_width_cells", "lift_speed"),
    "tilt": ("tilt_substrate", "tilt_layers"),
    "hourglass": (),
    "cylinder3d": (),
}


def _check_flags(args):
    """Refuse flags that the chosen scene would silently ignore."""
    for scene, flags in _SCENE_FLAGS.items():
        if scene == args.scene:
            continue
        for f in flags:
            if getattr(args, f) is not None:
                raise ValueError(f"--{f.replace('_', '-')} applies to the {scene} scene, not {args.scene}")
    if args.scene == "tilt":
        for f in ("plot", "animate", "seeds", "max_steps", "backend"):
            if getattr(args, f) is not None:
                raise ValueError(f"--{f.replace('_', '-')} does not apply to the tilt scene (its result is one onset"
                                 " and one stop angle, from a grid of angles on one lattice)")
    friction = args.rule.startswith("friction")  # friction, or friction3d on the 3D scene
    for f in ("mu_grain", "mu_floor", "mu_wall", "disorder") + DYNAMIC:
        if getattr(args, f) is not None and not friction:
            raise ValueError(f"--{f.replace('_', '-')} is a friction-rule option; the {args.rule} rule does not"
                             " read it")

    if args.scene == "tilt" and args.disorder is not None:
        raise ValueError("--disorder is not available for the tilt scene (it measures the angles of one mu)")


def _make_scene(args):
    if args.scene == "cylinder":
        width = 21 if args.width_cells is None else args.width_cells
        height = 14 if args.height_cells is None else args.height_cells
        # The friction rule has no run-out bound; give it three block heights of floor each side.
        margin = height * (3 if args.rule == "friction" else 1)
        return scenes.cylinder(width, height, margin=margin,
                               domain_width=args.domain_width_cells, lift_speed=args.lift_speed)
    if args.scene == "cylinder3d":
        # The 3D friction rule has no run-out bound: the calibration's floor of 17 cells around the pipe.
        return scenes.cylinder3d(margin=17 if args.rule in ("friction", "friction3d") else None)
    return scenes.hourglass()


def _friction(args) -> Friction:
    """The :class:`jaxca.Friction` of the command line, checked once: Table 4 where a flag is not given, the
    dynamic coefficients equal to the static ones where theirs is not given."""
    try:
        return Friction(**_given_friction(args)).check()
    except ValueError as e:  # name the flags, not the fields
        raise ValueError(_flag_text(str(e))) from None


def _flag_text(text: str) -> str:
    """A message about :class:`jaxca.Friction` fields, naming their command-line flags instead."""
    names = "|".join(rf"\b{n}\b" for n in sorted(FRICTION_FLAGS, key=len, reverse=True))
    return re.sub(names, lambda m: FRICTION_FLAGS[m.group(0)], text)


def _friction_rule(rule, args):
    """``rule`` in the form the command line asks for: with disorder if --disorder is given, with dynamic
    friction if a dynamic coefficient is."""
    if args.disorder is not None:
        rule = with_disorder(rule)
    if any(getattr(args, n) is not None for n in DYNAMIC):
        rule = with_dynamic(rule)
    return rule


def run_tilt(args) -> dict:
    if args.rule != "friction":
        raise ValueError("the tilt scene measures friction: use --rule friction")
    t0 = time.perf_counter()
    substrate = args.tilt_substrate or "floor"
    layers = args.tilt_layers or 1
    friction = _friction(args)
    out = tilt_angles(get_rule("friction"), friction, substrate=substrate, layers=layers)
    return {"scene": "tilt", "rule": "friction", "substrate": substrate, "layers": layers, **out,
            "params": friction.as_dict(), "wall_s": time.perf_counter() - t0}


def run_simulate(args) -> dict:
    _check_flags(args)
    if args.plot:
        check_file(args.plot, ".png", "--plot")
    if args.animate:
        check_file(args.animate, ".gif", "--animate")
    if args.scene == "tilt":
        return run_tilt(args)
    args.seeds = 256 if args.seeds is None else args.seeds
    args.max_steps = 2000 if args.max_steps is None else args.max_steps
    args.backend = args.backend or "dense"
    scene = _make_scene(args)
    if args.mu_wall is not None or args.mu_wall_dynamic is not None:
        check_mu_wall_read(scene)
    rule = get_rule({"moore": "moore3d", "friction": "friction3d"}.get(args.rule, args.rule)
                    if scene.ndim == 3 else args.rule)
    if rule.param_names:
        rule = _friction_rule(rule, args)
    params = {"friction": _friction(args)} if "friction" in rule.param_names else None
    t0 = time.perf_counter()
    res = simulate(scene, rule, seeds=args.seeds, seed=args.seed, max_steps=args.max_steps,
                   params=params, progress=not args.quiet, backend=args.backend)
    wall = time.perf_counter() - t0
    region = res.occ if scene.ndim == 3 else metrics.crop(res.occ, scene.region)
    out = {
        "scene": scene.name,
        "rule": rule.name,
        "backend": args.backend,
        "seeds": args.seeds,
        "seed": args.seed,
        "shape_cells": list(scene.shape),
        "grains": scene.n_grains,
        **(metrics.crest3d(res.occ) if scene.ndim == 3 else metrics.crest(region)),
        "settled": res.all_settled,
        "settled_fraction": float(res.settled.mean()),
        "steps": res.steps,
        "settle_steps": {"mean": float(res.settle_step.mean()), "max": int(res.settle_step.max())},
        "mass_conserved": res.mass_conserved,
        "edge_hit": bool(res.edge_hit.any()),
        "edge_hit_fraction": float(res.edge_hit.mean()),
        "params": _params_json(res.params),
        "wall_s": wall,
    }
    if scene.name == "hourglass":
        out["relief_cells"] = metrics.summary(metrics.relief_cells(region))
        out["flank_angle_deg"] = metrics.summary(metrics.flank_angle_deg(region))
    if args.plot:
        from jaxca.plotting import plot_heap3d, plot_result  # matplotlib, deferred to the runs that draw

        if scene.ndim == 3:
            plot_heap3d(res.occ[0], args.plot, title=f"{scene.name}, {rule.name} rule, member 0")
        else:
            plot_result(res, args.plot, title=f"{scene.name}, {rule.name} rule, {args.seeds} seeds",
                        target=CREST_MM if scene.name == "cylinder" else None)
        out["plot"] = args.plot
    if args.animate:
        from jaxca.plotting import animate  # matplotlib, deferred to the runs that draw

        frames = trajectory(scene, rule, seed=args.seed, params=params, max_steps=args.max_steps,
                            every=args.animate_every)
        target = CREST_MM if scene.name.startswith("cylinder") else None  # the rice crest (Table 3)
        animate(frames, args.animate, scene=scene, title=f"{scene.name}, {rule.name}", target=target)
        out["animation"] = {"path": args.animate, "frames": len(frames)}
    return out


def _params_json(params) -> dict:
    """A run's traced parameters as flat JSON, the friction fields by name (member 0's values)."""
    out = {}
    for k, v in params.items():
        out.update(v.at(0).as_dict() if isinstance(v, Friction) else {k: float(v[0])})
    return out


def _text(out: dict) -> str:
    if out["scene"] == "tilt":
        angle = lambda a: "none below 80 deg" if a is None else f"{a:.2f} deg"  # noqa: E731
        return (f"tilt test ({out['substrate']}, {out['layers']} layer(s)): a layer at rest starts to slide at"
                f" {angle(out['onset_deg'])}, atan(mu = {out['mu']:g}) = {out['atan_mu_deg']:.2f} deg; a sliding"
                f" layer stops below {angle(out['stop_deg'])}, atan(mu_dynamic = {out['mu_dynamic']:g}) ="
                f" {out['atan_mu_dynamic_deg']:.2f} deg (grid {out['resolution_deg']} deg)")
    w, h = out["width_mm"], out["height_mm"]
    size = "diameter    " if len(out["shape_cells"]) == 3 else "crest width "
    lines = [
        f"{out['scene']} / {out['rule']}: {out['seeds']} seeds, {out['grains']} grains, lattice {out['shape_cells']}",
        f"  {size} {w['mean']:7.2f} mm  (std {w['std']:.2f}, sem {w['sem']:.2f})"
        + (f", anisotropy {out['anisotropy']['mean']:.3f}" if "anisotropy" in out else ""),
        f"  crest height {h['mean']:7.2f} mm  (std {h['std']:.2f}, sem {h['sem']:.2f})",
        f"  steps {out['steps']}, settled: {out['settled']} ({100 * out['settled_fraction']:.0f} % of runs),"
        f" mass conserved: {out['mass_conserved']}, wall {out['wall_s']:.2f} s",
    ]
    if "relief_cells" in out:
        lines.append(f"  relief {out['relief_cells']['mean']:.2f} cells, flank angle {out['flank_angle_deg']['mean']:.1f} deg")
    if not out["settled"]:
        lines.append("  note: the ensemble had not settled at the step cap (--max-steps)")
    if out["edge_hit"]:
        lines.append(f"  WARNING: grains reached the domain edge in {100 * out['edge_hit_fraction']:.0f} % of runs;"
                     " widen the domain (--domain-width-cells)")
    if "plot" in out:
        lines.append(f"  plot written to {out['plot']}")
    if "animation" in out:
        lines.append(f"  animation written to {out['animation']['path']} ({out['animation']['frames']} frames)")
    return "\n".join(lines)


JOBS = {"simulate": lambda a: run_simulate(a), "sweep": lambda a: run_sweep(a), "bench": lambda a: run_bench(a)}


def _render(args, out) -> str:
    if args.command == "sweep":
        return _sweep_text(out)
    if args.command == "bench":
        from jaxca import bench

        return bench.markdown(out)
    return _text(out)


def main(argv=None) -> int:
    return run_main(build_parser(), argv, lambda a: JOBS[a.command](a), _render)
