"""Gradient check on the disordered CA: every estimator against exact finite differences.

**Reference.** At each point mu = (mu_grain, mu_floor) and for each
coefficient theta, the central finite difference of the *exact* disordered
ensemble (:data:`jaxca.rules.FRICTION_DISORDER` / ``FRICTION3D_DISORDER``,
sigma ``disorder``) with common random numbers: the same keys, so the same
quenched fields, at theta - h and theta + h.  Per member the paired
difference ``(q(theta + h) - q(theta - h)) / 2h`` of the crest width and
height ``q``; the entry is their mean and its standard error their spread.
Seeds are added in batches (new keys each batch) until every entry that is
has ``sem <= REL_SEM`` of its value, or ``max_seeds`` is reached (an entry
that is 0 never gets there, so in practice most points run to
``max_seeds``).  An entry with ``|FD| < 3 sem`` at the largest ensemble is
reported but not scored.

**Estimators** (each of d width / d theta and d height / d theta, mm per
unit mu):

* ``fd_small`` -- the same CRN central difference on ``small_seeds``
  members with keys the reference never uses: the cheapest honest gradient
  (two coefficients cost four ensembles);
* ``twin`` -- the Jacobian of the disordered rule's mean-field twin
  (:func:`calibrate.estimators.relaxed.relaxed_gradient` with ``disorder``),
  deterministic;
* ``pathwise`` -- straight-through along exact disordered trajectories
  (:mod:`calibrate.estimators.pathwise`);
* ``score`` -- the score-function estimator of the random-decision rule
  (:mod:`calibrate.estimators.score`, slide probability sigmoid(E / tau));
* ``coupled`` -- the coupled-alternative-path estimator of the same
  random-decision rule (:mod:`calibrate.estimators.coupled`);
* ``quenched_score`` -- the score function of the quenched disordered CA
  itself, the model of the reference (:mod:`calibrate.estimators.quenched_score`;
  it holds mu_wall, which the check's points tie to mu_floor).

``score`` and ``coupled`` differentiate a different model (per-step random decisions,
not the quenched field); their bias against the reference is measured here
as for the others.  Each estimator's bias (estimate - FD), its own standard
error (the variance; 0 for the deterministic twin), and its wall time per
point after warm-up are recorded; the score per estimator is the fraction of
scored entries with the right sign and the median relative error
``|estimate - FD| / |FD|``; an estimate within ``ZERO_REL`` of |FD| of 0
has no sign and counts as wrong.  The default gradient is, among the
estimators that meet the bar (>= 90 % signs right, median relative
error <= 30 %), the one with the best accuracy per second (1 / (median
relative error x seconds per gradient)), if any meets it.

``python -m calibrate gradcheck [--dim 2|3] [--out DIR]`` runs it and
writes ``gradcheck_<dim>d.json``, ``.md`` and ``.png`` (estimate against FD).
"""
from __future__ import annotations

import sys
import time

import numpy as np

from calibrate.judge import SIGMA, crest_at, default_scene, small_scene
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import Friction, check_field
from jaxca.timing import timed

NAMES = ("mu_grain", "mu_floor")
QUENCHED_STEPS = {2: 400, 3: 100}
"""The quenched score's fixed horizon per dimension (steps).  Measured: on the calibration scene at mu (0.3, 0.3),
below every point of the 2D grid, all 256 members have settled by step 400; on the small 3D scene the slowest of
64 members at (0.48, 0.43) settles by step 16 (docs/gradcheck/cost_scaling.md)."""
QUANTITIES = ("width", "height")
DEFAULTS = {"h": 0.05, "batch": 128, "max_seeds": 512}
"""The check's settings unless told: the finite-difference half step, and the reference's members per round and
at most per point."""
GRID_2D = tuple({"mu_grain": g, "mu_floor": f} for g in (0.6, 0.9, 1.2) for f in (0.2, 0.3, 0.43))
"""The 3 x 3 grid of the 2D check."""
POINTS_3D = ({"mu_grain": 0.4, "mu_floor": 0.43}, {"mu_grain": 0.48, "mu_floor": 0.43},
             {"mu_grain": 0.6, "mu_floor": 0.43}, {"mu_grain": 0.48, "mu_floor": 0.3})
