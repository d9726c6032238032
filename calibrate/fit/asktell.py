"""What the gradient-free solvers share: judge a round's candidates on the exact CA and keep the best point.

Each round (:mod:`calibrate.fit.grid`, :mod:`calibrate.fit.cmaes`) asks
for candidates, judges them all in one compiled exact-CA ensemble (common
random numbers; a crest at the domain edge is no fit, its loss ``inf``),
and keeps the best point so far; a tie keeps the later point.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from calibrate.fit.driver import Step
from calibrate.fit.result import TraceRow


class Best(NamedTuple):
    x: tuple  # the best point of all rounds so far
    row: TraceRow  # its crest and loss (mu: the fitted coefficients)


def judge_round(problem, xs, seeds, best: Best | None):
    """Evaluate candidates ``xs``: ``(best, ev, losses, Step)`` with the round's trace row (the best so far)."""
    ev = problem.evaluate(xs, seeds)
    ls = problem.losses(ev)
    i = int(np.argmin(ls))
    if best is None or ls[i] <= best.row.loss:
        best = Best(xs[i], TraceRow(problem.fitted(xs[i]), 0.0, float(ev["width_mm"][i]), float(ev["height_mm"][i]),
                                    float(ls[i])))
    r = best.row
    text = (f"{len(xs)} x {seeds} seeds, best loss {r.loss:.5f} at {problem.text(best.x)} ({r.width_mm:.1f} x"
            f" {r.height_mm:.1f} mm), ")
    return best, ev, ls, Step(r, 1, ev["members"], text)
