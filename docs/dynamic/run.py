"""Dynamic friction's two measurements behind docs/friction-model.md section 13.

* ``map``: the 3D crest against the two dynamic coefficients at the measured static ones (0.9 / 0.43),
  sigma 0.2, on the rice pipe (``calibrate.judge.default_scene(3)``): the exact disordered CA with dynamic
  friction, every point of a grid of (mu_grain_dynamic, mu_floor_dynamic) in one compiled ensemble on the
  same keys (common random numbers).  Writes ``map.json`` and ``map.png``.
* ``heap``: the poured heap.  The hourglass (Figs. 2 and 3; ``jaxca.scenes.hourglass``) pours its grains
  through the neck into the chamber; the heap they leave is measured by ``jaxca.metrics.flank_angle_deg``
  (a least-squares fit of the column heights against the distance from the heap's centre).  For each
  chamber width (and, at one width, with the main job's friction disorder), every pair of (mu_grain,
  mu_grain_dynamic) runs in one compiled ensemble on the same keys; mu_floor and mu_wall stay at 0.43
  (Table 4; the paper gives no wall value), static and dynamic alike.  Writes ``heap.json`` and ``heap.png``.

* ``probe``: what holds the height at the measured static mu: the largest H / N of a resting grain (the
  ratio Eq. 1 tests) on the lifted pipe and after the collapse; probes that count more grains as in motion
  (for a few steps after they arrive; under a grain that lands); and 16 members a point where the
  diameter crosses 155 mm.  Writes ``probe.json`` and ``probe.png``.

    .venv/bin/python docs/dynamic/run.py map heap probe   # about 10, 6 and 8 minutes on 2 cores
"""
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

from calibrate.judge import crest_at, default_scene
from jaxca import FRICTION, FRICTION3D, Friction, metrics, scenes, simulate
from jaxca.engine import ensemble_keys
from jaxca.outputs import write_json
from jaxca.paper import CREST_MM
from jaxca.plotting import plt
from jaxca.rules import with_disorder, with_dynamic

HERE = os.path.dirname(os.path.abspath(__file__))

GRAIN = np.round(np.arange(0.15, 0.901, 0.05), 3)
FLOOR = np.array([0.05, 0.15, 0.25, 0.35, 0.43])
MAP_SEEDS = 4
MAP_SIGMA = 0.2


STATIC = (0.5, 0.7, 0.9, 1.1)
RATIO = (1.0, 0.7, 0.5, 0.3)  # mu_grain_dynamic / mu_grain
WIDTHS = (45, 61, 81)
HEAP_SEEDS = 32
CASES = tuple((w, 0.0) for w in WIDTHS) + ((61, 0.2),)
"""(chamber width, friction disorder sigma): the paper's rule at three widths, and the disordered rule (the main
job's sigma) at one."""


def run_map():
    g, f = np.meshgrid(GRAIN, FLOOR, indexing="ij")
    t = time.perf_counter()
    ev = crest_at(Friction(mu_grain=0.9, mu_floor=0.43, sigma=MAP_SIGMA, mu_grain_dynamic=g.ravel(),
                           mu_floor_dynamic=f.ravel()), seeds=MAP_SEEDS, seed=0, scene=default_scene(3),
                  stop_at_edge=True, progress=True)
    shape = g.shape
    out = {"mu_grain": 0.9, "mu_floor": 0.43, "sigma": MAP_SIGMA, "seeds": MAP_SEEDS,
           "mu_grain_dynamic": GRAIN.tolist(), "mu_floor_dynamic": FLOOR.tolist(), "wall_s": time.perf_counter() - t}
    for k in ("width_mm", "width_sem", "height_mm", "height_sem", "edge_hit", "settled"):
        out[k] = np.asarray(ev[k]).reshape(shape).tolist()
    w, h = np.asarray(out["width_mm"]), np.asarray(out["height_mm"])
    within = (np.abs(w - CREST_MM[0]) <= 3.5) & (np.abs(h - CREST_MM[1]) <= 3.5) & (np.asarray(out["edge_hit"]) == 0)
    out["within_one_cell"] = within.tolist()
    out["closest_mm"] = float(np.min(np.hypot(np.maximum(np.abs(w - CREST_MM[0]) - 3.5, 0),
                                              np.maximum(np.abs(h - CREST_MM[1]) - 3.5, 0))))
    return out


