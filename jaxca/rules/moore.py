"""Table 2 of the paper: the rule of Moore's neighbourhood (gravity only).

A grain looks at the cell below (B), the lower-left (DL) and lower-right
(DR) cells, and its left (L) and right (R) neighbours.  "Occupied" means a
grain, a solid cell, or outside the domain.

=====  ===========================================================  ==========
Row    Condition (Table 2)                                          Move
=====  ===========================================================  ==========
1      B vacant                                                     down
2      B occupied, DL, DR, L, R all vacant                          DL or DR at
                                                                    random
3      B and L occupied (DR vacant)                                 DR
4      B and R occupied (DL vacant)                                 DL
5      B and DR occupied (DL vacant)                                DL
6      B and DL occupied (DR vacant)                                DR
=====  ===========================================================  ==========

Two cases the table leaves open are resolved as follows (and the NumPy
reference does the same):

* B occupied, DL and DR vacant, and L and R *both* occupied: rows 3 and 4
  contradict each other, so the choice is random, as in row 2.
* B, DL and DR all occupied: no row applies; the grain stays.

A diagonal move does not require the side cell to be vacant (the table never
asks for it).  Because every move descends one row and shifts at most one
column, a grain starting ``k`` rows above the floor ends at most ``k``
columns from where it started; for a block ``h`` rows high (top grain
``h - 1`` up) that is ``h - 1``: :meth:`runout_bound`.

Move indices: 1 = down ``(-1, 0)``, 2 = lower left ``(-1, -1)``,
3 = lower right ``(-1, +1)``.  At a target cell a grain from above is
accepted first (rank 0); the two diagonal proposers share rank 1 and the
engine breaks their tie at random.
"""
from __future__ import annotations

from dataclasses import dataclass

from jaxca.rules.tables import TableRule

DOWN, DOWN_LEFT, DOWN_RIGHT = 1, 2, 3


def moore_moves(occ, blocked_at, heads):
    """Table 2 for every cell at once, as three masks ``(down, lower_left, lower_right)``.

    Only ``&``, ``|``, ``^`` and ``~`` are used, so the same code runs on
    bool cells (``occ`` bool ``(nz, nx)``, ``heads`` the grain's coin) and
    on bit-sliced words (uint32 ``(nz, nx)``, bit j = ensemble member j; see
    :mod:`jaxca.engine.packed`).  See the module docstring for the rows.
    """
    below = blocked_at((-1, 0))
    dl = blocked_at((-1, -1))
    dr = blocked_at((-1, 1))
    left = blocked_at((0, -1))
    right = blocked_at((0, 1))
    down = occ & ~below
    side = occ & below
    # Rows 2-4 when both diagonals are vacant: move away from a pushing
    # neighbour (rows 3, 4); random when neither or both push (row 2, tie).
    prefer_left = (right & ~left) | (~(left ^ right) & heads)
    go_left = side & ~dl & (dr | prefer_left)  # rows 4, 5, and row 2 heads
    go_right = side & ~dr & (dl | ~prefer_left)  # rows 3, 6, and row 2 tails
    return down, go_left, go_right


@dataclass(frozen=True)
class MooreRule(TableRule):
    """Table 2, Moore's neighbourhood, 2D."""

    def move_masks(self, occ, blocked_at, heads):
        return moore_moves(occ, blocked_at, heads)

    def runout_bound(self, height):
        return max(height - 1, 0)


MOORE = MooreRule(name="moore", moves=((-1, 0), (-1, -1), (-1, 1)), ranks=(0, 1, 1))
