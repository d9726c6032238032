"""The packed backend: bit-sliced ensembles, 32 members of an ensemble in the bits of one word.

The gravity rules (Tables 1 and 2) are boolean functions of a cell's
neighbourhood and one coin.  Storing member ``j`` of a group of 32 in bit
``j`` of every cell's uint32 word, one bitwise operation updates 32 members
at once, and a neighbour read is a plain array shift (no bit shifts across
words, no edge carries).  The rule's own code is shared with the dense
backend: :meth:`jaxca.rules.Rule.move_masks` uses only ``& | ^ ~``,
so it runs on bool cells and on words alike.

**Layout.**  ``words``: uint32 ``(G, *shape)``, ``G = ceil(B / 32)``; member
``i`` of the ensemble is bit ``i % 32`` of group ``i // 32``.  The last group
is padded with empty lattices, which never move: they change no result,
not even the number of steps run.

**Randomness.**  At step ``t`` group ``g`` draws one uint32 per cell from
``fold_in(group_key(seed, g), t)`` (threefry, as everywhere in jaxca;
:func:`step_coins`): 32 fair coins per cell, one per member.  A cell's coin is used for
exactly one purpose in a step: if the cell holds a grain, it is the grain's
row-2 choice (Tables 1, 2); if the cell is vacant, it breaks the tie between
its two rank-1 proposers (heads: the first of the pair, e.g. the lower-left
mover of the Moore rule).  So every random choice is an independent fair
bit: the tie-break is exactly fair, where the dense engine's 15-bit
priorities favour the lower move index in 2**-15 of contested cells.

This is the same automaton, with the same distribution of trajectories, but
another random stream: member ``i`` of a packed run seeded ``s`` is a pure
function of ``(s, i)`` whatever the ensemble size, and is not member ``i``
of the dense run.  :func:`jaxca.baseline.moore_step` (NumPy, batched, bool)
and :func:`jaxca.reference.reference_step` (cell by cell) reproduce a packed
step bit for bit from the same coins; the tests check both.

**Acceptance** (rules with ranks ``(0, 1, 1)``): a grain from straight above
is always accepted; otherwise the one rank-1 proposer, or, if both propose,
the one the target's coin picks.  Each grain moves at most once and each
target takes at most one grain, so mass is exact in every bit.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.engine.devices import place
from jaxca.engine.settle import run_chunks, settle_loop
from jaxca.lattice import neighbour, side_edge_mask
from jaxca.rules.base import Rule
from jaxca.scenes import Scene

WORD = 32
"""Members per word."""

ONES = 0xFFFFFFFF
_STREAM = 0x5EED0B17
"""First word of the packed stream's root key ``[_STREAM, seed]``.  A dense
ensemble's root is ``key(seed) = [0, seed]`` and its members' keys are
threefry hashes of it, so the packed groups' keys are distinct from them."""


def supports(rule: Rule) -> bool:
    """Can ``rule`` run bit-sliced?  It needs :meth:`move_masks`, three moves and ranks (0, 1, 1)."""
    return (type(rule).move_masks is not Rule.move_masks and len(rule.moves) == 3
            and tuple(rule.ranks) == (0, 1, 1))


