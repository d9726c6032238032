"""What every rule provides to the engine (see :mod:`jaxca.rules`)."""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Callable, Optional

import jax.numpy as jnp

from jaxca.lattice import Offset

BlockedAt = Callable[[Offset], jnp.ndarray]
"""``blocked_at(offset)`` -> bool array: is the neighbour at ``offset``
occupied by a grain, solid, or outside the domain?"""


@dataclass(frozen=True)
class GravityRule(abc.ABC):
    """Base of the gravity rules: static description plus a proposal function.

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

    @abc.abstractmethod
    def propose(self, occ: jnp.ndarray, blocked_at: BlockedAt, coin: jnp.ndarray) -> jnp.ndarray:
        """Return each cell's proposal: int8, 0 = stay, k = ``moves[k-1]``.

        Args:
          occ: bool ``(nz, nx)``, grains.
          blocked_at: neighbour reader, see :data:`BlockedAt`.
          coin: uint32 ``(nz, nx)``, ``coin_bits`` random bits per cell for the
            grain's own choice.
        """

    def runout_bound(self, height: int) -> Optional[int]:
        """Largest sideways travel (cells) of a grain starting ``height`` rows up."""
        return None
