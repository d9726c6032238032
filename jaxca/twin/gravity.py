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
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxca.lattice import neighbour
from jaxca.metrics import HEIGHT_SHARPNESS, crest_cells, crest_mm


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
