"""The fits: a problem (:mod:`~calibrate.fit.problem`), a solver per method, one driver (:mod:`~calibrate.fit.driver`).

* :mod:`calibrate.fit.problem` -- the target, scene, fitted and held
  coefficients, bounds, seed and disorder sigma; the exact CA's crest and
  the loss at a point;
* :mod:`calibrate.fit.config` -- each method's settings and defaults;
* the solvers: :mod:`~calibrate.fit.newton` (Gauss-Newton on the exact
  disordered CA, the main job), :mod:`~calibrate.fit.grid`,
  :mod:`~calibrate.fit.cmaes` (gradient-free, on the exact CA) and
  :mod:`~calibrate.fit.adam` (optax Adam on the gradient estimates of
  :mod:`~calibrate.fit.gradients`: relaxed and score);
* :mod:`calibrate.fit.driver` -- the loop, progress, checkpoint and
  resume (:mod:`~calibrate.fit.checkpoint`), the final exact check and the
  :class:`FitResult` (:mod:`~calibrate.fit.result`), with the one-cell range
  of :mod:`~calibrate.fit.uncertainty`;
* :mod:`calibrate.fit.methods` -- :func:`fit` and ``<method>_fit``.

Every fit ends on the judge (:mod:`calibrate.judge`): the exact CA at the
fitted mu on fresh seeds.
"""
from calibrate.fit.config import CONFIGS, CmaConfig, GridConfig, NewtonConfig, RelaxedConfig, ScoreConfig, SettingError
from calibrate.fit.driver import solve
from calibrate.fit.methods import cma_fit, fit, grid_fit, newton_fit, relaxed_fit, score_fit, setup
from calibrate.fit.problem import BOUNDS, FIT_NAMES, Problem, as_friction, reachability_warning, validate
from calibrate.judge import SIGMA
from calibrate.fit.result import FitResult, TraceRow

__all__ = ["BOUNDS", "CONFIGS", "CmaConfig", "FIT_NAMES", "FitResult", "GridConfig", "NewtonConfig", "Problem",
           "RelaxedConfig", "SIGMA", "ScoreConfig", "SettingError", "TraceRow", "as_friction", "cma_fit", "fit",
           "grid_fit", "newton_fit", "reachability_warning", "relaxed_fit", "score_fit", "setup", "solve", "validate"]
