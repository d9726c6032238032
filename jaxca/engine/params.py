"""Argument checking outside jit: the traced parameters of a run and its integer arguments.

:func:`resolve_params` turns what a caller passes as ``params`` into the
dict the compiled step reads: one float32 ``(n,)`` array per name in
``scene.param_names + rule.param_names`` (``lift_speed`` in rows per step,
``tilt_deg`` in degrees, ``tau`` in grain weights), or for ``friction`` one
:class:`jaxca.coefficients.Friction` of such arrays (dimensionless),
defaults filled from the scene and the rule.  :func:`check_int` validates the
integer arguments (seeds, step caps, offsets).  Nothing here is traced.
"""
from __future__ import annotations

from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.coefficients import FIELDS
from jaxca.rules.base import Rule
from jaxca.scenes import Scene, check_scene_param


FRICTION_FIELDS_HINT = FIELDS + ("disorder",)
"""Fields of :class:`jaxca.coefficients.Friction` (and the disorder's other name): given as parameters of their
own, the refusal says how to pass them."""


def resolve_params(scene: Scene, rule: Rule, params: Optional[Mapping], n: int) -> dict:
    """Fill defaults, validate outside jit, and broadcast every parameter to ``(n,)``.

    Returns ``{name: value}`` for every name of ``scene.param_names +
    rule.param_names``: a float32 ``(n,)`` array, or for the friction
    rule's ``friction`` a :class:`jaxca.coefficients.Friction` of such
    arrays (the rule checks it: :meth:`jaxca.rules.Rule.check_param`).
    """
    names = scene.param_names + rule.param_names
    merged = {**scene.default_params(), **rule.default_params()}
    for k, v in (params or {}).items():
        if k not in names:
            hint = ""
            if k in FRICTION_FIELDS_HINT and "friction" in names:
                hint = ("; the friction coefficients and sigma travel as one jaxca.Friction:"
                        " params={'friction': jaxca.Friction(mu_grain=..., mu_floor=..., sigma=...)}")
            raise ValueError(f"unknown parameter {k!r} for scene {scene.name!r} and rule {rule.name!r}; expected"
                             f" {names}{hint}")
        merged[k] = v
    out = {}
    for k in names:
        if k in scene.param_names:
            check_scene_param(k, _array(k, merged[k]))
            value = merged[k]
        else:
            value = rule.check_param(k, merged[k])
        out[k] = jax.tree_util.tree_map_with_path(
            lambda path, v, k=k: _broadcast(k + jax.tree_util.keystr(path), v, n), value)
    return out


def _array(name, v) -> np.ndarray:
    try:
        return np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name!r} must be a number or an array of numbers, got {v!r}") from None


def _broadcast(name, v, n):
    """One parameter leaf as float32 ``(n,)``: a scalar or an ``(n,)`` array, within float32 range."""
    v = _array(name, v)
    if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n):
        raise ValueError(f"parameter {name!r} must be a scalar or have shape ({n},), got {v.shape}")
    if np.any(np.abs(v) > np.finfo(np.float32).max):
        raise ValueError(f"parameter {name!r} = {v} is beyond float32 range")
    return jnp.broadcast_to(jnp.asarray(v, jnp.float32), (n,))


def check_int(name, value, minimum=0, maximum=None):
    """``value`` as an int in [minimum, maximum), or a ``ValueError``."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok and isinstance(value, float) and value.is_integer():
        value, ok = int(value), True
    if not ok or value < minimum or (maximum is not None and value >= maximum):
        bound = f" and < {maximum}" if maximum is not None else ""
        raise ValueError(f"{name} must be an integer >= {minimum}{bound}, got {value!r}")
    return int(value)
