"""The quenched score-function estimator's two measurements (docs/gradcheck/quenched_score.md).

    python docs/gradcheck/quenched_score/run.py bias   # estimate against a CRN finite difference, tiny 2D scenes
    python docs/gradcheck/quenched_score/run.py cost   # sem^2 x seconds per gradient against fd_small, small scenes

Each writes ``<name>.json`` next to this file and prints a markdown table.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from calibrate.estimators.gradcheck import paired_fd
from calibrate.estimators.quenched_score import compiled_members, estimate
from calibrate.judge import SIGMA, crest_at, small_scene
from jaxca import scenes, simulate
from jaxca.coefficients import Friction
from jaxca.engine import ensemble_keys, resolve_params
from jaxca.rules import threshold_rule

HERE = Path(__file__).parent
H = 0.01
"""The reference finite difference's half step.  The gradient check's 0.05 is biased here: the disorder smooths the
crest in mu_c over about sigma mu_c (0.06 at mu_floor 0.3), and 0.05 is not small against it (the bias table
shows both)."""
H_CHECK = 0.05
"""The gradient check's half step, for comparison."""


def score_members(scene, fr, n, seed, steps, chunk=8192):
    """Per-member arrays of :func:`compiled_members` for ``n`` members, in chunks of ``chunk``."""
    rule = threshold_rule(scene.ndim, True, fr.dynamic)
    params = jax.tree.map(lambda v: v[0], resolve_params(scene, rule, {"friction": fr}, 1))
    run = compiled_members(scene, steps, fr.dynamic)
    parts = [run(ensemble_keys(seed, min(chunk, n - s), start=s), params) for s in range(0, n, chunk)]
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}


def fd(scene, fr, name, n, seed, tie_wall=False, h=None):
    """CRN central difference of the exact ensemble in ``name`` (mu_wall moved along where ``tie_wall``), half
    step ``h`` (default :data:`H`): ``([dW, dH], [semW, semH])``."""
    h = H if h is None else h
    base = getattr(fr, name)
    cands = []
    for s in (-1, 1):
        ch = {name: base + s * h}
        if tie_wall:
            ch["mu_wall"] = fr.mu_wall + s * h
        cands.append(fr.replace(**ch))
    ev = crest_at(Friction.stack(cands), seeds=n, seed=seed, scene=scene)
    out = []
    for q in ("width", "height"):
        d = (np.asarray(ev[f"{q}_all"][1], np.float64) - np.asarray(ev[f"{q}_all"][0], np.float64)) / (2 * h)
        out.append((float(d.mean()), float(d.std(ddof=1) / np.sqrt(n))))
    assert float(np.min(ev["settled"])) == 1.0 and float(np.max(ev["edge_hit"])) == 0.0
    return [o[0] for o in out], [o[1] for o in out]


