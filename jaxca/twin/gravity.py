"""The soft-probability relaxation: occupancy probabilities and expected fluxes.

The exact CA is piecewise constant in its parameters, so gradients need a
relaxation.  Here the state is an occupancy probability ``p`` in [0, 1] per
cell (shape as the lattice) and every move of the exact rule becomes an
*expected flux*, computed as if cells were independent (mean field):

* ``b = min(p + solid, 1)`` is the probability that a cell is blocked;
  outside the domain ``b = 1``.
* **Proposals** (Table 2, the Moore rule; the rows as in
  :mod:`jaxca.rules.moore`), for a source with occupancy ``p``::

      f_down = p (1 - b_B)
      f_DL   = p b_B v_DL [(1 - v_DR) + v_DR P_left]
      f_DR   = p b_B v_DR [(1 - v_DL) + v_DL (1 - P_left)]

  with ``v = 1 - b`` and ``P_left = b_R (1 - b_L) + (b_L b_R + v_L v_R) / 2``
  (rows 3-4 push away from an occupied side; rows 2 and the tie are a fair
  coin).
* **Acceptance** shares a target's free capacity ``v_t = 1 - b_t`` the way
  the exact priority does.  With ``g = f / v_t`` the proposal's probability
  given a vacant target (computed directly, never by division), the grain
  from above always wins; a diagonal proposer wins if no grain comes from
  above and it beats (or meets no) rival diagonal::

      a_down = v_t g_down
      a_UL   = v_t g_UL (1 - g_down) (1 - g_UR / 2)
      a_UR   = v_t g_UR (1 - g_down) (1 - g_UL / 2)

  Their sum is at most ``v_t``, so ``p`` stays in [0, 1].
* **Commit**: the source loses exactly what the target gains, so the total
  mass is conserved to float rounding.

On binary ``p`` the formulas reduce to the exact rule's deterministic
moves; where the exact rule would toss a coin they give both outcomes
weight 1/2 (the expectation).

Soft crest metrics (equal to the exact ones on binary, settled states) are
the crest metric of :func:`jaxca.metrics.crest_cells` in its documented
soft variant (``soft=True``), the functions below its names here:

* width = expected footprint count ``sum_x p[0, x]`` (equals the exact
  width when the floor footprint has no gaps, as in every settled pile);
* height = a softmax-weighted maximum of the expected column counts
  ``h[x] = sum_z p[z, x]`` with sharpness ``beta`` per cell (default 20:
  on integer heights the error is below ``nx exp(-20)``, i.e. < 1e-6 cells).

**The cubic lattice** (axes z, x, y): :func:`moore3d_flux` is the 3D Moore
rule (:mod:`jaxca.rules.moore3d`) as expected fluxes, its uniform random
choices and priority ties as shares (:func:`uniform_share`); on binary
states it is the exact step's per-cell expectation.  :func:`soft_crest3d_mm`
is the 3D soft crest: the expected mean deposit diameter of independent
cells (equal to the exact width on binary states) and the softmax height of
the column counts.  docs/relaxation.md section 11.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.lattice import CELL_MM, neighbour
from jaxca.metrics import DIRECTIONS, HEIGHT_SHARPNESS, crest_cells, crest_mm
from jaxca.rules.moore3d import CORNERS, EDGES, MOVES_3D


def moore_flux(p, solid=None):
    """Accepted expected fluxes of the Moore rule.

    Args:
      p: float ``(nz, nx)`` occupancy probabilities.
      solid: bool ``(nz, nx)`` or ``None``.

    Returns:
      ``(a_down, a_dl, a_dr)``: float ``(nz, nx)`` accepted flux *leaving*
      each source cell straight down, to the lower left and to the lower
      right.
    """
    b = p if solid is None else jnp.minimum(p + solid.astype(p.dtype), 1.0)
    nb = lambda o: neighbour(b, o, 1.0)
    v_b, v_dl, v_dr = 1.0 - nb((-1, 0)), 1.0 - nb((-1, -1)), 1.0 - nb((-1, 1))
    b_l, b_r = nb((0, -1)), nb((0, 1))
    p_left = b_r * (1.0 - b_l) + 0.5 * (b_l * b_r + (1.0 - b_l) * (1.0 - b_r))
    # Proposal probabilities *given a vacant target* (no division needed).
    g_down = p
    g_dl = p * (1.0 - v_b) * ((1.0 - v_dr) + v_dr * p_left)
    g_dr = p * (1.0 - v_b) * ((1.0 - v_dl) + v_dl * (1.0 - p_left))
    f_down = g_down * v_b
    # At each target t: the proposers from above, from the upper right (its
    # DL move) and from the upper left (its DR move).
    vac = 1.0 - b
    in_down = neighbour(g_down, (1, 0), 0.0)
    in_ur = neighbour(g_dl, (1, 1), 0.0)
    in_ul = neighbour(g_dr, (1, -1), 0.0)
    acc_from_ur = vac * in_ur * (1.0 - in_down) * (1.0 - 0.5 * in_ul)
    acc_from_ul = vac * in_ul * (1.0 - in_down) * (1.0 - 0.5 * in_ur)
    # Back to the sources.
    a_dl = neighbour(acc_from_ur, (-1, -1), 0.0)
    a_dr = neighbour(acc_from_ul, (-1, 1), 0.0)
    return f_down, a_dl, a_dr


def moore_step(p, solid=None):
    """One relaxed Moore step: ``p -> p'`` with exact mass balance."""
    a_down, a_dl, a_dr = moore_flux(p, solid)
    out = a_down + a_dl + a_dr
    inflow = neighbour(a_down, (1, 0), 0.0) + neighbour(a_dl, (1, 1), 0.0) + neighbour(a_dr, (1, -1), 0.0)
    return p - out + inflow


