"""calibrate: fitting friction coefficients to the measured crest.

* :mod:`calibrate.targets` -- the measured rice crest (Table 3) and errors;
* :mod:`calibrate.exact` -- the exact friction CA as the judge of every fit;
* :mod:`calibrate.fit` -- the loss and the gradient-free grid fit (the
  baseline; the relaxed-gradient and score-function fits are to come);
* ``python -m calibrate fit`` -- the command line.
"""
from calibrate.fit import FitResult, grid_fit, loss
from calibrate.targets import EXPERIMENT, Target, relative_errors

__all__ = ["EXPERIMENT", "FitResult", "Target", "grid_fit", "loss", "relative_errors"]
