"""Cost of each gradient estimator against the number of coefficients d (docs/gradcheck/cost_scaling.md).

    PYTHONPATH=$PWD python docs/gradcheck/cost_scaling.py cost    # timings, one process, after a warm-up of each
    PYTHONPATH=$PWD python docs/gradcheck/cost_scaling.py hbias   # the CRN difference's half-step bias (the reference)
    PYTHONPATH=$PWD python docs/gradcheck/cost_scaling.py report  # cost_scaling.json, .md and .png from the two

Estimators, at one point near the main job's static fit (mu_grain 0.48, mu_floor 0.43, mu_wall 0.43, sigma 0.2):

* ``fd_small``: CRN central differences of the exact disordered CA, 16 members per candidate and half step 0.05
  (the gradient check's defaults), two candidates per coefficient, one compiled ensemble of 2 d x 16 members;
* ``twin``: :func:`calibrate.estimators.relaxed.relaxed_gradient` (reverse mode through the checkpointed scan,
  150 steps); one call returns the derivative in every static field at once;
* ``score``: :func:`calibrate.estimators.quenched_score` (256 members, horizon 1.5 x the slowest pilot member's
  settle step + 10); one ensemble returns every scoreable direction at once.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from calibrate.estimators.quenched_score import compiled_members, estimate
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.judge import SIGMA, crest_at, small_scene
from jaxca import scenes, simulate
from jaxca.coefficients import Friction
from jaxca.engine import ensemble_keys, resolve_params
from jaxca.rules import threshold_rule

HERE = Path(__file__).parent
POINT = {"mu_grain": 0.48, "mu_floor": 0.43, "mu_wall": 0.43, "sigma": SIGMA}
DYNAMIC = {"mu_grain_dynamic": 0.40, "mu_floor_dynamic": 0.35}
"""The dynamic coefficients of the d = 5 sets (the rule with dynamic friction); each below its static one."""
LIFT = 0.1
"""Rows per step of the lifted pipe (the scene with walls)."""
FD_SEEDS, FD_H = 16, 0.05  # fd_small's defaults (calibrate/estimators/gradcheck.py, estimators())
TWIN_STEPS = 150           # the twin's default horizon in the gradient check
SCORE_SEEDS = 256
REPEATS = 5
QUANTITIES = ("width", "height")


def scene_of(label):
    return {"small 2D": lambda: small_scene(2), "small 3D": lambda: small_scene(3),
            "lifted pipe": lambda: scenes.cylinder(11, 8, margin=24, lift_speed=LIFT)}[label]()


SETS = [  # (scene, d, coefficients, dynamic rule)
    ("small 2D", ("mu_grain", "mu_floor"), False),
    ("small 2D", ("mu_grain", "mu_floor", "sigma"), False),
    ("small 2D", ("mu_grain", "mu_floor", "sigma", "mu_grain_dynamic", "mu_floor_dynamic"), True),
    ("lifted pipe", ("mu_grain", "mu_floor"), False),
    ("lifted pipe", ("mu_grain", "mu_floor", "mu_wall"), False),
    ("lifted pipe", ("mu_grain", "mu_floor", "mu_wall", "sigma", "mu_grain_dynamic"), True),
    ("small 3D", ("mu_grain", "mu_floor"), False),
    ("small 3D", ("mu_grain", "mu_floor", "sigma"), False),
    ("small 3D", ("mu_grain", "mu_floor", "sigma", "mu_grain_dynamic", "mu_floor_dynamic"), True),
]


def friction(dynamic, **shift):
    mu = {**POINT, **(DYNAMIC if dynamic else {}), **shift}
    return Friction(**mu)


def paired(scene, names, dynamic, *, h, seeds, seed):
    """Per-member CRN central differences ``{(name, quantity): (seeds,) array}`` in every coefficient of ``names``
    (each moved alone; one ensemble of 2 len(names) x seeds members), and the ensemble's flags."""
    base = friction(dynamic)
    cands = [friction(dynamic, **{n: float(getattr(base, n)) + s * h}) for n in names for s in (-1, 1)]
    ev = crest_at(Friction.stack(cands), seeds=seeds, seed=seed, scene=scene)
    out = {}
    for j, n in enumerate(names):
        for q in QUANTITIES:
            a = ev[f"{q}_all"]
            out[(n, q)] = (np.asarray(a[2 * j + 1], np.float64) - np.asarray(a[2 * j], np.float64)) / (2 * h)
    return out, {"edge_hit": float(np.max(ev["edge_hit"])), "settled": float(np.min(ev["settled"])),
                 "steps": int(np.max(ev["steps"]))}


