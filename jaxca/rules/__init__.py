"""The paper's local rules: Tables 1 and 2 (:mod:`jaxca.rules.tables`), their 3D Moore form,
and the friction rule of Section 4 (2D and 3D, :mod:`jaxca.rules.friction`).

A rule maps a grain's neighbourhood to a proposed move.  It never moves a
grain itself: the engine (:mod:`jaxca.engine`) collects every proposal,
lets each vacant cell accept at most one, and commits the winners.

Every rule exposes

* ``name``: the CLI name;
* ``moves``: the move offsets; a grain's proposal ``k`` (1-based) means
  "move by ``moves[k-1]``", 0 means "stay";
* ``ranks``: the acceptance priority class of each move at its target
  (0 is served first; ties inside a class are broken at random);
* ``propose(ctx) -> (choice, aux)``: int8 proposals from a
  :class:`jaxca.rules.base.Context`, and what ``followers`` needs;
* ``runout_bound(height)``: the furthest a grain starting ``height`` rows
  above the floor can travel sideways, or ``None`` if unbounded.
"""
from jaxca.rules.base import Rule
from jaxca.rules.friction import (FRICTION, FRICTION3D, FRICTION3D_DISORDER, FRICTION_DISORDER, threshold_rule,
                                  with_disorder, with_dynamic)
from jaxca.rules.moore import MOORE
from jaxca.rules.moore3d import MOORE3D
from jaxca.rules.neumann import NEUMANN

RULES = {r.name: r for r in (NEUMANN, MOORE, FRICTION, MOORE3D, FRICTION3D)}


def get_rule(name: str) -> Rule:
    """Look a rule up by its CLI name; raises ``ValueError`` for unknown names."""
    try:
        return RULES[name]
    except KeyError:
        raise ValueError(f"unknown rule {name!r}; choose from {sorted(RULES)}") from None


__all__ = ["FRICTION", "FRICTION3D", "FRICTION3D_DISORDER", "FRICTION_DISORDER", "Rule", "MOORE", "MOORE3D",
           "NEUMANN", "RULES", "get_rule", "threshold_rule", "with_disorder", "with_dynamic"]
