"""Crest metrics (paper Table 5: width and height of the crest).

Definitions, for a 2D lattice ``occ`` of shape ``(..., nz, nx)`` (leading
batch axes allowed), axis ``-2`` counting rows up from the floor:

* **column height** ``h[x]``: the number of rows from the floor to the top
  of the highest grain in column ``x`` (0 for an empty column), i.e.
  ``1 + max{z : occ[z, x]}``.  :func:`column_heights` is the profile.
* **crest height** = ``max_x h[x]``, the tallest column, times 3.5 mm.
* **crest width** = horizontal extent of the grains touching the floor
  (row 0): ``x_max - x_min + 1`` over occupied floor cells, times 3.5 mm;
  0 when nothing touches the floor.  Gaps inside the footprint count as width.

A 3D heap ``(..., nz, nx, ny)`` has the same two numbers: its width is the
footprint's extent averaged over :data:`DIRECTIONS` directions (the deposit
diameter, :func:`diameters_cells`), its height the tallest column.

:func:`crest_cells` is the one crest computation: 2D or 3D, hard or soft,
on numpy arrays (numpy out, as before) or on jax arrays and tracers (jnp
out, so it runs inside a jitted or vmapped estimator).  :func:`crest` and
:func:`crest3d` give its ensemble statistics under the same keys
(``width_mm``, ``height_mm``); the exact searches (:mod:`jaxca.sweeps`), the
score-function estimator and the relaxed twin's soft crest all call it.

Ensemble statistics are mean, standard deviation (ddof = 1) and standard
error of the mean ``std / sqrt(B)``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.lattice import CELL_MM

HEIGHT_SHARPNESS = 20.0
"""beta of the soft crest's column maximum, per cell (:func:`crest_cells` with ``soft=True``)."""


def _xp(a):
    """jax.numpy for jax arrays and tracers, numpy for anything else."""
    return jnp if isinstance(a, jax.Array) else np


def _as_bool(occ):
    return occ.astype(bool) if isinstance(occ, jax.Array) else np.asarray(occ, bool)


def _top(occ, dim: int):
    """Height (cells) of the top grain of every column: ``(..., nx)`` (2D) or ``(..., nx, ny)`` (3D)."""
    xp = _xp(occ)
    z = xp.arange(1, occ.shape[-dim] + 1).reshape((-1,) + (1,) * (dim - 1))
    return xp.max(xp.where(occ, z, 0), axis=-dim)


def _extent(foot):
    """Extent (cells) of the occupied cells of a 2D footprint row ``(..., nx)``, 0 when empty."""
    xp = _xp(foot)
    nx = foot.shape[-1]
    idx = xp.arange(nx)
    lo = xp.min(xp.where(foot, idx, nx), axis=-1)
    hi = xp.max(xp.where(foot, idx, -1), axis=-1)
    return xp.where(hi >= lo, hi - lo + 1, 0)


