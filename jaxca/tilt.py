"""The tilt test: the CA's own angles of sliding against atan(mu), static and dynamic.

The paper measured mu from the angle at which rice starts to slide down a
tilted plane (Section 3.2).  :func:`tilt_angles` runs the same experiment in
the CA, on the :func:`jaxca.scenes.tilt` scene for a fine grid of angles at
once (a ``vmap`` over the traced ``tilt_deg``), twice:

* **onset** -- the layer starts at rest: the smallest angle at which any
  grain moves in the first step.  For one layer the force pass gives every
  grain D = sin(theta) and C = mu cos(theta), so the layer slides exactly
  when tan(theta) > mu_static: the onset is atan(mu_static) up to the grid;
* **stop** -- the layer starts in motion (every grain marked moving, as if
  it had slid the step before; :attr:`jaxca.engine.State.moving`): the
  smallest angle at which it is still sliding in the second step.  A moving
  grain is held by the dynamic coefficient, so for one layer the stop is
  atan(mu_dynamic) up to the grid.

Between the two angles the layer shows hysteresis: at rest it stays at rest,
set moving it keeps moving.  With more layers the half-grain pushes of the
upper layers add to the lower layer's load and push, and both angles move
(docs/friction-model.md, sections 8 and 13).  Both runs use the rule's
dynamic-friction form (:func:`jaxca.rules.with_dynamic`); with the dynamic
coefficients equal to the static ones the two angles coincide.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxca import scenes
from jaxca.coefficients import Friction
from jaxca.engine import ensemble_keys, simulate
from jaxca.rules.friction import with_dynamic

__all__ = ["tilt_angles"]


def _first(angles, hit):
    """The first angle of the grid where ``hit`` holds, or ``None``."""
    return float(angles[np.argmax(hit)]) if hit.any() else None


def tilt_angles(rule, friction: Friction, *, substrate="floor", layers=1, length=20, step_deg=0.05,
                max_deg=80.0) -> dict:
    """The onset and stopping angles of sliding, in degrees (module docstring).

    Args:
      rule: a 2D threshold friction rule (its dynamic form is run).
      friction: the coefficients (scalars, a :class:`jaxca.Friction`; the
        dynamic ones default to the static ones).
      substrate, layers, length: see :func:`jaxca.scenes.tilt`.
      step_deg: resolution of the angle grid; max_deg: its end.

    Returns:
      ``{"onset_deg", "stop_deg", "resolution_deg", "atan_mu_deg",
      "atan_mu_dynamic_deg", "mu", "mu_dynamic"}``; an angle is ``None`` if
      nothing slides below ``max_deg``; ``mu`` is the substrate's static
      coefficient (mu_floor on the plane, mu_grain on glued grains).
    """
    rule = with_dynamic(rule)
    scene = scenes.tilt(length=length, layers=layers, substrate=substrate)
    angles = np.arange(0.0, max_deg + step_deg / 2, step_deg, dtype=np.float32)
    keys = jnp.repeat(ensemble_keys(0, 1), angles.size, axis=0)
    params = {"friction": friction, "tilt_deg": angles}
    at_rest = simulate(scene, rule, keys=keys, params=params, max_steps=1)
    sliding = simulate(scene, rule, keys=keys, params=params, moving=scene.init, max_steps=2)
    started = np.any(at_rest.occ != scene.init, axis=(1, 2))
    kept_on = sliding.settle_step == 2  # the last move came in the second step
    full = friction.resolved()
    name = "mu_floor" if substrate == "floor" else "mu_grain"
    m, md = float(getattr(full, name)), float(getattr(full, name + "_dynamic"))
    return {"onset_deg": _first(angles, started), "stop_deg": _first(angles, kept_on), "resolution_deg": step_deg,
            "atan_mu_deg": float(np.degrees(np.arctan(m))), "atan_mu_dynamic_deg": float(np.degrees(np.arctan(md))),
            "mu": m, "mu_dynamic": md}
