"""The score-function (REINFORCE) gradient of the ensemble-mean crest loss.

The lattice stays binary and exact; only the friction decisions are random:
each pushed chain's body slides with probability sigmoid(E / tau)
(``STOCHASTIC_FRICTION`` in 2D and ``STOCHASTIC_FRICTION3D`` on a 3D
scene, :class:`jaxca.rules.friction.FrictionRule` with ``decide="random"``;
in 3D the width is the mean deposit diameter).  For the ensemble
means W = E[w], H = E[h] of the crest width and height after ``steps``
steps, the score-function identity gives, per coefficient theta::

    dE[w]/dtheta = E[(w - b) d log pi / dtheta]

with ``log pi`` the summed log-probability of all decisions of a run and
``b`` a leave-one-out baseline (the mean of the other members).  It is the
gradient through the sampled decisions, whatever the bias of the mean-field
relaxation; it does not see the hard thresholds in mu that are not sampled
(which grains form a pushed chain, a body's extent, the 3D x-or-y choice,
the mu_grain >= contact-mu gate of carried stacks), so it is unbiased for
the smoothed model only where those do not switch.  The uniforms have 16
bits, so a probability is drawn to 1/65536.  The loss gradient is the chain rule
``dL/dtheta = dL/dW dW/dtheta + dL/dH dH/dtheta``.

Runs are vmapped over seeds; the scan over steps is ``jax.checkpoint``-ed.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import Friction, flat
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.metrics import crest_mm
from jaxca.rules.friction import STOCHASTIC_FRICTION
from jaxca.rules.friction import STOCHASTIC_FRICTION3D


def stochastic_rule_for(scene):
    """The stochastic friction rule of the scene's dimension (2D or 3D)."""
    return STOCHASTIC_FRICTION3D if scene.ndim == 3 else STOCHASTIC_FRICTION


@functools.lru_cache(maxsize=16)
def compiled_estimator(scene, steps: int):
    """The jitted estimate of :func:`score_gradient` for ``(scene, steps)``, cached: one compilation each,
    whatever the coefficients, tau and the target."""
    step = make_step(scene, stochastic_rule_for(scene), with_aux=True)
    occ0 = jnp.asarray(scene.init)

    def member(key, theta):
        @jax.checkpoint
        def body(state, _):
            new, aux = step(state, key, theta)
            return new, aux[-1]

        final, logps = jax.lax.scan(body, State(occ0, jnp.int32(0)), None, length=steps)
        w, h = crest_mm(final.occ, scene.ndim)  # the crest metric of jaxca.metrics, traced (no gradient)
        return w.astype(jnp.float32), h.astype(jnp.float32), jnp.sum(logps)

    def crest_surrogate(theta, keys):
        w, h, lp = jax.vmap(member, in_axes=(0, None))(keys, theta)
        n = w.shape[0]
        bw = (jnp.sum(w) - w) / (n - 1)
        bh = (jnp.sum(h) - h) / (n - 1)
        # Score terms mean((w - b) log pi): their value is dropped (it is exactly 0 below), their gradient is
        # the estimate of dE[w]/dtheta.  The loss of the ensemble-mean crest, with W = E[w] carrying that
        # gradient, is then differentiated by the chain rule: dL/dtheta = dL/dW dW/dtheta + dL/dH dH/dtheta.
        sw = jnp.mean(jax.lax.stop_gradient(w - bw) * lp)
        sh = jnp.mean(jax.lax.stop_gradient(h - bh) * lp)
        W = jnp.mean(w) + (sw - jax.lax.stop_gradient(sw))
        H = jnp.mean(h) + (sh - jax.lax.stop_gradient(sh))
        return jnp.stack([W, H]), (jnp.mean(w), jnp.mean(h))

    def value_and_grads(theta, keys, target):
        wh, vjp, aux = jax.vjp(lambda th: crest_surrogate(th, keys), theta, has_aux=True)
        dl = jax.grad(lambda c: loss(c[0], c[1], target))(wh)
        rows = [vjp(jnp.eye(2, dtype=wh.dtype)[i])[0] for i in range(2)]  # dE[w], dE[h]
        return vjp(dl)[0], rows, aux

    return jax.jit(value_and_grads)


def score_gradient(scene, friction: Friction, tau=0.1, *, target: Target = EXPERIMENT, seeds=256, seed=0, steps=150):
    """Estimate d(loss of the ensemble-mean crest)/d(coefficients, tau).

    Args:
      scene: the cylinder scene (static), 2D or 3D (the 3D crest width is
        the mean deposit diameter).
      friction: the coefficients (scalars, a :class:`jaxca.Friction`; sigma 0).
      tau: the random decisions' temperature, grain weights (> 0).
      seeds: ensemble size (>= 2, for the leave-one-out baseline).
      steps: fixed horizon of every run (static).

    Returns:
      ``{"grad": {name: value}, "dcrest": {name: [dE[w], dE[h]]}, "width_mm",
      "height_mm", "loss"}``, the crest figures being the ensemble means of
      the stochastic model (derivatives in mm per unit), names those of
      :func:`jaxca.coefficients.flat`.
    """
    if seeds < 2:
        raise ValueError(f"the score-function estimator needs >= 2 seeds, got {seeds}")
    p = resolve_params(scene, stochastic_rule_for(scene), {"friction": friction, "tau": tau}, 1)
    theta = jax.tree.map(lambda v: v[0], p)
    keys = ensemble_keys(seed, seeds)
    g, rows, (W, H) = compiled_estimator(scene, int(steps))(theta, keys, target)
    g, rows = flat(g), [flat(r) for r in rows]
    W, H = float(W), float(H)
    return {"grad": {k: float(v) for k, v in g.items()}, "width_mm": W, "height_mm": H, "loss": loss(W, H, target),
            "dcrest": {k: [float(rows[0][k]), float(rows[1][k])] for k in g}}
