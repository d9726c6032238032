"""Section 4 of the paper: vertical load N, horizontal force H, and F = mu N.

This module is the force pass of the friction rule.  The paper's Figs. 4-7
(the "half-grain" arrangements) are missing from the text, so the model
below is a reconstruction; ``docs/friction-model.md`` gives the derivation
and every assumption.  In short, for a 2D lattice (axis 0 up, axis 1 = x):

**Who carries load.**  A grain is *at rest* when the cell below (B) and both
lower diagonals (DL, DR) are blocked (grain, solid, floor or domain edge):
exactly the grains the Moore rule (Table 2) leaves in place.  A grain with B
blocked but a vacant diagonal *lies* on B and hands its whole load straight
down; a grain with B vacant is falling and carries nothing.

**Vertical load** (the weight W = cos(theta) of each grain, 1 untilted)::

    N(z, x) = W + V_in(z, x)

where ``V_in`` is what the grains above hand down.  A grain at rest is split
into two half-grains (Fig. 5); each half sits in the groove between B and
one diagonal and presses on both.  So B receives N/2 and DL and DR N/4 each.

**Horizontal push of the halves** (Fig. 6).  A half-grain presses on its
diagonal support along the line joining the centres of diagonal Moore
neighbours, i.e. at 45 degrees: its horizontal component equals its
vertical one, so the geometry constant is ``k = tan(45 deg) = 1``.  A half of
load N/2 presses B and its diagonal with N/4 each vertically; the diagonal
also gets k N/4 outward.  So DL is pushed by -k N/4 (towards -x), DR by
+k N/4, and B by nothing (the two halves' pushes on it would cancel).
(Reading the half-grain as sitting in the groove half a cell sideways gives
k = 1/2 instead; with that value the friction rule leaves the crest of Sim I
unchanged at the measured mu.  ``docs/friction-model.md`` records both.)

**Friction and travelling forces** (Eq. 1, F = mu N).  A resting grain
receives the horizontal force ``D = H_in + W_h`` (pushes from above plus the
tilt component W_h = sin(theta)).  Its base resists up to ``C = mu N`` with
mu = mu_floor if B is solid (the floor, a funnel step) and mu_grain if B is a
grain.  What the base cannot hold is handed on to the next grain along the
row, which adds its own push and resists in turn (a Lindley recursion)::

    c_R(x) = max(0, c_R(x-1) + D(x) - C(x))      (rightward carry)
    c_L(x) = max(0, c_L(x+1) - D(x) - C(x))      (leftward carry)

reset to 0 at every cell that is not a resting grain.  The part the base
holds, ``T = D + c_R(x-1) - c_L(x+1) - c_R(x) + c_L(x)``, is carried down
with the load, split 1/4 : 1/2 : 1/4 over DL, B, DR.  A carry that reaches a
vacant cell moves the chain (see :mod:`jaxca.rules.friction`); one that
reaches a wall presses on it with normal force E = c, and wall friction
holds up to ``mu_wall E`` of the grain's load (Janssen); one that reaches a
solid or a moving grain is absorbed.

**Step thrust** (``step_thrust``): W tan(beta) of each resting grain at the
edge of a step of slope tan(beta) = 1/m (see :func:`_step_slope`).  It is an
output only; :class:`jaxca.rules.friction.FrictionRule` adds it to D for the
Eq. 1 test of sliding bodies, and it is not handed down
(``docs/friction-model.md`` section 6a).

Shapes: every per-cell output is ``(nz, nx)`` float; loads are in units of
one grain's weight.  Computed as one ``lax.scan`` over rows from the top,
with a sequential walk along each row for the carries.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxca.lattice import scan_x

PUSH_K = 1.0
"""Geometry constant k = tan(alpha) of the half-grain contact: 45 degrees, the
direction joining diagonal Moore neighbours."""



class Forces(NamedTuple):
    """Output of :func:`force_pass` (all in grain weights)."""

    load: jnp.ndarray  # N, (nz, nx): normal force at the base of every grain (0 elsewhere)
    push: jnp.ndarray  # D, (nz, nx): horizontal force on every resting grain, + is +x
    resist: jnp.ndarray  # C = mu N, (nz, nx), resting grains
    carry_right: jnp.ndarray  # c_R, (nz, nx)
    carry_left: jnp.ndarray  # c_L, (nz, nx)
    at_rest: jnp.ndarray  # bool (nz, nx)
    floor: jnp.ndarray  # (nx,) vertical reaction of the floor per column
    absorbed: jnp.ndarray  # scalar: vertical load taken by other solids and the domain edges
    wall: jnp.ndarray  # scalar: vertical load held by wall friction
    contact_mu: jnp.ndarray  # (nz, nx): mu of each cell's contact with the cell below
    step_thrust: jnp.ndarray  # (nz, nx): W tan(beta) of step-edge grains, + is +x


def _lindley(a, member):
    """c(x) = max(0, c(x-1) + a(x)) along the last axis, reset to 0 where ~member (sequential walk)."""

    def f(c, x):
        c = jnp.where(x[1], jnp.maximum(c + x[0], 0.0), 0.0)
        return c, c

    return scan_x(f, jnp.zeros_like(a[..., 0]), (a, member))


def _shift_x(a, d, fill):
    """b[x] = a[x + d] along the last axis, ``fill`` outside."""
    n = a.shape[-1]
    pad = jnp.full(a.shape[:-1] + (abs(d),), fill, a.dtype)
    if d > 0:
        return jnp.concatenate([a[..., d:], pad], axis=-1)
    return jnp.concatenate([pad, a[..., : n + d]], axis=-1)


def _step_slope(blocked_row, grain_below, blocked_below):
    """tan(beta) of the step each grain of a row stands on, signed (+ is +x).

    A grain whose side cell towards +x is vacant, while the cells below
    from its DR on are a terrace of ``m >= 1`` grains that ends at a vacant
    cell, stands at the edge of a step: the surface falls one cell over
    those ``m`` cells, so its slope is tan(beta) = 1/m (m = 1 is the
    lattice's 45-degree flank).  A terrace that ends at a solid or at the
    domain edge is no step down (no slope).  Mirror for -x; a grain open on
    both sides gets the difference.
    """
    nx = blocked_row.shape[-1]
    idx = jnp.arange(nx)
    vacant_below = jnp.concatenate([~blocked_below, jnp.zeros((1,), bool)])  # index nx: the edge
    # First non-grain cell of the row below at or right of x (nx past the edge), and the run length.
    nf_r = jax.lax.cummin(jnp.where(grain_below, nx, idx), axis=0, reverse=True)
    drop_r = vacant_below[nf_r]
    nf_l = jax.lax.cummax(jnp.where(grain_below, -1, idx), axis=0)
    drop_l = jnp.concatenate([jnp.zeros((1,), bool), ~blocked_below])[nf_l + 1]  # index -1: the edge
    m_r = _shift_x(jnp.where(drop_r, nf_r - idx, 0), 1, 0)
    m_l = _shift_x(jnp.where(drop_l, idx - nf_l, 0), -1, 0)
    open_r = ~_shift_x(blocked_row, 1, True)
    open_l = ~_shift_x(blocked_row, -1, True)
    t_r = jnp.where(open_r & (m_r > 0), 1.0 / jnp.maximum(m_r, 1), 0.0)
    t_l = jnp.where(open_l & (m_l > 0), 1.0 / jnp.maximum(m_l, 1), 0.0)
    return t_r - t_l


def force_pass(
    occ,
    solid,
    mu_grain,
    mu_floor,
    mu_wall=None,
    *,
    weight=(1.0, 0.0),
    glued=None,
    k: float = PUSH_K,
) -> Forces:
    """Loads and horizontal forces of a 2D lattice (module docstring).

    Args:
      occ: bool ``(nz, nx)`` grains.
      solid: bool ``(nz, nx)`` solid cells, or ``None`` for a scene without
        any (then no wall term is traced).
      mu_grain, mu_floor: friction coefficients, traced scalars.
      mu_wall: grain-wall coefficient; ignored (not traced) when ``solid`` is
        ``None``.
      weight: ``(W_n, W_h)`` weight components of one grain, ``(cos, sin)``
        of the tilt angle; ``(1, 0)`` for a level floor.
      glued: bool ``(nz, nx)`` solid cells that are glued grains (contact
        with mu_grain), or ``None``.
      k: half-grain geometry constant, static.
    """
    nz, nx = occ.shape
    dtype = jnp.result_type(mu_grain, mu_floor, jnp.float32)
    w_n = jnp.asarray(weight[0], dtype)
    w_h = jnp.asarray(weight[1], dtype)
    has_solid = solid is not None
    solid_ = solid if has_solid else jnp.zeros_like(occ)
    glued_ = glued if glued is not None else jnp.zeros_like(occ)
    blocked = occ | solid_
    # Row z-1 seen from row z; below row 0 is the floor.
    below_blocked = jnp.concatenate([jnp.ones((1, nx), bool), blocked[:-1]], axis=0)
    below_solid = jnp.concatenate([jnp.ones((1, nx), bool), solid_[:-1]], axis=0)
    below_glued = jnp.concatenate([jnp.zeros((1, nx), bool), glued_[:-1]], axis=0)
    below_grain = jnp.concatenate([jnp.zeros((1, nx), bool), occ[:-1]], axis=0)
    xs = (occ, solid_, below_blocked, below_solid, below_glued, below_grain)
    xs = jax.tree.map(lambda a: a[::-1], xs)  # top row first

    def row(carry, x):
        v_in, h_in = carry
        o, s, bb, bs, bg, bgr = x
        dl = _shift_x(bb, -1, True)
        dr = _shift_x(bb, 1, True)
        at_rest = o & bb & dl & dr
        lies = o & bb & ~at_rest
        n = jnp.where(o, w_n + v_in, 0.0)
        d = w_h + h_in
        d = jnp.where(at_rest, d, 0.0)
        t_step = jnp.where(at_rest, w_n * _step_slope(o | s, bgr | bg, bb), 0.0)
        mu = jnp.where(bs & ~bg, mu_floor, mu_grain)
        c = jnp.where(at_rest, mu * n, 0.0)
        c_r = _lindley(d - c, at_rest)
        c_l = _lindley((-d - c)[::-1], at_rest[::-1])[::-1]
        from_left = _shift_x(c_r, -1, 0.0)
        from_right = _shift_x(c_l, 1, 0.0)
        shear = jnp.where(at_rest, d + from_left - from_right - c_r + c_l, 0.0)
        if has_solid and mu_wall is not None:
            # Normal force on a wall: the carry that reaches a solid side cell.
            e = jnp.where(_shift_x(s, 1, False), c_r, 0.0) + jnp.where(_shift_x(s, -1, False), c_l, 0.0)
            held = jnp.minimum(mu_wall * e, n)
        else:
            held = jnp.zeros_like(n)
        n_down = n - held
        rest_n = jnp.where(at_rest, n_down, 0.0)
        # Shares handed to DL, B and DR (vertical, horizontal).
        v_b = jnp.where(lies, n_down, rest_n / 2)
        v_side = rest_n / 4
        h_b = shear / 2
        h_dl = -k * v_side + shear / 4
        h_dr = k * v_side + shear / 4
        # Gather at each column of the row below: from above, upper-right (its DL), upper-left (its DR).
        v_at = v_b + _shift_x(v_side, 1, 0.0) + _shift_x(v_side, -1, 0.0)
        h_at = h_b + _shift_x(h_dl, 1, 0.0) + _shift_x(h_dr, -1, 0.0)
        # Shares that fall outside the domain's sides go to its edge walls.
        edge = v_side[0] + v_side[-1]
        v_next = jnp.where(bgr, v_at, 0.0)
        h_next = jnp.where(bgr, h_at, 0.0)
        to_solid = jnp.where(bgr, 0.0, v_at)
        out = (n, d, c, c_r, c_l, at_rest, to_solid, edge, jnp.sum(held), mu, t_step)
        return (v_next, h_next), out

    init = (jnp.zeros((nx,), dtype), jnp.zeros((nx,), dtype))
    _, outs = jax.lax.scan(row, init, xs)
    n, d, c, c_r, c_l, at_rest, to_solid, edge, held, mu, t_step = jax.tree.map(lambda a: a[::-1], outs)
    floor = to_solid[0]  # everything the bottom row hands down lands on the floor
    absorbed = jnp.sum(to_solid[1:]) + jnp.sum(edge)
    return Forces(n, d, c, c_r, c_l, at_rest, floor, absorbed, jnp.sum(held), mu, t_step)
