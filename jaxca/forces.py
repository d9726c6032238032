"""Section 4 of the paper: vertical load N, horizontal force H, and F = mu N.

This module is the force pass of the friction rule, written once over the
lattice's horizontal axes: a 2D lattice ``(nz, nx)`` has one, a cubic
lattice ``(nz, nx, ny)`` two (the way jax-md writes a space once over its
``spatial_dimension``).  Axis 0 counts layers up from the floor.  The
paper's Figs. 4-7 (the "half-grain" arrangements) are missing from the
text, so the model below is a reconstruction; ``docs/friction-model.md``
gives the derivation and every assumption (section 10 for the cubic
lattice).  In short, with ``A`` the number of horizontal axes:

**Who carries load.**  A grain is *at rest* when the cell below (B) and all
cells around B in its layer (the two lower diagonals DL, DR in 2D; the eight
in 3D) are blocked (grain, solid, floor or domain edge): exactly the grains
the Moore rule (Table 2, or :mod:`jaxca.rules.moore3d`) leaves in place.  A
grain with B blocked but a vacant diagonal *lies* on B and hands its whole
load straight down; a grain with B vacant is falling and carries nothing.

**Vertical load** (the weight W = cos(theta) of each grain, 1 untilted)::

    N = W + V_in

where ``V_in`` is what the grains above hand down.  A grain at rest is split
into ``2 A`` part-grains (the half-grains of Fig. 5 in 2D, quarter-grains in
3D), one in the groove between B and each edge-adjacent diagonal support
(one per horizontal direction +a, -a).  Half of the load goes to B,
``N / (4 A)`` to each edge diagonal (N/4 in 2D, N/8 in 3D); corner supports
of the cubic lattice take no share.

**Horizontal push of the parts** (Fig. 6).  A part presses its diagonal
support along the line joining the centres of diagonal Moore neighbours, at
45 degrees: its horizontal component equals its vertical one, so the
geometry constant is ``k = tan(45 deg) = 1``: the diagonal in direction
``s = +-1`` along axis a is pushed by ``s k N / (4 A)`` along a, B by
nothing.  (Reading the half-grain as sitting in the groove half a cell
sideways gives k = 1/2 instead; ``docs/friction-model.md`` records both.)

**Friction and travelling forces** (Eq. 1, F = mu N, per axis).  A resting
grain receives ``D_a = H_in,a + W_h`` (pushes from above plus, 2D only, the
tilt component W_h = sin(theta)).  Its base resists up to ``C = mu N``
along each axis, mu = mu_floor if B is solid (the floor, a funnel step) and
mu_grain if B is a grain or a glued cell (:func:`contact_mu`).  What the
base cannot hold is handed on to the next grain along the line, which adds
its own push and resists in turn (a Lindley recursion along every line of
the layer)::

    c_+a(i) = max(0, c_+a(i-1) + D_a(i) - C(i))      (carry towards +a)
    c_-a(i) = max(0, c_-a(i+1) - D_a(i) - C(i))      (carry towards -a)

reset to 0 at every cell that is not a resting grain.  The part the base
holds, ``T_a = D_a + c_+a(i-1) - c_-a(i+1) - c_+a(i) + c_-a(i)``, is carried
down with the load: half to B, ``1 / (4 A)`` to each edge diagonal.  A
carry that reaches a vacant cell moves the chain (see
:mod:`jaxca.rules.friction`); one that reaches a wall presses on it with
normal force E = c, and wall friction holds up to ``mu_wall E`` of the
grain's load (Janssen); one that reaches a solid or a moving grain is
absorbed.  In 3D the friction region is the square ``|H_x|, |H_y| <= mu N``
(docs/friction-model.md section 10).

**Step thrust** (:func:`step_slopes`): W tan(beta) of each resting grain at
the edge of a step of slope tan(beta) = 1/m, along every line.  It is an
output only; the rule adds it to D for the Eq. 1 test of sliding bodies,
and it is not handed down (``docs/friction-model.md`` section 6a).

**One pass for the exact rule and the relaxed twin.**  :func:`force_layers`
is written on *mask arithmetic*: a mask is either bool (the exact rule:
``mask(m, a) = where(m, a, 0)``, ``m & n``) or a probability (the
soft-probability twin of :mod:`jaxca.twin.friction`: ``m * a``, ``m * n``),
and the Lindley recursion is passed in (the exact reset walk
:func:`lindley`, or the twin's pass-through walk with its hand-written
gradient).  On bool masks every product it forms is the exact pass's value
bit for bit.

**Rounding of D - mu N.**  Floating-point results here are compared bit for
bit with the independent NumPy oracle (:mod:`jaxca.baseline`) and with
golden trajectories.  XLA's CPU compiler contracts a multiply that feeds a
subtraction in the same fused kernel into one fused multiply-add (one
rounding).  The oracle and the goldens have the cubic lattice's carry input
``D - mu N`` rounded once (``jaxca.baseline._fms``) and the 2D one rounded
twice (``mu N`` first), as the two passes compiled before they were one.
:func:`force_layers` keeps both on purpose, by the static ``fused`` flag:
``fused=True`` writes ``D - mask(rho, mu) * N`` with the product feeding
the subtraction in one fused kernel, which XLA contracts; ``fused=False``
hands ``D`` and ``C = mu N`` to the Lindley walk separately and subtracts
inside its loop body (:func:`lindley`'s ``less``), where ``C`` is already a
rounded array.  (``lax.optimization_barrier`` does not do this: XLA removes
it before fusion, and the product is contracted all the same.)
:func:`force_pass` uses ``fused = (A > 1)``.  The gather sums are likewise
written in the oracle's order (:func:`gather_order`): float addition is not
associative.

Shapes: per-cell outputs are ``(nz, nx)`` or ``(nz, nx, ny)`` float,
per-axis ones carry a leading axis of length ``A`` (``2 A`` for the
carries); loads are in units of one grain's weight.  One ``lax.scan`` over
layers from the top, with sequential walks along each line for the carries.
"""
from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxca.lattice import grouped, line_unview, line_view, neighbour, scan_x, shift_x

