"""calibrate: fitting friction coefficients to the measured crest.

* :mod:`calibrate.targets` -- the measured rice crest (Table 3) and errors;
* :mod:`calibrate.loss` -- the crest loss, the one every fit and estimator uses;
* :mod:`calibrate.judge` -- the exact friction CA as the judge of every fit;
* :mod:`calibrate.estimators` -- the gradient estimators of the crest loss: the
  relaxed model's (:mod:`~calibrate.estimators.relaxed`), straight-through
  along exact paths (:mod:`~calibrate.estimators.pathwise`), score-function
  (:mod:`~calibrate.estimators.score`) and coupled paths
  (:mod:`~calibrate.estimators.coupled`);
* :mod:`calibrate.fit` -- the fits: a problem (:mod:`calibrate.fit.problem`),
  a solver per method -- newton (the main job: Gauss-Newton on the exact
  disordered CA, with the one-cell range of mu from
  :mod:`calibrate.fit.uncertainty`), grid, CMA-ES, and Adam on the relaxed
  or score gradient -- and one driver (:mod:`calibrate.fit.driver`) that
  validates every fit on the exact CA; their result in
  :mod:`calibrate.fit.result`, their figures in :mod:`calibrate.plots`;
* :mod:`calibrate.estimators.gradcheck`, :mod:`calibrate.landscape` -- every estimator
  against exact finite differences of the disordered CA, and the exact loss over a grid of mu;
* :mod:`calibrate.report`, :mod:`calibrate.stability` -- error against run
  time, and the stability suite;
* ``python -m calibrate {fit,gradcheck,landscape,report}`` -- the command line.
"""
from calibrate.fit import FitResult, cma_fit, grid_fit, newton_fit, relaxed_fit, score_fit
from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target, relative_errors

__all__ = ["EXPERIMENT", "FitResult", "Target", "cma_fit", "grid_fit", "loss", "newton_fit", "relative_errors",
           "relaxed_fit", "score_fit"]