def relaxed_run(p0, steps: int, solid=None, checkpoint: bool = True):
    """``steps`` relaxed Moore steps with ``lax.scan`` (``jax.checkpoint`` per step)."""
    body = (lambda q, _: (moore_step(q, solid), None))
    if checkpoint:
        body = jax.checkpoint(body)
    return jax.lax.scan(body, p0, None, length=steps)[0]


def soft_width_cells(p):
    """Expected footprint count ``sum_x p[..., 0, x]`` (cells): the soft crest's width."""
    return crest_cells(p, 2, soft=True)[0]


def soft_height_cells(p, beta: float = HEIGHT_SHARPNESS):
    """Softmax-weighted maximum of the expected column counts (cells): the soft crest's height."""
    return crest_cells(p, 2, soft=True, beta=beta)[1]


def soft_crest_mm(p, beta: float = HEIGHT_SHARPNESS):
    """``(width_mm, height_mm)`` of a relaxed state: :func:`jaxca.metrics.crest_mm` with ``soft=True``."""
    return crest_mm(p, 2, soft=True, beta=beta)


# ---------------------------------------------------------------- the cubic lattice (docs/relaxation.md section 11)
def _poly_mul(a, b):
    """Product of two polynomials in z given as coefficient lists (lowest power first)."""
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] = out[i + j] + x * y
    return out


def _integral01(c):
    """``int_0^1 sum_j c_j z^j dz = sum_j c_j / (j + 1)``."""
    return functools.reduce(lambda s, jc: s + jc[1] / (jc[0] + 1), enumerate(c), 0.0)


def uniform_share(others):
    """``E[1 / (1 + K)]``, K the number of independent events of probabilities ``others`` that happen.

    The share of a uniform pick among itself and K rivals (a random
    priority tie-break, or a uniform choice among eligible moves), as
    ``int_0^1 prod_i (1 - a_i + a_i z) dz`` (all coefficients >= 0).  With
    one rival it is ``1 - a / 2``; with none, 1.  Binary inputs give
    ``1 / (1 + K)`` exactly.
    """
    poly = [1.0]
    for a in others:
        poly = _poly_mul(poly, [1.0 - a, a])
    return _integral01(poly)