"""The 3D points: around the mu_grain where the 3D disordered crest meets 155 x 30 mm (FINDINGS section 6)."""
REF_KEYS = ("fd", "sem", "seeds", "scored", "converged", "edge_hit", "unsettled")
"""The fields of a reference entry (kept in each row)."""
ZERO_REL = 1e-3
"""An estimate within this fraction of |FD| of 0 has no sign."""
REL_SEM = 0.10
"""The reference's target: sem at most this fraction of the FD's value."""
CLEAR = 3.0
"""An FD entry is scored when |FD| >= CLEAR sem."""
SIGN_BAR, REL_BAR = 0.90, 0.30
"""The bar for the default gradient: signs right in >= 90 % of scored entries, median rel. error <= 30 %."""


def _say(progress):
    return (lambda m: print(m, file=sys.stderr, flush=True)) if progress else (lambda m: None)


def _friction(pt, sigma=0.0, **shift):
    """The coefficients of a check point ``{mu_grain, mu_floor}`` (mu_wall = mu_floor), moved by ``shift``."""
    mu = {**pt, **shift}
    return Friction(mu_grain=mu["mu_grain"], mu_floor=mu["mu_floor"], mu_wall=mu["mu_floor"], sigma=sigma)


def _cands(pt, h, sigma):
    return [_friction(pt, sigma, **{n: pt[n] + s * h}) for n in NAMES for s in (-1, 1)]


def paired_fd(points, *, h, sigma, seeds, seed, scene, max_steps=3000):
    """Per-member CRN central differences at every point: ``{(i, name, quantity): (seeds,) array}``, and crests."""
    cands = [c for pt in points for c in _cands(pt, h, sigma)]
    ev = crest_at(Friction.stack(cands), seeds=seeds, seed=seed, scene=scene, max_steps=max_steps)
    out = {}
    for i in range(len(points)):
        for j, n in enumerate(NAMES):
            lo, hi = 4 * i + 2 * j, 4 * i + 2 * j + 1
            for q in QUANTITIES:
                a = ev[f"{q}_all"]
                out[(i, n, q)] = (np.asarray(a[hi], np.float64) - np.asarray(a[lo], np.float64)) / (2 * h)
    return out, ev


def _summary(d):
    n = len(d)
    sem = float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("inf")
    return float(d.mean()), sem


def reference(points, *, h=DEFAULTS["h"], sigma=SIGMA, batch=DEFAULTS["batch"], max_seeds=DEFAULTS["max_seeds"],
              seed=0, scene=None, progress=True):
    """The adaptive CRN finite-difference reference (module docstring): ``{(i, name, quantity): entry}``.

    Each entry: ``fd``, ``sem``, ``seeds``, ``scored`` (|fd| >= 3 sem) and
    ``converged`` (sem <= REL_SEM |fd|).  Batches of ``batch`` members with
    fresh keys go to the points that still have an entry not converged,
    until ``max_seeds``.
    """
    say = _say(progress)
    diffs = {}
    todo = list(range(len(points)))
    b = 0
    edge = np.zeros(len(points))
    unsettled = np.zeros(len(points))
    while todo:
        t = time.perf_counter()
        d, ev = paired_fd([points[i] for i in todo], h=h, sigma=sigma, seeds=batch, seed=seed + 7919 * b,
                          scene=scene)
        for k_local, i in enumerate(todo):
            edge[i] = max(edge[i], float(np.max(ev["edge_hit"][4 * k_local: 4 * k_local + 4])))
            unsettled[i] = max(unsettled[i], 1.0 - float(np.min(ev["settled"][4 * k_local: 4 * k_local + 4])))
            for n in NAMES:
                for q in QUANTITIES:
                    key = (i, n, q)
                    diffs[key] = np.concatenate([diffs.get(key, np.zeros(0)), d[(k_local, n, q)]])
        b += 1
        n_now = b * batch

        def open_(i):  # an entry not converged yet: more members (up to max_seeds, where "not scored" is decided)
            return any(_summary(diffs[(i, n, q)])[1] > REL_SEM * abs(_summary(diffs[(i, n, q)])[0])
                       for n in NAMES for q in QUANTITIES)

        say(f"reference: {len(todo)} point(s) x {batch} more members ({n_now} each), {time.perf_counter() - t:.0f} s")
        todo = [i for i in todo if open_(i)] if n_now + batch <= max_seeds else []
    out = {}
    for key, d in diffs.items():
        m, s = _summary(d)
        out[key] = {"fd": m, "sem": s, "seeds": len(d), "scored": bool(abs(m) >= CLEAR * s and m != 0),
                    "converged": bool(s <= REL_SEM * abs(m)), "edge_hit": float(edge[key[0]]),
                    "unsettled": float(unsettled[key[0]])}
    return out


