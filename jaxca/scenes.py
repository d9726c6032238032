"""Scenes: static geometry and initial grains (paper Figs. 2, 3 and 9).

A :class:`Scene` is static configuration: the lattice shape, the fixed solid
cells, the initial grains, and optionally a *pipe* of solid cells that is
lifted away during the run.  Scenes are hashable by value, so a jitted
simulator is compiled once per scene and rule.

Coordinates follow :mod:`jaxca.lattice`: axis 0 counts rows up from the
floor, axis 1 counts columns.  Sizes are given in cells (3.5 mm); use
:func:`jaxca.lattice.mm_to_cells` to convert.

Scenes:

* :func:`cylinder` -- the pipe-lift collapse of Fig. 9: a block of
  ``width x height`` grains on an open floor.  By default the pipe is gone
  at t = 0 (no solid cells at all, nothing about walls is compiled).  With
  ``lift_speed=v`` the pipe's two wall columns vanish from the bottom up at
  ``v`` rows per step: at step ``t`` wall cells in rows ``>= v t`` remain.
  The scene owns this schedule: :meth:`Scene.solid_fn` (the solid cells at
  step ``t``) and :meth:`Scene.schedule_done` (is the geometry final), which
  both backends and the settle test use.
* :func:`hourglass` -- Figs. 2 and 3: an upper box over a 45-degree funnel
  with a neck, emptying onto the floor of a closed lower chamber.
"""
from __future__ import annotations

import functools

from dataclasses import dataclass, field
from typing import Optional

import jax.numpy as jnp
import numpy as np

from jaxca.engine.memory import check_fits
from jaxca.lattice import row_index
from jaxca.paper import PIPE_DIAMETER_MM