PUSH_K = 1.0
"""Geometry constant k = tan(alpha) of the half-grain contact: 45 degrees, the
direction joining diagonal Moore neighbours."""


# ---------------------------------------------------------------- directions
def directions(n_axes):
    """The horizontal directions ``(axis, sign)``: +a then -a for each axis (2D: +x, -x; 3D: +x, -x, +y, -y).

    The order of the carries, the wall term and the slide moves.
    """
    return tuple((a, s) for a in range(n_axes) for s in (1, -1))


def offset(ndim, axis, step):
    """The offset of ``step`` cells along ``axis`` of an ``ndim``-D array (a layer, or the whole lattice)."""
    return tuple(step if i == axis else 0 for i in range(ndim))


def around(n_axes):
    """The cells around B within a layer (2D: DL, DR; 3D: all eight), as layer offsets."""
    return tuple(d for d in itertools.product((-1, 0, 1), repeat=n_axes) if any(d))


def gather_order(n_axes):
    """The order the edge-diagonal shares are summed at the cell that receives them.

    The oracle's (and the golden trajectories') order: -x then +x in 2D,
    +x, -x, +y, -y on the cubic lattice (float sums are not associative).
    """
    return ((0, -1), (0, 1)) if n_axes == 1 else directions(n_axes)


# ---------------------------------------------------------------- mask arithmetic
def mask(m, a):
    """``a`` where the mask holds, 0 elsewhere: ``where(m, a, 0)`` for a bool mask, ``m * a`` for a probability."""
    return jnp.where(m, a, 0.0) if m.dtype == bool else m * a


def both(m, n):
    """Both masks: ``m & n`` (bool) or ``m * n`` (independent probabilities)."""
    return m & n if m.dtype == bool else m * n


def but_not(m, n):
    """``m`` and not ``n``, for ``n`` implying ``m``: ``m & ~n`` (bool) or ``m - n`` (probabilities)."""
    return m & ~n if m.dtype == bool else m - n


