"""Figures of piles (matplotlib, Agg backend; axes in mm)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxca.lattice import CELL_MM  # noqa: E402


def _extent(shape):
    nz, nx = shape
    return (0, nx * CELL_MM, 0, nz * CELL_MM)


def plot_result(result, path, title=None, target=None):
    """Write a PNG: one run's final pile (left) and the ensemble's mean occupancy (right).

    Args:
      result: a :class:`jaxca.engine.Result`.
      path: output file.
      target: optional ``(width_mm, height_mm)`` drawn as a dashed outline
        centred on the pile.
    """
    scene = result.scene
    occ = result.occ
    mean = occ.mean(axis=0)
    solid = scene.solid  # a lifted pipe is gone by the end of the run
    nz, nx = scene.shape
    # Show only the columns that hold grains or walls (plus 3 cells), not the empty floor.
    used = np.nonzero(mean.any(axis=0) | solid.any(axis=0))[0]
    x_lo, x_hi = (max(used[0] - 3, 0), min(used[-1] + 4, nx)) if used.size else (0, nx)
    panel_w = min(max(3.2 * (x_hi - x_lo) / nz, 3.0), 7.0)
    fig, axes = plt.subplots(1, 2, figsize=(2 * panel_w + 1.5, 3.6), constrained_layout=True)
    img = np.where(solid, 0.5, occ[0].astype(float))
    axes[0].imshow(img, origin="lower", cmap="Greys", vmin=0, vmax=1, extent=_extent(scene.shape),
                   interpolation="nearest")
    axes[0].set_title("one run (seed member 0)")
    im = axes[1].imshow(np.ma.masked_where(solid, mean), origin="lower", cmap="viridis", vmin=0, vmax=1,
                        extent=_extent(scene.shape), interpolation="nearest")
    axes[1].set_title(f"mean occupancy over {occ.shape[0]} runs")
    fig.colorbar(im, ax=axes[1], label="P(cell occupied)", shrink=0.85)
    if target is not None:
        w, h = target
        cx = scene.shape[1] * CELL_MM / 2
        for ax in axes:
            ax.plot([cx - w / 2, cx, cx + w / 2], [0, h, 0], "r--", lw=1.2, label=f"target {w:g} x {h:g} mm")
        axes[0].legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.set_xlabel("x (mm)")
        ax.set_xlim(x_lo * CELL_MM, x_hi * CELL_MM)
    axes[0].set_ylabel("height (mm)")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
