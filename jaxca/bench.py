"""The benchmark harness of the CA: ``python -m jaxca bench [--json] [--quick] [--out DIR]``.

Everything is measured in one run, on this machine, against baselines
measured in the same run:

* **Rules** (cell updates per second): the Moore rule (Table 2) on both
  backends and the friction rule (Section 4), for ensembles of 1, 64, 1024
  and 4096 seeds on the calibration's cylinder (14 x 105 cells), against the
  batched NumPy implementations of :mod:`jaxca.baseline` on the same
  ensemble, the same initial grains and the same number of steps.
* **3D**: the Moore rule on a cubic lattice (:mod:`jaxca.rules.moore3d`)
  and the 3D friction rule (``FRICTION3D`` of :mod:`jaxca.rules.friction`, at the measured
  mu) on the 3D rice pipe (14 x 49 x 49 cells) against
  :func:`jaxca.baseline.moore3d_step` and :func:`jaxca.baseline.friction3d_step`.
* **Relaxed model** (:mod:`jaxca.twin.friction`): forward and gradient
  cost per step.
* **Compute only what is needed**: the wall term's and the force pass's
  cost, settling detection (steps run against steps needed) and the domain
  sized from the rule's run-out bound instead of a fixed margin.
* **Sharding** (not with ``--quick``): ``simulate`` on one and on two CPU
  devices, in a fresh process.

The calibration's main job is timed end to end by the calibration
package's own bench, not here (docs/performance.md).

Timing (:func:`jaxca.timing.timed`): every jaxca case is called once to
compile (warm-up), then timed over ``repeat`` calls, each blocked with
``jax.block_until_ready``; the best call is reported (the least disturbed
by the machine's other work).  NumPy cases are timed the same way, without
the warm-up.  A case's ``ratio`` is ``cells_per_s / baseline_cells_per_s``.
No figure here is asserted by a test: tests only run ``--quick`` so the
harness cannot rot.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxca import baseline, engine, metrics, scenes
from jaxca.engine import packed
from jaxca.coefficients import Friction
from jaxca.paper import CREST_MM, MEASURED_MU
from jaxca.timing import machine, machine_text, timed
from jaxca.twin.gravity import soft_crest_mm
from jaxca.twin.friction import relaxed_friction_run
from jaxca.rules import FRICTION, FRICTION3D, MOORE, MOORE3D

FULL = dict(seeds=(1, 64, 1024, 4096), moore_steps=25, friction_steps=8, friction_seeds=(1, 64, 1024, 4096),
            seeds_3d=(1, 64, 256), steps_3d=10, friction3d_seeds=(1, 16, 64), friction3d_steps=8, repeat=3,
            relaxed_steps=150, settle_seeds=1024, sharding=True)
QUICK = dict(seeds=(1, 64), moore_steps=10, friction_steps=2, friction_seeds=(1, 64), seeds_3d=(1, 8), steps_3d=3,
             friction3d_seeds=(2,), friction3d_steps=2, repeat=1, relaxed_steps=20, settle_seeds=64, sharding=False)


def cylinder_scene():
    """The calibration's scene: the 21 x 14 cylinder with 42 free columns each side (14 x 105)."""
    return scenes.cylinder(21, 14, margin=42)


def _init(scene, n):
    return np.broadcast_to(scene.init, (n, *scene.shape)).copy()


def _steps_cells(scene, n, steps):
    return float(n * int(np.prod(scene.shape)) * steps)


def _case(name, rule, backend, n, steps, wall, base_wall, scene, **extra):
    cells = _steps_cells(scene, n, steps)
    rate = cells / wall
    base_rate = cells / base_wall if base_wall else None
    return {"name": name, "rule": rule, "backend": backend, "seeds": n, "steps": steps,
            "cells": int(np.prod(scene.shape)), "shape": list(scene.shape), "wall_s": wall, "cells_per_s": rate,
            "baseline": "numpy-batched", "baseline_wall_s": base_wall, "baseline_cells_per_s": base_rate,
            "ratio": rate / base_rate if base_rate else None, **extra}


def _dense_runner_call(scene, rule, n, steps, params=None, seed=0):
    """A closure running ``steps`` steps of a dense ensemble (no early stop unless settled)."""
    run = engine.dense_runner(scene, rule)
    keys = engine.ensemble_keys(seed, n)
    p = engine.resolve_params(scene, rule, params, n)
    occ = jnp.asarray(_init(scene, n))
    t, last_move, edge_hit = engine.start_carry(n)
    return lambda: run(occ, keys, p, t, last_move, edge_hit, jnp.int32(steps))


