"""The exact-CA loss landscape over a grid of (mu_grain, mu_floor).

One compiled exact ensemble evaluates every grid point on the same seeds
(common random numbers); the crest grid is kept, so the loss against any
number of targets costs nothing more.  It shows where the loss is flat
(plateaus of the lattice: mu not identifiable there) and where the optimum
lies.  ``python -m calibrate landscape [--points 11] [--seeds 32] --out DIR``.
"""
from __future__ import annotations

import numpy as np

from calibrate.judge import crest_at
from calibrate.fit.problem import BOUNDS
from calibrate.loss import loss
from calibrate.plots import plot_landscape
from calibrate.targets import Target
from jaxca.coefficients import Friction


def crest_grid(points=11, seeds=32, seed=0, scene=None, bounds=None, progress=False) -> dict:
    """Exact crest on a ``points x points`` grid of (mu_grain, mu_floor); ``[i][j]`` is (mu_grain_i, mu_floor_j)."""
    if points < 2 or seeds < 1:
        raise ValueError(f"need points >= 2 and seeds >= 1, got {points}, {seeds}")
    b = bounds or {n: BOUNDS[n] for n in ("mu_grain", "mu_floor")}
    axes = [np.linspace(*b["mu_grain"], points), np.linspace(*b["mu_floor"], points)]
    g, f = np.meshgrid(axes[0], axes[1], indexing="ij")
    ev = crest_at(Friction(mu_grain=g.ravel(), mu_floor=f.ravel()), seeds=seeds, seed=seed, scene=scene,
                  progress=progress)
    shape = (points, points)
    return {"names": ["mu_grain", "mu_floor"], "axes": [a.tolist() for a in axes], "seeds": seeds,
            "width_mm": ev["width_mm"].reshape(shape).tolist(), "height_mm": ev["height_mm"].reshape(shape).tolist(),
            "edge_hit": ev["edge_hit"].reshape(shape).tolist(), "wall_s": ev["wall_s"]}


def with_loss(grid: dict, target: Target) -> dict:
    """The grid with ``loss`` against ``target`` (inf where grains reached the domain edge)."""
    l = loss(np.asarray(grid["width_mm"]), np.asarray(grid["height_mm"]), target)
    l = np.where(np.asarray(grid["edge_hit"]) > 0, np.inf, l)
    return dict(grid, loss=l.tolist(), target=[target.width_mm, target.height_mm])


def plateau_fraction(grid: dict, tol=1e-9) -> float:
    """Fraction of grid points whose loss equals the minimum (within ``tol``): the unidentifiable set."""
    l = np.asarray(grid["loss"])
    return float(np.mean(l <= l.min() + tol))


def plot(grids, titles, path, marks=None):
    """One landscape panel per target."""
    from jaxca.plotting import plt  # deferred: matplotlib is heavy and only the figure needs it

    fig, axes = plt.subplots(1, len(grids), figsize=(5.6 * len(grids), 4.4), constrained_layout=True, squeeze=False)
    for k, (g, t) in enumerate(zip(grids, titles)):
        m = (marks or [{}] * len(grids))[k]
        plot_landscape(axes[0, k], g, m.get("fit"), m.get("truth"), fig=fig, fit_label="best grid point")
        axes[0, k].set_title(t, fontsize=9)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
