"""Gradient estimators of the crest loss, and their check against the exact CA.

* :mod:`calibrate.estimators.relaxed` -- the mean-field twin's Jacobian
  (:mod:`jaxca.twin`; with ``disorder`` the twin of the disordered rule)
  applied to the exact CA's residual;
* :mod:`calibrate.estimators.pathwise` -- straight-through along exact
  trajectories of the disordered CA: hard forward, the twin's derivative
  backward;
* :mod:`calibrate.estimators.score` -- the score-function (REINFORCE)
  gradient on the exact lattice with random friction decisions;
* :mod:`calibrate.estimators.coupled` -- coupled alternative paths
  (StochasticAD-style) on the same random-decision lattice;
* :mod:`calibrate.estimators.quenched_score` -- the score-function gradient
  of the exact disordered CA itself, its quenched per-site normals the
  noise (the directions it can differentiate: its module docstring);
* :mod:`calibrate.estimators.gradcheck` -- every estimator, and a small
  CRN finite difference, against central finite differences of the exact
  disordered ensemble with common random numbers.
"""