def summary(x):
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x)))


def timed(fn):
    """``(last result, median seconds over REPEATS calls)`` after one untimed warm-up call (compilation)."""
    jax.block_until_ready(fn())
    ts = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return out, float(np.median(ts)), ts


def score_run(scene, fr, steps, seed):
    rule = threshold_rule(scene.ndim, True, fr.dynamic)
    params = jax.tree.map(lambda v: v[0], resolve_params(scene, rule, {"friction": fr}, 1))
    run = compiled_members(scene, steps, fr.dynamic)
    m = run(ensemble_keys(seed, SCORE_SEEDS), params)
    return {k: np.asarray(v) for k, v in m.items()}


def cost():
    """Warm up every (set, estimator) call, then time them in REPEATS interleaved rounds (each round calls every one
    once, so a change of the machine's load falls on all alike); the median per call."""
    import os

    t_all = time.perf_counter()
    load0 = os.getloadavg()
    rows, jobs = [], []
    say = lambda m: print(m, file=sys.stderr, flush=True)
    for label, names, dynamic in SETS:
        sc = scene_of(label)
        d = len(names)
        row = {"scene": label, "shape": list(sc.shape), "d": d, "coefficients": list(names), "dynamic_rule": dynamic,
               "point": friction(dynamic).as_dict()}
        fn = lambda sc=sc, names=names, dynamic=dynamic: paired(sc, names, dynamic, h=FD_H, seeds=FD_SEEDS,
                                                                 seed=10 ** 6)
        diffs, flags = jax.block_until_ready(fn())  # warm-up (compilation); the same keys every call
        row["fd_small"] = {"runs": 2 * d * FD_SEEDS, **flags,
                           "entries": {f"{n}/{q}": summary(diffs[(n, q)]) for n in names for q in QUANTITIES}}
        jobs.append((row["fd_small"], fn))
        # twin: static scene and static rule only; one reverse pass gives every static field
        if label == "lifted pipe":
            row["twin"] = {"available": False, "why": "the twin covers static scenes only (the pipe has a lift"
                                                      " schedule: check_relaxable)"}
        elif dynamic:
            row["twin"] = {"available": False, "why": "the twin has static friction only (refuses mu_*_dynamic)"}
        else:
            fn = lambda sc=sc: relaxed_gradient(sc, friction(False), steps=TWIN_STEPS)
            r = fn()
            row["twin"] = {"available": True, "steps": TWIN_STEPS,
                           "entries": {f"{n}/{q}": [r["dcrest"][n][qi], 0.0] for n in names
                                       for qi, q in enumerate(QUANTITIES)},
                           "fields_returned": sorted(r["dcrest"])}
            jobs.append((row["twin"], fn))
        # quenched score: static rule, mu_grain and mu_floor alone only
        bad = [n for n in names if n not in ("mu_grain", "mu_floor")]
        if bad:
            why = {"mu_wall": "mu_wall is not scaled by the site factor: the score never moves it",
                   "sigma": "sigma is not a scaling of a read coefficient: no score direction",
                   "mu_grain_dynamic": "a dynamic coefficient alone (its static one held) is not scoreable: every"
                                       " member has mixed sites (only the contact's pair scaled together is)",
                   "mu_floor_dynamic": "as mu_grain_dynamic"}
            row["score"] = {"available": False, "why": "; ".join(f"{n}: {why[n]}" for n in bad)}
        else:
            fr = friction(False)
            pilot = simulate(sc, threshold_rule(sc.ndim, True), seeds=64, seed=5, params={"friction": fr},
                             max_steps=3000)
            steps = int(1.5 * int(pilot.settle_step.max())) + 10
            fn = lambda sc=sc, fr=fr, steps=steps: score_run(sc, fr, steps, seed=7)
            m = fn()
            est = estimate(m, fr, False)
            row["score"] = {"available": True, "members": SCORE_SEEDS,
                            "steps": steps, "settled_fraction": est["settled_fraction"],
                            "mixed_fraction": est["mixed_fraction"],
                            "entries": {f"{n}/{q}": [est["dcrest"][n][qi], est["dcrest_sem"][n][qi]] for n in names
                                        for qi, q in enumerate(QUANTITIES)}}
            jobs.append((row["score"], fn))
        rows.append(row)
        say(f"{label} d={d}: warmed up")
    for rec, _ in jobs:
        rec["seconds_all"] = []
    for k in range(REPEATS):
        for rec, fn in jobs:
            t = time.perf_counter()
            jax.block_until_ready(fn())
            rec["seconds_all"].append(time.perf_counter() - t)
        say(f"round {k + 1}/{REPEATS} done")
    for rec, _ in jobs:
        rec["seconds"] = float(np.median(rec["seconds_all"]))
    for r in rows:
        say(f"{r['scene']} d={r['d']}: " + ", ".join(f"{e} {r[e]['seconds']:.3f} s" for e in ("fd_small", "twin", "score")
                                                   if "seconds" in r[e]))
    out = {"point": POINT, "dynamic": DYNAMIC, "lift_speed": LIFT, "fd_seeds": FD_SEEDS, "fd_h": FD_H,
           "twin_steps": TWIN_STEPS, "score_seeds": SCORE_SEEDS, "repeats": REPEATS, "rows": rows,
           "loadavg_start_end": [load0[0], os.getloadavg()[0]], "cpu_count": os.cpu_count(),
           "wall_s": time.perf_counter() - t_all, "device": str(jax.devices()[0])}
    (HERE / "cost_scaling_timing.json").write_text(json.dumps(out, indent=1))
    say(f"cost: {out['wall_s']:.0f} s")


