"""The exact CA as the judge of every fit: crest of an ensemble at given mu.

Every fitted mu is checked here, on the exact friction CA (never on a
relaxed model).  Many mu values share one compiled run: mu is traced, so an
evaluation of ``k`` candidate mu with ``s`` seeds each is one ensemble of
``k s`` members with common random numbers (the same ``s`` keys for every
candidate).
"""
from __future__ import annotations

from jaxca import scenes
from jaxca.rules import FRICTION, FRICTION3D, with_disorder
from jaxca.paper import MEASURED_MU
from jaxca.sweeps import ensemble_crests

DIMS = (2, 3)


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


def rule_for(scene, disordered: bool = False):
    """The exact friction rule of the scene's dimension: FRICTION (2D) or FRICTION3D, or their disordered forms."""
    rule = FRICTION3D if scene.ndim == 3 else FRICTION
    return with_disorder(rule) if disordered else rule


def crest_at(mus, *, seeds=64, seed=0, scene=None, max_steps=3000, progress=False, stop_at_edge=False,
             disorder=None):
    """Exact crest for each of ``k`` parameter sets.

    Args:
      mus: list of dicts ``{name: value}`` (names of the friction rule;
        missing ones take the measured values).
      seeds: ensemble size per parameter set.
      scene: 2D or 3D (default: the 2D :func:`default_scene`); a 3D scene
        runs :data:`jaxca.rules.FRICTION3D` and its width is the mean
        deposit diameter.
      stop_at_edge: members whose grains reach the domain's edge stop
        holding the run up (the searches score them as no fit).
      disorder: ``None`` for the paper's rule, or the quenched friction
        disorder sigma of every set (the disordered rule,
        :data:`jaxca.rules.FRICTION_DISORDER`); a set's own ``"disorder"``
        entry overrides it.

    Returns:
      dict of arrays over the k sets: ``width_mm``, ``height_mm`` (means),
      ``width_sem``, ``height_sem``, ``edge_hit`` (fraction), ``settled``
      (fraction), ``width_all``, ``height_all`` (``(k, seeds)`` per
      member), and ``steps``, ``wall_s``, ``members``.
    """
    scene = scene or default_scene()
    disordered = disorder is not None or any("disorder" in m for m in mus)
    rule = rule_for(scene, disordered)
    base = dict(MEASURED_MU, disorder=0.0 if disorder is None else float(disorder))
    params = {name: [float(m.get(name, base[name])) for m in mus] for name in rule.param_names}
    return ensemble_crests(scene, rule, params, len(mus), seeds=seeds, seed=seed, max_steps=max_steps,
                           progress=progress, stop_at_edge=stop_at_edge)
