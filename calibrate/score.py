"""The score-function (REINFORCE) gradient of the ensemble-mean crest loss.

The lattice stays binary and exact; only the friction decisions are random:
each pushed chain's body slides with probability sigmoid(E / tau)
(:class:`jaxca.rules.friction.StochasticFrictionRule` in 2D, its 3D form
:class:`jaxca.rules.friction3d.StochasticFriction3DRule` on a 3D scene,
where the width is the mean deposit diameter).  For the ensemble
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

from calibrate.targets import EXPERIMENT, Target
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.lattice import CELL_MM
from jaxca.metrics import footprint_extent
from jaxca.rules.friction import STOCHASTIC_FRICTION
from jaxca.rules.friction3d import STOCHASTIC_FRICTION3D


def _crest_cells(occ):
    """(width, height) in cells of one binary lattice, as floats (traceable, no gradient).

    2D ``(nz, nx)``: the footprint's width.  3D ``(nz, nx, ny)``: the mean
    footprint extent over :data:`jaxca.metrics.DIRECTIONS` directions (the
    deposit diameter of :func:`jaxca.metrics.crest3d`).  The height is the
    top grain's layer.
    """
    nz, nx = occ.shape[:2]
    foot = occ[0]
    if occ.ndim == 3:
        width = jnp.mean(footprint_extent(foot, xp=jnp))
    else:
        idx = jnp.arange(nx)
        lo = jnp.min(jnp.where(foot, idx, nx))
        hi = jnp.max(jnp.where(foot, idx, -1))
        width = jnp.where(hi >= lo, hi - lo + 1, 0)
    z = jnp.arange(1, nz + 1).reshape((nz,) + (1,) * (occ.ndim - 1))
    height = jnp.max(jnp.where(occ, z, 0))
    return width.astype(jnp.float32), height.astype(jnp.float32)


def stochastic_rule_for(scene):
    """The stochastic friction rule of the scene's dimension (2D or 3D)."""
    return STOCHASTIC_FRICTION3D if scene.ndim == 3 else STOCHASTIC_FRICTION


@functools.lru_cache(maxsize=16)
def _estimator(scene, steps: int):
    step = make_step(scene, stochastic_rule_for(scene), with_aux=True)
    occ0 = jnp.asarray(scene.init)

    def member(key, theta):
        @jax.checkpoint
        def body(state, _):
            new, aux = step(state, key, theta)
            return new, aux[-1]

        final, logps = jax.lax.scan(body, State(occ0, jnp.int32(0)), None, length=steps)
        w, h = _crest_cells(final.occ)
        return w * CELL_MM, h * CELL_MM, jnp.sum(logps)

    def surrogate(theta, keys, tw, th, ww, wh):
        w, h, lp = jax.vmap(member, in_axes=(0, None))(keys, theta)
        n = w.shape[0]
        bw = (jnp.sum(w) - w) / (n - 1)
        bh = (jnp.sum(h) - h) / (n - 1)
        sw = jax.lax.stop_gradient(w - bw) * lp  # per-member score terms
        sh = jax.lax.stop_gradient(h - bh) * lp
        W, H = jnp.mean(w), jnp.mean(h)
        dl_dw = 2 * ww * (W - tw) / tw**2
        dl_dh = 2 * wh * (H - th) / th**2
        per_member = dl_dw * sw + dl_dh * sh
        return jnp.mean(per_member), (W, H, w, h)

    def value_and_grads(theta, keys, tw, th, ww, wh):
        # Gradient of the mean surrogate.
        (_, aux), g = jax.value_and_grad(surrogate, has_aux=True)(theta, keys, tw, th, ww, wh)
        return g, aux

    return jax.jit(value_and_grads)


def score_gradient(scene, params: dict, *, target: Target = EXPERIMENT, seeds=256, seed=0, steps=150):
    """Estimate d(loss of the ensemble-mean crest)/d(params).

    Args:
      scene: the cylinder scene (static), 2D or 3D (the 3D crest width is
        the mean deposit diameter).
      params: ``mu_grain``, ``mu_floor``, ``mu_wall``, ``tau`` (scalars).
      seeds: ensemble size (>= 2, for the leave-one-out baseline).
      steps: fixed horizon of every run (static).

    Returns:
      ``{"grad": {name: value}, "width_mm", "height_mm", "loss"}``, the
      crest figures being the ensemble means of the stochastic model.
    """
    if seeds < 2:
        raise ValueError(f"the score-function estimator needs >= 2 seeds, got {seeds}")
    p = resolve_params(scene, stochastic_rule_for(scene), params, 1)
    theta = {k: v[0] for k, v in p.items()}
    keys = ensemble_keys(seed, seeds)
    g, (W, H, _, _) = _estimator(scene, int(steps))(
        theta, keys, target.width_mm, target.height_mm, target.width_weight, target.height_weight)
    W, H = float(W), float(H)
    loss = target.width_weight * ((W - target.width_mm) / target.width_mm) ** 2 \
        + target.height_weight * ((H - target.height_mm) / target.height_mm) ** 2
    return {"grad": {k: float(v) for k, v in g.items()}, "width_mm": W, "height_mm": H, "loss": loss}
