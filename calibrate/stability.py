"""The stability suite: stiff and extreme cases that break differentiable simulators.

Each case returns ``(ok, detail)``: finite values, conserved mass and a
sensible limit, or a clear error.  :func:`run_suite` runs them all and
gives the table of :mod:`calibrate.report`; ``tests/test_stability.py``
runs each as a test.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.judge import small_scene as _small  # scenes hash by value: every call shares the compilations
from calibrate.fit import reachability_warning, relaxed_fit, validate
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.targets import EXPERIMENT, Target
from jaxca import metrics, scenes, simulate
from jaxca.engine import ensemble_keys, resolve_params
from jaxca.forces import force_pass
from jaxca.coefficients import Friction, flat
from jaxca.paper import MEASURED_MU
from jaxca.twin.gravity import soft_crest_mm
from jaxca.twin.friction import relaxed_friction_run
from jaxca.rules import FRICTION, MOORE
from jaxca.rules.friction import FRICTION3D_DISORDER, FRICTION_DISORDER, STOCHASTIC_FRICTION


def _relaxed_case(tau, steps):
    r = relaxed_gradient(_small(), Friction(), tau=tau, steps=steps)
    finite = np.isfinite(list(r["grad"].values())).all() and np.isfinite(r["loss"])
    mass_ok = abs(r["mass"] - _small().init.sum()) < 1e-3
    return bool(finite and mass_ok), (f"loss {r['loss']:.4f}, grad {', '.join(f'{v:+.3g}' for v in r['grad'].values())},"
                                      f" mass {r['mass']:.4f} of {_small().init.sum()}")


def case_tau_stiff(quick):
    return _relaxed_case(1e-4, 60)


def case_tau_soft(quick):
    return _relaxed_case(10.0, 60)


def case_mu_zero(quick):
    """Frictionless: the pile spreads until the domain guard flags it."""
    r = simulate(_small(), FRICTION, seeds=4, params={"friction": Friction(mu_grain=0.0, mu_floor=0.0)},
                 max_steps=3000)
    ok = bool(r.mass_conserved and r.edge_hit.all())
    return ok, f"edge_hit in {int(r.edge_hit.sum())}/4 runs, mass conserved {r.mass_conserved}, {r.steps} steps"


def case_mu_tiny(quick):
    r = simulate(_small(), FRICTION, seeds=4, params={"friction": Friction(mu_grain=1e-6, mu_floor=1e-6)},
                 max_steps=3000)
    w = metrics.crest(r.occ)["width_mm"]["mean"]
    return bool(r.mass_conserved and np.isfinite(w)), f"width {w:.1f} mm, edge_hit {int(r.edge_hit.sum())}/4"


def case_mu_huge(quick):
    """mu = 1e6: bit-identical to the Moore rule on the same keys."""
    keys = ensemble_keys(3, 8)
    a = simulate(_small(), FRICTION, keys=keys, params={"friction": Friction(1e6, 1e6, 1e6)})
    b = simulate(_small(), MOORE, keys=keys)
    same = bool((a.occ == b.occ).all())
    return same, f"identical to Moore on 8 seeds: {same}"


def case_deep_pile(quick):
    """A column 200 cells high: loads in the hundreds; float32 force pass against float64."""
    nz = 210
    occ = np.zeros((nz, 40), bool)
    for x in range(40):  # a 200-high tower on a wide base, with 45-degree flanks
        occ[: max(0, 200 - 12 * max(0, abs(x - 20) - 3)), x] = True
    f32 = force_pass(jnp.asarray(occ), None, jnp.float32(0.9), jnp.float32(0.43))
    with jax.enable_x64(True):
        f64 = force_pass(jnp.asarray(occ), None, jnp.float64(0.9), jnp.float64(0.43))
        n64 = np.asarray(f64.load)
    n32 = np.asarray(f32.load)
    rel = float(np.max(np.abs(n32 - n64)) / np.max(n64))
    mass_ok = abs(float(f32.floor.sum() + f32.absorbed + f32.wall) - occ.sum()) < 1e-3 * occ.sum()
    ok = rel < 1e-5 and mass_ok and np.isfinite(n32).all()
    return bool(ok), f"max load {n64.max():.1f} grain weights; float32 vs float64 max rel. diff {rel:.1e}"


def case_long_run(quick):
    """A long horizon through the gradient, checkpointed: finite, with the compiled memory."""
    T = 500 if quick else 5000
    p = resolve_params(_small(), STOCHASTIC_FRICTION, {"tau": 0.5}, 1)
    th = jax.tree.map(lambda v: v[0], p)
    g = jax.jit(jax.grad(lambda th: soft_crest_mm(relaxed_friction_run(_small(), th["friction"], T,
                                                                       tau=th["tau"]))[0]))
    c = g.lower(th).compile()
    mem = c.memory_analysis().temp_size_in_bytes / 2**20
    out = c(th)
    finite = bool(np.isfinite([float(v) for v in flat(out).values()]).all())
    return finite, f"T = {T}: gradient finite {finite}, temporary memory {mem:.1f} MiB"


def case_degenerate(quick):
    """Empty grid, one grain, a full domain, grains touching every boundary: run, keep mass, settle.

    Quick mode runs the friction rule only (its gravity part is the Moore rule)."""
    shape = (6, 9)
    touching = np.zeros(shape, bool)
    touching[0, :] = touching[:, 0] = touching[:, -1] = touching[-1, 4] = True
    cases = {"empty": np.zeros(shape, bool), "one grain": np.zeros(shape, bool), "full": np.ones(shape, bool),
             "touching": touching}
    cases["one grain"][3, 4] = True
    bad = []
    for name, init in cases.items():
        sc = scenes.Scene(name, init, np.zeros(shape, bool))
        for rule in (FRICTION,) if quick else (MOORE, FRICTION):
            r = simulate(sc, rule, seeds=2, max_steps=200)
            if not (r.mass_conserved and r.all_settled):
                bad.append(f"{name}/{rule.name}")
    return not bad, "all settled with mass conserved" if not bad else f"failed: {bad}"


def case_stiff_region(quick):
    """Fits started on either side of the steep width-vs-mu_floor flank stay bounded and do not diverge."""
    target = Target(110.0, 30.0, 1.0, 0.0)
    rows = []
    ok = True
    for start in (0.12, 0.5):
        r = relaxed_fit(target, names=("mu_floor",), start={"mu_floor": start}, iters=6 if quick else 10,
                        check_seeds=16, steps=60, validate_seeds=16, scene=_small(), progress=False, lr=0.2)
        traj = [row.mu["mu_floor"] for row in r.trajectory]
        _, start_loss = validate(dict(MEASURED_MU, mu_floor=start), target, 16, 0, _small())  # same fresh seeds
        finite = bool(np.isfinite(traj).all() and np.isfinite(r.loss))
        ok &= finite and r.loss <= start_loss + 1e-9
        rows.append(f"from {start}: mu_floor " + " -> ".join(f"{v:.3f}" for v in traj)
                    + f", exact loss on 16 fresh seeds {start_loss:.4f} -> {r.loss:.4f}")
    return ok, "; ".join(rows)


def case_bad_inputs(quick):
    """NaN, negative values, zero seeds, mismatched shapes, unreachable targets: clear errors or a warning.

    At the simulator and at the fits (the functions the command line calls, so the check does not depend on
    the entry point)."""
    bad = []
    calls = [
        (lambda: simulate(_small(), FRICTION, seeds=1, params={"friction": Friction(mu_floor=float("nan"))}),
         "mu_floor"),
        (lambda: simulate(_small(), FRICTION, seeds=1, params={"friction": Friction(mu_grain=-1.0)}), "mu_grain"),
        (lambda: simulate(_small(), FRICTION, seeds=0), "seeds"),
        (lambda: simulate(_small(), FRICTION, seeds=2, params={"friction": Friction(mu_floor=[0.1, 0.2, 0.3])}),
         "mu_floor"),
        (lambda: simulate(_small(), FRICTION, seeds=1, init=np.zeros((3, 3), bool)), "init"),
    ]
    for fn, word in calls:
        try:
            fn()
            bad.append(f"no error for {word}")
        except ValueError as e:
            if word not in str(e):
                bad.append(f"unclear error for {word}: {e}")

    # The fit's own checks, as the command line meets them (its flags map to these arguments): clear one-line
    # errors before anything runs.
    fits = [
        (lambda: relaxed_fit(iters=1, check_seeds=0, validate_seeds=2, scene=_small(), progress=False), "seeds"),
        (lambda: relaxed_fit(Target(EXPERIMENT.width_mm, float("nan")), iters=1, scene=_small(), progress=False),
         "height_mm"),
        (lambda: relaxed_fit(start={"mu_floor": -1.0}, iters=1, scene=_small(), progress=False), "mu_floor"),
    ]
    for fn, word in fits:
        try:
            fn()
            bad.append(f"fit: no error for {word}")
        except ValueError as e:
            if word not in str(e) or len(str(e).strip().splitlines()) != 1:
                bad.append(f"fit: unclear error for {word}: {e}")
    w = reachability_warning(Target(155.0, 100.0), _small())
    if not w or "higher" not in w:
        bad.append("no warning for a crest higher than the column")
    return not bad, "every bad input gave a clear error or warning" if not bad else "; ".join(bad)


def _disorder_case(sigma, quick):
    """The exact disordered rule at width sigma: finite crests, exact mass, every member settled.

    8 members in 2D (small scene) and, unless ``quick``, 4 in 3D (small 3D scene), seed 1, 3000 steps at most.
    The criterion is not loosened for wide fields: from sigma 1 some members can fall into two-step cycles
    between nearly frictionless sites (docs/friction-model.md section 11); such a case fails and says how many
    members settled."""
    runs = [(2, FRICTION_DISORDER, 8)] + ([] if quick else [(3, FRICTION3D_DISORDER, 4)])
    ok, parts = True, []
    for dim, rule, n in runs:
        t0 = time.perf_counter()
        r = simulate(_small(dim), rule, seeds=n, seed=1, params={"friction": Friction(sigma=sigma)},
                     max_steps=3000)
        wall = time.perf_counter() - t0
        w, h = (np.asarray(v, float) for v in metrics.crest_mm(r.occ, dim))
        finite = bool(np.isfinite(w).all() and np.isfinite(h).all())
        settled = int(np.sum(r.settled))
        ok &= finite and r.mass_conserved and r.all_settled
        parts.append(f"{dim}D: settled {settled}/{n} ({100 * settled / n:.0f} %), mass "
                     f"{'exact' if r.mass_conserved else 'NOT conserved'}, values {'finite' if finite else 'NOT finite'}"
                     f" (width {np.mean(w):.1f} mm, height {np.mean(h):.1f} mm), edge_hit {int(np.sum(r.edge_hit))}/{n},"
                     f" {r.steps} steps, {wall:.1f} s")
    return bool(ok), f"sigma {sigma:g}: " + "; ".join(parts)


def case_disorder_zero(quick):
    return _disorder_case(0.0, quick)


def case_disorder_tiny(quick):
    return _disorder_case(1e-4, quick)


def case_disorder_one(quick):
    return _disorder_case(1.0, quick)


def case_disorder_max(quick):
    """sigma 3, the widest accepted (``MAX_SIGMA``): the known shortfall, measured, not hidden."""
    return _disorder_case(3.0, quick)


CASES = {
    "tau = 1e-4 (stiff), relaxed gradient": case_tau_stiff,
    "tau = 10 (very soft), relaxed gradient": case_tau_soft,
    "mu = 0: spreads to the domain guard": case_mu_zero,
    "mu = 1e-6": case_mu_tiny,
    "mu = 1e6: the Moore rule bit for bit": case_mu_huge,
    "deep pile (200 cells): float32 vs float64 loads": case_deep_pile,
    "long run through the gradient (checkpointed)": case_long_run,
    "degenerate scenes": case_degenerate,
    "stiff region: fits from both sides of the flank": case_stiff_region,
    "bad inputs at the API and the CLI": case_bad_inputs,
    "friction disorder sigma = 0: finite, mass exact, settled": case_disorder_zero,
    "friction disorder sigma = 1e-4: finite, mass exact, settled": case_disorder_tiny,
    "friction disorder sigma = 1: finite, mass exact, settled": case_disorder_one,
    "friction disorder sigma = 3 (the widest accepted): finite, mass exact, settled": case_disorder_max,
}


def run_suite(quick=False) -> list:
    """Every case; an exception is a failure with its message (never a crash of the report)."""
    rows = []
    for name, fn in CASES.items():
        try:
            ok, detail = fn(quick)
        except Exception as e:  # the table reports it
            ok, detail = False, f"{type(e).__name__}: {e}"
        rows.append({"case": name, "ok": bool(ok), "detail": detail})
    return rows
