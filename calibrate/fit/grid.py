"""The gradient-free baseline: a grid of the fitted coefficients on the exact CA, refined around its best point.

Each round evaluates ``points`` values per coefficient (all points in one
compiled ensemble, common random numbers), then shrinks the box to one
grid step either side of the best point so far, ``rounds`` times.  Every
evaluation is an exact-CA ensemble, so the loss surface the first round
draws is the true one.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from calibrate.fit.asktell import Best, judge_round
from calibrate.fit.config import GridConfig
from calibrate.fit.driver import Final, Solver

__all__ = ["GridSolver"]


class GridState(NamedTuple):
    box: tuple  # ((low, high), ...) per fitted coefficient: this round's grid spans it
    best: Best | None
    record: dict | None  # the first round's axes, losses and crests (FitResult.grid)


@dataclass(frozen=True)
class GridSolver(Solver):
    config: GridConfig
    method = "grid"
    label = "round"

    @property
    def iters(self):
        return self.config.rounds

    def init(self, problem) -> GridState:
        return GridState(tuple(zip(*problem.bounds)), None, None)

    def step(self, problem, s: GridState, k):
        points, names = self.config.points, problem.names
        axes = [np.linspace(*b, points) for b in s.box]
        best, ev, ls, step = judge_round(problem, list(itertools.product(*axes)), self.config.seeds, s.best)
        record = s.record
        if k == 0:
            shape = [points] * len(names)
            record = dict(names=list(names), axes=[a.tolist() for a in axes], loss=ls.reshape(shape).tolist(),
                          width_mm=ev["width_mm"].reshape(shape).tolist(),
                          height_mm=ev["height_mm"].reshape(shape).tolist())
        box = []
        for (lo, hi), c, lo_b, hi_b in zip(s.box, best.x, *problem.bounds):  # shrink the box around the best point
            step_mu = (hi - lo) / (points - 1)
            box.append((max(lo_b, c - step_mu), min(hi_b, c + step_mu)))
        return GridState(tuple(box), best, record), step

    def final(self, problem, s: GridState, rows) -> Final:
        return Final(s.best.x, grid=s.record)