def moore3d_flux(p, solid=None):
    """Accepted expected fluxes of the 3D Moore rule (:mod:`jaxca.rules.moore3d`), mean field.

    Args:
      p: float ``(nz, nx, ny)`` occupancy probabilities.
      solid: bool ``(nz, nx, ny)`` or ``None``.

    Returns:
      list of 9 float ``(nz, nx, ny)``: the accepted flux *leaving* each
      source cell along each move of :data:`jaxca.rules.moore3d.MOVES_3D`
      (1 down; 2-5 edge diagonals -x, +x, -y, +y; 6-9 corners).

    Proposals, given the target vacant (``g``, as :func:`moore_flux`):
    down ``p``; an edge diagonal ``d`` ``p b_B P(pick d)``, where the grain
    picks uniformly among its *pushed* vacant edge diagonals (side cell
    opposite ``d`` blocked, side cell towards ``d`` vacant: probability
    ``s_d``), or among all vacant ones when none is pushed::

        P(pick d) = s_d (1 - q / 2) + int_0^1 G_own(z) G_other(z) dz

    ``q`` the probability that an edge of the other axis is pushed and
    vacant (at most one is), ``G`` the generating functions of the number
    of other vacant edges on the event that none is pushed; a corner ``c``
    ``p b_B prod_e b_e`` times the uniform share among the vacant corners.
    Acceptance at the target: the grain from above wins; an edge mover wins
    when none comes from above, with the uniform share among the edge
    movers; a corner mover when neither a grain from above nor an edge
    mover comes, with the share among the corner movers
    (:func:`uniform_share`; the exact rule's 15-bit priorities, a tie of
    probability 2^-15 going to the lower move, and its 16-bit pick, within
    2^-16 of uniform among three, are taken as exactly uniform).  Every
    target's accepted shares sum to at most its vacancy and every source's
    proposals to ``p (1 - rho)``, ``rho = b_B prod_8 b`` (the resting
    probability of the force pass), so ``p`` stays in [0, 1]; the flux
    leaves the source and enters the target, so mass is exact.  On binary
    ``p`` the fluxes are the exact rule's moves wherever it makes no random
    choice, and the expectation over its random choice elsewhere.
    """
    b = p if solid is None else jnp.minimum(p + solid.astype(p.dtype), 1.0)
    nb = lambda o: neighbour(b, o, 1.0)
    b_b = nb((-1, 0, 0))
    v_e = [1.0 - nb(d) for d in EDGES]
    v_c = [1.0 - nb(d) for d in CORNERS]
    side = [nb((0, d[1], d[2])) for d in EDGES]
    opp = (1, 0, 3, 2)  # EDGES: -x, +x, -y, +y
    s = [side[opp[i]] * (1.0 - side[i]) for i in range(4)]  # pushed towards edge i
    pick_e = []
    for i in range(4):
        o = opp[i]
        e, f = (2, 3) if i < 2 else (0, 1)  # the other axis's pair
        q = v_e[e] * s[e] + v_e[f] * s[f]
        n_own = 1.0 - s[i] - s[o]
        g_own = [s[o] * (1.0 - v_e[o]) + n_own * (1.0 - v_e[o]), n_own * v_e[o]]
        n_other = 1.0 - s[e] - s[f]
        lin_e, lin_f = [1.0 - v_e[e], v_e[e]], [1.0 - v_e[f], v_e[f]]
        g_other = [a + b_ + c for a, b_, c in zip(
            [s[e] * (1.0 - v_e[e]) * x for x in lin_f] + [0.0],
            [s[f] * (1.0 - v_e[f]) * x for x in lin_e] + [0.0],
            [n_other * x for x in _poly_mul(lin_e, lin_f)])]
        pick_e.append(s[i] * (1.0 - 0.5 * q) + _integral01(_poly_mul(g_own, g_other)))
    no_edge = functools.reduce(jnp.multiply, [1.0 - v for v in v_e])
    g_e = [p * b_b * pk for pk in pick_e]
    g_c = [p * b_b * no_edge * uniform_share([v_c[j] for j in range(4) if j != i]) for i in range(4)]
    vac = 1.0 - b
    into = lambda g, d: neighbour(g, tuple(-o for o in d), 0.0)  # at the target: the source's proposal
    in_down = into(p, MOVES_3D[0])
    in_e = [into(g, d) for g, d in zip(g_e, EDGES)]
    in_c = [into(g, d) for g, d in zip(g_c, CORNERS)]
    open_e = vac * (1.0 - in_down)
    open_c = open_e * functools.reduce(jnp.multiply, [1.0 - a for a in in_e])
    acc_e = [open_e * in_e[i] * uniform_share([in_e[j] for j in range(4) if j != i]) for i in range(4)]
    acc_c = [open_c * in_c[i] * uniform_share([in_c[j] for j in range(4) if j != i]) for i in range(4)]
    back = lambda a, d: neighbour(a, d, 0.0)  # from the target back to its source
    return ([p * (1.0 - b_b)] + [back(a, d) for a, d in zip(acc_e, EDGES)]
            + [back(a, d) for a, d in zip(acc_c, CORNERS)])