def score_entry(v, sem, ref):
    """One estimate against its reference entry: value, sem, bias, ``sign_ok`` and ``rel_err`` (None unscored).

    An estimate with ``|v| <= ZERO_REL |FD|`` has no sign (rounding noise
    around 0 is not a direction) and its sign counts as wrong."""
    fd = ref["fd"]
    signed = abs(v) > ZERO_REL * abs(fd)
    return {"value": v, "sem": sem, "bias": v - fd,
            "sign_ok": bool(signed and np.sign(v) == np.sign(fd)) if ref["scored"] else None,
            "rel_err": float(abs(v - fd) / abs(fd)) if ref["scored"] else None}


def estimators():
    """``{name: fn(scene, point, sigma, seed) -> {name: ([dW, dH], [semW, semH])}}`` (2D and 3D scenes)."""
    from calibrate.estimators.coupled import coupled_gradient
    from calibrate.estimators.pathwise import pathwise_gradient
    from calibrate.estimators.quenched_score import quenched_score_gradient
    from calibrate.estimators.relaxed import relaxed_gradient
    from calibrate.estimators.score import score_gradient

    def fd_small(scene, pt, sigma, seed, seeds=16, h=0.05):
        d, _ = paired_fd([pt], h=h, sigma=sigma, seeds=seeds, seed=seed, scene=scene)
        return {n: tuple(map(list, zip(*(_summary(d[(0, n, q)]) for q in QUANTITIES)))) for n in NAMES}

    def twin(scene, pt, sigma, seed, steps=150):
        r = relaxed_gradient(scene, _friction(pt, sigma), steps=steps)
        return {n: (r["dcrest"][n], [0.0, 0.0]) for n in NAMES}

    def pathwise(scene, pt, sigma, seed, seeds=32, steps=200):
        r = pathwise_gradient(scene, _friction(pt, sigma), seeds=seeds, seed=seed, steps=steps)
        return {n: (r["dcrest"][n], r["dcrest_sem"][n]) for n in NAMES}

    def score(scene, pt, sigma, seed, seeds=64, batches=4, tau=0.05, steps=150):
        per = seeds // batches
        runs = [score_gradient(scene, _friction(pt), tau=tau, seeds=per, seed=seed + 1000 * (b + 1), steps=steps)
                for b in range(batches)]
        out = {}
        for n in NAMES:
            a = np.array([r["dcrest"][n] for r in runs])
            out[n] = (a.mean(axis=0).tolist(), (a.std(axis=0, ddof=1) / np.sqrt(batches)).tolist())
        return out

    def quenched_score(scene, pt, sigma, seed, seeds=256):
        # The model the reference differentiates; run to a horizon every member settles by (settled_fraction)
        r = quenched_score_gradient(scene, _friction(pt, sigma), seeds=seeds, seed=seed,
                                    steps=QUENCHED_STEPS[scene.ndim])
        return {n: (r["dcrest"][n], r["dcrest_sem"][n]) for n in NAMES}

    def coupled(scene, pt, sigma, seed, seeds=64, tau=0.05, steps=150):
        r = coupled_gradient(scene, _friction(pt), tau=tau, seeds=seeds, seed=seed, steps=steps, names=NAMES)
        pick = lambda d, n: [d["width_mm"][n], d["height_mm"][n]]
        return {n: (pick(r["dcrest"], n), pick(r["dcrest_sem"], n)) for n in NAMES}

    return {"fd_small": fd_small, "score": score, "twin": twin, "pathwise": pathwise, "coupled": coupled,
            "quenched_score": quenched_score}


