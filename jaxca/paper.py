"""The paper's numbers, in one place (``granular-flow-ca``, Tables 3-5).

Everything jaxca compares against or starts from is typed here once; the
CLI, the bench, the sweeps and the calibration import it.

* Table 3 (rice experiment, mean of five pipe lifts): the crest is
  ``CREST_MM = (155, 30)`` mm, width and height.
* Table 4 (measured friction): grain on grain 0.9, grain on floor 0.43.  The
  paper gives no grain-wall value; the floor value stands in for it.
* Table 5 (simulated crests): Sim I, gravity only, 122.5 x 49 mm; Sim II,
  with friction, 164.5 x 38.5 mm.
* The pipe: 71.5 mm across, 50 mm high.
"""
from __future__ import annotations

CREST_MM = (155.0, 30.0)
"""Table 3: the measured rice crest, (width, height) in mm."""

MEASURED_MU = {"mu_grain": 0.9, "mu_floor": 0.43, "mu_wall": 0.43}
"""Table 4 (grain-grain 0.9, grain-floor 0.43).  The paper gives no
grain-wall value; the floor value is used for the wall."""

SIM_I_MM = (122.5, 49.0)
"""Table 5, Sim I (gravity only): (width, height) in mm."""

SIM_II_MM = (164.5, 38.5)
"""Table 5, Sim II (with friction): (width, height) in mm."""

PIPE_DIAMETER_MM = 71.5
PIPE_HEIGHT_MM = 50.0
