"""Each row of Tables 1 and 2, on hand-built neighbourhoods."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxca.lattice import neighbour
from jaxca.rules import MOORE, NEUMANN, get_rule
from jaxca.rules.base import Context
from jaxca.rules.moore import DOWN, DOWN_LEFT, DOWN_RIGHT
from jaxca.rules.neumann import LEFT, RIGHT


def propose_centre(rule, pattern, heads):
    """pattern: 3 strings of 3 chars, top row first; 'o' grain, '#' solid, '.' vacant.

    The grain under test sits in the middle.  The lattice is padded by a
    ring of vacant cells so that the domain boundary plays no part.
    """
    rows = [r for r in reversed(pattern)]  # index 0 = bottom
    occ = np.zeros((5, 5), bool)
    solid = np.zeros((5, 5), bool)
    for z, r in enumerate(rows):
        for x, ch in enumerate(r):
            occ[z + 1, x + 1] = ch == "o"
            solid[z + 1, x + 1] = ch == "#"
    assert occ[2, 2]
    blocked = jnp.asarray(occ | solid)
    coin = jnp.full((5, 5), 1 if heads else 0, jnp.uint32)
    choice, _ = rule.propose(Context(jnp.asarray(occ), None, lambda o: neighbour(blocked, o, True), coin, {}))
    return int(choice[2, 2])


@pytest.mark.parametrize("heads", [True, False])
def test_moore_table2(heads):
    c = lambda p: propose_centre(MOORE, p, heads)
    assert c(["...", ".o.", "..."]) == DOWN  # row 1
    assert c(["ooo", "ooo", "#.o"]) == DOWN  # row 1, whatever else is around
    assert c(["...", ".o.", ".o."]) == (DOWN_LEFT if heads else DOWN_RIGHT)  # row 2
    assert c(["...", "oo.", ".o."]) == DOWN_RIGHT  # row 3: below and left occupied
    assert c(["...", ".oo", ".o."]) == DOWN_LEFT  # row 4: below and right occupied
    assert c(["...", ".o.", ".oo"]) == DOWN_LEFT  # row 5: below and lower right occupied
    assert c(["...", ".o.", "oo."]) == DOWN_RIGHT  # row 6: below and lower left occupied
    assert c(["...", ".o.", ".o#"]) == DOWN_LEFT  # a solid cell counts as occupied
    assert c(["...", "ooo", ".o."]) == (DOWN_LEFT if heads else DOWN_RIGHT)  # rows 3/4 tie: random
    assert c(["...", ".o.", "ooo"]) == 0  # no vacant cell below: stay
    assert c(["...", "ooo", "ooo"]) == 0


@pytest.mark.parametrize("heads", [True, False])
def test_neumann_table1(heads):
    c = lambda p: propose_centre(NEUMANN, p, heads)
    assert c(["...", ".o.", "..."]) == 1  # row 1
    assert c(["...", ".o.", "ooo"]) == (LEFT if heads else RIGHT)  # row 2
    assert c(["...", ".oo", ".o."]) == LEFT  # row 3
    assert c(["...", "oo.", ".o."]) == RIGHT  # row 4
    assert c(["...", "#o.", ".o."]) == RIGHT  # solid wall on the left
    assert c(["...", "ooo", ".o."]) == 0  # boxed in: stay


def test_domain_boundary_is_solid():
    occ = jnp.zeros((3, 3), bool).at[0, 1].set(True)  # a grain on the floor
    blocked = occ
    ctx = Context(occ, None, lambda o: neighbour(blocked, o, True), jnp.zeros((3, 3), jnp.uint32), {})
    choice, _ = MOORE.propose(ctx)
    assert int(choice[0, 1]) == 0  # the floor holds it


def test_get_rule_unknown():
    with pytest.raises(ValueError, match="unknown rule"):
        get_rule("hexagonal")
