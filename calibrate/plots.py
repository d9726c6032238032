"""The figures of a fit: :func:`plot_fit` (``fit.png``) and :func:`plot_landscape` (one panel)."""
from __future__ import annotations

import numpy as np

from jaxca.paper import MEASURED_MU


def plot_fit(result, target, path):
    """Loss and mu against iteration, the fitted crest beside the target, and (grid) the loss landscape."""
    from jaxca.plotting import plt  # deferred: matplotlib is heavy and only the figures need it

    g = result.grid
    land = len(g["names"]) == 2 and len(g["axes"]) == 2
    ncol = 3 + land
    fig, axes = plt.subplots(1, ncol, figsize=(4.6 * ncol, 4.0), constrained_layout=True)
    it = np.arange(1, len(result.loss_history) + 1)
    ax = axes[0]
    ax.semilogy(it, np.maximum(result.loss_history, 1e-8), "o-", ms=3, label=f"{result.method} (search loss)")
    if result.checks:
        ax.semilogy(np.arange(1, len(result.checks) + 1),
                    [np.nan if c["loss"] is None else max(c["loss"], 1e-8) for c in result.checks], "s",
                    ms=3, label="exact CA at each iterate")
    ax.axhline(max(result.loss, 1e-8), color="C3", lw=1, ls="--", label="exact CA at the fit (validation)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{result.method} fit: loss")
    ax = axes[1]
    names = g["names"]
    it = np.arange(1, len(result.trajectory) + 1)
    for n in names:
        ax.plot(it, [row.mu[n] for row in result.trajectory], "o-", ms=3, label=n)
    for j, n in enumerate(names):
        if n in MEASURED_MU:
            ax.axhline(MEASURED_MU[n], color=f"C{j}", lw=1, ls=":", label=f"{n} measured (Table 4)")
        else:  # a dynamic coefficient: its static one, which the fit held
            static = n[:-len("_dynamic")]
            ax.axhline(result.mu[static], color=f"C{j}", lw=1, ls=":", label=f"{static} (static, held)")
        r = (result.uncertainty or {}).get(n)
        if r and r["low"] is not None:
            ax.axhspan(r["low"], r["high"], color=f"C{j}", alpha=0.15,
                       label=f"{n}: crest within one cell" + ("" if r["identified"] else " (not identified)"))
    ax.set_xlabel("iteration")
    ax.set_ylabel("mu")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("coefficients")
    ax = axes[2]
    w, h = result.exact["width_mm"], result.exact["height_mm"]
    if result.trajectory:
        ax.plot([r.width_mm for r in result.trajectory], [r.height_mm for r in result.trajectory], ".-", color="0.6",
                lw=0.8, ms=4, label="search crest per iteration")
    ax.errorbar([w["mean"]], [h["mean"]], xerr=[2 * w["sem"]], yerr=[2 * h["sem"]], fmt="s", color="C1",
                label=f"exact CA at fit ({result.exact['seeds']} seeds, +-2 sem)")
    ax.plot([target.width_mm], [target.height_mm], "k*", ms=14, label="target")
    ax.add_patch(plt.Rectangle((target.width_mm - 3.5, target.height_mm - 3.5), 7, 7, fill=False, ls="--",
                               color="k", lw=0.8, label="+-1 cell (3.5 mm)"))
    ax.set_xlabel("crest width (mm)")
    ax.set_ylabel("crest height (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("fitted crest against the target")
    if land:
        plot_landscape(axes[3], g, result.mu, fig=fig)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_landscape(ax, grid, fit_mu=None, truth=None, fig=None, fit_label="fit"):
    """Exact-CA loss over a grid of two coefficients (log colour), measured mu, fit and truth marked."""
    x, y = grid["axes"]
    im = ax.pcolormesh(x, y, np.log10(np.asarray(grid["loss"]).T + 1e-6), shading="nearest", cmap="viridis")
    (fig or ax.figure).colorbar(im, ax=ax, label="log10 loss (exact CA)")
    n0, n1 = grid["names"]
    ax.plot(MEASURED_MU[n0], MEASURED_MU[n1], "wo", ms=7, label="measured (Table 4)")
    if fit_mu is not None:
        ax.plot(fit_mu[n0], fit_mu[n1], "r*", ms=14, label=fit_label)
    if truth is not None:
        ax.plot(truth[n0], truth[n1], "c+", ms=14, mew=2, label="truth")
    ax.set_xlabel(n0)
    ax.set_ylabel(n1)
    ax.legend(fontsize=7)
    if np.isinf(np.asarray(grid["loss"])).any():
        ax.text(0.01, 0.01, "white: grains reached the domain edge", transform=ax.transAxes, fontsize=7)
    ax.set_title("exact-CA loss landscape")
