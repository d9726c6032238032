"""The gradient solver: optax Adam on sigmoid-bounded coordinates, one gradient estimate per iteration.

The point is ``theta`` (float32), the coefficients ``mu = lo + (hi - lo)
sigmoid(theta)`` (:meth:`calibrate.fit.problem.Problem.from_theta`, whose
``jax.vjp`` carries the gradient to ``theta``); the gradient is clipped to
norm 1 (a non-finite one counts as 0 and is reported), tau follows a
geometric schedule (:func:`tau_schedule`), and the state is checkpointed
after every iteration by the driver.  The gradient estimates are in
:mod:`calibrate.fit.gradients`: the relaxed model's Jacobian (``relaxed``)
and the score function (``score``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from calibrate.fit.config import AdamConfig
from calibrate.fit.driver import Final, Solver, Step
from calibrate.fit.result import TraceRow

__all__ = ["AdamSolver", "tau_schedule"]


def tau_schedule(tau, iters):
    """Geometric annealing from ``tau[0]`` to ``tau[1]`` over ``iters`` iterations, as an optax schedule."""
    return optax.exponential_decay(float(tau[0]), transition_steps=max(iters - 1, 1),
                                   decay_rate=float(tau[1]) / float(tau[0]))


class AdamState(NamedTuple):
    theta: np.ndarray  # float32 (n,): sigmoid coordinates of the fitted coefficients, after the last update
    opt: Any  # the optax state (gradient clip, Adam)
    first: int  # the iteration this run started at (> 0 when resumed)
    bad: int  # gradients of this run that were not finite (taken as 0)


@dataclass(frozen=True)
class AdamSolver(Solver):
    """``estimate(x, tau, k) -> {"grad": {name: dL/dmu}, "loss", "width_mm", "height_mm"[, "edge_hit"]}``."""

    method: str
    config: AdamConfig
    estimate: Callable
    crest: str  # what the progress line calls the crest the loss was taken on
    cost: tuple  # (compiled runs, ensemble members) of one iteration
    extra: Callable  # problem -> the method's own settings a resume must match
    exact_rows: bool  # the rows' crests are exact-CA ensembles; the fit is then the best of them

    def _opt(self):
        return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(self.config.lr))

    def init(self, problem) -> AdamState:
        theta = problem.to_theta(problem.x0).astype(np.float32)
        return AdamState(theta, self._opt().init(theta), 0, 0)

    def step(self, problem, s: AdamState, k):
        tau_k = float(tau_schedule(self.config.tau, self.iters)(k))
        fitted, pullback = jax.vjp(problem.from_theta, jnp.asarray(s.theta))
        x = [fitted[n] for n in problem.names]
        r = self.estimate(x, tau_k, k)
        (g,) = pullback({n: jnp.float32(r["grad"][n]) for n in problem.names})
        g = np.asarray(g)
        bad = s.bad + (not np.all(np.isfinite(g)))
        g = np.where(np.isfinite(g), g, 0.0).astype(np.float32)
        updates, opt = self._opt().update(g, s.opt, s.theta)
        theta = np.asarray(optax.apply_updates(s.theta, updates))
        row = TraceRow(problem.fitted(x), tau_k, r["width_mm"], r["height_mm"], float(r["loss"]),
                       float(r.get("edge_hit", 0.0)))
        text = (f"loss {r['loss']:.5f} ({self.crest} crest {r['width_mm']:.1f} x {r['height_mm']:.1f} mm) at"
                f" {problem.text(row.mu.values())}, tau {tau_k:.3g}, ")
        return AdamState(theta, opt, s.first, bad), Step(row, *self.cost, text)

    def saved(self, s: AdamState):
        return s.theta, s.opt

    def resume(self, problem, s: AdamState, theta, opt, rows):
        """The state and the steps of a checkpoint's ``rows``; refused if ``iters`` changes their tau schedule."""
        schedule = tau_schedule(self.config.tau, self.iters)
        if not np.allclose([r.tau for r in rows], [float(schedule(k)) for k in range(len(rows))], rtol=1e-6):
            raise ValueError(f"resuming with {self.iters} iterations changes the tau schedule of the {len(rows)}"
                             " done; keep --iters, or use a constant tau")
        return AdamState(theta, opt, len(rows), 0), [Step(r, *self.cost, "") for r in rows]

    def settings(self, problem) -> dict:
        """What a checkpoint records and a resume must match."""
        base = {k: float(v) for k, v in problem.base.items()}
        return {"method": self.method, "names": list(problem.names), "start": base, "lr": float(self.config.lr),
                "tau": [float(t) for t in self.config.tau], **self.extra(problem)}

    def final(self, problem, s: AdamState, rows) -> Final:
        warning = None
        if s.bad:
            warning = f"{s.bad} of {self.iters - s.first} gradients were not finite and were taken as 0"
        if self.exact_rows:  # every iterate's exact crest (resumed ones too); loss None: grains reached the edge
            checks = [{"mu": r.mu, "width_mm": r.width_mm, "height_mm": r.height_mm,
                       "loss": float(problem.loss(r.width_mm, r.height_mm)) if r.edge_hit == 0 else None,
                       "edge_hit": r.edge_hit} for r in rows]
            valid = [c for c in checks if c["loss"] is not None]
            if valid:
                return Final(list(min(valid, key=lambda c: c["loss"])["mu"].values()), checks=checks, warning=warning)
            return Final(self._last(problem, s), checks=checks, warning=warning)
        return Final(self._last(problem, s), warning=warning)

    def _last(self, problem, s):
        fitted = problem.from_theta(jnp.asarray(s.theta))
        return [float(fitted[n]) for n in problem.names]
