"""The coupled-alternative-path (StochasticAD) gradient of the ensemble-mean crest and its loss.

The model is the score-function estimator's (:mod:`calibrate.estimators.score`):
the exact binary lattice with random friction decisions,
``STOCHASTIC_FRICTION`` in 2D and ``STOCHASTIC_FRICTION3D`` on a 3D scene
(:func:`calibrate.estimators.score.stochastic_rule_for`).  Every step, every
pushed chain's head decides whether its body slides, ``X ~ Bernoulli(p)``
with ``p = sigmoid(z)``, ``z = E / tau`` (:func:`jaxca.rules.friction._random_bodies`),
and ``E`` depends on the friction coefficients theta through the forces of
the current (binary) state.  The estimator follows Arya, Schauer, Schaefer
and Rackauckas, "Automatic differentiation of programs with discrete
randomness" (NeurIPS 2022).

**One decision.**  For ``X ~ Ber(p)``, ``d/dp E f(X) = f(1) - f(0)``.  With
``p' = dp/dtheta`` (partial, on the current state), the decision drawn has
an alternative of weight ``w``:

* ``p' > 0`` and ``X = 0`` (no slide): the alternative is a slide, ``w = p' / (1 - p)``;
* ``p' < 0`` and ``X = 1`` (slide): the alternative is no slide, ``w = -p' / p``;
* otherwise none (``w = 0``).

``w >= 0``, and ``E[w (f(alt) - f(X))] = p' (f(1) - f(0))`` in both cases
(``(1 - p) p' / (1 - p) (f(1) - f(0))``, resp. ``p (-p' / p) (f(0) - f(1))``),
so with the difference taken as alternative minus primal no sign is left
over.

**A run.**  Decisions are sequential; the derivative of ``E f`` at the
horizon is the sum over all decisions ``i`` of a run of
``E[w_i (f(alt_i) - f)]``, ``alt_i`` the run replayed from the same key (the
same random bits, common random numbers) with decision ``i`` alone
inverted and run on to the same horizon (its later decisions redrawn from
their own, unchanged uniforms, which are independent of the inverted one's
uniform: the law of the run given the flip).  One alternative run per
decision is too many; as StochasticAD prunes, one decision ``i*`` is drawn
per run and coefficient with probability ``w_i / S``, ``S = sum_i w_i``
(weighted reservoir sampling along the scan over steps, on a random stream
``fold_in(key, ALT_TAG)`` the CA never reads), and the estimate of one
member is::

    D_theta = S * (f(alt_i*) - f(primal)),   f = (width_mm, height_mm) at ``steps``

(``D = 0`` when ``S = 0``).  Given the primal run it is unbiased for the
sum over decisions, so ``E[D_theta] = dE[f]/dtheta``.  ``dcrest`` is the
mean of ``D`` over the members, its standard error their standard deviation
over ``sqrt(seeds)``.  The loss gradient is the chain rule at the ensemble
means ``W, H``: ``dL/dtheta = dL/dW dW/dtheta + dL/dH dH/dtheta``, per
member with the ensemble's ``dL/dW, dL/dH`` (the sem does not count their
own noise).

**How ``p`` and ``p'`` are read.**  The primal step is run with an all-zero
per-head logit shift ``s`` (the optional ``"z_shift"`` entry of the rule's
params, :meth:`jaxca.rules.friction.FrictionRule._bodies`): ``d logp / d s``
is ``fire - p`` at every chain head (0 elsewhere), and its forward-mode
derivative in theta (``jax.linearize``, one tangent per coefficient) is
``-p'``.  The alternative runs pass the optional ``"flip"`` entry instead: a
one-cell mask at step ``t*`` that inverts that head's decision after the
draw, before its body, the squeeze of opposite trains, the 3D one-axis choice
and the acceptance (a flipped slide may still lose its target).  Without
these entries the rule is ``STOCHASTIC_FRICTION`` bit for bit.

**Unbiased for what.**  For ``dE[crest]/dtheta`` of the random-decision
model *through its sampled decisions*.  The hard thresholds in theta that
are not sampled -- which grains form a pushed chain (the sign of a carry,
so whether a chain and its head exist at all), a body's extent (the hard
comparisons of prefix sums, and the ``E > 0`` choice between the longest
and the shortest end part), the 3D x-or-y choice, the ``mu_grain >=``
contact-mu gate of carried stacks -- move ``E f`` by jumps that this
estimator (like the score-function one) does not see; it is unbiased for
the full derivative only where they do not switch near theta.  For tau,
which enters only the logits, it is unbiased outright.  Measured on
``calibrate.judge.small_scene()`` (60 steps, mu_floor 0.25, tau 0.1, 2048
members): dW/dtau 119 +- 9 mm against 130 +- 2 from CRN central
differences, dW/dmu_grain -42 +- 5 against -35 +- 1, but dW/dmu_floor
-10 +- 3 against -51 +- 1: a twin whose chains and bodies are frozen at the
base mu_floor (only the logit sees the change) differences to -11 +- 1,
and freezing only the membership or only the bodies recovers about half
of the rest each.  So on the floor coefficient most of the model's
derivative lives in the unsampled thresholds.  The uniforms have 16 bits,
so the drawn probability is ``p`` rounded to 1/65536: the estimator
differentiates the continuous ``p``.

**Variance.**  ``S`` is large (hundreds to a thousand on the 2D scenes at
tau 0.1: every fired head whose p falls with mu counts ``(1 - p) |dz/dmu|``
and ``dz/dmu ~ -N / tau``) while most single flips leave the crest as it
was, so ``D`` is heavy-tailed.  On the small scene (80 steps, mu_floor
0.25, tau 0.2) a member's standard deviation was about 3.4 times the
score-function estimator's (with its leave-one-out baseline) for
mu_grain, 1.7 times for tau and about the same for mu_floor.

Shapes and units: ``theta`` scalars (``mu_*`` dimensionless, ``tau`` in
grain weights).  Per member: one primal run, stepped under
``jax.linearize``, and one plain
alternative run per coefficient, vmapped over coefficients and members; no
reverse pass over the steps, so no checkpointing.  ``dcrest`` is in mm per
unit of the coefficient, ``grad`` in loss units per unit.  One compiled
function per ``(scene, steps, names)``; theta and the target are traced (a
new mu or target never recompiles).
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from calibrate.estimators.score import stochastic_rule_for
from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import COEFFICIENTS, Friction, flat, unflat
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.metrics import crest_mm

NAMES = ("mu_grain", "mu_floor")
"""Coefficients differentiated by default (one alternative run per member each)."""

ALT_TAG = 0xFFFFFFFE
"""``fold_in`` data of the estimator's own random stream: neither a step count nor the site bits' tag."""


class Runs(NamedTuple):
    """The traced pieces of one ``(scene, steps, names)``, for :func:`compiled_estimator` and the tests."""

    head_weights: Callable  # (state, key, theta, flip=None) -> (new state, g = fire - p, w (n, *slots))
    primal: Callable  # (key, theta) -> (final occ, S (n,), t* (n,), i* (n,))
    alternative: Callable  # (key, theta, t*, i*) -> final occ of the run with that one decision inverted
    slots: tuple  # (2 * n_axes, *scene.shape): one lattice per slide direction (+x, -x[, +y, -y])


@functools.lru_cache(maxsize=16)
def coupled_runs(scene, steps: int, names: tuple) -> Runs:
    """The three compiled pieces of the estimator for ``(scene, steps, names)`` (:class:`Runs`): one step's head
    weights, the primal run with its sampled decisions, and the alternative run with one decision inverted."""
    step = make_step(scene, stochastic_rule_for(scene), with_aux=True)
    occ0 = jnp.asarray(scene.init)
    slots = (2 * (scene.ndim - 1),) + occ0.shape
    n_cells = math.prod(slots)
    n = len(names)

    def head_weights(state, key, theta, flip=None):
        """One step; ``g = fire - p`` per head (0 elsewhere) and ``w``, each head's alternative weight per name."""
        extra = {} if flip is None else {"flip": flip}

        def logp(shift, th):
            new, aux = step(state, key, {**th, **extra, "z_shift": shift})
            return aux[-1], new

        head_grad = lambda th: jax.grad(logp, has_aux=True)(jnp.zeros(slots, jnp.float32), th)
        g, lin, new = jax.linearize(head_grad, theta, has_aux=True)
        tangents = unflat(theta, {k: jnp.asarray([float(k == m) for m in names], v.dtype)
                                  for k, v in flat(theta).items()})
        dp = -jax.vmap(lin)(tangents)  # dp/dtheta per name, (n, *slots)
        fire = g > 0
        p = jnp.where(fire, 1.0 - g, -g)
        up = ~fire & (dp > 0)  # no slide drawn, p rises: the alternative slides
        down = fire & (dp < 0)  # slide drawn, p falls: the alternative stays
        w = jnp.where(up, dp / jnp.where(up, 1.0 - p, 1.0), 0.0) + jnp.where(down, -dp / jnp.where(down, p, 1.0), 0.0)
        return new, g, w

    def primal(key, theta):
        """The primal run with one decision sampled per name, probability w / S: ``(occ, S, t*, i*)``."""
        rkey = jax.random.fold_in(key, ALT_TAG)

        def body(carry, _):
            state, total, t_pick, i_pick = carry
            new, _, w = head_weights(state, key, theta)
            w = w.reshape(n, n_cells)
            wt = jnp.sum(w, axis=1)
            ks = jax.vmap(lambda j: jax.random.split(jax.random.fold_in(jax.random.fold_in(rkey, state.t), j)))(
                jnp.arange(n))
            pick = jax.vmap(jax.random.categorical)(ks[:, 0], jnp.log(w))
            keep = jax.vmap(jax.random.uniform)(ks[:, 1]) * (total + wt) < wt  # the reservoir: P = wt / (S + wt)
            return (new, total + wt, jnp.where(keep, state.t, t_pick), jnp.where(keep, pick, i_pick)), None

        init = (State(occ0, jnp.int32(0)), jnp.zeros(n), jnp.full(n, -1, jnp.int32), jnp.zeros(n, jnp.int32))
        (final, total, t_pick, i_pick), _ = jax.lax.scan(body, init, None, length=steps)
        return final.occ, total, t_pick, i_pick

    def alternative(key, theta, t_pick, i_pick):
        """The run from the same key with head ``i_pick`` (flat in ``slots``) of step ``t_pick`` inverted (-1: none)."""
        cell = (jnp.arange(n_cells) == i_pick).reshape(slots)

        def body(state, _):
            new, _ = step(state, key, {**theta, "flip": cell & (state.t == t_pick)})
            return new, None

        final, _ = jax.lax.scan(body, State(occ0, jnp.int32(0)), None, length=steps)
        return final.occ

    return Runs(head_weights, primal, alternative, slots)


