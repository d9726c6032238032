"""``python -m calibrate fit ...``: fit friction coefficients to a crest (see --help)."""
from __future__ import annotations

import argparse
import json
import os

from calibrate.fit import grid_fit, plot_fit, score_fit
from calibrate.targets import Target
from jaxca.cli import OneLineParser, run_main


def build_parser():
    p = OneLineParser(prog="python -m calibrate", description="Calibrate the friction CA against a measured crest.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    f = sub.add_parser("fit", help="fit mu to a crest; the fitted mu is checked on the exact CA",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    f.add_argument("--target-width-mm", type=float, default=155.0, help="crest width to match (Table 3)")
    f.add_argument("--target-height-mm", type=float, default=30.0, help="crest height to match (Table 3)")
    f.add_argument("--width-weight", type=float, default=1.0, help="loss weight of the width error")
    f.add_argument("--height-weight", type=float, default=1.0, help="loss weight of the height error")
    f.add_argument("--method", choices=("grid", "score"), default="grid",
                   help="grid: gradient-free search on the exact CA; score: Adam on the score-function gradient")
    f.add_argument("--fit", default="mu_grain,mu_floor", help="comma-separated coefficients to fit")
    f.add_argument("--points", type=int, default=7, help="grid points per coefficient per round")
    f.add_argument("--iters", type=int, default=None, help="refinement rounds (grid, default 3) or Adam steps"
                   " (score, default 10)")
    f.add_argument("--lr", type=float, default=0.1, help="score: Adam learning rate (in sigmoid-bounded units)")
    f.add_argument("--tau-start", type=float, default=0.05, help="score: initial temperature, grain weights")
    f.add_argument("--tau-end", type=float, default=0.01, help="score: final temperature (geometric annealing)")
    f.add_argument("--steps", type=int, default=150, help="score: fixed horizon of every stochastic run")
    f.add_argument("--resume", action="store_true", help="score: continue from --out DIR/checkpoint.npz")
    f.add_argument("--seeds", type=int, default=32, help="ensemble size per evaluation during the search")
    f.add_argument("--validate-seeds", type=int, default=256, help="ensemble size of the final exact check")
    f.add_argument("--seed", type=int, default=0, help="base seed")
    f.add_argument("--json", action="store_true", help="print one JSON object")
    f.add_argument("--out", default=None, help="folder for fit.json and fit.png")
    f.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return p


def run_fit(args) -> dict:
    target = Target(args.target_width_mm, args.target_height_mm, args.width_weight, args.height_weight)
    names = tuple(n.strip() for n in args.fit.split(",") if n.strip())
    if not 0 <= args.seed < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {args.seed}")
    if args.resume and not args.out:
        raise ValueError("--resume needs --out DIR (the checkpoint lives there)")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
    if args.method == "grid":
        res = grid_fit(target, names, points=args.points, rounds=args.iters or 3, seeds=args.seeds,
                       validate_seeds=args.validate_seeds, seed=args.seed, progress=not args.quiet)
    else:
        ck = os.path.join(args.out, "checkpoint.npz") if args.out else None
        res = score_fit(target, names, iters=args.iters or 10, seeds=args.seeds, lr=args.lr,
                        tau=(args.tau_start, args.tau_end), steps=args.steps,
                        validate_seeds=args.validate_seeds, seed=args.seed, checkpoint=ck,
                        resume=args.resume, progress=not args.quiet)
    out = res.to_json()
    out["target"] = {"width_mm": target.width_mm, "height_mm": target.height_mm}
    if args.out:
        with open(os.path.join(args.out, "fit.json"), "w") as fh:
            json.dump(out, fh, indent=2)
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
    if out["exact"]["edge_hit_fraction"] > 0:
        lines.append("  WARNING: grains reached the domain edge at the fit")
    return "\n".join(lines)


def main(argv=None) -> int:
    return run_main(build_parser(), argv, run_fit, _text)
