"""The main job's solver: Gauss-Newton on the exact disordered CA, its step clipped to a trust region by optax.

Each iteration runs, in one compiled ensemble with common random numbers
(the same keys every iteration, so the search sees one smooth sample of
the ensemble), the current mu and finite-difference points around it
(:func:`fd_candidates`).  That gives the exact crest and its Jacobian (mm
per unit mu, :func:`crn_jacobian`) in two modes:

* **far** (from the start, while the trust region clips the step): one
  forward step per coefficient on ``seeds // 2`` members, ``(n + 1) seeds
  / 2`` member-runs: a rough step is all the trust region lets through;
* **near** (from the first step the trust region does not clip, for
  good): central differences on ``seeds`` members, ``(2 n + 1) seeds``
  member-runs.  A one-sided difference misses the height's fall just below
  the fit, where every member's height has already stepped up a cell, so
  the fit would match the width alone.

The descent is the Gauss-Newton step on the problem's scaled residuals
(:func:`gauss_newton_step`); the search is a trust region: optax clips each
coefficient's change to it (a box, so a clipped step may turn), and the
point is kept in the bounds.

* An iterate whose loss is worse than the best so far is not stepped from:
  the next point is halfway back to the best one, and the trust region
  halves.  The first near iterate is compared with the far best on the far
  mode's members; if it is worse, the next point is the far best itself,
  measured again in the near mode and accepted as such (the far mode's few
  members are a coarse sample: halving towards a point that only they
  measured could go on to the iteration cap).  If grains reach the
  domain's edge there on the near mode's members, the search stops, with
  the first near iterate as the fit if it had none.
  In the near mode that happens only after a step predicted to move the
  crest by a cell or more (the crest is not linear over it); a smaller
  rejected step stops the search.
* In the near mode a step that reverses the last one's direction shrinks
  the trust region to half the last step: the sample's crest is a fine
  staircase (each member's height moves by whole cells), and Gauss-Newton
  can bounce across one of its steps.
* The search stops in the near mode when every coefficient's step is below
  ``h / 5`` (finer than the finite difference resolves), or when no
  Jacobian entry is significant.

The best iterate is the fit; its Jacobian and the search crest's sem give
the one-cell range (:func:`calibrate.fit.uncertainty.one_cell_range`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import optax

from calibrate.fit.config import NewtonConfig
from calibrate.fit.driver import Final, Solver, Step
from calibrate.fit.problem import scaled_residuals
from calibrate.fit.result import TraceRow
from jaxca.lattice import CELL_MM

__all__ = ["NewtonSolver", "crn_jacobian", "fd_candidates", "gauss_newton_step"]


def fd_candidates(x, bounds, h, central=True):
    """The current point, then the finite-difference points: ``(candidates, pairs)``, each a point like ``x``.

    ``bounds``: ``(lo, hi)``, the box per coefficient (:attr:`Problem.bounds`).
    ``central``: ``x`` -/+ ``h`` along each coefficient (the central
    difference of ``fd_small``; next to a bound of the box the pair is
    shifted inside it, keeping its width ``2 h``).  Otherwise one forward
    step of ``h`` (backward at the upper bound), differenced against the
    current point.  ``pairs[j] = (low index, high index, width in mu)`` for
    coefficient ``j``.
    """
    cands, pairs = [x], []
    for j, (lo_b, hi_b) in enumerate(zip(*bounds)):
        if central:
            a = min(max(x[j] - h, lo_b), hi_b - 2 * h)
            cands += [_with(x, j, a), _with(x, j, a + 2 * h)]
            pairs.append((len(cands) - 2, len(cands) - 1, 2 * h))
        else:
            d = h if x[j] + h <= hi_b else -h
            cands.append(_with(x, j, x[j] + d))
            pairs.append((0, len(cands) - 1, d))
    return cands, pairs


def _with(x, j, v):
    y = np.array(x, np.float64)
    y[j] = v
    return y


def crn_jacobian(ev, pairs, level=0.95):
    """``(2, n)`` d(width, height)/d(mu), mm per unit mu, and its sem: each member's CRN difference, averaged.

    Column ``j`` differences the candidates of ``pairs[j]`` (:func:`fd_candidates`).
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

    The residuals ``r`` of :func:`calibrate.fit.problem.scaled_residuals`
    make ``sum r_q^2`` the loss of :mod:`calibrate.loss`; with ``Js`` the
    Jacobian scaled the same way, ``delta = -Js^+ r``, the pseudo-inverse cut
    at ``rcond`` of the largest singular value.  A coefficient the crest
    does not move (a zero column) gets no step, and a direction the crest
    cannot resolve (a singular value under the cut) gets none either; when
    one number alone moves (the other's row is zero), the step is shared
    between the coefficients in proportion to their effect on it.
    """
    w, r = scaled_residuals(crest, target)
    js = w[:, None] * np.asarray(jac, np.float64)
    if not np.any(js):
        return np.zeros(js.shape[1])
    return -np.linalg.lstsq(js, r, rcond=rcond)[0]


class Best(NamedTuple):
    """The best iterate so far: the fit if the search ends now."""

    x: np.ndarray
    loss: float
    jac: np.ndarray  # (2, n) at x
    k: int  # its iteration
    near: bool  # measured in the near mode
    sem: tuple  # the sem of its (width, height)


class NewtonState(NamedTuple):
    x: np.ndarray  # the point to measure next, float64 (n,)
    opt: Any  # the optax state of the clip (its max_delta: the trust region)
    trust: float  # the trust region, mu per coefficient
    near: bool  # the near mode (central differences on every member)
    last: np.ndarray | None  # the last accepted near step
    best: Best | None
    stop: str | None  # why the search stopped, once it has
    trial: Best | None = None  # the first near iterate, when it lost to the far best on the far members only


def _clip(max_step):
    """The trust region as optax: clip each coefficient's change (``max_delta``, read from the state), then descend."""
    return optax.chain(optax.inject_hyperparams(optax.clip)(max_delta=float(max_step)), optax.scale(-1.0))


def _with_trust(opt, trust):
    """The clip's state with its ``max_delta`` set to ``trust``."""
    clip = opt[0]
    return (clip._replace(hyperparams={**clip.hyperparams, "max_delta": jnp.asarray(trust, jnp.float32)}), *opt[1:])


@dataclass(frozen=True)
class NewtonSolver(Solver):
    config: NewtonConfig
    method = "newton"

    def init(self, problem) -> NewtonState:
        opt = _clip(self.config.max_step).init(jnp.zeros(len(problem.names), jnp.float32))
        return NewtonState(problem.x0, opt, float(self.config.max_step), False, None, None, None)

    def step(self, problem, s: NewtonState, k):
        cfg, names, (lo, hi) = self.config, problem.names, problem.bounds
        coarse = max(2, cfg.seeds // 2)
        cands, pairs = fd_candidates(s.x, problem.bounds, cfg.h, central=s.near)
        n_seeds = cfg.seeds if s.near else coarse
        ev = problem.evaluate(cands, n_seeds)
        c = (float(ev["width_mm"][0]), float(ev["height_mm"][0]))
        edge = float(ev["edge_hit"][0])
        ls = float(problem.loss(*c)) if edge == 0 else float("inf")
        jac, _ = crn_jacobian(ev, pairs)
        sem = (float(ev["width_sem"][0]), float(ev["height_sem"][0]))
        if s.best is None:
            accepted = True
        elif s.near == s.best.near:
            accepted = ls <= s.best.loss
        elif np.array_equal(s.x, s.best.x):  # the far best, measured again in the near mode: the near best, unless
            accepted = edge == 0 and (s.trial is None or ls <= s.trial.loss)  # the first near iterate beat it there
        else:  # the first near iterate: compared with the far best on the far mode's members (a subset of its own)
            sub = [float(np.mean(ev[f"{q}_all"][0][:coarse])) for q in ("width", "height")]
            accepted = edge == 0 and float(problem.loss(*sub)) <= s.best.loss
        best, trust, opt, last, near, stop, trial = s.best, s.trust, s.opt, s.last, s.near, None, s.trial
        go_to = best.x if s.near and not accepted and best is not None and not best.near else None
        if accepted:
            best = Best(s.x.copy(), ls, jac, k, s.near, sem)
            g = -gauss_newton_step(jac, c, problem.target)  # the preconditioned gradient; optax steps along -g
            if s.near and last is not None and np.dot(-g, last) < 0:  # a reversal: bouncing across a step
                trust = min(trust, 0.5 * float(np.max(np.abs(last))))
            upd, opt = _clip(cfg.max_step).update(jnp.asarray(g, jnp.float32), _with_trust(opt, trust))
            upd = np.asarray(upd, np.float64)
            note = "step " + ", ".join(f"{d:+.4f}" for d in upd)
        elif s.near and not best.near and np.array_equal(s.x, best.x):  # the far best loses on the near members
            upd = np.zeros_like(s.x)
            if edge:
                note = f"the far best has grains at the domain's edge on {cfg.seeds} members"
                best = s.trial or best  # the first near iterate had none there: it is the better fit
            else:
                best = s.trial
                note = f"worse on {cfg.seeds} members than iteration {best.k + 1}: back to it"
                go_to = best.x
        elif s.near and not best.near:  # back to the far best, to measure it in the near mode
            trial = Best(s.x.copy(), ls, jac, k, True, sem) if edge == 0 else None
            trust *= 0.5
            upd = best.x - s.x
            note = (f"worse than iteration {best.k + 1} on its {coarse} members: back to it, measured on {cfg.seeds},"
                    f" trust region {trust:.3g}")
        else:
            trust *= 0.5
            upd = 0.5 * (best.x - s.x)
            note = f"worse than iteration {best.k + 1}: halfway back, trust region {trust:.3g}"
        text = (f"loss {ls:.5f} (exact crest {c[0]:.1f} x {c[1]:.1f} mm, {n_seeds} seeds,"
                f" {'near: central' if s.near else 'far: forward'} differences) at {problem.text(s.x)}; "
                + "; ".join(f"d(width, height)/d{n} {jac[0, j]:+.1f}, {jac[1, j]:+.1f} mm" for j, n in enumerate(names))
                + f"; {note}; ")
        x_new = np.clip(s.x + upd, lo, hi) if go_to is None else np.array(go_to, np.float64)
        if s.near and not accepted and not s.best.near and np.array_equal(s.x, s.best.x) and edge:  # it would come back
            stop = (f"stopped at iteration {k + 1}: the far best, measured again on {n_seeds} members, has grains at"
                    " the domain's edge; " + (f"the first near iterate (iteration {best.k + 1}) had none, and is kept"
                                              if best.near else "it is kept as measured on its far members"))
        elif s.near and not accepted and s.best.near and np.all(np.abs(best.jac @ (s.x - best.x)) < CELL_MM):
            stop = (f"stopped at iteration {k + 1}: a step predicted to move the crest by less than a cell made"
                    " the sample's loss worse, so its noise outweighs what is left to gain; the best iterate is kept")
        elif s.near and accepted and not np.any(jac):
            stop = (f"stopped at iteration {k + 1}: no entry of the Jacobian differs from 0 at 95 % on {n_seeds}"
                    " members, so no step can be resolved")
        elif s.near and accepted and np.all(np.abs(x_new - s.x) < cfg.h / 5):
            stop = (f"converged at iteration {k + 1}: the next step is below {cfg.h / 5:g} in every coefficient,"
                    " finer than the finite difference resolves")
        else:
            if s.near and accepted:
                last = x_new - s.x
            if accepted and not np.any(np.abs(upd) >= trust * (1 - 1e-6)):
                near = True  # the trust region no longer binds: measure the Jacobian properly from here on
        row = TraceRow(problem.fitted(s.x), 0.0, c[0], c[1], ls, edge)
        return NewtonState(x_new, opt, trust, near, last, best, stop, trial), Step(row, 1, ev["members"], text)

    def done(self, s: NewtonState) -> bool:
        return s.stop is not None

    def final(self, problem, s: NewtonState, rows) -> Final:
        """The best iterate, where a coefficient the crest does not measurably move (its Jacobian column is 0 at
        95 % there) is put at its held value (:attr:`Problem.unidentified`: a static coefficient's start, a
        dynamic coefficient's static value): it is not identified, so it keeps the value it is held at
        rather than one a search step gave it."""
        x = np.array(s.best.x, np.float64)
        flat = ~np.any(s.best.jac, axis=0)
        held = problem.x0 if problem.unidentified is None else problem.unidentified
        x[flat] = held[flat]
        return Final(x, jacobian=s.best.jac, fit_sem=s.best.sem, stop=s.stop)