def crest_cells(occ, dim: int | None = None, *, soft: bool = False, beta: float = HEIGHT_SHARPNESS):
    """``(width, height)`` of the crest, in cells, over leading batch axes.

    Args:
      occ: ``(..., nz, nx)`` (2D) or ``(..., nz, nx, ny)`` (3D); numpy in,
        numpy out, jax in (traced or not), jnp out.
      dim: 2 or 3; ``None`` takes ``occ.ndim`` (one lattice, no batch axes).
      soft: the relaxed twin's variant, for occupancy probabilities ``p``
        in [0, 1] (2D only, as the twin).  The same two reductions of the
        floor row and of the column profile, each replaced by its smooth
        counterpart:

        * width: the footprint's expected *count* ``sum_x p[0, x]``
          instead of its extent (equal when the footprint has no gaps, as
          in every settled pile);
        * height: a softmax-weighted maximum (sharpness ``beta`` per cell)
          of the expected column *counts* ``sum_z p[z, x]`` instead of the
          maximum of the top-grain heights (equal on columns without holes,
          to below ``nx exp(-beta)`` cells on integer heights).

        So on binary settled piles the soft crest is the hard one; on
        probabilities it is differentiable (the hard one has no gradient).
    """
    dim = np.ndim(occ) if dim is None else dim
    if dim not in (2, 3):
        raise ValueError(f"a crest is of a 2D or 3D lattice, got dim={dim} for shape {np.shape(occ)}")
    if soft and dim != 2:
        raise ValueError("the soft crest is 2D only (as the relaxed twin)")
    occ = jnp.asarray(occ) if soft else _as_bool(occ)
    xp = _xp(occ)
    foot = occ[(Ellipsis, 0) + (slice(None),) * (dim - 1)]  # the floor layer
    if soft:
        width = xp.sum(foot, axis=-1)
        cols = xp.sum(occ, axis=-2)
        height = xp.sum(jax.nn.softmax(beta * cols, axis=-1) * cols, axis=-1)
    else:
        width = _extent(foot) if dim == 2 else footprint_extent(foot, xp=xp).mean(axis=-1)
        height = xp.max(_top(occ, dim), axis=tuple(range(-(dim - 1), 0)))
    return width, height


def crest_mm(occ, dim: int | None = None, *, soft: bool = False, beta: float = HEIGHT_SHARPNESS):
    """:func:`crest_cells` in mm."""
    w, h = crest_cells(occ, dim, soft=soft, beta=beta)
    return w * CELL_MM, h * CELL_MM


def crest_loss(width_mm, height_mm, target_mm, weights=(1.0, 1.0)):
    """The crest loss, written once: weighted squared relative errors against a target crest.

    ::

        L(W, H) = w_W ((W - W*) / W*)^2 + w_H ((H - H*) / H*)^2

    ``width_mm, height_mm``: the crest (mm; scalars or arrays);
    ``target_mm = (W*, H*)``, ``weights = (w_W, w_H)``.  Arithmetic only:
    on jax arrays and tracers it is a jnp expression (differentiate it with
    ``jax.grad`` / ``jax.vjp``; the target may be traced too), on numpy
    arrays and Python floats it stays numpy (float64, elementwise).
    :func:`calibrate.loss.loss` reads the target and weights from a
    :class:`calibrate.targets.Target`; the bench reads the measured crest
    (:data:`jaxca.paper.CREST_MM`).
    """
    if not isinstance(width_mm, jax.Array):
        width_mm = np.asarray(width_mm, float)
    if not isinstance(height_mm, jax.Array):
        height_mm = np.asarray(height_mm, float)
    ew = (width_mm - target_mm[0]) / target_mm[0]
    eh = (height_mm - target_mm[1]) / target_mm[1]
    return weights[0] * ew**2 + weights[1] * eh**2


def column_heights(occ) -> np.ndarray:
    """Profile: height (cells) of the top grain of every column, ``(..., nx)``."""
    return _top(_as_bool(occ), 2)


def crest_height_cells(occ) -> np.ndarray:
    """Tallest column, in cells, ``(...)`` (the height of :func:`crest_cells`)."""
    return crest_cells(occ, 2)[1]


def crest_width_cells(occ) -> np.ndarray:
    """Extent of the floor footprint (row 0), in cells, ``(...)`` (the width of :func:`crest_cells`)."""
    return crest_cells(occ, 2)[0]


def crop(occ, region):
    """Restrict ``occ (..., nz, nx)`` to ``region = ((z0, z1), (x0, x1))``."""
    (z0, z1), (x0, x1) = region
    return np.asarray(occ)[..., z0:z1, x0:x1]


def summary(values) -> dict:
    """``{"mean", "std", "sem", "n"}`` of a 1-D sample (std with ddof = 1)."""
    v = np.asarray(values, dtype=float).ravel()
    n = v.size
    if n == 0:
        raise ValueError("summary of an empty sample")
    std = float(v.std(ddof=1)) if n > 1 else 0.0
    return {"mean": float(v.mean()), "std": std, "sem": float(std / np.sqrt(n)), "n": int(n)}