def _freeze(a: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if a is None:
        return None
    a = np.array(a, dtype=bool)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Scene:
    """Static scene configuration.

    Attributes:
      name: scene name (``"cylinder"``, ``"hourglass"``, ...).
      init: bool ``(nz, nx)``, the grains at t = 0.
      solid: bool ``(nz, nx)``, cells no grain may enter, for the whole run.
      pipe: bool ``(nz, nx)`` or ``None``; removable solid cells (the lifted
        pipe).  ``None`` means no lift schedule is compiled.
      lift_speed: default rows per step at which the pipe vanishes.
      region: ``((z0, z1), (x0, x1))`` cells in which crest metrics are taken
        (the lower chamber of the hourglass; everything for the cylinder).
    """

    name: str
    init: np.ndarray
    solid: np.ndarray
    pipe: Optional[np.ndarray] = None
    lift_speed: Optional[float] = None
    region: Optional[tuple[tuple[int, int], tuple[int, int]]] = None
    glued: Optional[np.ndarray] = None
    tilt: bool = False
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "init", _freeze(self.init))
        object.__setattr__(self, "solid", _freeze(self.solid))
        object.__setattr__(self, "pipe", _freeze(self.pipe))
        object.__setattr__(self, "glued", _freeze(self.glued))
        if self.glued is not None and np.any(self.glued & ~self.solid):
            raise ValueError("glued cells must be solid")
        if self.init.shape != self.solid.shape:
            raise ValueError(f"init {self.init.shape} and solid {self.solid.shape} differ in shape")
        if self.pipe is not None and self.pipe.shape != self.init.shape:
            raise ValueError("pipe mask does not match the lattice shape")
        if np.any(self.init & self.solid):
            raise ValueError("initial grains overlap solid cells")
        if self.pipe is not None and np.any(self.init & self.pipe):
            raise ValueError("initial grains overlap the pipe")
        if self.region is None:
            object.__setattr__(self, "region", ((0, self.shape[0]), (0, self.shape[1])))
        if self.pipe is not None:
            if self.lift_speed is None:
                raise ValueError("a scene with a pipe needs a lift_speed")
            check_lift_speed(self.lift_speed)

    # Hash and compare by value so that equal scenes share one compilation.
    def _key(self):
        pipe = None if self.pipe is None else self.pipe.tobytes()
        glued = None if self.glued is None else self.glued.tobytes()
        return (self.name, self.shape, self.init.tobytes(), self.solid.tobytes(), pipe, self.region, glued, self.tilt)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, Scene) and self._key() == other._key()

    @property
    def shape(self) -> tuple[int, ...]:
        return self.init.shape

    @property
    def ndim(self) -> int:
        return self.init.ndim

    @property
    def n_grains(self) -> int:
        return int(self.init.sum())

    @property
    def has_solid(self) -> bool:
        """Whether any cell is solid at some time (walls, funnel or pipe)."""
        return bool(self.solid.any()) or self.pipe is not None

    @property
    def pipe_top(self) -> int:
        """Rows the lift must clear before the pipe is gone (0 without a pipe)."""
        if self.pipe is None or not self.pipe.any():
            return 0
        return int(np.nonzero(self.pipe.any(axis=tuple(range(1, self.ndim))))[0].max()) + 1

    @property
    def param_names(self) -> tuple[str, ...]:
        """Traced parameters this scene reads."""
        return (("lift_speed",) if self.pipe is not None else ()) + (("tilt_deg",) if self.tilt else ())

    def default_params(self) -> dict:
        out = {"lift_speed": float(self.lift_speed)} if self.pipe is not None else {}
        if self.tilt:
            out["tilt_deg"] = 0.0
        return out

    def solid_fn(self):
        """``solid_at(t, params) -> bool array shape, or None``: the solid cells at step ``t``.

        ``t`` is an int32 step, ``params["lift_speed"]`` rows per step.
        ``None`` means the scene has no solid cells at all, so no solid term
        is compiled.  Only scenes with a pipe compile a lift schedule: at
        step ``t`` the pipe cells in rows ``>= lift_speed * t`` remain.
        """
        static = jnp.asarray(self.solid) if self.solid.any() else None
        if self.pipe is None:
            return lambda t, params: static
        pipe = jnp.asarray(self.pipe)
        rows = jnp.asarray(row_index(self.shape), jnp.float32)

        def solid_at(t, params):
            wall = pipe & (rows >= params["lift_speed"] * t.astype(jnp.float32))
            return wall if static is None else static | wall

        return solid_at

    def lower(self, h: int) -> "Scene":
        """The scene's ``h`` lowest layers with its geometry final: its static solid, no pipe (a cropped run).

        For a run whose pipe is gone and whose grains all lie below layer
        ``h``: grains never move up, so the layers above stay empty, and a
        step of this scene gives the full scene's step on those layers bit
        for bit (:func:`jaxca.engine.settle.run_to_rest`).  Cached: equal
        arguments give the same object, so a cropped runner compiles once.
        """
        return _lower(self, int(h))

    def schedule_done(self):
        """``done(t, params) -> bool``: is the solid geometry final at step ``t``?  ``None`` without a pipe.

        Final means :meth:`solid_fn` holds no pipe cell any more at step
        ``t`` (``lift_speed * t >= pipe_top``, in float32 as the lift).
        """
        if self.pipe is None:
            return None
        top = float(self.pipe_top)
        return lambda t, params: params["lift_speed"] * t.astype(jnp.float32) >= top


@functools.lru_cache(maxsize=32)
def _lower(scene: Scene, h: int) -> Scene:
    if not 1 <= h <= scene.shape[0]:
        raise ValueError(f"a scene's lower part must have 1 to {scene.shape[0]} layers, got {h}")
    (z0, z1), *rest = scene.region
    return Scene(name=scene.name, init=scene.init[:h], solid=scene.solid[:h], pipe=None, lift_speed=None,
                 region=((min(z0, h), min(z1, h)), *rest), glued=None if scene.glued is None else scene.glued[:h],
                 tilt=scene.tilt, info=dict(scene.info, lower_of=scene.shape[0]))


def check_lift_speed(v) -> None:
    """Raise ``ValueError`` unless ``v`` (rows per step) is finite and > 0."""
    v = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"lift_speed must be finite and > 0 rows per step, got {v}")


def check_tilt(v) -> None:
    """Raise ``ValueError`` unless every tilt (degrees) is finite and in [0, 90)."""
    v = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(v)) or np.any(v < 0) or np.any(v >= 90):
        raise ValueError(f"tilt_deg must be finite and in [0, 90) degrees, got {v}")


def check_scene_param(name, value) -> None:
    """Validate a traced scene parameter (``lift_speed`` or ``tilt_deg``)."""
    {"lift_speed": check_lift_speed, "tilt_deg": check_tilt}[name](value)


