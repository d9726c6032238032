"""How well a fit pins mu down: the range of mu that keeps the exact crest within one cell of the target.

At the fitted mu* the exact crest ``c`` (validated, with its sem ``s``) and
the Jacobian ``J = d(width, height)/d(mu)`` (mm per unit mu, common-random-
number finite differences of the exact CA) give the local linear model

    c(mu) ~ c + J (mu - mu*).

The **one-cell range** is the set of mu in the fit's box where both
predicted numbers stay within one cell (``CELL_MM`` = 3.5 mm) of the
target, less two sem of the validated crest (so the range is the set where
the exact crest is within one cell with about 95 % confidence, per number):

    |c_q + J_q (mu - mu*) - t_q| + 2 s_q <= CELL_MM,   q in {width, height}.

Each coefficient's interval is that set's projection, found on a dense grid
over the box.  An interval that reaches a bound of the box is **not
identified** by the crest there: the crest does not move by a cell over the
whole box in that direction (in 3D, mu_floor).  The **statistical error**
``se`` is the sem ``s_fit`` of the search crest mu* was chosen on (a few
members, so larger than the validation's) carried back through the
pseudo-inverse of ``J``: ``cov(mu) = J^+ diag(s_fit^2) J^+^T`` (``None``
where not identified).  It leaves out the Jacobian's own noise.
"""
from __future__ import annotations

import numpy as np

from calibrate.fit.problem import BOUNDS
from jaxca.lattice import CELL_MM

__all__ = ["one_cell_range", "range_text"]

GRID_POINTS = 401
"""Grid points per coefficient for the projection (a step of 0.0035 in mu over the box 0.1 to 1.5)."""


def one_cell_range(mu, jac, crest, sem, target, names, *, fit_sem=None, bounds=None, tol_mm=CELL_MM,
                   points=GRID_POINTS) -> dict:
    """The one-cell range of each fitted coefficient (module docstring).

    Args:
      mu: the fitted coefficients ``{name: value}``.
      jac: ``(2, n)`` d(width, height)/d(mu) in mm per unit mu, columns in ``names`` order.
      crest: the exact (width, height) at ``mu``, mm.
      sem: their standard errors, mm.
      fit_sem: the sem of the crest the fit chose mu on, for ``se`` (default ``sem``).
      target: a :class:`calibrate.targets.Target`.
      names: the fitted coefficients.
      bounds: ``{name: (lo, hi)}``, the fit's box (default :data:`calibrate.fit.problem.BOUNDS`).

    Returns:
      ``{name: {"low", "high", "identified", "se"}}`` (``low``/``high`` ``None`` when
      no mu in the box keeps the crest within one cell), plus ``"tol_mm"``
      and ``"jacobian"``.
    """
    jac = np.asarray(jac, np.float64).reshape(2, len(names))
    c, s = np.asarray(crest, np.float64), np.asarray(sem, np.float64)
    t = np.array([target.width_mm, target.height_mm])
    x0 = np.array([mu[n] for n in names], np.float64)
    box = bounds or BOUNDS
    axes = [np.linspace(*box[n], points) for n in names]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(names))
    pred = c[None, :] + (grid - x0[None, :]) @ jac.T
    ok = np.all(np.abs(pred - t[None, :]) + 2 * s[None, :] <= tol_mm, axis=1)
    s_fit = s if fit_sem is None else np.asarray(fit_sem, np.float64)
    pinv = np.linalg.pinv(jac, rcond=1e-2)
    cov = pinv @ np.diag(s_fit ** 2) @ pinv.T
    out = {"tol_mm": float(tol_mm), "jacobian": {n: jac[:, i].tolist() for i, n in enumerate(names)}}
    for i, n in enumerate(names):
        lo, hi = box[n]
        if not ok.any():
            out[n] = {"low": None, "high": None, "identified": False, "se": None}
            continue
        a, b = float(grid[ok, i].min()), float(grid[ok, i].max())
        identified = a > lo and b < hi
        out[n] = {"low": a, "high": b, "identified": bool(identified),
                  "se": float(np.sqrt(max(cov[i, i], 0.0))) if identified else None}
    return out


def range_text(rng, names) -> str:
    """One line per coefficient, e.g. ``mu_grain 0.470 to 0.493 (se 0.002)``."""
    lines = []
    for n in names:
        r = rng[n]
        if r["low"] is None:
            lines.append(f"{n}: no mu in the box keeps the crest within one cell")
        elif r["identified"]:
            lines.append(f"{n}: {r['low']:.3f} to {r['high']:.3f} keeps the crest within one cell (se {r['se']:.4f})")
        else:
            lines.append(f"{n}: {r['low']:.3f} to {r['high']:.3f}, reaching the fit's bound: not identified by the"
                         " crest")
    return "\n".join(lines)
