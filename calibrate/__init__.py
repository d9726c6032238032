"""calibrate: fitting friction coefficients to the measured crest.

* :mod:`calibrate.targets` -- the measured rice crest (Table 3) and errors;
* :mod:`calibrate.exact` -- the exact friction CA as the judge of every fit;
* :mod:`calibrate.score` -- the score-function gradient of the crest loss;
* :mod:`calibrate.fit` -- the loss, the gradient-free grid fit (the
  baseline) and the score-function Adam fit (the relaxed-gradient fit is to
  come);
* ``python -m calibrate fit`` -- the command line.
"""
from calibrate.fit import FitResult, grid_fit, loss, score_fit
from calibrate.targets import EXPERIMENT, Target, relative_errors

__all__ = ["EXPERIMENT", "FitResult", "Target", "grid_fit", "loss", "relative_errors", "score_fit"]
