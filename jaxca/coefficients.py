"""The friction coefficients of Section 4 (Eq. 1, F = mu N), as one typed pytree: :class:`Friction`.

One value carries every coefficient the friction rule reads, from the edge
(the command line or a caller) down to the rule, the twin and the fits:

* ``mu_grain`` -- grain on grain (Table 4: 0.9);
* ``mu_floor`` -- grain on the floor or another solid below it (Table 4: 0.43);
* ``mu_wall`` -- grain pressed against a solid side cell (the paper gives
  none; the floor's 0.43 stands in), read only where the scene has solid cells;
* ``sigma`` -- the width of the quenched friction disorder: each site's
  base-contact mu is scaled by ``exp(sigma xi - sigma^2 / 2)``, ``xi``
  standard normal (docs/friction-model.md section 11); 0 is the paper's rule;
* ``mu_grain_dynamic``, ``mu_floor_dynamic``, ``mu_wall_dynamic`` -- the
  coefficients of dynamic friction, which hold a grain that is in motion
  (it arrived in its cell in the previous step; docs/friction-model.md
  section 13), each at most its static coefficient.  ``None`` (the
  default) is the static coefficient itself: a rule with dynamic friction
  then gives the static rule's trajectories bit for bit.

All are dimensionless.  Each field is a scalar or an array; the engine
broadcasts every field to one value per ensemble member ``(n,)``, so a
sweep or a batch of fit candidates is one :class:`Friction` whose fields
have a leading axis.  :class:`Friction` is registered with JAX as a
dataclass pytree: ``jax.grad`` of a function of it returns a
:class:`Friction` of derivatives, ``jax.vmap`` maps over its fields, and
changing a value never recompiles.

:meth:`Friction.check` validates one (``ValueError`` naming the field):
every coefficient finite and >= 0, sigma finite and in ``[0, MAX_SIGMA]``.
The engine (:func:`jaxca.engine.resolve_params`) and the fits call it once,
where a value enters them; a :class:`Friction` of derivatives (what
``jax.grad`` returns) is never checked, since its fields may be negative.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import numpy as np

from jaxca.paper import MEASURED_MU

__all__ = ["COEFFICIENTS", "DYNAMIC", "FIELDS", "Friction", "MAX_SIGMA", "check_field", "check_mu_wall_read", "flat", "unflat"]

COEFFICIENTS = ("mu_grain", "mu_floor", "mu_wall")
"""The static friction coefficients (the contacts of Eq. 1)."""

DYNAMIC = tuple(f"{n}_dynamic" for n in COEFFICIENTS)
"""The dynamic friction coefficients, one per contact, in the order of :data:`COEFFICIENTS`."""

FIELDS = COEFFICIENTS + ("sigma",) + DYNAMIC
"""Every field of :class:`Friction`, in order."""

MAX_SIGMA = 3.0
"""Largest disorder width sigma accepted.  The normal xi is cut at |xi| <= 5.29 (23-bit uniforms), which
keeps the mean factor within 5e-4 of 1 up to sigma 2 and 0.99 at 3 (0.94 at 4, refused); from sigma 1 such
fields also leave sites nearly frictionless and some members cycling (docs/friction-model.md section 11)."""


def _first_bad(v, ok) -> str:
    """The first offending value of an array check, for a one-line message."""
    bad = np.asarray(v, float)[~ok] if np.ndim(v) else np.asarray([v], float)
    return f"{bad.reshape(-1)[0]:g}" + (f" (and {bad.size - 1} more)" if bad.size > 1 else "")


def check_field(name: str, value) -> None:
    """Raise ``ValueError`` unless ``value`` is a valid ``name`` (a coefficient >= 0, or sigma in [0, MAX_SIGMA])."""
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}") from None
    ok = np.isfinite(v) & (v >= 0)
    if name == "sigma":
        ok &= v <= MAX_SIGMA
        if not np.all(ok):
            raise ValueError(f"sigma (the friction disorder width) must be finite and in [0, {MAX_SIGMA:g}], got"
                             f" {_first_bad(v, ok)}")
    elif not np.all(ok):
        raise ValueError(f"{name} must be finite and >= 0, got {_first_bad(v, ok)}")
    if np.any(v > np.finfo(np.float32).max):
        raise ValueError(f"{name} = {_first_bad(v, v > np.finfo(np.float32).max)} is beyond float32 range")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Friction:
    """The friction coefficients of Section 4 and the disorder width (module docstring).

    Attributes:
      mu_grain: grain on grain, scalar or ``(n,)``.
      mu_floor: grain on the floor (a solid below), scalar or ``(n,)``.
      mu_wall: grain against a solid side cell, scalar or ``(n,)``.
      sigma: quenched friction disorder width, scalar or ``(n,)``; 0 is the paper's rule.
      mu_grain_dynamic, mu_floor_dynamic, mu_wall_dynamic: the dynamic
        coefficients, scalars or ``(n,)``, or ``None``: equal to the static one.
    """

    mu_grain: Any = MEASURED_MU["mu_grain"]
    mu_floor: Any = MEASURED_MU["mu_floor"]
    mu_wall: Any = MEASURED_MU["mu_wall"]
    sigma: Any = 0.0
    mu_grain_dynamic: Any = None
    mu_floor_dynamic: Any = None
    mu_wall_dynamic: Any = None

    def __post_init__(self):
        # A list of values is one field (a batch), not a pytree of its own.
        for name in FIELDS:
            v = getattr(self, name)
            if isinstance(v, (list, tuple)):
                object.__setattr__(self, name, np.asarray(v, np.float64))

    def check(self) -> "Friction":
        """``self``, once every field is checked (``ValueError`` naming the first bad field).

        Every coefficient finite and >= 0, sigma in ``[0, MAX_SIGMA]``, and
        every dynamic coefficient at most its static one (value by value).
        """
        for name in FIELDS:
            if getattr(self, name) is not None:
                check_field(name, getattr(self, name))
        for static, dynamic in zip(COEFFICIENTS, DYNAMIC):
            d = getattr(self, dynamic)
            if d is not None:  # compared as the engine runs them, in float32
                s, d = np.broadcast_arrays(np.asarray(getattr(self, static), np.float32), np.asarray(d, np.float32))
                if np.any(d > s):
                    i = np.flatnonzero((d > s).ravel())[0]
                    raise ValueError(f"{dynamic} must be at most {static} (dynamic friction never holds more than"
                                     f" static), got {d.ravel()[i]:g} > {s.ravel()[i]:g}")
        return self

    @property
    def dynamic(self) -> bool:
        """Whether any dynamic coefficient is given (``None`` fields are the static ones)."""
        return any(getattr(self, n) is not None for n in DYNAMIC)

    def resolved(self) -> "Friction":
        """A copy with every ``None`` dynamic coefficient set to its static one (what a dynamic rule reads)."""
        return dataclasses.replace(self, **{d: getattr(self, s) if getattr(self, d) is None else getattr(self, d)
                                            for s, d in zip(COEFFICIENTS, DYNAMIC)})

    def replace(self, **changes) -> "Friction":
        """A copy with some fields changed (``ValueError`` for an unknown name)."""
        unknown = sorted(set(changes) - set(FIELDS))
        if unknown:
            raise ValueError(f"unknown friction field(s) {unknown}; the fields are {list(FIELDS)}")
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """``{field: value}`` in :data:`FIELDS` order (floats for scalars, lists for arrays), the dynamic
        coefficients resolved (:meth:`resolved`): for JSON and text."""
        out = {}
        full = self.resolved()
        for n in FIELDS:
            v = np.asarray(getattr(full, n), np.float64)
            out[n] = float(v) if v.ndim == 0 else v.tolist()
        return out

    @classmethod
    def from_dict(cls, values: Mapping) -> "Friction":
        """:class:`Friction` from ``{field: value}`` (missing fields take their defaults; unknown ones refused)."""
        if not isinstance(values, Mapping):
            raise ValueError(f"friction values must be a mapping of {list(FIELDS)}, got {type(values).__name__}")
        return cls().replace(**dict(values))

    @classmethod
    def stack(cls, items) -> "Friction":
        """One :class:`Friction` whose fields have a leading axis, one entry per item (a batch of candidates)."""
        items = list(items)
        if not items or not all(isinstance(f, Friction) for f in items):
            raise ValueError("Friction.stack needs a non-empty list of Friction values")
        if any(f.dynamic for f in items):
            items = [f.resolved() for f in items]
        return cls(**{n: None if getattr(items[0], n) is None else
                      np.asarray([np.asarray(getattr(f, n), np.float64) for f in items]) for n in FIELDS})

    def size(self) -> int | None:
        """The batch size of the fields with a leading axis (``None`` if every field is a scalar).

        ``ValueError`` if fields disagree on it or one has more than one axis.
        """
        sizes = set()
        for n in FIELDS:
            if getattr(self, n) is None:
                continue
            shape = np.shape(getattr(self, n))
            if len(shape) > 1:
                raise ValueError(f"friction field {n} must be a scalar or one value per member, got shape {shape}")
            if shape:
                sizes.add(shape[0])
        if len(sizes) > 1:
            raise ValueError(f"friction fields have different lengths {sorted(sizes)}")
        return sizes.pop() if sizes else None

    def at(self, i: int) -> "Friction":
        """Entry ``i`` of a batch (scalar fields are shared by every entry)."""
        return Friction(**{n: (np.asarray(getattr(self, n))[i] if np.ndim(getattr(self, n)) else getattr(self, n))
                           for n in FIELDS})


def check_mu_wall_read(scene) -> None:
    """Raise ``ValueError`` unless ``scene`` has solid cells: ``mu_wall`` acts only against a solid side cell."""
    if not scene.has_solid:
        hint = " (the pipe's walls exist only while it is lifted: give a lift speed)" if scene.name == "cylinder" else ""
        raise ValueError(f"mu_wall has no effect on the {scene.name} scene: it has no walls{hint}")


def flat(params: Mapping) -> dict:
    """A parameter dict by name: a :class:`Friction` entry spread into its fields (for text, JSON and gradients).

    ``{"friction": Friction(...), "tau": t}`` -> ``{"mu_grain": ..., "mu_floor": ..., "mu_wall": ...,
    "sigma": ..., "tau": t}``.  :func:`unflat` is the inverse on the same structure.
    """
    out = {}
    for k, v in params.items():
        out.update({n: getattr(v, n) for n in FIELDS if getattr(v, n) is not None} if isinstance(v, Friction)
                   else {k: v})
    return out


def unflat(like: Mapping, values: Mapping) -> dict:
    """The inverse of :func:`flat`: ``values`` by name, in the structure of the parameter dict ``like``."""
    return {k: Friction(**{n: values.get(n) for n in FIELDS}) if isinstance(v, Friction) else values[k]
            for k, v in like.items()}
