"""Argument checking outside jit: the traced parameters of a run and its integer arguments.

:func:`resolve_params` turns what a caller passes as ``params`` into the
dict the compiled step reads: one float32 ``(n,)`` array per name in
``scene.param_names + rule.param_names`` (``lift_speed`` in rows per step,
``tilt_deg`` in degrees, the friction coefficients dimensionless), defaults
filled from the scene and the rule.  :func:`check_int` validates the
integer arguments (seeds, step caps, offsets).  Nothing here is traced.
"""
from __future__ import annotations

from typing import Mapping, Optional

import jax.numpy as jnp
import numpy as np

from jaxca.rules.base import Rule
from jaxca.scenes import Scene, check_scene_param


def resolve_params(scene: Scene, rule: Rule, params: Optional[Mapping], n: int) -> dict:
    """Fill defaults, validate outside jit, and broadcast each param to ``(n,)``."""
    names = scene.param_names + rule.param_names
    merged = {**scene.default_params(), **rule.default_params()}
    for k, v in (params or {}).items():
        if k not in names:
            raise ValueError(f"unknown parameter {k!r} for scene {scene.name!r} and rule {rule.name!r}; expected {names}")
        merged[k] = v
    out = {}
    for k in names:
        try:
            v = np.asarray(merged[k], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"parameter {k!r} must be a number or an array of numbers, got {merged[k]!r}") from None
        if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n):
            raise ValueError(f"parameter {k!r} must be a scalar or have shape ({n},), got {v.shape}")
        if k in scene.param_names:
            check_scene_param(k, v)
        else:
            rule.check_param(k, v)
        if np.any(np.abs(v) > np.finfo(np.float32).max):
            raise ValueError(f"parameter {k!r} = {v} is beyond float32 range")
        out[k] = jnp.broadcast_to(jnp.asarray(v, jnp.float32), (n,))
    return out


def check_int(name, value, minimum=0, maximum=None):
    """``value`` as an int in [minimum, maximum), or a ``ValueError``."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok and isinstance(value, float) and value.is_integer():
        value, ok = int(value), True
    if not ok or value < minimum or (maximum is not None and value >= maximum):
        bound = f" and < {maximum}" if maximum is not None else ""
        raise ValueError(f"{name} must be an integer >= {minimum}{bound}, got {value!r}")
    return int(value)