@functools.lru_cache(maxsize=16)
def compiled_estimator(scene, steps: int, names: tuple):
    """The jitted estimate of :func:`coupled_gradient` for ``(scene, steps, names)``, cached: one compilation
    each, whatever mu, tau and the target (static arguments only; traced ones are its inputs)."""
    runs = coupled_runs(scene, steps, names)
    crest = lambda occ: jnp.stack(crest_mm(occ, scene.ndim)).astype(jnp.float32)

    def member(key, theta):
        occ, total, t_pick, i_pick = runs.primal(key, theta)
        alt = jax.vmap(runs.alternative, in_axes=(None, None, 0, 0))(key, theta, t_pick, i_pick)
        f = crest(occ)
        return f, total[:, None] * (jax.vmap(crest)(alt) - f), total  # (2,), (n, 2), (n,)

    def estimate(theta, keys, target):
        f, d, total = jax.vmap(member, in_axes=(0, None))(keys, theta)  # (B, 2), (B, n, 2), (B, n)
        W, H = jnp.mean(f[:, 0]), jnp.mean(f[:, 1])
        dl = jnp.stack(jax.grad(loss, argnums=(0, 1))(W, H, target))
        g = d @ dl  # per member dL/dtheta, (B, n)
        sem = lambda x: jnp.std(x, axis=0, ddof=1) / jnp.sqrt(x.shape[0])
        return {"width_mm": W, "height_mm": H, "grad": jnp.mean(g, 0), "grad_sem": sem(g), "dcrest": jnp.mean(d, 0),
                "dcrest_sem": sem(d), "weight": jnp.mean(total, 0), "member_crest": f, "member_dcrest": d}

    return jax.jit(estimate)


