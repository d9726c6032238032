"""The rule interface: what every rule declares and provides to the engine (see :mod:`jaxca.rules`)."""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxca.lattice import Offset

BlockedAt = Callable[[Offset], jnp.ndarray]
"""``blocked_at(offset)`` -> bool array: is the neighbour at ``offset``
occupied by a grain, solid, or outside the domain?"""


class Context(NamedTuple):
    """What a rule sees of one lattice at one step.

    Attributes:
      occ: bool ``shape``, grains.
      solid: bool ``shape`` solid cells at this step, or ``None`` if the
        scene has none (then nothing about walls is compiled).
      blocked_at: neighbour reader, see :data:`BlockedAt`.
      coin: uint32 ``shape``, ``coin_bits`` random bits per cell for the
        grain's own choice.
      params: dict of traced scalar parameters.
      glued: bool ``shape`` solid cells that are glued grains (friction
        with mu_grain), or ``None``.
      extra: uint32 ``shape`` random bits of rules with ``extra_bits > 0``
        (the stochastic friction rule), else ``None``.
      site: uint32 ``shape`` *quenched* random bits of rules with
        ``site_bits > 0`` (the disordered friction rule): drawn from the
        member's key alone, the same at every step, else ``None``.
      t: int32 step count (``None`` for a rule called outside the engine).
      moving: bool ``shape``, the grains that arrived in their cell in the
        previous step (:attr:`jaxca.engine.State.moving`), for rules with
        ``tracks_motion``; else ``None``.
    """

    occ: jnp.ndarray
    solid: Optional[jnp.ndarray]
    blocked_at: BlockedAt
    coin: jnp.ndarray
    params: dict
    glued: Optional[jnp.ndarray] = None
    extra: Optional[jnp.ndarray] = None
    site: Optional[jnp.ndarray] = None
    t: Optional[jnp.ndarray] = None
    moving: Optional[jnp.ndarray] = None


def materialise(x, t):
    """``x`` itself, stored once: passed through a conditional on the (unbatched) step count ``t``.

    XLA's CPU fusion otherwise recomputes a long chain of mask arithmetic
    inside every consumer of it (one fusion of the friction step held 269
    operations); a conditional's operands and results are buffers, so the
    chain is computed once.  The predicate ``t >= 0`` always holds (step
    counts are never negative), so the result is ``x`` bit for bit.  With
    ``t`` ``None`` (a rule called outside the engine) ``x`` is returned as
    it is; under a ``vmap`` that batches ``t`` the conditional becomes a
    select of ``x``, which is still ``x``.
    """
    if t is None:
        return x
    return jax.lax.cond(t >= 0, lambda v: v, lambda v: jax.tree.map(jnp.zeros_like, v), x)


@dataclass(frozen=True)
class Rule(abc.ABC):
    """Base of every rule (gravity and friction): its static description plus a proposal function.

    Rules are frozen and hashable, so they can be static configuration of a
    jitted simulator.
    """

    name: str
    moves: tuple[Offset, ...]
    ranks: tuple[int, ...]
    ndim: int = 2
    coin_bits: int = 1

    @property
    def param_names(self) -> tuple[str, ...]:
        """Traced parameters this rule reads (none for gravity-only rules)."""
        return ()

    @property
    def extra_bits(self) -> int:
        """Random bits per cell the rule needs beyond its coin and priorities (0: none).

        The engine draws them in a plane of their own after all others
        (``Context.extra``), so every other field's bits are unchanged.  A
        rule that needs them overrides this (the friction rule with
        ``decide="random"``: 16 bits per horizontal axis).
        """
        return 0

    @property
    def site_bits(self) -> bool:
        """Whether the rule reads quenched per-site random bits (``Context.site``); default ``False``.

        The engine draws one uint32 per cell from the member's key alone
        (:func:`jaxca.engine.step.site_bits`), so they are the same at every
        step: a property of the lattice site, not of the step.  A rule that
        needs them overrides this (the friction rule with ``disordered=True``).
        """
        return False

    @property
    def tracks_motion(self) -> bool:
        """Whether the rule reads which grains are in motion (``Context.moving``); default ``False``.

        The engine then carries one bool plane per lattice in the state
        (:attr:`jaxca.engine.State.moving`: the cells a grain arrived in
        during the last step); for every other rule it carries none.  The
        friction rule with dynamic friction overrides this.
        """
        return False

    def default_params(self) -> dict:
        """Default values of :attr:`param_names` (none for gravity-only rules)."""
        return {}

    def check_param(self, name, value):
        """Validate a traced parameter outside jit and return it (``ValueError`` if bad)."""
        raise ValueError(f"rule {self.name!r} has no parameter {name!r}")

    @abc.abstractmethod
    def propose(self, ctx: Context):
        """Return ``(choice, aux)``: int8 ``shape`` proposals (0 = stay,
        k = ``moves[k-1]``) and anything :meth:`followers` needs."""

    def followers(self, ctx: Context, aux, accepted):
        """Grains that move because another grain's proposal was accepted.

        Args:
          accepted: list over moves of bool source masks (see
            :func:`jaxca.engine.step.accept`).

        Returns:
          The list of source masks of every grain that moves, per move.
          Gravity rules move only accepted proposers.
        """
        return accepted

    def move_masks(self, occ, blocked_at, heads):
        """The rule as one mask per move, written with bitwise operators only.

        Optional: gravity rules whose proposals depend on nothing but the
        neighbourhood and one coin provide it, and then run on the
        bit-sliced backend (:mod:`jaxca.engine.packed`).  ``None`` means the rule
        has no such form (the friction rule).
        """
        return None

    def runout_bound(self, height: int) -> Optional[int]:
        """Largest sideways travel (cells) of a grain starting ``height`` rows up."""
        return None