def plot_map(out, path):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for ax, key, t in zip(axes, ("width_mm", "height_mm"), CREST_MM):
        v = np.asarray(out[key])
        for j, fl in enumerate(out["mu_floor_dynamic"]):
            ax.plot(out["mu_grain_dynamic"], v[:, j], "o-", ms=3, label=f"mu_floor_dynamic {fl:g}")
        ax.axhspan(t - 3.5, t + 3.5, color="0.85", label="target +- one cell")
        ax.set_xlabel("mu_grain_dynamic (static mu_grain 0.9, mu_floor 0.43)")
        ax.set_ylabel(f"3D crest {key.split('_')[0]} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"dynamic friction, rice pipe 3D, sigma {out['sigma']}, {out['seeds']} members a point", fontsize=9)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_heap():
    out = {"static": list(STATIC), "ratio": list(RATIO), "widths": list(WIDTHS), "seeds": HEAP_SEEDS, "cases": []}
    g, r = (a.ravel() for a in np.meshgrid(STATIC, RATIO, indexing="ij"))
    k = g.size
    for width, sigma in CASES:
        rule = with_dynamic(with_disorder(FRICTION) if sigma else FRICTION)
        scene = scenes.hourglass(chamber_width=width)
        t = time.perf_counter()
        fr = Friction(mu_grain=np.repeat(g, HEAP_SEEDS), mu_grain_dynamic=np.repeat(g * r, HEAP_SEEDS), sigma=sigma)
        res = simulate(scene, rule, keys=jnp.tile(ensemble_keys(0, HEAP_SEEDS), k), params={"friction": fr},
                       max_steps=4000, progress=True)
        region = metrics.crop(res.occ, scene.region)
        ang = metrics.flank_angle_deg(region).reshape(k, HEAP_SEEDS)
        touches = region[..., 0, :][..., [0, -1]].any(axis=-1).reshape(k, HEAP_SEEDS)  # the heap reaches a wall
        case = {"chamber_width": width, "sigma": sigma, "wall_s": time.perf_counter() - t, "settled": bool(res.all_settled),
                "angle_deg": ang.mean(1).reshape(len(STATIC), len(RATIO)).tolist(),
                "angle_sem": (ang.std(1, ddof=1) / np.sqrt(HEAP_SEEDS)).reshape(len(STATIC), len(RATIO)).tolist(),
                "wall_touched_fraction": touches.mean(1).reshape(len(STATIC), len(RATIO)).tolist()}
        out["cases"].append(case)
        print(f"chamber {width}, sigma {sigma}: {case['wall_s']:.0f} s, settled {case['settled']}", file=sys.stderr,
              flush=True)
    return out


def plot_heap(out, path):
    fig, axes = plt.subplots(1, len(out["cases"]), figsize=(4.2 * len(out["cases"]), 3.6), constrained_layout=True,
                             sharey=True)
    for ax, case in zip(np.atleast_1d(axes), out["cases"]):
        a, s = np.asarray(case["angle_deg"]), np.asarray(case["angle_sem"])
        for j, ratio in enumerate(out["ratio"]):
            ax.errorbar(out["static"], a[:, j], yerr=2 * s[:, j], fmt="o-", ms=3, capsize=2,
                        label=f"mu_grain_dynamic = {ratio:g} mu_grain")
        ax.plot(out["static"], np.degrees(np.arctan(out["static"])), "k:", lw=1, label="atan(mu_grain)")
        ax.axhspan(35, 44, color="0.9", label="rice's angle of repose, 35-44 deg")
        ax.set_title(f"chamber {case['chamber_width']} cells, sigma {case['sigma']:g}", fontsize=9)
        ax.set_xlabel("mu_grain (static)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("flank angle of the poured heap (deg)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


PROBE_SEEDS = 4
PROBE_STEPS = 170
AGE_CAP = 1000
"""Steps since a grain last arrived, counted up to this (longer than any memory probed; "never" at the start)."""


def _hn(occ):
    """Per resting grain, |H| / N of the force pass (mu 0.9 / 0.43; H with the step thrust): the ratio Eq. 1
    tests against the static mu."""
    from jaxca.forces import force_pass

    f = force_pass(jnp.asarray(occ), None, 0.9, 0.43)
    n, rest = np.asarray(f.load), np.asarray(f.at_rest)
    push = np.asarray(f.pushes + f.thrusts)
    return np.hypot(push[0], push[1])[rest & (n > 0)] / n[rest & (n > 0)]


def _probe_run(fr, memory=1, depth=0):
    """The rice pipe's crest with "in motion" widened, on the rule's own step (not project code):
    ``memory`` steps after a grain's last arrival, and ``depth`` grains down the column under a grain that
    landed.  memory 1 and depth 0 is the rule as built."""
    import jax

    from jaxca.engine import State, make_step, resolve_params

    scene, rule = default_scene(3), with_dynamic(with_disorder(FRICTION3D))
    step = make_step(scene, rule)
    params = resolve_params(scene, rule, {"friction": fr}, PROBE_SEEDS)

    def one(key, p):
        def body(c, _):
            occ, t, age = c
            moving = (age < memory) & occ
            hit = age == 0
            for _ in range(depth):  # the grain under a landed grain, and so on down the column
                hit = jnp.concatenate([hit[1:], jnp.zeros_like(hit[:1])], axis=0) & occ
                moving = moving | hit
            new = step(State(occ, t, moving), key, p)
            age = jnp.where(new.moving, 0, jnp.minimum(age + 1, AGE_CAP))  # int32: no overflow at the cap
            return (new.occ, t + 1, age), None

        init = (jnp.asarray(scene.init), jnp.int32(0), jnp.full(scene.shape, AGE_CAP, jnp.int32))
        return jax.lax.scan(body, init, None, length=PROBE_STEPS)[0][0]

    occ = jax.jit(jax.vmap(one))(ensemble_keys(0, PROBE_SEEDS), params)
    c = metrics.crest3d(np.asarray(occ))
    return [c["width_mm"]["mean"], c["height_mm"]["mean"]]


def run_probe():
    """What holds the height: H / N at rest, a longer memory of motion, impacts, and more members at the
    crossing of 155 mm."""
    t = time.perf_counter()
    scene = default_scene(3)
    start = _hn(scene.init)
    held = simulate(scene, with_dynamic(with_disorder(FRICTION3D)), seeds=2, seed=0, params={"friction": Friction(
        0.9, 0.43, 0.43, 0.2, mu_grain_dynamic=0.39)})
    end = np.concatenate([_hn(o) for o in held.occ])
    out = {"hn_at_rest": {"lifted_max": float(start.max()), "lifted_p99": float(np.percentile(start, 99)),
                          "settled_max": float(end.max()), "settled_p99": float(np.percentile(end, 99))},
           "probe_seeds": PROBE_SEEDS, "probe_steps": PROBE_STEPS, "memory": {}, "impact": {}}
    for memory in (1, 3, 10, 100):
        out["memory"][str(memory)] = {str(g): _probe_run(Friction(0.9, 0.43, 0.43, 0.2, mu_grain_dynamic=g,
                                                                  mu_floor_dynamic=0.2), memory=memory)
                                      for g in (0.45, 0.35, 0.25)}
    for depth in (1, 14):
        out["impact"][str(depth)] = {str(g): _probe_run(Friction(0.9, 0.43, 0.43, 0.2, mu_grain_dynamic=g,
                                                                 mu_floor_dynamic=0.2), depth=depth)
                                     for g in (0.45, 0.35)}
    g = np.array([0.36, 0.38, 0.40, 0.42])
    ev = crest_at(Friction(mu_grain=0.9, mu_floor=0.43, sigma=MAP_SIGMA, mu_grain_dynamic=g, mu_floor_dynamic=0.43),
                  seeds=16, seed=1, scene=scene, stop_at_edge=True)
    out["crossing"] = {"mu_grain_dynamic": g.tolist(), "seeds": 16,
                       **{k: np.asarray(ev[k]).tolist() for k in ("width_mm", "width_sem", "height_mm", "height_sem")}}
    out["wall_s"] = time.perf_counter() - t
    return out


def plot_probe(out, path):
    fig, ax = plt.subplots(figsize=(5, 3.6), constrained_layout=True)
    for memory, pts in out["memory"].items():
        w, h = zip(*pts.values())
        ax.plot(w, h, "o-", ms=3, label=f"in motion for {memory} step(s) after arriving")
    for depth, pts in out["impact"].items():
        w, h = zip(*pts.values())
        ax.plot(w, h, "s--", ms=3, label=f"and {depth} grain(s) under a landing")
    c = out["crossing"]
    ax.errorbar(c["width_mm"], c["height_mm"], xerr=c["width_sem"], yerr=c["height_sem"], fmt="k.", label="the rule,"
                " 16 members")
    ax.add_patch(plt.Rectangle((CREST_MM[0] - 3.5, CREST_MM[1] - 3.5), 7, 7, color="0.85", label="155 x 30 +- a cell"))
    ax.set_xlabel("3D crest diameter (mm)")
    ax.set_ylabel("height (mm)")
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=120)
    plt.close(fig)


PARTS = {"map": (run_map, plot_map), "heap": (run_heap, plot_heap), "probe": (run_probe, plot_probe)}

if __name__ == "__main__":
    for name in sys.argv[1:] or list(PARTS):
        run, plot = PARTS[name]
        out = run()
        write_json(os.path.join(HERE, f"{name}.json"), out)
        plot(out, os.path.join(HERE, f"{name}.png"))
        print(f"{name} written", file=sys.stderr)