def coupled_gradient(scene, friction: Friction, tau=0.1, *, target: Target = EXPERIMENT, seeds=64, seed=0, steps=150,
                     names=NAMES):
    """Estimate d(loss of the ensemble-mean crest)/dtheta and dE[crest]/dtheta by coupled alternative paths.

    Args:
      scene: the cylinder scene (static), 2D or 3D (the 3D crest width is
        the mean deposit diameter).
      friction: the coefficients (scalars, a :class:`jaxca.Friction`; sigma 0).
      tau: the random decisions' temperature, grain weights (> 0).
      seeds: ensemble size (>= 2, for the standard errors); member ``i``
        runs on ``ensemble_keys(seed, seeds)[i]``, as :func:`score_gradient`.
      steps: fixed horizon of every run (static).
      names: the coefficients theta (static; one alternative run per member
        each).

    Returns:
      ``{"grad": {name: dL/dtheta}, "grad_sem": {name: ...}, "dcrest":
      {"width_mm": {name: dW/dtheta}, "height_mm": {name: dH/dtheta}},
      "dcrest_sem": (the same shape), "width_mm", "height_mm", "loss",
      "weight": {name: mean S}, "member_crest", "member_dcrest"}``: the
      crest figures (mm) and the loss are the ensemble means of the
      stochastic model at ``steps``, the derivatives ensemble means of the
      per-member estimates (mm, resp. loss units, per unit theta) with
      their standard errors; ``weight`` is the mean total alternative
      weight ``S`` of a run; ``member_crest`` float32 ``(seeds, 2)`` is each
      member's primal (width, height) in mm and ``member_dcrest`` float32
      ``(seeds, len(names), 2)`` its estimate ``D`` (for pooling batches).
    """
    if seeds < 2:
        raise ValueError(f"the coupled estimator needs >= 2 seeds, got {seeds}")
    rule = stochastic_rule_for(scene)
    names = tuple(names)
    known = COEFFICIENTS + ("tau",)
    bad = [k for k in names if k not in known]
    if bad or not names:
        raise ValueError(f"names must be among {known} (the coefficients of {rule.name!r} and tau), got {names}")
    p = resolve_params(scene, rule, {"friction": friction, "tau": tau}, 1)
    theta = jax.tree.map(lambda v: v[0], p)
    r = jax.device_get(compiled_estimator(scene, int(steps), names)(theta, ensemble_keys(seed, seeds), target))
    per = lambda a: {k: float(v) for k, v in zip(names, a)}
    crest = lambda a: {"width_mm": per(a[:, 0]), "height_mm": per(a[:, 1])}
    W, H = float(r["width_mm"]), float(r["height_mm"])
    return {"grad": per(r["grad"]), "grad_sem": per(r["grad_sem"]), "dcrest": crest(r["dcrest"]),
            "dcrest_sem": crest(r["dcrest_sem"]), "width_mm": W, "height_mm": H, "loss": loss(W, H, target),
            "weight": per(r["weight"]), "member_crest": r["member_crest"], "member_dcrest": r["member_dcrest"]}
