"""Fitting friction coefficients to a measured crest.

Loss (relative errors, paper Table 3 target by default; :mod:`calibrate.loss`)::

    L(mu) = w_W ((W(mu) - W*) / W*)^2 + w_H ((H(mu) - H*) / H*)^2

with W, H the crest width and height in mm.

Methods (the loops live in :mod:`calibrate.fit.loops`, the figures in
:mod:`calibrate.plots`):

* ``relaxed`` (default) -- optax Adam on the relaxed model's Jacobian applied
  to the exact CA's residual (:func:`relaxed_fit`, :mod:`calibrate.estimators.relaxed`);
* ``score`` -- optax Adam on the score-function gradient of
  :mod:`calibrate.estimators.score` (the exact lattice with random friction decisions
  at temperature tau, annealed), coefficients bounded by a sigmoid, the
  gradient clipped, the state checkpointed for ``--resume``;
* ``grid`` -- the gradient-free baseline: evaluate the exact CA on a grid of
  the fitted coefficients (all points in one compiled ensemble, common random
  numbers), then refine a finer grid around the best point, ``rounds``
  times.  Every evaluation is an exact-CA ensemble, so the loss surface it
  draws is the true one;
* ``cma`` -- CMA-ES (the optional ``cma`` package) on the exact-CA loss.

Every fit ends with the exact CA at the fitted mu on a fresh ensemble
(``validate_seeds``, 256 by default, other seeds than the fit used); that
crest, with its standard error, is the reported result.
"""
from __future__ import annotations

import itertools
import time

import numpy as np

from calibrate.judge import crest_at, default_scene
from calibrate.fit.loops import BOUNDS, adam_loop, ask_tell_loop, from_mu, saved_iterations, to_mu
from calibrate.loss import loss
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.fit.result import FitResult
from calibrate.estimators.score import score_gradient
from calibrate.targets import EXPERIMENT, Target
from jaxca.lattice import CELL_MM
from jaxca.paper import MEASURED_MU
from jaxca.rules.friction import check_disorder, check_mu

__all__ = ["cma_fit", "grid_fit", "reachability_warning", "relaxed_fit", "score_fit", "validate"]

MU_NAMES = ("mu_grain", "mu_floor", "mu_wall")


