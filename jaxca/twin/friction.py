"""The soft-probability relaxation of the Section 4 friction rule.

State: occupancy probabilities ``p`` (float ``(nz, nx)``, or ``(nz, nx, ny)``
on the cubic lattice; in [0, 1]).  Every
part of :class:`jaxca.rules.friction.FrictionRule` becomes an expected flux
under the mean-field (independent cells) assumption, and every threshold of
Eq. 1 (H > F = mu N) becomes a sigmoid of temperature ``tau`` (grain
weights)::

    fire = sigmoid((E - tol) / tau)

or, for the disordered rule (``disordered=True``, ``Friction.sigma``
instead of tau), the probability that the disordered threshold is
exceeded (:func:`exceed_prob`, docs/relaxation.md section 10), so the
temperature follows from sigma.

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
   in mu that the gradient does not see; with disorder the probability
   :func:`gate_prob` that one site's draw beats the other's) is carried
   with probability ``cand(x) ok(x)``, ``ok`` the probability that its run
   ends at a free cell not claimed from the other side.
5. **Commit** -- the source loses exactly what the target gains (mass to
   float rounding).

The step thrust's geometry (the terrace length m of a step edge) is taken
from the rounded state ``p > 1/2`` and not differentiated; it does not
depend on mu.  In 2D the side cells' test is rounded too; on the cubic
lattice it is resolved over the side cells' states (:func:`_side_mixture`),
so a peak of a mirror-symmetric state is pushed towards each side.  Solid
cells are static; walls get the Janssen term.  Not relaxed: the lift
schedule, glued cells and the tilt test (a clear error).

**The cubic lattice** (``p`` of shape ``(nz, nx, ny)``, axes z, x, y): the
same parts over the two horizontal axes and the four slide directions, the
3D Moore rule's fluxes (:func:`jaxca.twin.gravity.moore3d_flux`), the exact
rule's one-direction step as a probability split and an exclusivity guard
(:func:`_relaxed_friction_step3d`, docs/relaxation.md section 11); the soft
crest is :func:`jaxca.twin.gravity.soft_crest3d_mm`.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.forces import PUSH_K, below, contact_mu, directions, force_layers, offset, step_slopes, terraces
from jaxca.lattice import line_unview, line_view, neighbour, scan_x, shift_x
from jaxca.twin.gravity import moore3d_flux, moore3d_inflow, moore_flux, uniform_share
from jaxca.rules.friction import CARRY_TOL


# ---------------------------------------------------------------- scans
# The two row recursions carry hand-written reverse-mode rules: each adjoint
# is one more sequential walk (the recursion transposed), where autodiff of
# the scan would store and replay every step's residuals.  Their gradients
# equal autodiff's (tests/test_relax_friction.py), ties of the max included.
# (A custom_vjp has no forward mode: differentiate the twin with jax.grad or
# jax.vjp, not jax.jvp or jax.jacfwd.)


def affine_walk_scan(alpha, beta, reverse=False):
    """:func:`affine_walk`'s values by a plain ``lax.scan``, differentiated by autodiff (forward mode too)."""
    def f(y, ab):
        y = ab[0] + ab[1] * y
        return y, y

    return scan_x(f, jnp.zeros_like(alpha[..., 0]), (alpha, beta), reverse)


def _prev(y, reverse):
    """y at the previous cell of the walk (x - 1, or x + 1 walking backwards), 0 before the first."""
    return shift_x(y, 1 if reverse else -1, 0.0)


