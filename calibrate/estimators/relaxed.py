"""The relaxed-model gradient of the crest loss (the mean-field estimator).

The state is an occupancy probability and every friction decision a
sigmoid of temperature tau (:mod:`jaxca.twin.friction`).  After ``steps``
relaxed steps the soft crest (:func:`jaxca.twin.gravity.soft_crest_mm`: the
expected footprint count and a softmax column maximum) gives the loss of
:func:`calibrate.loss.loss`, and ``jax.vjp`` through the checkpointed
``lax.scan`` gives its gradient.  One deterministic run per evaluation, no
seeds.

The default is the full pathwise gradient (``detach_forces=False``).  It is
faithful to the relaxed model at tau >= 0.5 but explodes at tau <= 0.1
(|dW/dmu| of 1e5 to 1e8 mm per unit mu at T = 150, against finite
differences of the same relaxed crest of 1e2 to 1e3), because every step
feeds the state back into sharp decisions.  ``detach_forces=True``
differentiates the loads and forces through mu only: bounded at any tau,
but biased (it underrates dW/dmu_grain 3 to 10 times).
``docs/relaxation.md`` section 7 has the measurements.

The relaxed crest itself is biased against the exact ensemble mean (the
mean-field assumption); every fit is therefore judged on the exact CA.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import Friction, flat
from jaxca.engine import resolve_params
from jaxca.twin.gravity import soft_crest_any_mm
from jaxca.twin.friction import check_relaxable, relaxed_friction_run
from calibrate.judge import rule_for
from calibrate.estimators.score import stochastic_rule_for


@functools.lru_cache(maxsize=16)
def compiled_estimator(scene, steps: int, detach_forces: bool, disordered: bool = False):
    """The jitted loss, crest and gradient of :func:`relaxed_gradient` for its static arguments, cached: one
    compilation each, whatever the coefficients, tau and the target."""
    def crest(theta):
        p = relaxed_friction_run(scene, theta["friction"], steps, tau=theta.get("tau"), detach_forces=detach_forces,
                                 disordered=disordered)
        w, h = soft_crest_any_mm(p)
        return jnp.stack([w, h]), jnp.sum(p)

    def fn(theta, target, ext, use_ext):
        (wh_rel, vjp, mass) = jax.vjp(crest, theta, has_aux=True)
        # Loss residual: of the relaxed crest itself, or of an external (exact-CA) crest.
        c = jnp.where(use_ext, ext, wh_rel)
        value, dl_dc = jax.value_and_grad(lambda c: loss(c[0], c[1], target))(c)
        rows = [vjp(jnp.eye(2, dtype=wh_rel.dtype)[i])[0] for i in range(2)]  # d width, d height
        return value, wh_rel, mass, vjp(dl_dc)[0], rows  # J_relaxed^T dL/dcrest, and J's rows

    return jax.jit(fn)


def relaxed_gradient(scene, friction: Friction, tau=None, *, target: Target = EXPERIMENT, steps=150,
                     detach_forces=False, exact_crest=None):
    """Loss and its gradient in the coefficients (and tau) through the relaxed model.

    Args:
      scene: a static scene (no lift schedule), e.g. the cylinder.
      friction: the coefficients (scalars, a :class:`jaxca.Friction`).
      tau: the twin's temperature (grain weights, > 0); ``None`` runs the
        twin of the disordered rule, whose temperature follows from
        ``friction.sigma`` (:func:`jaxca.twin.friction.exceed_prob`).
      steps: horizon (static; one compilation per horizon).
      exact_crest: optional ``(width_mm, height_mm)`` measured on the exact
        CA.  Given, the loss and its residual are those of this crest and
        only the Jacobian d(crest)/d(mu) comes from the relaxed model
        (``grad = J^T dL/dcrest``); otherwise both come from the relaxed
        crest.

    Returns:
      ``{"grad": {name: value}, "dcrest": {name: [d width, d height]}
      (the relaxed Jacobian, mm per unit), "loss", "width_mm",
      "height_mm" (the relaxed crest), "mass"}``, names those of
      :func:`jaxca.coefficients.flat` (the friction fields, and ``tau``).
    """
    check_relaxable(scene)
    disordered = tau is None
    rule = rule_for(scene, True) if disordered else stochastic_rule_for(scene)
    p = resolve_params(scene, rule, {"friction": friction, **({} if disordered else {"tau": tau})}, 1)
    theta = jax.tree.map(lambda v: v[0], p)
    use_ext = exact_crest is not None
    ext = jnp.asarray(exact_crest if use_ext else (0.0, 0.0), jnp.float32)
    value, crest, mass, g, rows = compiled_estimator(scene, int(steps), bool(detach_forces), disordered)(theta, target, ext,
                                                                                                  use_ext)
    g, rows = flat(g), [flat(r) for r in rows]
    return {"grad": {k: float(v) for k, v in g.items()}, "width_mm": float(crest[0]),
            "dcrest": {k: [float(rows[0][k]), float(rows[1][k])] for k in g},
            "height_mm": float(crest[1]), "loss": float(value), "mass": float(mass)}