def _check_names(names):
    if not names:
        raise ValueError("nothing to fit: give at least one of mu_grain, mu_floor, mu_wall")
    for n in names:
        if n not in BOUNDS:
            raise ValueError(f"cannot fit {n!r}; choose from {sorted(BOUNDS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"repeated coefficient in {names}")
    if "mu_wall" in names:
        raise ValueError("mu_wall has no effect on the cylinder once the pipe is lifted (no walls)")


def _check_ints(lows=None, **values):
    """Every value an integer >= its bound in ``lows`` (default 1)."""
    for n, v in values.items():
        lo = (lows or {}).get(n, 1)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{n} must be an integer >= {lo}, got {v!r}")


def _check_adam(lr, tau):
    if len(tau) != 2 or not (np.all(np.isfinite(tau)) and min(tau) > 0):
        raise ValueError(f"tau must be two positive numbers, got {tau}")
    if not (np.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr}")


def _start(names, start, bounded=True, disorder=None):
    """The fitted names and the starting coefficients (the paper's measured mu where ``start`` is silent).

    With ``disorder`` (sigma), every point the fit judges runs the disordered
    exact rule at that fixed sigma (:func:`calibrate.judge.crest_at`).
    """
    names = tuple(names)
    _check_names(names)
    unknown = sorted(set(start or {}) - set(MU_NAMES))
    if unknown:
        raise ValueError(f"start names {unknown}; a start gives only {list(MU_NAMES)} (the disorder is its own argument)")
    base = dict(MEASURED_MU, **(start or {}))
    for k, v in base.items():
        check_mu(k, v)
    if disorder is not None:
        check_disorder(disorder)
        base["disorder"] = float(disorder)
    for n in names if bounded else ():
        lo, hi = BOUNDS[n]
        if not lo <= base[n] <= hi:
            raise ValueError(f"the start {n} = {base[n]:g} lies outside the fit's bounds [{lo:g}, {hi:g}]")
    return names, base


def _check_resume_iters(iters, checkpoint, resume):
    """An iteration count below a checkpoint's saved one cannot be resumed (clear error, not negative counts)."""
    done = saved_iterations(checkpoint) if resume else None
    if done is not None and iters < done:
        raise ValueError(f"checkpoint {checkpoint} already has {done} iterations; ask for --iters >= {done}")


def _check_relaxed_2d(scene):
    if scene.ndim != 2:
        raise ValueError("the relaxed method is 2D only (the mean-field relaxation has no 3D form yet); fit a 3D"
                         " scene with --method score (the stochastic 3D rule's gradient), grid or cma")


def _scene_id(scene):
    """What a checkpoint records of its scene, so a fit never resumes on another one (e.g. 2D against 3D)."""
    return [scene.name, list(scene.shape), int(scene.n_grains)]


def _target_id(target):
    return [target.width_mm, target.height_mm, target.width_weight, target.height_weight]


def reachability_warning(target: Target, scene) -> str | None:
    """A warning when no model can reach ``target`` on ``scene`` (grains only fall, floors only spread).

    The crest can be no higher than the initial column and no narrower than
    the initial footprint.  Returns ``None`` when neither bound is broken.
    """
    init = np.asarray(scene.init, bool)
    top = (init.any(axis=tuple(range(1, init.ndim))).nonzero()[0].max() + 1) * CELL_MM if init.any() else 0.0
    foot = init[0].nonzero()[0]
    width = (foot.max() - foot.min() + 1) * CELL_MM if foot.size else 0.0
    msgs = []
    if target.height_mm > top:
        msgs.append(f"the target crest ({target.height_mm:g} mm) is higher than the column ({top:g} mm)")
    if target.width_mm < width:
        msgs.append(f"the target crest ({target.width_mm:g} mm) is narrower than the initial footprint ({width:g} mm)")
    if not msgs:
        return None
    return "no model can reach the target: " + "; ".join(msgs) + ". The fit reports the best attainable crest."


def validate(mu, target, validate_seeds, seed, scene):
    """The reported result of every fit: the exact CA at ``mu`` on fresh seeds.

    Returns ``(exact, loss)`` where ``exact`` holds ``width_mm`` and
    ``height_mm`` (``mean``, ``sem``), ``seeds``, ``edge_hit_fraction``,
    ``settled_fraction`` and ``error_mm`` against the target.
    """
    check = crest_at([mu], seeds=validate_seeds, seed=seed + 1, scene=scene)
    exact = {
        "width_mm": {"mean": float(check["width_mm"][0]), "sem": float(check["width_sem"][0])},
        "height_mm": {"mean": float(check["height_mm"][0]), "sem": float(check["height_sem"][0])},
        "seeds": validate_seeds,
        "edge_hit_fraction": float(check["edge_hit"][0]),
        "settled_fraction": float(check["settled"][0]),
        "error_mm": {"width": float(check["width_mm"][0] - target.width_mm),
                     "height": float(check["height_mm"][0] - target.height_mm)},
    }
    return exact, float(loss(check["width_mm"][0], check["height_mm"][0], target))


def _finish(method, mu, rows, times, *, target, validate_seeds, seed, scene, names, iterations, calls, members,
            grid=None, checks=None) -> FitResult:
    """Validate ``mu`` on the exact CA and build the result (one compiled run and ``validate_seeds`` more)."""
    t = time.perf_counter()
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    return FitResult(
        method=method, mu={n: float(mu[n]) for n in MU_NAMES + (("disorder",) if "disorder" in mu else ())},
        exact=exact, loss=final_loss,
        loss_history=[r.loss for r in rows], iterations=iterations, simulator_calls=calls + 1,
        members=members + validate_seeds, wall_s=(times[-1] if times else 0.0) + time.perf_counter() - t,
        grid=grid or {"names": list(names), "axes": [], "loss": []}, trajectory=tuple(rows), checks=checks,
        iteration_wall_s=times)


# ------------------------------------------------------------------ gradient-free: grid and CMA-ES

def grid_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, points=7, rounds=3,
             seeds=32, validate_seeds=256, seed=0, scene=None, progress=True, disorder=None) -> FitResult:
    """Gradient-free fit on the exact CA: coarse grid, then ``rounds`` of refinement.

    Args:
      target: the crest to match.
      names: coefficients to fit; the others stay at ``start`` (default: the
        paper's measured values).
      points: grid points per coefficient per round.
      seeds: ensemble size per grid point during the search.
      validate_seeds: ensemble size of the final exact check (fresh seeds).
      scene: the cylinder scene (default :func:`calibrate.judge.default_scene`).
      disorder: ``None`` (the paper's rule) or a fixed quenched friction
        disorder sigma of the exact CA (``mu`` then records it).
    """
    names, base = _start(names, start, bounded=False, disorder=disorder)
    _check_ints({"points": 2}, points=points, rounds=rounds, seeds=seeds, validate_seeds=validate_seeds)
    box = {n: list(BOUNDS[n]) for n in names}
    record = {}

    def ask(r):
        axes = [np.linspace(*box[n], points) for n in names]
        return [dict(base, **dict(zip(names, pt))) for pt in itertools.product(*axes)], axes

    def tell(r, axes, ls, ev, best):
        if r == 0:
            shape = [points] * len(names)
            record.update(names=list(names), axes=[a.tolist() for a in axes], loss=ls.reshape(shape).tolist(),
                          width_mm=ev["width_mm"].reshape(shape).tolist(),
                          height_mm=ev["height_mm"].reshape(shape).tolist())
        for n in names:  # shrink the box around the best point
            step = (box[n][1] - box[n][0]) / (points - 1)
            c = best.mu[n]
            box[n] = [max(BOUNDS[n][0], c - step), min(BOUNDS[n][1], c + step)]

    s = ask_tell_loop(ask, tell, rounds, names, target=target, seeds=seeds, seed=seed, scene=scene,
                      progress=progress, label="round")
    return _finish("grid", s.best.mu, s.rows, s.times, target=target, validate_seeds=validate_seeds, seed=seed,
                   scene=scene, names=names, iterations=rounds, calls=s.calls, members=s.members, grid=record)