def _next(y, reverse):
    return shift_x(y, -1 if reverse else 1, 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def affine_walk(alpha, beta, reverse=False):
    """y(x) = alpha(x) + beta(x) y(x -/+ 1) along the last axis, y = 0 beyond the ends (towards -x if ``reverse``).

    ``alpha``, ``beta``: float ``(..., n)``, leading axes batch axes (the
    line views); returns ``y`` of that shape.  Its reverse-mode rule is
    hand-written (one more walk, the other way); ``reverse`` is static.
    """
    return affine_walk_scan(alpha, beta, reverse)


def _affine_fwd(alpha, beta, reverse):
    y = affine_walk_scan(alpha, beta, reverse)
    return y, (beta, y)


def _affine_bwd(reverse, res, g):
    beta, y = res
    # lam(x) = g(x) + beta(next x) lam(next x): the same recursion, walked the other way.
    lam = affine_walk_scan(g, _next(beta, reverse), not reverse)
    return lam, lam * _prev(y, reverse)


affine_walk.defvjp(_affine_fwd, _affine_bwd)


def lindley_walk_scan(a, m, with_u=False):
    """:func:`lindley_walk`'s values by a plain ``lax.scan``, differentiated by autodiff (forward mode too).

    ``with_u``: also return the argument ``u`` of each cell's max (the
    residual the hand-written reverse rule reads).
    """
    def f(c, am):
        u = am[1] * c + am[0]
        c = jnp.maximum(0.0, u)
        return c, ((c, u) if with_u else c)

    return scan_x(f, jnp.zeros_like(a[..., 0]), (a, m))


@jax.custom_vjp
def lindley_walk(a, m):
    """c(x) = max(0, m(x) c(x-1) + a(x)) along the last axis (m >= 0), c(-1) = 0: the twin's Lindley carry.

    ``a``, ``m``: float ``(..., n)``, leading axes batch axes; returns ``c``
    of that shape.  The carry passes through a cell with its factor ``m``
    (the resting probability); on binary ``m`` (0 resets) it is the exact
    Lindley recursion of :func:`jaxca.forces.lindley`.  Its reverse-mode
    rule is hand-written (one affine walk backwards).
    """
    return lindley_walk_scan(a, m)


def _lindley_fwd(a, m):
    c, u = lindley_walk_scan(a, m, with_u=True)
    return c, (m, c, u)


def _lindley_bwd(res, g):
    m, c, u = res  # u: the forward pass's own argument of the max, so ties are read exactly
    c_prev = _prev(c, False)
    # d max(0, u) / du: 1 above zero, 0 below, 1/2 at a tie (as jnp.maximum differentiates).
    d = jnp.where(u > 0, 1.0, jnp.where(u == 0, 0.5, 0.0)).astype(c.dtype)
    # Total adjoint of c(x): G(x) = g(x) + m(x+1) d(x+1) G(x+1); then du = d G.
    big_g = affine_walk_scan(g, _next(m * d, False), True)
    gu = d * big_g
    return gu, gu * c_prev


lindley_walk.defvjp(_lindley_fwd, _lindley_bwd)


# ---------------------------------------------------------------- forces
def soft_forces(p, solid, mu_grain, mu_floor, mu_wall, k=PUSH_K):
    """Expected loads and forces of a relaxed state (module docstring, part 2).

    :func:`jaxca.forces.force_layers`, the exact rule's force pass, on
    probability masks: the grain mask is ``p``, the blocked mask below is
    ``b = min(p + solid, 1)``, and the carries are this module's Lindley
    walk with pass-through factor :func:`lindley_walk`.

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
                     lindley_fn=lindley_walk, fused=True)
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
    lind = lindley_walk(a, pi)
    tol = CARRY_TOL * (1.0 + load)
    fire = jax.nn.sigmoid((lind - tol) / tau)
    # V(y) = a(y) + pi(y+1) V(y+1) - (1 - pi(y+1)) tol(y)
    pi_next = shift_x(pi, 1, 0.0)
    v = affine_walk(a - (1.0 - pi_next) * tol, pi_next, reverse=True)
    beta = jax.nn.sigmoid((v + shift_x(lind, -1, 0.0)) / tau)
    return pi, beta, fire


# ---------------------------------------------------------------- disorder (docs/relaxation.md section 10)
SIGMA_MIN = 1e-12
"""A disorder width below this is the hard gate of :func:`gate_prob` (finite derivatives in float32)."""

M_MIN = 1e-6
"""A body whose mean resist is below this many grain weights is frictionless: the hard test ``e > 0``
(keeps ``e / M`` and its derivative finite in float32)."""


def exceed_prob(e, m, q, sigma):
    """P(sum_i f_i c_i < M + e): a body's friction sum beaten by its push, under quenched disorder.

    The body's mean resist is ``M = sum c_i`` and its excess ``e = sum (D_i
    - c_i) - tol`` (so the push less the tolerance is ``M + e``); each site's
    factor ``f_i`` is the exact rule's mean-1 log-normal of width ``sigma``
    (:func:`jaxca.rules.friction.disorder_factor`), independent across sites,
    so the sum has mean ``M`` and variance ``expm1(sigma^2) Q``, ``Q = sum
    c_i^2``.  The sum is taken as log-normal with those two moments
    (Fenton-Wilkinson): with ``s^2 = log1p(expm1(sigma^2) Q / M^2)``::

        P = Phi((log1p(e / M) + s^2 / 2) / s)

    exact for a body of one grain (``s = sigma``), and 0 when the push does
    not exceed the tolerance (``M + e <= 0``).  ``M < M_MIN`` (no friction)
    and ``s = 0`` (sigma 0) give the hard test ``e > 0``.  Every branch is
    guarded with the double-where trick: finite values and gradients for
    every input.  Arrays of one shape (grain weights), ``sigma`` a scalar.
    """
    hard = (e > 0).astype(e.dtype)
    has_m = m > M_MIN
    m_safe = jnp.where(has_m, m, 1.0)
    rel = jnp.where(has_m, e / m_safe, 0.0)
    # Q / M^2 <= 1 for non-negative resists (clipped: the mean-field sums need not keep it exactly).
    ratio = jnp.clip(jnp.where(has_m, q / (m_safe * m_safe), 0.0), 0.0, 1.0)
    s2 = jnp.log1p(jnp.expm1(sigma * sigma) * ratio)
    soft = has_m & (s2 > 0)
    soft_ok = soft & (rel > -1.0)
    s_safe = jnp.sqrt(jnp.where(soft_ok, s2, 1.0))
    z = (jnp.log1p(jnp.where(soft_ok, rel, 0.0)) + 0.5 * s2) / s_safe
    prob = jax.scipy.special.ndtr(jnp.where(soft_ok, z, 0.0))
    return jnp.where(soft_ok, prob, jnp.where(soft, 0.0, hard))


def gate_prob(mu_g, contact, sigma):
    """P(mu_g f_1 >= contact f_2): the carried-stack gate under disorder (two independent site factors).

    ``ln f_1 - ln f_2 ~ N(0, 2 sigma^2)``, so ``P = Phi(ln(mu_g / contact) /
    (sigma sqrt 2))``: 1/2 on a grain-on-grain body, where the exact rule
    compares two sites' draws of the same mu.  At sigma 0 the hard gate
    ``mu_g >= contact`` (also below ``SIGMA_MIN``); a zero contact mu always passes.
    """
    hard = (mu_g >= contact).astype(contact.dtype)
    # sigma below SIGMA_MIN is the hard gate: sigma^2 would underflow and the derivative in sigma overflow.
    ok = (contact > 0) & (mu_g > 0) & (sigma > SIGMA_MIN)
    sig = jnp.where(sigma > 0, sigma, 1.0)
    r = jnp.log(jnp.where(ok, mu_g, 1.0)) - jnp.log(jnp.where(ok, contact, 1.0))
    return jnp.where(ok, jax.scipy.special.ndtr(r / (sig * np.sqrt(2.0))), hard)


def _bodies_disordered(excess, resist, pushed, rest_p, load, sigma):
    """:func:`_bodies` with the slide test of Eq. 1 under quenched disorder: ``(pi, beta, fire)``.

    The body's excess and its resist moments ``M``, ``Q`` are carried along
    the same Lindley walk (they restart where the carry does); a head fires
    with :func:`exceed_prob` of its best body (itself plus the carried end
    part before it), and a grain belongs to the body with the probability
    that the end part from it (plus the best part before it) beats its
    friction.  ``docs/relaxation.md`` section 10.
    """
    a = jnp.where(pushed, excess, 0.0)
    c = jnp.where(pushed, resist, 0.0)
    pi = jnp.where(pushed, rest_p, 0.0)
    lind = lindley_walk(a, pi)
    tol = CARRY_TOL * (1.0 + load)
    # Moments of the carried end part: restart where the carry is 0 (a step: no gradient through the kink).
    g = jax.lax.stop_gradient((lind > 0).astype(a.dtype))
    m_c = affine_walk(g * c, g * pi)
    q_c = affine_walk(g * c * c, g * pi)
    prev = lambda y: shift_x(y, -1, 0.0)
    u = pi * prev(lind) + a  # the head's own excess plus the carried part (not clamped at 0)
    fire = exceed_prob(u - tol, pi * prev(m_c) + c, pi * prev(q_c) + c * c, sigma)
    pi_next = shift_x(pi, 1, 0.0)
    v = affine_walk(a - (1.0 - pi_next) * tol, pi_next, reverse=True)
    m_v = affine_walk(c, pi_next, reverse=True)
    q_v = affine_walk(c * c, pi_next, reverse=True)
    beta = exceed_prob(v + prev(lind), m_v + prev(m_c), q_v + prev(q_c), sigma)
    return pi, beta, fire


def _temperature(friction, tau, disordered):
    """The width of every relaxed test: ``friction.sigma`` for the disordered twin, else ``tau`` (one required).

    The twin has static friction only: a :class:`jaxca.Friction` with dynamic coefficients is refused."""
    if friction.dynamic:
        raise ValueError("the twin has static friction only; give no mu_*_dynamic (the exact CA has dynamic friction:"
                         " jaxca.rules.with_dynamic)")
    if disordered:
        if tau is not None:
            raise ValueError("the disordered twin's temperature is friction.sigma; give no tau")
        return friction.sigma
    if tau is None:
        raise ValueError("the relaxed friction step needs a temperature tau (or disordered=True and friction.sigma)")
    return tau


def relaxed_friction_step(p, friction, solid=None, *, tau=None, k=PUSH_K, step_thrust=True, detach_forces=False,
                          disordered=False):
    """One relaxed step of the friction rule: ``p -> p'`` (mass-exact to rounding).

    Args:
      p: float ``(nz, nx)`` occupancy probabilities (0 on solid cells).
      friction: a :class:`jaxca.Friction` of traced scalars (``sigma`` read
        only with ``disordered``).
      tau: the temperature of every relaxed test, grain weights, > 0
        (traced scalar; not with ``disordered``).
      disordered: static; the twin of the disordered rule
        (:data:`jaxca.rules.FRICTION_DISORDER`): every slide test and the
        carried-stack gate become the probability that the disordered
        threshold is exceeded (:func:`exceed_prob`, :func:`gate_prob`), so
        the temperature follows from ``friction.sigma`` and there is no ``tau``.
      solid: bool numpy ``(nz, nx)`` or ``None`` (static).
      detach_forces: static; differentiate the loads and forces only
        through mu, not through the state (the value is unchanged).  This
        cuts the chaotic state-to-decision feedback that makes the full
        pathwise gradient explode over long horizons (docs/relaxation.md).

    A 3D state ``(nz, nx, ny)`` (axes z, x, y; solid of that shape) runs the
    twin of :data:`jaxca.rules.FRICTION3D` (or ``FRICTION3D_DISORDER``):
    :func:`_relaxed_friction_step3d`, whose docstring lists what it
    approximates beyond the 2D twin.
    """
    if p.ndim == 3:
        return _relaxed_friction_step3d(p, friction, solid, tau=tau, k=k, step_thrust=step_thrust,
                                        detach_forces=detach_forces, disordered=disordered)
    mu_g, mu_f, mu_w = friction.mu_grain, friction.mu_floor, friction.mu_wall
    temp = _temperature(friction, tau, disordered)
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
    if disordered:
        bodies = lambda ex, res, pu, rest, load: _bodies_disordered(ex, res, pu, rest, load, temp)
    else:
        bodies = lambda ex, res, pu, rest, load: _bodies(ex, pu, rest, load, temp)
    pi_r, beta_r, fire_r = bodies(excess_r, f["resist"], pushed_r, f["rest"], f["load"])
    pi_l, beta_l, fire_l = (flip(a) for a in bodies(flip(excess_l), flip(f["resist"]), flip(pushed_l), flip(f["rest"]),
                                                     flip(f["load"])))
    rho_r = jnp.where(pushed_r, f["rho"], 0.0)
    rho_l = jnp.where(pushed_l, f["rho"], 0.0)

    # Proposals (before acceptance), for the squeeze test: conditional on the grain being there.
    # Pc(y) = rho(y) beta(y) (fire(y) vac(y+1) + p(y+1) Pc(y+1)).
    def proposing(rho_, beta_, fire_, vac_next, p_next_fn):
        return affine_walk(rho_ * beta_ * fire_ * vac_next, rho_ * beta_ * p_next_fn, reverse=True)

    pc_r = proposing(rho_r, beta_r, fire_r, shift_x(vac, 1, 0.0), shift_x(p, 1, 0.0))
    pc_l = flip(proposing(flip(rho_l), flip(beta_l), flip(fire_l), flip(shift_x(vac, -1, 0.0)),
                          flip(shift_x(p, -1, 0.0))))
    squeezed = pc_r * pc_l  # P(in a rightward and a leftward proposing body | grain)
    # Survival of a body: no squeezed grain from its tail to its head (forward scan).
    link_r = pi_r * beta_r
    link_l = pi_l * beta_l

    def survival(sq, link_prev):
        return affine_walk((1.0 - sq) * (1.0 - link_prev), (1.0 - sq) * link_prev)

    q_r = survival(squeezed, shift_x(link_r, -1, 0.0))
    q_l = flip(survival(flip(squeezed), flip(shift_x(link_l, 1, 0.0))))
    # A head's proposal into its target, and the 1/2 share against the opposite head.
    prop_r = pi_r * beta_r * fire_r * q_r  # unconditional, proposes into x+1
    prop_l = pi_l * beta_l * fire_l * q_l  # proposes into x-1
    acc_r = fire_r * q_r * shift_x(free0, 1, 0.0) * (1.0 - 0.5 * shift_x(prop_l, 2, 0.0))
    acc_l = fire_l * q_l * shift_x(free0, -1, 0.0) * (1.0 - 0.5 * shift_x(prop_r, -2, 0.0))
    # Trains: T(y) = pi beta (acc(y) + T(y+1)).
    t_r = affine_walk(pi_r * beta_r * acc_r, pi_r * beta_r, reverse=True)
    t_l = flip(affine_walk(flip(pi_l * beta_l * acc_l), flip(pi_l * beta_l), reverse=True))
    head_in = shift_x(pi_r * beta_r * acc_r, -1, 0.0) + shift_x(pi_l * beta_l * acc_l, 1, 0.0)

    # Carried stacks, bottom-up over rows.
    idle = jnp.maximum(p - grav_out - t_r - t_l, 0.0)
    free = jnp.maximum(free0 - head_in, 0.0)
    gate = gate_prob(mu_g, f["contact_mu"], temp) if disordered else (mu_g >= f["contact_mu"]).astype(p.dtype)

    def row(carry, x):
        g_r, g_l = carry  # carriable right/left flux of the row below
        idle_, free_, tr, tl, gt, lr, ll = x
        cand_r = idle_ * g_r
        cand_l = idle_ * g_l
        fr_next = shift_x(free_, 1, 0.0)
        fl_next = shift_x(free_, -1, 0.0)
        # ok(x) = free(x+1) (1 - cand_l(x+2)) + (1 - pi beta(x)) T(x+1) + cand(x+1) ok(x+1); the factor
        # (1 - pi beta) keeps a cell's inflow within its capacity (it is 1 on binary states).
        ok_r = affine_walk(fr_next * (1.0 - shift_x(cand_l, 2, 0.0)) + (1.0 - lr) * shift_x(tr, 1, 0.0),
                       shift_x(cand_r, 1, 0.0), reverse=True)
        ok_l = affine_walk(fl_next * (1.0 - shift_x(cand_r, -2, 0.0)) + (1.0 - ll) * shift_x(tl, -1, 0.0),
                       shift_x(cand_l, -1, 0.0))
        k_r = cand_r * ok_r
        k_l = cand_l * ok_l
        return (tr * gt + k_r, tl * gt + k_l), (k_r, k_l)

    zero = jnp.zeros((nx,), p.dtype)
    _, (k_r, k_l) = jax.lax.scan(row, (zero, zero), (idle, free, t_r, t_l, gate, link_r, link_l))
    right = t_r + k_r
    left = t_l + k_l
    out = grav_out + right + left
    inflow = grav_in + shift_x(right, -1, 0.0) + shift_x(left, 1, 0.0)
    return p - out + inflow


# ---------------------------------------------------------------- the cubic lattice (docs/relaxation.md section 11)
DIRECTIONS_3D = directions(2)
"""The slide directions of the cubic lattice, ``(layer axis, sign)``: +x, -x, +y, -y (moves 10-13 of FRICTION3D)."""


def _soft_forces3d(p, sol, mu_grain, mu_floor, mu_wall, k):
    """:func:`soft_forces` on the cubic lattice: :func:`jaxca.forces.force_layers` on probability masks.

    Returns the :class:`jaxca.forces.Layers` (per-axis pushes ``(2, ...)``,
    carries ``(4, ...)`` in the order of :func:`jaxca.forces.directions`)
    and the contact mu.
    """
    has_solid = sol is not None
    s = np.zeros(p.shape, bool) if sol is None else sol
    below_b = below(jnp.minimum(p + jnp.asarray(s, p.dtype), 1.0), 1.0)
    below_solid = below(jnp.asarray(s), True)
    mu_cell = contact_mu(below_solid, mu_grain, mu_floor, p.dtype)
    f = force_layers(p, below_b, mu_cell, ~below_solid, jnp.asarray(s) if has_solid else None, mu_wall, k=k,
                     lindley_fn=lindley_walk, fused=True)
    return f, mu_cell


def _step_sides3d(p, sol):
    """The step thrust side by side: the slope towards each direction and the vacancy of the side cell there.

    Returns ``(slope, vac)``, float ``(4, nz, nx, ny)`` in the order of
    :data:`DIRECTIONS_3D`.  ``slope`` is 1/m, the step a grain would stand
    on if its side cell towards d were vacant (m the terrace of the row
    below from the cell below that side cell on, ending at a vacant cell;
    0 where there is none), taken on the rounded state ``p > 1/2`` and not
    differentiated (as the 2D twin's terrace).  ``vac`` is the
    probability that the side cell is vacant (the domain's edge and solid
    cells are blocked); it carries the gradient.  On binary states
    ``vac_+ slope_+ - vac_- slope_-`` is :func:`jaxca.forces.step_slopes`.
    """
    occ = jax.lax.stop_gradient(p) > 0.5
    s = np.zeros(p.shape, bool) if sol is None else sol
    blocked = occ | jnp.asarray(s)
    gb, bb = below(occ, False), below(blocked, True)
    slope = []
    for ax, sg in DIRECTIONS_3D:
        n, drop = terraces(line_view(gb, 1 + ax), line_view(bb, 1 + ax), reverse=sg > 0)
        m = shift_x(jnp.where(drop, n, 0), sg, 0)
        slope.append(line_unview(jnp.where(m > 0, 1.0 / jnp.maximum(m, 1), 0.0), 1 + ax))
    b = jnp.minimum(p + jnp.asarray(s, p.dtype), 1.0)
    vac = [1.0 - neighbour(b, offset(3, 1 + ax, sg), 1.0) for ax, sg in DIRECTIONS_3D]
    return jnp.stack(slope).astype(p.dtype), jnp.stack(vac)


def _side_mixture(load_push, carry, at_rest, slope, vac):
    """Per direction, the pushed probability and the push given pushed, over the four states of the two side cells.

    The exact rule's step thrust on a resting grain depends on its two side
    cells along the axis: towards d it is ``+s_d`` with only the side
    towards d vacant, ``-s_-d`` with only the other, ``s_d - s_-d`` with
    both (a symmetric peak gets none) and 0 with neither.  The twin's
    sides are independent cells of vacancy ``v_d``, ``v_-d``, so the grain
    is pushed towards d (the exact rule's sign test, ``c_d > 0`` or ``D_d >
    0``, on each of the four states) with probability ``P_d``, and its push
    given that is the mean over the pushing states.  All arrays ``(4, nz,
    nx, ny)`` (directions first; ``at_rest`` broadcast); ``load_push`` the
    expected push towards d without the thrust.  On binary states ``P_d``
    is 0 or 1 and the push is the exact rule's.

    A head's own side cell towards d is its target, and a member's is the
    next grain of its body, so the twin's walks also read ``P`` given that
    side cell: ``P_head`` given it vacant (the two states with it vacant,
    weighted by the other side) and ``P_member`` given it blocked; then a
    head's target vacancy is counted once, in the acceptance, not again in
    ``P``.  Returns ``(P, P_head, P_member, push)``; ``push`` is
    ``load_push`` where ``P = 0`` (safe division).
    """
    opp = np.array([1, 0, 3, 2])
    s_o, v_o = slope[opp], vac[opp]
    # (own side vacant?, weight given the own side, thrust towards d)
    states = ((True, 1.0 - v_o, slope), (False, v_o, -s_o), (True, v_o, slope - s_o),
              (False, 1.0 - v_o, jnp.zeros_like(slope)))
    prob, mass, head, member = 0.0, 0.0, 0.0, 0.0
    for own_vacant, w, thrust in states:
        push = load_push + at_rest * thrust
        wk = jnp.where((carry > 0) | (push > 0), w, 0.0)
        wv = wk * (vac if own_vacant else 1.0 - vac)
        prob, mass = prob + wv, mass + wv * push
        if own_vacant:
            head = head + wk
        else:
            member = member + wk
    some = prob > 0
    return prob, head, member, jnp.where(some, mass / jnp.where(some, prob, 1.0), load_push)


def _survival(kill, link_prev):
    """P(no killed grain from a body's tail to x), forward along the last axis (the 2D twin's survival scan)."""
    return affine_walk((1.0 - kill) * (1.0 - link_prev), (1.0 - kill) * link_prev)


def _prefer_prob(diff, resist, temp, disordered):
    """P(a grain in an x-train and a y-train keeps x): the exact rule's step 4 (``score_x > score_y``) relaxed.

    ``diff = score_x - score_y`` (expected scores, grain weights).  Without
    disorder ``sigmoid(diff / tau)``, the temperature of every other test;
    with disorder ``Phi(diff / w)``, ``w = sqrt(2 expm1(sigma^2)) C`` with
    ``C`` the grain's expected resist: each score is taken to scatter as one
    site's friction ``f C`` does (a heuristic width; the exact rule's scores
    carry the disorder of every site their carries crossed).  Both are 1/2
    at ``diff = 0``, the exact rule's fair bit, and the hard comparison as
    the temperature goes to 0 (``w = 0``: sigma 0 or no resist).
    """
    if not disordered:
        return jax.nn.sigmoid(diff / temp)
    hard = jnp.where(diff > 0, 1.0, jnp.where(diff == 0, 0.5, 0.0)).astype(diff.dtype)
    w2 = 2.0 * jnp.expm1(temp * temp) * resist * resist
    soft = w2 > 0
    w = jnp.sqrt(jnp.where(soft, w2, 1.0))
    return jnp.where(soft, jax.scipy.special.ndtr(jnp.where(soft, diff, 0.0) / w), hard)


def _relaxed_friction_step3d(p, friction, solid=None, *, tau=None, k=PUSH_K, step_thrust=True, detach_forces=False,
                             disordered=False):
    """One relaxed step of :data:`jaxca.rules.FRICTION3D` on a cubic lattice ``(nz, nx, ny)`` (mass-exact).

    The 2D twin's parts, taken to the two horizontal axes and the four
    slide directions d = +x, -x, +y, -y; each line part runs on the
    direction's line view (the axis moved last, reversed for -), where it
    is the 2D twin's +x formula.  In order (docs/relaxation.md section 11):

    1. **Gravity**: :func:`jaxca.twin.gravity.moore3d_flux` (the 9 moves of
       the 3D Moore rule, its ranks and uniform random choices as shares).
    2. **Forces**: :func:`jaxca.forces.force_layers` on probability masks
       (as :func:`soft_forces`); the step thrust side by side
       (:func:`_step_sides3d`: each direction's slope from the rounded
       terrace, its side cell's vacancy soft).
    3. **Bodies** per direction: the pushed chain, the exact rule's sign
       test on each of the four states of the grain's two side cells
       (:func:`_side_mixture`: the pushed probability ``P_d``, scaling the
       resting probability, and the push given pushed), then ``pi``,
       ``beta``, ``fire`` (:func:`_bodies`, or :func:`_bodies_disordered`
       with ``disorder``), and the proposing probability ``Pc`` (given the
       grain, head target vacant).  A head's terms read ``P_d`` given its
       side cell towards d (its target) vacant, a member's given it a grain.
    4. **Squeeze**, conditional: a member of a d-body is squeezed with the
       probability ``Pc_{-d}`` that it is in a proposing body the opposite
       way (the 2D twin uses the product ``Pc_d Pc_{-d}``, the same on
       binary states; the conditional form keeps the two directions'
       survivals to P(exactly one) under independence).
    5. **One direction** (the exact rule's step 4) as a probability split:
       with ``M_a`` the probability that the grain is in a proposing,
       unsqueezed a-train, a member of an x-train is lost with ``M_y (1 -
       pi_x)`` and of a y-train with ``M_x pi_x`` (so the two axes' shares
       add up to P(in either) under independence); ``pi_x`` is the
       comparison of the expected scores ``|D_a| + c_+a + c_-a`` relaxed
       (:func:`_prefer_prob`: a sigmoid of tau, or a probit of a heuristic
       disorder width; 1/2 on an exact tie, the exact rule's fair bit).
       Squeeze and loss multiply into one kill factor per member; the
       survival ``q`` is the 2D twin's forward scan of it.
    6. **Acceptance** of a head's slide into its target: the target free of
       gravity winners (ranks 0-2 first) times the uniform share among the
       other three slide directions' heads proposing into it
       (:func:`jaxca.twin.gravity.uniform_share`; 1 - a/2 for one rival, as
       in 2D).  Trains ``T_d(y) = r pi beta (acc + T_d(y+1))``.
    7. **Exclusivity guard** ``r``: under independence a grain's four
       train probabilities need not sum to at most its resting probability
       (the exact rule's trains are exclusive).  Where ``sum_d T_d`` exceeds
       ``p`` less the gravity outflow, every link of that cell is scaled by
       ``r = (p - out_gravity) / sum_d T_d`` and the trains are walked
       again (a smaller link only lowers every inflow, so targets keep
       their capacity).  ``r = 1`` wherever the sum fits, on binary states
       too (the twin's trains there are the exact rule's); it is what keeps
       ``p`` in [0, 1] on every state.
    8. **Carried stacks**, bottom-up over layers along the four directions:
       the 2D twin's row recursion along the direction's lines of each
       layer, with the free end cell unclaimed by all three other
       directions' adjacent candidates (the exact rule: a cell claimed from
       two or more directions goes to none).  The gate is the 2D twin's
       (applied at the train's layer; ``gate_prob`` with disorder).
    9. **Commit**: every flux leaves its source and enters its target.

    Every other approximation is the 2D twin's (module docstring and
    docs/relaxation.md sections 4 and 10): independent cells, the pushed
    chain's hard sign test (here per side state), the mean body (one push
    given pushed for heads and members), the step thrust's rounded terrace
    geometry, the stack gate applied once at the train's layer, and, with
    disorder, Fenton-Wilkinson sums of an annealed field.  On binary states
    at tau -> 0 (or sigma = 0) the step is the exact FRICTION3D step
    wherever that has no random tie (``tests/test_twin3d.py``).

    The line recursions of the four directions run stacked (one scan for
    all four on a square layer, one per axis otherwise).  Args and static
    flags as :func:`relaxed_friction_step`.  Not relaxed: glued cells and
    the tilt test (the exact 3D rule has neither).
    """
    mu_g, mu_f, mu_w = friction.mu_grain, friction.mu_floor, friction.mu_wall
    temp = _temperature(friction, tau, disordered)
    sol = None if solid is None or not np.any(solid) else np.asarray(solid, bool)
    sol_f = jnp.zeros_like(p) if sol is None else jnp.asarray(sol, p.dtype)
    fluxes = moore3d_flux(p, None if sol is None else jnp.asarray(sol))
    grav_out = functools.reduce(jnp.add, fluxes)
    grav_in = moore3d_inflow(fluxes)
    vac = 1.0 - jnp.minimum(p + sol_f, 1.0)
    free0 = jnp.maximum(vac - grav_in, 0.0)  # vacant and won by no gravity move

    f, mu_cell = _soft_forces3d(jax.lax.stop_gradient(p) if detach_forces else p, sol, mu_g, mu_f, mu_w, k)
    if disordered:
        bodies = lambda ex, res, pu, rest, load: _bodies_disordered(ex, res, pu, rest, load, temp)
    else:
        bodies = lambda ex, res, pu, rest, load: _bodies(ex, pu, rest, load, temp)

    # Per-direction arrays carry a leading axis of 4 (+x, -x, +y, -y).  In the lattice frame they are
    # (4, nz, nx, ny); in the line views (``V``) the direction is +last, and directions of one shape are
    # stacked so every line recursion runs once for all of them (one group on a square layer, else two).
    dirs = [(1 + a, s) for a, s in DIRECTIONS_3D]  # (lattice axis, sign)
    unit = [offset(3, ax, s) for ax, s in dirs]
    groups = [[0, 1, 2, 3]] if p.shape[1] == p.shape[2] else [[0, 1], [2, 3]]

    def V(a4, layer=False):
        """Lattice frame (4, ...) -> the line views (:func:`jaxca.lattice.line_view`), one stacked array per group."""
        d = [(ax - 1 if layer else ax, s < 0) for ax, s in dirs]
        return [jnp.stack([line_view(a4[j], *d[j]) for j in g]) for g in groups]

    def U(views, layer=False):
        """Inverse of ``V``."""
        d = [(ax - 1 if layer else ax, s < 0) for ax, s in dirs]
        flat = {j: v[i] for g, v in zip(groups, views) for i, j in enumerate(g)}
        return jnp.stack([line_unview(flat[j], *d[j]) for j in range(4)])

    gm = lambda fn, *vs: [fn(*x) for x in zip(*vs)]  # apply per group
    every = lambda a: jnp.broadcast_to(a, (4,) + a.shape)  # one lattice array for every direction
    nxt = lambda a: shift_x(a, 1, 0.0)  # the next cell in a view (towards the direction)
    prv = lambda a: shift_x(a, -1, 0.0)
    opp = np.array([1, 0, 3, 2])
    sign = jnp.asarray([1.0, -1.0, 1.0, -1.0], p.dtype).reshape(4, 1, 1, 1)

    # 3. Bodies and proposing probabilities Pc(y) = rho beta (fire vac(y+1) + p(y+1) Pc(y+1)) (given the grain).
    # The step thrust is resolved over the four states of a grain's two side cells (_side_mixture): the
    # pushed probability P_d scales the resting probability, and the push given pushed enters the excess.
    load_d = f.push[np.array([0, 0, 1, 1])] * sign  # the push towards each direction, without the thrust
    if step_thrust:
        slope, side_vac = _step_sides3d(p, sol)
        p_push, p_head, p_member, push_d = _side_mixture(load_d, f.carry, f.at_rest[None], slope, side_vac)
        # The expected signed thrust along each axis (the scores of step 4).
        pushes = f.push + f.at_rest[None] * jnp.stack([side_vac[2 * a] * slope[2 * a]
                                                       - side_vac[2 * a + 1] * slope[2 * a + 1] for a in (0, 1)])
    else:
        pushes, push_d = f.push, load_d
        p_push = p_head = p_member = ((f.carry > 0) | (load_d > 0)).astype(p.dtype)
    pushed = p_push > 0
    _, beta, fire = zip(*gm(bodies, V(push_d - f.resist[None]), V(every(f.resist)), V(pushed),
                             V(f.at_rest[None] * p_push), V(every(f.load))))
    # The head and member forms (given the cell towards d vacant / a grain): a head's terms read the first,
    # a member's (the next cell a grain of the body) the second.
    given = lambda a, cond: V(jnp.where(pushed, a[None] * cond, 0.0))
    rho_h, rho_m = given(f.rho, p_head), given(f.rho, p_member)
    link_h = gm(jnp.multiply, given(f.at_rest, p_head), beta)
    link = gm(jnp.multiply, given(f.at_rest, p_member), beta)
    vac_v, p_v = V(every(vac)), V(every(p))

    def proposing(fire_q):
        return U(gm(lambda rh, rm, b, fq, va, pp: affine_walk(rh * b * fq * nxt(va), rm * b * nxt(pp), reverse=True),
                    rho_h, rho_m, beta, fire_q, vac_v, p_v))

    # 4. Squeeze (conditional), then the proposing unsqueezed memberships M_x, M_y.
    kill_sq = V(proposing(fire)[opp])
    q_sq = gm(lambda ks, lk: _survival(ks, prv(lk)), kill_sq, link)
    member = proposing(gm(jnp.multiply, fire, q_sq))
    m_x = jnp.clip(member[0] + member[1], 0.0, 1.0)
    m_y = jnp.clip(member[2] + member[3], 0.0, 1.0)
    # 5. One direction: keep the axis the force points along (hard comparison of the expected scores).
    score = [jnp.abs(pushes[a]) + f.carry[2 * a] + f.carry[2 * a + 1] for a in (0, 1)]
    prefer_x = _prefer_prob(score[0] - score[1], f.resist, temp, disordered)
    lose = jnp.stack([m_y * (1.0 - prefer_x)] * 2 + [m_x * prefer_x] * 2)
    kill = gm(lambda ks, lo: 1.0 - (1.0 - ks) * (1.0 - lo), kill_sq, V(lose))
    q = gm(lambda kk, lk: _survival(kk, prv(lk)), kill, link)

    # 6. Acceptance: the target free of gravity winners, shared uniformly with the other directions' heads.
    prop = U(gm(lambda lk, fi, qq: lk * fi * qq, link_h, fire, q))  # unconditional, proposing into y + e_d
    rival = [neighbour(prop[j], tuple(-o for o in unit[j]), 0.0) for j in range(4)]  # at the target
    share = jnp.stack([uniform_share([rival[i] for i in range(4) if i != j]) for j in range(4)])
    acc = gm(lambda fi, qq, fs: fi * qq * nxt(fs), fire, q, V(free0[None] * share))

    def trains(scale):
        return U(gm(lambda s, lh, lk, a: affine_walk(s * lh * a, s * lk, reverse=True), scale, link_h, link, acc))

    # 7. The exclusivity guard.
    avail = jnp.maximum(p - grav_out, 0.0)
    total = jnp.sum(trains(V(every(jnp.ones_like(p)))), axis=0)
    over = total > avail
    r = jnp.where(over, avail / jnp.where(over, total, 1.0), 1.0)
    t_d = trains(V(every(r)))
    link_eff = U(link) * r[None]
    heads = U(acc) * U(link_h) * r[None]
    head_in = functools.reduce(jnp.add, [neighbour(heads[j], tuple(-o for o in unit[j]), 0.0) for j in range(4)])

    # 8. Carried stacks, bottom-up over layers.
    idle = jnp.maximum(p - grav_out - jnp.sum(t_d, axis=0), 0.0)
    free = jnp.maximum(free0 - head_in, 0.0)
    gate = gate_prob(mu_g, mu_cell, temp) if disordered else (mu_g >= mu_cell).astype(p.dtype)
    lunit = [u[1:] for u in unit]  # the directions as layer offsets

    def layer(g, x):
        idle_, free_, tr, gt, lk = x  # tr, lk: (4, nx, ny)
        cand = idle_[None] * g
        claim = [neighbour(cand[j], tuple(-o for o in lunit[j]), 0.0) for j in range(4)]  # at the end cell
        unclaimed = jnp.stack([functools.reduce(jnp.multiply, [1.0 - claim[i] for i in range(4) if i != j])
                               for j in range(4)])
        c_v = V(cand, True)
        ok = gm(lambda fu, lk_, tv, cv: affine_walk(nxt(fu) + (1.0 - lk_) * nxt(tv), nxt(cv), reverse=True),
                V(free_[None] * unclaimed, True), V(lk, True), V(tr, True), c_v)
        ks = U(gm(jnp.multiply, c_v, ok), True)
        return tr * gt[None] + ks, ks

    _, k_d = jax.lax.scan(layer, jnp.zeros((4,) + p.shape[1:], p.dtype),
                          (idle, free, jnp.moveaxis(t_d, 0, 1), gate, jnp.moveaxis(link_eff, 0, 1)))
    moves = t_d + jnp.moveaxis(k_d, 1, 0)

    # 9. Commit.
    out = grav_out + jnp.sum(moves, axis=0)
    inflow = grav_in + functools.reduce(jnp.add, [neighbour(moves[j], tuple(-o for o in unit[j]), 0.0)
                                                  for j in range(4)])
    return p - out + inflow


def check_relaxable(scene):
    """Raise ``ValueError`` for a scene the relaxation does not cover (2D and static 3D scenes are covered)."""
    if scene.ndim not in (2, 3):
        raise ValueError(f"scene {scene.name!r} is {scene.ndim}-D; the relaxation covers 2D and 3D scenes")
    if scene.pipe is not None:
        raise ValueError(f"scene {scene.name!r} has a lift schedule; the relaxation covers static scenes only")
    if scene.glued is not None or scene.tilt:
        raise ValueError(f"scene {scene.name!r} (glued cells or tilt) is not relaxed; use the exact CA")


def relaxed_friction_run(scene, friction, steps: int, *, tau=None, checkpoint: bool = True, p0=None,
                         detach_forces=False, disordered=False):
    """``steps`` relaxed friction steps from the scene's grains (``lax.scan``, checkpointed per step).

    ``friction``, ``tau`` and ``disordered`` (static: the twin of the
    disordered rule, its temperature ``friction.sigma``) as in
    :func:`relaxed_friction_step`."""
    check_relaxable(scene)
    solid = scene.solid  # an all-False mask compiles no wall term (see relaxed_friction_step)
    p = jnp.asarray(scene.init, jnp.result_type(friction.mu_floor, jnp.float32)) if p0 is None else p0

    def body(q, _):
        return relaxed_friction_step(q, friction, solid, tau=tau, detach_forces=detach_forces,
                                     disordered=disordered), None

    if checkpoint:
        body = jax.checkpoint(body)
    return jax.lax.scan(body, p, None, length=steps)[0]
