"""The step kernel: one synchronous update, propose / accept / commit (mass-exact by construction).

One step of the CA, for any rule and any lattice dimension:

1. **Propose.**  Every grain computes one proposed move from the *old*
   state (:meth:`jaxca.rules.Rule.propose`).  Rules only propose
   moves into vacant, non-solid cells.
2. **Accept.**  Every vacant cell accepts at most one proposer: the lowest
   acceptance rank first (a grain from straight above beats the diagonal or
   sideways ones); within a rank the proposer whose random priority drawn
   *at the target cell for that move direction* is largest wins; an exact
   tie of the 32-bit priorities goes to the lower move index.
3. **Commit.**  Each accepted grain leaves its source and fills its target.

Each target takes at most one grain and each grain makes at most one move,
so the grain count is exact.

Randomness: step ``t`` of a run with key ``k`` draws
one uint32 plane per cell from ``fold_in(fold_in(k, t), p)`` (see
:func:`step_bits`), usually a single 32-bit word per cell.  The word is cut
into fields by :func:`bit_layout`: first the grain's own coin
(``rule.coin_bits`` wide), then one 15-bit acceptance priority for each move
that shares its rank with another move.  A tie of two 15-bit priorities
(probability 2**-15 per contested cell) goes to the lower move index; that
is the only bias in the tie-break.  A rule with ``extra_bits > 0`` gets a
plane of its own after all others.  A rule with ``site_bits`` gets one more
uint32 per cell that does not depend on the step, drawn from
``fold_in(k, SITE_TAG)`` (:func:`site_bits`): quenched per-site disorder.
A run is therefore a pure function of its key.

The pure step is ``step(state, key, params) -> state`` from
:func:`make_step`, on one lattice ``occ`` bool ``(nz, nx[, ny])``; running
it to rest is :mod:`jaxca.engine.settle`.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxca.lattice import neighbour
from jaxca.rules.base import Context, Rule, materialise
from jaxca.scenes import Scene


class State(NamedTuple):
    """CA state: ``occ`` bool ``(nz, nx[, ny])`` grains, ``t`` int32 step count, and ``moving``.

    ``moving`` is bool like ``occ``: the cells a grain arrived in during the
    previous step (by any move, its own or as part of a train or a carried
    stack), for rules with ``tracks_motion`` (dynamic friction); ``None``
    for every other rule, which then carries and compiles nothing of it.
    """

    occ: jnp.ndarray
    t: jnp.ndarray
    moving: Optional[jnp.ndarray] = None


PRIO_BITS = 15
"""Width of one acceptance-priority field."""


SITE_TAG = 0xFFFFFFFF
"""``fold_in`` data of the quenched site bits: never a step count (steps are int32, below 2**31)."""


def site_bits(key, shape):
    """The quenched random bits of one member: uint32 ``shape``, the same at every step of its run."""
    return jax.random.bits(jax.random.fold_in(key, SITE_TAG), shape, jnp.uint32)


def step_bits(key, t, shape, planes):
    """The random bits of step ``t``: uint32 ``(planes, *shape)``.

    Plane ``p`` is drawn from ``fold_in(fold_in(key, t), p)`` on its own, so
    a rule with more planes sees the same first planes as one with fewer:
    the friction rule and the Moore rule share their Moore bits.
    """
    k = jax.random.fold_in(key, t)
    return jnp.stack([jax.random.bits(jax.random.fold_in(k, p), shape, jnp.uint32) for p in range(planes)])


@functools.lru_cache(maxsize=None)
def bit_layout(coin_bits: int, ranks: tuple[int, ...]):
    """Where each random field lives in a cell's words.

    Returns ``(planes, coin, prio)`` where ``coin = (plane, shift, width)``
    and ``prio[m]`` is ``(plane, shift, width)`` for a move whose rank class
    has other members, or ``None`` for a move alone in its class (it never
    needs a tie-break).  Fields never straddle two words.
    """
    fields = []
    plane, shift = 0, 0

    def alloc(width):
        nonlocal plane, shift
        if shift + width > 32:
            plane, shift = plane + 1, 0
        spec = (plane, shift, width)
        shift += width
        return spec

    coin = alloc(coin_bits)
    for r in ranks:
        fields.append(alloc(PRIO_BITS) if ranks.count(r) > 1 else None)
    return plane + 1, coin, tuple(fields)


def bit_field(bits, spec):
    """Extract ``(plane, shift, width)`` from uint32 ``bits (planes, *shape)``."""
    plane, shift, width = spec
    word = bits[plane] >> shift if shift else bits[plane]
    return word if shift + width == 32 else word & ((1 << width) - 1)


def accept(choice, moves, ranks, prio):
    """Step 2 of the update, for any dimension.

    Args:
      choice: int8 ``shape``, proposals (0 stay, m = ``moves[m-1]``).
      moves: static tuple of offsets.
      ranks: static tuple, acceptance class per move (0 served first).
      prio: per move, uint32 ``shape`` priority of move m at the target, or
        ``None`` for a move alone in its rank class.

    Returns:
      list over moves of bool ``shape`` masks: the *sources* whose proposal
      was accepted.
    """
    # incoming[m][c]: the grain at c - moves[m] proposes to move into c.
    incoming = [neighbour(choice == m + 1, tuple(-o for o in d), False) for m, d in enumerate(moves)]
    # One uint32 key per target cell and move, so that one max picks the winner: the lowest rank first,
    # then the largest priority (moves alone in their rank class have none), then the lowest move index.
    # This is the rule above in a single reduction, the winner of each cell the same bit for bit.
    idx_bits = max(len(moves), 1).bit_length()
    top = max(ranks) + 1
    keys = []
    for m, (inc, r) in enumerate(zip(incoming, ranks)):
        key = (top - r) << (PRIO_BITS + idx_bits) | (len(moves) - 1 - m)
        key = jnp.uint32(key) if prio[m] is None else jnp.uint32(key) | (prio[m] << idx_bits)
        keys.append(jnp.where(inc, key, jnp.uint32(0)))
    best = jnp.max(jnp.stack(keys), axis=0)  # a reduction: materialised once, not re-fused into every move
    winner = jnp.where(best > 0, len(moves) - 1 - (best & ((1 << idx_bits) - 1)).astype(jnp.int32), -1)
    return [neighbour(winner == m, d, False) for m, d in enumerate(moves)]


def commit(occ, movers, moves):
    """Step 3: every grain in ``movers[m]`` moves by ``moves[m]``: ``(new occ, arriving)``.

    ``movers`` are source masks (accepted proposers plus, for the friction
    rule, the grains of a train that follow its accepted head).  Sources are
    emptied first, then targets filled, so a train may move into cells that
    its own members vacate.  ``arriving`` marks the cells a grain moved into.
    """
    leaving = functools.reduce(jnp.logical_or, movers)
    arriving = functools.reduce(
        jnp.logical_or, [neighbour(mv, tuple(-o for o in d), False) for mv, d in zip(movers, moves)]
    )
    return (occ & ~leaving) | arriving, arriving


def blocked_at(blocked, offset):
    """``Context.blocked_at``: blocked cells at ``offset``, the domain's outside blocked; never above a cell.

    ``blocked``: bool ``(nz, nx[, ny])``; ``offset``: one integer per axis
    with ``offset[0] <= 0``.  Returns bool of ``blocked``'s shape:
    ``blocked[c + offset]``, ``True`` outside the domain (the floor below
    layer 0, the sides).

    A rule reads the cells level with or below a grain, never above it:
    above the top layer the domain's edge reads as blocked, so an upward
    read would tell a lattice cropped to its occupied layers
    (:func:`jaxca.engine.settle.run_to_rest`) from the full one, where the
    cell above is empty.  An upward offset raises ``ValueError`` (when a
    rule is traced).
    """
    if offset[0] > 0:
        raise ValueError(f"rules read blocked cells level with or below a grain, not above it (offset {offset})")
    return neighbour(blocked, offset, True)


def check_shape(scene: Scene, rule: Rule):
    """``ValueError`` unless ``rule`` and ``scene`` have the same lattice dimension."""
    if scene.ndim != rule.ndim:
        raise ValueError(f"rule {rule.name!r} is {rule.ndim}-D but scene {scene.name!r} is {scene.ndim}-D")


def make_step(scene: Scene, rule: Rule, with_aux: bool = False, with_reads: bool = False):
    """Build the pure one-step update of ``rule`` on ``scene``.

    Returns:
      ``step(state, key, params) -> state`` for one lattice; ``params`` is a
      dict of scalar arrays named by ``scene.param_names + rule.param_names``.
      ``vmap`` it over keys (an ensemble) and over params (a sweep).  With
      ``with_aux`` the step returns ``(state, aux)``, the rule's proposal
      by-products (the score-function estimator reads its log-probabilities).

    A rule with ``extra_bits > 0`` gets that many more random bits per cell
    in a plane of their own, after all others (``Context.extra``), so the
    bits of every other field are unchanged.

    ``with_reads`` (the friction rule only, :meth:`jaxca.rules.friction.FrictionRule.site_reads`):
    the step also returns which cells' factor-scaled coefficients entered a
    threshold test, ``(state, reads)`` or ``(state, aux, reads)`` with
    ``with_aux``; the trajectory is the same bit for bit.
    """
    check_shape(scene, rule)
    if with_reads and not hasattr(rule, "site_reads"):
        raise ValueError(f"rule {rule.name!r} has no site reads (with_reads is for the friction rule)")
    solid_at = scene.solid_fn()
    planes, coin_spec, prio_spec = bit_layout(rule.coin_bits, rule.ranks)
    extra_spec = None
    if rule.extra_bits:
        extra_spec = (planes, 0, rule.extra_bits)
        planes += 1
    glued = None if scene.glued is None else jnp.asarray(scene.glued)

    def step(state: State, key, params):
        occ, t, moving = state
        if rule.tracks_motion and moving is None:
            moving = jnp.zeros_like(occ)  # a state made without the plane: every grain at rest
        bits = step_bits(key, t, occ.shape, planes)
        solid = solid_at(t, params)
        blocked = occ if solid is None else occ | solid
        extra = None if extra_spec is None else bit_field(bits, extra_spec)
        site = site_bits(key, occ.shape) if rule.site_bits else None
        ctx = Context(occ, solid, functools.partial(blocked_at, blocked), bit_field(bits, coin_spec), params,
                      glued, extra, site, t, moving if rule.tracks_motion else None)
        # The proposals and the accepted moves are stored once each (materialise), not recomputed by every
        # fusion that reads them: docs/performance.md.
        choice, aux = materialise(rule.propose(ctx), t)
        prio = [None if p is None else bit_field(bits, p) for p in prio_spec]
        acc = materialise(accept(choice, rule.moves, rule.ranks, prio), t)
        if with_reads:
            movers, reads = rule.followers(ctx, aux, acc, reads=True)
        else:
            movers = rule.followers(ctx, aux, acc)
        new_occ, arriving = commit(occ, movers, rule.moves)
        new = State(new_occ, t + 1, arriving if rule.tracks_motion else None)
        out = (new,) + ((aux,) if with_aux else ()) + ((reads,) if with_reads else ())
        return out if len(out) > 1 else new

    return step
