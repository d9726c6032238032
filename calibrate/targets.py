"""The measured crest (paper Table 3) and errors against it, in mm."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import jax

from jaxca.paper import CREST_MM


@dataclass(frozen=True)
class Target:
    """A crest to match: width and height in mm, with optional loss weights."""

    width_mm: float = CREST_MM[0]
    height_mm: float = CREST_MM[1]
    width_weight: float = 1.0
    height_weight: float = 1.0

    def __post_init__(self):
        for name in ("width_mm", "height_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in ("width_weight", "height_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")


def _unflatten(_, leaves):
    """A Target of (possibly traced) leaves: no validation, which ran when the concrete one was made."""
    t = object.__new__(Target)
    for f, v in zip(fields(Target), leaves):
        object.__setattr__(t, f.name, v)
    return t


# A pytree: a jitted estimator takes the target as a traced argument (a new target never recompiles) and
# calibrate.loss.loss reads the same four fields from it, concrete or traced.
jax.tree_util.register_pytree_node(Target, lambda t: (tuple(getattr(t, f.name) for f in fields(Target)), None),
                                   _unflatten)

EXPERIMENT = Target(*CREST_MM)
"""Table 3: mean of five pipe lifts, 155 mm wide and 30 mm high."""


def relative_errors(width_mm: float, height_mm: float, target: Target = EXPERIMENT) -> dict:
    """Signed relative errors ``(sim - target) / target`` of width and height."""
    return {
        "width": (width_mm - target.width_mm) / target.width_mm,
        "height": (height_mm - target.height_mm) / target.height_mm,
    }
