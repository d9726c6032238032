"""The pathwise straight-through gradient along exact trajectories of the disordered CA.

Forward, every member runs the *exact* disordered friction CA
(:data:`jaxca.rules.FRICTION_DISORDER`, or ``FRICTION3D_DISORDER`` on a 3D
scene; its own quenched field from its own key) for ``steps`` steps: the states ``s_0 .. s_T`` are binary and the crest
is the exact one.  Backward, each step is differentiated as the twin's step
of the disordered rule (:func:`jaxca.twin.friction.relaxed_friction_step`
with ``disordered=True``: every slide test the probability that the
disordered threshold is exceeded) evaluated on the exact state::

    p_{t+1} = s_{t+1} + q(p_t) - stop_gradient(q(p_t)),   q = relaxed step,

so ``p_t = s_t`` exactly in value and ``dp_T / dtheta`` is the product of
the twin's Jacobians along the exact path (hard forward, the soft
probability's derivative backward).  The crest of ``p_T`` is
:func:`jaxca.metrics.crest_mm` with ``soft=True``, equal to the exact crest
on the binary settled state (:func:`jaxca.twin.gravity.soft_crest_any_mm`, 2D or 3D).  The estimate of ``dE[crest]/dtheta`` is the
mean over members; its standard error comes from their spread.

It is biased: the twin's Jacobian is the mean-field derivative of the
*expected* step at the state, not the derivative of the quenched member's
own (piecewise constant) path, and the straight-through product ignores how
a changed state changes later decisions beyond first order.  The gradient
check (:mod:`calibrate.estimators.gradcheck`) measures that bias against
finite differences of the exact ensemble.  The loads and forces are
differentiated through mu only (the twin's ``detach_forces``): the full
product of Jacobians along a 200-step exact path explodes (measured on the
calibration scene at (0.9, 0.3), sigma 0.2: |dW/dmu| of 2e4 to 2e5 mm per
unit mu and a NaN height derivative, against finite differences of -20 and
-182), as the twin's own pathwise gradient does at small temperature.

Memory: the exact states of all members are kept for the backward pass,
``seeds x steps x cells`` bytes (bool), and the twin's backward pass is
checkpointed per step.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import Friction, flat
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from calibrate.judge import rule_for
from jaxca.twin.gravity import soft_crest_any_mm
from jaxca.twin.friction import check_relaxable, relaxed_friction_step

NAMES = ("mu_grain", "mu_floor")


@functools.lru_cache(maxsize=8)
def compiled_estimator(scene, steps: int):
    """The jitted, member-vmapped estimate of :func:`pathwise_gradient` for ``(scene, steps)``, cached: one
    compilation each, whatever the coefficients."""
    step = make_step(scene, rule_for(scene, True))
    occ0 = jnp.asarray(scene.init)
    solid = scene.solid

    def member(key, theta):
        def fwd(state, _):
            new = step(state, key, theta)
            return new, new.occ

        _, occs = jax.lax.scan(fwd, State(occ0, jnp.int32(0)), None, length=steps)
        settled = jnp.all(occs[-1] == occs[-2])
        hard = jax.lax.stop_gradient(occs.astype(jnp.float32))

        def crest(th):
            @jax.checkpoint
            def body(p, s_next):
                q = relaxed_friction_step(p, th["friction"], solid, detach_forces=True, disordered=True)
                return s_next + (q - jax.lax.stop_gradient(q)), None

            p_t, _ = jax.lax.scan(body, occ0.astype(jnp.float32), hard)
            return jnp.stack(soft_crest_any_mm(p_t))

        wh, vjp = jax.vjp(crest, theta)
        dw = vjp(jnp.array([1.0, 0.0], jnp.float32))[0]
        dh = vjp(jnp.array([0.0, 1.0], jnp.float32))[0]
        return wh, dw, dh, settled

    return jax.jit(jax.vmap(member, in_axes=(0, None)))


def pathwise_gradient(scene, friction: Friction, *, target: Target = EXPERIMENT, seeds=32, seed=0, steps=200):
    """Straight-through estimate of d(crest)/d(mu) and d(loss)/d(mu) on the exact disordered CA.

    Args:
      scene: a static 2D or 3D scene (no lift schedule), e.g. the calibration cylinder.
      friction: the coefficients and the disorder width (scalars, a :class:`jaxca.Friction`; sigma > 0).
      seeds: members (keys ``ensemble_keys(seed, seeds)``, the judge's keys).
      steps: horizon (static); a member not settled by then is counted in ``unsettled``.

    Returns:
      ``{"grad": {name: dL/dname}, "dcrest": {name: [dW, dH]}, "dcrest_sem": {name: [sem_W, sem_H]},
      "width_mm", "height_mm" (exact ensemble means), "loss", "unsettled"}``; mm per unit mu.
    """
    check_relaxable(scene)
    if seeds < 2:
        raise ValueError(f"the pathwise estimator needs >= 2 seeds (for its standard error), got {seeds}")
    if steps < 2:
        raise ValueError(f"the pathwise estimator needs steps >= 2 (to tell a settled member), got {steps}")
    p = resolve_params(scene, rule_for(scene, True), {"friction": friction}, 1)
    theta = jax.tree.map(lambda v: v[0], p)
    if not float(theta["friction"].sigma) > 0:
        raise ValueError("the pathwise estimator needs a disorder width sigma > 0 (at 0 its slide tests are steps)")
    wh, dw, dh, settled = compiled_estimator(scene, int(steps))(ensemble_keys(seed, seeds), theta)
    wh = np.asarray(wh, np.float64)
    W, H = (float(v) for v in wh.mean(axis=0))
    lw, lh = (float(v) for v in jax.grad(loss, argnums=(0, 1))(W, H, target))
    dcrest, sem, grad = {}, {}, {}
    dw, dh = flat(dw), flat(dh)
    for n in NAMES:
        a, b = np.asarray(dw[n], np.float64), np.asarray(dh[n], np.float64)
        dcrest[n] = [float(a.mean()), float(b.mean())]
        sem[n] = [float(a.std(ddof=1) / np.sqrt(seeds)), float(b.std(ddof=1) / np.sqrt(seeds))]
        grad[n] = lw * dcrest[n][0] + lh * dcrest[n][1]
    return {"grad": grad, "dcrest": dcrest, "dcrest_sem": sem, "width_mm": W, "height_mm": H,
            "loss": float(loss(W, H, target)), "unsettled": int(seeds - np.asarray(settled).sum())}
