"""Figures of piles (matplotlib, Agg backend; axes in mm)."""
from __future__ import annotations

import sys

import matplotlib

if "ipykernel" not in sys.modules:  # headless by default; a notebook keeps its inline backend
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


def plot_heap3d(occ, path, title=None):
    """Write a PNG of one settled 3D heap (``occ`` bool ``(nz, nx, ny)``) as voxels, axes in mm.

    Voxels are coloured by height; only the heap's bounding box is drawn.
    """
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    occ = np.asarray(occ, bool)
    if occ.ndim != 3:
        raise ValueError(f"plot_heap3d needs one 3D lattice (nz, nx, ny), got shape {occ.shape}")
    zs, xs, ys = np.nonzero(occ)
    if zs.size == 0:
        raise ValueError("plot_heap3d: the lattice holds no grains")
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    sub = np.transpose(occ[:, x0:x1, y0:y1], (1, 2, 0))  # (x, y, z) for matplotlib
    colours = plt.cm.viridis(np.linspace(0.15, 0.95, occ.shape[0]))[None, None, :, :] * np.ones(sub.shape + (1,))
    x, y, z = np.indices(np.array(sub.shape) + 1).astype(float) * CELL_MM
    fig = plt.figure(figsize=(7, 5.5))
    ax = fig.add_subplot(projection="3d")
    ax.voxels(x, y, z, sub, facecolors=colours, edgecolor=(0, 0, 0, 0.15), linewidth=0.2)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_box_aspect((sub.shape[0], sub.shape[1], max(sub.shape[2], 1)))  # true proportions
    ax.view_init(elev=28, azim=-55)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_radial_profiles(profiles, path, target=None, title=None):
    """Write a PNG of heap profiles: height (mm) against distance from the axis (mm).

    Args:
      profiles: list of ``(label, r_mm, h_mm)``.
      target: optional ``(diameter_mm, height_mm)``, drawn as the cone of that size.
    """
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for label, r, h in profiles:
        ax.step(r, h, where="mid", label=label)
    if target is not None:
        d, hgt = target
        ax.plot([0, d / 2], [hgt, 0], "k--", lw=1.2, label=f"target cone {d:g} x {hgt:g} mm")
    ax.set_xlabel("distance from the axis (mm)")
    ax.set_ylabel("height (mm)")
    reach = [np.max(np.asarray(r)[np.asarray(h) > 0]) for _, r, h in profiles if np.any(np.asarray(h) > 0)]
    if target is not None:
        reach.append(target[0] / 2)
    ax.set_xlim(0, (max(reach) if reach else 1.0) + 2 * CELL_MM)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def animate(frames, path, scene=None, fps: int = 12, title=None, target=None):
    """Write an animated GIF of a run (matplotlib with the Pillow writer), axes in mm.

    Args:
      frames: list of bool lattices, 2D ``(nz, nx)`` or 3D ``(nz, nx, ny)``
        (:func:`jaxca.engine.trajectory`).  A 2D frame is drawn as the
        section (grains black, the scene's solid cells grey); a 3D frame as
        the map of its column heights in mm, seen from above.
      scene: optional, for the solid cells of a 2D scene.
      target: optional ``(width_mm, height_mm)``, drawn as the target cone's
        outline (2D) or its footprint circle (3D).
    """
    from matplotlib import animation

    if not frames:
        raise ValueError("animate: no frames")
    first = np.asarray(frames[0], bool)
    if first.ndim not in (2, 3):
        raise ValueError(f"animate needs 2D or 3D lattices, got shape {first.shape}")
    three_d = first.ndim == 3
    if three_d:
        z = np.arange(1, first.shape[0] + 1).reshape(-1, 1, 1) * CELL_MM
        pictures = [np.max(np.where(np.asarray(f, bool), z, 0.0), axis=0).T for f in frames]
        nz, nx, ny = first.shape
        extent, vmax, cmap = (0, nx * CELL_MM, 0, ny * CELL_MM), nz * CELL_MM, "viridis"
        size = (5.6, 4.8)
    else:
        solid = np.zeros_like(first) if scene is None else np.asarray(scene.solid, bool)
        pictures = [np.where(solid, 0.5, np.asarray(f, float)) for f in frames]
        extent, vmax, cmap = _extent(first.shape), 1.0, "Greys"
        size = (min(max(3.2 * first.shape[1] / first.shape[0], 4.0), 10.0), 3.6)
    fig, ax = plt.subplots(figsize=size, constrained_layout=True)
    im = ax.imshow(pictures[0], origin="lower", cmap=cmap, vmin=0, vmax=vmax, extent=extent, interpolation="nearest")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)" if three_d else "height (mm)")
    if three_d:
        fig.colorbar(im, ax=ax, label="column height (mm)", shrink=0.85)
    if target is not None:
        w, h = target
        cx = extent[1] / 2
        if three_d:
            t = np.linspace(0, 2 * np.pi, 200)
            ax.plot(cx + w / 2 * np.cos(t), extent[3] / 2 + w / 2 * np.sin(t), "r--", lw=1.2,
                    label=f"target footprint {w:g} mm")
        else:
            ax.plot([cx - w / 2, cx, cx + w / 2], [0, h, 0], "r--", lw=1.2, label=f"target {w:g} x {h:g} mm")
        ax.legend(loc="upper right", fontsize=8)
    label = ax.set_title("")

    def draw(i):
        im.set_data(pictures[i])
        label.set_text(f"{title + ', ' if title else ''}frame {i + 1}/{len(pictures)}")
        return im, label

    anim = animation.FuncAnimation(fig, draw, frames=len(pictures), blit=False)
    anim.save(path, writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return path