def _packed_runner_call(scene, rule, n, steps, seed=0):
    run = packed.packed_runner(scene, rule)
    g = packed.n_groups(n)
    words = jnp.asarray(packed.pack(_init(scene, n)))
    gk = packed.group_keys(seed, g)
    t, last_move, edge_hit = packed.start_carry(g)
    return lambda: run(words, gk, {}, t, last_move, edge_hit, jnp.int32(steps))


def rule_cases(cfg, say=print):
    """Moore (packed and dense) and friction, in 2D and 3D, against batched NumPy."""
    scene = cylinder_scene()
    rep = cfg["repeat"]
    cases = []
    for n in cfg["seeds"]:
        steps = cfg["moore_steps"]
        rng = np.random.default_rng(0)
        init = _init(scene, n)
        (_, ran), base = timed(lambda: baseline.moore_run(init, None, steps, rng), rep, warmup=False)
        for backend, call in (("packed", _packed_runner_call(scene, MOORE, n, steps)),
                              ("dense", _dense_runner_call(scene, MOORE, n, steps))):
            out, wall = timed(call, rep)
            _check_ran(out, ran, steps)
            cases.append(_case(f"moore/{backend}/{n}", "moore", backend, n, steps, wall, base, scene))
            say(_line(cases[-1]))
    def measured_mu(n):
        return [np.full(n, MEASURED_MU[k], np.float32) for k in ("mu_grain", "mu_floor", "mu_wall")]

    lay = {r.name: engine.bit_layout(r.coin_bits, r.ranks) for r in (FRICTION, MOORE3D, FRICTION3D)}
    scene3 = scenes.cylinder3d()
    for rule, sc, numpy_run, seeds, steps in (
            (FRICTION, scene, lambda init, steps, rng, n: baseline.friction_run(
                init, None, steps, rng, *measured_mu(n), lay["friction"]),
             cfg["friction_seeds"], cfg["friction_steps"]),
            (MOORE3D, scene3, lambda init, steps, rng, n: baseline.moore3d_run(init, None, steps, rng, lay["moore3d"]),
             cfg["seeds_3d"], cfg["steps_3d"]),
            (FRICTION3D, scene3, lambda init, steps, rng, n: baseline.friction3d_run(
                init, None, steps, rng, *measured_mu(n), lay["friction3d"]),
             cfg["friction3d_seeds"], cfg["friction3d_steps"])):
        for n in seeds:
            rng = np.random.default_rng(0)
            init = _init(sc, n)
            (_, ran), base = timed(lambda: numpy_run(init, steps, rng, n), 1, warmup=False)
            out, wall = timed(_dense_runner_call(sc, rule, n, steps), rep)
            _check_ran(out, ran, steps)
            cases.append(_case(f"{rule.name}/dense/{n}", rule.name, "dense", n, steps, wall, base, sc))
            say(_line(cases[-1]))
    return cases


def best_ratios(cases):
    """Per rule, jaxca's best cells/s over its seed counts and backends against NumPy's best over the same.

    ``{rule: {jaxca_cells_per_s, jaxca_seeds, jaxca_backend, numpy_cells_per_s, numpy_seeds, ratio}}``:
    best against best, so neither side is judged at an ensemble size that only suits the other.
    """
    out = {}
    for rule in dict.fromkeys(c["rule"] for c in cases):
        mine = [c for c in cases if c["rule"] == rule]
        j = max(mine, key=lambda c: c["cells_per_s"])
        b = max((c for c in mine if c["baseline_cells_per_s"]), key=lambda c: c["baseline_cells_per_s"], default=None)
        out[rule] = {"jaxca_cells_per_s": j["cells_per_s"], "jaxca_seeds": j["seeds"], "jaxca_backend": j["backend"],
                     "numpy_cells_per_s": b["baseline_cells_per_s"] if b else None,
                     "numpy_seeds": b["seeds"] if b else None,
                     "ratio": j["cells_per_s"] / b["baseline_cells_per_s"] if b else None}
    return out


