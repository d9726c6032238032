"""The tilt test: the CA's own onset angle of sliding against atan(mu).

The paper measured mu from the angle at which rice starts to slide down a
tilted plane (Section 3.2).  :func:`onset_angle` runs the same experiment in
the CA: one step of the friction rule on the :func:`jaxca.scenes.tilt`
scene for a fine grid of angles at once (a ``vmap`` over the traced
``tilt_deg``), and returns the smallest angle at which any grain moves.

For one layer the force pass gives every grain D = sin(theta) and
C = mu cos(theta), so the layer slides exactly when tan(theta) > mu: the
onset equals atan(mu) up to the angle grid.  With more layers the half-grain
pushes of the upper layers add to the lower layer's load and push, and the
onset moves (see the tests and docs/friction-model.md).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxca import scenes
from jaxca.coefficients import Friction
from jaxca.engine import ensemble_keys, simulate


def onset_angle(rule, friction: Friction, *, substrate="floor", layers=1, length=20, step_deg=0.05, max_deg=80.0):
    """Smallest tilt (degrees) at which the layer slides within one step.

    Args:
      rule: the friction rule.
      friction: the coefficients (scalars; a :class:`jaxca.Friction`).
      substrate, layers, length: see :func:`jaxca.scenes.tilt`.
      step_deg: resolution of the angle grid.

    Returns:
      ``{"onset_deg", "resolution_deg", "atan_mu_deg", "mu"}``; ``onset_deg`` is
      ``None`` if nothing slides below ``max_deg``.
    """
    scene = scenes.tilt(length=length, layers=layers, substrate=substrate)
    angles = np.arange(0.0, max_deg + step_deg / 2, step_deg, dtype=np.float32)
    keys = jnp.repeat(ensemble_keys(0, 1), angles.size, axis=0)
    res = simulate(scene, rule, keys=keys, params={"friction": friction, "tilt_deg": angles}, max_steps=1)
    moved = np.any(res.occ != scene.init, axis=(1, 2))
    m = float(friction.mu_floor if substrate == "floor" else friction.mu_grain)
    onset = float(angles[np.argmax(moved)]) if moved.any() else None
    return {"onset_deg": onset, "resolution_deg": step_deg, "atan_mu_deg": float(np.degrees(np.arctan(m))), "mu": m}
