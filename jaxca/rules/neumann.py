"""Table 1 of the paper: the rule of von Neumann's neighbourhood.

A grain looks at the cell below (B) and its left (L) and right (R)
neighbours.  "Occupied" means a grain, a solid cell, or outside the domain.

=====  ===========================================================  ==========
Row    Condition (Table 1)                                          Move
=====  ===========================================================  ==========
1      B vacant                                                     down
2      B occupied, L and R vacant                                   L or R at
                                                                    random
3      B and R occupied, L vacant                                   left
4      B and L occupied, R vacant                                   right
=====  ===========================================================  ==========

B, L and R all occupied: the grain stays.  Sideways moves do not descend,
so grains on a flat layer keep walking (the paper's Fig. 2: no crest forms)
and a run may never settle; the engine reports that instead of hiding it.

Move indices: 1 = down ``(-1, 0)``, 2 = left ``(0, -1)``, 3 = right
``(0, +1)``.  At a target cell a grain from above is accepted first
(rank 0); the two sideways proposers share rank 1, tie broken at random.
"""
from __future__ import annotations

from dataclasses import dataclass

from jaxca.rules.tables import TableRule

DOWN, LEFT, RIGHT = 1, 2, 3


def neumann_moves(occ, blocked_at, heads):
    """Table 1 as three masks ``(down, left, right)``; bitwise only, so it
    runs on bool cells and on bit-sliced words (see :func:`jaxca.rules.moore.moore_moves`)."""
    below = blocked_at((-1, 0))
    left = blocked_at((0, -1))
    right = blocked_at((0, 1))
    down = occ & ~below
    side = occ & below
    go_left = side & ~left & (right | heads)  # rows 3 and 2 (heads)
    go_right = side & ~right & (left | ~heads)  # rows 4 and 2 (tails)
    return down, go_left, go_right


@dataclass(frozen=True)
class NeumannRule(TableRule):
    """Table 1, von Neumann's neighbourhood, 2D."""

    def move_masks(self, occ, blocked_at, heads):
        return neumann_moves(occ, blocked_at, heads)


NEUMANN = NeumannRule(name="neumann", moves=((-1, 0), (0, -1), (0, 1)), ranks=(0, 1, 1))
