"""The differentiable twin of the exact CA: occupancy probabilities and expected fluxes.

* :mod:`jaxca.twin.gravity` -- the Moore rule (Table 2) as expected fluxes,
  and the soft crest metrics;
* :mod:`jaxca.twin.friction` -- the Section 4 friction rule relaxed: the
  force pass of :mod:`jaxca.forces` on probability masks, Eq. 1 as a sigmoid
  of temperature tau.

``docs/relaxation.md`` derives every line.  The twin is only ever a guide for
gradients: every fitted mu is judged on the exact CA (:mod:`calibrate.judge`).
"""
