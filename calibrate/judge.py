"""The exact CA as the judge of every fit: crest of an ensemble at given mu.

Every fitted mu is checked here, on the exact friction CA (never on a
relaxed model).  Many candidates share one compiled run: the coefficients
are traced, so an evaluation of ``k`` candidates (one :class:`jaxca.Friction`
with ``(k,)`` fields) with ``s`` seeds each is one ensemble of ``k s``
members with common random numbers (the same ``s`` keys for every
candidate).
"""
from __future__ import annotations

import numpy as np

from jaxca import scenes
from jaxca.coefficients import Friction
from jaxca.rules import threshold_rule
from jaxca.sweeps import ensemble_crests

DIMS = (2, 3)

SIGMA = 0.2
"""The friction disorder sigma of the main job's fit and of the gradient check, fixed (why: docs/friction-model.md
section 12)."""


def _check_dim(dim):
    if dim not in DIMS:
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")


def default_scene(dim: int = 2):
    """The calibration scene.

    2D: the 21 x 14 cylinder of Fig. 9 with three block heights of floor
    each side.  3D: the rice pipe on the cubic lattice
    (:func:`jaxca.scenes.cylinder3d`, 4,662 grains) with 17 cells of floor
    around its 21-cell square, 14 x 55 x 55: room for a deposit 192 mm
    across (the friction rule has no run-out bound; a run that reaches the
    edge is flagged and never counts as a fit).
    """
    _check_dim(dim)
    return scenes.cylinder(21, 14, margin=42) if dim == 2 else scenes.cylinder3d(margin=17)


def small_scene(dim: int = 2):
    """The quick and test scene: an 11 x 8 cylinder with 24 free cells each
    side (2D), or a 7-cell disc 5 layers high with 7 cells of floor around
    (3D, 5 x 21 x 21, 185 grains)."""
    _check_dim(dim)
    return scenes.cylinder(11, 8, margin=24) if dim == 2 else scenes.cylinder3d(diameter=7, height=5, margin=7)


def rule_for(scene, disordered: bool = False, dynamic: bool = False):
    """The exact friction rule of the scene's dimension (FRICTION or FRICTION3D), with disorder and dynamic
    friction where asked (:func:`jaxca.rules.threshold_rule`)."""
    return threshold_rule(scene.ndim, disordered, dynamic)


def crest_at(candidates: Friction, *, seeds=64, seed=0, scene=None, max_steps=3000, progress=False,
             stop_at_edge=False):
    """Exact crest for each of ``k`` sets of friction coefficients, in one compiled ensemble.

    Args:
      candidates: a :class:`jaxca.Friction` whose fields are ``(k,)`` arrays
        or scalars shared by all ``k`` sets (:meth:`jaxca.Friction.stack`
        makes one from a list); ``k = 1`` when every field is a scalar.  Any
        ``sigma > 0`` runs the rule with quenched friction disorder
        (:data:`jaxca.rules.FRICTION_DISORDER`), otherwise the paper's rule
        (the two are the same bit for bit at sigma 0); given dynamic
        coefficients run the rule with dynamic friction.
      seeds: ensemble size per set.
      scene: 2D or 3D (default: the 2D :func:`default_scene`); a 3D scene
        runs :data:`jaxca.rules.FRICTION3D` and its width is the mean
        deposit diameter.
      stop_at_edge: members whose grains reach the domain's edge stop
        holding the run up (the searches score them as no fit).

    Returns:
      dict of arrays over the k sets: ``width_mm``, ``height_mm`` (means),
      ``width_sem``, ``height_sem``, ``edge_hit`` (fraction), ``settled``
      (fraction), ``width_all``, ``height_all`` (``(k, seeds)`` per
      member), and ``steps``, ``wall_s``, ``members``.
    """
    if not isinstance(candidates, Friction):
        raise ValueError(f"candidates must be a jaxca.Friction (Friction.stack of a list), got"
                         f" {type(candidates).__name__}")
    scene = scene or default_scene()
    rule = rule_for(scene, bool(np.any(np.asarray(candidates.sigma) > 0)), candidates.dynamic)
    k = candidates.size() or 1
    return ensemble_crests(scene, rule, {"friction": candidates}, k, seeds=seeds, seed=seed, max_steps=max_steps,
                           progress=progress, stop_at_edge=stop_at_edge)
