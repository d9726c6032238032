"""The one driver of every fit: :func:`solve` runs a solver on a problem and judges its answer.

A solver (:mod:`calibrate.fit.newton`, :mod:`~calibrate.fit.grid`,
:mod:`~calibrate.fit.cmaes`, :mod:`~calibrate.fit.adam`) is a frozen
object (a :class:`Solver`) with its ``config`` (:mod:`calibrate.fit.config`), ``method`` (its
name), ``label`` (what its progress calls an iteration), ``iters`` (the
iteration budget), ``exact_rows`` (its rows' crests are exact-CA
ensembles) and::

    init(problem) -> state                      # a NamedTuple
    step(problem, state, k) -> (state, Step)    # iteration k (from 0)
    done(state) -> bool                         # stop before the budget
    final(problem, state, rows) -> Final        # the fitted point and what the result adds

A solver whose config ``CHECKPOINTS`` also has ``saved(state) -> (theta,
optax state)``, ``settings(problem)`` (what a resume must match) and
``resume(problem, state, theta, opt, rows) -> (state, steps)``.

The driver owns the loop, the progress lines on stderr, the checkpoint
after every iteration and the resume from it (:mod:`calibrate.fit.checkpoint`),
the trace, the final check of the fitted point on the exact CA with fresh
seeds (:func:`calibrate.fit.problem.validate`), the one-cell range where the
solver gives a Jacobian (:mod:`calibrate.fit.uncertainty`) and the
:class:`~calibrate.fit.result.FitResult`.
"""
from __future__ import annotations

import itertools
import os
import sys
import time
from typing import Any, NamedTuple

from calibrate.fit.checkpoint import load_checkpoint, save_checkpoint, saved_iterations
from calibrate.fit.result import FitResult, TraceRow
from calibrate.fit.uncertainty import one_cell_range
from jaxca.lattice import CELL_MM

__all__ = ["Final", "Solver", "Step", "members_to_one_cell", "solve"]


class Step(NamedTuple):
    """What one iteration did."""

    row: TraceRow  # the trace row
    calls: int  # compiled ensemble runs
    members: int  # ensemble members run
    text: str  # the progress line after "<label> k/iters: ", ending where the time follows


class Final(NamedTuple):
    """A solver's answer."""

    x: Any  # the fitted point (names order)
    grid: dict | None = None  # FitResult.grid (default: the names only)
    checks: list | None = None  # FitResult.checks
    jacobian: Any = None  # (2, n) exact d(width, height)/d(mu) at x: the one-cell range is reported
    fit_sem: Any = None  # the sem of the search crest x was chosen on, for the range's se
    stop: str | None = None  # why the search stopped before its budget
    warning: str | None = None  # printed on stderr after the search


class Solver:
    """What the solvers share unless they say otherwise: the config's ``iters``, no early stop, exact rows."""

    label = "iter"
    exact_rows = True

    @property
    def iters(self) -> int:
        return self.config.iters

    def done(self, state) -> bool:
        return False


def _say(progress, text):
    if progress:
        print(text, file=sys.stderr)


def solve(problem, solver, *, progress=True, checkpoint=None, resume=False) -> FitResult:
    """Run ``solver`` on ``problem``; validate its point on the exact CA (one compiled run, fresh seeds).

    ``checkpoint``: a path written atomically after every iteration (solvers
    whose config ``CHECKPOINTS``); ``resume`` carries on from it, only if it
    was written with the same settings, the new ``iters`` is at least the
    iterations it holds, and the solver accepts its rows (Adam: the same tau
    schedule).  The resumed fit gives the uninterrupted one's result.
    """
    if checkpoint is not None and not solver.config.CHECKPOINTS:
        raise ValueError(f"the {solver.method} fit keeps no checkpoint")
    done = saved_iterations(checkpoint) if resume else None
    if done is not None and solver.iters < done:
        raise ValueError(f"checkpoint {checkpoint} already has {done} iterations; ask for --iters >= {done}")
    state, steps, times = solver.init(problem), [], []
    if resume and checkpoint is not None:
        if os.path.exists(checkpoint):
            theta, opt, rows, _, times = load_checkpoint(checkpoint, solver.settings(problem), solver.saved(state)[1],
                                                         problem.names)
            state, steps = solver.resume(problem, state, theta, opt, rows)
        else:
            _say(progress, f"note: no checkpoint at {checkpoint}; starting a new fit")
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    for k in range(len(steps), solver.iters):
        state, step = solver.step(problem, state, k)
        steps.append(step)
        times.append(time.perf_counter() - t0)
        _say(progress, f"{solver.label} {k + 1}/{solver.iters}: {step.text}{time.perf_counter() - t0:.1f} s")
        if checkpoint is not None:
            save_checkpoint(checkpoint, *solver.saved(state), [s.row for s in steps], times, solver.settings(problem))
        if solver.done(state):
            break
    rows = [s.row for s in steps]
    final = solver.final(problem, state, rows)
    if final.warning:
        print(f"warning: {final.warning}", file=sys.stderr)
    return _result(problem, solver, final, steps, times)


def _result(problem, solver, final, steps, times) -> FitResult:
    t = time.perf_counter()
    seeds = solver.config.validate_seeds
    exact, final_loss = problem.validate(final.x, seeds)
    rng = None
    if final.jacobian is not None:
        rng = one_cell_range(problem.record(final.x), final.jacobian,
                             (exact["width_mm"]["mean"], exact["height_mm"]["mean"]),
                             (exact["width_mm"]["sem"], exact["height_mm"]["sem"]), problem.target, problem.names,
                             fit_sem=final.fit_sem, bounds=problem.box)
    rows = [s.row for s in steps]
    cum = list(itertools.accumulate(s.members for s in steps)) if solver.exact_rows else None
    return FitResult(
        method=solver.method, mu=problem.record(final.x), exact=exact, loss=final_loss,
        loss_history=[r.loss for r in rows], iterations=len(rows), simulator_calls=sum(s.calls for s in steps) + 1,
        members=sum(s.members for s in steps) + seeds, wall_s=(times[-1] if times else 0.0) + time.perf_counter() - t,
        grid=final.grid or {"names": list(problem.names), "axes": [], "loss": []}, trajectory=tuple(rows),
        checks=final.checks, iteration_wall_s=times,
        iteration_members=None if cum is None else [int(m) for m in cum],
        members_to_one_cell=None if cum is None else members_to_one_cell(rows, cum, problem.target),
        uncertainty=rng, stop=final.stop)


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
