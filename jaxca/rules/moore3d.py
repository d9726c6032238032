"""Moore's neighbourhood on a cubic lattice (3D): Table 2 taken to three dimensions.

Axes: 0 counts layers up from the floor, 1 is x, 2 is y; cells are 3.5 mm
cubes.  A grain looks at the nine cells of the layer below it and at its
four side neighbours.  "Occupied" means a grain, a solid cell or outside
the domain.

Priority of a grain's own choice (the 2D rows 1-6 generalised):

1. **Straight down** (B vacant): move down.
2. **Edge-adjacent diagonals**, the four cells below a side neighbour
   ``(-1, +-1, 0)`` and ``(-1, 0, +-1)``: if any is vacant, move to one of
   them.  Among the vacant ones a grain prefers those it is pushed towards:
   diagonal ``d`` is *pushed* when the side cell opposite to ``d`` is
   occupied and the side cell towards ``d`` is vacant (Table 2 rows 3 and 4:
   "B and L occupied -> DR").  It picks uniformly among the pushed vacant
   diagonals, or among all vacant ones when none is pushed (row 2, and rows
   5 and 6 when only one is vacant).
3. **Corner-adjacent diagonals** ``(-1, +-1, +-1)``, only if no edge diagonal
   is vacant: uniformly among the vacant ones.
4. Otherwise the grain stays.

On a slab one cell deep (y blocked on both sides) the y diagonals and the
corners are never vacant and the rule is Table 2 exactly (with an exactly
fair choice where Table 2 tosses a coin); ``tests/test_moore3d.py`` checks
the crest against the 2D rule.

**Uniform choice.**  ``k`` eligible diagonals (1 to 4) and a 16-bit random
``u`` per cell pick the ``floor(u k / 2**16)``-th eligible one in move order:
exactly uniform for k = 1, 2, 4 and within 2**-16 for k = 3.

**Acceptance** at a target cell: a grain from straight above first (rank
0), then the edge-diagonal movers (rank 1), then the corner movers (rank 2),
random priorities inside a rank (:func:`jaxca.engine.accept`).

**Isotropy.**  A cubic lattice is not isotropic: an edge move shifts a grain
by one cell, a corner move by sqrt(2).  Preferring edge moves keeps flanks
at the lattice's 45-degree slope along x and y, while a corner move makes
the diagonal direction 35 degrees (one layer per sqrt(2) cells), so a
heap's footprint is a rounded square rather than a disc.  The crest metrics
report the diameter as the mean extent over eight directions together with
its anisotropy, (largest - smallest) / mean.  90-degree rotations and
mirror images are symmetries of the rule's distribution up to two tiny
biases towards lower move indices (2**-15 in acceptance-priority ties, and
about 1e-5 in the uniform pick among three), and the tests check them on
ensemble statistics.

**Run-out bound.**  Every move descends one layer and shifts at most one
cell along each horizontal axis, so a grain starting ``k`` layers above the
floor ends within ``k`` cells of its start along x and along y: for a
column ``h`` layers high (top grain ``h - 1`` up), ``h - 1``
(:meth:`Moore3DRule.runout_bound`).

Move indices: 1 down; 2-5 edge diagonals ``-x, +x, -y, +y``; 6-9 corners
``(-x,-y), (-x,+y), (+x,-y), (+x,+y)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from jaxca.rules.base import Rule

EDGES = ((-1, -1, 0), (-1, 1, 0), (-1, 0, -1), (-1, 0, 1))
CORNERS = ((-1, -1, -1), (-1, -1, 1), (-1, 1, -1), (-1, 1, 1))
MOVES_3D = ((-1, 0, 0),) + EDGES + CORNERS
RANKS_3D = (0, 1, 1, 1, 1, 2, 2, 2, 2)
U_BITS = 16


def pick_uniform(eligible, u):
    """One of the eligible masks per cell, uniformly: the floor(u k / 2**16)-th eligible one in order.

    ``eligible``: a list of bool masks of one shape; ``u``: uint32 of that
    shape, 16-bit uniforms.  Returns the list of picked masks: where ``k``
    of them are eligible exactly one is picked, exactly uniformly for k = 1,
    2, 4 and within 2**-16 for k = 3; none where k = 0.
    """
    k = sum(e.astype(jnp.uint32) for e in eligible)
    r = (u * k) >> U_BITS
    out, before = [], jnp.zeros_like(k)
    for e in eligible:
        out.append(e & (before == r))
        before = before + e.astype(jnp.uint32)
    return out


def moore3d_choice(occ, blocked_at, coin):
    """The 3D rule for every cell at once (module docstring).

    Args:
      occ: bool ``(nz, nx, ny)`` grains.
      blocked_at: neighbour reader.
      coin: uint32 ``(nz, nx, ny)``; its low 16 bits are ``u``.

    Returns int8 ``(nz, nx, ny)``: 0 stay, else the 1-based move index.
    """
    u = coin & ((1 << U_BITS) - 1)
    down = occ & ~blocked_at((-1, 0, 0))
    rest = occ & ~down
    vac_e = [~blocked_at(d) for d in EDGES]
    side = {d: blocked_at((0, d[1], d[2])) for d in EDGES}
    pushed = [v & side[(-1, -d[1], -d[2])] & ~side[d] for v, d in zip(vac_e, EDGES)]
    any_pushed = pushed[0] | pushed[1] | pushed[2] | pushed[3]
    eligible_e = [jnp.where(any_pushed, p, v) for p, v in zip(pushed, vac_e)]
    any_edge = vac_e[0] | vac_e[1] | vac_e[2] | vac_e[3]
    eligible_c = [~blocked_at(d) & ~any_edge for d in CORNERS]
    picks = pick_uniform([rest & e for e in eligible_e], u) + pick_uniform([rest & c for c in eligible_c], u)
    choice = jnp.where(down, 1, 0)
    for m, mask in enumerate(picks):
        choice = jnp.where(mask, m + 2, choice)
    return choice.astype(jnp.int8)


@dataclass(frozen=True)
class Moore3DRule(Rule):
    """Moore's neighbourhood on a cubic lattice, gravity only (module docstring)."""

    def propose(self, ctx):
        return moore3d_choice(ctx.occ, ctx.blocked_at, ctx.coin), None

    def runout_bound(self, height):
        return max(height - 1, 0)


MOORE3D = Moore3DRule(name="moore3d", moves=MOVES_3D, ranks=RANKS_3D, ndim=3, coin_bits=U_BITS)