def cma_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=8, popsize=8,
            sigma=1.0, seeds=32, validate_seeds=256, seed=0, scene=None, progress=True, disorder=None) -> FitResult:
    """Gradient-free baseline: CMA-ES (the ``cma`` package) on the exact-CA loss.

    The search runs on the sigmoid-bounded coordinates of
    :func:`calibrate.fit.loops.to_mu` (step size ``sigma`` there, about a quarter
    of the useful range of theta, -4 to 4: the loss has plateaus, and with
    sigma = 0.3 a first run never left the measured mu's plateau); each
    generation's ``popsize`` candidates are one compiled exact ensemble of
    ``popsize x seeds`` members with common random numbers.  ``iters``
    generations, then the best candidate is validated like every fit.
    ``sigma`` is CMA-ES's step size; ``disorder`` is the exact CA's
    friction disorder width, as in :func:`grid_fit`.
    """
    try:
        import cma  # deferred: an optional extra
    except ImportError as e:
        raise ValueError("the CMA-ES baseline needs the 'cma' package: pip install 'jaxca[baseline]'") from e
    names, base = _start(names, start, disorder=disorder)
    _check_ints({"seeds": 2}, iters=iters, popsize=popsize, seeds=seeds, validate_seeds=validate_seeds)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be finite and > 0, got {sigma}")
    x0 = from_mu(base, names).tolist()
    if len(x0) == 1:
        x0 = x0 * 2  # CMA-ES needs two dimensions; the second one is ignored
    es = cma.CMAEvolutionStrategy(x0, sigma, {"popsize": popsize, "seed": seed + 1, "verbose": -9})

    def ask(k):
        xs = es.ask()
        return [dict(base, **to_mu(np.asarray(x)[: len(names)], names)) for x in xs], xs

    def tell(k, xs, ls, ev, best):
        es.tell(xs, [float(v) if np.isfinite(v) else 1e6 for v in ls])

    s = ask_tell_loop(ask, tell, iters, names, target=target, seeds=seeds, seed=seed, scene=scene,
                      progress=progress, label="generation")
    return _finish("cma", s.best.mu, s.rows, s.times, target=target, validate_seeds=validate_seeds, seed=seed,
                   scene=scene, names=names, iterations=iters, calls=s.calls, members=s.members)


# ------------------------------------------------------------------ gradient methods: score and relaxed