def lindley(a, member, less=None):
    """c(x) = max(0, c(x-1) + a(x)) along the last axis, reset to 0 where ~member (sequential walk).

    With ``less``, the walk's input is ``a(x) - less(x)``, subtracted inside
    the walk: both arrays are materialised before it, so a product behind
    ``less`` is rounded before the subtraction (no fused multiply-add; see
    the module docstring).
    """

    def f(c, x):
        step = x[0] if less is None else x[0] - x[2]
        c = jnp.where(x[1], jnp.maximum(c + step, 0.0), 0.0)
        return c, c

    return scan_x(f, jnp.zeros_like(a[..., 0]), (a, member) if less is None else (a, member, less))


def along(fn, axis, reverse, *arrays):
    """Apply a last-axis recursion ``fn(*arrays)`` along ``axis`` of each array, walking backwards if ``reverse``.

    ``fn`` runs on the line views (:func:`jaxca.lattice.line_view`) and its
    result is returned in the arrays' own frame.
    """
    out = fn(*(line_view(a, axis, reverse) for a in arrays))
    return line_unview(out, axis, reverse)


# ---------------------------------------------------------------- step thrust
def terraces(grain_below, blocked_below, reverse):
    """Along the last axis: the length of the run of grains below that starts at x, and whether it drops.

    ``grain_below``, ``blocked_below``: bool ``(..., nx)``, the cell below
    each cell holds a grain (or glued cell) / is blocked.  Walking towards
    -x (``reverse``, the run from x towards +x) or +x (from x towards -x):
    returns ``(length, drop)``, int32 and bool ``(..., nx)``: ``length``
    counts the grains of the row below from x on (0 where the cell below x
    holds none), and ``drop`` says the run ends at a vacant cell below, not
    at a solid or at the domain's edge.  One sequential walk (exact).
    """
    def walk(c, x):
        n, d = c
        g, v = x
        n = jnp.where(g, n + 1, 0)
        d = jnp.where(g, d, v)
        return (n, d), (n, d)

    init = (jnp.zeros(grain_below.shape[:-1], jnp.int32), jnp.zeros(grain_below.shape[:-1], bool))
    return scan_x(walk, init, (grain_below, ~blocked_below), reverse=reverse)


def _step_slope(blocked_row, grain_below, blocked_below):
    """tan(beta) of the step each grain of a row stands on, signed (+ is +x); rows ``(..., nx)``.

    A grain whose side cell towards +x is vacant, while the cells below
    from its DR on are a terrace of ``m >= 1`` grains that ends at a vacant
    cell, stands at the edge of a step: the surface falls one cell over
    those ``m`` cells, so its slope is tan(beta) = 1/m (m = 1 is the
    lattice's 45-degree flank).  A terrace that ends at a solid or at the
    domain edge is no step down (no slope).  Mirror for -x; a grain open on
    both sides gets the difference.
    """
    n_r, drop_r = terraces(grain_below, blocked_below, reverse=True)
    n_l, drop_l = terraces(grain_below, blocked_below, reverse=False)
    m_r = shift_x(jnp.where(drop_r, n_r, 0), 1, 0)
    m_l = shift_x(jnp.where(drop_l, n_l, 0), -1, 0)
    open_r = ~shift_x(blocked_row, 1, True)
    open_l = ~shift_x(blocked_row, -1, True)
    t_r = jnp.where(open_r & (m_r > 0), 1.0 / jnp.maximum(m_r, 1), 0.0)
    t_l = jnp.where(open_l & (m_l > 0), 1.0 / jnp.maximum(m_l, 1), 0.0)
    return t_r - t_l


def step_slopes(blocked, grain_below, blocked_below):
    """Signed step slopes tan(beta) along every horizontal axis: ``(A, nz, *horizontal)`` float.

    :func:`_step_slope` on every line of every layer (the lines of every
    axis at once where their shapes agree); inputs bool ``(nz,
    *horizontal)``: the blocked cells, the grains (or glued cells) below
    each cell and the blocked cells below each cell.
    """
    axes = range(1, blocked.ndim)
    lines = [[line_view(a, axis) for axis in axes] for a in (blocked, grain_below, blocked_below)]
    slopes = grouped(_step_slope, *lines)
    return jnp.stack([line_unview(sl, axis) for sl, axis in zip(slopes, axes)])