def bias(n_fd=2 ** 16, n_score=2 ** 16):
    tiny = scenes.cylinder(5, 4, margin=8)
    cases = [
        ("tiny, no walls", tiny, Friction(mu_grain=0.6, mu_floor=0.3, sigma=SIGMA), 30),
        ("tiny, no walls", tiny, Friction(mu_grain=0.9, mu_floor=0.43, sigma=SIGMA), 30),
        ("tiny, pipe lifted at 0.1 row/step", scenes.cylinder(5, 4, margin=8, lift_speed=0.1),
         Friction(mu_grain=0.6, mu_floor=0.3, mu_wall=0.3, sigma=SIGMA), 80),
    ]
    rows = []
    for label, sc, fr, steps in cases:
        t = time.perf_counter()
        m = score_members(sc, fr, n_score, seed=1, steps=steps)
        est = estimate(m, fr, False)
        t_score = time.perf_counter() - t
        for name in ("mu_grain", "mu_floor"):
            t = time.perf_counter()
            v, s = fd(sc, fr, name, n_fd, seed=2)
            v05, s05 = fd(sc, fr, name, n_fd // 2, seed=3, h=H_CHECK)
            row = {"scene": label, "shape": list(sc.shape), "steps": steps,
                   "point": {"mu_grain": fr.mu_grain, "mu_floor": fr.mu_floor, "mu_wall": fr.mu_wall},
                   "coefficient": name, "score": est["dcrest"][name], "score_sem": est["dcrest_sem"][name],
                   "score_seeds": n_score, "settled_fraction": est["settled_fraction"],
                   "mixed_fraction": est["mixed_fraction"][name], "fd": v, "fd_sem": s, "fd_seeds": n_fd, "h": H,
                   "fd_h05": v05, "fd_h05_sem": s05, "fd_h05_seeds": n_fd // 2, "score_s": t_score}
            if sc.has_solid and name == "mu_floor":
                row["fd_wall_tied"], row["fd_wall_tied_sem"] = fd(sc, fr, name, n_fd, seed=2, tie_wall=True)
            row["fd_s"] = time.perf_counter() - t
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    (HERE / "bias.json").write_text(json.dumps(rows, indent=1))
    print(bias_table(rows))


def bias_table(rows):
    out = [f"| scene | point (g, f) | d/d | crest | score +- sem | FD h {H} +- sem | z | FD h {H_CHECK} +- sem |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for qi, q in enumerate(("width", "height")):
            z = (r["score"][qi] - r["fd"][qi]) / np.hypot(r["score_sem"][qi], r["fd_sem"][qi])
            extra = ""
            if "fd_wall_tied" in r:
                extra = f" (mu_wall tied: {r['fd_wall_tied'][qi]:+.2f} +- {r['fd_wall_tied_sem'][qi]:.2f})"
            out.append(f"| {r['scene']} | ({r['point']['mu_grain']}, {r['point']['mu_floor']}) | {r['coefficient']} |"
                       f" {q} | {r['score'][qi]:+.2f} +- {r['score_sem'][qi]:.2f} |"
                       f" {r['fd'][qi]:+.2f} +- {r['fd_sem'][qi]:.2f}{extra} | {z:+.1f} |"
                       f" {r['fd_h05'][qi]:+.2f} +- {r['fd_h05_sem'][qi]:.2f} |")
    return "\n".join(out)


def _timed(fn, repeats=2):
    fn()  # warm-up: compilation
    t = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    return out, (time.perf_counter() - t) / repeats


def cost(n_score=256, n_fd=64):
    """sem^2 x seconds per gradient (both coefficients), the quenched score and fd_small's CRN central difference."""
    cases = [("small 2D", small_scene(2), {"mu_grain": 0.9, "mu_floor": 0.43}),
             ("small 3D", small_scene(3), {"mu_grain": 0.48, "mu_floor": 0.43})]
    rows = []
    for label, sc, pt in cases:
        fr = Friction(**pt, mu_wall=pt["mu_floor"], sigma=SIGMA)
        pilot = simulate(sc, threshold_rule(sc.ndim, True), seeds=64, seed=5, params={"friction": fr}, max_steps=3000)
        steps = int(1.5 * pilot.settle_step.max()) + 10  # a horizon past the pilot's slowest member
        m, t_score = _timed(lambda: score_members(sc, fr, n_score, seed=7, steps=steps))
        est = estimate(m, fr, False)

        def fd_small():
            d, _ = paired_fd([pt], h=H_CHECK, sigma=SIGMA, seeds=n_fd, seed=8, scene=sc)
            return d

        d, t_fd = _timed(fd_small)
        row = {"scene": label, "shape": list(sc.shape), "point": pt, "steps": steps,
               "settled_fraction": est["settled_fraction"], "score_seeds": n_score, "score_s": t_score,
               "fd_seeds": n_fd, "fd_runs": 4 * n_fd, "fd_s": t_fd, "entries": []}
        for name in ("mu_grain", "mu_floor"):
            for qi, q in enumerate(("width", "height")):
                x = d[(0, name, q)]
                fd_v, fd_sem = float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x)))
                sv, ss = est["dcrest"][name][qi], est["dcrest_sem"][name][qi]
                row["entries"].append({"coefficient": name, "quantity": q, "score": sv, "score_sem": ss,
                                       "score_cost": ss ** 2 * t_score, "fd": fd_v, "fd_sem": fd_sem,
                                       "fd_cost": fd_sem ** 2 * t_fd})
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    (HERE / "cost.json").write_text(json.dumps(rows, indent=1))
    print(cost_table(rows))


def cost_table(rows):
    out = ["| scene | d/d | crest | score +- sem | fd_small +- sem | score sem^2 x s | fd_small sem^2 x s | ratio |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for e in r["entries"]:
            out.append(f"| {r['scene']} | {e['coefficient']} | {e['quantity']} | {e['score']:+.1f} +- {e['score_sem']:.1f}"
                       f" | {e['fd']:+.1f} +- {e['fd_sem']:.1f} | {e['score_cost']:.3g} | {e['fd_cost']:.3g} |"
                       f" {e['score_cost'] / e['fd_cost']:.2g} |" if e["fd_cost"] > 0 else
                       f"| {r['scene']} | {e['coefficient']} | {e['quantity']} | {e['score']:+.1f} +- {e['score_sem']:.1f}"
                       f" | {e['fd']:+.1f} +- 0 | {e['score_cost']:.3g} | 0 | - |")
    out.append("")
    out += [f"{r['scene']} {r['shape']}: score {r['score_seeds']} members x {r['steps']} steps in {r['score_s']:.2f} s"
            f" (settled {r['settled_fraction']:.0%}); fd_small {r['fd_runs']} runs to rest in {r['fd_s']:.2f} s"
            for r in rows]
    return "\n".join(out)


if __name__ == "__main__":
    {"bias": bias, "cost": cost}[sys.argv[1]]()
