"""The score-function gradient of the *quenched* disordered CA: the exact rule, its own disorder as the noise.

The model is the exact disordered friction rule
(:data:`jaxca.rules.FRICTION_DISORDER`, ``FRICTION3D_DISORDER`` and their
dynamic forms, :func:`jaxca.rules.threshold_rule`), the one the gradient
check's reference differentiates: each site's contact coefficient is
``mu_c f_i``, ``f_i = exp(sigma xi_i - sigma^2 / 2)`` with ``xi_i`` a
standard normal fixed per member for the whole run
(:func:`jaxca.rules.friction.disorder_normal`).  Nothing of the rule is
smoothed or redrawn.

**The identity.**  ``log(mu_c f_i) = log mu_c - sigma^2 / 2 + sigma xi_i``,
so scaling the coefficient a site reads by ``lambda`` is the same as
shifting its ``xi_i`` by ``log(lambda) / sigma``.  For a standard normal,
``d/d delta E[q(xi + delta)] = E[q(xi) xi]``; per site, therefore::

    d E[q] / d log(lambda_i) = E[(q - b) xi_i] / sigma

with ``lambda_i`` a scaling of every coefficient site i's tests read, at
every step of the run, and ``b`` any baseline that does not depend on that
member's ``xi`` (here leave-one-out: the mean of the other members).

**Which sites.**  Only sites whose factor the run *read* enter the sum.  A
site's factor is read at a step where its contact mu entered a threshold
test (:meth:`jaxca.rules.friction.FrictionRule.site_reads`): the site holds
a resting grain (its ``C = mu f N`` enters the Lindley carries, the pushed
chains and the body test ``sum (D - C) > tol``, the wall's normal force,
the 3D x-or-y choice) or a candidate of the carried-stack gate (its
``mu f`` is compared with the body's).  Everywhere else ``mu f`` meets a
zero load or a mask.  On the event that site j is never read, the run and
that event are functions of the other sites' ``xi`` alone, so ``E[q xi_j
1{j not read}] = E[q 1{j not read}] E[xi_j] = 0``: dropping the sites not
read leaves the estimate unbiased and removes their variance.

**Which directions.**  One factor scales every factor-scaled coefficient a
site reads: the base contact's ``mu_grain`` (a grain below) or
``mu_floor`` (a solid or the floor below), static or, with dynamic
friction, ``_dynamic`` where the grain is in motion.  ``mu_wall`` is not
scaled by the factor (the wall is one surface), so the score never moves
it: every direction below holds it.  A set ``S`` of coefficients is
*scoreable on a run* when no read site read both a coefficient in ``S``
and one outside it; then shifting the ``xi`` of the sites that read ``S``
scales exactly the coefficients in ``S``, and::

    d E[q] / d log(lambda_S) = E[(q - b) sum_{i read, reads(i) in S} xi_i] / sigma

(``d E[q] / d mu_c`` is that over ``mu_c`` for a single coefficient).  A
site's base contact is fixed by the geometry below it, which changes only
where solids move (the lifted pipe), so on the static rule ``{mu_grain}``
and ``{mu_floor}`` are each scoreable (layer 0 and cells above solids read
``mu_floor``, all others ``mu_grain``).  With dynamic friction a grain that
was tested both at rest and in motion read both ``mu_grain`` and
``mu_grain_dynamic`` through one factor: only the pairs ``{mu_grain,
mu_grain_dynamic}`` and ``{mu_floor, mu_floor_dynamic}``, scaled together,
are scoreable, not a dynamic coefficient with its static one held.  The
estimator counts, per direction, the *mixed* sites (read a coefficient of
``S`` and one outside); it sums the sites whose reads lie inside ``S``,
and where mixed sites exist the estimate is not the derivative (it misses
their share): ``mixed_fraction`` says how often.

Runs have a fixed horizon ``steps`` (static) and are vmapped over seeds;
nothing is differentiated, so each member is a forward run that ORs the
read masks over the steps.  The coefficients and sigma are traced: one
compilation per (scene, steps, rule).  The loss gradient is the chain rule
``dL/dtheta = dL/dW dW/dtheta + dL/dH dH/dtheta`` at the ensemble means.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import Friction
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.engine.settle import quiet_steps
from jaxca.engine.step import site_bits
from jaxca.metrics import crest_mm
from jaxca.rules import threshold_rule
from jaxca.rules.friction import disorder_normal

STATIC_DIRECTIONS = {"mu_grain": ("mu_grain",), "mu_floor": ("mu_floor",)}
"""The directions of the static disordered rule: each coefficient alone (scoreable where solids do not move)."""
DYNAMIC_DIRECTIONS = {"grain_contact": ("mu_grain", "mu_grain_dynamic"),
                      "floor_contact": ("mu_floor", "mu_floor_dynamic"),
                      **{n: (n,) for n in ("mu_grain", "mu_floor", "mu_grain_dynamic", "mu_floor_dynamic")}}
"""The directions of the rule with dynamic friction: a contact's pair scaled together (scoreable), and each
coefficient alone (not scoreable where a site read both of its contact's pair: ``mixed_fraction``)."""


def directions(dynamic: bool) -> dict:
    """``{name: coefficients scaled together}`` of the static or the dynamic rule."""
    return DYNAMIC_DIRECTIONS if dynamic else STATIC_DIRECTIONS


@functools.lru_cache(maxsize=16)
def compiled_members(scene, steps: int, dynamic: bool = False):
    """The jitted per-member run of :func:`quenched_score_gradient` for ``(scene, steps, dynamic)``, cached.

    ``run(keys, params) -> dict`` of per-member arrays: ``width``, ``height``
    (mm), ``score`` ``(seeds, D)`` (``sum xi_i`` over the read sites whose
    reads lie in each direction, in :func:`directions` order), ``mixed``
    ``(seeds, D)`` (mixed sites per direction), ``read`` (sites read) and
    ``settled`` (the last ``quiet_steps`` steps moved nothing and the solid
    geometry was final).
    """
    rule = threshold_rule(scene.ndim, True, dynamic)
    step = make_step(scene, rule, with_reads=True)
    dirs = directions(dynamic)
    classes = tuple(dict.fromkeys(c for cs in dirs.values() for c in cs))
    occ0 = jnp.asarray(scene.init)
    quiet = quiet_steps(rule)
    done = scene.schedule_done()

    def member(key, params):
        state = State(occ0, jnp.int32(0), jnp.zeros_like(occ0) if rule.tracks_motion else None)
        read0 = jnp.zeros((len(classes),) + occ0.shape, bool)

        def body(carry, _):
            st, read, still = carry
            new, reads = step(st, key, params)
            read = read | jnp.stack([reads[c] for c in classes])
            still = jnp.where(jnp.any(new.occ != st.occ), 0, still + 1)
            return (new, read, still), None

        (final, read, still), _ = jax.lax.scan(body, (state, read0, jnp.int32(0)), None, length=steps)
        xi = disorder_normal(site_bits(key, occ0.shape))
        any_read = jnp.any(read, axis=0)
        score, mixed = [], []
        for cs in dirs.values():
            inside = functools.reduce(jnp.logical_or, [read[classes.index(c)] for c in cs])
            outside = functools.reduce(jnp.logical_or, [read[i] for i, c in enumerate(classes) if c not in cs],
                                       jnp.zeros_like(any_read))
            score.append(jnp.sum(jnp.where(inside & ~outside, xi, 0.0)))
            mixed.append(jnp.sum(inside & outside))
        w, h = crest_mm(final.occ, scene.ndim)
        settled = still >= quiet
        if done is not None:
            settled = settled & done(final.t - quiet, params)
        return {"width": w.astype(jnp.float32), "height": h.astype(jnp.float32), "score": jnp.stack(score),
                "mixed": jnp.stack(mixed), "read": jnp.sum(any_read), "settled": settled}

    return jax.jit(jax.vmap(member, in_axes=(0, None)))


def _loo(q):
    """``q - b`` with ``b`` the leave-one-out mean: ``n / (n - 1) (q - mean(q))``."""
    n = q.shape[0]
    return (q - q.mean()) * n / (n - 1)


def estimate(members, friction: Friction, dynamic: bool, target: Target = EXPERIMENT):
    """The estimate from per-member runs (:func:`compiled_members`' dict): see :func:`quenched_score_gradient`."""
    m = {k: np.asarray(v, np.float64) for k, v in members.items()}
    n = m["width"].shape[0]
    sigma = float(np.asarray(friction.sigma))
    full = friction.resolved()
    W, H = float(m["width"].mean()), float(m["height"].mean())
    dl = np.asarray(jax.grad(lambda c: loss(c[0], c[1], target))(jnp.array([W, H], jnp.float32)), np.float64)
    out = {"dcrest": {}, "dcrest_sem": {}, "grad": {}, "grad_sem": {}, "mixed_fraction": {}, "exact": {}}
    for d, (name, cs) in enumerate(directions(dynamic).items()):
        # per unit mu for one coefficient, per unit log(lambda) for a pair scaled together
        scale = sigma * (float(np.asarray(getattr(full, cs[0]))) if len(cs) == 1 else 1.0)
        per = [_loo(m[q]) * m["score"][:, d] / scale for q in ("width", "height")]
        g = dl[0] * per[0] + dl[1] * per[1]
        out["dcrest"][name] = [float(p.mean()) for p in per]
        out["dcrest_sem"][name] = [float(p.std(ddof=1) / np.sqrt(n)) for p in per]
        out["grad"][name] = float(g.mean())
        out["grad_sem"][name] = float(g.std(ddof=1) / np.sqrt(n))
        frac = float(np.mean(m["mixed"][:, d] > 0))
        out["mixed_fraction"][name] = frac
        out["exact"][name] = frac == 0.0
    out.update(width_mm=W, height_mm=H, loss=float(loss(W, H, target)), seeds=n,
               settled_fraction=float(m["settled"].mean()), read_sites=float(m["read"].mean()))
    return out


def quenched_score_gradient(scene, friction: Friction, *, target: Target = EXPERIMENT, seeds=256, seed=0,
                            steps=300):
    """Estimate d E[crest] / d theta and d(loss)/d theta on the exact disordered CA (module docstring).

    Args:
      scene: 2D or 3D scene (static; the 3D width is the mean deposit diameter).
      friction: the coefficients, a :class:`jaxca.Friction` of scalars with
        ``sigma > 0``; given dynamic coefficients run the rule with dynamic
        friction (and its directions, :data:`DYNAMIC_DIRECTIONS`).
      seeds: ensemble size (>= 2, for the leave-one-out baseline); member i
        uses ``fold_in(key(seed), i)``, the keys of :func:`calibrate.judge.crest_at`.
      steps: fixed horizon of every run (static); ``settled_fraction`` says
        how many members were at rest by then.

    Returns:
      ``{"dcrest": {direction: [dE[w], dE[h]]}, "dcrest_sem": {...},
      "grad": {direction: dL}, "grad_sem", "mixed_fraction", "exact"
      (no mixed site in any member), "width_mm", "height_mm", "loss",
      "seeds", "settled_fraction", "read_sites"}``; a single coefficient's
      derivatives are per unit mu, a pair's per unit log of its common scale.
    """
    if seeds < 2:
        raise ValueError(f"the score-function estimator needs >= 2 seeds, got {seeds}")
    if not isinstance(friction, Friction) or friction.size() is not None:
        raise ValueError("friction must be one jaxca.Friction of scalars")
    if not float(np.asarray(friction.sigma)) > 0:
        raise ValueError("the quenched score needs friction disorder: sigma > 0 (its xi are the noise)")
    dynamic = friction.dynamic
    full = friction.resolved()
    zero = [c for cs in directions(dynamic).values() if len(cs) == 1 for c in cs
            if not float(np.asarray(getattr(full, c))) > 0]
    if zero:
        raise ValueError(f"the quenched score scales a coefficient: {zero[0]} = 0 cannot be scaled (its derivative"
                         " is not a score there); use a finite difference")
    rule = threshold_rule(scene.ndim, True, dynamic)
    p = resolve_params(scene, rule, {"friction": friction}, 1)
    params = jax.tree.map(lambda v: v[0], p)
    members = compiled_members(scene, int(steps), dynamic)(ensemble_keys(seed, seeds), params)
    return estimate(members, friction, dynamic, target)