# ---------------------------------------------------------------- the pass
def contact_mu(below_solid, mu_grain, mu_floor, dtype, factor=None):
    """mu of each cell's contact with the cell below: mu_floor on a solid (or the floor), else mu_grain.

    The one place a cell's friction coefficient is read (glued cells count
    as grains: pass ``below_solid & ~below_glued``).  ``factor``, float
    of the lattice's shape or ``None``, scales each site's coefficient: the
    quenched friction disorder of :func:`jaxca.rules.friction.disorder_factor`
    (a factor of exactly 1 leaves every bit unchanged).
    """
    mu = jnp.where(below_solid, mu_floor, mu_grain).astype(dtype)
    return mu if factor is None else mu * factor.astype(dtype)


class Layers(NamedTuple):
    """Output of :func:`force_layers`: per cell ``(nz, *horizontal)`` unless stated, grain weights."""

    load: jnp.ndarray  # N (times P(grain) for probability masks)
    push: jnp.ndarray  # (A, ...): D_a on every resting grain
    resist: jnp.ndarray  # C = mu N on every resting grain
    carry: jnp.ndarray  # (2 A, ...): c_+a, c_-a per axis (see directions)
    at_rest: jnp.ndarray  # resting grain: bool, or its probability
    rho: jnp.ndarray  # at rest given a grain (B and every cell around B blocked)
    to_solid: jnp.ndarray  # vertical load handed to a cell below that does not take it (solid, floor)
    edge: jnp.ndarray  # (nz,) vertical load of shares that fall off the domain's sides
    held: jnp.ndarray  # (nz,) vertical load held by wall friction


def _layer(carry, x, *, mu_wall, w_n, w_h, k, lindley_fn, fused):
    """One layer of :func:`force_layers` (module docstring): loads in, shares for the layer below out."""
    v_in, h_in = carry  # (*h), (A, *h)
    grain, bb, mu, below_open, side_solid, mu_wall_cells = x
    mu_wall = mu_wall if mu_wall_cells is None else mu_wall_cells
    n_axes = grain.ndim
    dirs = directions(n_axes)
    # The 2D twin shifts rows by concatenation (shift_x) rather than neighbour: XLA fuses the
    # two forms differently, and this keeps the twin's float32 results bit for bit (the exact rule's
    # bool masks are the same either way).
    nb = neighbour if n_axes > 1 else (lambda a, d, fill: shift_x(a, d[0], fill))
    rho = functools.reduce(both, [bb] + [nb(bb, d, True) for d in around(n_axes)])
    lam = but_not(bb, rho)  # lies on B
    m = both(grain, rho)  # a resting grain
    n = mask(grain, w_n) + v_in
    h = h_in if w_h is None else h_in + mask(grain, w_h)
    d = [mask(rho, h[a]) for a in range(n_axes)]
    c = mask(rho, mu) * n
    # The carries' input D - C, rounded once (fused) or twice (module docstring).
    excess = (lambda push: (push - c, m)) if fused else (lambda push: (push, m, c))
    carries, shear = [], []
    for a in range(n_axes):
        c_p = along(lindley_fn, a, False, *excess(d[a]))
        c_m = along(lindley_fn, a, True, *excess(-d[a]))
        from_back = mask(m, nb(c_p, offset(n_axes, a, -1), 0.0))
        from_fwd = mask(m, nb(c_m, offset(n_axes, a, 1), 0.0))
        shear.append(d[a] + from_back - from_fwd - c_p + c_m)
        carries += [c_p, c_m]
    if side_solid is not None:
        # Normal force on a wall: the carry that reaches a solid side cell.
        e = functools.reduce(jnp.add, [jnp.where(nb(side_solid, offset(n_axes, a, s), False), cc, 0.0)
                                       for (a, s), cc in zip(dirs, carries)])
        held = jnp.minimum(mu_wall * e, n)
        n_down = n - held
    else:
        held = jnp.zeros_like(n)
        n_down = n
    rest_n = mask(rho, n_down)
    # Shares handed to B and to each edge diagonal (vertical, horizontal).
    share_b = lam.astype(n.dtype) + rho.astype(n.dtype) / 2  # 1 lying, 1/2 at rest (0 or 1/2 exact on bool masks)
    v_b = share_b * n_down
    v_side = rest_n / (4 * n_axes)
    h_side = [sh / (4 * n_axes) for sh in shear]
    v_at = v_b
    h_at = [sh / 2 for sh in shear]
    for b, s in gather_order(n_axes):
        src = offset(n_axes, b, -s)  # the grain handing this share down sits one cell back along b
        v_at = v_at + nb(v_side, src, 0.0)
        for a in range(n_axes):
            h_at[a] = h_at[a] + nb(h_side[a] + (k * s if a == b else 0.0) * v_side, src, 0.0)
    ends = [(a, i) for a in range(n_axes) for i in (0, v_side.shape[a] - 1)]  # shares off the sides
    edge = functools.reduce(jnp.add, [jnp.sum(jax.lax.index_in_dim(v_side, i, a, False)) for a, i in ends])
    v_next = mask(below_open, v_at)
    h_next = jnp.stack([mask(below_open, ha) for ha in h_at])
    to_solid = jnp.where(below_open, 0.0, v_at)
    out = (n, jnp.stack(d), c, jnp.stack(carries), m, rho, to_solid, edge, jnp.sum(held))
    return (v_next, h_next), out


