"""The lattice: cells, units and neighbour reads (paper Section 5, Fig. 9).

A lattice is an array of cells.  Axis 0 is vertical and its index counts
upward from the floor: row 0 rests on the floor, gravity points to lower
indices.  The remaining axes are horizontal (one in 2D, two in 3D).  Every
cell is a square (cube) of ``CELL_MM`` = 3.5 mm, the diameter of one rice
grain (paper Section 5: 22.9 mm^3 per grain gives r = 1.76 mm).

Occupancy is a boolean array of shape ``(nz, nx)`` (2D) or ``(nz, nx, ny)``
(3D).  Outside the domain is treated as solid: grains can neither leave nor
enter through the boundary, so mass stays exact.  The floor is the domain's
bottom face.

Neighbour reads are written over named offsets so the engine never assumes a
dimension: ``neighbour(x, (dz, dx), fill)`` returns the array whose value at
cell ``c`` is ``x[c + offset]``.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

CELL_MM = 3.5
"""Edge length of one cell in millimetres (one grain, paper Section 5)."""

Offset = tuple[int, ...]


def mm_to_cells(mm: float) -> float:
    """Length in mm -> length in cells (float)."""
    return mm / CELL_MM


def cells_to_mm(cells):
    """Length in cells -> length in mm (works on scalars and arrays)."""
    return cells * CELL_MM


def neighbour(x: jnp.ndarray, offset: Sequence[int], fill) -> jnp.ndarray:
    """Read every cell's neighbour at ``offset``.

    Args:
      x: array of shape ``(nz, nx[, ny])``.
      offset: integer offset per axis, e.g. ``(-1, 0)`` is the cell below.
      fill: value for neighbours that lie outside the domain (``True`` for
        "blocked", ``False`` for "no grain").

    Returns:
      Array ``y`` of the same shape with ``y[c] = x[c + offset]``, or
      ``fill`` where ``c + offset`` is outside the domain.
    """
    if len(offset) != x.ndim:
        raise ValueError(f"offset {tuple(offset)} does not match a {x.ndim}-D lattice")
    if not any(offset):
        return x
    fill = jnp.asarray(fill, x.dtype)
    # Pad by |o| on the side we read from, then slice back to the shape.
    config = [(max(-o, 0), max(o, 0), 0) for o in offset]
    padded = lax.pad(x, fill, config)
    starts = [max(o, 0) for o in offset]
    return padded[tuple(slice(s, s + n) for s, n in zip(starts, x.shape))]


def side_edge_mask(shape: Sequence[int]) -> np.ndarray:
    """Cells on the domain's side faces (first/last index of each horizontal axis).

    A grain in one of these cells has reached the edge of the simulated
    floor: the domain was too small to hold the run-out, and the result is
    flagged (``edge_hit``) instead of silently clipped.
    """
    mask = np.zeros(shape, bool)
    for axis in range(1, len(shape)):
        idx = [slice(None)] * len(shape)
        idx[axis] = 0
        mask[tuple(idx)] = True
        idx[axis] = shape[axis] - 1
        mask[tuple(idx)] = True
    return mask


def row_index(shape: Sequence[int]) -> np.ndarray:
    """Array of the vertical index (cells above the floor) of every cell."""
    return np.broadcast_to(
        np.arange(shape[0]).reshape((-1,) + (1,) * (len(shape) - 1)), shape
    )


def line_view(a, axis: int, flip: bool = False, flat: bool = False):
    """The lines of ``a`` along ``axis`` as its last axis, reversed if ``flip``: the walk direction becomes +last.

    Shapes: ``a`` ``(s_0, ..., s_k)`` with ``axis`` in ``0..k`` ->
    ``(s_0, ..., s_k without s_axis, s_axis)``, or with ``flat`` ``(lines,
    s_axis)`` (the other axes flattened in C order; on a 2D lattice ``(nz,
    nx)`` and axis 1 that is the array itself).  With ``flip`` index ``i``
    of a line is the cell ``s_axis - 1 - i`` of the lattice, so a last-axis
    walk (:func:`scan_x`) on the view runs towards ``-axis``.  Pure data
    movement (``moveaxis``, ``reshape``, then a reversal): no value
    changes; :func:`line_unview` undoes it.
    """
    a = jnp.moveaxis(a, axis, -1)
    if flat:
        a = a.reshape(-1, a.shape[-1])
    return a[..., ::-1] if flip else a


def line_unview(a, axis: int, flip: bool = False, shape: Sequence[int] | None = None):
    """Inverse of :func:`line_view`: the last axis of ``a`` back to ``axis``, reversed first if ``flip``.

    ``shape``: the lattice array's own shape ``(s_0, ..., s_k)``, needed to
    undo ``flat`` (then ``a`` is ``(lines, s_axis)``); ``None`` for a view
    taken without ``flat``.  Returns the array of the lattice's shape.
    """
    a = a[..., ::-1] if flip else a
    if shape is not None:
        a = a.reshape([s for i, s in enumerate(shape) if i != axis] + [shape[axis]])
    return jnp.moveaxis(a, -1, axis)


def shift_x(a, d: int, fill):
    """``b[..., x] = a[..., x + d]`` along the last axis, ``fill`` where ``x + d`` is off the line.

    ``a``: any shape ``(..., n)``; ``d``: a nonzero integer offset; returns
    the shape and dtype of ``a``.  Written as a slice and a concatenation
    (where :func:`neighbour` pads), for the line views of the walks.
    """
    n = a.shape[-1]
    pad = jnp.full(a.shape[:-1] + (abs(d),), fill, a.dtype)
    if d > 0:
        return jnp.concatenate([a[..., d:], pad], axis=-1)
    return jnp.concatenate([pad, a[..., : n + d]], axis=-1)


def scan_x(fn, init, xs, reverse=False):
    """``lax.scan`` of ``fn`` along the last axis of every array in ``xs`` (a sequential walk over x).

    ``fn(carry, x) -> (carry, y)`` sees one column (``(...,)`` slices) at a
    time; the ``y`` are stacked back along the last axis.  A sequential
    walk rather than an associative (log-depth) scan: it adds in the same
    order as a plain loop, and why it was kept is measured in
    ``docs/performance.md``.
    """
    xs = jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), xs)
    _, ys = jax.lax.scan(fn, init, xs, reverse=reverse)
    return jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), ys)


def grouped(fn, *lists):
    """``[fn(*args_j) for j]``, with the problems whose arrays share a shape stacked into one call.

    ``lists``: one list per argument of ``fn``, one array per problem (for
    example one line view per direction); ``fn`` maps arrays to one array
    and treats leading axes as batch axes.  Problems are grouped by the
    shape of their first argument, so a walk along the lines of every
    direction of a square layer runs once, not once per direction.
    """
    groups = {}
    for j, a in enumerate(lists[0]):
        groups.setdefault(a.shape, []).append(j)
    out = [None] * len(lists[0])
    for js in groups.values():
        res = fn(*(jnp.stack([arg[j] for j in js]) for arg in lists))
        for i, j in enumerate(js):
            out[j] = res[i]
    return out
