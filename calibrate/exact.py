"""The exact CA as the judge of every fit: crest of an ensemble at given mu.

Every fitted mu is checked here, on the exact friction CA (never on a
relaxed model).  Many mu values share one compiled run: mu is traced, so an
evaluation of ``k`` candidate mu with ``s`` seeds each is one ensemble of
``k s`` members with common random numbers (the same ``s`` keys for every
candidate).
"""
from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from jaxca import metrics, scenes
from jaxca.engine import ensemble_keys, simulate
from jaxca.lattice import CELL_MM
from jaxca.rules import FRICTION
from jaxca.rules.friction import MEASURED_MU


def default_scene():
    """The 21 x 14 cylinder of Fig. 9 with three block heights of floor each side."""
    return scenes.cylinder(21, 14, margin=42)


def crest_at(mus, *, seeds=64, seed=0, scene=None, max_steps=3000):
    """Exact crest for each of ``k`` parameter sets.

    Args:
      mus: list of dicts ``{name: value}`` (names of the friction rule;
        missing ones take the measured values).
      seeds: ensemble size per parameter set.

    Returns:
      dict of arrays over the k sets: ``width_mm``, ``height_mm`` (means),
      ``width_sem``, ``height_sem``, ``edge_hit`` (fraction), ``settled``
      (fraction), and ``steps``, ``wall_s``, ``members``.
    """
    scene = scene or default_scene()
    k = len(mus)
    if k == 0:
        raise ValueError("no parameter sets to evaluate")
    params = {name: np.repeat(np.asarray([float(m.get(name, MEASURED_MU[name])) for m in mus], np.float32), seeds)
              for name in FRICTION.param_names}
    keys = jnp.tile(ensemble_keys(seed, seeds), k)
    t0 = time.perf_counter()
    res = simulate(scene, FRICTION, keys=keys, params=params, max_steps=max_steps)
    occ = metrics.crop(res.occ, scene.region)
    w = metrics.crest_width_cells(occ).reshape(k, seeds) * CELL_MM
    h = metrics.crest_height_cells(occ).reshape(k, seeds) * CELL_MM
    sem = (lambda a: a.std(axis=1, ddof=1) / np.sqrt(seeds)) if seeds > 1 else (lambda a: np.zeros(k))
    return {
        "width_mm": w.mean(axis=1), "height_mm": h.mean(axis=1),
        "width_sem": sem(w), "height_sem": sem(h),
        "edge_hit": res.edge_hit.reshape(k, seeds).mean(axis=1),
        "settled": res.settled.reshape(k, seeds).mean(axis=1),
        "steps": res.steps, "wall_s": time.perf_counter() - t0, "members": k * seeds,
    }
