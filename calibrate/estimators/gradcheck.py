"""Gradient check: both estimators against finite differences of the exact-ensemble loss.

At each point mu and for each coefficient theta it measures d(loss)/d(theta)
of the loss of the ensemble-mean crest (:func:`calibrate.loss.loss`, target
155 x 30 mm by default) four ways:

* ``fd``: central finite differences of the *exact* CA with common random
  numbers (the same ``seeds`` keys at mu - h and mu + h); its standard
  error comes from the members' paired differences (delta method:
  ``dL ~ L_W dW + L_H dH`` per member);
* ``relaxed``: ``jax.grad`` of the relaxed model's own loss
  (:func:`calibrate.estimators.relaxed.relaxed_gradient`, deterministic);
* ``relaxed_exact_residual``: the relaxed Jacobian applied to the exact
  crest's residual, the gradient :func:`calibrate.fit.relaxed_fit` uses;
* ``score``: the score-function estimator (:mod:`calibrate.estimators.score`),
  ``seeds`` members split into ``batches`` for its standard error.

``python -m calibrate gradcheck [--seeds 1024] [--json] [--out DIR]``
prints the table (bias = estimate - fd) and a sign test.
"""
from __future__ import annotations

import sys
import time

import jax
import numpy as np

from calibrate.judge import crest_at, default_scene
from calibrate.loss import loss
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.estimators.score import score_gradient
from calibrate.targets import EXPERIMENT, Target
from jaxca.paper import MEASURED_MU

POINTS = ({"mu_grain": 0.9, "mu_floor": 0.25}, {"mu_grain": 0.6, "mu_floor": 0.3}, {"mu_grain": 1.2, "mu_floor": 0.2})
"""Where the default check is made: on the steep width-vs-mu_floor flank and
at low and high mu_grain (the exact crest is flat at the measured mu)."""

NAMES = ("mu_grain", "mu_floor")


def _fd(points, h, seeds, seed, target, scene, progress):
    """Exact central differences, all points and coefficients in one compiled ensemble."""
    cands = []
    for pt in points:
        for n in NAMES:
            for s in (-1, 1):
                cands.append({**MEASURED_MU, **pt, n: pt[n] + s * h})
    ev = crest_at(cands, seeds=seeds, seed=seed, scene=scene, progress=progress)
    out = []
    for i in range(len(points)):
        row = {}
        for j, n in enumerate(NAMES):
            lo, hi = 4 * i + 2 * j, 4 * i + 2 * j + 1
            lw, lh, uw, uh = ev["width_all"][lo], ev["height_all"][lo], ev["width_all"][hi], ev["height_all"][hi]
            g = (loss(uw.mean(), uh.mean(), target) - loss(lw.mean(), lh.mean(), target)) / (2 * h)
            mw, mh = (lw.mean() + uw.mean()) / 2, (lh.mean() + uh.mean()) / 2
            a, b = (float(v) for v in jax.grad(loss, argnums=(0, 1))(float(mw), float(mh), target))
            per = (a * (uw - lw) + b * (uh - lh)) / (2 * h)
            row[n] = {"value": float(g), "sem": float(per.std(ddof=1) / np.sqrt(len(per))),
                      "crest_minus": [float(lw.mean()), float(lh.mean())],
                      "crest_plus": [float(uw.mean()), float(uh.mean())]}
        out.append(row)
    return out, ev


