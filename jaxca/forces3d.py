"""Section 4 on a cubic lattice: vertical load N, the horizontal force as a 2-vector, F = mu N.

The 3D force pass of :class:`jaxca.rules.friction3d.Friction3DRule`.  It is
the 2D pass of :mod:`jaxca.forces` (read that docstring first, and
``docs/friction-model.md``) with the row replaced by a layer and the
horizontal force H by the 2-vector ``(H_x, H_y)``.  Axes: 0 counts layers up
from the floor, 1 is x, 2 is y; loads are in grain weights.

**Who carries load.**  A grain is *at rest* when the cell below (B) and all
eight cells around B are blocked (grain, solid, floor or domain edge):
exactly the grains the 3D Moore rule (:mod:`jaxca.rules.moore3d`) leaves in
place.  A grain with B blocked and a vacant diagonal *lies* on B and hands
its whole load straight down; a grain with B vacant carries nothing.

**Load and push shares.**  A grain at rest is split into four quarter-grains,
one in the groove between B and each edge-adjacent diagonal support
``(-1, +-1, 0)``, ``(-1, 0, +-1)`` (the 2D half-grains of Fig. 5, one per
horizontal direction).  Half of the load goes to B, ``N / 8`` to each edge
diagonal; each quarter presses its diagonal outward along the line of
centres, at 45 degrees, with ``k N / 8`` (``k`` as in 2D).  The total
outward push of a grain is ``k N / 2``, as in 2D; it is spread over four
directions instead of two, and cancels for a grain with equal loads on all
sides.  Corner supports take no share (their contact is sqrt(2) further).

**Friction and travelling forces** (Eq. 1, F = mu N, per axis).  A resting
grain receives ``D = (D_x, D_y)`` from the grains above.  Its base resists
up to ``C = mu N`` along each horizontal axis (mu_floor on a solid below,
mu_grain on a grain): the friction region is the square ``|H_x| <= mu N,
|H_y| <= mu N``, exact for forces along the lattice axes and up to sqrt(2)
too strong along a diagonal, the same axis-versus-diagonal trade-off as the
cubic lattice's moves.  What the base cannot hold is handed on along the
x-line and the y-line through the grain by the 2D Lindley recursions
(:func:`jaxca.forces._lindley`), one pair per axis::

    c_+a(i) = max(0, c_+a(i-1) + D_a(i) - C(i))    (a = x, y)
    c_-a(i) = max(0, c_-a(i+1) - D_a(i) - C(i))

reset at every cell that is not a resting grain.  The part the base holds,
``T_a = D_a + c_+a(i-1) - c_-a(i+1) - c_+a(i) + c_-a(i)``, is handed down
with the load: half to B, 1/8 to each edge diagonal.  A carry that reaches
a solid side cell presses on it (normal force E) and wall friction holds up
to ``mu_wall E`` of the grain's load (Janssen), as in 2D.

**Step thrust** ``W tan(beta)``: the 2D step of :func:`jaxca.forces._step_slope`
taken along every x-line and every y-line of a layer; an output for the
rule's Eq. 1 test only, not handed down.

Not covered in 3D: the tilt test and glued cells (a clear error from the
rule).  Shapes: every per-cell output is ``(nz, nx, ny)``; one ``lax.scan``
over layers from the top.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxca.forces import PUSH_K, _lindley, _step_slope
from jaxca.lattice import neighbour

AROUND = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
"""The eight cells around B within a layer (dx, dy)."""
EDGE_DIRS = ((1, 0), (-1, 0), (0, 1), (0, -1))
"""Horizontal directions +x, -x, +y, -y: the edge diagonals and the slide directions, in this order."""


class Forces3D(NamedTuple):
    """Output of :func:`force_pass3d` (grain weights; per-cell arrays ``(nz, nx, ny)``)."""

    load: jnp.ndarray  # N at the base of every grain (0 elsewhere)
    push: jnp.ndarray  # (2, nz, nx, ny): D_x, D_y on every resting grain
    resist: jnp.ndarray  # C = mu N per axis, resting grains
    carry: jnp.ndarray  # (4, nz, nx, ny): c_+x, c_-x, c_+y, c_-y
    at_rest: jnp.ndarray  # bool
    floor: jnp.ndarray  # (nx, ny) vertical reaction of the floor per column
    absorbed: jnp.ndarray  # scalar: vertical load taken by other solids and the domain's sides
    wall: jnp.ndarray  # scalar: vertical load held by wall friction
    contact_mu: jnp.ndarray  # mu of each cell's contact with the cell below
    step_thrust: jnp.ndarray  # (2, nz, nx, ny): W tan(beta) along x and y, signed


def along(fn, axis, reverse, *arrays):
    """Apply a last-axis recursion ``fn(*arrays)`` along ``axis`` of each array, walking backwards if ``reverse``."""
    def view(a):
        a = jnp.moveaxis(a, axis, -1)
        return a[..., ::-1] if reverse else a

    out = fn(*(view(a) for a in arrays))
    return jnp.moveaxis(out[..., ::-1] if reverse else out, -1, axis)


def _thrust(blocked, grain_below, blocked_below):
    """Step thrust slopes of one layer along x and along y: ``(2, nx, ny)``."""
    tx = jax.vmap(_step_slope, in_axes=1, out_axes=1)(blocked, grain_below, blocked_below)
    ty = jax.vmap(_step_slope, in_axes=0, out_axes=0)(blocked, grain_below, blocked_below)
    return jnp.stack([tx, ty])


def force_pass3d(occ, solid, mu_grain, mu_floor, mu_wall=None, *, k: float = PUSH_K) -> Forces3D:
    """Loads and horizontal forces of a 3D lattice (module docstring).

    Args:
      occ: bool ``(nz, nx, ny)`` grains.
      solid: bool ``(nz, nx, ny)`` solid cells, or ``None`` (no wall term traced).
      mu_grain, mu_floor: traced scalars.
      mu_wall: grain-wall coefficient; ignored when ``solid`` is ``None``.
      k: half-grain geometry constant, static.
    """
    nz, nx, ny = occ.shape
    dtype = jnp.result_type(mu_grain, mu_floor, jnp.float32)
    has_solid = solid is not None
    solid_ = solid if has_solid else jnp.zeros_like(occ)
    blocked = occ | solid_
    ones = jnp.ones((1, nx, ny), bool)
    below_blocked = jnp.concatenate([ones, blocked[:-1]], axis=0)
    below_solid = jnp.concatenate([ones, solid_[:-1]], axis=0)
    below_grain = jnp.concatenate([~ones, occ[:-1]], axis=0)
    xs = jax.tree.map(lambda a: a[::-1], (occ, solid_, below_blocked, below_solid, below_grain))
    nb = lambda a, d, fill: neighbour(a, d, fill)

    def layer(carry, x):
        v_in, h_in = carry  # (nx, ny), (2, nx, ny)
        o, s, bb, bs, bgr = x
        rest9 = bb
        for d in AROUND:
            rest9 = rest9 & nb(bb, d, True)
        at_rest = o & rest9
        lies = o & bb & ~at_rest
        n = jnp.where(o, 1.0 + v_in, 0.0).astype(dtype)
        d = jnp.where(at_rest, h_in, 0.0)
        mu = jnp.where(bs, mu_floor, mu_grain).astype(dtype)
        c = jnp.where(at_rest, mu * n, 0.0)
        carries, shear = [], []
        for a in (0, 1):
            c_p = along(_lindley, a, False, d[a] - c, at_rest)
            c_m = along(_lindley, a, True, -d[a] - c, at_rest)
            back = tuple(-1 if i == a else 0 for i in (0, 1))
            fwd = tuple(-o_ for o_ in back)
            shear.append(jnp.where(at_rest, d[a] + nb(c_p, back, 0.0) - nb(c_m, fwd, 0.0) - c_p + c_m, 0.0))
            carries += [c_p, c_m]
        if has_solid and mu_wall is not None:
            # Normal force on a wall: a carry that reaches a solid side cell.
            e = sum(jnp.where(nb(s, dd, False), cc, 0.0) for dd, cc in zip(EDGE_DIRS, carries))
            held = jnp.minimum(mu_wall * e, n)
        else:
            held = jnp.zeros_like(n)
        n_down = n - held
        rest_n = jnp.where(at_rest, n_down, 0.0)
        v_b = jnp.where(lies, n_down, rest_n / 2)
        v_side = rest_n / 8
        h_side = [shear[0] / 8, shear[1] / 8]
        v_at = v_b
        h_at = [shear[0] / 2, shear[1] / 2]
        for dd in EDGE_DIRS:
            src = (-dd[0], -dd[1])  # the grain that hands this share down sits at c - dd
            v_at = v_at + nb(v_side, src, 0.0)
            for a in (0, 1):
                h = h_side[a] + (k * dd[a]) * v_side
                h_at[a] = h_at[a] + nb(h, src, 0.0)
        # Shares that fall outside the domain's sides go to its edges.
        edge = 4 * jnp.sum(v_side) - sum(jnp.sum(nb(v_side, (-dd[0], -dd[1]), 0.0)) for dd in EDGE_DIRS)
        v_next = jnp.where(bgr, v_at, 0.0)
        h_next = jnp.where(bgr, jnp.stack(h_at), 0.0)
        to_solid = jnp.where(bgr, 0.0, v_at)
        t_step = jnp.where(at_rest, _thrust(o | s, bgr, bb), 0.0).astype(dtype)
        out = (n, d, c, jnp.stack(carries), at_rest, to_solid, edge, jnp.sum(held), mu, t_step)
        return (v_next, h_next), out

    init = (jnp.zeros((nx, ny), dtype), jnp.zeros((2, nx, ny), dtype))
    _, outs = jax.lax.scan(layer, init, xs)
    n, d, c, carry, at_rest, to_solid, edge, held, mu, t_step = jax.tree.map(lambda a: a[::-1], outs)
    lead = lambda a: jnp.moveaxis(a, 1, 0)  # (nz, m, nx, ny) -> (m, nz, nx, ny)
    floor = to_solid[0]
    absorbed = jnp.sum(to_solid[1:]) + jnp.sum(edge)
    return Forces3D(n, lead(d), c, lead(carry), at_rest, floor, absorbed, jnp.sum(held), mu, lead(t_step))