def moore3d_inflow(fluxes):
    """What each cell receives from the 9 move fluxes of :func:`moore3d_flux` (the commit's inflow)."""
    return functools.reduce(jnp.add, [neighbour(a, tuple(-o for o in d), 0.0) for a, d in zip(fluxes, MOVES_3D)])


def moore3d_step(p, solid=None):
    """One relaxed 3D Moore step: ``p -> p'`` with exact mass balance."""
    fl = moore3d_flux(p, solid)
    return p - functools.reduce(jnp.add, fl) + moore3d_inflow(fl)


def _expected_max(p, proj):
    """``E[max_k proj_k 1_k]`` over independent cells of probabilities ``p`` (last axis), 0 when none is occupied.

    ``sum_k proj_k p_k prod_{j before k} (1 - p_j)`` in order of decreasing
    ``proj`` (static numpy): the first occupied cell in that order is the
    maximum.  Equal projections may come in any order.  On binary ``p`` it
    is the maximum over the occupied cells.
    """
    order = np.argsort(-proj, kind="stable")
    ps = p[..., order]
    before = jnp.cumprod(jnp.concatenate([jnp.ones_like(ps[..., :1]), 1.0 - ps[..., :-1]], axis=-1), axis=-1)
    return jnp.sum(jnp.asarray(proj[order], p.dtype) * ps * before, axis=-1)


def soft_crest3d_cells(p, beta: float = HEIGHT_SHARPNESS, directions: int = DIRECTIONS):
    """``(width, height)`` of a relaxed 3D state ``(..., nz, nx, ny)``, in cells: the 3D crest's soft counterpart.

    * width: the *expected* mean deposit diameter of independent cells
      (mean field): for each of the exact metric's ``directions`` directions
      (:func:`jaxca.metrics.footprint_extent`), the footprint's extent
      ``hi - lo + |cos| + |sin|`` of the floor layer's cells, with ``hi``
      and ``lo`` the expected largest and smallest projections (each 0 when
      the footprint is empty, as the extent is)::

          E[ext] = E[hi 1_any] - E[lo 1_any] + (|cos| + |sin|) P(any)

      averaged over the directions.  On binary states it is the exact
      width, any footprint; on probabilities it is differentiable.
    * height: the softmax-weighted maximum (sharpness ``beta`` per cell)
      of the expected column counts ``sum_z p[z, x, y]`` over all columns,
      as the 2D soft height (equal to the exact height on binary columns
      without holes, to below ``nx ny exp(-beta)`` cells).
    """
    nx, ny = p.shape[-2:]
    foot = p[..., 0, :, :].reshape(p.shape[:-3] + (nx * ny,))
    x, y = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    none = jnp.prod(1.0 - foot, axis=-1)
    ext = []
    for th in np.pi * np.arange(directions) / directions:
        proj = (x * np.cos(th) + y * np.sin(th)).ravel()
        hi = _expected_max(foot, proj)
        lo = -_expected_max(foot, -proj)
        ext.append(hi - lo + (abs(np.cos(th)) + abs(np.sin(th))) * (1.0 - none))
    width = functools.reduce(jnp.add, ext) / directions
    cols = jnp.sum(p, axis=-3).reshape(p.shape[:-3] + (-1,))
    height = jnp.sum(jax.nn.softmax(beta * cols, axis=-1) * cols, axis=-1)
    return width, height


def soft_crest3d_mm(p, beta: float = HEIGHT_SHARPNESS):
    """``(width_mm, height_mm)`` of a relaxed 3D state (:func:`soft_crest3d_cells` in mm)."""
    w, h = soft_crest3d_cells(p, beta)
    return w * CELL_MM, h * CELL_MM


def soft_crest_any_mm(p, beta: float = HEIGHT_SHARPNESS):
    """``(width_mm, height_mm)`` of a relaxed 2D ``(nz, nx)`` or 3D ``(nz, nx, ny)`` state."""
    return soft_crest3d_mm(p, beta) if p.ndim == 3 else soft_crest_mm(p, beta)
