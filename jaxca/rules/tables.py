"""The paper's tables as rules: one bool mask per move (Tables 1 and 2).

A rule of this kind is fully given by its move masks (``move_masks``: a
bool ``(nz, nx)`` mask per move, written with bitwise operators only, so it
also runs bit-sliced, :mod:`jaxca.engine.packed`).  Its proposal is the
first move whose mask holds, in move order (the table's rows are exclusive,
so at most one holds per grain).  The grain's coin is its low random bit
(the tables' "at random").
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from jaxca.rules.base import Rule


def first_move(masks):
    """int8 proposals from one bool mask per move: 0 stay, k the first move ``k`` (1-based) whose mask holds."""
    choice = 0
    for k in range(len(masks), 0, -1):
        choice = jnp.where(masks[k - 1], k, choice)
    return jnp.asarray(choice).astype(jnp.int8)


@dataclass(frozen=True)
class TableRule(Rule):
    """A gravity rule given by its move masks alone (subclasses define :meth:`move_masks`)."""

    def propose(self, ctx):
        return first_move(self.move_masks(ctx.occ, ctx.blocked_at, (ctx.coin & 1).astype(bool))), None