def gradient_check(points=POINTS, *, seeds=1024, batches=8, h=0.05, tau_relaxed=0.5, tau_score=0.05, steps=150,
                   seed=0, target: Target = EXPERIMENT, scene=None, progress=True) -> dict:
    """Run the check (module docstring); returns a JSON-able dict with one row per point and coefficient."""
    if seeds < 2 * batches or batches < 2:
        raise ValueError(f"need batches >= 2 and seeds >= 2 batches, got seeds={seeds}, batches={batches}")
    scene = scene or default_scene()
    t0 = time.perf_counter()
    say = (lambda m: print(m, file=sys.stderr)) if progress else (lambda m: None)
    fd, _ = _fd(points, h, seeds, seed, target, scene, progress)
    t_fd = time.perf_counter() - t0
    say(f"exact finite differences: {len(points) * 4} x {seeds} members, {t_fd:.0f} s")
    rows = []
    t_rel = t_score = 0.0
    for i, pt in enumerate(points):
        mu = dict(MEASURED_MU, **pt)
        t = time.perf_counter()
        rel = relaxed_gradient(scene, {**mu, "tau": tau_relaxed}, target=target, steps=steps)
        ex = crest_at([mu], seeds=seeds, seed=seed, scene=scene)
        rel_x = relaxed_gradient(scene, {**mu, "tau": tau_relaxed}, target=target, steps=steps,
                                 exact_crest=(float(ex["width_mm"][0]), float(ex["height_mm"][0])))
        t_rel += time.perf_counter() - t
        t = time.perf_counter()
        per = seeds // batches
        sc = [score_gradient(scene, {**mu, "tau": tau_score}, target=target, seeds=per, seed=seed + 1000 * (b + 1),
                             steps=steps)["grad"] for b in range(batches)]
        t_score += time.perf_counter() - t
        say(f"point {i + 1}/{len(points)} {pt}: relaxed and score done, {time.perf_counter() - t0:.0f} s")
        for n in NAMES:
            s = np.array([g[n] for g in sc])
            f = fd[i][n]
            row = {"point": pt, "coefficient": n, "fd": f["value"], "fd_sem": f["sem"],
                   "fd_crest_minus": f["crest_minus"], "fd_crest_plus": f["crest_plus"],
                   "relaxed": rel["grad"][n], "relaxed_exact_residual": rel_x["grad"][n],
                   "score": float(s.mean()), "score_sem": float(s.std(ddof=1) / np.sqrt(len(s))),
                   "relaxed_crest": [rel["width_mm"], rel["height_mm"]],
                   "exact_crest": [float(ex["width_mm"][0]), float(ex["height_mm"][0])]}
            clear = abs(f["value"]) > 2 * f["sem"] and f["value"] != 0
            for k in ("relaxed", "relaxed_exact_residual", "score"):
                row[f"{k}_bias"] = row[k] - f["value"]
                row[f"{k}_sign_ok"] = bool(np.sign(row[k]) == np.sign(f["value"])) if clear else None
            rows.append(row)
    return {"rows": rows, "seeds": seeds, "batches": batches, "h": h, "tau_relaxed": tau_relaxed,
            "tau_score": tau_score, "steps": steps, "target": [target.width_mm, target.height_mm],
            "wall_s": {"fd": t_fd, "relaxed": t_rel, "score": t_score, "total": time.perf_counter() - t0}}


def table(result) -> str:
    """Markdown table of :func:`gradient_check`'s rows."""
    lines = ["| point (mu_grain, mu_floor) | d/d | exact FD +- sem | relaxed (bias) | relaxed J, exact residual"
             " (bias) | score +- sem (bias) | signs r / rx / s |",
             "|---|---|---|---|---|---|---|"]
    mark = {True: "ok", False: "WRONG", None: "-"}
    for r in result["rows"]:
        p = r["point"]
        lines.append(
            f"| ({p['mu_grain']}, {p['mu_floor']}) | {r['coefficient']} | {r['fd']:+.4f} +- {r['fd_sem']:.4f} |"
            f" {r['relaxed']:+.4f} ({r['relaxed_bias']:+.4f}) |"
            f" {r['relaxed_exact_residual']:+.4f} ({r['relaxed_exact_residual_bias']:+.4f}) |"
            f" {r['score']:+.4f} +- {r['score_sem']:.4f} ({r['score_bias']:+.4f}) |"
            f" {mark[r['relaxed_sign_ok']]} / {mark[r['relaxed_exact_residual_sign_ok']]} /"
            f" {mark[r['score_sign_ok']]} |")
    return "\n".join(lines)