def check_settings(dim, *, sigma, h, batch, max_seeds):
    """Raise a one-line ``ValueError`` unless :func:`gradient_check` can run with these settings.

    ``dim`` 2 or 3; ``sigma`` a disorder width (:func:`jaxca.coefficients.check_field`)
    above 0 (at 0 the crest is a staircase in mu); ``h`` in (0, 0.1);
    ``batch >= 2`` and ``max_seeds >= batch``.  Cheap: a caller checks
    first, before it makes an output folder.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    check_field("sigma", sigma)
    if sigma <= 0:
        raise ValueError(f"the check needs a disorder width sigma > 0 (at 0 the crest is a staircase), got {sigma}")
    if not (np.isfinite(h) and 0 < h < 0.1):
        raise ValueError(f"h must be in (0, 0.1), got {h}")
    if batch < 2 or max_seeds < batch:
        raise ValueError(f"need batch >= 2 and max_seeds >= batch, got {batch}, {max_seeds}")


def gradient_check(dim=2, points=None, *, sigma=SIGMA, h=DEFAULTS["h"], batch=DEFAULTS["batch"],
                   max_seeds=DEFAULTS["max_seeds"], seed=0,
                   target: Target = EXPERIMENT, scene=None, only=None, reuse=None, progress=True) -> dict:
    """Run the check (module docstring); returns a JSON-able dict: ``rows``, ``summary``, ``default``.

    ``dim`` picks the default scene and points: 2D, the calibration scene
    and :data:`GRID_2D`; 3D, the small 3D scene (:func:`calibrate.judge.small_scene`)
    and :data:`POINTS_3D`.  ``only``: names of the estimators to run (all by default).  ``reuse``: an
    earlier result (its JSON); its reference is reused when it was made with the same scene, points,
    sigma, h and seeds, and so are the columns of its estimators that are not run again.
    """
    check_settings(dim, sigma=sigma, h=h, batch=batch, max_seeds=max_seeds)
    scene = scene or (default_scene() if dim == 2 else small_scene(3))
    points = list(points or (GRID_2D if dim == 2 else POINTS_3D))
    ests = estimators()
    if only is not None:
        if not only:
            raise ValueError(f"no estimator given; choose from {sorted(ests)}")
        unknown = set(only) - set(ests)
        if unknown:
            raise ValueError(f"unknown estimator(s) {sorted(unknown)}; choose from {sorted(ests)}")
        ests = {k: v for k, v in ests.items() if k in only}
    say = _say(progress)
    t0 = time.perf_counter()
    setup = {"dim": scene.ndim, "scene": {"name": scene.name, "shape": list(scene.shape),
                                          "grains": int(scene.n_grains)},
             "points": points, "sigma": sigma, "h": h, "batch": batch, "max_seeds": max_seeds, "seed": seed}
    if reuse is not None and not (isinstance(reuse, dict) and all(k in reuse for k in ("rows", "summary", "wall_s"))):
        raise ValueError("reuse: not a gradient check result (a JSON object with rows, summary and wall_s)")
    reused = reuse is not None and all(reuse.get(k) == v for k, v in setup.items())
    if reused:
        ref = {(i, r["coefficient"], r["quantity"]): {k: r[k] for k in REF_KEYS}
               for i, pt in enumerate(points) for r in reuse["rows"] if r["point"] == pt}
        t_ref = reuse["wall_s"]["reference"]
        say("reference: reused (same scene, points, sigma, h and seeds)")
    else:
        if reuse is not None:
            say("reference: the stored one was made with other settings; recomputing")
        ref = reference(points, h=h, sigma=sigma, batch=batch, max_seeds=max_seeds, seed=seed, scene=scene,
                        progress=progress)
        t_ref = time.perf_counter() - t0
    say(f"reference done: {t_ref:.0f} s")
    t_est0 = time.perf_counter()
    est_seed = seed + 10 ** 6  # keys the reference never uses
    rows = []
    costs = {k: [] for k in ests}
    for i, pt in enumerate(points):
        got = {}
        for name, fn in ests.items():
            # Warm-up (compilation) at the first point only: mu and sigma are traced.
            got[name], dt = timed(lambda: fn(scene, pt, sigma, est_seed), warmup=i == 0)
            costs[name].append(dt)
        say(f"point {i + 1}/{len(points)} {pt}: " + ", ".join(f"{k} {costs[k][-1]:.1f} s" for k in ests))
        for n in NAMES:
            for qi, q in enumerate(QUANTITIES):
                r = ref[(i, n, q)]
                row = {"point": pt, "coefficient": n, "quantity": q, **r}
                for name in ests:
                    v, s = got[name][n][0][qi], got[name][n][1][qi]
                    row[name] = score_entry(float(v), float(s), r)
                rows.append(row)
    kept = {}
    if reused:  # estimators of the earlier run that were not run again keep their columns and costs
        kept = {k: v for k, v in reuse["summary"].items() if k not in ests}
        for row, old in zip(rows, reuse["rows"]):
            row.update({k: score_entry(old[k]["value"], old[k]["sem"], row) for k in kept})  # today's rules
    summary = summarize(rows, list(kept) + list(ests),
                        {**{k: v["wall_s_per_point"] for k, v in kept.items()},
                         **{k: float(np.mean(v)) for k, v in costs.items()}})
    default = choose_default(summary)
    t_est = time.perf_counter() - t_est0
    return {**setup, "rel_sem_target": REL_SEM, "target": [target.width_mm, target.height_mm], "rows": rows,
            "summary": summary, "default": default,
            "wall_s": {"reference": t_ref, "estimators": t_est, "total": t_ref + t_est}}


def summarize(rows, names, cost_s):
    """Per estimator over the scored rows: signs right, median relative error, rms bias and sem, cost."""
    summary = {}
    for name in names:
        scored = [r[name] for r in rows if r["scored"]]
        signs = [e["sign_ok"] for e in scored]
        rel = [e["rel_err"] for e in scored]
        s = {"scored": len(scored),
             "sign_ok": float(np.mean(signs)) if signs else None,
             "median_rel_err": float(np.median(rel)) if rel else None,
             "rms_bias": float(np.sqrt(np.mean([e["bias"] ** 2 for e in scored]))) if scored else None,
             "rms_sem": float(np.sqrt(np.mean([e["sem"] ** 2 for e in scored]))) if scored else None,
             "wall_s_per_point": float(cost_s[name])}
        s["meets_bar"] = bool(s["sign_ok"] is not None and s["sign_ok"] >= SIGN_BAR and s["median_rel_err"] <= REL_BAR)
        # Accuracy per second: 1 / (median relative error x seconds per gradient).
        s["accuracy_per_s"] = (1.0 / max(s["median_rel_err"], 1e-9) / s["wall_s_per_point"]
                               if s["median_rel_err"] is not None else None)
        summary[name] = s
    return summary


def choose_default(summary):
    """The estimator with the best accuracy per second among those meeting the bar, or None."""
    passing = [k for k in summary if summary[k]["meets_bar"]]
    return max(passing, key=lambda k: summary[k]["accuracy_per_s"]) if passing else None


def rescore(result):
    """Score a stored result again with this module's rules (the values, sems and costs as measured)."""
    names = list(result["summary"])
    for row in result["rows"]:
        for k in names:
            row[k] = score_entry(row[k]["value"], row[k]["sem"], row)
    result["summary"] = summarize(result["rows"], names, {k: v["wall_s_per_point"] for k, v in result["summary"].items()})
    result["default"] = choose_default(result["summary"])
    return result


