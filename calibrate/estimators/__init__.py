"""Gradient estimators of the crest loss, and their check against the exact CA.

* :mod:`calibrate.estimators.relaxed` -- the mean-field twin's Jacobian
  (:mod:`jaxca.twin`) applied to the exact CA's residual;
* :mod:`calibrate.estimators.score` -- the score-function (REINFORCE)
  gradient on the exact lattice with random friction decisions;
* :mod:`calibrate.estimators.gradcheck` -- both against central finite
  differences of the exact ensemble with common random numbers.
"""
