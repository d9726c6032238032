"""The exact CA as the judge of every fit: crest of an ensemble at given mu.

Every fitted mu is checked here, on the exact friction CA (never on a
relaxed model).  Many mu values share one compiled run: mu is traced, so an
evaluation of ``k`` candidate mu with ``s`` seeds each is one ensemble of
``k s`` members with common random numbers (the same ``s`` keys for every
candidate).
"""
from __future__ import annotations

from jaxca import scenes
from jaxca.rules import FRICTION
from jaxca.rules.friction import MEASURED_MU
from jaxca.sweeps import ensemble_crests


def default_scene():
    """The 21 x 14 cylinder of Fig. 9 with three block heights of floor each side."""
    return scenes.cylinder(21, 14, margin=42)


def small_scene():
    """An 11 x 8 cylinder with 24 free cells each side: the quick and test scene (compiles and runs fast)."""
    return scenes.cylinder(11, 8, margin=24)


def crest_at(mus, *, seeds=64, seed=0, scene=None, max_steps=3000, progress=False):
    """Exact crest for each of ``k`` parameter sets.

    Args:
      mus: list of dicts ``{name: value}`` (names of the friction rule;
        missing ones take the measured values).
      seeds: ensemble size per parameter set.

    Returns:
      dict of arrays over the k sets: ``width_mm``, ``height_mm`` (means),
      ``width_sem``, ``height_sem``, ``edge_hit`` (fraction), ``settled``
      (fraction), ``width_all``, ``height_all`` (``(k, seeds)`` per
      member), and ``steps``, ``wall_s``, ``members``.
    """
    scene = scene or default_scene()
    params = {name: [float(m.get(name, MEASURED_MU[name])) for m in mus] for name in FRICTION.param_names}
    return ensemble_crests(scene, FRICTION, params, len(mus), seeds=seeds, seed=seed, max_steps=max_steps,
                           progress=progress)