def table(result) -> str:
    """Markdown: the reference and every estimator per entry, then the per-estimator summary."""
    names = list(result["summary"])
    fmt = lambda e: f"{e['value']:+.1f}" + (f" +- {e['sem']:.1f}" if e["sem"] else "")
    lines = [f"Disorder sigma {result['sigma']}, scene {result['scene']['name']} {result['scene']['shape']}"
             f" ({result['dim']}D), FD half step {result['h']}; mm per unit mu.", "",
             "| point (mu_grain, mu_floor) | d/d | crest | exact FD +- sem (seeds) | " + " | ".join(names) + " |",
             "|---|---|---|---|" + "---|" * len(names)]
    for r in result["rows"]:
        p = r["point"]
        mark = "" if r["scored"] else " (not scored)"
        conv = "" if r["converged"] or not r["scored"] else " sem > 10 %"
        cells = []
        for k in names:
            e = r[k]
            flag = "" if e["sign_ok"] is None else (" ok" if e["sign_ok"] else " WRONG")
            cells.append(fmt(e) + flag)
        lines.append(f"| ({p['mu_grain']}, {p['mu_floor']}) | {r['coefficient']} | {r['quantity']} |"
                     f" {r['fd']:+.1f} +- {r['sem']:.1f} ({r['seeds']}){mark}{conv} | " + " | ".join(cells) + " |")
    lines += ["", "| estimator | scored | signs right | median rel. error | rms bias | rms sem | s per point |"
                  " meets bar |", "|---|---|---|---|---|---|---|---|"]
    for k, s in result["summary"].items():
        f = lambda v, spec: "-" if v is None else format(v, spec)
        lines.append(f"| {k} | {s['scored']} | {f(s['sign_ok'], '.0%')} | {f(s['median_rel_err'], '.0%')} |"
                     f" {f(s['rms_bias'], '.1f')} | {f(s['rms_sem'], '.1f')} | {s['wall_s_per_point']:.2f} |"
                     f" {'yes' if s['meets_bar'] else 'no'} |")
    lines += ["", "Default gradient (best accuracy per second among the estimators meeting the bar of >= 90 % signs"
                  f" right and <= 30 % median error): {result['default'] or 'none meets it'}."]
    return "\n".join(lines)


