"""Gradient-free baseline: CMA-ES (the optional ``cma`` package) on the exact-CA loss.

The search runs on the sigmoid-bounded coordinates of
:meth:`calibrate.fit.problem.Problem.from_theta` (initial step ``cma_step``
there, about a quarter of the useful range of theta, -4 to 4: the loss has
plateaus, and with a step of 0.3 a first run never left the measured mu's
plateau); each generation's ``popsize`` candidates are one compiled exact
ensemble of ``popsize x seeds`` members with common random numbers.
``iters`` generations, then the best candidate is validated like every fit.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from calibrate.fit.asktell import Best, judge_round
from calibrate.fit.config import CmaConfig
from calibrate.fit.driver import Final, Solver

__all__ = ["CmaSolver"]


class CmaState(NamedTuple):
    es: Any  # the cma package's CMAEvolutionStrategy (it keeps its own state and is advanced in place)
    best: Best | None


@dataclass(frozen=True)
class CmaSolver(Solver):
    config: CmaConfig
    method = "cma"
    label = "generation"

    def __post_init__(self):
        _cma()  # refused before any work when the package is missing

    def init(self, problem) -> CmaState:
        x0 = problem.to_theta(problem.x0).tolist()
        if len(x0) == 1:
            x0 = x0 * 2  # CMA-ES needs two dimensions; the second one is ignored
        opts = {"popsize": self.config.popsize, "seed": problem.seed + 1, "verbose": -9}
        return CmaState(_cma().CMAEvolutionStrategy(x0, self.config.cma_step, opts), None)

    def step(self, problem, s: CmaState, k):
        thetas = s.es.ask()
        n = len(problem.names)
        xs = [tuple(problem.from_theta(np.asarray(t)[:n]).values()) for t in thetas]
        best, _, ls, step = judge_round(problem, xs, self.config.seeds, s.best)
        s.es.tell(thetas, [float(v) if np.isfinite(v) else 1e6 for v in ls])
        return CmaState(s.es, best), step

    def final(self, problem, s: CmaState, rows) -> Final:
        return Final(s.best.x)


def _cma():
    try:
        import cma  # deferred: an optional extra
    except ImportError as e:
        raise ValueError("the CMA-ES baseline needs the 'cma' package: pip install 'jaxca[baseline]'") from e
    return cma
