"""The fits by name: :func:`fit` and one function per method, each a problem, a solver and the driver.

``fit(method, target, names, ...)`` builds the :class:`~calibrate.fit.problem.Problem`
and the method's config (:mod:`calibrate.fit.config`) and solver, every
argument checked before any work (:func:`setup`), and runs them through
:func:`calibrate.fit.driver.solve`.  Every fit ends with the exact CA at the
fitted mu on a fresh ensemble (``validate_seeds``, other seeds than the fit
used); that crest, with its standard error, is the reported result.
"""
from __future__ import annotations

from calibrate.fit.cmaes import CmaSolver
from calibrate.fit.config import CONFIGS
from calibrate.fit.driver import solve
from calibrate.fit.gradients import relaxed_solver, score_solver
from calibrate.fit.grid import GridSolver
from calibrate.fit.newton import NewtonSolver
from calibrate.fit.problem import FIT, FIT_NAMES, Problem
from calibrate.fit.result import FitResult
from calibrate.targets import EXPERIMENT, Target

__all__ = ["cma_fit", "fit", "grid_fit", "newton_fit", "relaxed_fit", "score_fit", "setup"]

DEFAULT_FIT = {"newton": "dynamic", "relaxed": "static", "score": "static", "grid": "static", "cma": "static"}
"""What each method fits unless told: the main job (newton) the dynamic coefficients with the static ones held
at the measured values; the others the static coefficients (the twin has no dynamic friction)."""


SOLVERS = {
    "newton": (lambda problem, config: NewtonSolver(config), True),
    "relaxed": (relaxed_solver, True),
    "score": (score_solver, True),
    "grid": (lambda problem, config: GridSolver(config), False),  # spans the box: its start only holds the others
    "cma": (lambda problem, config: CmaSolver(config), True),
}
"""method -> (solver of (problem, config), whether the start must lie inside the bounds)."""


def setup(method, target: Target = EXPERIMENT, names=None, *, start=None, scene=None, seed=0, config=None,
          **settings):
    """The problem and the solver of a fit, every argument checked; no work is done.

    ``config``: the method's config, or ``None`` to make it from
    ``settings`` (its fields; ``tau=(start, end)`` for the gradient methods).
    Raises ``ValueError`` (one line) for any bad argument, a
    :class:`~calibrate.fit.config.SettingError` for a bad setting.
    """
    if method not in SOLVERS:
        raise ValueError(f"method must be one of {', '.join(SOLVERS)}, got {method!r}")
    if config is None:
        if "tau" in settings:
            tau = tuple(settings.pop("tau"))
            if len(tau) != 2:
                raise ValueError(f"tau must be two positive numbers, got {tau}")
            settings.update(tau_start=tau[0], tau_end=tau[1])
        config = CONFIGS[method](**settings)
    make, bounded = SOLVERS[method]
    names = FIT[DEFAULT_FIT[method]] if names is None else names
    problem = Problem.make(target, names, start=start, scene=scene, seed=seed, sigma=getattr(config, "sigma", None),
                           bounded=bounded)
    return problem, make(problem, config)


def fit(method, target: Target = EXPERIMENT, names=None, *, start=None, scene=None, seed=0, progress=True,
        checkpoint=None, resume=False, **settings) -> FitResult:
    """Fit ``names`` to ``target`` with ``method`` (:data:`SOLVERS`); validated on the exact CA.

    Args:
      target: the crest to match (:class:`calibrate.targets.Target`).
      names: coefficients to fit (default :data:`DEFAULT_FIT` of the method: :data:`calibrate.fit.problem.FIT`),
        or ``"static"`` / ``"dynamic"``; the others stay at ``start`` (default: the
        paper's measured values).
      scene: the cylinder scene (default :func:`calibrate.judge.default_scene`).
      seed: base seed of the search (the validation runs on ``seed + 1``).
      progress: a line per iteration on stderr.
      checkpoint, resume: a checkpoint path written after every iteration,
        and whether to carry on from it (relaxed, score).
      settings: the fields of the method's config (:mod:`calibrate.fit.config`), their defaults there.
    """
    problem, solver = setup(method, target, names, start=start, scene=scene, seed=seed, **settings)
    return solve(problem, solver, progress=progress, checkpoint=checkpoint, resume=resume)


def newton_fit(target: Target = EXPERIMENT, names=FIT[DEFAULT_FIT["newton"]], **kw) -> FitResult:
    """The main job's fit: Gauss-Newton on the exact disordered CA (:mod:`calibrate.fit.newton`), with the
    one-cell range of mu; by default the dynamic coefficients, the static ones held at ``start`` (the measured
    mu); ``names="static"`` fits the static ones.  Settings :class:`~calibrate.fit.config.NewtonConfig`
    (``iters``, ``seeds``, ``h``, ``max_step``, ``sigma``, ``validate_seeds``), the rest as :func:`fit`."""
    return fit("newton", target, names, **kw)


def grid_fit(target: Target = EXPERIMENT, names=FIT_NAMES, **kw) -> FitResult:
    """Gradient-free fit on the exact CA: a grid, refined ``rounds`` times (:mod:`calibrate.fit.grid`); settings
    :class:`~calibrate.fit.config.GridConfig` (``points``, ``rounds``, ``seeds``, ``sigma``, ``validate_seeds``)."""
    return fit("grid", target, names, **kw)


def cma_fit(target: Target = EXPERIMENT, names=FIT_NAMES, **kw) -> FitResult:
    """Gradient-free baseline: CMA-ES on the exact-CA loss (:mod:`calibrate.fit.cmaes`); settings
    :class:`~calibrate.fit.config.CmaConfig` (``iters``, ``popsize``, ``cma_step``: CMA-ES's step size,
    ``seeds``, ``sigma``: the exact CA's disorder width, ``validate_seeds``)."""
    return fit("cma", target, names, **kw)


def relaxed_fit(target: Target = EXPERIMENT, names=FIT_NAMES, **kw) -> FitResult:
    """Adam on the relaxed model's Jacobian with the exact CA's residual (:mod:`calibrate.fit.gradients`);
    settings :class:`~calibrate.fit.config.RelaxedConfig` (``iters``, ``lr``, ``tau=(start, end)`` or
    ``tau_start``/``tau_end``, ``steps``, ``residual``, ``check_seeds``, ``validate_seeds``); checkpointed."""
    return fit("relaxed", target, names, **kw)


def score_fit(target: Target = EXPERIMENT, names=FIT_NAMES, **kw) -> FitResult:
    """Adam on the score-function gradient (:mod:`calibrate.fit.gradients`), 2D or 3D; settings
    :class:`~calibrate.fit.config.ScoreConfig` (``iters``, ``seeds``, ``lr``, ``tau``, ``steps``,
    ``validate_seeds``); checkpointed."""
    return fit("score", target, names, **kw)