def crest(occ, region=None) -> dict:
    """Crest width and height in mm of one lattice or an ensemble ``(B, nz, nx)``.

    Returns ``{"width_mm": summary, "height_mm": summary}`` (see :func:`summary`).
    """
    occ = np.asarray(occ, bool)
    if occ.ndim not in (2, 3):
        raise ValueError(f"crest needs a lattice (nz, nx) or an ensemble (B, nz, nx), got shape {occ.shape}")
    if region is not None:
        occ = crop(occ, region)
    if occ.ndim == 2:
        occ = occ[None]
    w, h = crest_mm(occ, 2)
    return {"width_mm": summary(w), "height_mm": summary(h)}


def relief_cells(occ) -> np.ndarray:
    """Peak height minus mean column height (cells), ``(...)``.

    The hourglass metric for Figs. 2 and 3: a crest has a large relief, a
    flat layer a relief near 0.  Columns are those of the lattice given, so
    crop to the chamber first (:func:`crop`).
    """
    h = column_heights(occ)
    return h.max(axis=-1) - h.mean(axis=-1)


def flank_angle_deg(occ) -> np.ndarray:
    """Mean flank angle (degrees) of the deposit, ``(...)``.

    Fits ``h = a - b |x - x_c|`` by least squares over the columns holding
    grains, where ``x_c`` is the height-weighted centre, and returns
    ``atan(b)``.  A 45-degree heap gives about 45; a flat layer about 0.
    """
    h = column_heights(occ).astype(float)
    x = np.arange(h.shape[-1], dtype=float)
    w = h.sum(axis=-1, keepdims=True)
    xc = np.sum(h * x, axis=-1, keepdims=True) / np.where(w > 0, w, 1)
    d = np.abs(x - xc)
    m = h > 0
    cnt = np.maximum(m.sum(-1, keepdims=True), 1)
    dm = np.sum(np.where(m, d, 0), -1, keepdims=True) / cnt
    hm = np.sum(np.where(m, h, 0), -1, keepdims=True) / cnt
    cov = np.sum(np.where(m, (d - dm) * (h - hm), 0), -1)
    var = np.sum(np.where(m, (d - dm) ** 2, 0), -1)
    b = -cov / np.where(var > 0, var, 1)
    return np.degrees(np.arctan(np.where(var > 0, b, 0.0)))


# ------------------------------------------------------------------ 3D heaps
# A 3D lattice is ``(..., nz, nx, ny)``, axis -3 counting layers up from the
# floor.  The heap's footprint is its floor layer; its *diameter* along a
# direction theta is the extent of the footprint's cell centres projected on
# (cos theta, sin theta), plus one cell (as the 2D width counts the end cells).
DIRECTIONS = 8
"""Directions (0, 22.5, ..., 157.5 degrees) over which the 3D diameter is averaged."""


def column_heights3d(occ) -> np.ndarray:
    """Height (cells) of the top grain of every column of a 3D lattice, ``(..., nx, ny)``."""
    return _top(_as_bool(occ), 3)


def diameters_cells(occ, directions: int = DIRECTIONS) -> np.ndarray:
    """Footprint extent (cells) along ``directions`` evenly spaced directions, ``(..., directions)``.

    The extent along (cos theta, sin theta) is that of the union of the
    footprint's square cells: the spread of the cell centres' projections
    plus one cell's projected width, ``|cos theta| + |sin theta|`` (1 along
    the axes, as the 2D width counts its end cells; sqrt(2) at 45 degrees).
    A digitised disc is not exactly round: the 3D rice pipe's own footprint
    has an anisotropy of 0.015 by this measure.
    """
    return footprint_extent(np.asarray(occ, bool)[..., 0, :, :], directions)