def _check_ran(out, ran, steps):
    if not int(out[1]) == ran == steps:
        raise RuntimeError(f"a timed run settled before {steps} steps (jaxca {int(out[1])}, NumPy {ran}); "
                           "time fewer steps so both sides do the same work")


def _line(c):
    ratio = f"{c['ratio']:.1f}x" if c["ratio"] else "-"
    return (f"  {c['name']:<22} {c['cells_per_s']:.3g} cells/s   numpy {c['baseline_cells_per_s']:.3g}   "
            f"ratio {ratio}")


def relaxed_case(cfg, say=print):
    """Relaxed friction model on the cylinder: forward and gradient cost per step."""
    scene = cylinder_scene()
    steps = cfg["relaxed_steps"]
    theta = jax.tree.map(jnp.float32, Friction())

    def crest_loss(th):
        return metrics.crest_loss(*soft_crest_mm(relaxed_friction_run(scene, th, steps, tau=0.5)), CREST_MM)

    fwd = jax.jit(crest_loss)
    grad = jax.jit(jax.value_and_grad(crest_loss))
    _, t_fwd = timed(lambda: fwd(theta), cfg["repeat"])
    _, t_grad = timed(lambda: grad(theta), cfg["repeat"])
    out = {"name": "relaxed/cylinder", "steps": steps, "forward_s": t_fwd, "gradient_s": t_grad,
           "forward_s_per_step": t_fwd / steps, "gradient_s_per_step": t_grad / steps,
           "gradient_over_forward": t_grad / t_fwd}
    say(f"  relaxed, T = {steps}: forward {t_fwd * 1e3:.1f} ms, value and gradient {t_grad * 1e3:.1f} ms "
        f"({t_grad / t_fwd:.2f}x)")
    return out


def needs_cases(cfg, say=print):
    """What leaving unused work out buys: wall terms, force pass, settling, domain size."""
    scene = cylinder_scene()
    rep = cfg["repeat"]
    n = cfg["settle_seeds"]
    out = {}
    # Wall terms: the same cylinder with one solid cell in a far corner compiles the solid term.
    solid = np.zeros(scene.shape, bool)
    solid[-1, 0] = True
    walled = scenes.Scene("cylinder+solid", scene.init, solid)
    steps = cfg["moore_steps"]
    _, t_open = timed(_dense_runner_call(scene, MOORE, n, steps), rep)
    _, t_wall = timed(_dense_runner_call(walled, MOORE, n, steps), rep)
    fsteps = cfg["friction_steps"]
    _, t_fopen = timed(_dense_runner_call(scene, FRICTION, n, fsteps), rep)
    _, t_fwall = timed(_dense_runner_call(walled, FRICTION, n, fsteps), rep)
    out["wall_terms"] = {"seeds": n, "moore_open_s_per_step": t_open / steps, "moore_walled_s_per_step": t_wall / steps,
                         "friction_open_s_per_step": t_fopen / fsteps,
                         "friction_walled_s_per_step": t_fwall / fsteps}
    say(f"  wall terms: Moore {t_wall / t_open:.2f}x, friction {t_fwall / t_fopen:.2f}x the cost without them")
    lifted = scenes.cylinder(21, 14, margin=42, lift_speed=1.0)
    _, t_lift = timed(_dense_runner_call(lifted, MOORE, n, steps), rep)
    out["schedule"] = {"seeds": n, "moore_open_s_per_step": t_open / steps, "moore_lifted_s_per_step": t_lift / steps}
    say(f"  lift schedule: Moore {t_lift / t_open:.2f}x the cost without it")
    out["force_pass"] = {"friction_over_moore_dense": (t_fopen / fsteps) / (t_open / steps)}
    say(f"  force pass and slides: friction step {out['force_pass']['friction_over_moore_dense']:.1f}x a Moore step")
    # Settling detection: steps run against the last member's last move.
    cap = 2000
    rows = []
    for rule, backend, seeds in ((MOORE, "packed", n), (FRICTION, "dense", min(n, 64))):
        res = engine.simulate(scene, rule, seeds=seeds, backend=backend, max_steps=cap, chunk=16)
        rows.append({"rule": rule.name, "backend": backend, "seeds": seeds, "cap": cap, "steps_run": res.steps,
                     "steps_needed": int(res.settle_step.max()), "settled": res.all_settled})
        say(f"  settling, {rule.name}: ran {res.steps} steps for a last move at step {rows[-1]['steps_needed']} "
            f"(cap {cap})")
    out["settling"] = rows
    # Domain from the run-out bound (Moore: a grain h rows up moves at most h - 1 columns).
    margin = MOORE.runout_bound(14) + 1
    sized = scenes.cylinder(21, 14, margin=margin)
    walls = {}
    for name, sc in (("fixed", scene), ("runout", sized)):
        res, wall = timed(lambda sc=sc: engine.simulate(sc, MOORE, seeds=n, backend="packed", max_steps=cap), rep)
        walls[name] = {"shape": list(sc.shape), "wall_s": wall, "edge_hit": bool(res.edge_hit.any()),
                       "width_cells_max": int(res.occ[:, 0].any(axis=0).sum())}
    out["domain"] = {"seeds": n, "fixed_margin": 42, "runout_margin": margin, **walls,
                     "saving": walls["fixed"]["wall_s"] / walls["runout"]["wall_s"]}
    say(f"  domain: margin {margin} from the run-out bound ({sized.shape[1]} columns, not 105): "
        f"{out['domain']['saving']:.2f}x faster, edge hit: {walls['runout']['edge_hit']}")
    return out