def force_layers(grain, below_blocked, mu, below_open, solid=None, mu_wall=None, *, w_n=1.0, w_h=None,
                 k: float = PUSH_K, lindley_fn=lindley, fused: bool) -> Layers:
    """The force pass on masks (module docstring): one scan over layers from the top.

    Args:
      grain: ``(nz, *horizontal)`` grains: bool, or occupancy probabilities.
      below_blocked: same shape and kind, the cell below is blocked (the
        floor below layer 0 counts as blocked).
      mu: float, the contact mu of each cell (:func:`contact_mu`), traced.
      below_open: bool, the cell below takes the load handed down (a grain
        for the exact rule, not solid for the twin); elsewhere it is
        absorbed (``Layers.to_solid``).
      solid: bool solid cells, or ``None``: then no wall term is traced.
      mu_wall: grain-wall coefficient (traced): a scalar, or one per cell
        like ``grain`` (dynamic friction); used only with ``solid``.
      w_n, w_h: the weight of a grain and (2D tilt only) its horizontal
        component, or ``w_h=None`` for a level floor.
      k: half-grain geometry constant, static.
      lindley_fn: ``(a, m[, less]) -> c``, the carry recursion along the
        last axis (:func:`lindley` for bool masks); ``less`` is needed only
        with ``fused=False``.
      fused: static: round the carries' input ``D - mu N`` once (the
        subtraction fed by the product, which XLA contracts into a fused
        multiply-add) or twice (``C = mu N`` materialised and subtracted
        inside the walk); module docstring.
    """
    dtype = mu.dtype
    layer = grain.shape[1:]
    wall = solid is not None and mu_wall is not None
    w_n = jnp.asarray(w_n, dtype)
    per_cell = wall and jnp.ndim(mu_wall) == grain.ndim  # one coefficient per cell: scanned with its layer
    xs = (grain, below_blocked, mu, below_open, solid if wall else None, mu_wall if per_cell else None)
    body = functools.partial(_layer, mu_wall=None if per_cell else mu_wall, w_n=w_n, w_h=w_h, k=k,
                             lindley_fn=lindley_fn, fused=fused)
    init = (jnp.zeros(layer, dtype), jnp.zeros((len(layer),) + layer, dtype))
    # Top layer first, by a reverse scan: the layers are read and written in place, never copied reversed.
    _, outs = jax.lax.scan(body, init, xs, reverse=True)
    n, d, c, carry, m, rho, to_solid, edge, held = outs
    lead = lambda a: jnp.moveaxis(a, 1, 0)  # (nz, A, ...) -> (A, nz, ...)
    return Layers(n, lead(d), c, lead(carry), m, rho, to_solid, edge, held)