def footprint_extent(foot, directions: int = DIRECTIONS, xp=np):
    """:func:`diameters_cells` of a footprint ``(..., nx, ny)``; ``xp=jax.numpy`` traces it (no gradient)."""
    nx, ny = foot.shape[-2:]
    th = np.pi * np.arange(directions) / directions
    x, y = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    proj = x[..., None] * np.cos(th) + y[..., None] * np.sin(th)  # (nx, ny, D)
    f = foot[..., None]
    hi = xp.max(xp.where(f, proj, -np.inf), axis=(-3, -2))
    lo = xp.min(xp.where(f, proj, np.inf), axis=(-3, -2))
    cell = np.abs(np.cos(th)) + np.abs(np.sin(th))
    return xp.where(xp.isfinite(hi), hi - lo + cell, 0.0)


def crest3d(occ) -> dict:
    """Crest of one 3D heap or an ensemble ``(B, nz, nx, ny)``, in mm.

    Returns ``{"width_mm", "height_mm", "anisotropy", "diameter_mm"}``, each
    a :func:`summary` over members.  ``width_mm`` (the key of the 2D
    :func:`crest`) is the mean footprint extent over :data:`DIRECTIONS`
    directions (:func:`diameters_cells`), the deposit diameter;
    ``diameter_mm`` is the same number, kept for the 3D records written with
    that name; ``anisotropy`` is (largest - smallest extent) / mean, near 0
    for a digitised disc and 0.33 for a square; ``height_mm`` is the tallest
    column.
    """
    occ = np.asarray(occ, bool)
    if occ.ndim not in (3, 4):
        raise ValueError(f"crest3d needs a 3D lattice (nz, nx, ny) or an ensemble (B, nz, nx, ny), got {occ.shape}")
    if occ.ndim == 3:
        occ = occ[None]
    w, h = crest_mm(occ, 3)
    d = diameters_cells(occ)
    mean = d.mean(axis=-1)
    aniso = (d.max(axis=-1) - d.min(axis=-1)) / np.where(mean > 0, mean, 1.0)
    width = summary(w)
    return {"width_mm": width, "height_mm": summary(h), "anisotropy": summary(aniso), "diameter_mm": dict(width)}


def radial_profile_mm(occ, centre=None, bin_cells: float = 1.0):
    """Mean top-grain height against distance from the heap's axis, in mm.

    Args:
      occ: bool ``(..., nz, nx, ny)``; leading axes are averaged over.
      centre: ``(cx, cy)`` in cells (default: the lattice's centre).
      bin_cells: radial bin width in cells.

    Returns ``(r_mm, h_mm)``: per radial bin, the mean distance of its
    columns' centres and their mean height (over all members).
    """
    h = column_heights3d(occ).astype(float)
    nx, ny = h.shape[-2:]
    cx, cy = ((nx - 1) / 2.0, (ny - 1) / 2.0) if centre is None else centre
    x, y = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return _binned(np.hypot(x - cx, y - cy).ravel(), h.reshape(-1, nx * ny).mean(axis=0), bin_cells)


def _binned(r, h, bin_cells):
    """Mean ``h`` per radial bin, placed at the bin's mean distance (not its midpoint), in mm."""
    k = np.floor(r / bin_cells).astype(int)
    counts = np.bincount(k)
    keep = counts > 0
    r_mean = np.bincount(k, weights=r)[keep] / counts[keep]
    h_mean = np.bincount(k, weights=h)[keep] / counts[keep]
    return r_mean * CELL_MM, h_mean * CELL_MM

def half_profile_mm(occ, centre=None):
    """2D heap profile folded about its axis: mean column height (mm) against distance from it (mm).

    ``occ`` bool ``(..., nz, nx)``; both flanks and all members are averaged.
    Distances are those of the column centres from ``centre`` (default the
    lattice's centre), in 1-cell bins placed at their mean distance, as in
    :func:`radial_profile_mm`, so a 2D section and a 3D heap compare directly.
    """
    h = column_heights(occ).astype(float)
    nx = h.shape[-1]
    c = (nx - 1) / 2.0 if centre is None else centre
    return _binned(np.abs(np.arange(nx) - c), h.reshape(-1, nx).mean(axis=0), 1.0)