def score_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=10, seeds=64,
              lr=0.1, tau=(0.05, 0.01), steps=150, validate_seeds=256, seed=0, scene=None, checkpoint=None,
              resume=False, progress=True) -> FitResult:
    """Gradient fit with the score-function estimator (:mod:`calibrate.estimators.score`) and optax Adam.

    See :func:`calibrate.fit.loops.adam_loop` for the loop (bounds, clipping,
    tau annealing, checkpoint and ``resume``).  Each iteration is one
    stochastic ensemble of ``seeds`` members over a fixed horizon of ``steps``.
    """
    names, base = _start(names, start)
    _check_ints({"seeds": 2}, iters=iters, seeds=seeds, validate_seeds=validate_seeds, steps=steps)
    _check_adam(lr, tau)
    _check_resume_iters(iters, checkpoint, resume)
    scene = scene or default_scene()

    def estimate(mu, tau_k, k):
        return score_gradient(scene, {**mu, "tau": tau_k}, target=target, seeds=seeds, seed=seed + 7919 * k,
                              steps=steps)

    run = adam_loop("score", estimate, names, base, iters=iters, lr=lr, tau=tau, checkpoint=checkpoint,
                    resume=resume, progress=progress, label="stochastic",
                    settings={"target": _target_id(target), "seeds": seeds, "steps": steps, "seed": seed,
                              "scene": _scene_id(scene)})
    runs = iters - run.first
    return _finish("score", run.mu, run.rows, run.times, target=target, validate_seeds=validate_seeds, seed=seed,
                   scene=scene, names=names, iterations=iters, calls=runs, members=runs * seeds)


def relaxed_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=20, lr=0.1,
                tau=(0.5, 0.5), steps=150, residual="exact", check_seeds=32, validate_seeds=256, seed=0,
                scene=None, checkpoint=None, resume=False, progress=True) -> FitResult:
    """Gradient fit through the relaxed model (:mod:`calibrate.estimators.relaxed`) with optax Adam.

    Each iteration (loop: :func:`calibrate.fit.loops.adam_loop`, with bounds,
    clipping, tau annealing, checkpoint and ``resume``) takes the Jacobian
    d(width, height)/d(mu) of the relaxed crest from ``jax.vjp`` through one
    deterministic relaxed run.  With ``residual="exact"`` (default) the
    loss and its residual come from the exact CA (``check_seeds`` seeds,
    the same keys every iteration) at the current mu, so the relaxed
    model's bias in the crest never enters the fit, only its sensitivities:
    ``grad = J_relaxed^T dL/dcrest(exact crest)``.  ``residual="relaxed"``
    fits the relaxed crest itself (no exact run inside the loop).

    With the exact residual, the iterate with the lowest exact loss (and no
    grain at the domain edge) is kept; otherwise the last one.  It is then
    judged on the exact CA with ``validate_seeds`` fresh seeds: the reported
    result.
    """
    names, base = _start(names, start)
    _check_ints(iters=iters, validate_seeds=validate_seeds, steps=steps, check_seeds=check_seeds)
    _check_adam(lr, tau)
    if residual not in ("exact", "relaxed"):
        raise ValueError(f"residual must be 'exact' or 'relaxed', got {residual!r}")
    _check_resume_iters(iters, checkpoint, resume)
    scene = scene or default_scene()
    _check_relaxed_2d(scene)
    exact_residual = residual == "exact"

    def estimate(mu, tau_k, k):
        if not exact_residual:
            return relaxed_gradient(scene, {**mu, "tau": tau_k}, target=target, steps=steps)
        ev = crest_at([mu], seeds=check_seeds, seed=seed + 2, scene=scene)
        ext = (float(ev["width_mm"][0]), float(ev["height_mm"][0]))
        r = relaxed_gradient(scene, {**mu, "tau": tau_k}, target=target, steps=steps, exact_crest=ext)
        # progress and the trajectory show the exact crest the loss was taken on
        return dict(r, width_mm=ext[0], height_mm=ext[1], edge_hit=float(ev["edge_hit"][0]))

    run = adam_loop("relaxed", estimate, names, base, iters=iters, tau=tau, lr=lr, checkpoint=checkpoint,
                    resume=resume, progress=progress, label="exact" if exact_residual else "relaxed",
                    settings={"target": _target_id(target), "residual": residual, "check_seeds": check_seeds,
                              "steps": steps, "seed": seed, "scene": _scene_id(scene)})
    mu, checks = run.mu, None
    if exact_residual:  # every iterate's exact crest (resumed ones too); loss None: grains reached the domain edge
        checks = [{"mu": r.mu, "width_mm": r.width_mm, "height_mm": r.height_mm,
                   "loss": float(loss(r.width_mm, r.height_mm, target)) if r.edge_hit == 0 else None,
                   "edge_hit": r.edge_hit} for r in run.rows]
        valid = [c for c in checks if c["loss"] is not None]
        if valid:
            mu = dict(base, **min(valid, key=lambda c: c["loss"])["mu"])
    runs = iters - run.first
    return _finish("relaxed", mu, run.rows, run.times, target=target, validate_seeds=validate_seeds, seed=seed,
                   scene=scene, names=names, iterations=iters, calls=runs * (2 if exact_residual else 1),
                   members=runs * check_seeds * exact_residual, checks=checks)