def n_groups(members: int) -> int:
    return -(-members // WORD)


def group_keys(seed: int, groups: int, start: int = 0):
    """PRNG keys of groups ``start .. start + groups - 1`` of a packed ensemble seeded ``seed``."""
    base = jax.random.wrap_key_data(jnp.array([_STREAM, seed], jnp.uint32), impl="threefry2x32")
    return jax.vmap(lambda g: jax.random.fold_in(base, g))(jnp.arange(start, start + groups, dtype=jnp.uint32))


def pack(occ: np.ndarray) -> np.ndarray:
    """bool ``(B, *shape)`` -> uint32 ``(ceil(B/32), *shape)``; the padding bits are empty lattices."""
    occ = np.asarray(occ, bool)
    b = occ.shape[0]
    g = n_groups(b)
    if g * WORD != b:
        occ = np.concatenate([occ, np.zeros((g * WORD - b, *occ.shape[1:]), bool)])
    # Members last, 8 per byte (bit j = member j), four bytes per little-endian uint32.
    lanes = np.moveaxis(occ.reshape(g, WORD, *occ.shape[1:]), 1, -1)
    byts = np.packbits(lanes, axis=-1, bitorder="little")  # (g, *shape, 4)
    return np.ascontiguousarray(byts).view("<u4")[..., 0].astype(np.uint32)


def unpack(words, members: int) -> np.ndarray:
    """uint32 ``(G, *shape)`` -> bool ``(members, *shape)``, member i = bit i % 32 of group i // 32."""
    words = np.ascontiguousarray(np.asarray(words, np.uint32).astype("<u4"))
    bits = np.unpackbits(words[..., None].view(np.uint8), axis=-1, bitorder="little").astype(bool)  # (G, *shape, 32)
    bits = np.moveaxis(bits, -1, 1)
    return bits.reshape(-1, *words.shape[1:])[:members]


def make_packed_step(rule: Rule):
    """One step of one group: ``step(words, coin, solid) -> words``.

    Args:
      words: uint32 ``shape``, 32 members' grains.
      coin: uint32 ``shape``, one fair bit per member and cell.
      solid: bool ``shape`` solid cells shared by all members, or ``None``.
    """
    if not supports(rule):
        raise ValueError(f"rule {rule.name!r} has no bit-sliced form (only gravity rules with ranks (0, 1, 1))")
    d0, d1, d2 = rule.moves

    def back(d):
        return tuple(-o for o in d)

    def step(words, coin, solid):
        blocked = words if solid is None else words | jnp.where(solid, jnp.uint32(ONES), jnp.uint32(0))
        m0, m1, m2 = rule.move_masks(words, lambda o: neighbour(blocked, o, ONES), coin)
        # Proposals arriving at each target cell (rules only propose into vacant, non-solid cells).
        in0, in1, in2 = neighbour(m0, back(d0), 0), neighbour(m1, back(d1), 0), neighbour(m2, back(d2), 0)
        e1 = in1 & ~in0
        e2 = in2 & ~in0
        win1 = e1 & (~e2 | coin)  # the target's coin breaks the tie: heads for the first of the pair
        win2 = e2 & (~e1 | ~coin)
        leaving = m0 | neighbour(win1, d1, 0) | neighbour(win2, d2, 0)
        return (words & ~leaving) | in0 | win1 | win2

    return step


def step_coins(gkeys, t, shape):
    """uint32 ``(G, *shape)``: the coins of step ``t`` for every group.

    Threefry in its non-partitionable form, which uses both 32-bit halves
    of every threefry block (more words per second; measured in
    ``docs/performance.md``); each group's bits come from its own key, so
    sharding over groups is unaffected.
    """
    with jax.threefry_partitionable(False):
        return jax.vmap(lambda k: jax.random.bits(jax.random.fold_in(k, t), shape, jnp.uint32))(gkeys)


def start_carry(groups: int):
    """``(t, last_move, edge_hit)`` at the start of a packed run: int32 and bool ``(G, 32)``, one per member."""
    return jnp.int32(0), jnp.full((groups, WORD), -1, jnp.int32), jnp.zeros((groups, WORD), bool)


def _member_bits(x, axes):
    """OR of uint32 words over ``axes``, split into one bool per member: ``(G, 32)``."""
    word = jax.lax.reduce(x, np.uint32(0), jax.lax.bitwise_or, axes)
    return ((word[:, None] >> jnp.arange(WORD, dtype=jnp.uint32)) & 1) == 1


@functools.lru_cache(maxsize=64)
def packed_runner(scene: Scene, rule: Rule):
    """Jitted chunk runner of a packed ensemble (the loop is :func:`jaxca.engine.settle.settle_loop`).

    ``run(words, gkeys, params, t, last_move, edge_hit, t_stop)`` with words
    uint32 ``(G, *shape)``, ``last_move`` int32 and ``edge_hit`` bool
    ``(G, 32)`` (one per member) and scalar scene ``params``.
    """
    step = jax.vmap(make_packed_step(rule), in_axes=(0, 0, None))
    solid_at = scene.solid_fn()
    done_fn = scene.schedule_done()
    edge = jnp.asarray(side_edge_mask(scene.shape) & ~scene.solid)
    spatial = tuple(range(1, scene.ndim + 1))

    def run(words, gkeys, params, t, last_move, edge_hit, t_stop):
        loop = settle_loop(lambda w, t: step(w, step_coins(gkeys, t, scene.shape), solid_at(t, params)),
                           lambda new, old: _member_bits(new ^ old, spatial),
                           lambda new: _member_bits(jnp.where(edge, new, jnp.uint32(0)), spatial),
                           None if done_fn is None else (lambda t: ~done_fn(t, params)))
        return loop(words, t, last_move, edge_hit, t_stop)

    return jax.jit(run)


def simulate_packed(scene: Scene, rule: Rule, seed, n, occ0, p, max_steps, chunk, progress, devices,
                    first_group=0):
    """The packed backend of :func:`jaxca.engine.simulate`.

    Args:
      seed, n: the ensemble's seed and size; ``first_group`` the index of its first group of 32.
      occ0: bool ``(n, *shape)`` initial grains.
      p: resolved params (:func:`jaxca.engine.params.resolve_params`), each float32 ``(n,)``;
        every value must be the same for the whole ensemble.

    Returns:
      ``(occ, steps, last_move, edge_hit)``: bool ``(n, *shape)``, the steps run, and int32 and
      bool ``(n,)`` per member.
    """
    scalar = {}
    for k, v in p.items():
        v = np.asarray(v)
        if not np.all(v == v[0]):
            raise ValueError(f"the packed backend needs one value of {k!r} for the whole ensemble "
                             "(its 32 members per word share the geometry); use backend='dense' for a sweep")
        scalar[k] = jnp.float32(v[0])
    g = n_groups(n)
    words, gkeys = place([pack(occ0), group_keys(seed, g, first_group)], g, devices)
    m = words.shape[0]
    run = packed_runner(scene, rule)
    carry = (words, *start_carry(m))

    def chunk_run(words, t, last_move, edge_hit, stop):
        return run(words, gkeys, scalar, t, last_move, edge_hit, stop)

    words, t, last_move, edge_hit = run_chunks(chunk_run, carry, max_steps, chunk, progress)
    words = np.asarray(jax.block_until_ready(words))[:g]
    occ = unpack(words, n)
    last_move = np.asarray(last_move)[:g].reshape(-1)[:n]
    edge_hit = np.asarray(edge_hit)[:g].reshape(-1)[:n]
    return occ, int(t), last_move, edge_hit
