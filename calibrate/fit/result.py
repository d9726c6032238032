"""What a fit returns: :class:`FitResult`, built once, with its JSON record, and its :class:`TraceRow` per iteration."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple


class TraceRow(NamedTuple):
    """One iteration of a fit: the point, the temperature and the crest its loss was taken on."""

    mu: dict  # the fitted coefficients, in the fit's order
    tau: float  # 0.0 for the gradient-free methods
    width_mm: float
    height_mm: float
    loss: float  # the loss the search saw (best so far for grid and cma)
    edge_hit: float = 0.0  # fraction of the exact check's members at the domain edge

    def flat(self) -> list:
        """The row as the JSON and the checkpoint keep it: ``[mu..., tau, width_mm, height_mm]``."""
        return [*self.mu.values(), self.tau, self.width_mm, self.height_mm]

    @classmethod
    def from_flat(cls, row, names, loss, edge_hit):
        n = len(names)
        return cls(dict(zip(names, row[:n])), row[n], row[n + 1], row[n + 2], loss, edge_hit)


@dataclass(frozen=True)
class FitResult:
    """A finished fit.  ``exact`` and ``loss`` are the reported result: the exact CA at ``mu`` on fresh seeds."""

    method: str
    mu: dict  # mu_grain, mu_floor, mu_wall at the fit
    exact: dict  # see calibrate.fit.problem.validate
    loss: float  # the exact loss at the fit
    loss_history: list  # the search loss per iteration
    iterations: int
    simulator_calls: int  # compiled ensemble runs, the validation included
    members: int  # ensemble members run, the validation included
    wall_s: float
    grid: dict  # names, and for the grid method the first round's axes, loss and crests
    trajectory: tuple = ()  # TraceRow per iteration
    checks: list | None = None  # relaxed with the exact residual: the exact crest at each iterate
    iteration_wall_s: list | None = None  # cumulative wall time at the end of each iteration
    iteration_members: list | None = None  # exact members run by the end of each iteration (exact-crest rows only)
    members_to_one_cell: int | None = None  # ... up to the first iteration within one cell of the target
    uncertainty: dict | None = None  # calibrate.fit.uncertainty.one_cell_range at the fit (newton)
    stop: str | None = None  # why the search stopped before its iteration budget, if it did

    def to_json(self) -> dict:
        return {
            "method": self.method, "mu": self.mu, "exact": self.exact, "loss": self.loss,
            # strict JSON: an iterate at the domain edge (infinite loss) is null
            "loss_history": [v if math.isfinite(v) else None for v in self.loss_history], "iterations": self.iterations,
            "simulator_calls": self.simulator_calls, "ensemble_members": self.members, "wall_s": self.wall_s,
            "grid": self.grid, "trajectory": [row.flat() for row in self.trajectory], "exact_checks": self.checks,
            "iteration_wall_s": self.iteration_wall_s, "iteration_members": self.iteration_members,
            "members_to_one_cell": self.members_to_one_cell, "uncertainty": self.uncertainty, "stop": self.stop,
        }