def plot_check(result, path):
    """Each estimator against the reference FD, one panel per estimator (scored entries filled)."""
    from jaxca.plotting import plt  # matplotlib with the Agg backend

    names = list(result["summary"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.6), constrained_layout=True,
                             squeeze=False)
    rows = result["rows"]
    lim = max([abs(r["fd"]) + r["sem"] for r in rows] + [1.0]) * 1.15
    for ax, k in zip(axes[0], names):
        for r in rows:
            e = r[k]
            col = "tab:blue" if r["quantity"] == "width" else "tab:orange"
            ax.errorbar(r["fd"], e["value"], xerr=r["sem"], yerr=e["sem"] or None, fmt="o", ms=4, color=col,
                        mfc=col if r["scored"] else "white", lw=0.8)
        ax.plot([-lim, lim], [-lim, lim], "k--", lw=0.8)
        ax.axhline(0, color="0.8", lw=0.5)
        ax.axvline(0, color="0.8", lw=0.5)
        s = result["summary"][k]
        sign = "-" if s["sign_ok"] is None else f"{s['sign_ok']:.0%}"
        med = "-" if s["median_rel_err"] is None else f"{s['median_rel_err']:.0%}"
        ax.set_title(f"{k}: signs {sign}, median err {med}\n{s['wall_s_per_point']:.2f} s per point", fontsize=9)
        ax.set_xlabel("exact CRN finite difference (mm per unit mu)")
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
    axes[0][0].set_ylabel("estimate (mm per unit mu)")
    fig.suptitle(f"Gradient check, {result['dim']}D, sigma {result['sigma']}: each estimator against the exact"
                 " CRN finite difference (blue: d width, orange: d height; open: not scored)", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