def _positive_int(name, value, minimum=1):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float)) or int(value) != value \
            or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_lattice(shape) -> None:
    """``ValueError`` before any array is made when one friction member on ``shape`` would not fit into memory."""
    check_fits(shape, "friction3d" if len(shape) == 3 else "friction", 1, what=f"a lattice of {' x '.join(map(str, shape))}"
               " cells", chunked=False)


def cylinder(
    width: int = 21,
    height: int = 14,
    *,
    margin: Optional[int] = None,
    domain_width: Optional[int] = None,
    lift_speed: Optional[float] = None,
) -> Scene:
    """The pipe-lift collapse of Fig. 9 (vertical section through the pipe axis).

    Args:
      width: block width in cells (21 = 71.5 mm / 3.5 mm).
      height: block height in cells (14 = 50 mm / 3.5 mm).
      margin: free floor on each side of the block, in cells.  The default,
        ``height``, is the Moore rule's run-out bound (``height - 1``) plus
        one guard column, so a Moore run cannot reach the domain edge.
      domain_width: total columns; overrides ``margin`` (block centred).
      lift_speed: ``None`` (default) removes the pipe at t = 0.  A number
        ``v > 0`` keeps the pipe walls and lifts them at ``v`` rows per step.

    Returns:
      A :class:`Scene` of shape ``(height, domain_width)``.
    """
    width = _positive_int("width", width)
    height = _positive_int("height", height)
    if domain_width is None:
        margin = height if margin is None else _positive_int("margin", margin, 0)
        domain_width = width + 2 * margin
    domain_width = _positive_int("domain_width", domain_width)
    min_width = width + (4 if lift_speed is not None else 2)
    if domain_width < min_width:
        raise ValueError(
            f"block of {width} cells does not fit a domain of {domain_width} columns"
            f" (needs at least {min_width}: a free column each side"
            + (" plus the pipe walls)" if lift_speed is not None else ")")
        )
    _check_lattice((height, domain_width))
    x0 = (domain_width - width) // 2
    init = np.zeros((height, domain_width), bool)
    init[:, x0 : x0 + width] = True
    solid = np.zeros_like(init)
    pipe = None
    if lift_speed is not None:
        check_lift_speed(lift_speed)
        pipe = np.zeros_like(init)
        pipe[:, x0 - 1] = True
        pipe[:, x0 + width] = True
    return Scene(
        "cylinder", init, solid, pipe=pipe,
        lift_speed=None if lift_speed is None else float(lift_speed),
        info={"block": (width, height), "block_x0": x0},
    )




def cylinder3d(diameter: float = PIPE_DIAMETER_MM / 3.5, height: int = 14, margin: Optional[int] = None) -> Scene:
    """The pipe-lift collapse of Fig. 9 on a cubic lattice: a disc-section column of grains.

    Args:
      diameter: column diameter in cells of 3.5 mm (default 71.5 mm = 20.43
        cells, the rice pipe); a cell belongs to the column when its centre
        lies within ``diameter / 2`` of the axis.
      height: column height in layers (default 14 = 49 mm, the 50 mm pipe).
      margin: free floor each side of the column's bounding square, in
        cells.  The default, ``height``, is the 3D Moore rule's run-out
        bound (``height - 1`` along x and along y) plus a guard cell.

    Returns:
      A 3D :class:`Scene` of shape ``(height, n, n)``, axes (z, x, y), the
      column centred; the pipe is gone at t = 0 (no solid cells).  4,662
      grains at the defaults (the rice pipe's 50 mm is 14.3 layers).
    """
    try:
        diameter = float(diameter)
    except (TypeError, ValueError):
        raise ValueError(f"diameter must be a number of cells, got {diameter!r}") from None
    if not np.isfinite(diameter) or diameter < 1:
        raise ValueError(f"diameter must be at least 1 cell, got {diameter}")
    height = _positive_int("height", height)
    margin = height if margin is None else _positive_int("margin", margin, 0)
    span = int(np.ceil(diameter))
    n = span + 2 * margin
    _check_lattice((height, n, n))
    c = (n - 1) / 2.0
    x = np.arange(n) - c
    disc = (x[:, None] ** 2 + x[None, :] ** 2) <= (diameter / 2.0) ** 2
    init = np.broadcast_to(disc, (height, n, n)).copy()
    return Scene("cylinder3d", init, np.zeros_like(init),
                 info={"diameter_cells": diameter, "height": height, "centre": (c, c)})


