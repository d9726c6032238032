"""The soft-probability relaxation of the Section 4 friction rule.

State: occupancy probabilities ``p`` (float ``(nz, nx)``, in [0, 1]).  Every
part of :class:`jaxca.rules.friction.FrictionRule` becomes an expected flux
under the mean-field (independent cells) assumption, and every threshold of
Eq. 1 (H > F = mu N) becomes a sigmoid of temperature ``tau`` (grain
weights)::

    fire = sigmoid((E - tol) / tau)

On binary ``p`` and as ``tau -> 0`` each formula reduces to the exact rule's
deterministic moves (``tests/test_relax_friction.py`` checks one step
against the exact step on random binary configurations without random
ties).  ``docs/relaxation.md`` derives each line; in order:

1. **Gravity** -- :func:`jaxca.twin.gravity.moore_flux` (Table 2 as expected
   fluxes, acceptance shares of the exact priority).
2. **Soft force pass** (:func:`soft_forces`) -- the exact rule's force pass
   (:func:`jaxca.forces.force_layers`, the same code) with the boolean masks
   replaced by probabilities: with ``b`` the blocked
   probability, a grain is at rest with conditional probability
   ``rho = b_B b_DL b_DR`` and lies on B with ``b_B - rho``; loads, pushes
   and capacities are expectations (unconditional, so each carries the
   factor ``p``); the Lindley carries ``c(x) = max(0, m(x) c(x-1) + a(x))``
   pass through a cell with its resting probability ``m = p rho`` (a
   short sequential scan along the row).
3. **Sliding bodies** -- the pushed chain (resting grains with a positive
   push or carry, kept as the exact rule's hard test: the carry depends on
   mu, so this is a step without a gradient) and, along it, the
   Lindley carry ``L`` of ``D + step thrust - C``.  A head ``x`` fires with
   ``sigmoid((L(x) - tol) / tau)``; a grain ``y`` belongs to the body of the
   head ahead of it with ``sigmoid((V(y) + L(y-1)) / tau)``, ``V(y)`` the
   chain's excess from ``y`` to its head less the head's tolerance (exact:
   the longest end part with total excess > tol).  Then (reverse affine
   scans along the row)::

       T(y) = pi(y) beta(y) (acc(y) + T(y+1))

   is the probability that ``y`` slides, ``acc`` the probability that the
   head's target is free (vacant, won by no gravity move; shared 1/2 : 1/2
   with an opposite head, as the random priority shares it) and the body
   survives (no grain squeezed between a rightward and a leftward body).
4. **Carried stacks** -- bottom-up over rows: an idle grain on a sliding
   grain (gated by mu_grain >= the body's contact mu, exactly: a hard step
   in mu that the gradient does not see) is carried
   with probability ``cand(x) ok(x)``, ``ok`` the probability that its run
   ends at a free cell not claimed from the other side.
5. **Commit** -- the source loses exactly what the target gains (mass to
   float rounding).

The step thrust's geometry (the terrace length m of a step edge) is taken
from the rounded state ``p > 1/2`` and not differentiated; it does not
depend on mu.  Solid cells are static; walls get the Janssen term.  Not
relaxed: the lift schedule, glued cells and the tilt test (a clear error).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.forces import PUSH_K, _shift_x, below, contact_mu, force_layers, step_slopes
from jaxca.lattice import neighbour, scan_x
from jaxca.twin.gravity import moore_flux
from jaxca.rules.friction import CARRY_TOL


# ---------------------------------------------------------------- scans
# The two row recursions carry hand-written reverse-mode rules: each adjoint
# is one more sequential walk (the recursion transposed), where autodiff of
# the scan would store and replay every step's residuals.  Their gradients
# equal autodiff's (tests/test_relax_friction.py), ties of the max included.
# (A custom_vjp has no forward mode: differentiate the twin with jax.grad or
# jax.vjp, not jax.jvp or jax.jacfwd.)


def _affine_scan(alpha, beta, reverse):
    def f(y, ab):
        y = ab[0] + ab[1] * y
        return y, y

    return scan_x(f, jnp.zeros_like(alpha[..., 0]), (alpha, beta), reverse)


def _prev(y, reverse):
    """y at the previous cell of the walk (x - 1, or x + 1 walking backwards), 0 before the first."""
    return _shift_x(y, 1 if reverse else -1, 0.0)


def _next(y, reverse):
    return _shift_x(y, -1 if reverse else 1, 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _affine(alpha, beta, reverse=False):
    """y(x) = alpha(x) + beta(x) y(x -/+ 1) along the last axis, y = 0 beyond the ends."""
    return _affine_scan(alpha, beta, reverse)


def _affine_fwd(alpha, beta, reverse):
    y = _affine_scan(alpha, beta, reverse)
    return y, (beta, y)


def _affine_bwd(reverse, res, g):
    beta, y = res
    # lam(x) = g(x) + beta(next x) lam(next x): the same recursion, walked the other way.
    lam = _affine_scan(g, _next(beta, reverse), not reverse)
    return lam, lam * _prev(y, reverse)


_affine.defvjp(_affine_fwd, _affine_bwd)


def _lindley_scan(a, m, with_u=False):
    def f(c, am):
        u = am[1] * c + am[0]
        c = jnp.maximum(0.0, u)
        return c, ((c, u) if with_u else c)

    return scan_x(f, jnp.zeros_like(a[..., 0]), (a, m))


@jax.custom_vjp
def _lindley(a, m):
    """c(x) = max(0, m(x) c(x-1) + a(x)) along the last axis (m >= 0), c(-1) = 0.

    On binary ``m`` (0 resets) it is the exact Lindley recursion of
    :func:`jaxca.forces.lindley`.
    """
    return _lindley_scan(a, m)


def _lindley_fwd(a, m):
    c, u = _lindley_scan(a, m, with_u=True)
    return c, (m, c, u)


def _lindley_bwd(res, g):
    m, c, u = res  # u: the forward pass's own argument of the max, so ties are read exactly
    c_prev = _prev(c, False)
    # d max(0, u) / du: 1 above zero, 0 below, 1/2 at a tie (as jnp.maximum differentiates).
    d = jnp.where(u > 0, 1.0, jnp.where(u == 0, 0.5, 0.0)).astype(c.dtype)
    # Total adjoint of c(x): G(x) = g(x) + m(x+1) d(x+1) G(x+1); then du = d G.
    big_g = _affine_scan(g, _next(m * d, False), True)
    gu = d * big_g
    return gu, gu * c_prev


_lindley.defvjp(_lindley_fwd, _lindley_bwd)


# ---------------------------------------------------------------- forces
def soft_forces(p, solid, mu_grain, mu_floor, mu_wall, k=PUSH_K):
    """Expected loads and forces of a relaxed state (module docstring, part 2).

    :func:`jaxca.forces.force_layers`, the exact rule's force pass, on
    probability masks: the grain mask is ``p``, the blocked mask below is
    ``b = min(p + solid, 1)``, and the carries are this module's Lindley
    walk with pass-through factor :func:`_lindley`.

    Args:
      p: float ``(nz, nx)`` occupancy probabilities.
      solid: bool numpy ``(nz, nx)`` or ``None`` (static).
      mu_grain, mu_floor, mu_wall: traced scalars.

    Returns dict of ``(nz, nx)`` arrays: ``load`` (E[N 1_grain]), ``push``
    (E[D 1_rest]), ``resist`` (E[C 1_rest]), ``carry_right``,
    ``carry_left``, ``rest`` (m = P(resting grain)), ``rho`` (P(rest |
    grain)), ``contact_mu``.  Units: grain weights.
    """
    nz, nx = p.shape
    has_solid = solid is not None and bool(np.any(solid))
    sol = np.zeros((nz, nx), bool) if not has_solid else np.asarray(solid, bool)
    below_b = below(jnp.minimum(p + jnp.asarray(sol, p.dtype), 1.0), 1.0)
    below_solid = below(jnp.asarray(sol), True)
    mu_cell = contact_mu(below_solid, mu_grain, mu_floor, p.dtype)
    f = force_layers(p, below_b, mu_cell, ~below_solid, jnp.asarray(sol) if has_solid else None, mu_wall, k=k,
                     lindley_fn=_lindley, fused=True)
    return {"load": f.load, "push": f.push[0], "resist": f.resist, "carry_right": f.carry[0],
            "carry_left": f.carry[1], "rest": f.at_rest, "rho": f.rho, "contact_mu": mu_cell}


def _step_thrust_rounded(p, solid):
    """W tan(beta) of step-edge grains on the rounded state ``p > 1/2`` (not differentiated)."""
    occ = jax.lax.stop_gradient(p) > 0.5
    blocked = occ if solid is None else occ | jnp.asarray(solid)
    return step_slopes(blocked, below(occ, False), below(blocked, True))[0].astype(p.dtype)


# ---------------------------------------------------------------- bodies
def _bodies(excess, pushed, rest_p, load, tau):
    """Per cell, towards +x: (pi, beta, fire) of the sliding-body model (module docstring, part 3).

    ``pi`` = P(pushed resting grain), ``beta`` = P(in the body of the head
    ahead | pushed), ``fire`` = P(head fires | it is a head).
    """
    a = jnp.where(pushed, excess, 0.0)
    pi = jnp.where(pushed, rest_p, 0.0)
    lind = _lindley(a, pi)
    tol = CARRY_TOL * (1.0 + load)
    fire = jax.nn.sigmoid((lind - tol) / tau)
    # V(y) = a(y) + pi(y+1) V(y+1) - (1 - pi(y+1)) tol(y)
    pi_next = _shift_x(pi, 1, 0.0)
    v = _affine(a - (1.0 - pi_next) * tol, pi_next, reverse=True)
    beta = jax.nn.sigmoid((v + _shift_x(lind, -1, 0.0)) / tau)
    return pi, beta, fire


def relaxed_friction_step(p, params, solid=None, *, k=PUSH_K, step_thrust=True, detach_forces=False):
    """One relaxed step of the friction rule: ``p -> p'`` (mass-exact to rounding).

    Args:
      p: float ``(nz, nx)`` occupancy probabilities (0 on solid cells).
      params: ``mu_grain``, ``mu_floor``, ``mu_wall``, ``tau`` (traced
        scalars; tau in grain weights, > 0).
      solid: bool numpy ``(nz, nx)`` or ``None`` (static).
      detach_forces: static; differentiate the loads and forces only
        through mu, not through the state (the value is unchanged).  This
        cuts the chaotic state-to-decision feedback that makes the full
        pathwise gradient explode over long horizons (docs/relaxation.md).
    """
    mu_g, mu_f, tau = params["mu_grain"], params["mu_floor"], params["tau"]
    mu_w = params.get("mu_wall", mu_f)
    nz, nx = p.shape
    sol = None if solid is None or not np.any(solid) else np.asarray(solid, bool)
    sol_f = jnp.zeros_like(p) if sol is None else jnp.asarray(sol, p.dtype)
    a_down, a_dl, a_dr = moore_flux(p, None if sol is None else jnp.asarray(sol))
    grav_out = a_down + a_dl + a_dr
    grav_in = neighbour(a_down, (1, 0), 0.0) + neighbour(a_dl, (1, 1), 0.0) + neighbour(a_dr, (1, -1), 0.0)
    vac = 1.0 - jnp.minimum(p + sol_f, 1.0)
    free0 = jnp.maximum(vac - grav_in, 0.0)  # vacant and won by no gravity move

    f = soft_forces(jax.lax.stop_gradient(p) if detach_forces else p, sol, mu_g, mu_f, mu_w, k)
    push = f["push"]
    if step_thrust:
        push = push + f["rest"] * _step_thrust_rounded(p, sol)
    excess_r = push - f["resist"]
    excess_l = -push - f["resist"]
    # Pushed chains: a sign test on the (expected) push and carry, as in the exact rule.
    pushed_r = (f["carry_right"] > 0) | (push > 0)
    pushed_l = (f["carry_left"] > 0) | (push < 0)
    flip = lambda a: a[:, ::-1]
    pi_r, beta_r, fire_r = _bodies(excess_r, pushed_r, f["rest"], f["load"], tau)
    pi_l, beta_l, fire_l = (flip(a) for a in _bodies(flip(excess_l), flip(pushed_l), flip(f["rest"]),
                                                      flip(f["load"]), tau))
    rho_r = jnp.where(pushed_r, f["rho"], 0.0)
    rho_l = jnp.where(pushed_l, f["rho"], 0.0)

    # Proposals (before acceptance), for the squeeze test: conditional on the grain being there.
    # Pc(y) = rho(y) beta(y) (fire(y) vac(y+1) + p(y+1) Pc(y+1)).
    def proposing(rho_, beta_, fire_, vac_next, p_next_fn):
        return _affine(rho_ * beta_ * fire_ * vac_next, rho_ * beta_ * p_next_fn, reverse=True)

    pc_r = proposing(rho_r, beta_r, fire_r, _shift_x(vac, 1, 0.0), _shift_x(p, 1, 0.0))
    pc_l = flip(proposing(flip(rho_l), flip(beta_l), flip(fire_l), flip(_shift_x(vac, -1, 0.0)),
                          flip(_shift_x(p, -1, 0.0))))
    squeezed = pc_r * pc_l  # P(in a rightward and a leftward proposing body | grain)
    # Survival of a body: no squeezed grain from its tail to its head (forward scan).
    link_r = pi_r * beta_r
    link_l = pi_l * beta_l

    def survival(sq, link_prev):
        return _affine((1.0 - sq) * (1.0 - link_prev), (1.0 - sq) * link_prev)

    q_r = survival(squeezed, _shift_x(link_r, -1, 0.0))
    q_l = flip(survival(flip(squeezed), flip(_shift_x(link_l, 1, 0.0))))
    # A head's proposal into its target, and the 1/2 share against the opposite head.
    prop_r = pi_r * beta_r * fire_r * q_r  # unconditional, proposes into x+1
    prop_l = pi_l * beta_l * fire_l * q_l  # proposes into x-1
    acc_r = fire_r * q_r * _shift_x(free0, 1, 0.0) * (1.0 - 0.5 * _shift_x(prop_l, 2, 0.0))
    acc_l = fire_l * q_l * _shift_x(free0, -1, 0.0) * (1.0 - 0.5 * _shift_x(prop_r, -2, 0.0))
    # Trains: T(y) = pi beta (acc(y) + T(y+1)).
    t_r = _affine(pi_r * beta_r * acc_r, pi_r * beta_r, reverse=True)
    t_l = flip(_affine(flip(pi_l * beta_l * acc_l), flip(pi_l * beta_l), reverse=True))
    head_in = _shift_x(pi_r * beta_r * acc_r, -1, 0.0) + _shift_x(pi_l * beta_l * acc_l, 1, 0.0)

    # Carried stacks, bottom-up over rows.
    idle = jnp.maximum(p - grav_out - t_r - t_l, 0.0)
    free = jnp.maximum(free0 - head_in, 0.0)
    gate = (mu_g >= f["contact_mu"]).astype(p.dtype)

    def row(carry, x):
        g_r, g_l = carry  # carriable right/left flux of the row below
        idle_, free_, tr, tl, gt, lr, ll = x
        cand_r = idle_ * g_r
        cand_l = idle_ * g_l
        fr_next = _shift_x(free_, 1, 0.0)
        fl_next = _shift_x(free_, -1, 0.0)
        # ok(x) = free(x+1) (1 - cand_l(x+2)) + (1 - pi beta(x)) T(x+1) + cand(x+1) ok(x+1); the factor
        # (1 - pi beta) keeps a cell's inflow within its capacity (it is 1 on binary states).
        ok_r = _affine(fr_next * (1.0 - _shift_x(cand_l, 2, 0.0)) + (1.0 - lr) * _shift_x(tr, 1, 0.0),
                       _shift_x(cand_r, 1, 0.0), reverse=True)
        ok_l = _affine(fl_next * (1.0 - _shift_x(cand_r, -2, 0.0)) + (1.0 - ll) * _shift_x(tl, -1, 0.0),
                       _shift_x(cand_l, -1, 0.0))
        k_r = cand_r * ok_r
        k_l = cand_l * ok_l
        return (tr * gt + k_r, tl * gt + k_l), (k_r, k_l)

    zero = jnp.zeros((nx,), p.dtype)
    _, (k_r, k_l) = jax.lax.scan(row, (zero, zero), (idle, free, t_r, t_l, gate, link_r, link_l))
    right = t_r + k_r
    left = t_l + k_l
    out = grav_out + right + left
    inflow = grav_in + _shift_x(right, -1, 0.0) + _shift_x(left, 1, 0.0)
    return p - out + inflow


def check_relaxable(scene):
    """Raise ``ValueError`` for a scene the relaxation does not cover."""
    if scene.ndim != 2:
        raise ValueError(f"scene {scene.name!r} is {scene.ndim}-D; the relaxation covers 2D scenes only")
    if scene.pipe is not None:
        raise ValueError(f"scene {scene.name!r} has a lift schedule; the relaxation covers static scenes only")
    if scene.glued is not None or scene.tilt:
        raise ValueError(f"scene {scene.name!r} (glued cells or tilt) is not relaxed; use the exact CA")


def relaxed_friction_run(scene, params, steps: int, *, checkpoint: bool = True, p0=None, detach_forces=False):
    """``steps`` relaxed friction steps from the scene's grains (``lax.scan``, checkpointed per step)."""
    check_relaxable(scene)
    solid = scene.solid  # an all-False mask compiles no wall term (see relaxed_friction_step)
    p = jnp.asarray(scene.init, jnp.result_type(params["mu_floor"], jnp.float32)) if p0 is None else p0

    def body(q, _):
        return relaxed_friction_step(q, params, solid, detach_forces=detach_forces), None

    if checkpoint:
        body = jax.checkpoint(body)
    return jax.lax.scan(body, p, None, length=steps)[0]