def memory_case(cfg, say=print):
    """Bytes per seed of the compiled runners (XLA's arguments + outputs + temporaries), cylinder 14 x 105."""
    scene = cylinder_scene()
    n = cfg["settle_seeds"]
    rows = []
    for rule, backend in ((FRICTION, "dense"), (MOORE, "dense"), (MOORE, "packed")):
        if backend == "packed":
            g = packed.n_groups(n)
            args = (jnp.zeros((g, *scene.shape), jnp.uint32), packed.group_keys(0, g), {}, *packed.start_carry(g),
                    jnp.int32(1))
            run = packed.packed_runner(scene, rule)
        else:
            args = (jnp.zeros((n, *scene.shape), bool), engine.ensemble_keys(0, n),
                    engine.resolve_params(scene, rule, None, n), *engine.start_carry(n), jnp.int32(1))
            run = engine.dense_runner(scene, rule)
        m = run.lower(*args).compile().memory_analysis()
        total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
        rows.append({"rule": rule.name, "backend": backend, "seeds": n, "bytes": int(total),
                     "bytes_per_seed": total / n})
        say(f"  memory, {rule.name} ({backend}): {total / n / 1024:.1f} KiB per seed")
    return rows


SHARD_SCRIPT = """
import json, jax, numpy as np
from jaxca import engine
from jaxca.bench import cylinder_scene
from jaxca.timing import timed
from jaxca.rules import FRICTION, MOORE, MOORE3D
sc, out = cylinder_scene(), {}
for name, rule, n, steps, backend in (("friction", FRICTION, 1024, 4, "dense"), ("moore", MOORE, 4096, 40, "packed")):
    for devs in (jax.devices()[:1], jax.devices()):
        res, wall = timed(lambda: engine.simulate(sc, rule, seeds=n, max_steps=steps, backend=backend, devices=devs),
                          repeat=3)
        out[f"{name}/{len(devs)}"] = {"seeds": n, "steps": res.steps,
                                      "cells_per_s": n * int(np.prod(sc.shape)) * res.steps / wall}
print(json.dumps(out))
"""


