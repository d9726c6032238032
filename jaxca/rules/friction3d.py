"""Section 4 on a cubic lattice: 3D Moore gravity plus H > F = mu N with H a 2-vector.

The 2D friction rule (:mod:`jaxca.rules.friction`) taken to three
dimensions, axes (z, x, y).  Every step, on the old state:

1. **Gravity first.**  Every grain the 3D Moore rule
   (:mod:`jaxca.rules.moore3d`) moves proposes that move, unchanged.
2. **Forces.**  :func:`jaxca.forces3d.force_pass3d` gives N, the push
   ``(D_x, D_y)`` and the carries along x and y of the resting grains.
3. **Slides along the force.**  Along every x-line and every y-line of a
   layer the 2D construction runs unchanged: a pushed chain of resting
   grains ending next to a vacant cell, and its sliding body (train), the
   longest end part with total push above total friction (Eq. 1 on the
   body, :func:`jaxca.rules.friction._sliding_bodies`, with the step
   thrust added to the push).  A grain in a +a and a -a train at once is
   squeezed and both trains are cancelled, as in 2D.
4. **One direction per grain.**  A grain in an x-train and a y-train at once
   slides along the axis its force points along: the one with the larger
   ``|D_a| + c_+a + c_-a`` (its push and the carries through it); an exact
   tie goes to x or y on a fair random bit (the low bit of the grain's
   Moore coin, unused by a resting grain).  The train along the other axis
   is cancelled.  So every grain slides in at most one of the four
   directions +x, -x, +y, -y.
5. **Accept**: gravity first (ranks 0, 1, 2 of the 3D Moore rule), then the
   four slides (rank 3), random tie-breaks inside a rank.
6. **Trains move as one body**; **stacks ride on a sliding body**: a grain
   with no move of its own resting on a grain that slides (B slides) is
   carried the same way when mu_grain >= the body's contact mu and its run
   along that direction ends at a free cell; a free cell claimed from two
   or more directions goes to none (:func:`_carry_stacks3d`, bottom-up over
   layers).  Mass is exact.

Move indices: 1-9 the 3D Moore moves; 10 slide +x, 11 -x, 12 +y, 13 -y.
With mu -> infinity no train forms and the rule is the 3D Moore rule bit
for bit: its random fields come first in the same layout.  Traced
parameters: ``mu_grain``, ``mu_floor``, ``mu_wall`` (only where the scene
has solid cells).

:data:`STOCHASTIC_FRICTION3D` is the 3D score-function twin: the same rule
with every chain's slide decision drawn with probability sigmoid(E / tau)
(:class:`StochasticFriction3DRule`, used by :mod:`calibrate.score`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxca.forces3d import EDGE_DIRS, force_pass3d
from jaxca.lattice import neighbour
from jaxca.rules.friction import (FrictionRule, StochasticFrictionRule, _no_squeezed, _random_bodies,
                                  _sliding_bodies)
from jaxca.rules.moore3d import MOVES_3D, RANKS_3D, moore3d_choice

SLIDES_3D = tuple((0,) + d for d in EDGE_DIRS)
"""Slide offsets +x, -x, +y, -y (moves 10-13)."""
FIRST_SLIDE = len(MOVES_3D) + 1


def _lines(a, axis):
    """``(nz, nx, ny)`` -> ``(lines, n_axis)``: every line along ``axis`` (1 = x, 2 = y) as a row."""
    a = jnp.moveaxis(a, axis, -1)
    return a.reshape(-1, a.shape[-1])


def _unlines(a, shape, axis):
    """Inverse of :func:`_lines`."""
    moved = [s for i, s in enumerate(shape) if i != axis] + [shape[axis]]
    return jnp.moveaxis(a.reshape(moved), -1, axis)


flip = lambda a: a[..., ::-1]


@dataclass(frozen=True)
class Friction3DRule(FrictionRule):
    """The friction rule on a cubic lattice (module docstring)."""

    def forces(self, ctx):
        if ctx.glued is not None or "tilt_deg" in ctx.params:
            raise ValueError("the 3D friction rule has no tilt test or glued cells; use a 2D scene")
        p = ctx.params
        f = force_pass3d(ctx.occ, ctx.solid, p["mu_grain"], p["mu_floor"],
                         p["mu_wall"] if ctx.solid is not None else None, k=self.push_k)
        if self.step_thrust:
            f = f._replace(push=f.push + f.step_thrust)
        return f

    def _bodies(self, ctx, excess, pushed, vacant_next, load, axis, flipped):
        """Sliding bodies along one line view (+a, or -a on flipped lines): ``(end, member, logp)``.

        The exact Eq. 1 body; no random decision, so ``logp`` is 0.
        """
        end, member = _sliding_bodies(excess, pushed, vacant_next, load)
        return end, member, jnp.zeros((), load.dtype)

    def _trains(self, ctx, f, axis):
        """Trains along one axis, in the line view: ``((in_p, end_p, in_m, end_m), logp)`` (-a ones flipped)."""
        a = axis - 1
        L = lambda x: _lines(x, axis)
        push, resist, load, rest = L(f.push[a]), L(f.resist), L(f.load), L(f.at_rest)
        c_p, c_m = L(f.carry[2 * a]), L(f.carry[2 * a + 1])
        off = [0, 0, 0]
        off[axis] = 1
        vac_p = L(~ctx.blocked_at(tuple(off)))
        vac_m = L(~ctx.blocked_at(tuple(-o for o in off)))
        push_p = rest & ((c_p > 0) | (push > 0))
        push_m = rest & ((c_m > 0) | (push < 0))
        end_p, in_p, lp_p = self._bodies(ctx, push - resist, push_p, vac_p, load, axis, False)
        end_m, in_m, lp_m = self._bodies(ctx, flip(-push - resist), flip(push_m), flip(vac_m), flip(load), axis, True)
        squeezed = in_p & flip(in_m)
        in_p = in_p & _no_squeezed(in_p, end_p, squeezed)
        in_m = in_m & _no_squeezed(in_m, end_m, flip(squeezed))
        return (in_p, end_p, in_m, end_m), lp_p + lp_m

    def propose(self, ctx):
        occ = ctx.occ
        shape = occ.shape
        gravity = moore3d_choice(occ, ctx.blocked_at, ctx.coin)
        f = self.forces(ctx)
        trains, logps = zip(*[self._trains(ctx, f, axis) for axis in (1, 2)])
        member = [_unlines(t[0], shape, ax) | _unlines(flip(t[2]), shape, ax) for t, ax in zip(trains, (1, 2))]
        score = [jnp.abs(f.push[a]) + f.carry[2 * a] + f.carry[2 * a + 1] for a in (0, 1)]
        prefer_x = (score[0] > score[1]) | ((score[0] == score[1]) & ((ctx.coin & 1) == 1))
        both = member[0] & member[1]
        lose = [both & ~prefer_x, both & prefer_x]
        choice = gravity
        aux = []
        for a, (axis, (in_p, end_p, in_m, end_m)) in enumerate(zip((1, 2), trains)):
            lost = _lines(lose[a], axis)
            in_p = in_p & _no_squeezed(in_p, end_p, lost)
            in_m = in_m & _no_squeezed(in_m, end_m, flip(lost))
            idx = jnp.arange(in_p.shape[-1])
            head_p = _unlines(in_p & (end_p == idx), shape, axis)
            head_m = _unlines(flip(in_m & (end_m == idx)), shape, axis)
            choice = jnp.where(choice > 0, choice, jnp.where(head_p, FIRST_SLIDE + 2 * a,
                                                             jnp.where(head_m, FIRST_SLIDE + 2 * a + 1, 0)))
            aux.append((in_p, end_p, in_m, end_m))
        return choice.astype(jnp.int8), (tuple(aux), f.contact_mu, logps[0] + logps[1])

    def followers(self, ctx, aux, accepted):
        trains, contact_mu, _ = aux
        shape = ctx.occ.shape
        goes = []
        for a, (axis, (in_p, end_p, in_m, end_m)) in enumerate(zip((1, 2), trains)):
            acc_p = _lines(accepted[FIRST_SLIDE - 1 + 2 * a], axis)
            acc_m = flip(_lines(accepted[FIRST_SLIDE + 2 * a], axis))
            goes.append(_unlines(in_p & jnp.take_along_axis(acc_p, end_p, axis=-1), shape, axis))
            goes.append(_unlines(flip(in_m & jnp.take_along_axis(acc_m, end_m, axis=-1)), shape, axis))
        out = list(accepted)
        out[FIRST_SLIDE - 1:] = _carry_stacks3d(ctx, accepted, self.moves, goes, contact_mu)
        return out


def _run_lines(cand, train, free):
    """Runs moving towards +last axis, batched over leading axes: ``(ok, claim, end)``.

    The 3D form of :func:`jaxca.rules.friction._run_claims`: a maximal run of
    ``cand | train`` moves when the cell just past it (``end``, ``n`` past
    the domain) is free or its train head's own target; ``claim`` marks the
    free cells that a run holding candidates moves into.
    """
    n = cand.shape[-1]
    idx = jnp.arange(n)
    member = cand | train
    end = jax.lax.cummin(jnp.where(member, n, idx), axis=member.ndim - 1, reverse=True)
    pad = jnp.zeros(member.shape[:-1] + (1,), bool)
    head_target = jnp.concatenate([pad, train[..., :-1]], axis=-1)
    end_ok = jnp.concatenate([free | head_target, pad], axis=-1)
    ok = member & jnp.take_along_axis(end_ok, end, axis=-1)
    # Does the run up to x hold a candidate?  Count candidates since the last non-member cell.
    cs = jnp.cumsum(cand.astype(jnp.int32), axis=-1)
    last_non = jax.lax.cummax(jnp.where(member, -1, idx), axis=member.ndim - 1)
    before = jnp.where(last_non >= 0, jnp.take_along_axis(cs, jnp.maximum(last_non, 0), axis=-1), 0)
    has = member & (cs - before > 0)
    claim = free & jnp.concatenate([pad, has[..., :-1]], axis=-1)
    return ok, claim, end


def _carry_stacks3d(ctx, accepted, moves, goes, contact_mu):
    """Grains resting on a sliding grain slide with it, bottom-up over layers (module docstring, step 6).

    ``goes``: the train movers ``[+x, -x, +y, -y]``.  Returns the movers of
    the four slide moves, trains and carried stacks together.
    """
    mu_grain = ctx.params["mu_grain"]
    occ = ctx.occ
    taken = functools.reduce(
        jnp.logical_or, [neighbour(a, tuple(-o for o in d), False) for a, d in zip(accepted, moves)])
    busy = functools.reduce(jnp.logical_or, list(accepted) + list(goes))
    free = ~occ & ~taken
    if ctx.solid is not None:
        free = free & ~ctx.solid

    # Layer views: direction j (+x, -x, +y, -y) moves along layer axis 0 or 1, flipped for -.
    def view(a, j):
        a = jnp.moveaxis(a, 0 if j < 2 else 1, -1)
        return a[..., ::-1] if j % 2 else a

    def unview(a, j):
        a = a[..., ::-1] if j % 2 else a
        return jnp.moveaxis(a, -1, 0 if j < 2 else 1)

    def layer(carry, x):
        belows, mus = carry
        o, bz, fr, trains, cmu = x
        cands = [o & b & ~bz & (mu_grain >= m) for b, m in zip(belows, mus)]
        runs = [_run_lines(view(c, j), view(t, j), view(fr, j)) for j, (c, t) in enumerate(zip(cands, trains))]
        claims = sum(unview(r[1], j).astype(jnp.int32) for j, r in enumerate(runs))
        clash = claims > 1
        moving = []
        for j, ((ok, _, end), c, t) in enumerate(zip(runs, cands, trains)):
            cl = view(clash, j)
            cl = jnp.concatenate([cl, jnp.zeros(cl.shape[:-1] + (1,), bool)], axis=-1)
            moving.append(t | (c & unview(ok & ~jnp.take_along_axis(cl, end, axis=-1), j)))
        new_mus = [jnp.where(t, cmu, m) for t, m in zip(trains, mus)]
        return (moving, new_mus), jnp.stack(moving)

    nz, nx, ny = occ.shape
    zb = [jnp.zeros((nx, ny), bool)] * 4
    zm = [jnp.zeros((nx, ny), contact_mu.dtype)] * 4
    _, mv = jax.lax.scan(layer, (zb, zm), (occ, busy, free, jnp.stack(goes, axis=1), contact_mu))
    return [mv[:, j] for j in range(4)]


@dataclass(frozen=True)
class StochasticFriction3DRule(Friction3DRule, StochasticFrictionRule):
    """The 3D friction rule with random slide decisions (the 3D score-function twin).

    As :class:`jaxca.rules.friction.StochasticFrictionRule` in 2D: every
    pushed chain along an x-line or a y-line slides with probability
    sigmoid(E / tau), E its largest end-part excess over friction
    (:func:`jaxca.rules.friction._random_bodies`).  The decisions along x
    and along y draw on independent 16-bit uniforms (the low and the high
    half of the extra 32-bit plane), so a corner grain heading an x-chain
    and a y-chain makes two independent decisions, and ``aux[-1]``, the
    summed log-probability, is that of the sampled decisions.  (The +a and
    -a views of a line share a half, but no cell heads chains both ways: its
    two neighbours on the line would be vacant, so no grain pushing it is at
    rest, and its push and both carries along the line are 0.)  Squeezed
    and cross-axis trains are then cancelled as in the exact rule.  Traced
    ``tau`` (grain weights) joins the three mu; as tau -> 0 the rule
    becomes :data:`FRICTION3D` (same random fields, the extra plane last).
    """

    extra_bits: int = 32

    def _bodies(self, ctx, excess, pushed, vacant_next, load, axis, flipped):
        half = (ctx.extra >> (16 * (axis - 1))) & 0xFFFF
        u = _lines((half.astype(jnp.float32) + 0.5) / 65536.0, axis)
        return _random_bodies(excess, pushed, vacant_next, load, flip(u) if flipped else u, ctx.params["tau"])


FRICTION3D = Friction3DRule(
    name="friction3d",
    moves=MOVES_3D + SLIDES_3D,
    ranks=RANKS_3D + (3, 3, 3, 3),
    ndim=3,
    coin_bits=16,
)

STOCHASTIC_FRICTION3D = StochasticFriction3DRule(
    name="friction3d-stochastic",
    moves=FRICTION3D.moves,
    ranks=FRICTION3D.ranks,
    ndim=3,
    coin_bits=16,
)
