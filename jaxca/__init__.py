"""jaxca: granular flow cellular automata in JAX.

Modules follow the paper ("Analysis of granular flow by cellular automata"):

* :mod:`jaxca.lattice` -- cells of 3.5 mm, units, neighbour reads;
* :mod:`jaxca.coefficients` -- :class:`Friction`, the friction coefficients (Table 4) and the
  disorder width, one pytree from the edge down to the rule;
* :mod:`jaxca.rules` -- Table 1 (von Neumann), Table 2 (Moore), Section 4 (friction), and
  both on a cubic lattice (``MOORE3D``, ``FRICTION3D``);
* :mod:`jaxca.forces` -- the force pass: loads N, pushes H, F = mu N (Section 4), written once
  over the horizontal axes (2D, and the cubic lattice with H a 2-vector);
* :mod:`jaxca.tilt` -- the tilt test of the friction measurement (Section 3.2);
* :mod:`jaxca.sweeps` -- crest against a traced parameter;
* :mod:`jaxca.engine` -- the synchronous propose / accept / commit update
  (``engine.step``), running to rest (``engine.settle``), ``simulate``
  (ensembles, sharded over devices: ``engine.devices``) and the bit-sliced
  backend, 32 ensemble members per word (``engine.packed``);
* :mod:`jaxca.scenes` -- the pipe-lift cylinder (Fig. 9) and the hourglass
  (Figs. 2, 3);
* :mod:`jaxca.metrics` -- crest width, height and profile (Table 5);
* :mod:`jaxca.twin.gravity` -- the mean-field (expected-flux) relaxation, soft crest metrics;
* :mod:`jaxca.reference` -- a slow NumPy reference used by the tests;
* :mod:`jaxca.baseline` -- batched NumPy implementations, the bench's baselines;
* :mod:`jaxca.bench` -- the benchmark harness (``python -m jaxca bench``).
"""
from jaxca.coefficients import Friction
from jaxca.engine import Result, State, ensemble_keys, make_step, simulate
from jaxca.lattice import CELL_MM, cells_to_mm, mm_to_cells
from jaxca.rules import FRICTION, FRICTION3D, MOORE, MOORE3D, NEUMANN, RULES, get_rule
from jaxca.scenes import Scene, cylinder, hourglass

__version__ = "0.1.0"

__all__ = [
    "CELL_MM", "FRICTION", "FRICTION3D", "Friction", "MOORE", "MOORE3D", "NEUMANN", "RULES", "Result", "Scene", "State", "cells_to_mm", "cylinder",
    "ensemble_keys", "get_rule", "hourglass", "make_step", "mm_to_cells", "simulate",
]