class Forces(NamedTuple):
    """Output of :func:`force_pass` (grain weights; per cell ``(nz, *horizontal)`` unless stated).

    Per-axis fields carry a leading axis of length A, the number of
    horizontal axes (1 on a 2D lattice, 2 on a cubic one): on a 2D lattice
    ``pushes[0]`` is D, ``thrusts[0]`` the step thrust and ``carry[0]``,
    ``carry[1]`` are c_+x, c_-x.
    """

    load: jnp.ndarray  # N: normal force at the base of every grain (0 elsewhere)
    pushes: jnp.ndarray  # (A, ...): D_a, horizontal force on every resting grain, + is +a
    resist: jnp.ndarray  # C = mu N, resting grains
    carry: jnp.ndarray  # (2 A, ...): c_+a, c_-a per axis, in the order of :func:`directions`
    at_rest: jnp.ndarray  # bool
    floor: jnp.ndarray  # (*horizontal): vertical reaction of the floor per column
    absorbed: jnp.ndarray  # scalar: vertical load taken by other solids and the domain's sides
    wall: jnp.ndarray  # scalar: vertical load held by wall friction
    contact_mu: jnp.ndarray  # mu of each cell's contact with the cell below
    thrusts: jnp.ndarray  # (A, ...): W tan(beta) of step-edge grains along each axis, signed


def below(a, fill):
    """Each cell's cell below (the floor, ``fill``, under layer 0)."""
    return jnp.concatenate([jnp.full((1,) + a.shape[1:], fill, a.dtype), a[:-1]], axis=0)


def force_pass(
    occ,
    solid,
    mu_grain,
    mu_floor,
    mu_wall=None,
    *,
    weight=None,
    glued=None,
    k: float = PUSH_K,
    mu_factor=None,
) -> Forces:
    """Loads and horizontal forces of a 2D or cubic lattice (module docstring).

    Args:
      occ: bool ``(nz, nx)`` or ``(nz, nx, ny)`` grains.
      solid: bool solid cells of that shape, or ``None`` for a scene
        without any (then no wall term is traced).
      mu_grain, mu_floor: friction coefficients, traced scalars, or one per
        cell of ``occ``'s shape (dynamic friction: each grain's own, the
        dynamic coefficient where it is in motion).
      mu_wall: grain-wall coefficient, a scalar or one per cell; ignored (not traced) when ``solid`` is
        ``None``.
      weight: 2D only: ``(W_n, W_h)`` weight components of one grain,
        ``(cos, sin)`` of the tilt angle; ``None`` for a level floor.
      glued: 2D only: bool solid cells that are glued grains (contact
        with mu_grain), or ``None``.
      k: half-grain geometry constant, static.
      mu_factor: float of ``occ``'s shape, or ``None``: each site's factor
        on its base contact's mu (quenched disorder; the wall contact keeps
        ``mu_wall``).
    """
    n_axes = occ.ndim - 1
    if n_axes > 1 and (weight is not None or glued is not None):
        raise ValueError("the cubic lattice's force pass has no tilt test or glued cells; use a 2D scene")
    dtype = jnp.result_type(mu_grain, mu_floor, jnp.float32)
    w_n, w_h = (1.0, None) if weight is None else weight
    has_solid = solid is not None
    solid_ = solid if has_solid else jnp.zeros_like(occ)
    glued_ = glued if glued is not None else jnp.zeros_like(occ)
    below_blocked = below(occ | solid_, True)
    below_glued = below(glued_, False)
    below_grain = below(occ, False)
    mu = contact_mu(below(solid_, True) & ~below_glued, mu_grain, mu_floor, dtype, mu_factor)
    f = force_layers(occ, below_blocked, mu, below_grain, solid, mu_wall if has_solid else None,
                     w_n=w_n, w_h=w_h, k=k, fused=n_axes > 1)
    slopes = step_slopes(occ | solid_, below_grain | below_glued, below_blocked)
    thrust = jnp.where(f.at_rest, jnp.asarray(w_n, dtype) * slopes, 0.0)
    floor = f.to_solid[0]  # everything the bottom layer hands down lands on the floor
    absorbed = jnp.sum(f.to_solid[1:]) + jnp.sum(f.edge)
    return Forces(f.load, f.push, f.resist, f.carry, f.at_rest, floor, absorbed, jnp.sum(f.held), mu, thrust)