def hourglass(
    neck: int = 3,
    funnel_rows: int = 10,
    fill_rows: int = 8,
    chamber_rows: int = 22,
    chamber_width: int = 45,
) -> Scene:
    """The hourglass of Figs. 2 and 3.

    Layout, bottom to top, inside solid side walls:

    * lower chamber: ``chamber_rows`` empty rows, ``chamber_width`` columns;
    * funnel: ``funnel_rows`` rows of a 45-degree V, open ``neck`` cells at
      its bottom and ``neck + 2 (funnel_rows - 1)`` at its top, full of grains;
    * upper box: ``fill_rows`` rows as wide as the funnel top, full of grains.

    Crest metrics are taken in the lower chamber (``Scene.region``).
    """
    neck = _positive_int("neck", neck)
    funnel_rows = _positive_int("funnel_rows", funnel_rows)
    fill_rows = _positive_int("fill_rows", fill_rows, 0)
    chamber_rows = _positive_int("chamber_rows", chamber_rows, 2)
    top_width = neck + 2 * (funnel_rows - 1)
    chamber_width = _positive_int("chamber_width", chamber_width)
    if chamber_width < top_width or neck % 2 == 0 or chamber_width % 2 == 0:
        raise ValueError(
            f"neck ({neck}) and chamber_width ({chamber_width}) must be odd, and the"
            f" chamber at least as wide as the funnel top ({top_width})"
        )
    nz = chamber_rows + funnel_rows + fill_rows
    nx = chamber_width + 2
    solid = np.ones((nz, nx), bool)
    init = np.zeros((nz, nx), bool)
    solid[:chamber_rows, 1:-1] = False
    centre = nx // 2
    half0 = (neck - 1) / 2
    cols = np.arange(nx)
    for j in range(funnel_rows + fill_rows):
        half = half0 + min(j, funnel_rows - 1)
        open_ = np.abs(cols - centre) <= half
        solid[chamber_rows + j, open_] = False
        init[chamber_rows + j, open_] = True
    return Scene(
        "hourglass", init, solid,
        region=((0, chamber_rows), (1, nx - 1)),
        info={"neck": neck, "chamber_rows": chamber_rows},
    )


def tilt(length: int = 20, layers: int = 1, substrate: str = "floor", room: int = 4) -> Scene:
    """The paper's friction measurement (Section 3.2, Photo 4): grains on a tilted plane.

    The lattice stays level; the tilt angle theta is the traced scene
    parameter ``tilt_deg`` and enters the force pass as the weight
    components ``W_n = cos(theta)``, ``W_h = sin(theta)`` (downslope = +x).

    Args:
      length: grains per layer.
      layers: layers of free grains; layer j is ``length - 2 j`` long, so
        the block has 45-degree ends and is at rest under gravity alone.
      substrate: ``"floor"`` (grains on the plane itself: mu_floor, like rice
        on PPC paper) or ``"grain"`` (grains on a row of glued grains:
        mu_grain, like the paper's plane with rice stuck on it).
      room: free cells downslope of the layer.
    """
    length = _positive_int("length", length)
    layers = _positive_int("layers", layers)
    room = _positive_int("room", room)
    if substrate not in ("floor", "grain"):
        raise ValueError(f"substrate must be 'floor' or 'grain', got {substrate!r}")
    base = 1 if substrate == "grain" else 0
    if length < 2 * layers - 1:
        raise ValueError(f"length {length} is too short for {layers} layers (needs >= {2 * layers - 1})")
    nz, nx = base + layers, length + room + 1
    init = np.zeros((nz, nx), bool)
    for j in range(layers):  # 45-degree ends: the Moore rule leaves the block at rest
        init[base + j, 1 + j : 1 + length - j] = True
    solid = np.zeros_like(init)
    glued = None
    if base:
        solid[0] = True
        glued = solid.copy()
    return Scene("tilt", init, solid, glued=glued, tilt=True,
                 info={"substrate": substrate, "layers": layers, "length": length})


SCENES = {"cylinder": cylinder, "hourglass": hourglass, "tilt": tilt, "cylinder3d": cylinder3d}
