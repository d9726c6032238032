"""calibrate: fitting friction coefficients to the measured crest.

* :mod:`calibrate.targets` -- the measured rice crest (Table 3) and errors;
* :mod:`calibrate.exact` -- the exact friction CA as the judge of every fit;
* :mod:`calibrate.relaxed` -- the relaxed-model gradient of the crest loss;
* :mod:`calibrate.score` -- the score-function gradient of the crest loss;
* :mod:`calibrate.fit` -- the loss and the fits: relaxed (default), score,
  grid and CMA-ES, each validated on the exact CA;
* :mod:`calibrate.gradcheck`, :mod:`calibrate.landscape` -- both estimators
  against exact finite differences, and the exact loss over a grid of mu;
* :mod:`calibrate.report`, :mod:`calibrate.stability` -- error against run
  time, and the stability suite;
* ``python -m calibrate {fit,gradcheck,landscape,report}`` -- the command line.
"""
from calibrate.fit import FitResult, cma_fit, grid_fit, loss, relaxed_fit, score_fit
from calibrate.targets import EXPERIMENT, Target, relative_errors

__all__ = ["EXPERIMENT", "FitResult", "Target", "cma_fit", "grid_fit", "loss", "relative_errors", "relaxed_fit",
           "score_fit"]