def sharding_case(say=print, devices=2):
    """``simulate`` on 1 and on ``devices`` CPU devices (a fresh process with forced host devices)."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"the sharding case failed: {proc.stderr.strip()[-500:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for name in ("friction", "moore"):
        one, many = out[f"{name}/1"]["cells_per_s"], out[f"{name}/{devices}"]["cells_per_s"]
        say(f"  {name}: {one:.3g} cells/s on 1 device, {many:.3g} on {devices} ({many / one:.2f}x)")
    return {"devices": devices, "runs": out}


def run_bench(quick=False, progress=True):
    """Run every case; returns the JSON-ready dict (``cases`` holds one object per rule case)."""
    cfg = QUICK if quick else FULL
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if progress else (lambda s: None)
    t0 = time.perf_counter()
    say("rules against batched NumPy (cylinder 14 x 105):")
    rep = {"machine": machine(), "quick": quick, "config": dict(cfg), "cases": rule_cases(cfg, say)}
    rep["best"] = best_ratios(rep["cases"])
    say("relaxed model:")
    rep["relaxed"] = relaxed_case(cfg, say)
    say("compute only what is needed:")
    rep["needs"] = needs_cases(cfg, say)
    rep["memory"] = memory_case(cfg, say)
    if cfg["sharding"]:
        say("sharding over CPU devices (simulate, fresh process):")
        rep["sharding"] = sharding_case(say)
    rep["wall_s"] = time.perf_counter() - t0
    return rep


def markdown(rep) -> str:
    """The bench as Markdown: the machine, the rule table and the other measurements."""
    lines = [machine_text(rep["machine"]) + (" Quick run." if rep["quick"] else ""), "",
             "| rule | backend | lattice | seeds | steps | jaxca cells/s | NumPy batched cells/s | ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for c in rep["cases"]:
        lattice = " x ".join(str(v) for v in c.get("shape", []))
        lines.append(f"| {c['rule']} | {c['backend']} | {lattice} | {c['seeds']} | {c['steps']} | "
                     f"{c['cells_per_s']:.3g} | {c['baseline_cells_per_s']:.3g} | {c['ratio']:.1f}x |")
    lines += ["", "Best against best (each side's fastest ensemble size above):", "",
              "| rule | jaxca best cells/s | at seeds | NumPy best cells/s | at seeds | ratio |", "|---|---|---|---|---|---|"]
    for rule, b in rep.get("best", {}).items():
        if b["ratio"] is None:
            continue
        lines.append(f"| {rule} | {b['jaxca_cells_per_s']:.3g} ({b['jaxca_backend']}) | {b['jaxca_seeds']} | "
                     f"{b['numpy_cells_per_s']:.3g} | {b['numpy_seeds']} | {b['ratio']:.1f}x |")
    r = rep["relaxed"]
    lines += ["", f"Relaxed model, T = {r['steps']} steps: forward {r['forward_s'] * 1e3:.1f} ms "
                  f"({r['forward_s_per_step'] * 1e3:.3f} ms per step), value and gradient "
                  f"{r['gradient_s'] * 1e3:.1f} ms ({r['gradient_over_forward']:.2f}x the forward pass)."]
    nd = rep["needs"]
    w, sch = nd["wall_terms"], nd["schedule"]
    lines += ["", "Compute only what is needed:",
              f"- wall terms compiled into an open scene: Moore step "
              f"{w['moore_walled_s_per_step'] / w['moore_open_s_per_step']:.2f}x, friction step "
              f"{w['friction_walled_s_per_step'] / w['friction_open_s_per_step']:.2f}x the cost without them "
              f"({w['seeds']} seeds, dense);",
              f"- the pipe's lift schedule: Moore step "
              f"{sch['moore_lifted_s_per_step'] / sch['moore_open_s_per_step']:.2f}x the cost of the open cylinder;",
              f"- the force pass and slides: a friction step costs "
              f"{nd['force_pass']['friction_over_moore_dense']:.1f}x a Moore step (dense), "
              "which a gravity rule never pays;"]
    for s in nd["settling"]:
        lines.append(f"- settling detection, {s['rule']} ({s['backend']}, {s['seeds']} seeds): {s['steps_run']} steps "
                     f"run, last move at step {s['steps_needed']}, cap {s['cap']};")
    d = nd["domain"]
    lines.append(f"- domain from the run-out bound: {d['runout']['shape'][1]} columns instead of "
                 f"{d['fixed']['shape'][1]}, {d['saving']:.2f}x faster for a settled {d['seeds']}-seed Moore run "
                 f"(packed), edge hit: {'yes' if d['runout']['edge_hit'] else 'no'}.")
    lines += ["", "Memory of the compiled runners (XLA arguments, outputs and temporaries): " + "; ".join(
        f"{m['rule']} ({m['backend']}) {m['bytes_per_seed'] / 1024:.1f} KiB per seed" for m in rep["memory"]) + "."]
    if rep.get("sharding"):
        runs, d = rep["sharding"]["runs"], rep["sharding"]["devices"]
        parts = [f"{k} {runs[f'{k}/1']['cells_per_s']:.3g} -> {runs[f'{k}/{d}']['cells_per_s']:.3g} cells/s"
                 for k in ("friction", "moore")]
        lines += ["", f"`simulate` on 1 and {d} CPU devices (forced host devices, one process): "
                      + "; ".join(parts) + "."]
    lines.append(f"\nBench wall time {rep['wall_s']:.0f} s.")
    return "\n".join(lines) + "\n"