HBIAS = {0.01: 8192, 0.02: 4096, 0.05: 2048}
"""Members per candidate at each half step (the paired difference's variance grows about as 1 / h)."""
HBIAS_NAMES = ("mu_grain", "mu_floor", "sigma")


def hbias():
    t_all = time.perf_counter()
    sc = small_scene(2)
    rows = []
    for h, n in HBIAS.items():
        t = time.perf_counter()
        parts = [paired(sc, HBIAS_NAMES, False, h=h, seeds=2048, seed=3 * 10 ** 6 + 7919 * b) for b in range(n // 2048)]
        row = {"h": h, "members": n, "seconds": time.perf_counter() - t,
               "edge_hit": max(p[1]["edge_hit"] for p in parts), "settled": min(p[1]["settled"] for p in parts),
               "entries": {}}
        for nm in HBIAS_NAMES:
            for q in QUANTITIES:
                x = np.concatenate([p[0][(nm, q)] for p in parts])
                row["entries"][f"{nm}/{q}"] = [*summary(x), float(x.std(ddof=1))]  # value, sem, per-member sd
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    # fd_small's per-member spread at h 0.05 on the other scenes (its sem at 16 members is that over 4), fresh keys
    spread = {}
    for label, names, n in (("lifted pipe", ("mu_grain", "mu_floor", "mu_wall"), 1024),
                            ("small 3D", ("mu_grain", "mu_floor", "sigma"), 512)):
        t = time.perf_counter()
        x, flags = paired(scene_of(label), names, False, h=FD_H, seeds=n, seed=5 * 10 ** 6)
        spread[label] = {"h": FD_H, "members": n, "seconds": time.perf_counter() - t, **flags,
                         "entries": {f"{nm}/{q}": [*summary(x[(nm, q)]), float(x[(nm, q)].std(ddof=1))]
                                     for nm in names for q in QUANTITIES}}
        print(json.dumps(spread[label]), file=sys.stderr, flush=True)
    out = {"scene": "small 2D", "shape": list(sc.shape), "point": POINT, "rows": rows, "spread": spread,
           "wall_s": time.perf_counter() - t_all}
    (HERE / "cost_scaling_hbias.json").write_text(json.dumps(out, indent=1))


SCENES = ("small 2D", "lifted pipe", "small 3D")
EST = ("fd_small", "twin", "score")


def fits(timing):
    """Seconds per gradient ~ a + b d per scene and estimator (least squares over the sets it takes)."""
    out = {}
    for label in SCENES:
        rows = [r for r in timing["rows"] if r["scene"] == label]
        out[label] = {}
        for e in EST:
            pts = [(r["d"], r[e]["seconds"]) for r in rows if r[e].get("available", True) and "seconds" in r[e]]
            if not pts:
                out[label][e] = None
                continue
            d, t = np.array(pts, float).T
            if e == "fd_small" and len(set(d)) > 1:
                b, a = np.polyfit(d, t, 1)
                how = "least squares"
            else:  # one call returns every coefficient it takes: the same computation whatever the set; its
                # timings of every set pooled
                pooled = [x for r in rows if "seconds_all" in r[e] for x in r[e]["seconds_all"]]
                a, b, how = float(np.median(pooled)), 0.0, "constant by construction (one call returns every coefficient)"
            out[label][e] = {"a": float(a), "b": float(b), "how": how, "points": [list(p) for p in pts]}
    return out


def crossover(target_cost, a, b):
    """The d where fd_small's a + b d reaches ``target_cost`` (None: never on the line)."""
    if b <= 0:
        return None
    return (target_cost - a) / b


def entries(timing, hb, fit):
    """Per coefficient and crest quantity at d = 2 (and the twin's sigma at d = 3): variance (error) per cost."""
    ref01 = next(r for r in hb["rows"] if r["h"] == 0.01)["entries"]
    ref05 = next(r for r in hb["rows"] if r["h"] == FD_H)["entries"]
    sd = {"small 2D": {k: v[2] for k, v in ref05.items()},
          **{k: {e: v[2] for e, v in sp["entries"].items()} for k, sp in hb["spread"].items()}}
    ref = {"small 2D": (ref01, 0.01, next(r for r in hb["rows"] if r["h"] == 0.01)["members"]),
           **{k: (sp["entries"], sp["h"], sp["members"]) for k, sp in hb["spread"].items()}}
    out = []
    for r in timing["rows"]:
        label = r["scene"]
        if r["d"] != 2 and not (r["d"] == 3 and r["twin"].get("available") and r["twin"].get("seconds")):
            continue
        f = fit[label]["fd_small"]
        for key, (v, s) in r["fd_small"]["entries"].items():
            if r["d"] == 3 and not key.startswith("sigma"):
                continue
            sem16 = sd[label][key] / np.sqrt(FD_SEEDS)
            fd_vc = sem16 ** 2 * (f["a"] + f["b"] * 2)  # at d = 2, on the fitted line
            e = {"scene": label, "d": r["d"], "entry": key, "fd_small": v, "fd_small_sem": s,
                 "fd_small_sem16_from_spread": float(sem16), "fd_small_var_cost": float(fd_vc),
                 "reference": ref[label][0][key][:2], "reference_h": ref[label][1],
                 "reference_members": ref[label][2]}
            for est in ("score", "twin"):
                x = r[est]
                if not x.get("available"):
                    e[est] = None
                    continue
                ev, es = x["entries"][key]
                t = x["seconds"]
                err2 = es ** 2 if est == "score" else (ev - e["reference"][0]) ** 2
                e[est] = {"value": ev, "sem": es, "bias": ev - e["reference"][0], "seconds": t,
                          "cost": float(err2 * t),  # score: sem^2 x s; twin: bias^2 x s (deterministic)
                          "ratio_to_fd_small_at_d2": float(err2 * t / fd_vc) if fd_vc > 0 else None,
                          "crossover_d": (crossover(err2 * t / sem16 ** 2, f["a"], f["b"])
                                          if sem16 > 0 and err2 > 0 else None)}
            out.append(e)
    return out


def report():
    timing = json.loads((HERE / "cost_scaling_timing.json").read_text())
    hb = json.loads((HERE / "cost_scaling_hbias.json").read_text())
    fit = fits(timing)
    ents = entries(timing, hb, fit)
    cost_x = {}
    for label in SCENES:
        f = fit[label]["fd_small"]
        cost_x[label] = {e: crossover(fit[label][e]["a"], f["a"], f["b"]) if fit[label][e] else None
                         for e in ("twin", "score")}
    out = {"setup": {k: v for k, v in timing.items() if k != "rows"}, "timing": timing["rows"], "fits": fit,
           "cost_crossover_d": cost_x, "entries": ents, "hbias": hb}
    (HERE / "cost_scaling.json").write_text(json.dumps(out, indent=1))
    plot(timing, fit, HERE / "cost_scaling.png")
    print(tables(timing, fit, cost_x, ents, hb))


def _fmt(x, spec=".3g"):
    return "-" if x is None else format(x, spec)


def _cross(x):
    """A crossover d: '-' none (no variance on either side), '<= 2' already at the smallest set measured."""
    return "-" if x is None else ("<= 2" if x <= 2 else f"{x:.0f}")


def tables(timing, fit, cost_x, ents, hb):
    L = ["| scene | d | coefficients | fd_small s | twin s | score s |",
         "|---|---|---|---|---|---|"]
    for r in timing["rows"]:
        mn = lambda e: f"{r[e]['seconds']:.3f} (min {min(r[e]['seconds_all']):.3f})"
        tw = mn("twin") if r["twin"].get("available") else "not available"
        sc = (f"{mn('score')}, {r['score']['members']} x {r['score']['steps']} steps"
              if r["score"].get("available") else "not available")
        L.append(f"| {r['scene']}{' (dynamic rule)' if r['dynamic_rule'] else ''} | {r['d']} |"
                 f" {', '.join(r['coefficients'])} | {mn('fd_small')}, {r['fd_small']['runs']} runs |"
                 f" {tw} | {sc} |")
    L += ["", "| scene | estimator | a (s) | b (s per coefficient) | fit | cost crossover d vs fd_small |",
          "|---|---|---|---|---|---|"]
    for label in SCENES:
        for e in EST:
            f = fit[label][e]
            if f is None:
                L.append(f"| {label} | {e} | not available | | | |")
                continue
            cx = "" if e == "fd_small" else _cross(cost_x[label][e])
            L.append(f"| {label} | {e} | {f['a']:.3f} | {f['b']:+.3f} | {f['how']} | {cx} |")
    L += ["", "| scene | d/d | crest | reference (h, members) | fd_small +- sem (16) | fd_small sem^2 x s (sem: spread / 4) |"
              " score +- sem | score sem^2 x s (ratio) | score crossover d | twin (bias) | twin bias^2 x s (ratio) |"
              " twin crossover d |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in ents:
        n, q = e["entry"].split("/")
        s, t = e["score"], e["twin"]
        sc = ("not available", "not available", "-") if s is None else (
            f"{s['value']:+.1f} +- {s['sem']:.1f}", f"{s['cost']:.3g} ({_fmt(s['ratio_to_fd_small_at_d2'], '.2g')})",
            _cross(s["crossover_d"]))
        tw = ("not available", "not available", "-") if t is None else (
            f"{t['value']:+.1f} ({t['bias']:+.1f})", f"{t['cost']:.3g} ({_fmt(t['ratio_to_fd_small_at_d2'], '.2g')})",
            _cross(t["crossover_d"]))
        L.append(f"| {e['scene']} | {n} | {q} | {e['reference'][0]:+.1f} +- {e['reference'][1]:.1f}"
                 f" ({e['reference_h']}, {e['reference_members']}) | {e['fd_small']:+.1f} +- {e['fd_small_sem']:.1f} |"
                 f" {e['fd_small_var_cost']:.3g} | {sc[0]} | {sc[1]} | {sc[2]} | {tw[0]} | {tw[1]} | {tw[2]} |")
    L += ["", "| d/d | crest | " + " | ".join(f"h {r['h']} ({r['members']} members)" for r in hb["rows"]) +
          " | h 0.05 / h 0.01 | z |", "|---|---|" + "---|" * (len(hb["rows"]) + 2)]
    for key in hb["rows"][0]["entries"]:
        n, q = key.split("/")
        vals = [r["entries"][key] for r in hb["rows"]]
        by_h = {r["h"]: r["entries"][key] for r in hb["rows"]}
        a, b = by_h[0.01], by_h[0.05]
        ratio = b[0] / a[0] if a[0] != 0 else None
        z = (b[0] - a[0]) / np.hypot(a[1], b[1]) if np.hypot(a[1], b[1]) > 0 else None
        cells = [f"{v[0]:+.2f} +- {v[1]:.2f}" + (f" ({v[1] / abs(v[0]):.0%})" if v[0] else "") for v in vals]
        L.append(f"| {n} | {q} | " + " | ".join(cells) + f" | {_fmt(ratio, '.2f')} | {_fmt(z, '+.1f')} |")
    return "\n".join(L)


def plot(timing, fit, path):
    from jaxca.plotting import plt  # matplotlib with the Agg backend

    fig, axes = plt.subplots(1, len(SCENES), figsize=(12, 3.8), constrained_layout=True)
    colors = {"fd_small": "tab:blue", "twin": "tab:green", "score": "tab:red"}
    for ax, label in zip(axes, SCENES):
        rows = [r for r in timing["rows"] if r["scene"] == label]
        for e in EST:
            pts = [(r["d"], r[e]["seconds"]) for r in rows if r[e].get("available", True) and "seconds" in r[e]]
            if not pts:
                continue
            d, t = np.array(pts, float).T
            ax.plot(d, t, "o-" if e == "fd_small" else "o", color=colors[e], label=e)  # twin, score: one call
            f = fit[label][e]
            dd = np.array([1, 10])
            ax.plot(dd, f["a"] + f["b"] * dd, ":", color=colors[e], lw=0.8)
        ax.set_xlabel("number of coefficients d")
        ax.set_title(label + (" (d 5: dynamic rule)"), fontsize=9)
        ax.set_xlim(1, 10)
        ax.set_ylim(0, None)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("seconds per gradient (after warm-up)")
    fig.suptitle("Seconds per gradient against d (points: medians of 5 timed calls; dotted: a + b d, for the twin and the"
                 " score the pooled median of one call that returns every coefficient it takes)",
                 fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    {"cost": cost, "hbias": hbias, "report": report}[sys.argv[1]]()
