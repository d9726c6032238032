"""The engine: the CA's step, running it to rest, and ensembles on devices (public names).

One module per concept, each importing only those above it in this list:

* :mod:`jaxca.engine.step` -- the propose / accept / commit kernel
  (``State``, ``make_step``, the random-bit layout);
* :mod:`jaxca.engine.params` -- traced parameters and integer arguments,
  checked outside jit;
* :mod:`jaxca.engine.devices` -- padding and sharding a member axis over devices;
* :mod:`jaxca.engine.settle` -- the settle loop, the dense chunk runner and
  the host loop over chunks;
* :mod:`jaxca.engine.packed` -- the bit-sliced backend, 32 members per word;
* :mod:`jaxca.engine.ensemble` -- ``simulate``, ``trajectory``,
  ``ensemble_keys``, ``Result`` and the choice of backend.

The solid (pipe-lift) schedule belongs to the scene
(:meth:`jaxca.scenes.Scene.solid_fn`, :meth:`jaxca.scenes.Scene.schedule_done`);
what a rule needs (``extra_bits``, ``default_params``) it declares in
:class:`jaxca.rules.Rule`.
"""
from jaxca.engine import packed
from jaxca.engine.devices import check_devices, member_sharding, place
from jaxca.engine.ensemble import BACKENDS, Result, ensemble_keys, simulate, trajectory
from jaxca.engine.params import check_int, resolve_params
from jaxca.engine.settle import (dense_runner, lattice_occ, run_chunks, settle_loop, settled_members, start_carry,
                                 start_lattice)
from jaxca.engine.step import PRIO_BITS, State, accept, bit_field, bit_layout, commit, make_step, step_bits

__all__ = [
    "BACKENDS", "PRIO_BITS", "Result", "State", "accept", "bit_field", "bit_layout", "check_devices", "check_int",
    "commit", "dense_runner", "ensemble_keys", "make_step", "member_sharding", "packed", "place", "resolve_params",
    "lattice_occ", "run_chunks", "settle_loop", "settled_members", "simulate", "start_carry", "start_lattice",
    "step_bits", "trajectory",
]
