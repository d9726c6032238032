"""Fitting friction coefficients to a measured crest.

Loss (relative errors, paper Table 3 target by default; :mod:`calibrate.loss`)::

    L(mu) = w_W ((W(mu) - W*) / W*)^2 + w_H ((H(mu) - H*) / H*)^2

with W, H the crest width and height in mm.

Methods (the loops live in :mod:`calibrate.fit.loops`, the figures in
:mod:`calibrate.plots`):

* ``newton`` (default) -- Gauss-Newton on the exact disordered CA
  (:func:`newton_fit`): each iteration runs the current mu and
  finite-difference points around it in one compiled ensemble with common
  random numbers, so the crest and its Jacobian both come from the exact CA
  (near the fit the central difference that ``calibrate gradcheck``
  verified as ``fd_small``; forward steps on half the members while far);
  the step is the minimum-norm least-squares solution, clipped to a trust
  region by optax.  It reports the one-cell range of mu
  (:mod:`calibrate.fit.uncertainty`);
* ``relaxed`` -- optax Adam on the relaxed model's Jacobian applied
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
import sys
import time

import jax.numpy as jnp
import numpy as np
import optax

from calibrate.judge import crest_at, default_scene
from calibrate.fit.loops import (BOUNDS, TraceRow, adam_loop, as_friction, ask_tell_loop, from_mu, saved_iterations,
                                 to_mu)
from calibrate.loss import loss
from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.fit.result import FitResult
from calibrate.fit.uncertainty import one_cell_range
from calibrate.estimators.score import score_gradient
from calibrate.targets import EXPERIMENT, Target
from jaxca.lattice import CELL_MM
from jaxca.paper import MEASURED_MU
from jaxca.scenes import Scene
from jaxca.coefficients import Friction, check_field

__all__ = ["DISORDER", "cma_fit", "grid_fit", "newton_fit", "reachability_warning", "relaxed_fit", "score_fit",
           "validate"]

MU_NAMES = ("mu_grain", "mu_floor", "mu_wall")

DISORDER = 0.2
"""The friction disorder sigma the main job fits at, fixed (why: docs/friction-model.md section 12)."""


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
        check_field(k, v)
    if disorder is not None:
        check_field("sigma", disorder)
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


def _check_common(target, seed, scene):
    """The arguments every fit takes: a :class:`Target`, a seed in [0, 2**32), a jaxca Scene or ``None``."""
    if not isinstance(target, Target):
        raise ValueError(f"target must be a calibrate.targets.Target (width_mm, height_mm, weights), got"
                         f" {type(target).__name__} {target!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")
    if scene is not None and not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxca Scene (jaxca.scenes) or None, got {type(scene).__name__}")


def _check_relaxed_2d(scene):
    if scene.ndim != 2:
        raise ValueError("the relaxed method is 2D only (the mean-field relaxation has no 3D form yet); fit a 3D"
                         " scene with --method score (the stochastic 3D rule's gradient), grid or cma")
    if scene.name != "cylinder":
        raise ValueError(f"the relaxed method's twin is built for the pipe-lift cylinder (2D), not the {scene.name}"
                         " scene; fit other scenes with the exact CA (newton, grid or cma)")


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
    check = crest_at(as_friction([mu]), seeds=validate_seeds, seed=seed + 1, scene=scene)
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


def members_to_one_cell(rows, cum_members, target):
    """Exact members run up to the first iteration whose crest was within one cell of ``target`` on both numbers.

    ``rows`` are :class:`TraceRow` whose crests are exact-CA ensembles (the
    search's own, few-seed ones); ``cum_members`` the members run up to the
    end of each.  ``None`` if no iteration got there.
    """
    for r, m in zip(rows, cum_members):
        if (r.edge_hit == 0 and abs(r.width_mm - target.width_mm) <= CELL_MM
                and abs(r.height_mm - target.height_mm) <= CELL_MM):
            return int(m)
    return None


def _finish(method, mu, rows, times, *, target, validate_seeds, seed, scene, names, iterations, calls, members,
            grid=None, checks=None, cum_members=None, jacobian=None, fit_sem=None, stop=None) -> FitResult:
    """Validate ``mu`` on the exact CA and build the result (one compiled run and ``validate_seeds`` more).

    ``cum_members``: exact members run by the end of each row, when the
    rows' crests are exact (for :func:`members_to_one_cell`); ``jacobian``:
    the exact crest's ``(2, n)`` Jacobian at ``mu``, for the one-cell range; ``fit_sem``: the sem of the
    search crest ``mu`` was chosen on, for the range's ``se``.
    """
    t = time.perf_counter()
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    rng = None
    if jacobian is not None:
        rng = one_cell_range(mu, jacobian, (exact["width_mm"]["mean"], exact["height_mm"]["mean"]),
                             (exact["width_mm"]["sem"], exact["height_mm"]["sem"]), target, names, fit_sem=fit_sem)
    return FitResult(
        method=method, mu={n: float(mu[n]) for n in MU_NAMES + (("disorder",) if "disorder" in mu else ())},
        exact=exact, loss=final_loss,
        loss_history=[r.loss for r in rows], iterations=iterations, simulator_calls=calls + 1,
        members=members + validate_seeds, wall_s=(times[-1] if times else 0.0) + time.perf_counter() - t,
        grid=grid or {"names": list(names), "axes": [], "loss": []}, trajectory=tuple(rows), checks=checks,
        iteration_wall_s=times, iteration_members=None if cum_members is None else [int(m) for m in cum_members],
        members_to_one_cell=None if cum_members is None else members_to_one_cell(rows, cum_members, target),
        uncertainty=rng, stop=stop)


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
    _check_common(target, seed, scene)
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
                   scene=scene, names=names, iterations=rounds, calls=s.calls, members=s.members, grid=record,
                   cum_members=s.cum_members)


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
    _check_common(target, seed, scene)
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
                   scene=scene, names=names, iterations=iters, calls=s.calls, members=s.members,
                   cum_members=s.cum_members)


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
    _check_common(target, seed, scene)
    _check_ints({"seeds": 2}, iters=iters, seeds=seeds, validate_seeds=validate_seeds, steps=steps)
    _check_adam(lr, tau)
    _check_resume_iters(iters, checkpoint, resume)
    scene = scene or default_scene()

    def estimate(mu, tau_k, k):
        return score_gradient(scene, Friction(**mu), tau=tau_k, target=target, seeds=seeds, seed=seed + 7919 * k,
                              steps=steps)

    run = adam_loop("score", estimate, names, base, iters=iters, lr=lr, tau=tau, checkpoint=checkpoint,
                    resume=resume, progress=progress, label="stochastic",
                    settings={"target": _target_id(target), "seeds": seeds, "steps": steps, "seed": seed,
                              "scene": _scene_id(scene)})
    runs = iters  # every iteration, those before a resume too, as wall_s counts them (each runs the same ensemble)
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
    _check_common(target, seed, scene)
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
            return relaxed_gradient(scene, Friction(**mu), tau=tau_k, target=target, steps=steps)
        ev = crest_at(as_friction([mu]), seeds=check_seeds, seed=seed + 2, scene=scene)
        ext = (float(ev["width_mm"][0]), float(ev["height_mm"][0]))
        r = relaxed_gradient(scene, Friction(**mu), tau=tau_k, target=target, steps=steps, exact_crest=ext)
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
    runs = iters  # every iteration, those before a resume too, as wall_s counts them (each runs the same ensembles)
    return _finish("relaxed", mu, run.rows, run.times, target=target, validate_seeds=validate_seeds, seed=seed,
                   scene=scene, names=names, iterations=iters, calls=runs * (2 if exact_residual else 1),
                   members=runs * check_seeds * exact_residual, checks=checks,
                   cum_members=([check_seeds * (k + 1) for k in range(len(run.rows))] if exact_residual else None))


# ------------------------------------------------------------------ the main job: Gauss-Newton on the exact CA

def _fd_candidates(mu, names, h, central=True):
    """The current point, then the finite-difference points: ``(candidates, pairs)``.

    ``central``: mu -/+ ``h`` along each coefficient (the central difference
    of ``fd_small``; next to a bound of the box the pair is shifted inside
    it, keeping its width ``2 h``).  Otherwise one forward step of ``h``
    (backward at the upper bound), differenced against the current point.
    ``pairs[j] = (low index, high index, width in mu)`` for coefficient ``j``.
    """
    cands, pairs = [mu], []
    for n in names:
        lo_b, hi_b = BOUNDS[n]
        if central:
            a = min(max(mu[n] - h, lo_b), hi_b - 2 * h)
            cands += [dict(mu, **{n: a}), dict(mu, **{n: a + 2 * h})]
            pairs.append((len(cands) - 2, len(cands) - 1, 2 * h))
        else:
            d = h if mu[n] + h <= hi_b else -h
            cands.append(dict(mu, **{n: mu[n] + d}))
            pairs.append((0, len(cands) - 1, d))
    return cands, pairs


def _jacobian(ev, pairs, level=0.95):
    """``(2, n)`` d(width, height)/d(mu), mm per unit mu, and its sem: each member's CRN difference, averaged.

    Column ``j`` differences the candidates of ``pairs[j]`` (:func:`_fd_candidates`).
    An entry not different from 0 at confidence ``level`` (two-sided Student
    t with members - 1 degrees of freedom: 3.18 sem at 4 members, 2.36 at 8)
    is set to 0: the crest does not measurably move that way (the height
    moves by whole cells per member, so one member's jump is noise), and
    Gauss-Newton takes no step on noise.
    """
    from scipy.stats import t as student_t  # deferred: only the fit needs it
    jac, sem = np.zeros((2, len(pairs))), np.zeros((2, len(pairs)))
    for j, (i0, i1, d) in enumerate(pairs):
        for i, q in enumerate(("width", "height")):
            a = ev[f"{q}_all"]
            diff = (np.asarray(a[i1], np.float64) - np.asarray(a[i0], np.float64)) / d
            jac[i, j] = diff.mean()
            sem[i, j] = diff.std(ddof=1) / np.sqrt(diff.size)
    n = np.asarray(ev["width_all"]).shape[1]
    z = float(student_t.ppf(0.5 + level / 2, n - 1))
    return np.where(np.abs(jac) > z * sem, jac, 0.0), sem


def gauss_newton_step(jac, crest, target, rcond=1e-2):
    """The Gauss-Newton step ``delta`` (unit mu) on the loss's scaled residuals: the minimum-norm least squares.

    The residuals ``r_q = sqrt(w_q) (c_q - t_q) / t_q`` make ``sum r_q^2``
    the loss of :mod:`calibrate.loss`; with ``Js`` the Jacobian scaled the
    same way, ``delta = -Js^+ r``, the pseudo-inverse cut at ``rcond`` of
    the largest singular value.  A coefficient the crest does not move (a
    zero column) gets no step, and a direction the crest cannot resolve (a
    singular value under the cut) gets none either; when one number alone
    moves (the other's row is zero), the step is shared between the
    coefficients in proportion to their effect on it.
    """
    t = np.array([target.width_mm, target.height_mm], np.float64)
    w = np.sqrt(np.array([target.width_weight, target.height_weight], np.float64)) / t
    js = w[:, None] * np.asarray(jac, np.float64)
    r = w * (np.asarray(crest, np.float64) - t)
    if not np.any(js):
        return np.zeros(js.shape[1])
    return -np.linalg.lstsq(js, r, rcond=rcond)[0]


def newton_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=8, seeds=8, h=0.05,
               max_step=0.4, disorder=DISORDER, validate_seeds=64, seed=0, scene=None, progress=True) -> FitResult:
    """The main job's fit: Gauss-Newton on the exact disordered CA, stepped by optax.

    Each iteration runs, in one compiled ensemble with common random numbers
    (the same keys every iteration, so the search sees one smooth sample of
    the ensemble), the current mu and finite-difference points around it.
    That gives the exact crest and its Jacobian (mm per unit mu) in two modes:

    * **far** (from the start, while the trust region clips the step):
      one forward step per coefficient on ``seeds // 2`` members, ``(n + 1)
      seeds / 2`` member-runs: a rough step is all the trust region lets
      through there;
    * **near** (from the first step the trust region does not clip, for
      good): central differences on ``seeds`` members, ``(2 n + 1) seeds``
      member-runs.  A one-sided difference misses the height's fall just
      below the fit, where every member's height has already stepped up a
      cell, so the fit would match the width alone.

    The Gauss-Newton step (:func:`gauss_newton_step`) is the update; optax
    clips each coefficient's change to the trust region ``max_step`` (a box,
    so a clipped step may turn), and the point is kept in :data:`BOUNDS`.

    * An iterate whose loss is worse than the best so far (the first near
      iterate is compared on the far mode's members) is not stepped from:
      the next point is halfway back to the best one, and the trust region
      halves.  In the near mode that happens only after a step predicted to
      move the crest by a cell or more (the crest is not linear over it); a
      smaller rejected step stops the search.
    * In the near mode a step that reverses the last one's direction
      shrinks the trust region to half the last step: the sample's crest is
      a fine staircase (each member's height moves by whole cells), and
      Gauss-Newton can bounce across one of its steps.
    * The search stops in the near mode when every coefficient's step is
      below ``h / 5`` (finer than the finite difference resolves), or when
      no Jacobian entry is significant.

    The best iterate is judged on the exact CA with ``validate_seeds`` fresh
    seeds; its Jacobian and that crest's sem give the one-cell range of
    each coefficient (:func:`calibrate.fit.uncertainty.one_cell_range`).

    Args:
      disorder: the exact CA's quenched friction disorder sigma (fixed, not
        fitted; :data:`DISORDER` by default; 0 is the paper's rule, whose
        staircase leaves the Jacobian zero or meaningless).
      seeds: members per evaluated point in the near mode (3D: 8 gives a
        diameter sem near 0.2 mm); the far mode uses half.
      h: the finite-difference step in mu (the forward step far, the half
        width of the central difference near).
      max_step: the trust region, in mu, per coefficient and iteration.
    """
    names, base = _start(names, start, disorder=disorder)
    _check_common(target, seed, scene)
    _check_ints({"seeds": 2}, iters=iters, seeds=seeds, validate_seeds=validate_seeds)
    for n, v, lo, hi in (("h", h, 0.0, 0.2), ("max_step", max_step, 0.0, 1.4)):  # 2 h fits in every box
        if not (np.isfinite(v) and lo < v <= hi):
            raise ValueError(f"{n} must be in ({lo:g}, {hi:g}], got {v}")
    scene = scene or default_scene()
    opt = optax.chain(optax.inject_hyperparams(optax.clip)(max_delta=float(max_step)), optax.scale(-1.0))
    x = np.array([base[n] for n in names], np.float64)
    state = opt.init(jnp.zeros(len(names), jnp.float32))
    lo, hi = (np.array([BOUNDS[n][i] for n in names]) for i in (0, 1))
    t0 = time.perf_counter()
    rows, times, cum, members, best, trust, stop = [], [], [], 0, None, float(max_step), None
    near, coarse, last = False, max(2, seeds // 2), None
    for k in range(iters):
        mu = dict(base, **{n: float(v) for n, v in zip(names, x)})
        cands, pairs = _fd_candidates(mu, names, h, central=near)
        n_seeds = seeds if near else coarse
        ev = crest_at(as_friction(cands), seeds=n_seeds, seed=seed, scene=scene, stop_at_edge=True)
        members += ev["members"]
        cum.append(members)
        c = (float(ev["width_mm"][0]), float(ev["height_mm"][0]))
        edge = float(ev["edge_hit"][0])
        ls = float(loss(*c, target)) if edge == 0 else float("inf")
        jac, _ = _jacobian(ev, pairs)
        sem = (float(ev["width_sem"][0]), float(ev["height_sem"][0]))
        rows.append(TraceRow({n: mu[n] for n in names}, 0.0, c[0], c[1], ls, edge))
        times.append(time.perf_counter() - t0)
        if best is None:
            accepted = True
        elif near == best[4]:
            accepted = ls <= best[1]
        else:  # the first near iterate: compared with the far best on the far mode's members (a subset of its own)
            sub = [float(np.mean(ev[f"{q}_all"][0][:coarse])) for q in ("width", "height")]
            accepted = edge == 0 and float(loss(*sub, target)) <= best[1]
        if accepted:
            best = (x.copy(), ls, jac, k, near, sem)
            g = -gauss_newton_step(jac, c, target)  # the preconditioned gradient; optax steps along -g
            if near and last is not None and np.dot(-g, last) < 0:  # a reversal: bouncing across a step
                trust = min(trust, 0.5 * float(np.max(np.abs(last))))
            state[0].hyperparams["max_delta"] = jnp.asarray(trust, jnp.float32)
            upd, state = opt.update(jnp.asarray(g, jnp.float32), state)
            upd = np.asarray(upd, np.float64)
            note = "step " + ", ".join(f"{d:+.4f}" for d in upd)
        else:
            trust *= 0.5
            upd = 0.5 * (best[0] - x)
            note = f"worse than iteration {best[3] + 1}: halfway back, trust region {trust:.3g}"
        if progress:
            print(f"iter {k + 1}/{iters}: loss {ls:.5f} (exact crest {c[0]:.1f} x {c[1]:.1f} mm, {n_seeds} seeds,"
                  f" {'near: central' if near else 'far: forward'} differences) at"
                  f" {', '.join(f'{n}={mu[n]:.4f}' for n in names)}; "
                  + "; ".join(f"d(width, height)/d{n} {jac[0, j]:+.1f}, {jac[1, j]:+.1f} mm"
                              for j, n in enumerate(names))
                  + f"; {note}; {times[-1]:.1f} s", file=sys.stderr)
        x_new = np.clip(x + upd, lo, hi)
        if near and not accepted and best[4] and np.all(np.abs(best[2] @ (x - best[0])) < CELL_MM):
            stop = (f"stopped at iteration {k + 1}: a step predicted to move the crest by less than a cell made"
                    " the sample's loss worse, so its noise outweighs what is left to gain; the best iterate is kept")
            break
        if near and accepted and not np.any(jac):
            stop = (f"stopped at iteration {k + 1}: no entry of the Jacobian differs from 0 at 95 % on {n_seeds}"
                    " members, so no step can be resolved")
            break
        if near and accepted and np.all(np.abs(x_new - x) < h / 5):
            stop = (f"converged at iteration {k + 1}: the next step is below {h / 5:g} in every coefficient,"
                    " finer than the finite difference resolves")
            break
        if near and accepted:
            last = x_new - x
        if accepted and not np.any(np.abs(upd) >= trust * (1 - 1e-6)):
            near = True  # the trust region no longer binds: measure the Jacobian properly from here on
        x = x_new
    mu = dict(base, **{n: float(v) for n, v in zip(names, best[0])})
    return _finish("newton", mu, rows, times, target=target, validate_seeds=validate_seeds, seed=seed, scene=scene,
                   names=names, iterations=len(rows), calls=len(rows), members=members, cum_members=cum,
                   jacobian=best[2], fit_sem=best[5], stop=stop)
