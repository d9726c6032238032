"""Section 4 of the paper: the friction rule (Moore gravity + H > F = mu N).

Every step, on the old state:

1. **Gravity first.**  Every grain the Moore rule (Table 2) moves proposes
   that move, unchanged.  The paper's "lower vacant cell" is this move: a
   grain with a vacant cell below or diagonally below goes there.
2. **Forces.**  For the grains the Moore rule leaves at rest,
   :func:`jaxca.forces.force_pass` computes N, H and the carries c_R, c_L.
3. **Slides ("next vacant cell").**  The *pushed chain* is a maximal run of
   resting grains along a row that are pushed towards +x (D > 0 or a
   positive carry c_R) and whose last grain has a vacant cell next to it.
   Its sliding body, the *train*, is the longest end part of the chain whose
   total push exceeds its total friction: Eq. 1 applied to the body,
   sum (D - C) > 0 (:func:`_sliding_bodies`; no train when no end part
   qualifies).  The train's head proposes the sideways move into the vacant
   cell; mirror for -x.  A grain in a rightward and a leftward train at once
   is squeezed, and both trains are cancelled.
4. **Accept** as usual: a grain from above first (rank 0), then diagonal
   movers (rank 1), then slides (rank 2), random tie-breaks inside a rank.
5. **Trains move as one body.**  If the head's slide is accepted, every grain
   of its train moves one cell the same way; if not, none does.  Mass stays
   exact: the tail cell empties and the head's target fills.
6. **Stacks ride on a sliding body** (:func:`_carry_stacks`).  A grain that
   makes no move of its own and rests on a grain that slides (B slides) is
   carried one cell the same way when grain-grain friction holds it at least
   as well as the body is held where it slides (mu_grain >= mu_floor for a
   body on the floor), so the pile above a sliding base moves with it as
   one 2D body.  Done bottom-up over rows; a run of carried
   grains moves only if the cell past its end is free (vacant, not solid,
   entered by no accepted move, or its own train head's target), and a free
   cell claimed from both sides goes to neither, so no cell takes two grains.

Move indices: 1 down, 2 lower left, 3 lower right (Table 2), 4 slide +x,
5 slide -x.  With mu -> infinity no train ever forms and the rule is the
Moore rule, bit for bit (the Moore rule's random bits come first in the
layout, see :func:`jaxca.engine.bit_layout`).

Traced parameters: ``mu_grain`` (grain on grain), ``mu_floor`` (grain on the
floor or another solid below it), ``mu_wall`` (grain pressed against a solid
side cell; only used where the scene has solid cells).  A scene parameter
``tilt_deg`` (the tilt-test scene) turns the weight into
``(cos theta, sin theta)`` components.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.forces import PUSH_K, force_pass
from jaxca.lattice import neighbour, scan_x
from jaxca.paper import MEASURED_MU
from jaxca.rules.base import GravityRule
from jaxca.rules.moore import moore_choice

SLIDE_RIGHT, SLIDE_LEFT = 4, 5



def check_mu(name, value):
    """Raise ``ValueError`` unless every value is finite and >= 0."""
    v = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value}")


CARRY_TOL = 1e-5
"""A body slides only if its excess push beats friction by more than this
many grain weights (times 1 + the head's load): float32 rounding of a
balanced chain never starts a slide."""


def _chains(excess, pushed, vacant_next):
    """Prefix sums of the pushed chains along the last axis (see :func:`_sliding_bodies`).

    Returns ``(end, q, p_end, head_ok)`` per cell: the index of the last cell
    of its run (the cell itself outside runs); ``q = min(0, min_{s <= k < x}
    P(k))``; ``P`` at the run's end; and whether the run ends next to a
    vacant cell.  Two sequential walks along the row: forwards for ``P``
    (accumulated from each run's start) and its running minimum, backwards
    for the run's end.
    """
    nx = excess.shape[-1]
    a = jnp.where(pushed, excess, 0.0)
    zeros = jnp.zeros_like(a[..., 0])

    def forward(c, x):
        prev, acc, low = c
        a_x, pu = x
        start = pu & ~prev
        q = jnp.where(start, 0.0, jnp.minimum(low, 0.0))
        acc = jnp.where(start, a_x, acc + a_x)
        low = jnp.where(start, acc, jnp.minimum(low, acc))
        return (pu, acc, low), (acc, q)

    p, q = scan_x(forward, (jnp.zeros_like(pushed[..., 0]), zeros, zeros), (a, pushed))
    idx = jnp.broadcast_to(jnp.arange(nx, dtype=jnp.int32), pushed.shape)

    def backward(c, x):
        nxt, nxt_end = c
        pu, i = x
        e = jnp.where(pu & nxt, nxt_end, i)
        return (pu, e), e

    end = scan_x(backward, (jnp.zeros_like(pushed[..., 0]), jnp.zeros(pushed.shape[:-1], jnp.int32)),
                 (pushed, idx), reverse=True)
    p_end = jnp.take_along_axis(p, end, axis=-1)
    head_ok = jnp.take_along_axis(pushed & vacant_next, end, axis=-1)
    return end, q, p_end, head_ok


def _sliding_bodies(excess, pushed, vacant_next, load):
    """Trains moving towards +x along the last axis (Eq. 1 applied to a body).

    Args:
      excess: ``D - C`` per cell (push towards +x minus friction capacity).
      pushed: resting grains pushed towards +x or carrying a +x excess; the
        candidates form runs along the row.
      vacant_next: the next cell towards +x is vacant.
      load: N per cell (for the tolerance).

    A run whose last grain b has a vacant next cell slides when some suffix
    [j..b] of it has total excess > 0; the body is the *longest* such
    suffix: every grain x >= j* where j* is the first j with
    sum_{j..b} (D - C) > 0.  With prefix sums P of the run (P = 0 before its
    start), x is in the body iff min(0, min_{k < x} P(k)) < P(b).

    Returns ``(end, member)``: the index of each cell's run end, and whether
    the cell belongs to a sliding body.
    """
    end, q, p_end, head_ok = _chains(excess, pushed, vacant_next)
    tol = CARRY_TOL * (1.0 + jnp.take_along_axis(load, end, axis=-1))
    return end, pushed & head_ok & (q < p_end - tol)


def _random_bodies(excess, pushed, vacant_next, load, uniform, tau):
    """The stochastic version: each chain's body slides with probability sigmoid(E / tau).

    ``E = P(b) - q(b) - tol`` is the chain's largest end-part excess (the
    Lindley carry at its head) less the exact rule's tolerance.  When it
    slides, the body is the exact rule's (the longest end part with total
    excess > tol) or, if there is none, the shortest end part with the
    largest excess.  Returns ``(end, member, logp)`` with ``logp`` the
    log-probability of the row's decisions (summed over heads).
    """
    nx = excess.shape[-1]
    end, q, p_end, head_ok = _chains(excess, pushed, vacant_next)
    tol = CARRY_TOL * (1.0 + jnp.take_along_axis(load, end, axis=-1))
    q_end = jnp.take_along_axis(q, end, axis=-1)
    e = p_end - q_end - tol
    z = e / tau
    fire = jnp.take_along_axis(uniform, end, axis=-1) < jax.nn.sigmoid(z)
    body = jnp.where(e > 0, q < p_end - tol, q <= q_end)
    member = pushed & head_ok & fire & body
    is_head = pushed & head_ok & (end == jnp.arange(nx))
    lp = jnp.where(jax.lax.stop_gradient(fire), jax.nn.log_sigmoid(z), jax.nn.log_sigmoid(-z))
    return end, member, jnp.sum(jnp.where(is_head, lp, 0.0))


@dataclass(frozen=True)
class FrictionRule(GravityRule):
    """Moore gravity plus the horizontal-force / friction rule of Section 4.

    Attributes:
      push_k: half-grain geometry constant k (static), see
        :mod:`jaxca.forces`.
      step_thrust: add the step thrust W tan(beta) of step-edge grains to
        their push for the Eq. 1 test (docs/friction-model.md section 6a);
        ``False`` gives the rule without it, for comparison.
    """

    push_k: float = PUSH_K
    step_thrust: bool = True

    @property
    def param_names(self):
        return ("mu_grain", "mu_floor", "mu_wall")

    def default_params(self):
        return dict(MEASURED_MU)

    def check_param(self, name, value):
        check_mu(name, value)

    def forces(self, ctx):
        p = ctx.params
        weight = (1.0, 0.0)
        if "tilt_deg" in p:
            th = jnp.deg2rad(p["tilt_deg"])
            weight = (jnp.cos(th), jnp.sin(th))
        f = force_pass(
            ctx.occ, ctx.solid, p["mu_grain"], p["mu_floor"],
            p["mu_wall"] if ctx.solid is not None else None,
            weight=weight, glued=ctx.glued, k=self.push_k,
        )
        if self.step_thrust:
            # Eq. 1 on a step (docs section 6a): the grain's own weight
            # pushes it down the step with W tan(beta).  A criterion only: a
            # step that holds carries its grain straight down, so the thrust
            # is not handed on to the supports.
            f = f._replace(push=f.push + f.step_thrust)
        return f

    def propose(self, ctx):
        occ = ctx.occ
        gravity = moore_choice(occ, ctx.blocked_at, ctx.coin)
        f = self.forces(ctx)
        vacant_right = ~ctx.blocked_at((0, 1))
        vacant_left = ~ctx.blocked_at((0, -1))
        # The pushed chain: resting grains pushed towards +x (or carrying a
        # rightward excess); its sliding body is the longest end part whose
        # total push exceeds its total friction.
        push_r = f.at_rest & ((f.carry_right > 0) | (f.push > 0))
        push_l = f.at_rest & ((f.carry_left > 0) | (f.push < 0))
        end_r, in_r, end_l, in_l, logp = self.bodies(ctx, f, push_r, push_l, vacant_right, vacant_left)
        squeezed = in_r & in_l[:, ::-1]
        # A train with a squeezed grain is cancelled: count squeezed grains per train.
        ok_r = _no_squeezed(in_r, end_r, squeezed)
        ok_l = _no_squeezed(in_l, end_l, squeezed[:, ::-1])
        head_r = in_r & (end_r == jnp.arange(occ.shape[1])) & ok_r
        head_l = (in_l & (end_l == jnp.arange(occ.shape[1])) & ok_l)[:, ::-1]
        choice = jnp.where(gravity > 0, gravity, jnp.where(head_r, SLIDE_RIGHT, jnp.where(head_l, SLIDE_LEFT, 0)))
        aux = (in_r & ok_r, end_r, (in_l & ok_l), end_l, f.contact_mu, logp)
        return choice.astype(jnp.int8), aux

    def bodies(self, ctx, f, push_r, push_l, vacant_right, vacant_left):
        """Sliding bodies towards +x and -x (the -x ones on flipped rows); exact Eq. 1."""
        end_r, in_r = _sliding_bodies(f.push - f.resist, push_r, vacant_right, f.load)
        end_l, in_l = _sliding_bodies((-f.push - f.resist)[:, ::-1], push_l[:, ::-1], vacant_left[:, ::-1],
                                      f.load[:, ::-1])
        return end_r, in_r, end_l, in_l, jnp.zeros((), f.load.dtype)

    def followers(self, ctx, aux, accepted):
        in_r, end_r, in_l, end_l, contact_mu, _ = aux
        go_r = in_r & jnp.take_along_axis(accepted[SLIDE_RIGHT - 1], end_r, axis=-1)
        acc_l = accepted[SLIDE_LEFT - 1][:, ::-1]
        go_l = (in_l & jnp.take_along_axis(acc_l, end_l, axis=-1))[:, ::-1]
        out = list(accepted)
        go_r, go_l = _carry_stacks(ctx, accepted, self.moves, go_r, go_l, contact_mu)
        out[SLIDE_RIGHT - 1] = go_r
        out[SLIDE_LEFT - 1] = go_l
        return out


def _run_claims(cand, train, free):
    """One row, moving towards +x: which candidates move, and the cell each run claims.

    ``cand``: grains that would be carried by +1; ``train``: grains of this
    row that already slide by +1 (accepted trains, head last); ``free``:
    cells no grain enters otherwise.  A maximal run of ``cand | train``
    moves when the cell just past its end is free or is its train head's own
    target.  Returns ``(ok, claim)``: per cell, does its run end at such a
    cell; and the free cells claimed by a run of candidates.
    """
    nx = cand.shape[-1]
    idx = jnp.arange(nx)
    member = cand | train
    end = jax.lax.cummin(jnp.where(member, nx, idx), axis=0, reverse=True)
    head_target = jnp.concatenate([jnp.zeros((1,), bool), train[:-1]])
    end_ok = jnp.concatenate([free | head_target, jnp.zeros((1,), bool)])  # index nx: off the domain
    ok = member & end_ok[end]
    claims = jnp.zeros((nx + 1,), bool).at[jnp.where(cand & ok, end, nx)].set(True)[:nx] & free
    return ok, claims


def _carry_stacks(ctx, accepted, moves, go_r, go_l, contact_mu):
    """Grains resting on a sliding grain slide with it (bottom-up over rows).

    A grain whose cell below (B) slides by +1 and that makes no move of its
    own is carried by +1 when (a) grain-grain friction holds it to the body
    at least as well as the body is held where it slides (mu_grain >= the
    body's contact mu: mu_floor for a body on the floor), and (b) the run of
    carried or sliding grains of its row that it belongs to ends at a free
    cell: vacant, not solid, and the target of no accepted move (or the
    target of that run's own train head).  Mirror for -1.  A free cell
    claimed from both sides goes to neither, so every cell receives at most
    one grain.
    """
    mu_grain = ctx.params["mu_grain"]
    occ = ctx.occ
    taken = functools.reduce(
        jnp.logical_or, [neighbour(a, tuple(-o for o in d), False) for a, d in zip(accepted, moves)]
    )
    busy = functools.reduce(jnp.logical_or, accepted) | go_r | go_l
    free = ~occ & ~taken
    if ctx.solid is not None:
        free = free & ~ctx.solid

    def row(carry, x):
        below_r, below_l, body_mu_r, body_mu_l = carry
        o, bz, fr, tr, tl, cmu = x
        cand_r = o & below_r & ~bz & (mu_grain >= body_mu_r)
        cand_l = o & below_l & ~bz & (mu_grain >= body_mu_l)
        ok_r, claim_r = _run_claims(cand_r, tr, fr)
        ok_l, claim_l = _run_claims(cand_l[::-1], tl[::-1], fr[::-1])
        ok_l, claim_l = ok_l[::-1], claim_l[::-1]
        clash = claim_r & claim_l
        nx = o.shape[0]
        idx = jnp.arange(nx)
        end_r = jax.lax.cummin(jnp.where(cand_r | tr, nx, idx), axis=0, reverse=True)
        end_l = nx - 1 - jax.lax.cummin(jnp.where((cand_l | tl)[::-1], nx, idx), axis=0, reverse=True)[::-1]
        clash_pad = jnp.concatenate([clash, jnp.zeros((1,), bool)])
        clash_pad_l = jnp.concatenate([jnp.zeros((1,), bool), clash])  # index shifted by one: -1 -> 0
        mv_r = tr | (cand_r & ok_r & ~clash_pad[end_r])
        mv_l = tl | (cand_l & ok_l & ~clash_pad_l[end_l + 1])
        # The body's contact mu rides up the stack; a train cell starts its own.
        mu_r = jnp.where(tr, cmu, body_mu_r)
        mu_l = jnp.where(tl, cmu, body_mu_l)
        return (mv_r, mv_l, mu_r, mu_l), (mv_r, mv_l)

    nx = occ.shape[1]
    zero = jnp.zeros((nx,), contact_mu.dtype)
    init = (jnp.zeros((nx,), bool), jnp.zeros((nx,), bool), zero, zero)
    _, (mv_r, mv_l) = jax.lax.scan(row, init, (occ, busy, free, go_r, go_l, contact_mu))
    return mv_r, mv_l


def _no_squeezed(in_train, end, squeezed):
    """Per cell: does the train it belongs to contain no squeezed grain?"""
    nx = in_train.shape[-1]
    # Squeezed grains of a train, summed at its head (the train's cells are
    # contiguous and end at ``end``): scatter-add then read back.
    counts = jnp.zeros(in_train.shape, jnp.int32)
    rows = jnp.arange(in_train.shape[0])[:, None]
    counts = counts.at[rows, jnp.where(in_train, end, nx - 1)].add((squeezed & in_train).astype(jnp.int32))
    return jnp.take_along_axis(counts, end, axis=-1) == 0


@dataclass(frozen=True)
class StochasticFrictionRule(FrictionRule):
    """The friction rule with random slide decisions (the score-function twin).

    Each pushed chain's body slides with probability sigmoid(E / tau), E its
    largest end-part excess over friction (see :func:`_random_bodies`);
    everything else (gravity, acceptance, carried stacks) is the exact rule.
    As tau -> 0 it becomes :data:`FRICTION`.  The step's ``aux[-1]`` is the
    log-probability of its decisions, differentiable in mu (and tau).
    Traced parameter ``tau`` (grain weights) joins the three mu.
    """

    extra_bits: int = 16

    @property
    def param_names(self):
        return ("mu_grain", "mu_floor", "mu_wall", "tau")

    def default_params(self):
        return dict(MEASURED_MU, tau=0.1)

    def check_param(self, name, value):
        if name == "tau":
            v = np.asarray(value, dtype=float)
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"tau must be finite and > 0, got {value}")
        else:
            check_mu(name, value)

    def bodies(self, ctx, f, push_r, push_l, vacant_right, vacant_left):
        u = (ctx.extra.astype(jnp.float32) + 0.5) / float(1 << self.extra_bits)
        tau = ctx.params["tau"]
        end_r, in_r, lp_r = _random_bodies(f.push - f.resist, push_r, vacant_right, f.load, u, tau)
        end_l, in_l, lp_l = _random_bodies((-f.push - f.resist)[:, ::-1], push_l[:, ::-1], vacant_left[:, ::-1],
                                           f.load[:, ::-1], u[:, ::-1], tau)
        return end_r, in_r, end_l, in_l, lp_r + lp_l


FRICTION = FrictionRule(
    name="friction",
    moves=((-1, 0), (-1, -1), (-1, 1), (0, 1), (0, -1)),
    ranks=(0, 1, 1, 2, 2),
)

STOCHASTIC_FRICTION = StochasticFrictionRule(
    name="friction-stochastic",
    moves=FRICTION.moves,
    ranks=FRICTION.ranks,
)
